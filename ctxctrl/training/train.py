"""Closed-loop training of the contextual controller with curriculum learning (paper Algorithms 1 and 2).

Each iteration simulates a batch of closed loops (controller + differentiable plants of its class, one RK4 step per
sample, KV-cached Transformer), compares the output with the reference model's ``y_d`` and back-propagates
the mean squared matching error through the whole loop. The curriculum's stages:

1. one fixed plant (nominal), reference and initial condition;
2. random plants, the fixed reference;
3. random plants and random references;
4. random plants, references and (consistent) initial conditions.

A stage ends when the median validation M-RMSE falls to its tolerance or its iteration budget is spent.

Every batch is a pure function of ``(seed, rank, stage, stage_iter)``, so a run resumed from a checkpoint
continues *exactly* as the uninterrupted run would (given the same thread count), and every rank of a
distributed run (``torchrun``) draws its own plants. Rank 0 alone writes the log and checkpoints.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import json
import math
import os
import signal
import sys
import time
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

from ..model.checkpoint import CHECKPOINT_VERSION, TRAIN_FORMAT, load_model, read_versioned, save_model
from ..core.safe_io import (
    atomic_torch_save,
    atomic_write_text,
    check_target,
    fsync_dir,
    make_folder,
    parse_value,
    read_config,
)
from ..model.kv_cache import EAGER_KERNELS, compiled_kernels
from ..model.transformer import ContextualControllerModel, ControllerConfig, add_gain_schedule, add_observed
from ..sim.disturbances import random_feed_disturbances
from .. import plants as _plants
from ..sim.references import random_step_references
from .run_folder import (
    CKPT_NAME,
    CONFIG_NAME,
    CONTROLLER_NAME,
    LOG_NAME,
    RUN_MARKERS,
    STAGE_END,
    STAGES_NAME,
    JsonlLog,
    check_run_files,
    read_log,
)
from ..core.validation import (
    MAX_NOISE_VAR,
    MAX_SIZE,
    check_int,
    check_number,
    check_rollout_memory,
    check_seed,
    from_plain_dict,
)
from ..sim.simulate import constants_at, loop_step
from ..controllers.fixed_pid import fixed_pid, provide_gains
from .run_folder import TrainingBusyError, training_lock
from ..core.safe_io import parse_json

__all__ = [
    "StageConfig",
    "TrainConfig",
    "ClosedLoopRollout",
    "Trainer",
    "TrainingDiverged",
    "read_log",
    "check_run_folder",
    "load_config",
    "configure_parser",
    "run",
    "STAGE_NAMES",
]

STAGE_NAMES = {
    1: "fixed plant, reference and initial condition",
    2: "random plants",
    3: "random plants and references",
    4: "random plants, references and initial conditions",
}


#: the PID layer's gains, by their parameter names
GAINS = ("kp", "ki", "kd")
#: how a wall-clock budget is shared by the stages 1-4 by default: the fixed plant and the fixed reference are quick
#: to learn; the random references (stage 3) and initial conditions (stage 4) are the task
BUDGET_SHARES = (0.05, 0.15, 0.5, 0.3)
MAX_BUDGET_S = 7 * 86_400.0  #: the longest budget a run takes [s]
BUDGET_MAX_ITERS = 1_000_000  #: the iteration cap of a stage that a wall-clock budget ends
#: The settings of ``ctxctrl train --budget`` over the class's defaults (a config file and --set still win): a recipe
#: for any class in a CPU-hour, not the paper's GPU days. 4 blocks (half the cost of the paper's 8 per iteration); the
#: measured output in the token (where on a nonlinear class's curve the loop is); 48 episodes a rank (two ranks on two
#: cores: 96); lr 3e-4 on the loss in units of e_scale; the start validated and every stage handing back its best
#: weights, ending after 5 validations without a new best; from stage 3 on, the class's noise drawn per episode up to
#: 1 x on half the episodes and an unmeasured step in a disturbance constant on a quarter, so that one controller
#: serves every regime; the rollout compiled (falls back to eager where it cannot be).
BUDGET_RECIPE = {
    "model": {"n_layer": 4, "n_head": 4, "n_embd": 32, "d_mlp": 128, "n_ctx": 100, "observe": ["y"]},
    "batch_size": 48,
    "lr": 3e-4,
    "warmup_iters": 10,
    "restart_iters": 300,
    "val_size": 64,
    "val_every": 20,
    "checkpoint_every": 20,
    "validate_start": True,
    "keep_best": True,
    "patience": 5,
    "threads": 1,
    "compile": True,
    "max_noise_level": 1.0,
    "noise_fraction": 0.5,
    "noise_from_stage": 3,
    "disturbance_fraction": 0.25,
    "disturbance_from_stage": 3,
}


@dataclass
class StageConfig:
    """One curriculum stage."""

    tolerance: float  #: advance when the median validation M-RMSE (output unit) is at or below this
    max_iters: int  #: iteration budget of the stage
    tolerance_ratio: float | None = None  #: or advance when it is at or below this share of the stage's first
    #: validation (the weights it starts from; needs validate_start): a tolerance relative to the start, the same on
    #: every class (None: only the absolute one)
    max_wall_s: float | None = None  #: wall-clock budget of the stage [s], validation included (None: none; a run's
    #: TrainConfig.budget_s sets deadlines of its own)
    batch_size: int | None = None  #: episodes per iteration and rank (None: the run's batch_size)
    episode_length: int | None = None  #: samples per episode in this stage (None: the run's episode_length)


def _default_stages(plant) -> list:
    """The default curriculum of the PlantClass ``plant``; tolerances in units of its
    :attr:`~ctxctrl.plants.ControllerDefaults.e_scale`."""
    e = _plants.require(plant, "the default curriculum").controller.e_scale
    return [
        StageConfig(0.05 * e, 100, batch_size=1),
        StageConfig(0.08 * e, 100),
        StageConfig(0.12 * e, 2000),
        StageConfig(0.13 * e, 500),
    ]


@dataclass
class TrainConfig:
    """Everything a training run depends on; saved in every checkpoint as a plain dict.

    ``plant`` is required: a :class:`~ctxctrl.plants.PlantClass` or its name or file (kept as the name); only
    :meth:`from_dict` (a checkpoint's config) and :func:`load_config` (a config file) fill in the format's default class
    (``plants.DEFAULT``), for the files written before the field existed or that name no class.
    """

    plant: str  #: the plant class trained on (``ctxctrl plants`` lists them), by name
    model: ControllerConfig | None = None  #: architecture (paper's by default), normalised for the class
    stages: list | None = None  #: the curriculum stages, in order: up to four tables, the stages not listed the class's
    #: default ones (None: the class's default curriculum)
    run_stages: list = field(default_factory=lambda: [1, 2, 3, 4])  #: which stages this run trains
    batch_size: int = 256  #: episodes (plants) per iteration and rank
    episode_length: int = 100  #: samples per closed-loop episode (paper N = 100, Ts = 1 s)
    perturbation: float | None = None  #: one relative perturbation for every constant (None: the class's own)
    lr: float = 1e-3  #: peak AdamW step size
    min_lr_ratio: float = 0.1  #: cosine floor as a fraction of lr
    weight_decay: float = 0.0  #: AdamW decoupled weight decay
    gain_lr_scale: float = 1.0  #: step size of the PID layer's gains as a multiple of lr: Adam moves every
    #: parameter by about lr a step, which is large for a network weight and small for a gain of 0.1
    schedule_lr_scale: float = 1.0  #: step size of the integral gain's schedule head (model.ki_schedule) as a
    #: multiple of lr: its weights start at zero in a fine-tune and must move far in few iterations
    init_gains: list = field(default_factory=list)  #: with --init: the PID gains ("kp", "ki", "kd") set from this
    #: run's model.<gain>_init instead of taken from the checkpoint (a fine-tune from another starting gain)
    warmup_iters: int = 20  #: linear warm-up at the start of every stage
    restart_iters: int = 400  #: first cosine period (SGDR T_0), iterations
    restart_mult: int = 2  #: period multiplier after each warm restart (SGDR T_mult)
    grad_clip: float = 1.0  #: max global gradient norm
    val_size: int = 128  #: validation episodes (fixed, seeded)
    val_every: int = 25  #: iterations between validations (and checks of the tolerance)
    validate_start: bool = False  #: also validate the weights a stage starts from, so that its best may be
    #: them (a fine-tune never hands back weights worse than it started with); off: the shipped recipes
    checkpoint_every: int = 25  #: iterations between checkpoints
    seed: int = 0  #: seeds model init, training batches and the fixed stage-1 episode
    val_seed: int = 1_000_003  #: seeds the validation set (disjoint from training draws)
    substeps: int = 1  #: RK4 sub-steps per sample of the simulator
    threads: int = 0  #: torch CPU threads (0: leave torch's default)
    device: str = "cpu"  #: "cpu" or "cuda"
    compile: bool = False  #: fuse the attention kernels and the plant step with inductor (CPU: ~1.3-1.5 x)
    max_rollbacks: int = 5  #: consecutive non-finite steps tolerated (each halves the step size)
    max_process_var: float = 0.0  #: process-noise variance (every state) drawn per episode in [0, this]
    max_measurement_var: float = 0.0  #: measurement-noise variance drawn per episode in [0, this]
    max_noise_level: float = 0.0  #: or: noise drawn per episode as U[0, this] times the class's noise (per state)
    noise_fraction: float = 1.0  #: share of the episodes (training and validation) that get noise at all
    noise_from_stage: int = 3  #: first curriculum stage with noise (stages 1-2 learn the plant noise-free)
    disturbance_fraction: float = 0.0  #: share of the episodes with one unmeasured step in a disturbance constant
    disturbance_max_change: float | None = None  #: largest relative size of such a step (None: the class's sizes)
    disturbance_from_stage: int = 3  #: first curriculum stage with disturbances
    regulation_fraction: float = 0.0  #: share of the episodes (from disturbance_from_stage on) that hold one
    #: set-point and take one disturbance step in their first third: the loss sees the whole recovery (the
    #: random-step references of the others change the set-point every few tens of samples, so a slow tail
    #: after a disturbance is rarely in the loss)
    keep_best: bool = True  #: a stage hands back its best validated weights (False: its last validated ones, for a
    #: fine-tune whose validation median does not see what it trains for, such as the tail of a feed step)
    regulation_noise: bool = True  #: whether regulation episodes get noise as the others do (False: noise-free, so
    #: their loss is the feed step's recovery alone, not the noise the integral action passes on)
    regulation_weight: float = 1.0  #: weight of a regulation episode's loss against a tracking episode's (1: every
    #: episode alike); a feed step's tail is small beside a reference step's transient, so at 1 the loss hardly sees it
    abs_error_weight: float = 0.0  #: weight of the mean absolute matching error beside the mean squared one (both
    #: in units of model.e_scale, so a weight means the same on every class): an IAE-like term that keeps weight on
    #: small, slow errors (the tails)
    move_penalty: float = 0.0  #: weight of the mean squared input move (units of u_scale) in the loss
    headroom_penalty: float = (
        0.0  #: weight of the mean squared input excursion beyond the headroom band (units of u_scale)
    )
    headroom: float = 0.25  #: share of each input's range kept free at both ends (0.25: the middle half)
    patience: int = 0  #: validations in a row without a new best before a stage ends (0: never): on a plateau the
    #: rest of a stage's budget is better spent on the next one
    budget_s: float = 0.0  #: wall-clock budget of the whole run [s] (0: none, the stages' max_iters rule): the
    #: stages share it by stage_shares, each ending at its deadline (the run's time reaching the shares of the stages
    #: up to it, so a stage that ends early leaves its time to the next and one that overruns takes it from them),
    #: its tolerance met or its patience out
    stage_shares: list = field(default_factory=lambda: list(BUDGET_SHARES))  #: share of budget_s of each of the 4
    #: stages (those of run_stages share the budget in these proportions)

    def __post_init__(self):
        if not isinstance(self.plant, (str, _plants.PlantClass)):  # never None: no class is meant by default
            raise ValueError(
                f"plant must be the plant class (a PlantClass or one of {', '.join(_plants.names())}); "
                f"got {str(self.plant)[:100]!r}"
            )
        # justified: a training config names its class (the text of a file or of --set); resolved once, here
        plant = _plants.get(self.plant)  # a known class, else a ValueError listing them
        if isinstance(self.plant, _plants.PlantClass):
            self.plant = plant.name  # the config is plain data (config.json, a checkpoint's): the class by its name
        self._plant_class = plant
        if self.model is None:
            self.model = ControllerConfig(plant=plant.name)
        elif isinstance(self.model, dict):
            self.model = ControllerConfig.from_checked_dict({"plant": plant.name, **self.model})  # before building
        elif not isinstance(self.model, ControllerConfig):
            raise ValueError(f"model must be a table of model settings (e.g. model.n_layer=4); got {self.model!r}")
        if self.model.plant != plant.name:
            raise ValueError(f"model.plant ({self.model.plant!r}) must be the run's plant ({plant.name!r})")
        self._check_stages(plant)
        self._check_run_stages()
        self._check_optimiser()
        self._check_episodes()
        self._share_budget()
        self._check_episode_mix()
        if self.device not in ("cpu", "cuda"):
            raise ValueError(f"device must be 'cpu' or 'cuda'; got {self.device!r}")
        for name in ("compile", "validate_start", "regulation_noise", "keep_best"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be true or false; got {getattr(self, name)!r}")
        self._check_memory()

    def _check_stages(self, plant) -> None:
        """Fill ``stages`` to the 4 curriculum stages (the class's own after those given) and check each."""
        if self.stages is None:
            self.stages = _default_stages(plant)
        if not isinstance(self.stages, list):
            raise ValueError(f"stages must be a list of at most 4 stage tables; got {self.stages!r}")
        if len(self.stages) > 4:
            raise ValueError(f"stages must list at most the 4 curriculum stages; got {len(self.stages)}")
        self.stages = [s if isinstance(s, StageConfig) else _stage_from_dict(s, i) for i, s in enumerate(self.stages)]
        # tables for the first stages only (a config that runs stages 1-3 lists 3): the rest are the class's own
        self.stages += _default_stages(plant)[len(self.stages) :]
        for i, s in enumerate(self.stages, 1):
            check_int(f"stages[{i}].max_iters", s.max_iters, 0)
            for name in ("batch_size", "episode_length"):  # same bounds as the run's own setting
                if getattr(s, name) is not None:
                    check_int(f"stages[{i}].{name}", getattr(s, name), 1, MAX_SIZE[name])
            check_number(f"stages[{i}].tolerance (an M-RMSE, output unit)", s.tolerance, 0.0)
            if s.tolerance_ratio is not None:
                check_number(f"stages[{i}].tolerance_ratio (a share of the first validation)", s.tolerance_ratio, 0, 1)
            if s.max_wall_s is not None:
                check_number(f"stages[{i}].max_wall_s (seconds)", s.max_wall_s, 0.0, MAX_BUDGET_S, low_open=True)

    def _check_run_stages(self) -> None:
        """Read ``run_stages`` (a list, or ``"1,2"`` from the command line) and check it is increasing."""
        if isinstance(self.run_stages, (int, str)):  # "3" or "1,2" from the command line
            parts = [x.strip() for x in str(self.run_stages).split(",")]
            if not all(x.isdigit() for x in parts):
                raise ValueError(f"run_stages must be comma-separated stage numbers 1-4; got {self.run_stages!r}")
            self.run_stages = [int(x) for x in parts]
        if (
            not self.run_stages
            or any(s not in STAGE_NAMES for s in self.run_stages)
            or list(self.run_stages) != sorted(set(self.run_stages))
        ):
            raise ValueError(
                f"run_stages must be increasing stages from {sorted(STAGE_NAMES)}; got {self.run_stages!r}"
            )

    def _check_optimiser(self) -> None:
        """Check the sizes, counts, seeds, learning rates and initial gains of the run."""
        for name in (
            "batch_size",
            "episode_length",
            "val_size",
            "val_every",
            "checkpoint_every",
            "restart_iters",
            "restart_mult",
            "substeps",
        ):
            check_int(name, getattr(self, name), 1, MAX_SIZE.get(name))
        for name in ("warmup_iters", "threads", "max_rollbacks", "seed", "val_seed", "patience"):
            check_int(name, getattr(self, name), 0, MAX_SIZE.get(name))
        for name in ("lr", "grad_clip"):
            check_number(name, getattr(self, name), 0.0, low_open=True)
        check_number("min_lr_ratio", self.min_lr_ratio, 0.0, 1.0)
        check_number("weight_decay", self.weight_decay, 0.0)
        check_number("gain_lr_scale", self.gain_lr_scale, 0.0, 1000.0, low_open=True)
        check_number("schedule_lr_scale", self.schedule_lr_scale, 0.0, 1000.0, low_open=True)
        if not isinstance(self.init_gains, list) or any(g not in GAINS for g in self.init_gains):
            raise ValueError(f"init_gains must be a list of {', '.join(GAINS)}; got {self.init_gains!r}")

    def _check_episodes(self) -> None:
        """Check the training episodes' perturbation, noise, move and headroom penalties and headroom."""
        if self.perturbation is not None:
            check_number("perturbation (a fraction)", self.perturbation, 0.0, _plants.MAX_PERTURBATION)
        for name in ("max_process_var", "max_measurement_var"):
            check_number(name, getattr(self, name), 0.0, MAX_NOISE_VAR)
        check_number("max_noise_level (a multiple of the class's noise)", self.max_noise_level, 0.0, 100.0)
        if self.max_noise_level > 0 and (self.max_process_var > 0 or self.max_measurement_var > 0):
            raise ValueError(
                "give the training noise either as max_noise_level (a multiple of the class's noise) or "
                "as max_process_var / max_measurement_var, not both"
            )
        check_number("move_penalty", self.move_penalty, 0.0)
        check_number("headroom_penalty", self.headroom_penalty, 0.0)
        check_number("headroom (a share of the input range)", self.headroom, 0.0, 0.5, high_open=True)

    def _check_episode_mix(self) -> None:
        """Check the loss weights, the shares of noisy, disturbed and regulation episodes and their stages."""
        check_number("abs_error_weight", self.abs_error_weight, 0.0)
        check_number("regulation_weight (against a tracking episode's 1)", self.regulation_weight, 0.0, low_open=True)
        for name in ("noise_fraction", "disturbance_fraction", "regulation_fraction"):
            check_number(f"{name} (a share of the episodes)", getattr(self, name), 0.0, 1.0)
        if self.disturbance_max_change is not None:
            check_number(
                "disturbance_max_change (a relative change)", self.disturbance_max_change, 0.0, 1.0, high_open=True
            )
        for name in ("noise_from_stage", "disturbance_from_stage"):
            check_int(f"{name} (a curriculum stage)", getattr(self, name), min(STAGE_NAMES), max(STAGE_NAMES))

    def _check_memory(self) -> None:
        """Bound a training iteration's memory (and a validation's) of every stage to run, before anything is built."""
        for stage in self.run_stages:
            scfg = self.stages[stage - 1]
            length = self.episode_length_of(stage)
            check_rollout_memory(
                self.model,
                scfg.batch_size or self.batch_size,
                length,
                training=True,
                what=f"stage {stage} training (batch_size x episode_length)",
            )
            check_rollout_memory(
                self.model,
                self.val_size,
                length,
                training=False,
                what=f"stage {stage} validation (val_size x episode_length)",
            )

    def _share_budget(self) -> None:
        """Check ``budget_s`` and ``stage_shares``; with a budget, lift the ``max_iters`` of the stages of
        ``run_stages`` from stage 2 on: the clock ends them (:meth:`deadline_s`)."""
        check_number("budget_s (seconds; 0: no budget)", self.budget_s, 0.0, MAX_BUDGET_S)
        shares = self.stage_shares
        if not (isinstance(shares, (list, tuple)) and len(shares) == 4):
            raise ValueError(f"stage_shares must be 4 shares of the budget, one per stage; got {shares!r}")
        for i, share in enumerate(shares, 1):
            check_number(f"stage_shares[{i}] (a share of the budget)", share, 0.0)
        self.stage_shares = [float(x) for x in shares]
        if self.budget_s <= 0:
            return
        total = sum(self.stage_shares[s - 1] for s in self.run_stages)
        if total <= 0:
            raise ValueError(f"stage_shares gives the stages {self.run_stages} no share of the budget: {shares}")
        for stage in self.run_stages:  # stage 1's one plant and reference keep their iteration cap
            if stage > 1:
                self.stages[stage - 1].max_iters = BUDGET_MAX_ITERS

    def deadline_s(self, stage: int) -> float | None:
        """The run's training time [s] by which ``stage`` ends under ``budget_s``: the budget's share of the stages
        of ``run_stages`` up to and including it (None without a budget)."""
        if self.budget_s <= 0:
            return None
        shares = [self.stage_shares[s - 1] for s in self.run_stages]
        upto = sum(shares[: self.run_stages.index(stage) + 1])
        return self.budget_s * upto / sum(shares)

    @property
    def plant_class(self):
        """The :class:`~ctxctrl.plants.PlantClass` trained on (``plant`` resolved when the config was made)."""
        return self._plant_class

    def to_dict(self) -> dict:
        d = asdict(self)
        d["model"] = self.model.to_dict()
        return d

    def episode_length_of(self, stage: int) -> int:
        """Samples per episode in curriculum ``stage`` (1-4)."""
        return self.stages[stage - 1].episode_length or self.episode_length

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        """A config from a plain dict (a checkpoint's, a config file's); one without ``plant`` is the format's
        default class's (:func:`ctxctrl.plants.with_format_default`)."""
        return from_plain_dict(cls, _plants.with_format_default(d), "training")


def _stage_from_dict(d, i) -> StageConfig:
    return from_plain_dict(StageConfig, d, f"stages[{i + 1}]")


def _set_dotted(d: dict, key: str, value) -> None:
    """``d[a][b]... = value`` for ``key = "a.b..."``; a list (the stages) is indexed 1-based like the
    curriculum (``stages.3.max_iters``). ValueError for an index out of range or a path into a number."""
    parts = key.split(".")
    node, where = d, []
    for p in parts[:-1] + [None]:
        last = p is None
        p = parts[-1] if last else p
        if isinstance(node, list):
            if not p.isdigit() or not 1 <= int(p) <= len(node):
                raise ValueError(
                    f"setting {key!r}: {'.'.join(where)} is indexed by a stage number from 1 to {len(node)}; got {p!r}"
                )
            p = int(p) - 1
        elif not isinstance(node, dict):
            raise ValueError(f"setting {key!r}: {'.'.join(where)} is a single value, it has no {p!r}")
        if last:
            node[p] = value
        else:
            node = node.setdefault(p, {}) if isinstance(node, dict) else node[p]
            where.append(str(parts[len(where)]))


def _override_keys(overrides, prefix: str) -> list:
    """The keys of ``key=value`` overrides that start with ``prefix``."""
    return [item.split("=", 1)[0] for item in overrides if isinstance(item, str) and item.startswith(prefix)]


def fixed_pid_start(plant, model: dict, gains_file=None) -> dict:
    """``kp_init``, ``ki_init``, ``kd_init`` that start the contextual controller as the class's best fixed PID
    (:func:`~ctxctrl.controllers.fixed_pid.fixed_pid`: its committed gains, else tuned now with a small budget), in
    the layer's units with the model's ``e_scale`` and ``u_scale`` (``kp e_scale / u_scale``, ``ki ts e_scale /
    u_scale``, ``kd e_scale / (ts u_scale)``; the other inputs start at zero): a start that tracks every member of
    the class as well as one fixed controller can, which training then improves (on the CSTR this start, untrained,
    beat the previous trained controller). ``gains_file``: a ``fixed_pid.json`` to read the gains from instead (a
    run folder's, :func:`~ctxctrl.controllers.fixed_pid.provide_gains`)."""

    pid = fixed_pid(plant, gains_file)
    e_scale = float(model.get("e_scale") or plant.controller.e_scale)
    u_scale = [float(x) for x in (model.get("u_scale") or plant.controller.u_scale)]
    ts = plant.ts
    scale = [e_scale / s for s in u_scale]
    return {
        "kp_init": [float(k) * c for k, c in zip(pid.kp, scale)],
        "ki_init": [float(k) * ts * c for k, c in zip(pid.ki, scale)],
        "kd_init": [float(k) / ts * c for k, c in zip(pid.kd, scale)],
    }


def load_config(
    path=None, overrides=(), budget_s: float | None = None, *, plant=None, gains_folder=None
) -> TrainConfig:
    """Config from a TOML or JSON file (optional) plus ``key=value`` overrides (dotted keys, JSON values).

    The defaults are those of the config's plant class: ``plant`` (a PlantClass: ``--plant`` resolved by the
    caller, winning over the file), else the file's or an override's ``plant`` (a name or file, resolved here: the
    config parsing is the edge), else the config format's default, :data:`ctxctrl.plants.DEFAULT`; with a wall-clock
    budget ``budget_s`` [s], :data:`BUDGET_RECIPE` over them, and the PID layer started as the class's best fixed
    PID (:func:`fixed_pid_start`) unless a gain is given (the file and the overrides still win). ``gains_folder``
    (the run folder): for a class without committed fixed-PID gains, that start's gains are read from its
    ``fixed_pid.json``, tuned into it first where it has none (:func:`~ctxctrl.controllers.fixed_pid.provide_gains`),
    so a run tunes them once: its torchrun ranks and every resume read them (without it: tuned in this process).
    ``plant`` None: the class the file or an override names (the config format's default where none does).
    """
    d = {f.name: None for f in fields(TrainConfig)}  # the settings' names (the class's defaults come below)
    loaded = {}
    if path is not None:
        path = Path(path)
        loaded = read_config(path, "--config", holds="training settings")  # bounded: size, nesting, text
        unknown = sorted(set(loaded) - set(d))
        if unknown:
            raise ValueError(f"unknown training setting(s) {unknown} in {path}; allowed: {sorted(d)}")
    given = plant is not None
    if not given:  # the file's or an override's name: the config parsing is the edge, resolved once here
        name = loaded.get("plant", _plants.DEFAULT)  # a config file naming no class: the format's default
        for item in overrides:
            if isinstance(item, str) and item.startswith("plant="):
                name = item.split("=", 1)[1].strip().strip('"')
        plant = _plants.get(name)
    else:
        plant = _plants.require(plant, "load_config(plant=...)")
    d = TrainConfig(plant=plant.name).to_dict()  # the class's defaults (its model scales)
    if budget_s is not None:
        recipe = copy.deepcopy(BUDGET_RECIPE)
        d["model"].update(recipe.pop("model"))
        d.update(recipe, budget_s=budget_s)
        gains = set(loaded.get("model", {})) | {k.split(".", 1)[1] for k in _override_keys(overrides, "model.")}
        if not gains & {f"{g}_init" for g in GAINS}:  # the start: the class's best fixed PID
            file = None if gains_folder is None else provide_gains(plant, gains_folder)  # None: committed gains
            d["model"].update(fixed_pid_start(plant, d["model"], file))
    if path is not None:
        for k, v in loaded.items():
            if k == "model":
                if not isinstance(v, dict):
                    raise ValueError(f"model in {path} must be a table of model settings")
                d["model"].update(v)
            else:
                d[k] = v
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"override {item!r} must look like key=value (e.g. model.n_layer=4)")
        key, raw = item.split("=", 1)
        value = parse_value(raw, f"setting {key!r}")  # JSON, else the text; bounded (never a RecursionError)
        top = key.split(".")[0]
        if top not in d:
            raise ValueError(f"unknown training setting {key!r}; allowed: {sorted(d)}")
        if top == "model" and key == "model":
            raise ValueError("setting 'model' is a table: set one of its entries, e.g. model.n_layer=4")
        if top == "model" and key.count(".") == 1 and key.split(".")[1] not in d["model"]:
            raise ValueError(f"unknown model setting {key!r}; allowed: {sorted('model.' + k for k in d['model'])}")
        _set_dotted(d, key, value)
    if given:  # the class the caller resolved (--plant) wins over the file's and the overrides'
        d["plant"] = plant.name
    for name in ("seed", "val_seed"):  # its range, before torch ("Overflow when unpacking long long") sees it
        check_seed(name, d.get(name))
    return TrainConfig.from_dict(d)


class TrainingDiverged(RuntimeError):
    """Non-finite losses or gradients persisted after every rollback; a checkpoint written before is intact."""


# --------------------------------------------------------------------------------------------- rollout


class ClosedLoopRollout(nn.Module):
    """Algorithm 1 as a module: closed loop of the controller and a batch of plants of its class, differentiable.

    ``forward(theta, r (B, N), x0 (B, n_x), u_init (B, n_u)) -> (y (B, N), u (B, N, n_u))``: closed-loop
    outputs and applied inputs. ``theta`` is ``(B, n_c)``, or ``(B, N, n_c)`` constants of each sample (a
    disturbed plant). Each sample is the deployed controller's step followed by
    :func:`~ctxctrl.sim.simulate.loop_step`, exactly as in :func:`~ctxctrl.sim.simulate.closed_loop`. A module so
    that ``DistributedDataParallel`` can wrap it.
    """

    def __init__(self, model: ContextualControllerModel, substeps: int = 1, compile: bool = False):
        super().__init__()
        self.model = model
        self.plant = model.config.plant_class
        self.substeps = substeps
        # compile: the same loop step and attention kernels, fused by inductor (falls back to eager)
        self.kernels = (compiled_kernels() if compile else None) or EAGER_KERNELS
        self.loop_step = loop_step if self.kernels is EAGER_KERNELS else torch.compile(loop_step, dynamic=False)

    def forward(self, theta, r, x0, u_init, w=None, v=None):
        """Optional noise: ``w (B, N, n_x)`` added to the state after each sample, ``v (B, N)`` to the measured y.

        The controller sees ``y + v``; the returned output is the true one (the loss measures the plant).
        """
        n = r.shape[1]
        slots = max(n, self.model.config.n_ctx)  # a slot per sample
        state = self.model.start(u_init, slots=slots, kernels=self.kernels)
        x, u_prev, ys, us = x0, u_init, [], []
        out, observe = self.plant.output_index, bool(self.model.config.observe)
        for k in range(n):
            y = x[:, out]
            ys.append(y)
            y_meas = y if v is None else y + v[:, k]
            u = self.model.step(r[:, k] - y_meas, u_prev, state, y_meas[:, None] if observe else None)
            u_prev, x, _ = self.loop_step(
                self.plant, x, u, constants_at(theta, k), None if w is None else w[:, k], self.substeps
            )
            us.append(u_prev)
        return torch.stack(ys, dim=1), torch.stack(us, dim=1)


@dataclass
class Episodes:
    """A batch of training or validation episodes as tensors."""

    theta: torch.Tensor  # (B, n_c), or (B, N, n_c) constants of each sample when disturbed
    r: torch.Tensor  # (B, N) output unit
    x0: torch.Tensor  # (B, n_x)
    u_init: torch.Tensor  # (B, n_u)
    y_d: torch.Tensor  # (B, N) output unit
    w: torch.Tensor | None = None  # (B, N, n_x) process noise, or None
    v: torch.Tensor | None = None  # (B, N) measurement noise, or None
    weight: torch.Tensor | None = None  # (B,) loss weight of each episode, or None (all alike)


def draw_episodes(config: TrainConfig, stage: int, n: int, seed_words, device="cpu") -> Episodes:
    """``n`` episodes of a curriculum stage, a pure function of ``(config.seed, seed_words)``.

    From ``config.noise_from_stage`` on, a ``noise_fraction`` share of the episodes gets process and
    measurement noise whose variances are drawn per episode, independently, uniform in
    ``[0, max_process_var]`` and ``[0, max_measurement_var]``, or (``max_noise_level``) as ``U[0, max_noise_level]``
    times the class's noise (the controller must read the noise level from its context); from
    ``config.disturbance_from_stage`` on, a ``disturbance_fraction`` share gets one unmeasured step in one of the
    class's disturbance constants of up to ``±disturbance_max_change``, and a ``regulation_fraction`` share holds
    one set-point (the first level of its reference) and takes one such step in its first third.
    """
    plant = config.plant_class
    length = config.episode_length_of(stage)
    ss = np.random.SeedSequence([config.seed, *seed_words])
    s_plant, s_ref, s_ic, s_noise, s_dist = (int(s.generate_state(1)[0]) for s in ss.spawn(5))
    plants = plant.nominal_plant(n) if stage == 1 else plant.sample_plants(n, config.perturbation, seed=s_plant)
    if stage <= 2:  # the one fixed reference of stages 1-2
        fixed = np.random.SeedSequence([config.seed, 99])
        r = np.repeat(random_step_references(1, length, seed=int(fixed.generate_state(1)[0]), plant=plant), n, 0)
    else:
        r = random_step_references(n, length, seed=s_ref, plant=plant)
    ic = plant.sample_initial_conditions(n, seed=s_ic) if stage == 4 else plant.initial_conditions(n)
    t = lambda a: torch.tensor(np.asarray(a), dtype=torch.float32, device=device)  # noqa: E731
    theta = plants.theta
    if stage >= config.disturbance_from_stage and config.disturbance_fraction > 0:
        theta = random_feed_disturbances(
            theta,
            length,
            np.random.default_rng(s_dist),
            config.disturbance_fraction,
            config.disturbance_max_change,
            plant=plant,
        )
    weight, held = None, np.zeros(n, dtype=bool)
    if stage >= config.disturbance_from_stage and config.regulation_fraction > 0:
        r, theta, held = _regulation_episodes(config, plant, r, theta, ss.spawn(1)[0])
        if config.regulation_weight != 1.0:
            weight = t(np.where(held, config.regulation_weight, 1.0))
    y_d = plant.reference_model.simulate(r, ic.x0[:, plant.output_index])  # of the final references
    w = v = None
    noisy_stage = stage >= config.noise_from_stage and config.noise_fraction > 0
    if noisy_stage and (config.max_process_var > 0 or config.max_measurement_var > 0 or config.max_noise_level > 0):
        rng = np.random.default_rng(s_noise)
        noisy = rng.random(n) < config.noise_fraction
        if not config.regulation_noise:
            noisy &= ~held
        if config.max_noise_level > 0:  # one level per episode, the class's noise shape
            level = rng.uniform(0, config.max_noise_level, n) * noisy
            sd_w = np.sqrt(level[:, None] * plant.noise.process_sd(plant.n_states)[None] ** 2)  # (n, n_x)
            sd_v = np.sqrt(level * plant.noise.measurement_var)
        else:
            sd_w = np.sqrt(rng.uniform(0, config.max_process_var, n) * noisy)[:, None]  # (n, 1) per-episode level
            sd_v = np.sqrt(rng.uniform(0, config.max_measurement_var, n) * noisy)
        w = t(rng.standard_normal((n, length, plant.n_states)) * sd_w[:, None, :])
        v = t(rng.standard_normal((n, length)) * sd_v[:, None])
    return Episodes(t(theta), t(r), t(ic.x0), t(ic.u_prev), t(y_d), w, v, weight)


def _regulation_episodes(config: TrainConfig, plant, r: np.ndarray, theta: np.ndarray, seed) -> tuple:
    """``(r, theta, held)`` with a ``regulation_fraction`` share of the episodes (``held (B,)``) holding their first
    set-point and taking one disturbance step at a sample in ``[10, length / 3]`` (their constants ``(B, N, n_c)``)."""
    rng = np.random.default_rng(seed)
    n, length = r.shape
    held = rng.random(n) < config.regulation_fraction
    r = r.copy()
    r[held] = r[held, :1]
    theta = np.asarray(theta, dtype=float)
    if theta.ndim == 2:
        theta = np.repeat(theta[:, None], length, axis=1)
    if held.any():
        theta[held] = random_feed_disturbances(
            theta[held, 0],
            length,
            rng,
            1.0,
            config.disturbance_max_change,
            last_sample=max(11, length // 3),
            plant=plant,
        )
    return r, theta, held


def episode_loss(config: TrainConfig, y: torch.Tensor, u: torch.Tensor, ep: Episodes) -> torch.Tensor:
    """Mean squared matching error in units of the class's ``e_scale`` (so that every weight below means the same on
    every class, and Adam's gradients are of order one whatever the output's unit), plus ``abs_error_weight`` times the
    mean absolute one (both means over the episodes weighted by ``ep.weight`` when given), plus ``move_penalty`` times
    the mean squared input move (the first move taken from ``u_{-1}``), plus ``headroom_penalty`` times the mean
    squared excursion of the inputs outside the band that keeps ``headroom`` of their range free at both ends; moves
    and excursions in units of ``u_scale``."""

    def mean(x):  # (B, N) -> (), each episode weighted by ep.weight
        return torch.mean(x) if ep.weight is None else torch.sum(x.mean(dim=1) * ep.weight) / torch.sum(ep.weight)

    error = (ep.y_d - y) / config.model.e_scale  # (B, N) in units of e_scale: one weight means one thing per class
    loss = mean(error**2)
    if config.abs_error_weight > 0:
        loss = loss + config.abs_error_weight * mean(torch.abs(error))
    scale = torch.as_tensor(config.model.u_scale, dtype=u.dtype, device=u.device)
    if config.move_penalty > 0:
        moves = torch.diff(torch.cat((ep.u_init[:, None], u), dim=1), dim=1) / scale
        loss = loss + config.move_penalty * torch.mean(moves**2)
    if config.headroom_penalty > 0:
        low, high = (
            torch.as_tensor(b, dtype=u.dtype, device=u.device)
            for b in headroom_band(config.headroom, config.plant_class)
        )
        excursion = (torch.relu(u - high) + torch.relu(low - u)) / scale
        loss = loss + config.headroom_penalty * torch.mean(excursion**2)
    return loss


def headroom_band(headroom: float, plant) -> tuple[np.ndarray, np.ndarray]:
    """The inputs' band ``(low, high)`` of the PlantClass ``plant`` that keeps a ``headroom`` share of their range
    free at both ends (0.25: the middle half)."""
    plant = _plants.require(plant, "headroom_band")
    span = plant.input_high - plant.input_low
    return plant.input_low + headroom * span, plant.input_high - headroom * span


def learning_rate(config: TrainConfig, stage_iter: int) -> float:
    """Linear warm-up, then cosine annealing with warm restarts (SGDR), restarted at every stage."""
    if stage_iter < config.warmup_iters:
        return config.lr * (stage_iter + 1) / config.warmup_iters
    t, period = stage_iter - config.warmup_iters, config.restart_iters
    while t >= period:
        t -= period
        period *= config.restart_mult
    floor = config.lr * config.min_lr_ratio
    return floor + 0.5 * (config.lr - floor) * (1 + math.cos(math.pi * t / period))


def m_rmse(y: torch.Tensor, y_d: torch.Tensor) -> torch.Tensor:
    """(B,) matching RMSE (output unit)."""
    return torch.sqrt(torch.mean((y_d - y) ** 2, dim=1))


# --------------------------------------------------------------------------------------------- logs


# --------------------------------------------------------------------------------------------- trainer


def check_run_folder(out, force: bool = False) -> None:
    """Refuse to train into a folder this trainer did not create.

    A folder with a ``ckpt.pt`` is resumed. A new or empty folder is trained into. A folder holding other
    run files (``controller.pt``, ``log.jsonl``, ``stages.json``, ``config.json``) but no ``ckpt.pt`` (a
    shipped controller, a run whose checkpoint was deleted) is refused unless ``force``, which trains from
    scratch, first moving them aside (:func:`set_aside`). The shipped checkpoints folder (and anything
    inside it, by real path, whatever ``CTXCTRL_CHECKPOINTS`` says) and a link are refused always.
    A run to resume whose files are links or not regular files is refused before anything is written
    (:func:`~ctxctrl.training.run_folder.check_run_files`).

    Raises
    ------
    ValueError
        Naming the folder, what is in it and what to do instead.
    """
    out = Path(out)
    try:
        check_target(out, folder=True)  # the shipped checkpoints (by real path, whatever the environment)
    except ValueError as exc:
        raise ValueError(
            f"{exc}; training never writes there: train into runs/<name> and start from it with --init"
        ) from None
    if not out.is_dir():
        return
    if (out / CKPT_NAME).exists():
        if not force:  # a resume rewrites the log, config and checkpoint in place: each checked before the first
            check_run_files(out)
        return
    found = [name for name in RUN_MARKERS if name != CKPT_NAME and (out / name).exists()]
    if found and not force and not stopped_before_first_checkpoint(out):
        raise ValueError(
            f"{out} holds {', '.join(found)} but no {CKPT_NAME}: it is not a run this trainer can "
            f"resume; training there would replace them. Pick a new --out, start from its "
            f"controller with --init {out / CONTROLLER_NAME}, or pass --force to train from scratch "
            "and overwrite"
        )


#: Settings a resumed run may change without ``allow_changes`` (they do not change what is computed).
RESUMABLE_CHANGES = ("threads",)


def _flat(d, prefix: str = "") -> dict:
    """A nested config dict as ``{"a.b": value}``; lists (the stages) indexed from 1 like ``--set``."""
    items = d.items() if isinstance(d, dict) else ((str(i + 1), v) for i, v in enumerate(d))
    out = {}
    for k, v in items:
        if isinstance(v, (dict, list)) and v and not all(isinstance(x, (int, float, str)) for x in v):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def changed_settings(saved: dict, new: dict) -> dict:
    """``{dotted key: [saved value, new value]}`` for every setting where two config dicts differ."""
    a, b = _flat(saved), _flat(new)
    return {k: [a.get(k), b.get(k)] for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)}


def stopped_before_first_checkpoint(out) -> bool:
    """Whether ``out`` holds only the start of a run of this trainer that stopped before its first checkpoint
    (killed during start-up or its first iterations): a ``config.json`` and a ``log.jsonl`` whose events
    (if any line of it is whole) start with the run's start and include no checkpoint. Nothing of such a run is
    worth keeping: training there starts it again (its files moved aside first)."""
    out = Path(out)
    present = {name for name in RUN_MARKERS if os.path.lexists(out / name)}
    if not present or not present <= {CONFIG_NAME, LOG_NAME} or LOG_NAME not in present:
        return False
    try:
        events = read_log(out / LOG_NAME)
    except (OSError, ValueError):
        return False
    return (not events or events[0].get("event") == "start") and not any(
        e.get("event") in ("checkpoint", STAGE_END, "done") for e in events
    )


def set_aside(out: Path) -> Path | None:
    """Move a folder's run files (:data:`RUN_MARKERS`) into ``out/replaced-<UTC time>/`` as one unit: they
    are gathered in a hidden staging folder that is renamed once complete (a kill meanwhile leaves every
    file in ``out`` or in that staging folder, none lost). Returns the new folder, None if nothing moved."""
    found = [name for name in RUN_MARKERS if os.path.lexists(out / name)]
    if not found:
        return None
    import tempfile

    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    staging = Path(tempfile.mkdtemp(prefix=f".replaced-{stamp}-", dir=out))
    for name in found:
        os.rename(out / name, staging / name)
    target = out / f"replaced-{stamp}"
    n = 1
    while os.path.lexists(target):
        n += 1
        target = out / f"replaced-{stamp}-{n}"
    os.rename(staging, target)
    fsync_dir(out)
    return target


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
        self.rank, self.world = _dist_rank_world()
        self.device = torch.device("cuda", _local_rank()) if config.device == "cuda" else torch.device("cpu")
        if config.threads:
            torch.set_num_threads(config.threads)
        self.is_main = self.rank == 0
        if self.is_main:
            import tempfile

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
                loss, lr, grad_norm, dt = step
                self._report_iteration(bar, stage, batch, loss, lr, grad_norm, dt)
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
        """One optimiser step on fresh episodes: ``(loss, lr, grad norm, wall time [s])``, or None when the loss
        or gradient was not finite (rolled back to ``good``, the last good weights and optimiser state)."""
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
        self.opt.step()
        state.rollbacks = 0
        dt = time.perf_counter() - t0
        state.iter += 1
        state.weights_iter = state.iter
        state.stage_iter += 1
        state.stage_wall_s += dt
        state.wall_s += dt
        return loss, lr, grad_norm, dt

    def _report_iteration(self, bar, stage: int, batch: int, loss: float, lr: float, grad_norm: float, dt: float):
        """Log one iteration (main rank) and advance the progress bar, if any."""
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
            )
        if bar is not None:  # one line per iteration: the figures first, then the step that shows them
            left = {} if not cfg.budget_s else {"left": f"{max(cfg.budget_s - state.wall_s, 0) / 60:.1f} min"}
            bar.set_postfix(loss=f"{loss:.4f}", val=_fmt(state.best_val), s_per_iter=f"{dt:.2f}", **left, refresh=False)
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
        state.first_val, state.stale_vals = None, 0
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


