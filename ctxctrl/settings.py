"""Settings dataclasses from plain dicts (config files, checkpoints), with errors that name what is wrong."""
from __future__ import annotations

from dataclasses import fields

import numpy as np

__all__ = ["from_plain_dict", "check_int"]


def check_int(name: str, value, low: int = 1) -> int:
    """``value`` as an int if it is a whole number >= ``low`` (bools refused), else a ValueError naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        raise ValueError(f"{name} must be an integer >= {low}; got {value!r}")
    return int(value)


def from_plain_dict(cls, d, what: str):
    """``cls(**d)`` for a settings dataclass, refusing non-dicts, unknown keys and wrong arguments."""
    if not isinstance(d, dict):
        raise ValueError(f"{what} must be a table of settings; got {type(d).__name__}")
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(d) - known)
    if unknown:
        raise ValueError(f"unknown {what} setting(s) {unknown}; allowed: {sorted(known)}")
    try:
        return cls(**d)
    except TypeError as exc:
        raise ValueError(f"bad {what} settings: {exc}") from None
