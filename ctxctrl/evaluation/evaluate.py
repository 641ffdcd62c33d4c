"""The evaluation sections: the paper's protocol (and under the authors' noise reading), a noise-free comparison, a
robustness map, a noise sweep, a long run and disturbance rejection, as result objects; each registered in
:mod:`ctxctrl.evaluation.experiments` (bottom of this module).

Every section draws its plants, references and noise and hands them to the comparison engine
(:func:`ctxctrl.evaluation.comparison.compare`, where the fairness and the worker pool are described); the result
objects are :mod:`ctxctrl.evaluation.results` (re-exported here), the output folder's layout is
:mod:`ctxctrl.evaluation.folder`, and the ``ctxctrl evaluate`` command is :mod:`ctxctrl.apps.evaluate_cli`.

Library API (the dashboard and the CLI call the same functions)::

    from ctxctrl import plants
    from ctxctrl.evaluation import evaluate
    cls = plants.get(name)  # the class, resolved once (every function below takes the object)
    res = evaluate.paper_protocol(controllers=("pid", "nmpc-oracle-10"), plant=cls, seed=0, progress=cb)
    res.summary_frame(); res.boxplot_figure(); res.responses_figure(); res.band_figure(); res.save("out/")
    evaluate.noise_free_comparison(...)   # many held-out plants and random references, no noise
    evaluate.robustness_map(...)          # error vs perturbation level of the plant class -> RobustnessResult

Controllers are named by the kinds registered in :mod:`ctxctrl.controllers.registry`
(:func:`~ctxctrl.controllers.registry.make_controller`; ``registry.allowed_forms()``): ``"contextual"``, ``"pid"``,
``"nmpc-oracle-<N>"``, ``"nmpc-id-<N>"``, the baselines ``"pi-simc"``, ``"pid-fixed"``, ``"nmpc-robust-<N>"``, ...,
or given as those names parsed once (:func:`ctxctrl.controllers.registry.parse`, as ``ctxctrl evaluate`` does).
``ctxctrl evaluate`` and the Benchmark page dispatch through the registered sections, and each section's markdown
ends with its "best non-oracle" line.
"""

from __future__ import annotations

import functools
from typing import Sequence

import numpy as np

from . import experiments
from .comparison import ProgressCallback, compare, sub_seed
from .folder import SECTION_PREFIX
from .. import plants as _plants
from ..sim.disturbances import (
    DISTURBANCE_CHANGES,
    MAX_EPISODE_S,
    disturbance_scenarios,
)
from ..plants import MAX_PERTURBATION, PlantBatch
from ..sim.references import random_step_references
from ..controllers import registry
from .results import ComparisonResult, DisturbanceResult, LongRunResult, NoiseSweepResult, RobustnessResult
from ..sim.simulate import Noise
from ..core.validation import check_int, check_number

__all__ = [
    "CONTROLLER_NAMES",
    "ROBUSTNESS_LEVELS",
    "paper_protocol",
    "noise_free_comparison",
    "robustness_map",
    "check_levels",
    "ComparisonResult",
    "RobustnessResult",
    "SECTIONS",
    "NOISE_LEVELS",
    "DISTURBANCE_CHANGES",
    "check_noise_levels",
    "noise_sweep",
    "long_run_references",
    "long_run",
    "disturbance_scenarios",
    "disturbance_rejection",
    "NoiseSweepResult",
    "LongRunResult",
    "DisturbanceResult",
    "SECTION_CONTROLLERS",
]

ROBUSTNESS_LEVELS = (0.0, 0.05, 0.10, 0.15, 0.20, 0.25)  #: perturbation levels of the map (0.05 = ±5 %)

SECTIONS = tuple(SECTION_PREFIX)  #: ("paper", "noise-free", "robustness", "noise-sweep", "long-run", "disturbances")
# Controllers of each section when ``--controllers`` is not given: SECTION_CONTROLLERS, what every registered
# kind adds to it (ctxctrl.controllers.registry.section_controllers): the paper protocol shows the NMPCs with the EKF
# beside the true-state rows; the noise sweep compares output-feedback controllers (plus the true-state oracle as a
# bound); the disturbance section adds the offset-free NMPCs; every section the baselines.


def __getattr__(attr):  # read from the controller registry when asked (a kind may register after this import)
    if attr == "CONTROLLER_NAMES":  #: the standard controller set (registry.controller_names)
        return registry.controller_names()
    if attr == "SECTION_CONTROLLERS":  #: section -> its default controllers (registry.section_controllers)
        return {section: registry.section_controllers(section) for section in SECTIONS}
    raise AttributeError(f"module {__name__!r} has no attribute {attr!r}")


