"""Reproduction commands for the paper's Fig. 3 (open-loop spread of the class) and Table 3 (training log).

- :func:`fig3`: 20 random plants of a class (the paper's class at its perturbation level), all from the class's initial
  condition and all driven by the same constant input, the nominal plant's steady-state input; output vs time.
- :func:`table3`: per curriculum stage, iterations, training time [h] and validation M-RMSE, read from the
  JSONL log the trainer writes (``stage_end`` events), next to the paper's values.

CLI: ``ctxctrl reproduce [--what fig3,table3] [--out results/reproduce] [--log checkpoints/<class>/log.jsonl]``.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .. import plants as _plants
from ..sim.trajectory import Trajectory
from ..sim.simulate import open_loop
from ..training.run_folder import STAGE_END, read_log
from ..core.safe_io import atomic_write_frame, atomic_write_text, check_target, make_folder
from .results import markdown_table
from ..core.validation import MAX_SIZE, check_int, check_seed

__all__ = [
    "fig3",
    "fig3_figure",
    "table3",
    "table3_from_events",
    "PAPER_TABLE3",
    "DEFAULT_LOG",
    "configure_parser",
    "run",
]

DEFAULT_LOG = Path("checkpoints", _plants.DEFAULT, "log.jsonl")  #: the shipped (default class's) training log
#: The paper's Table 3: stage -> (iterations, training time [h], validation M-RMSE; units not stated)
PAPER_TABLE3 = {1: (19780, 36.0, 7e-4), 2: (6279, 12.0, 1e-2), 3: (26405, 99.0, 2e-2)}
WHAT = ("fig3", "table3")


def fig3(
    n_plants: int = 20, seed: int = 0, length: int = 100, perturbation: float | None = None, *, plant
) -> Trajectory:
    """Open-loop responses of ``n_plants`` random plants of the PlantClass ``plant`` (required) to the nominal
    steady-state input (paper Fig. 3; ``perturbation`` None: the class's own levels,
    :attr:`~ctxctrl.plants.PlantClass.perturbation`).

    Every plant starts at the class's initial condition (:attr:`~ctxctrl.plants.PlantClass.x0`) and
    receives the input that holds the NOMINAL plant there, constant for ``length`` samples.
    """
    cls = _plants.require(plant, "fig3")
    if isinstance(length, bool) or not isinstance(length, (int, np.integer)) or length < 1:
        raise ValueError(f"length must be an integer >= 1 [samples]; got {length!r}")
    plants = cls.sample_plants(n_plants, perturbation, seed=seed)
    u = cls.u0[None]  # (1, n_u): the input holding the nominal plant at x0
    return open_loop(
        plants,
        np.repeat(u, length, 0),
        initial=cls.initial_conditions(n_plants),
        name=f"{n_plants} plants, nominal steady-state input",
    )


def fig3_figure(trajectory: Trajectory):
    """Plotly figure of :func:`fig3` (its trajectory): the output of every plant vs time [s]."""
    import plotly.graph_objects as go

    t = trajectory
    fig = go.Figure()
    for i in range(t.batch_size):
        fig.add_scatter(x=t.time_s, y=t.y_true[i], name=f"plant {i}", line=dict(width=1))
    u, cls = t.u[0, 0], t.plant
    held = ", ".join(f"{s.name} {v:.3f} {s.unit}" for s, v in zip(cls.inputs, u))
    fig.update_layout(
        title=f"Fig. 3: {t.batch_size} plants of the class, same input ({held})",
        xaxis_title="time [s]",
        yaxis_title=cls.output.column,
    )
    return fig


def table3(log_path=DEFAULT_LOG):
    """Table 3 from a training log: one row per finished stage, with the paper's values alongside.

    Reads the JSONL log with the trainer's own reader (:func:`ctxctrl.training.run_folder.read_log`, which skips a line
    cut by a killed writer) and tabulates its events with :func:`table3_from_events`.

    Raises
    ------
    FileNotFoundError
        If the log does not exist.
    ValueError
        If it holds no ``stage_end`` event.
    """

    path = Path(log_path)
    if not os.path.lexists(path):  # a FIFO or a link is refused by read_log, naming it
        raise FileNotFoundError(f"training log {path} not found (train with `ctxctrl train` or pass --log)")
    return table3_from_events(read_log(path), source=str(path))


def table3_from_events(events, source: str = "the log"):
    """Table 3 from a run's log events: one row per ``{"event": "stage_end", "stage", "iters", "wall_s",
    "val_m_rmse", ...}`` record (a stage that ended twice, in a resumed run, keeps its last record).
    ValueError naming ``source`` if no stage has ended."""
    import pandas as pd

    def whole(v):
        return isinstance(v, int) and not isinstance(v, bool) and v >= 0

    def number(v):  # the log reader has refused non-finite numbers already
        return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else np.nan

    # a record whose stage is not a curriculum stage number is not the trainer's: left out
    stages = {
        e["stage"]: e for e in events if e.get("event") == STAGE_END and whole(e.get("stage")) and 1 <= e["stage"] <= 64
    }
    if not stages:
        raise ValueError(f"{source} holds no 'stage_end' event: no curriculum stage has finished yet")
    rows = []
    for stage in sorted(stages):
        e = stages[stage]
        paper = PAPER_TABLE3.get(stage, (np.nan, np.nan, np.nan))
        rows.append(
            {
                "stage": stage,
                "name": str(e.get("name", ""))[:200],
                "iterations": e["iters"] if whole(e.get("iters")) else 0,
                "training time [h]": number(e.get("wall_s")) / 3600,
                "validation M-RMSE [%]": number(e.get("val_m_rmse")),
                "end": str(e.get("reason", ""))[:40],
                "paper iterations": paper[0],
                "paper time [h]": paper[1],
                "paper M-RMSE": paper[2],
            }
        )
    return pd.DataFrame(rows)


def configure_parser(parser) -> None:
    """Arguments of ``ctxctrl reproduce``."""
    parser.add_argument("--what", default=",".join(WHAT), help=f"comma-separated subset of {', '.join(WHAT)}")
    parser.add_argument("--out", default="results/reproduce", help="output folder")
    parser.add_argument("--log", default=None, help=f"training log (default {DEFAULT_LOG})")
    parser.add_argument("--plants", type=int, default=20, help="plants of Fig. 3")
    parser.add_argument("--seed", type=int, default=0, help="seed of the Fig. 3 plants")


def run(args) -> int:
    """``ctxctrl reproduce``: write Fig. 3 (CSV + HTML) and Table 3 (CSV + printed) into ``--out``.

    Every input is checked and every result computed before the first write (a missing ``--log`` changes
    nothing); each file is then written atomically through :mod:`ctxctrl.core.safe_io` (never through a link,
    never into the shipped checkpoints).
    """

    what = [w.strip() for w in args.what.split(",") if w.strip()]
    bad = [w for w in what if w not in WHAT]
    if bad or not what:
        raise ValueError(f"--what: unknown {bad or what}; allowed: {', '.join(WHAT)}")
    if not str(args.out).strip():
        raise ValueError("--out is empty: give an output folder, e.g. results/reproduce")
    out = Path(args.out)
    writes, notes = {}, []
    if "fig3" in what:
        check_int("--plants", args.plants, 1, MAX_SIZE["evaluate.plant_samples"] // 100)
        check_seed("--seed", args.seed)
        # the edge: Fig. 3 and Table 3 are the paper's, of its class (the command has no --plant)
        t = fig3(n_plants=args.plants, seed=args.seed, plant=_plants.get(_plants.DEFAULT))
        y_end = t.y_true[:, -1]
        writes[out / "fig3.csv"] = t.to_frame()
        writes[out / "fig3.html"] = fig3_figure(t).to_html(include_plotlyjs="cdn")
        notes.append(
            f"Fig. 3: {t.batch_size} plants, same input; {t.plant.output.name} after {t.time_s[-1] + t.plant.ts:g} s "
            f"ranges {np.nanmin(y_end):.4g} to {np.nanmax(y_end):.4g} {t.plant.output.unit} -> {out / 'fig3.html'}"
        )
    if "table3" in what:
        log = Path(args.log) if args.log else DEFAULT_LOG
        if args.log is None and not log.is_file():
            notes.append(f"Table 3: skipped, no training log at {log} yet (pass --log)")
        else:
            table = table3(log)  # a missing or event-less log fails here, before anything is written
            writes[out / "table3.csv"] = table
            notes.append("Table 3 (this run vs the paper):\n" + markdown_table(table))
    for path in writes:
        check_target(path)
    make_folder(out)
    for path, content in writes.items():
        if isinstance(content, str):
            atomic_write_text(path, content)
        else:
            atomic_write_frame(path, content)
    print("\n".join(notes))
    return 0
