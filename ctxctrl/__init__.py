"""ctxctrl: one learned (contextual) controller for a whole class of plants.

Every call names its plant class (``plant=``: a :class:`PlantClass`, or at this public API a registered name
or a file); there is no default class. Below the public API the class travels as the object.

Groups:

- plant classes: :mod:`ctxctrl.plants` (:class:`PlantClass`, :func:`get_plant`, :func:`register_plant`; the
  classes that ship are listed by ``ctxctrl plants``), :func:`sample_plants`, :func:`nominal_plant`,
  :class:`PlantBatch`, :func:`initial_conditions`, :func:`sample_initial_conditions`
- references: :class:`ReferenceModel`, :func:`random_step_references`, :func:`step_reference`
- simulation: :func:`closed_loop`, :func:`open_loop`, :class:`Noise`
- results: :class:`Trajectory`, :func:`metrics_frame`, :func:`comparison_figure`
- controllers: :class:`Controller`, :class:`ConstantInput`, :class:`Handover`, :class:`PID`, :class:`NMPC`,
  :class:`ContextualController` and :func:`load_controller` (a checkpoint, or a class's shipped one: ``plant=``)
- experiments (submodules): :mod:`ctxctrl.controllers.identify`, :mod:`ctxctrl.evaluation.evaluate` (the sections;
  any comparison: :mod:`ctxctrl.evaluation.comparison`; controllers by name in :mod:`ctxctrl.controllers.registry`,
  result objects in :mod:`ctxctrl.evaluation.results`), :mod:`ctxctrl.evaluation.reproduce`
"""

from . import plants
from .controllers import ConstantInput, Controller, Handover
from .controllers.contextual import ContextualController, load_controller
from .controllers.nmpc import NMPC
from .controllers.pid import PID
from .plants import (
    InitialConditions,
    Noise,
    PlantBatch,
    PlantClass,
    initial_conditions,
    nominal_plant,
    sample_initial_conditions,
    sample_plants,
)
from .plants import get as get_plant
from .plants import register as register_plant
from .plants.reference_model import ReferenceModel
from .sim.references import random_step_references, step_reference
from .sim.trajectory import Trajectory, comparison_figure, metrics_frame
from .sim.simulate import closed_loop, open_loop

__version__ = "0.1.0"

__all__ = [
    "plants",
    "PlantClass",
    "get_plant",
    "register_plant",
    "PlantBatch",
    "nominal_plant",
    "sample_plants",
    "InitialConditions",
    "initial_conditions",
    "sample_initial_conditions",
    "ReferenceModel",
    "random_step_references",
    "step_reference",
    "Noise",
    "closed_loop",
    "open_loop",
    "Trajectory",
    "metrics_frame",
    "comparison_figure",
    "Controller",
    "ConstantInput",
    "Handover",
    "PID",
    "NMPC",
    "ContextualController",
    "load_controller",
]
