"""The contextual controller's step compiled ahead of time (``torch.export`` + AOTInductor), cached on disk.

At batch 1 the eager step costs per-op overhead (about 200 small ops); compiled ahead of time the whole step
is one C++ function (``benchmarks/bench_train.py`` times both, and where the compiled step stops paying at
larger batches).
The compiled graph is :class:`~ctxctrl.model.transformer.DeployableStep` (the same ``step_advanced`` as training and
the eager controller) for one batch size. Compiling takes a while and needs a C++ compiler; the package
is stored under :func:`cache_dir` keyed by the weights, the architecture, the batch size and the torch
version, so any later process loads it in milliseconds. ``ctxctrl export --out X.pt2`` writes the same
package for use with torch alone (``torch._inductor.aoti_load_package``).
"""

from __future__ import annotations

import copy
import hashlib
import json
import os
import tempfile
from pathlib import Path

import torch

from .transformer import PID_STATE, ContextualControllerModel, DeployableStep

__all__ = ["CompiledStep", "cache_dir", "compile_package", "example_inputs", "package_key", "CACHE_ENV"]

CACHE_ENV = "CTXCTRL_CACHE"  #: environment variable naming the cache folder
#: inductor settings tried first: its C++ GEMM templates for the small matmuls instead of calls into ATen
#: (faster at batch 1: ``benchmarks/bench_train.py``); on any failure the defaults are used
FAST_SETTINGS = {"max_autotune": True, "max_autotune_gemm_backends": "CPP"}


def cache_dir() -> Path:
    """Folder of compiled packages: ``$CTXCTRL_CACHE``, else ``$XDG_CACHE_HOME/ctxctrl``, else ``~/.cache/ctxctrl``."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV])
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "ctxctrl"


def package_key(model: ContextualControllerModel, batch: int) -> str:
    """A digest of everything the compiled code depends on: weights, architecture, batch size, torch, and the
    source of the step (``transformer.py``, this file: a package compiled by an older ctxctrl is never reused)."""
    h = hashlib.sha256(json.dumps([model.config.to_dict(), batch, torch.__version__], default=str).encode())
    for source in (Path(__file__), Path(__file__).with_name("transformer.py")):
        h.update(source.read_bytes())
    for name, tensor in sorted(model.state_dict().items()):
        h.update(name.encode())
        h.update(tensor.detach().to("cpu", torch.float32).contiguous().numpy().tobytes())
    return h.hexdigest()[:24]


def example_inputs(model: ContextualControllerModel, u_init: torch.Tensor, standalone: bool = False) -> tuple:
    """The inputs of :class:`DeployableStep` for sample 0 from ``u_{-1} = u_init (B, n_u)``: zero error, empty
    ring buffers, zero PID sum, NaN previous output, and the PID origin (NaN when ``standalone``: the
    graph computes it)."""
    with torch.no_grad():
        state = model.start(u_init, fixed_shape=True)
    obs = (
        (torch.tensor(model.config.obs_nominal).expand(u_init.shape[0], -1).contiguous(),)
        if model.config.observe
        else ()
    )
    if standalone:
        state["pid"]["origin"] = torch.full_like(u_init, float("nan"))
    else:  # observed signals: an origin at their nominal values, for tracing
        with torch.no_grad():
            model.settle_origin(state, obs[0] if obs else None)
    cache = state["cache"]
    # every input its own tensor: torch.export would trace one tensor passed twice as one input
    return (
        torch.zeros_like(u_init[:, 0]),
        u_init.clone(),
        u_init,
        cache.keys,
        cache.values,
        *(state["pid"][k] for k in PID_STATE),
        torch.tensor(0),
        *obs,
    )


def compile_package(model: ContextualControllerModel, batch: int, path, standalone: bool = False) -> Path:
    """Export and AOT-compile the step of ``model`` at ``batch`` episodes into the package ``path`` (.pt2),
    written atomically (a temporary file beside it, then a rename); ``standalone``: see :class:`DeployableStep`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    model = copy.deepcopy(model).to("cpu", torch.float32).eval()  # the caller's model stays as it was
    u_init = torch.tensor(model.config.u_nominal, dtype=torch.float32).expand(batch, model.config.n_inputs).contiguous()
    with torch.no_grad():
        program = torch.export.export(DeployableStep(model, standalone), example_inputs(model, u_init, standalone))
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".pt2")
    os.close(fd)
    try:
        try:
            torch._inductor.aoti_compile_and_package(program, package_path=tmp, inductor_configs=FAST_SETTINGS)
        except Exception:  # a template that does not fit this CPU or shape: inductor's defaults
            torch._inductor.aoti_compile_and_package(program, package_path=tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


class CompiledStep:
    """``model.step`` for one batch size, run by an AOTInductor package (compiled once, then loaded from
    the cache). Takes and updates the same state as the eager step (``model.start(u, fixed_shape=True)``),
    so a caller can switch between the two at any sample."""

    def __init__(self, model: ContextualControllerModel, batch: int, folder=None):
        self.batch = batch
        self.settle_origin = model.settle_origin  # the PID origin of a controller with observed signals
        self.path = Path(folder or cache_dir()) / f"step-{package_key(model, batch)}.pt2"
        self.compiled_now = not self.path.is_file()  # False: loaded from the cache
        if self.compiled_now:
            compile_package(model, batch, self.path)
        package = torch._inductor.aoti_load_package(str(self.path))
        loader = getattr(package, "loader", None)
        # tensors in and out as flat lists: skips the package's per-call parsing and (un)flattening of its
        # call spec (a third of a batch-1 step); the package's own call where that entry point is missing
        self._run = package if not hasattr(loader, "boxed_run") else lambda *tensors: loader.boxed_run(list(tensors))

    def __call__(self, e: torch.Tensor, u_prev: torch.Tensor, state: dict, obs: torch.Tensor | None = None):
        """One sample: ``e (B,)``, applied ``u_{k-1} (B, n_u)``, observed signals ``obs (B, n_obs)`` (a controller
        with ``config.observe``) -> ``u_k (B, n_u)``; advances ``state``."""
        cache, pid = state["cache"], state["pid"]
        self.settle_origin(state, obs)  # observed signals: the first sample's are the rest's (as the eager step)
        t = cache.t + 1
        u, cache.keys, cache.values, *pid_next = self._run(
            e,
            u_prev,
            state["u_init"],
            cache.keys,
            cache.values,
            *(pid[k] for k in PID_STATE),
            torch.scalar_tensor(t, dtype=torch.int64),
            *(() if obs is None else (obs,)),
        )
        pid.update(zip(PID_STATE, pid_next))
        cache.t = t
        return u
