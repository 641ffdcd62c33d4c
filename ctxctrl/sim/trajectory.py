"""Result objects: a :class:`Trajectory` knows its metrics, its tidy table, its CSV and its figure."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import style
from .. import plants as _plants

__all__ = ["Trajectory", "metrics_frame", "comparison_figure", "style_figure", "metric_column"]


def metric_column(metric: str, plant) -> str:
    """Column name of an output metric with the class's output unit, e.g. ``"M-RMSE [mol/L]"`` for an output
    in mol/L (:attr:`~ctxctrl.plants.PlantClass.output`'s unit of the :class:`~ctxctrl.plants.PlantClass`
    ``plant``)."""
    return f"{metric} [{_plants.require(plant, 'metric_column').output.unit}]"


@dataclass(frozen=True)
class Trajectory:
    """Closed- or open-loop simulation of a batch of ``B`` episodes of ``N`` samples of one plant class.

    Samples are indexed ``k = 0 .. N-1`` (time ``k * Ts`` s): ``x[:, k]`` is the state at sample ``k`` and
    ``u[:, k]`` the input applied from ``k`` to ``k + 1``. Samples after an episode diverged are NaN. Signal
    names, units and figure titles come from the class (``plant``), as python-control's responses take
    theirs from the system.

    Parameters
    ----------
    name : str
        Controller (or experiment) name.
    time_s : numpy.ndarray
        ``(N,)`` time [s].
    x : numpy.ndarray
        ``(B, N, n_x)`` true state, in the states' units.
    y : numpy.ndarray
        ``(B, N)`` measured output (true output plus measurement noise) [output unit].
    u : numpy.ndarray
        ``(B, N, n_u)`` applied input, after saturation, in the inputs' units.
    saturated : numpy.ndarray
        ``(B, N, n_u)`` bool, True where the runner clipped the controller's input.
    r : numpy.ndarray, optional
        ``(B, N)`` reference [output unit]; None for open loop.
    y_d : numpy.ndarray, optional
        ``(B, N)`` reference-model output [output unit]; None for open loop.
    diverged_at : numpy.ndarray, optional
        ``(B,)`` first sample where the plant left its physical range, -1 if never (the default).
    step_time_s : numpy.ndarray, optional
        ``(N,)`` controller wall time per sample for the whole batch [s].
    episode_info : dict
        Extra per-episode ``(B,)`` counts, e.g. infeasible solves.
    constants : numpy.ndarray, optional
        ``(B, N, n_c)`` plant constants of each sample when disturbed, else None.
    plant : PlantClass
        The class simulated (required, keyword; no default class).

    Examples
    --------
    >>> from ctxctrl import PID, closed_loop, nominal_plant
    >>> t = closed_loop(PID(plant="cstr"), nominal_plant(plant="cstr"), [0.85] * 20)
    >>> list(t.to_frame().columns[:4])
    ['controller', 'episode', 'time [s]', 'r [mol/L]']
    """

    name: str
    time_s: np.ndarray
    x: np.ndarray
    y: np.ndarray
    u: np.ndarray
    saturated: np.ndarray
    r: np.ndarray | None = None
    y_d: np.ndarray | None = None
    diverged_at: np.ndarray | None = None
    step_time_s: np.ndarray | None = None
    episode_info: dict = field(default_factory=dict)
    constants: np.ndarray | None = None
    plant: object = field(kw_only=True)  #: the PlantClass, required (a run knows its class)

    def __post_init__(self):
        _plants.require(self.plant, "Trajectory(plant=...)")
        if self.diverged_at is None:
            object.__setattr__(self, "diverged_at", np.full(self.x.shape[0], -1))

    @property
    def batch_size(self) -> int:
        """Number of episodes ``B``."""
        return self.x.shape[0]

    @property
    def y_true(self) -> np.ndarray:
        """(B, N) noise-free closed-loop output."""
        return self.x[..., self.plant.output_index]

    @property
    def diverged(self) -> np.ndarray:
        """(B,) True for episodes stopped because the plant left its physical range."""
        return self.diverged_at >= 0

    def _require_reference(self):
        if self.y_d is None:
            raise ValueError(f"trajectory {self.name!r} is open loop: it has no reference model output")

    @property
    def m_rmse(self) -> np.ndarray:
        """(B,) paper's matching RMSE ``sqrt(mean_k (y_d - y)^2)`` [output unit], on the true output.

        Over the whole episode (:meth:`window_m_rmse` with the defaults); inf for an episode that diverged.
        """
        return self.window_m_rmse()

    def window_m_rmse(self, start: int = 0, stop: int | None = None) -> np.ndarray:
        """Matching RMSE of each episode over a window of its samples, on the true output.

        Parameters
        ----------
        start : int
            First sample of the window.
        stop : int, optional
            The sample after the window's last (exclusive); None: the episode's end.

        Returns
        -------
        numpy.ndarray
            ``(B,)`` RMSE of ``y_d - y`` [output unit]; inf for an episode that diverged (anywhere in it).

        Raises
        ------
        ValueError
            For an open-loop trajectory (no ``y_d``).
        """
        self._require_reference()
        out = np.sqrt(np.mean((self.y_d[:, start:stop] - self.y_true[:, start:stop]) ** 2, axis=1))
        return np.where(self.diverged, np.inf, out)

    @property
    def matching_error(self) -> np.ndarray:
        """(B,) paper's matching error ``ε = ||y_d - y||_2`` over the episode (output unit); inf if diverged."""
        self._require_reference()
        out = np.sqrt(np.sum((self.y_d - self.y_true) ** 2, axis=1))
        return np.where(self.diverged, np.inf, out)

    @property
    def step_time_ms(self) -> float:
        """Mean controller wall time per sample and per episode [ms] (NaN when not measured)."""
        if self.step_time_s is None or len(self.step_time_s) == 0:
            return float("nan")
        return float(np.mean(self.step_time_s) * 1e3 / self.batch_size)

    def to_frame(self):
        """Tidy table: one row per (episode, sample), units in the column names.

        Returns
        -------
        pandas.DataFrame
            Columns ``controller``, ``episode``, ``time [s]``, ``r`` and ``y_d`` (closed loop), ``y measured``,
            each state and input ``name [unit]``, ``<input> saturated``, and the constants that change in some
            episode (a disturbed run).
        """
        import pandas as pd

        b, n = self.y.shape
        cls, unit = self.plant, self.plant.output.unit
        cols = {
            "controller": np.repeat(self.name, b * n),
            "episode": np.repeat(np.arange(b), n),
            "time [s]": np.tile(self.time_s, b),
        }
        if self.r is not None:
            cols[f"r [{unit}]"] = self.r.ravel()
            cols[f"y_d [{unit}]"] = self.y_d.ravel()
        cols[f"y measured [{unit}]"] = self.y.ravel()
        for i, sig in enumerate(cls.states):
            cols[sig.column] = self.x[..., i].ravel()
        for j, sig in enumerate(cls.inputs):
            cols[sig.column] = self.u[..., j].ravel()
        for j, sig in enumerate(cls.inputs):
            cols[f"{sig.name} saturated"] = self.saturated[..., j].ravel()
        if self.constants is not None:  # the disturbed constants (those that change in some episode)
            changed = np.any(self.constants != self.constants[:, :1], axis=(0, 1))
            for j in np.flatnonzero(changed):
                c = cls.constants[j]
                cols[f"{c.name} [{c.unit}]"] = self.constants[..., j].ravel()
        return pd.DataFrame(cols)

    def to_csv(self, path=None) -> str | None:
        """Write :meth:`to_frame` as CSV (no index column).

        Parameters
        ----------
        path : str or path-like, optional
            The file; None: return the text instead.

        Returns
        -------
        str or None
            The CSV text when ``path`` is None, else None.
        """
        return self.to_frame().to_csv(path, index=False)

    def metrics_frame(self):
        """Per-episode metrics as a table.

        Returns
        -------
        pandas.DataFrame
            One row per episode: ``controller``, ``episode``, ``M-RMSE`` and ``ε`` [output unit] (closed loop),
            ``saturated samples`` (samples with an input clipped), ``diverged``, the :attr:`episode_info`
            counts and ``time per step [ms]`` (:attr:`step_time_ms`).
        """
        import pandas as pd

        cols = {"controller": [self.name] * self.batch_size, "episode": np.arange(self.batch_size)}
        if self.y_d is not None:
            cols[metric_column("M-RMSE", self.plant)] = self.m_rmse
            cols[metric_column("ε", self.plant)] = self.matching_error
        cols["saturated samples"] = self.saturated.any(axis=2).sum(axis=1)
        cols["diverged"] = self.diverged
        for key, value in self.episode_info.items():
            cols[key] = np.asarray(value)
        cols["time per step [ms]"] = self.step_time_ms
        return pd.DataFrame(cols)

    def figure(self, episodes=None, title: str | None = None):
        """Plotly figure of the chosen episodes: the output with ``y_d`` and ``r`` on top, each input below.

        Parameters
        ----------
        episodes : int or sequence of int, optional
            Episode indices; default the first eight (:func:`comparison_figure`).
        title : str, optional
            Figure title; default :attr:`name`.

        Returns
        -------
        plotly.graph_objects.Figure
            ``1 + n_u`` rows sharing the time axis [s].
        """
        return comparison_figure([self], episodes=episodes, title=title or self.name)


