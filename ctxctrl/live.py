"""A ``ctxctrl serve`` log (JSONL) as a table and a Plotly figure, for a Live page (no Streamlit here).

:func:`read_serve_log` reads defensively (:func:`ctxctrl.safe_io.json_lines`: regular files only, bounded
size and line length, garbled or cut lines skipped) and keeps the last ``max_samples`` samples;
:func:`serve_figure` draws PV and SP, the MVs, and marks manual samples, holds and fallbacks.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from .safe_io import json_lines

__all__ = ["read_serve_log", "serve_figure", "LIVE_COLUMNS"]

#: columns of :func:`read_serve_log`'s frame (plus one ``MV <i>`` / ``MV <i> read`` per input)
LIVE_COLUMNS = ["k", "time", "PV", "SP", "mode", "status", "fallback", "held", "step_time_s", "latency_s", "overrun"]


def _number(value) -> float:
    return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else np.nan


def read_serve_log(path, max_samples: int = 5000) -> tuple[pd.DataFrame, list[dict]]:
    """``(samples, events)``: one row per logged sample (the last ``max_samples``) and the loop's events
    (start, connected, disconnected, stop). A missing file gives an empty frame; a link or FIFO a BadFileError."""
    rows, events = [], []
    for rec in json_lines(path):
        if "event" in rec:
            events.append(rec)
            continue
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
        }
        for i, v in enumerate(read[:8]):
            row[f"MV {i} read"] = _number(v)
            row[f"MV {i}"] = _number(mv[i]) if mv and i < len(mv) else np.nan
        rows.append(row)
    frame = pd.DataFrame(rows[-max_samples:], columns=None if rows else LIVE_COLUMNS)
    if len(frame):
        frame["time"] = pd.to_datetime(frame["time"], unit="s", errors="coerce")
    return frame, events


def serve_figure(frame: pd.DataFrame, plant=None):
    """PV and SP (top), the MVs as written (bottom; read values dotted where nothing was written), with manual
    samples shaded grey and fallbacks red."""
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    from . import plants as _plants

    cls = _plants.get(plant)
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
    fig.update_layout(height=520, legend=dict(orientation="h"))
    return fig
