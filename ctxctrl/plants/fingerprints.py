"""What a checkpoint or a result was made with: a short hash of a plant class's signals, constants table and
equations (:func:`fingerprint`, stored in checkpoints and evaluation folders), the parts in which a class now
differs from a stored one (:func:`fingerprint_changes`) and the warning that says so (:func:`warn_if_changed`).
"""

from __future__ import annotations

from .loading import get
from .plant_class import PlantClass

__all__ = ["fingerprint", "fingerprint_changes", "warn_if_changed"]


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
