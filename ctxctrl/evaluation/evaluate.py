"""Evaluation: the paper's protocol (and under the authors' noise reading), a noise-free comparison, a robustness
map, a noise sweep, a long run and disturbance rejection, as result objects.

This module holds the experiments and the ``ctxctrl evaluate`` command; the controller registry is
:mod:`ctxctrl.controllers.registry`, the result objects are :mod:`ctxctrl.evaluation.results` (both re-exported
here), and the output folder's layout is :mod:`ctxctrl.evaluation.folder`.

Library API (the dashboard and the CLI call the same functions)::

    from ctxctrl import plants
    from ctxctrl.evaluation import evaluate
    cls = plants.get(name)  # the class, resolved once (every function below takes the object)
    res = evaluate.paper_protocol(controllers=("pid", "nmpc-oracle-10"), plant=cls, seed=0, progress=cb)
    res.summary_frame(); res.boxplot_figure(); res.responses_figure(); res.band_figure(); res.save("out/")
    evaluate.noise_free_comparison(...)   # many held-out plants and random references, no noise
    evaluate.robustness_map(...)          # error vs perturbation level of the plant class -> RobustnessResult

Controllers are named by the kinds registered in :mod:`ctxctrl.controllers.registry` (:func:`make_controller`;
``registry.allowed_forms()``): ``"contextual"``, ``"pid"``, ``"nmpc-oracle-<N>"``, ``"nmpc-id-<N>"``, the
baselines ``"pi-simc"``, ``"pid-fixed"``, ``"nmpc-robust-<N>"``, ... Each section is registered in
:mod:`ctxctrl.evaluation.experiments` (bottom of this module); ``ctxctrl evaluate`` and the Benchmark page dispatch
through it, and each section's markdown ends with its "best non-oracle" line. The contextual controller is
included when ``ctxctrl.load_controller`` exists and its checkpoint loads; otherwise it is skipped and
the result's ``notes`` say why (no result is ever made up).

Fairness and reproducibility:

- Every controller sees the same plants, references and initial condition; with noise, every episode is
  run on its own with a seed derived from ``(seed, episode)``, so all controllers see the same noise
  realisation in episode ``i`` whatever the batching or the worker count.
- NMPC episodes run in a bounded pool of ``workers`` processes (default :func:`default_workers`,
  ``min(2, cpu count)``; ``workers=1`` runs in-process). The PID and the contextual controller run in
  the main process meanwhile.
- "time per step [ms]" is the controller's wall time per sample and episode. On noisy runs every
  controller runs one episode at a time, so it is the latency of one control step; on noise-free runs
  the batched controllers (PID, contextual) share each call across the batch, so theirs is amortised.
"""

from __future__ import annotations

import functools
import math
import os
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from . import folder as evaluation_folder
from . import experiments
from .folder import SECTION_PREFIX
from .. import plants as _plants
from ..sim.disturbances import (
    DISTURBANCE_CHANGES,
    MAX_EPISODE_S,
    MIN_DISTURBANCE_LENGTH,
    constants_over_time,
    disturbance_scenarios,
)
from ..plants import MAX_PERTURBATION, InitialConditions, PlantBatch
from ..sim.references import random_step_references
from ..controllers import registry
from ..controllers.registry import contextual_status, make_controller, parse_controller_name
from .results import ComparisonResult, DisturbanceResult, LongRunResult, NoiseSweepResult, RobustnessResult
from ..controllers.names import display_name
from ..sim.trajectory import Trajectory
from ..sim.simulate import Noise, closed_loop
from ..core.validation import MAX_SIZE, check_int, check_number, check_seed
from ..controllers.identify import identify
from ..controllers.contextual import check_device
from ..controllers import fixed_pid