def _names(controllers) -> list:
    """The controllers' registry names, as given: a name, or a name parsed once
    (:class:`~ctxctrl.controllers.registry.ControllerSpec`), what a result's settings record."""
    return [c.name if isinstance(c, registry.ControllerSpec) else c for c in controllers]


# ------------------------------------------------------------------------------------------ experiments


def _perturbation_setting(plant, perturbation):
    """What a result's settings record of the plants' perturbation: one level, or the class's own."""
    return f"the {plant.name}'s own levels" if perturbation is None else perturbation


NOISE_READINGS = ("variance", "sd")  #: how the paper protocol reads the class's noise figures


def paper_protocol(
    controllers: Sequence[str] | None = None,
    *,
    plant,
    n_plants: int = 20,
    seed: int = 0,
    noise: Noise | None = None,
    reference=None,
    length: int = 100,
    noise_reading: str = "variance",
    **options,
) -> ComparisonResult:
    """The paper's test (Sec. 5.3) on a plant class: ``n_plants`` fresh plants of the class (its own
    perturbation levels), the class's process and measurement noise (default), ONE random step reference
    shared by all episodes, the class's initial condition.

    ``noise_reading`` (when ``noise`` is None): ``"variance"`` takes the class's noise figures as variances (the
    README's reading of the paper's N(0, 0.1)); ``"sd"`` as standard deviations (the authors' code: variance
    0.01 for `plants.DEFAULT`), i.e. the class's variances squared.

    ``reference`` overrides the drawn reference (``(length,)``). Other keyword arguments go to
    :func:`compare` (``workers``, ``progress``, ``contextual_path``, ``identification``, ``nmpc_options``).
    """
    controllers = registry.section_controllers("paper") if controllers is None else controllers
    plant = _plants.require(plant, "paper_protocol")
    check_int("n_plants", n_plants)
    check_int("length", length)
    plants = plant.sample_plants(n_plants, seed=sub_seed(seed, 1))
    ref = (
        random_step_references(1, length=length, seed=sub_seed(seed, 2), plant=plant)[0]
        if reference is None
        else plant.check_reference(reference)[0]
    )
    if noise_reading not in NOISE_READINGS:
        raise ValueError(f"noise_reading must be one of {NOISE_READINGS}; got {noise_reading!r}")
    if noise is None:
        pv, mv = plant.noise.process_var, plant.noise.measurement_var
        noise = (
            plant.noise
            if noise_reading == "variance"
            else Noise(tuple(v**2 for v in pv) if isinstance(pv, tuple) else pv**2, mv**2)
        )
    title = "paper protocol" + (" (noise figures read as standard deviations)" if noise_reading == "sd" else "")
    return compare(
        controllers,
        plants,
        ref,
        noise=noise,
        seed=seed,
        title=title,
        settings={
            "perturbation": _perturbation_setting(plant, None),
            "noise reading": noise_reading,
            "reference": "one random step reference, shared",
        },
        **options,
    )


def noise_free_comparison(
    controllers: Sequence[str] | None = None,
    *,
    plant,
    n_plants: int = 100,
    seed: int = 1,
    perturbation: float | None = None,
    length: int = 100,
    **options,
) -> ComparisonResult:
    """Noise-free comparison on ``n_plants`` held-out plants of a class, each with its own random step
    reference (``perturbation``: one level for every constant; default the class's own levels)."""
    controllers = registry.section_controllers("noise-free") if controllers is None else controllers
    plant = _plants.require(plant, "noise_free_comparison")
    check_int("n_plants", n_plants)
    check_int("length", length)
    plants = plant.sample_plants(n_plants, perturbation, seed=sub_seed(seed, 1))
    refs = random_step_references(n_plants, length=length, seed=sub_seed(seed, 2), plant=plant)
    return compare(
        controllers,
        plants,
        refs,
        noise=Noise(),
        seed=seed,
        title="noise-free comparison",
        settings={"perturbation": _perturbation_setting(plant, perturbation)},
        **options,
    )