def metrics_frame(trajectories) -> "pd.DataFrame":  # noqa: F821
    """Concatenate the per-episode metrics of several trajectories.

    Parameters
    ----------
    trajectories : iterable of Trajectory
        At least one; each gives :meth:`Trajectory.metrics_frame`.

    Returns
    -------
    pandas.DataFrame
        One row per trajectory and episode (columns ``controller``, ``episode``, the metrics with their
        units).
    """
    import pandas as pd

    return pd.concat([t.metrics_frame() for t in trajectories], ignore_index=True)


def comparison_figure(trajectories, episodes=None, title: str | None = None, max_episodes: int = 8):
    """Overlay several trajectories in one figure (e.g. controllers on the same plants).

    The output is on top (with ``r`` and ``y_d`` drawn once, from the first closed-loop trajectory), each
    input on its own row below with its range as dotted lines and saturated samples (the controller asked beyond
    a bound) marked ×; titles and units come from the class.

    Long because the numpydoc docstring is a third of it and the drawing loop reads best whole: per episode the
    targets, then each trajectory's output, inputs and saturated samples.

    Parameters
    ----------
    trajectories : iterable of Trajectory
        At least one, of the same class and batch.
    episodes : int or sequence of int, optional
        Episode indices to draw; default the first ``max_episodes``.
    title : str, optional
        Figure title.
    max_episodes : int
        How many episodes the default draws.

    Returns
    -------
    plotly.graph_objects.Figure
        ``1 + n_u`` rows sharing the time axis [s].

    Raises
    ------
    ValueError
        If ``trajectories`` is empty.
    """
    from plotly.subplots import make_subplots

    trajectories = list(trajectories)
    if not trajectories:
        raise ValueError("comparison_figure needs at least one trajectory")
    n_ep = trajectories[0].batch_size
    episodes = list(range(min(n_ep, max_episodes))) if episodes is None else list(np.atleast_1d(episodes))
    cls = trajectories[0].plant
    rows = 1 + cls.n_inputs
    fig = make_subplots(
        rows=rows,
        cols=1,
        shared_xaxes=True,
        vertical_spacing=0.05,
        subplot_titles=tuple(s.title for s in (cls.output,) + cls.inputs),
    )
    ref = next((t for t in trajectories if t.r is not None), None)
    lo, hi = cls.setpoint_range  # the class's set-points, shaded behind the output
    fig.add_hrect(y0=lo, y1=hi, fillcolor=style.BOUND_COLOR, opacity=0.12, line_width=0, layer="below", row=1, col=1)
    colors = style.comparison_colors(t.name for t in trajectories)  # two checkpoints told apart
    marked = False  # a "saturated" legend entry is shown
    for j, ep in enumerate(episodes):
        first = j == 0
        targets = []  # the reference and M's output, drawn once, from the first closed-loop trajectory
        if ref is not None:
            targets = [
                (ref.r, "r", "r", dict(color=style.REFERENCE_COLOR, dash="dot", shape="hv", width=1)),
                (ref.y_d, "y_d (reference model)", "yd", dict(color=style.DESIRED_COLOR, dash="dash")),
            ]
        for data, label, group, line in targets:
            fig.add_scatter(
                x=ref.time_s, y=data[ep], name=label, legendgroup=group, showlegend=first, line=line, row=1, col=1
            )
        for t in trajectories:
            color = colors[t.name]
            label = t.name if len(trajectories) > 1 or len(episodes) == 1 else f"{t.name} #{ep}"
            kw = dict(legendgroup=t.name, line=dict(color=color), opacity=1.0 if len(episodes) == 1 else 0.7)
            fig.add_scatter(x=t.time_s, y=t.y_true[ep], name=label, showlegend=first, row=1, col=1, **kw)
            for j in range(cls.n_inputs):
                fig.add_scatter(
                    x=t.time_s,
                    y=t.u[ep, :, j],
                    name=label,
                    showlegend=False,
                    row=2 + j,
                    col=1,
                    line=dict(color=color, shape="hv"),
                    legendgroup=t.name,
                )
                hit = np.asarray(t.saturated[ep, :, j], bool)
                if hit.any():  # the samples where the controller asked beyond the bound and got the bound
                    fig.add_scatter(
                        x=np.asarray(t.time_s)[hit],
                        y=t.u[ep, hit, j],
                        name="saturated",
                        mode="markers",
                        marker=dict(color=color, symbol="x-thin-open", size=7),
                        showlegend=not marked,
                        legendgroup="saturated",
                        row=2 + j,
                        col=1,
                    )
                    marked = True
    for j, s in enumerate(cls.inputs):  # the actuator's range on its panel
        for bound in (s.low, s.high):
            fig.add_hline(y=bound, line=dict(color=style.BOUND_COLOR, dash="dot", width=1), row=2 + j, col=1)
    fig.update_xaxes(title_text="time [s]", row=rows, col=1)
    fig.update_layout(title=title, height=240 * rows, margin=dict(l=60, r=20, t=60, b=40))
    return fig