__all__ = [
    "CONTROLLER_NAMES",
    "ROBUSTNESS_LEVELS",
    "make_controller",
    "parse_controller_name",
    "contextual_status",
    "default_workers",
    "compare",
    "paper_protocol",
    "noise_free_comparison",
    "robustness_map",
    "check_levels",
    "ComparisonResult",
    "RobustnessResult",
    "SECTIONS",
    "configure_parser",
    "run",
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

ProgressCallback = Callable[[float, str], None]  #: ``progress(fraction_done in [0, 1], message)``


def __getattr__(attr):  # read from the controller registry when asked (a kind may register after this import)
    if attr == "CONTROLLER_NAMES":  #: the standard controller set (registry.controller_names)
        return registry.controller_names()
    if attr == "SECTION_CONTROLLERS":  #: section -> its default controllers (registry.section_controllers)
        return {section: registry.section_controllers(section) for section in SECTIONS}
    raise AttributeError(f"module {__name__!r} has no attribute {attr!r}")


def default_workers() -> int:
    """Default size of the NMPC worker pool: ``min(2, os.cpu_count())``."""
    return max(1, min(2, os.cpu_count() or 1))


def _sub_seed(seed, *keys) -> int:
    seed = 0 if seed is None else check_seed("seed", seed)  # numpy's "expected non-negative integer" names nothing
    return int(np.random.SeedSequence([seed, *keys]).generate_state(1)[0])


# ------------------------------------------------------------------------------------------- running


def _concat(trajectories: Sequence[Trajectory], name: str) -> Trajectory:
    """Episodes of several runs as one Trajectory; per-sample times add up (one batch after another)."""
    if len(trajectories) == 1:
        t = trajectories[0]
        return Trajectory(**{**t.__dict__, "name": name})
    cat = lambda key: np.concatenate([getattr(t, key) for t in trajectories], axis=0)  # noqa: E731
    keys = set().union(*(t.episode_info.keys() for t in trajectories))
    info = {
        k: np.concatenate([np.asarray(t.episode_info.get(k, np.full(t.batch_size, np.nan))) for t in trajectories])
        for k in sorted(keys)
    }
    constants = None
    if any(t.constants is not None for t in trajectories):  # undisturbed parts: their constants held
        nc = trajectories[0].plant.n_constants
        constants = np.concatenate(
            [t.constants if t.constants is not None else np.full(t.x.shape[:2] + (nc,), np.nan) for t in trajectories]
        )
    return Trajectory(
        name=name,
        time_s=trajectories[0].time_s,
        x=cat("x"),
        y=cat("y"),
        u=cat("u"),
        saturated=cat("saturated"),
        r=cat("r"),
        y_d=cat("y_d"),
        diverged_at=cat("diverged_at"),
        step_time_s=np.sum([t.step_time_s for t in trajectories], axis=0),
        episode_info=info,
        constants=constants,
        plant=trajectories[0].plant,
    )


def _run_episodes(
    make,
    plants: PlantBatch,
    refs: np.ndarray,
    initial: InitialConditions,
    noise: Noise,
    seeds,
    constants: np.ndarray | None = None,
) -> Trajectory:
    """Closed loop of a block of episodes: batched when noise-free, one episode per seed otherwise.

    ``make(index)`` returns the controller for the episodes ``index`` (an index array), so controllers
    with per-episode constants (identified NMPC) get the right rows. ``constants`` ``(B, N, n_c)`` are the
    plants' constants over time when disturbed (see :mod:`ctxctrl.sim.disturbances`).
    """
    if not noise.active:
        return closed_loop(make(np.arange(len(plants))), plants, refs, initial=initial, disturbances=constants)
    runs = [
        closed_loop(
            make(np.array([i])),
            plants[i],
            refs[i : i + 1],
            initial=InitialConditions(initial.x0[i : i + 1], initial.u_prev[i : i + 1], plants.plant),
            noise=noise,
            seed=int(seeds[i]),
            disturbances=None if constants is None else constants[i : i + 1],
        )
        for i in range(len(plants))
    ]
    return _concat(runs, runs[0].name)


def _nmpc_task(name, plant, theta, refs, x0, u_prev, identified_theta, noise, seeds, constants, nmpc_options):
    """Worker entry: one block of NMPC episodes of the PlantClass ``plant`` (module-level so it pickles; a class
    pickles as the way to find it again, :func:`ctxctrl.plants.source`, so a worker gets the same object)."""
    import torch

    torch.set_num_threads(1)
    options = dict(nmpc_options)
    preview = options.pop("preview", None)

    def make(index):
        identified = None if identified_theta is None else PlantBatch(identified_theta[index], plant)
        kw = dict(options, preview=refs[index]) if preview is True else dict(options, preview=preview)
        return make_controller(name, plant=plant, identified=identified, noise=noise, **kw)  # the solver is cached

    return _run_episodes(
        make, PlantBatch(theta, plant), refs, InitialConditions(x0, u_prev, plant), noise, seeds, constants
    )


def _blocks(n: int, workers: int) -> list[np.ndarray]:
    size = max(1, math.ceil(n / (4 * workers)))
    return [np.arange(i, min(n, i + size)) for i in range(0, n, size)]


@dataclass(frozen=True)
class _SectionEpisodes:
    """What every controller of one comparison runs on: ``B`` plants, ``(B, N)`` references, the
    initial condition, the noise, one noise seed per episode and the constants over time ``(B, N, n_c)``
    when disturbed (else None)."""

    plants: PlantBatch
    refs: np.ndarray
    initial: InitialConditions
    noise: Noise
    seeds: list
    constants: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.plants)

    def block(self, index: np.ndarray, identified_theta=None) -> tuple:
        """The episodes ``index`` as picklable arguments of :func:`_nmpc_task` (after the names)."""
        return (
            self.plants.theta[index],
            self.refs[index],
            self.initial.x0[index],
            self.initial.u_prev[index],
            None if identified_theta is None else identified_theta[index],
            self.noise,
            [self.seeds[i] for i in index],
            None if self.constants is None else self.constants[index],
        )


def _episodes(plants, references, noise, seed, initial, disturbances=None) -> _SectionEpisodes:
    """Check the inputs of :func:`compare` and broadcast them to one row per episode."""
    if not isinstance(plants, PlantBatch):
        raise TypeError(f"plants must be a PlantBatch (see ctxctrl.sample_plants); got {type(plants).__name__}")
    noise = Noise() if noise is None else noise
    refs = plants.plant.check_reference(references)
    n = len(plants)
    if refs.shape[0] not in (1, n):
        raise ValueError(f"references have {refs.shape[0]} rows for {n} plants: give 1 or {n}")
    refs = np.broadcast_to(refs, (n, refs.shape[1])).copy()
    initial = (plants.plant.initial_conditions(n) if initial is None else initial).broadcast(n)
    constants = (
        None if disturbances is None else constants_over_time(plants.theta, refs.shape[1], disturbances, plants.plant)
    )
    return _SectionEpisodes(plants, refs, initial, noise, [_sub_seed(seed, 7, i) for i in range(n)], constants)


