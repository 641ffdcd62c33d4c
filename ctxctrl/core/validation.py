"""Settings dataclasses from plain dicts (config files, checkpoints), with errors that name what is wrong.

One place for the ranges of the settings: :func:`check_int` and :func:`check_number` (each call site names
its bounds, the size bounds from :data:`MAX_SIZE`; a model config is checked by
:meth:`ctxctrl.model.transformer.ControllerConfig.from_checked_dict`, before anything is allocated). :data:`MAX_SIZE`
is also the one
table of what ctxctrl reads and allocates at most (files, log lines, JSON nesting, checkpoints, rollouts);
:func:`check_rollout_memory` holds a model's rollout against :data:`MAX_MEMORY_BYTES`.
"""

from __future__ import annotations

import math
import reprlib
from dataclasses import MISSING, fields

import numpy as np

__all__ = [
    "from_plain_dict",
    "check_int",
    "check_number",
    "check_seed",
    "check_depth",
    "shown",
    "random_generator",
    "MAX_SEED",
    "MAX_SIZE",
    "MAX_MODEL_PARAMETERS",
    "MAX_NOISE_VAR",
    "MAX_MEMORY_BYTES",
    "rollout_memory_bytes",
    "check_rollout_memory",
]

#: Upper bounds of the size settings, one table for the config parser (files, ``--set``, the CLI flags) and
#: the checkpoint loader, checked before anything is allocated.
MAX_SIZE = {
    "batch_size": 16_384,  # episodes per iteration and rank
    "val_size": 16_384,  # validation episodes
    "episode_length": 10_000,  # samples of 1 s
    "substeps": 100,  # RK4 sub-steps per sample
    "threads": 1024,
    "workers": 256,  # worker processes of an evaluation (`evaluate --workers`)
    "model.n_layer": 64,
    "model.n_head": 64,
    "model.n_embd": 4096,
    "model.d_mlp": 16_384,
    "model.n_ctx": 10_000,  # attention window [samples]
    "horizon": 100,  # NMPC prediction horizon [samples]; one IPOPT variable block per sample
    # what is read: a file, a line or a checkpoint beyond these is refused before it is read
    "file_bytes": 16 * 2**20,  # a JSON file of a run or evaluation folder (run.json, index.json, the lock)
    "config_bytes": 2**20,  # a user's TOML or JSON config (train --config, serve --config) or scenario file
    "log_bytes": 2**30,  # a training log (log.jsonl); 50 000 iterations take about 15 MB
    "log_line_bytes": 2**20,  # one line of a log; longer lines are skipped as not the trainer's
    "json_depth": 64,  # nesting of a JSON value (the trainer writes 4 levels)
    "json_int_digits": 30,  # digits of an integer in JSON (an iteration, a seed)
    "checkpoint_tensors": 20_000,  # tensors in a checkpoint file (a 64-layer training checkpoint holds ~4 200)
    "checkpoint_bytes": 16 * 50_000_000 + 64 * 2**20,  # uncompressed bytes: weights, best weights and two
    # AdamW moments of the largest model (MAX_MODEL_PARAMETERS float32 weights), plus 64 MiB of metadata
    # what is simulated: plants x samples of one evaluation section and controller
    "evaluate.plant_samples": 5_000_000,
    "reference_samples": 16_384 * 10_000,  # n x length of one set of references (the largest training batch)
}
MAX_SEED = 2**32 - 1  #: largest seed a setting or flag takes (torch, numpy and every derived seed accept it)
MAX_MODEL_PARAMETERS = 50_000_000  #: a model config beyond this many weights (roughly) is refused
#: Memory one rollout may ask for [bytes]: a controller's KV cache and attention over its batch (deployed),
#: or the activations a training iteration keeps for back-propagation (batch x episode length); refused
#: beyond it before anything is allocated, the settings that make it named.
MAX_MEMORY_BYTES = 8 * 2**30
MAX_NOISE_VAR = 100.0  #: largest noise variance (state or output unit²) a training setting may ask for


_SHOWN = reprlib.Repr()
_SHOWN.maxlevel, _SHOWN.maxlist, _SHOWN.maxdict, _SHOWN.maxstring, _SHOWN.maxother = 3, 6, 6, 60, 60


def shown(value) -> str:
    """``repr(value)`` for a message, bounded in length and depth (a list nested 100 000 deep or a string of
    a million characters is shown by its start, never a RecursionError)."""
    return _SHOWN.repr(value)


