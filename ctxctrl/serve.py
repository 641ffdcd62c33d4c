"""``ctxctrl serve --config loop.toml``: a controller of ctxctrl against a real OPC UA server (asyncua).

Once a sample (the plant class's ``ts``, or ``[loop] period_s``) the loop reads the measured output (PV),
the set-point (SP), the mode and the inputs (MVs) in one read request, steps the controller (any of
:func:`ctxctrl.registry.make_controller`'s, behind the one ``reset`` / ``step`` interface), passes the
result through :func:`limit_move` (the class's input range and the rate-of-change limit: the one place an
input is bounded) and writes the MVs with the status and heartbeat tags in **one** write request, each value
as a ``ua.Variant`` of the node's own data type (read once at connect) and without timestamps.

Safety rules, in the order they are checked every sample:

- *manual* (mode tag false / 0): nothing but status and heartbeat is written; the controller is reset
  from the operator's MVs at every manual sample, so the return to *auto* is bumpless;
- a *bad* PV (stale: its source timestamp has not moved for ``stale_after_s``; not finite; bad quality)
  or SP: the MVs are held (not written); after ``fallback_after`` such samples in a row the loop enters
  *fallback* (``fallback = "hold"``: holds until the operator switches to manual and back; ``"pid"``: the
  class's nominal-tuned PID, reset bumpless from the MVs, drives the inputs whenever the PV is good). A
  controller that raises or returns a non-finite input counts like a bad PV;
- a lost connection: reconnects with exponential backoff, then starts again bumpless from the MVs it reads;
- a sample that ends after the next was due is an *overrun*: logged, counted, and the schedule skips ahead
  (never two writes in one sample period);
- SIGTERM / SIGINT: the loop finishes no write, disconnects and leaves the MVs as they were.

Every sample is one JSON line appended to the log (flushed per line, :func:`ctxctrl.safe_io.append_text`):
time, PV, SP, MVs read and written, mode, status, step time, overruns. A lock file beside the log
(``<log>.lock``, ``flock``) refuses a second ``serve`` on the same loop.

The contextual controller with ``compile = true`` starts on its eager step and compiles its AOTInductor
step in a background thread; when it is ready the next sample runs it on the same state (the eager and the
compiled step take and update the same fixed-shape state, :class:`ctxctrl.compiled.CompiledStep`): no stall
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
import tomllib
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import urlparse

import numpy as np

from . import plants as _plants
from .safe_io import append_text, check_target, make_folder

__all__ = [
    "LoopConfig",
    "load_config",
    "parse_config",
    "limit_move",
    "ServeLoop",
    "LoopLock",
    "serve",
    "configure_parser",
    "run",
    "LOCAL_HOSTS",
    "SECURITY_MODES",
    "FALLBACKS",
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
        return raw * self.gain + self.offset

    def to_raw(self, eng: float) -> float:
        return (eng - self.offset) / self.gain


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
    rate_per_s: np.ndarray = None  #: largest change of each input per second of plant time
    period_s: float = 1.0  #: wall seconds per sample (the class's ts; less for accelerated trials)
    stale_after_s: float = 3.0  #: a PV whose source timestamp has not moved this long is stale [s wall]
    fallback_after: int = 5  #: bad samples in a row before the fallback
    fallback: str = "hold"  #: "hold" or "pid"
    timeout_s: float = 4.0  #: request timeout [s]
    reconnect_initial_s: float = 0.5  #: first pause before a reconnect [s], doubled up to reconnect_max_s
    reconnect_max_s: float = 10.0
    log: Path = Path("serve.jsonl")  #: JSONL log, appended per sample; the lock file is <log>.lock
    max_samples: int = 0  #: stop after this many samples (0: run until SIGTERM/SIGINT)
    security_mode: str = "None"
    certificate: str | None = None
    private_key: str | None = None
    server_certificate: str | None = None
    username: str | None = None
    password: str | None = None

    @property
    def max_step(self) -> np.ndarray:
        """Largest change of each input in one sample: the rate limit times the class's sample time."""
        return self.rate_per_s * self.plant.ts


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


