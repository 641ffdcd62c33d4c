"""``ctxctrl export``: a trained contextual controller as a standalone ONNX file (no ctxctrl, no torch), or
as an AOTInductor package (``.pt2``: torch alone, compiled ahead of time, see :mod:`ctxctrl.compiled`).

The exported graph is :class:`~ctxctrl.model.DeployableStep`: one control step as a pure function of
tensors (error, applied input, initial input, the KV ring buffers, the PID sums and the sample index).
A closed loop with it needs only numpy and onnxruntime: start from :func:`initial_onnx_state` and feed
each step's returned buffers into the next (the README's example; ``tests/test_export.py``).

The pair. An export is two files, ``<name>.onnx`` (or ``.pt2``) and ``<name>.json``; the ``.json`` records
the SHA-256 of the graph it describes (``"sha256"``), so a pair from different exports (a kill between the
two renames) is detected: :func:`check_export`, or by hand ``hashlib.sha256(open(path, "rb").read())
.hexdigest() == meta["sha256"]``. Both files are written and flushed before either is renamed into place
(:func:`ctxctrl.safe_io.atomic_write_group`), so a failure while writing (disk full) changes neither. An
existing file at either name is replaced only if it is itself a ctxctrl export (its ``.json`` says so):
``--out results/evaluate/index.onnx`` is refused rather than replace that folder's ``index.json``.
"""

from __future__ import annotations

import hashlib
import io
import json
import shutil
import tempfile
from pathlib import Path

import numpy as np
import torch

from .compiled import compile_package, example_inputs
from .checkpoint import load_model
from .safe_io import atomic_write_group, check_target, read_json
from .model import DeployableStep

__all__ = [
    "export_onnx",
    "export_package",
    "onnx_graph",
    "initial_onnx_state",
    "buffer_shape",
    "configure_parser",
    "run",
    "INPUT_NAMES",
    "OUTPUT_NAMES",
    "EXPORT_FORMATS",
    "check_export",
    "onnx_session",
    "ONNX_OPSET",
]

INPUT_NAMES = ["e", "u_prev", "u_init", "keys", "values", "pid_sum", "pid_prev", "pid_origin", "t"]
OUTPUT_NAMES = ["u", "keys_next", "values_next", "pid_sum_next", "pid_prev_next", "pid_origin_next"]


