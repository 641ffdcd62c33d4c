"""A ``ctxctrl serve`` log (JSONL) followed from its end, as a table, the loop's state and a Plotly figure (no
Streamlit here).

:class:`ServeLogTail` reads a log the way a Live page needs it, in bounded time and memory whatever its size:
the first look reads blocks from the end until it holds the last ``max_samples`` samples (and looks further
back, within :data:`START_SEARCH_BYTES`, for the loop's last ``start`` event), later looks parse only the bytes
appended since. It reads defensively: regular files only (never a link or a FIFO), a line longer than
``MAX_SIZE["log_line_bytes"]``, cut or garbled skipped, a value that is not a number (``null``, or ``"nan"`` /
``"inf"`` as ``serve`` logs non-finite values) read as NaN or ±inf. :func:`loop_state` says in words whether the
loop is running, stopped, disconnected, holding, in fallback or silent; :func:`serve_figure` draws PV and SP,
the MVs, and marks manual samples, holds and fallbacks. :func:`read_serve_log` is the one-shot form.

Operator requests (manual/auto, a set-point) are the one thing a page may send a loop, and only through
:func:`send_request`: it needs an :func:`operator` (an authenticated user: a page without authentication
configured has none and shows no control) and a loop that reads requests (``[loop] requests = true``, announced
in its ``start`` event); it writes the request file beside the log
(:func:`ctxctrl.apps.serve.requests.write_request`), and the loop applies it within its own rules and logs who
asked (:func:`request_outcome` reads what it did).
"""

from __future__ import annotations

import json
import math
import os
import time
from collections import deque
from dataclasses import dataclass

import numpy as np
import pandas as pd

from ..core.safe_io import open_regular, parse_json
from ..core.validation import MAX_SIZE
from .. import plants as _plants
from .serve.requests import OperatorRequest, read_request, write_request

__all__ = [
    "ServeLogTail",
    "LoopState",
    "loop_state",
    "read_serve_log",
    "serve_figure",
    "LIVE_COLUMNS",
    "MAX_WINDOW",
    "BLOCK_BYTES",
    "START_SEARCH_BYTES",
    "LOG_FOLDER_ENV",
    "log_folder",
    "resolve_log",
    "operator",
    "accepts_requests",
    "send_request",
    "request_outcome",
]

#: columns of a tail's frame (plus one ``MV <i>`` / ``MV <i> read`` per input)
LIVE_COLUMNS = [
    "k",
    "time",
    "PV",
    "SP",
    "mode",
    "status",
    "fallback",
    "held",
    "step_time_s",
    "latency_s",
    "overrun",
    "overruns",
]
MAX_WINDOW = 5000  #: the most samples a tail keeps
MAX_EVENTS = 200  #: the most events a tail keeps (the latest)
MAX_MVS = 8  #: MVs read from a sample (a longer list is cut)
BLOCK_BYTES = 1 << 16  #: one read from the file [bytes]
START_SEARCH_BYTES = 64 << 20  #: how far before the sample window the last ``start`` event is looked for [bytes]
#: appended bytes beyond which a refresh reads the file from its end again instead of parsing them all
REREAD_BEYOND_BYTES = 16 << 20
_NUMBER_WORDS = {"nan": np.nan, "inf": np.inf, "-inf": -np.inf, "infinity": np.inf, "-infinity": -np.inf}


def _number(value) -> float:
    """A logged number as a float: ``"nan"``/``"inf"``/``"-inf"`` (serve's non-finite values) as such; ``null``,
    a boolean or anything else as NaN."""
    if isinstance(value, bool):
        return np.nan
    if isinstance(value, (int, float)):
        return float(value)
    if isinstance(value, str):
        return _NUMBER_WORDS.get(value.strip().lower(), np.nan)
    return np.nan


def _refuse(word: str):
    raise ValueError(f"{word} is not a JSON number")


def _finite(value) -> bool:
    """False for a float beyond the float range (``1e400`` parses as inf), at the top or in a top-level list."""
    items = value if isinstance(value, list) else (value,)
    return all(not isinstance(v, float) or math.isfinite(v) for v in items)


