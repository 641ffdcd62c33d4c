"""Coupled tanks: a class ctxctrl does not ship, written in one file from the literature (issue #32's held-out check).

Two tanks in cascade, a pump filling the upper one, each draining through an orifice into the next (Torricelli),
as in the Quanser coupled-tank laboratory plant (Apkarian, *Coupled Water Tanks User Manual*, Quanser 2012; the
model is textbook, e.g. Åström & Murray, *Feedback Systems*, 2008): ``A1 dh1/dt = Kp V - a1 sqrt(2 g h1)``,
``A2 dh2/dt = a1 sqrt(2 g h1) - a2 sqrt(2 g h2)``; lengths in cm, the pump voltage V in volts. The lower level h2 is
the controlled output. Members of the class differ by up to ±10 % in the orifices, the areas and the pump gain (a
worn pump, a partly clogged orifice: the same kind of rig, another unit); the pump gain and the lower orifice are
its unmeasured disturbances.

Use it as any class: ``ctxctrl plants --plant docs/examples/coupled_tanks.py``, ``ctxctrl train --plant
docs/examples/coupled_tanks.py --budget 60min --out runs/tanks``, ``ctxctrl evaluate --plant
docs/examples/coupled_tanks.py --contextual runs/tanks/controller.pt``.
"""

from ctxctrl.plants import Constant, ControllerDefaults, Noise, PlantClass, Signal, register
from ctxctrl.plants.reference_model import ReferenceModel


def derivatives(x, u, th):
    """``(dh1/dt, dh2/dt)`` [cm/s]; plain arithmetic (torch, numpy and CasADi all run it). A level below zero
    drains nothing (``h * (h > 0)`` is written as ``(h + |h|) / 2`` so that CasADi sees no branch)."""
    h1, h2 = x
    (v,) = u
    g = th["g"]
    out1 = th["a1"] * (2 * g * (h1 + abs(h1)) / 2) ** 0.5
    out2 = th["a2"] * (2 * g * (h2 + abs(h2)) / 2) ** 0.5
    return (th["Kp"] * v - out1) / th["A1"], (out1 - out2) / th["A2"]


COUPLED_TANKS = register(
    PlantClass(
        "coupled_tanks",
        "two coupled water tanks (Quanser), pump voltage to the lower level",
        states=(
            Signal("h1", "cm", 0.0, 30.0, "upper tank level", scale=5.0),
            Signal("h2", "cm", 0.0, 30.0, "lower tank level", scale=5.0),
        ),
        inputs=(Signal("V", "V", 0.0, 22.0, "pump voltage", scale=2.0),),
        output="h2",
        constants=(
            Constant("A1", 15.518, "cm2", "upper tank cross-section"),
            Constant("A2", 15.518, "cm2", "lower tank cross-section"),
            Constant("a1", 0.178, "cm2", "upper outlet orifice"),
            Constant("a2", 0.178, "cm2", "lower outlet orifice"),
            Constant("Kp", 3.3, "cm3/(s V)", "pump flow per volt"),
            Constant("g", 981.0, "cm/s2", "gravity"),
        ),
        derivatives=derivatives,
        ts=1.0,
        x0=(15.0, 15.0),  # equal orifices: both levels alike at rest (V = 9.25 V)
        setpoint_range=(10.0, 20.0),
        hold_range=(40, 100),  # each tank's time constant is about 15 s at 15 cm
        reference_model=ReferenceModel.tustin(0.0, 20.0, 1.0),
        perturbation=0.10,
        noise=Noise(1e-4, 0.01),  # level sensors to about 0.1 cm
        disturbances={"Kp": 0.1, "a2": 0.1},
        controller=ControllerDefaults(
            # a PI tuned by hand on the nominal plant (static gain 2 h2 / V = 3.2 cm/V, two lags of ~15 s):
            # Kp 0.5 V/cm, Ti 30 s; in the layer's units (e_scale 1 cm, u_scale 1 V) 0.5 and 0.5/30 per sample
            e_scale=1.0,
            u_scale=(1.0,),
            kp_init=(0.5,),
            ki_init=(0.017,),
            pid_gains=((0.5, 0.017, 0.0),),
        ),
    )
)
