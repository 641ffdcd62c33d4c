"""Result objects of the experiments: :class:`ComparisonResult`, the sweeps (:class:`RobustnessResult`,
:class:`NoiseSweepResult`), :class:`LongRunResult` and :class:`DisturbanceResult`.

They live beside :class:`~ctxctrl.sim.trajectory.Trajectory` and, like it, know their tables (``summary_frame``,
``metrics_frame``), their markdown, their JSON (``to_dict``), their figures and their files (``save``).
:func:`markdown_table`, :func:`jsonable` and :func:`write_html` are the shared helpers (the reproduction
commands use them too). Every file is written atomically (:mod:`ctxctrl.core.safe_io`); the layout of a whole
evaluation folder is owned by :mod:`ctxctrl.evaluation.folder`.
"""

from __future__ import annotations

import functools
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..controllers import names as display_names
from ..sim import style
from .folder import FILE_SUFFIXES
from ..core.safe_io import atomic_write_frame, atomic_write_text
from ..plants import PlantBatch
from ..sim.references import hold_numbers
from ..sim.trajectory import metric_column
from ..sim.trajectory import comparison_figure, metrics_frame, style_figure
from ..core.validation import check_int

__all__ = [
    "ComparisonResult",
    "RobustnessResult",
    "NoiseSweepResult",
    "LongRunResult",
    "DisturbanceResult",
    "markdown_table",
    "jsonable",
    "write_html",
    "SWITCH_ON_S",
    "SWITCH_ON_STARTS",
]

#: the first seconds of an episode that :meth:`ComparisonResult.switch_on_frame` counts as the switch-on
SWITCH_ON_S = 5
#: window starts [s] of its M-RMSE columns: the whole episode, after the switch-on, and later
SWITCH_ON_STARTS = (0, 5, 10)
#: the registry name (its kind's id) of the class's best fixed PID: the learning measures' baseline; a result's
#: trajectories carry display names, which :func:`~ctxctrl.controllers.names.display_name` derives from it in one place
FIXED_PID = "pid-fixed"
ORACLES = ("nmpc-oracle-10", "nmpc-oracle-5")  #: registry names of the oracle of the gap closed, the first present
LEARNING_STEPS = 4  #: the learning curve's last row pools this reference step and the later ones


def _built_once(method):
    """A table of a (frozen, never changed) result, built on the first call per arguments and kept on the
    instance; each call returns a copy, so a caller may change its table freely."""

    @functools.wraps(method)
    def cached(self, *args, **kwargs):
        frames = self.__dict__.setdefault("_built_frames", {})
        key = (method.__name__, args, tuple(sorted(kwargs.items())))
        if key not in frames:
            frames[key] = method(self, *args, **kwargs)
        return frames[key].copy()

    return cached


def markdown_table(frame, floatfmt: str = "{:.4g}") -> str:
    """A pandas frame as a GitHub markdown table (no extra dependency); NaN shows as "–"."""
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


