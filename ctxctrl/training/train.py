"""Closed-loop training of the contextual controller with curriculum learning (paper Algorithms 1 and 2): the
trainer (:class:`Trainer`), what a run's checkpoint says of where it stands (:class:`TrainState`) and its progress
display.

Each iteration simulates a batch of closed loops (controller + differentiable plants of its class, one RK4 step per
sample, KV-cached Transformer; :mod:`ctxctrl.training.rollout`), compares the output with the reference model's
``y_d`` and back-propagates the mean squared matching error through the whole loop. The curriculum's stages
(:data:`~ctxctrl.training.config.STAGE_NAMES`; the settings are :class:`~ctxctrl.training.config.TrainConfig`):

1. one fixed plant (nominal), reference and initial condition;
2. random plants, the fixed reference;
3. random plants and random references;
4. random plants, references and (consistent) initial conditions.

A stage ends when the median validation M-RMSE falls to its tolerance or its iteration budget is spent.

Every batch is a pure function of ``(seed, rank, stage, stage_iter)``, so a run resumed from a checkpoint
continues *exactly* as the uninterrupted run would (given the same thread count), and every rank of a
distributed run (``torchrun``) draws its own plants. Rank 0 alone writes the log and checkpoints. The
``ctxctrl train`` command (its arguments, the torchrun relaunch) is :mod:`ctxctrl.apps.train_cli`.
"""

from __future__ import annotations

import copy
import json
import math
import os
import statistics
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import torch

from ..model.checkpoint import CHECKPOINT_VERSION, TRAIN_FORMAT, load_model, read_versioned, save_model
from ..core.safe_io import atomic_torch_save, atomic_write_text, make_folder, parse_json
from ..model.transformer import ContextualControllerModel, add_gain_schedule, add_observed
from .config import (
    GRAD_HISTORY,
    MAX_SKIPS_IN_ROW,
    MIN_GRAD_HISTORY,
    STAGE_NAMES,
    StageConfig,
    TrainConfig,
    changed_settings,
)
from .rollout import ClosedLoopRollout, draw_episodes, episode_loss, learning_rate, m_rmse
from .run_folder import (
    CKPT_NAME,
    CONFIG_NAME,
    CONTROLLER_NAME,
    LOG_NAME,
    STAGE_END,
    STAGES_NAME,
    JsonlLog,
    check_run_folder,
    set_aside,
    stopped_before_first_checkpoint,
)

__all__ = [
    "Trainer",
    "TrainState",
    "TrainingDiverged",
    "RESUMABLE_CHANGES",
    "format_metric",
    "dist_rank_world",
    "local_rank",
]


class TrainingDiverged(RuntimeError):
    """Non-finite losses or gradients persisted after every rollback; a checkpoint written before is intact."""


#: Settings a resumed run may change without ``allow_changes`` (they do not change what is computed).
RESUMABLE_CHANGES = ("threads",)