def check_depth(value, what: str, max_depth: int | None = None):
    """``value`` (parsed JSON or TOML, a checkpoint's plain metadata: dicts, lists, scalars) if it nests at most
    ``max_depth`` levels (default ``MAX_SIZE["json_depth"]``), else a ValueError naming ``what``; a walk with its
    own stack, so a value nested 100 000 deep (from dotted TOML keys, say) is measured without a RecursionError."""
    max_depth = MAX_SIZE["json_depth"] if max_depth is None else max_depth
    stack = [(value, 1)]
    while stack:
        item, depth = stack.pop()
        if isinstance(item, (dict, list, tuple)):
            if depth > max_depth:
                raise ValueError(
                    f"{what} nests deeper than {max_depth} levels (tables or lists); at most {max_depth} are read"
                )
            stack.extend((v, depth + 1) for v in (item.values() if isinstance(item, dict) else item))
    return value


def check_int(name: str, value, low: int = 1, high: int | None = None) -> int:
    """``value`` as an int if it is a whole number in ``[low, high]`` (bools refused; ``high`` None: no upper
    bound), else a ValueError naming ``name``.

    A call site gives its bound as ``high`` (``MAX_SIZE["batch_size"]``, ...).
    """
    if (
        isinstance(value, bool)
        or not isinstance(value, (int, np.integer))
        or value < low
        or (high is not None and value > high)
    ):
        allowed = f">= {low}" if high is None else f"in [{low}, {high}]"
        raise ValueError(f"{name} must be an integer {allowed}; got {shown(value)}")
    return int(value)


def check_number(
    name: str,
    value,
    low: float | None = None,
    high: float | None = None,
    low_open: bool = False,
    high_open: bool = False,
) -> float:
    """``value`` as a float if it is a finite real number (bools and complex refused) within the bounds
    (``low_open`` / ``high_open``: the bound itself is excluded)."""
    real = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))
    ok = (
        real
        and math.isfinite(value)
        and (low is None or (value > low if low_open else value >= low))
        and (high is None or (value < high if high_open else value <= high))
    )
    if not ok:
        parts = []
        if low is not None:
            parts.append(("> " if low_open else ">= ") + str(low))
        if high is not None:
            parts.append(("< " if high_open else "<= ") + str(high))
        bounds = " " + " and ".join(parts) if parts else ""
        raise ValueError(f"{name} must be a finite number{bounds}; got {shown(value)}")
    return float(value)


def check_seed(name: str, value) -> int:
    """``value`` as an int if it is a whole number in ``[0, MAX_SEED]`` (bools refused), else a ValueError
    naming ``name`` (a flag such as ``--seed``, a setting such as ``val_seed``) and the range: the one check
    of a seed, before numpy (``expected non-negative integer``) or torch (``Overflow when unpacking long
    long``) sees it."""
    return check_int(name, value, 0, MAX_SEED)


def random_generator(seed, name: str = "seed") -> np.random.Generator:
    """``np.random.default_rng(seed)`` with an integer ``seed`` checked by :func:`check_seed` first (None, a
    ``SeedSequence`` or a ``Generator`` go to numpy as they are): the library's way from a seed to numbers."""
    if isinstance(seed, (bool, int, float, np.integer, np.floating, str)):
        seed = check_seed(name, seed)
    return np.random.default_rng(seed)


def rollout_memory_bytes(config, batch: int, length: int | None = None, training: bool = False) -> int:
    """Bytes a rollout of ``batch`` episodes of the model ``config`` (a
    :class:`~ctxctrl.model.transformer.ControllerConfig`) asks for, roughly (float32).

    Without gradients (``training`` False): the KV cache, ``2 x n_layer x n_embd`` per slot, plus one row
    of attention scores per head and layer; a deployed controller has ``n_ctx`` slots (``length`` None),
    a validation rollout one per sample of its ``length``-sample episodes. Training keeps, for
    back-propagation, every sample's activations (residual stream, attention and MLP hidden units) and
    attention weights over the window ``min(length, n_ctx)``.
    """
    c = config
    window = c.n_ctx if length is None else min(int(length), c.n_ctx)
    if not training:
        slots = c.n_ctx if length is None else max(int(length), c.n_ctx)
        per_episode = 2 * c.n_layer * c.n_embd * slots + c.n_layer * c.n_head * c.n_ctx
        return 4 * int(batch) * per_episode
    per_sample = c.n_layer * (2 * c.n_embd + 12 * c.n_embd + 2 * c.d_mlp + 2 * c.n_head * window)
    return 4 * int(batch) * int(length) * per_sample