def parse_config(table: dict, base: Path | None = None) -> LoopConfig:
    """A :class:`LoopConfig` from a parsed TOML table; ValueError naming the first bad key. Nothing connects."""
    base = Path(base or ".")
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
    endpoint = _get(table, "server", "endpoint", str, required=True)
    url = urlparse(endpoint)
    if url.scheme != "opc.tcp" or not url.hostname:
        raise _bad("server.endpoint", f"must be opc.tcp://host:port[/path]; got {endpoint!r}")
    try:
        url.port
    except ValueError:
        raise _bad("server.endpoint", f"has a bad port: {endpoint!r}") from None
    try:
        plant = _plants.get(_get(table, "plant", "class", str, _plants.DEFAULT))
    except ValueError as exc:
        raise _bad("plant.class", str(exc)) from None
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
    scaling = table.get("scaling", {})
    pv_scale = _scale("scaling.pv", scaling.get("pv"), plant.output)
    sp_scale = _scale("scaling.sp", scaling.get("sp"), plant.output)
    mv_list = scaling.get("mvs")
    if mv_list is not None and (not isinstance(mv_list, list) or len(mv_list) != n):
        raise _bad("scaling.mvs", f"must list {n} tables (gain, offset, unit), one per input")
    mv_scales = tuple(
        _scale(f"scaling.mvs[{i}]", None if mv_list is None else mv_list[i], s) for i, s in enumerate(plant.inputs)
    )

    name = _get(table, "controller", "name", str, "pid")
    from .registry import parse_controller_name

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

    low = _vector("limits.low", table.get("limits", {}).get("low"), n, plant.input_low)
    high = _vector("limits.high", table.get("limits", {}).get("high"), n, plant.input_high)
    if np.any(low < plant.input_low) or np.any(high > plant.input_high) or np.any(low >= high):
        raise _bad(
            "limits.low" if np.any(low < plant.input_low) or np.any(low >= high) else "limits.high",
            f"must lie within the {plant.name}'s input range [{plant.input_low.tolist()}, "
            f"{plant.input_high.tolist()}] with low < high; got {low.tolist()}, {high.tolist()}",
        )
    rate = _get(table, "limits", "rate_per_s", object, required=True)
    rate = _vector("limits.rate_per_s", rate, n, None)
    if np.any(rate <= 0):
        raise _bad("limits.rate_per_s", f"must be > 0 (input units per second); got {rate.tolist()}")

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
    log = Path(_get(table, "loop", "log", str, "serve.jsonl"))
    log = log if log.is_absolute() else base / log
    try:
        check_target(log)
    except ValueError as exc:
        raise _bad("loop.log", str(exc)) from None
    timeout = _positive("server.timeout_s", _get(table, "server", "timeout_s", float, 4.0))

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
        if url.hostname not in LOCAL_HOSTS:
            raise _bad(
                "security.mode",
                f"None (no signing, no encryption) is allowed only on localhost; the "
                f"endpoint's host is {url.hostname}: use Sign or SignAndEncrypt",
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
    return LoopConfig(
        endpoint=endpoint,
        plant=plant,
        pv=pv,
        sp=sp,
        mvs=mvs,
        **optional,
        pv_scale=pv_scale,
        sp_scale=sp_scale,
        mv_scales=mv_scales,
        controller=name,
        checkpoint=checkpoint,
        compile=compile_,
        constants=dict(constants),
        low=low,
        high=high,
        rate_per_s=rate,
        period_s=period,
        stale_after_s=stale,
        fallback_after=fallback_after,
        fallback=fallback,
        timeout_s=timeout,
        reconnect_initial_s=r0,
        reconnect_max_s=r1,
        log=log,
        max_samples=max_samples,
        security_mode=mode,
        **files,
        username=username,
        password=password,
    )


def load_config(path) -> LoopConfig:
    """:func:`parse_config` of the TOML file ``path`` (relative paths inside it are relative to its folder)."""
    from .safe_io import read_text

    path = Path(path)
    try:
        table = tomllib.loads(read_text(path, limit=1 << 20))
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path} is not valid TOML: {exc}") from None
    return parse_config(table, base=path.parent)


# ------------------------------------------------------------------------------------------------ limits