class _ComparisonProgress:
    """Counts finished work items and reports ``progress(done / total, message)`` (``ekf``: the NMPCs' state comes
    from an EKF, so their names are shown with its suffix)."""

    def __init__(self, report: ProgressCallback | None, total: int, ekf: bool = False):
        self.report = report or (lambda fraction, message: None)
        self.total, self.done, self.ekf = max(total, 1), 0, ekf

    def tick(self, message: str) -> None:
        self.done += 1
        self.report(self.done / self.total, message)

    def episodes(self, name: str, done: int, total: int) -> None:
        """Tick with ``"<display name>: <done>/<total> episodes"`` (a user reads display names, not registry ones)."""
        self.tick(f"{display_name(name, self.ekf)}: {done}/{total} episode{'s' if total != 1 else ''}")


class _InProcess:
    """The part of an executor :func:`compare` uses, running each task at once in this process."""

    def submit(self, fn, *args) -> Future:
        fut = Future()
        fut.set_result(fn(*args))
        return fut

    def shutdown(self, cancel_futures: bool = False) -> None:
        pass


def _run_local(specs, episodes: _SectionEpisodes, contextual_path, contextual_device, notes, progress) -> dict:
    """The controllers outside the NMPC pool (PID, contextual, fixed PIDs;
    :class:`~ctxctrl.controllers.registry.ControllerSpec` objects), batched in this process; a contextual controller
    that does not load is skipped with a note."""
    out = {}
    plant = episodes.plants.plant
    for spec in specs:
        nm = spec.name
        if spec.kind.kind == "contextual":  # "contextual@<path>": its own checkpoint, parsed once
            path = spec.checkpoint or contextual_path
            ctrl, note = contextual_status(path, contextual_device, plant=plant, name=display_name(nm))
            if ctrl is None:
                notes.append(note)
                progress.tick(note)
                continue
        else:
            ctrl = make_controller(nm, plant=plant, noise=episodes.noise)
        out[nm] = _run_episodes(
            lambda index, c=ctrl: c,
            episodes.plants,
            episodes.refs,
            episodes.initial,
            episodes.noise,
            episodes.seeds,
            episodes.constants,
        )
        progress.episodes(nm, len(episodes), len(episodes))
    return out


def _drop_twins(specs: Sequence[registry.ControllerSpec], state_estimate: str, notes: list) -> list:
    """``specs`` without those that would run the same controller as an earlier one (e.g. ``nmpc-oracle-10``
    under ``state_estimate="ekf"`` and ``nmpc-oracle-10-ekf``: one result row, one would silently replace the
    other); each dropped one gets a note."""
    seen, kept = {}, []
    for spec in specs:
        name, kind, horizon = spec.name, spec.kind.kind, spec.horizon
        estimate = spec.kind.state_estimate(spec.params) if spec.kind.state_estimate else None
        key = (kind, horizon, (estimate or state_estimate) if horizon else None)
        if kind == "contextual":  # each checkpoint its own controller
            key += (spec.checkpoint,)
        elif not horizon:  # a kind without a horizon: its name's parameters (nmpc-handover-<k>) make it
            key += (name,)
        if key in seen:
            notes.append(f"{name} skipped: the same controller as {seen[key]} here (NMPC state {key[2]!r})")
            continue
        seen[key] = name
        kept.append(spec)
    return kept


def _kept_controllers(parsed: list, state_estimate: str, notes: list[str]) -> list:
    """``parsed`` without its twins (noted in ``notes``); ValueError for two shown alike or one it cannot place."""
    parsed = _drop_twins(parsed, state_estimate, notes)
    names = [s.name for s in parsed]
    specs = {s.name: s.kind for s in parsed}
    shown = [display_name(nm) for nm in names]
    twins = sorted({s for s in shown if shown.count(s) > 1})
    if twins:  # one row per display name: two checkpoints shown alike would silently replace each other
        raise ValueError(
            f"controllers {', '.join(nm for nm in names if display_name(nm) in twins)} would all be shown as "
            f"{', '.join(map(repr, twins))}: give checkpoints whose last two folders differ"
        )
    unplaced = [nm for nm in names if specs[nm].needs_identified and not specs[nm].pool]
    if unplaced:  # the identification feeds the pool only: refuse rather than run without constants
        raise ValueError(f"{unplaced}: a kind built from identified constants must run in the NMPC pool (pool=True)")
    return parsed


