"""The Live page's serve-log reader on a large log: time and memory of the first look and of a refresh.

Issue 34 item 4's target: the last N samples of a 1 GB log in < 1 s and < 100 MB, and a refresh that reads only
what was appended. Writes a log of ``--gb`` gigabytes (samples as ``ctxctrl serve`` logs them, one start event
at its head) into a temporary folder, then times :class:`ctxctrl.apps.live.ServeLogTail`::

    .venv/bin/python benchmarks/bench_live.py            # 1 GB, the last 600 and 5000 samples
    .venv/bin/python benchmarks/bench_live.py --gb 0.1
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import tempfile
import time
import tracemalloc

from ctxctrl.apps.live import ServeLogTail, loop_state


def sample(k: int) -> str:
    return (
        json.dumps(
            {
                "k": k,
                "time": 1.7e9 + k,
                "pv": 22.0 + 1e-3 * (k % 7),
                "sp": 22.0,
                "mv_read": [190.0, 215.0],
                "mv": [190.5, 215.0],
                "mode": "auto",
                "status": "auto",
                "fallback": False,
                "step_time_s": 1.2e-4,
                "latency_s": 2.1e-3,
                "overruns": k // 1000,
            }
        )
        + "\n"
    )


def write_log(path: str, gigabytes: float) -> int:
    """A log of about ``gigabytes`` GB (one block of 10 000 samples written again and again: the reader's work
    does not depend on the values); returns the samples written."""
    target, k = int(gigabytes * 2**30), 0
    block = "".join(sample(i) for i in range(10_000)).encode()
    with open(path, "wb") as f:
        f.write(json.dumps({"event": "start", "time": 1.7e9, "plant": "evaporator", "period_s": 1.0}).encode() + b"\n")
        while f.tell() < target:
            f.write(block)
            k += 10_000
    return k


def measure(what: str, step) -> None:
    tracemalloc.start()
    t0 = time.perf_counter()
    step()
    elapsed = time.perf_counter() - t0
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    print(f"{what:<44} {elapsed:8.3f} s   peak Python memory {peak / 2**20:7.1f} MB", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--gb", type=float, default=1.0, help="size of the generated log [GB] (default 1)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-live-") as folder:
        path = os.path.join(folder, "serve.jsonl")
        t0 = time.perf_counter()
        n = write_log(path, args.gb)
        size = os.path.getsize(path)
        print(f"log: {size / 2**30:.2f} GB, {n} samples (written in {time.perf_counter() - t0:.1f} s)", flush=True)
        rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        for window in (600, 5000):
            tail = ServeLogTail(path, max_samples=window)
            measure(f"first look, last {window} samples", tail.refresh)
            print(f"{'':<44} read {tail.bytes_read / 2**20:.1f} MB of the file; start event found: {bool(tail.start)}")
            with open(path, "a") as f:
                f.write("".join(sample(n + i) for i in range(2)))
            n += 2
            measure("refresh after 2 appended samples", tail.refresh)
            print(f"{'':<44} read {tail.bytes_read} bytes; state: {loop_state(tail, now=1.7e9 + n).state}")
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        print(f"process peak RSS growth over the looks: {(rss - rss0) / 1024:.1f} MB")


if __name__ == "__main__":
    main()
