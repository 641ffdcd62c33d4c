"""ONNX step speed-up (today's graph with default session vs the lean export with onnx_session) and the serve
loop's latency over 1000 accelerated samples (read -> write, median and p99). Printed, never asserted.

    .venv/bin/python benchmarks/bench_serve.py [--samples 1000] [--controller pid|contextual]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import socket
import tempfile
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort

from ctxctrl.model.checkpoint import load_model
from ctxctrl.apps.export import export_onnx, initial_onnx_state, onnx_graph, onnx_session


def todays_graph(path: Path) -> Path:
    """The graph as `ctxctrl export` wrote it before issue 25 (ScatterElements ring-buffer writes)."""
    model, _ = load_model(None)
    path.write_bytes(onnx_graph(model, lean=False))
    return path


def time_steps(session, meta, n=500) -> float:
    s = initial_onnx_state(meta, [191.713, 215.888])
    times = []
    for k in range(n):
        s["e"] = np.array([0.05], np.float32)
        t0 = time.perf_counter()
        u, s["keys"], s["values"], s["pid_sum"], s["pid_prev"], s["pid_origin"] = session.run(None, s)
        times.append(time.perf_counter() - t0)
        s["u_prev"], s["t"] = np.clip(u, 0, 400), np.array(k + 1, np.int64)
    return float(np.median(times))


def onnx_speedup():
    work = Path(tempfile.mkdtemp(prefix="bench-serve-"))
    lean = export_onnx(None, work / "controller.onnx")
    meta = json.loads((work / "controller.json").read_text())
    old = todays_graph(work / "today.onnx")
    rows = [
        ("today's graph, default session", ort.InferenceSession(str(old))),
        ("today's graph, onnx_session settings", onnx_session(old)),
        ("lean graph (Where writes), default session", ort.InferenceSession(str(lean))),
        ("lean graph, onnx_session settings", onnx_session(lean)),
    ]
    base = None
    print("ONNX step, batch 1, median of 500 samples:")
    for label, session in rows:
        t = time_steps(session, meta)
        base = base or t
        print(f"  {label:45s} {t * 1e3:7.3f} ms   {base / t:5.2f} x")


def loop_latency(samples: int, controller: str):
    from ctxctrl.apps.plant_server import PlantServer, tag_ids
    from ctxctrl.apps.serve.config import parse_config
    from ctxctrl.apps.serve.loop import ServeLoop

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ids = tag_ids("evaporator")
    ids.pop("fault")
    log = Path(tempfile.mkdtemp(prefix="bench-serve-")) / "loop.jsonl"
    config = parse_config(
        {
            "server": {"endpoint": f"opc.tcp://127.0.0.1:{port}/ctxctrl/"},
            "tags": ids,
            "controller": {"name": controller, "compile": False},
            "limits": {"rate_per_s": 5.0},
            "loop": {"period_s": 0.02, "log": str(log), "max_samples": samples},
        }
    )

    async def main():
        server = PlantServer(port=port, speed=50.0, setpoints=[(0, 25.0), (300, 23.0), (600, 24.0)])
        async with server:
            sim = asyncio.create_task(server.run())
            loop = ServeLoop(config)
            await loop.run()
            server.stop_event.set()
            await sim
        return loop

    loop = asyncio.run(main())
    from ctxctrl.core.safe_io import json_lines

    recs = [r for r in json_lines(log) if "event" not in r]
    lat = np.array([r["latency_s"] for r in recs]) * 1e3
    step = np.array([r["step_time_s"] for r in recs if r["step_time_s"] is not None]) * 1e3
    print(
        f"serve loop ({controller}), {len(recs)} samples at 20 ms (plant server 50 x real time): read -> write "
        f"median {np.median(lat):.2f} ms, p99 {np.percentile(lat, 99):.2f} ms; controller step median "
        f"{np.median(step):.3f} ms; overruns {loop.overruns}"
    )


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--samples", type=int, default=1000)
    p.add_argument("--controller", default="pid")
    a = p.parse_args()
    onnx_speedup()
    loop_latency(a.samples, a.controller)