def jsonable(obj):
    """``obj`` with numpy scalars/arrays as plain Python and non-finite floats as None (valid JSON)."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    return obj


def _result_dict(result, **frames) -> dict:
    """A result as JSON: its title, settings and notes, then each of ``frames`` (name -> DataFrame) as rows."""
    out = {"title": result.title, "settings": result.settings, "notes": list(result.notes)}
    out.update({key: frame.to_dict(orient="records") for key, frame in frames.items()})
    return jsonable(out)


@dataclass(frozen=True)
class ComparisonResult:
    """Controllers run on the same episodes: trajectories, metrics, the paper's figures, files."""

    title: str  #: experiment name
    trajectories: dict  #: controller display name -> Trajectory (same episodes)
    plants: PlantBatch  #: the plants of the episodes
    settings: dict = field(default_factory=dict)  #: what produced it (seeds, sizes, noise)
    identification: object = None  #: IdentificationResult of the nmpc-id controllers, if any
    notes: list = field(default_factory=list)  #: e.g. why the contextual controller was skipped

    @property
    def plant(self):
        """The plant class of the episodes."""
        return self.plants.plant

    @property
    def unit(self) -> str:
        """The unit of the output and of the matching errors."""
        return self.plants.plant.output.unit

    @_built_once
    def metrics_frame(self):
        """Per-episode metrics of every controller (M-RMSE, ε, infeasible solves, time per step)."""
        import pandas as pd

        frame = metrics_frame(self.trajectories.values()) if self.trajectories else pd.DataFrame()
        if "infeasible solves" not in frame:
            frame["infeasible solves"] = np.nan
        return frame

    to_frame = metrics_frame

    @_built_once
    def summary_frame(self):
        """One row per controller: mean / median / std of M-RMSE and ε (output unit) over the episodes that did not
        diverge, the number that diverged (plant left its physical range), infeasible solves (total and
        episodes with any), mean time per control step [ms]."""
        import pandas as pd

        rows, u = [], self.unit
        for name, t in self.trajectories.items():
            ok = ~t.diverged
            m, e = t.m_rmse[ok], t.matching_error[ok]
            if not np.any(ok):
                m = e = np.array([np.nan])
            inf = np.asarray(t.episode_info.get("infeasible solves", np.full(t.batch_size, np.nan)), float)
            rows.append(
                {
                    "controller": name,
                    "episodes": t.batch_size,
                    f"M-RMSE mean [{u}]": float(np.mean(m)),
                    f"M-RMSE median [{u}]": float(np.median(m)),
                    f"M-RMSE std [{u}]": float(np.std(m)),
                    f"ε mean [{u}]": float(np.mean(e)),
                    f"ε median [{u}]": float(np.median(e)),
                    "diverged": int(t.diverged.sum()),
                    "infeasible solves": float(np.nansum(inf)) if np.any(np.isfinite(inf)) else np.nan,
                    "episodes with infeasible": int(np.sum(inf > 0)) if np.any(np.isfinite(inf)) else np.nan,
                    "time per step [ms]": t.step_time_ms,
                }
            )
        return pd.DataFrame(rows)

    @property
    def length(self) -> int:
        """Samples per episode (0 without trajectories)."""
        return next((t.y.shape[1] for t in self.trajectories.values()), 0)

    def fits_switch_on(self, starts=SWITCH_ON_STARTS) -> bool:
        """Whether the episodes are long enough for :meth:`switch_on_frame` with these window ``starts`` [s]."""
        return self.length > max((*starts, SWITCH_ON_S))

    @_built_once
    def switch_on_frame(self, starts=SWITCH_ON_STARTS):
        """Where the matching error lies, one row per controller: the median M-RMSE [%] (true output) from
        each of ``starts`` [s] to the end of the episode, the median ``abs(y - y_d)`` at 1 s [%] (the first
        sample the controller's first input acts on) and the share of the squared error in the first
        ``SWITCH_ON_S`` s, over the episodes that did not diverge.

        A plant whose constants differ from the nominal ones drifts from the nominal steady state the
        episodes start at; only a controller that knows the constants beforehand (an oracle or identified
        NMPC) can hold it from the first input, so the whole-episode figure mixes switch-on and tracking."""
        import pandas as pd

        starts = tuple(check_int("start of an M-RMSE window [s]", s, 0) for s in starts)
        if not self.fits_switch_on(starts):
            raise ValueError(
                f"the episodes have {self.length} samples; every window start {list(starts)} [s] and "
                f"the {SWITCH_ON_S}-s switch-on must lie inside them"
            )
        u = self.unit
        windows = [f"M-RMSE from {start} s median [{u}]" for start in starts]
        first, share = f"abs(y - y_d) at 1 s median [{u}]", f"squared error in the first {SWITCH_ON_S} s [share]"
        rows = []
        for name, t in self.trajectories.items():
            ok = ~t.diverged
            row = dict.fromkeys(["controller", *windows, first, share], np.nan) | {"controller": name}
            if ok.any():
                err = t.y_true[ok] - t.y_d[ok]  # (episodes that did not diverge, N) [%]
                total = float(np.sum(err**2))
                row.update(zip(windows, (float(np.median(t.window_m_rmse(start)[ok])) for start in starts)))
                row[first] = float(np.median(np.abs(err[:, 1])))
                row[share] = float(np.sum(err[:, :SWITCH_ON_S] ** 2)) / total if total > 0 else np.nan
            rows.append(row)
        return pd.DataFrame(rows)

    @_built_once
    def learning_curve_frame(self, baseline: str = FIXED_PID, max_step: int = LEARNING_STEPS):
        """Whether the controllers learn in context: one row per controller and reference step of an episode (its
        1st, 2nd, ... hold of the set-point, the last row pooling ``max_step`` and later), the median over the
        episodes of the M-RMSE on that hold's samples, and the same for the 2nd and later holds pooled (``2+``).
        ``× baseline`` is that median over ``baseline``'s on the same holds (a registry name, or a display name;
        NaN without it): a
        controller that learns its plant from the context gets better, relative to a fixed controller, from the
        1st step to the later ones. Only episodes that did not diverge, in any of the controllers, count."""
        import pandas as pd

        u = self.unit
        baseline = display_names.display_name(baseline)  # what the trajectories are keyed by
        col, ratio = f"M-RMSE median [{u}]", f"× {baseline}"
        if not self.trajectories:
            return pd.DataFrame(columns=["controller", "step", "holds", col, ratio])
        first = next(iter(self.trajectories.values()))
        ok = ~np.any([t.diverged for t in self.trajectories.values()], axis=0)  # (B,) the same episodes for all
        hold = hold_numbers(first.r)  # (B, N) 1, 2, ... per sample
        groups = {str(k): (hold == k) for k in range(1, max_step)}
        groups[f"{max_step}+"] = hold >= max_step
        groups["2+"] = hold >= 2
        medians = {}
        for name, t in self.trajectories.items():
            sq = (t.y_true - t.y_d) ** 2  # (B, N)
            for step, mask in groups.items():
                has = ok & mask.any(axis=1)
                per_episode = np.sqrt(np.sum(sq * mask, axis=1)[has] / mask.sum(axis=1)[has])
                medians[name, step] = (float(np.median(per_episode)) if has.any() else np.nan, int(has.sum()))
        rows = []
        for (name, step), (value, n) in medians.items():
            base = medians.get((baseline, step), (np.nan, 0))[0]
            rows.append(
                {"controller": name, "step": step, "holds": n, col: value, ratio: value / base if base else np.nan}
            )
        return pd.DataFrame(rows)

    @_built_once
    def gap_frame(self, baseline: str = FIXED_PID, oracle: str | None = None):
        """The share of the gap from the best fixed controller to the oracle that each controller closes, on the
        median M-RMSE: ``(baseline - controller) / (baseline - oracle)`` (1: as good as the oracle, 0: no better than
        ``baseline``, negative: worse), beside ``controller / baseline``. ``oracle`` defaults to the oracle NMPC of the
        longest horizon present; NaN columns where either is missing. The oracle's M-RMSE is not zero: the reference
        model's feed-through puts the same unavoidable error into every controller's (docs/contextual.md)."""
        import pandas as pd

        u = self.unit
        col = f"M-RMSE median [{u}]"
        baseline = display_names.display_name(baseline)  # registry names (or display names) -> the rows' names
        frame = self.summary_frame()
        if frame.empty:
            return pd.DataFrame(columns=["controller", col, f"× {baseline}", "gap closed [share]"])
        median = dict(zip(frame["controller"], frame[col]))
        shown = [display_names.display_name(o) for o in ((oracle,) if oracle else ORACLES)]
        oracle = next((o for o in shown if o in median), None)
        base, best = median.get(baseline, np.nan), median.get(oracle, np.nan)
        gap = base - best
        rows = [
            {
                "controller": name,
                col: value,
                f"× {baseline}": value / base if base else np.nan,
                "gap closed [share]": (base - value) / gap if gap and np.isfinite(gap) and gap > 0 else np.nan,
            }
            for name, value in median.items()
        ]
        return pd.DataFrame(rows)

    def in_context_text(self) -> str:
        """The gap closed and the learning curve as markdown (empty without the best fixed PID among the
        controllers: nothing to measure against)."""
        fixed = display_names.display_name(FIXED_PID)
        if fixed not in self.trajectories:
            return ""
        gap = self.gap_frame()
        curve = self.learning_curve_frame()
        col = f"M-RMSE median [{self.unit}]"
        ratio = f"× {fixed}"
        wide = curve.pivot(index="controller", columns="step", values=ratio).reindex(list(self.trajectories))
        wide = wide[[c for c in curve["step"].unique()]]
        wide.columns = [f"step {c} {ratio}" for c in wide.columns]
        shown = gap.set_index("controller")[[col, ratio, "gap closed [share]"]].join(wide).reset_index()
        return (
            f"in-context learning: the share of the {fixed} → oracle gap closed (median M-RMSE), and each "
            f"controller's median M-RMSE on the 1st, 2nd, ... reference step of an episode over {fixed}'s on "
            "the same steps (2+: every step after the first)\n\n" + markdown_table(shown, "{:.3g}")
        )

    def markdown(self) -> str:
        """Summary table as markdown, with the notes below it."""
        text = markdown_table(self.summary_frame())
        return text + "".join(f"\n\n_{note}_" for note in self.notes)

    def boxplot_figure(self, metric: str | None = None):
        """Boxplots of a per-episode metric per controller (default ε, as the paper's Fig. 4)."""
        import plotly.graph_objects as go

        metric = metric_column("ε", self.plant) if metric is None else metric
        frame = self.metrics_frame()
        if not self.trajectories:
            raise ValueError(
                f"{self.title}: no controller ran, nothing to plot" + "".join(f"; {note}" for note in self.notes)
            )
        if metric not in frame:
            raise ValueError(
                f"metric must be one of {metric_column('ε', self.plant)!r}, "
                f"{metric_column('M-RMSE', self.plant)!r}; got {metric!r}"
            )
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
        fig = make_subplots(
            rows=len(eps),
            cols=1,
            shared_xaxes=True,
            vertical_spacing=0.04,
            subplot_titles=[f"episode {e}" for e in eps],
        )
        for row, ep in enumerate(eps, start=1):
            sub = comparison_figure(list(self.trajectories.values()), episodes=[ep])
            for trace in sub.data:
                if trace.yaxis in (None, "y"):  # the output panel of comparison_figure
                    trace.showlegend = row == 1
                    fig.add_trace(trace, row=row, col=1)
            fig.update_yaxes(title_text=self.plant.output.column, row=row, col=1)
        fig.update_xaxes(title_text="time [s]", row=len(eps), col=1)
        fig.update_layout(title=f"{self.title}: responses", height=260 * len(eps) + 120)
        return fig

    def band_figure(self):
        """Mean (line) and ± one standard deviation (band) of each controller's output over the episodes,
        against the mean reference and y_d (paper Fig. 6), one panel per controller."""
        from plotly.subplots import make_subplots

        names = list(self.trajectories)
        y = self.plant.output.name
        fig = make_subplots(rows=len(names), cols=1, shared_xaxes=True, vertical_spacing=0.04, subplot_titles=names)
        colors = style.comparison_colors(names)  # each panel in its controller's, as every other figure
        for row, name in enumerate(names, start=1):
            t = self.trajectories[name]
            ts = t.time_s
            mean, std = np.nanmean(t.y_true, 0), np.nanstd(t.y_true, 0)
            first = row == 1
            color = colors[name]
            fig.add_scatter(
                x=np.concatenate([ts, ts[::-1]]),
                y=np.concatenate([mean + std, (mean - std)[::-1]]),
                fill="toself",
                fillcolor=style.translucent(color, 0.2),
                line=dict(width=0),
                name=f"{name}: {y} ± std",
                legendgroup=f"{name} band",
                row=row,
                col=1,
            )
            fig.add_scatter(
                x=ts,
                y=mean,
                name=f"{name}: {y} mean",
                legendgroup=f"{name} mean",
                line=dict(color=color),
                row=row,
                col=1,
            )
            signals = (
                (t.y_d, "y_d", "yd", dict(color=style.DESIRED_COLOR, dash="dash")),
                (t.r, "r", "r", dict(color=style.REFERENCE_COLOR, dash="dot", shape="hv", width=1)),
            )
            for values, label, group, line in signals:
                fig.add_scatter(
                    x=ts,
                    y=values.mean(0),
                    name=f"{label} mean",
                    legendgroup=group,
                    showlegend=first,
                    line=line,
                    row=row,
                    col=1,
                )
            fig.update_yaxes(title_text=self.plant.output.column, row=row, col=1)
        fig.update_xaxes(title_text="time [s]", row=len(names), col=1)
        fig.update_layout(
            title=f"{self.title}: mean ± std over {len(self.plants)} episodes", height=230 * len(names) + 120
        )
        return fig

    def figures(self) -> dict:
        """All figures by name: boxplot, responses, bands (and identification if any)."""
        figs = {"boxplot": self.boxplot_figure(), "responses": self.responses_figure(), "bands": self.band_figure()}
        if self.identification is not None:
            figs["identification"] = self.identification.figure()
        return figs

    def to_dict(self) -> dict:
        """JSON-ready: settings, notes, summary rows, per-episode metrics, the gap closed and the learning curve
        (:meth:`gap_frame`, :meth:`learning_curve_frame`), identification summary."""
        out = _result_dict(
            self,
            summary=self.summary_frame(),
            episodes=self.metrics_frame(),
            gap=self.gap_frame(),
            learning_curve=self.learning_curve_frame(),
        )
        if self.identification is not None:
            out["identification"] = jsonable(self.identification.summary())
        return out

    def save(self, folder, prefix: str | None = None, html: bool = True) -> dict:
        """Write ``<prefix>.json``, ``<prefix>_summary.csv``, ``<prefix>_episodes.csv``,
        ``<prefix>_identification.csv`` (identified NMPC only) and ``<prefix>.html`` (all figures, Plotly from
        its CDN) into ``folder``; returns the paths by kind."""
        prefix = prefix or re.sub(r"[^a-z0-9]+", "_", self.title.lower()).strip("_")
        extra = {} if self.identification is None else {"identification_csv": self.identification.to_frame}
        return _save_files(self, folder, prefix, html, self.figures, extra)


