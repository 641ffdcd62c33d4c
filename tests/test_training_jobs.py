"""Background training runs (ctxctrl.training.jobs) driven by a tiny fake trainer that writes the real log format."""

import json
import os
import signal
import sys
import threading
import time

import pytest

from ctxctrl.training import jobs as training_jobs

# A stand-in for `python -m ctxctrl train`: writes the documented JSONL events, sleeps between iterations,
# saves a checkpoint on SIGTERM and logs "stopped", or fails when asked to.
FAKE_TRAINER = r"""
import json, os, signal, sys, time
out, n, pause, mode = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), sys.argv[4]
os.makedirs(out, exist_ok=True)
log = open(os.path.join(out, "log.jsonl"), "a")
def emit(**e):
    log.write(json.dumps(e) + "\n"); log.flush()
def on_term(*_):
    emit(event="stopped", iter=i); sys.exit(0)
signal.signal(signal.SIGTERM, on_term)
i = 0
emit(event="start", config={"batch_size": 2, "fake": True})
if mode == "fail":
    emit(event="error", message="loss became NaN"); sys.exit(1)
if mode == "crash":
    sys.exit(3)
for i in range(1, n + 1):
    emit(event="iter", stage=1, iter=i, stage_iter=i, loss=1.0 / i, lr=1e-3, grad_norm=0.5,
         episodes_per_s=10.0, elapsed_s=i * pause)
    if i % 2 == 0:
        emit(event="val", stage=1, iter=i, val_m_rmse=0.5 / i, val_m_rmse_mean=0.6 / i)
    time.sleep(pause)
open(os.path.join(out, "controller.pt"), "wb").write(b"weights")
emit(event="done", iter=n, wall_s=n * pause)
"""


def fake(n=4, pause=0.01, mode="ok"):
    return [sys.executable, "-c", FAKE_TRAINER, "{out}", str(n), str(pause), mode]


