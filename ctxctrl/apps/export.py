"""``ctxctrl export``: a trained contextual controller as a standalone ONNX file (no ctxctrl, no torch), or
as an AOTInductor package (``.pt2``: torch alone, compiled ahead of time, see :mod:`ctxctrl.model.compiled`).

The exported graph is :class:`~ctxctrl.model.transformer.DeployableStep`: one control step as a pure function of
tensors (error, applied input, initial input, the KV ring buffers, the PID sums and the sample index; the
names and their order in :data:`INPUT_NAMES` / :func:`input_names`, the one place that lists them). A
negative sample index ``t`` is taken as 0 inside the graph (it made the step return NaN). A closed loop
with it needs only numpy and onnxruntime: start from :func:`initial_onnx_state` and feed each step's
returned buffers into the next (the README's example; ``tests/test_export.py``).

One thing. An ``.onnx`` export carries its description inside: the ONNX model's ``metadata_props`` entry
:data:`METADATA_KEY` holds the JSON the ``.json`` beside it holds too (format, plant class, input and
output names, buffer shape, units, source checkpoint, model config) and ``"sha256"``, the SHA-256 over the
graph's bytes and that description (:func:`content_hash`): a byte-patched graph, an edited description
(``buffer_shape``, ``plant``, ``units``) or a ``.json`` from another export (a kill between the two
renames) is refused by :func:`check_export` and :func:`load_onnx` (the loader the README uses: a session
plus the checked description). The ``.json`` beside is a copy for people and tools; the ``.onnx`` alone is
complete. A ``.pt2`` package cannot hold metadata: its ``.json`` holds the hash over the package and itself.
Both files are written and flushed before either is renamed into place
(:func:`ctxctrl.core.safe_io.atomic_write_group`), so a failure while writing (disk full) changes neither. An
existing file at either name is replaced only if it is itself a ctxctrl export:
``--out results/evaluate/index.onnx`` is refused rather than replace that folder's ``index.json``.

The checking functions (:func:`check_export`, :func:`load_onnx`) use numpy and onnxruntime only (``import ctxctrl``
itself loads torch: a machine without torch reads the description by hand, as the README shows)."""

from __future__ import annotations

import hashlib
import io
import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from ..core.safe_io import BadFileError, atomic_write_group, check_target, parse_json, read_json, read_regular
from ..core.validation import MAX_SIZE
from ..model.transformer import DeployableStep
from ..model.compiled import compile_package, example_inputs
from ..model.checkpoint import load_model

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
    "load_onnx",
    "content_hash",
    "input_names",
    "METADATA_KEY",
    "onnx_session",
    "ONNX_OPSET",
]

#: The exported step's inputs in the graph's order (:class:`~ctxctrl.model.transformer.DeployableStep`'s arguments), and
#: its outputs; :func:`input_names` adds the inputs a model config asks for beyond them.
INPUT_NAMES = ["e", "u_prev", "u_init", "keys", "values", "pid_sum", "pid_prev", "pid_origin", "t"]
OUTPUT_NAMES = ["u", "keys_next", "values_next", "pid_sum_next", "pid_prev_next", "pid_origin_next"]
T_INPUT = INPUT_NAMES.index("t")  #: position of the sample index, clamped to >= 0 in the graph
METADATA_KEY = "ctxctrl"  #: the ONNX ``metadata_props`` entry holding an export's description (JSON)


def input_names(config) -> list:
    """The exported step's input names for a model config: :data:`INPUT_NAMES`, then ``"observed"`` (the
    measured signals of ``config.observe``, shape ``(1, n)``) when the token carries any."""
    return INPUT_NAMES + (["observed"] if getattr(config, "observe", ()) else [])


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


def _embedded_export(path: Path) -> bool:
    """Whether ``path`` is an ``.onnx`` holding a ctxctrl description (a previous export to replace)."""
    try:
        return _split_embedded(read_regular(path, MAX_SIZE["checkpoint_bytes"])) is not None
    except (OSError, ValueError):
        return False