def write_html(path, title: str, summary_md: str, figures: dict) -> None:
    """One HTML page (atomically written): the title, the markdown summary and each Plotly figure, in the
    project's colours (:func:`~ctxctrl.sim.trajectory.style_figure`, as on the dashboard)."""
    import html as html_lib

    parts = [
        f"<html><head><meta charset='utf-8'><title>{html_lib.escape(title)}</title></head><body>",
        f"<h1>{html_lib.escape(title)}</h1><pre>{html_lib.escape(summary_md)}</pre>",
    ]
    for i, (name, fig) in enumerate(figures.items()):
        parts.append(f"<h2>{html_lib.escape(name)}</h2>")
        parts.append(style_figure(fig).to_html(full_html=False, include_plotlyjs="cdn" if i == 0 else False))
    parts.append("</body></html>")
    atomic_write_text(path, "\n".join(parts))


@dataclass(frozen=True)
class _SweepResult:
    """One comparison per level of a swept setting (shared by :class:`RobustnessResult` and
    :class:`NoiseSweepResult`): tables with one row per level, a curve per controller, files."""

    levels: tuple  #: the swept values, in the order run
    results: tuple  #: ComparisonResult per level, same order
    settings: dict = field(default_factory=dict)
    notes: list = field(default_factory=list)

    level_column = "level"  #: column of the level in the tables (with its unit)
    level_scale = 1.0  #: level -> value in that column
    title = "sweep"
    figure_title = "M-RMSE vs level"
    default_prefix = "sweep"

    @property
    def _metric(self) -> str:
        """The M-RMSE column, with the class's output unit (a sweep without results has no class: no unit)."""
        return metric_column("M-RMSE", self.results[0].plant) if self.results else "M-RMSE"

    @_built_once
    def to_frame(self):
        """Per-episode metrics with a column for the level."""
        import pandas as pd

        frames = []
        for level, res in zip(self.levels, self.results):
            f = res.metrics_frame()
            f.insert(0, self.level_column, level * self.level_scale)
            frames.append(f)
        return pd.concat(frames, ignore_index=True)

    @_built_once
    def summary_frame(self, statistic: str = "median"):
        """Rows = levels, columns = controllers; values: ``"median"`` M-RMSE over all
        episodes (a diverged one counts as inf), ``"mean"`` M-RMSE over the episodes that did not
        diverge, or ``"diverged"``, the number of episodes whose plant left its physical range."""
        if statistic not in ("mean", "median", "diverged"):
            raise ValueError(f"statistic must be 'mean', 'median' or 'diverged'; got {statistic!r}")
        frame = self.to_frame()
        if statistic == "diverged":
            table = frame.pivot_table(
                index=self.level_column, columns="controller", values="diverged", aggfunc="sum", sort=False
            )
            table.columns.name = None
            return table.reset_index()
        if statistic == "mean":  # over episodes that stayed physical; see the "diverged" table
            frame = frame[~frame["diverged"].astype(bool)]
        table = frame.pivot_table(
            index=self.level_column, columns="controller", values=self._metric, aggfunc=statistic, sort=False
        )
        table.columns.name = None
        return table.reset_index()

    def markdown(self) -> str:
        text = f"{self._metric} median (all episodes)\n\n" + markdown_table(self.summary_frame("median"))
        text += f"\n\n{self._metric} mean (episodes that did not diverge)\n\n" + markdown_table(
            self.summary_frame("mean")
        )
        text += "\n\ndiverged episodes (plant left its physical range)\n\n" + markdown_table(
            self.summary_frame("diverged")
        )
        return text + "".join(f"\n\n_{note}_" for note in self.notes)

    def _decorate(self, fig) -> None:
        """Hook for a sweep's own marks on the figure."""

    def figure(self):
        """Median M-RMSE (line) and inter-quartile range (error bars) vs level."""
        import plotly.graph_objects as go

        frame = self.to_frame()
        fig = go.Figure()
        for name, g in frame.groupby("controller", sort=False):
            stats = g.groupby(self.level_column)[self._metric]
            med, q1, q3 = stats.median(), stats.quantile(0.25), stats.quantile(0.75)
            fig.add_scatter(
                x=med.index,
                y=med.values,
                name=name,
                mode="lines+markers",
                error_y=dict(type="data", symmetric=False, array=(q3 - med).values, arrayminus=(med - q1).values),
            )
        self._decorate(fig)
        fig.update_layout(
            title=self.figure_title,
            xaxis_title=self.level_column,
            yaxis_title=f"{self._metric} (median, IQR)",
            yaxis_type="log",
        )
        return fig

    def to_dict(self) -> dict:
        return jsonable(
            {
                "settings": self.settings,
                "notes": list(self.notes),
                "levels": list(self.levels),
                "summary_median": self.summary_frame("median").to_dict(orient="records"),
                "summary_mean": self.summary_frame("mean").to_dict(orient="records"),
                "diverged": self.summary_frame("diverged").to_dict(orient="records"),
                "per_level": [r.summary_frame().to_dict(orient="records") for r in self.results],
            }
        )

    def save(self, folder, prefix: str | None = None, html: bool = True) -> dict:
        """Write ``<prefix>.json``, ``<prefix>_summary.csv`` (median table), ``<prefix>_episodes.csv`` and
        ``<prefix>.html`` into ``folder``; returns the paths by kind."""
        return _save_files(self, folder, prefix or self.default_prefix, html, self.figures)

    def figures(self) -> dict:
        """All figures by name: the error vs level."""
        return {self.figure_title: self.figure()}


