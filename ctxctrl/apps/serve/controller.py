"""The controller a ``ctxctrl serve`` loop runs (:func:`build_controller`), from its :class:`LoopConfig`.

The contextual controller with ``compile = true`` starts on its eager step and compiles its AOTInductor
step in a background thread; when it is ready the next sample runs it on the same state (the eager and the
compiled step take and update the same fixed-shape state, :class:`ctxctrl.model.compiled.CompiledStep`): no stall
at start. Where compiling fails the eager step runs on.
"""

from __future__ import annotations

import threading

from ... import plants as _plants
from ...controllers.registry import make_controller
from ...model.compiled import CompiledStep
from .config import LoopConfig

__all__ = ["build_controller"]


class _BackgroundCompiled:
    """Stands in for the contextual controller's compiled step while it compiles in a thread: runs the eager
    step on the same fixed-shape state until the compiled one is ready, then the compiled one."""

    def __init__(self, model, batch: int):

        self.model, self.compiled, self.error = model, None, None

        def build():
            try:
                self.compiled = CompiledStep(model, batch)
            except Exception as exc:  # no compiler: eager forever, said once in the log
                self.error = f"{type(exc).__name__}: {exc}"

        self.thread = threading.Thread(target=build, name="ctxctrl-compile", daemon=True)
        self.thread.start()

    def __call__(self, e, u_prev, state, obs=None):
        if self.compiled is not None:
            return self.compiled(e, u_prev, state, obs)
        return self.model.step(e, u_prev, state, obs)


def build_controller(config: LoopConfig):
    """``(controller, background)``: the configured controller (batch 1) and, for the contextual one with
    ``compile``, the background compilation it hands over to (else None)."""

    cls = config.plant
    background = None
    if config.controller.startswith("nmpc-id"):
        theta = cls.nominal_plant(1).theta.copy()
        for k, v in config.constants.items():
            theta[0, cls.constant_names.index(k)] = v
        ctrl = make_controller(config.controller, plant=cls, identified=_plants.PlantBatch(theta, cls))
    else:
        ctrl = make_controller(config.controller, plant=cls, contextual_path=config.checkpoint)
    if config.controller == "contextual" and config.compile:
        background = _BackgroundCompiled(ctrl.model, 1)
        # the controller then starts its state fixed-shape (what the compiled step takes) and steps it
        ctrl._compiled_steps[1] = background
    return ctrl, background
