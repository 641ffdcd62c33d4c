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

from .base import (
    MAX_PERTURBATION,
    Constant,
    ControllerDefaults,
    InitialConditions,
    Noise,
    PlantBatch,
    PlantClass,
    Signal,
    rk4,
)

__all__ = [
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
    "names",
    "DEFAULT",
    "nominal_plant",
    "sample_plants",
    "initial_conditions",
    "sample_initial_conditions",
]

DEFAULT = "evaporator"  #: the class every call without one uses (the paper's)
_REGISTRY: dict[str, PlantClass] = {}
_BUILTIN: set[str] = set()  #: the classes that ship (never unregistered)


def register(plant: PlantClass, replace: bool = False) -> PlantClass:
    """Make ``plant`` known by its name (``get``, ``--plant``, checkpoints); returns it.

    A second class of the same name is refused unless ``replace`` (a user re-running their file).
    """
    if not isinstance(plant, PlantClass):
        raise TypeError(f"register takes a PlantClass; got {type(plant).__name__}")
    if plant.name in _REGISTRY and _REGISTRY[plant.name] is not plant and not replace:
        raise ValueError(
            f"a plant class named {plant.name!r} is already registered; pick another name or pass replace=True"
        )
    _REGISTRY[plant.name] = plant
    return plant


def unregister(name: str) -> None:
    """Forget the class called ``name`` (a user's, e.g. at the end of a test); the built-in classes stay."""
    if name in _BUILTIN:
        raise ValueError(f"{name!r} is a built-in plant class and cannot be unregistered")
    if name not in _REGISTRY:
        raise ValueError(f"no plant class named {name!r} is registered; known: {', '.join(sorted(_REGISTRY))}")
    del _REGISTRY[name]


def get(plant: str | PlantClass | None = None) -> PlantClass:
    """The class called ``plant`` (a name, a class, or None for :data:`DEFAULT`); ValueError listing the
    known names otherwise.

    ``plant`` may also be a user's file, ``"my_plant.py"`` or ``"my_plant.py:name"``: the file is run once (it
    defines its class and calls :func:`register`) and the class it registered (or the one named) is returned,
    so the command line takes a user's class with ``--plant my_plant.py`` (see docs/plants.md).
    """
    if isinstance(plant, PlantClass):
        return plant
    if plant is None:
        plant = DEFAULT
    if isinstance(plant, str) and plant not in _REGISTRY and (plant.endswith(".py") or ".py:" in plant):
        return _from_file(plant)
    if not isinstance(plant, str) or plant not in _REGISTRY:
        raise ValueError(
            f"unknown plant class {plant!r}; known: {', '.join(sorted(_REGISTRY))} (or a file "
            "my_plant.py that registers one)"
        )
    return _REGISTRY[plant]


_LOADED_FILES: dict[str, tuple[str, ...]] = {}  #: resolved file -> names of the classes it registered


def _from_file(spec: str) -> PlantClass:
    """The class a user's file registers (``file.py`` or ``file.py:name``); the file runs once per process."""
    import runpy
    from pathlib import Path

    path, _, name = spec.partition(".py:")
    path = Path(path + ".py" if name else spec)
    if not path.is_file():
        raise ValueError(f"plant class file {path} does not exist")
    key = str(path.resolve())
    if key not in _LOADED_FILES:
        before = dict(_REGISTRY)
        try:
            runpy.run_path(key, run_name=f"ctxctrl_user_plant_{len(_LOADED_FILES)}")
        except Exception as exc:
            raise ValueError(f"plant class file {path} failed: {type(exc).__name__}: {exc}") from None
        _LOADED_FILES[key] = tuple(n for n in _REGISTRY if _REGISTRY[n] is not before.get(n))
    found = _LOADED_FILES[key]
    if name:
        if name not in found:
            raise ValueError(f"{path} registers {list(found) or 'no plant class'}, not {name!r}")
        return _REGISTRY[name]
    if len(found) != 1:
        raise ValueError(
            f"{path} registers {list(found) or 'no plant class'}: call ctxctrl.plants.register(...) "
            "for one class, or name it as file.py:name"
        )
    return _REGISTRY[found[0]]


def names() -> tuple[str, ...]:
    """Names of the registered classes, sorted."""
    return tuple(sorted(_REGISTRY))


def nominal_plant(n: int = 1, plant: str | PlantClass | None = None) -> PlantBatch:
    """``n`` copies of the nominal plant of a class (default the evaporator)."""
    return get(plant).nominal_plant(n)


def sample_plants(
    n: int,
    perturbation: float | None = None,
    seed: int | None = None,
    *,
    only=None,
    levels=None,
    plant: str | PlantClass | None = None,
) -> PlantBatch:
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


def sample_initial_conditions(
    n: int, seed: int | None = None, *, plant: str | PlantClass | None = None, **ranges
) -> InitialConditions:
    """Random consistent initial conditions of a class; see :meth:`PlantClass.sample_initial_conditions`."""
    return get(plant).sample_initial_conditions(n, seed, **ranges)


def _register_builtin() -> None:
    from .cstr import CSTR
    from .evaporator import EVAPORATOR

    for plant in (EVAPORATOR, CSTR):
        register(plant)
        _BUILTIN.add(plant.name)


_register_builtin()