def _save_files(result, folder, prefix: str, html: bool, figures, extra_frames: dict | None = None) -> dict:
    """The files every result writes into ``folder`` (names: ``prefix`` and :data:`FILE_SUFFIXES`): JSON
    (``to_dict``), summary and episode CSVs, the CSV of each ``extra_frames`` kind (kind -> callable
    returning its frame), and, when ``html``, the page of ``figures()`` (a callable returning name ->
    figure); returns the paths by kind."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = {kind: folder / (prefix + FILE_SUFFIXES[kind]) for kind in ("json", "summary_csv", "episodes_csv")}
    atomic_write_text(paths["json"], json.dumps(result.to_dict(), indent=1, ensure_ascii=False))
    atomic_write_frame(paths["summary_csv"], result.summary_frame())
    atomic_write_frame(paths["episodes_csv"], result.to_frame())
    for kind, frame in (extra_frames or {}).items():
        paths[kind] = folder / (prefix + FILE_SUFFIXES[kind])
        atomic_write_frame(paths[kind], frame())
    if html:
        paths["html"] = folder / (prefix + FILE_SUFFIXES["html"])
        write_html(paths["html"], result.title, result.markdown(), figures())
    return paths


class RobustnessResult(_SweepResult):
    """Error of each controller vs the perturbation level of the plant class (one comparison per level;
    ``levels`` are fractions, 0.05 = ±5 %)."""

    level_column = "perturbation [%]"
    level_scale = 100.0
    title = "robustness map"
    figure_title = "robustness: M-RMSE vs perturbation of the constants (the widest constant's level)"
    default_prefix = "robustness"

    def _decorate(self, fig) -> None:
        widest = float(self.results[0].plant.perturbation_levels.max()) * 100 if self.results else 0.0
        fig.add_vline(x=widest, line_dash="dot", annotation_text=f"training class ±{widest:g} %")


class NoiseSweepResult(_SweepResult):
    """Error of each controller vs the noise level (one comparison per level; ``levels`` are multiples of
    the class's noise variances, 1.0 = its test noise, :attr:`~ctxctrl.plants.PlantClass.noise`)."""

    level_column = "noise [× class variances]"
    title = "noise-level sweep"
    figure_title = "noise sweep: M-RMSE vs noise level (× the class's test noise variances)"
    default_prefix = "noise_sweep"

    def _decorate(self, fig) -> None:
        fig.add_vline(x=1, line_dash="dot", annotation_text="the class's test noise")
        fig.update_layout(yaxis_type="linear")


def _summary_rows(frame, columns: dict):
    """One row per controller of ``frame`` (per-episode rows): ``columns`` maps an output column to
    ``(input column, statistic)`` with statistic a pandas aggregation name or a callable."""
    import pandas as pd

    rows = []
    for name, g in frame.groupby("controller", sort=False):
        row = {"controller": name, "episodes": len(g)}
        for out, (col, stat) in columns.items():
            values = g[col]
            row[out] = float(stat(values) if callable(stat) else values.agg(stat))
        rows.append(row)
    return pd.DataFrame(rows)


@dataclass(frozen=True)
class LongRunResult:
    """Long closed-loop runs (a new step every ``step_s`` samples): tracking per block, saturation, how large
    the inputs get and how far they drift between two moments at the same set-point.

    ``comparison`` holds the trajectories; ``settings`` has ``block_s`` (length of a block [s]),
    ``warmup_s`` (the first seconds left out of the largest input) and ``drift_s`` (the two moments [s]
    whose inputs are compared; the reference is the same at both).
    """

    comparison: ComparisonResult
    settings: dict = field(default_factory=dict)
    notes: list = field(default_factory=list)

    title = "long run"

    def _blocks(self, n: int) -> list[tuple[int, int]]:
        size = int(self.settings["block_s"])
        return [(k, min(n, k + size)) for k in range(0, n, size)]

    @_built_once
    def to_frame(self):
        """Per episode: M-RMSE per block (output unit), share of saturated samples [%], largest input after
        the warm-up, |Δu| between the two drift moments per input, diverged."""
        import pandas as pd

        warm, (ta, tb) = int(self.settings["warmup_s"]), (int(t) for t in self.settings["drift_s"])
        cls = self.comparison.plant
        frames = []
        for name, t in self.comparison.trajectories.items():
            cols = {"controller": [name] * t.batch_size, "episode": np.arange(t.batch_size)}
            for a, b in self._blocks(t.time_s.shape[0]):  # blocks of samples, labelled in seconds
                cols[f"M-RMSE {a * cls.ts:g}-{b * cls.ts:g} s [{cls.output.unit}]"] = t.window_m_rmse(a, b)
            cols["saturated samples [%]"] = 100 * t.saturated.any(axis=2).mean(axis=1)
            for j, sig in enumerate(cls.inputs):
                cols[f"max {sig.name} after warm-up [{sig.unit}]"] = np.nanmax(t.u[:, warm:, j], axis=1)
            for j, sig in enumerate(cls.inputs):
                cols[f"{sig.name} drift [{sig.unit}]"] = np.abs(t.u[:, tb, j] - t.u[:, ta, j])
            cols["diverged"] = t.diverged
            frames.append(pd.DataFrame(cols))
        return pd.concat(frames, ignore_index=True)

    def block_columns(self) -> list[str]:
        """The per-block M-RMSE columns of :meth:`to_frame`, in time order."""
        return [c for c in self.to_frame().columns if c.startswith("M-RMSE ")]

    @_built_once
    def summary_frame(self):
        """One row per controller: median M-RMSE per block [%], worst block / first block (median), mean
        share of saturated samples [%], largest input after the warm-up (over all episodes),
        median and max drift per input, diverged episodes."""
        frame, blocks = self.to_frame(), self.block_columns()
        cls = self.comparison.plant
        unit = f" [{cls.output.unit}]"
        cols = {f"{c[: -len(unit)]} median{unit}": (c, "median") for c in blocks}
        cols["saturated samples mean [%]"] = ("saturated samples [%]", "mean")
        for sig in cls.inputs:
            key = f"max {sig.name} after warm-up [{sig.unit}]"
            cols[key] = (key, "max")
        for sig in cls.inputs:
            for stat in ("median", "max"):
                cols[f"{sig.name} drift {stat} [{sig.unit}]"] = (f"{sig.name} drift [{sig.unit}]", stat)
        cols["diverged"] = ("diverged", "sum")
        out = _summary_rows(frame, cols)
        med = [f"{c[: -len(unit)]} median{unit}" for c in blocks]
        out.insert(2 + len(med), "worst / first block", out[med].max(axis=1) / out[med[0]])
        return out

    def markdown(self) -> str:
        s = self.settings
        p = s.get("perturbation", 0)
        p = f"±{p * 100:g} %" if isinstance(p, (int, float)) else p
        text = (
            f"{s.get('n_plants')} plants ({p}), {s.get('length')} samples, a new step "
            f"every {s.get('step_s')} samples; drift between samples {s['drift_s'][0]} and {s['drift_s'][1]} "
            f"(same set-point); largest input after {s['warmup_s']} samples\n\n"
        )
        text += markdown_table(self.summary_frame())
        return text + "".join(f"\n\n_{note}_" for note in self.notes)

    def block_figure(self):
        """Median M-RMSE per block vs time, one line per controller."""
        import plotly.graph_objects as go

        frame, blocks = self.to_frame(), self.block_columns()
        fig = go.Figure()
        for name, g in frame.groupby("controller", sort=False):
            fig.add_scatter(
                x=[c[7 : c.rindex(" [")] for c in blocks],
                y=[g[c].median() for c in blocks],
                name=name,
                mode="lines+markers",
            )
        fig.update_layout(
            title="long run: M-RMSE per block (median over plants)",
            xaxis_title="block",
            yaxis_title=metric_column("M-RMSE", self.comparison.plant),
        )
        return fig

    def input_figure(self):
        """Median and range over plants of both inputs vs time, per controller (shows drift)."""
        from plotly.subplots import make_subplots

        cls = self.comparison.plant
        fig = make_subplots(
            rows=cls.n_inputs, cols=1, shared_xaxes=True, subplot_titles=tuple(sig.column for sig in cls.inputs)
        )
        for i, (name, t) in enumerate(self.comparison.trajectories.items()):
            for j in range(cls.n_inputs):
                fig.add_scatter(
                    x=t.time_s,
                    y=np.nanmedian(t.u[:, :, j], axis=0),
                    name=f"{name} median",
                    legendgroup=name,
                    showlegend=j == 0,
                    row=j + 1,
                    col=1,
                )
                fig.add_scatter(
                    x=t.time_s,
                    y=np.nanmax(t.u[:, :, j], axis=0),
                    name=f"{name} max",
                    legendgroup=name,
                    showlegend=j == 0,
                    line=dict(dash="dot"),
                    row=j + 1,
                    col=1,
                )
        fig.update_layout(title="long run: inputs over time (median and max over plants)")
        fig.update_xaxes(title_text="time [s]", row=cls.n_inputs, col=1)
        return fig

    def to_dict(self) -> dict:
        return _result_dict(self, summary=self.summary_frame(), episodes=self.to_frame())

    def save(self, folder, prefix: str = "long_run", html: bool = True) -> dict:
        """JSON, summary and episode CSVs and an HTML page (block and input figures) into ``folder``."""
        return _save_files(self, folder, prefix, html, self.figures)

    def figures(self) -> dict:
        """All figures by name: M-RMSE per block, inputs."""
        return {"M-RMSE per block": self.block_figure(), "inputs": self.input_figure()}


@dataclass(frozen=True)
class DisturbanceResult:
    """Disturbance rejection: every controller on the same seeded scenarios (a step in one feed constant
    while the output is held at a set-point, a mixed case with a reference step too, and a hold with no
    disturbance).

    ``scenarios`` has one row per episode: ``scenario`` ("step", "mixed" or "hold"), ``constant``,
    ``change`` (relative), ``disturbance time [s]`` (0 for a hold), ``set-point [%]``; the metrics are
    taken against the reference ``r`` from the disturbance time on (the whole episode for a hold).
    ``settings["band_pct"]`` is the settling band [%], ``settings["tail_s"]`` the end window of the steady
    offset [s].
    """

    comparison: ComparisonResult
    scenarios: list
    settings: dict = field(default_factory=dict)
    notes: list = field(default_factory=list)

    title = "disturbance rejection"

    @_built_once
    def to_frame(self):
        """Per episode: the scenario, M-RMSE against the set-point after the disturbance [%], integrated
        absolute error [%·s], peak deviation [%], settling time to ±band [s] (inf: not settled at the
        end), steady offset at the end [%] (|mean error| over the last ``tail_s``), diverged."""
        u = self.comparison.unit
        import pandas as pd

        band, tail = float(self.settings["band_pct"]), int(self.settings["tail_s"])
        scen = pd.DataFrame(self.scenarios)
        frames = []
        for name, t in self.comparison.trajectories.items():
            e = t.r - t.y_true  # (B, N) [%], NaN after a divergence
            n = e.shape[1]
            k0 = np.round(scen["disturbance time [s]"].to_numpy() / t.plant.ts).astype(int)
            after = np.arange(n)[None, :] >= k0[:, None]
            err = np.where(after, e, np.nan)
            outside = after & ~(np.abs(e) <= band)  # NaN counts as outside
            last_out = np.where(outside.any(axis=1), n - 1 - np.argmax(outside[:, ::-1], axis=1), -1)
            settle = np.where(last_out < 0, 0.0, (last_out + 1 - k0).astype(float))
            settle = np.where(last_out == n - 1, np.inf, settle)
            f = scen.copy()
            f.insert(0, "controller", name)
            f.insert(1, "episode", np.arange(t.batch_size))
            f[f"M-RMSE after disturbance [{u}]"] = np.sqrt(np.nanmean(err**2, axis=1))
            f[f"IAE [{u}·s]"] = np.nansum(np.abs(err), axis=1) * t.plant.ts  # per sample of ts seconds
            f[f"peak deviation [{u}]"] = np.nanmax(np.abs(err), axis=1)
            f["settling time [s]"] = settle * t.plant.ts  # samples -> s
            f[f"steady offset [{u}]"] = np.abs(np.mean(e[:, n - tail :], axis=1))
            f["diverged"] = t.diverged
            for col in (
                f"M-RMSE after disturbance [{u}]",
                f"IAE [{u}·s]",
                f"peak deviation [{u}]",
                f"steady offset [{u}]",
            ):
                f[col] = np.where(t.diverged, np.inf, f[col])
            frames.append(f)
        return pd.concat(frames, ignore_index=True)

    @_built_once
    def summary_frame(self):
        """One row per controller (disturbed episodes: steps and mixed): median M-RMSE after the
        disturbance, median and mean IAE, median peak, median settling time, median and max steady
        offset, and the largest offset of the undisturbed holds; diverged episodes."""
        u = self.comparison.unit
        import pandas as pd

        frame = self.to_frame()
        dist = frame[frame["scenario"] != "hold"]
        rows = _summary_rows(
            dist,
            {
                f"M-RMSE after disturbance median [{u}]": (f"M-RMSE after disturbance [{u}]", "median"),
                f"IAE median [{u}·s]": (f"IAE [{u}·s]", "median"),
                f"IAE mean [{u}·s]": (f"IAE [{u}·s]", "mean"),
                f"peak deviation median [{u}]": (f"peak deviation [{u}]", "median"),
                "settling time median [s]": ("settling time [s]", "median"),
                f"steady offset median [{u}]": (f"steady offset [{u}]", "median"),
                f"steady offset max [{u}]": (f"steady offset [{u}]", "max"),
                "diverged": ("diverged", "sum"),
            },
        )
        hold = frame[frame["scenario"] == "hold"].groupby("controller", sort=False)[f"steady offset [{u}]"].max()
        if len(rows):
            rows.insert(
                len(rows.columns) - 1,
                f"hold offset max [{u}]",
                [float(hold.get(c, np.nan)) for c in rows["controller"]],
            )
        return rows if len(rows) else pd.DataFrame()

    @_built_once
    def hold_frame(self):
        """Offset per plant [%] at the end of the undisturbed hold: rows = plant, columns = controllers."""
        u = self.comparison.unit
        frame = self.to_frame()
        hold = frame[frame["scenario"] == "hold"]
        table = hold.pivot_table(index="plant", columns="controller", values=f"steady offset [{u}]", sort=False)
        table.columns.name = None
        return table.reset_index()

    def markdown(self) -> str:
        s, u = self.settings, self.comparison.unit
        p = s.get("perturbation", 0)
        p = f"±{p * 100:g} %" if isinstance(p, (int, float)) else p
        steps = sorted({float(r["change"]) for r in self.scenarios if r.get("scenario") == "step"})
        text = (
            f"{s.get('n_plants')} plants ({p}), {s.get('length')}-sample episodes; "
            f"steps of {', '.join(f'{c * 100:+g} %' for c in steps)} in "
            f"{', '.join(s.get('constants', []))}; settling band ±{s['band_pct']:g} {u}, offset over the last "
            f"{s['tail_s']} samples\n\n"
        )
        text += markdown_table(self.summary_frame())
        text += f"\n\nundisturbed {s.get('length')}-sample hold: steady offset per plant [{u}]\n\n" + markdown_table(
            self.hold_frame()
        )
        return text + "".join(f"\n\n_{note}_" for note in self.notes)

    def figure(self):
        """IAE per controller and disturbed constant (boxes)."""
        u = self.comparison.unit
        import plotly.graph_objects as go

        frame = self.to_frame()
        frame = frame[frame["scenario"] != "hold"]
        fig = go.Figure()
        for name, g in frame.groupby("controller", sort=False):
            fig.add_box(x=g["constant"], y=g[f"IAE [{u}·s]"].replace(np.inf, np.nan), name=name)
        fig.update_layout(
            boxmode="group",
            title="disturbance rejection: integrated absolute error",
            xaxis_title="disturbed constant",
            yaxis_title=f"IAE [{u}·s]",
        )
        return fig

    def to_dict(self) -> dict:
        return _result_dict(self, summary=self.summary_frame(), hold=self.hold_frame(), episodes=self.to_frame())

    def save(self, folder, prefix: str = "disturbances", html: bool = True) -> dict:
        """JSON, summary and episode CSVs and an HTML page (IAE boxes, a few responses) into ``folder``."""
        return _save_files(self, folder, prefix, html, self.figures)

    def figures(self) -> dict:
        """All figures by name: IAE boxes, a few responses."""
        return {"IAE": self.figure(), "responses": self.comparison.responses_figure()}
