"""``ctxctrl export``: a trained contextual controller as a standalone ONNX file (no ctxctrl, no torch), or
as an AOTInductor package (``.pt2``: torch alone, compiled ahead of time, see :mod:`ctxctrl.compiled`).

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

from .compiled import compile_package, example_inputs
from .controllers.contextual import load_model
from .files import atomic_write_bytes, atomic_write_text
from .model import DeployableStep

__all__ = ["export_onnx", "export_package", "initial_onnx_state", "buffer_shape", "configure_parser", "run", "INPUT_NAMES", "OUTPUT_NAMES"]

INPUT_NAMES = ["e", "u_prev", "u_init", "keys", "values", "pid_sum", "pid_prev", "pid_origin", "t"]
OUTPUT_NAMES = ["u", "keys_next", "values_next", "pid_sum_next", "pid_prev_next", "pid_origin_next"]


def buffer_shape(config) -> list:
    """Shape ``(L, 1, H, n_ctx, hd)`` of the exported step's key and value ring buffers (batch 1)."""
    return [config.n_layer, 1, config.n_head, config.n_ctx, config.n_embd // config.n_head]


def initial_onnx_state(meta: dict, u_init) -> dict:
    """numpy inputs of the first sample (batch 1) for the exported step, from the export's ``.json`` meta
    (all but ``e``, the error of each sample)."""
    shape = meta["buffer_shape"]
    u_init = np.asarray(u_init, dtype=np.float32).reshape(1, 2)
    return {"u_prev": u_init.copy(), "u_init": u_init, "keys": np.zeros(shape, np.float32),
            "values": np.zeros(shape, np.float32), "pid_sum": np.zeros((1, 1), np.float32),
            "pid_prev": np.full((1, 2), np.nan, np.float32), "pid_origin": np.full((1, 2), np.nan, np.float32),
            "t": np.array(0, np.int64)}


def _checked_path(out, suffix: str) -> Path:
    out = Path(out)
    if out.suffix != suffix:
        raise ValueError(f"the export file must end in {suffix}; got {out}")
    return out


def _export_info(checkpoint, model, meta, fmt: str) -> dict:
    c = model.config
    return {"format": fmt, "checkpoint": str(checkpoint or "shipped"), "inputs": INPUT_NAMES,
            "outputs": OUTPUT_NAMES, "buffer_shape": buffer_shape(c),
            "units": {"e": "% (r - y)", "u": "[P100 kPa, F200 kg/min], before saturation to [0, 400]"},
            "config": c.to_dict(), "meta": meta}


def export_onnx(checkpoint, out) -> Path:
    """Write ``out`` (.onnx) and ``out`` with ``.json`` (shapes, names, units, source checkpoint), atomically."""
    out = _checked_path(out, ".onnx")
    model, meta = load_model(checkpoint)
    info = _export_info(checkpoint, model, meta, "ctxctrl-onnx-step")
    model = model.float().eval()
    example = example_inputs(model, torch.tensor([model.config.u_nominal]), standalone=True)  # the traced sample
    graph = io.BytesIO()
    with torch.no_grad():
        torch.onnx.export(DeployableStep(model, standalone=True), example, graph, input_names=INPUT_NAMES,
                          output_names=OUTPUT_NAMES, dynamo=False)
    atomic_write_bytes(out, graph.getvalue())
    atomic_write_text(out.with_suffix(".json"), json.dumps(info, indent=2, default=str))
    return out


def export_package(checkpoint, out) -> Path:
    """Write ``out`` (.pt2, batch 1; load with ``torch._inductor.aoti_load_package``) and its ``.json``."""
    out = _checked_path(out, ".pt2")
    model, meta = load_model(checkpoint)
    compile_package(model, 1, out, standalone=True)
    atomic_write_text(out.with_suffix(".json"), json.dumps(_export_info(checkpoint, model, meta, "ctxctrl-aoti-step"),
                                                           indent=2, default=str))
    return out


EXPORTERS = {".onnx": export_onnx, ".pt2": export_package}


def configure_parser(p) -> None:
    p.add_argument("--checkpoint", help="controller checkpoint (default: the shipped one)")
    p.add_argument("--out", required=True, help="file to write: .onnx (ONNX Runtime) or .pt2 (AOTInductor, "
                   "torch only); a .json with shapes and units goes beside it")


def run(args) -> int:
    suffix = Path(args.out).suffix
    if suffix not in EXPORTERS:
        raise ValueError(f"the export file must end in {' or '.join(EXPORTERS)}; got {args.out}")
    path = EXPORTERS[suffix](args.checkpoint, args.out)
    print(f"wrote {path} and {path.with_suffix('.json')}")
    return 0
