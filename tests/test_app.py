"""The dashboard under Streamlit's AppTest: every page renders, a comparison runs, a training launch finishes."""

import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import ctxctrl

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the pages import their shared helpers as `pages`, as under `streamlit run`

from streamlit.testing.v1 import AppTest  # noqa: E402

from ctxctrl.training import jobs as training_jobs  # noqa: E402
from ctxctrl.plants.evaporator import EVAPORATOR  # noqa: E402

PAGES = [
    "pages/views/overview.py",
    "pages/views/plants.py",
    "pages/views/closed_loop.py",
    "pages/views/benchmark.py",
    "pages/views/training.py",
    "pages/views/live.py",
]
# A training run that finishes in seconds: one tiny block, short episodes, 2 validation episodes.
TINY = [
    "model.n_layer=1",
    "model.n_head=2",
    "model.n_embd=8",
    "model.d_mlp=16",
    "model.n_ctx=20",
    "episode_length=20",
    "val_size=2",
    "val_every=1",
    "checkpoint_every=1",
    "warmup_iters=0",
]


@pytest.fixture
def app(tmp_path, monkeypatch):
    """The app with its runs folder in a temporary directory (and the shipped checkpoints as they are)."""
    monkeypatch.setenv("CTXCTRL_RUNS", str(tmp_path / "runs"))
    monkeypatch.chdir(ROOT)
    at = AppTest.from_file(str(ROOT / "app.py"), default_timeout=120)
    at.run()
    assert not at.exception
    return at


def summary_of(at):
    """A page's comparison summary, its two tables (errors; what went wrong and what it cost) joined again."""
    first, more = [d.value for d in at.dataframe if "controller" in d.value.columns][:2]
    return first.merge(more, on="controller")


def ok(at):
    """No exception and no st.error on the page."""
    assert not at.exception, [e.value for e in at.exception]
    assert not at.error, [e.value for e in at.error]


def chart(at, i=0) -> dict:
    """The i-th Plotly chart on the page as the figure's dict (data, layout)."""
    return json.loads(at.get("plotly_chart")[i].proto.spec)


def chart_title(at, i=0) -> str:
    return chart(at, i)["layout"].get("title", {}).get("text", "")


def button(at, label):
    return next(b for b in at.button if b.label == label)


TITLES = dict(
    zip(
        PAGES,
        [
            "ctxctrl — one controller for a whole class of plants",
            "Plants",
            "Closed loop",
            "Benchmark",
            "Training",
            "Live: a running serve loop",
        ],
    )
)


@pytest.mark.parametrize("page", PAGES)
def test_every_page_renders_through_the_app(app, page):
    app.switch_page(page).run()
    ok(app)
    assert [t.value for t in app.title] == [TITLES[page]]
    assert app.number_input(key="sidebar_seed").value == 0
    assert app.selectbox(key="sidebar_checkpoint").value == "shipped: evaporator"
    assert app.selectbox(key="sidebar_plant").value == "evaporator"
    from pages import checkpoint_caption

    path = str(training_jobs.checkpoints_dir() / "evaporator" / "controller.pt")
    caption = checkpoint_caption({**ctxctrl.load_controller(plant=EVAPORATOR).meta, "plant": "evaporator"}, path)
    assert "validation M-RMSE" in caption and any(caption in c.value for c in app.caption)
    assert "stage 4's validation set" in caption and "trained 20" in caption and "held-out" in caption


@pytest.mark.parametrize("page", PAGES[1:])
def test_every_page_renders_on_its_own(page, tmp_path, monkeypatch):
    monkeypatch.setenv("CTXCTRL_RUNS", str(tmp_path / "runs"))
    monkeypatch.chdir(ROOT)
    at = AppTest.from_file(str(ROOT / page), default_timeout=60).run()
    ok(at)
    assert [t.value for t in at.title] == [TITLES[page]]


def sample_on_the_plants_page(at, level, n, duration):
    at.switch_page("pages/views/plants.py").run()
    at.slider(key="plants_level").set_value(level)
    at.number_input(key="plants_n").set_value(n)
    at.number_input(key="plants_duration").set_value(duration)
    button(at, "Sample plants").click().run()
    ok(at)


def launch_on_the_training_page(at, name, stage, iters, extra):
    """Fill the Training page's form (batch 2, fresh weights) and launch."""
    at.switch_page("pages/views/training.py").run()
    at.text_input(key="train_name").set_value(name)
    at.selectbox(key="train_stage").set_value(stage)
    at.number_input(key="train_iters").set_value(iters)
    at.number_input(key="train_batch").set_value(2)
    at.selectbox(key="train_init").set_value("fresh weights")
    at.text_area(key="train_extra").set_value("\n".join(extra))
    button(at, "Launch training").click().run()
    ok(at)


def test_plants_page_samples_plants_and_keeps_them_for_the_closed_loop(app):
    sample_on_the_plants_page(app, 20.0, 3, 30)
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
    app.multiselect(key="cl_controllers").set_value(["pid"])
    button(app, "Run comparison").click().run()
    ok(app)
    traj = next(iter(app.session_state["cl_results"]["result"].trajectories.values()))
    assert traj.batch_size == 1 and "plant 1" in app.session_state["cl_results"]["label"]


def test_plants_page_with_zero_input_does_not_crash(app):
    app.switch_page("pages/views/plants.py").run()
    app.number_input(key="plants_input_P100").set_value(0.0)
    app.number_input(key="plants_input_F200").set_value(0.0)
    button(app, "Sample plants").click().run()
    ok(app)  # zero input is allowed: the plants drain, and the page says where they left their range
    assert app.session_state["sampled_plants"]["input"] == (0.0, 0.0)
    assert "P100 = 0 kPa, F200 = 0 kg/min" in chart_title(app)


def test_closed_loop_compares_pid_and_both_nmpcs_side_by_side(app):
    app.switch_page("pages/views/closed_loop.py").run()
    app.number_input(key="cl_length").set_value(70)
    app.run()
    app.multiselect(key="cl_controllers").set_value(["pid", "nmpc-oracle", "nmpc-id"])
    app.number_input(key="cl_horizon").set_value(3)
    app.toggle(key="cl_noise").set_value(True)
    app.toggle(key="cl_ekf").set_value(True)
    button(app, "Run comparison").click().run()
    ok(app)
    result = app.session_state["cl_results"]["result"]
    assert list(result.trajectories) == ["PID", "NMPC oracle N=3 EKF", "NMPC id N=3 EKF"]
    assert result.identification is not None
    assert all(t.y.shape == (1, 70) for t in result.trajectories.values())
    summary = summary_of(app)
    assert {"M-RMSE mean [%]", "ε mean [%]", "time per step [ms]", "infeasible solves"} <= set(summary.columns)
    assert len(app.get("plotly_chart")) == 2  # preview and comparison
    assert len(app.get("download_button")) == 3  # the scenario (JSON) and the two CSVs


def test_closed_loop_bad_reference_says_what_to_change(app):
    app.switch_page("pages/views/closed_loop.py").run()
    app.number_input(key="cl_length").set_value(10)  # the default steps at 20 s and 60 s no longer fit
    app.run()
    assert not app.exception
    assert any("below the episode's end 10 s" in e.value for e in app.error)