def _checked_path(out, suffix: str) -> Path:
    """``out`` if the pair ``out`` + ``.json`` may be written: the right suffix, neither a link nor in the
    shipped checkpoints, and any existing file at either name a previous ctxctrl export; else ValueError."""
    out = Path(out)
    if out.suffix != suffix:
        raise ValueError(f"the export file must end in {suffix}; got {out}")
    described = out.with_suffix(".json")
    for path in (out, described):
        check_target(path)
    ours = _export_meta(described) is not None or (out.suffix == ".onnx" and _embedded_export(out))
    if (out.exists() or described.exists()) and not ours:
        there = described if described.exists() else out
        raise ValueError(
            f"{there} exists and is not part of a ctxctrl export (an export writes {out.name} and "
            f"{described.name} and would replace it); choose another --out or move it away"
        )
    return out


def content_hash(graph: bytes, info: dict) -> str:
    """SHA-256 over an export's graph bytes and its description ``info`` (without ``"sha256"``; as canonical
    JSON: sorted keys, no spaces), so that neither can change without the other's record failing."""
    described = {k: v for k, v in info.items() if k != "sha256"}
    text = json.dumps(described, sort_keys=True, separators=(",", ":"), ensure_ascii=False, default=str)
    return hashlib.sha256(graph + text.encode("utf-8")).hexdigest()


def _varint(n: int) -> bytes:
    out = bytearray()
    while True:
        byte, n = n & 0x7F, n >> 7
        out.append(byte | (0x80 if n else 0))
        if not n:
            return bytes(out)


def _metadata_bytes(value: str) -> bytes:
    """A ``ModelProto`` holding only the ``metadata_props`` entry :data:`METADATA_KEY` = ``value``, serialised:
    appended to a serialised model, protobuf merges it in (a repeated field: one more entry)."""
    key, val = METADATA_KEY.encode(), value.encode("utf-8")
    entry = b"\x0a" + _varint(len(key)) + key + b"\x12" + _varint(len(val)) + val  # StringStringEntryProto
    return b"\x72" + _varint(len(entry)) + entry  # field 14 (metadata_props), length-delimited


def _split_embedded(data: bytes):
    """``(graph bytes, description text)`` of an ``.onnx`` export written by :func:`_write_pair`, or None if
    the file does not end in the entry :func:`_metadata_bytes` writes."""
    marker = b"\x0a" + _varint(len(METADATA_KEY)) + METADATA_KEY.encode() + b"\x12"
    at = data.rfind(marker)
    if at < 0:
        return None
    pos, length, shift = at + len(marker), 0, 0
    while pos < len(data) and shift < 64:
        byte = data[pos]
        length |= (byte & 0x7F) << shift
        pos, shift = pos + 1, shift + 7
        if not byte & 0x80:
            break
    try:
        value = data[pos : pos + length].decode("utf-8")
    except UnicodeDecodeError:
        return None
    tail = _metadata_bytes(value)
    if pos + length != len(data) or not data.endswith(tail):
        return None
    return data[: -len(tail)], value


def _read_graph(path: Path) -> bytes:
    """The bytes of an export's graph file (a regular file, no link; at most ``MAX_SIZE["checkpoint_bytes"]``)."""
    try:
        return read_regular(path, MAX_SIZE["checkpoint_bytes"])
    except FileNotFoundError:
        raise FileNotFoundError(f"export {path} does not exist; write it with `ctxctrl export --out {path}`") from None
    except BadFileError as exc:
        raise ValueError(f"export {path}: {exc}") from None