def wait_until_finished(name, root, timeout=20.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        run = training_jobs.run_status(name, root)
        if not run.running:
            return run
        time.sleep(0.05)
    raise AssertionError(f"run {name} still running after {timeout} s")


def wait_for_iteration(name, root, timeout=20.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if training_jobs.run_status(name, root).last_iteration:
            return
        time.sleep(0.05)
    raise AssertionError(f"run {name} logged no iteration in {timeout} s")


def test_launch_runs_to_done_and_its_checkpoint_becomes_selectable(tmp_path):
    root = tmp_path / "runs"
    run = training_jobs.launch("tiny", root=root, command=fake())
    assert run.state in ("running", "done")
    run = wait_until_finished("tiny", root)
    assert run.state == "done", run.message
    assert run.returncode in (0, None)
    assert list(run.iterations()["iteration"]) == [1, 2, 3, 4]
    assert list(run.validations()["median M-RMSE [%]"]) == pytest.approx([0.25, 0.125])
    assert run.config == {"batch_size": 2, "fake": True}
    assert run.figure().data  # a Plotly figure with traces
    assert run.figure().layout.xaxis.dtick == 1  # 4 iterations: whole numbers on the axis, not 0.5, 1.5 ...
    ckpts = training_jobs.list_checkpoints(checkpoints_root=tmp_path / "none", runs_root=root)
    assert [c.path for c in ckpts] == [root / "tiny" / "controller.pt"]
    assert ckpts[0].source == "run" and "tiny" in ckpts[0].label
    assert training_jobs.current_run(root) is None


def test_running_run_offers_no_checkpoint_yet_and_stop_saves_and_ends_it(tmp_path):
    root = tmp_path / "runs"
    training_jobs.launch("long", root=root, command=fake(n=500, pause=0.05))
    wait_for_iteration("long", root)
    run = training_jobs.run_status("long", root)
    assert run.running and run.pid and training_jobs.current_run(root) == "long"
    assert run.checkpoint is None and training_jobs.list_checkpoints(tmp_path / "none", root) == []
    assert training_jobs.stop("long", root)
    run = wait_until_finished("long", root)
    assert run.state == "stopped"
    assert not training_jobs.stop("long", root)  # nothing to stop any more


def test_second_launch_is_refused_while_one_runs(tmp_path):
    root = tmp_path / "runs"
    training_jobs.launch("first", root=root, command=fake(n=500, pause=0.05))
    with pytest.raises(training_jobs.TrainingBusyError, match="first.*only one training at a time"):
        training_jobs.launch("second", root=root, command=fake())
    assert not (root / "second").exists()
    training_jobs.stop("first", root, kill=True)
    wait_until_finished("first", root)
    assert wait_until_finished(training_jobs.launch("second", root=root, command=fake()).name, root).state == "done"


def test_two_simultaneous_launches_never_both_start(tmp_path):
    root = tmp_path / "runs"
    barrier = threading.Barrier(4)
    outcome = {}

    def go(name):
        barrier.wait()
        try:
            training_jobs.launch(name, root=root, command=fake(n=500, pause=0.05), lock_wait_s=0.2)
            outcome[name] = "started"
        except training_jobs.TrainingBusyError:
            outcome[name] = "refused"

    threads = [threading.Thread(target=go, args=(f"race{i}",)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    started = [n for n, o in outcome.items() if o == "started"]
    assert len(started) == 1 and len(outcome) == 4, outcome
    training_jobs.stop(started[0], root, kill=True)
    wait_until_finished(started[0], root)


def test_stale_lock_of_a_dead_process_does_not_block(tmp_path):
    root = tmp_path / "runs"
    root.mkdir()
    (root / training_jobs.LOCK_NAME).write_text(json.dumps({"pid": 999999, "run": "ghost", "started": "yesterday"}))
    assert training_jobs.current_run(root) is None
    assert wait_until_finished(training_jobs.launch("after", root=root, command=fake()).name, root).state == "done"


def test_killed_run_releases_the_lock_and_reads_as_interrupted(tmp_path):
    root = tmp_path / "runs"
    run = training_jobs.launch("victim", root=root, command=fake(n=500, pause=0.05))
    wait_for_iteration("victim", root)
    os.kill(run.pid, signal.SIGKILL)
    run = wait_until_finished("victim", root)
    assert run.state == "interrupted" and "resume" in run.message
    assert training_jobs.current_run(root) is None


@pytest.mark.parametrize("mode, text", [("fail", "loss became NaN"), ("crash", "exit code 3")])
def test_failed_runs_say_why(tmp_path, mode, text):
    root = tmp_path / "runs"
    training_jobs.launch("bad", root=root, command=fake(mode=mode))
    run = wait_until_finished("bad", root)
    assert run.state == "failed" and text in run.message


@pytest.mark.parametrize(
    "name", ["", "../escape", "a/b", "/abs", ".hidden", "..", "a..b", "x" * 65, "bad name", "semi;colon", None, 3]
)
def test_run_names_are_confined_to_the_runs_folder(tmp_path, name):
    with pytest.raises(ValueError, match="run name"):
        training_jobs.launch(name, root=tmp_path, command=fake())
    assert not any(p.is_dir() for p in tmp_path.iterdir())


def test_run_status_of_unknown_run_is_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match="no run named 'nope'"):
        training_jobs.run_status("nope", tmp_path)


def test_read_log_tolerates_a_cut_last_line_and_garbage(tmp_path):
    path = tmp_path / "log.jsonl"
    path.write_text('{"event": "start"}\nnot json\n[1, 2]\n{"event": "iter", "iter": 1}\n{"event": "it')
    assert [e["event"] for e in training_jobs.read_log(path)] == ["start", "iter"]
    assert training_jobs.read_log(tmp_path / "missing.jsonl") == []


def test_train_command_is_an_argument_list_with_validated_options(tmp_path):
    from ctxctrl.controllers.contextual import save_model
    from ctxctrl.model.transformer import ContextualControllerModel, ControllerConfig

    init = tmp_path / "controller.pt"
    save_model(
        ContextualControllerModel(ControllerConfig(plant="evaporator", n_layer=3, n_head=2, n_embd=8, d_mlp=16)), init
    )
    argv = training_jobs.train_command(
        tmp_path / "r", stages=2, max_iters=3, batch_size=4, init=init, overrides={"model.n_head": 2, "val_size": "8"}
    )
    assert argv[:4] == [sys.executable, "-m", "ctxctrl", "train"]
    assert (
        argv[4:16]
        == [
            "--out",
            str(tmp_path / "r"),
            "--stages",
            "2",
            "--max-iters",
            "3",
            "--batch-size",
            "4",
            "--init",
            str(init),
            "--set",
            "model.n_head=2",
            "--set",
            "val_size=8",
        ][:12]
    )
    sets = [argv[i + 1] for i, a in enumerate(argv) if a == "--set"]
    assert "model.n_layer=3" in sets and "model.n_embd=8" in sets  # the initial checkpoint's architecture
    assert sets.count("model.n_head=2") == 1  # what the user set wins
    with pytest.raises(ValueError, match="initial checkpoint"):
        bad = tmp_path / "bad.pt"
        bad.write_bytes(b"not a checkpoint")
        training_jobs.train_command("o", init=bad)
    assert training_jobs.train_command("o", overrides=["seed=1"])[-2:] == ["--set", "seed=1"]
    assert training_jobs.train_command("o", stages=[1, 2, 3])[-2:] == ["--stages", "1,2,3"]


@pytest.mark.parametrize(
    "kwargs, text",
    [
        (dict(max_iters=0), "iterations must be an integer >= 1"),
        (dict(batch_size=-1), r"batch size must be an integer in \[1, 16384\]"),
        (dict(stages=1.5), "stages must be increasing curriculum stages"),
        (dict(stages=5), "stages must be increasing curriculum stages"),
        (dict(stages=[3, 2]), "stages must be increasing curriculum stages"),
        (dict(init="/no/such/controller.pt"), "initial checkpoint .* does not exist"),
        (dict(config="/no/such.toml"), "config file .* does not exist"),
        (dict(overrides=["novalue"]), "key=value"),
        (dict(overrides={"bad key": 1}), "key=value"),
        (dict(overrides={"k": "a\nb"}), "line break"),
        (dict(overrides=["no_such_setting=1"]), "unknown training setting"),
        (dict(overrides=["model.n_layer=0"]), r"model.n_layer must be an integer in \[1, 64\]"),
        (dict(overrides=["batch_size=many"]), "batch_size"),
    ],
)
def test_train_command_rejects_bad_options(kwargs, text):
    with pytest.raises(ValueError, match=text):
        training_jobs.train_command("out", **kwargs)


def test_unwritable_runs_folder_is_a_clear_error(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    with pytest.raises(PermissionError, match="cannot write the runs folder"):
        training_jobs.launch("x", root=blocker / "runs", command=fake())


def test_list_checkpoints_lists_shipped_ones_first(tmp_path):
    ship = tmp_path / "checkpoints" / "evaporator"
    ship.mkdir(parents=True)
    (ship / "controller.pt").write_bytes(b"x")
    root = tmp_path / "runs"
    wait_until_finished(training_jobs.launch("r1", root=root, command=fake(n=1)).name, root)
    labels = [c.label for c in training_jobs.list_checkpoints(tmp_path / "checkpoints", root)]
    assert labels == ["shipped: evaporator", "run: r1 (done)"]  # named by its folder, checkpoints/<class>/


def _external_run(root, name, age_s=0.0, with_checkpoint=True):
    """A run folder as `ctxctrl train` from a shell leaves it: a log, maybe weights, no run.json."""
    folder = root / name
    folder.mkdir(parents=True)
    log = folder / "log.jsonl"
    log.write_text(
        json.dumps({"event": "start", "time": time.time() - age_s, "config": {}})
        + "\n"
        + json.dumps({"event": "iter", "iter": 1, "loss": 0.5})
        + "\n"
    )
    if with_checkpoint:
        (folder / "controller.pt").write_bytes(b"x")
    os.utime(log, (time.time() - age_s, time.time() - age_s))
    return folder


def test_run_training_outside_the_dashboard_counts_as_running_and_blocks_a_launch(tmp_path):
    root = tmp_path / "runs"
    _external_run(root, "shell")
    run = training_jobs.run_status("shell", root)
    assert run.running and run.external and run.checkpoint is None and "outside the dashboard" in run.message
    assert training_jobs.list_checkpoints(tmp_path / "none", root) == []  # its weights are still being written
    with pytest.raises(training_jobs.TrainingBusyError, match="'shell' is training outside the dashboard"):
        training_jobs.launch("mine", root=root, command=fake())
    assert not training_jobs.stop("shell", root)  # no PID known: stop it where it was started


def test_an_old_unfinished_external_run_reads_as_interrupted(tmp_path):
    root = tmp_path / "runs"
    _external_run(root, "old", age_s=10 * training_jobs.ACTIVE_WINDOW_S)
    run = training_jobs.run_status("old", root)
    assert run.state == "interrupted" and not run.external and run.checkpoint is not None
    assert wait_until_finished(training_jobs.launch("new", root=root, command=fake()).name, root).state == "done"


def test_training_lock_lets_a_shell_trainer_and_the_dashboard_exclude_each_other(tmp_path):
    root = tmp_path / "runs"
    with training_jobs.training_lock(root / "cli"):
        assert training_jobs.current_run(root) == "cli"
        with pytest.raises(training_jobs.TrainingBusyError, match="'cli'"):
            training_jobs.launch("dash", root=root, command=fake())
        with pytest.raises(training_jobs.TrainingBusyError):
            with training_jobs.training_lock(root / "cli2"):
                pass
    assert training_jobs.current_run(root) is None
    training_jobs.launch("dash", root=root, command=fake(n=500, pause=0.05))
    try:
        with pytest.raises(training_jobs.TrainingBusyError, match="'dash'"):
            with training_jobs.training_lock(root / "cli"):
                pass
    finally:
        training_jobs.stop("dash", root, kill=True)
        wait_until_finished("dash", root)


def test_a_launched_trainer_inherits_the_lock_and_training_lock_is_then_a_no_op(tmp_path):
    root = tmp_path / "runs"
    code = (
        "import os, sys\nfrom ctxctrl.training import jobs as training_jobs\n"
        "with training_jobs.training_lock(sys.argv[1]):\n"
        "    print('inherited', os.environ.get(training_jobs.LOCK_FD_ENV) is not None,"
        " training_jobs.current_run(sys.argv[2]))\n"
    )
    run = training_jobs.launch("child", root=root, command=[sys.executable, "-c", code, "{out}", str(root)])
    run = wait_until_finished(run.name, root)
    assert "inherited True child" in run.output_tail(), run.output_tail()


def test_a_run_that_went_on_after_a_stop_is_not_stopped(tmp_path):
    root = tmp_path / "runs"
    folder = _external_run(root, "resumed", age_s=10 * training_jobs.ACTIVE_WINDOW_S)
    with open(folder / "log.jsonl", "a") as f:
        f.write(json.dumps({"event": "stopped", "iter": 1}) + "\n")
        f.write(json.dumps({"event": "iter", "iter": 2, "loss": 0.4}) + "\n")
    os.utime(folder / "log.jsonl", (time.time() - 600, time.time() - 600))
    assert training_jobs.run_status("resumed", root).state == "interrupted"
    with open(folder / "log.jsonl", "a") as f:
        f.write(json.dumps({"event": "done", "iter": 2}) + "\n" + json.dumps({"event": "checkpoint", "iter": 2}) + "\n")
    assert training_jobs.run_status("resumed", root).state == "done"


def test_the_lock_probe_never_waits_while_a_training_holds_the_lock(tmp_path, monkeypatch):
    """Issue 14: ``list_runs`` probes the lock once per run; each probe used to retry for 50 ms."""
    from ctxctrl.training import run_folder

    assert not run_folder.lock_held(tmp_path)  # no lock file
    with training_jobs.training_lock(tmp_path / "cli"):

        def no_waiting(seconds):
            raise AssertionError(f"lock_held slept {seconds} s")

        monkeypatch.setattr(run_folder.time, "sleep", no_waiting)
        assert run_folder.lock_held(tmp_path)
        monkeypatch.undo()
    assert not run_folder.lock_held(tmp_path)  # released: the probe gets its shared lock
    with training_jobs.training_lock(tmp_path / "cli"):  # and the training lock is taken again after the probes
        assert run_folder.lock_held(tmp_path)


def test_train_command_bounds_the_batch_size_like_the_cli():
    with pytest.raises(ValueError, match=r"batch size must be an integer in \[1, 16384\]"):
        training_jobs.train_command("/tmp/x", batch_size=10**9)


@pytest.mark.parametrize("bad", ["fifo log", "fifo run.json", "linked log", "deep line", "huge numbers"])
def test_a_bad_run_is_listed_with_its_problem_and_never_hangs_the_others(tmp_path, bad):
    """Issue 26, cases 8-9: a FIFO named log.jsonl or run.json froze every page; a line nested 100 000 deep
    raised RecursionError; 1e400 or a 401-digit iteration broke the Training page."""
    good = tmp_path / "good"
    good.mkdir()
    (good / "log.jsonl").write_text(
        '{"event": "start", "iter": 0}\n{"event": "iter", "iter": 1, "loss": 0.5}\n{"event": "done", "iter": 1}\n'
    )
    folder = tmp_path / "bad"
    folder.mkdir()
    if bad == "fifo log":
        os.mkfifo(folder / "log.jsonl")
    elif bad == "fifo run.json":
        os.mkfifo(folder / "run.json")
    elif bad == "linked log":
        (folder / "log.jsonl").symlink_to(good / "log.jsonl")
    else:
        lines = (
            ("[" * 100_000 + "]" * 100_000 + "\n")
            if bad == "deep line"
            else (
                '{"event": "iter", "iter": ' + "9" * 401 + ', "loss": 1}\n{"event": "iter", "iter": 2, "loss": 1e400}\n'
            )
        )
        (folder / "log.jsonl").write_text(
            '{"event": "start", "iter": 0}\n' + lines + '{"event": "iter", "iter": 1, "loss": 0.25}\n'
        )
    t0 = time.monotonic()
    listed = {r.name: r for r in training_jobs.list_runs(tmp_path)}
    assert time.monotonic() - t0 < 5
    assert listed["good"].state == "done"
    r = listed["bad"]
    if bad in ("fifo log", "fifo run.json", "linked log"):
        assert r.state == "unreadable" and ("regular file" in r.problem or "link" in r.problem), r.problem
        assert "not a readable run" in r.message
    else:  # the bad lines are skipped, the rest of the run reads
        assert r.last_iteration == 1 and list(r.iterations()["loss"]) == [0.25]
        r.figure()


def paced_log(val_every=10, validation_s=9.0, set_up_s=30.0):
    """A log with known times: a first process that did iterations 1-15 at 3 s each, then a resumed one that
    took ``set_up_s`` before its first iteration, then 1 s per iteration plus ``validation_s`` after every
    ``val_every``-th, up to iteration 40 of 100 (iteration 10 of 70 of stage 2; stage 1 had 30)."""
    cfg = {
        "plant": "cstr",
        "run_stages": [1, 2],
        "stages": [{"max_iters": 30}, {"max_iters": 70}, {"max_iters": 1}, {"max_iters": 1}],
        "val_every": val_every,
    }
    events, t = [{"event": "start", "time": 0.0, "config": cfg}], 0.0
    for i in range(1, 16):
        t += 3.0
        events.append({"event": "iter", "iter": i, "stage": 1, "stage_iter": i, "loss": 1.0, "time": t})
    events += [{"event": "resume", "iter": 15, "time": t + 100}, {"event": "start", "time": t + 101, "config": cfg}]
    t += 101 + set_up_s
    for i in range(16, 41):
        stage, stage_iter = (1, i) if i <= 30 else (2, i - 30)
        events.append(
            {"event": "iter", "iter": i, "stage": stage, "stage_iter": stage_iter, "loss": 1.0 / i, "time": t}
        )
        events[-1]["elapsed_s"] = float(i)  # training time only: 1 s an iteration, validations left out
        if i % val_every == 0:
            events.append({"event": "val", "iter": i, "stage": stage, "val_m_rmse": 0.01 * i, "time": t + 0.5})
            t += validation_s
        t += 1.0
    return events


def test_progress_takes_the_pace_over_a_window_of_whole_validation_periods():
    """Issue 27 item 8: "about 4.7 min left" -> "13.2" -> "3.3" within a minute. The time left is now the
    iterations left times the wall-clock pace of the last 20 iterations (two validation periods: each holds
    one 9-s validation), never a median of the training time alone nor a gap across a restart."""
    p = training_jobs.progress_of(paced_log(), running=True)
    assert (p.iteration, p.planned, p.window) == (40, 100, 20)
    # iterations 21-40: 20 x 1 s plus the validations after iterations 20 and 30
    assert p.seconds_per_iteration == pytest.approx((20 * 1.0 + 2 * 9.0) / 20)
    assert p.eta_s == pytest.approx(60 * 1.9)
    # as the window slides it always holds two validations: the pace does not jump from iteration to iteration
    events = paced_log()
    ends = [k + 1 for k, e in enumerate(events) if e["event"] == "iter" and e["iter"] >= 36]
    paces = [training_jobs.progress_of(events[:end]).seconds_per_iteration for end in ends]
    assert paces == pytest.approx([1.9] * len(ends))
    # a window of 20 rounded up to whole periods of 25: the resumed process's 24 iterations (one validation)
    # and the first process's last; the restart's set-up is left out
    p25 = training_jobs.progress_of(paced_log(val_every=25), running=True)
    assert p25.window == 25
    assert p25.seconds_per_iteration == pytest.approx((24 * 1.0 + 9.0 + 1 * 3.0) / 25)
    assert training_jobs.progress_of(paced_log(), running=False).eta_s is None


def test_progress_text_bar_and_metrics_come_from_the_same_event():
    """Issue 27 item 8: "22 of 200" beside "iteration 24 of 200". Text, bar and figures are of one event."""
    events = paced_log()
    p = training_jobs.progress_of(events)
    assert p.count == "40 of 100" and p.fraction == pytest.approx(0.4)
    text = p.describe()
    assert text.startswith("iteration 40 of 100 · stage 2: 10 of 70 · ")
    assert f"loss {1 / 40:.4g}" in text and p.loss == pytest.approx(1 / 40)
    assert "validation M-RMSE 0.4 mol/L at iteration 40" in text  # the run's class's unit, the val of that event
    assert "1.9 s per iteration (last 20)" in text and "about 1.9 min left" in text
    # before the validation of iteration 40 is logged, the figure shown is that of iteration 30, said so
    assert events[-1]["event"] == "val"
    before = training_jobs.progress_of(events[:-1])
    assert before.iteration == 40 and before.validation_iteration == 30
    assert "validation M-RMSE 0.3 mol/L at iteration 30" in before.describe()


def test_the_run_page_source_is_that_progress(tmp_path):
    folder = tmp_path / "paced"
    folder.mkdir()
    (folder / "log.jsonl").write_text("".join(json.dumps(e) + "\n" for e in paced_log()))
    run = training_jobs.run_status("paced", tmp_path)
    assert run.progress() == training_jobs.progress_of(run.events, running=run.running)
    assert run.progress().iteration == run.last_iteration == 40


def test_a_launched_trainer_writes_each_progress_line_once(tmp_path):
    """Issue 27 item 8: every tqdm line was printed twice in the process output (a redraw for the step and one
    for its figures, then one more on close, all in one carriage-returned line). Launched, the trainer writes
    one plain line per iteration, with the figures of that iteration."""
    tiny = {
        "model.n_layer": 1,
        "model.n_head": 2,
        "model.n_embd": 8,
        "model.d_mlp": 16,
        "model.n_ctx": 16,
        "episode_length": 20,
        "val_size": 2,
        "val_every": 2,
        "checkpoint_every": 2,
        "warmup_iters": 0,
        "threads": 1,
    }
    env = {"CTXCTRL_QUIET": ""}  # the tests' conftest turns the progress display off
    training_jobs.launch("lines", root=tmp_path, stages=1, max_iters=3, batch_size=1, overrides=tiny, env=env)
    run = wait_until_finished("lines", tmp_path, timeout=240)
    assert run.state == "done", run.output_tail()
    text = (tmp_path / "lines" / "output.log").read_text()
    assert "\r" not in text
    lines = [line for line in text.splitlines() if line.startswith("stage 1: iteration")]
    assert [line.split(" · ")[0] for line in lines] == [f"stage 1: iteration {i} of 3" for i in (1, 2, 3)], text
    losses = [e["loss"] for e in run.events if e["event"] == "iter"]
    assert [line.split(" · ")[1] for line in lines] == [f"loss {v:.4f}" for v in losses]  # each its own figures
