"""Discrete PID with anti-windup, the practitioner's baseline, one gain set per input channel.

The baseline of the evaluation is :meth:`PID.nominal_tuned`: a PID on the steam pressure P100 (the cooling
water F200 held at its initial value), tuned ONCE on the nominal plant by :func:`tune_pid` and then used
unchanged on every plant, as a practitioner would commission one loop on the design model.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..plant import INPUT_HIGH, INPUT_LOW, PlantBatch, nominal_plant
from .base import Controller
from ..settings import check_int, check_number

__all__ = ["PID", "PIDTuning", "tune_pid", "NOMINAL_TUNED_GAINS"]

#: Gains (kp, ki, kd) on P100 [kPa/%, kPa/(%·s), kPa·s/%] found by ``tune_pid()`` with its defaults
#: (compass search on the nominal plant, 32 seeded random step references of 100 s, noise-free); the
#: F200 channel has zero gains. Regenerate with ``python -c "from ctxctrl.controllers.pid import tune_pid;
#: print(tune_pid())"``.
NOMINAL_TUNED_GAINS = (13.75, 3.90625, 1.5625)  # mean M-RMSE 0.1189 % (start 15, 5, 0: 0.1343 %)


class PID(Controller):
    """Positional discrete PID around ``u_prev``, per input channel, derivative on the measurement.

    ``u_k = u_{-1} + Kp e_k + Ki sum_{j<=k} e_j Ts + Kd (y_{k-1} - y_k) / Ts`` with ``e = r - y`` [%], gains in
    input units per % (kPa/% for P100, kg/min/% for F200). Anti-windup by integrator clamping: the integral
    integrates up to the value that puts the input on its limit (0 or 400) and no further, so the output
    reaches the limit at once and leaves it as soon as the error changes sign.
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

    def step(self, r, y, *, u_prev=None, x=None) -> np.ndarray:
        r, y = self._check_step(r, y)
        e = (r - y)[:, None]
        dy = np.zeros_like(e) if self.y_last is None else (self.y_last - y)[:, None] / self.ts
        self.y_last = y
        candidate = self.integral + e * self.ts
        base = self.u_prev + self.kp * e + self.kd * dy  # (B, 2) everything but the integral term
        lo, hi = np.full_like(e, -np.inf), np.full_like(e, np.inf)
        for j in np.flatnonzero(self.ki != 0):  # integral values that keep channel j inside [0, 400]
            a, b = (INPUT_LOW[j] - base[:, j]) / self.ki[j], (INPUT_HIGH[j] - base[:, j]) / self.ki[j]
            lo[:, 0] = np.maximum(lo[:, 0], np.minimum(a, b))
            hi[:, 0] = np.minimum(hi[:, 0], np.maximum(a, b))
        # clamp at the saturation boundary, but never push an integral that is already out further out
        new = np.where(candidate > hi, np.maximum(hi, np.minimum(candidate, self.integral)), candidate)
        new = np.where(candidate < lo, np.minimum(lo, np.maximum(candidate, self.integral)), new)
        self.integral = new
        return self.u_prev + self.kp * e + self.ki * self.integral + self.kd * dy

    @classmethod
    def nominal_tuned(cls, name: str = "PID") -> "PID":
        """The evaluation's PID baseline: :data:`NOMINAL_TUNED_GAINS` on P100, F200 held."""
        kp, ki, kd = NOMINAL_TUNED_GAINS
        return cls(kp=(kp, 0.0), ki=(ki, 0.0), kd=(kd, 0.0), name=name)


