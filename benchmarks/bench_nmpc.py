"""NMPC median solve time per control step at N_H = 5 and 10 vs the contextual controller's step, same run.

One episode at a time (what a plant in operation sees), noise-free, 8 random plants x 100 samples of 1 s.
The contextual controller is timed when ``ctxctrl.load_controller`` exists and loads its checkpoint;
otherwise the PID step time is the reference and the output says so.

Usage: ``python benchmarks/bench_nmpc.py [CHECKPOINT]`` (default: the shipped contextual checkpoint).
"""

import sys
import time

import numpy as np
import torch

from ctxctrl import closed_loop, random_step_references, sample_plants
from ctxctrl.controllers.nmpc import NMPC
from ctxctrl.controllers.pid import PID
from ctxctrl.controllers.registry import contextual_status


def step_times_ms(controller, plants, refs) -> np.ndarray:
    """Per-step controller wall time [ms], one episode at a time."""
    return np.concatenate([closed_loop(controller, plants[i], refs[i]).step_time_s * 1e3 for i in range(len(plants))])


def main(n_plants: int = 8, length: int = 100, checkpoint=None) -> None:
    torch.set_num_threads(1)
    plants = sample_plants(n_plants, seed=123)
    refs = random_step_references(n_plants, length=length, seed=456)
    ref_ctrl, note = contextual_status(checkpoint)
    if ref_ctrl is None:
        ref_ctrl, ref_label = PID.nominal_tuned(), f"PID (reference; {note})"
    else:
        ref_label = "contextual"
    ref_ms = float(np.median(step_times_ms(ref_ctrl, plants, refs)))
    print(f"{ref_label}: median step {ref_ms:.3f} ms")
    for horizon in (5, 10):
        t0 = time.perf_counter()
        ctrl = NMPC(horizon)  # builds the solver (once per horizon and process)
        closed_loop(ctrl, plants[0], refs[0])  # warm-up episode
        build = time.perf_counter() - t0
        ms = step_times_ms(ctrl, plants, refs)
        med = float(np.median(ms))
        print(
            f"NMPC oracle N_H={horizon:2d}: median step {med:6.2f} ms (p90 {np.percentile(ms, 90):6.2f} ms, "
            f"build+first episode {build:.2f} s) = {med / ref_ms:7.1f} x {ref_label.split(' ')[0]}  "
            f"(target <= 20 ms at N_H=10; paper 1-10 s)"
        )


if __name__ == "__main__":
    main(checkpoint=sys.argv[1] if len(sys.argv) > 1 else None)
