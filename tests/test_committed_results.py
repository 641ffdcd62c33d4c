"""The committed evaporator evaluation reproduces on today's code (plant classes included), to the digit.

Each check re-runs the first episodes of a committed section with the seeds the evaluation used (the plants
and references of the first ``n`` episodes of an ``N``-episode draw are the first ``n`` of it) and compares the
per-episode M-RMSE with ``results/evaluate/evaporator/*_episodes.csv``.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from ctxctrl.evaluation import evaluate
from ctxctrl.plants.evaporator import EVAPORATOR

FOLDER = Path(__file__).resolve().parents[1] / "results" / "evaluate" / "evaporator"


def _committed(prefix: str, controller: str, n: int) -> np.ndarray:
    with open(FOLDER / f"{prefix}_episodes.csv", newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["controller"] == controller]
    return np.array([float(r["M-RMSE [%]"]) for r in rows[:n]])


def _seed() -> int:
    return int(json.loads((FOLDER / "index.json").read_text())["args"]["seed"])


@pytest.mark.parametrize(
    "name, display", [("pid", "PID"), ("contextual", "contextual"), ("nmpc-oracle-10", "NMPC oracle N=10")]
)
def test_noise_free_section_reproduces(name, display):
    n = 3
    res = evaluate.noise_free_comparison([name], n_plants=n, seed=_seed() + 1, workers=1, plant=EVAPORATOR)
    np.testing.assert_allclose(res.trajectories[display].m_rmse, _committed("noise_free", display, n), rtol=1e-6)


def test_paper_protocol_reproduces_with_noise():
    n = 2
    res = evaluate.paper_protocol(["pid", "contextual"], n_plants=n, seed=_seed(), workers=1, plant=EVAPORATOR)
    for display in ("PID", "contextual"):
        np.testing.assert_allclose(
            res.trajectories[display].m_rmse, _committed("paper_protocol", display, n), rtol=1e-6
        )
