"""Reference signals and the reference model M that the closed loop must match.

M is the Tustin discretisation at Ts = 1 s of ``M(s) = (0.01 s + 1) / (1.25 s + 1)`` (unit DC gain)::

    x+  = 0.4286 x + 0.7143 r
    y_d = 0.5669 x + 0.2914 r

Initial state (a documented choice; the paper's ``x^M_0 <- x_0`` is ambiguous): ``x^M_0 = 1.25 y_0``, the
steady state of M for a constant reference equal to the initial output, so ``y_d`` starts at the plant's
initial output instead of jumping. M has direct feed-through while the plant output does not, so at every
reference step ``y_d`` moves at once by ``0.2914 Δr`` and no controller can follow in that sample.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np
import torch

from .settings import check_int

__all__ = ["ReferenceModel", "REFERENCE_MODEL", "LEVEL_RANGE", "random_step_references", "step_reference",
           "step_reference_from_rows", "preview_figure",
           "check_reference"]

LEVEL_RANGE = (0.0, 100.0)  #: physically meaningful product composition X2 [%]


@dataclass(frozen=True)
class ReferenceModel:
    """First-order discrete reference model ``x+ = a x + b r, y_d = c x + d r`` (states and outputs in %).

    Build it with :meth:`tustin`; the paper prints its coefficients rounded to four digits
    (0.4286, 0.7143, 0.5669, 0.2914), whose DC gain is 1.000075 instead of 1. We keep the exact values.
    """

    a: float
    b: float
    c: float
    d: float

    @classmethod
    def tustin(cls, tau_num: float = 0.01, tau_den: float = 1.25, ts: float = 1.0) -> "ReferenceModel":
        """Tustin discretisation of ``(tau_num s + 1) / (tau_den s + 1)`` (times in s) at sampling ``ts``.

        The state realisation is the paper's: ``b = 2 tau_den / (2 tau_den + ts)``.
        """
        if not (tau_num >= 0 and tau_den > 0 and ts > 0):
            raise ValueError("need tau_num >= 0 s, tau_den > 0 s and ts > 0 s")
        n, m = 2 * tau_num / ts, 2 * tau_den / ts
        a = (m - 1) / (m + 1)
        d = (n + 1) / (m + 1)
        b = m / (m + 1)
        c = ((1 - n) / (m + 1) + d * a) / b
        return cls(a, b, c, d)

    @property
    def state_per_output(self) -> float:
        """Steady-state ``x / y_d`` for a constant reference (1.25 for the paper's M)."""
        dc_gain = self.c * self.b / (1.0 - self.a) + self.d
        return self.b / (1.0 - self.a) / dc_gain

    def simulate(self, r, y0):
        """Desired output ``y_d (B, N)`` for references ``r (B, N)`` starting consistent with ``y0 (B,)``.

        Accepts numpy arrays (returns numpy) or torch tensors (returns torch, differentiable).
        """
        is_numpy = not isinstance(r, torch.Tensor)
        rt = torch.tensor(np.asarray(r, dtype=float)) if is_numpy else r
        y0t = torch.as_tensor(y0, dtype=rt.dtype, device=rt.device)
        x = self.state_per_output * y0t * torch.ones_like(rt[..., 0])
        out = []
        for k in range(rt.shape[-1]):
            out.append(self.c * x + self.d * rt[..., k])
            x = self.a * x + self.b * rt[..., k]
        yd = torch.stack(out, dim=-1)
        return yd.numpy() if is_numpy else yd

    def invert(self, y_d, y0):
        """Virtual reference ``r (B, N)`` under which M would output ``y_d (B, N)`` (VRFT's ``M^{-1}``).

        Starts M at the same state as :meth:`simulate` does, so ``simulate(invert(y, y0), y0) == y``.
        """
        is_numpy = not isinstance(y_d, torch.Tensor)
        yt = torch.tensor(np.asarray(y_d, dtype=float)) if is_numpy else y_d
        y0t = torch.as_tensor(y0, dtype=yt.dtype, device=yt.device)
        x = self.state_per_output * y0t * torch.ones_like(yt[..., 0])
        out = []
        for k in range(yt.shape[-1]):
            r = (yt[..., k] - self.c * x) / self.d
            out.append(r)
            x = self.a * x + self.b * r
        r = torch.stack(out, dim=-1)
        return r.numpy() if is_numpy else r


REFERENCE_MODEL = ReferenceModel.tustin(0.01, 1.25, 1.0)  #: the paper's M


def check_reference(r, name: str = "reference") -> np.ndarray:
    """Validate references: shape (N,) or (B, N), N >= 1, finite, inside LEVEL_RANGE [%]; returns (B, N)."""
    raw = np.asarray(r)
    if raw.dtype.kind not in "iuf":  # bool, complex, strings, objects: not levels in %
        raise ValueError(f"{name} must hold real numbers (levels of X2 in %); got dtype {raw.dtype}")
    arr = raw.astype(float)
    if arr.ndim == 1:
        arr = arr[None]
    if arr.ndim != 2 or arr.shape[0] == 0 or arr.shape[1] == 0:
        raise ValueError(f"{name} must have shape (N,) or (B, N) with B, N >= 1; got {np.shape(r)}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite; it holds NaN or inf")
    lo, hi = LEVEL_RANGE
    if np.any(arr < lo) or np.any(arr > hi):
        raise ValueError(f"{name} levels must lie in [{lo}, {hi}] % (X2); got {arr.min():.3g} to {arr.max():.3g}")
    return arr


def random_step_references(n: int, length: int = 100, levels: Sequence[float] = (20.0, 25.0),
                           durations: Sequence[float] = (20, 50), seed: int | None = None) -> np.ndarray:
    """Random piecewise-constant references as in the paper: ``(n, length)`` in %.

    Each episode holds a level drawn uniformly in ``levels`` [%] for a whole number of samples drawn
    uniformly in ``durations`` [s], then draws the next, until ``length`` samples are filled.
    """
    check_int("n", n)
    check_int("length", length)
    lo, hi = levels
    dlo, dhi = durations
    if not (LEVEL_RANGE[0] <= lo <= hi <= LEVEL_RANGE[1]):
        raise ValueError(f"levels must be (low, high) inside {LEVEL_RANGE} % with low <= high; got {levels}")
    if not (1 <= dlo <= dhi) or int(dlo) != dlo or int(dhi) != dhi:
        raise ValueError(f"durations must be whole samples (low, high) with 1 <= low <= high; got {durations}")
    rng = np.random.default_rng(seed)
    out = np.empty((n, length))
    for i in range(n):
        k = 0
        while k < length:
            hold = int(rng.integers(int(dlo), int(dhi) + 1))
            out[i, k:k + hold] = rng.uniform(lo, hi)
            k += hold
    return out


def step_reference(steps: Iterable[tuple[float, float]], length: int = 100) -> np.ndarray:
    """A step reference ``(length,)`` [%] from ``(time [s], level [%])`` rows.

    The first row must start at time 0; times must be strictly increasing whole seconds below ``length``.
    Each level holds until the next row's time.
    """
    check_int("length", length)
    rows = [tuple(row) for row in steps]
    if not rows:
        raise ValueError("steps is empty: give at least one (time [s], level [%]) row starting at time 0")
    times = np.array([row[0] for row in rows], dtype=float)
    lv = np.array([row[1] for row in rows], dtype=float)
    if not (np.all(np.isfinite(times)) and np.all(np.isfinite(lv))):
        raise ValueError("step times and levels must be finite numbers")
    if times[0] != 0:
        raise ValueError(f"the first step must start at time 0 s; got {times[0]:g} s")
    if np.any(times != np.round(times)):
        raise ValueError("step times must be whole seconds (the sampling time is 1 s)")
    if np.any(np.diff(times) <= 0):
        raise ValueError(f"step times must be strictly increasing (no duplicate or unsorted rows); got {times.tolist()}")
    if times[-1] >= length:
        raise ValueError(f"step times must be below the episode length {length} s; got {times[-1]:g} s")
    check_reference(lv, "step levels")
    out = np.empty(length)
    bounds = list(times.astype(int)) + [length]
    for k, level in enumerate(lv):
        out[bounds[k]:bounds[k + 1]] = level
    return out


def step_reference_from_rows(rows: Iterable[tuple[object, object]], length: int = 100) -> np.ndarray:
    """:func:`step_reference` from the rows of a table a user edits, where cells may be empty.

    Rows with both cells empty (None or NaN) are skipped; a row with one empty cell is refused, counted from
    the top (1 = the first row) as the user sees it in a table without row numbers.
    """
    def empty(v):
        return v is None or (isinstance(v, float) and np.isnan(v))

    filled, partial = [], []
    for i, (time, level) in enumerate(rows, start=1):
        if empty(time) and empty(level):
            continue
        if empty(time) or empty(level):
            partial.append(i)
        filled.append((time, level))
    if partial:
        ords = [_ordinal(i) for i in partial]
        which = ords[0] if len(ords) == 1 else ", ".join(ords[:-1]) + " and " + ords[-1]
        raise ValueError(f"the {which} row{'s' if len(partial) > 1 else ''} from the top "
                         f"need{'' if len(partial) > 1 else 's'} both a time [s] and a level [%]")
    try:
        rows = [(float(t), float(v)) for t, v in filled]
    except (TypeError, ValueError):
        raise ValueError("step times and levels must be numbers") from None
    return step_reference(rows, length=length)


def _ordinal(i: int) -> str:
    return f"{i}{'th' if 10 <= i % 100 <= 20 else {1: 'st', 2: 'nd', 3: 'rd'}.get(i % 10, 'th')}"


def preview_figure(r, x0: float | None = None):
    """Plotly figure of a reference ``r`` (N,) [%] and the reference model's ``y_d = M r`` from ``x0`` [%]
    (default: the paper's initial X2), in the colours of :mod:`ctxctrl.names`."""
    from plotly.subplots import make_subplots

    from .names import DESIRED_COLOR, REFERENCE_COLOR
    from .plant import PAPER_X0

    r = check_reference(r)
    y_d = REFERENCE_MODEL.simulate(r[None], [PAPER_X0[0] if x0 is None else x0])[0]
    t = np.arange(len(r))
    fig = make_subplots(rows=1, cols=1)
    fig.add_scatter(x=t, y=r, name="r", line=dict(color=REFERENCE_COLOR, dash="dot", shape="hv"))
    fig.add_scatter(x=t, y=y_d, name="y_d (reference model)", line=dict(color=DESIRED_COLOR, dash="dash"))
    fig.update_layout(height=260, margin=dict(l=50, r=10, t=30, b=30), title="preview: r and y_d",
                      xaxis_title="time [s]", yaxis_title="X2 [%]")
    return fig
