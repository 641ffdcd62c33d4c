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
    """Make ``plant`` known by its name (:func:`get`, ``--plant``, checkpoints).

    Parameters
    ----------
    plant : PlantClass
        The class; its :attr:`PlantClass.name` is the key.
    replace : bool
        Replace a different class registered under the same name (a user re-running their file); without it
        that is refused.

    Returns
    -------
    PlantClass
        ``plant`` itself, so a module can write ``MINE = register(PlantClass(...))``.

    Raises
    ------
    TypeError
        If ``plant`` is not a :class:`PlantClass`.
    ValueError
        If another class of that name is registered and ``replace`` is false.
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
    """Look up a plant class by name, or load it from a user's file.

    Parameters
    ----------
    plant : str, PlantClass or None
        A registered name (:func:`names`), a class (returned as it is), None for :data:`DEFAULT`, or a user's
        file ``"my_plant.py"`` / ``"my_plant.py:name"``: the file is run once per process (it defines its
        class and calls :func:`register`) and the class it registered (or the one named) is returned, so the
        command line takes a user's class with ``--plant my_plant.py`` (see docs/plants.md).

    Returns
    -------
    PlantClass
        The class.

    Raises
    ------
    ValueError
        For an unknown name (the message lists the known ones), a missing or failing file, or a file that
        registers no class, several without a ``:name``, or not the one named.

    Examples
    --------
    >>> get("cstr").output.unit
    'mol/L'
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
    """Make ``n`` copies of the nominal plant of a class.

    Parameters
    ----------
    n : int
        Number of plants, >= 1.
    plant : str, PlantClass or None
        The class (:func:`get`); default :data:`DEFAULT`.

    Returns
    -------
    PlantBatch
        ``n`` rows of :attr:`PlantClass.nominal`.

    Raises
    ------
    ValueError
        If ``n`` is not an integer >= 1 or ``plant`` is unknown.

    Examples
    --------
    >>> nominal_plant(3, plant="cstr").theta.shape == (3, get("cstr").n_constants)
    True
    """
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
    """Draw ``n`` random members of a class: each constant ``nominal * (1 + U[-p, p])``, independently.

    Parameters
    ----------
    n : int
        Number of plants, >= 1.
    perturbation : float, optional
        One half-width ``p`` for every constant, a fraction in ``[0, MAX_PERTURBATION]`` (0.05 = ±5 %); ``0``
        gives the nominal plant. Default: the class's own levels (:attr:`PlantClass.perturbation_levels`).
    seed : int, optional
        Seed of a private generator: the same seed gives the same plants.
    only : sequence of str, optional
        Perturb only these constants (names of :attr:`PlantClass.constant_names`); the others stay nominal.
    levels : mapping of str to float, optional
        Per-constant half-widths (fractions) replacing the others for those constants.
    plant : str, PlantClass or None
        The class (:func:`get`); default :data:`DEFAULT`.

    Returns
    -------
    PlantBatch
        ``n`` plants; members the class does not admit (:attr:`PlantClass.admissible`) are redrawn.

    Raises
    ------
    ValueError
        For a level outside ``[0, MAX_PERTURBATION]``, an unknown constant name, ``only`` given as one string,
        or an unknown class.

    See Also
    --------
    PlantClass.sample_plants : The same draw as a method of the class.

    Examples
    --------
    >>> deviation = sample_plants(4, 0.0, seed=1, levels={"UA2": 0.2}).relative_deviation()
    >>> int(deviation.std(0).argmax()) == get("evaporator").constant_names.index("UA2")
    True
    """
    return get(plant).sample_plants(n, perturbation, seed, only=only, levels=levels)


def initial_conditions(n: int = 1, plant: str | PlantClass | None = None) -> InitialConditions:
    """Make the class's default start for ``n`` episodes: :attr:`PlantClass.x0` with the nominal input holding it.

    Parameters
    ----------
    n : int
        Number of episodes, >= 1.
    plant : str, PlantClass or None
        The class (:func:`get`); default :data:`DEFAULT`.

    Returns
    -------
    InitialConditions
        ``n`` copies of the class's initial state and of its holding input :attr:`PlantClass.u0`.

    Raises
    ------
    ValueError
        If ``n`` is not an integer >= 1 or ``plant`` is unknown.
    """
    return get(plant).initial_conditions(n)


def sample_initial_conditions(
    n: int, seed: int | None = None, *, plant: str | PlantClass | None = None, **ranges
) -> InitialConditions:
    """Draw random *consistent* initial conditions of a class: rest points of its nominal plant.

    Parameters
    ----------
    n : int
        Number of episodes, >= 1.
    seed : int, optional
        Seed of a private generator.
    plant : str, PlantClass or None
        The class (:func:`get`); default :data:`DEFAULT`.
    **ranges
        ``output_range=(low, high)`` (output unit; default :attr:`PlantClass.setpoint_range`) and, per free
        state of :attr:`PlantClass.free_states`, its ``(low, high)`` range (that state's unit).

    Returns
    -------
    InitialConditions
        States at rest with ``u_{-1}`` the nominal input that holds them, inside the inputs' range.

    Raises
    ------
    ValueError
        For a range that is not ``(low, high)`` with ``low <= high``, a name that is not a free state, or no
        rest point with its holding input inside the inputs' range in 100 draws.

    See Also
    --------
    PlantClass.sample_initial_conditions : The same draw as a method of the class.
    """
    return get(plant).sample_initial_conditions(n, seed, **ranges)


def _register_builtin() -> None:
    from .cstr import CSTR
    from .evaporator import EVAPORATOR

    for plant in (EVAPORATOR, CSTR):
        register(plant)
        _BUILTIN.add(plant.name)


_register_builtin()
