"""Discrete PID with anti-windup, the practitioner's baseline, one gain set per input channel.

The baseline of the evaluation is :meth:`PID.nominal_tuned`: the class's PID (its pairing and gains in
:attr:`~ctxctrl.plants.ControllerDefaults.pid_gains`: one input on the output, the others held), tuned ONCE
on the nominal plant by :func:`tune_pid` and then used unchanged on every plant, as a practitioner would
commission one loop on the design model.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .. import plants as _plants
from ..plants import PlantBatch
from ..sim.references import random_step_references
from ..sim.simulate import closed_loop
from .base import Controller
from ..core.validation import check_int, check_number

__all__ = ["PID", "PIDTuning", "tune_pid"]


class PID(Controller):
    """Positional discrete PID around ``u_prev``, per input channel, derivative on the measurement.

    ``u_k = u_{-1} + Kp e_k + Ki sum_{j<=k} e_j Ts + Kd (y_{k-1} - y_k) / Ts`` with ``e = r - y`` in the
    output's unit and ``Ts`` [s] the class's sample time. Anti-windup by integrator clamping: the integral
    integrates up to the value that puts the input on its limit and no further, so the output reaches the
    limit at once and leaves it as soon as the error changes sign.

    Parameters
    ----------
    kp, ki, kd : float or sequence of float, optional
        Gains, one per input (or one for all; a zero for every gain of an input holds it): ``kp`` [input unit
        per output unit], ``ki`` [input unit per output unit and second], ``kd`` [input unit × s per output
        unit]. None for all three: the class's nominal-tuned PID
        (:attr:`~ctxctrl.plants.ControllerDefaults.pid_gains`); some given: those left out are zero.
    name : str, optional
        Display name; default ``"PID"``.
    plant : str or PlantClass
        The class, required (keyword): the gains' widths and defaults are the class's. An object, or a name or
        file for :func:`ctxctrl.plants.get` (the public API, a user's edge; no default class).

    Raises
    ------
    ValueError
        For a gain that is not finite or not one value (or one per input).

    Examples
    --------
    >>> pi = PID(kp=[1.0], ki=[0.1], plant="cstr")  # a PI on the coolant temperature
    >>> pi.kd.tolist()
    [0.0]
    """

    name = "PID"

    def __init__(self, kp=None, ki=None, kd=None, name: str | None = None, *, plant):
        self.plant = _plants.get(plant)  # the public API: a user's name or file resolved here
        n = self.plant.n_inputs
        # no gains at all: the class's tuned PID; some given: the others are zero (PID(kp=..., ki=...) is a PI)
        default = (
            np.asarray(self.plant.controller.pid_gains, dtype=float).T
            if kp is None and ki is None and kd is None
            else np.zeros((3, n))
        )
        gains = []
        for label, g, d in (("kp", kp, default[0]), ("ki", ki, default[1]), ("kd", kd, default[2])):
            g = d if g is None else g
            g = np.asarray(g, dtype=float)
            if g.ndim > 1 or g.size not in (1, n):
                raise ValueError(
                    f"PID gain {label} needs one value per input of the {self.plant.name} "
                    f"({', '.join(self.plant.input_names)}); got {g.tolist()}"
                )
            g = np.broadcast_to(g, (n,)).copy()
            if not np.all(np.isfinite(g)):
                raise ValueError(f"PID gain {label} must be finite; got {g}")
            gains.append(g)
        self.kp, self.ki, self.kd = gains
        self.ts = self.plant.ts
        if name:
            self.name = name

    def reset(self, batch_size: int, *, u_prev=None, plants=None) -> None:
        """Start ``batch_size`` episodes around ``u_prev``: integrals at zero, no derivative term at sample 0.

        Parameters
        ----------
        batch_size : int
            Number of episodes ``B``, in ``[1, MAX_SIZE["batch_size"]]``.
        u_prev : array_like, optional
            ``(B, n_u)`` (or ``(n_u,)``) input before the first sample, in the inputs' units and range; default
            the class's nominal input.
        plants : PlantBatch, optional
            Only their class is checked (the PID does not read the constants).
        """
        super().reset(batch_size, u_prev=u_prev, plants=plants)
        self.integral = np.zeros((batch_size, 1))
        self.y_last = None

    def step(self, r, y, *, u_prev=None, x=None) -> np.ndarray:
        """The PID law of the class docstring for ``e = r - y``, its integral clamped at the inputs' range.

        Parameters
        ----------
        r : array_like
            ``(B,)`` reference at this sample [output unit].
        y : array_like
            ``(B,)`` measured output [output unit].
        u_prev : array_like, optional
            Ignored: the law is positional around the ``u_prev`` of :meth:`reset`, and the clamping keeps the
            integral from winding up.
        x : array_like, optional
            Ignored.

        Returns
        -------
        numpy.ndarray
            ``(B, n_u)`` input, in the inputs' units.
        """
        r, y = self._check_step(r, y)
        e = (r - y)[:, None]
        dy = np.zeros_like(e) if self.y_last is None else (self.y_last - y)[:, None] / self.ts
        self.y_last = y
        candidate = self.integral + e * self.ts
        base = self.u_prev + self.kp * e + self.kd * dy  # (B, 2) everything but the integral term
        lo, hi = np.full_like(e, -np.inf), np.full_like(e, np.inf)
        low, high = self.plant.input_low, self.plant.input_high
        for j in np.flatnonzero(self.ki != 0):  # integral values that keep channel j inside its range
            a, b = (low[j] - base[:, j]) / self.ki[j], (high[j] - base[:, j]) / self.ki[j]
            lo[:, 0] = np.maximum(lo[:, 0], np.minimum(a, b))
            hi[:, 0] = np.minimum(hi[:, 0], np.maximum(a, b))
        # clamp at the saturation boundary, but never push an integral that is already out further out
        new = np.where(candidate > hi, np.maximum(hi, np.minimum(candidate, self.integral)), candidate)
        new = np.where(candidate < lo, np.minimum(lo, np.maximum(candidate, self.integral)), new)
        self.integral = new
        return self.u_prev + self.kp * e + self.ki * self.integral + self.kd * dy

    @classmethod
    def nominal_tuned(cls, name: str = "PID", *, plant) -> "PID":
        """Make the evaluation's PID baseline: the class's nominal-tuned gains.

        Parameters
        ----------
        name : str
            Display name.
        plant : str or PlantClass
            The class, required (keyword): an object or a name (the public API; no default class).

        Returns
        -------
        PID
            With :attr:`~ctxctrl.plants.ControllerDefaults.pid_gains` (zero rows hold their input).
        """
        plant = _plants.get(plant)  # the public API: a user's name or file resolved here
        kp, ki, kd = np.asarray(plant.controller.pid_gains, dtype=float).T
        return cls(kp=kp, ki=ki, kd=kd, name=name, plant=plant)


@dataclass(frozen=True)
class PIDTuning:
    """Outcome of :func:`tune_pid`: the gains of the paired input (the others held)."""

    kp: float  #: proportional gain [input unit per output unit]
    ki: float  #: integral gain [input unit per output unit and second]
    kd: float  #: derivative gain [input unit times second per output unit]
    m_rmse: float  #: mean M-RMSE (output unit) of the tuned PID on the tuning set
    start_m_rmse: float  #: mean M-RMSE of the starting gains on the same set
    evaluations: int  #: closed-loop batch simulations spent
    channel: int = 0  #: the input the PID drives
    plant: object = field(kw_only=True)  #: the PlantClass tuned for (required)

    def controller(self, name: str = "PID") -> PID:
        """A :class:`PID` with these gains on the paired input, the others held."""
        return _channel_pid((self.kp, self.ki, self.kd), self.channel, self.plant, name)


def _channel_pid(gains, channel: int, plant, name: str = "PID") -> PID:
    n = plant.n_inputs
    rows = np.zeros((3, n))
    rows[:, channel] = gains
    return PID(kp=rows[0], ki=rows[1], kd=rows[2], name=name, plant=plant)


def tune_pid(
    plants: PlantBatch | None = None,
    *,
    plant: _plants.PlantClass | None = None,
    n_references: int = 32,
    length: int = 100,
    seed: int = 0,
    start=None,
    step=None,
    min_step: float = 0.05,
    max_evaluations: int = 300,
    tune_kd: bool = True,
    progress: Callable[[int, float], None] | None = None,
) -> PIDTuning:
    """Tune the class's PID loop on the nominal plant by compass (pattern) search on mean M-RMSE.

    The loop is the class's pairing: the input with nonzero gains in its
    :attr:`~ctxctrl.plants.ControllerDefaults.pid_gains` (the others held). The objective is the mean matching
    RMSE over ``n_references`` seeded random step references of the class on ``plants`` (default the
    nominal plant), noise-free, from the class's initial condition. Compass search: try ``±step`` on each
    gain in turn, move to any improvement, halve the steps when none improves, stop when every step is
    below ``min_step`` (relative to the start) or after ``max_evaluations``. Gains keep the sign of the
    start (a plant whose gain is negative needs negative gains). Derivative-free and deterministic.

    Long because the numpydoc docstring is most of it and the compass search reads best as one loop.

    Parameters
    ----------
    plants : PlantBatch, optional
        Design plant(s); default the class's nominal plant.
    plant : PlantClass, optional
        The class; needed only without ``plants`` (else that of ``plants``; no default class).
    n_references, length, seed : int
        Size of the tuning set, its length [samples] and its seed.
    start, step : tuple of 3 floats, optional
        Initial ``(kp, ki, kd)`` (default the class's gains) and initial search steps (default half of the
        start's magnitudes, or 0.5 × kp for a zero gain).
    min_step : float
        Stop when every step is below ``min_step`` times its initial value (> 0).
    max_evaluations : int
        Budget of closed-loop batch simulations (>= 1).
    tune_kd : bool
        False keeps ``kd`` at its start value (a PI).
    progress : callable, optional
        ``progress(evaluations, best_m_rmse)`` after each evaluation.
    """
    cls = plants.plant if isinstance(plants, PlantBatch) else _plants.require(plant, "tune_pid without plants")
    check_int("max_evaluations", max_evaluations)
    check_number("min_step", min_step, 0, low_open=True)
    table = np.asarray(cls.controller.pid_gains, dtype=float)  # (n_u, 3)
    active = np.flatnonzero(np.any(table != 0, axis=1))
    if len(active) != 1:
        raise ValueError(f"tune_pid tunes one loop: the {cls.name}'s pid_gains must pair exactly one input")
    channel = int(active[0])
    gains = np.asarray(table[channel] if start is None else start, dtype=float)
    sign = np.where(gains != 0, np.sign(gains), np.sign(table[channel, 0]) or 1.0)
    if step is None:
        step = np.where(gains != 0, 0.5 * np.abs(gains), 0.5 * abs(table[channel, 0]))
    steps = np.asarray(step, dtype=float)
    if gains.shape != (3,) or steps.shape != (3,) or np.any(steps <= 0):
        raise ValueError("start must be 3 gains (kp, ki, kd) and step 3 positive search steps")
    floor = min_step * steps
    plants = cls.nominal_plant() if plants is None else plants
    refs = random_step_references(n_references, length=length, seed=seed, plant=cls)
    evaluations = 0

    def cost(g) -> float:
        nonlocal evaluations
        evaluations += 1
        value = float(np.mean(closed_loop(_channel_pid(g, channel, cls), plants, refs).m_rmse))
        if progress is not None:
            progress(evaluations, value)
        return value if np.isfinite(value) else np.inf

    best = start_cost = cost(gains)
    axes = range(3) if tune_kd else range(2)
    while evaluations < max_evaluations and np.any(steps[list(axes)] >= floor[list(axes)]):
        improved = False
        for i in axes:
            for direction in (1.0, -1.0):
                trial = gains.copy()
                trial[i] = sign[i] * max(0.0, sign[i] * trial[i] + direction * steps[i])  # never across zero
                if trial[i] == gains[i] or evaluations >= max_evaluations:
                    continue
                c = cost(trial)
                if c < best - 1e-12:
                    best, gains, improved = c, trial, True
                    break
        if not improved:
            steps = steps / 2
    return PIDTuning(
        kp=float(gains[0]),
        ki=float(gains[1]),
        kd=float(gains[2]),
        m_rmse=best,
        start_m_rmse=start_cost,
        evaluations=evaluations,
        channel=channel,
        plant=cls,
    )