def style_figure(fig):
    """Give a Plotly figure the project's colours and readable log axes, in place; returns it.

    Traces named after a controller (registry or display name, :mod:`ctxctrl.sim.style`) get its colour, ``r``
    and ``y_d`` traces theirs; a log-scale y axis is labelled 1-2-5 with the full values (0.2, 0.5, 1, 2 …
    rather than Plotly's bare digits 2 … 9 between decades).
    """
    named = [str(t.name or "") for t in fig.data]
    colors = style.controller_colors(named)
    for trace, name in zip(fig.data, named):
        if name.startswith("r") and (name == "r" or name.startswith("r ")):
            color = style.REFERENCE_COLOR
        elif name.startswith("y_d"):
            color = style.DESIRED_COLOR
        elif name in colors:
            color = colors[name]
        else:
            continue
        if trace.type == "box":
            trace.update(marker_color=color, line_color=color)
        elif hasattr(trace, "line"):
            trace.update(line_color=color)
            if hasattr(trace, "marker"):
                trace.update(marker_color=color)
    for axis in [a for a in fig.layout if a.startswith("yaxis")]:
        if fig.layout[axis].type == "log":
            ref = "y" + axis[len("yaxis") :]
            values = np.concatenate(
                [
                    np.ravel(np.asarray(t.y, dtype=float))
                    for t in fig.data
                    if t.y is not None and (getattr(t, "yaxis", None) or "y") == ref
                ]
                or [[]]
            )
            values = values[np.isfinite(values) & (values > 0)]
            if values.size:
                lo, hi = np.floor(np.log10(values.min())), np.ceil(np.log10(values.max()))
                ticks = [m * 10.0**e for e in np.arange(lo, hi + 1) for m in (1, 2, 5)]
                ticks = [v for v in ticks if values.min() / 2.5 <= v <= values.max() * 2.5]
                fig.layout[axis].update(tickmode="array", tickvals=ticks, ticktext=[f"{v:g}" for v in ticks])
    return fig
