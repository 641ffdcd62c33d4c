"""Closed-loop training episodes/s with 1 and 2 torchrun processes (gloo, CPU), same config, same run."""
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from ctxctrl.train import read_log


def episodes_per_s(nproc: int, batch: int, iters: int, out: Path) -> float:
    cmd = [sys.executable, "-m", "torch.distributed.run", f"--nproc_per_node={nproc}", "--standalone",
           "-m", "ctxctrl", "train", "--out", str(out), "--quiet", "--stages", "3", "--max-iters", str(iters),
           "--batch-size", str(batch), "--set", "model.n_layer=4", "--set", "threads=1",
           "--set", f"val_every={iters}", "--set", "val_size=8"]
    subprocess.run(cmd, check=True, env=dict(os.environ, OMP_NUM_THREADS="1"), capture_output=True)
    rates = [e["episodes_per_s"] for e in read_log(out / "log.jsonl") if e["event"] == "iter"][1:]
    return statistics.median(rates)


def main(batch: int = 64, iters: int = 6) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        one = episodes_per_s(1, batch, iters, Path(tmp) / "one")
        two = episodes_per_s(2, batch, iters, Path(tmp) / "two")
    print(f"torchrun, 4-layer model, {batch} episodes per rank and iteration:")
    print(f"  1 process : {one:.1f} episodes/s")
    print(f"  2 processes: {two:.1f} episodes/s ({two / one:.2f}x; this machine has {os.cpu_count()} cores)")


if __name__ == "__main__":
    main()