def _record(raw: bytes) -> dict | None:
    """One line of the log as a dict, None for a line that is empty, too long, garbled, not an object or holding a
    number beyond the float range. A line with fewer brackets than ``MAX_SIZE["json_depth"]`` cannot nest deeper
    and is parsed at once; any other goes through :func:`ctxctrl.core.safe_io.parse_json`'s checks."""
    if not raw.strip() or len(raw) > MAX_SIZE["log_line_bytes"]:
        return None
    try:
        if raw.count(b"{") + raw.count(b"[") <= MAX_SIZE["json_depth"] and len(raw) < 4096:
            value = json.loads(raw, parse_constant=_refuse)
        else:
            value = parse_json(raw)
    except (ValueError, UnicodeDecodeError, RecursionError):
        return None
    if not isinstance(value, dict) or not all(_finite(v) for v in value.values()):
        return None
    return value


def _sample_row(rec: dict) -> dict:
    """A sample record as a row of :data:`LIVE_COLUMNS` (and its MVs)."""
    mv = rec.get("mv") if isinstance(rec.get("mv"), list) else None
    read = rec.get("mv_read") if isinstance(rec.get("mv_read"), list) else []
    row = {
        "k": _number(rec.get("k")),
        "time": _number(rec.get("time")),
        "PV": _number(rec.get("pv")),
        "SP": _number(rec.get("sp")),
        "mode": str(rec.get("mode", ""))[:20],
        "status": str(rec.get("status", ""))[:200],
        "fallback": rec.get("fallback") is True,
        "held": mv is None,
        "step_time_s": _number(rec.get("step_time_s")),
        "latency_s": _number(rec.get("latency_s")),
        "overrun": _number(rec.get("overrun", 0)),
        "overruns": _number(rec.get("overruns")),
    }
    for i, v in enumerate(read[:MAX_MVS]):
        row[f"MV {i} read"] = _number(v)
        row[f"MV {i}"] = _number(mv[i]) if mv and i < len(mv) else np.nan
    return row


def _is_sample(rec: dict) -> bool:
    return "event" not in rec and ("k" in rec or "pv" in rec)