def _run_controllers(
    parsed: list,
    plants: PlantBatch,
    episodes: _SectionEpisodes,
    workers: int,
    seed,
    identification: dict | None,
    nmpc_options: dict,
    contextual_path,
    contextual_device: str,
    notes: list[str],
    progress: ProgressCallback | None,
):
    """``({name: Trajectory}, identification or None)``: every controller of ``parsed`` run on ``episodes``.

    The NMPC kinds run in a pool of ``workers`` processes (one task per block of episodes), the oracle ones
    submitted first so that they run while the identification of the ``nmpc-id-*`` ones runs here; the rest
    run batched in this process meanwhile.
    """
    names = [s.name for s in parsed]
    specs = {s.name: s.kind for s in parsed}
    n = len(episodes)
    oracle = [nm for nm in names if specs[nm].pool and not specs[nm].needs_identified]
    identified = [nm for nm in names if specs[nm].pool and specs[nm].needs_identified]
    local = [s for s in parsed if not s.kind.pool]  # the rest run in this process, batched
    blocks = _blocks(n, workers)
    progress = _ComparisonProgress(
        progress,
        (len(oracle) + len(identified)) * len(blocks) + len(local) + bool(identified),
        ekf=nmpc_options.get("state_estimate") == "ekf",
    )
    pool = (
        ProcessPoolExecutor(max_workers=workers, mp_context=_mp_context())
        if workers > 1 and (oracle or identified)
        else _InProcess()
    )
    pending: dict[str, list[Future]] = {}

    def submit(nm, identified_theta=None):
        pending[nm] = []
        for index in blocks:
            pending[nm].append(
                pool.submit(_nmpc_task, nm, plants.plant, *episodes.block(index, identified_theta), nmpc_options)
            )
            if isinstance(pool, _InProcess):
                progress.episodes(nm, index[-1] + 1, n)

    ident = None
    try:
        for nm in oracle:  # the pool starts on these while the identification runs here
            submit(nm)
        if identified:
            ident = _identify(episodes, seed, identification, progress)
            for nm in identified:
                submit(nm, ident.identified.theta)
        runs = _run_local(local, episodes, contextual_path, contextual_device, notes, progress)
        for nm, futures in pending.items():
            parts = []
            for fut in futures:
                parts.append(fut.result())
                if not isinstance(pool, _InProcess):
                    progress.episodes(nm, sum(t.batch_size for t in parts), n)
            runs[nm] = _concat(parts, parts[0].name)
    finally:
        pool.shutdown(cancel_futures=True)
    return runs, ident


def compare(
    controllers: Sequence[str],
    plants: PlantBatch,
    references,
    *,
    noise: Noise | None = None,
    seed: int | None = 0,
    initial: InitialConditions | None = None,
    title: str = "comparison",
    workers: int | None = None,
    contextual_path=None,
    contextual_device: str = "cpu",
    identification: dict | None = None,
    nmpc_options: dict | None = None,
    progress: ProgressCallback | None = None,
    settings: dict | None = None,
    disturbances=None,
) -> ComparisonResult:
    """Run named controllers on the same plants, references and noise; the core of every experiment.

    Parameters
    ----------
    controllers : sequence of str or ControllerSpec
        Names (see :func:`make_controller`), or the names parsed once (:func:`ctxctrl.controllers.registry.parse`);
        duplicates are ignored.
    plants : PlantBatch
        ``B`` plants (one episode each).
    references : array_like
        ``(N,)`` shared or ``(B, N)`` references [%].
    noise : Noise, optional
        Process and measurement noise (default none).
    seed : int, optional
        Seeds the noise of each episode (and the identification).
    initial : InitialConditions, optional
        Default the paper's fixed initial condition.
    title : str
        Name of the experiment (figure titles, file names).
    workers : int, optional
        Size of the NMPC process pool, >= 1 (default :func:`default_workers`).
    contextual_path : path, optional
        Checkpoint of ``"contextual"``; ``"contextual@<path>"`` names its own (several compare side by side).
    contextual_device : str
        Where the contextual controller runs: ``"cpu"`` (default), ``"cuda"`` or ``"cuda:N"``.
    identification : dict, optional
        Keyword arguments of :func:`ctxctrl.controllers.identify.identify` for the ``nmpc-id-*`` controllers
        (default: the paper's recipe with the experiment's noise).
    nmpc_options : dict, optional
        Extra :class:`~ctxctrl.controllers.nmpc.NMPC` options for every NMPC; ``preview=True`` gives each
        NMPC episode its own true future reference.
    progress : callable, optional
        ``progress(fraction_done, message)``.
    settings : dict, optional
        Extra entries of the result's ``settings`` (what produced it).
    disturbances : DisturbanceSchedule, list of them, or array, optional
        Unmeasured changes of the plants' constants: a schedule (rows of time, constant, change) applied
        to every episode, a list of one schedule per episode, or the constants of every episode and sample
        ``(B, N, 19)`` (see :func:`~ctxctrl.sim.disturbances.constants_over_time`); never told to the
        controllers.

    Returns
    -------
    ComparisonResult
        One Trajectory per controller that ran, in the order asked; ``notes`` say which were skipped and why.

    Notes
    -----
    Long because the numpydoc docstring documents all sixteen parameters; the body is three phases, each a
    helper: check the controllers (:func:`_kept_controllers`), run them (:func:`_run_controllers`), and
    record the settings.
    """
    parsed = list({s.name: s for s in map(registry.parse, controllers)}.values())  # an unknown name raises here
    if not parsed:
        raise ValueError("controllers is empty; allowed names: " + registry.allowed_forms())
    workers = check_int("workers (NMPC worker processes)", default_workers() if workers is None else workers)
    episodes = _episodes(plants, references, noise, seed, initial, disturbances)
    n = len(episodes)
    nmpc_options = dict(nmpc_options or {})
    notes: list[str] = []
    parsed = _kept_controllers(parsed, nmpc_options.get("state_estimate", "true"), notes)
    names = [s.name for s in parsed]
    runs, ident = _run_controllers(
        parsed,
        plants,
        episodes,
        workers,
        seed,
        identification,
        nmpc_options,
        contextual_path,
        contextual_device,
        notes,
        progress,
    )
    info = dict(settings or {})
    info.update(
        title=title,
        plant=plants.plant.name,
        controllers=names,
        n_plants=n,
        length=int(episodes.refs.shape[1]),
        seed=seed,
        process_var=episodes.noise.process_var,
        measurement_var=episodes.noise.measurement_var,
        workers=workers,
    )
    return ComparisonResult(
        title=title,
        trajectories={runs[nm].name: runs[nm] for nm in names if nm in runs},
        plants=plants,
        settings=info,
        identification=ident,
        notes=notes,
    )