def _check_sweep_levels(levels, what: str, meaning: str, high: float, show) -> tuple[float, ...]:
    """The levels of a sweep as a tuple of floats; ValueError naming ``what`` unless they are a non-empty
    sequence of distinct real numbers in [0, ``high``] (``meaning``: what one level is; ``show``: a level as
    the message shows it; a repeated level would merge table rows)."""
    try:
        values = tuple(levels)
    except TypeError:
        raise ValueError(f"{what} must be a sequence of {meaning}; got {levels!r}") from None
    if not values:
        raise ValueError(f"{what} must be a non-empty sequence of {meaning}; got {levels!r}")
    values = tuple(check_number(f"each of the {what} ({meaning})", v, 0, high) for v in values)
    repeated = sorted({v for v in values if values.count(v) > 1})
    if repeated:
        raise ValueError(f"{what} must be distinct; {[show(v) for v in repeated]} given more than once")
    return values


def check_levels(levels) -> tuple[float, ...]:
    """Perturbation levels of a robustness map as a tuple of floats; ValueError unless they are distinct
    real fractions in [0, ``MAX_PERTURBATION``] (0.2 = ±20 %)."""
    return _check_sweep_levels(
        levels, "levels", "perturbation fractions, 0.2 = ±20 %", MAX_PERTURBATION, lambda v: f"{v * 100:g} %"
    )


def robustness_map(
    controllers: Sequence[str] | None = None,
    *,
    plant,
    levels: Sequence[float] | None = None,
    n_plants: int = 50,
    seed: int = 2,
    length: int = 100,
    noise: Noise | None = None,
    progress: ProgressCallback | None = None,
    **options,
) -> RobustnessResult:
    """M-RMSE of each controller vs the perturbation level of the class's constants (noise-free by default).

    A level ``p`` scales every constant's own perturbation level so that the widest is ``p``: for a class
    with one level (:attr:`~ctxctrl.plants.PlantClass.perturbation` for every constant) each level draws
    ``nominal * (1 + U[-p, p])``; for a class with per-constant levels their proportions are kept. Default levels:
    :data:`ROBUSTNESS_LEVELS` × (the class's widest level / 0.05). The references are the same at every level
    (so only the plants change). Levels are distinct fractions in [0, ``MAX_PERTURBATION``] (0.2 = ±20 %).
    A plant class that redraws inadmissible members (:attr:`~ctxctrl.plants.PlantClass.admissible`) does so
    at every level.
    """
    controllers = registry.section_controllers("robustness") if controllers is None else controllers
    plant = _plants.require(plant, "robustness_map")
    check_int("n_plants", n_plants)
    widest = float(plant.perturbation_levels.max())
    if levels is None:
        levels = tuple(min(MAX_PERTURBATION, round(v * widest / 0.05, 6)) for v in ROBUSTNESS_LEVELS)
    levels = check_levels(levels)
    refs = random_step_references(n_plants, length=length, seed=sub_seed(seed, 2), plant=plant)
    results, notes = [], []
    for j, level in enumerate(levels):
        share = (
            {c.name: level * lv / widest for c, lv in zip(plant.constants, plant.perturbation_levels)}
            if widest > 0
            else {}
        )
        plants = plant.sample_plants(n_plants, 0.0, seed=sub_seed(seed, 1, j), levels=share)
        sub = (
            None
            if progress is None
            else (lambda f, msg, j=j, level=level: progress((j + f) / len(levels), f"±{level * 100:g} %: {msg}"))
        )
        res = compare(
            controllers,
            plants,
            refs,
            noise=noise,
            seed=sub_seed(seed, 3, j),
            title=f"robustness ±{level * 100:g} %",
            progress=sub,
            settings={"perturbation": level},
            **options,
        )
        results.append(res)
        notes.extend(n for n in res.notes if n not in notes)
    return RobustnessResult(
        levels=levels,
        results=tuple(results),
        settings={
            "levels": list(levels),
            "n_plants": n_plants,
            "seed": seed,
            "length": length,
            "controllers": _names(controllers),
        },
        notes=notes,
    )


#: Noise levels of the sweep, as multiples of the class's noise variances
#: (:attr:`~ctxctrl.plants.PlantClass.noise`).
NOISE_LEVELS = (0.0, 0.25, 0.5, 1.0, 1.5, 2.0)
MAX_NOISE_LEVEL = 10.0  #: largest noise multiple accepted (10 × the class's variances)


def check_noise_levels(levels) -> tuple[float, ...]:
    """Noise levels of a sweep as a tuple of floats; ValueError unless they are distinct real multiples of
    the class's noise variances in [0, ``MAX_NOISE_LEVEL``] (1.0 = the class's test noise)."""
    return _check_sweep_levels(
        levels,
        "noise levels",
        "multiples of the class's noise variances (1 = its test noise, `ctxctrl plants` shows it)",
        MAX_NOISE_LEVEL,
        lambda v: f"{v:g}",
    )


