"""Evaluation: the paper's protocol, a noise-free comparison and a robustness map, as result objects.

Library API (the dashboard and the CLI call the same functions)::

    from ctxctrl import evaluate
    res = evaluate.paper_protocol(controllers=("pid", "nmpc-oracle-10"), seed=0, progress=cb)
    res.summary_frame(); res.boxplot_figure(); res.responses_figure(); res.band_figure(); res.save("out/")
    evaluate.noise_free_comparison(...)   # many held-out plants and random references, no noise
    evaluate.robustness_map(...)          # error vs perturbation level of the plant class -> RobustnessResult

Controllers are named (:data:`CONTROLLER_NAMES`, :func:`make_controller`): ``"contextual"``, ``"pid"``,
``"nmpc-oracle-<N>"`` and ``"nmpc-id-<N>"`` for any horizon ``N >= 1``. The contextual controller is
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

import json
import math
import os
import re
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from .controllers.nmpc import NMPC
from .controllers.pid import PID
from .plant import InitialConditions, PlantBatch, paper_initial_conditions, sample_plants
from .references import check_reference, random_step_references
from .results import Trajectory, comparison_figure, metrics_frame as _metrics_frame
from .simulate import PAPER_NOISE, Noise, closed_loop
from .settings import check_int

__all__ = [
    "CONTROLLER_NAMES", "DEFAULT_CONTROLLERS", "ROBUSTNESS_LEVELS", "make_controller", "parse_controller_name",
    "contextual_status", "default_workers", "compare", "paper_protocol", "noise_free_comparison",
    "robustness_map", "ComparisonResult", "RobustnessResult", "configure_parser", "run",
]

#: The standard controller set of the evaluation (any ``nmpc-oracle-<N>`` / ``nmpc-id-<N>`` also works).
CONTROLLER_NAMES = ("contextual", "nmpc-oracle-5", "nmpc-oracle-10", "nmpc-id-5", "nmpc-id-10", "pid")
DEFAULT_CONTROLLERS = CONTROLLER_NAMES
ROBUSTNESS_LEVELS = (0.0, 0.05, 0.10, 0.15, 0.20, 0.25)  #: perturbation levels of the map (0.05 = ±5 %)
_NMPC_RE = re.compile(r"^nmpc-(oracle|id)-(-?\d+)$")

ProgressCallback = Callable[[float, str], None]  #: ``progress(fraction_done in [0, 1], message)``


# ------------------------------------------------------------------------------------------ controllers


def parse_controller_name(name: str) -> tuple[str, int | None]:
    """``"nmpc-oracle-10" -> ("nmpc-oracle", 10)``, ``"pid" -> ("pid", None)``; ValueError if unknown."""
    if name in ("contextual", "pid"):
        return name, None
    m = _NMPC_RE.match(str(name))
    if m:
        horizon = int(m.group(2))
        if horizon < 1:
            raise ValueError(f"controller {name!r}: the NMPC horizon must be an integer >= 1; got {horizon}")
        return f"nmpc-{m.group(1)}", horizon
    raise ValueError(f"unknown controller {name!r}; allowed: contextual, pid, nmpc-oracle-<N>, nmpc-id-<N> "
                     f"(N >= 1 samples), e.g. {', '.join(CONTROLLER_NAMES)}")


def contextual_status(path=None, device: str = "cpu") -> tuple[object | None, str]:
    """``(controller, note)``: the loaded contextual controller (on ``device``), or None and why not."""
    import ctxctrl

    loader = getattr(ctxctrl, "load_controller", None)
    if loader is None:
        return None, "contextual controller skipped: ctxctrl.load_controller is not available yet"
    try:
        return loader(path, device=device), ""
    except (FileNotFoundError, ValueError, OSError, RuntimeError, KeyError) as exc:
        return None, f"contextual controller skipped: no checkpoint loaded ({type(exc).__name__}: {exc})"


def make_controller(name: str, *, identified: PlantBatch | None = None, contextual_path=None,
                    **nmpc_options):
    """Build one standard controller by name.

    Parameters
    ----------
    name : str
        ``"contextual"``, ``"pid"`` (:meth:`PID.nominal_tuned`), ``"nmpc-oracle-<N>"`` or
        ``"nmpc-id-<N>"`` (N = horizon, >= 1).
    identified : PlantBatch, optional
        Identified constants, one row per episode; required for ``nmpc-id-<N>``.
    contextual_path : path, optional
        Checkpoint of the contextual controller (None: the shipped one).
    **nmpc_options
        Passed to :class:`~ctxctrl.controllers.nmpc.NMPC` (e.g. ``state_estimate="ekf"``).

    Raises
    ------
    ValueError
        Unknown name, bad horizon, missing identified constants, or an unavailable contextual controller.
    """
    kind, horizon = parse_controller_name(name)
    if kind == "pid":
        return PID.nominal_tuned(name="PID")
    if kind == "contextual":
        ctrl, note = contextual_status(contextual_path)
        if ctrl is None:
            raise ValueError(note)
        return ctrl
    if kind == "nmpc-oracle":
        return NMPC(horizon, "oracle", **nmpc_options)
    if identified is None:
        raise ValueError(f"controller {name!r} needs identified constants: pass identified=PlantBatch "
                         "(see ctxctrl.identify.identify)")
    return NMPC(horizon, identified, **nmpc_options)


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


def compare(controllers: Sequence[str], plants: PlantBatch, references, *, noise: Noise | None = None,
            seed: int | None = 0, initial: InitialConditions | None = None, title: str = "comparison",
            workers: int | None = None, contextual_path=None, contextual_device: str = "cpu",
            identification: dict | None = None, nmpc_options: dict | None = None,
            progress: ProgressCallback | None = None, settings: dict | None = None) -> "ComparisonResult":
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
    """
    from .identify import identify

    names = list(dict.fromkeys(controllers))
    if not names:
        raise ValueError("controllers is empty; allowed names: " + ", ".join(CONTROLLER_NAMES))
    parsed = {name: parse_controller_name(name) for name in names}
    workers = default_workers() if workers is None else workers
    check_int("workers (NMPC worker processes)", workers)
    if not isinstance(plants, PlantBatch):
        raise TypeError(f"plants must be a PlantBatch (see ctxctrl.sample_plants); got {type(plants).__name__}")
    noise = Noise() if noise is None else noise
    refs = check_reference(references)
    n = len(plants)
    if refs.shape[0] not in (1, n):
        raise ValueError(f"references have {refs.shape[0]} rows for {n} plants: give 1 or {n}")
    refs = np.broadcast_to(refs, (n, refs.shape[1])).copy()
    initial = (paper_initial_conditions(n) if initial is None else initial).broadcast(n)
    seeds = [_sub_seed(seed, 7, i) for i in range(n)]
    nmpc_options = dict(nmpc_options or {})
    report = progress or (lambda fraction, message: None)
    notes: list[str] = []

    nmpc = [nm for nm in names if parsed[nm][0].startswith("nmpc")]
    local = [nm for nm in names if nm not in nmpc]
    blocks = _blocks(n, workers)
    total = len(nmpc) * len(blocks) + len(local) + (1 if any(parsed[nm][0] == "nmpc-id" for nm in nmpc) else 0)
    done = 0

    def tick(message):
        nonlocal done
        done += 1
        report(done / max(total, 1), message)

    ident = None
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=_mp_context()) if workers > 1 and nmpc else None
    futures: dict[str, list] = {}
    results: dict[str, list] = {}

    def submit(nm, identified_theta):
        for idx in blocks:
            args = (nm, plants.theta[idx], refs[idx], initial.x0[idx], initial.u_prev[idx],
                    None if identified_theta is None else identified_theta[idx], noise,
                    [seeds[i] for i in idx], nmpc_options)
            if pool is None:
                results.setdefault(nm, []).append(_nmpc_task(*args))
                tick(f"{nm}: {sum(len(b) for b in blocks[:len(results[nm])])}/{n} episodes")
            else:
                futures.setdefault(nm, []).append(pool.submit(_nmpc_task, *args))

    try:
        for nm in nmpc:
            if parsed[nm][0] == "nmpc-oracle":
                submit(nm, None)
        if any(parsed[nm][0] == "nmpc-id" for nm in nmpc):
            kwargs = {"noise": noise, "seed": _sub_seed(seed, 11), **(identification or {})}
            ident = identify(plants, **kwargs)
            tick(f"identified {n} plants (fresh RMSE {ident.pooled_fresh_rmse:.3f} %)")
            for nm in nmpc:
                if parsed[nm][0] == "nmpc-id":
                    submit(nm, ident.identified.theta)
        trajectories: dict[str, Trajectory] = {}
        for nm in local:
            if parsed[nm][0] == "contextual":
                ctrl, note = contextual_status(contextual_path, contextual_device)
                if ctrl is None:
                    notes.append(note)
                    tick(note)
                    continue
            else:
                ctrl = make_controller(nm)
            trajectories[nm] = _run_episodes(lambda index, c=ctrl: c, plants, refs, initial, noise, seeds)
            tick(f"{nm}: {n}/{n} episodes")
        for nm, futs in futures.items():
            for fut in futs:
                results.setdefault(nm, []).append(fut.result())
                tick(f"{nm}: {sum(t.batch_size for t in results[nm])}/{n} episodes")
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    for nm in nmpc:
        parts = results[nm]
        trajectories[nm] = _concat(parts, parts[0].name)
    ordered = {trajectories[nm].name: trajectories[nm] for nm in names if nm in trajectories}
    info = dict(settings or {})
    info.update(title=title, controllers=names, n_plants=n, length=int(refs.shape[1]), seed=seed,
                process_var=noise.process_var, measurement_var=noise.measurement_var, workers=workers)
    return ComparisonResult(title=title, trajectories=ordered, plants=plants, settings=info,
                            identification=ident, notes=notes)


