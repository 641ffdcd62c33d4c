"""The CSTR of PC-Gym (Bloor et al. 2025; the same constants are in NeuroMANCER's psl): an exothermic
first-order reaction A -> B in a cooled, continuously stirred tank.

State ``x = (Ca [mol/L], T [K])``, input ``u = (Tc [K])`` (coolant temperature, in [295, 302] K), output
``y = Ca``; written from the published equations, time in minutes::

    rA     = k0 exp(-EA_over_R / T) Ca
    dCa/dt = q/V (Caf - Ca) - rA
    dT/dt  = q/V (Ti - T) + (-deltaHr) rA / (rho C) + UA (Tc - T) / (rho C V)

Choices (docs/plants.md gives the measurements behind them):

- **Sample time 15 s** (0.25 min): the open-loop time constants of the low-conversion branch are 0.7-1.3 min,
  so a sample is 1/3-1/5 of one; an episode of 100 samples is 25 min, PC-Gym's episode length.
- **Set-points 0.86-0.90 mol/L** (PC-Gym's example tracks 0.85-0.90): on the nominal plant Ca = 0.85 needs
  Tc = 301.4 K, 0.6 K from the actuator's top, leaving no authority for transients or plant variation.
- **Reference model** ``M(s) = 1 / (90 s + 1)`` (Tustin at 15 s): about the open loop's own speed; the
  inputs' range cannot buy much more (a step needs about 3 K of the 7 K range at steady state).
- **Perturbation** per constant: ±2 % on the flows, volume, density, heat capacity, heat of reaction, UA and
  feed concentration, ±5 % on k0, and ±0.2 % on ``EA_over_R`` and ``Ti``: the rate is exponential in
  ``EA_over_R / T`` (±5 % there changes it ×0.26 … ×3.9 at 325 K) and 0.2 % of Ti is 0.7 K, already a tenth
  of the coolant's range.
- **Admissible members**: a drawn plant is kept only if every set-point of the range has a stable rest point
  with Tc at least 0.25 K inside [295, 302]; about one draw in five is redrawn
  (:func:`admissible`). Held-out plants come from the same sampler.
"""

from __future__ import annotations

import numpy as np

from .reference_model import ReferenceModel
from .defaults import ControllerDefaults, Noise
from .plant_class import PlantClass
from .signals import Constant, Signal

__all__ = ["CSTR", "derivatives", "operating_point", "admissible"]

CONSTANTS = (
    Constant("q", 100.0, "L/min", "feed and outlet flow", 0.02),
    Constant("V", 100.0, "L", "reactor volume", 0.02),
    Constant("rho", 1000.0, "g/L", "density", 0.02),
    Constant("C", 0.239, "J/(g K)", "heat capacity", 0.02),
    Constant("deltaHr", -5e4, "J/mol", "heat of reaction (exothermic: negative)", 0.02),
    Constant("EA_over_R", 8750.0, "K", "activation energy over the gas constant", 0.002),
    Constant("k0", 7.2e10, "1/min", "pre-exponential factor", 0.05),
    Constant("UA", 5e4, "J/(min K)", "heat-transfer coefficient times area", 0.02),
    Constant("Ti", 350.0, "K", "feed temperature", 0.002),
    Constant("Caf", 1.0, "mol/L", "feed concentration", 0.02),
)
TC_MARGIN = 0.25  #: [K] an admissible plant holds every set-point with Tc this far inside its range


def derivatives(x, u, th):
    """Right-hand side ``(dCa/dt [mol/(L min)], dT/dt [K/min])`` in plain arithmetic."""
    ca, t = x
    (tc,) = u
    k = th["k0"] * _exp(-th["EA_over_R"] / t)
    ra = k * ca
    dca = th["q"] / th["V"] * (th["Caf"] - ca) - ra
    dt = (
        th["q"] / th["V"] * (th["Ti"] - t)
        + (-th["deltaHr"]) * ra / (th["rho"] * th["C"])
        + th["UA"] * (tc - t) / (th["rho"] * th["C"] * th["V"])
    )
    return dca, dt


def _exp(z):
    """``exp`` for torch tensors, numpy arrays and CasADi symbols."""
    if hasattr(z, "exp"):
        return z.exp()
    return np.exp(z)


def operating_point(th, ca, free):
    """The rest point with ``Ca = ca`` [mol/L]: ``((Ca, T), (Tc,))`` in closed form (the mass balance at rest
    gives the rate, hence T; the energy balance at rest gives Tc)."""
    ra = th["q"] / th["V"] * (th["Caf"] - ca)
    with np.errstate(all="ignore"):
        t = -th["EA_over_R"] / np.log(ra / ca / th["k0"])
    tc = t - th["rho"] * th["C"] * th["V"] / th["UA"] * (
        th["q"] / th["V"] * (th["Ti"] - t) + (-th["deltaHr"]) * ra / (th["rho"] * th["C"])
    )
    return (ca, t), (tc,)


