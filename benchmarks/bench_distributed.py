"""Closed-loop training episodes/s with 1 and 2 torchrun processes (gloo, CPU), eager and compiled, same run."""

import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from ctxctrl.training.run_folder import read_log


def episodes_per_s(nproc: int, batch: int, iters: int, out: Path, compile: bool = False) -> float:
    """Median episodes/s over all ranks of a short stage-3 run (the first iteration, which compiles, left out)."""
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        f"--nproc_per_node={nproc}",
        "--standalone",
        "-m",
        "ctxctrl",
        "train",
        "--out",
        str(out),
        "--quiet",
        "--stages",
        "3",
        "--max-iters",
        str(iters),
        "--batch-size",
        str(batch),
        "--set",
        "model.n_layer=4",
        "--set",
        "threads=1",
        "--set",
        f"val_every={iters}",
        "--set",
        "val_size=8",
        "--set",
        f"compile={str(compile).lower()}",
    ]
    subprocess.run(cmd, check=True, env=dict(os.environ, OMP_NUM_THREADS="1"), capture_output=True)
    rates = [e["episodes_per_s"] for e in read_log(out / "log.jsonl") if e["event"] == "iter"][1:]
    return statistics.median(rates)


def main(batch: int = 64, iters: int = 6) -> None:
    print(f"torchrun, 4-layer model, {batch} episodes per rank and iteration:")
    for compile in (False, True):
        with tempfile.TemporaryDirectory() as tmp:
            one = episodes_per_s(1, batch, iters, Path(tmp) / "one", compile)
            two = episodes_per_s(2, batch, iters, Path(tmp) / "two", compile)
        print(
            f"  compile={compile}: 1 process {one:.1f} episodes/s, 2 processes {two:.1f} episodes/s "
            f"({two / one:.2f}x; this machine has {os.cpu_count()} cores)"
        )


if __name__ == "__main__":
    main()
