"""The trained contextual controller behind the project's controller interface, and its checkpoint format.

A deployable checkpoint is a plain dict of tensors and plain values, read with ``torch.load(...,
weights_only=True)`` so that a file can never execute code::

    {"format": "ctxctrl-controller", "version": 2, "config": {...ControllerConfig...},
     "model": state_dict, "meta": {...plain values: stage, iteration, validation M-RMSE...}}
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..compiled import CompiledStep
from ..files import atomic_torch_save
from ..model import EAGER_KERNELS, ContextualControllerModel, ControllerConfig, compiled_kernels, fallback_notice
from ..plant import saturate
from ..settings import check_model_settings
from .base import Controller

__all__ = ["ContextualController", "load_controller", "load_model", "save_model",
           "SHIPPED_CHECKPOINT", "read_checkpoint", "read_versioned", "check_device"]

CHECKPOINT_FORMAT = "ctxctrl-controller"
#: 2: the PID layer integrates the tracking error (version 1 integrated the Transformer's output: the same
#: weights mean another controller, so a version-1 file is refused rather than run wrongly).
#: 3: the config says whether the proportional term is bumpless (``model.bumpless``); a version-2 file is
#: read as ``bumpless = false``, the controller it was trained as.
CHECKPOINT_VERSION = 3
SHIPPED_CHECKPOINT = Path(__file__).resolve().parents[2] / "checkpoints" / "contextual" / "controller.pt"
MAX_WEIGHT = 1e6  #: largest |weight| a loaded checkpoint may hold (trained ones stay far below)
#: largest batch the compiled step runs (``compile=True``): it rewrites its ring buffers out of place every
#: sample, which beyond a few dozen episodes costs more than it saves; larger batches run the eager step with
#: the fused attention kernels (``benchmarks/bench_train.py`` prints the three at 8, 32, 128 and 1000
#: episodes; the README's Speed table has the figures)
COMPILED_MAX_BATCH = 32


def read_checkpoint(path) -> dict:
    """Load a checkpoint file safely (``weights_only=True``); any failure is a ValueError naming the file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist (or is not a file)")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # truncated, corrupt, or carrying pickled code that weights_only refuses
        detail = (str(exc).strip().splitlines() or ["empty or truncated file"])[0][:200]
        raise ValueError(f"{path} is not a valid ctxctrl checkpoint (refused to load: "
                         f"{type(exc).__name__}: {detail})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path} is not a valid ctxctrl checkpoint: expected a dict, got {type(data).__name__}")
    return data


def _model_section(data: dict):
    """Where a checkpoint keeps the model config: its ``config`` (a controller file) or ``config.model`` (a
    training checkpoint); None where that is not a table."""
    config = data.get("config")
    if data.get("format") == "ctxctrl-train":
        config = config.get("model") if isinstance(config, dict) else None
    return config if isinstance(config, dict) else None


def read_versioned(path, formats=(CHECKPOINT_FORMAT, "ctxctrl-train"), what="ctxctrl controller") -> dict:
    """:func:`read_checkpoint` of one of ``formats`` in a version this ctxctrl reads, brought to the current
    version (a version-2 model config gets ``bumpless = false``); ValueError naming what is wrong."""
    data = read_checkpoint(path)
    if data.get("format") not in formats:
        raise ValueError(f"{path} is not a {what} checkpoint (format {data.get('format')!r})")
    version = data.get("version")
    if version not in (2, CHECKPOINT_VERSION):
        raise ValueError(f"{path} is a version-{version!r} checkpoint; this ctxctrl reads versions 2 and "
                         f"{CHECKPOINT_VERSION} (since version 2 the PID layer integrates the tracking error, so "
                         "older weights would run as a different controller): retrain it with `ctxctrl train`")
    if version == 2 and (config := _model_section(data)) is not None:
        config.setdefault("bumpless", False)
    data["version"] = CHECKPOINT_VERSION
    return data


