"""The controllers outside what the contextual controller was trained and evaluated on, same run:

1. the plant simulated another way: the same plants and references closed on one RK4 step per sample
   (ctxctrl's simulator, what the controller was trained on), on 20 RK4 sub-steps (the continuous plant to
   about 1e-4 %) and on one forward-Euler step per sample (the authors' code). The evaporator's
   :meth:`~ctxctrl.plants.PlantClass.torch_step` (the simulated plant, nothing else: the NMPC's CasADi
   model and the identification keep the class's RK4) is swapped for one integrating the same equations
   another way for the run (``mock.patch.object`` on the class object), so every controller sees the
   other plant through the one closed-loop runner;
2. scenarios outside the training distribution (references beyond 20-25 %, ramps, sines, fast steps,
   noise up to 5 x the paper's, feed steps of 30 %, initial X2 in 15-30 %), 300 s each.

Prints median and worst M-RMSE [%], diverged episodes and the share of saturated samples per controller.
"""

from __future__ import annotations

import argparse
from unittest import mock

import numpy as np
import torch

from ctxctrl import Noise, closed_loop, random_step_references, sample_plants
from ctxctrl.sim.disturbances import DisturbanceSchedule
from ctxctrl.plants import rk4 as RK4
from ctxctrl.plants import sample_initial_conditions
from ctxctrl.plants.evaporator import EVAPORATOR
from ctxctrl.controllers.registry import make_controller

PAPER_NOISE = EVAPORATOR.noise


def forward_euler(f, x, ts: float, substeps: int):
    """One forward-Euler step over ``ts`` (``substeps`` ignored), in :func:`ctxctrl.plants.rk4`'s signature."""
    return tuple(xi + ts * ki for xi, ki in zip(x, f(x)))


def rk4_fine(f, x, ts: float, substeps: int):
    """20 RK4 sub-steps per sample, whatever ``substeps`` the caller asks for."""
    return RK4(f, x, ts, 20)


INTEGRATORS = {"RK4, 1 step (trained on)": RK4, "RK4, 20 sub-steps": rk4_fine, "forward Euler, 1 step": forward_euler}


def torch_step_with(integrator, plant=EVAPORATOR):
    """``plant.torch_step`` with another integrator of the same equations (``plant.derivatives``); with
    :func:`ctxctrl.plants.rk4` it is the class's own step."""
    h = plant.ts / plant.equation_time_unit_s

    def torch_step(x, u, theta, substeps=1):
        th, us = plant.columns(theta), tuple(u.unbind(-1))
        return torch.stack(integrator(lambda s: plant.derivatives(s, us, th), tuple(x.unbind(-1)), h, substeps), -1)

    return torch_step


def scenarios(n: int, length: int = 300) -> dict:
    """``{name: closed_loop keyword arguments}`` of the out-of-distribution scenarios, seeded."""
    t = np.arange(length)
    steps = random_step_references(n, length, seed=3)
    return {
        "steps 20-25 % (the training range)": dict(reference=steps),
        "steps 15-30 %": dict(reference=random_step_references(n, length, levels=(15.0, 30.0), seed=3)),
        "steps 12-35 %": dict(reference=random_step_references(n, length, levels=(12.0, 35.0), seed=3)),
        "ramp 20 -> 25 % over 100 s": dict(reference=np.tile(np.clip(20 + (t - 50) * 0.05, 20, 25), (n, 1))),
        "sine 22.5 ± 2 %, period 120 s": dict(reference=np.tile(22.5 + 2 * np.sin(2 * np.pi * t / 120), (n, 1))),
        "steps every 5-10 s": dict(reference=random_step_references(n, length, durations=(5, 10), seed=3)),
        "noise 3 x the paper's": dict(reference=steps, noise=Noise(0.3, 0.3)),
        "noise 5 x the paper's": dict(reference=steps, noise=Noise(0.5, 0.5)),
        "F1 +30 % at 100 s": dict(reference=steps, disturbances=DisturbanceSchedule([(100.0, "F1", 0.3)])),
        "X1 -30 % at 100 s, paper's noise": dict(
            reference=steps, noise=PAPER_NOISE, disturbances=DisturbanceSchedule([(100.0, "X1", -0.3)])
        ),
        "initial X2 in 15-30 %": dict(
            reference=steps, initial=sample_initial_conditions(n, seed=4, output_range=(15.0, 30.0))
        ),
    }


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--plants", type=int, default=100, help="plants of the ±5 %% class (one reference each)")
    p.add_argument("--controllers", default="contextual,pid", help="comma-separated controller names")
    args = p.parse_args(argv)
    names = args.controllers.split(",")
    controllers = {name: make_controller(name) for name in names}
    plants = sample_plants(args.plants, 0.05, seed=123)
    refs = random_step_references(args.plants, 100, seed=321)
    print("Median M-RMSE [%] on the plant simulated three ways (ratio to the first):\n")
    print("| controller | noise | " + " | ".join(INTEGRATORS) + " |")
    print("|---|---|" + "---|" * len(INTEGRATORS))
    for name, controller in controllers.items():
        for label, noise in (("none", None), ("paper", PAPER_NOISE)):
            cells = []
            for integrator in INTEGRATORS.values():
                with mock.patch.object(EVAPORATOR, "torch_step", torch_step_with(integrator)):
                    cells.append(np.median(closed_loop(controller, plants, refs, noise=noise, seed=7).m_rmse))
            ratios = [f"{c:.4f} ({c / cells[0]:.2f} x)" for c in cells]
            print(f"| {name} | {label} | " + " | ".join(ratios) + " |")
    print("\nOutside the training distribution, 300 s: median / worst M-RMSE [%], diverged, saturated samples:\n")
    print("| scenario | " + " | ".join(names) + " |")
    print("|---|" + "---|" * len(names))
    for label, kwargs in scenarios(args.plants).items():
        cells = []
        for controller in controllers.values():
            tr = closed_loop(controller, plants, seed=9, **kwargs)
            cells.append(
                f"{np.nanmedian(tr.m_rmse):.4f} / {np.nanmax(tr.m_rmse):.3f}, {int(tr.diverged.sum())}, "
                f"{tr.saturated.any(-1).mean():.1%}"
            )
        print(f"| {label} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
