"""SIMC PI from a step test of the class's nominal plant (Skogestad 2003), registered as ``"pi-simc"``.

What a control engineer commissioning one loop by a standard rule does:

1. **Step test** of the nominal plant from its rest point (the class's ``x0`` / ``u0``): each input in turn
   stepped by a tenth of its scale (:attr:`~ctxctrl.plants.Signal.scale`; downwards where upwards would leave
   its range), the others held, noise-free, until the output settles.
2. **First order plus dead time** ``K e^{-θ s} / (τ s + 1)`` fitted by the two-point method (Smith 1972):
   ``K`` from the settled change, ``τ = 1.5 (t63 - t28)``, ``θ = t63 - τ`` (at least 0), with ``t28`` / ``t63``
   the times the output covers 28.3 % / 63.2 % of its change (interpolated between samples).
3. **SIMC PI**: ``Kc = τ / (K (τc + θ_eff))``, ``τI = min(τ, 4 (τc + θ_eff))``, with the effective delay
   ``θ_eff = θ + Ts / 2`` (the half sample of the zero-order hold, Skogestad's half rule) and the tight choice
   ``τc = θ_eff``; so a plant whose fitted θ is ~0 still gets ``τc = Ts / 2``, not an infinite gain. No
   derivative: a first-order fit does not call for one.
4. **Pairing** (a class with several inputs): the input with the largest scaled gain ``|K| × scale`` (output
   change per typical move), provided its fit settled; the others are held at their previous value (the
   chosen pairing: :attr:`SIMCTuning.channel`).

:func:`simc_tuning` returns every fit and the chosen loop; the controller is a :class:`~ctxctrl.controllers.pid.PID`.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import torch

from .. import plants as _plants
from .registry import EVERY_SECTION, ControllerKind, register
from .pid import PID, _channel_pid

__all__ = ["FOPDT", "SIMCTuning", "step_test", "fit_fopdt", "simc_pi", "simc_tuning", "simc_controller"]

STEP_SHARE = 0.1  #: step size of the test, as a share of the input's scale
MAX_TEST_SAMPLES = 4000  #: longest step test [samples]


@dataclass(frozen=True)
class FOPDT:
    """A first-order-plus-dead-time fit of one input's step response."""

    input: str  #: the input stepped
    gain: float  #: K [output unit per input unit]
    time_constant: float  #: τ [s]
    dead_time: float  #: θ [s]
    step: float  #: the size of the test step [input unit]
    settled: bool  #: whether the response had settled by the end of the test

    def scaled_gain(self, plant) -> float:
        """``|K| × scale``: output change per typical move of the input."""
        return abs(self.gain) * plant.inputs[plant.input_names.index(self.input)].scale


@dataclass(frozen=True)
class SIMCTuning:
    """What :func:`simc_tuning` found: every input's fit, the chosen one and its PI gains."""

    fits: tuple  #: FOPDT per input, in the class's input order
    channel: int  #: the input the PI drives (the others held)
    kp: float  #: Kc [input unit per output unit]
    ki: float  #: Kc / τI [input unit per output unit and second]
    tau_c: float  #: the closed-loop time constant chosen [s]
    plant: object = None  #: the class


def step_test(plant, channel: int, samples: int | None = None) -> tuple[np.ndarray, np.ndarray, float]:
    """Open-loop step of input ``channel`` on the nominal plant from its rest point.

    Returns ``(t [s] (N + 1,), y (N + 1,), step)``: the output at ``t = k Ts`` after the step applied at 0.
    The test runs until the output has changed by less than 0.1 % of its total change over the last
    tenth of the test (at most :data:`MAX_TEST_SAMPLES`)."""
    cls = _plants.require(plant, "step_test")
    sig = cls.inputs[channel]
    step = STEP_SHARE * sig.scale
    if cls.u0[channel] + step > sig.high:
        step = -step
    u = torch.tensor(np.array(cls.u0, dtype=float), dtype=torch.float64)
    u[channel] += step
    theta = cls.nominal_plant().torch()
    x = torch.tensor(np.array(cls.x0, dtype=float), dtype=torch.float64)[None]
    n = MAX_TEST_SAMPLES if samples is None else int(samples)
    ys = [float(x[0, cls.output_index])]
    with torch.no_grad():
        for k in range(n):
            x = cls.torch_step(x, u[None], theta)
            ys.append(float(x[0, cls.output_index]))
            if samples is None and k >= 200 and k % 100 == 0 and _settled(np.array(ys)):
                break
    y = np.array(ys)
    return np.arange(len(y)) * cls.ts, y, step