class ServeLogTail:
    """The last ``max_samples`` samples and the latest events of a serve log, kept up to date by :meth:`refresh`.

    The first refresh (and one after the file was replaced or truncated) reads from the end; every later one
    parses only what was appended since (at most :data:`REREAD_BEYOND_BYTES`; more, and the end is read again).
    Memory is bounded by ``max_samples`` rows and :data:`MAX_EVENTS` events, never by the file.

    Examples
    --------
    >>> tail = ServeLogTail("serve.jsonl", max_samples=600)
    >>> frame, events = tail.refresh()  # doctest: +SKIP
    """

    def __init__(self, path, max_samples: int = 600):
        if not 1 <= int(max_samples) <= MAX_WINDOW:
            raise ValueError(f"max_samples must lie in [1, {MAX_WINDOW}]; got {max_samples}")
        self.path, self.max_samples = str(path), int(max_samples)
        self._reset(None)

    def _reset(self, identity) -> None:
        self._identity = identity  # (device, inode) of the file read
        self._offset = 0  # bytes parsed: the end of the last complete line
        self._rows: deque[dict] = deque(maxlen=self.max_samples)
        self._events: deque[dict] = deque(maxlen=MAX_EVENTS)
        self._last: dict | None = None  # the last record (sample or event), for the loop's state
        self._start: dict | None = None  # the last start event
        self._frame: pd.DataFrame | None = None  # the frame of the kept rows, as last built
        self._new = 0  # rows kept since the frame was built
        self.lines = self.foreign = 0  # complete lines parsed, and those that are not a serve log's
        self.bytes_read = 0  # read from the file by the last refresh

    @property
    def exists(self) -> bool:
        """Whether the last refresh found the file."""
        return self._identity is not None

    @property
    def is_serve_log(self) -> bool:
        """False when the file holds lines of which none is a serve log's sample or event."""
        return not self.lines or self.lines > self.foreign

    @property
    def start(self) -> dict:
        """The loop's last ``start`` event ({} if none was found)."""
        return dict(self._start or {})

    @property
    def last(self) -> dict | None:
        """The log's last record, a sample or an event."""
        return self._last

    @property
    def events(self) -> list[dict]:
        return list(self._events)

    def frame(self) -> pd.DataFrame:
        """The kept samples, one row each (:data:`LIVE_COLUMNS`), ``time`` as datetimes; built anew only from the
        rows appended since the last call."""
        if self._frame is not None and not self._new:
            return self._frame
        if self._frame is None or not len(self._frame) or self._new >= len(self._rows):
            self._frame = self._to_frame(list(self._rows))
        else:
            new = self._to_frame(list(self._rows)[-self._new :])
            self._frame = pd.concat([self._frame, new], ignore_index=True).iloc[-self.max_samples :]
            self._frame = self._frame.reset_index(drop=True)
        self._new = 0
        return self._frame

    @staticmethod
    def _to_frame(rows: list[dict]) -> pd.DataFrame:
        frame = pd.DataFrame(rows, columns=None if rows else LIVE_COLUMNS)
        if len(frame):
            frame["time"] = pd.to_datetime(frame["time"], unit="s", errors="coerce")
        return frame

    def refresh(self) -> tuple[pd.DataFrame, list[dict]]:
        """Read what is new in the file; ``(samples, events)``. A missing file gives an empty frame; a link, a
        FIFO or a folder raises :class:`ctxctrl.core.safe_io.BadFileError`."""
        self.bytes_read = 0
        try:
            fd = open_regular(self.path)
        except FileNotFoundError:
            self._reset(None)
            return self.frame(), self.events
        try:
            st = os.fstat(fd)
            identity = (st.st_dev, st.st_ino)
            new = st.st_size - self._offset
            if identity != self._identity or new < 0 or new > REREAD_BEYOND_BYTES:
                self._reset(identity)
                self._read_end(fd, st.st_size)
            elif new:
                self._read_appended(fd, st.st_size)
        finally:
            os.close(fd)
        return self.frame(), self.events

    def _take(self, rec: dict | None) -> None:
        """A record in the file's order (appended data)."""
        self.lines += 1
        if rec is None or not (_is_sample(rec) or isinstance(rec.get("event"), str)):
            self.foreign += 1
            return
        self._last = rec
        if _is_sample(rec):
            self._rows.append(_sample_row(rec))
            self._new += 1
            return
        self._events.append(rec)
        if rec["event"] == "start":
            self._start = rec

    def _read_appended(self, fd: int, size: int) -> None:
        data = os.pread(fd, size - self._offset, self._offset)
        self.bytes_read += len(data)
        end = data.rfind(b"\n") + 1  # a last line without its newline is still being written: the next refresh
        for raw in data[:end].split(b"\n")[:-1]:
            self._take(_record(raw))
        self._offset += end

    def _lines_backwards(self, fd: int, size: int):
        """``(line, its offset)`` of the complete lines before ``size``, last first; a line longer than the limit
        is given as b"" (skipped) without being held whole."""
        max_line = MAX_SIZE["log_line_bytes"]
        pos, tail, too_long = size, b"", False
        while pos > 0:
            n = min(BLOCK_BYTES, pos)
            pos -= n
            block = os.pread(fd, n, pos)
            self.bytes_read += len(block)
            pieces = (block + tail).split(b"\n")
            tail = pieces[0]  # the start of a line that began before this block
            offset = pos + len(tail) + 1
            starts = []
            for piece in pieces[1:]:
                starts.append(offset)
                offset += len(piece) + 1
            for i in range(len(pieces) - 1, 0, -1):
                if too_long:  # the rest of a line already given as too long
                    too_long = False
                    continue
                yield pieces[i], starts[i - 1]
            if len(tail) > max_line:
                yield b"", pos
                tail, too_long = b"", True
        if tail and not too_long:
            yield tail, 0

    def _read_end(self, fd: int, size: int) -> None:
        last_block = os.pread(fd, min(BLOCK_BYTES, size), size - min(BLOCK_BYTES, size)) if size else b""
        cut = last_block.rfind(b"\n")
        if cut < 0 and size > BLOCK_BYTES:  # a last line longer than a block, still being written: skip it
            end = self._line_end_before(fd, size)
        else:
            end = size - len(last_block) + cut + 1 if cut >= 0 else 0
        self._offset = end
        rows, events, last, before = [], [], None, 0
        for raw, before in self._lines_backwards(fd, end):
            rec = _record(raw)
            self.lines += 1
            if rec is None or not (_is_sample(rec) or isinstance(rec.get("event"), str)):
                self.foreign += 1
                continue
            last = last or rec
            if _is_sample(rec):
                rows.append(_sample_row(rec))
            else:
                if len(events) < MAX_EVENTS:
                    events.append(rec)
                if rec["event"] == "start" and self._start is None:
                    self._start = rec
            if len(rows) >= self.max_samples:
                break
        else:
            before = 0
        if self._start is None and before > 0:  # the window is full: look further back for the start event only
            self._start = self._find_start(fd, before)
        self._rows.extend(reversed(rows))
        self._new = len(self._rows)
        self._events.extend(reversed(events))
        self._last = last

    def _find_start(self, fd: int, end: int) -> dict | None:
        """The last ``start`` event before ``end``, searched backwards in blocks for the word (no other line is
        parsed) over at most :data:`START_SEARCH_BYTES`."""
        word, pos, limit = b'"start"', end, max(0, end - START_SEARCH_BYTES)
        overlap = b""
        while pos > limit:
            n = min(BLOCK_BYTES, pos - limit)
            pos -= n
            block = os.pread(fd, n, pos) + overlap
            self.bytes_read += n
            at = block.rfind(word)
            while at >= 0:
                rec = _record(self._line_at(fd, pos + at))
                if rec is not None and rec.get("event") == "start":
                    return rec
                at = block.rfind(word, 0, at)
            overlap = block[: len(word)]
        return None

    def _line_at(self, fd: int, at: int) -> bytes:
        """The line holding the byte at offset ``at`` (b"" if it is longer than the limit)."""
        max_line = MAX_SIZE["log_line_bytes"]
        lo = max(0, at - max_line)
        before = os.pread(fd, at - lo, lo)
        after = os.pread(fd, max_line, at)
        self.bytes_read += len(before) + len(after)
        first, cut = before.rfind(b"\n") + 1, after.find(b"\n")
        if (first == 0 and lo > 0) or cut < 0:
            return b""
        return before[first:] + after[:cut]

    def _line_end_before(self, fd: int, size: int) -> int:
        """The offset after the last newline of the file (0 if it has none), searched backwards in blocks."""
        pos = size
        while pos > 0:
            n = min(BLOCK_BYTES, pos)
            pos -= n
            block = os.pread(fd, n, pos)
            self.bytes_read += len(block)
            cut = block.rfind(b"\n")
            if cut >= 0:
                return pos + cut + 1
        return 0