def noise_sweep(
    controllers: Sequence[str] | None = None,
    *,
    plant,
    levels: Sequence[float] = NOISE_LEVELS,
    n_plants: int = 20,
    seed: int = 3,
    length: int = 100,
    progress: ProgressCallback | None = None,
    **options,
) -> NoiseSweepResult:
    """M-RMSE of each controller vs the noise level: process and measurement variances ``level ×`` the
    class's, on the same ``n_plants`` plants of the class and per-plant references at every level (the
    noise seeds are the same too, so only the noise's size changes). NMPCs with an estimator (``-ekf``,
    ``-of``) get each level's variances (:func:`ctxctrl.controllers.registry.filter_variances`)."""
    controllers = registry.section_controllers("noise-sweep") if controllers is None else controllers
    plant = _plants.require(plant, "noise_sweep")
    check_int("n_plants", n_plants)
    check_int("length [samples]", length)
    levels = check_noise_levels(levels)
    plants = plant.sample_plants(n_plants, seed=sub_seed(seed, 1))
    refs = random_step_references(n_plants, length=length, seed=sub_seed(seed, 2), plant=plant)
    results, notes = [], []
    for j, level in enumerate(levels):
        noise = plant.noise.scaled(level)
        sub = (
            None
            if progress is None
            else (lambda f, msg, j=j, level=level: progress((j + f) / len(levels), f"noise ×{level:g}: {msg}"))
        )
        res = compare(
            controllers,
            plants,
            refs,
            noise=noise,
            seed=sub_seed(seed, 3),
            progress=sub,
            title=f"noise ×{level:g}",
            settings={"noise level [× class]": level, "perturbation": _perturbation_setting(plant, None)},
            **options,
        )
        results.append(res)
        notes.extend(n for n in res.notes if n not in notes)
    return NoiseSweepResult(
        levels=levels,
        results=tuple(results),
        settings={
            "plant": plant.name,
            "levels": list(levels),
            "n_plants": n_plants,
            "seed": seed,
            "length": length,
            "class variances": [plant.noise.process_var, plant.noise.measurement_var],
            "controllers": _names(controllers),
        },
        notes=notes,
    )