def limit_move(u, u_last, low, high, max_step) -> np.ndarray:
    """The input actually written: ``u (n_u,)`` moved at most ``max_step`` from ``u_last`` (the MVs now) and
    kept inside ``[low, high]``; a non-finite entry holds ``u_last``. Every write of :class:`ServeLoop` goes
    through here. The range wins over the rate: an MV found outside its range is brought inside at once.

    >>> limit_move([500.0, 100.0], [200.0, 100.0], [0, 0], [400, 400], [5.0, 5.0]).tolist()
    [205.0, 100.0]
    """
    u, u_last = np.asarray(u, dtype=float), np.asarray(u_last, dtype=float)
    u = np.where(np.isfinite(u), u, u_last)
    u = np.clip(u, u_last - max_step, u_last + max_step)
    return np.clip(u, low, high)


# ------------------------------------------------------------------------------------------------ controller


class _BackgroundCompiled:
    """Stands in for the contextual controller's compiled step while it compiles in a thread: runs the eager
    step on the same fixed-shape state until the compiled one is ready, then the compiled one."""

    def __init__(self, model, batch: int):
        from .compiled import CompiledStep

        self.model, self.compiled, self.error = model, None, None

        def build():
            try:
                self.compiled = CompiledStep(model, batch)
            except Exception as exc:  # no compiler: eager forever, said once in the log
                self.error = f"{type(exc).__name__}: {exc}"

        self.thread = threading.Thread(target=build, name="ctxctrl-compile", daemon=True)
        self.thread.start()

    def __call__(self, e, u_prev, state):
        if self.compiled is not None:
            return self.compiled(e, u_prev, state)
        return self.model.step(e, u_prev, state)


def build_controller(config: LoopConfig):
    """``(controller, background)``: the configured controller (batch 1) and, for the contextual one with
    ``compile``, the background compilation it hands over to (else None)."""
    from .registry import make_controller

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


# ------------------------------------------------------------------------------------------------ loop


class _Bad(Exception):
    """A sample whose PV or SP cannot be used (the reason is the message)."""


