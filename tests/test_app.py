"""The dashboard under Streamlit's AppTest: every page renders, a comparison runs, a training launch finishes."""
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the pages import their shared helpers as `pages`, as under `streamlit run`

from streamlit.testing.v1 import AppTest  # noqa: E402

from ctxctrl import runs  # noqa: E402

PAGES = ["pages/views/overview.py", "pages/views/plants.py", "pages/views/closed_loop.py", "pages/views/benchmark.py",
         "pages/views/training.py"]
# A training run that finishes in seconds: one tiny block, short episodes, 2 validation episodes.
TINY = ["model.n_layer=1", "model.n_head=2", "model.n_embd=8", "model.d_mlp=16", "model.n_ctx=20",
        "episode_length=20", "val_size=2", "val_every=1", "checkpoint_every=1", "warmup_iters=0"]


@pytest.fixture
def app(tmp_path, monkeypatch):
    """The app with its runs folder in a temporary directory (and the shipped checkpoints as they are)."""
    monkeypatch.setenv("CTXCTRL_RUNS", str(tmp_path / "runs"))
    monkeypatch.chdir(ROOT)
    at = AppTest.from_file(str(ROOT / "app.py"), default_timeout=120)
    at.run()
    assert not at.exception
    return at


def ok(at):
    """No exception and no st.error on the page."""
    assert not at.exception, [e.value for e in at.exception]
    assert not at.error, [e.value for e in at.error]


def button(at, label):
    return next(b for b in at.button if b.label == label)


@pytest.mark.parametrize("page", PAGES)
def test_every_page_renders_through_the_app(app, page):
    app.switch_page(page).run()
    ok(app)
    assert app.number_input(key="sidebar_seed").value == 0


@pytest.mark.parametrize("page", PAGES[1:])
def test_every_page_renders_on_its_own(page, tmp_path, monkeypatch):
    monkeypatch.setenv("CTXCTRL_RUNS", str(tmp_path / "runs"))
    monkeypatch.chdir(ROOT)
    at = AppTest.from_file(str(ROOT / page), default_timeout=60).run()
    ok(at)


def test_plants_page_samples_plants_and_keeps_them_for_the_closed_loop(app):
    app.switch_page("pages/views/plants.py").run()
    app.slider(key="plants_level").set_value(20.0)
    app.number_input(key="plants_n").set_value(3)
    app.number_input(key="plants_duration").set_value(30)
    button(app, "Sample plants").click().run()
    ok(app)
    entry = app.session_state["sampled_plants"]
    assert len(entry["plants"]) == 3 and entry["trajectory"].x.shape == (3, 30, 2)
    dev = abs(entry["plants"].relative_deviation())
    assert dev.max() <= 0.2 and dev.max() > 0.05  # the slider's ± 20 % really reached the sampler
    assert len(app.get("plotly_chart")) == 1 and len(app.dataframe) == 2  # the override editor and the table

    app.switch_page("pages/views/closed_loop.py").run()
    app.radio(key="cl_plant_kind").set_value("previously sampled (Plants page)")
    app.number_input(key="cl_length").set_value(70)
    app.run()
    app.selectbox(key="cl_pick").set_value("plant 1")  # form widgets: set, then submit
    app.multiselect(key="cl_controllers").set_value(["PID (tuned on the nominal plant)"])
    button(app, "Run comparison").click().run()
    ok(app)
    traj = next(iter(app.session_state["cl_results"]["result"].trajectories.values()))
    assert traj.batch_size == 1 and "plant 1" in app.session_state["cl_results"]["label"]


def test_plants_page_with_zero_input_does_not_crash(app):
    app.switch_page("pages/views/plants.py").run()
    app.number_input(key="plants_p100").set_value(0.0)
    app.number_input(key="plants_f200").set_value(0.0)
    button(app, "Sample plants").click().run()
    assert not app.exception  # zero input is allowed; the page stays up whatever the plants do


def test_closed_loop_compares_pid_and_both_nmpcs_side_by_side(app):
    app.switch_page("pages/views/closed_loop.py").run()
    app.number_input(key="cl_length").set_value(70)
    app.run()
    app.multiselect(key="cl_controllers").set_value(["PID (tuned on the nominal plant)", "NMPC oracle",
                                                     "NMPC identified"])
    app.number_input(key="cl_horizon").set_value(3)
    app.toggle(key="cl_noise").set_value(True)
    app.toggle(key="cl_ekf").set_value(True)
    button(app, "Run comparison").click().run()
    ok(app)
    result = app.session_state["cl_results"]["result"]
    assert list(result.trajectories) == ["PID", "NMPC oracle N=3 EKF", "NMPC id N=3 EKF"]
    assert result.identification is not None
    assert all(t.y.shape == (1, 70) for t in result.trajectories.values())
    summary = next(d.value for d in app.dataframe if "controller" in d.value.columns)
    assert {"M-RMSE mean [%]", "ε mean [%]", "time per step [ms]", "infeasible solves"} <= set(summary.columns)
    assert len(app.get("plotly_chart")) == 2  # preview and comparison
    assert len(app.get("download_button")) == 2


