"""The comparison engine: named controllers run on the same plants, references and noise (:func:`compare`), the
core of every evaluation section (:mod:`ctxctrl.evaluation.evaluate`).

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

Controllers are named by the kinds registered in :mod:`ctxctrl.controllers.registry` (or given as the names parsed
once there, :class:`~ctxctrl.controllers.registry.ControllerSpec`). The contextual controller is included when its
checkpoint loads; otherwise it is skipped and the result's ``notes`` say why (no result is ever made up).
"""

from __future__ import annotations

import math
import os
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from ..sim.disturbances import constants_over_time
from ..plants import InitialConditions, PlantBatch
from ..controllers import registry
from ..controllers.registry import contextual_status, make_controller
from .results import ComparisonResult
from ..controllers.names import display_name
from ..sim.trajectory import Trajectory
from ..sim.simulate import Noise, closed_loop
from ..core.validation import check_int, check_seed
from ..controllers.identify import identify

__all__ = ["ProgressCallback", "default_workers", "sub_seed", "compare"]

ProgressCallback = Callable[[float, str], None]  #: ``progress(fraction_done in [0, 1], message)``


def default_workers() -> int:
    """Default size of the NMPC worker pool: ``min(2, os.cpu_count())``."""
    return max(1, min(2, os.cpu_count() or 1))


def sub_seed(seed, *keys) -> int:
    """The seed of one part of an experiment: a pure function of ``(seed, *keys)`` (``seed`` None counts as 0)."""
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
    return _SectionEpisodes(plants, refs, initial, noise, [sub_seed(seed, 7, i) for i in range(n)], constants)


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

    kwargs = {"noise": episodes.noise, "seed": sub_seed(seed, 11), **(identification or {})}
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