def _identify(episodes: _SectionEpisodes, seed, identification: dict | None, progress: _ComparisonProgress):
    """Grey-box identification of every episode's plant, with the experiment's noise (nmpc-id controllers)."""

    kwargs = {"noise": episodes.noise, "seed": _sub_seed(seed, 11), **(identification or {})}
    ident = identify(episodes.plants, **kwargs)
    progress.tick(
        f"identified {len(episodes)} plant{'s' if len(episodes) != 1 else ''} for the NMPC id (fresh RMSE "
        f"{ident.pooled_fresh_rmse:.4g} {episodes.plants.plant.output.unit})"
    )
    return ident


def _mp_context():
    import multiprocessing

    # fork where available: spawn/forkserver re-import the caller's __main__, which breaks plain scripts
    # without a main guard and Streamlit pages; workers set torch to one thread before any work.
    methods = multiprocessing.get_all_start_methods()
    return multiprocessing.get_context("fork" if "fork" in methods else "spawn")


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
    plants = plant.sample_plants(n_plants, seed=_sub_seed(seed, 1))
    ref = (
        random_step_references(1, length=length, seed=_sub_seed(seed, 2), plant=plant)[0]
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
    plants = plant.sample_plants(n_plants, perturbation, seed=_sub_seed(seed, 1))
    refs = random_step_references(n_plants, length=length, seed=_sub_seed(seed, 2), plant=plant)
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
    refs = random_step_references(n_plants, length=length, seed=_sub_seed(seed, 2), plant=plant)
    results, notes = [], []
    for j, level in enumerate(levels):
        share = (
            {c.name: level * lv / widest for c, lv in zip(plant.constants, plant.perturbation_levels)}
            if widest > 0
            else {}
        )
        plants = plant.sample_plants(n_plants, 0.0, seed=_sub_seed(seed, 1, j), levels=share)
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
            seed=_sub_seed(seed, 3, j),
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
            "controllers": list(controllers),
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
    plants = plant.sample_plants(n_plants, seed=_sub_seed(seed, 1))
    refs = random_step_references(n_plants, length=length, seed=_sub_seed(seed, 2), plant=plant)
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
            seed=_sub_seed(seed, 3),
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
            "controllers": list(controllers),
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
        n_plants, length=length, step_s=step_s, drift_start_s=drift_start_s, seed=_sub_seed(seed, 2), plant=plant
    )
    if warmup_s >= length or block_s > length:
        raise ValueError(f"warmup_s ({warmup_s} s) and block_s ({block_s} s) must be shorter than the run ({length} s)")
    plants = plant.sample_plants(n_plants, perturbation, seed=_sub_seed(seed, 1))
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
        "controllers": list(controllers),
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
        n_plants, plant=cls, length=length, constants=constants, changes=changes, seed=_sub_seed(seed, 2)
    )
    band_pct = 0.1 * cls.controller.e_scale if band_pct is None else band_pct
    band_pct = check_number(f"band_pct (settling band) [{cls.output.unit}]", band_pct, 0, low_open=True)
    tail_s = min(30, length // 3) if tail_s is None else check_int("tail_s (window of the steady offset) [s]", tail_s)
    if tail_s > length // 3:
        raise ValueError(f"tail_s must be at most a third of the episode ({length // 3} s); got {tail_s}")
    base = cls.sample_plants(n_plants, perturbation, seed=_sub_seed(seed, 1))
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
        "controllers": list(controllers),
    }
    return DisturbanceResult(comparison=res, scenarios=rows, settings=settings, notes=list(res.notes))


# ------------------------------------------------------------------------------------------------- CLI

SECTIONS = tuple(SECTION_PREFIX)  #: ("paper", "noise-free", "robustness", "noise-sweep", "long-run", "disturbances")
# Controllers of each section when ``--controllers`` is not given: SECTION_CONTROLLERS, what every registered
# kind adds to it (ctxctrl.controllers.registry.section_controllers): the paper protocol shows the NMPCs with the EKF
# beside the true-state rows; the noise sweep compares output-feedback controllers (plus the true-state oracle as a
# bound); the disturbance section adds the offset-free NMPCs; every section the baselines.


