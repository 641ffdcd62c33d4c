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

from .base import (MAX_PERTURBATION, Constant, ControllerDefaults, InitialConditions, Noise, PlantBatch, PlantClass,
                   Signal, rk4)

__all__ = ["PlantClass", "Signal", "Constant", "Noise", "ControllerDefaults", "PlantBatch", "InitialConditions",
           "rk4", "MAX_PERTURBATION", "register", "get", "names", "DEFAULT", "nominal_plant", "sample_plants",
           "initial_conditions", "sample_initial_conditions"]

DEFAULT = "evaporator"  #: the class every call without one uses (the paper's)
_REGISTRY: dict[str, PlantClass] = {}


def register(plant: PlantClass, replace: bool = False) -> PlantClass:
    """Make ``plant`` known by its name (``get``, ``--plant``, checkpoints); returns it.

    A second class of the same name is refused unless ``replace`` (a user re-running their file).
    """
    if not isinstance(plant, PlantClass):
        raise TypeError(f"register takes a PlantClass; got {type(plant).__name__}")
    if plant.name in _REGISTRY and _REGISTRY[plant.name] is not plant and not replace:
        raise ValueError(f"a plant class named {plant.name!r} is already registered; pick another name or pass "
                         "replace=True")
    _REGISTRY[plant.name] = plant
    return plant


def get(plant: str | PlantClass | None = None) -> PlantClass:
    """The class called ``plant`` (a name, a class, or None for :data:`DEFAULT`); ValueError listing the
    known names otherwise."""
    if isinstance(plant, PlantClass):
        return plant
    if plant is None:
        plant = DEFAULT
    if not isinstance(plant, str) or plant not in _REGISTRY:
        raise ValueError(f"unknown plant class {plant!r}; known: {', '.join(sorted(_REGISTRY))}")
    return _REGISTRY[plant]


def names() -> tuple[str, ...]:
    """Names of the registered classes, sorted."""
    return tuple(sorted(_REGISTRY))


def nominal_plant(n: int = 1, plant: str | PlantClass | None = None) -> PlantBatch:
    """``n`` copies of the nominal plant of a class (default the evaporator)."""
    return get(plant).nominal_plant(n)


def sample_plants(n: int, perturbation: float | None = None, seed: int | None = None, *, only=None, levels=None,
                  plant: str | PlantClass | None = None) -> PlantBatch:
    """``n`` random members of a class (default the evaporator); see :meth:`PlantClass.sample_plants`.

    Examples
    --------
    >>> deviation = sample_plants(4, 0.0, seed=1, levels={"UA2": 0.2}).relative_deviation()
    >>> int(deviation.std(0).argmax()) == get("evaporator").constant_names.index("UA2")
    True
    """
    return get(plant).sample_plants(n, perturbation, seed, only=only, levels=levels)


def initial_conditions(n: int = 1, plant: str | PlantClass | None = None) -> InitialConditions:
    """The class's default start for ``n`` episodes (the evaporator's: the paper's fixed condition)."""
    return get(plant).initial_conditions(n)


def sample_initial_conditions(n: int, seed: int | None = None, *, plant: str | PlantClass | None = None,
                              **ranges) -> InitialConditions:
    """Random consistent initial conditions of a class; see :meth:`PlantClass.sample_initial_conditions`."""
    return get(plant).sample_initial_conditions(n, seed, **ranges)


def _register_builtin() -> None:
    from .cstr import CSTR
    from .evaporator import EVAPORATOR

    register(EVAPORATOR)
    register(CSTR)


_register_builtin()