def test_closed_loop_bad_reference_says_what_to_change(app):
    app.switch_page("pages/views/closed_loop.py").run()
    app.number_input(key="cl_length").set_value(10)  # the default steps at 20 s and 60 s no longer fit
    app.run()
    assert not app.exception
    assert any("below the episode length 10 s" in e.value for e in app.error)


def test_closed_loop_needs_a_controller_and_previous_plants(app):
    app.switch_page("pages/views/closed_loop.py").run()
    app.multiselect(key="cl_controllers").set_value([])
    button(app, "Run comparison").click().run()
    assert not app.exception and any("at least one controller" in e.value for e in app.error)
    app.radio(key="cl_plant_kind").set_value("previously sampled (Plants page)").run()
    app.multiselect(key="cl_controllers").set_value(["PID (tuned on the nominal plant)"])
    button(app, "Run comparison").click().run()
    assert not app.exception and any("no previously sampled plants" in e.value for e in app.error)


def test_benchmark_runs_a_small_noise_free_comparison(app):
    app.switch_page("pages/views/benchmark.py").run()
    app.radio(key="bench_experiment").set_value(app.radio(key="bench_experiment").options[1])
    app.multiselect(key="bench_controllers").set_value(["pid"])
    app.number_input(key="bench_n").set_value(2)
    button(app, "Run benchmark").click().run()
    assert not app.exception
    assert app.session_state["bench_result"].trajectories["PID"].batch_size == 2
    assert len(app.get("plotly_chart")) >= 1 and len(app.get("download_button")) == 3


def test_benchmark_robustness_map(app):
    app.switch_page("pages/views/benchmark.py").run()
    app.radio(key="bench_experiment").set_value(app.radio(key="bench_experiment").options[2])
    app.multiselect(key="bench_controllers").set_value(["pid"])
    app.multiselect(key="bench_levels").set_value([0, 20])
    app.number_input(key="bench_n").set_value(2)
    button(app, "Run benchmark").click().run()
    assert not app.exception
    assert app.session_state["bench_result"].levels == (0.0, 0.2)


def _wait_for_run(at, name, timeout=180):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        run = runs.run_status(name)
        if not run.running:
            return run
        time.sleep(1.0)
    raise AssertionError(f"training run {name} did not finish in {timeout} s")


def test_training_launch_finishes_and_its_checkpoint_reaches_the_sidebar(app):
    app.switch_page("pages/views/training.py").run()
    app.text_input(key="train_name").set_value("tiny")
    app.selectbox(key="train_stage").set_value(1)
    app.number_input(key="train_iters").set_value(2)
    app.number_input(key="train_batch").set_value(2)
    app.selectbox(key="train_init").set_value("fresh weights")
    app.text_area(key="train_extra").set_value("\n".join(TINY))
    button(app, "Launch training").click().run()
    ok(app)
    assert any("Launched run **tiny**" in s.value for s in app.success)
    run = _wait_for_run(app, "tiny")
    assert run.state == "done", run.message + "\n" + run.output_tail()
    app.run()  # the watcher notices the end and refreshes the whole app
    app.run()
    ok(app)
    assert "run: tiny (done)" in app.selectbox(key="sidebar_checkpoint").options
    assert app.text_input(key="train_name").value.startswith("run-")  # a fresh name for the next launch
    assert app.get("plotly_chart")  # loss and validation curves
    assert any("paper iterations" in d.value.columns for d in app.dataframe)  # the run's Table 3