def test_an_emptied_episode_length_says_it_is_empty_and_what_is_allowed_and_lengths_show_as_whole_seconds(app):
    """Issue 35 cosmetics: an empty episode length said "got 0"; lengths showed as "200.00"."""
    app.switch_page("pages/views/closed_loop.py").run()
    assert app.number_input(key="cl_length").proto.format == "%g"
    app.number_input(key="cl_length").set_value(None).run()
    assert not app.exception
    assert any("the episode length [s] is empty; give a value in [2, " in e.value for e in app.error), app.error
    assert not any("got 0" in e.value for e in app.error)
    app.switch_page("pages/views/plants.py").run()
    assert (
        app.number_input(key="plants_duration").proto.format == "%g"
        and app.slider(key="plants_level").proto.format == "%g"
    )
    app.switch_page("pages/views/benchmark.py").run()
    for experiment in app.radio(key="bench_experiment").options:
        app.radio(key="bench_experiment").set_value(experiment).run()
        assert all(n.proto.format == "%g" for n in app.number_input if "[s]" in n.label), experiment
    assert any(n.key == "bench_dist_s" for n in app.number_input)  # the last experiment has a length


def test_closed_loop_needs_a_controller_and_previous_plants(app):
    app.switch_page("pages/views/closed_loop.py").run()
    app.multiselect(key="cl_controllers").set_value([])
    button(app, "Run comparison").click().run()
    assert not app.exception and any("at least one controller" in e.value for e in app.error)
    app.radio(key="cl_plant_kind").set_value("previously sampled (Plants page)").run()
    app.multiselect(key="cl_controllers").set_value(["pid"])
    button(app, "Run comparison").click().run()
    assert not app.exception and any("no previously sampled plants" in e.value for e in app.error)


def test_benchmark_runs_a_small_noise_free_comparison(app):
    app.switch_page("pages/views/benchmark.py").run()
    app.radio(key="bench_experiment").set_value(app.radio(key="bench_experiment").options[1]).run()
    app.multiselect(key="bench_controllers").set_value(["pid"])
    app.number_input(key="bench_n").set_value(2)
    button(app, "Run benchmark").click().run()
    ok(app)
    assert app.session_state["bench_result"]["result"].trajectories["PID"].batch_size == 2
    assert len(app.get("plotly_chart")) >= 1 and len(app.get("download_button")) == 4  # the form's, the results'
    summary = summary_of(app)
    assert list(summary["controller"]) == ["PID"] and list(summary["infeasible solves"]) == ["–"]
    switch_on = next(d.value for d in app.dataframe if "M-RMSE from 5 s median [%]" in d.value.columns)
    assert list(switch_on["controller"]) == ["PID"]  # the switch-on table, beside the summary
    beside = [
        e for e in app.expander if "Beside your run: the committed results of noise-free comparison" in e.label
    ]  # issue 35: side by side
    assert len(beside) == 1 and beside[0].markdown, [e.label for e in app.expander]


def test_benchmark_robustness_map(app):
    app.switch_page("pages/views/benchmark.py").run()
    app.radio(key="bench_experiment").set_value(app.radio(key="bench_experiment").options[2]).run()
    app.multiselect(key="bench_controllers").set_value(["pid"])
    app.multiselect(key="bench_levels").set_value([0, 20])
    app.number_input(key="bench_n").set_value(2)
    button(app, "Run benchmark").click().run()
    ok(app)
    result = app.session_state["bench_result"]["result"]
    assert result.levels == (0.0, 0.2)
    axis = chart(app)["layout"]["yaxis"]
    assert axis["type"] == "log" and all(float(t) == v for t, v in zip(axis["ticktext"], axis["tickvals"]))


def _wait_for_run(at, name, timeout=180):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        run = training_jobs.run_status(name)
        if not run.running:
            return run
        time.sleep(1.0)
    raise AssertionError(f"training run {name} did not finish in {timeout} s")


def test_training_launch_finishes_and_its_checkpoint_reaches_the_sidebar(app):
    launch_on_the_training_page(app, "tiny", 1, 2, TINY)
    assert any("Launched run **tiny**" in s.value for s in app.success)
    run = _wait_for_run(app, "tiny")
    assert run.state == "done", run.message + "\n" + run.output_tail()
    app.run()  # the watcher notices the end, says so and refreshes the whole app
    toasts = [t.proto.body for t in app.get("toast")]
    app.run()
    ok(app)
    assert "run: tiny (done)" in app.selectbox(key="sidebar_checkpoint").options
    assert any("Training run tiny done: controller.pt is selectable" in t for t in toasts), toasts
    assert app.text_input(key="train_name").value.startswith("run-")  # a fresh name for the next launch
    assert app.get("plotly_chart")  # loss and validation curves
    assert any("paper iterations" in d.value.columns for d in app.dataframe)  # the run's Table 3


