"""``ctxctrl serve --config loop.toml``: a controller of ctxctrl against a real OPC UA server (asyncua).

Once a sample (``[loop] period_s`` wall seconds, by default the plant class's ``ts``) the loop reads the
measured output (PV), the set-point (SP), the mode and the inputs (MVs) in one read request, steps the
controller (any of :func:`ctxctrl.controllers.registry.make_controller`'s, behind the one ``reset`` / ``step``
interface) and writes the MVs with the status and heartbeat tags in **one** write request, each value as a
``ua.Variant`` of the node's own data type (checked at connect) and without timestamps.

**Every MV value written passes** :class:`MVGuard` (the only source of the MV values :meth:`ServeLoop._write`
sends): finite, representable in the node's type, inside the configured (or the class's) input range and,
measured on the value the node will hold scaled back to engineering units, within ``rate_per_s`` times the
wall-clock seconds since the previous write (at most one period) of the MV as read, whatever the controller,
the scaling or the server returned. ``docs/serve.md`` has the whole contract.

Safety rules, in the order they are checked every sample:

- a *bad mode tag* (bad quality, not a boolean or finite number): nothing but status and heartbeat written;
- *manual* (mode tag false / 0): nothing but status and heartbeat is written; the controller is reset
  from the operator's MVs at every manual sample, so the return to *auto* is bumpless;
- a *bad MV* (bad quality, not a finite number): held (nothing written: no position to move from
  bumplessly) until it reads finite again, then a bumpless restart from it;
- an MV *outside its range* (``[limits] low/high``, default the class's): brought to the nearest bound in
  one write (the range wins over the rate: the least move that makes it legal), status ``restore: ...``;
  the controllers restart bumpless from it at the next sample. No reconnect;
- a *bad* PV (stale: its source timestamp has not moved for ``stale_after_s``; not a finite number; outside
  the class output's physical range; bad quality) or SP: the MVs are held (not written); after
  ``fallback_after`` such samples in a row the loop enters *fallback* (``fallback = "hold"``: holds until the
  operator switches to manual and back; ``"pid"``: the class's nominal-tuned PID, reset bumpless from the
  MVs, drives the inputs whenever the PV is good). A controller that raises or returns a non-finite input,
  or a request the guard refuses, counts like a bad PV;
- a *configuration error* found at run time (a tag whose node does not exist, of a data type its role
  cannot have, not writable, or a read or write refused with such a status): a :class:`ConfigurationError`
  naming the tag; the loop reconnects and checks again, and stops after ``config_error_tries`` in a row
  (``ctxctrl serve`` exits 2);
- a lost connection: reconnects with exponential backoff, then starts again bumpless from the MVs it reads;
- a sample that ends after the next was due is an *overrun*: logged, counted, and the schedule skips ahead
  (never two writes in one sample period);
- SIGTERM / SIGINT: the loop finishes no write, disconnects and leaves the MVs as they were.

Every sample is one JSON line appended to the log (flushed per line, :func:`ctxctrl.core.safe_io.append_text`):
time, PV, SP, MVs read and written (engineering units, as the nodes hold them), mode, status, step time,
overruns; a non-finite value is logged as the string ``"nan"``, ``"inf"`` or ``"-inf"`` (the JSON stays
valid). A lock file beside the log (``<log>.lock``, ``flock``) refuses a second ``serve`` on the same loop.

The contextual controller with ``compile = true`` starts on its eager step and compiles its AOTInductor
step in a background thread; when it is ready the next sample runs it on the same state (the eager and the
compiled step take and update the same fixed-shape state, :class:`ctxctrl.model.compiled.CompiledStep`): no stall
at start. Where compiling fails the eager step runs on.
"""

from __future__ import annotations

import asyncio
import fcntl
import json
import math
import os
import signal
import threading
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import urlparse

import numpy as np

from .. import plants as _plants
from ..core.safe_io import append_text, atomic_write_text, check_target, make_folder, parse_json, read_regular
from ..controllers.registry import make_controller, parse_controller_name
from ..core.safe_io import read_config
from ..model.compiled import CompiledStep
from ..controllers.pid import PID

__all__ = [
    "LoopConfig",
    "load_config",
    "parse_config",
    "MVGuard",
    "Approved",
    "GuardRefused",
    "ConfigurationError",
    "ServeLoop",
    "LoopLock",
    "serve",
    "configure_parser",
    "run",
    "LOCAL_HOSTS",
    "SECURITY_MODES",
    "FALLBACKS",
    "OperatorRequest",
    "REQUEST_MODES",
    "request_path",
    "parse_request",
    "write_request",
    "read_request",
]

LOCAL_HOSTS = ("127.0.0.1", "localhost", "::1")  #: hosts where security mode None is allowed
SECURITY_MODES = ("None", "Sign", "SignAndEncrypt")  #: OPC UA message security modes (policy Basic256Sha256)
FALLBACKS = ("hold", "pid")  #: safe actions after ``fallback_after`` bad samples
CONTROLLERS = ("contextual", "pid", "nmpc-id-<N>[-ekf|-of]")  #: controllers a loop can run


# ------------------------------------------------------------------------------------------------ config


@dataclass(frozen=True)
class Scale:
    """Engineering value = raw tag value × ``gain`` + ``offset``, in ``unit`` (the class signal's unit)."""

    gain: float = 1.0
    offset: float = 0.0
    unit: str = ""

    def to_eng(self, raw: float) -> float:
        """The engineering value of the raw tag value ``raw`` (inf or NaN where it overflows, never an error)."""
        return float(raw) * self.gain + self.offset

    def to_raw(self, eng: float) -> float:
        """The raw tag value of the engineering value ``eng`` (inf or NaN where it overflows or the gain is 0)."""
        return (float(eng) - self.offset) / self.gain if self.gain else math.nan


@dataclass(frozen=True)
class LoopConfig:
    """A validated ``loop.toml`` (see :func:`parse_config` and the README's "Running against a plant")."""

    endpoint: str  #: opc.tcp://host:port/path
    plant: object  #: the PlantClass controlled
    pv: str  #: node id of the measured output
    sp: str  #: node id of the set-point
    mvs: tuple  #: node ids of the inputs, in the class's input order
    mode: str | None = None  #: node id of the auto (true / nonzero) / manual tag; None: always auto
    status: str | None = None  #: node id of a String status tag written every sample
    heartbeat: str | None = None  #: node id of an integer heartbeat tag incremented every sample
    pv_scale: Scale = Scale()
    sp_scale: Scale = Scale()
    mv_scales: tuple = ()
    controller: str = "pid"  #: a registry name
    checkpoint: str | None = None  #: contextual controller's checkpoint (None: the class's shipped one)
    compile: bool = True  #: contextual: compile the step in the background, then hand over
    constants: dict = field(default_factory=dict)  #: nmpc-id-*: identified constants (others nominal)
    low: np.ndarray = None  #: input range enforced (the class's, or tighter)
    high: np.ndarray = None
    rate_per_s: np.ndarray = None  #: largest change of each input per wall-clock second
    period_s: float = 1.0  #: wall seconds per sample (the class's ts; less for accelerated trials)
    stale_after_s: float = 3.0  #: a PV whose source timestamp has not moved this long is stale [s wall]
    fallback_after: int = 5  #: bad samples in a row before the fallback
    fallback: str = "hold"  #: "hold" or "pid"
    timeout_s: float = 4.0  #: request timeout [s]
    reconnect_initial_s: float = 0.5  #: first pause before a reconnect [s], doubled up to reconnect_max_s
    reconnect_max_s: float = 10.0
    log: Path = Path("serve.jsonl")  #: JSONL log, appended per sample; the lock file is <log>.lock
    max_samples: int = 0  #: stop after this many samples (0: run until SIGTERM/SIGINT)
    config_error_tries: int = 3  #: connects in a row that find a tag misconfigured before serve stops (exit 2)
    requests: bool = False  #: read operator requests (manual/auto, a set-point) from ``<log>.request.json``
    security_mode: str = "None"
    certificate: str | None = None
    private_key: str | None = None
    server_certificate: str | None = None
    username: str | None = None
    password: str | None = None

    @property
    def max_step(self) -> np.ndarray:
        """Largest change of each input in one sample period: the rate limit times ``period_s`` (wall seconds;
        :class:`MVGuard` allows less when less time has passed since its last write)."""
        return self.rate_per_s * self.period_s


