"""Where a contextual controller starts: the untrained controller of a class for given initial PID gains, beside
trained checkpoints, on seeded episodes of the class noise-free and under the class's noise.

    python benchmarks/probe_start.py --plant cstr --gains=-0.875,-0.0878,-1.0 --gains=-1.454,-0.1422,-3.7 \
        --checkpoint checkpoints/cstr/controller.pt

An untrained controller is the PID layer on the Transformer's skip (``o = ẽ``): a PI with a derivative on the
error, so its gains (``kp_init, ki_init, kd_init`` of one input channel, in the layer's normalised units, see
``ControllerConfig``) are the start the curriculum improves on. The episodes (plants, references, noise) are
seeded apart from ``ctxctrl evaluate``'s sets, so a start chosen here is not chosen on them. Prints the median
M-RMSE per candidate. A measurement, not a test: no assertion.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

import ctxctrl
from ctxctrl.controllers.contextual import ContextualController
from ctxctrl.model.transformer import ContextualControllerModel, ControllerConfig

#: the shipped controllers' size: the start's behaviour does not depend on it (the skip), its cost does
ARCHITECTURE = dict(n_layer=4, n_head=4, n_embd=32, d_mlp=128, n_ctx=100)


def _gains(text: str) -> tuple[float, float, float]:
    try:
        kp, ki, kd = (float(g) for g in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--gains takes kp,ki,kd (three numbers); got {text!r}") from None
    return kp, ki, kd


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--plant", default="cstr", help="plant class (`ctxctrl plants`)")
    p.add_argument(
        "--gains", type=_gains, action="append", default=[], help="kp,ki,kd of an untrained start: --gains=-1,-0.1,0"
    )
    p.add_argument("--checkpoint", action="append", default=[], help="a trained controller to score beside")
    p.add_argument("--plants", type=int, default=48, help="episodes per regime")
    p.add_argument("--length", type=int, default=100, help="episode length [samples]")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    cls = ctxctrl.get_plant(args.plant)
    plants = cls.sample_plants(args.plants, seed=101)
    refs = ctxctrl.random_step_references(args.plants, args.length, seed=102, plant=cls)

    candidates = {}
    for kp, ki, kd in args.gains:
        torch.manual_seed(0)
        config = ControllerConfig(plant=cls.name, kp_init=(kp,), ki_init=(ki,), kd_init=(kd,), **ARCHITECTURE)
        candidates[f"untrained kp {kp:g}, ki {ki:g}, kd {kd:g}"] = ContextualController(
            ContextualControllerModel(config)
        )
    for path in args.checkpoint:
        candidates[path] = ctxctrl.load_controller(path)

    unit = cls.output.unit
    print(f"{args.plants} {cls.name} episodes of {args.length} samples; median M-RMSE [{unit}]")
    for label, controller in candidates.items():
        quiet = ctxctrl.closed_loop(controller, plants, refs).m_rmse
        noisy = ctxctrl.closed_loop(controller, plants, refs, noise=cls.noise, seed=103).m_rmse
        print(f"  {label}: noise-free {np.median(quiet):.5f}, under the class's noise {np.median(noisy):.5f}")


if __name__ == "__main__":
    main()