def _settled(y: np.ndarray) -> bool:
    total = abs(y[-1] - y[0])
    tail = y[-max(2, len(y) // 10) :]
    return total > 0 and float(np.ptp(tail)) < 1e-3 * total


def _crossing(t: np.ndarray, frac: np.ndarray, level: float) -> float:
    """First time ``frac`` reaches ``level``, interpolated between samples."""
    k = int(np.argmax(frac >= level))
    if k == 0:
        return float(t[0])
    return float(t[k - 1] + (level - frac[k - 1]) / (frac[k] - frac[k - 1]) * (t[k] - t[k - 1]))


def fit_fopdt(t, y, step: float, input_name: str = "u") -> FOPDT:
    """Two-point (28.3 % / 63.2 %) FOPDT fit of a step response ``y(t)`` to a step of size ``step``."""
    t, y = np.asarray(t, float), np.asarray(y, float)
    change = y[-1] - y[0]
    if change == 0 or not np.isfinite(change):
        raise ValueError(f"step test of {input_name}: the output did not move")
    frac = (y - y[0]) / change
    t28, t63 = _crossing(t, frac, 0.283), _crossing(t, frac, 0.632)
    tau = max(1.5 * (t63 - t28), 1e-9)
    return FOPDT(
        input=input_name,
        gain=float(change / step),
        time_constant=float(tau),
        dead_time=float(max(0.0, t63 - tau)),
        step=float(step),
        settled=bool(_settled(y)),
    )


def simc_pi(fit: FOPDT, ts: float, tau_c: float | None = None) -> tuple[float, float, float]:
    """SIMC PI ``(Kc, Ki, τc)`` of a fit at sample time ``ts`` [s] (default ``τc = θ + ts / 2``)."""
    theta = fit.dead_time + ts / 2  # the zero-order hold's half sample (half rule)
    tau_c = theta if tau_c is None else float(tau_c)
    kc = fit.time_constant / (fit.gain * (tau_c + theta))
    tau_i = min(fit.time_constant, 4 * (tau_c + theta))
    return float(kc), float(kc / tau_i), float(tau_c)


@functools.lru_cache(maxsize=8)
def simc_tuning(plant) -> SIMCTuning:
    """Step-test every input of the nominal plant of the class ``plant`` (a PlantClass), fit each, pair the
    largest settled scaled gain."""
    cls = _plants.require(plant, "simc_tuning")
    fits = []
    for j, sig in enumerate(cls.inputs):
        t, y, step = step_test(cls, j)
        fits.append(fit_fopdt(t, y, step, sig.name))
    usable = [j for j, f in enumerate(fits) if f.settled] or list(range(len(fits)))
    channel = max(usable, key=lambda j: fits[j].scaled_gain(cls))
    kp, ki, tau_c = simc_pi(fits[channel], cls.ts)
    return SIMCTuning(fits=tuple(fits), channel=channel, kp=kp, ki=ki, tau_c=tau_c, plant=cls)


def simc_controller(plant, name: str = "PI SIMC") -> PID:
    """The SIMC PI of the class ``plant`` (a PlantClass) on its paired input, the other inputs held."""
    tuning = simc_tuning(plant)
    return _channel_pid((tuning.kp, tuning.ki, 0.0), tuning.channel, tuning.plant, name)


SIMC_KIND = register(
    ControllerKind(
        "pi-simc",
        "PI SIMC",
        "pi-simc",
        "pi-simc",
        lambda name, *, plant, **_: simc_controller(plant),
        display=lambda p, ekf: "PI SIMC",
        display_pattern="PI SIMC",
        color=lambda p: "#006d2c",
        defaults={EVERY_SECTION: ("pi-simc",)},
        example=lambda horizon: "pi-simc",
        order=11,
    )
)
