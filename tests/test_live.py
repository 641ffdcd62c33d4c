"""ctxctrl.apps.live: a serve log read defensively into a frame and a figure."""

import json
import os

import numpy as np
import pandas as pd
import pytest

from ctxctrl.apps.live import BLOCK_BYTES, START_SEARCH_BYTES, ServeLogTail, loop_state, read_serve_log, serve_figure
from ctxctrl.core.safe_io import BadFileError
from ctxctrl.plants.evaporator import EVAPORATOR


def write_log(path):
    rows = [{"event": "start", "time": 1.0}]
    for k in range(10):
        mode = "manual" if 3 <= k < 5 else "auto"
        rows.append(
            {
                "k": k,
                "time": 1.0 + k,
                "pv": 25.0 - 0.1 * k,
                "sp": 24.0,
                "mode": mode,
                "mv_read": [190.0 + k, 215.0],
                "mv": None if mode == "manual" or k == 7 else [191.0 + k, 215.0],
                "status": "fallback hold: PV stale" if k == 7 else mode,
                "fallback": k == 7,
                "step_time_s": 1e-4,
                "latency_s": 2e-3,
            }
        )
    text = "\n".join(json.dumps(r) for r in rows) + "\n" + '{"k": 11, "pv": 1e400}\n' + "x" * 100 + "\n{cut"
    path.write_text(text)


def test_reads_samples_events_and_figure(tmp_path):
    log = tmp_path / "serve.jsonl"
    write_log(log)
    frame, events = read_serve_log(log)
    assert len(frame) == 10 and events[0]["event"] == "start"
    assert frame["held"].sum() == 3 and frame["fallback"].sum() == 1 and (frame["mode"] == "manual").sum() == 2
    fig = serve_figure(frame, plant=EVAPORATOR)
    names = {t.name for t in fig.data}
    assert {"PV", "SP", "manual", "fallback", "P100 written [kPa]"} <= names
    assert len(read_serve_log(log, max_samples=4)[0]) == 4


def test_missing_empty_and_unsafe(tmp_path):
    frame, events = read_serve_log(tmp_path / "none.jsonl")
    assert frame.empty and events == [] and len(serve_figure(frame, plant=EVAPORATOR).data) == 0
    os.mkfifo(tmp_path / "fifo.jsonl")
    with pytest.raises(BadFileError):
        read_serve_log(tmp_path / "fifo.jsonl")
    write_log(tmp_path / "real.jsonl")
    os.symlink(tmp_path / "real.jsonl", tmp_path / "link.jsonl")
    with pytest.raises(BadFileError):
        read_serve_log(tmp_path / "link.jsonl")


