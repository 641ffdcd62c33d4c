"""Reference signals of a plant class's tracking task: random and user-defined step references.

Levels are in the class's output unit, times in seconds (whole samples of the class's sample time). The
reference model M the closed loop must match is the class's (:attr:`ctxctrl.plants.PlantClass.reference_model`,
a :class:`~ctxctrl.plants.reference_model.ReferenceModel`).
"""

from __future__ import annotations

from typing import Iterable, Sequence

import numpy as np

from .. import plants as _plants
from ..plants.reference_model import ReferenceModel
from .style import BOUND_COLOR, DESIRED_COLOR, REFERENCE_COLOR
from ..core.validation import MAX_SIZE, check_int, random_generator

__all__ = [
    "ReferenceModel",
    "random_step_references",
    "step_reference",
    "step_reference_from_rows",
    "preview_figure",
    "check_reference",
    "hold_numbers",
]


def hold_numbers(r: np.ndarray) -> np.ndarray:
    """``(B, N)`` the number of the set-point hold each sample of the references ``r (B, N)`` is in: 1 for the
    first level of an episode, 2 after its first step, and so on."""
    r = np.asarray(r, dtype=float)
    return 1 + np.concatenate([np.zeros((r.shape[0], 1), int), np.cumsum(np.diff(r, axis=1) != 0, axis=1)], axis=1)


def check_reference(r, plant, name: str = "reference") -> np.ndarray:
    """Validate references of the :class:`~ctxctrl.plants.PlantClass` ``plant``; returns ``(B, N)``
    (see :meth:`~ctxctrl.plants.PlantClass.check_reference`)."""
    return _plants.require(plant, "check_reference").check_reference(r, name)


def random_step_references(
    n: int,
    length: int = 100,
    levels: Sequence[float] | None = None,
    durations: Sequence[float] | None = None,
    seed: int | None = None,
    *,
    plant,
) -> np.ndarray:
    """Draw random piecewise-constant references as in the paper.

    Each episode holds a level drawn uniformly in ``levels`` for a whole number of samples drawn uniformly in
    ``durations``, then draws the next, until ``length`` samples are filled.

    Parameters
    ----------
    n : int
        Number of episodes, >= 1.
    length : int
        Samples per episode, >= 1.
    levels : (float, float), optional
        Range of the levels [output unit], inside the output's physical range; default the class's
        :attr:`~ctxctrl.plants.PlantClass.setpoint_range`.
    durations : (int, int), optional
        Range of the hold times [samples], whole numbers ``1 <= low <= high``; default the class's
        :attr:`~ctxctrl.plants.PlantClass.hold_range`.
    seed : int, optional
        Seed of a private generator.
    plant : str or PlantClass
        The class, required (keyword): an object or a name or file for :func:`ctxctrl.plants.get` (the public
        API, a user's edge; no default class).

    Returns
    -------
    numpy.ndarray
        ``(n, length)`` references [output unit].

    Raises
    ------
    ValueError
        For ``n`` or ``length`` below 1, levels outside the output's range, or durations that are not whole
        samples ``1 <= low <= high``.

    Examples
    --------
    >>> r = random_step_references(2, 50, levels=(0.8, 0.9), durations=(10, 10), seed=0, plant="cstr")
    >>> r.shape, bool(((r >= 0.8) & (r <= 0.9)).all()), len(set(r[0]))
    ((2, 50), True, 5)
    """
    plant = _plants.get(plant)  # the public API: a user's name or file resolved here
    check_int("n", n)
    check_int("length", length)
    if n * length > MAX_SIZE["reference_samples"]:
        raise ValueError(
            f"n x length = {n} x {length} reference samples; at most {MAX_SIZE['reference_samples']} "
            "(MAX_SIZE['reference_samples']) are drawn at once"
        )
    lo, hi = plant.setpoint_range if levels is None else levels
    dlo, dhi = plant.hold_range if durations is None else durations
    out = plant.output
    if not (out.low <= lo <= hi <= out.high):
        raise ValueError(
            f"levels must be (low, high) inside [{out.low:g}, {out.high:g}] {out.unit} with low <= high; got {(lo, hi)}"
        )
    if not (1 <= dlo <= dhi) or int(dlo) != dlo or int(dhi) != dhi:
        raise ValueError(f"durations must be whole samples (low, high) with 1 <= low <= high; got {(dlo, dhi)}")
    rng = random_generator(seed)
    refs = np.empty((n, length))
    for i in range(n):
        k = 0
        while k < length:
            hold = int(rng.integers(int(dlo), int(dhi) + 1))
            refs[i, k : k + hold] = rng.uniform(lo, hi)
            k += hold
    return refs


def step_reference(steps: Iterable[tuple[float, float]], length: int = 100, *, plant) -> np.ndarray:
    """Build a step reference from ``(time [s], level)`` rows; each level holds until the next row's time.

    Parameters
    ----------
    steps : iterable of (float, float)
        Rows of time [s] and level [output unit]. The first row starts at time 0; times are strictly increasing
        whole samples (multiples of the class's :attr:`~ctxctrl.plants.PlantClass.ts`) below
        ``length * ts``; levels inside the output's range.
    length : int
        Samples of the episode, >= 1.
    plant : str or PlantClass
        The class, required (keyword): an object or a name or file for :func:`ctxctrl.plants.get` (the public
        API, a user's edge; no default class).

    Returns
    -------
    numpy.ndarray
        ``(length,)`` reference [output unit].

    Raises
    ------
    ValueError
        For no rows, a first time other than 0, times that are not whole samples, not increasing or past the
        episode's end, or a level the class's output cannot take (each message says which).

    Examples
    --------
    >>> step_reference([(0, 0.85), (30, 0.9)], length=4, plant="cstr").tolist()  # Ts = 15 s
    [0.85, 0.85, 0.9, 0.9]
    """
    return _step_reference([tuple(row) for row in steps], length, _plants.get(plant))  # the public API's edge