def check_rollout_memory(
    config, batch: int, length: int | None = None, training: bool = False, what: str = "rollout"
) -> None:
    """ValueError naming the settings when :func:`rollout_memory_bytes` exceeds :data:`MAX_MEMORY_BYTES`."""
    need = rollout_memory_bytes(config, batch, length, training)
    if need > MAX_MEMORY_BYTES:
        c = config
        sizes = f"n_layer={c.n_layer} x n_head={c.n_head} x n_embd={c.n_embd} x n_ctx={c.n_ctx} x batch={batch}" + (
            f" x episode_length={length}" if training else ""
        )
        raise ValueError(
            f"{what}: {sizes} would need about {need / 2**30:.3g} GiB; at most "
            f"{MAX_MEMORY_BYTES / 2**30:g} GiB (MAX_MEMORY_BYTES) are allowed; use fewer episodes"
            + (", shorter episodes" if training else "")
            + " or a smaller model"
        )


#: What a settings field of each annotated kind takes, in a user's words (:func:`from_plain_dict`).
_KIND_WORDS = {"tuple": "a list", "list": "a list", "bool": "true or false", "int": "an integer", "float": "a number"}


def _kind(annotation) -> str | None:
    """The first kind of :data:`_KIND_WORDS` a field's annotation names (``"tuple | None"`` -> ``"tuple"``)."""
    text = str(annotation)
    return next((k for k in _KIND_WORDS if k in text.replace("|", " ").split()), None)


def _setting(what: str, name: str) -> str:
    """How a user spells a setting: ``model.u_nominal``, ``stages[1].tolerance``; a top-level training setting
    (``what`` "training") by its name alone, as ``--set`` and a config file take it."""
    return name if what == "training" else f"{what}.{name}"


def from_plain_dict(cls, d, what: str):
    """``cls(**d)`` for a settings dataclass, refusing non-dicts, unknown keys and wrong arguments.

    A value of the wrong kind for its field (a number where the field takes a list, ``[model] u_nominal = 5``;
    a table where it takes a number or a list) is refused naming the setting, its value and what it takes,
    before the dataclass sees it; an error the dataclass raises without naming a setting (a string where
    numbers go) is traced to the setting whose value alone raises it.
    """
    if not isinstance(d, dict):
        raise ValueError(f"{what} settings must be a table (key = value); got {type(d).__name__}")
    check_depth(d, f"{what} settings")  # a checkpoint's config nested 20 000 deep: refused before any repr
    known = {f.name: f for f in fields(cls)}
    unknown = sorted(set(d) - set(known))
    if unknown:
        raise ValueError(f"unknown {what} setting(s) {unknown}; allowed: {sorted(known)}")
    missing = [name for name in _required(cls) if name not in d]
    if missing:
        raise ValueError(f"{what} settings must give {', '.join(_setting(what, n) for n in missing)} (no default)")
    for name, value in d.items():  # a per-input tuple given one number: the dataclass would iterate it
        if _kind(known[name].type) == "tuple" and isinstance(value, (int, float, dict)):
            raise ValueError(
                f"{_setting(what, name)} must be a list (one entry each, e.g. [1.0, 2.0]); got {shown(value)} "
                f"({type(value).__name__})"
            )
    try:
        return cls(**d)
    except (TypeError, ValueError) as exc:
        if isinstance(exc, ValueError) and any(name in str(exc) for name in known):
            raise  # the dataclass's own message, naming the setting
        raise ValueError(_culprit(cls, d, what, exc)) from None


def _required(cls) -> list[str]:
    """The fields of a settings dataclass without a default (a config's plant class)."""
    return [f.name for f in fields(cls) if f.default is MISSING and f.default_factory is MISSING]


def _culprit(cls, d: dict, what: str, exc: Exception) -> str:
    """The message for ``exc`` raised by ``cls(**d)`` without naming a setting: the first setting whose value
    alone (the others at their defaults, the required ones as given) raises too, named with its value and kind."""
    given = {name: d[name] for name in _required(cls) if name in d}
    for name, value in d.items():
        try:
            cls(**{**given, name: value})
        except (TypeError, ValueError):
            kind = _kind(next(f.type for f in fields(cls) if f.name == name))
            takes = f" must be {_KIND_WORDS[kind]}" if kind else " is refused"
            return f"{_setting(what, name)}{takes}; got {shown(value)} ({exc})"
    return f"bad {what} settings: {exc}"
