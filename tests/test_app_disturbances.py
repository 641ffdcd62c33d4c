"""The dashboard's disturbance editor (Closed loop page) and the new Benchmark sections, under AppTest.

AppTest cannot type into a data editor, so the tests give the editor its starting rows through the
session key the page reads (``cl_disturbance_rows``); the validation and the run are the page's own.
"""

import sys
from io import StringIO
from pathlib import Path

import pandas as pd
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the pages import their shared helpers as `pages`, as under `streamlit run`

from streamlit.testing.v1 import AppTest  # noqa: E402

PAGE = "pages/views/closed_loop.py"


@pytest.fixture
def page(tmp_path, monkeypatch):
    monkeypatch.setenv("CTXCTRL_RUNS", str(tmp_path / "runs"))
    monkeypatch.chdir(ROOT)
    return AppTest.from_file(str(ROOT / PAGE), default_timeout=120)


def rows(*items):
    return pd.DataFrame(items, columns=["time [s]", "constant", "change", "kind", "ramp [s]"])


def run_pid(at, length=70):
    at.run()
    at.number_input(key="cl_length").set_value(length)
    at.run()
    at.multiselect(key="cl_controllers").set_value(["pid"])
    go = next(b for b in at.button if b.label == "Run comparison")
    if not go.disabled:  # a bad table disables it: nothing can run
        go.click().run()
    return at


def test_a_disturbance_reaches_the_plant_and_the_csv(page):
    page.session_state["cl_disturbance_rows"] = rows((30.0, "F1", 0.2, "relative", 0.0))
    at = run_pid(page)
    assert not at.exception and not at.error, [e.value for e in at.error]
    traj = at.session_state["cl_results"]["result"].trajectories["PID"]
    f1 = traj.constants[0, :, 14]  # F1 is the 15th constant
    assert f1[29] == pytest.approx(10.0) and f1[30] == pytest.approx(12.0)
    assert "1 disturbance" in at.session_state["cl_results"]["label"]
    assert at.session_state["cl_results"]["disturbance_times"] == [30.0]  # marked on the chart
    assert len(at.get("download_button")) == 3  # the scenario (JSON), trajectories and metrics
    frame = traj.to_frame()
    assert "F1 [kg/min]" in frame.columns and frame["F1 [kg/min]"].iloc[-1] == pytest.approx(12.0)
    pd.read_csv(StringIO(traj.to_csv()))  # the CSV the button offers carries the column


@pytest.mark.parametrize(
    "bad, words",
    [
        ((10.0, "F9", 0.1, "relative", 0.0), ["row 1", "unknown constant"]),
        ((10.0, "X1", -1.5, "relative", 0.0), ["row 1", "<= 0"]),
        ((500.0, "T1", 0.1, "relative", 0.0), ["row 1", "outside the episode"]),
        ((10.0, "T200", float("nan"), "relative", 0.0), ["row 1", "change missing"]),
    ],
)
def test_a_bad_row_is_named_and_nothing_runs(page, bad, words):
    page.session_state["cl_disturbance_rows"] = rows(bad)
    at = run_pid(page)
    assert not at.exception
    text = " ".join(str(e.value) for e in at.error)
    assert all(w in text for w in words), text
    assert "cl_results" not in at.session_state
    assert next(b for b in at.button if b.label == "Run comparison").disabled


def test_benchmark_runs_the_disturbance_section(tmp_path, monkeypatch):
    monkeypatch.setenv("CTXCTRL_RUNS", str(tmp_path / "runs"))
    monkeypatch.chdir(ROOT)
    at = AppTest.from_file(str(ROOT / "pages/views/benchmark.py"), default_timeout=180).run()
    options = at.radio(key="bench_experiment").options
    at.radio(key="bench_experiment").set_value(next(o for o in options if o.startswith("disturbance"))).run()
    at.multiselect(key="bench_controllers").set_value(["pid"])
    at.number_input(key="bench_n").set_value(1)
    at.number_input(key="bench_dist_s").set_value(60)
    next(b for b in at.button if b.label == "Run benchmark").click().run()
    assert not at.exception and not at.error, [e.value for e in at.error]
    result = at.session_state["bench_result"]["result"]
    assert result.title == "disturbance rejection" and len(result.to_frame()) == 18  # 16 steps, mixed, hold
