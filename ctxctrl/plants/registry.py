"""The registry of plant classes: the classes known by name in this process (:func:`register`; the built-in
ones, registered on import, are never replaced), which of them ship (:func:`is_builtin`), where each one came
from (a user's file, an entry point: :mod:`ctxctrl.plants.loading` fills that in), and the class the edge reads
where a user names none (:data:`DEFAULT`).
"""

from __future__ import annotations

from .cstr import CSTR as _CSTR  # the built-in classes (registered below)
from .evaporator import EVAPORATOR as _EVAPORATOR
from .plant_class import PlantClass

__all__ = ["DEFAULT", "register", "is_builtin", "with_format_default"]

#: the paper's class: what the edge reads where a user names none (``--plant``'s default, ``get(None)``, a config,
#: a loop.toml, a scenario or an old checkpoint without a class); no function below the edge falls back to it
DEFAULT = "evaporator"
_REGISTRY: dict[str, PlantClass] = {}
_BUILTIN: set[str] = set()  #: the classes that ship (never unregistered, never replaced)
_SOURCES: dict[str, str] = {}  #: class name -> how another process loads it (a file spec or an entry point)


def register(plant: PlantClass, replace: bool = False) -> PlantClass:
    """Make ``plant`` known by its name (:func:`get`, ``--plant``, checkpoints).

    Parameters
    ----------
    plant : PlantClass
        The class; its :attr:`PlantClass.name` is the key.
    replace : bool
        Replace a different class registered under the same name (a user re-running their file); without it
        that is refused. A built-in class (``evaporator``, ``cstr``) is never replaced.

    Returns
    -------
    PlantClass
        ``plant`` itself, so a module can write ``MINE = register(PlantClass(...))``.

    Raises
    ------
    TypeError
        If ``plant`` is not a :class:`PlantClass`.
    ValueError
        If another class of that name is registered and ``replace`` is false, or the name is a built-in
        class's.
    """
    if not isinstance(plant, PlantClass):
        raise TypeError(f"register takes a PlantClass; got {type(plant).__name__}")
    known = _REGISTRY.get(plant.name)
    if known is not None and known is not plant and plant.name in _BUILTIN:
        raise ValueError(
            f"{plant.name!r} is a built-in plant class and cannot be replaced (not even with replace=True): "
            "give your class another name"
        )
    if known is not None and known is not plant and not replace:
        raise ValueError(
            f"a plant class named {plant.name!r} is already registered; pick another name or pass replace=True"
        )
    _REGISTRY[plant.name] = plant
    return plant


def with_format_default(settings):
    """A settings dict read from a file (a checkpoint's model or training config) with its ``plant``, the files'
    default class :data:`DEFAULT` where it names none: every file written before the field existed was for that
    class. Anything else is returned as it is (its reader names what is wrong with it)."""
    return {"plant": DEFAULT, **settings} if isinstance(settings, dict) else settings


def is_builtin(plant: str | PlantClass) -> bool:
    """Whether the class (a name or the class) is one that ships with ctxctrl."""
    name = plant.name if isinstance(plant, PlantClass) else plant
    return name in _BUILTIN and (not isinstance(plant, PlantClass) or _REGISTRY.get(name) is plant)


def _register_builtin() -> None:
    for plant in (_EVAPORATOR, _CSTR):
        register(plant)
        _BUILTIN.add(plant.name)


_register_builtin()