def _fmt(v):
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


def _dist_rank_world() -> tuple[int, int]:
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def _local_rank() -> int:
    return int(os.environ.get("LOCAL_RANK", 0))


# --------------------------------------------------------------------------------------------- CLI


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--out",
        required=True,
        help="run folder. New or empty: a run starts there. Holding a ckpt.pt: that run is resumed "
        "exactly where it stopped, with the same settings and --stages (a finished run reports "
        "done). Holding run files but no ckpt.pt (e.g. a controller.pt): refused unless --force. "
        "checkpoints/ is never written",
    )
    p.add_argument(
        "--force",
        action="store_true",
        help="train from scratch into a folder that holds run files (with or without a ckpt.pt): "
        "they are first moved, as one unit, into <out>/replaced-<UTC time>/ (said on stderr)",
    )
    p.add_argument(
        "--resume-with-changes",
        action="store_true",
        help="resume a run although settings differ from its own (the changes are recorded in the "
        "log's resume event); without it such a resume is refused, naming the settings",
    )
    p.add_argument("--config", help="TOML or JSON file of training settings (see TrainConfig)")
    p.add_argument(
        "--plant",
        help="plant class to train on (`ctxctrl plants` lists them; default the config's, else `plants.DEFAULT`)",
    )
    p.add_argument("--stages", help="comma-separated curriculum stages to train, e.g. 3 or 1,2,3,4")
    p.add_argument("--max-iters", type=int, help="iteration budget of every selected stage")
    p.add_argument("--batch-size", type=int, help="episodes per iteration (and rank)")
    p.add_argument("--init", help="start from this controller or training checkpoint's weights")
    p.add_argument("--device", choices=["cpu", "cuda"], help="where to train (default: config's, cpu)")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a setting, e.g. model.n_layer=4 or stages.3.tolerance=0.1 (repeatable)",
    )
    p.add_argument(
        "--budget",
        help="wall-clock budget of the run, e.g. 60min, 1.5h, 900s (a bare number: minutes): the stages share it "
        "(stage_shares), each ending when its share is spent, its tolerance met or 5 validations bring no new best; "
        "the budget recipe's settings (train.BUDGET_RECIPE) under the config's and --set's",
    )
    p.add_argument(
        "--ranks",
        type=int,
        help="training processes (torchrun ranks, one thread each; default 1, with --budget one per core up to 2)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def parse_budget(text) -> float:
    """Seconds of a budget written as ``60min``, ``1.5h``, ``900s`` or a bare number of minutes; ValueError naming
    ``--budget`` and the forms allowed otherwise."""
    units = {"s": 1.0, "sec": 1.0, "m": 60.0, "min": 60.0, "h": 3600.0, "": 60.0}
    raw = str(text).strip().lower()
    number = raw.rstrip("abcdefghijklmnopqrstuvwxyz").strip()
    unit = raw[len(number) :].strip() if number else raw
    try:
        value = float(number)
    except ValueError:
        value = math.nan
    if unit not in units or not math.isfinite(value) or value <= 0:
        raise ValueError(f"--budget must be a positive duration such as 60min, 1.5h or 900s; got {text!r}")
    return check_number("--budget (seconds)", value * units[unit], 0.0, MAX_BUDGET_S, low_open=True)


def train_argv(args) -> list[str]:
    """The ``ctxctrl train`` command line (from ``train`` on) that gives the parsed ``args`` again: each option of
    :func:`configure_parser` whose value is not its default, flags as flags, ``--set`` once per item."""
    parser = argparse.ArgumentParser(add_help=False)
    configure_parser(parser)
    argv = ["train"]
    for action in parser._actions:
        option, value = action.option_strings[-1], getattr(args, action.dest, action.default)
        if value is None or value == action.default:
            continue
        if action.nargs == 0:  # a flag (store_true)
            argv.append(option)
        elif isinstance(value, list):  # --set, once per item
            for item in value:
                argv += [option, str(item)]
        else:
            argv += [option, str(value)]
    return argv


def _relaunch_ranks(args, ranks: int) -> int | None:
    """Run the ``ctxctrl train`` command of the parsed ``args`` (:func:`train_argv`) again under torchrun with
    ``ranks`` processes, and its exit status; None where it is not to be (already a rank, or one rank asked)."""
    import subprocess

    if ranks <= 1 or "WORLD_SIZE" in os.environ:
        return None
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={ranks}"]
    command += ["-m", "ctxctrl", *train_argv(args)]
    print(f"ctxctrl train: {ranks} ranks (torchrun), one thread each", file=sys.stderr, flush=True)
    return subprocess.run(command, env={**os.environ, "OMP_NUM_THREADS": "1"}).returncode


def run(args) -> int:
    budget_s = None if getattr(args, "budget", None) is None else parse_budget(args.budget)
    ranks = getattr(args, "ranks", None)
    if ranks is not None:
        check_int("--ranks (training processes)", ranks, 1, MAX_SIZE["workers"])
    elif budget_s is not None:
        ranks = min(2, os.cpu_count() or 1)
    overrides = list(args.set)
    plant = _plants.get(args.plant) if getattr(args, "plant", None) else None  # the edge: --plant, once
    if args.stages is not None:  # "" is refused by TrainConfig, not read as "all stages"
        overrides.append(f"run_stages={json.dumps(args.stages)}")  # TrainConfig parses and checks "1,2"
    if args.batch_size is not None:
        overrides.append(f"batch_size={args.batch_size}")
    if args.device:
        overrides.append(f"device={json.dumps(args.device)}")
    check_run_folder(args.out, force=args.force)  # before the fixed-PID gains of the budget's start are written there
    # the config checked, and a class's on-demand fixed-PID gains tuned, once, before the ranks start: they and a
    # resume read the gains from the run folder
    config = load_config(args.config, overrides, budget_s=budget_s, plant=plant, gains_folder=args.out)
    code = _relaunch_ranks(args, ranks or 1)
    if code is not None:
        return code
    if budget_s is not None and os.environ.get("RANK", "0") == "0":  # rank 0 alone (before the process group)
        plan = ", ".join(f"stage {s} ends by {config.deadline_s(s) / 60:.1f} min" for s in config.run_stages)
        print(f"ctxctrl train: budget {budget_s / 60:.1f} min: {plan}", file=sys.stderr, flush=True)
    if args.max_iters is not None:
        check_int("--max-iters", args.max_iters, 1, BUDGET_MAX_ITERS)
        for s in config.run_stages:
            config.stages[s - 1].max_iters = args.max_iters
    distributed = int(os.environ.get("WORLD_SIZE", "1")) > 1
    if distributed:
        import torch.distributed as dist

        dist.init_process_group(backend="nccl" if config.device == "cuda" else "gloo")
    if config.device == "cuda":
        if not torch.cuda.is_available():
            raise ValueError("device 'cuda' requested but no CUDA device is available; use --device cpu")
        torch.cuda.set_device(_local_rank())

    rank, _ = _dist_rank_world()
    check_run_folder(args.out, force=args.force)  # before the lock file appears beside it
    try:
        # one training at a time per runs folder (rank 0 holds the lock for the whole distributed run)
        with training_lock(args.out) if rank == 0 else contextlib.nullcontext():
            trainer = Trainer(
                config,
                args.out,
                init=args.init,
                force=args.force,
                allow_changes=getattr(args, "resume_with_changes", False),
                progress=not args.quiet and not os.environ.get("CTXCTRL_QUIET"),
            )
            for sig in (signal.SIGTERM, signal.SIGINT):  # Ctrl-C saves and stops like a stop request
                signal.signal(sig, trainer.request_stop)
            state = trainer.train()
    except TrainingBusyError as exc:
        print(f"ctxctrl train: refused: {exc}", file=sys.stderr)
        return 3
    except TrainingDiverged as exc:
        print(f"ctxctrl train: {exc}", file=sys.stderr)
        return 1
    finally:
        if distributed:
            import torch.distributed as dist

            dist.destroy_process_group()
    if trainer.is_main:
        for rec in state.stages:
            print(
                f"stage {rec['stage']}: {rec['iters']} iterations, {rec['wall_s'] / 60:.1f} min, "
                f"validation M-RMSE {_fmt(rec['val_m_rmse'])} {config.plant_class.output.unit} ({rec['reason']})"
            )
        controller = Path(args.out) / CONTROLLER_NAME
        print(
            f"{'stopped' if not state.done else 'done'} at iteration {state.iter}; "
            + (f"controller: {controller}" if controller.is_file() else "no controller saved")
        )
    return 0