def save_model(model: ContextualControllerModel, path, meta: dict | None = None) -> None:
    """Write a deployable checkpoint (weights, config as a dict, plain metadata) atomically."""
    state = {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}
    atomic_torch_save(path, {"format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION,
                             "config": model.config.to_dict(), "model": state, "meta": dict(meta or {})})


def _check_weights(path, weights: dict) -> None:
    """Every entry a float32/float64 tensor with finite values (an int tensor would be cast silently, a NaN
    or huge weight makes every episode diverge at k = 0); ValueError naming the file and the entry."""
    for key, value in weights.items():
        if not isinstance(value, torch.Tensor) or value.dtype not in (torch.float32, torch.float64):
            kind = value.dtype if isinstance(value, torch.Tensor) else type(value).__name__
            raise ValueError(f"{path}: weight {key!r} is {kind}; only float32 or float64 tensors are accepted")
        if not bool(torch.isfinite(value).all()):
            raise ValueError(f"{path}: weight {key!r} holds NaN or infinite values")
        if value.numel() and float(value.abs().max()) > MAX_WEIGHT:
            raise ValueError(f"{path}: weight {key!r} reaches {float(value.abs().max()):.3g}, beyond "
                             f"{MAX_WEIGHT:g}; not a trained controller")


def load_model(path=None) -> tuple[ContextualControllerModel, dict]:
    """Model and metadata from a deployable checkpoint, or from a training checkpoint (``ckpt.pt``)."""
    path = Path(path) if path is not None else SHIPPED_CHECKPOINT
    data = read_versioned(path)
    if data.get("format") == "ctxctrl-train":  # a training checkpoint carries the same model entries
        data = {"config": _model_section(data), "model": data.get("model"), "meta": data.get("meta", {})}
    if not isinstance(data.get("config"), dict) or not isinstance(data.get("model"), dict):
        raise ValueError(f"{path} is missing its model config or weights")
    _check_weights(path, data["model"])
    try:
        check_model_settings(data["config"], what=f"{path}: model config")  # sizes checked before building
        model = ContextualControllerModel(ControllerConfig.from_dict(data["config"]))
        model.load_state_dict(data["model"], strict=True)
    except (RuntimeError, TypeError, ValueError) as exc:
        raise ValueError(f"{path} does not match the contextual controller architecture: "
                         f"{str(exc).splitlines()[0][:300]}") from None
    model.eval()
    return model, dict(data.get("meta") or {})


