"""Plant classes: each one object (:class:`PlantClass`) that every layer of ctxctrl takes.

Classes are looked up by name (``get("cstr")``, ``--plant cstr``); a user's own class registers itself
from its own file with :func:`register`, touching no file of ctxctrl (see docs/plants.md).

Examples
--------
>>> from ctxctrl import plants
>>> plants.get("evaporator").input_names
('P100', 'F200')
>>> "cstr" in plants.names()
True
"""

from __future__ import annotations

from .defaults import ControllerDefaults, Noise
from .equations import rk4
from .fingerprints import fingerprint, fingerprint_changes, warn_if_changed
from .loading import ENTRY_POINT_GROUP, ENV_FILES, get, module_name, names, source, unregister
from .members import initial_conditions, nominal_plant, sample_initial_conditions, sample_plants
from .plant_class import InitialConditions, PlantBatch, PlantClass, require
from .registry import DEFAULT, is_builtin, register, with_format_default
from .signals import MAX_PERTURBATION, Constant, Signal

__all__ = [
    "with_format_default",
    "PlantClass",
    "Signal",
    "Constant",
    "Noise",
    "ControllerDefaults",
    "PlantBatch",
    "InitialConditions",
    "rk4",
    "MAX_PERTURBATION",
    "register",
    "unregister",
    "get",
    "require",
    "names",
    "DEFAULT",
    "ENTRY_POINT_GROUP",
    "ENV_FILES",
    "source",
    "is_builtin",
    "module_name",
    "fingerprint",
    "fingerprint_changes",
    "warn_if_changed",
    "nominal_plant",
    "sample_plants",
    "initial_conditions",
    "sample_initial_conditions",
]
