"""The OPC UA client loop of ``ctxctrl serve`` (:class:`ServeLoop`; :func:`serve` runs it under its lock).

Once a sample (``[loop] period_s`` wall seconds, by default the plant class's ``ts``) the loop reads the
measured output (PV), the set-point (SP), the mode and the inputs (MVs) in one read request, steps the
controller (any of :func:`ctxctrl.controllers.registry.make_controller`'s, behind the one ``reset`` / ``step``
interface) and writes the MVs with the status and heartbeat tags in **one** write request, each value as a
``ua.Variant`` of the node's own data type (checked at connect) and without timestamps.

**Every MV value written passes** :class:`~ctxctrl.apps.serve.guard.MVGuard` (the only source of the MV values
:meth:`ServeLoop._write` sends): finite, representable in the node's type, inside the configured (or the
class's) input range and, measured on the value the node will hold scaled back to engineering units, within
``rate_per_s`` times the wall-clock seconds since the previous write (at most one period) of the MV as read,
whatever the controller, the scaling or the server returned. ``docs/serve.md`` has the whole contract.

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
valid). A lock file beside the log (``<log>.lock``, ``flock``, :class:`~ctxctrl.apps.serve.lock.LoopLock`)
refuses a second ``serve`` on the same loop.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import time
import warnings

import numpy as np

from ...controllers.pid import PID
from ...core.safe_io import append_text
from .config import LoopConfig
from .controller import build_controller
from .guard import INT_RANGES, NUMERIC_TYPES, Approved, GuardRefused, MVGuard, Scale, _typed
from .lock import LoopLock
from .requests import OperatorRequest, _short, read_request, request_path

__all__ = ["ConfigurationError", "ServeLoop", "serve"]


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
