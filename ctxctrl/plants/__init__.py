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

import copyreg
import sys

from .base import (
    MAX_PERTURBATION,
    Constant,
    ControllerDefaults,
    InitialConditions,
    Noise,
    PlantBatch,
    PlantClass,
    Signal,
    require,
    rk4,
)
from . import base as _base
from .cstr import CSTR as _CSTR  # the built-in classes (registered below)
from .evaporator import EVAPORATOR as _EVAPORATOR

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

#: the paper's class: what the edge reads where a user names none (``--plant``'s default, ``get(None)``, a config,
#: a loop.toml, a scenario or an old checkpoint without a class); no function below the edge falls back to it
DEFAULT = "evaporator"
ENTRY_POINT_GROUP = "ctxctrl.plants"  #: the entry-point group an installed package names its classes in
ENV_FILES = "CTXCTRL_PLANTS"  #: user files known to every ctxctrl process (os.pathsep-separated)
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


def unregister(name: str) -> None:
    """Forget the class called ``name`` (a user's, e.g. at the end of a test) and the file it came from (a
    later :func:`get` of the file imports it again); the built-in classes stay."""
    if name in _BUILTIN:
        raise ValueError(f"{name!r} is a built-in plant class and cannot be unregistered")
    if name not in _REGISTRY:
        raise ValueError(f"no plant class named {name!r} is registered; known: {', '.join(sorted(_REGISTRY))}")
    del _REGISTRY[name]
    _SOURCES.pop(name, None)
    for file, found in list(_LOADED_FILES.items()):
        if name in found:
            del _LOADED_FILES[file]
            sys.modules.pop(module_name(file), None)


def with_format_default(settings):
    """A settings dict read from a file (a checkpoint's model or training config) with its ``plant``, the files'
    default class :data:`DEFAULT` where it names none: every file written before the field existed was for that
    class. Anything else is returned as it is (its reader names what is wrong with it)."""
    return {"plant": DEFAULT, **settings} if isinstance(settings, dict) else settings