def configure_parser(parser) -> None:
    """Arguments of ``ctxctrl evaluate``.

    Long because it is one ``add_argument`` call per flag, each with its help text, best read in the order
    ``--help`` shows them.
    """
    parser.add_argument(
        "--plant",
        default=None,
        help=f"plant class to evaluate (`ctxctrl plants` lists them; default {_plants.DEFAULT})",
    )
    parser.add_argument(
        "--out", default=None, help="output folder (JSON, CSV, HTML); default results/evaluate/<plant class>"
    )
    parser.add_argument(
        "--sections",
        default=None,
        help=f"comma-separated subset of {', '.join(SECTIONS)}; default every section that applies "
        "to the class (paper-sd: the paper protocol under the authors' noise reading, for a "
        "class with the authors' published figures)",
    )
    parser.add_argument(
        "--controllers",
        default=None,
        help="comma-separated names: " + registry.allowed_forms().replace("%", "%%") + " (NMPC "
        "suffixes: -ekf, an EKF on the measured output; -of, offset-free); default: each "
        "section's own set (ctxctrl.evaluation.evaluate.SECTION_CONTROLLERS)",
    )
    parser.add_argument("--seed", type=int, default=0, help="base seed; each section derives its own")
    parser.add_argument("--paper-plants", type=int, default=20, help="plants of the paper protocol")
    parser.add_argument("--noise-free-plants", type=int, default=100, help="plants of the noise-free comparison")
    parser.add_argument("--robustness-plants", type=int, default=50, help="plants per perturbation level")
    parser.add_argument(
        "--levels",
        default=None,
        help="perturbation levels of the robustness map [± %%, the widest constant's], comma-"
        "separated; default "
        + ",".join(f"{v * 100:g}" for v in ROBUSTNESS_LEVELS)
        + " scaled to the class's widest level over 5 %%",
    )
    parser.add_argument(
        "--length",
        type=int,
        default=100,
        help="episode length [samples] of paper, noise-free, robustness and noise-sweep",
    )
    parser.add_argument(
        "--noise-levels",
        default=",".join(f"{v:g}" for v in NOISE_LEVELS),
        help="noise sweep: multiples of the class's noise variances (`ctxctrl plants` shows them), comma-separated",
    )
    parser.add_argument("--noise-plants", type=int, default=20, help="plants of the noise sweep")
    parser.add_argument("--long-plants", type=int, default=50, help="plants of the long run")
    parser.add_argument("--long-length", type=int, default=3600, help="long run length [samples]")
    parser.add_argument("--long-step", type=int, default=120, help="long run: hold of each reference level [samples]")
    parser.add_argument("--long-block", type=int, default=600, help="long run: block of the M-RMSE table [samples]")
    parser.add_argument(
        "--drift-start",
        type=int,
        default=600,
        help="long run: first moment of the input drift [samples] (a multiple of --long-step)",
    )
    parser.add_argument("--disturbance-plants", type=int, default=5, help="plants of the disturbance section")
    parser.add_argument(
        "--disturbance-length",
        type=int,
        default=600,
        help=f"disturbance episode length [samples], >= {MIN_DISTURBANCE_LENGTH}",
    )
    parser.add_argument(
        "--workers",
        type=int,
        default=None,
        help=f"NMPC worker processes (default min(2, cpu count) = {default_workers()})",
    )
    parser.add_argument("--contextual", default=None, help="checkpoint of the contextual controller")
    parser.add_argument("--device", default="cpu", help="where the contextual controller runs: cpu, cuda or cuda:N")
    parser.add_argument(
        "--state-estimate",
        default="true",
        choices=("true", "ekf"),
        help="NMPC initial state: the true plant state (paper) or an EKF on the measurement",
    )
    parser.add_argument(
        "--preview",
        action="store_true",
        help="NMPC sees the true future reference (default: reference held over the horizon)",
    )
    parser.add_argument("--no-html", action="store_true", help="skip the HTML figures")


def _split(text: str) -> list[str]:
    return [s.strip() for s in str(text).split(",") if s.strip()]


def _checked_sections(args, plant) -> list[str]:
    """``--sections`` (default every section that applies to ``plant``), once each; ValueError for a bad one."""
    sections = (
        [e.section for e in experiments.experiments() if e.applies(plant)]
        if args.sections is None
        else _split(args.sections)
    )
    bad = [s for s in sections if s not in SECTIONS]
    if bad or not sections:
        raise ValueError(f"--sections: unknown {bad or sections}; allowed: {', '.join(SECTIONS)}")
    sections = list(dict.fromkeys(sections))
    refused = [s for s in sections if not experiments.get(s).applies(plant)]
    if refused:
        raise ValueError(f"--sections: {refused} do not apply to the {plant.name}")
    return sections


def _checked_controllers(args, sections: list[str]):
    """``(controllers by section, all controllers once)`` from ``--controllers`` (default each section's own)."""
    chosen = None if args.controllers is None else list(dict.fromkeys(_split(args.controllers)))
    if chosen is not None and not chosen:
        raise ValueError(f"--controllers is empty; allowed: {registry.allowed_forms()}")
    for name in chosen or ():
        parse_controller_name(name)
    per_section = {s: list(chosen or registry.section_controllers(s)) for s in sections}
    controllers = list(dict.fromkeys(n for s in sections for n in per_section[s]))
    if args.contextual is not None and "contextual" not in controllers:  # given, then silently unused
        raise ValueError(
            f"--contextual {args.contextual} is given but no chosen controller is the contextual one "
            f"(--controllers {','.join(controllers)}): add contextual to --controllers or drop --contextual"
        )
    return per_section, controllers