def test_second_training_launch_is_refused_with_a_clear_message(app, tmp_path):
    blocker = runs.launch("blocker", command=[sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        app.switch_page("pages/views/training.py").run()
        assert any("blocker" in i.value for i in app.info)
        app.text_input(key="train_name").set_value("second")
        button(app, "Launch training").click().run()
        assert not app.exception
        assert any("already going on" in e.value and "blocker" in e.value for e in app.error)
        assert not (tmp_path / "runs" / "second").exists()
    finally:
        runs.stop(blocker.name, kill=True)


@pytest.mark.parametrize("name, extra, text", [("../escape", "", "run name"), ("ok", "no-equals-sign", "key=value")])
def test_bad_training_input_shows_an_error(app, name, extra, text):
    app.switch_page("pages/views/training.py").run()
    app.text_input(key="train_name").set_value(name)
    app.text_area(key="train_extra").set_value(extra)
    button(app, "Launch training").click().run()
    assert not app.exception and any(text in e.value for e in app.error)


SLOW_TRAINER = r"""
import json, signal, sys, time
log = open(sys.argv[1] + "/log.jsonl", "a")
def emit(**e):
    log.write(json.dumps(e) + "\n"); log.flush()
def on_term(*_):
    emit(event="stopped", iter=i); sys.exit(0)
signal.signal(signal.SIGTERM, on_term)
emit(event="start", config={})
for i in range(1, 10_000):
    emit(event="iter", stage=2, iter=i, stage_iter=i, loss=1.0 / i, lr=1e-3, grad_norm=1.0, episodes_per_s=1.0,
         elapsed_s=0.05 * i)
    time.sleep(0.05)
"""


def test_stop_button_ends_a_running_training(app):
    runs.launch("slow", command=[sys.executable, "-c", SLOW_TRAINER, "{out}"])
    try:
        deadline = time.monotonic() + 30
        while runs.run_status("slow").last_iteration is None and time.monotonic() < deadline:
            time.sleep(0.1)
        app.switch_page("pages/views/training.py").run()
        ok(app)
        assert any(m.value == "running" for m in app.metric)
        button(app, "Stop (save and exit)").click().run()
        ok(app)
        run = _wait_for_run(app, "slow", timeout=30)
        assert run.state == "stopped"
        app.run()
        assert any(m.value == "stopped" for m in app.metric)
    finally:
        runs.stop("slow", kill=True)


def test_training_page_shows_a_run_started_outside_the_dashboard(app, tmp_path):
    import json

    folder = tmp_path / "runs" / "shell"
    folder.mkdir(parents=True)
    (folder / "log.jsonl").write_text(json.dumps({"event": "start", "time": time.time(), "config": {}}) + "\n"
                                      + json.dumps({"event": "iter", "iter": 7, "stage": 3, "loss": 0.2}) + "\n")
    app.switch_page("pages/views/training.py").run()
    ok(app)
    assert any("shell" in i.value and "going on" in i.value for i in app.info)
    assert any("outside the dashboard" in i.value for i in app.info)
    assert not [b for b in app.button if b.label.startswith("Stop")]  # no PID: nothing to stop from here
    button(app, "Launch training").click().run()
    assert any("training outside the dashboard" in e.value for e in app.error)


def test_a_corrupt_checkpoint_in_the_sidebar_is_an_error_not_a_crash(tmp_path, monkeypatch):
    import json

    folder = tmp_path / "runs" / "corrupt"
    folder.mkdir(parents=True)
    (folder / "log.jsonl").write_text(json.dumps({"event": "done", "iter": 1}) + "\n")
    (folder / "controller.pt").write_bytes(b"not a checkpoint")
    monkeypatch.setenv("CTXCTRL_RUNS", str(tmp_path / "runs"))
    monkeypatch.setenv("CTXCTRL_CHECKPOINTS", str(tmp_path / "no-shipped"))
    at = AppTest.from_file(str(ROOT / "app.py"), default_timeout=60).run()
    assert not at.exception
    assert at.selectbox(key="sidebar_checkpoint").value == "run: corrupt (done)"
    assert any("not a valid ctxctrl checkpoint" in e.value and "Choose another" in e.value for e in at.error)
    assert at.session_state["checkpoint_path"] is None  # no page will try to use it


def test_closed_loop_runs_the_contextual_controller_of_the_sidebar_checkpoint(tmp_path, monkeypatch):
    import json

    from ctxctrl.controllers.contextual import save_model
    from ctxctrl.model import ContextualControllerModel, ControllerConfig

    folder = tmp_path / "runs" / "small"
    folder.mkdir(parents=True)
    config = ControllerConfig(n_layer=1, n_head=2, n_embd=8, d_mlp=16, n_ctx=100)
    save_model(ContextualControllerModel(config), folder / "controller.pt", meta={"stage": 1, "iter": 5})
    (folder / "log.jsonl").write_text(json.dumps({"event": "done", "iter": 5}) + "\n")
    monkeypatch.setenv("CTXCTRL_RUNS", str(tmp_path / "runs"))
    monkeypatch.setenv("CTXCTRL_CHECKPOINTS", str(tmp_path / "no-shipped"))
    at = AppTest.from_file(str(ROOT / "app.py"), default_timeout=120).run()
    ok(at)
    assert any("stage 1 · iter 5" in c.value for c in at.caption)
    at.switch_page("pages/views/closed_loop.py").run()
    assert at.multiselect(key="cl_controllers").value == ["contextual controller", "PID (tuned on the nominal plant)"]
    button(at, "Run comparison").click().run()
    assert not at.exception
    result = at.session_state["cl_results"]["result"]
    assert list(result.trajectories) == ["contextual", "PID"] and not result.notes