def _check_described(path: Path, graph: bytes, meta, where: str) -> dict:
    """``meta`` if it is a ctxctrl export's description whose ``sha256`` is :func:`content_hash` of ``graph``
    and itself; else ValueError naming ``path`` and what to do."""
    again = f"run `ctxctrl export --out {path}` again"
    if not isinstance(meta, dict) or meta.get("format") not in EXPORT_FORMATS:
        raise ValueError(f"{where} is not a ctxctrl export's description; {again}")
    if meta.get("sha256") != content_hash(graph, meta):
        raise ValueError(
            f"{path}: its graph or its description ({where}) was changed after the export (SHA-256 mismatch "
            f"over both); an edited or byte-patched export is never run: {again}"
        )
    return meta


def check_export(path) -> dict:
    """The description of the export ``path`` (.onnx or .pt2) after checking that it is one thing.

    An ``.onnx``: the description inside it (:data:`METADATA_KEY`) must match the SHA-256 over the graph and
    itself (:func:`content_hash`), and a ``.json`` beside it, if there is one, must be that very description.
    A ``.pt2``: its ``.json`` must hold the SHA-256 over the package and itself.

    Raises
    ------
    ValueError
        Naming the file and what is wrong: no ctxctrl description, a changed graph or description (a
        byte-patched ``.onnx``, an edited ``buffer_shape``, ``plant`` or ``units``), a ``.json`` from another
        export (a kill between the two renames), a link or a FIFO.
    FileNotFoundError
        The export (or a ``.pt2``'s ``.json``) is missing.
    """
    path = Path(path)
    described = path.with_suffix(".json")
    data = _read_graph(path)
    if path.suffix == ".onnx":
        split = _split_embedded(data)
        if split is None:
            raise ValueError(
                f"{path} holds no ctxctrl description (metadata {METADATA_KEY!r}): not a ctxctrl export, or one "
                f"written before exports carried it; run `ctxctrl export --out {path}` again"
            )
        graph, text = split
        meta = _check_described(path, graph, parse_json(text, f"the description inside {path}"), f"inside {path}")
        if os.path.lexists(described):
            beside = _export_meta(described)
            if beside != meta:
                raise ValueError(
                    f"{described} is not the description inside {path} (edited, or from another export: "
                    f"different exports); the .onnx is complete alone: run `ctxctrl export --out {path}` again "
                    "to write both, or delete the .json"
                )
        return meta
    if not os.path.lexists(described):
        raise FileNotFoundError(f"{described} (the description of {path}) is missing; export again")
    return _check_described(path, data, _export_meta(described), str(described))


def load_onnx(path, threads: int = 1):
    """An ONNX Runtime session for the export ``path`` and its checked description: ``(session, meta)``.

    The file is read once, checked as :func:`check_export` checks it, and the session built from those very
    bytes (:func:`onnx_session`'s settings); the session's input and output names must be the description's.
    Uses numpy and onnxruntime only, not torch.

    Examples
    --------
    >>> step, meta = load_onnx("controller.onnx")  # doctest: +SKIP
    >>> state = initial_onnx_state(meta, [191.713, 215.888])  # doctest: +SKIP
    """
    path = Path(path)
    if path.suffix != ".onnx":
        raise ValueError(f"load_onnx reads an .onnx export; got {path}")
    meta = check_export(path)
    session = onnx_session(_read_graph(path), threads)
    names = ([i.name for i in session.get_inputs()], [o.name for o in session.get_outputs()])
    if names != (meta.get("inputs"), meta.get("outputs")):
        raise ValueError(f"{path}: the graph's inputs and outputs {names} are not those its description names")
    return session, meta


def _write_pair(out: Path, graph: bytes, info: dict) -> None:
    """The graph and its ``.json`` as one group (see the module's docstring): the description, with
    :func:`content_hash` as ``"sha256"``, inside an ``.onnx`` and in the ``.json``."""
    info = json.loads(json.dumps(info, default=str))  # as it is read back
    info["sha256"] = content_hash(graph, info)
    text = json.dumps(info, indent=2)
    if out.suffix == ".onnx":
        graph = graph + _metadata_bytes(json.dumps(info, separators=(",", ":")))
    atomic_write_group({out: graph, out.with_suffix(".json"): text.encode()})


