"""A training run's settings: :class:`TrainConfig` (every setting, checked once when it is made), the curriculum's
stages (:class:`StageConfig`, :data:`STAGE_NAMES`), the wall-clock budget's recipe (:data:`BUDGET_RECIPE`) and its
shares of the stages, and :func:`load_config` (a TOML or JSON file plus ``key=value`` overrides).

The trainer that runs a config is :mod:`ctxctrl.training.train`; what one iteration computes is
:mod:`ctxctrl.training.rollout`.
"""

from __future__ import annotations

import copy
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

from ..core.safe_io import parse_value, read_config
from ..model.transformer import ControllerConfig
from .. import plants as _plants
from ..core.validation import (
    MAX_NOISE_VAR,
    MAX_SIZE,
    check_int,
    check_number,
    check_rollout_memory,
    check_seed,
    from_plain_dict,
)
from ..controllers.fixed_pid import fixed_pid, provide_gains

__all__ = [
    "STAGE_NAMES",
    "GAINS",
    "GRAD_HISTORY",
    "MIN_GRAD_HISTORY",
    "MAX_SKIPS_IN_ROW",
    "RELATIVE_WEIGHT_CAP",
    "BUDGET_SHARES",
    "MAX_BUDGET_S",
    "BUDGET_MAX_ITERS",
    "BUDGET_RECIPE",
    "StageConfig",
    "TrainConfig",
    "fixed_pid_start",
    "load_config",
    "changed_settings",
]

STAGE_NAMES = {
    1: "fixed plant, reference and initial condition",
    2: "random plants",
    3: "random plants and references",
    4: "random plants, references and initial conditions",
}


#: the PID layer's gains, by their parameter names
GAINS = ("kp", "ki", "kd")
#: accepted gradient norms (of the stage) whose median max_grad_ratio is relative to, and how many it needs at least
GRAD_HISTORY, MIN_GRAD_HISTORY = 50, 10
#: skipped updates in a row after which a gradient norm is the norm's new level (taken; the median restarts from it)
MAX_SKIPS_IN_ROW = 5
#: with relative_loss: the largest weight an episode gets over the batch's mean (an episode the loop already matches
#: almost exactly must not take the whole step)
RELATIVE_WEIGHT_CAP = 20.0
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
#: serves every regime; the rollout compiled (falls back to eager where it cannot be); an update whose gradient norm is
#: above 20 x the stage's median skipped (a rollout through a runaway, as the CSTR's Arrhenius term gave, steers
#: the step by its exploding term). Stages 2-4 lose the class's absolute tolerances (multiples of e_scale, which a
#: good start can meet at once: a run of docs/examples/bioreactor.py ended on them after 13 of its 60 minutes): under a
#: budget a stage ends on its share of the clock or on its patience (:func:`load_config`).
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
    "max_grad_ratio": 20.0,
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
    max_grad_ratio: float = 0.0  #: skip the update of an iteration whose gradient norm (before clipping) is above
    #: this many times the median of the stage's last GRAD_HISTORY accepted ones (0: never skip; after
    #: MAX_SKIPS_IN_ROW skips in a row the norm is taken as its new level). A rollout through a runaway (the CSTR's
    #: Arrhenius term) can give norms of 1e9-1e16: clipping bounds such a step, but its direction is the exploding
    #: term's; skipped, the batch is spent and the weights stay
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
    relative_loss: bool = False  #: weigh each episode's squared matching error by the batch's mean over its own
    #: (held constant; at most RELATIVE_WEIGHT_CAP): the loss's value is unchanged where none is capped, and its
    #: gradient is the mean log error's, so every episode counts by its relative improvement, as the
    #: median-of-ratios targets do. Off, the episodes with the largest errors (the noisy ones, where a class's
    #: training mix has noise) make most of the gradient (measured in docs/contextual.md)
    later_steps_weight: float = 1.0  #: weight of the samples after an episode's first reference change against
    #: those of its first hold (1: every sample alike): the later holds are where the controller has seen the plant
    #: and in-context learning pays, while the first one starts from the class's common state, the same in every
    #: episode, and is learned first (a start-up)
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
        for name in ("compile", "validate_start", "regulation_noise", "keep_best", "relative_loss"):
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
        if self.max_grad_ratio != 0:
            check_number("max_grad_ratio (0: off, else > 1)", self.max_grad_ratio, 1.0, low_open=True)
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
        check_number("later_steps_weight (against the first hold's 1)", self.later_steps_weight, 0.0, low_open=True)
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
        for stage in d["stages"][1:]:  # stages 2-4 end on their deadline or patience, not at a multiple of e_scale
            stage["tolerance"] = 0.0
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