class ServeLoop:
    """The OPC UA client loop of one controller (see the module's docstring); ``await loop.run()``."""

    def __init__(self, config: LoopConfig, controller=None, stop: asyncio.Event | None = None):
        self.config = config
        if controller is None:
            controller, self.background = build_controller(config)
        else:
            self.background = None
        self.controller = controller
        self.stop_event = stop or asyncio.Event()
        self.fallback_pid = None
        self.samples = self.overruns = self.reconnects = self.writes = 0
        self.bad_in_row = 0
        self.in_fallback = False
        self.heartbeat = 0
        self._pv_stamp = None
        self._pv_stamp_seen = None
        self._announced = set()

    # ---- connection
    async def _connect(self):
        from asyncua import Client, ua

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
        try:
            self.client = client
            self.n_pv, self.n_sp = client.get_node(c.pv), client.get_node(c.sp)
            self.n_mvs = [client.get_node(m) for m in c.mvs]
            self.n_mode = client.get_node(c.mode) if c.mode else None
            self.n_status = client.get_node(c.status) if c.status else None
            self.n_heartbeat = client.get_node(c.heartbeat) if c.heartbeat else None
            # each written node's own data type, read once: values go out as Variants of it
            self.mv_types = [await n.read_data_type_as_variant_type() for n in self.n_mvs]
            self.status_type = await self.n_status.read_data_type_as_variant_type() if self.n_status else None
            self.hb_type = await self.n_heartbeat.read_data_type_as_variant_type() if self.n_heartbeat else None
            self.read_nodes = [self.n_pv, self.n_sp, *self.n_mvs] + ([self.n_mode] if self.n_mode else [])
            if self.n_heartbeat is not None:
                value = (await self.n_heartbeat.read_data_value()).Value.Value
                self.heartbeat = int(value) if isinstance(value, (int, float)) and math.isfinite(value) else 0
            self._variant = ua.Variant
            self._datavalue = ua.DataValue
        except BaseException:
            await client.disconnect()
            raise
        return client

    async def _disconnect(self):
        client, self.client = getattr(self, "client", None), None
        if client is not None:
            try:
                await asyncio.wait_for(client.disconnect(), self.config.timeout_s)
            except Exception:
                pass

    # ---- one sample
    def _value(self, dv, what: str, scale: Scale, check_stale: bool = False) -> float:
        if dv.StatusCode is not None and not dv.StatusCode.is_good():
            raise _Bad(f"{what} bad quality ({dv.StatusCode.name})")
        raw = dv.Value.Value if dv.Value is not None else None
        if isinstance(raw, bool) or not isinstance(raw, (int, float)) or not math.isfinite(raw):
            raise _Bad(f"{what} not a finite number ({raw!r})")
        if check_stale:
            stamp = dv.SourceTimestamp or dv.ServerTimestamp
            now = time.monotonic()
            if stamp is None:
                self._note("pv-no-timestamp", "the PV carries no timestamp: staleness is not checked")
            elif stamp != self._pv_stamp:
                self._pv_stamp, self._pv_stamp_seen = stamp, now
            elif now - self._pv_stamp_seen > self.config.stale_after_s:
                raise _Bad(f"{what} stale (unchanged for {now - self._pv_stamp_seen:.3g} s)")
        return scale.to_eng(float(raw))

    def _note(self, key: str, text: str) -> None:
        if key not in self._announced:
            self._announced.add(key)
            warnings.warn(text, stacklevel=2)

    def _reset_controllers(self, u: np.ndarray) -> None:
        """Bumpless (re)start: every controller from the MVs as they are now."""
        self.controller.reset(1, u_prev=u[None])
        if self.fallback_pid is not None:
            self.fallback_pid.reset(1, u_prev=u[None])

    async def _sample(self, k: int, t_due: float) -> dict:
        c = self.config
        t_read = time.perf_counter()
        dvs = await asyncio.wait_for(self.client.read_attributes(self.read_nodes), c.timeout_s)
        n = c.plant.n_inputs
        mv_now = []
        for i, dv in enumerate(dvs[2 : 2 + n]):
            try:
                mv_now.append(self._value(dv, f"MV {c.plant.input_names[i]}", c.mv_scales[i]))
            except _Bad:
                mv_now.append(float("nan"))
        mv_now = np.array(mv_now)
        auto = True
        if self.n_mode is not None:
            mode_value = dvs[-1].Value.Value if dvs[-1].Value is not None else None
            auto = bool(mode_value) if isinstance(mode_value, (bool, int, float)) else False
        rec = {"k": k, "time": time.time(), "mode": "auto" if auto else "manual", "mv_read": mv_now.tolist()}
        pv = sp = None
        problem = None
        try:
            pv = self._value(dvs[0], "PV", c.pv_scale, check_stale=True)
            sp = self._value(dvs[1], "SP", c.sp_scale)
        except _Bad as exc:
            problem = str(exc)
        rec.update(pv=pv, sp=sp)
        write = None
        step_time = None
        if not np.all(np.isfinite(mv_now)):
            status = "hold: MV read bad"
            self.restart = True
        elif not auto:
            status = "manual"
            self.in_fallback, self.bad_in_row, self.restart = False, 0, True  # leaving manual resets the fallback
        else:
            if self.restart:  # bumpless: connect, reconnect, back from manual
                self._reset_controllers(mv_now)
                self.restart = False
            u = None
            if problem is None:
                active = self.fallback_pid if self.in_fallback and self.fallback_pid is not None else None
                if self.in_fallback and active is None:
                    problem = "fallback hold"
                else:
                    ctrl = active or self.controller
                    t0 = time.perf_counter()
                    try:
                        u = np.asarray(
                            ctrl.step(np.array([sp]), np.array([pv]), u_prev=mv_now[None]), dtype=float
                        ).reshape(-1)
                        if u.shape != (n,) or not np.all(np.isfinite(u)):
                            raise ValueError(f"non-finite or misshaped input {u.tolist()}")
                    except Exception as exc:  # a controller failure is a bad sample, never a bad write
                        problem, u = f"controller error: {type(exc).__name__}: {exc}"[:200], None
                    step_time = time.perf_counter() - t0
            if u is None:
                if not self.in_fallback:
                    self.bad_in_row += 1
                if self.bad_in_row >= c.fallback_after and not self.in_fallback:
                    self.in_fallback = True
                    if c.fallback == "pid":
                        from .controllers.pid import PID

                        self.fallback_pid = PID.nominal_tuned(plant=c.plant)
                        self.fallback_pid.reset(1, u_prev=mv_now[None])
                status = ("fallback " + c.fallback + ": " if self.in_fallback else "hold: ") + str(problem)
            else:
                if not self.in_fallback:
                    self.bad_in_row = 0
                write = limit_move(u, mv_now, c.low, c.high, c.max_step)
                status = "fallback pid" if self.in_fallback else "auto"
                if write is not None and self.background is not None and self.background.compiled is not None:
                    status += " (compiled)"
        self.heartbeat += 1
        nodes, values = [], []
        if write is not None:
            for node, vt, scale, value in zip(self.n_mvs, self.mv_types, c.mv_scales, write):
                nodes.append(node)
                values.append(self._datavalue(self._variant(_as_type(scale.to_raw(value), vt), vt)))
        if self.n_status is not None:
            nodes.append(self.n_status)
            values.append(self._datavalue(self._variant(status[:200], self.status_type)))
        if self.n_heartbeat is not None:
            nodes.append(self.n_heartbeat)
            values.append(self._datavalue(self._variant(_as_type(self.heartbeat, self.hb_type), self.hb_type)))
        if nodes:  # the one write of this sample: MVs, status and heartbeat together, no timestamps
            await asyncio.wait_for(self.client.write_values(nodes, values), c.timeout_s)
        t_write = time.perf_counter()
        if write is not None:
            self.writes += 1
        rec.update(
            mv=None if write is None else write.tolist(),
            status=status,
            fallback=self.in_fallback,
            step_time_s=step_time,
            latency_s=t_write - t_read,
            late_s=max(0.0, t_read - t_due),
        )
        return rec

    def _log(self, rec: dict) -> None:
        append_text(self.config.log, json.dumps(rec, allow_nan=False, default=_jsonable) + "\n")

    def _event(self, event: str, **extra) -> None:
        self._log({"event": event, "time": time.time(), **extra})

    async def run(self) -> int:
        """Run until ``stop_event`` is set, ``max_samples`` samples are done; returns the samples run."""
        c = self.config
        self.restart = True
        backoff = c.reconnect_initial_s
        self._event(
            "start",
            controller=c.controller,
            endpoint=c.endpoint,
            plant=c.plant.name,
            period_s=c.period_s,
            pid=os.getpid(),
        )
        if c.security_mode == "None":
            self._note(
                "security-none",
                f"security mode None on {c.endpoint}: no signing, no encryption (allowed on localhost only)",
            )
        k = 0
        connected = False
        while not self.stop_event.is_set() and (not c.max_samples or k < c.max_samples):
            if not connected:
                try:
                    await self._connect()
                    connected, backoff = True, c.reconnect_initial_s
                    self.restart = True
                    self._event("connected", reconnects=self.reconnects)
                    next_due = time.perf_counter()
                except Exception as exc:
                    await self._disconnect()
                    self._event("connect failed", error=f"{type(exc).__name__}: {exc}"[:200], retry_in_s=backoff)
                    await self._wait(backoff)
                    backoff = min(2 * backoff, c.reconnect_max_s)
                    continue
            try:
                rec = await self._sample(k, next_due)
            except Exception as exc:  # lost connection, timeout, refused write: hold (no write), reconnect
                await self._disconnect()
                connected = False
                self.reconnects += 1
                self._event("disconnected", at_sample=k, error=f"{type(exc).__name__}: {exc}"[:200])
                continue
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


def _as_type(value, vt):
    """``value`` as the Python type a variant of ``vt`` holds (ints for integer nodes, floats otherwise)."""
    name = getattr(vt, "name", "")
    if "Int" in name or name == "Byte" or name == "SByte":
        return int(round(value))
    if name == "Boolean":
        return bool(value)
    if name == "String":
        return str(value)
    return float(value)


def _jsonable(value):
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    return str(value)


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
