"""The evaporation process (Newell & Lee 1989; Amrit et al. 2013), the paper's plant class.

State ``x = (X2 [%], P2 [kPa])``, input ``u = (P100 [kPa], F200 [kg/min])``, output ``y = X2 [%]``; 19
constants, each perturbed uniformly by up to ±5 % (the paper's class). Three typos of the paper are corrected
(see the README): the T100 offset gamma is 90 (not 55), the composition balance is ``M dX2/dt = F1 X1 - F2 X2``
and the pressure balance ``C dP2/dt = F4 - F5``. The equations are integrated with time in seconds at
Ts = 1 s, as the paper does (its flows are per minute: the paper's time scale, kept for its figures).
"""

from __future__ import annotations

from .reference_model import ReferenceModel
from .defaults import ControllerDefaults, Noise
from .plant_class import PlantClass
from .signals import Constant, Signal

__all__ = ["EVAPORATOR", "derivatives", "operating_point"]

CONSTANTS = (
    Constant("a", 0.5616, "°C/kPa", "slope of T2 in P2"),
    Constant("b", 0.3126, "°C/%", "slope of T2 in X2"),
    Constant("c", 48.43, "°C", "offset of T2"),
    Constant("d", 0.507, "°C/kPa", "slope of T3 in P2"),
    Constant("e", 55.0, "°C", "offset of T3"),
    Constant("phi", 0.1538, "°C/kPa", "slope of T100 in P100"),
    Constant("gamma", 90.0, "°C", "offset of T100 (the paper misprints 55)"),
    Constant("h", 0.16, "kW/(K·kg/min)", "UA1 per unit flow, UA1 = h (F1 + F3)"),
    Constant("M", 20.0, "kg", "liquid holdup"),
    Constant("C", 4.0, "kg/kPa", "vapour holdup per kPa"),
    Constant("UA2", 6.84, "kW/K", "condenser heat-transfer coefficient"),
    Constant("Cp", 0.07, "kW/(K·kg/min)", "heat capacity of liquor and water"),
    Constant("lam", 38.5, "kW/(kg/min)", "latent heat of the liquor vapour"),
    Constant("lam_s", 36.6, "kW/(kg/min)", "latent heat of the steam"),
    Constant("F1", 10.0, "kg/min", "feed flow"),
    Constant("X1", 5.0, "%", "feed composition"),
    Constant("F3", 50.0, "kg/min", "circulating flow"),
    Constant("T1", 40.0, "°C", "feed temperature"),
    Constant("T200", 25.0, "°C", "cooling-water inlet temperature"),
)


def derivatives(x, u, th):
    """Right-hand side ``(dX2/dt, dP2/dt)`` in plain arithmetic (torch, numpy and CasADi alike).

    ``Q200`` is written in a form that stays finite at ``F200 = 0``.
    """
    x2, p2 = x
    p100, f200 = u
    t2 = th["a"] * p2 + th["b"] * x2 + th["c"]
    t3 = th["d"] * p2 + th["e"]
    t100 = th["phi"] * p100 + th["gamma"]
    ua1 = th["h"] * (th["F1"] + th["F3"])
    q100 = ua1 * (t100 - t2)
    f4 = (q100 - th["F1"] * th["Cp"] * (t2 - th["T1"])) / th["lam"]
    two_cp_f200 = 2 * th["Cp"] * f200
    q200 = th["UA2"] * (t3 - th["T200"]) * two_cp_f200 / (two_cp_f200 + th["UA2"])
    f5 = q200 / th["lam"]
    f2 = th["F1"] - f4
    dx2 = (th["F1"] * th["X1"] - f2 * x2) / th["M"]
    dp2 = (f4 - f5) / th["C"]
    return dx2, dp2


def operating_point(th, x2, free):
    """The rest point with ``X2 = x2`` [%] and ``P2 = free["P2"]`` [kPa]: ``((X2, P2), (P100, F200))`` in
    closed form (``derivatives = 0`` solved for the inputs, the same arithmetic)."""
    p2 = free["P2"]
    t2 = th["a"] * p2 + th["b"] * x2 + th["c"]
    t3 = th["d"] * p2 + th["e"]
    f4 = th["F1"] - th["F1"] * th["X1"] / x2
    q100 = th["lam"] * f4 + th["F1"] * th["Cp"] * (t2 - th["T1"])
    t100 = t2 + q100 / (th["h"] * (th["F1"] + th["F3"]))
    p100 = (t100 - th["gamma"]) / th["phi"]
    q200 = th["lam"] * f4
    f200 = q200 * th["UA2"] / (2 * th["Cp"] * (th["UA2"] * (t3 - th["T200"]) - q200))
    return (x2, p2), (p100, f200)


EVAPORATOR = PlantClass(
    "evaporator",
    "evaporation process (Newell & Lee 1989), the paper's benchmark",
    states=(
        Signal("X2", "%", 0.0, 100.0, "product composition", scale=10.0),
        Signal("P2", "kPa", 0.0, 1000.0, "operating pressure", scale=50.0),
    ),
    inputs=(
        Signal("P100", "kPa", 0.0, 400.0, "steam pressure", scale=100.0),
        Signal("F200", "kg/min", 0.0, 400.0, "cooling water flow", scale=100.0),
    ),
    output="X2",
    constants=CONSTANTS,
    derivatives=derivatives,
    operating_point=operating_point,
    free_states={"P2": (45.0, 55.0)},
    ts=1.0,
    x0=(25.0, 49.743),  # the paper's operating point (footnote 4)
    setpoint_range=(20.0, 25.0),
    hold_range=(20, 50),
    reference_model=ReferenceModel.tustin(0.01, 1.25, 1.0),  # the paper's M
    perturbation=0.05,
    noise=Noise(0.1, 0.1),  # the paper's test noise, read as variances (Sec. 5.3)
    disturbances={"F1": 0.2, "X1": 0.2, "T1": 0.2, "T200": 0.2},  # the classic feed disturbances, ±20 %
    excitation=((150.0, 250.0), (150.0, 250.0)),  # paper footnote 3
    controller=ControllerDefaults(
        e_scale=1.0,
        u_scale=(50.0, 50.0),
        kp_init=(0.3, 0.0),
        ki_init=(0.1, 0.0),
        # P100 paired with X2, F200 held: compass search on the nominal plant (controllers.pid.tune_pid from
        # (15, 5, 0) with steps (8, 4, 4) down to 0.05; 32 random references of 100 s): mean M-RMSE 0.1189 %
        pid_gains=((13.75, 3.90625, 1.5625), (0.0, 0.0, 0.0)),
    ),
    # the paper's identified models on fresh data [%]; the authors' notebook (20 plants, noise sd 0.1): mean (std)
    # RMSE to y_d [%] of their contextual controller, oracle and identified NMPCs (Adam over 5 samples, no bounds)
    published={
        "identification fresh RMSE": 0.7479,
        "authors contextual mean RMSE": 0.2344,
        "authors contextual std RMSE": 0.0369,
        "authors oracle NMPC mean RMSE": 0.4097,
        "authors oracle NMPC std RMSE": 0.5288,
        "authors identified NMPC mean RMSE": 0.5071,
        "authors identified NMPC std RMSE": 0.3984,
    },
    notes="Two inputs for one output: rest points form a family (P2 free); the PID pairs X2 with P100 and holds F200.",
)