def _mp_context():
    import multiprocessing

    # fork where available: spawn/forkserver re-import the caller's __main__, which breaks plain scripts
    # without a main guard and Streamlit pages; workers set torch to one thread before any work.
    methods = multiprocessing.get_all_start_methods()
    return multiprocessing.get_context("fork" if "fork" in methods else "spawn")


# ------------------------------------------------------------------------------------------- results


def _markdown(frame, floatfmt: str = "{:.4g}") -> str:
    """A pandas frame as a GitHub markdown table (no extra dependency)."""
    cols = list(frame.columns)
    def fmt(v):
        if isinstance(v, (float, np.floating)):
            if not np.isfinite(v):
                return "–" if np.isnan(v) else str(v)
            return str(int(v)) if float(v).is_integer() and abs(v) < 1e9 else floatfmt.format(v)
        return str(v)

    lines = ["| " + " | ".join(map(str, cols)) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(fmt(v) for v in row) + " |" for row in frame.itertuples(index=False)]
    return "\n".join(lines)


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    return obj


@dataclass(frozen=True)
class ComparisonResult:
    """Controllers run on the same episodes: trajectories, metrics, the paper's figures, files."""

    title: str                            #: experiment name
    trajectories: dict                    #: controller display name -> Trajectory (same episodes)
    plants: PlantBatch                    #: the plants of the episodes
    settings: dict = field(default_factory=dict)  #: what produced it (seeds, sizes, noise)
    identification: object = None         #: IdentificationResult of the nmpc-id controllers, if any
    notes: list = field(default_factory=list)  #: e.g. why the contextual controller was skipped

    def metrics_frame(self):
        """Per-episode metrics of every controller (M-RMSE, ε, infeasible solves, time per step)."""
        import pandas as pd

        frame = _metrics_frame(self.trajectories.values()) if self.trajectories else pd.DataFrame()
        if "infeasible solves" not in frame:
            frame["infeasible solves"] = np.nan
        return frame

    to_frame = metrics_frame

    def summary_frame(self):
        """One row per controller: mean / median / std of M-RMSE and ε [%] over the episodes that did not
        diverge, the number that diverged (plant left its physical range), infeasible solves (total and
        episodes with any), mean time per control step [ms]."""
        import pandas as pd

        rows = []
        for name, t in self.trajectories.items():
            ok = ~t.diverged
            m, e = t.m_rmse[ok], t.matching_error[ok]
            if not np.any(ok):
                m = e = np.array([np.nan])
            inf = np.asarray(t.episode_info.get("infeasible solves", np.full(t.batch_size, np.nan)), float)
            rows.append({"controller": name, "episodes": t.batch_size,
                         "M-RMSE mean [%]": float(np.mean(m)), "M-RMSE median [%]": float(np.median(m)),
                         "M-RMSE std [%]": float(np.std(m)), "ε mean [%]": float(np.mean(e)),
                         "ε median [%]": float(np.median(e)), "diverged": int(t.diverged.sum()),
                         "infeasible solves": float(np.nansum(inf)) if np.any(np.isfinite(inf)) else np.nan,
                         "episodes with infeasible": int(np.sum(inf > 0)) if np.any(np.isfinite(inf)) else np.nan,
                         "time per step [ms]": t.step_time_ms})
        return pd.DataFrame(rows)

    def markdown(self) -> str:
        """Summary table as markdown, with the notes below it."""
        text = _markdown(self.summary_frame())
        return text + "".join(f"\n\n_{note}_" for note in self.notes)

    def boxplot_figure(self, metric: str = "ε [%]"):
        """Boxplots of a per-episode metric per controller (paper Fig. 4 uses ε)."""
        import plotly.graph_objects as go

        frame = self.metrics_frame()
        if metric not in frame:
            raise ValueError(f"metric must be one of 'ε [%]', 'M-RMSE [%]'; got {metric!r}")
        fig = go.Figure()
        for name, group in frame.groupby("controller", sort=False):
            fig.add_box(y=group[metric].replace(np.inf, np.nan), name=name, boxpoints="all", jitter=0.3)
        fig.update_layout(title=f"{self.title}: {metric} per episode", yaxis_title=metric, showlegend=False)
        return fig

    def responses_figure(self, episodes=(0, 1, 2)):
        """Closed-loop responses of every controller on a few episodes (paper Fig. 5), one figure."""
        import plotly.graph_objects as go  # noqa: F401  (plotly required)
        from plotly.subplots import make_subplots

        eps = [e for e in np.atleast_1d(episodes) if e < len(self.plants)]
        fig = make_subplots(rows=len(eps), cols=1, shared_xaxes=True, vertical_spacing=0.04,
                            subplot_titles=[f"episode {e}" for e in eps])
        for row, ep in enumerate(eps, start=1):
            sub = comparison_figure(list(self.trajectories.values()), episodes=[ep])
            for trace in sub.data:
                if trace.yaxis in (None, "y"):  # the X2 panel of comparison_figure
                    trace.showlegend = row == 1
                    fig.add_trace(trace, row=row, col=1)
            fig.update_yaxes(title_text="X2 [%]", row=row, col=1)
        fig.update_xaxes(title_text="time [s]", row=len(eps), col=1)
        fig.update_layout(title=f"{self.title}: responses", height=260 * len(eps) + 120)
        return fig

    def band_figure(self):
        """Mean (line) and ± one standard deviation (band) of each controller's output over the episodes,
        against the mean reference and y_d (paper Fig. 6), one panel per controller."""
        from plotly.subplots import make_subplots

        names = list(self.trajectories)
        fig = make_subplots(rows=len(names), cols=1, shared_xaxes=True, vertical_spacing=0.04,
                            subplot_titles=names)
        for row, name in enumerate(names, start=1):
            t = self.trajectories[name]
            ts = t.time_s
            mean, std = np.nanmean(t.y_true, 0), np.nanstd(t.y_true, 0)
            first = row == 1
            fig.add_scatter(x=np.concatenate([ts, ts[::-1]]), y=np.concatenate([mean + std, (mean - std)[::-1]]),
                            fill="toself", fillcolor="rgba(31,119,180,0.2)", line=dict(width=0),
                            name="X2 ± std", legendgroup="band", showlegend=first, row=row, col=1)
            fig.add_scatter(x=ts, y=mean, name="X2 mean", legendgroup="mean", showlegend=first,
                            line=dict(color="#1f77b4"), row=row, col=1)
            fig.add_scatter(x=ts, y=t.y_d.mean(0), name="y_d mean", legendgroup="yd", showlegend=first,
                            line=dict(color="gray", dash="dash"), row=row, col=1)
            fig.add_scatter(x=ts, y=t.r.mean(0), name="r mean", legendgroup="r", showlegend=first,
                            line=dict(color="black", dash="dot", shape="hv", width=1), row=row, col=1)
            fig.update_yaxes(title_text="X2 [%]", row=row, col=1)
        fig.update_xaxes(title_text="time [s]", row=len(names), col=1)
        fig.update_layout(title=f"{self.title}: mean ± std over {len(self.plants)} episodes",
                          height=230 * len(names) + 120)
        return fig

    def figures(self) -> dict:
        """All figures by name: boxplot, responses, bands (and identification if any)."""
        figs = {"boxplot": self.boxplot_figure(), "responses": self.responses_figure(), "bands": self.band_figure()}
        if self.identification is not None:
            figs["identification"] = self.identification.figure()
        return figs

    def to_dict(self) -> dict:
        """JSON-ready: settings, notes, summary rows, per-episode metrics, identification summary."""
        out = {"title": self.title, "settings": self.settings, "notes": list(self.notes),
               "summary": self.summary_frame().to_dict(orient="records"),
               "episodes": self.metrics_frame().to_dict(orient="records")}
        if self.identification is not None:
            out["identification"] = self.identification.summary()
        return _jsonable(out)

    def save(self, folder, prefix: str | None = None, html: bool = True) -> dict:
        """Write ``<prefix>.json``, ``<prefix>_summary.csv``, ``<prefix>_episodes.csv`` and ``<prefix>.html``
        (all figures, Plotly from its CDN) into ``folder``; returns the paths by kind."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        prefix = prefix or re.sub(r"[^a-z0-9]+", "_", self.title.lower()).strip("_")
        paths = {"json": folder / f"{prefix}.json", "summary_csv": folder / f"{prefix}_summary.csv",
                 "episodes_csv": folder / f"{prefix}_episodes.csv"}
        paths["json"].write_text(json.dumps(self.to_dict(), indent=1, ensure_ascii=False))
        self.summary_frame().to_csv(paths["summary_csv"], index=False)
        self.metrics_frame().to_csv(paths["episodes_csv"], index=False)
        if self.identification is not None:
            paths["identification_csv"] = folder / f"{prefix}_identification.csv"
            self.identification.to_frame().to_csv(paths["identification_csv"], index=False)
        if html:
            paths["html"] = folder / f"{prefix}.html"
            _write_html(paths["html"], self.title, self.markdown(), self.figures())
        return paths


def _write_html(path: Path, title: str, summary_md: str, figures: dict) -> None:
    import html as html_lib

    parts = [f"<html><head><meta charset='utf-8'><title>{html_lib.escape(title)}</title></head><body>",
             f"<h1>{html_lib.escape(title)}</h1><pre>{html_lib.escape(summary_md)}</pre>"]
    for i, (name, fig) in enumerate(figures.items()):
        parts.append(f"<h2>{html_lib.escape(name)}</h2>")
        parts.append(fig.to_html(full_html=False, include_plotlyjs="cdn" if i == 0 else False))
    parts.append("</body></html>")
    path.write_text("\n".join(parts), encoding="utf-8")


@dataclass(frozen=True)
class RobustnessResult:
    """Error of each controller vs the perturbation level of the plant class (one comparison per level)."""

    levels: tuple           #: perturbation levels (0.05 = ±5 %)
    results: tuple          #: ComparisonResult per level, same order
    settings: dict = field(default_factory=dict)
    notes: list = field(default_factory=list)

    def to_frame(self):
        """Per-episode metrics with a ``perturbation [%]`` column."""
        import pandas as pd

        frames = []
        for level, res in zip(self.levels, self.results):
            f = res.metrics_frame()
            f.insert(0, "perturbation [%]", level * 100)
            frames.append(f)
        return pd.concat(frames, ignore_index=True)

    def summary_frame(self, statistic: str = "median"):
        """Rows = perturbation [%], columns = controllers; values: ``"median"`` M-RMSE [%] over all
        episodes (a diverged one counts as inf), ``"mean"`` M-RMSE [%] over the episodes that did not
        diverge, or ``"diverged"``, the number of episodes whose plant left its physical range."""
        if statistic not in ("mean", "median", "diverged"):
            raise ValueError(f"statistic must be 'mean', 'median' or 'diverged'; got {statistic!r}")
        if statistic == "diverged":
            frame = self.to_frame()
            table = frame.pivot_table(index="perturbation [%]", columns="controller", values="diverged",
                                      aggfunc="sum", sort=False)
            table.columns.name = None
            return table.reset_index()
        frame = self.to_frame()
        if statistic == "mean":  # over episodes that stayed physical; see the "diverged" table
            frame = frame[~frame["diverged"].astype(bool)]
        table = frame.pivot_table(index="perturbation [%]", columns="controller", values="M-RMSE [%]",
                                  aggfunc=statistic, sort=False)
        table.columns.name = None
        return table.reset_index()

    def markdown(self) -> str:
        text = "M-RMSE median [%] (all episodes)\n\n" + _markdown(self.summary_frame("median"))
        text += "\n\nM-RMSE mean [%] (episodes that did not diverge)\n\n" + _markdown(self.summary_frame("mean"))
        text += "\n\ndiverged episodes (plant left its physical range)\n\n" + _markdown(self.summary_frame("diverged"))
        return text + "".join(f"\n\n_{note}_" for note in self.notes)

    def figure(self):
        """Median M-RMSE (line) and inter-quartile range (error bars) vs perturbation level."""
        import plotly.graph_objects as go

        frame = self.to_frame()
        fig = go.Figure()
        for name, g in frame.groupby("controller", sort=False):
            stats = g.groupby("perturbation [%]")["M-RMSE [%]"]
            med, q1, q3 = stats.median(), stats.quantile(0.25), stats.quantile(0.75)
            fig.add_scatter(x=med.index, y=med.values, name=name, mode="lines+markers",
                            error_y=dict(type="data", symmetric=False, array=(q3 - med).values,
                                         arrayminus=(med - q1).values))
        fig.add_vline(x=5, line_dash="dot", annotation_text="training class ±5 %")
        fig.update_layout(title="robustness: M-RMSE vs perturbation of the 19 constants",
                          xaxis_title="perturbation level [± %]", yaxis_title="M-RMSE [%] (median, IQR)",
                          yaxis_type="log")
        return fig

    def to_dict(self) -> dict:
        return _jsonable({"settings": self.settings, "notes": list(self.notes),
                          "levels": list(self.levels),
                          "summary_median": self.summary_frame("median").to_dict(orient="records"),
                          "summary_mean": self.summary_frame("mean").to_dict(orient="records"),
                          "diverged": self.summary_frame("diverged").to_dict(orient="records"),
                          "per_level": [r.summary_frame().to_dict(orient="records") for r in self.results]})

    def save(self, folder, prefix: str = "robustness", html: bool = True) -> dict:
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        paths = {"json": folder / f"{prefix}.json", "summary_csv": folder / f"{prefix}_summary.csv",
                 "episodes_csv": folder / f"{prefix}_episodes.csv"}
        paths["json"].write_text(json.dumps(self.to_dict(), indent=1, ensure_ascii=False))
        self.summary_frame().to_csv(paths["summary_csv"], index=False)
        self.to_frame().to_csv(paths["episodes_csv"], index=False)
        if html:
            paths["html"] = folder / f"{prefix}.html"
            _write_html(paths["html"], "robustness map", self.markdown(), {"M-RMSE vs perturbation": self.figure()})
        return paths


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


def robustness_map(controllers: Sequence[str] = DEFAULT_CONTROLLERS, *, levels: Sequence[float] = ROBUSTNESS_LEVELS,
                   n_plants: int = 50, seed: int = 2, length: int = 100, noise: Noise | None = None,
                   progress: ProgressCallback | None = None, **options) -> RobustnessResult:
    """M-RMSE of each controller vs the perturbation level of the 19 constants (noise-free by default).

    Each level draws ``n_plants`` plants ``nominal * (1 + U[-p, p])``; the references are the same at every
    level (so only the plants change). Levels are fractions in [0, 0.5] (0.2 = ±20 %).
    """
    check_int("n_plants", n_plants)
    levels = tuple(float(v) for v in levels)
    if not levels or any(not (np.isfinite(v) and 0 <= v <= 0.5) for v in levels):
        raise ValueError(f"levels must be perturbation fractions in [0, 0.5] (0.2 = ±20 %); got {levels}")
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

SECTIONS = ("paper", "noise-free", "robustness")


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


def run(args) -> int:
    """``ctxctrl evaluate``: run the chosen sections, write files into ``--out``, print summary tables."""
    import sys
    import time

    sections = _split(args.sections)
    bad = [s for s in sections if s not in SECTIONS]
    if bad or not sections:
        raise ValueError(f"--sections: unknown {bad or sections}; allowed: {', '.join(SECTIONS)}")
    controllers = _split(args.controllers)
    for name in controllers:
        parse_controller_name(name)
    try:
        levels = [float(v) / 100 for v in _split(args.levels)]
    except ValueError:
        raise ValueError(f"--levels must be numbers in % separated by commas; got {args.levels!r}") from None
    from .controllers.contextual import check_device

    check_device(args.device)  # a bad --device is an error, not a skipped controller
    out = Path(args.out)
    common = dict(workers=args.workers, contextual_path=args.contextual, contextual_device=args.device,
                  length=args.length,
                  nmpc_options={"state_estimate": args.state_estimate, **({"preview": True} if args.preview else {})})
    if "contextual" in controllers:
        _, note = contextual_status(args.contextual, args.device)
        if note:
            print(f"note: {note}")

    def progress(fraction, message):
        if not os.environ.get("CTXCTRL_QUIET"):
            print(f"\r  [{fraction * 100:5.1f} %] {message[:90]:<90}", end="", file=sys.stderr, flush=True)

    index, markdown = {}, []
    for section in sections:
        t0 = time.perf_counter()
        print(f"== {section} ==", flush=True)
        if section == "paper":
            res = paper_protocol(controllers, n_plants=args.paper_plants, seed=args.seed, progress=progress, **common)
            paths = res.save(out, "paper_protocol", html=not args.no_html)
        elif section == "noise-free":
            res = noise_free_comparison(controllers, n_plants=args.noise_free_plants, seed=args.seed + 1,
                                        progress=progress, **common)
            paths = res.save(out, "noise_free", html=not args.no_html)
        else:
            res = robustness_map(controllers, levels=levels, n_plants=args.robustness_plants, seed=args.seed + 2,
                                 progress=progress, **common)
            paths = res.save(out, "robustness", html=not args.no_html)
        if not os.environ.get("CTXCTRL_QUIET"):
            print(file=sys.stderr)
        text = res.markdown()
        if getattr(res, "identification", None) is not None:
            s = res.identification.summary()
            text += (f"\n\nidentification ({s['plants']} plants): fresh-data RMSE {s['fresh RMSE pooled [%]']:.4f} % "
                     f"(paper {s['paper fresh RMSE [%]']}), noise-free prediction RMSE "
                     f"{s['fresh RMSE noise-free pooled [%]']:.4f} % (nominal model "
                     f"{s['nominal model fresh RMSE noise-free pooled [%]']:.4f} %)")
        wall = time.perf_counter() - t0
        print(text)
        print(f"({wall:.0f} s; files: {', '.join(str(p) for p in paths.values())})\n", flush=True)
        markdown.append(f"## {section}\n\n{text}\n")
        index[section] = {k: str(v) for k, v in paths.items()} | {"wall_s": round(wall, 1)}
    (out / "summary.md").write_text("\n".join(markdown), encoding="utf-8")
    (out / "index.json").write_text(json.dumps({"args": {k: v for k, v in vars(args).items() if not k.startswith("_")},
                                                "sections": index}, indent=1, default=str))
    return 0
