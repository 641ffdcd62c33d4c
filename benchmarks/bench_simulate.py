"""Batched closed loop vs one plant at a time: 1000 plants x 100 samples, PID controller, same run."""

import time

import numpy as np
import torch

from ctxctrl import PID, closed_loop, random_step_references, sample_plants


def main(n_plants: int = 1000, n_samples: int = 100, n_loop: int = 50) -> None:
    torch.set_num_threads(1)
    plants = sample_plants(n_plants, seed=0)
    refs = random_step_references(n_plants, length=n_samples, seed=1)
    t0 = time.perf_counter()
    batched = closed_loop(PID(), plants, refs)
    t_batch = time.perf_counter() - t0
    t0 = time.perf_counter()
    single = [closed_loop(PID(), plants[i], refs[i]) for i in range(n_loop)]
    t_loop = (time.perf_counter() - t0) * n_plants / n_loop
    err = max(np.abs(s.x[0] - batched.x[i]).max() for i, s in enumerate(single))
    print(
        f"batched closed loop, {n_plants} plants x {n_samples} samples: {t_batch:.3f} s "
        f"({n_plants * n_samples / t_batch:,.0f} plant-samples/s)"
    )
    print(f"one plant at a time (timed on {n_loop}, scaled to {n_plants}): {t_loop:.3f} s")
    print(f"speed-up of batching: {t_loop / t_batch:.1f}x   (max state difference {err:.2e})")


if __name__ == "__main__":
    main()
