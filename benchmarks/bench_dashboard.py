"""Dashboard speed with 10 finished training runs and one in progress (issue 14's targets: page switch <= 1 s,
Training page render <= 0.3 s). Prints figures, asserts nothing.

Times are of the server's script runs under Streamlit's AppTest (what a page switch or a rerun waits for on
the server; the browser's drawing comes on top), median of ``REPEATS`` runs after a first load, plus
``training_jobs.list_runs`` on its own while the training holds the lock.
    python benchmarks/bench_dashboard.py
"""

import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the pages import their shared helpers as `pages`, as under `streamlit run`
os.chdir(ROOT)

REPEATS = 5
PAGES = [
    "pages/views/overview.py",
    "pages/views/plants.py",
    "pages/views/closed_loop.py",
    "pages/views/benchmark.py",
    "pages/views/training.py",
]
# Stands in for a training process: holds the inherited lock and logs an iteration every 0.2 s.
TRAINER = r"""
import json, sys, time
log = open(sys.argv[1] + "/log.jsonl", "a")
log.write(json.dumps({"event": "start", "time": time.time(), "config": {"run_stages": [2], "val_every": 25,
          "stages": [{"max_iters": 1}, {"max_iters": 100000}]}}) + "\n")
for i in range(1, 100000):
    log.write(json.dumps({"event": "iter", "stage": 2, "iter": i, "loss": 1 / i, "elapsed_s": 0.2 * i,
                          "episodes_per_s": 80.0}) + "\n"); log.flush(); time.sleep(0.2)
"""


def finished_run(base: Path, name: str, iters: int = 200) -> None:
    """A finished run folder: a log of ``iters`` iterations, validations every 25, and a controller.pt."""
    from ctxctrl.controllers.contextual import save_model
    from ctxctrl.model.transformer import ContextualControllerModel, ControllerConfig

    folder = base / name
    folder.mkdir()
    lines = [
        {
            "event": "start",
            "time": time.time(),
            "config": {"run_stages": [2], "val_every": 25, "stages": [{"max_iters": 1}, {"max_iters": iters}]},
        }
    ]
    for i in range(1, iters + 1):
        lines.append(
            {
                "event": "iter",
                "stage": 2,
                "iter": i,
                "loss": 1 / i,
                "lr": 1e-3,
                "grad_norm": 1.0,
                "episodes_per_s": 20.0,
                "elapsed_s": 0.5 * i,
            }
        )
        if i % 25 == 0:
            lines.append({"event": "val", "stage": 2, "iter": i, "val_m_rmse": 1 / i, "val_m_rmse_mean": 2 / i})
    lines.append({"event": "done", "iter": iters, "wall_s": 0.5 * iters})
    (folder / "log.jsonl").write_text("".join(json.dumps(e) + "\n" for e in lines))
    model = ContextualControllerModel(
        ControllerConfig(n_layer=1, n_head=2, n_embd=8, d_mlp=16, n_ctx=20, plant="evaporator")
    )
    save_model(model, folder / "controller.pt", meta={"stage": 2, "iter": iters, "val_m_rmse": 1 / iters})


def median_time(fn, repeats: int = REPEATS) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    base = Path(tempfile.mkdtemp(prefix="bench-dashboard-")) / "runs"
    base.mkdir()
    os.environ["CTXCTRL_RUNS"] = str(base)
    from streamlit.testing.v1 import AppTest

    from ctxctrl.training import jobs as training_jobs

    for i in range(10):
        finished_run(base, f"finished-{i}")
    live = training_jobs.launch("in-progress", command=[sys.executable, "-c", TRAINER, "{out}"])
    try:
        while training_jobs.run_status("in-progress").last_iteration is None:
            time.sleep(0.1)
        assert training_jobs.current_run() == "in-progress"
        print(f"runs folder: 10 finished runs (200 iterations each) and {live.name!r} training (holds the lock)")
        print(f"training_jobs.list_runs():      {1000 * median_time(training_jobs.list_runs):7.1f} ms")
        print(f"training_jobs.list_checkpoints():{1000 * median_time(training_jobs.list_checkpoints):7.1f} ms")

        at = AppTest.from_file(str(ROOT / "app.py"), default_timeout=120)
        t0 = time.perf_counter()
        at.run()
        print(f"first load (Overview):          {1000 * (time.perf_counter() - t0):7.1f} ms")
        for page in PAGES:  # each page once, so a first visit's imports are not counted below
            at.switch_page(page).run()
        for page in PAGES:
            other = PAGES[0] if page != PAGES[0] else PAGES[1]

            def switch():
                at.switch_page(other).run()
                t = time.perf_counter()
                at.switch_page(page).run()
                switch.t.append(time.perf_counter() - t)

            switch.t = []
            for _ in range(REPEATS):
                switch()
            print(f"page switch to {Path(page).stem:<16} {1000 * statistics.median(switch.t):7.1f} ms")
        at.switch_page(PAGES[-1]).run()
        print(
            f"Training page rerun:            {1000 * median_time(at.run):7.1f} ms   (exceptions: {len(at.exception)})"
        )
    finally:
        training_jobs.stop("in-progress", kill=True)


if __name__ == "__main__":
    main()