def read_serve_log(path, max_samples: int = MAX_WINDOW) -> tuple[pd.DataFrame, list[dict]]:
    """``(samples, events)`` of a serve log read once from its end (:class:`ServeLogTail`): one row per logged
    sample (the last ``max_samples``) and the latest events (start, connected, disconnected, stop). A missing file
    gives an empty frame; a link or FIFO a BadFileError."""
    return ServeLogTail(path, max_samples).refresh()


@dataclass(frozen=True)
class LoopState:
    """What a serve loop is doing, from its log: ``state`` one word, ``detail`` a sentence, ``colour`` for the
    page (green running, orange holding/manual/disconnected/silent, red fallback/stopped with an error, grey
    stopped)."""

    state: str
    detail: str
    colour: str

    @property
    def running(self) -> bool:
        return self.state in ("running", "holding", "fallback", "manual")


def loop_state(tail: ServeLogTail, now: float | None = None) -> LoopState:
    """The loop's state from the log's last record: ``stopped`` after a ``stop`` event, ``disconnected`` after a
    lost connection or a failed connect, ``silent`` when nothing was logged for longer than five periods (at
    least 10 s: the loop or its machine may be gone), else that of its last sample (``running``, ``manual``,
    ``holding``, ``fallback``); ``no samples`` for an empty or missing log."""
    last = tail.last
    if last is None:
        return LoopState("no samples", "nothing logged yet", "grey")
    now = time.time() if now is None else now
    event = last.get("event")
    if event == "stop":
        error = last.get("error")
        words = f"after {int(_number(last.get('samples')) or 0)} samples" if "samples" in last else ""
        return LoopState(
            "stopped",
            "the loop stopped " + words + (f" with an error: {str(error)[:200]}" if error else ""),
            "red" if error else "grey",
        )
    if event in ("disconnected", "connect failed", "configuration error"):
        what = str(last.get("error", ""))[:200]
        return LoopState("disconnected", f"{event}, reconnecting: {what}" if what else event, "orange")
    period = _number(tail.start.get("period_s"))
    allowed = max(10.0, 5 * period) if np.isfinite(period) else 10.0
    at = _number(last.get("time"))
    if np.isfinite(at) and now - at > allowed:
        return LoopState(
            "silent",
            f"nothing logged for {now - at:.0f} s (more than {allowed:g} s): the loop may have died without its stop "
            "event, or its clock differs from this machine's",
            "orange",
        )
    if event is not None:  # start, connected: no sample yet
        return LoopState("starting", f"{event}: no sample since", "orange")
    status = str(last.get("status", ""))
    if last.get("fallback") is True:
        return LoopState("fallback", status, "red")
    if str(last.get("mode", "")) == "manual":
        return LoopState("manual", status, "orange")
    if not isinstance(last.get("mv"), list):
        return LoopState("holding", status, "orange")
    return LoopState("running", status, "green")


