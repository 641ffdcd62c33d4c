"""``ctxctrl export``: a trained contextual controller as a standalone ONNX file (no ctxctrl, no torch).

The exported graph is :class:`~ctxctrl.model.DeployableStep`: one control step as a pure function of
tensors (error, applied input, initial input, the KV ring buffers, the PID sums and the sample index).
A closed loop with it needs only numpy and onnxruntime: start from :func:`initial_onnx_state` and feed
each step's returned buffers into the next (the README's example; ``tests/test_export.py``).
"""
from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import torch

from .controllers.contextual import load_model
from .files import atomic_write_bytes, atomic_write_text
from .model import DeployableStep

__all__ = ["export_onnx", "initial_onnx_state", "buffer_shape", "configure_parser", "run", "INPUT_NAMES", "OUTPUT_NAMES"]

INPUT_NAMES = ["e", "u_prev", "u_init", "keys", "values", "pid_sum", "pid_prev", "t"]
OUTPUT_NAMES = ["u", "keys_next", "values_next", "pid_sum_next", "pid_prev_next"]


def buffer_shape(config) -> list:
    """Shape ``(L, 1, H, n_ctx, hd)`` of the exported step's key and value ring buffers (batch 1)."""
    return [config.n_layer, 1, config.n_head, config.n_ctx, config.n_embd // config.n_head]


def initial_onnx_state(meta: dict, u_init) -> dict:
    """numpy inputs of the first sample (batch 1) for the exported step, from the export's ``.json`` meta
    (all but ``e``, the error of each sample)."""
    shape = meta["buffer_shape"]
    u_init = np.asarray(u_init, dtype=np.float32).reshape(1, 2)
    return {"u_prev": u_init, "u_init": u_init, "keys": np.zeros(shape, np.float32),
            "values": np.zeros(shape, np.float32), "pid_sum": np.zeros((1, 1), np.float32),
            "pid_prev": np.full((1, 2), np.nan, np.float32), "t": np.array(0, np.int64)}


def export_onnx(checkpoint, out) -> Path:
    """Write ``out`` (.onnx) and ``out`` with ``.json`` (shapes, names, units, source checkpoint), atomically."""
    out = Path(out)
    if out.suffix != ".onnx":
        raise ValueError(f"the export file must end in .onnx; got {out}")
    model, meta = load_model(checkpoint)
    c = model.config
    info = {"format": "ctxctrl-onnx-step", "checkpoint": str(checkpoint or "shipped"), "inputs": INPUT_NAMES,
            "outputs": OUTPUT_NAMES, "buffer_shape": buffer_shape(c),
            "units": {"e": "% (r - y)", "u": "[P100 kPa, F200 kg/min], before saturation to [0, 400]"},
            "config": c.to_dict(), "meta": meta}
    first = {"e": np.zeros(1, np.float32), **initial_onnx_state(info, c.u_nominal)}  # the traced sample
    example = tuple(torch.from_numpy(np.asarray(first[name])) for name in INPUT_NAMES)
    graph = io.BytesIO()
    with torch.no_grad():
        torch.onnx.export(DeployableStep(model.float().eval()), example, graph, input_names=INPUT_NAMES,
                          output_names=OUTPUT_NAMES, dynamo=False)
    atomic_write_bytes(out, graph.getvalue())
    atomic_write_text(out.with_suffix(".json"), json.dumps(info, indent=2, default=str))
    return out


def configure_parser(p) -> None:
    p.add_argument("--checkpoint", help="controller checkpoint (default: the shipped one)")
    p.add_argument("--out", required=True, help="ONNX file to write (a .json with shapes and units goes beside it)")


def run(args) -> int:
    path = export_onnx(args.checkpoint, args.out)
    print(f"wrote {path} and {path.with_suffix('.json')}")
    return 0
