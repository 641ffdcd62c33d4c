"""The MV guard: the one gate every MV value ``ctxctrl serve`` writes to a valve passes (:class:`MVGuard`).

What it approves is finite, representable in the node's OPC UA data type, inside the configured (or the class's)
input range and, measured on the value the node will hold scaled back to engineering units (:class:`Scale`),
within ``rate_per_s`` times the wall-clock seconds since the previous write (at most one period) of the MV as
read, whatever the controller, the scaling or the server returned; else it refuses (:class:`GuardRefused`) and
nothing is written. It does no I/O and imports nothing of ctxctrl, so it can be read and tested alone;
``docs/serve.md`` (*The one guard*) has the contract.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["Scale", "MVGuard", "Approved", "GuardRefused", "INT_RANGES", "NUMERIC_TYPES"]


@dataclass(frozen=True)
class Scale:
    """Engineering value = raw tag value × ``gain`` + ``offset``, in ``unit`` (the class signal's unit)."""

    gain: float = 1.0
    offset: float = 0.0
    unit: str = ""

    def to_eng(self, raw: float) -> float:
        """The engineering value of the raw tag value ``raw`` (inf or NaN where it overflows, never an error)."""
        return float(raw) * self.gain + self.offset

    def to_raw(self, eng: float) -> float:
        """The raw tag value of the engineering value ``eng`` (inf or NaN where it overflows or the gain is 0)."""
        return (float(eng) - self.offset) / self.gain if self.gain else math.nan


#: OPC UA integer types an MV, PV, SP or heartbeat node may have, and the values each holds
INT_RANGES = {
    "SByte": (-(2**7), 2**7 - 1),
    "Byte": (0, 2**8 - 1),
    "Int16": (-(2**15), 2**15 - 1),
    "UInt16": (0, 2**16 - 1),
    "Int32": (-(2**31), 2**31 - 1),
    "UInt32": (0, 2**32 - 1),
    "Int64": (-(2**63), 2**63 - 1),
    "UInt64": (0, 2**64 - 1),
}
NUMERIC_TYPES = ("Double", "Float", *INT_RANGES)  #: data types a numeric tag (PV, SP, MV, heartbeat) may have


def _typed(raw: float, vt: str):
    """``raw`` as the value a node of type ``vt`` stores (float32 rounding, whole numbers), or None where it
    cannot hold it (not finite, past the type's range)."""
    if not math.isfinite(raw):
        return None
    if vt == "Float":
        with np.errstate(over="ignore"):
            value = float(np.float32(raw))
        return value if math.isfinite(value) else None
    if vt in INT_RANGES:
        lo, hi = INT_RANGES[vt]
        value = int(round(raw))
        return value if lo <= value <= hi else None
    return float(raw)


def _neighbour(value, vt: str, toward: float):
    """The next value a node of type ``vt`` can hold after ``value``, in the direction of ``toward``, or None where
    there is none (past the type's range: a UInt16 node has no value below 0)."""
    if vt in INT_RANGES:
        step = value + (1 if toward > value else -1 if toward < value else 0)
    elif vt == "Float":
        step = float(np.nextafter(np.float32(value), np.float32(toward)))
    else:
        step = float(np.nextafter(value, toward))
    return _typed(step, vt)


class GuardRefused(Exception):
    """The guard wrote nothing: no value in the input's range, its rate limit and its node's type exists."""


@dataclass(frozen=True)
class Approved:
    """MV values the guard let through: ``eng`` as the plant receives them [input units] (the raw value as the
    node stores it, scaled back) and ``raw`` the typed values to write, one per MV."""

    eng: np.ndarray
    raw: tuple
    restored: tuple  #: indices of the MVs found outside their range and brought to its nearest bound


class MVGuard:
    """The one gate every MV write of :class:`~ctxctrl.apps.serve.loop.ServeLoop` passes: what it approves is
    finite, representable in the node's type, inside ``[low, high]`` and, for an MV read inside its range, within
    ``rate_per_s`` times the wall-clock seconds since the previous approved write (at most ``period_s``) of the MV
    as read now.

    An MV read outside its range is brought to the nearest bound in one write (the range wins over the rate:
    the least move that makes it legal); an MV read non-finite, a non-finite request or a value no node value
    satisfies is refused (:class:`GuardRefused`: nothing written). Every check is made on the value the node
    will hold (float32 rounding of a Float node, whole numbers of an integer node) scaled back through its
    ``[scaling]``, not on the request. The clock is the caller's (``now``, seconds, monotonic).

    Parameters
    ----------
    low, high : array_like
        ``(n_u,)`` input range [input units], finite, ``low < high``.
    rate_per_s : array_like
        ``(n_u,)`` largest change of each input per wall-clock second, > 0.
    period_s : float
        The loop's sample period [s]; the time since the last write counts up to this much.
    scales : sequence of Scale
        Each MV's raw tag value to engineering units.
    types : sequence of str, optional
        Each MV node's OPC UA data type (:data:`NUMERIC_TYPES`; default Double), set at connect by :meth:`bind`.
    names : sequence of str, optional
        The inputs' names, for the refusals' messages (default ``MV 0``, ``MV 1``, ...).

    Examples
    --------
    >>> g = MVGuard([0, 0], [400, 400], [5.0, 5.0], 1.0, [Scale(), Scale()])
    >>> g.approve([500.0, 100.0], [200.0, 100.0], now=10.0).eng.tolist()
    [205.0, 100.0]
    >>> g.approve([500.0, 100.0], [205.0, 100.0], now=10.5).eng.tolist()  # half a second later
    [207.5, 100.0]
    >>> g.approve([0.0, 0.0], [1000.0, 100.0], now=11.5).eng.tolist()  # the first MV read at 1000: brought inside
    [400.0, 95.0]
    """

    def __init__(self, low, high, rate_per_s, period_s: float, scales, types=None, names=None):
        self.low, self.high = np.asarray(low, dtype=float), np.asarray(high, dtype=float)
        self.rate = np.asarray(rate_per_s, dtype=float)
        n = len(self.low)
        if not (
            self.high.shape == self.rate.shape == (n,)
            and np.all(np.isfinite(self.low) & np.isfinite(self.high) & (self.low < self.high))
            and np.all(np.isfinite(self.rate) & (self.rate > 0))
            and math.isfinite(period_s)
            and period_s > 0
        ):
            raise ValueError("MVGuard needs finite low < high, rate_per_s > 0 and period_s > 0, one per input")
        self.period_s, self.scales = float(period_s), tuple(scales)
        self.names = tuple(names or (f"MV {i}" for i in range(n)))
        self.bind(types or ("Double",) * n)
        self.last_write = None  #: the caller's clock at the last approved write (None: none yet)

    def bind(self, types) -> None:
        """Set each MV node's data type (read at connect)."""
        types = tuple(types)
        if len(types) != len(self.low) or any(t not in NUMERIC_TYPES for t in types):
            raise ValueError(f"MV node types must be {len(self.low)} of {', '.join(NUMERIC_TYPES)}; got {types}")
        self.types = types

    def max_step(self, now: float) -> np.ndarray:
        """Largest move of each input allowed at ``now``: the rate times the wall seconds since the last
        approved write, at most one ``period_s`` (a first write: one ``period_s``)."""
        dt = self.period_s if self.last_write is None else min(max(now - self.last_write, 0.0), self.period_s)
        return self.rate * dt

    def approve(self, u, mv_read, now: float) -> Approved:
        """The write for the request ``u`` with the MVs as read now.

        Parameters
        ----------
        u : array_like
            ``(n_u,)`` the controller's request [input units] (ignored for an MV read outside its range).
        mv_read : array_like
            ``(n_u,)`` the MVs as read this sample [input units], the reference of the rate limit.
        now : float
            The caller's monotonic clock [s]; the approval becomes the last write.

        Returns
        -------
        Approved
            The values to write (typed, one per MV) and what the plant receives.

        Raises
        ------
        GuardRefused
            Nothing to write: an MV read not finite, a non-finite request, or no safe value of a node's type.
        """
        u = np.asarray(u, dtype=float).reshape(-1)
        ref = np.asarray(mv_read, dtype=float).reshape(-1)
        n = len(self.low)
        if u.shape != (n,) or ref.shape != (n,):
            raise GuardRefused(f"{n} inputs expected; got {u.size} requested, {ref.size} read")
        if not np.all(np.isfinite(ref)):
            raise GuardRefused(f"MV read not finite ({ref.tolist()})")
        outside = (ref < self.low) | (ref > self.high)
        if not np.all(np.isfinite(u) | outside):
            raise GuardRefused(f"requested input not finite ({u.tolist()})")
        step = self.max_step(now)
        target = np.where(outside, np.clip(ref, self.low, self.high), np.clip(u, ref - step, ref + step))
        target = np.clip(target, self.low, self.high)
        eng, raw = [], []
        for i in range(n):
            value = self._one(i, target[i], ref[i], None if outside[i] else step[i])
            eng.append(self.scales[i].to_eng(value))
            raw.append(value)
        self.last_write = now
        return Approved(np.array(eng), tuple(raw), tuple(int(i) for i in np.flatnonzero(outside)))

    def _one(self, i: int, target: float, ref: float, step):
        """The typed raw value for MV ``i`` nearest ``target`` that satisfies the checks (``step`` None: the
        range only)."""
        scale, vt, lo, hi = self.scales[i], self.types[i], self.low[i], self.high[i]

        def ok(value) -> bool:
            if value is None:
                return False
            eng = scale.to_eng(value)
            return math.isfinite(eng) and lo <= eng <= hi and (step is None or abs(eng - ref) <= step)

        inside = ref if step is not None else 0.5 * (lo + hi)  # a value known to pass: the MV as read, mid-range
        toward = scale.to_raw(inside)
        value = _typed(scale.to_raw(target), vt)
        for _ in range(8):  # rounding to the node's type may step outside by an ulp or a count: back inwards
            if ok(value):
                return value
            if value is None or not math.isfinite(toward):
                break
            value = _neighbour(value, vt, toward)
        value = _typed(toward, vt)  # no move at all (or mid-range, for an MV brought inside)
        if ok(value):
            return value
        raise GuardRefused(
            f"{self.names[i]}: no value of its {vt} node within [{lo:g}, {hi:g}]"
            + ("" if step is None else f" and {step:g} of {ref:g}")
            + f" with gain {scale.gain:g}, offset {scale.offset:g}"
        )
