"""A tiny training under torchrun with 2 CPU processes (gloo): it finishes, the loss falls, the checkpoint loads."""

import os
import subprocess
import sys

import pytest

from ctxctrl.controllers.contextual import load_controller
from ctxctrl.training.run_folder import read_log

TINY = [
    "--set",
    "model.n_layer=1",
    "--set",
    "model.n_embd=8",
    "--set",
    "model.n_head=2",
    "--set",
    "model.d_mlp=16",
    "--set",
    "episode_length=30",
    "--set",
    "val_size=4",
    "--set",
    "val_every=5",
    "--set",
    "checkpoint_every=5",
    "--set",
    "threads=1",
    "--set",
    "lr=0.003",
    "--set",
    "warmup_iters=2",
]


@pytest.mark.slow
def test_torchrun_two_processes(tmp_path):
    out = tmp_path / "ddp"
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc_per_node=2",
        "--standalone",
        "-m",
        "ctxctrl",
        "train",
        "--out",
        str(out),
        "--quiet",
        "--stages",
        "1",
        "--max-iters",
        "20",
        *TINY,
    ]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=240, env=env)
    assert proc.returncode == 0, proc.stderr[-2000:]
    events = read_log(out / "log.jsonl")
    assert [e["world_size"] for e in events if e["event"] == "start"] == [2]
    assert sum(e["event"] == "done" for e in events) == 1  # rank 0 alone writes the log
    losses = [e["loss"] for e in events if e["event"] == "iter"]
    assert len(losses) == 20 and sum(losses[-3:]) < sum(losses[:3])
    assert load_controller(out / "controller.pt").model.config.n_layer == 1