def _checked_levels(args, sections: list[str]):
    """``(perturbation levels as fractions or None, noise multiples or None)`` from ``--levels``/``--noise-levels``."""
    if args.levels is not None and "robustness" not in sections:
        raise ValueError(
            f"--levels {args.levels} is given but --sections {','.join(sections)} has no robustness section, "
            "the one that uses it: add robustness to --sections or drop --levels"
        )
    try:
        levels = None if args.levels is None else [float(v) / 100 for v in _split(args.levels)]
    except ValueError:
        raise ValueError(f"--levels must be numbers in % separated by commas; got {args.levels!r}") from None
    if "robustness" in sections and levels is not None:
        try:
            check_levels(levels)
        except ValueError:
            raise ValueError(
                f"--levels must be distinct perturbation levels in [0, {MAX_PERTURBATION * 100:g}] %, "
                f"comma-separated; got {args.levels!r}"
            ) from None
    noise_levels = None
    if "noise-sweep" in sections:
        try:
            given = [float(v) for v in _split(args.noise_levels)]
        except ValueError:
            raise ValueError(
                f"--noise-levels must be numbers separated by commas (multiples of the class's noise variances, "
                f"1 = its test noise, e.g. 0,0.5,1,2); got {args.noise_levels!r}"
            ) from None
        try:
            noise_levels = check_noise_levels(given)
        except ValueError as exc:
            raise ValueError(f"--noise-levels {args.noise_levels!r}: {exc}") from None
    return levels, noise_levels


def _check_sizes(args, sections: list[str], plant) -> None:
    """ValueError for a bad plant count, seed, length, long-run or disturbance setting, worker count, or a
    section that would simulate more plant-samples per controller than ``MAX_SIZE`` allows."""
    arg = lambda name: (name, getattr(args, name.lstrip("-").replace("-", "_")))  # noqa: E731  ("--x-y" -> args.x_y)
    plants = {s: arg(experiments.get(s).plants_flag) for s in sections}
    for section in sections:
        check_int(*plants[section])
    check_seed("--seed", args.seed)
    check_int("--length [samples]", args.length)
    if "long-run" in sections:  # the same checks the experiment makes, before --out is touched
        check_int("--long-length [samples]", args.long_length, 1, MAX_EPISODE_S)
        check_int("--long-step [s]", args.long_step)
        check_int("--drift-start [s]", args.drift_start)
        try:
            long_run_references(
                1, length=args.long_length, step_s=args.long_step, drift_start_s=args.drift_start, plant=plant
            )
        except ValueError as exc:  # the library names length, step_s, drift_start_s: say which flags they are
            raise ValueError(
                f"--long-length {args.long_length} s, --long-step {args.long_step} s and --drift-start "
                f"{args.drift_start} s (length, step_s, drift_start_s) do not fit together: {exc}"
            ) from None
        block = check_int("--long-block [s]", args.long_block)
        if block > args.long_length:
            raise ValueError(f"--long-block ({block} s) must not exceed --long-length ({args.long_length} s)")
    if "disturbances" in sections:
        check_int("--disturbance-length [samples]", args.disturbance_length, MIN_DISTURBANCE_LENGTH, MAX_EPISODE_S)
    for section in sections:  # what one controller simulates, bounded before anything is allocated
        (flag, n), (length_flag, length) = plants[section], arg(experiments.get(section).length_flag)
        if n * length > MAX_SIZE["evaluate.plant_samples"]:
            raise ValueError(
                f"{flag} x {length_flag} = {n} x {length} = {n * length} plant-samples per controller; "
                f"at most {MAX_SIZE['evaluate.plant_samples']} (MAX_SIZE['evaluate.plant_samples']) "
                "are allowed: use fewer plants or shorter episodes"
            )
    if args.workers is not None:
        check_int("--workers", args.workers, 1, MAX_SIZE["workers"])


def _contextual_note(args, controllers: list[str], plant) -> str | None:
    """The contextual controller's note (None when it loads or is not chosen); ValueError for a checkpoint
    given with ``--contextual`` or ``contextual@<path>`` that does not load."""
    for name in controllers:  # "contextual@<path>": refused as --contextual is, before anything is written
        path = registry.parse(name).checkpoint  # the command line's name read once, here at the edge
        ctrl, note = (None, "") if path is None else contextual_status(path, args.device, plant=plant)
        if path is not None and ctrl is None:
            raise ValueError(f"--controllers {name}: {note.split(': ', 1)[-1]}; nothing was written")
    if "contextual" in controllers:
        ctrl, note = contextual_status(args.contextual, args.device, plant=plant)
        if ctrl is None and args.contextual is not None:
            raise ValueError(f"--contextual {args.contextual}: {note.split(': ', 1)[-1]}; nothing was written")
        if ctrl is None and controllers == ["contextual"]:
            raise ValueError(f"no controller to run: {note}")
        return note or None
    return None


def _check_args(args) -> dict:
    """Everything ``ctxctrl evaluate`` needs, checked before ``--out`` is touched: sections, controller
    names, numbers in range, the device, and that a contextual checkpoint given with ``--contextual``
    loads. Returns the parsed pieces; ValueError naming the argument otherwise."""

    plant = _plants.get(args.plant)
    if args.out is None:
        args.out = f"results/evaluate/{plant.name}"
    sections = _checked_sections(args, plant)
    per_section, controllers = _checked_controllers(args, sections)
    levels, noise_levels = _checked_levels(args, sections)
    _check_sizes(args, sections, plant)
    check_device(args.device)  # a bad --device is an error, not a skipped controller
    contextual = _contextual_note(args, controllers, plant)
    evaluation_folder.check_out(args.out, plant.name)  # a foreign, linked, shipped or other class's --out: refused
    return {
        "plant": plant,
        "sections": sections,
        "controllers": controllers,
        "per_section": per_section,
        "levels": levels,
        "noise_levels": noise_levels,
        "contextual_note": contextual,
    }