def test_second_training_launch_is_refused_with_a_clear_message(app, tmp_path):
    blocker = training_jobs.launch("blocker", command=[sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        app.switch_page("pages/views/training.py").run()
        assert any("blocker" in i.value for i in app.info)
        app.text_input(key="train_name").set_value("second")
        button(app, "Launch training").click().run()
        assert not app.exception
        assert any("already going on" in e.value and "blocker" in e.value for e in app.error)
        assert not (tmp_path / "runs" / "second").exists()
    finally:
        training_jobs.stop(blocker.name, kill=True)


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
emit(event="start", config={"run_stages": [2], "stages": [{"max_iters": 1}, {"max_iters": 10_000}], "val_every": 25})
for i in range(1, 10_000):
    emit(event="iter", stage=2, iter=i, stage_iter=i, loss=1.0 / i, lr=1e-3, grad_norm=1.0, episodes_per_s=1.0,
         elapsed_s=0.05 * i)
    time.sleep(0.05)
"""


def test_stop_button_ends_a_running_training(app):
    training_jobs.launch("slow", command=[sys.executable, "-c", SLOW_TRAINER, "{out}"])
    try:
        deadline = time.monotonic() + 30
        while training_jobs.run_status("slow").last_iteration is None and time.monotonic() < deadline:
            time.sleep(0.1)
        app.switch_page("pages/views/training.py").run()
        ok(app)
        assert any(m.value == "running" for m in app.metric)
        assert any(m.label == "iteration" and m.value.endswith(" of 10000") for m in app.metric)
        assert any("s per iteration" in b.proto.text and "min left" in b.proto.text for b in app.get("progress"))
        button(app, "Stop (save and exit)").click().run()
        ok(app)
        run = _wait_for_run(app, "slow", timeout=30)
        assert run.state == "stopped"
        app.run()
        assert any(m.value == "stopped" for m in app.metric)
    finally:
        training_jobs.stop("slow", kill=True)


def test_training_page_shows_a_run_started_outside_the_dashboard(app, tmp_path):
    import json

    folder = tmp_path / "runs" / "shell"
    folder.mkdir(parents=True)
    (folder / "log.jsonl").write_text(
        json.dumps({"event": "start", "time": time.time(), "config": {}})
        + "\n"
        + json.dumps({"event": "iter", "iter": 7, "stage": 3, "loss": 0.2})
        + "\n"
    )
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
    from ctxctrl.model.transformer import ContextualControllerModel, ControllerConfig

    folder = tmp_path / "runs" / "small"
    folder.mkdir(parents=True)
    config = ControllerConfig(plant="evaporator", n_layer=1, n_head=2, n_embd=8, d_mlp=16, n_ctx=100)
    save_model(ContextualControllerModel(config), folder / "controller.pt", meta={"stage": 1, "iter": 5})
    (folder / "log.jsonl").write_text(json.dumps({"event": "done", "iter": 5}) + "\n")
    monkeypatch.setenv("CTXCTRL_RUNS", str(tmp_path / "runs"))
    monkeypatch.setenv("CTXCTRL_CHECKPOINTS", str(tmp_path / "no-shipped"))
    at = AppTest.from_file(str(ROOT / "app.py"), default_timeout=120).run()
    ok(at)
    assert any("stage 1 · iter 5" in c.value for c in at.caption)
    at.switch_page("pages/views/closed_loop.py").run()
    assert at.multiselect(key="cl_controllers").value == ["contextual", "pid"]
    button(at, "Run comparison").click().run()
    assert not at.exception
    result = at.session_state["cl_results"]["result"]
    assert list(result.trajectories) == ["contextual", "PID"] and not result.notes


# ---------------------------------------------------------------------------------------------- issue 14 / 13
def test_inputs_survive_a_round_trip_through_the_other_pages_and_results_say_when_they_are_stale(app):
    sample_on_the_plants_page(app, 10.0, 8, 20)
    for page in PAGES[2:] + PAGES[:1]:  # every other page, then back
        app.switch_page(page).run()
        ok(app)
    app.switch_page("pages/views/plants.py").run()
    ok(app)
    assert app.slider(key="plants_level").value == 10.0 and app.number_input(key="plants_n").value == 8
    assert app.number_input(key="plants_duration").value == 20
    assert chart_title(app).startswith("8 plants at ± 10 %") and not app.warning
    app.number_input(key="plants_n").set_value(5)
    app.number_input(key="plants_duration").set_value(5000)  # beyond its limit: blocked, not replaced
    button(app, "Sample plants").click().run()
    assert not app.exception and any("duration [s] must lie in [2, 2000]; got 5000" in e.value for e in app.error)
    assert len(app.session_state["sampled_plants"]["plants"]) == 8  # nothing was sampled
    assert any("stale" in w.value and "plants was 8" in w.value for w in app.warning)


def test_closed_loop_inputs_and_results_survive_navigation_and_carry_their_checkpoint(app):
    app.switch_page("pages/views/closed_loop.py").run()
    app.number_input(key="cl_length").set_value(80)
    app.run()
    app.multiselect(key="cl_controllers").set_value(["pid", "contextual"])
    app.toggle(key="cl_noise").set_value(True)
    app.number_input(key="cl_pvar").set_value(0.2)
    button(app, "Run comparison").click().run()
    ok(app)
    inputs = app.session_state["cl_results"]["inputs"]
    # the portable path and the training date (issue 35), never the machine's path or the file's mtime
    assert inputs["checkpoint"].startswith("checkpoints/evaporator/controller.pt (trained 20"), inputs["checkpoint"]
    assert str(ROOT) not in json.dumps(inputs, default=str)
    assert inputs["noise"] == "process (every state) 0.2, measurement X2 0.1 %²", inputs["noise"]
    assert inputs["controllers"] == ["PID", "contextual"]
    assert any("made with" in c.value and "controller.pt" in c.value for c in app.caption)
    app.switch_page("pages/views/training.py").run()
    app.switch_page("pages/views/closed_loop.py").run()
    ok(app)
    assert app.number_input(key="cl_length").value == 80 and app.toggle(key="cl_noise").value is True
    assert app.multiselect(key="cl_controllers").value == ["pid", "contextual"]
    assert not app.warning  # the inputs are those of the results
    app.toggle(key="cl_noise").set_value(False)
    button(app, "Run comparison").click().run()
    app.number_input(key="cl_length").set_value(90).run()
    assert any("stale" in w.value and "length [s] was 80" in w.value for w in app.warning)


def test_out_of_range_numbers_are_blocked_with_a_message(app):
    app.switch_page("pages/views/closed_loop.py").run()
    app.number_input(key="cl_horizon").set_value(99)
    app.multiselect(key="cl_controllers").set_value(["nmpc-oracle"])
    button(app, "Run comparison").click().run()
    assert not app.exception and any("NMPC horizon must lie in [1, 30]; got 99" in e.value for e in app.error)
    assert "cl_results" not in app.session_state
    app.number_input(key="sidebar_seed").set_value(-3).run()
    assert any("seed must lie in [0, 2147483647]; got -3" in e.value for e in app.error)
    assert not app.title  # the page waits for a valid seed


def test_names_and_colours_match_across_pages(app):
    from ctxctrl.controllers import names as display_names

    app.switch_page("pages/views/closed_loop.py").run()
    app.number_input(key="cl_length").set_value(70)
    app.run()
    app.multiselect(key="cl_controllers").set_value(["pid", "nmpc-oracle"])
    app.number_input(key="cl_horizon").set_value(3)
    button(app, "Run comparison").click().run()
    ok(app)
    closed = chart(app, 1)["data"]
    summary = summary_of(app)
    app.switch_page("pages/views/benchmark.py").run()
    assert app.multiselect(key="bench_controllers").format_func("nmpc-oracle-10") == "NMPC oracle N=10"
    app.radio(key="bench_experiment").set_value(app.radio(key="bench_experiment").options[1]).run()
    app.multiselect(key="bench_controllers").set_value(["pid", "nmpc-oracle-5"])
    app.number_input(key="bench_n").set_value(1)
    button(app, "Run benchmark").click().run()
    ok(app)
    boxes = chart(app, 0)["data"]
    assert list(summary["controller"]) == ["PID", "NMPC oracle N=3"]
    assert [b["name"] for b in boxes] == ["PID", "NMPC oracle N=5"]
    colour = {t["name"]: t["line"]["color"] for t in closed if t.get("showlegend", True) and "line" in t}
    assert colour["PID"] == display_names.color("pid") == boxes[0]["marker"]["color"]
    assert (
        colour["NMPC oracle N=3"]
        == display_names.color("nmpc-oracle-3")
        == display_names.color("nmpc-oracle-5")
        == boxes[1]["marker"]["color"]
    )
    assert colour["r"] != colour["y_d (reference model)"]


def test_a_symlinked_or_malformed_run_folder_is_listed_with_its_problem_and_no_page_breaks(tmp_path, monkeypatch):
    base = tmp_path / "runs"
    base.mkdir()
    (tmp_path / "elsewhere").mkdir()
    (base / "link").symlink_to(tmp_path / "elsewhere")
    (base / "bad").mkdir()
    (base / "bad" / "log.jsonl").write_text(
        '{"event": "stage_end", "iter": "7"}\n{"event": "done", "iter": null}\nnot json\n'
    )
    (base / "bad" / "run.json").write_text("[1, 2]")
    monkeypatch.setenv("CTXCTRL_RUNS", str(base))
    monkeypatch.chdir(ROOT)
    at = AppTest.from_file(str(ROOT / "app.py"), default_timeout=60).run()
    ok(at)
    for page in PAGES:
        at.switch_page(page).run()
        assert not at.exception, (page, [e.value for e in at.exception])
        assert [t.value for t in at.title] == [TITLES[page]]
    at.switch_page("pages/views/training.py").run()
    labels = at.selectbox(key="train_watch_select").options
    assert "link (unreadable)" in labels and "bad (done)" in labels
    at.selectbox(key="train_watch_select").set_value("link").run()
    assert any("symbolic link" in e.value and "other runs are not affected" in e.value for e in at.error)
    at.selectbox(key="train_watch_select").set_value("bad").run()
    assert not at.exception and any("cannot be tabulated" in w.value for w in at.warning)


def test_the_monitor_follows_a_new_launch(app):
    training_jobs.launch("first", command=[sys.executable, "-c", SLOW_TRAINER, "{out}"])
    try:
        deadline = time.monotonic() + 30  # its SIGTERM handler is in place once it logs (a loaded CPU is slow)
        while training_jobs.run_status("first").last_iteration is None and time.monotonic() < deadline:
            time.sleep(0.1)
        app.switch_page("pages/views/training.py").run()
        assert app.selectbox(key="train_watch_select").value == "first"
        training_jobs.stop("first")
        _wait_for_run(app, "first", timeout=30)
        app.run()
        assert app.selectbox(key="train_watch_select").value == "first"
        assert "first (stopped)" in app.selectbox(key="train_watch_select").options  # the label is fresh
        training_jobs.launch("second", command=[sys.executable, "-c", SLOW_TRAINER, "{out}"])  # e.g. from another tab
        app.run()
        assert app.selectbox(key="train_watch_select").value == "second"
        assert any(m.label == "state" and m.value == "running" for m in app.metric)
    finally:
        for name in ("first", "second"):
            training_jobs.stop(name, kill=True)


@pytest.mark.slow
def test_stop_before_the_first_validation_leaves_a_selectable_controller(app):
    launch_on_the_training_page(
        app, "early", 2, 10_000, [t for t in TINY if not t.startswith("val_every")] + ["val_every=1000"]
    )
    try:
        deadline = time.monotonic() + 180
        while training_jobs.run_status("early").last_iteration is None and time.monotonic() < deadline:
            time.sleep(0.5)
        app.run()
        assert app.selectbox(key="train_watch_select").value == "early"
        button(app, "Stop (save and exit)").click().run()
        run = _wait_for_run(app, "early", timeout=60)
    finally:
        training_jobs.stop("early", kill=True)
    assert run.state == "stopped" and run.checkpoint is not None, run.output_tail()
    assert "no controller saved" not in run.output_tail() and "controller: " in run.output_tail()
    app.run()
    app.run()
    ok(app)
    assert "run: early (stopped, not validated)" in app.selectbox(key="sidebar_checkpoint").options
    assert any("never validated" in s.value and "selectable in the sidebar" in s.value for s in app.success)
    app.selectbox(key="sidebar_checkpoint").set_value("run: early (stopped, not validated)").run()
    assert any("not validated" in c.value for c in app.caption)


# ---------------------------------------------------------------------------------------------- issue 22 item 7 / 27
def test_every_page_renders_for_the_cstr_with_its_units_and_labels(app):
    app.selectbox(key="sidebar_plant").set_value("cstr").run()
    ok(app)
    assert app.session_state["plant_name"] == "cstr"
    for page in PAGES:
        app.switch_page(page).run()
        ok(app)
        assert [t.value for t in app.title] == [TITLES[page]]
    if "shipped: cstr" not in (
        app.selectbox(key="sidebar_checkpoint").options
        if any(s.key == "sidebar_checkpoint" for s in app.selectbox)
        else ()
    ):
        assert any("No contextual controller for the cstr" in i.value for i in app.info)
    app.switch_page("pages/views/plants.py").run()
    labels = [n.label for n in app.number_input]
    assert any(label.startswith("input Tc [K] (295-302)") for label in labels), labels
    assert app.number_input(key="plants_input_Tc").value == pytest.approx(
        float(round(ctxctrl.plants.get("cstr").u0[0], 3))
    )
    assert app.slider(key="plants_level").value == 2.0  # the class's default level
    app.switch_page("pages/views/closed_loop.py").run()
    assert any("level [mol/L]" in d.value.columns for d in app.dataframe)  # the step table in the class's unit
    assert any("mol/L" in n.label for n in app.number_input)
    assert app.number_input(key="cl_length").value == 1500  # 100 samples of 15 s
    layout = chart(app)["layout"]
    assert layout["yaxis"]["title"]["text"] == "Ca [mol/L]"
    app.multiselect(key="cl_controllers").set_value(["pid"])
    button(app, "Run comparison").click().run()
    ok(app)
    result = app.session_state["cl_results"]["result"]
    assert result.trajectories["PID"].plant.name == "cstr"
    summary = summary_of(app)
    assert any("mol/L" in c for c in summary.columns) and "saturated samples" in summary.columns
    app.switch_page("pages/views/benchmark.py").run()
    ok(app)
    assert not any("F1" in o for o in app.radio(key="bench_experiment").options)  # the CSTR's disturbances
    assert any("Ti, Caf" in o for o in app.radio(key="bench_experiment").options)


def test_switching_class_and_back_restores_each_class_inputs_and_results(app):
    app.switch_page("pages/views/closed_loop.py").run()
    app.number_input(key="cl_length").set_value(70)
    app.run()
    app.multiselect(key="cl_controllers").set_value(["pid"])
    button(app, "Run comparison").click().run()
    sample_on_the_plants_page(app, 12.0, 3, 20)
    app.selectbox(key="sidebar_plant").set_value("cstr").run()
    ok(app)
    assert app.slider(key="plants_level").value == 2.0 and "sampled_plants" not in app.session_state
    app.slider(key="plants_level").set_value(3.0)
    button(app, "Sample plants").click().run()  # a form: its values count once submitted
    ok(app)
    app.switch_page("pages/views/closed_loop.py").run()
    assert app.number_input(key="cl_length").value == 1500 and "cl_results" not in app.session_state
    app.selectbox(key="sidebar_plant").set_value("evaporator").run()
    ok(app)
    assert app.number_input(key="cl_length").value == 70
    assert app.multiselect(key="cl_controllers").value == ["pid"]
    assert app.session_state["cl_results"]["result"].trajectories["PID"].plant.name == "evaporator"
    app.switch_page("pages/views/plants.py").run()
    assert app.slider(key="plants_level").value == 12.0 and app.number_input(key="plants_n").value == 3
    assert len(app.session_state["sampled_plants"]["plants"]) == 3
    app.selectbox(key="sidebar_plant").set_value("cstr").run()
    assert app.slider(key="plants_level").value == 3.0  # the CSTR's own edit came back too
    assert app.session_state["sampled_plants"]["plants"].plant.name == "cstr"


def drop_widget_state(at, keys) -> None:
    """What Streamlit does at the end of a fragment's own rerun (the Training monitor's, every 2-10 s): it drops
    the state of every widget that run did not draw, and with it the values the frame had put back."""
    inner = at.session_state._state
    inner = getattr(inner, "_state", inner)
    inner._remove_stale_widgets(set())
    for key in keys:
        inner._new_session_state.pop(key, None)
        inner._old_state.pop(key, None)
    assert not any(key in at.session_state for key in keys)


def test_inputs_survive_when_streamlit_drops_the_widgets_state(app):
    """Issue 27 item 1: staying on Training past its refresh reset every other page's inputs."""
    app.switch_page("pages/views/closed_loop.py").run()
    app.number_input(key="cl_length").set_value(80)
    app.radio(key="cl_plant_kind").set_value("sampled at a chosen perturbation")
    app.run()
    app.multiselect(key="cl_controllers").set_value(["pid"])
    app.toggle(key="cl_noise").set_value(True)
    button(app, "Run comparison").click().run()  # the form's values count once submitted
    app.switch_page("pages/views/training.py").run()
    drop_widget_state(app, ["cl_length", "cl_plant_kind", "cl_noise", "cl_controllers"])
    app.run()
    app.switch_page("pages/views/closed_loop.py").run()
    ok(app)
    assert app.number_input(key="cl_length").value == 80 and app.toggle(key="cl_noise").value is True
    assert app.radio(key="cl_plant_kind").value == "sampled at a chosen perturbation"
    assert app.multiselect(key="cl_controllers").value == ["pid"]
    assert not any("stale" in w.value for w in app.warning)


def values(array) -> list:
    """A trace's x or y as numbers (Plotly writes numpy arrays as base64 typed arrays)."""
    import base64

    import numpy as np

    if isinstance(array, dict) and "bdata" in array:
        return np.frombuffer(base64.b64decode(array["bdata"]), dtype=array["dtype"]).tolist()
    return list(array)


def test_the_preview_draws_r_and_y_d(app):
    """Issue 27 item 2: the preview had x = [0] against 100 values of y (an empty chart)."""
    app.switch_page("pages/views/closed_loop.py").run()
    data = chart(app)["data"]
    assert [d["name"] for d in data] == ["r", "y_d (reference model)"]
    for trace in data:
        x, y = values(trace["x"]), values(trace["y"])
        assert len(x) == len(y) == 100 and x[:2] == [0.0, 1.0] and y[0] == 25.0


def test_overview_and_benchmark_show_the_committed_results_and_the_metrics(app):
    ok(app)
    assert any("Noise-free comparison" in m.value for m in app.markdown)
    assert any("| contextual |" in m.value for m in app.markdown)
    assert any("**M-RMSE**" in m.value for m in app.markdown)
    assert any("**The floor.**" in m.value for m in app.markdown)  # why the oracle is the same on every plant
    assert any("beside the NMPC oracle's" in c.value for c in app.caption)
    floor = next(d.value for d in app.dataframe if "above the oracle's [%]" in d.value.columns).set_index("controller")
    floor = floor.replace("–", "nan").astype(float)  # issue 35 item 3: the numbers side by side, 3 digits
    oracle = floor.loc["NMPC oracle N=10", "M-RMSE median [%]"]
    assert floor.loc["NMPC oracle N=10", "above the oracle's [%]"] == 0 and np.isnan(floor.loc["PID"].iloc[-1])
    assert floor.loc["PID", "above the oracle's [%]"] == pytest.approx(
        floor.loc["PID", "M-RMSE median [%]"] - oracle, rel=0.02
    )
    assert 0 < floor.loc["contextual", "PID-to-oracle gap closed [%]"] < 100
    app.selectbox(key="sidebar_plant").set_value("cstr").run()
    ok(app)
    assert any("perturbed by ± 2 % (k0 ± 5 %" in m.value for m in app.markdown)  # the class's, not its k0's
    app.selectbox(key="sidebar_plant").set_value("evaporator").run()
    app.switch_page("pages/views/benchmark.py").run()
    ok(app)
    assert any("committed evaluation" in s.value for s in app.subheader)
    assert any("| PID |" in m.value for m in app.markdown) and len(app.tabs) >= 2


def test_saturation_is_shown_and_downloads_carry_their_scenario(app):
    from ctxctrl.apps.dashboard.display import saturation_message

    app.switch_page("pages/views/closed_loop.py").run()
    app.multiselect(key="cl_controllers").set_value(["pid"])
    button(app, "Run comparison").click().run()
    ok(app)
    entry = app.session_state["cl_results"]
    trajs = list(entry["result"].trajectories.values())
    message = saturation_message(trajs)
    assert (message is None) == (not any(w.value.startswith("Inputs saturated") for w in app.warning))
    summary = summary_of(app)
    assert "saturated samples" in summary.columns
    from pages import download_name

    quiet = download_name("closed_loop_trajectories", "x", scenario=entry["inputs"])
    noisy = download_name("closed_loop_trajectories", "x", scenario={**entry["inputs"], "noise": "0.1, 0.1"})
    assert quiet != noisy


def test_live_page_follows_a_serve_log_and_shows_a_stopped_loop_as_stopped(app, tmp_path, monkeypatch):
    monkeypatch.setenv("CTXCTRL_LIVE_LOGS", str(tmp_path))  # the folder the page reads logs from
    log, now = tmp_path / "serve.jsonl", time.time()
    lines = [
        {
            "event": "start",
            "time": now - 6,
            "controller": "pid",
            "endpoint": "opc.tcp://127.0.0.1:4840/",
            "plant": "cstr",
        }
    ]
    lines += [
        {
            "k": k,
            "time": now - 5 + k,
            "pv": 0.88,
            "sp": 0.87,
            "mv": [299.8],
            "mv_read": [299.8],
            "mode": "auto" if k < 3 else "manual",
            "status": "auto",
            "step_time_s": 1e-4,
            "latency_s": 0.002,
            "overrun": 1 if k % 2 else 0,
            "overruns": (k + 1) // 2,
        }
        for k in range(6)
    ]
    log.write_text("\n".join(json.dumps(r) for r in lines) + "\n")
    app.switch_page("pages/views/live.py").run()
    app.text_input(key="live_log").set_value("serve.jsonl").run()
    ok(app)
    assert [m.value for m in app.metric][0] == "manual"
    assert any("manual" in m.value and "badge" in m.value for m in app.markdown)
    assert "3 / 3" in [m.value for m in app.metric]  # overruns: shown / whole run
    assert any("overran" in w.value or "ended after the next was due" in w.value for w in app.warning)
    assert "mol/L" in json.dumps(chart(app))  # the class named by the log's start event
    with open(log, "a") as f:
        f.write(json.dumps({"event": "stop", "time": now, "samples": 6, "overruns": 3, "reconnects": 0}) + "\n")
    app.run()
    ok(app)
    assert any("stopped" in m.value and "badge" in m.value for m in app.markdown)
    assert [m.value for m in app.metric][0] == "–"  # no mode for a stopped loop
    app.text_input(key="live_log").set_value("missing.jsonl").run()
    ok(app)
    assert any("no such file" in i.value for i in app.info)
    (tmp_path / "notes.txt").write_text("root:x:0:0:root:/root:/bin/bash\n")
    app.text_input(key="live_log").set_value("notes.txt").run()
    assert any("is not a serve log" in e.value for e in app.error)
    app.text_input(key="live_log").set_value("/etc/passwd").run()
    assert any("outside the folder serve logs are read from" in e.value for e in app.error)
    app.text_input(key="live_log").set_value("serve.jsonl").run()
    app.number_input(key="live_window").set_value(9000).run()
    assert any("samples shown must lie in [10, 5000]; got 9000" in e.value for e in app.error)


def test_live_requests_exist_only_for_a_logged_in_operator_and_reach_the_loop_as_a_request_file(tmp_path, monkeypatch):
    """Issue 35 items 2 and 5: without a login configured no request control is drawn; with one, a logged-in
    operator of a loop that reads requests sends manual/auto and a set-point as a file beside the log (checked
    against the class's set-point range), named after them; the page writes nothing else."""
    from ctxctrl.apps.serve.requests import read_request, request_path

    monkeypatch.setenv("CTXCTRL_LIVE_LOGS", str(tmp_path))
    monkeypatch.chdir(ROOT)
    log, now = tmp_path / "serve.jsonl", time.time()
    start = {"event": "start", "time": now - 2, "controller": "pid", "plant": "evaporator", "requests": True}
    sample = {"k": 0, "time": now - 1, "pv": 24.0, "sp": 23.0, "mv": [190.0, 215.0], "mv_read": [190.0, 215.0]}
    log.write_text(json.dumps(start) + "\n" + json.dumps({**sample, "mode": "auto", "status": "auto"}) + "\n")

    def live(**login):
        at = AppTest.from_file(str(ROOT / "pages/views/live.py"), default_timeout=60)
        for k, v in login.items():
            setattr(at, k, v)
        at.run()
        return at

    plain = live(user={"is_logged_in": True, "email": "ana@plant.example"})  # a user, but no login configured
    ok(plain)
    assert not plain.radio and not [b for b in plain.button if "Send" in b.label]
    assert any("no login configured" in c.value for c in plain.caption)
    assert not request_path(log).exists()

    auth = {"auth": {"redirect_uri": "http://localhost:8501/oauth2callback", "cookie_secret": "x" * 32}}
    out = live(secrets=auth, user={"is_logged_in": False})
    ok(out)
    assert not out.radio and any("Log in" in b.label for b in out.button)

    at = live(secrets=auth, user={"is_logged_in": True, "email": "ana@plant.example"})
    ok(at)
    assert any("logged in as ana@plant.example" in c.value for c in at.caption)
    at.radio(key="live_req_mode").set_value("manual")
    at.checkbox(key="live_req_change").check()
    at.number_input(key="live_req_sp").set_value(30.0)
    next(b for b in at.button if b.label == "Send to the loop").click().run()
    assert any("set-point [%] must lie in [20, 25]; got 30" in e.value for e in at.error)
    assert not request_path(log).exists()
    at.number_input(key="live_req_sp").set_value(22.5)
    next(b for b in at.button if b.label == "Send to the loop").click().run()
    ok(at)
    req = read_request(log, plant=EVAPORATOR)
    assert (req.user, req.mode, req.setpoint) == ("ana@plant.example", "manual", 22.5)
    assert any("by ana@plant.example: waiting" in c.value for c in at.caption)

    start.pop("requests")  # a loop that does not read requests: the operator is told, nothing is offered
    log.write_text(json.dumps(start) + "\n" + json.dumps({**sample, "mode": "auto", "status": "auto"}) + "\n")
    closed = live(secrets=auth, user={"is_logged_in": True, "email": "ana@plant.example"})
    assert not closed.radio and any("does not read requests" in i.value for i in closed.info)


REPLAY_TRAINER = r"""
import json, sys, time
events = json.load(open(sys.argv[2]))
with open(sys.argv[1] + "/log.jsonl", "a") as log:
    log.write("".join(json.dumps(e) + "\n" for e in events))
time.sleep(120)
"""


def test_training_progress_metric_bar_and_text_show_one_iteration(app, tmp_path):
    """Issue 27 item 8: the page said "22 of 200" beside "iteration 24 of 200", and a time left that jumped.
    Its metrics, its bar and the bar's text are now one source (training_jobs.progress_of) of one event."""
    sys.path.insert(0, str(ROOT / "tests"))
    from test_training_jobs import paced_log

    events = tmp_path / "events.json"
    events.write_text(json.dumps(paced_log()))
    training_jobs.launch("paced", command=[sys.executable, "-c", REPLAY_TRAINER, "{out}", str(events)])
    try:
        deadline = time.monotonic() + 30
        while training_jobs.run_status("paced").last_iteration != 40 and time.monotonic() < deadline:
            time.sleep(0.1)
        app.switch_page("pages/views/training.py").run()
        ok(app)
        metrics = {m.label: m.value for m in app.metric}
        assert metrics["state"] == "running" and metrics["iteration"] == "40 of 100"
        assert metrics["last loss"] == f"{1 / 40:.4g}" and metrics["last validation M-RMSE [mol/L]"] == "0.4"
        (bar,) = app.get("progress")
        assert bar.proto.value == 40  # percent
        assert bar.proto.text.startswith("iteration 40 of 100 · stage 2: 10 of 70 · ")
        assert "about 1.9 min left" in bar.proto.text
        assert not [c for c in app.caption if "per iteration" in c.value]  # no second, disagreeing line
    finally:
        training_jobs.stop("paced", kill=True)


# ---------------------------------------------------------------------------------------------- issue 27 (part A)
def two_runs_app(tmp_path, monkeypatch, query=None, page="pages/views/closed_loop.py"):
    """The app with two small finished runs of different gains (and one that does not load) and no shipped
    controller; ``query``: the URL's query parameters it opens ``page`` with."""
    from test_evaluate import tiny_checkpoint

    for name, gain in (("low", 1.0), ("high", 3.0)):
        tiny_checkpoint(tmp_path / "runs" / name / "controller.pt", kp_scale=gain)
        (tmp_path / "runs" / name / "log.jsonl").write_text(json.dumps({"event": "done", "iter": 1}) + "\n")
    (tmp_path / "runs" / "broken").mkdir(exist_ok=True)
    (tmp_path / "runs" / "broken" / "controller.pt").write_bytes(b"not a checkpoint")
    (tmp_path / "runs" / "broken" / "log.jsonl").write_text(json.dumps({"event": "done", "iter": 1}) + "\n")
    monkeypatch.setenv("CTXCTRL_RUNS", str(tmp_path / "runs"))
    monkeypatch.setenv("CTXCTRL_CHECKPOINTS", str(tmp_path / "no-shipped"))
    monkeypatch.chdir(ROOT)
    at = AppTest.from_file(str(ROOT / "app.py"), default_timeout=120)
    if query is not None:  # a link to the page with these parameters
        at.query_params.update(query)
        at.switch_page(page)
    return at.run()


def test_two_checkpoints_compare_side_by_side_on_the_closed_loop_and_a_broken_one_is_a_note(tmp_path, monkeypatch):
    at = two_runs_app(tmp_path, monkeypatch)
    at.selectbox(key="sidebar_checkpoint").set_value("run: low (done)").run()
    at.switch_page("pages/views/closed_loop.py").run()
    ok(at)
    assert at.multiselect(key="cl_checkpoints").options == ["run: broken (done)", "run: high (done)"]
    at.number_input(key="cl_length").set_value(70)
    at.multiselect(key="cl_checkpoints").set_value(["run: high (done)", "run: broken (done)"])
    button(at, "Run comparison").click().run()
    assert not at.exception
    result = at.session_state["cl_results"]["result"]
    assert list(result.trajectories) == ["contextual", "PID", "contextual (runs/high)"]
    summary = summary_of(at).set_index("controller")
    assert summary.loc["contextual", "M-RMSE mean [%]"] != summary.loc["contextual (runs/high)", "M-RMSE mean [%]"]
    assert any("contextual (runs/broken) skipped" in w.value and "not a valid" in w.value for w in at.warning)
    lines = [t for t in chart(at, 1)["data"] if t.get("mode") != "markers"]  # not the saturated samples' marks
    legend = {t["name"]: t["line"]["color"] for t in lines if t.get("showlegend", True)}
    assert legend["contextual"] != legend["contextual (runs/high)"]
    inputs = at.session_state["cl_results"]["inputs"]
    assert inputs["controllers"] == ["contextual", "PID", "contextual (runs/high)", "contextual (runs/broken)"]


def test_the_closed_loop_scenario_lives_in_the_url_and_a_bad_field_is_named(tmp_path, monkeypatch):
    query = {
        "length": "40",
        "steps": "0:25,10:22",
        "disturbances": "20:F1:0.1:relative:0",
        "plants": "sampled",
        "n": "500",  # out of range: refused, named; the rest applies
        "noise": "1",
        "controllers": "pid,contextual",
        "checkpoints": str(tmp_path / "runs" / "high" / "controller.pt"),
        "checkpoint": str(tmp_path / "runs" / "low" / "controller.pt"),
        "seed": "7",
    }
    at = two_runs_app(tmp_path, monkeypatch, query)
    assert not at.exception
    assert any("n (the number of plants): must be a whole number in [1, 32]; got '500'" in e.value for e in at.error)
    assert at.number_input(key="cl_length").value == 40 and at.toggle(key="cl_noise").value is True
    assert at.radio(key="cl_plant_kind").value.startswith("sampled") and at.number_input(key="cl_n").value == 4
    assert at.multiselect(key="cl_controllers").value == ["pid", "contextual"]
    assert at.multiselect(key="cl_checkpoints").value == ["run: high (done)"]
    assert at.selectbox(key="sidebar_checkpoint").value == "run: low (done)"
    assert at.number_input(key="sidebar_seed").value == 7
    steps = next(d.value for d in at.dataframe if "time [s]" in d.value.columns and "level [%]" in d.value.columns)
    assert steps.values.tolist() == [[0.0, 25.0], [10.0, 22.0]]
    assert at.query_params["length"] == "40" and at.query_params["n"] == "4"  # the page writes what it holds
    at.number_input(key="cl_length").set_value(50).run()
    assert at.query_params["length"] == "50" and not at.error
    for page in PAGES:  # the inputs survive the other pages and the URL comes back
        at.switch_page(page).run()
    at.switch_page("pages/views/closed_loop.py").run()
    assert at.number_input(key="cl_length").value == 50 and at.query_params["steps"] == "0:25,10:22"
    shared = dict(at.query_params)
    again = two_runs_app(tmp_path, monkeypatch, shared)  # a shared link: a fresh session, the same inputs
    ok(again)
    assert again.number_input(key="cl_length").value == 50 and dict(again.query_params) == shared


def test_a_link_naming_another_class_switches_the_sidebar_to_it_and_its_fields_are_that_classs(tmp_path, monkeypatch):
    """Issue 33 item 1: the page reads a link for its own class; a link that names another switches to it."""
    at = two_runs_app(tmp_path, monkeypatch, {"plant": "cstr", "length": "150", "pvar": "0,0.05"})
    assert not at.exception and not [e.value for e in at.error if "scenario" in e.value]  # all of it applied
    assert at.selectbox(key="sidebar_plant").value == "cstr" and at.number_input(key="cl_length").value == 150
    assert at.number_input(key="cl_pvar_T").value == 0.05  # the CSTR's two states (the evaporator has one)


def test_closed_loop_item_10_details(app, monkeypatch):
    from streamlit.elements.widgets import data_editor

    warned = []
    monkeypatch.setattr(data_editor._LOGGER, "warning", lambda msg, *a: warned.append(msg))
    app.switch_page("pages/views/closed_loop.py").run()
    assert "ms" not in app.number_input(key="cl_horizon").help  # no speed figures in the UI
    app.radio(key="cl_plant_kind").set_value(app.radio(key="cl_plant_kind").options[1]).run()
    app.number_input(key="cl_n").set_value(2)
    app.number_input(key="cl_length").set_value(70)
    app.multiselect(key="cl_controllers").set_value(["pid", "contextual"])
    button(app, "Run comparison").click().run()
    ok(app)
    data = chart(app, 1)["data"]
    dashes = {(t["name"], t["line"].get("dash")) for t in data if t.get("legendgroup") == "PID"}
    assert {d for _, d in dashes} == {"solid", "dash"}  # each episode its own line style
    assert {"episode 0", "episode 1"} <= {t["name"] for t in data}
    assert chart_title(app, 1) == "episodes 0, 1 of 2"
    made = next(c.value for c in app.caption if c.value.startswith("made with "))
    assert made.count("seed") == 1 and "plants 2 at ± 5 % · seed 0 ·" in made, made  # was "…, seed 0 · seed 0"
    app.multiselect(key="cl_episodes").set_value([]).run()
    assert chart_title(app, 1) == "episode 0 of 2" and any("No episode chosen" in i.value for i in app.info)
    app.session_state["_cl_steps_value"] = app.session_state["_cl_steps_value"].set_axis([0, 2, 5])  # rows added
    app.switch_page("pages/views/training.py").run()
    app.switch_page("pages/views/closed_loop.py").run()
    assert not [w for w in warned if "hide_index" in w]
    app.session_state["_cl_disturbances_value"] = app.session_state["_cl_disturbances_value"].iloc[:0]
    from ctxctrl.sim.disturbances import TABLE_COLUMNS
    import pandas as pd

    set_rows = pd.DataFrame([[20.0, "F1", 0.1, "relative", 0.0]], columns=list(TABLE_COLUMNS))
    app.session_state["_cl_disturbances_value"] = set_rows
    app.switch_page("pages/views/training.py").run()
    app.switch_page("pages/views/closed_loop.py").run()
    assert any("stale" in w.value and "there were no disturbances" in w.value for w in app.warning)


def test_the_plants_page_takes_its_plant_limit_from_the_library(app):
    """Issue 27 item 10: the number of plants was limited to 1-100 on Plants, 1-32 on Closed loop (which runs
    the Plants page's plants as "previously sampled") and 1-200 on Benchmark. Plants now states and checks
    the library's limit (ctxctrl.apps.dashboard.limits.CLOSED_LOOP_LIMITS); and plants that leave their range are listed
    as words, not a Python list."""
    from ctxctrl.apps.dashboard.limits import CLOSED_LOOP_LIMITS

    low, high = CLOSED_LOOP_LIMITS["n"]
    app.switch_page("pages/views/plants.py").run()
    assert app.number_input(key="plants_n").label == f"number of plants ({low}-{high})"
    app.number_input(key="plants_n").set_value(high + 1)
    button(app, "Sample plants").click().run()
    assert any(f"the number of plants must lie in [{low}, {high}]; got {high + 1}" in e.value for e in app.error)
    app.number_input(key="plants_n").set_value(2)
    app.number_input(key="plants_input_P100").set_value(400.0)  # both inputs at their top: they leave their range
    app.number_input(key="plants_input_F200").set_value(400.0)
    button(app, "Sample plants").click().run()
    ok(app)
    assert any(w.value.startswith("Plants 0, 1 left the physical range") for w in app.warning), app.warning


def test_two_checkpoints_compare_on_the_benchmark(tmp_path, monkeypatch):
    at = two_runs_app(tmp_path, monkeypatch)
    at.selectbox(key="sidebar_checkpoint").set_value("run: low (done)").run()
    at.switch_page("pages/views/benchmark.py").run()
    ok(at)
    at.radio(key="bench_experiment").set_value(at.radio(key="bench_experiment").options[1]).run()
    at.multiselect(key="bench_controllers").set_value(["contextual"])
    at.multiselect(key="bench_checkpoints").set_value(["run: high (done)"])
    at.number_input(key="bench_n").set_value(1)
    button(at, "Run benchmark").click().run()
    ok(at)
    summary = summary_of(at)
    assert list(summary["controller"]) == ["contextual", "contextual (runs/high)"]
    assert summary["M-RMSE mean [%]"].nunique() == 2


def test_the_benchmark_form_lives_in_the_url_and_a_file_and_a_bad_field_is_named(tmp_path, monkeypatch):
    """Issue 27: the Benchmark page's form (experiment and its fields, plants, seed, controllers, checkpoints) in
    the URL and in a JSON file, read by the same code as the Closed loop's scenario."""
    from ctxctrl.apps.dashboard.scenario import scenario_from_json

    bench = "pages/views/benchmark.py"
    query = {
        "experiment": "long-run",
        "long_length": "900",
        "n": "500",  # out of range: refused, named; the rest applies
        "controllers": "pid,nmpc-oracle-10",
        "checkpoints": str(tmp_path / "runs" / "high" / "controller.pt"),
        "checkpoint": str(tmp_path / "runs" / "low" / "controller.pt"),
        "seed": "7",
    }
    at = two_runs_app(tmp_path, monkeypatch, query, page=bench)
    assert not at.exception
    assert any("n (the number of plants): must be a whole number in [1, 200]; got '500'" in e.value for e in at.error)
    assert at.radio(key="bench_experiment").value.startswith("long run")
    assert at.number_input(key="bench_long_s").value == 900 and at.number_input(key="bench_n").value == 8
    assert at.multiselect(key="bench_controllers").value == ["pid", "nmpc-oracle-10"]
    assert at.multiselect(key="bench_checkpoints").value == ["run: high (done)"]
    assert at.selectbox(key="sidebar_checkpoint").value == "run: low (done)"
    assert at.number_input(key="sidebar_seed").value == 7
    assert at.query_params["long_length"] == "900" and at.query_params["n"] == "8"  # the page writes what it holds
    assert "levels" not in at.query_params  # another experiment's field
    assert any(b.proto.label == "Save this scenario (JSON)" for b in at.get("download_button"))
    shared = dict(at.query_params)
    again = two_runs_app(tmp_path, monkeypatch, shared, page=bench)  # a shared link: a fresh session, the same form
    ok(again)
    assert again.number_input(key="bench_long_s").value == 900 and dict(again.query_params) == shared
    from ctxctrl.apps.dashboard.scenario import scenario_from_params, scenario_to_json

    text = scenario_to_json(scenario_from_params(shared, EVAPORATOR, "benchmark").values, "benchmark")
    assert scenario_from_json(text, EVAPORATOR, "benchmark").values["long_length"] == 900


def test_the_benchmark_takes_its_limits_from_the_library(app):
    """Issue 27 item 10: Benchmark allowed 1-200 plants and long runs of 240-3600 s of its own (a run of less than
    720 s was refused by ctxctrl.evaluation.evaluate.long_run only after the press); both now come from
    ctxctrl.apps.dashboard.limits.BENCHMARK_LIMITS, drawn from what the library enforces."""
    from ctxctrl.apps.dashboard.limits import BENCHMARK_LIMITS

    app.switch_page("pages/views/benchmark.py").run()
    low, high = BENCHMARK_LIMITS["n"]
    assert app.number_input(key="bench_n").label == f"plants (episodes, {low}-{high})"
    app.radio(key="bench_experiment").set_value(
        next(o for o in app.radio(key="bench_experiment").options if o.startswith("long run"))
    ).run()
    low, high = BENCHMARK_LIMITS["long_samples"]
    assert app.number_input(key="bench_long_s").label == f"length [s] ({low}-{high})"
    app.number_input(key="bench_long_s").set_value(300)
    button(app, "Run benchmark").click().run()
    assert not app.exception
    assert any(f"the long run's length [s] must lie in [{low}, {high}]; got 300" in e.value for e in app.error)


def test_a_rerun_loads_no_checkpoint_again_however_many_are_listed(tmp_path, monkeypatch):
    """The sidebar reads the class of every listed checkpoint on each script run; with more checkpoints than the
    model cache held (8 then) every rerun reloaded them all (the Training page's 2-s refresh took 0.9 s with 11)."""
    import json

    from ctxctrl.controllers import contextual
    from ctxctrl.model.transformer import ContextualControllerModel, ControllerConfig

    config = ControllerConfig(plant="evaporator", n_layer=1, n_head=2, n_embd=8, d_mlp=16, n_ctx=16)
    for i in range(12):
        folder = tmp_path / "runs" / f"run-{i:02d}"
        folder.mkdir(parents=True)
        contextual.save_model(ContextualControllerModel(config), folder / "controller.pt", meta={"stage": 1, "iter": i})
        (folder / "log.jsonl").write_text(json.dumps({"event": "done", "iter": i}) + "\n")
    monkeypatch.setenv("CTXCTRL_RUNS", str(tmp_path / "runs"))
    monkeypatch.setenv("CTXCTRL_CHECKPOINTS", str(tmp_path / "no-shipped"))
    loads = []
    real = contextual.load_model
    monkeypatch.setattr(contextual, "load_model", lambda path, *a, **k: loads.append(path) or real(path, *a, **k))
    at = AppTest.from_file(str(ROOT / "app.py"), default_timeout=120).run()
    ok(at)
    assert len(set(loads)) == 12
    loads.clear()
    at.run()
    at.switch_page("pages/views/training.py").run()
    ok(at)
    assert loads == []


def _listening_addresses(port: int) -> set[str]:
    """The local IPv4 addresses with a socket listening on ``port`` (from /proc/net/tcp)."""
    import socket
    import struct

    found = set()
    with open("/proc/net/tcp") as f:
        for line in f.readlines()[1:]:
            local, state = line.split()[1], line.split()[3]
            address, at = local.split(":")
            if state == "0A" and int(at, 16) == port:
                found.add(socket.inet_ntoa(struct.pack("<I", int(address, 16))))
    return found


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/net/tcp").exists(), reason="reads the listening sockets from /proc/net/tcp")
def test_make_app_listens_on_localhost_only_unless_asked(tmp_path):
    """Issue 35: `streamlit run app.py` with the project's .streamlit/config.toml (as `make app` runs it) listens on
    127.0.0.1 only: not on 0.0.0.0, and a connection to this machine's network address is refused."""
    import socket
    import subprocess
    import urllib.request

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {k: v for k, v in os.environ.items() if not k.startswith("STREAMLIT_")}
    env.update(CTXCTRL_RUNS=str(tmp_path / "runs"), CTXCTRL_QUIET="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "streamlit", "run", "app.py", "--server.headless", "true", "--server.port", str(port)],
        cwd=ROOT,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 120
        while True:
            try:
                if urllib.request.urlopen(f"http://127.0.0.1:{port}/_stcore/health", timeout=2).read() == b"ok":
                    break
            except OSError:
                pass
            assert proc.poll() is None and time.monotonic() < deadline, "streamlit did not start"
            time.sleep(0.5)
        assert _listening_addresses(port) == {"127.0.0.1"}
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:  # this machine's address on its network
            try:
                probe.connect(("192.0.2.255", 9))
                outside = probe.getsockname()[0]
            except OSError:
                outside = None
        if outside and not outside.startswith("127."):
            with pytest.raises(OSError):
                socket.create_connection((outside, port), timeout=2).close()
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