def _stable(th, ca, t):
    """(B,) True where the rest point ``(ca, t)`` is open-loop stable (trace < 0, determinant > 0)."""
    k = th["k0"] * np.exp(-th["EA_over_R"] / t)
    dk = k * th["EA_over_R"] / t**2
    rc = th["rho"] * th["C"]
    j11, j12 = -th["q"] / th["V"] - k, -dk * ca
    j21 = (-th["deltaHr"]) * k / rc
    j22 = -th["q"] / th["V"] + (-th["deltaHr"]) * dk * ca / rc - th["UA"] / (rc * th["V"])
    return (j11 + j22 < 0) & (j11 * j22 - j12 * j21 > 0)


def admissible(plants) -> np.ndarray:
    """(B,) True for the plants that hold every set-point of the class's range at a stable rest point with
    Tc at least :data:`TC_MARGIN` inside its range (nine set-points across the range are checked)."""
    plant = plants.plant
    th = {name: plants.theta[:, i] for i, name in enumerate(plant.constant_names)}
    lo, hi = plant.input_low[0] + TC_MARGIN, plant.input_high[0] - TC_MARGIN
    ok = np.ones(len(plants), dtype=bool)
    for ca in np.linspace(*plant.setpoint_range, 9):
        (_, t), (tc,) = operating_point(th, ca, {})
        ok &= np.isfinite(t) & (tc >= lo) & (tc <= hi) & _stable(th, ca, t)
    return ok


_NOMINAL = {c.name: c.nominal for c in CONSTANTS}
X0 = np.array(operating_point(_NOMINAL, 0.88, {})[0], dtype=float)  #: rest at Ca = 0.88 mol/L (mid-range)

CSTR = PlantClass(
    "cstr",
    "continuously stirred tank reactor of PC-Gym (Bloor et al. 2025)",
    states=(
        Signal("Ca", "mol/L", 0.0, 1.5, "concentration of A", scale=0.05),
        Signal("T", "K", 250.0, 600.0, "reactor temperature", scale=5.0),
    ),
    inputs=(Signal("Tc", "K", 295.0, 302.0, "coolant temperature", scale=2.0),),
    output="Ca",
    constants=CONSTANTS,
    derivatives=derivatives,
    operating_point=operating_point,
    admissible=admissible,
    ts=15.0,
    equation_time_unit_s=60.0,  # the equations are per minute
    x0=X0,
    setpoint_range=(0.86, 0.90),
    hold_range=(20, 50),
    reference_model=ReferenceModel.tustin(0.0, 90.0, 15.0),
    perturbation=0.02,
    noise=Noise((1e-6, 1e-2), 4e-6),  # sd 0.001 mol/L and 0.1 K per sample; 0.002 mol/L on the measurement
    disturbances={"Ti": 0.01, "Caf": 0.1},  # ±3.5 K of feed temperature, ±10 % of feed concentration
    excitation=((296.0, 301.0),),
    controller=ControllerDefaults(
        # the contextual controller starts as the class's best fixed PID (checkpoints/cstr/fixed_pid.json: kp
        # -145.4 K per mol/L, ki -0.948 K per mol/L and s, kd -5610 K s per mol/L), per sample and normalised (Kp
        # e_scale / u_scale, Ki Ts e_scale / u_scale, Kd e_scale / (Ts u_scale)), its derivative on the output
        # (the error at the start). benchmarks/probe_start.py, 48 seeded episodes: median M-RMSE 0.00156 mol/L
        # noise-free, 0.00228 under the class's noise (a derivative of -5: 0.00140 and 0.00234); the nominal PID's
        # gains with -1.0 (the first round's start) 0.00192 and 0.00242. The shipped controller starts here
        e_scale=0.01,
        u_scale=(1.0,),
        kp_init=(-1.454,),
        ki_init=(-0.1422,),
        kd_init=(-3.7,),
        # compass search on the nominal plant (controllers.pid.tune_pid, 400 evaluations from (-70, -1.17, 0)):
        # mean M-RMSE 0.00089 mol/L on 32 random references (the starting PI: 0.00204)
        pid_gains=((-87.5, -0.585, -1977.5),),
    ),
    notes="One input: raising the coolant temperature Tc lowers Ca (negative gain). Members that cannot hold "
    "the set-point range inside Tc's bounds are redrawn.",
)