_KEYS = {
    "server": {"endpoint", "timeout_s"},
    "security": {
        "mode",
        "policy",
        "certificate",
        "private_key",
        "server_certificate",
        "username",
        "password",
        "password_env",
    },
    "plant": {"class"},
    "tags": {"pv", "sp", "mvs", "mode", "status", "heartbeat"},
    "scaling": {"pv", "sp", "mvs"},
    "controller": {"name", "checkpoint", "compile", "constants"},
    "limits": {"low", "high", "rate_per_s"},
    "loop": {
        "period_s",
        "stale_after_s",
        "fallback_after",
        "fallback",
        "reconnect_initial_s",
        "reconnect_max_s",
        "log",
        "max_samples",
        "config_error_tries",
        "requests",
    },
}


def _bad(key: str, why: str) -> ValueError:
    return ValueError(f"config key {key}: {why}")


def _get(table: dict, section: str, name: str, kind, default=None, required: bool = False):
    value = table.get(section, {}).get(name, default)
    key = f"{section}.{name}"
    if value is None:
        if required:
            raise _bad(key, "is required")
        return None
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise _bad(key, f"must be a finite number; got {value!r}")
        return float(value)
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise _bad(key, f"must be an integer; got {value!r}")
        return value
    if not isinstance(value, kind):
        raise _bad(key, f"must be a {kind.__name__}; got {value!r}")
    if kind is str and not value.strip():
        raise _bad(key, "must not be empty")
    return value


def _positive(key: str, value: float, low_open: bool = True) -> float:
    if value is not None and (value <= 0 if low_open else value < 0):
        raise _bad(key, f"must be {'>' if low_open else '>='} 0; got {value}")
    return value


def _node_id(key: str, value) -> str:
    from asyncua import ua

    if not isinstance(value, str) or not value.strip():
        raise _bad(key, f"must be an OPC UA node id such as 'ns=2;s=Loop.PV'; got {value!r}")
    try:
        ua.NodeId.from_string(value)
    except Exception:
        raise _bad(key, f"is not a valid OPC UA node id: {value!r}") from None
    return value


def _scale(key: str, value, signal) -> Scale:
    if value is None:
        return Scale(unit=signal.unit)
    if not isinstance(value, dict) or set(value) - {"gain", "offset", "unit"}:
        raise _bad(key, "must be a table with gain, offset and unit")
    gain, offset = value.get("gain", 1.0), value.get("offset", 0.0)
    for name, v in (("gain", gain), ("offset", offset)):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise _bad(f"{key}.{name}", f"must be a finite number; got {v!r}")
    if gain == 0:
        raise _bad(f"{key}.gain", "must not be 0")
    unit = value.get("unit", signal.unit)
    if unit != signal.unit:
        raise _bad(f"{key}.unit", f"the scaled value must be in {signal.name}'s unit {signal.unit!r}; got {unit!r}")
    return Scale(float(gain), float(offset), unit)


def _check_raw_range(key: str, scale: Scale, signal, low: float, high: float) -> None:
    """The raw range of ``[low, high]`` (``signal``'s unit) under ``scale`` must be finite and resolve it: each
    of low, mid-range and high back from raw within a millionth of the range."""
    raw = [scale.to_raw(v) for v in (low, 0.5 * (low + high), high)]
    span = high - low
    if not all(math.isfinite(r) for r in raw):
        raise _bad(
            key,
            f"gain {scale.gain:g}, offset {scale.offset:g} give {signal.name}'s range [{low:g}, {high:g}] "
            f"{signal.unit} the raw range [{raw[0]:g}, {raw[2]:g}], not finite; allowed: a gain and offset whose "
            "raw values (value - offset) / gain are finite over the whole range",
        )
    back = [scale.to_eng(r) for r in raw]
    if not all(abs(b - v) <= 1e-6 * span for b, v in zip(back, (low, 0.5 * (low + high), high))):
        raise _bad(
            key,
            f"gain {scale.gain:g}, offset {scale.offset:g} cannot resolve {signal.name}'s range [{low:g}, {high:g}] "
            f"{signal.unit} (raw values back from float64 off by more than a millionth of the range); allowed: a "
            "gain and offset whose raw values resolve the range",
        )


def _vector(key: str, value, n: int, default) -> np.ndarray:
    if value is None:
        return np.array(default, dtype=float)
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        value = [value] * n
    if (
        not isinstance(value, list)
        or len(value) != n
        or any(isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) for v in value)
    ):
        raise _bad(key, f"must be a number or a list of {n} finite numbers; got {value!r}")
    return np.array(value, dtype=float)


def _check_sections(table: dict) -> None:
    """ValueError for a config that is not a table, or holds an unknown section or key."""
    if not isinstance(table, dict):
        raise ValueError("the config must be a TOML table")
    for section, value in table.items():
        if section not in _KEYS:
            raise _bad(section, f"unknown section; allowed: {', '.join(_KEYS)}")
        if not isinstance(value, dict):
            raise _bad(section, "must be a table")
        for name in value:
            if name not in _KEYS[section]:
                raise _bad(f"{section}.{name}", f"unknown key; allowed: {', '.join(sorted(_KEYS[section]))}")


def _parse_endpoint(table: dict):
    """``(endpoint, parsed url)`` of ``server.endpoint``: an ``opc.tcp://host:port[/path]`` address."""
    endpoint = _get(table, "server", "endpoint", str, required=True)
    url = urlparse(endpoint)
    if url.scheme != "opc.tcp" or not url.hostname:
        raise _bad("server.endpoint", f"must be opc.tcp://host:port[/path]; got {endpoint!r}")
    try:
        url.port
    except ValueError:
        raise _bad("server.endpoint", f"has a bad port: {endpoint!r}") from None
    return endpoint, url


def _parse_tags(table: dict, plant) -> dict:
    """The ``[tags]`` table: the :class:`LoopConfig` node-id fields (``pv``, ``sp``, ``mvs``, optional ones)."""
    n = plant.n_inputs
    tags = table.get("tags", {})
    pv = _node_id("tags.pv", tags.get("pv"))
    sp = _node_id("tags.sp", tags.get("sp"))
    mvs = tags.get("mvs")
    if not isinstance(mvs, list) or len(mvs) != n:
        raise _bad(
            "tags.mvs",
            f"must list {n} node ids, one per input of the {plant.name} ({', '.join(plant.input_names)}); got {mvs!r}",
        )
    mvs = tuple(_node_id(f"tags.mvs[{i}]", v) for i, v in enumerate(mvs))
    optional = {
        k: (None if tags.get(k) is None else _node_id(f"tags.{k}", tags.get(k)))
        for k in ("mode", "status", "heartbeat")
    }
    all_ids = [pv, sp, *mvs, *(v for v in optional.values() if v)]
    if len(set(all_ids)) != len(all_ids):
        raise _bad("tags", "two tags name the same node")
    return dict(pv=pv, sp=sp, mvs=mvs, **optional)


def _parse_scaling(table: dict, plant) -> dict:
    """The ``[scaling]`` table: the :class:`LoopConfig` fields ``pv_scale``, ``sp_scale``, ``mv_scales``."""
    n = plant.n_inputs
    scaling = table.get("scaling", {})
    pv_scale = _scale("scaling.pv", scaling.get("pv"), plant.output)
    sp_scale = _scale("scaling.sp", scaling.get("sp"), plant.output)
    mv_list = scaling.get("mvs")
    if mv_list is not None and (not isinstance(mv_list, list) or len(mv_list) != n):
        raise _bad("scaling.mvs", f"must list {n} tables (gain, offset, unit), one per input")
    mv_scales = tuple(
        _scale(f"scaling.mvs[{i}]", None if mv_list is None else mv_list[i], s) for i, s in enumerate(plant.inputs)
    )
    return dict(pv_scale=pv_scale, sp_scale=sp_scale, mv_scales=mv_scales)


def _parse_controller(table: dict, plant, base: Path) -> dict:
    """The ``[controller]`` table: the fields ``controller``, ``checkpoint``, ``compile``, ``constants``."""
    name = _get(table, "controller", "name", str, "pid")

    try:
        kind, _ = parse_controller_name(name)
    except ValueError as exc:
        raise _bad("controller.name", str(exc)) from None
    if kind == "nmpc-oracle":
        raise _bad(
            "controller.name",
            "an oracle NMPC needs the plant's true constants and state, which a real "
            f"plant does not give; allowed here: {', '.join(CONTROLLERS)}",
        )
    checkpoint = _get(table, "controller", "checkpoint", str)
    if checkpoint is not None:
        checkpoint = str((base / checkpoint) if not Path(checkpoint).is_absolute() else checkpoint)
        if not Path(checkpoint).is_file():
            raise _bad("controller.checkpoint", f"{checkpoint} is not a file")
    constants = _get(table, "controller", "constants", dict, {})
    for k, v in constants.items():
        if k not in plant.constant_names:
            raise _bad(f"controller.constants.{k}", f"is not a constant of the {plant.name}")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise _bad(f"controller.constants.{k}", f"must be a finite number; got {v!r}")
    compile_ = _get(table, "controller", "compile", bool, True)
    return dict(controller=name, checkpoint=checkpoint, compile=compile_, constants=dict(constants))