@dataclass
class TrainState:
    """Where a run stands: saved in every ``ckpt.pt`` (as JSON) and read back for an exact resume."""

    iter: int = 0  #: iterations done over all stages of the run
    stage_index: int = 0  #: index into ``run_stages`` of the stage being trained
    stage_iter: int = 0  #: iterations done in that stage
    stage_wall_s: float = 0.0  #: training time of that stage [s]
    wall_s: float = 0.0  #: training time of the run [s]
    lr_scale: float = 1.0  #: step-size factor after rollbacks (each halves it)
    rollbacks: int = 0  #: consecutive non-finite steps rolled back
    stages: list = field(default_factory=list)  #: one record per finished stage (Table 3)
    best_val: float | None = None  #: best validation M-RMSE of the stage (output unit)
    best_iter: int | None = None  #: the iteration of those weights
    weights_iter: int | None = None  #: the iteration of the weights in the model now
    first_val: float | None = None  #: the stage's first validation M-RMSE (output unit): what tolerance_ratio is of
    stale_vals: int = 0  #: validations in a row without a new best (patience)
    grad_norms: list = field(default_factory=list)  #: the last GRAD_HISTORY accepted gradient norms (max_grad_ratio)
    skipped: int = 0  #: updates skipped for a gradient norm above max_grad_ratio x the median (the whole run)
    skips_in_row: int = 0  #: consecutive skipped updates (after MAX_SKIPS_IN_ROW the norm's new level is taken)
    done: bool = False  #: every stage finished

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_plain(cls, d) -> "TrainState":
        """A state from its JSON dict, every field type-checked; ValueError naming the field otherwise."""
        if not isinstance(d, dict):
            raise ValueError(f"a training state must be a table; got {type(d).__name__}")
        unknown = sorted(set(d) - set(cls.__dataclass_fields__))
        if unknown:
            raise ValueError(f"unknown training-state field(s) {unknown}")
        kinds = {
            "iter": int,
            "stage_index": int,
            "stage_iter": int,
            "rollbacks": int,
            "stale_vals": int,
            "skipped": int,
            "skips_in_row": int,
            "stage_wall_s": float,
            "wall_s": float,
            "lr_scale": float,
            "done": bool,
        }
        for name, kind in kinds.items():
            if name in d:
                v = d[name]
                ok = (
                    isinstance(v, bool)
                    if kind is bool
                    else (
                        isinstance(v, (int, float))
                        and not isinstance(v, bool)
                        and math.isfinite(v)
                        and (kind is float or float(v).is_integer())
                        and v >= 0
                    )
                )
                if not ok:
                    raise ValueError(f"training-state field {name} must be a {kind.__name__} >= 0; got {v!r}")
        norms = d.get("grad_norms", [])
        if not isinstance(norms, list) or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v >= 0 for v in norms
        ):
            raise ValueError(f"training-state field grad_norms must be a list of numbers >= 0; got {norms!r}")
        for name in ("best_val", "best_iter", "weights_iter", "first_val"):
            v = d.get(name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v)):
                raise ValueError(f"training-state field {name} must be a number or null; got {v!r}")
        if not isinstance(d.get("stages", []), list) or not all(isinstance(r, dict) for r in d.get("stages", [])):
            raise ValueError("training-state field stages must be a list of stage records")
        ints = {k: int(d[k]) for k in ("iter", "stage_index", "stage_iter", "rollbacks", "stale_vals") if k in d}
        return cls(**{**d, **ints})