def serve_figure(frame: pd.DataFrame, plant, min_span: float | None = None):
    """PV and SP (top) of a loop of the PlantClass ``plant``, the MVs as written (bottom; read values dotted where
    nothing was written), with manual samples shaded grey and fallbacks red; the inputs' bounds as dotted lines.
    ``min_span``: the PV axis spans at least this much (default 1 % of the class's set-point range), so a steady PV
    is not magnified into noise."""
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    cls = _plants.require(plant, "serve_figure")
    y = f"{cls.output.name} [{cls.output.unit}]"
    fig = make_subplots(rows=2, cols=1, shared_xaxes=True, vertical_spacing=0.08, subplot_titles=(y, "inputs"))
    if not len(frame):
        return fig
    x = frame["time"]
    fig.add_trace(go.Scatter(x=x, y=frame["PV"], name="PV", mode="lines"), 1, 1)
    fig.add_trace(go.Scatter(x=x, y=frame["SP"], name="SP", mode="lines", line=dict(dash="dash")), 1, 1)
    for i, s in enumerate(cls.inputs):
        if f"MV {i} read" in frame:
            fig.add_trace(go.Scatter(x=x, y=frame[f"MV {i}"], name=f"{s.name} written [{s.unit}]", mode="lines"), 2, 1)
            fig.add_trace(
                go.Scatter(x=x, y=frame[f"MV {i} read"], name=f"{s.name} read", mode="lines", line=dict(dash="dot")),
                2,
                1,
            )
            for bound in (s.low, s.high):
                if bound is not None and np.isfinite(bound):
                    fig.add_hline(y=bound, line=dict(color="#7f7f7f", dash="dot", width=1), row=2, col=1)
    for flag, colour, label in (
        (frame["mode"] == "manual", "grey", "manual"),
        (frame["fallback"], "red", "fallback"),
        (frame["held"] & (frame["mode"] != "manual") & ~frame["fallback"], "orange", "hold"),
    ):
        marked = frame[flag.astype(bool)]
        if len(marked):
            fig.add_trace(
                go.Scatter(
                    x=marked["time"],
                    y=marked["PV"],
                    name=label,
                    mode="markers",
                    marker=dict(color=colour, size=6, symbol="x"),
                ),
                1,
                1,
            )
    values = pd.concat([frame["PV"], frame["SP"]]).to_numpy(dtype=float)
    values = values[np.isfinite(values)]
    if len(values):
        span = 0.01 * (cls.setpoint_range[1] - cls.setpoint_range[0]) if min_span is None else float(min_span)
        low, high = float(values.min()), float(values.max())
        if high - low < span:
            mid = (low + high) / 2
            fig.update_yaxes(range=[mid - span / 2, mid + span / 2], row=1, col=1)
    fig.update_layout(height=520, legend=dict(orientation="h"))
    return fig