def get(plant: str | PlantClass | None) -> PlantClass:
    """Look up a plant class by name, or load it from a user's file.

    Parameters
    ----------
    plant : str, PlantClass or None
        Required: a registered name (:func:`names`), a class (returned as it is), None for :data:`DEFAULT` (written
        out by the edge that reads a user's omitted choice: a page or a file naming no class), the name of
        an installed package's class (entry-point group :data:`ENTRY_POINT_GROUP`), or a user's file
        ``"my_plant.py"`` / ``"my_plant.py:name"``: the file is imported once per process as a module of a
        stable name (:func:`module_name`; worker processes and pickling find it again) and the class it
        registered (or the one named) is returned, so the command line takes a user's class with
        ``--plant my_plant.py`` (see docs/plants.md). The files listed in the environment variable
        :data:`ENV_FILES` are known by name too.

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
    if isinstance(plant, str) and plant not in _REGISTRY:
        _discover()
    if not isinstance(plant, str) or plant not in _REGISTRY:
        raise ValueError(
            f"unknown plant class {str(plant)[:100]!r}; known: {', '.join(names())} (a class of your own: pass "
            f"its file, --plant my_plant.py, or list the file in {ENV_FILES}; an installed package's: its "
            f"entry point in the group {ENTRY_POINT_GROUP!r})"
        )
    return _REGISTRY[plant]


def is_builtin(plant: str | PlantClass) -> bool:
    """Whether the class (a name or the class) is one that ships with ctxctrl."""
    name = plant.name if isinstance(plant, PlantClass) else plant
    return name in _BUILTIN and (not isinstance(plant, PlantClass) or _REGISTRY.get(name) is plant)


def source(plant: str | PlantClass) -> str:
    """How a process that has not loaded the class finds it: its name for a built-in class or an installed
    package's (:data:`ENTRY_POINT_GROUP`), ``"<resolved file>.py:<name>"`` for a user's file.

    Examples
    --------
    >>> source("cstr")
    'cstr'
    """
    cls = get(plant)
    return _SOURCES.get(cls.name, cls.name)


_LOADED_FILES: dict[str, tuple[str, ...]] = {}  #: resolved file -> names of the classes it registered
_MODULE_PREFIX = "ctxctrl_user_plant_"


def module_name(path) -> str:
    """The stable module name of a user's class file: derived from its resolved path, so every process
    (a worker, an unpickler, ``torch.compile``'s guards) names the same file the same way."""
    import hashlib
    import re
    from pathlib import Path

    real = Path(path).resolve()
    stem = re.sub(r"\W", "_", real.stem)[:40]
    return f"{_MODULE_PREFIX}{stem}_{hashlib.sha256(str(real).encode()).hexdigest()[:12]}"


def _import_file(path) -> None:
    """Import the user's file ``path`` as the module :func:`module_name` (in ``sys.modules``, so that its
    functions pickle by reference and a worker re-imports them), and name it in :data:`ENV_FILES` so that
    child processes find it too."""
    import importlib.util
    import os
    import sys

    name = module_name(path)
    if name in sys.modules:
        return
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[name]
        raise
    files = [f for f in os.environ.get(ENV_FILES, "").split(os.pathsep) if f]
    if str(path) not in files:
        os.environ[ENV_FILES] = os.pathsep.join(files + [str(path)])


class _UserFileFinder:
    """Finds the module of a user's class file by its stable name (an unpickler in a worker process asking
    for a function of ``ctxctrl_user_plant_<stem>_<hash>``): the files named in :data:`ENV_FILES`."""

    @staticmethod
    def find_spec(fullname, path=None, target=None):
        import importlib.util
        import os

        if not fullname.startswith(_MODULE_PREFIX):
            return None
        for entry in os.environ.get(ENV_FILES, "").split(os.pathsep):
            f = entry.partition(".py:")[0] + ".py" if ".py:" in entry else entry
            if f.endswith(".py") and os.path.isfile(f) and module_name(f) == fullname:
                return importlib.util.spec_from_file_location(fullname, os.path.realpath(f))
        return None


def _from_file(spec: str) -> PlantClass:
    """The class a user's file registers (``file.py`` or ``file.py:name``); the file is imported once per
    process (:func:`_import_file`)."""
    from pathlib import Path

    path, _, name = spec.partition(".py:")
    path = Path(path + ".py" if name else spec)
    if not path.is_file():
        raise ValueError(f"plant class file {path} does not exist")
    key = str(path.resolve())
    if key not in _LOADED_FILES:
        before = dict(_REGISTRY)
        try:
            _import_file(key)
        except Exception as exc:
            raise ValueError(f"plant class file {path} failed: {type(exc).__name__}: {exc}") from None
        _LOADED_FILES[key] = found = tuple(n for n in _REGISTRY if _REGISTRY[n] is not before.get(n))
        for n in found:
            _SOURCES[n] = f"{key}:{n}"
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


_DISCOVERED: set[str] = set()  #: entry points and files of ENV_FILES already loaded in this process
_ENTRY_POINTS_READ: list = []  #: not empty once the entry points have been read


def _discover() -> None:
    """Load what this process has not yet: the files of :data:`ENV_FILES` (a failing one is an error naming
    the variable) and, once per process, the classes installed packages name in :data:`ENTRY_POINT_GROUP` (a
    failing one is a warning: another package's bug does not stop ctxctrl)."""
    import os
    import warnings
    from importlib.metadata import entry_points

    for f in os.environ.get(ENV_FILES, "").split(os.pathsep):
        if f and f not in _DISCOVERED:
            try:
                _from_file(f)
            except ValueError as exc:
                raise ValueError(f"{ENV_FILES}: {exc}") from None
            _DISCOVERED.add(f)
    if _ENTRY_POINTS_READ:
        return
    _ENTRY_POINTS_READ.append(True)  # the installed packages are scanned once per process (50 ms each time)
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        key = f"entry point {ep.name} = {ep.value}"
        if key in _DISCOVERED:
            continue
        _DISCOVERED.add(key)
        before = dict(_REGISTRY)
        try:
            loaded = ep.load()
            if isinstance(loaded, PlantClass):
                register(loaded)
        except Exception as exc:
            warnings.warn(f"plant class entry point {ep.name!r} ({ep.value}) failed: {type(exc).__name__}: {exc}")
            continue
        for n in _REGISTRY:
            if _REGISTRY[n] is not before.get(n):
                _SOURCES.setdefault(n, n)  # a name the entry points find again


def names() -> tuple[str, ...]:
    """Names of the known classes, sorted: the registered ones, the installed packages' and those of the
    files named in :data:`ENV_FILES`."""
    _discover()
    return tuple(sorted(_REGISTRY))


_base.class_names = names  # base (below this registry) lists the known classes in require's message with it


def _digest(value) -> str:
    import hashlib

    return hashlib.sha256(repr(value).encode()).hexdigest()[:16]


def _code_text(fn) -> str:
    """What a function of a class computes: its source (dedented), else its bytecode and constants; plus the
    numbers it reads from its module (a constant such as ``R = 8.314`` beside the equations)."""
    import inspect
    import textwrap

    if fn is None:
        return "none"
    code = getattr(fn, "__code__", None)
    try:
        text = textwrap.dedent(inspect.getsource(fn))
    except (OSError, TypeError):
        text = repr((code.co_code, code.co_consts, code.co_names)) if code is not None else type(fn).__qualname__
    module_globals = getattr(fn, "__globals__", {})
    numbers = {
        n: module_globals[n]
        for n in (code.co_names if code is not None else ())
        if isinstance(module_globals.get(n), (int, float, complex)) and not isinstance(module_globals.get(n), bool)
    }
    return text + repr(sorted(numbers.items()))


def fingerprint(plant: str | PlantClass) -> dict:
    """What a checkpoint or a result was made with: a short hash of the class's signals (names, units,
    ranges, the output, the sample time), of its constants table (names, nominal values, units, perturbation
    levels) and of its equations (the source of ``derivatives``, ``operating_point`` and ``admissible``).

    Examples
    --------
    >>> sorted(fingerprint("cstr"))
    ['constants', 'equations', 'signals']
    >>> fingerprint("cstr") == fingerprint(get("cstr"))
    True
    """
    cls = get(plant)
    signal = lambda s: (s.name, s.unit, float(s.low), float(s.high))  # noqa: E731
    return {
        "signals": _digest(
            (tuple(map(signal, cls.states)), tuple(map(signal, cls.inputs)), cls.output.name, float(cls.ts))
        ),
        "constants": _digest(
            tuple((k.name, float(k.nominal), k.unit) for k in cls.constants)
            + tuple(float(v) for v in cls.perturbation_levels)
        ),
        "equations": _digest(
            tuple(_code_text(getattr(cls, f, None)) for f in ("derivatives", "_operating_point", "admissible"))
            + (float(cls.equation_time_unit_s),)
        ),
    }


def fingerprint_changes(plant: str | PlantClass, stored) -> list[str]:
    """The parts of :func:`fingerprint` (``"signals"``, ``"constants"``, ``"equations"``) in which the class
    differs from a ``stored`` fingerprint; [] when it matches or when nothing was stored (files written before
    fingerprints: they cannot tell)."""
    if not isinstance(stored, dict) or not stored:
        return []
    now = fingerprint(plant)
    return [part for part in now if part in stored and stored[part] != now[part]]


def warn_if_changed(plant: str | PlantClass, stored, what: str) -> list[str]:
    """Warn (:class:`UserWarning`) naming the class, ``what`` (e.g. a checkpoint's path) and the parts that
    differ, when the class is no longer the one ``stored`` describes; returns those parts."""
    import warnings

    changed = fingerprint_changes(plant, stored)
    if changed:
        warnings.warn(
            f"{what} was made with another version of the plant class {get(plant).name!r}: its "
            f"{', '.join(changed)} changed since (fingerprint {stored}); its results may no longer hold",
            stacklevel=2,
        )
    return changed


def _reduce(plant: PlantClass):
    """Pickle a class that another process can find by reference (:func:`source`: a built-in class, an
    installed package's, a user's file), so a worker process gets the very class its own registry holds (the
    file imported there, not unpickled function by function); any other class (unregistered, or registered
    from a module of the caller's) by value, as before."""
    if _REGISTRY.get(plant.name) is plant and (plant.name in _BUILTIN or plant.name in _SOURCES):
        return get, (source(plant),)
    return plant.__reduce_ex__(4)


def nominal_plant(n: int = 1, *, plant: str | PlantClass) -> PlantBatch:
    """Make ``n`` copies of the nominal plant of a class.

    Parameters
    ----------
    n : int
        Number of plants, >= 1.
    plant : str or PlantClass
        The class, required (keyword): an object or a name or file for :func:`get` (this function is the public
        API, a user's edge; there is no default class).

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
    return get(plant).nominal_plant(n)  # the public API: a user's name or file resolved here


def sample_plants(
    n: int,
    perturbation: float | None = None,
    seed: int | None = None,
    *,
    only=None,
    levels=None,
    plant: str | PlantClass,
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
    plant : str or PlantClass
        The class, required (keyword): an object or a name or file for :func:`get` (this function is the public
        API, a user's edge; there is no default class).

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
    >>> deviation = sample_plants(4, 0.0, seed=1, levels={"UA2": 0.2}, plant="evaporator").relative_deviation()
    >>> int(deviation.std(0).argmax()) == get("evaporator").constant_names.index("UA2")
    True
    """
    return get(plant).sample_plants(
        n, perturbation, seed, only=only, levels=levels
    )  # the public API: a user's name or file resolved here


def initial_conditions(n: int = 1, *, plant: str | PlantClass) -> InitialConditions:
    """Make the class's default start for ``n`` episodes: :attr:`PlantClass.x0` with the nominal input holding it.

    Parameters
    ----------
    n : int
        Number of episodes, >= 1.
    plant : str or PlantClass
        The class, required (keyword): an object or a name or file for :func:`get` (this function is the public
        API, a user's edge; there is no default class).

    Returns
    -------
    InitialConditions
        ``n`` copies of the class's initial state and of its holding input :attr:`PlantClass.u0`.

    Raises
    ------
    ValueError
        If ``n`` is not an integer >= 1 or ``plant`` is unknown.
    """
    return get(plant).initial_conditions(n)  # the public API: a user's name or file resolved here


def sample_initial_conditions(
    n: int, seed: int | None = None, *, plant: str | PlantClass, **ranges
) -> InitialConditions:
    """Draw random *consistent* initial conditions of a class: rest points of its nominal plant.

    Parameters
    ----------
    n : int
        Number of episodes, >= 1.
    seed : int, optional
        Seed of a private generator.
    plant : str or PlantClass
        The class, required (keyword): an object or a name or file for :func:`get` (this function is the public
        API, a user's edge; there is no default class).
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
    return get(plant).sample_initial_conditions(
        n, seed, **ranges
    )  # the public API: a user's name or file resolved here


def _register_builtin() -> None:
    for plant in (_EVAPORATOR, _CSTR):
        register(plant)
        _BUILTIN.add(plant.name)


_register_builtin()
copyreg.pickle(PlantClass, _reduce)
sys.meta_path.append(_UserFileFinder())