def sample(k, **extra):
    rec = {"k": k, "time": 1000.0 + k, "pv": 22.0, "sp": 22.0, "mode": "auto", "status": "auto"}
    rec.update(mv_read=[190.0, 215.0], mv=[190.0, 215.0], overruns=k // 10)
    rec.update(extra)
    return json.dumps(rec) + "\n"


def test_a_large_log_is_read_from_its_end_in_bounded_memory_and_then_only_what_was_appended(tmp_path, monkeypatch):
    """The tail of a log of 200 000 samples (30 MB) holds the last N samples, having read and held a bounded part
    of the file; the start event is looked for further back only within START_SEARCH_BYTES; a refresh reads only
    the appended bytes; a line cut mid-write waits for its end. (Times: benchmarks/bench_live.py.)"""
    import tracemalloc

    from ctxctrl.apps import live

    log = tmp_path / "serve.jsonl"
    block = "".join(sample(k) for k in range(1000))
    with open(log, "w") as f:
        f.write(json.dumps({"event": "start", "time": 999.0, "plant": "evaporator", "period_s": 1.0}) + "\n")
        for _ in range(200):
            f.write(block)
        f.write(sample(1000, pv="nan", sp=None, mv_read=["inf", 215.0], mv=None, status="hold: PV bad"))
    size = log.stat().st_size
    window_bytes = 600 * len(sample(999))
    monkeypatch.setattr(live, "START_SEARCH_BYTES", 2**20)
    tracemalloc.start()
    tail = ServeLogTail(log, max_samples=600)
    frame, events = tail.refresh()
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert len(frame) == 600 and list(frame["k"].iloc[-2:]) == [999, 1000]
    assert np.isnan(frame["PV"].iloc[-1]) and np.isnan(frame["SP"].iloc[-1]) and frame["MV 0 read"].iloc[-1] == np.inf
    assert frame["held"].iloc[-1] and not frame["held"].iloc[-2]
    assert tail.start == {} and events == []  # the start is 30 MB back, beyond the search
    assert tail.bytes_read < window_bytes + 2**20 + 4 * BLOCK_BYTES, tail.bytes_read
    assert peak < 10e6, peak  # the window, not the file
    monkeypatch.setattr(live, "START_SEARCH_BYTES", START_SEARCH_BYTES)
    found = ServeLogTail(log, max_samples=600)
    found.refresh()
    assert found.start["plant"] == "evaporator"  # within the default search

    with open(log, "a") as f:
        f.write(sample(1001) + sample(1002)[:30])  # a whole sample and one being written
    frame, _ = tail.refresh()
    assert tail.bytes_read == log.stat().st_size - size
    assert list(frame["k"].iloc[-2:]) == [1000, 1001] and len(frame) == 600
    with open(log, "a") as f:
        f.write(sample(1002)[30:])
    assert tail.refresh()[0]["k"].iloc[-1] == 1002
    log.write_text(sample(0))  # replaced by a new, shorter log: read again from its end
    assert list(tail.refresh()[0]["k"]) == [0]


def test_the_start_event_is_found_beyond_the_window_and_a_long_line_skipped(tmp_path):
    log = tmp_path / "serve.jsonl"
    start = {"event": "start", "time": 1.0, "plant": "cstr", "period_s": 0.5}
    log.write_text(json.dumps(start) + "\n" + "".join(sample(k) for k in range(3000)) + "y" * (3 * 2**20) + "\n")
    tail = ServeLogTail(log, max_samples=10)
    frame, events = tail.refresh()
    assert len(frame) == 10 and frame["k"].iloc[-1] == 2999 and tail.start["plant"] == "cstr"
    assert events == []  # the start event is before the window: found, not listed


def test_loop_state_says_stopped_after_a_stop_event_and_silent_when_nothing_comes(tmp_path):
    log = tmp_path / "serve.jsonl"
    log.write_text(json.dumps({"event": "start", "time": 1000.0, "period_s": 1.0}) + sample(0) + sample(1))
    tail = ServeLogTail(log)
    tail.refresh()
    assert loop_state(tail, now=1002.0).state == "running"
    assert loop_state(tail, now=1100.0).state == "silent"
    with open(log, "a") as f:
        f.write(sample(2, mv=None, status="hold: PV stale"))
    tail.refresh()
    assert loop_state(tail, now=1003.0).state == "holding"
    with open(log, "a") as f:
        f.write(json.dumps({"event": "stop", "time": 1004.0, "samples": 3, "overruns": 0}) + "\n")
    tail.refresh()
    state = loop_state(tail, now=1004.5)
    assert state.state == "stopped" and not state.running and "3 samples" in state.detail
    with open(log, "a") as f:
        f.write(json.dumps({"event": "disconnected", "time": 1005.0, "error": "TimeoutError"}) + "\n")
    tail.refresh()
    assert loop_state(tail, now=1005.0).state == "disconnected"


def test_a_file_that_is_not_a_serve_log_is_named_so(tmp_path):
    other = tmp_path / "passwd"
    other.write_text("root:x:0:0:root:/root:/bin/bash\n" * 5 + '{"a": 1}\n')
    tail = ServeLogTail(other)
    frame, events = tail.refresh()
    assert frame.empty and not tail.is_serve_log and tail.exists
    missing = ServeLogTail(tmp_path / "none.jsonl")
    missing.refresh()
    assert not missing.exists and missing.is_serve_log


def test_a_steady_pv_gets_a_minimum_axis_span():
    from ctxctrl import plants

    rows = [json.loads(sample(k)) for k in range(5)]
    frame = pd.DataFrame(
        [{"time": r["time"], "PV": 22.0 + 1e-7 * r["k"], "SP": 22.0, "mode": "auto"} for r in rows]
    ).assign(fallback=False, held=False, time=lambda f: pd.to_datetime(f["time"], unit="s"))
    fig = serve_figure(frame, plants.get("evaporator"))
    low, high = fig.layout.yaxis.range
    assert high - low == pytest.approx(0.05)  # 1 % of the evaporator's 20-25 % set-point range


def test_only_a_logged_in_user_of_a_configured_login_is_an_operator_and_only_they_send_requests(tmp_path):
    """Issue 35 item 5: the gate below the Live page: no login configured, nobody; a logged-out user, nobody; a
    request reaches the file beside the log only for an operator and a loop that reads requests."""
    from ctxctrl.apps.live import accepts_requests, operator, request_outcome, send_request
    from ctxctrl.apps.serve.requests import read_request, request_path

    ana = {"is_logged_in": True, "email": "ana@plant.example", "name": "Ana"}
    assert operator(ana, auth_configured=False) is None
    assert operator({**ana, "is_logged_in": False}, True) is None and operator(None, True) is None
    assert operator(ana, True) == "ana@plant.example" and operator({"is_logged_in": True, "name": "Bo"}, True) == "Bo"
    log = tmp_path / "serve.jsonl"
    start = {"event": "start", "plant": "evaporator", "requests": True}
    with pytest.raises(PermissionError, match="logged-in operator"):
        send_request(log, operator(ana, False), start, "manual", plant=EVAPORATOR)
    with pytest.raises(ValueError, match=r"requests = true"):
        send_request(log, "ana", {"event": "start"}, "manual", plant=EVAPORATOR)
    assert not accepts_requests({}) and not request_path(log).exists()
    with pytest.raises(ValueError, match=r"set-point range \[20, 25\]"):
        send_request(log, "ana", start, "auto", 30.0, plant=EVAPORATOR)
    req = send_request(log, "ana", start, "auto", 21.5, plant=EVAPORATOR)
    assert read_request(log, plant=EVAPORATOR) == req
    assert request_outcome(log, [], plant=EVAPORATOR) == (req, "waiting")
    assert request_outcome(log, [{"event": "request", "id": req.id}], plant=EVAPORATOR)[1] == "applied"
    written = [{"event": "request", "id": req.id}, {"event": "set-point written", "id": req.id}]
    assert request_outcome(log, written, plant=EVAPORATOR)[1] == "set-point written"
    refused = [{"event": "request refused", "id": req.id, "error": "made before this loop started"}]
    assert request_outcome(log, refused, plant=EVAPORATOR)[1] == "refused: made before this loop started"
