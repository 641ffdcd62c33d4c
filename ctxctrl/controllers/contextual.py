"""The trained contextual controller behind the project's controller interface.

Its checkpoint format (reading, checking, writing, the shipped location) is :mod:`ctxctrl.model.checkpoint`;
the names re-exported here (``load_model``, ``save_model``, ``read_checkpoint``, ...) are that module's.
"""

from __future__ import annotations

import numpy as np
import torch

from .. import plants as _plants
from ..model.checkpoint import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_VERSION,
    load_model,
    read_checkpoint,
    read_versioned,
    save_model,
    shipped_checkpoint,
)
from ..model.compiled import CompiledStep
from ..model.kv_cache import EAGER_KERNELS, compiled_kernels, fallback_notice
from ..model.transformer import ContextualControllerModel
from ..core.validation import check_rollout_memory
from .base import Controller

__all__ = [
    "ContextualController",
    "load_controller",
    "load_model",
    "save_model",
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
    "read_checkpoint",
    "read_versioned",
    "shipped_checkpoint",
    "check_device",
]

#: largest batch the compiled step runs (``compile=True``): it rewrites its ring buffers out of place every
#: sample, which beyond a few dozen episodes costs more than it saves; larger batches run the eager step with
#: the fused attention kernels (``benchmarks/bench_train.py`` prints the three at 8, 32, 128 and 1000
#: episodes; the README's Speed table has the figures)
COMPILED_MAX_BATCH = 32


class ContextualController(Controller):
    """A trained :class:`ContextualControllerModel` deployed through ``reset`` / ``step`` (numpy in/out).

    Inference runs incrementally with the KV cache; past ``n_ctx`` samples the attention window slides.
    The input fed back into the next token is the saturated one, as the plant received it.

    Parameters
    ----------
    model : ContextualControllerModel
        The trained model; its class (``model.config.plant_class``) is the only one :meth:`reset` accepts.
    name : str, optional
        Display name; default ``"contextual"``.
    meta : dict, optional
        The checkpoint's metadata (kept as ``meta``).
    device : str
        Where the Transformer runs: ``"cpu"``, ``"cuda"`` or ``"cuda:N"``; inputs and outputs stay numpy.
    compile : bool
        Run the same step compiled ahead of time by AOTInductor (:mod:`ctxctrl.model.compiled`): the first reset to
        a batch size compiles it and stores it on disk, so later processes load it. Batches larger than
        ``COMPILED_MAX_BATCH`` run the eager step with the attention kernels fused by inductor, which is
        faster there (``benchmarks/bench_train.py`` times the three). If compiling or running it fails (no
        C++ compiler, an unsupported platform) the eager step runs on and one line says why; on a CUDA device
        (the package is CPU code) the eager step runs from the start, with that line.

    Raises
    ------
    ValueError
        For an unknown or unavailable device; at :meth:`reset`, a batch whose rollout would not fit in memory
        or plants of another class.

    See Also
    --------
    load_controller : A ready controller from a checkpoint file.
    """

    name = "contextual"

    def __init__(
        self,
        model: ContextualControllerModel,
        name: str | None = None,
        meta: dict | None = None,
        device: str = "cpu",
        compile: bool = False,
    ):
        self.device = check_device(device)
        self.model = model.to(self.device).eval()
        self.plant = model.config.plant_class  # the class it was trained for: reset refuses others
        self.meta = dict(meta or {})
        if name:
            self.name = name
        self.compile = compile and self.device.type == "cpu"
        if compile and not self.compile:
            fallback_notice("compiled controller step", ValueError(f"CPU code, the controller runs on {self.device}"))
        self._compiled_steps = {}  # batch size -> CompiledStep (None: unavailable, eager)

    def reset(self, batch_size: int, *, u_prev=None, plants=None) -> None:
        """Start ``batch_size`` episodes: an empty context, the PID layer's origin at ``u_prev``.

        With ``compile=True`` the first reset to a batch size compiles (or loads) its step.

        Parameters
        ----------
        batch_size : int
            Number of episodes ``B``, in ``[1, MAX_SIZE["batch_size"]]``.
        u_prev : array_like, optional
            ``(B, n_u)`` (or ``(n_u,)``) input before the first sample, in the inputs' units and range; default
            the class's nominal input.
        plants : PlantBatch, optional
            Only their class is checked (the controller does not read the constants).

        Raises
        ------
        ValueError
            As :meth:`Controller.reset`; also for a batch whose rollout would not fit in memory.
        """
        check_rollout_memory(self.model.config, batch_size, what="contextual controller")  # before allocating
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

    def _model_step(self, e, u_prev, obs):
        compiled = self._compiled
        if compiled is not None:
            try:
                return compiled(e, u_prev, self._state, obs)
            except Exception as exc:  # the state is untouched: the eager step continues the same episode
                fallback_notice("compiled controller step", exc)
                self._compiled_steps[self.batch_size] = None
        return self.model.step(e, u_prev, self._state, obs)

    @torch.inference_mode()
    def step(self, r, y, *, u_prev=None, x=None) -> np.ndarray:
        """The model's next input from the tracking error ``r - y`` and the applied input: one incremental step.

        Parameters
        ----------
        r : array_like
            ``(B,)`` reference at this sample [output unit].
        y : array_like
            ``(B,)`` measured output [output unit].
        u_prev : array_like, optional
            ``(B, n_u)`` input the plant received at the previous sample, fed into the next token; default the
            last output, saturated.
        x : array_like, optional
            Ignored (not the controller's information).

        Returns
        -------
        numpy.ndarray
            ``(B, n_u)`` input, in the inputs' units.
        """
        r, y = self._check_step(r, y)
        e = self._tensor(r - y)
        if u_prev is not None:  # the input the plant received (the runner saturates), fed into the token
            self._u_applied = self._tensor(np.reshape(u_prev, (self.batch_size, self.plant.n_inputs)))
        obs = self._tensor(y[:, None]) if self.model.config.observe else None  # the measured output, as observed
        u = self._model_step(e, self._u_applied, obs)
        self._u_applied = self.plant.saturate(u)  # called by hand without u_prev: assume our input was applied
        return u.cpu().numpy().astype(float)

    def _tensor(self, a) -> torch.Tensor:
        """numpy -> float32 tensor on the controller's device (from_numpy: less overhead than as_tensor, which
        counts at batch 1)."""
        return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float32)).to(self.device)


