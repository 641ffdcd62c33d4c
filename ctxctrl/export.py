"""``ctxctrl export``: a trained contextual controller as a standalone ONNX file (no ctxctrl, no torch).

The exported graph is :class:`~ctxctrl.model.DeployableStep`: one control step as a pure function of
tensors (error, applied input, initial input, the KV ring buffers, the PID sums and the sample index).
A closed loop with it needs only numpy and onnxruntime; see :func:`example_loop` and the README.
"""
from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np
import torch

from .controllers.contextual import load_model
from .model import DeployableStep

__all__ = ["export_onnx", "initial_onnx_state", "configure_parser", "run", "INPUT_NAMES", "OUTPUT_NAMES"]

INPUT_NAMES = ["e", "u_prev", "u_init", "keys", "values", "pid_sum", "pid_prev", "t"]
OUTPUT_NAMES = ["u", "keys_next", "values_next", "pid_sum_next", "pid_prev_next"]


def _example_inputs(config) -> tuple:
    hd = config.n_embd // config.n_head
    buf = torch.zeros(config.n_layer, 1, config.n_head, config.n_ctx, hd)
    u0 = torch.tensor([list(config.u_nominal)])
    return (torch.zeros(1), u0, u0, buf, buf.clone(), torch.zeros(1, 1), torch.full((1, 2), float("nan")),
            torch.tensor(0))


def initial_onnx_state(meta: dict, u_init) -> dict:
    """numpy inputs of the first sample (batch 1) for the exported step, from the export's ``.json`` meta."""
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
    step = DeployableStep(model.float().eval())
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{out.name}.", suffix=".onnx", dir=out.parent)
    os.close(fd)
    try:
        with torch.no_grad():
            torch.onnx.export(step, _example_inputs(model.config), tmp, input_names=INPUT_NAMES,
                              output_names=OUTPUT_NAMES, dynamo=False)
        os.chmod(tmp, 0o644)
        os.replace(tmp, out)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    c = model.config
    info = {"format": "ctxctrl-onnx-step", "checkpoint": str(checkpoint or "shipped"), "inputs": INPUT_NAMES,
            "outputs": OUTPUT_NAMES, "buffer_shape": [c.n_layer, 1, c.n_head, c.n_ctx, c.n_embd // c.n_head],
            "units": {"e": "% (r - y)", "u": "[P100 kPa, F200 kg/min], before saturation to [0, 400]"},
            "config": c.to_dict(), "meta": meta}
    sidecar = out.with_suffix(".json")
    tmp_json = sidecar.with_name(f".{sidecar.name}.tmp")
    tmp_json.write_text(json.dumps(info, indent=2, default=str))
    os.replace(tmp_json, sidecar)
    return out


def configure_parser(p) -> None:
    p.add_argument("--checkpoint", help="controller checkpoint (default: the shipped one)")
    p.add_argument("--out", required=True, help="ONNX file to write (a .json with shapes and units goes beside it)")


def run(args) -> int:
    path = export_onnx(args.checkpoint, args.out)
    print(f"wrote {path} and {path.with_suffix('.json')}")
    return 0
