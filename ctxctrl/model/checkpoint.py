"""The checkpoint format: where the shipped ones live, how one is written, read, checked and cached.

A checkpoint is a plain dict of tensors and plain values, read with ``torch.load(..., weights_only=True)``
so that a file can never execute code. Two formats share it::

    {"format": "ctxctrl-controller", "version": 3, "config": {...ControllerConfig...},
     "model": state_dict, "meta": {...}}                     # deployable (controller.pt)
    {"format": "ctxctrl-train", "version": 3, "config": {...TrainConfig...}, "model": ..., "optimizer": ...,
     "best_model": ..., "state": "<json>", "meta": {...}}    # resumable (ckpt.pt, written by ctxctrl.training.train)

Before ``torch.load`` a file must be a regular file (no link, FIFO or device) holding a torch zip archive
whose uncompressed size and tensor count are within ``MAX_SIZE["checkpoint_bytes"]`` and
``MAX_SIZE["checkpoint_tensors"]``; before a model is built its settings, parameter count and deployed
rollout memory are checked (:mod:`ctxctrl.core.validation`); ``meta`` is checked field by field
(:func:`check_meta`). Every refusal is a ValueError naming the file and what is wrong.

The shipped checkpoints (:func:`~ctxctrl.core.paths.shipped_checkpoints_dir`, re-exported here): the package's
``ctxctrl/checkpoints`` folder in an installed wheel, else the project's ``checkpoints/`` beside the package (a
source checkout). That one rule (in :mod:`ctxctrl.core.paths`) also tells :mod:`ctxctrl.core.safe_io` which folder
is never written.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

from .. import plants as _plants
from ..core.safe_io import atomic_torch_save, check_depth, open_regular
from .transformer import ControllerConfig
from ..core.paths import shipped_checkpoints_dir
from ..core.validation import MAX_SIZE, check_rollout_memory
from .transformer import ContextualControllerModel

__all__ = [
    "CHECKPOINT_FORMAT",
    "TRAIN_FORMAT",
    "CHECKPOINT_VERSION",
    "MAX_WEIGHT",
    "DEFAULT_PLANT",
    "shipped_checkpoints_dir",
    "shipped_checkpoint",
    "read_checkpoint",
    "read_versioned",
    "check_meta",
    "checkpoint_plant",
    "class_meta",
    "save_model",
    "load_model",
    "model_section",
]

CHECKPOINT_FORMAT = "ctxctrl-controller"  #: a deployable controller (``controller.pt``)
TRAIN_FORMAT = "ctxctrl-train"  #: a resumable training state (``ckpt.pt``)
#: 2: the PID layer integrates the tracking error (version 1 integrated the Transformer's output: the same
#: weights mean another controller, so a version-1 file is refused rather than run wrongly).
#: 3: the config says whether the proportional term is bumpless (``model.bumpless``); a version-2 file is
#: read as ``bumpless = false``, the controller it was trained as.
CHECKPOINT_VERSION = 3
MAX_WEIGHT = 1e6  #: largest |weight| a loaded checkpoint may hold (trained ones stay far below)
DEFAULT_PLANT = _plants.DEFAULT  #: the plant class of a checkpoint whose meta names none (every file before it did)


def shipped_checkpoint(plant) -> Path:
    """The shipped contextual controller of the PlantClass ``plant`` (required; no default class),
    ``<shipped_checkpoints_dir()>/<class name>/controller.pt``."""
    return shipped_checkpoints_dir() / _plants.require(plant, "shipped_checkpoint").name / "controller.pt"


def _open_regular(path: Path):
    """A binary file object of the regular file ``path`` (:func:`ctxctrl.core.safe_io.open_regular`), its errors
    worded for a checkpoint."""
    try:
        return os.fdopen(open_regular(path, follow=True), "rb")  # reading through a link is harmless
    except FileNotFoundError:
        raise FileNotFoundError(f"checkpoint {path} does not exist (or is not a file)") from None
    except OSError as exc:
        raise ValueError(f"checkpoint {path} cannot be opened ({exc.strerror})") from None
    except ValueError as exc:
        raise ValueError(f"checkpoint {exc}") from None


def _check_archive(f, path: Path) -> None:
    """Refuse what is not a torch zip archive, or one beyond the size and tensor-count bounds, before any of
    it is unpickled or allocated."""
    import zipfile

    try:
        infos = zipfile.ZipFile(f).infolist()
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as exc:
        detail = str(exc).strip()[:120] or "empty or truncated file"
        raise ValueError(f"{path} is not a valid ctxctrl checkpoint (not a torch zip archive: {detail})") from None
    total = sum(i.file_size for i in infos)
    tensors = sum(1 for i in infos if "/data/" in i.filename and i.filename.rsplit("/", 1)[-1].isdigit())
    if total > MAX_SIZE["checkpoint_bytes"]:
        raise ValueError(
            f"{path} unpacks to {total} bytes; a checkpoint may hold at most "
            f"{MAX_SIZE['checkpoint_bytes']} (MAX_SIZE['checkpoint_bytes']); not a ctxctrl checkpoint"
        )
    if tensors > MAX_SIZE["checkpoint_tensors"]:
        raise ValueError(
            f"{path} holds {tensors} tensors; a checkpoint may hold at most "
            f"{MAX_SIZE['checkpoint_tensors']} (MAX_SIZE['checkpoint_tensors'])"
        )
    f.seek(0)


def _load_refusal(exc: Exception) -> str:
    """Why ``torch.load(weights_only=True)`` refused a file, in whole sentences: a pickled object beyond
    tensors and plain values (torch's own text advises ``weights_only=False``, which would run it) is named
    by the global it asks for; any other failure by its first line."""
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    wanted = next((line for line in lines if "GLOBAL" in line or "Unsupported" in line), None)
    if type(exc).__name__ == "UnpicklingError" or wanted:
        named = f" ({wanted.rstrip('.')})" if wanted else ""
        return (
            f"it holds pickled objects beyond tensors and plain values{named}, which ctxctrl never loads, since "
            "loading them could run code; use a checkpoint written by ctxctrl (ctxctrl train, save_model)"
        )
    return f"refused to load: {type(exc).__name__}: {lines[0] if lines else 'empty or truncated file'}"


def read_checkpoint(path) -> dict:
    """Load a checkpoint file safely (a regular file, a bounded torch archive, ``weights_only=True``); any
    failure is a ValueError naming the file (FileNotFoundError for a missing one)."""
    import torch

    path = Path(path)
    with _open_regular(path) as f:
        _check_archive(f, path)
        try:
            data = torch.load(f, map_location="cpu", weights_only=True)
        except Exception as exc:  # truncated, corrupt, or carrying pickled code that weights_only refuses
            raise ValueError(f"{path} is not a valid ctxctrl checkpoint ({_load_refusal(exc)})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path} is not a valid ctxctrl checkpoint: expected a dict, got {type(data).__name__}")
    return data


def model_section(data: dict):
    """Where a checkpoint keeps the model config: its ``config`` (a controller file) or ``config.model`` (a
    training checkpoint); None where that is not a table."""
    config = data.get("config")
    if data.get("format") == TRAIN_FORMAT:
        config = config.get("model") if isinstance(config, dict) else None
    return config if isinstance(config, dict) else None


def read_versioned(path, formats=(CHECKPOINT_FORMAT, TRAIN_FORMAT), what="ctxctrl controller") -> dict:
    """:func:`read_checkpoint` of one of ``formats`` in a version this ctxctrl reads, brought to the current
    version (a version-2 model config gets ``bumpless = false``), its ``meta`` checked by :func:`check_meta`;
    ValueError naming what is wrong."""
    data = read_checkpoint(path)
    if data.get("format") not in formats:
        raise ValueError(f"{path} is not a {what} checkpoint (format {str(data.get('format'))[:60]!r})")
    version = data.get("version")
    if isinstance(version, bool) or version not in (2, CHECKPOINT_VERSION):
        raise ValueError(
            f"{path} is a version-{str(version)[:20]} checkpoint; this ctxctrl reads versions 2 and "
            f"{CHECKPOINT_VERSION} (since version 2 the PID layer integrates the tracking error, so "
            "older weights would run as a different controller): retrain it with `ctxctrl train`"
        )
    if version == 2 and (config := model_section(data)) is not None:
        config.setdefault("bumpless", False)
    data["version"] = CHECKPOINT_VERSION
    data["meta"] = check_meta(data.get("meta"), path)
    return data


# ------------------------------------------------------------------------------------------------ meta


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _count(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and 0 <= v <= 10**12


def _optional_rmse(v) -> bool:
    return v is None or (_finite(v) and v >= 0)


def _strings(v) -> bool:
    return isinstance(v, list) and len(v) <= 64 and all(isinstance(s, str) and 0 < len(s) <= 200 for s in v)


#: A stage record's fields (meta.stages[i], Table 3) -> their check.
_STAGE_FIELDS = {
    "stage": lambda v: _count(v) and 1 <= v <= 64,
    "name": lambda v: isinstance(v, str),
    "iters": _count,
    "wall_s": lambda v: _finite(v) and v >= 0,
    "val_m_rmse": _optional_rmse,
    "reason": lambda v: isinstance(v, str),
}
#: meta's known fields -> (check, what is allowed); other fields must be plain values (see _plain).
_META_FIELDS = {
    "stage": (lambda v: v is None or (_count(v) and 1 <= v <= 64), "a curriculum stage number or null"),
    "iter": (lambda v: v is None or _count(v), "a whole number >= 0 or null"),
    "val_m_rmse": (_optional_rmse, "a finite M-RMSE >= 0 [%] or null"),
    "validated": (lambda v: isinstance(v, bool), "true or false"),
    "stages": (
        lambda v: (
            isinstance(v, list)
            and len(v) <= 64
            and all(isinstance(r, dict) and all(k not in r or ok(r[k]) for k, ok in _STAGE_FIELDS.items()) for r in v)
        ),
        "a list of stage records (stage, name, iters, wall_s, val_m_rmse, reason)",
    ),
    "plant": (lambda v: isinstance(v, str) and 0 < len(v) <= 64, "the plant-class name, a string"),
    "signals": (
        lambda v: isinstance(v, dict) and set(v) <= {"inputs", "output"} and all(_strings(x) for x in v.values()),
        "a table with lists of signal names 'inputs' and 'output'",
    ),
    "plant_source": (
        lambda v: isinstance(v, str) and 0 < len(v) <= 4096 and "\n" not in v,
        "where the plant class comes from (its name, or '<file>.py:<name>'), one line",
    ),
    "plant_fingerprint": (
        lambda v: isinstance(v, dict) and len(v) <= 16 and all(isinstance(x, str) and len(x) <= 64 for x in v.values()),
        "a table of short hashes (signals, constants, equations)",
    ),
}


def _plain(v, depth: int = 0) -> bool:
    """A small plain value: None, bool, finite number, short string, or lists/tables of them, 8 deep."""
    if v is None or isinstance(v, bool) or _finite(v):
        return True
    if isinstance(v, str):
        return len(v) <= 10_000
    if depth < 8 and isinstance(v, (list, tuple)) and len(v) <= 1000:
        return all(_plain(x, depth + 1) for x in v)
    if depth < 8 and isinstance(v, dict) and len(v) <= 1000:
        return all(isinstance(k, str) and _plain(x, depth + 1) for k, x in v.items())
    return False


def check_meta(meta, path="checkpoint") -> dict:
    """A checkpoint's ``meta`` checked field by field: a table (a missing one is ``{}``) whose known fields
    (:data:`_META_FIELDS`: stage, iter, val_m_rmse, validated, stages, plant, signals) have their types and
    ranges and whose other fields are small plain values; returns a copy, ValueError naming the field."""
    if meta is None:
        return {}
    if not isinstance(meta, dict):
        raise ValueError(f"{path}: meta must be a table of plain values; got {type(meta).__name__}")
    check_depth(meta, f"{path}: meta")  # nested 20 000 deep: refused before any field is checked or shown
    for key, value in meta.items():
        if not isinstance(key, str):
            raise ValueError(f"{path}: meta keys must be strings; got {type(key).__name__}")
        if key in _META_FIELDS:
            ok, allowed = _META_FIELDS[key]
            if not ok(value):
                raise ValueError(f"{path}: meta.{key} must be {allowed}; got {type(value).__name__} {str(value)[:60]}")
        elif not _plain(value):
            raise ValueError(f"{path}: meta.{key[:40]} must be a small plain value (number, string, list, table)")
    return dict(meta)


def checkpoint_plant(data) -> str:
    """The plant-class name a checkpoint was trained for: ``meta["plant"]`` of a checkpoint dict (or of a
    meta dict itself), :data:`DEFAULT_PLANT` where it names none (every file written before the field)."""
    meta = data.get("meta", data) if isinstance(data, dict) and "format" in data else data
    plant = meta.get("plant") if isinstance(meta, dict) else None
    return plant if isinstance(plant, str) and plant else DEFAULT_PLANT


def class_meta(plant) -> dict:
    """What a checkpoint records of its plant class: ``plant`` (the name), ``plant_source`` (how another
    process finds the class: :func:`ctxctrl.plants.source`) and ``plant_fingerprint``
    (:func:`ctxctrl.plants.fingerprint`: a warning on loading when the class has changed since).

    Examples
    --------
    >>> sorted(class_meta(_plants.get("cstr")))
    ['plant', 'plant_fingerprint', 'plant_source']
    """
    cls = _plants.require(plant, "class_meta")
    return {"plant": cls.name, "plant_source": _plants.source(cls), "plant_fingerprint": _plants.fingerprint(cls)}


def _checkpoint_class(name, meta: dict, path):
    """The plant class a checkpoint's model config names, known to this process (a built-in class, an
    installed package's, or a user's file already loaded or named in ``CTXCTRL_PLANTS``); a ValueError saying
    what to pass where it is not (a checkpoint never runs a file by itself: loading one executes no code).
    Warns when the class changed since the checkpoint was written (its ``plant_fingerprint``)."""
    try:
        cls = _plants.get(name)  # justified: a checkpoint carries its class by name (its format); resolved here
    except ValueError:
        source = meta.get("plant_source")
        file = source.rpartition(":")[0] if isinstance(source, str) and ".py:" in source else None
        how = (
            f"it is defined in {file}: pass --plant {file} (Python: ctxctrl.plants.get({file!r}); the "
            f"dashboard: {_plants.ENV_FILES}={file})"
            if file
            else f"pass --plant with the file that defines it, or install the package that provides it "
            f"(entry-point group {_plants.ENTRY_POINT_GROUP!r})"
        )
        raise ValueError(
            f"{path} is a controller of the plant class {name!r}, which this process does not know; {how}"
        ) from None
    _plants.warn_if_changed(cls, meta.get("plant_fingerprint"), f"checkpoint {path}")
    return cls


# ------------------------------------------------------------------------------------------------ model


def save_model(model, path, meta: dict | None = None) -> None:
    """Write a deployable checkpoint (weights, config as a dict, checked plain metadata with the class's
    :func:`class_meta`) atomically, through the one write path (:mod:`ctxctrl.core.safe_io`: never through a link,
    never into the shipped folder)."""
    state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
    meta = {**class_meta(model.config.plant_class), **dict(meta or {})}
    atomic_torch_save(
        path,
        {
            "format": CHECKPOINT_FORMAT,
            "version": CHECKPOINT_VERSION,
            "config": model.config.to_dict(),
            "model": state,
            "meta": check_meta(meta, path),
        },
    )


def _check_weights(path, weights: dict) -> None:
    """Every entry a float32/float64 tensor with finite values (an int tensor would be cast silently, a NaN
    or huge weight makes every episode diverge at k = 0); ValueError naming the file and the entry."""
    import torch

    for key, value in weights.items():
        if not isinstance(value, torch.Tensor) or value.dtype not in (torch.float32, torch.float64):
            kind = value.dtype if isinstance(value, torch.Tensor) else type(value).__name__
            raise ValueError(
                f"{path}: weight {str(key)[:80]!r} is {kind}; only float32 or float64 tensors are accepted"
            )
        if not bool(torch.isfinite(value).all()):
            raise ValueError(f"{path}: weight {key!r} holds NaN or infinite values")
        if value.numel() and float(value.abs().max()) > MAX_WEIGHT:
            raise ValueError(
                f"{path}: weight {key!r} reaches {float(value.abs().max()):.3g}, beyond "
                f"{MAX_WEIGHT:g}; not a trained controller"
            )


_CACHE: dict = {}  # real path -> ((inode, mtime_ns, size), (config dict, weights, meta)), checked


def _check_class(config: dict, path, plant) -> None:
    """With ``plant`` (the PlantClass the caller runs; None: any class), refuse a checkpoint of another class, by
    name, before its class is looked up: the one message of every path (``--contextual``, ``contextual@<path>``,
    serve, export, the dashboard)."""
    name = config.get("plant", DEFAULT_PLANT)
    if plant is None:
        return
    plant = _plants.require(plant, "a checkpoint's expected class")
    if name != plant.name:
        raise ValueError(
            f"{path} is a controller of the {str(name)[:64]}, not of the {plant.name}: "
            f"pick a checkpoint trained with --plant {plant.name}"
        )


def _checked_entries(path: Path, cache: bool, plant):
    """Config dict, weights and meta of a controller or training checkpoint, all checked (with ``plant`` a
    PlantClass, of that class: :func:`_check_class`; None: any class); from the cache when the file (real path,
    inode, modification time, size) is unchanged since it was last read."""
    key = stamp = None
    if cache:
        try:
            st = os.stat(path)
            key, stamp = os.path.realpath(path), (st.st_ino, st.st_mtime_ns, st.st_size)
        except OSError:
            pass
        hit = _CACHE.get(key)
        if hit is not None and hit[0] == stamp:
            _check_class(hit[1][0], path, plant)
            return hit[1]
    data = read_versioned(path)
    if data.get("format") == TRAIN_FORMAT:  # a training checkpoint carries the same model entries
        data = {"config": model_section(data), "model": data.get("model"), "meta": data.get("meta")}
    if not isinstance(data.get("config"), dict) or not isinstance(data.get("model"), dict):
        raise ValueError(f"{path} is missing its model config or weights")
    _check_weights(path, data["model"])
    _check_class(data["config"], path, plant)
    _checkpoint_class(data["config"].get("plant", DEFAULT_PLANT), data["meta"], path)  # known, unchanged
    ControllerConfig.from_checked_dict(data["config"], what=f"{path}: model config")  # sizes checked before building
    entries = (data["config"], data["model"], data["meta"])
    if key is not None:
        if len(_CACHE) >= 8:
            _CACHE.clear()
        _CACHE[key] = (stamp, entries)
    return entries


def load_model(path=None, cache: bool = True, plant=None):
    """Model and checked metadata from a deployable checkpoint or a training checkpoint (``ckpt.pt``);
    without ``path``, the shipped controller of ``plant`` (a PlantClass; one of the two is required: there is no
    default class; with ``path`` alone the class is the checkpoint's). Every call builds a fresh model
    (callers may move or train it); with ``cache`` the file is read and checked once while it stays unchanged.

    Raises FileNotFoundError for a missing file (for the shipped one, where to get it) and ValueError
    naming the file for anything that is not a valid checkpoint of this architecture, (``plant`` given) a
    checkpoint of another plant class, or one of a class this process does not know (the message says what to
    pass: its file, recorded in the checkpoint's ``plant_source``). Warns when the class changed since the
    checkpoint was written (``plant_fingerprint``; files written before it carry none and load silently).
    """

    if path is None and plant is None:
        raise TypeError(
            "load_model needs a checkpoint path or the plant class whose shipped controller to load "
            f"(plant=<a PlantClass>; known: {', '.join(_plants.names())})"
        )
    if plant is not None:
        plant = _plants.require(plant, "load_model")
    if path is None:
        path = shipped_checkpoint(plant)
        if not path.is_file() and not _plants.is_builtin(plant):
            raise FileNotFoundError(
                f"the {plant.name} class ships no controller: train one (ctxctrl train --plant ...) "
                "and pass its checkpoint file (runs/<name>/controller.pt)"
            )
        if not path.is_file():
            raise FileNotFoundError(
                f"the shipped controller {path} is missing: this installation carries no checkpoints. Install "
                "ctxctrl from a wheel built from the project (they are package data), run from a checkout of "
                f"the repository (checkpoints/{plant.name}/controller.pt), or pass a checkpoint path"
            )
    path = Path(path)
    config, weights, meta = _checked_entries(path, cache, plant)
    try:
        model_config = ControllerConfig.from_dict(dict(config))
    except ValueError as exc:
        raise ValueError(f"{path}: model config: {exc}") from None
    check_rollout_memory(model_config, 1, what=f"{path}: model config")  # before the model is built
    try:
        model = ContextualControllerModel(model_config)
        model.load_state_dict(weights, strict=True)
    except (RuntimeError, TypeError, ValueError) as exc:
        raise ValueError(
            f"{path} does not match the contextual controller architecture: {str(exc).splitlines()[0][:300]}"
        ) from None
    model.eval()
    return model, dict(meta)
