"""ctxctrl: one learned (contextual) controller for a whole class of evaporators.

Groups:

- plant: :func:`sample_plants`, :func:`nominal_plant`, :class:`PlantBatch`, initial conditions
- references: :data:`REFERENCE_MODEL`, :func:`random_step_references`, :func:`step_reference`
- simulation: :func:`closed_loop`, :func:`open_loop`, :class:`Noise`, :data:`PAPER_NOISE`
- results: :class:`Trajectory`, :func:`metrics_frame`, :func:`comparison_figure`
- controllers: :class:`Controller`, :class:`ConstantInput`, :class:`Handover`, :class:`PID`, :class:`NMPC`,
  :class:`ContextualController` and :func:`load_controller` (the shipped trained controller by default)
- experiments (submodules): :mod:`ctxctrl.identify`, :mod:`ctxctrl.evaluate` (controllers by name in
  :mod:`ctxctrl.registry`, result objects in :mod:`ctxctrl.reports`), :mod:`ctxctrl.reproduce`
"""
from .controllers import ConstantInput, Controller, Handover
from .controllers.contextual import ContextualController, load_controller
from .controllers.nmpc import NMPC
from .controllers.pid import PID
from .plant import (NOMINAL, PARAMETER_NAMES, PARAMETERS, InitialConditions, PlantBatch, nominal_plant,
                    paper_initial_conditions, sample_initial_conditions, sample_plants)
from .references import REFERENCE_MODEL, ReferenceModel, random_step_references, step_reference
from .results import Trajectory, comparison_figure, metrics_frame
from .simulate import PAPER_NOISE, Noise, closed_loop, open_loop

__version__ = "0.1.0"

__all__ = [
    "PARAMETERS", "PARAMETER_NAMES", "NOMINAL", "PlantBatch", "nominal_plant", "sample_plants",
    "InitialConditions", "paper_initial_conditions", "sample_initial_conditions",
    "ReferenceModel", "REFERENCE_MODEL", "random_step_references", "step_reference",
    "Noise", "PAPER_NOISE", "closed_loop", "open_loop",
    "Trajectory", "metrics_frame", "comparison_figure",
    "Controller", "ConstantInput", "Handover", "PID", "NMPC", "ContextualController", "load_controller",
]
