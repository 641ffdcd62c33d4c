"""Unmeasured disturbances: schedules of changes in the plant's constants during an episode.

A :class:`DisturbanceSchedule` is a list of rows (time [s], constant, change, kind, ramp [s]) that turns the
constants of a batch of plants ``theta (B, 19)`` into constants over time ``(B, N, 19)``; the closed-loop
runner and the training rollout both step the plant with ``theta[:, k]`` during sample ``k`` (one
implementation, see :func:`constants_over_time`), and no controller is told. The classic unmeasured
disturbances of the evaporator are the feed flow F1, its composition X1 and temperature T1, and the
cooling-water inlet temperature T200 (:data:`FEED_DISTURBANCES`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np

from .plant import N_PARAMETERS, PARAMETER_NAMES, TS
from .settings import check_int, check_number

__all__ = ["FEED_DISTURBANCES", "ConstantChange", "DisturbanceSchedule", "constants_over_time",
           "random_feed_disturbances", "TABLE_COLUMNS", "schedule_from_table"]

#: The evaporator's classic unmeasured disturbances (Newell & Lee 1989).
FEED_DISTURBANCES = ("F1", "X1", "T1", "T200")
KINDS = ("relative", "value")


@dataclass(frozen=True)
class ConstantChange:
    """One row of a schedule.

    From ``time_s`` on, ``constant`` moves to ``value_before * (1 + change)`` (``kind="relative"``: 0.1 is
    +10 %) or to ``change`` itself (``kind="value"``, in the constant's unit), as a step (``ramp_s = 0``)
    or a linear ramp over ``ramp_s`` seconds. ``value_before`` is the plant's own value when the row starts.
    """

    time_s: float
    constant: str
    change: float
    kind: str = "relative"
    ramp_s: float = 0.0


def _held(theta: np.ndarray, length: int) -> np.ndarray:
    """``(B, length, 19)``: the constants ``theta (B, 19)`` held over an episode (a new array)."""
    return np.repeat(theta[:, None, :], length, axis=1)


class DisturbanceSchedule:
    """Validated rows of :class:`ConstantChange` (tuples or dicts with the same fields are accepted).

    ``numbers``: the row numbers the messages name (default 1, 2, ...), e.g. those of a table with empty
    rows skipped.
    """

    def __init__(self, changes: Iterable = (), numbers: Sequence[int] | None = None):
        changes = list(changes)
        numbers = range(1, len(changes) + 1) if numbers is None else list(numbers)
        if len(numbers) != len(changes):
            raise ValueError(f"{len(numbers)} row numbers for {len(changes)} disturbance rows")
        rows = []
        for i, c in zip(numbers, changes):
            if isinstance(c, dict):
                unknown = sorted(set(c) - set(ConstantChange.__dataclass_fields__))
                if unknown:
                    raise ValueError(f"disturbance row {i}: unknown field(s) {unknown}; allowed: time_s, "
                                     "constant, change, kind, ramp_s")
                c = ConstantChange(**c)
            elif not isinstance(c, ConstantChange):
                c = ConstantChange(*c)
            if c.constant not in PARAMETER_NAMES:
                raise ValueError(f"disturbance row {i}: unknown constant {c.constant!r}; allowed: "
                                 f"{', '.join(PARAMETER_NAMES)}")
            if c.kind not in KINDS:
                raise ValueError(f"disturbance row {i}: kind must be one of {KINDS}; got {c.kind!r}")
            t = check_number(f"disturbance row {i}: time_s [s]", c.time_s, 0)
            change = check_number(f"disturbance row {i}: change", c.change)
            ramp = check_number(f"disturbance row {i}: ramp_s [s]", c.ramp_s, 0)
            if c.kind == "relative" and change <= -1:
                raise ValueError(f"disturbance row {i}: a relative change of {change:+.0%} drives {c.constant} "
                                 "to <= 0; allowed: > -100 %")
            if c.kind == "value" and change <= 0:
                raise ValueError(f"disturbance row {i}: {c.constant} must stay > 0; got {change}")
            rows.append(ConstantChange(t, c.constant, change, c.kind, ramp))
        self.changes = tuple(sorted(rows, key=lambda r: r.time_s))
        self._rows = {id(r): i for i, r in zip(numbers, rows)}

    def __len__(self) -> int:
        return len(self.changes)

    def __repr__(self) -> str:
        return f"DisturbanceSchedule({list(self.changes)!r})"

    def check_length(self, length: int) -> None:
        """Every row must start inside an episode of ``length`` samples."""
        check_int("episode length", length)
        for c in self.changes:
            if c.time_s >= length * TS:
                raise ValueError(f"disturbance row {self._rows[id(c)]}: time {c.time_s:g} s is outside the "
                                 f"episode (0 to {(length - 1) * TS:g} s)")

    def apply(self, theta: np.ndarray, length: int) -> np.ndarray:
        """Constants over time ``(B, length, 19)`` of plants ``theta (B, 19)`` under this schedule."""
        self.check_length(length)
        out = _held(np.asarray(theta, dtype=float), length)
        t = np.arange(length) * TS
        for c in self.changes:
            j = PARAMETER_NAMES.index(c.constant)
            k0 = int(np.searchsorted(t, c.time_s))  # first sample at or after the row's time
            before = out[:, k0, j].copy()  # (B,)
            target = before * (1 + c.change) if c.kind == "relative" else np.full_like(before, c.change)
            frac = (t >= c.time_s).astype(float) if c.ramp_s == 0 else np.clip((t - c.time_s) / c.ramp_s, 0, 1)
            out[:, :, j] += frac[None, :] * (target - before)[:, None]
        if np.any(out <= 0):
            raise ValueError("the disturbance schedule drives a constant to <= 0 on some plant")
        return out


def constants_over_time(theta, length: int, disturbances=None) -> np.ndarray:
    """``(B, length, 19)`` constants of each sample: ``theta (B, 19)`` held, or changed by ``disturbances``.

    ``disturbances`` is a :class:`DisturbanceSchedule` (or its rows) for every episode, a sequence of ``B``
    schedules (one per episode), an array ``(B, length, 19)`` given directly, or None. The one check of
    constants over time: the evaluation and the closed-loop runner both build theirs here.
    """
    theta = np.asarray(theta, dtype=float)
    if disturbances is None:
        return _held(theta, length)
    if isinstance(disturbances, (list, tuple)) and disturbances \
            and all(isinstance(s, DisturbanceSchedule) for s in disturbances):
        if len(disturbances) != theta.shape[0]:
            raise ValueError(f"{len(disturbances)} disturbance schedules for {theta.shape[0]} episodes: give one "
                             "per episode, or one schedule for all")
        return np.concatenate([s.apply(theta[i:i + 1], length) for i, s in enumerate(disturbances)])
    if isinstance(disturbances, np.ndarray):
        if disturbances.shape != (theta.shape[0], length, N_PARAMETERS):
            raise ValueError(f"constants over time must have shape ({theta.shape[0]}, {length}, "
                             f"{N_PARAMETERS}); got {disturbances.shape}")
        if not np.all(np.isfinite(disturbances)) or np.any(disturbances <= 0):
            raise ValueError("constants over time must be finite and > 0")
        return disturbances.astype(float)
    if not isinstance(disturbances, DisturbanceSchedule):
        disturbances = DisturbanceSchedule(disturbances)
    return disturbances.apply(theta, length)


def random_feed_disturbances(theta: np.ndarray, length: int, rng: np.random.Generator, share: float,
                             max_change: float = 0.2, constants: Sequence[str] = FEED_DISTURBANCES,
                             first_s: float = 10.0) -> np.ndarray:
    """Training draws: on a ``share`` of the episodes one step of ``U[-max_change, max_change]`` (relative)
    in one of ``constants`` at a time uniform in ``[first_s, length)`` s. Returns ``(B, length, 19)``."""
    theta = np.asarray(theta, dtype=float)
    n = theta.shape[0]
    out = _held(theta, length)
    hit = rng.random(n) < share
    which = rng.integers(0, len(constants), n)
    when = rng.uniform(min(first_s, length - 1), length, n)
    change = rng.uniform(-max_change, max_change, n)
    t = np.arange(length) * TS
    for b in np.flatnonzero(hit):
        j = PARAMETER_NAMES.index(constants[which[b]])
        out[b, t >= when[b], j] *= 1 + change[b]
    return out


#: Columns of a disturbance table (the dashboard's editor): time [s], constant, change, kind, ramp [s].
TABLE_COLUMNS = ("time [s]", "constant", "change", "kind", "ramp [s]")


def schedule_from_table(rows: Iterable[dict], length: int) -> DisturbanceSchedule:
    """A checked schedule for an episode of ``length`` samples from table rows (dicts keyed by
    :data:`TABLE_COLUMNS`; ``kind`` empty means ``"relative"``, ``ramp [s]`` empty means a step).

    Rows with every cell empty are skipped; any other empty cell, an unknown constant, a change driving a
    constant to <= 0, NaN or a time outside the episode is a ValueError naming the row (counted from 1,
    as shown).
    """
    def empty(v) -> bool:
        return v is None or (isinstance(v, str) and not v.strip()) or (isinstance(v, float) and math.isnan(v))

    changes = []
    for i, row in enumerate(rows, 1):
        cells = {c: row.get(c) for c in TABLE_COLUMNS}
        if all(empty(v) for v in cells.values()):
            continue
        missing = [c for c in ("time [s]", "constant", "change") if empty(cells[c])]
        if missing:
            raise ValueError(f"disturbance row {i}: {', '.join(missing)} missing")
        changes.append((i, ConstantChange(cells["time [s]"], str(cells["constant"]).strip(), cells["change"],
                                          "relative" if empty(cells["kind"]) else str(cells["kind"]).strip(),
                                          0.0 if empty(cells["ramp [s]"]) else cells["ramp [s]"])))
    schedule = DisturbanceSchedule([c for _, c in changes], numbers=[i for i, _ in changes])  # rows as shown
    schedule.check_length(length)
    return schedule