def _export_info(checkpoint, model, meta, fmt: str) -> dict:
    c = model.config
    cls = c.plant_class
    inputs = ", ".join(f"{s.name} {s.unit}" for s in cls.inputs)
    ranges = ", ".join(f"{s.name} in [{s.low:g}, {s.high:g}] {s.unit}" for s in cls.inputs)
    return {
        "format": fmt,
        "checkpoint": str(checkpoint or "shipped"),
        "plant": cls.signal_layout(),
        "inputs": input_names(c),
        "outputs": OUTPUT_NAMES,
        "buffer_shape": buffer_shape(c),
        "units": {
            "e": f"{cls.output.unit} (r - y)",
            "u": f"[{inputs}], before saturation to {ranges}",
            "t": "samples since the start, an integer"
            + ("; a negative t is taken as 0" if fmt == "ctxctrl-onnx-step" else " >= 0"),
        },
        "config": c.to_dict(),
        "meta": meta,
    }


ONNX_OPSET = 17  #: the exported graph's opset


def _lean_index_copy(g, data, dim, index, source):
    """ONNX for ``data.index_copy(dim, index, source)`` with one index (the KV ring buffers' write): a
    ``Where`` over a constant position grid instead of the default ``ScatterElements`` with an expanded
    index tensor, which ONNX Runtime runs element by element over the whole buffer (``benchmarks/bench_serve.py``
    times both graphs)."""
    import torch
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
    same settings. ``path``: the file, or its bytes (:func:`load_onnx` builds the session from the bytes
    it checked)."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    model = bytes(path) if isinstance(path, (bytes, bytearray)) else str(path)
    return ort.InferenceSession(model, options, providers=["CPUExecutionProvider"])


def _clamped_step(model):
    """:class:`~ctxctrl.model.transformer.DeployableStep` (standalone) with the sample index ``t`` clamped to >= 0
    first: a negative ``t`` (a caller's off-by-one, a reset counter) is the first sample, not a NaN output."""
    import torch

    class ClampedStep(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.step = DeployableStep(model, standalone=True)

        def forward(self, *inputs):
            inputs = list(inputs)
            inputs[T_INPUT] = torch.clamp(inputs[T_INPUT], min=0)
            return self.step(*inputs)

    return ClampedStep()


def onnx_graph(model, lean: bool = True) -> bytes:
    """The model's standalone step (:class:`~ctxctrl.model.transformer.DeployableStep`, float32) traced to ONNX bytes.

    ``lean``: the KV ring-buffer writes as ``Where`` (:func:`_lean_index_copy`) at :data:`ONNX_OPSET`, the
    graph ``ctxctrl export`` writes; False: as torch writes them (``ScatterElements``, torch's default
    opset), the graph before issue 25 that ``benchmarks/bench_serve.py`` times against it. Casts ``model``
    to float32 in place.
    """
    import torch

    model = model.float().eval()
    example = example_inputs(model, torch.tensor([model.config.u_nominal]), standalone=True)  # the traced sample
    graph = io.BytesIO()
    if lean:
        torch.onnx.register_custom_op_symbolic("aten::index_copy", _lean_index_copy, ONNX_OPSET)
    try:
        with torch.no_grad():
            torch.onnx.export(
                _clamped_step(model),
                example,
                graph,
                input_names=input_names(model.config),
                output_names=OUTPUT_NAMES,
                dynamo=False,
                opset_version=ONNX_OPSET if lean else None,
            )
    finally:
        if lean:
            torch.onnx.unregister_custom_op_symbolic("aten::index_copy", ONNX_OPSET)
    return graph.getvalue()


def export_onnx(checkpoint, out) -> Path:
    """Write ``out`` (.onnx, its description inside) and ``out`` with ``.json`` (the same description: shapes,
    names, units, source checkpoint, the SHA-256 over graph and description) as one group; an existing file at
    either name that is not a ctxctrl export is refused."""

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