def _step_reference(rows: list, length: int, plant, numbers: Sequence[int] | None = None) -> np.ndarray:
    """:func:`step_reference` of ``rows``; ``numbers``: each row's number as the user counts them from the top
    (default 1, 2, …), for the messages that name a row."""
    plant = _plants.require(plant, "step_reference")
    check_int("length", length)
    ts, unit = plant.ts, plant.output.unit
    numbers = list(range(1, len(rows) + 1)) if numbers is None else list(numbers)
    if not rows:
        raise ValueError(f"steps is empty: give at least one (time [s], level [{unit}]) row starting at time 0")
    times = np.array([row[0] for row in rows], dtype=float)
    lv = np.array([row[1] for row in rows], dtype=float)
    if not (np.all(np.isfinite(times)) and np.all(np.isfinite(lv))):
        raise ValueError("step times and levels must be finite numbers")
    if times[0] != 0:
        raise ValueError(f"the first step must start at time 0 s; got {times[0]:g} s")
    samples = times / ts
    if np.any(np.abs(samples - np.round(samples)) > 1e-9):
        raise ValueError(f"step times must be whole samples: multiples of the sample time {ts:g} s")
    if np.any(np.diff(times) <= 0):
        raise ValueError(
            f"step times must be strictly increasing (no duplicate or unsorted rows); got {times.tolist()}"
        )
    if samples[-1] >= length:
        raise ValueError(f"step times must be below the episode's end {length * ts:g} s; got {times[-1]:g} s")
    out_of_range = [i for i, v in enumerate(lv) if not plant.output.low <= v <= plant.output.high]
    if out_of_range:
        many = len(out_of_range) > 1
        where = ", ".join(f"{lv[i]:g} {unit} at {times[i]:g} s" for i in out_of_range)
        raise ValueError(
            f"the level{'s' if many else ''} of the {_which_rows([numbers[i] for i in out_of_range])} from the top "
            f"({where}) {'are' if many else 'is'} outside what {plant.output.name} can take: each level must lie "
            f"in [{plant.output.low:g}, {plant.output.high:g}] {unit}"
        )
    out = np.empty(length)
    bounds = list(np.round(samples).astype(int)) + [length]
    for k, level in enumerate(lv):
        out[bounds[k] : bounds[k + 1]] = level
    return out


def step_reference_from_rows(rows: Iterable[tuple[object, object]], length: int = 100, *, plant) -> np.ndarray:
    """:func:`step_reference` from the rows of a table a user edits, where cells may be empty.

    Rows with both cells empty (None or NaN) are skipped; a row with one empty cell is refused, counted from
    the top (1 = the first row) as the user sees it in a table without row numbers.
    """

    def empty(v):
        return v is None or (isinstance(v, float) and np.isnan(v))

    unit = _plants.require(plant, "step_reference_from_rows").output.unit
    filled, numbers, partial = [], [], []
    for i, (time, level) in enumerate(rows, start=1):
        if empty(time) and empty(level):
            continue
        if empty(time) or empty(level):
            partial.append(i)
        filled.append((time, level))
        numbers.append(i)
    if partial:
        raise ValueError(
            f"the {_which_rows(partial)} from the top "
            f"need{'' if len(partial) > 1 else 's'} both a time [s] and a level [{unit}]"
        )
    try:
        rows = [(float(t), float(v)) for t, v in filled]
    except (TypeError, ValueError):
        raise ValueError("step times and levels must be numbers") from None
    return _step_reference(rows, length, plant, numbers)


def _ordinal(i: int) -> str:
    return f"{i}{'th' if 10 <= i % 100 <= 20 else {1: 'st', 2: 'nd', 3: 'rd'}.get(i % 10, 'th')}"


def _which_rows(numbers: Sequence[int]) -> str:
    """``[2]`` -> ``"2nd row"``, ``[2, 4, 5]`` -> ``"2nd, 4th and 5th rows"`` (rows counted from 1 at the top)."""
    ords = [_ordinal(i) for i in numbers]
    return f"{ords[0]} row" if len(ords) == 1 else ", ".join(ords[:-1]) + " and " + ords[-1] + " rows"


def preview_figure(r, y0: float | None = None, *, plant):
    """Plotly figure of a reference ``r (N,)`` and the reference model's ``y_d = M r`` from the output
    ``y0`` (default: the class's initial output), in the colours of :mod:`ctxctrl.sim.style`, the class's
    set-point range shaded."""
    from plotly.subplots import make_subplots

    plant = _plants.require(plant, "preview_figure")
    r = plant.check_reference(r)[0]  # (N,)
    y0 = plant.x0[plant.output_index] if y0 is None else y0
    y_d = plant.reference_model.simulate(r[None], [y0])[0]
    t = np.arange(len(r)) * plant.ts
    fig = make_subplots(rows=1, cols=1)
    lo, hi = plant.setpoint_range  # the class's set-points, shaded
    fig.add_hrect(y0=lo, y1=hi, fillcolor=BOUND_COLOR, opacity=0.12, line_width=0, layer="below")
    fig.add_scatter(x=t, y=r, name="r", line=dict(color=REFERENCE_COLOR, dash="dot", shape="hv"))
    fig.add_scatter(x=t, y=y_d, name="y_d (reference model)", line=dict(color=DESIRED_COLOR, dash="dash"))
    fig.update_layout(
        height=260,
        margin=dict(l=50, r=10, t=30, b=30),
        title="preview: r and y_d",
        xaxis_title="time [s]",
        yaxis_title=plant.output.column,
    )
    return fig