class Trainer:
    """A training run in folder ``out``: curriculum, validation, checkpoints, exact resume, JSONL log.

    Files in ``out``: ``ckpt.pt`` (full training state, atomic), ``controller.pt`` (deployable weights of
    the best validation in the latest stage), ``log.jsonl``, ``config.json``, ``stages.json`` (Table 3).
    """

    def __init__(
        self,
        config: TrainConfig,
        out,
        init: str | None = None,
        progress: bool = True,
        force: bool = False,
        allow_changes: bool = False,
    ):
        self.config, self.out = config, Path(out)
        self.allow_changes = allow_changes
        check_run_folder(self.out, force=force)
        self.rank, self.world = dist_rank_world()
        self.device = torch.device("cuda", local_rank()) if config.device == "cuda" else torch.device("cpu")
        if config.threads:
            torch.set_num_threads(config.threads)
        self.is_main = self.rank == 0
        if self.is_main:
            try:
                make_folder(self.out)
                tempfile.TemporaryFile(dir=self.out).close()  # a fresh file (O_EXCL): never a link
            except OSError as exc:
                raise PermissionError(f"output folder {self.out} is not writable: {exc}") from None
            restart = not (self.out / CKPT_NAME).exists() and stopped_before_first_checkpoint(self.out)
            moved = set_aside(self.out) if force or restart else None
            if moved is not None:  # a clean run, the old one kept whole beside it
                why = "--force" if force else "the previous run stopped before its first checkpoint"
                print(f"ctxctrl train: {why}: moved its files to {moved}; training from scratch", file=sys.stderr)
        self.log = JsonlLog(self.out / LOG_NAME)
        self.progress = progress and self.is_main
        initial = None if init is None else self._initial_model(init)
        config = self.config
        torch.manual_seed(config.seed)
        self.model = ContextualControllerModel(config.model).to(self.device)
        self.rollout = ClosedLoopRollout(self.model, config.substeps, config.compile).to(self.device)
        self.net = self.rollout
        if self.world > 1:
            from torch.nn.parallel import DistributedDataParallel

            self.net = DistributedDataParallel(
                self.rollout, device_ids=[self.device.index] if self.device.type == "cuda" else None
            )
        self.opt = self._optimizer()
        self.state = TrainState()
        self.best_weights = None
        self._stop = False
        ckpt = self.out / CKPT_NAME
        if ckpt.exists():
            self._resume(ckpt)
        elif initial is not None:
            self.model.load_state_dict(initial.state_dict())
        self._val_cache = {}

    def _optimizer(self) -> torch.optim.AdamW:
        """AdamW over the network (step size lr), the PID layer's gains (lr times ``gain_lr_scale``) and the integral
        gain's schedule head (lr times ``schedule_lr_scale``); one parameter group when both are 1 or absent, as
        runs before the settings existed, so their checkpoints resume."""
        cfg = self.config
        schedule = self.model.transformer.schedule
        scaled = [(list(self.model.pid.parameters()), cfg.gain_lr_scale)]
        if schedule is not None:
            scaled.append((list(schedule.parameters()), cfg.schedule_lr_scale))
        scaled = [(params, mult) for params, mult in scaled if mult != 1.0]
        ids = {id(p) for params, _ in scaled for p in params}
        network = [p for p in self.model.parameters() if id(p) not in ids]
        groups = [{"params": network, "lr_mult": 1.0}] + [{"params": ps, "lr_mult": m} for ps, m in scaled]
        return torch.optim.AdamW(groups, lr=cfg.lr, weight_decay=cfg.weight_decay)

    #: the model settings that shape the weights: an ``--init`` checkpoint must match them
    ARCHITECTURE = ("plant", "n_layer", "n_head", "n_embd", "d_mlp", "n_ctx")

    def _initial_model(self, init) -> ContextualControllerModel:
        """The ``--init`` checkpoint's model. Its architecture must be this run's; its fixed normalisation
        (``e_scale``, ``u_nominal``, ``u_scale``, the initial gains) is taken over with the weights, since the
        weights mean nothing without it; whether the proportional term is bumpless stays this run's choice, the
        gains named in ``init_gains`` are set from this run's ``model.<gain>_init``, and a run with
        ``model.ki_schedule`` > 1 adds a zero schedule head to an unscheduled checkpoint
        (:func:`~ctxctrl.model.transformer.add_gain_schedule`: its loop exactly, until trained), and one with
        ``model.observe`` zero embedding columns for the observed signals to a checkpoint of the paper's token
        (:func:`~ctxctrl.model.transformer.add_observed`)."""
        model, _ = load_model(init)
        ours = self.config.model
        differ = [
            f"{f} {getattr(model.config, f)!r} (run: {getattr(ours, f)!r})"
            for f in self.ARCHITECTURE
            if getattr(model.config, f) != getattr(ours, f)
        ]
        if differ:
            raise ValueError(
                f"initial checkpoint {init} has another architecture than this run's model config: " + "; ".join(differ)
            )
        if model.config.ki_schedule != ours.ki_schedule:
            if model.config.scheduled:
                raise ValueError(
                    f"initial checkpoint {init} schedules its integral gain (ki_schedule "
                    f"{model.config.ki_schedule:g}); this run's model.ki_schedule must be the same, "
                    f"not {ours.ki_schedule:g}"
                )
            model = add_gain_schedule(model, ours.ki_schedule)  # a zero schedule: the checkpoint's loop, to train
        if model.config.observe != ours.observe:
            if model.config.observe:
                raise ValueError(
                    f"initial checkpoint {init} observes {list(model.config.observe)}; this run's model.observe "
                    f"must be the same, not {list(ours.observe)}"
                )
            model = add_observed(model, ours.observe)  # zero embedding columns: the checkpoint's loop, to train
        gains = {f"{g}_init": getattr(ours, f"{g}_init") for g in self.config.init_gains}
        self.config.model = replace(model.config, bumpless=ours.bumpless, **gains)
        with torch.no_grad():
            for g in self.config.init_gains:  # the other weights stay the checkpoint's
                getattr(model.pid, g).copy_(torch.tensor(getattr(ours, f"{g}_init")))
        return model

    # ---- persistence
    def _resume(self, path: Path) -> None:
        data = read_versioned(path, (TRAIN_FORMAT,), "training")
        if not isinstance(data.get("config"), dict):
            raise ValueError(f"{path} holds no training config; move it away or pass --force to start a new run")
        saved = TrainConfig.from_dict(data["config"])
        if saved.model != self.config.model:
            differ = changed_settings(saved.model.to_dict(), self.config.model.to_dict())
            first = sorted(differ.items(), key=lambda kv: kv[0] != "plant")[:6]  # the class first
            shown = "; ".join(f"model.{k}: {v[0]!r} (run) vs {v[1]!r} (now)" for k, v in first)
            raise ValueError(
                f"{path} was trained with another model config ({shown}); resume with the run's own "
                f"settings (its {CONFIG_NAME}{', --plant ' + saved.plant if saved.plant != self.config.plant else ''}) "
                "or choose a new --out"
            )

        try:
            state = TrainState.from_plain(
                parse_json(data.get("state") if isinstance(data.get("state"), str) else "null")
            )
        except ValueError as exc:
            raise ValueError(
                f"{path} holds no readable training state ({exc}); move it away to start a new run"
            ) from None
        if saved.run_stages != self.config.run_stages:
            trained = [rec.get("stage") for rec in state.stages]
            raise ValueError(
                f"{path} belongs to a run of stages {saved.run_stages} "
                f"({'finished' if state.done else 'at iteration ' + str(state.iter)}; "
                f"stages ended: {trained or 'none'}); resuming it with stages {self.config.run_stages} "
                f"is not supported. Resume with --stages {','.join(map(str, saved.run_stages))}, or "
                f"train the new stages into a new --out with --init {path.parent / CONTROLLER_NAME}"
            )
        changed = {
            k: v
            for k, v in changed_settings(saved.to_dict(), self.config.to_dict()).items()
            if k not in RESUMABLE_CHANGES
        }
        if changed and not self.allow_changes:
            shown = "; ".join(f"{k}: {v[0]!r} -> {v[1]!r}" for k, v in list(changed.items())[:8])
            raise ValueError(
                f"{path} belongs to a run with other settings ({shown}); an exact resume needs the "
                f"run's own settings (its {CONFIG_NAME}). Resume with them, pass "
                "--resume-with-changes to go on with the new ones (recorded in the log), or train "
                "into a new --out"
            )
        self.model.load_state_dict(data["model"])
        self.opt.load_state_dict(data["optimizer"])
        self.state = state
        self.best_weights = data.get("best_model")
        if self.is_main:
            self.log.truncate_after(self.state.iter)
            self.log.write(
                "resume",
                iter=self.state.iter,
                world_size=self.world,
                **({"changed_settings": changed} if changed else {}),
            )

    def _checkpoint(self) -> None:
        if not self.is_main:
            return
        atomic_torch_save(
            self.out / CKPT_NAME,
            {
                "format": TRAIN_FORMAT,
                "version": CHECKPOINT_VERSION,
                "config": self.config.to_dict(),
                "model": self.model.state_dict(),
                "optimizer": self.opt.state_dict(),
                "best_model": self.best_weights,
                "state": self.state.to_json(),
                "meta": self._meta(),
            },
        )
        self.log.write("checkpoint", iter=self.state.iter, path=str(self.out / CKPT_NAME))

    def _meta(self, best: bool = False) -> dict:
        """Plain metadata of the current weights, or of the stage's ``best`` ones (``iter``: the iteration
        they are from; after a stage the model holds that stage's best)."""
        state = self.state
        stage = self.config.run_stages[min(state.stage_index, len(self.config.run_stages) - 1)]
        val = state.best_val
        if val is None and state.stages and state.stages[-1]["stage"] == stage:  # after the stage ended
            val = state.stages[-1]["val_m_rmse"]
        weights_iter = state.best_iter if best else state.weights_iter
        weights_iter = state.iter if weights_iter is None else weights_iter
        return {
            "stage": stage,
            "iter": weights_iter,
            "val_m_rmse": val,
            "validated": val is not None,
            "stages": copy.deepcopy(state.stages),
        }

    def _save_controller(self) -> None:
        if not self.is_main:
            return
        model = copy.deepcopy(self.model).cpu()
        if self.best_weights is not None:
            model.load_state_dict(self.best_weights)
        save_model(model, self.out / CONTROLLER_NAME, meta=self._meta(best=self.best_weights is not None))

    # ---- validation
    def validate(self, stage: int) -> tuple[float, float]:
        """Median and mean validation M-RMSE (output unit) on the stage's fixed, seeded validation set.

        The set has the training distribution, noise included when the run trains with noise.
        """
        if stage not in self._val_cache:
            n = 1 if stage == 1 else self.config.val_size
            self._val_cache[stage] = draw_episodes(self.config, stage, n, [self.config.val_seed, stage], self.device)
        ep = self._val_cache[stage]
        with torch.no_grad():
            err = m_rmse(self.rollout(ep.theta, ep.r, ep.x0, ep.u_init, ep.w, ep.v)[0], ep.y_d)
        err = torch.where(torch.isfinite(err), err, torch.full_like(err, float("inf")))
        return float(err.median()), float(err.mean())

    # ---- the loop
    def request_stop(self, *_):
        self._stop = True

    def train(self) -> dict:
        """Run the stages of ``run_stages`` from the current state (a resumed run where it stopped) until they
        end or :meth:`request_stop`; returns the state, checkpointed, with the controller saved."""
        cfg, state = self.config, self.state
        self._start_run()
        good = (copy.deepcopy(self.model.state_dict()), copy.deepcopy(self.opt.state_dict()))
        while state.stage_index < len(cfg.run_stages) and not self._stop:
            stage = cfg.run_stages[state.stage_index]
            scfg = cfg.stages[stage - 1]
            batch = scfg.batch_size or cfg.batch_size
            if cfg.validate_start and state.stage_iter == 0 and state.best_val is None:
                if self._validate_and_keep_best(stage, scfg):  # the start meets the stage's tolerance already
                    self._end_stage(stage, scfg)
                    continue
            bar = _progress(self.progress, scfg.max_iters, state.stage_iter, f"stage {stage}")
            while state.stage_iter < scfg.max_iters and not self._stop:
                step = self._train_step(stage, batch, good)
                if step is None:  # not finite: rolled back to the last good weights
                    continue
                self._report_iteration(bar, stage, batch, *step)
                reached = False
                if (
                    state.stage_iter % cfg.val_every == 0
                    or state.stage_iter == scfg.max_iters
                    or self._out_of_time(scfg)  # a budgeted stage ends on a validation
                ):
                    reached = self._validate_and_keep_best(stage, scfg)
                if state.stage_iter % cfg.checkpoint_every == 0 or reached:
                    good = (copy.deepcopy(self.model.state_dict()), copy.deepcopy(self.opt.state_dict()))
                    self._checkpoint()
                if reached:
                    break
            if bar is not None:
                bar.close()
            if self._stop:
                break
            self._end_stage(stage, scfg)
        self._finish_run()
        return state

    def _start_run(self) -> None:
        """Write the first checkpoint (so the folder is resumable), the config and the start event."""
        cfg, state = self.config, self.state
        if self.is_main and not (self.out / CKPT_NAME).exists():
            self._checkpoint()  # first, so that a folder of this trainer's always holds a ckpt.pt (resumable)
        if self.is_main:
            atomic_write_text(self.out / CONFIG_NAME, json.dumps(cfg.to_dict(), indent=2))
            self.log.write(
                "start",
                iter=state.iter,
                config=cfg.to_dict(),
                world_size=self.world,
                n_parameters=self.model.num_parameters(),
            )

    def _train_step(self, stage: int, batch: int, good: tuple):
        """One optimiser step on fresh episodes: ``(loss, lr, grad norm, wall time [s], skipped)``, or None when the
        loss or gradient was not finite (rolled back to ``good``, the last good weights and optimiser state).
        ``skipped``: the gradient norm was a spike (:meth:`_spike`), so the batch was spent without an update."""
        cfg, state = self.config, self.state
        t0 = time.perf_counter()
        ep = draw_episodes(cfg, stage, batch, [self.rank, stage, state.stage_iter], self.device)
        lr = learning_rate(cfg, state.stage_iter) * state.lr_scale
        for g in self.opt.param_groups:
            g["lr"] = lr * g.get("lr_mult", 1.0)  # a checkpoint from before gain_lr_scale has none
        y, u = self.net(ep.theta, ep.r, ep.x0, ep.u_init, ep.w, ep.v)
        loss = episode_loss(cfg, y, u, ep)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = float(torch.nn.utils.clip_grad_norm_(self.model.parameters(), cfg.grad_clip))
        loss = float(loss.detach())
        if not (math.isfinite(loss) and math.isfinite(grad_norm)):
            self._rollback(good, loss, grad_norm)
            return None
        skipped = self._spike(grad_norm)
        if skipped:
            state.skipped += 1
            state.skips_in_row += 1
        else:
            self.opt.step()
            if cfg.max_grad_ratio:
                level_shift = state.skips_in_row >= MAX_SKIPS_IN_ROW  # a new normal, not a spike: restart the median
                state.grad_norms = [grad_norm] if level_shift else (state.grad_norms + [grad_norm])[-GRAD_HISTORY:]
            state.skips_in_row = 0
        state.rollbacks = 0
        dt = time.perf_counter() - t0
        state.iter += 1
        if not skipped:  # a skipped iteration leaves the weights of the one before
            state.weights_iter = state.iter
        state.stage_iter += 1
        state.stage_wall_s += dt
        state.wall_s += dt
        return loss, lr, grad_norm, dt, skipped

    def _spike(self, grad_norm: float) -> bool:
        """Whether ``grad_norm`` (before clipping) is above ``max_grad_ratio`` times the median of the stage's last
        accepted ones (off at 0, and until MIN_GRAD_HISTORY are known); after ``MAX_SKIPS_IN_ROW`` skips in a row
        it is the norm's new level and is taken. Every rank holds the same all-reduced gradient: all ranks agree."""
        ratio, state = self.config.max_grad_ratio, self.state
        if not ratio or len(state.grad_norms) < MIN_GRAD_HISTORY or state.skips_in_row >= MAX_SKIPS_IN_ROW:
            return False
        return grad_norm > ratio * statistics.median(state.grad_norms)

    def _report_iteration(
        self, bar, stage: int, batch: int, loss: float, lr: float, grad_norm: float, dt: float, skipped: bool
    ):
        """Log one iteration (main rank; ``"skipped": true`` on one whose update was skipped) and advance the
        progress bar, if any."""
        cfg, state = self.config, self.state
        if self.is_main:
            self.log.write(
                "iter",
                stage=stage,
                iter=state.iter,
                stage_iter=state.stage_iter,
                loss=loss,
                lr=lr,
                grad_norm=grad_norm,
                episodes_per_s=batch * self.world / dt,
                elapsed_s=state.wall_s,
                **({"skipped": True} if skipped else {}),
            )
        if bar is not None:  # one line per iteration: the figures first, then the step that shows them
            left = {} if not cfg.budget_s else {"left": f"{max(cfg.budget_s - state.wall_s, 0) / 60:.1f} min"}
            bar.set_postfix(
                loss=f"{loss:.4f}", val=format_metric(state.best_val), s_per_iter=f"{dt:.2f}", **left, refresh=False
            )
            bar.update(1)

    def _finish_run(self) -> None:
        """Checkpoint at the end; stopped, make sure controller.pt exists (and say whether it was validated),
        done, save the controller; log either."""
        state = self.state
        if self._stop:
            self._checkpoint()
            # controller.pt holds this stage's best validation or the last stage's end; stopped before either
            # (or with the file gone), it gets the current weights, their meta saying "validated": False
            controller, validated = self.out / CONTROLLER_NAME, True
            if self.best_weights is None and not state.stages or not controller.exists():
                self._save_controller()
                validated = self._meta()["validated"]
            if self.is_main:
                self.log.write("stopped", iter=state.iter, controller=str(controller), validated=validated)
        else:
            state.done = True
            self._checkpoint()
            self._save_controller()
            if self.is_main:
                self.log.write("done", iter=state.iter, wall_s=state.wall_s)

    def _validate_and_keep_best(self, stage: int, scfg: StageConfig) -> bool:
        """Validate, keep the best weights, and say whether the stage ends now (see :meth:`_stage_reason`); the
        validation's time counts in the stage's wall-clock time."""
        state = self.state
        t0 = time.perf_counter()
        med, mean = self.validate(stage)
        dt = time.perf_counter() - t0
        state.stage_wall_s += dt
        state.wall_s += dt
        if self.is_main:
            self.log.write("val", stage=stage, iter=state.iter, val_m_rmse=med, val_m_rmse_mean=mean)
        if state.first_val is None:
            state.first_val = med
        improved = state.best_val is None or med < state.best_val
        state.stale_vals = 0 if improved else state.stale_vals + 1
        if improved or not self.config.keep_best:
            state.best_val, state.best_iter = med, state.iter
            self.best_weights = {k: v.detach().cpu().clone() for k, v in self.model.state_dict().items()}
            self._save_controller()
        return self._stage_reason(scfg, med) is not None

    def _stage_reason(self, scfg: StageConfig, med: float | None = None) -> str | None:
        """Why the stage ends now (``med``: the validation just made), None while it goes on."""
        state, cfg = self.state, self.config
        if med is not None and med <= scfg.tolerance:
            return "tolerance"
        if med is not None and scfg.tolerance_ratio is not None and med <= scfg.tolerance_ratio * state.first_val:
            return "tolerance ratio"
        if med is not None and cfg.patience and state.stale_vals >= cfg.patience:
            return "patience"
        if self._out_of_time(scfg):
            return "wall-clock budget"
        return None

    def _out_of_time(self, scfg: StageConfig) -> bool:
        """Whether the stage has spent its wall-clock time (its own ``max_wall_s``, or the run's deadline for it
        under ``budget_s``): rank 0's clock decides for every rank (each rank measures its own time; a stage that
        ended on one rank only would leave the others waiting)."""
        state, cfg = self.state, self.config
        deadline = cfg.deadline_s(cfg.run_stages[state.stage_index])
        if scfg.max_wall_s is None and deadline is None:
            return False
        spent = (scfg.max_wall_s is not None and state.stage_wall_s >= scfg.max_wall_s) or (
            deadline is not None and state.wall_s >= deadline
        )
        spent = torch.tensor(float(spent))
        if self.world > 1:
            import torch.distributed as dist

            dist.broadcast(spent, src=0)
        return bool(spent)

    def _end_stage(self, stage: int, scfg: StageConfig) -> None:
        state = self.state
        val = state.best_val
        record = {
            "stage": stage,
            "name": STAGE_NAMES[stage],
            "iters": state.stage_iter,
            "wall_s": state.stage_wall_s,
            "val_m_rmse": val,
            "reason": self._stage_reason(scfg, val) or "budget",
        }
        state.stages.append(record)
        if self.is_main:
            self.log.write(STAGE_END, iter=state.iter, **record)
            atomic_write_text(self.out / STAGES_NAME, json.dumps(state.stages, indent=2))
        self._save_controller()
        if self.best_weights is not None:  # the next stage starts from this stage's best controller
            self.model.load_state_dict(self.best_weights)
            state.weights_iter = state.best_iter
        state.stage_index, state.stage_iter, state.stage_wall_s, state.best_val = state.stage_index + 1, 0, 0.0, None
        state.first_val, state.stale_vals, state.grad_norms, state.skips_in_row = None, 0, [], 0
        self.best_weights = None
        self.opt = self._optimizer()
        self._checkpoint()

    def _rollback(self, good, loss: float, grad_norm: float) -> None:
        """A non-finite loss or gradient: restore the last good state and halve the step size, or stop."""
        state = self.state
        state.rollbacks += 1
        state.lr_scale *= 0.5
        self.model.load_state_dict(good[0])
        self.opt.load_state_dict(good[1])
        if self.is_main:
            # NaN/inf as null: JSON has neither, and read_log skips a line that holds them
            finite = {k: v if math.isfinite(v) else None for k, v in (("loss", loss), ("grad_norm", grad_norm))}
            self.log.write("rollback", iter=state.iter, lr_scale=state.lr_scale, **finite)
        if state.rollbacks > self.config.max_rollbacks:
            msg = (
                f"training diverged: {state.rollbacks} non-finite steps in a row at iteration {state.iter} "
                f"even after lowering the step size to {state.lr_scale:.3g} x lr; the last checkpoint "
                f"{self.out / CKPT_NAME} (written before iteration 1 at the latest) is intact"
            )
            if self.is_main:
                self.log.write("error", iter=state.iter, message=msg)
            raise TrainingDiverged(msg)