def _parse_limits(table: dict, plant, scales: dict) -> dict:
    """The ``[limits]`` table: ``low``, ``high``, ``rate_per_s``; checks that ``scales`` resolve the ranges."""
    n = plant.n_inputs
    low = _vector("limits.low", table.get("limits", {}).get("low"), n, plant.input_low)
    high = _vector("limits.high", table.get("limits", {}).get("high"), n, plant.input_high)
    if np.any(low < plant.input_low) or np.any(high > plant.input_high) or np.any(low >= high):
        raise _bad(
            "limits.low" if np.any(low < plant.input_low) or np.any(low >= high) else "limits.high",
            f"must lie within the {plant.name}'s input range [{plant.input_low.tolist()}, "
            f"{plant.input_high.tolist()}] with low < high; got {low.tolist()}, {high.tolist()}",
        )
    _check_raw_range("scaling.pv", scales["pv_scale"], plant.output, plant.output.low, plant.output.high)
    _check_raw_range("scaling.sp", scales["sp_scale"], plant.output, plant.output.low, plant.output.high)
    for i, (scale, s) in enumerate(zip(scales["mv_scales"], plant.inputs)):
        _check_raw_range(f"scaling.mvs[{i}]", scale, s, low[i], high[i])
    rate = _get(table, "limits", "rate_per_s", object, required=True)
    rate = _vector("limits.rate_per_s", rate, n, None)
    if np.any(rate <= 0):
        raise _bad("limits.rate_per_s", f"must be > 0 (input units per second); got {rate.tolist()}")
    return dict(low=low, high=high, rate_per_s=rate)


def _parse_loop(table: dict, plant, base: Path) -> dict:
    """The ``[loop]`` table: period, staleness, fallback, reconnection, sample cap, requests and log fields."""
    period = _positive("loop.period_s", _get(table, "loop", "period_s", float, plant.ts))
    stale = _positive("loop.stale_after_s", _get(table, "loop", "stale_after_s", float, 3 * period))
    fallback_after = _get(table, "loop", "fallback_after", int, 5)
    if fallback_after < 1:
        raise _bad("loop.fallback_after", f"must be >= 1 sample; got {fallback_after}")
    fallback = _get(table, "loop", "fallback", str, "hold")
    if fallback not in FALLBACKS:
        raise _bad("loop.fallback", f"must be one of {', '.join(FALLBACKS)}; got {fallback!r}")
    r0 = _positive("loop.reconnect_initial_s", _get(table, "loop", "reconnect_initial_s", float, 0.5))
    r1 = _positive("loop.reconnect_max_s", _get(table, "loop", "reconnect_max_s", float, 10.0))
    if r1 < r0:
        raise _bad("loop.reconnect_max_s", f"must be >= loop.reconnect_initial_s ({r0}); got {r1}")
    max_samples = _get(table, "loop", "max_samples", int, 0)
    if max_samples < 0:
        raise _bad("loop.max_samples", f"must be >= 0; got {max_samples}")
    config_error_tries = _get(table, "loop", "config_error_tries", int, 3)
    if not 1 <= config_error_tries <= 100:
        raise _bad("loop.config_error_tries", f"must be an integer in [1, 100]; got {config_error_tries}")
    requests = _get(table, "loop", "requests", bool, False)
    log = Path(_get(table, "loop", "log", str, "serve.jsonl"))
    log = log if log.is_absolute() else base / log
    try:
        check_target(log)
    except ValueError as exc:
        raise _bad("loop.log", str(exc)) from None
    return dict(
        period_s=period,
        stale_after_s=stale,
        fallback_after=fallback_after,
        fallback=fallback,
        reconnect_initial_s=r0,
        reconnect_max_s=r1,
        max_samples=max_samples,
        config_error_tries=config_error_tries,
        requests=requests,
        log=log,
    )


def _parse_security(table: dict, hostname: str, base: Path) -> dict:
    """The ``[security]`` table: mode, certificate files and credentials (mode None only on localhost)."""
    mode = _get(table, "security", "mode", str, "None")
    if mode not in SECURITY_MODES:
        raise _bad("security.mode", f"must be one of {', '.join(SECURITY_MODES)}; got {mode!r}")
    policy = _get(table, "security", "policy", str, "Basic256Sha256")
    if policy != "Basic256Sha256":
        raise _bad("security.policy", f"only Basic256Sha256 is supported; got {policy!r}")
    files = {}
    for k in ("certificate", "private_key", "server_certificate"):
        v = _get(table, "security", k, str)
        if v is not None:
            v = str(base / v) if not Path(v).is_absolute() else v
            if not Path(v).is_file():
                raise _bad(f"security.{k}", f"{v} is not a file")
        files[k] = v
    if mode == "None":
        if hostname not in LOCAL_HOSTS:
            raise _bad(
                "security.mode",
                f"None (no signing, no encryption) is allowed only on localhost; the "
                f"endpoint's host is {hostname}: use Sign or SignAndEncrypt",
            )
    else:
        for k in ("certificate", "private_key"):
            if files[k] is None:
                raise _bad(f"security.{k}", f"is required with security mode {mode}")
    username = _get(table, "security", "username", str)
    password = _get(table, "security", "password", str)
    password_env = _get(table, "security", "password_env", str)
    if password is not None and password_env is not None:
        raise _bad("security.password", "give password or password_env, not both")
    if password_env is not None:
        password = os.environ.get(password_env)
        if password is None:
            raise _bad("security.password_env", f"the environment variable {password_env} is not set")
    if password is not None and username is None:
        raise _bad("security.username", "is required with a password")
    return dict(security_mode=mode, **files, username=username, password=password)


def parse_config(table: dict, base: Path | None = None) -> LoopConfig:
    """A :class:`LoopConfig` from a parsed TOML table; ValueError naming the first bad key. Nothing connects.

    Each table is read by its own ``_parse_*`` helper, in the order that decides which bad key is named first.
    """
    base = Path(base or ".")
    _check_sections(table)
    endpoint, url = _parse_endpoint(table)
    try:
        plant = _plants.get(_get(table, "plant", "class", str, _plants.DEFAULT))
    except ValueError as exc:
        raise _bad("plant.class", str(exc)) from None
    tags = _parse_tags(table, plant)
    scales = _parse_scaling(table, plant)
    controller = _parse_controller(table, plant, base)
    limits = _parse_limits(table, plant, scales)
    loop = _parse_loop(table, plant, base)
    timeout = _positive("server.timeout_s", _get(table, "server", "timeout_s", float, 4.0))
    security = _parse_security(table, url.hostname, base)
    return LoopConfig(
        endpoint=endpoint,
        plant=plant,
        **tags,
        **scales,
        **controller,
        **limits,
        **loop,
        timeout_s=timeout,
        **security,
    )


def load_config(path) -> LoopConfig:
    """:func:`parse_config` of the TOML file ``path`` (relative paths inside it are relative to its folder)."""

    path = Path(path)
    table = read_config(path, "serve --config", formats=(".toml",), holds="loop settings")  # bounded: no recursion
    return parse_config(table, base=path.parent)


# ------------------------------------------------------------------------------------------------ the MV guard

#: OPC UA integer types an MV, PV, SP or heartbeat node may have, and the values each holds
INT_RANGES = {
    "SByte": (-(2**7), 2**7 - 1),
    "Byte": (0, 2**8 - 1),
    "Int16": (-(2**15), 2**15 - 1),
    "UInt16": (0, 2**16 - 1),
    "Int32": (-(2**31), 2**31 - 1),
    "UInt32": (0, 2**32 - 1),
    "Int64": (-(2**63), 2**63 - 1),
    "UInt64": (0, 2**64 - 1),
}
NUMERIC_TYPES = ("Double", "Float", *INT_RANGES)  #: data types a numeric tag (PV, SP, MV, heartbeat) may have


def _typed(raw: float, vt: str):
    """``raw`` as the value a node of type ``vt`` stores (float32 rounding, whole numbers), or None where it
    cannot hold it (not finite, past the type's range)."""
    if not math.isfinite(raw):
        return None
    if vt == "Float":
        with np.errstate(over="ignore"):
            value = float(np.float32(raw))
        return value if math.isfinite(value) else None
    if vt in INT_RANGES:
        lo, hi = INT_RANGES[vt]
        value = int(round(raw))
        return value if lo <= value <= hi else None
    return float(raw)


