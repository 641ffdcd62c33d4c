"""Finding a plant class by name or file: :func:`get`, :func:`names`, :func:`source`, :func:`unregister`, and
where they load classes from that this process has not registered yet: a user's file (imported once per
process as a module of a stable name, :func:`module_name`, that worker processes and unpicklers find again),
the files of :data:`ENV_FILES`, and installed packages' entry points (:data:`ENTRY_POINT_GROUP`). A class that
another process can find so pickles by reference (its :func:`source`).
"""

from __future__ import annotations

import copyreg
import sys

from . import plant_class as _plant_class
from .plant_class import PlantClass
from .registry import _BUILTIN, _REGISTRY, _SOURCES, DEFAULT, register

__all__ = ["ENTRY_POINT_GROUP", "ENV_FILES", "get", "names", "source", "unregister", "module_name"]

ENTRY_POINT_GROUP = "ctxctrl.plants"  #: the entry-point group an installed package names its classes in
ENV_FILES = "CTXCTRL_PLANTS"  #: user files known to every ctxctrl process (os.pathsep-separated)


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


_plant_class.class_names = names  # plant_class (below the registry) lists the known classes in require's message


def _reduce(plant: PlantClass):
    """Pickle a class that another process can find by reference (:func:`source`: a built-in class, an
    installed package's, a user's file), so a worker process gets the very class its own registry holds (the
    file imported there, not unpickled function by function); any other class (unregistered, or registered
    from a module of the caller's) by value, as before."""
    if _REGISTRY.get(plant.name) is plant and (plant.name in _BUILTIN or plant.name in _SOURCES):
        return get, (source(plant),)
    return plant.__reduce_ex__(4)


copyreg.pickle(PlantClass, _reduce)
sys.meta_path.append(_UserFileFinder())