def long_run_references(
    n: int, *, length: int = 3600, step_s: int = 120, drift_start_s: int = 600, seed: int | None = None, plant
) -> tuple[np.ndarray, tuple[int, int]]:
    """References of the long run: a new level uniform in the class's set-point range every ``step_s``
    samples, with the last hold at the same level as the hold that ends at ``drift_start_s``, so the inputs
    at the two moments ``(drift_start_s - 1, length - 1)`` [samples] (both at the end of a hold) serve the
    same set-point. (``step_s``, ``drift_start_s`` and ``length`` count samples of
    :attr:`~ctxctrl.plants.PlantClass.ts`.)

    Returns ``(refs (n, length), (k_a, k_b) [samples])``.
    """
    plant = _plants.require(plant, "long_run_references")
    check_int("n", n)
    step_s = check_int("step_s (hold of each level) [s]", step_s)
    length = check_int("length [samples]", length, 2 * step_s, MAX_EPISODE_S)
    drift_start_s = check_int("drift_start_s [s]", drift_start_s, step_s)
    if drift_start_s % step_s or drift_start_s > length - step_s:
        raise ValueError(
            f"drift_start_s must be a multiple of step_s = {step_s} s and at most length - step_s = "
            f"{length - step_s} s (a later hold must follow it); got {drift_start_s}"
        )
    holds = -(-length // step_s)
    levels = np.random.default_rng(seed).uniform(*plant.setpoint_range, (n, holds))
    levels[:, -1] = levels[:, drift_start_s // step_s - 1]
    refs = np.repeat(levels, step_s, axis=1)[:, :length]
    return refs, (drift_start_s - 1, length - 1)


def long_run(
    controllers: Sequence[str] | None = None,
    *,
    plant,
    n_plants: int = 50,
    length: int = 3600,
    step_s: int = 120,
    block_s: int = 600,
    warmup_s: int = 60,
    drift_start_s: int = 600,
    perturbation: float | None = None,
    seed: int = 4,
    noise: Noise | None = None,
    **options,
) -> LongRunResult:
    """One long closed loop per plant (default 3600 samples, a new random step every 120, 50 plants of the
    class, noise-free): M-RMSE per ``block_s`` block, saturated share, the largest inputs after ``warmup_s``,
    the input drift between two moments at the same set-point (:func:`long_run_references`), divergences.
    Times count samples."""
    controllers = registry.section_controllers("long-run") if controllers is None else controllers
    plant = _plants.require(plant, "long_run")
    check_int("n_plants", n_plants)
    block_s = check_int("block_s [s]", block_s)
    warmup_s = check_int("warmup_s [s]", warmup_s, 0)
    refs, moments = long_run_references(
        n_plants, length=length, step_s=step_s, drift_start_s=drift_start_s, seed=sub_seed(seed, 2), plant=plant
    )
    if warmup_s >= length or block_s > length:
        raise ValueError(f"warmup_s ({warmup_s} s) and block_s ({block_s} s) must be shorter than the run ({length} s)")
    plants = plant.sample_plants(n_plants, perturbation, seed=sub_seed(seed, 1))
    res = compare(
        controllers,
        plants,
        refs,
        noise=noise,
        seed=seed,
        title="long run",
        settings={"perturbation": _perturbation_setting(plant, perturbation)},
        **options,
    )
    settings = {
        "plant": plant.name,
        "n_plants": n_plants,
        "length": length,
        "step_s": step_s,
        "block_s": block_s,
        "warmup_s": warmup_s,
        "drift_s": list(moments),
        "perturbation": _perturbation_setting(plant, perturbation),
        "seed": seed,
        "controllers": _names(controllers),
    }
    return LongRunResult(comparison=res, settings=settings, notes=list(res.notes))


def disturbance_rejection(
    controllers: Sequence[str] | None = None,
    *,
    plant,
    n_plants: int = 5,
    length: int = 600,
    constants: Sequence[str] | None = None,
    changes: Sequence[float] = DISTURBANCE_CHANGES,
    perturbation: float | None = None,
    seed: int = 5,
    noise: Noise | None = None,
    band_pct: float | None = None,
    tail_s: int | None = None,
    **options,
) -> DisturbanceResult:
    """Disturbance rejection (see :func:`disturbance_scenarios`) on ``n_plants`` plants of a class,
    noise-free by default: every controller on the same episodes, metrics against the set-point after
    the disturbance (:class:`~ctxctrl.evaluation.results.DisturbanceResult`): settling to ±``band_pct`` (output unit;
    default a tenth of the class's ``e_scale``: 0.1 % for `plants.DEFAULT`), the steady offset as the mean error
    over the last ``tail_s`` samples (default 30, at most a third of the episode)."""
    controllers = registry.section_controllers("disturbances") if controllers is None else controllers
    cls = _plants.require(plant, "disturbance_rejection")
    rows, refs, schedules = disturbance_scenarios(
        n_plants, plant=cls, length=length, constants=constants, changes=changes, seed=sub_seed(seed, 2)
    )
    band_pct = 0.1 * cls.controller.e_scale if band_pct is None else band_pct
    band_pct = check_number(f"band_pct (settling band) [{cls.output.unit}]", band_pct, 0, low_open=True)
    tail_s = min(30, length // 3) if tail_s is None else check_int("tail_s (window of the steady offset) [s]", tail_s)
    if tail_s > length // 3:
        raise ValueError(f"tail_s must be at most a third of the episode ({length // 3} s); got {tail_s}")
    base = cls.sample_plants(n_plants, perturbation, seed=sub_seed(seed, 1))
    index = np.array([r["plant"] for r in rows])
    plants = PlantBatch(base.theta[index], cls)
    res = compare(
        controllers,
        plants,
        refs,
        noise=noise,
        seed=seed,
        title="disturbance rejection",
        settings={"perturbation": _perturbation_setting(cls, perturbation)},
        disturbances=schedules,
        **options,
    )
    settings = {
        "plant": cls.name,
        "n_plants": n_plants,
        "length": length,
        "constants": list(cls.disturbances if constants is None else constants),
        "changes": list(changes),
        "perturbation": _perturbation_setting(cls, perturbation),
        "seed": seed,
        "band_pct": float(band_pct),
        "tail_s": tail_s,
        "controllers": _names(controllers),
    }
    return DisturbanceResult(comparison=res, scenarios=rows, settings=settings, notes=list(res.notes))


# ------------------------------------------------------------------------------------------ the sections


def _comparison_headline(res):
    if not res.trajectories:
        return []
    col = f"M-RMSE median [{res.unit}]"
    frame = res.summary_frame()
    return [(col, dict(zip(frame["controller"], frame[col])))]


def _sweep_headline(res):
    table = res.summary_frame("median")
    col = res.level_column
    return [
        (f"{res._metric} median at {col} {row[col]:g}", {c: float(row[c]) for c in table.columns if c != col})
        for _, row in table.iterrows()
    ]


def _long_run_headline(res):
    frame = res.summary_frame()
    unit = f" [{res.comparison.unit}]"
    last = [c for c in frame.columns if c.startswith("M-RMSE ") and c.endswith(f"median{unit}")][-1]
    return [(last, dict(zip(frame["controller"], frame[last])))]


def _disturbance_headline(res):
    frame = res.summary_frame()
    col = f"IAE median [{res.comparison.unit}·s]"
    return [(col, dict(zip(frame["controller"], frame[col])))] if len(frame) else []


def _no_length(common: dict) -> dict:
    return {k: v for k, v in common.items() if k != "length"}


_has_authors = lambda plant: (
    "authors contextual mean RMSE" in _plants.require(plant, "an experiment's applies").published
)  # noqa: E731
for _experiment in (
    experiments.Experiment(
        "paper",
        "the paper's test: the class's noise (read as variances), one shared reference",
        paper_protocol,
        ComparisonResult,
        lambda c, a, ch, common, progress: paper_protocol(
            c, n_plants=a.paper_plants, seed=a.seed, progress=progress, **common
        ),
        ComparisonResult.figures,
        "--paper-plants",
        headline=_comparison_headline,
        order=0,
    ),
    experiments.Experiment(
        "paper-sd",
        "the paper's test under the authors' noise reading (standard deviations: variance 0.01)",
        functools.partial(paper_protocol, noise_reading="sd"),
        ComparisonResult,
        lambda c, a, ch, common, progress: paper_protocol(
            c, n_plants=a.paper_plants, seed=a.seed, noise_reading="sd", progress=progress, **common
        ),
        ComparisonResult.figures,
        "--paper-plants",
        headline=_comparison_headline,
        applies=_has_authors,
        order=5,
    ),
    experiments.Experiment(
        "noise-free",
        "noise-free comparison, a reference per plant",
        noise_free_comparison,
        ComparisonResult,
        lambda c, a, ch, common, progress: noise_free_comparison(
            c, n_plants=a.noise_free_plants, seed=a.seed + 1, progress=progress, **common
        ),
        ComparisonResult.figures,
        "--noise-free-plants",
        headline=_comparison_headline,
        order=10,
    ),
    experiments.Experiment(
        "robustness",
        "error vs perturbation level",
        robustness_map,
        RobustnessResult,
        lambda c, a, ch, common, progress: robustness_map(
            c, levels=ch["levels"], n_plants=a.robustness_plants, seed=a.seed + 2, progress=progress, **common
        ),
        RobustnessResult.figures,
        "--robustness-plants",
        headline=_sweep_headline,
        order=20,
    ),
    experiments.Experiment(
        "noise-sweep",
        "error vs noise level",
        noise_sweep,
        NoiseSweepResult,
        lambda c, a, ch, common, progress: noise_sweep(
            c, levels=ch["noise_levels"], n_plants=a.noise_plants, seed=a.seed + 3, progress=progress, **common
        ),
        NoiseSweepResult.figures,
        "--noise-plants",
        headline=_sweep_headline,
        order=30,
    ),
    experiments.Experiment(
        "long-run",
        "long closed loops: blocks, drift, saturation",
        long_run,
        LongRunResult,
        lambda c, a, ch, common, progress: long_run(
            c,
            n_plants=a.long_plants,
            length=a.long_length,
            step_s=a.long_step,
            block_s=a.long_block,
            drift_start_s=a.drift_start,
            seed=a.seed + 4,
            progress=progress,
            **_no_length(common),
        ),
        LongRunResult.figures,
        "--long-plants",
        "--long-length",
        headline=_long_run_headline,
        order=40,
    ),
    experiments.Experiment(
        "disturbances",
        "steps in the class's disturbance constants",
        disturbance_rejection,
        DisturbanceResult,
        lambda c, a, ch, common, progress: disturbance_rejection(
            c,
            n_plants=a.disturbance_plants,
            length=a.disturbance_length,
            seed=a.seed + 5,
            progress=progress,
            **_no_length(common),
        ),
        DisturbanceResult.figures,
        "--disturbance-plants",
        "--disturbance-length",
        headline=_disturbance_headline,
        applies=lambda plant: bool(_plants.require(plant, "an experiment's applies").disturbances),
        order=50,
    ),
):
    experiments.register(_experiment)
