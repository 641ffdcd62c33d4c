"""ctxctrl.live: a serve log read defensively into a frame and a figure."""

import json
import os

import pytest

from ctxctrl.safe_io import BadFileError
from ctxctrl.live import read_serve_log, serve_figure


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
    fig = serve_figure(frame)
    names = {t.name for t in fig.data}
    assert {"PV", "SP", "manual", "fallback", "P100 written [kPa]"} <= names
    assert len(read_serve_log(log, max_samples=4)[0]) == 4


def test_missing_empty_and_unsafe(tmp_path):
    frame, events = read_serve_log(tmp_path / "none.jsonl")
    assert frame.empty and events == [] and len(serve_figure(frame).data) == 0
    os.mkfifo(tmp_path / "fifo.jsonl")
    with pytest.raises(BadFileError):
        read_serve_log(tmp_path / "fifo.jsonl")
    write_log(tmp_path / "real.jsonl")
    os.symlink(tmp_path / "real.jsonl", tmp_path / "link.jsonl")
    with pytest.raises(BadFileError):
        read_serve_log(tmp_path / "link.jsonl")