def _neighbour(value, vt: str, toward: float):
    """The next value a node of type ``vt`` can hold after ``value``, in the direction of ``toward``."""
    if vt in INT_RANGES:
        return value + (1 if toward > value else -1 if toward < value else 0)
    if vt == "Float":
        return float(np.nextafter(np.float32(value), np.float32(toward)))
    return float(np.nextafter(value, toward))


class GuardRefused(Exception):
    """The guard wrote nothing: no value in the input's range, its rate limit and its node's type exists."""


@dataclass(frozen=True)
class Approved:
    """MV values the guard let through: ``eng`` as the plant receives them [input units] (the raw value as the
    node stores it, scaled back) and ``raw`` the typed values to write, one per MV."""

    eng: np.ndarray
    raw: tuple
    restored: tuple  #: indices of the MVs found outside their range and brought to its nearest bound


class MVGuard:
    """The one gate every MV write of :class:`ServeLoop` passes: what it approves is finite, representable in the
    node's type, inside ``[low, high]`` and, for an MV read inside its range, within ``rate_per_s`` times the
    wall-clock seconds since the previous approved write (at most ``period_s``) of the MV as read now.

    An MV read outside its range is brought to the nearest bound in one write (the range wins over the rate:
    the least move that makes it legal); an MV read non-finite, a non-finite request or a value no node value
    satisfies is refused (:class:`GuardRefused`: nothing written). Every check is made on the value the node
    will hold (float32 rounding of a Float node, whole numbers of an integer node) scaled back through its
    ``[scaling]``, not on the request. The clock is the caller's (``now``, seconds, monotonic).

    Parameters
    ----------
    low, high : array_like
        ``(n_u,)`` input range [input units], finite, ``low < high``.
    rate_per_s : array_like
        ``(n_u,)`` largest change of each input per wall-clock second, > 0.
    period_s : float
        The loop's sample period [s]; the time since the last write counts up to this much.
    scales : sequence of Scale
        Each MV's raw tag value to engineering units.
    types : sequence of str, optional
        Each MV node's OPC UA data type (:data:`NUMERIC_TYPES`; default Double), set at connect by :meth:`bind`.
    names : sequence of str, optional
        The inputs' names, for the refusals' messages (default ``MV 0``, ``MV 1``, ...).

    Examples
    --------
    >>> g = MVGuard([0, 0], [400, 400], [5.0, 5.0], 1.0, [Scale(), Scale()])
    >>> g.approve([500.0, 100.0], [200.0, 100.0], now=10.0).eng.tolist()
    [205.0, 100.0]
    >>> g.approve([500.0, 100.0], [205.0, 100.0], now=10.5).eng.tolist()  # half a second later
    [207.5, 100.0]
    >>> g.approve([0.0, 0.0], [1000.0, 100.0], now=11.5).eng.tolist()  # the first MV read at 1000: brought inside
    [400.0, 95.0]
    """

    def __init__(self, low, high, rate_per_s, period_s: float, scales, types=None, names=None):
        self.low, self.high = np.asarray(low, dtype=float), np.asarray(high, dtype=float)
        self.rate = np.asarray(rate_per_s, dtype=float)
        n = len(self.low)
        if not (
            self.high.shape == self.rate.shape == (n,)
            and np.all(np.isfinite(self.low) & np.isfinite(self.high) & (self.low < self.high))
            and np.all(np.isfinite(self.rate) & (self.rate > 0))
            and math.isfinite(period_s)
            and period_s > 0
        ):
            raise ValueError("MVGuard needs finite low < high, rate_per_s > 0 and period_s > 0, one per input")
        self.period_s, self.scales = float(period_s), tuple(scales)
        self.names = tuple(names or (f"MV {i}" for i in range(n)))
        self.bind(types or ("Double",) * n)
        self.last_write = None  #: the caller's clock at the last approved write (None: none yet)

    def bind(self, types) -> None:
        """Set each MV node's data type (read at connect)."""
        types = tuple(types)
        if len(types) != len(self.low) or any(t not in NUMERIC_TYPES for t in types):
            raise ValueError(f"MV node types must be {len(self.low)} of {', '.join(NUMERIC_TYPES)}; got {types}")
        self.types = types

    def max_step(self, now: float) -> np.ndarray:
        """Largest move of each input allowed at ``now``: the rate times the wall seconds since the last
        approved write, at most one ``period_s`` (a first write: one ``period_s``)."""
        dt = self.period_s if self.last_write is None else min(max(now - self.last_write, 0.0), self.period_s)
        return self.rate * dt

    def approve(self, u, mv_read, now: float) -> Approved:
        """The write for the request ``u`` with the MVs as read now.

        Parameters
        ----------
        u : array_like
            ``(n_u,)`` the controller's request [input units] (ignored for an MV read outside its range).
        mv_read : array_like
            ``(n_u,)`` the MVs as read this sample [input units], the reference of the rate limit.
        now : float
            The caller's monotonic clock [s]; the approval becomes the last write.

        Returns
        -------
        Approved
            The values to write (typed, one per MV) and what the plant receives.

        Raises
        ------
        GuardRefused
            Nothing to write: an MV read not finite, a non-finite request, or no safe value of a node's type.
        """
        u = np.asarray(u, dtype=float).reshape(-1)
        ref = np.asarray(mv_read, dtype=float).reshape(-1)
        n = len(self.low)
        if u.shape != (n,) or ref.shape != (n,):
            raise GuardRefused(f"{n} inputs expected; got {u.size} requested, {ref.size} read")
        if not np.all(np.isfinite(ref)):
            raise GuardRefused(f"MV read not finite ({ref.tolist()})")
        outside = (ref < self.low) | (ref > self.high)
        if not np.all(np.isfinite(u) | outside):
            raise GuardRefused(f"requested input not finite ({u.tolist()})")
        step = self.max_step(now)
        target = np.where(outside, np.clip(ref, self.low, self.high), np.clip(u, ref - step, ref + step))
        target = np.clip(target, self.low, self.high)
        eng, raw = [], []
        for i in range(n):
            value = self._one(i, target[i], ref[i], None if outside[i] else step[i])
            eng.append(self.scales[i].to_eng(value))
            raw.append(value)
        self.last_write = now
        return Approved(np.array(eng), tuple(raw), tuple(int(i) for i in np.flatnonzero(outside)))

    def _one(self, i: int, target: float, ref: float, step):
        """The typed raw value for MV ``i`` nearest ``target`` that satisfies the checks (``step`` None: the
        range only)."""
        scale, vt, lo, hi = self.scales[i], self.types[i], self.low[i], self.high[i]

        def ok(value) -> bool:
            if value is None:
                return False
            eng = scale.to_eng(value)
            return math.isfinite(eng) and lo <= eng <= hi and (step is None or abs(eng - ref) <= step)

        inside = ref if step is not None else 0.5 * (lo + hi)  # a value known to pass: the MV as read, mid-range
        toward = scale.to_raw(inside)
        value = _typed(scale.to_raw(target), vt)
        for _ in range(8):  # rounding to the node's type may step outside by an ulp or a count: back inwards
            if ok(value):
                return value
            if value is None or not math.isfinite(toward):
                break
            value = _neighbour(value, vt, toward)
        value = _typed(toward, vt)  # no move at all (or mid-range, for an MV brought inside)
        if ok(value):
            return value
        raise GuardRefused(
            f"{self.names[i]}: no value of its {vt} node within [{lo:g}, {hi:g}]"
            + ("" if step is None else f" and {step:g} of {ref:g}")
            + f" with gain {scale.gain:g}, offset {scale.offset:g}"
        )


# ------------------------------------------------------------------------------------------------ controller


class _BackgroundCompiled:
    """Stands in for the contextual controller's compiled step while it compiles in a thread: runs the eager
    step on the same fixed-shape state until the compiled one is ready, then the compiled one."""

    def __init__(self, model, batch: int):

        self.model, self.compiled, self.error = model, None, None

        def build():
            try:
                self.compiled = CompiledStep(model, batch)
            except Exception as exc:  # no compiler: eager forever, said once in the log
                self.error = f"{type(exc).__name__}: {exc}"

        self.thread = threading.Thread(target=build, name="ctxctrl-compile", daemon=True)
        self.thread.start()

    def __call__(self, e, u_prev, state, obs=None):
        if self.compiled is not None:
            return self.compiled(e, u_prev, state, obs)
        return self.model.step(e, u_prev, state, obs)


