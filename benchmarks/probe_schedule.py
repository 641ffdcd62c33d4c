"""What the scheduled integral gain does, regime by regime: the factor ``m_k`` of a checkpoint's schedule
(``model.ki_schedule``) in feed-disturbance episodes, in noise-free tracking and under the class's noise.

    python benchmarks/probe_schedule.py [--checkpoint checkpoints/evaporator/controller.pt] [--plants 4]

Each regime runs the checkpoint's closed loop on seeded plants of its class (the training rollout, which equals
the deployed controller), then reads the factor from one teacher-forced forward over the recorded tokens (the
same numbers as the step-by-step loop). Prints, per regime, the factor's mean and 5/95 % percentiles, and for
the disturbance episodes its mean over the 100 samples before the step (fewer if it comes earlier) and after it
(the IAE of such steps: ``ctxctrl evaluate --sections disturbances``); an unscheduled checkpoint prints factors
of 1. A measurement, not a test: no assertion.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from ctxctrl.model.checkpoint import load_model
from ctxctrl.sim.disturbances import constants_over_time
from ctxctrl.evaluation.evaluate import disturbance_scenarios
from ctxctrl.sim.references import random_step_references
from ctxctrl.training.rollout import ClosedLoopRollout


def _factor(model, r, y, u, u_init, v=None):
    """``m (B, N)`` of the recorded loop: errors as the controller saw them, inputs as applied."""
    e = r - (y if v is None else y + v)
    u_prev = torch.cat((u_init[:, None], u[:, :-1]), dim=1)
    with torch.no_grad():
        return model.pid.factor(model.transformer(model.tokens(e, u_prev)))[..., 0]


def _spread(m: torch.Tensor) -> str:
    q = np.percentile(m.numpy(), [5, 95])
    return f"mean {float(m.mean()):.2f} (5-95 %: {q[0]:.2f}-{q[1]:.2f})"


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default=None, help="controller checkpoint (default: the shipped one)")
    p.add_argument("--plants", type=int, default=4, help="plants per regime")
    p.add_argument("--length", type=int, default=400, help="episode length [samples]")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    model, _ = load_model(args.checkpoint)
    model.eval()
    cls = model.config.plant_class
    rollout = ClosedLoopRollout(model)
    t = lambda a: torch.tensor(np.asarray(a), dtype=torch.float32)  # noqa: E731
    print(f"{args.checkpoint or 'shipped controller'}: ki_schedule {model.config.ki_schedule:g}")

    plants = cls.sample_plants(args.plants, 0.05, seed=11)
    rows, refs, schedules = disturbance_scenarios(args.plants, plant=cls, length=args.length, seed=5)
    theta = constants_over_time(plants.theta[[r["plant"] for r in rows]], args.length, schedules, cls)
    ic = cls.initial_conditions(len(rows))
    with torch.no_grad():
        y, u = rollout(t(theta), t(refs), t(ic.x0), t(ic.u_prev))
    m = _factor(model, t(refs), y, u, t(ic.u_prev))
    print("\nfeed steps (held set-point):")
    for i, row in enumerate(rows):
        if row["scenario"] != "step":
            continue
        k = int(row["disturbance time [s]"] / cls.ts)
        before, after = float(m[i, max(0, k - 100) : k].mean()), float(m[i, k : k + 100].mean())
        case = f"plant {row['plant']} {row['constant']:>5} {row['change']:+.2f}"
        print(f"  {case}: factor before {before:.2f}, after {after:.2f}")
    print(f"  all held episodes: {_spread(m[:, 100:])}")

    refs = random_step_references(args.plants, args.length, seed=3, plant=cls)
    ic = cls.initial_conditions(args.plants)
    base = (t(plants.theta), t(refs), t(ic.x0), t(ic.u_prev))
    with torch.no_grad():
        y, u = rollout(*base)
    print(f"\nnoise-free tracking: {_spread(_factor(model, t(refs), y, u, t(ic.u_prev)))}")
    gen = torch.Generator().manual_seed(0)
    noise = cls.noise
    w = torch.randn(args.plants, args.length, cls.n_states, generator=gen) * torch.tensor(
        noise.process_sd(cls.n_states), dtype=torch.float32
    )
    v = torch.randn(args.plants, args.length, generator=gen) * float(noise.measurement_var) ** 0.5
    with torch.no_grad():
        y, u = rollout(*base, w, v)
    print(f"tracking under the class's noise: {_spread(_factor(model, t(refs), y, u, t(ic.u_prev), v))}")


if __name__ == "__main__":
    main()
