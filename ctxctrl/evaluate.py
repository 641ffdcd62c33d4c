"""Evaluation: the paper's protocol, a noise-free comparison and a robustness map, as result objects.

This module holds the experiments and the ``ctxctrl evaluate`` command; the controller registry is
:mod:`ctxctrl.registry`, the result objects are :mod:`ctxctrl.reports` (both re-exported here), and the
output folder's layout is :mod:`ctxctrl.evalfolder`.

Library API (the dashboard and the CLI call the same functions)::

    from ctxctrl import evaluate
    res = evaluate.paper_protocol(controllers=("pid", "nmpc-oracle-10"), seed=0, progress=cb)
    res.summary_frame(); res.boxplot_figure(); res.responses_figure(); res.band_figure(); res.save("out/")
    evaluate.noise_free_comparison(...)   # many held-out plants and random references, no noise
    evaluate.robustness_map(...)          # error vs perturbation level of the plant class -> RobustnessResult

Controllers are named (:mod:`ctxctrl.registry`: :data:`CONTROLLER_NAMES`, :func:`make_controller`):
``"contextual"``, ``"pid"``, ``"nmpc-oracle-<N>"`` and ``"nmpc-id-<N>"`` for any horizon ``N >= 1``. The contextual controller is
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

import math
import os
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from . import evalfolder
from .evalfolder import SECTION_PREFIX
from .plant import MAX_PERTURBATION, InitialConditions, PlantBatch, paper_initial_conditions, sample_plants
from .references import check_reference, random_step_references
from .registry import (CONTROLLER_NAMES, DEFAULT_CONTROLLERS, contextual_status, make_controller,
                       parse_controller_name)
from .reports import ComparisonResult, RobustnessResult
from .results import Trajectory
from .simulate import PAPER_NOISE, Noise, closed_loop
from .settings import check_int

__all__ = [
    "CONTROLLER_NAMES", "DEFAULT_CONTROLLERS", "ROBUSTNESS_LEVELS", "make_controller", "parse_controller_name",
    "contextual_status", "default_workers", "compare", "paper_protocol", "noise_free_comparison",
    "robustness_map", "check_levels", "ComparisonResult", "RobustnessResult", "SECTIONS", "configure_parser",
    "run",
]

ROBUSTNESS_LEVELS = (0.0, 0.05, 0.10, 0.15, 0.20, 0.25)  #: perturbation levels of the map (0.05 = ±5 %)

ProgressCallback = Callable[[float, str], None]  #: ``progress(fraction_done in [0, 1], message)``


def default_workers() -> int:
    """Default size of the NMPC worker pool: ``min(2, os.cpu_count())``."""
    return max(1, min(2, os.cpu_count() or 1))


def _sub_seed(seed, *keys) -> int:
    return int(np.random.SeedSequence([0 if seed is None else int(seed), *keys]).generate_state(1)[0])


# ------------------------------------------------------------------------------------------- running


def _concat(trajectories: Sequence[Trajectory], name: str) -> Trajectory:
    """Episodes of several runs as one Trajectory; per-sample times add up (one batch after another)."""
    if len(trajectories) == 1:
        t = trajectories[0]
        return Trajectory(**{**t.__dict__, "name": name})
    cat = lambda key: np.concatenate([getattr(t, key) for t in trajectories], axis=0)  # noqa: E731
    keys = set().union(*(t.episode_info.keys() for t in trajectories))
    info = {k: np.concatenate([np.asarray(t.episode_info.get(k, np.full(t.batch_size, np.nan)))
                               for t in trajectories]) for k in sorted(keys)}
    return Trajectory(name=name, time_s=trajectories[0].time_s, x=cat("x"), y=cat("y"), u=cat("u"),
                      saturated=cat("saturated"), r=cat("r"), y_d=cat("y_d"), diverged_at=cat("diverged_at"),
                      step_time_s=np.sum([t.step_time_s for t in trajectories], axis=0), episode_info=info)


def _run_episodes(make, plants: PlantBatch, refs: np.ndarray, initial: InitialConditions,
                  noise: Noise, seeds) -> Trajectory:
    """Closed loop of a block of episodes: batched when noise-free, one episode per seed otherwise.

    ``make(index)`` returns the controller for the episodes ``index`` (an index array), so controllers
    with per-episode constants (identified NMPC) get the right rows.
    """
    if not noise.active:
        return closed_loop(make(np.arange(len(plants))), plants, refs, initial=initial)
    runs = [closed_loop(make(np.array([i])), plants[i], refs[i:i + 1],
                        initial=InitialConditions(initial.x0[i:i + 1], initial.u_prev[i:i + 1]),
                        noise=noise, seed=int(seeds[i]))
            for i in range(len(plants))]
    return _concat(runs, runs[0].name)


def _nmpc_task(name, theta, refs, x0, u_prev, identified_theta, noise, seeds, nmpc_options):
    """Worker entry: one block of NMPC episodes (module-level so it pickles)."""
    import torch

    torch.set_num_threads(1)

    options = dict(nmpc_options)
    preview = options.pop("preview", None)

    def make(index):
        identified = None if identified_theta is None else PlantBatch(identified_theta[index])
        kw = dict(options, preview=refs[index]) if preview is True else dict(options, preview=preview)
        return make_controller(name, identified=identified, **kw)  # the solver is cached

    return _run_episodes(make, PlantBatch(theta), refs, InitialConditions(x0, u_prev), noise, seeds)


def _blocks(n: int, workers: int) -> list[np.ndarray]:
    size = max(1, math.ceil(n / (4 * workers)))
    return [np.arange(i, min(n, i + size)) for i in range(0, n, size)]



@dataclass(frozen=True)
class _Episodes:
    """What every controller of one comparison runs on: ``B`` plants, ``(B, N)`` references [%], the
    initial condition, the noise and one noise seed per episode."""

    plants: PlantBatch
    refs: np.ndarray
    initial: InitialConditions
    noise: Noise
    seeds: list

    def __len__(self) -> int:
        return len(self.plants)

    def block(self, index: np.ndarray, identified_theta=None) -> tuple:
        """The episodes ``index`` as picklable arguments of :func:`_nmpc_task` (after the name)."""
        return (self.plants.theta[index], self.refs[index], self.initial.x0[index], self.initial.u_prev[index],
                None if identified_theta is None else identified_theta[index], self.noise,
                [self.seeds[i] for i in index])


def _episodes(plants, references, noise, seed, initial) -> _Episodes:
    """Check the inputs of :func:`compare` and broadcast them to one row per episode."""
    if not isinstance(plants, PlantBatch):
        raise TypeError(f"plants must be a PlantBatch (see ctxctrl.sample_plants); got {type(plants).__name__}")
    noise = Noise() if noise is None else noise
    refs = check_reference(references)
    n = len(plants)
    if refs.shape[0] not in (1, n):
        raise ValueError(f"references have {refs.shape[0]} rows for {n} plants: give 1 or {n}")
    refs = np.broadcast_to(refs, (n, refs.shape[1])).copy()
    initial = (paper_initial_conditions(n) if initial is None else initial).broadcast(n)
    return _Episodes(plants, refs, initial, noise, [_sub_seed(seed, 7, i) for i in range(n)])


class _Progress:
    """Counts finished work items and reports ``progress(done / total, message)``."""

    def __init__(self, report: ProgressCallback | None, total: int):
        self.report = report or (lambda fraction, message: None)
        self.total, self.done = max(total, 1), 0

    def tick(self, message: str) -> None:
        self.done += 1
        self.report(self.done / self.total, message)


class _InProcess:
    """The part of an executor :func:`compare` uses, running each task at once in this process."""

    def submit(self, fn, *args) -> Future:
        fut = Future()
        fut.set_result(fn(*args))
        return fut

    def shutdown(self, cancel_futures: bool = False) -> None:
        pass


def _run_local(names, episodes: _Episodes, contextual_path, contextual_device, notes, progress) -> dict:
    """PID and contextual controllers, batched in this process; a contextual controller that does not load
    is skipped with a note."""
    out = {}
    for nm in names:
        if nm == "contextual":
            ctrl, note = contextual_status(contextual_path, contextual_device)
            if ctrl is None:
                notes.append(note)
                progress.tick(note)
                continue
        else:
            ctrl = make_controller(nm)
        out[nm] = _run_episodes(lambda index, c=ctrl: c, episodes.plants, episodes.refs, episodes.initial,
                                episodes.noise, episodes.seeds)
        progress.tick(f"{nm}: {len(episodes)}/{len(episodes)} episodes")
    return out


def compare(controllers: Sequence[str], plants: PlantBatch, references, *, noise: Noise | None = None,
            seed: int | None = 0, initial: InitialConditions | None = None, title: str = "comparison",
            workers: int | None = None, contextual_path=None, contextual_device: str = "cpu",
            identification: dict | None = None, nmpc_options: dict | None = None,
            progress: ProgressCallback | None = None, settings: dict | None = None) -> ComparisonResult:
    """Run named controllers on the same plants, references and noise; the core of every experiment.

    Parameters
    ----------
    controllers : sequence of str
        Names (see :func:`make_controller`); duplicates are ignored.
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
        Checkpoint of the contextual controller.
    contextual_device : str
        Where the contextual controller runs: ``"cpu"`` (default), ``"cuda"`` or ``"cuda:N"``.
    identification : dict, optional
        Keyword arguments of :func:`ctxctrl.identify.identify` for the ``nmpc-id-*`` controllers
        (default: the paper's recipe with the experiment's noise).
    nmpc_options : dict, optional
        Extra :class:`~ctxctrl.controllers.nmpc.NMPC` options for every NMPC; ``preview=True`` gives each
        NMPC episode its own true future reference.
    progress : callable, optional
        ``progress(fraction_done, message)``.
    settings : dict, optional
        Extra entries of the result's ``settings`` (what produced it).

    Returns
    -------
    ComparisonResult
        One Trajectory per controller that ran, in the order asked; ``notes`` say which were skipped and why.
    """
    names = list(dict.fromkeys(controllers))
    if not names:
        raise ValueError("controllers is empty; allowed names: " + ", ".join(CONTROLLER_NAMES))
    kinds = {name: parse_controller_name(name)[0] for name in names}
    workers = check_int("workers (NMPC worker processes)", default_workers() if workers is None else workers)
    episodes = _episodes(plants, references, noise, seed, initial)
    n = len(episodes)
    nmpc_options = dict(nmpc_options or {})
    oracle = [nm for nm in names if kinds[nm] == "nmpc-oracle"]
    identified = [nm for nm in names if kinds[nm] == "nmpc-id"]
    local = [nm for nm in names if kinds[nm] in ("pid", "contextual")]
    blocks = _blocks(n, workers)
    progress = _Progress(progress, (len(oracle) + len(identified)) * len(blocks) + len(local) + bool(identified))
    notes: list[str] = []
    pool = (ProcessPoolExecutor(max_workers=workers, mp_context=_mp_context())
            if workers > 1 and (oracle or identified) else _InProcess())
    pending: dict[str, list[Future]] = {}

    def submit(nm, identified_theta=None):
        pending[nm] = []
        for index in blocks:
            pending[nm].append(pool.submit(_nmpc_task, nm, *episodes.block(index, identified_theta), nmpc_options))
            if isinstance(pool, _InProcess):
                progress.tick(f"{nm}: {index[-1] + 1}/{n} episodes")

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
                    progress.tick(f"{nm}: {sum(t.batch_size for t in parts)}/{n} episodes")
            runs[nm] = _concat(parts, parts[0].name)
    finally:
        pool.shutdown(cancel_futures=True)
    info = dict(settings or {})
    info.update(title=title, controllers=names, n_plants=n, length=int(episodes.refs.shape[1]), seed=seed,
                process_var=episodes.noise.process_var, measurement_var=episodes.noise.measurement_var,
                workers=workers)
    return ComparisonResult(title=title, trajectories={runs[nm].name: runs[nm] for nm in names if nm in runs},
                            plants=plants, settings=info, identification=ident, notes=notes)


def _identify(episodes: _Episodes, seed, identification: dict | None, progress: _Progress):
    """Grey-box identification of every episode's plant, with the experiment's noise (nmpc-id controllers)."""
    from .identify import identify

    kwargs = {"noise": episodes.noise, "seed": _sub_seed(seed, 11), **(identification or {})}
    ident = identify(episodes.plants, **kwargs)
    progress.tick(f"identified {len(episodes)} plants (fresh RMSE {ident.pooled_fresh_rmse:.3f} %)")
    return ident


def _mp_context():
    import multiprocessing

    # fork where available: spawn/forkserver re-import the caller's __main__, which breaks plain scripts
    # without a main guard and Streamlit pages; workers set torch to one thread before any work.
    methods = multiprocessing.get_all_start_methods()
    return multiprocessing.get_context("fork" if "fork" in methods else "spawn")


# ------------------------------------------------------------------------------------------ experiments


def paper_protocol(controllers: Sequence[str] = DEFAULT_CONTROLLERS, *, n_plants: int = 20, seed: int = 0,
                   noise: Noise = PAPER_NOISE, reference=None, length: int = 100, **options) -> ComparisonResult:
    """The paper's test (Sec. 5.3): ``n_plants`` fresh plants of the ±5 % class, the paper's process and
    measurement noise, ONE random step reference shared by all episodes, paper initial condition.

    ``reference`` overrides the drawn reference (``(length,)`` [%]). Other keyword arguments go to
    :func:`compare` (``workers``, ``progress``, ``contextual_path``, ``identification``, ``nmpc_options``).
    """
    check_int("n_plants", n_plants)
    check_int("length", length)
    plants = sample_plants(n_plants, 0.05, seed=_sub_seed(seed, 1))
    ref = random_step_references(1, length=length, seed=_sub_seed(seed, 2))[0] if reference is None \
        else check_reference(reference)[0]
    return compare(controllers, plants, ref, noise=noise, seed=seed, title="paper protocol",
                   settings={"perturbation": 0.05, "reference": "one random step reference, shared"}, **options)


def noise_free_comparison(controllers: Sequence[str] = DEFAULT_CONTROLLERS, *, n_plants: int = 100,
                          seed: int = 1, perturbation: float = 0.05, length: int = 100,
                          **options) -> ComparisonResult:
    """Noise-free comparison on ``n_plants`` held-out plants, each with its own random step reference."""
    check_int("n_plants", n_plants)
    check_int("length", length)
    plants = sample_plants(n_plants, perturbation, seed=_sub_seed(seed, 1))
    refs = random_step_references(n_plants, length=length, seed=_sub_seed(seed, 2))
    return compare(controllers, plants, refs, noise=Noise(), seed=seed, title="noise-free comparison",
                   settings={"perturbation": perturbation}, **options)


def check_levels(levels) -> tuple[float, ...]:
    """Perturbation levels of a robustness map as a tuple of floats; ValueError unless they are distinct
    real fractions in [0, ``MAX_PERTURBATION``] (0.2 = ±20 %; a repeated level would merge table rows)."""
    try:
        values = tuple(levels)
    except TypeError:
        raise ValueError(f"levels must be a sequence of perturbation fractions; got {levels!r}") from None
    ok = all(isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))
             and math.isfinite(v) and 0 <= v <= MAX_PERTURBATION for v in values)
    if not values or not ok:
        raise ValueError(f"levels must be perturbation fractions in [0, {MAX_PERTURBATION}] (0.2 = ±20 %); "
                         f"got {levels!r}")
    values = tuple(float(v) for v in values)
    repeated = sorted({v for v in values if values.count(v) > 1})
    if repeated:
        raise ValueError(f"levels must be distinct; {[f'{v * 100:g} %' for v in repeated]} given more than once")
    return values


def robustness_map(controllers: Sequence[str] = DEFAULT_CONTROLLERS, *, levels: Sequence[float] = ROBUSTNESS_LEVELS,
                   n_plants: int = 50, seed: int = 2, length: int = 100, noise: Noise | None = None,
                   progress: ProgressCallback | None = None, **options) -> RobustnessResult:
    """M-RMSE of each controller vs the perturbation level of the 19 constants (noise-free by default).

    Each level draws ``n_plants`` plants ``nominal * (1 + U[-p, p])``; the references are the same at every
    level (so only the plants change). Levels are distinct fractions in [0, ``MAX_PERTURBATION``] = [0, 0.5]
    (0.2 = ±20 %).
    """
    check_int("n_plants", n_plants)
    levels = check_levels(levels)
    refs = random_step_references(n_plants, length=length, seed=_sub_seed(seed, 2))
    results, notes = [], []
    for j, level in enumerate(levels):
        plants = sample_plants(n_plants, level, seed=_sub_seed(seed, 1, j))
        sub = None if progress is None else (
            lambda f, msg, j=j, level=level: progress((j + f) / len(levels), f"±{level * 100:g} %: {msg}"))
        res = compare(controllers, plants, refs, noise=noise, seed=_sub_seed(seed, 3, j),
                      title=f"robustness ±{level * 100:g} %", progress=sub,
                      settings={"perturbation": level}, **options)
        results.append(res)
        notes.extend(n for n in res.notes if n not in notes)
    return RobustnessResult(levels=levels, results=tuple(results),
                            settings={"levels": list(levels), "n_plants": n_plants, "seed": seed,
                                      "length": length, "controllers": list(controllers)}, notes=notes)


# ------------------------------------------------------------------------------------------------- CLI

SECTIONS = tuple(SECTION_PREFIX)  #: ("paper", "noise-free", "robustness")


def configure_parser(parser) -> None:
    """Arguments of ``ctxctrl evaluate``."""
    parser.add_argument("--out", default="results/evaluate", help="output folder (JSON, CSV, HTML)")
    parser.add_argument("--sections", default=",".join(SECTIONS),
                        help=f"comma-separated subset of {', '.join(SECTIONS)}")
    parser.add_argument("--controllers", default=",".join(DEFAULT_CONTROLLERS),
                        help="comma-separated names: contextual, pid, nmpc-oracle-<N>, nmpc-id-<N>")
    parser.add_argument("--seed", type=int, default=0, help="base seed; each section derives its own")
    parser.add_argument("--paper-plants", type=int, default=20, help="plants of the paper protocol")
    parser.add_argument("--noise-free-plants", type=int, default=100, help="plants of the noise-free comparison")
    parser.add_argument("--robustness-plants", type=int, default=50, help="plants per perturbation level")
    parser.add_argument("--levels", default=",".join(f"{v * 100:g}" for v in ROBUSTNESS_LEVELS),
                        help="perturbation levels of the robustness map [± %%], comma-separated")
    parser.add_argument("--length", type=int, default=100, help="episode length [samples of 1 s]")
    parser.add_argument("--workers", type=int, default=None,
                        help=f"NMPC worker processes (default min(2, cpu count) = {default_workers()})")
    parser.add_argument("--contextual", default=None, help="checkpoint of the contextual controller")
    parser.add_argument("--device", default="cpu", help="where the contextual controller runs: cpu, cuda or cuda:N")
    parser.add_argument("--state-estimate", default="true", choices=("true", "ekf"),
                        help="NMPC initial state: the true plant state (paper) or an EKF on the measurement")
    parser.add_argument("--preview", action="store_true",
                        help="NMPC sees the true future reference (default: reference held over the horizon)")
    parser.add_argument("--no-html", action="store_true", help="skip the HTML figures")


def _split(text: str) -> list[str]:
    return [s.strip() for s in str(text).split(",") if s.strip()]


def _check_args(args) -> dict:
    """Everything ``ctxctrl evaluate`` needs, checked before ``--out`` is touched: sections, controller
    names, numbers in range, the device, and that a contextual checkpoint given with ``--contextual``
    loads. Returns the parsed pieces; ValueError naming the argument otherwise."""
    from .controllers.contextual import check_device

    sections = _split(args.sections)
    bad = [s for s in sections if s not in SECTIONS]
    if bad or not sections:
        raise ValueError(f"--sections: unknown {bad or sections}; allowed: {', '.join(SECTIONS)}")
    sections = list(dict.fromkeys(sections))
    controllers = list(dict.fromkeys(_split(args.controllers)))
    if not controllers:
        raise ValueError(f"--controllers is empty; allowed: contextual, pid, nmpc-oracle-<N>, nmpc-id-<N>")
    for name in controllers:
        parse_controller_name(name)
    try:
        levels = [float(v) / 100 for v in _split(args.levels)]
    except ValueError:
        raise ValueError(f"--levels must be numbers in % separated by commas; got {args.levels!r}") from None
    if "robustness" in sections:
        try:
            check_levels(levels)
        except ValueError:
            raise ValueError(f"--levels must be distinct perturbation levels in [0, {MAX_PERTURBATION * 100:g}] %, "
                             f"comma-separated; got {args.levels!r}") from None
    plants = {"paper": ("--paper-plants", args.paper_plants), "noise-free": ("--noise-free-plants", args.noise_free_plants),
              "robustness": ("--robustness-plants", args.robustness_plants)}
    for section in sections:
        check_int(*plants[section])
    check_int("--length [samples]", args.length)
    if args.workers is not None:
        check_int("--workers", args.workers)
    check_device(args.device)  # a bad --device is an error, not a skipped controller
    contextual = None
    if "contextual" in controllers:
        ctrl, note = contextual_status(args.contextual, args.device)
        if ctrl is None and args.contextual is not None:
            raise ValueError(f"--contextual {args.contextual}: {note.split(': ', 1)[-1]}; nothing was written")
        if ctrl is None and controllers == ["contextual"]:
            raise ValueError(f"no controller to run: {note}")
        contextual = note or None
    return {"sections": sections, "controllers": controllers, "levels": levels, "contextual_note": contextual}


def _run_section(section: str, args, checked: dict, common: dict, progress, folder: Path):
    """Run one section and save its files into ``folder``; returns ``(result, paths by kind)``."""
    controllers = checked["controllers"]
    prefix = SECTION_PREFIX[section]
    if section == "paper":
        res = paper_protocol(controllers, n_plants=args.paper_plants, seed=args.seed, progress=progress, **common)
    elif section == "noise-free":
        res = noise_free_comparison(controllers, n_plants=args.noise_free_plants, seed=args.seed + 1,
                                    progress=progress, **common)
    else:
        res = robustness_map(controllers, levels=checked["levels"], n_plants=args.robustness_plants,
                             seed=args.seed + 2, progress=progress, **common)
    return res, res.save(folder, prefix, html=not args.no_html)


def _section_text(res) -> str:
    text = res.markdown()
    if getattr(res, "identification", None) is not None:
        s = res.identification.summary()
        text += (f"\n\nidentification ({s['plants']} plants): fresh-data RMSE {s['fresh RMSE pooled [%]']:.4f} % "
                 f"(paper {s['paper fresh RMSE [%]']}), noise-free prediction RMSE "
                 f"{s['fresh RMSE noise-free pooled [%]']:.4f} % (nominal model "
                 f"{s['nominal model fresh RMSE noise-free pooled [%]']:.4f} %)")
    return text


def run(args) -> int:
    """``ctxctrl evaluate``: check every argument, run the chosen sections, swap the files into ``--out``.

    Nothing in ``--out`` changes until every section has run and every file is written (see
    :mod:`ctxctrl.evalfolder`); sections not chosen keep their files; a second concurrent run into the same
    ``--out`` is refused.
    """
    import sys
    import time

    checked = _check_args(args)
    if checked["contextual_note"]:
        print(f"note: {checked['contextual_note']}")
    common = dict(workers=args.workers, contextual_path=args.contextual, contextual_device=args.device,
                  length=args.length,
                  nmpc_options={"state_estimate": args.state_estimate, **({"preview": True} if args.preview else {})})

    def progress(fraction, message):
        if not os.environ.get("CTXCTRL_QUIET"):
            print(f"\r  [{fraction * 100:5.1f} %] {message[:90]:<90}", end="", file=sys.stderr, flush=True)

    printed = []
    with evalfolder.writing(args.out, checked["sections"]) as staged:
        staged.set_args({k: v for k, v in vars(args).items() if not k.startswith("_")})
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