def check_device(device) -> torch.device:
    """``"cpu"``, ``"cuda"`` or ``"cuda:N"`` as a torch device; ValueError if unknown or not available."""
    allowed = "'cpu', 'cuda' or 'cuda:N' (N a GPU index from 0)"
    if not (isinstance(device, (str, torch.device)) and str(device).split(":")[0] in ("cpu", "cuda")):
        raise ValueError(f"device must be {allowed}; got {device!r}")
    try:
        device = torch.device(device)
    except RuntimeError:  # "cuda:x", "cuda:-1": torch's own words named no setting
        raise ValueError(f"device must be {allowed}; got {device!r}") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {str(device)!r} requested but no CUDA device is available; use 'cpu'")
    if device.type == "cuda" and device.index is not None and device.index >= torch.cuda.device_count():
        n = torch.cuda.device_count()
        raise ValueError(f"device {str(device)!r}: this machine has {n} GPU(s); use cuda:0 to cuda:{n - 1}")
    return device


def load_controller(
    path=None, name: str | None = None, device: str = "cpu", compile: bool = False, *, plant=None
) -> ContextualController:
    """Load a ready contextual controller from a checkpoint file; a file is never executed (``weights_only``).

    Parameters
    ----------
    path : str or path-like, optional
        The checkpoint (it carries its class); without it, the shipped one of ``plant``
        (``checkpoints/<class>/controller.pt``, see :mod:`ctxctrl.model.checkpoint`).
    name : str, optional
        Display name; default ``"contextual"``.
    device : str
        Where the Transformer runs: ``"cpu"``, ``"cuda"`` or ``"cuda:N"``; inputs and outputs stay numpy.
    compile : bool
        The step compiled ahead of time and cached on disk (see :class:`ContextualController`).
    plant : str or PlantClass, optional
        The class (an object, or a name or file for :func:`ctxctrl.plants.get`): whose shipped checkpoint to
        load, and the only class a given checkpoint may be of. One of ``path`` and ``plant`` is required (a
        TypeError naming the classes otherwise): there is no default class.

    Returns
    -------
    ContextualController
        The controller, its checkpoint's metadata in ``meta``.

    Raises
    ------
    FileNotFoundError
        For a missing file.
    ValueError
        Naming the file, for anything that is not a valid checkpoint of this architecture, or a checkpoint of
        another class than ``plant``.

    Examples
    --------
    >>> load_controller(plant="cstr").plant.name
    'cstr'
    """
    if path is None and plant is None:
        raise TypeError(
            "load_controller needs a checkpoint path or the plant class whose shipped controller to load: "
            f"plant=<one of {', '.join(_plants.names())}, or a PlantClass>"
        )
    # the public API: a user's name or file resolved here (a given checkpoint alone carries its class)
    cls = _plants.get(plant) if plant is not None else None  # None: the given checkpoint's own class
    model, meta = load_model(path, plant=cls)
    return ContextualController(model, name=name, meta=meta, device=device, compile=compile)
