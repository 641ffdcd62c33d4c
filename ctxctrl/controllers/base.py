"""The one controller interface every controller of ctxctrl implements.

The closed-loop runner calls, for a batch of ``B`` episodes::

    controller.reset(B, u_prev=u_prev, plants=plants)   # once per batch
    u_k = controller.step(r_k, y_k, u_prev=u_applied, x=x_k)  # every sample

``r_k`` and ``y_k`` are ``(B,)`` arrays in %, ``u_k`` a ``(B, 2)`` array ``[P100 kPa, F200 kg/min]``: the
commanded input, which the runner saturates to the physical range before the plant gets it; ``u_prev``
is the input the plant actually received at ``k - 1`` (after saturation), so no controller re-clamps
(called by hand without it, a controller takes its own last output, saturated, as applied).
``u_prev`` (the input before the first sample), ``plants`` (the true constants) and ``x`` (the true state)
are information the runner offers; a controller uses only what it is entitled to. The contextual controller
and the PID use ``u_prev`` only; the oracle NMPC uses all three, which is what makes it an oracle.
"""
from __future__ import annotations

import numpy as np

from ..plant import InitialConditions, paper_initial_conditions, saturate
from ..settings import MAX_SIZE, check_int

__all__ = ["Controller", "ConstantInput", "Handover"]


class Controller:
    """Base class: stores the batch size and ``u_prev``; subclasses implement :meth:`step`."""

    name: str = "controller"

    def reset(self, batch_size: int, *, u_prev=None, plants=None) -> None:
        """Start ``batch_size`` new episodes; ``u_prev (B, 2)`` defaults to the paper's nominal input."""
        check_int("batch_size", batch_size, 1, MAX_SIZE["batch_size"])
        if u_prev is None:
            u_prev = paper_initial_conditions(batch_size).u_prev
        u_prev = np.broadcast_to(np.asarray(u_prev, dtype=float), (batch_size, 2)).copy()
        InitialConditions(np.ones((batch_size, 2)), u_prev)  # validates range and finiteness
        self.batch_size = int(batch_size)
        self.u_prev = u_prev

    def step(self, r, y, *, u_prev=None, x=None) -> np.ndarray:
        """Next input ``(B, 2)`` [kPa, kg/min] from reference ``r (B,)`` and measured output ``y (B,)`` [%].

        ``u_prev (B, 2)``: the input applied at the previous sample, after saturation (the runner passes it).
        """
        raise NotImplementedError

    def _check_step(self, r, y) -> tuple[np.ndarray, np.ndarray]:
        if not hasattr(self, "batch_size"):
            raise RuntimeError(f"{self.name}: call reset(batch_size) before step()")
        r = np.asarray(r, dtype=float).reshape(-1)
        y = np.asarray(y, dtype=float).reshape(-1)
        if r.shape != (self.batch_size,) or y.shape != (self.batch_size,):
            raise ValueError(f"{self.name}: r and y must have shape ({self.batch_size},); got {r.shape}, {y.shape}")
        if not (np.isfinite(r).all() and np.isfinite(y).all()):
            raise ValueError(f"{self.name}: r and y must be finite")
        return r, y


class ConstantInput(Controller):
    """Holds the input at ``u_prev`` (open loop at the operating point): the do-nothing baseline."""

    name = "constant input"

    def step(self, r, y, *, u_prev=None, x=None) -> np.ndarray:
        self._check_step(r, y)
        return self.u_prev.copy()


class Handover(Controller):
    """``first`` for the first ``at`` samples, ``then`` from sample ``at`` on (a switch from one controller
    to another at a fixed time, e.g. from a controller that does not know the plant to an oracle).

    Both are reset with the same information; ``then`` is stepped at every sample with the input the plant
    actually received (called by hand without ``u_prev``: the last input, saturated), so it takes over with
    its state (estimate, integrator, context) up to date; ``first`` is not stepped after the handover.
    """

    def __init__(self, first: Controller, then: Controller, at: int = 1, name: str | None = None):
        for label, c in (("first", first), ("then", then)):
            if not (callable(getattr(c, "reset", None)) and callable(getattr(c, "step", None))):
                raise ValueError(f"Handover: {label} must be a controller (reset and step); got {c!r}")
        self.first, self.then = first, then
        self.at = check_int("at (the sample the handover happens at)", at, 0, MAX_SIZE["episode_length"])
        self.name = name or f"{first.name}, then {then.name} from {self.at} s"

    def reset(self, batch_size: int, *, u_prev=None, plants=None) -> None:
        super().reset(batch_size, u_prev=u_prev, plants=plants)
        for c in (self.first, self.then):
            c.reset(batch_size, u_prev=self.u_prev, plants=plants)
        self.k = 0
        self._u_applied = self.u_prev

    def step(self, r, y, *, u_prev=None, x=None) -> np.ndarray:
        r, y = self._check_step(r, y)
        applied = self._u_applied if u_prev is None else np.reshape(np.asarray(u_prev, dtype=float), (-1, 2))
        u = self.then.step(r, y, u_prev=applied, x=x)
        if self.k < self.at:
            u = self.first.step(r, y, u_prev=applied, x=x)
        self.k += 1
        u = np.asarray(u, dtype=float)
        self._u_applied = saturate(u)
        return u
