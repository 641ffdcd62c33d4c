"""A ``ctxctrl serve`` loop's ``loop.toml``, checked before anything connects: :func:`load_config` /
:func:`parse_config` give a :class:`LoopConfig` or a ValueError naming the first bad key and what is allowed.

Each table (``[server]``, ``[security]``, ``[plant]``, ``[tags]``, ``[scaling]``, ``[controller]``, ``[limits]``,
``[loop]``) is read by its own ``_parse_*`` helper; the README's "Running against a plant" lists the keys.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import urlparse

import numpy as np

from ... import plants as _plants
from ...controllers.registry import parse_controller_name
from ...core.safe_io import check_target, read_config
from .guard import Scale

__all__ = ["LoopConfig", "load_config", "parse_config", "LOCAL_HOSTS", "SECURITY_MODES", "FALLBACKS"]


LOCAL_HOSTS = ("127.0.0.1", "localhost", "::1")  #: hosts where security mode None is allowed
SECURITY_MODES = ("None", "Sign", "SignAndEncrypt")  #: OPC UA message security modes (policy Basic256Sha256)
FALLBACKS = ("hold", "pid")  #: safe actions after ``fallback_after`` bad samples
CONTROLLERS = ("contextual", "pid", "nmpc-id-<N>[-ekf|-of]")  #: controllers a loop can run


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
        :class:`~ctxctrl.apps.serve.guard.MVGuard` allows less when less time has passed since its last write)."""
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