def build_controller(config: LoopConfig):
    """``(controller, background)``: the configured controller (batch 1) and, for the contextual one with
    ``compile``, the background compilation it hands over to (else None)."""

    cls = config.plant
    background = None
    if config.controller.startswith("nmpc-id"):
        theta = cls.nominal_plant(1).theta.copy()
        for k, v in config.constants.items():
            theta[0, cls.constant_names.index(k)] = v
        ctrl = make_controller(config.controller, plant=cls, identified=_plants.PlantBatch(theta, cls))
    else:
        ctrl = make_controller(config.controller, plant=cls, contextual_path=config.checkpoint)
    if config.controller == "contextual" and config.compile:
        background = _BackgroundCompiled(ctrl.model, 1)
        # the controller then starts its state fixed-shape (what the compiled step takes) and steps it
        ctrl._compiled_steps[1] = background
    return ctrl, background


# ------------------------------------------------------------------------------------------------ lock


class LoopLock:
    """An exclusive ``flock`` on ``<log>.lock``: a second ``serve`` of the same loop is refused at once."""

    def __init__(self, log: Path):
        self.path = Path(str(log) + ".lock")
        self.fd = None

    def __enter__(self):
        check_target(self.path)
        make_folder(self.path.parent)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            other = os.pread(fd, 64, 0).decode(errors="replace").strip()
            os.close(fd)
            raise ValueError(
                f"another ctxctrl serve runs this loop (lock {self.path} held by pid {other or '?'}); stop it first"
            ) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        self.fd = fd
        return self

    def __exit__(self, *exc):
        if self.fd is not None:
            os.close(self.fd)  # releases the flock; the file stays (removing it would race a waiting serve)
            self.fd = None


# ------------------------------------------------------------------------------------------------ operator requests

REQUEST_MODES = ("auto", "manual")  #: modes an operator may request
REQUEST_SUFFIX = ".request.json"  #: the request file is the log's path with this appended
REQUEST_BYTES = 4096  #: the largest request file read [bytes]
MAX_USER_CHARS = 100  #: the longest user name a request carries


@dataclass(frozen=True)
class OperatorRequest:
    """What an authenticated operator asked of a loop with ``[loop] requests = true`` (the Live page writes it,
    the loop reads it every sample and applies it within its own rules; the page never writes to the plant).

    ``mode`` ``"manual"``: the loop writes no MV, as with its mode tag false (the mode tag's manual always wins;
    requesting ``"auto"`` gives the loop back to the tag). ``setpoint``: a new SP in the class output's units,
    inside the class's set-point range, which the loop writes once to the SP tag (then reads back as every SP).
    ``user``: who asked (the serve log names them); ``at``: when [unix s]; ``id``: tells two requests apart."""

    user: str
    mode: str = "auto"
    setpoint: float | None = None
    at: float = 0.0
    id: str = ""

    def as_dict(self) -> dict:
        return {"user": self.user, "mode": self.mode, "setpoint": self.setpoint, "at": self.at, "id": self.id}


def request_path(log) -> Path:
    """The request file of the loop logging to ``log``: ``<log>.request.json``, beside the log."""
    return Path(str(log) + REQUEST_SUFFIX)


def parse_request(value, *, plant) -> OperatorRequest:
    """An :class:`OperatorRequest` from its JSON object; ValueError naming the first bad field and what is allowed
    (``setpoint`` inside the PlantClass ``plant``'s set-point range)."""
    cls = _plants.require(plant, "parse_request")
    if not isinstance(value, dict):
        raise ValueError(f"a request must be a JSON object with user, mode, setpoint, at, id; got {_short(value)}")
    unknown = sorted(set(value) - {"user", "mode", "setpoint", "at", "id"})
    if unknown:
        raise ValueError(f"request field {unknown[0]!r} unknown; allowed: user, mode, setpoint, at, id")
    user = value.get("user")
    if not isinstance(user, str) or not user.strip() or len(user) > MAX_USER_CHARS:
        raise ValueError(f"request user must name who asks (1 to {MAX_USER_CHARS} characters); got {_short(user)}")
    mode = value.get("mode", "auto")
    if mode not in REQUEST_MODES:
        raise ValueError(f"request mode must be one of {', '.join(REQUEST_MODES)}; got {_short(mode)}")
    sp = value.get("setpoint")
    if sp is not None:
        lo, hi = cls.setpoint_range
        if isinstance(sp, bool) or not isinstance(sp, (int, float)) or not math.isfinite(sp) or not lo <= sp <= hi:
            raise ValueError(
                f"request setpoint must be a number in the {cls.name}'s set-point range [{lo:g}, {hi:g}] "
                f"{cls.output.unit}, or null; got {_short(sp)}"
            )
        sp = float(sp)
    at = value.get("at", 0.0)
    if isinstance(at, bool) or not isinstance(at, (int, float)) or not math.isfinite(at):
        raise ValueError(f"request at must be the unix time [s] it was made; got {_short(at)}")
    rid = value.get("id", "")
    if not isinstance(rid, str) or len(rid) > 64:
        raise ValueError(f"request id must be a string of at most 64 characters; got {_short(rid)}")
    return OperatorRequest(user.strip(), mode, sp, float(at), rid)


def write_request(log, user: str, mode: str = "auto", setpoint: float | None = None, *, plant, now=None):
    """Ask the loop logging to ``log`` for ``mode`` and ``setpoint`` (None: leave the SP as it is) on behalf of
    ``user``: checked by :func:`parse_request`, written atomically to :func:`request_path` (it replaces an earlier
    request). Returns the :class:`OperatorRequest`. The loop applies it at its next sample, if its config has
    ``[loop] requests = true``."""
    now = time.time() if now is None else float(now)
    req = parse_request(
        {"user": user, "mode": mode, "setpoint": setpoint, "at": now, "id": f"{now:.6f}-{os.getpid()}"}, plant=plant
    )
    atomic_write_text(request_path(log), json.dumps(req.as_dict()) + "\n")
    return req


def read_request(log, *, plant) -> OperatorRequest | None:
    """The request waiting beside ``log`` (None when there is none); ValueError (BadFileError for a link, a FIFO
    or a file over :data:`REQUEST_BYTES`) for one that cannot be used, naming why."""
    try:
        data = read_regular(request_path(log), REQUEST_BYTES)
    except FileNotFoundError:
        return None
    return parse_request(parse_json(data, "the request file"), plant=plant)


# ------------------------------------------------------------------------------------------------ loop


class _Bad(Exception):
    """A sample whose PV, SP, mode or MVs cannot be used (the reason is the message)."""


class ConfigurationError(ValueError):
    """A tag the server does not have or cannot take as configured (the message names the tag and its node
    id). Checked at every connect and on every refused read or write; :meth:`ServeLoop.run` stops with it
    after ``loop.config_error_tries`` in a row (the CLI exits 2)."""


#: OPC UA status codes that say a tag is configured wrongly (retrying the connection cannot help)
CONFIG_STATUS = frozenset(
    {
        "BadNodeIdUnknown",
        "BadNodeIdInvalid",
        "BadAttributeIdInvalid",
        "BadNotReadable",
        "BadNotWritable",
        "BadUserAccessDenied",
        "BadTypeMismatch",
        "BadWriteNotSupported",
        "BadOutOfRange",
        "BadIndexRangeInvalid",
    }
)
#: data types each tag's node may have
TAG_TYPES = {
    "pv": NUMERIC_TYPES,
    "sp": NUMERIC_TYPES,
    "mv": NUMERIC_TYPES,
    "mode": ("Boolean", *NUMERIC_TYPES),
    "status": ("String",),
    "heartbeat": NUMERIC_TYPES,
}
_WRITTEN = ("mv", "status", "heartbeat")  # the roles serve writes
_ROLE_NAMES = {"pv": "the PV", "sp": "the SP", "mv": "an MV", "mode": "the mode tag", "status": "the status tag"}
_ROLE_NAMES["heartbeat"] = "the heartbeat tag"


