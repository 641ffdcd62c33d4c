"""Discrete PID with anti-windup, the practitioner's baseline, one gain set per input channel."""
from __future__ import annotations

import numpy as np

from ..plant import INPUT_HIGH, INPUT_LOW
from .base import Controller

__all__ = ["PID"]


class PID(Controller):
    """Positional discrete PID around ``u_prev``, per input channel, derivative on the measurement.

    ``u_k = u_{-1} + Kp e_k + Ki sum_{j<=k} e_j Ts + Kd (y_{k-1} - y_k) / Ts`` with ``e = r - y`` [%], gains in
    input units per % (kPa/% for P100, kg/min/% for F200). Anti-windup by conditional integration: the
    integral does not grow in a direction that pushes a saturated input further out of [0, 400].
    """

    name = "PID"

    def __init__(self, kp=(15.0, 0.0), ki=(5.0, 0.0), kd=(0.0, 0.0), ts: float = 1.0, name: str | None = None):
        self.kp, self.ki, self.kd = (np.broadcast_to(np.asarray(g, dtype=float), (2,)).copy() for g in (kp, ki, kd))
        for label, g in (("kp", self.kp), ("ki", self.ki), ("kd", self.kd)):
            if not np.all(np.isfinite(g)):
                raise ValueError(f"PID gain {label} must be finite; got {g}")
        if not ts > 0:
            raise ValueError(f"ts must be > 0 s; got {ts}")
        self.ts = float(ts)
        if name:
            self.name = name

    def reset(self, batch_size: int, *, u_prev=None, plants=None) -> None:
        super().reset(batch_size, u_prev=u_prev, plants=plants)
        self.integral = np.zeros((batch_size, 1))
        self.y_last = None

    def step(self, r, y, *, x=None) -> np.ndarray:
        r, y = self._check_step(r, y)
        e = (r - y)[:, None]
        dy = np.zeros_like(e) if self.y_last is None else (self.y_last - y)[:, None] / self.ts
        self.y_last = y
        candidate = self.integral + e * self.ts
        u = self.u_prev + self.kp * e + self.ki * candidate + self.kd * dy
        high = (u > INPUT_HIGH) & (self.ki * e > 0)
        low = (u < INPUT_LOW) & (self.ki * e < 0)
        windup = np.any(high | low, axis=1, keepdims=True)
        self.integral = np.where(windup, self.integral, candidate)
        return self.u_prev + self.kp * e + self.ki * self.integral + self.kd * dy
