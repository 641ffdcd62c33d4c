"""A continuous bioreactor with substrate inhibition: a second class ctxctrl does not ship (issue #32's held-out check).

Biomass ``X`` grows on a substrate ``S`` fed at ``S_f``, the dilution rate ``D`` (feed flow over volume) washing both
out, with Haldane (substrate-inhibited) growth; the model and its constants are Henson & Seborg's (*Nonlinear Process
Control*, Prentice Hall 1997, ch. 5; after Agrawal & Lim 1984): ``dX/dt = (mu - D) X``, ``dS/dt = D (S_f - S) - mu X /
Y``, ``mu = mu_max S / (K_m + S + K_1 S^2)``, time in hours. The effluent substrate ``S`` is the controlled output (at
rest it depends on ``D`` and the kinetics alone, ``mu(S) = D``). The class is hard in two ways a fixed PID feels: the
steady-state gain ``dS/dD`` grows from 0.47 to 1.35 g·h/L over the set-point range on the nominal plant (the growth
curve flattens towards its peak at ``S = sqrt(K_m / K_1) = 0.51 g/L``), and above ``D = mu(S_f) = 0.19 /h`` the washout
state ``X = 0`` is stable too, so a transient that overshoots the dilution rate can lose the culture. Members differ by
up to ±5 % in every constant (another strain batch, another feed); the feed concentration and the yield are its
unmeasured disturbances.

Use it as any class: ``ctxctrl plants --plant docs/examples/bioreactor.py``, ``ctxctrl train --plant
docs/examples/bioreactor.py --budget 60min --out runs/bioreactor``, ``ctxctrl evaluate --plant
docs/examples/bioreactor.py --contextual runs/bioreactor/controller.pt``.
"""

from ctxctrl.plants import Constant, ControllerDefaults, Noise, PlantClass, Signal, register
from ctxctrl.plants.reference_model import ReferenceModel


def derivatives(x, u, th):
    """``(dX/dt, dS/dt)`` [g/(L h)]; plain arithmetic (torch, numpy and CasADi all run it)."""
    biomass, substrate = x
    (dilution,) = u
    growth = th["mu_max"] * substrate / (th["K_m"] + substrate + th["K_1"] * substrate * substrate)
    return (
        (growth - dilution) * biomass,
        dilution * (th["S_f"] - substrate) - growth * biomass / th["Y"],
    )


BIOREACTOR = register(
    PlantClass(
        "bioreactor",
        "continuous bioreactor with substrate inhibition (Henson & Seborg), dilution rate to effluent substrate",
        states=(
            Signal("X", "g/L", 0.0, 5.0, "biomass concentration", scale=0.1),
            Signal("S", "g/L", 0.0, 5.0, "substrate concentration", scale=0.02),
        ),
        inputs=(Signal("D", "1/h", 0.0, 0.32, "dilution rate", scale=0.02),),
        output="S",
        constants=(
            Constant("mu_max", 0.53, "1/h", "largest specific growth rate"),
            Constant("K_m", 0.12, "g/L", "substrate saturation constant"),
            Constant("K_1", 0.4545, "L/g", "substrate inhibition constant"),
            Constant("Y", 0.4, "g/g", "biomass yield on substrate"),
            Constant("S_f", 4.0, "g/L", "feed substrate concentration"),
        ),
        derivatives=derivatives,
        ts=900.0,  # 15 min: the fast (substrate) mode is about 13 min, the slow (dilution) one 4 h at S = 0.1 g/L
        equation_time_unit_s=3600.0,  # the equations are per hour
        x0=(1.56, 0.1),  # the nominal plant at rest at S = 0.1 g/L (D = 0.236 /h)
        setpoint_range=(0.05, 0.15),  # D = 0.155 ... 0.284 /h nominal; the washout fold is at 0.34 /h or more
        hold_range=(20, 50),  # 5 to 12.5 h
        reference_model=ReferenceModel.tustin(0.0, 7200.0, 900.0),  # 2 h: half the slow mode
        perturbation=0.05,
        noise=Noise(1e-6, 4e-6),  # process noise 0.001 g/L per sample; the substrate assay to 0.002 g/L
        disturbances={"S_f": 0.1, "Y": 0.05},
        controller=ControllerDefaults(
            # a PI from the rest-point gain dS/dD = 0.82 g h/L at S = 0.1 g/L: Kc 0.5 (1/h) per (g/L), Ti 2 h; in the
            # layer's units (e_scale 0.01 g/L, u_scale 0.02 /h) 0.25 and 0.25 * 900 s / 7200 s per sample
            e_scale=0.01,
            u_scale=(0.02,),
            kp_init=(0.25,),
            ki_init=(0.031,),
            pid_gains=((0.5, 0.5 / 7200.0, 0.0),),
        ),
    )
)
