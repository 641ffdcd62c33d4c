"""Unmeasured disturbances: schedules of changes in the plant's constants during an episode.

A :class:`DisturbanceSchedule` is a list of rows (time [s], constant, change, kind, ramp [s]) that turns the
constants of a batch of plants of one class ``theta (B, n_c)`` into constants over time ``(B, N, n_c)``; the
closed-loop runner and the training rollout both step the plant with ``theta[:, k]`` during sample ``k`` (one
implementation, see :func:`constants_over_time`), and no controller is told. Which constants act as a class's
unmeasured disturbances is the class's (:attr:`~ctxctrl.plants.PlantClass.disturbances`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np

from .. import plants as _plants
from ..core.validation import check_int, check_number

__all__ = [
    "ConstantChange",
    "DisturbanceSchedule",
    "constants_over_time",
    "random_feed_disturbances",
    "TABLE_COLUMNS",
    "schedule_from_table",
    "disturbance_scenarios",
    "DISTURBANCE_CHANGES",
    "MIN_DISTURBANCE_LENGTH",
    "MAX_EPISODE_S",
]

KINDS = ("relative", "value")

#: Steps of the disturbance-rejection section, as shares of each disturbance constant's largest step in the
#: class (:attr:`~ctxctrl.plants.PlantClass.disturbance_sizes`).
DISTURBANCE_CHANGES = (-1.0, -0.5, 0.5, 1.0)
MIN_DISTURBANCE_LENGTH = 60  #: shortest disturbance episode [samples]: room for the loop to settle and react
MAX_EPISODE_S = 86_400  #: longest long-run or disturbance episode [samples]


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
    """``(B, length, n_c)``: the constants ``theta (B, n_c)`` held over an episode (a new array)."""
    return np.repeat(theta[:, None, :], length, axis=1)


class DisturbanceSchedule:
    """Validated rows of :class:`ConstantChange` (tuples or dicts with the same fields are accepted).

    ``numbers``: the row numbers the messages name (default 1, 2, ...), e.g. those of a table with empty
    rows skipped; ``plant``: the :class:`~ctxctrl.plants.PlantClass` whose constants the rows name (required).
    """

    def __init__(self, changes: Iterable = (), numbers: Sequence[int] | None = None, *, plant):
        self.plant = _plants.require(plant, "DisturbanceSchedule")
        allowed = self.plant.constant_names
        changes = list(changes)
        numbers = range(1, len(changes) + 1) if numbers is None else list(numbers)
        if len(numbers) != len(changes):
            raise ValueError(f"{len(numbers)} row numbers for {len(changes)} disturbance rows")
        rows = []
        for i, c in zip(numbers, changes):
            if isinstance(c, dict):
                unknown = sorted(set(c) - set(ConstantChange.__dataclass_fields__))
                if unknown:
                    raise ValueError(
                        f"disturbance row {i}: unknown field(s) {unknown}; allowed: time_s, "
                        "constant, change, kind, ramp_s"
                    )
                c = ConstantChange(**c)
            elif not isinstance(c, ConstantChange):
                c = ConstantChange(*c)
            if c.constant not in allowed:
                raise ValueError(
                    f"disturbance row {i}: unknown constant {c.constant!r} of the {self.plant.name}; "
                    f"allowed: {', '.join(allowed)}"
                )
            if c.kind not in KINDS:
                raise ValueError(f"disturbance row {i}: kind must be one of {KINDS}; got {c.kind!r}")
            t = check_number(f"disturbance row {i}: time_s [s]", c.time_s, 0)
            change = check_number(f"disturbance row {i}: change", c.change)
            ramp = check_number(f"disturbance row {i}: ramp_s [s]", c.ramp_s, 0)
            if c.kind == "relative" and change <= -1:
                raise ValueError(
                    f"disturbance row {i}: a relative change of {change:+.0%} drives {c.constant} "
                    "to <= 0; allowed: > -100 %"
                )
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
            ts = self.plant.ts
            if c.time_s > (length - 1) * ts:
                raise ValueError(
                    f"disturbance row {self._rows[id(c)]}: time {c.time_s:g} s is outside the "
                    f"episode (0 to {(length - 1) * ts:g} s)"
                )

    def apply(self, theta: np.ndarray, length: int) -> np.ndarray:
        """Constants over time ``(B, length, n_c)`` of plants ``theta (B, n_c)`` under this schedule."""
        self.check_length(length)
        out = _held(np.asarray(theta, dtype=float), length)
        t = np.arange(length) * self.plant.ts
        for c in self.changes:
            j = self.plant.constant_names.index(c.constant)
            k0 = int(np.searchsorted(t, c.time_s))  # first sample at or after the row's time
            before = out[:, k0, j].copy()  # (B,)
            target = before * (1 + c.change) if c.kind == "relative" else np.full_like(before, c.change)
            frac = (t >= c.time_s).astype(float) if c.ramp_s == 0 else np.clip((t - c.time_s) / c.ramp_s, 0, 1)
            out[:, :, j] += frac[None, :] * (target - before)[:, None]
        if np.any(np.sign(out) != np.sign(self.plant.nominal)):
            raise ValueError("the disturbance schedule drives a constant to zero or across its sign on some plant")
        return out


def constants_over_time(theta, length: int, disturbances, plant) -> np.ndarray:
    """``(B, length, n_c)`` constants of each sample: ``theta (B, n_c)`` held, or changed by ``disturbances``.

    ``disturbances`` is a :class:`DisturbanceSchedule` (or its rows) for every episode, a sequence of ``B``
    schedules (one per episode), an array ``(B, length, n_c)`` given directly, or None; ``plant`` the
    :class:`~ctxctrl.plants.PlantClass` (required). The one check of constants over time: the evaluation and the
    closed-loop runner both build theirs here.
    """
    plant = _plants.require(plant, "constants_over_time")
    theta = np.asarray(theta, dtype=float)
    if disturbances is None:
        return _held(theta, length)
    if (
        isinstance(disturbances, (list, tuple))
        and disturbances
        and all(isinstance(s, DisturbanceSchedule) for s in disturbances)
    ):
        if len(disturbances) != theta.shape[0]:
            raise ValueError(
                f"{len(disturbances)} disturbance schedules for {theta.shape[0]} episodes: give one "
                "per episode, or one schedule for all"
            )
        return np.concatenate([s.apply(theta[i : i + 1], length) for i, s in enumerate(disturbances)])
    if isinstance(disturbances, np.ndarray):
        if disturbances.shape != (theta.shape[0], length, plant.n_constants):
            raise ValueError(
                f"constants over time must have shape ({theta.shape[0]}, {length}, "
                f"{plant.n_constants}); got {disturbances.shape}"
            )
        if not np.all(np.isfinite(disturbances)) or np.any(np.sign(disturbances) != np.sign(plant.nominal)):
            raise ValueError("constants over time must be finite and keep the sign of their nominal values")
        return disturbances.astype(float)
    if not isinstance(disturbances, DisturbanceSchedule):
        disturbances = DisturbanceSchedule(disturbances, plant=plant)
    if disturbances.plant is not plant:
        raise ValueError(
            f"a disturbance schedule of the {disturbances.plant.name} cannot change plants of the {plant.name}"
        )
    return disturbances.apply(theta, length)


def random_feed_disturbances(
    theta: np.ndarray,
    length: int,
    rng: np.random.Generator,
    share: float,
    max_change: float | None = None,
    constants: Sequence[str] | None = None,
    first_samples: int = 10,
    *,
    plant,
    last_sample: int | None = None,
) -> np.ndarray:
    """Training draws: on a ``share`` of the episodes one step of ``U[-m, m]`` (relative) in one of
    ``constants`` (default the class's disturbances) at a sample uniform in ``[first_samples, last_sample)``
    (default ``length``);
    ``m`` is ``max_change`` for every constant, or (None) each constant's largest step in the class
    (:attr:`~ctxctrl.plants.PlantClass.disturbance_sizes`). Returns ``(B, length, n_c)``."""
    plant = _plants.require(plant, "random_feed_disturbances")
    constants = plant.disturbances if constants is None else constants
    if not constants:
        raise ValueError(f"the {plant.name} names no disturbance constants: give constants=[...]")
    theta = np.asarray(theta, dtype=float)
    n = theta.shape[0]
    out = _held(theta, length)
    hit = rng.random(n) < share
    which = rng.integers(0, len(constants), n)
    end = length if last_sample is None else min(last_sample, length)
    when = rng.uniform(min(first_samples, end - 1), end, n)
    change = rng.uniform(-1.0, 1.0, n)
    t = np.arange(length)
    for b in np.flatnonzero(hit):
        name = constants[which[b]]
        j = plant.constant_names.index(name)
        change[b] *= plant.disturbance_sizes.get(name, 1.0) if max_change is None else max_change
        out[b, t >= when[b], j] *= 1 + change[b]
    return out


#: Columns of a disturbance table (the dashboard's editor): time [s], constant, change, kind, ramp [s].
TABLE_COLUMNS = ("time [s]", "constant", "change", "kind", "ramp [s]")


def schedule_from_table(rows: Iterable[dict], length: int, *, plant) -> DisturbanceSchedule:
    """A checked schedule for an episode of ``length`` samples from table rows (dicts keyed by
    :data:`TABLE_COLUMNS`; ``kind`` empty means ``"relative"``, ``ramp [s]`` empty means a step).

    Rows with every cell empty are skipped; any other empty cell, an unknown constant, a change driving a
    constant to <= 0, NaN or a time outside the episode is a ValueError naming the row (counted from 1,
    as shown).
    """

    def empty(v) -> bool:
        return v is None or (isinstance(v, str) and not v.strip()) or (isinstance(v, float) and math.isnan(v))

    if isinstance(rows, (str, bytes, dict)) or not isinstance(rows, Iterable):
        raise ValueError(
            f"disturbance rows must be a list of rows (tables keyed by {list(TABLE_COLUMNS)}); "
            f"got {type(rows).__name__}"
        )
    changes = []
    for i, row in enumerate(rows, 1):
        if not isinstance(row, dict):
            raise ValueError(
                f"disturbance row {i} must be a table keyed by {list(TABLE_COLUMNS)}; got {type(row).__name__}"
            )
        cells = {c: row.get(c) for c in TABLE_COLUMNS}
        if all(empty(v) for v in cells.values()):
            continue
        missing = [c for c in ("time [s]", "constant", "change") if empty(cells[c])]
        if missing:
            raise ValueError(f"disturbance row {i}: {', '.join(missing)} missing")
        changes.append(
            (
                i,
                ConstantChange(
                    cells["time [s]"],
                    str(cells["constant"]).strip(),
                    cells["change"],
                    "relative" if empty(cells["kind"]) else str(cells["kind"]).strip(),
                    0.0 if empty(cells["ramp [s]"]) else cells["ramp [s]"],
                ),
            )
        )
    schedule = DisturbanceSchedule([c for _, c in changes], numbers=[i for i, _ in changes], plant=plant)
    schedule.check_length(length)
    return schedule


def disturbance_scenarios(
    n_plants: int,
    *,
    plant,
    length: int = 600,
    constants: Sequence[str] | None = None,
    changes: Sequence[float] = DISTURBANCE_CHANGES,
    seed: int | None = None,
):
    """The seeded episodes of the disturbance-rejection section of a plant class.

    Per plant: one step of every ``change`` (a share of the constant's largest step in the class) in every
    disturbance constant (default the class's), at a sample uniform in [1/3, 1/2] of the episode, the output
    held at a set-point uniform in the class's range; one mixed case (a random one of those steps, and a
    reference step of ±[0.2, 0.6] × the set-point range 10-20 % of the episode later); one hold with no
    disturbance.

    Returns ``(rows, refs (E, length), schedules)``: a dict per episode (``plant``, ``scenario``, ``constant``,
    ``change`` (the relative step), ``disturbance time [s]``, ``set-point``), the references and one
    :class:`~ctxctrl.sim.disturbances.DisturbanceSchedule` per episode (empty for a hold).
    """
    cls = _plants.require(plant, "disturbance_scenarios")
    check_int("n_plants", n_plants)
    length = check_int("length [samples]", length, MIN_DISTURBANCE_LENGTH, MAX_EPISODE_S)
    constants, changes = tuple(cls.disturbances if constants is None else constants), tuple(changes)
    if not constants or not changes:
        raise ValueError(f"constants and changes must not be empty (the {cls.name} names no disturbance constants)")
    size = {c: cls.disturbance_sizes.get(c, 1.0) for c in constants}
    DisturbanceSchedule([(0.0, c, ch * size[c]) for c in constants for ch in changes], plant=cls)  # names a bad row
    lo, hi = cls.setpoint_range
    rng = np.random.default_rng(seed)
    rows, refs, schedules = [], [], []
    for p in range(n_plants):
        cases = [("step", c, ch * size[c]) for c in constants for ch in changes]
        cases.append(("mixed",) + cases[int(rng.integers(len(cases)))][1:])
        cases.append(("hold", "", 0.0))
        for scenario, constant, change in cases:
            level = float(rng.uniform(lo, hi))
            ref = np.full(length, level)
            t_d = 0 if scenario == "hold" else int(rng.integers(length // 3, length // 2 + 1))
            if scenario == "mixed":
                t_r = t_d + int(rng.integers(length // 10, length // 5 + 1))
                ref[t_r:] = np.clip(level + rng.choice([-1, 1]) * rng.uniform(0.2, 0.6) * (hi - lo), lo, hi)
            rows.append(
                {
                    "plant": p,
                    "scenario": scenario,
                    "constant": constant or "none",
                    "change": change,
                    "disturbance time [s]": t_d * cls.ts,
                    f"set-point [{cls.output.unit}]": level,
                }
            )
            refs.append(ref)
            schedules.append(
                DisturbanceSchedule([] if scenario == "hold" else [(t_d * cls.ts, constant, change)], plant=cls)
            )
    return rows, np.array(refs), schedules
