"""Settings dataclasses from plain dicts (config files, checkpoints), with errors that name what is wrong.

One place for the ranges of the settings: :func:`check_int` and :func:`check_number` (each call site names
its bounds, the size bounds from :data:`MAX_SIZE`) and :func:`check_model_settings`, used by the training
config parser and by the checkpoint loader before anything is allocated.
"""
from __future__ import annotations

import math
from dataclasses import fields

import numpy as np

__all__ = ["from_plain_dict", "check_int", "check_number", "MAX_SIZE", "MAX_MODEL_PARAMETERS", "MAX_NOISE_VAR",
           "check_model_settings"]

#: Upper bounds of the size settings, one table for the config parser (files, ``--set``, the CLI flags) and
#: the checkpoint loader, checked before anything is allocated.
MAX_SIZE = {
    "batch_size": 16_384,        # episodes per iteration and rank
    "val_size": 16_384,          # validation episodes
    "episode_length": 10_000,    # samples of 1 s
    "substeps": 100,             # RK4 sub-steps per sample
    "threads": 1024,
    "model.n_layer": 64,
    "model.n_head": 64,
    "model.n_embd": 4096,
    "model.d_mlp": 16_384,
    "model.n_ctx": 10_000,       # attention window [samples]
    "horizon": 100,              # NMPC prediction horizon [samples]; one IPOPT variable block per sample
}
MAX_MODEL_PARAMETERS = 50_000_000  #: a model config beyond this many weights (roughly) is refused
MAX_NOISE_VAR = 100.0  #: largest noise variance [%², kPa²] a setting may ask for (1000 x the paper's test 0.1)


def check_int(name: str, value, low: int = 1, high: int | None = None) -> int:
    """``value`` as an int if it is a whole number in ``[low, high]`` (bools refused; ``high`` None: no upper
    bound), else a ValueError naming ``name``.

    A call site gives its bound as ``high`` (``MAX_SIZE["batch_size"]``, ...).
    """
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low \
            or (high is not None and value > high):
        allowed = f">= {low}" if high is None else f"in [{low}, {high}]"
        raise ValueError(f"{name} must be an integer {allowed}; got {value!r}")
    return int(value)


def check_number(name: str, value, low: float | None = None, high: float | None = None,
                 low_open: bool = False, high_open: bool = False) -> float:
    """``value`` as a float if it is a finite real number (bools and complex refused) within the bounds
    (``low_open`` / ``high_open``: the bound itself is excluded)."""
    real = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))
    ok = real and math.isfinite(value) and (low is None or (value > low if low_open else value >= low)) \
        and (high is None or (value < high if high_open else value <= high))
    if not ok:
        parts = []
        if low is not None:
            parts.append(("> " if low_open else ">= ") + str(low))
        if high is not None:
            parts.append(("< " if high_open else "<= ") + str(high))
        bounds = " " + " and ".join(parts) if parts else ""
        raise ValueError(f"{name} must be a finite number{bounds}; got {value!r}")
    return float(value)


def check_model_settings(d, what: str = "model") -> None:
    """A model config dict checked before a model is built: the checks of
    :class:`~ctxctrl.model.ControllerConfig` (known settings, sizes within :data:`MAX_SIZE`, ``n_embd`` a
    multiple of ``n_head``), a finite ``e_scale`` > 0 and at most :data:`MAX_MODEL_PARAMETERS` weights
    (roughly); ValueError naming the setting otherwise."""
    from .model import ControllerConfig  # here: model.py imports this module

    if not isinstance(d, dict):
        raise ValueError(f"{what} must be a table of model settings; got {type(d).__name__}")
    if "e_scale" in d:  # ControllerConfig checks > 0 only, and fails on a non-number
        check_number("model.e_scale [%]", d["e_scale"], 0.0, low_open=True)
    config = from_plain_dict(ControllerConfig, d, "model")  # builds no model: a dataclass of settings
    n_layer, n_embd, d_mlp = config.n_layer, config.n_embd, config.d_mlp
    weights = n_layer * (4 * n_embd * n_embd + 2 * n_embd * d_mlp)
    if weights > MAX_MODEL_PARAMETERS:
        raise ValueError(f"{what}: n_layer={n_layer}, n_embd={n_embd}, d_mlp={d_mlp} make about {weights:.3g} "
                         f"weights; at most {MAX_MODEL_PARAMETERS:.3g} are allowed")


def from_plain_dict(cls, d, what: str):
    """``cls(**d)`` for a settings dataclass, refusing non-dicts, unknown keys and wrong arguments."""
    if not isinstance(d, dict):
        raise ValueError(f"{what} settings must be a table (key = value); got {type(d).__name__}")
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(d) - known)
    if unknown:
        raise ValueError(f"unknown {what} setting(s) {unknown}; allowed: {sorted(known)}")
    try:
        return cls(**d)
    except TypeError as exc:
        raise ValueError(f"bad {what} settings: {exc}") from None
