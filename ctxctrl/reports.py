"""Result objects of the experiments: :class:`ComparisonResult` and :class:`RobustnessResult`.

They live beside :class:`~ctxctrl.results.Trajectory` and, like it, know their tables (``summary_frame``,
``metrics_frame``), their markdown, their JSON (``to_dict``), their figures and their files (``save``).
:func:`markdown_table`, :func:`jsonable` and :func:`write_html` are the shared helpers (the reproduction
commands use them too). Every file is written atomically (:mod:`ctxctrl.files`); the layout of a whole
evaluation folder is owned by :mod:`ctxctrl.evalfolder`.
"""
from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .files import atomic_write_frame, atomic_write_text
from .plant import PlantBatch
from .results import comparison_figure, metrics_frame

__all__ = ["ComparisonResult", "RobustnessResult", "markdown_table", "jsonable", "write_html"]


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

        frame = metrics_frame(self.trajectories.values()) if self.trajectories else pd.DataFrame()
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
        text = markdown_table(self.summary_frame())
        return text + "".join(f"\n\n_{note}_" for note in self.notes)

    def boxplot_figure(self, metric: str = "ε [%]"):
        """Boxplots of a per-episode metric per controller (paper Fig. 4 uses ε)."""
        import plotly.graph_objects as go

        frame = self.metrics_frame()
        if not self.trajectories:
            raise ValueError(f"{self.title}: no controller ran, nothing to plot"
                             + "".join(f"; {note}" for note in self.notes))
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
        return jsonable(out)

    def save(self, folder, prefix: str | None = None, html: bool = True) -> dict:
        """Write ``<prefix>.json``, ``<prefix>_summary.csv``, ``<prefix>_episodes.csv`` and ``<prefix>.html``
        (all figures, Plotly from its CDN) into ``folder``; returns the paths by kind."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        prefix = prefix or re.sub(r"[^a-z0-9]+", "_", self.title.lower()).strip("_")
        paths = {"json": folder / f"{prefix}.json", "summary_csv": folder / f"{prefix}_summary.csv",
                 "episodes_csv": folder / f"{prefix}_episodes.csv"}
        atomic_write_text(paths["json"], json.dumps(self.to_dict(), indent=1, ensure_ascii=False))
        atomic_write_frame(paths["summary_csv"], self.summary_frame())
        atomic_write_frame(paths["episodes_csv"], self.metrics_frame())
        if self.identification is not None:
            paths["identification_csv"] = folder / f"{prefix}_identification.csv"
            atomic_write_frame(paths["identification_csv"], self.identification.to_frame())
        if html:
            paths["html"] = folder / f"{prefix}.html"
            write_html(paths["html"], self.title, self.markdown(), self.figures())
        return paths


def write_html(path, title: str, summary_md: str, figures: dict) -> None:
    """One HTML page (atomically written): the title, the markdown summary and each Plotly figure."""
    import html as html_lib

    parts = [f"<html><head><meta charset='utf-8'><title>{html_lib.escape(title)}</title></head><body>",
             f"<h1>{html_lib.escape(title)}</h1><pre>{html_lib.escape(summary_md)}</pre>"]
    for i, (name, fig) in enumerate(figures.items()):
        parts.append(f"<h2>{html_lib.escape(name)}</h2>")
        parts.append(fig.to_html(full_html=False, include_plotlyjs="cdn" if i == 0 else False))
    parts.append("</body></html>")
    atomic_write_text(path, "\n".join(parts))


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
        text = "M-RMSE median [%] (all episodes)\n\n" + markdown_table(self.summary_frame("median"))
        text += "\n\nM-RMSE mean [%] (episodes that did not diverge)\n\n" + markdown_table(self.summary_frame("mean"))
        text += "\n\ndiverged episodes (plant left its physical range)\n\n" + markdown_table(self.summary_frame("diverged"))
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
        return jsonable({"settings": self.settings, "notes": list(self.notes),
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
        atomic_write_text(paths["json"], json.dumps(self.to_dict(), indent=1, ensure_ascii=False))
        atomic_write_frame(paths["summary_csv"], self.summary_frame())
        atomic_write_frame(paths["episodes_csv"], self.to_frame())
        if html:
            paths["html"] = folder / f"{prefix}.html"
            write_html(paths["html"], "robustness map", self.markdown(), {"M-RMSE vs perturbation": self.figure()})
        return paths