@dataclass(frozen=True)
class PIDTuning:
    """Outcome of :func:`tune_pid`."""

    kp: float             #: proportional gain on P100 [kPa/%]
    ki: float             #: integral gain on P100 [kPa/(%·s)]
    kd: float             #: derivative gain on P100 [kPa·s/%]
    m_rmse: float         #: mean M-RMSE [%] of the tuned PID on the tuning set
    start_m_rmse: float   #: mean M-RMSE [%] of the starting gains on the same set
    evaluations: int      #: closed-loop batch simulations spent

    def controller(self, name: str = "PID") -> PID:
        """A :class:`PID` with these gains on P100 and F200 held."""
        return PID(kp=(self.kp, 0.0), ki=(self.ki, 0.0), kd=(self.kd, 0.0), name=name)


def tune_pid(plants: PlantBatch | None = None, *, n_references: int = 32, length: int = 100, seed: int = 0,
             start=(15.0, 5.0, 0.0), step=(8.0, 4.0, 4.0), min_step: float = 0.05, max_evaluations: int = 300,
             tune_kd: bool = True, progress: Callable[[int, float], None] | None = None) -> PIDTuning:
    """Tune the P100 loop of a PID on the nominal plant by compass (pattern) search on mean M-RMSE.

    The objective is the mean matching RMSE [%] over ``n_references`` seeded random step references
    (paper distribution: levels U[20, 25] %, holds U[20, 50] s) on ``plants`` (default the nominal plant),
    noise-free, from the paper's initial condition. Compass search: try ``±step`` on each gain in turn,
    move to any improvement, halve the steps when none improves, stop when every step is below
    ``min_step`` or after ``max_evaluations``. Gains stay >= 0. Derivative-free and deterministic, so the
    tuning is reproducible (no scipy needed).

    Parameters
    ----------
    plants : PlantBatch, optional
        Design plant(s); default :func:`~ctxctrl.plant.nominal_plant`.
    n_references, length, seed : int
        Size of the tuning set, its length [samples of 1 s] and its seed.
    start, step : tuple of 3 floats
        Initial ``(kp, ki, kd)`` and initial search steps (same units as the gains).
    min_step : float
        Stop when every step is below it (> 0).
    max_evaluations : int
        Budget of closed-loop batch simulations (>= 1).
    tune_kd : bool
        False keeps ``kd`` at its start value (a PI).
    progress : callable, optional
        ``progress(evaluations, best_m_rmse)`` after each evaluation.
    """
    from ..references import random_step_references
    from ..simulate import closed_loop

    check_int("max_evaluations", max_evaluations)
    check_number("min_step", min_step, 0, low_open=True)
    gains = np.asarray(start, dtype=float)
    steps = np.asarray(step, dtype=float)
    if gains.shape != (3,) or steps.shape != (3,) or np.any(gains < 0) or np.any(steps <= 0):
        raise ValueError("start must be 3 gains (kp, ki, kd) >= 0 and step 3 positive search steps")
    plants = nominal_plant() if plants is None else plants
    refs = random_step_references(n_references, length=length, seed=seed)
    evaluations = 0

    def cost(g) -> float:
        nonlocal evaluations
        evaluations += 1
        pid = PID(kp=(g[0], 0.0), ki=(g[1], 0.0), kd=(g[2], 0.0))
        value = float(np.mean(closed_loop(pid, plants, refs).m_rmse))
        if progress is not None:
            progress(evaluations, value)
        return value if np.isfinite(value) else np.inf

    best = start_cost = cost(gains)
    axes = range(3) if tune_kd else range(2)
    while evaluations < max_evaluations and np.any(steps[list(axes)] >= min_step):
        improved = False
        for i in axes:
            for sign in (1.0, -1.0):
                trial = gains.copy()
                trial[i] = max(0.0, trial[i] + sign * steps[i])
                if trial[i] == gains[i] or evaluations >= max_evaluations:
                    continue
                c = cost(trial)
                if c < best - 1e-9:
                    best, gains, improved = c, trial, True
                    break
        if not improved:
            steps = steps / 2
    return PIDTuning(kp=float(gains[0]), ki=float(gains[1]), kd=float(gains[2]), m_rmse=best,
                     start_m_rmse=start_cost, evaluations=evaluations)