def buffer_shape(config) -> list:
    """Shape ``(L, 1, H, n_ctx, hd)`` of the exported step's key and value ring buffers (batch 1)."""
    return [config.n_layer, 1, config.n_head, config.n_ctx, config.n_embd // config.n_head]


def initial_onnx_state(meta: dict, u_init) -> dict:
    """numpy inputs of the first sample (batch 1) for the exported step, from the export's ``.json`` meta
    (all but ``e``, the error of each sample)."""
    shape = meta["buffer_shape"]
    u_init = np.asarray(u_init, dtype=np.float32).reshape(1, -1)
    n_u = u_init.shape[1]
    return {
        "u_prev": u_init.copy(),
        "u_init": u_init,
        "keys": np.zeros(shape, np.float32),
        "values": np.zeros(shape, np.float32),
        "pid_sum": np.zeros((1, 1), np.float32),
        "pid_prev": np.full((1, n_u), np.nan, np.float32),
        "pid_origin": np.full((1, n_u), np.nan, np.float32),
        "t": np.array(0, np.int64),
    }


EXPORT_FORMATS = ("ctxctrl-onnx-step", "ctxctrl-aoti-step")  #: the ``format`` of an export's ``.json``


def _export_meta(path: Path):
    """The ``.json`` beside an export as a dict if it is a ctxctrl export's, else None."""
    try:
        meta = read_json(path)
    except (OSError, ValueError):
        return None
    return meta if isinstance(meta, dict) and meta.get("format") in EXPORT_FORMATS else None


def _checked_path(out, suffix: str) -> Path:
    """``out`` if the pair ``out`` + ``.json`` may be written: the right suffix, neither a link nor in the
    shipped checkpoints, and any existing file at either name a previous ctxctrl export; else ValueError."""
    out = Path(out)
    if out.suffix != suffix:
        raise ValueError(f"the export file must end in {suffix}; got {out}")
    described = out.with_suffix(".json")
    for path in (out, described):
        check_target(path)
    if (out.exists() or described.exists()) and _export_meta(described) is None:
        there = described if described.exists() else out
        raise ValueError(
            f"{there} exists and is not part of a ctxctrl export (an export writes {out.name} and "
            f"{described.name} and would replace it); choose another --out or move it away"
        )
    return out


def check_export(path) -> dict:
    """The ``.json`` meta of the export ``path`` (.onnx or .pt2), after checking it describes this very file
    (its ``sha256``); ValueError naming both files when the pair does not belong together."""
    path = Path(path)
    meta = _export_meta(path.with_suffix(".json"))
    if meta is None:
        raise ValueError(f"{path.with_suffix('.json')} is missing or not a ctxctrl export's description")
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    if meta.get("sha256") != digest:
        raise ValueError(
            f"{path} and {path.with_suffix('.json')} come from different exports (SHA-256 "
            f"mismatch); run `ctxctrl export --out {path}` again"
        )
    return meta


def _write_pair(out: Path, graph: bytes, info: dict) -> None:
    """The graph and its ``.json`` (with the graph's SHA-256) as one group (see the module's docstring)."""
    info = dict(info, sha256=hashlib.sha256(graph).hexdigest())
    atomic_write_group({out: graph, out.with_suffix(".json"): json.dumps(info, indent=2, default=str).encode()})


def _export_info(checkpoint, model, meta, fmt: str) -> dict:
    c = model.config
    cls = c.plant_class
    inputs = ", ".join(f"{s.name} {s.unit}" for s in cls.inputs)
    ranges = ", ".join(f"{s.name} in [{s.low:g}, {s.high:g}] {s.unit}" for s in cls.inputs)
    return {
        "format": fmt,
        "checkpoint": str(checkpoint or "shipped"),
        "plant": cls.signal_layout(),
        "inputs": INPUT_NAMES,
        "outputs": OUTPUT_NAMES,
        "buffer_shape": buffer_shape(c),
        "units": {"e": f"{cls.output.unit} (r - y)", "u": f"[{inputs}], before saturation to {ranges}"},
        "config": c.to_dict(),
        "meta": meta,
    }


ONNX_OPSET = 17  #: the exported graph's opset


def _lean_index_copy(g, data, dim, index, source):
    """ONNX for ``data.index_copy(dim, index, source)`` with one index (the KV ring buffers' write): a
    ``Where`` over a constant position grid instead of the default ``ScatterElements`` with an expanded
    index tensor, which ONNX Runtime runs element by element over the whole buffer (``benchmarks/bench_serve.py``
    times both graphs)."""
    from torch.onnx import symbolic_helper

    dim = symbolic_helper._get_const(dim, "i", "dim")
    sizes = symbolic_helper._get_tensor_sizes(data)
    shape = [1] * len(sizes)
    shape[dim] = sizes[dim]
    positions = g.op("Constant", value_t=torch.arange(sizes[dim], dtype=torch.int64).reshape(shape))
    return g.op("Where", g.op("Equal", positions, index), source, data)


def onnx_session(path, threads: int = 1):
    """An ONNX Runtime session for the exported step as it is meant to run: one intra-op thread (a batch-1
    step is ~300 tiny kernels; more threads only add hand-offs, and on a busy machine spin-waits), sequential
    execution and every graph optimisation (``ORT_ENABLE_ALL``). The README's standalone example uses the
    same settings."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def onnx_graph(model, lean: bool = True) -> bytes:
    """The model's standalone step (:class:`~ctxctrl.model.DeployableStep`, float32) traced to ONNX bytes.

    ``lean``: the KV ring-buffer writes as ``Where`` (:func:`_lean_index_copy`) at :data:`ONNX_OPSET`, the
    graph ``ctxctrl export`` writes; False: as torch writes them (``ScatterElements``, torch's default
    opset), the graph before issue 25 that ``benchmarks/bench_serve.py`` times against it. Casts ``model``
    to float32 in place.
    """
    model = model.float().eval()
    example = example_inputs(model, torch.tensor([model.config.u_nominal]), standalone=True)  # the traced sample
    graph = io.BytesIO()
    if lean:
        torch.onnx.register_custom_op_symbolic("aten::index_copy", _lean_index_copy, ONNX_OPSET)
    try:
        with torch.no_grad():
            torch.onnx.export(
                DeployableStep(model, standalone=True),
                example,
                graph,
                input_names=INPUT_NAMES,
                output_names=OUTPUT_NAMES,
                dynamo=False,
                opset_version=ONNX_OPSET if lean else None,
            )
    finally:
        if lean:
            torch.onnx.unregister_custom_op_symbolic("aten::index_copy", ONNX_OPSET)
    return graph.getvalue()


def export_onnx(checkpoint, out) -> Path:
    """Write ``out`` (.onnx) and ``out`` with ``.json`` (shapes, names, units, source checkpoint, the graph's
    SHA-256) as one group; an existing file at either name that is not a ctxctrl export is refused."""
    out = _checked_path(out, ".onnx")
    model, meta = load_model(checkpoint)
    info = _export_info(checkpoint, model, meta, "ctxctrl-onnx-step")
    _write_pair(out, onnx_graph(model), info)
    return out


def export_package(checkpoint, out) -> Path:
    """Write ``out`` (.pt2, batch 1; load with ``torch._inductor.aoti_load_package``) and its ``.json``."""
    out = _checked_path(out, ".pt2")
    model, meta = load_model(checkpoint)
    work = Path(tempfile.mkdtemp(prefix="ctxctrl-export-"))  # compiled privately, then written as a pair
    try:
        package = compile_package(model, 1, work / out.name, standalone=True)
        _write_pair(out, package.read_bytes(), _export_info(checkpoint, model, meta, "ctxctrl-aoti-step"))
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return out


EXPORTERS = {".onnx": export_onnx, ".pt2": export_package}


def configure_parser(p) -> None:
    p.add_argument("--checkpoint", help="controller checkpoint (default: the shipped one)")
    p.add_argument(
        "--out",
        required=True,
        help="file to write: .onnx (ONNX Runtime) or .pt2 (AOTInductor, "
        "torch only); a .json with shapes and units goes beside it",
    )


def run(args) -> int:
    suffix = Path(args.out).suffix
    if suffix not in EXPORTERS:
        raise ValueError(f"the export file must end in {' or '.join(EXPORTERS)}; got {args.out}")
    path = EXPORTERS[suffix](args.checkpoint, args.out)
    print(f"wrote {path} and {path.with_suffix('.json')}")
    return 0