def format_metric(v) -> str:
    """A metric for display: ``"-"`` for None, else 4 significant digits."""
    return "-" if v is None else f"{v:.4g}"


def _progress(enabled: bool, total: int, initial: int, desc: str):
    """The stage's progress display on stderr, or None: a tqdm bar redrawn in place on a terminal, else (a
    launched trainer's ``output.log``, a pipe) :class:`_ProgressLines`, one plain line per iteration."""
    if not enabled:
        return None
    if not sys.stderr.isatty():
        return _ProgressLines(total, initial, desc)
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc=desc, unit="it", dynamic_ncols=True, file=sys.stderr)


class _ProgressLines:
    """tqdm's ``update`` / ``set_postfix`` / ``close`` as one line per iteration, e.g. ``"stage 2: iteration 24
    of 200 · loss 0.0123 · val 0.236"``: a file gets each line once (tqdm writes every redraw, carriage returns
    and all, and redraws on ``set_postfix``, ``update`` and ``close``)."""

    def __init__(self, total: int, initial: int, desc: str):
        self.total, self.n, self.desc, self.postfix = total, initial, desc, {}

    def set_postfix(self, refresh: bool = True, **values) -> None:
        self.postfix = values

    def update(self, n: int = 1) -> None:
        self.n += n
        figures = "".join(f" · {k} {v}" for k, v in self.postfix.items())
        print(f"{self.desc}: iteration {self.n} of {self.total}{figures}", file=sys.stderr, flush=True)

    def close(self) -> None:
        pass


def dist_rank_world() -> tuple[int, int]:
    """``(rank, world size)`` of this process: ``(0, 1)`` outside a process group."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def local_rank() -> int:
    """This process's rank on its machine (torchrun's ``LOCAL_RANK``; 0 without it)."""
    return int(os.environ.get("LOCAL_RANK", 0))