class ContextualController(Controller):
    """A trained :class:`ContextualControllerModel` deployed through ``reset`` / ``step`` (numpy in/out).

    Inference runs incrementally with the KV cache; past ``n_ctx`` samples the attention window slides.
    The input fed back into the next token is the saturated one, as the plant received it.

    ``compile=True`` runs the same step compiled ahead of time by AOTInductor (:mod:`ctxctrl.compiled`;
    several times faster at small batches, see ``benchmarks/bench_train.py``): the first reset to a batch size compiles it,
    15-30 s on this CPU, and stores it on disk, so later processes load it in milliseconds. Batches larger
    than ``COMPILED_MAX_BATCH`` run the eager step with the attention kernels fused by inductor, which is
    faster there (2.1 x the plain eager step at 1000 plants, 1.8 x at 128: ``benchmarks/bench_train.py``).
    If compiling or running it fails (no C++ compiler, an unsupported platform) the eager step runs on
    and one line says why; on a CUDA device (the package is CPU code) the eager step runs from the start,
    with that line.
    """

    name = "contextual"

    def __init__(self, model: ContextualControllerModel, name: str | None = None, meta: dict | None = None,
                 device: str = "cpu", compile: bool = False):
        self.device = check_device(device)
        self.model = model.to(self.device).eval()
        self.meta = dict(meta or {})
        if name:
            self.name = name
        self.compile = compile and self.device.type == "cpu"
        if compile and not self.compile:
            fallback_notice("compiled controller step", ValueError(f"CPU code, the controller runs on {self.device}"))
        self._compiled_steps = {}  # batch size -> CompiledStep (None: unavailable, eager)

    def reset(self, batch_size: int, *, u_prev=None, plants=None) -> None:
        super().reset(batch_size, u_prev=u_prev, plants=plants)
        u0 = torch.as_tensor(self.u_prev, dtype=torch.float32, device=self.device)
        if self.compile and batch_size not in self._compiled_steps:
            self._compiled_steps[batch_size] = self._compile(batch_size)
        # eager where no package runs (a large batch, or compiling failed): with the fused attention kernels
        kernels = (compiled_kernels() or EAGER_KERNELS) if self.compile and self._compiled is None else EAGER_KERNELS
        with torch.no_grad():  # the PID origin is one forward of the model
            self._state = self.model.start(u0, fixed_shape=self._compiled is not None, kernels=kernels)
        self._u_applied = u0

    def _compile(self, batch_size: int) -> CompiledStep | None:
        """The compiled step for ``batch_size``, or None: eager is faster past ``COMPILED_MAX_BATCH``, and
        always right where compiling fails (no C++ compiler, an unsupported platform)."""
        if batch_size > COMPILED_MAX_BATCH:
            return None
        try:
            return CompiledStep(self.model, batch_size)
        except Exception as exc:
            fallback_notice("compiled controller step", exc)
            return None

    @property
    def _compiled(self) -> CompiledStep | None:
        """The compiled step of this batch size, None where the eager step runs."""
        return self._compiled_steps.get(getattr(self, "batch_size", None))

    def _model_step(self, e, u_prev):
        compiled = self._compiled
        if compiled is not None:
            try:
                return compiled(e, u_prev, self._state)
            except Exception as exc:  # the state is untouched: the eager step continues the same episode
                fallback_notice("compiled controller step", exc)
                self._compiled_steps[self.batch_size] = None
        return self.model.step(e, u_prev, self._state)

    @torch.inference_mode()
    def step(self, r, y, *, u_prev=None, x=None) -> np.ndarray:
        r, y = self._check_step(r, y)
        e = self._tensor(r - y)
        if u_prev is not None:  # the input the plant received (the runner saturates), fed into the token
            self._u_applied = self._tensor(np.reshape(u_prev, (self.batch_size, 2)))
        u = self._model_step(e, self._u_applied)
        self._u_applied = saturate(u)  # called by hand without u_prev: assume our input was applied
        return u.cpu().numpy().astype(float)

    def _tensor(self, a) -> torch.Tensor:
        """numpy -> float32 tensor on the controller's device (from_numpy: a few µs less per step than
        as_tensor, which counts at batch 1)."""
        return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32)).to(self.device)


def check_device(device) -> torch.device:
    """``"cpu"``, ``"cuda"`` or ``"cuda:N"`` as a torch device; ValueError if unknown or not available."""
    if not (isinstance(device, (str, torch.device)) and str(device).split(":")[0] in ("cpu", "cuda")):
        raise ValueError(f"device must be 'cpu', 'cuda' or 'cuda:N'; got {device!r}")
    device = torch.device(device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError("device 'cuda' requested but no CUDA device is available; use 'cpu'")
    return device


def load_controller(path=None, name: str | None = None, device: str = "cpu",
                    compile: bool = False) -> ContextualController:
    """A ready contextual controller from ``path`` (default: the shipped ``checkpoints/contextual/controller.pt``).

    ``device`` ("cpu", "cuda" or "cuda:N") is where the Transformer runs; inputs and outputs stay numpy.
    ``compile``: the step compiled ahead of time and cached on disk (see :class:`ContextualController`).

    Raises FileNotFoundError for a missing file and ValueError (naming the file) for anything that is not
    a valid checkpoint of this architecture; a file is never executed (``weights_only=True``).
    """
    model, meta = load_model(path)
    return ContextualController(model, name=name, meta=meta, device=device, compile=compile)
