"""How much the controllers depend on how the plant is simulated: the same plants and references closed
on one RK4 step per sample (ctxctrl's simulator, what the controller was trained on), on 20 RK4 sub-steps
(the continuous plant to about 1e-4 %), and on one forward-Euler step per sample (the authors' code).

A probe of generalisation to an independent implementation of the plant: it swaps the integrator under
:func:`ctxctrl.plant.torch_step` for the run (``mock.patch``), so every controller sees the other plant
through the one closed-loop runner. Prints the median M-RMSE [%] per controller, noise-free and with the
paper's noise.
"""
from __future__ import annotations

import argparse
from unittest import mock

import numpy as np

import ctxctrl.plant as plant
from ctxctrl import closed_loop, random_step_references, sample_plants
from ctxctrl.registry import make_controller
from ctxctrl.simulate import PAPER_NOISE

RK4 = plant.rk4


def forward_euler(f, x, ts: float, substeps: int):
    """One forward-Euler step over ``ts`` (``substeps`` ignored), in :func:`ctxctrl.plant.rk4`'s signature."""
    return tuple(xi + ts * ki for xi, ki in zip(x, f(x)))


def rk4_fine(f, x, ts: float, substeps: int):
    """20 RK4 sub-steps per sample, whatever ``substeps`` the caller asks for."""
    return RK4(f, x, ts, 20)


INTEGRATORS = {"RK4, 1 step (trained on)": RK4, "RK4, 20 sub-steps": rk4_fine, "forward Euler, 1 step": forward_euler}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--plants", type=int, default=100, help="plants of the ±5 %% class (one reference each)")
    p.add_argument("--controllers", default="contextual,pid", help="comma-separated controller names")
    args = p.parse_args(argv)
    plants = sample_plants(args.plants, 0.05, seed=123)
    refs = random_step_references(args.plants, 100, seed=321)
    print("| controller | noise | " + " | ".join(INTEGRATORS) + " |")
    print("|---|---|" + "---|" * len(INTEGRATORS))
    for name in args.controllers.split(","):
        controller = make_controller(name)
        for label, noise in (("none", None), ("paper", PAPER_NOISE)):
            cells = []
            for integrator in INTEGRATORS.values():
                with mock.patch.object(plant, "rk4", integrator):
                    cells.append(np.median(closed_loop(controller, plants, refs, noise=noise, seed=7).m_rmse))
            ratios = [f"{c:.4f} ({c / cells[0]:.2f} x)" for c in cells]
            print(f"| {name} | {label} | " + " | ".join(ratios) + " |")


if __name__ == "__main__":
    main()
