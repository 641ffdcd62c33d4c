"""Operator requests to a ``ctxctrl serve`` loop with ``[loop] requests = true``: manual / auto and a set-point,
asked by a named user through the file ``<log>.request.json`` beside the loop's log.

The dashboard's Live page writes it (:func:`write_request`); the loop reads it every sample
(:func:`read_request`) and applies it within its own rules. Every field is checked by :func:`parse_request`.
Nothing here talks to the OPC UA server (nor imports asyncua).
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

from ... import plants as _plants
from ...core.safe_io import atomic_write_text, parse_json, read_regular

__all__ = ["OperatorRequest", "REQUEST_MODES", "request_path", "parse_request", "write_request", "read_request"]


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


def _short(value) -> str:
    """A value of a hostile server (or of a request file), for a status line: its type and at most 40 characters
    of it."""
    return f"{type(value).__name__} {str(value)[:40]}"