def _run_section(section: str, args, checked: dict, common: dict, progress, folder: Path):
    """Run one section (its registered runner) and save its files into ``folder``; returns ``(result, paths
    by kind)``."""
    experiment = experiments.get(section)
    res = experiment.run(checked["per_section"][section], args, checked, common, progress)
    return res, res.save(folder, experiment.prefix, html=not args.no_html)


def _section_text(res) -> str:
    text = res.markdown()
    best = experiments.best_non_oracle_line(res)
    if best:
        text += "\n\n" + best
    learning = res.in_context_text() if isinstance(res, ComparisonResult) else ""
    if learning:
        text += "\n\n" + learning
    anchor = _authors_anchor(res)
    if anchor:
        text += "\n\n" + anchor
    if getattr(res, "identification", None) is not None:
        s = res.identification.summary()
        u = res.unit
        paper = s.get(f"paper fresh RMSE [{u}]")
        text += (
            f"\n\nidentification ({s['plants']} plants): fresh-data RMSE {s[f'fresh RMSE pooled [{u}]']:.4g} {u}"
            + ("" if paper is None else f" (paper {paper})")
            + ", noise-free prediction RMSE "
            f"{s[f'fresh RMSE noise-free pooled [{u}]']:.4g} {u} (nominal model "
            f"{s[f'nominal model fresh RMSE noise-free pooled [{u}]']:.4g} {u})"
        )
    return text


def run(args) -> int:
    """``ctxctrl evaluate``: check every argument, run the chosen sections, swap the files into ``--out``.

    Nothing in ``--out`` changes until every section has run and every file is written (see
    :mod:`ctxctrl.evaluation.folder`); sections not chosen keep their files; a second concurrent run into the same
    ``--out`` is refused.
    """
    import sys
    import time

    checked = _check_args(args)
    if checked["contextual_note"]:
        print(f"note: {checked['contextual_note']}")
    common = dict(
        plant=checked["plant"],
        workers=args.workers,
        contextual_path=args.contextual,
        contextual_device=args.device,
        length=args.length,
        nmpc_options={"state_estimate": args.state_estimate, **({"preview": True} if args.preview else {})},
    )

    def progress(fraction, message):
        if not os.environ.get("CTXCTRL_QUIET"):
            print(f"\r  [{fraction * 100:5.1f} %] {message[:90]:<90}", end="", file=sys.stderr, flush=True)

    printed = []
    with evaluation_folder.writing(args.out, checked["sections"], checked["plant"].name) as staged:
        staged.set_args({k: v for k, v in vars(args).items() if not k.startswith("_")})
        _plants.warn_if_changed(checked["plant"], staged.index.get("plant_fingerprint"), f"the results in {args.out}")
        staged.index["plant_fingerprint"] = _plants.fingerprint(checked["plant"])  # what the results were made with
        if "pid-fixed" in checked["controllers"]:  # a class without committed gains: tuned into --out
            fixed_pid.provide_gains(checked["plant"], staged.path)
        for section in checked["sections"]:
            t0 = time.perf_counter()
            print(f"== {section} ==", flush=True)
            res, paths = _run_section(section, args, checked, common, progress, staged.path)
            if not os.environ.get("CTXCTRL_QUIET"):
                print(file=sys.stderr)
            text = _section_text(res)
            wall = time.perf_counter() - t0
            print(text, flush=True)
            staged.add_section(section, paths, text, wall)
            printed.append(f"({wall:.0f} s; files: {', '.join(str(staged.final_path(p)) for p in paths.values())})")
    print("\n".join(printed) + f"\nwritten: {args.out}", flush=True)
    return 0


def _authors_anchor(res) -> str:
    """The authors' published figures beside this run's, for a paper protocol under their noise reading."""
    pub = getattr(res, "plant", None) and res.plant.published
    if (
        not isinstance(res, ComparisonResult)
        or res.settings.get("noise reading") != "sd"
        or "authors contextual mean RMSE" not in (pub or {})
    ):
        return ""
    summary = res.summary_frame().set_index("controller") if res.trajectories else None
    u = res.unit
    rows = [("contextual", "contextual"), ("oracle NMPC", "NMPC oracle N=5"), ("identified NMPC", "NMPC id N=5")]
    ours = []
    for key, name in rows:
        ok = summary is not None and name in summary.index
        ours.append(
            f"{summary.loc[name, f'M-RMSE mean [{u}]']:.4g} ({summary.loc[name, f'M-RMSE std [{u}]']:.4g})"
            if ok
            else "–"
        )
    theirs = [f"{pub[f'authors {k} mean RMSE']:.4g} ({pub[f'authors {k} std RMSE']:.4g})" for k, _ in rows]
    return (
        "anchor: the authors' notebook (20 plants, noise standard deviation 0.1 = variance 0.01, their NMPCs "
        "Adam over 5 samples without input bounds, forward Euler; quoted, not re-run), mean (std) RMSE to y_d "
        f"[{u}]\n\n| | contextual | oracle NMPC (N=5) | identified NMPC (N=5) |\n|---|---|---|---|\n"
        f"| authors (published) | {' | '.join(theirs)} |\n| this run, same noise reading | {' | '.join(ours)} |"
    )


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