def _plain(value):
    """``value`` as JSON holds it: non-finite numbers as the strings ``"nan"``, ``"inf"``, ``"-inf"`` (read
    back as NaN by :func:`ctxctrl.apps.live.read_serve_log`), numpy scalars and arrays as Python ones."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, np.ndarray)):
        return [_plain(v) for v in value]
    if value is None or isinstance(value, (str, bool)):
        return value
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        f = float(value)
        return f if math.isfinite(f) else "nan" if f != f else "inf" if f > 0 else "-inf"
    return str(value)[:200]


def _short(value) -> str:
    """A value of a hostile server, for a status line: its type and at most 40 characters of it."""
    return f"{type(value).__name__} {str(value)[:40]}"


class ServeLoop:
    """The OPC UA client loop of one controller (see the module's docstring); ``await loop.run()``.

    Parameters
    ----------
    config : LoopConfig
        The loop.
    controller : object, optional
        A controller with ``reset`` / ``step`` (default: the configured one, :func:`build_controller`).
    stop : asyncio.Event, optional
        Set it to stop the loop after the sample under way (no write is cut).
    clock : callable, optional
        Monotonic seconds for the MV guard's rate limit and the PV's staleness (default ``time.monotonic``).
    """

    def __init__(self, config: LoopConfig, controller=None, stop: asyncio.Event | None = None, clock=time.monotonic):
        self.config = c = config
        if controller is None:
            controller, self.background = build_controller(config)
        else:
            self.background = None
        self.controller = controller
        self.stop_event = stop or asyncio.Event()
        self.clock = clock
        self.guard = MVGuard(c.low, c.high, c.rate_per_s, c.period_s, c.mv_scales, names=c.plant.input_names)
        #: (config key, node id, role) of every tag, in the order of one sample's read (written ones last)
        self.tags = [("tags.pv", c.pv, "pv"), ("tags.sp", c.sp, "sp")]
        self.tags += [(f"tags.mvs[{i}]", m, "mv") for i, m in enumerate(c.mvs)]
        self.tags += [(f"tags.{r}", getattr(c, r), r) for r in ("mode", "status", "heartbeat") if getattr(c, r)]
        self._mv_index = [i for i, (_, _, role) in enumerate(self.tags) if role == "mv"]
        self.fallback_pid = None
        self.samples = self.overruns = self.reconnects = self.writes = 0
        self.bad_in_row = 0
        self.in_fallback = False
        self.heartbeat = 0
        self.client = None
        self._pv_stamp = None
        self._pv_stamp_seen = None
        self._announced = set()
        self.request: OperatorRequest | None = None  #: the operator request in force ([loop] requests)
        self._request_key = None  # (inode, size, mtime) of the request file when last read
        self._sp_request: float | None = None  # a requested SP [output units] still to be written
        self.started_at = time.time()  # requests made before the loop started are refused

    # ---- connection
    async def _connect(self):
        from asyncua import Client

        c = self.config
        client = Client(c.endpoint, timeout=c.timeout_s)
        if c.username:
            client.set_user(c.username)
            if c.password is not None:
                client.set_password(c.password)
        if c.security_mode != "None":
            parts = ["Basic256Sha256", c.security_mode, c.certificate, c.private_key]
            if c.server_certificate:
                parts.append(c.server_certificate)
            await client.set_security_string(",".join(parts))
        await client.connect()
        self.client = client
        try:
            await self._check_tags(client)
        except BaseException:
            await self._disconnect()
            raise
        return client

    async def _check_tags(self, client) -> None:
        """Every tag exists, has a data type of its role (:data:`TAG_TYPES`) and, if serve writes it, may be
        written by this client; else :class:`ConfigurationError` naming it. Binds the nodes and MV types."""
        from asyncua import ua

        nodes = [client.get_node(node_id) for _, node_id, _ in self.tags]
        dvs = await asyncio.wait_for(client.read_attributes(nodes, ua.AttributeIds.DataType), self.config.timeout_s)
        types = []
        for (key, node_id, role), node, dv in zip(self.tags, nodes, dvs):
            if dv.StatusCode is not None and not dv.StatusCode.is_good():
                why = " (no such node on the server)" if dv.StatusCode.name == "BadNodeIdUnknown" else ""
                raise ConfigurationError(f"{key} = {node_id!r}: the server answers {dv.StatusCode.name}{why}")
            try:
                vt = (await asyncio.wait_for(node.read_data_type_as_variant_type(), self.config.timeout_s)).name
            except (ua.UaError, ValueError, KeyError, AttributeError) as exc:
                raise ConfigurationError(f"{key} = {node_id!r}: its data type is not one serve knows ({exc})") from None
            if vt not in TAG_TYPES[role]:
                raise ConfigurationError(
                    f"{key} = {node_id!r} has data type {vt}; allowed for {_ROLE_NAMES[role]}: "
                    + ", ".join(TAG_TYPES[role])
                )
            types.append(vt)
        for j, (key, node_id, role) in enumerate(self.tags):
            if role == "mv":
                self._check_raw_fits(key, node_id, int(key[len("tags.mvs[") : -1]), types[j])
        written = [i for i, (_, _, role) in enumerate(self.tags) if role in _WRITTEN or self._writes_sp(role)]
        levels = await asyncio.wait_for(
            client.read_attributes([nodes[i] for i in written], ua.AttributeIds.UserAccessLevel), self.config.timeout_s
        )
        for i, dv in zip(written, levels):
            level = dv.Value.Value if dv.Value is not None and dv.StatusCode.is_good() else None
            if isinstance(level, int) and not level & ua.AccessLevel.CurrentWrite.mask:
                key, node_id, role = self.tags[i]
                why = " (loop.requests = true writes the SP an operator asks for)" if self._writes_sp(role) else ""
                raise ConfigurationError(f"{key} = {node_id!r}: the server does not let this client write it{why}")
        heartbeat = 0
        if self.config.heartbeat:
            value = (await asyncio.wait_for(nodes[-1].read_data_value(), self.config.timeout_s)).Value
            value = value.Value if value is not None else None
            if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
                heartbeat = int(value)
        self._bind(client, nodes, types, heartbeat)

    def _writes_sp(self, role: str) -> bool:
        return role == "sp" and self.config.requests

    def _check_raw_fits(self, key: str, node_id: str, i: int, vt: str) -> None:
        """MV ``i``'s raw range (its ``[low, high]`` through its scaling) must fit its node's type ``vt``."""
        c = self.config
        raw = sorted(c.mv_scales[i].to_raw(v) for v in (c.low[i], c.high[i]))
        if vt in INT_RANGES:
            lo, hi = INT_RANGES[vt]
        else:
            lo, hi = (-3.4e38, 3.4e38) if vt == "Float" else (-math.inf, math.inf)
        if not lo <= raw[0] <= raw[1] <= hi:
            sig = c.plant.inputs[i]
            raise ConfigurationError(
                f"{key} = {node_id!r} has data type {vt} ({lo:g} to {hi:g}), but scaling.mvs[{i}] maps {sig.name}'s "
                f"range [{c.low[i]:g}, {c.high[i]:g}] {sig.unit} to raw [{raw[0]:g}, {raw[1]:g}]; allowed: a scaling "
                "whose raw range fits the node's type"
            )

    def _bind(self, client, nodes, types, heartbeat: int = 0) -> None:
        """Run the samples on ``client``'s ``nodes`` (one per :attr:`tags`) of data types ``types`` (names of
        ``ua.VariantType``, checked by :meth:`_check_tags`), the heartbeat counting on from ``heartbeat``."""
        self.client, self.nodes, self.types = client, list(nodes), list(types)
        self.n_read = len(self.tags) - sum(role in ("status", "heartbeat") for *_, role in self.tags)
        self.guard.bind([t for t, (_, _, role) in zip(self.types, self.tags) if role == "mv"])
        self.heartbeat = heartbeat
        self._pv_stamp = self._pv_stamp_seen = None

    async def _disconnect(self):
        client, self.client = self.client, None
        if client is not None:
            try:
                await asyncio.wait_for(client.disconnect(), self.config.timeout_s)
            except Exception:
                pass

    # ---- one sample: read, decide (no I/O, never raises), write
    def _value(self, dv, what: str, scale: Scale, check_stale: bool = False, signal=None) -> float:
        """A tag's value in engineering units; :class:`_Bad` for bad quality, a non-number, a non-finite value,
        a stale PV (``check_stale``) or one outside ``signal``'s physical range ``(low, high]``."""
        if dv.StatusCode is not None and not dv.StatusCode.is_good():
            raise _Bad(f"{what} bad quality ({dv.StatusCode.name})")
        raw = dv.Value.Value if dv.Value is not None else None
        if isinstance(raw, bool) or not isinstance(raw, (int, float)):
            raise _Bad(f"{what} not a number ({_short(raw)})")
        try:
            raw = float(raw)
        except OverflowError:
            raise _Bad(f"{what} not a finite number ({_short(raw)})") from None
        if not math.isfinite(raw):
            raise _Bad(f"{what} not a finite number ({raw})")
        if check_stale:
            stamp = dv.SourceTimestamp or dv.ServerTimestamp
            now = self.clock()
            if stamp is None:
                self._note("pv-no-timestamp", "the PV carries no timestamp: staleness is not checked")
            elif stamp != self._pv_stamp:
                self._pv_stamp, self._pv_stamp_seen = stamp, now
            elif now - self._pv_stamp_seen > self.config.stale_after_s:
                raise _Bad(f"{what} stale (unchanged for {now - self._pv_stamp_seen:.3g} s)")
        value = scale.to_eng(raw)
        if not math.isfinite(value):
            raise _Bad(f"{what} not a finite number after scaling ({raw:g} raw)")
        if signal is not None and not signal.low < value <= signal.high:
            raise _Bad(
                f"{what} {value:g} {signal.unit} outside {signal.name}'s physical range "
                f"({signal.low:g}, {signal.high:g}]"
            )
        return value

    @staticmethod
    def _mode(dv) -> bool:
        """Auto (True) or manual from the mode tag; :class:`_Bad` where it is neither."""
        if dv.StatusCode is not None and not dv.StatusCode.is_good():
            raise _Bad(f"mode tag bad quality ({dv.StatusCode.name})")
        value = dv.Value.Value if dv.Value is not None else None
        if isinstance(value, bool):
            return value
        if isinstance(value, (int, float)) and math.isfinite(value):
            return value != 0
        raise _Bad(f"mode tag neither boolean nor a finite number ({_short(value)})")

    def _note(self, key: str, text: str) -> None:
        if key not in self._announced:
            self._announced.add(key)
            warnings.warn(text, stacklevel=2)

    def _reset_controllers(self, u: np.ndarray) -> None:
        """Bumpless (re)start: every controller from the MVs as they are now."""
        self.controller.reset(1, u_prev=u[None])
        if self.fallback_pid is not None:
            self.fallback_pid.reset(1, u_prev=u[None])

    def _poll_request(self) -> None:
        """Read the operator's request file when it changed (``[loop] requests``): log what was asked and by whom,
        or why it is refused (the request in force stays). Never raises."""
        path = request_path(self.config.log)
        try:
            st = os.stat(path, follow_symlinks=False)
            key = (st.st_ino, st.st_size, st.st_mtime_ns)
        except FileNotFoundError:
            key = None
        except OSError as exc:
            key = ("error", str(exc))
        if key == self._request_key:
            return
        self._request_key = key
        try:
            req = None if key is None else read_request(self.config.log, plant=self.config.plant)
        except (OSError, ValueError) as exc:
            self._event("request refused", error=str(exc)[:300])
            return
        if req is None:
            if self.request is not None:
                self._event("request withdrawn", user=self.request.user)
            self.request, self._sp_request = None, None
            return
        if req.at < self.started_at:
            self._event(
                "request refused",
                user=req.user,
                id=req.id,
                error="made before this loop started; ask again",
            )
            return
        self.request, self._sp_request = req, req.setpoint
        self._event("request", user=req.user, mode=req.mode, setpoint=req.setpoint, id=req.id)

    async def _sample(self, k: int, t_due: float) -> dict:
        c = self.config
        if c.requests:
            self._poll_request()
        t_read = time.perf_counter()
        dvs = await asyncio.wait_for(self.client.read_attributes(self.nodes[: self.n_read]), c.timeout_s)
        for (key, node_id, _), dv in zip(self.tags, dvs):
            if dv.StatusCode is not None and dv.StatusCode.name in CONFIG_STATUS:
                raise ConfigurationError(f"{key} = {node_id!r}: the server refuses the read ({dv.StatusCode.name})")
        rec = {"k": k, "time": time.time()}
        try:
            approved, status = self._decide(dvs, rec)
        except Exception as exc:  # an unforeseen value or a bug: never a write
            approved, status, self.restart = None, f"hold: internal error {type(exc).__name__}: {exc}"[:200], True
        self.heartbeat += 1
        await self._write(approved, status)
        if approved is not None:
            self.writes += 1
        rec.update(
            mv=None if approved is None else approved.eng,
            status=status,
            fallback=self.in_fallback,
            latency_s=time.perf_counter() - t_read,
            late_s=max(0.0, t_read - t_due),
        )
        return rec

    def _decide(self, dvs, rec: dict):
        """``(approved, status)`` for one sample's read ``dvs``: the controller's (or the fallback's) step
        through the guard, or None (nothing written to the MVs) and why. Fills ``rec``; no I/O."""
        c = self.config
        mv_now, mv_problem, auto, mode_problem, asked = self._read_mode_and_mvs(dvs, rec)
        pv = sp = problem = None
        try:
            pv = self._value(dvs[0], "PV", c.pv_scale, check_stale=True, signal=c.plant.output)
            sp = self._value(dvs[1], "SP", c.sp_scale, signal=c.plant.output)
        except _Bad as exc:
            problem = str(exc)
        rec.update(pv=pv, sp=sp, step_time_s=None)
        outside = (mv_now < c.low) | (mv_now > c.high)
        if mode_problem:  # auto or manual unknown: the MVs are not ours to move
            self.restart = True
            return None, f"hold: {mode_problem}"
        if not auto:
            self.in_fallback, self.bad_in_row, self.restart = False, 0, True  # leaving manual resets the fallback
            why = f"manual (requested by {asked})" if asked else "manual"
            return None, why + (f": {self._outside_text(mv_now, outside)}" if np.any(outside) else "")
        if mv_problem:  # no position known: nothing can be moved bumplessly from it
            self.restart = True
            return None, f"hold: {mv_problem}"
        if np.any(outside):  # brought to the nearest bound in one write; the controllers restart from there
            self.restart = True
            try:
                approved = self.guard.approve(mv_now, mv_now, self.clock())
            except GuardRefused as exc:
                return None, f"hold: {exc}"[:200]
            return approved, f"restore: {self._outside_text(mv_now, outside, approved.eng)}"
        if sp is not None and not c.plant.setpoint_range[0] <= sp <= c.plant.setpoint_range[1]:
            lo, hi = c.plant.setpoint_range
            self._note("sp-range", f"SP {sp:g} outside the {c.plant.name}'s set-point range [{lo:g}, {hi:g}]")
        u = None
        if self.restart:  # bumpless: connect, reconnect, back from manual, an MV brought inside
            try:
                self._reset_controllers(mv_now)
                self.restart = False
            except Exception as exc:
                problem = problem or f"controller reset error: {type(exc).__name__}: {exc}"
        if problem is None:
            u, problem = self._step(sp, pv, mv_now, rec)
        approved = None
        if u is not None:
            try:
                approved = self.guard.approve(u, mv_now, self.clock())
            except GuardRefused as exc:
                problem = f"guard: {exc}"
        if approved is None:
            return None, self._bad_sample(problem, mv_now)
        if not self.in_fallback:
            self.bad_in_row = 0
        status = "fallback pid" if self.in_fallback else "auto"
        if self.background is not None and self.background.compiled is not None:
            status += " (compiled)"
        return approved, status

    def _read_mode_and_mvs(self, dvs, rec: dict):
        """``(MVs read, MV problem, auto, mode problem, operator who asked for manual)`` of one sample's read
        ``dvs``; an operator's manual request applies only while the mode tag (if any) reads auto. Fills ``rec``."""
        c = self.config
        n = c.plant.n_inputs
        mv_now, mv_problem = np.full(n, np.nan), None
        for i, dv in enumerate(dvs[2 : 2 + n]):
            try:
                mv_now[i] = self._value(dv, f"MV {c.plant.input_names[i]}", c.mv_scales[i])
            except _Bad as exc:
                mv_problem = mv_problem or str(exc)
        auto, mode_problem = True, None
        if c.mode:
            try:
                auto = self._mode(dvs[2 + n])
            except _Bad as exc:
                mode_problem = str(exc)
        asked = self.request.user if self.request is not None and self.request.mode == "manual" else None
        if auto and asked and not mode_problem:  # an operator's manual (the mode tag's own manual wins)
            auto = False
        else:
            asked = None
        rec.update(mode="bad" if mode_problem else "auto" if auto else "manual", mv_read=mv_now)
        return mv_now, mv_problem, auto, mode_problem, asked

    def _step(self, sp, pv, mv_now, rec: dict):
        """``(input, None)`` from the controller's step (the fallback PID's in fallback), or ``(None, why)``; a
        controller failure is a bad sample, never a bad write. Puts the step's time [s] in ``rec``."""
        n = self.config.plant.n_inputs
        u, problem = None, None
        active = self.fallback_pid if self.in_fallback and self.fallback_pid is not None else None
        if self.in_fallback and active is None:
            return None, "fallback hold"
        t0 = time.perf_counter()
        try:
            u = np.asarray(
                (active or self.controller).step(np.array([sp]), np.array([pv]), u_prev=mv_now[None]),
                dtype=float,
            ).reshape(-1)
            if u.shape != (n,) or not np.all(np.isfinite(u)):
                raise ValueError(f"non-finite or misshaped input {u.tolist()}")
        except Exception as exc:  # a controller failure is a bad sample, never a bad write
            problem, u = f"controller error: {type(exc).__name__}: {exc}", None
        rec["step_time_s"] = time.perf_counter() - t0
        return u, problem

    def _bad_sample(self, problem: str, mv_now) -> str:
        """Count a sample with nothing to write; after ``fallback_after`` in a row enter the fallback (a PID
        started bumplessly from ``mv_now``, or hold). Returns the sample's status."""
        c = self.config
        if not self.in_fallback:
            self.bad_in_row += 1
        if self.bad_in_row >= c.fallback_after and not self.in_fallback:
            self.in_fallback = True
            if c.fallback == "pid":
                self.fallback_pid = PID.nominal_tuned(plant=c.plant)
                self.fallback_pid.reset(1, u_prev=mv_now[None])
        return (("fallback " + c.fallback + ": " if self.in_fallback else "hold: ") + problem)[:200]

    def _outside_text(self, mv, outside, written=None) -> str:
        c = self.config
        return "; ".join(
            f"{s.name} {mv[i]:g} {s.unit} outside [{c.low[i]:g}, {c.high[i]:g}]"
            + ("" if written is None else f", written {written[i]:g}")
            for i, s in enumerate(c.plant.inputs)
            if outside[i]
        )

    async def _write(self, approved: Approved | None, status: str) -> None:
        """The one write of a sample: the guard's approved MVs (none where ``approved`` is None), the status
        and the heartbeat, each as a Variant of its node's type, no timestamps. A refused tag: named
        :class:`ConfigurationError` where its status says so, else a lost connection (``UaStatusCodeError``)."""
        from asyncua import ua

        picks = [] if approved is None else list(zip(self._mv_index, approved.raw))
        sp = self._sp_to_write()
        if sp is not None:
            picks.append((1, sp))  # tags[1] is the SP
        for i, (_, _, role) in enumerate(self.tags):
            if role == "status":
                picks.append((i, status[:200]))
            elif role == "heartbeat":
                picks.append((i, self._heartbeat_value(self.types[i])))
        if not picks:
            return
        nodes = [self.nodes[i] for i, _ in picks]
        values = [ua.DataValue(ua.Variant(v, ua.VariantType[self.types[i]])) for i, v in picks]
        results = await asyncio.wait_for(
            self.client.write_values(nodes, values, raise_on_partial_error=False), self.config.timeout_s
        )
        for (i, _), result in zip(picks, results):
            if not result.is_good():
                key, node_id, _ = self.tags[i]
                if result.name in CONFIG_STATUS:
                    raise ConfigurationError(f"{key} = {node_id!r}: the server refuses the write ({result.name})")
                raise ua.UaStatusCodeError(result.value)
        if sp is not None:
            req, self._sp_request = self.request, None
            self._event(
                "set-point written",
                user=req.user if req else "?",
                setpoint=req.setpoint if req else None,
                id=req.id if req else "",
            )

    def _sp_to_write(self):
        """The raw value of a requested SP still to be written (its node's type), or None; a value the node cannot
        hold is refused (logged) and dropped."""
        if self._sp_request is None:
            return None
        c = self.config
        raw = _typed(c.sp_scale.to_raw(self._sp_request), self.types[1])
        if raw is None or not math.isclose(c.sp_scale.to_eng(raw), self._sp_request, rel_tol=1e-6, abs_tol=1e-9):
            self._event(
                "request refused",
                user=self.request.user if self.request else "?",
                id=self.request.id if self.request else "",
                error=f"set-point {self._sp_request:g} {c.plant.output.unit} cannot be held by the SP node "
                f"({self.types[1]} through scaling.sp)",
            )
            self._sp_request = None
            return None
        return raw

    def _heartbeat_value(self, vt: str):
        """The heartbeat as its node's type holds it, counting round within the type's range."""
        if vt in INT_RANGES:
            return self.heartbeat % (INT_RANGES[vt][1] + 1)
        return float(self.heartbeat % (2**24 if vt == "Float" else 2**53))

    def _log(self, rec: dict) -> None:
        append_text(self.config.log, json.dumps(_plain(rec), allow_nan=False) + "\n")

    def _event(self, event: str, **extra) -> None:
        self._log({"event": event, "time": time.time(), **extra})

    def _announce_start(self) -> None:
        """Log the start event, with notes on a period other than the class's ts and on security mode None."""
        c = self.config
        note = None
        if abs(c.period_s - c.plant.ts) > 1e-9 * c.plant.ts:
            note = (
                f"loop.period_s {c.period_s:g} s differs from the {c.plant.name}'s ts {c.plant.ts:g} s: the controller "
                "takes each sample as one ts (right for an accelerated plant-server; against a real plant, wrong), "
                "the rate limit counts wall-clock seconds"
            )
            self._note("period", note)
        self._event(
            "start",
            controller=c.controller,
            endpoint=c.endpoint,
            plant=c.plant.name,
            period_s=c.period_s,
            pid=os.getpid(),
            **({"requests": True} if c.requests else {}),
            **({"note": note} if note else {}),
        )
        if c.security_mode == "None":
            self._note(
                "security-none",
                f"security mode None on {c.endpoint}: no signing, no encryption (allowed on localhost only)",
            )

    async def run(self) -> int:
        """Run until ``stop_event`` is set or ``max_samples`` samples are done; returns the samples run.
        Raises :class:`ConfigurationError` after ``config_error_tries`` configuration errors in a row."""
        c = self.config
        self.restart = True
        self.started_at = time.time()
        backoff = c.reconnect_initial_s
        self._announce_start()
        k = 0
        config_errors = 0
        connected = False
        while not self.stop_event.is_set() and (not c.max_samples or k < c.max_samples):
            try:
                if not connected:
                    try:
                        await self._connect()
                    except ConfigurationError:
                        raise
                    except Exception as exc:
                        await self._disconnect()
                        self._event("connect failed", error=f"{type(exc).__name__}: {exc}"[:200], retry_in_s=backoff)
                        await self._wait(backoff)
                        backoff = min(2 * backoff, c.reconnect_max_s)
                        continue
                    connected, backoff = True, c.reconnect_initial_s
                    self.restart = True
                    self._event("connected", reconnects=self.reconnects)
                    next_due = time.perf_counter()
                rec = await self._sample(k, next_due)
            except ConfigurationError as exc:  # a tag named; bounded tries, then stop
                await self._disconnect()
                connected = False
                config_errors += 1
                self._event("configuration error", error=str(exc)[:300], tries=config_errors, of=c.config_error_tries)
                if config_errors >= c.config_error_tries:
                    self._event("stop", samples=k, overruns=self.overruns, reconnects=self.reconnects, error=str(exc))
                    raise
                await self._wait(backoff)
                backoff = min(2 * backoff, c.reconnect_max_s)
                continue
            except Exception as exc:  # lost connection, timeout: hold (no write), reconnect
                await self._disconnect()
                connected = False
                self.reconnects += 1
                self._event("disconnected", at_sample=k, error=f"{type(exc).__name__}: {exc}"[:200])
                continue
            config_errors = 0
            if self.background is not None and self.background.error and "compile" not in self._announced:
                self._announced.add("compile")
                rec["note"] = "compiled step unavailable, eager step runs: " + self.background.error[:150]
            next_due += c.period_s
            now = time.perf_counter()
            if now > next_due:  # overrun: skip the samples missed, never two writes in one period
                missed = int((now - next_due) // c.period_s) + 1
                self.overruns += 1
                rec["overrun"] = missed
                next_due += missed * c.period_s
            rec["overruns"] = self.overruns
            self._log(rec)
            k += 1
            self.samples = k
            await self._wait(next_due - time.perf_counter())
        await self._disconnect()
        self._event("stop", samples=k, overruns=self.overruns, reconnects=self.reconnects)
        return k

    async def _wait(self, seconds: float) -> None:
        if seconds <= 0:
            await asyncio.sleep(0)
            return
        try:
            await asyncio.wait_for(self.stop_event.wait(), seconds)
        except asyncio.TimeoutError:
            pass


async def serve(config: LoopConfig, controller=None, stop: asyncio.Event | None = None) -> ServeLoop:
    """Run the loop of ``config`` under its lock (ValueError if another serve holds it); returns the loop."""
    with LoopLock(config.log):
        loop = ServeLoop(config, controller, stop)
        await loop.run()
    return loop


# ------------------------------------------------------------------------------------------------ CLI


def configure_parser(p) -> None:
    p.add_argument(
        "--config",
        required=True,
        help="the loop's TOML file (endpoint, tags, limits, controller, "
        "security; see the README's 'Running against a plant')",
    )


def run(args) -> int:
    config = load_config(args.config)  # every key checked before anything connects

    async def main():
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, stop.set)  # finish no write, leave the MVs as they are
        done = await serve(config, stop=stop)
        print(
            f"ctxctrl serve: {done.samples} samples, {done.overruns} overruns, {done.reconnects} reconnects; "
            f"log {config.log}"
        )

    asyncio.run(main())
    return 0