#: the environment variable naming the folder the Live page reads serve logs from (default: the working folder)
LOG_FOLDER_ENV = "CTXCTRL_LIVE_LOGS"


def log_folder() -> str:
    """The folder a Live page may read serve logs from: ``$CTXCTRL_LIVE_LOGS``, else the working folder."""
    return os.path.realpath(os.environ.get(LOG_FOLDER_ENV) or os.getcwd())


def resolve_log(name: str, folder: str | None = None) -> str:
    """The serve log ``name`` (relative to ``folder``, default :func:`log_folder`, or absolute inside it) as a path
    inside that folder; a ValueError naming the folder for a path outside it (``..``, another absolute path or a
    link that leads out), so a page never probes an arbitrary path of the server."""
    folder = os.path.realpath(folder or log_folder())
    name = str(name).strip()
    if not name:
        raise ValueError("give the serve log's file name (the `[loop] log` of the loop's config)")
    path = os.path.realpath(os.path.join(folder, name))
    if os.path.commonpath([path, folder]) != folder:
        raise ValueError(
            f"{name} is outside the folder serve logs are read from ({folder}); put the log there or start the "
            f"dashboard with {LOG_FOLDER_ENV}=<its folder>"
        )
    return os.path.join(folder, os.path.relpath(path, folder))


def operator(user, auth_configured: bool) -> str | None:
    """Who may send a loop requests: the logged-in user's e-mail (else name, else OIDC subject) when
    authentication is configured and ``user`` (``st.user.to_dict()``, a mapping) is logged in; else None (a page
    then shows no control). Without ``auth_configured`` nobody is an operator, whatever ``user`` says.

    Examples
    --------
    >>> operator({"is_logged_in": True, "email": "ana@plant.example"}, True), operator({"is_logged_in": True}, False)
    ('ana@plant.example', None)
    """
    if not auth_configured or not user or user.get("is_logged_in") is not True:
        return None
    for key in ("email", "name", "sub"):
        value = user.get(key)
        if isinstance(value, str) and value.strip():
            return value.strip()[:100]
    return None


def accepts_requests(start: dict) -> bool:
    """Whether the loop of this ``start`` event reads operator requests (its config has ``[loop] requests =
    true``)."""
    return bool(start) and start.get("requests") is True


def send_request(log, user: str | None, start: dict, mode: str = "auto", setpoint=None, *, plant) -> OperatorRequest:
    """Ask the loop logging to ``log`` (a path inside :func:`log_folder`) for ``mode`` and ``setpoint`` on behalf
    of the operator ``user`` (:func:`operator`). PermissionError without an operator, ValueError when the loop
    (``start``, its start event) does not read requests or a value is outside what a request allows (the
    set-point inside the class's set-point range). Nothing is written to the plant here: the loop reads the
    request at its next sample and applies it within its own limits."""
    if user is None:
        raise PermissionError("requests need a logged-in operator: configure authentication (docs/dashboard.md)")
    if not accepts_requests(start):
        raise ValueError("this loop does not read requests: start it with `requests = true` in its [loop] section")
    return write_request(log, user, mode, setpoint, plant=plant)


def request_outcome(log, events: list[dict], *, plant) -> tuple[OperatorRequest | None, str]:
    """The request waiting beside ``log`` and what the loop did with it, from its latest events: ``"applied"``,
    ``"set-point written"``, ``"refused: <why>"``, ``"waiting"`` (not read yet) or ``"none"``."""
    try:
        req = read_request(log, plant=plant)
    except (OSError, ValueError) as exc:
        return None, f"refused: {exc}"
    if req is None:
        return None, "none"
    outcome = "waiting"
    for e in events:
        if e.get("id") == req.id and e.get("event") == "request":
            outcome = "applied"
        elif e.get("id") == req.id and e.get("event") == "request refused":
            outcome = f"refused: {str(e.get('error', ''))[:200]}"
        elif e.get("id") == req.id and e.get("event") == "set-point written":
            outcome = "set-point written"
    return req, outcome
