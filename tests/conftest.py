"""Fixtures shared by the test files: the tiny model and training settings (and a factory of tiny training
configs), a tiny checkpoint, a user's class file written outside the repository, and a snapshot of a folder (for
the tests that a write lost nothing)."""

import copy
import os
from pathlib import Path

import numpy as np
import pytest
import torch

os.environ.setdefault("CTXCTRL_QUIET", "1")
torch.set_num_threads(1)

#: The smallest contextual model the tests build (sizes only: the class fills the scales and the initial PI).
TINY_MODEL = dict(n_layer=1, n_head=2, n_embd=8, d_mlp=16, n_ctx=16)

#: Training settings that run stage 3 for two iterations, a few seconds on one core (``stages`` lists all four
#: curriculum stages: TrainConfig takes them by position).
TINY_TRAINING = dict(
    model=TINY_MODEL,
    run_stages=[3],
    batch_size=4,
    episode_length=20,
    val_size=4,
    val_every=2,
    checkpoint_every=2,
    warmup_iters=1,
    restart_iters=5,
    threads=1,
    stages=[dict(tolerance=0.0, max_iters=1)] * 2
    + [dict(tolerance=0.0, max_iters=2), dict(tolerance=0.0, max_iters=1)],
)

#: Training settings of a whole (tiny) curriculum, the four stages a few iterations each on 30-sample episodes:
#: the base of :func:`tiny_config` (tests/test_train.py runs one or several stages of it).
TINY_CURRICULUM = dict(
    {k: v for k, v in TINY_TRAINING.items() if k != "run_stages"},  # every stage runs
    episode_length=30,
    val_every=3,
    warmup_iters=2,
    stages=[
        dict(tolerance=0.0, max_iters=6, batch_size=1),
        dict(tolerance=0.0, max_iters=3),
        dict(tolerance=0.0, max_iters=3),
        dict(tolerance=0.0, max_iters=2),
    ],
)

#: A user's own class in one file, as docs/plants.md writes one: two tanks in cascade (the class of
#: tests/test_new_class.py), registered as ``twotank`` from its own file.
TWO_TANK_FILE = '''"""Two tanks in cascade: a user's own plant class, in its own file."""

from ctxctrl.plants import Constant, ControllerDefaults, Noise, PlantClass, Signal, register
from ctxctrl.plants.reference_model import ReferenceModel

TORRICELLI = 0.5  # outflow ~ level ** TORRICELLI


def derivatives(x, u, th):
    h1, h2 = x
    (q,) = u
    out1 = th["a1"] * h1**TORRICELLI
    return (q - out1) / th["A1"], (out1 - th["a2"] * h2**TORRICELLI) / th["A2"]


TWO_TANKS = register(
    PlantClass(
        "twotank",
        "two tanks in cascade (a user's file)",
        states=(
            Signal("h1", "m", 0.0, 5.0, "upper tank level", scale=0.5),
            Signal("h2", "m", 0.0, 5.0, "lower tank level", scale=0.5),
        ),
        inputs=(Signal("q", "m3/s", 0.0, 1.0, "inflow", scale=0.1),),
        output="h2",
        constants=(
            Constant("A1", 1.0, "m2", "upper tank area"),
            Constant("A2", 1.0, "m2", "lower tank area"),
            Constant("a1", 0.5, "m2.5/s", "upper outflow coefficient"),
            Constant("a2", 0.4, "m2.5/s", "lower outflow coefficient"),
        ),
        derivatives=derivatives,
        ts=1.0,
        x0=(0.64, 1.0),
        setpoint_range=(0.8, 1.2),
        hold_range=(10, 30),
        reference_model=ReferenceModel.tustin(0.0, 5.0, 1.0),
        perturbation=0.1,
        noise=Noise(1e-6, 1e-6),
        disturbances={"a2": 0.1},
        controller=ControllerDefaults(
            e_scale=0.1, u_scale=(0.1,), kp_init=(0.5,), ki_init=(0.05,), pid_gains=((0.5, 0.05, 0.0),)
        ),
    )
)
'''


#: Tests left out of the fast lane (`make check`: ``-m "not slow and not browser"``) beside those marked in their
#: own files: each compiles with inductor or AOTInductor, runs real training, evaluation or OPC UA processes, or
#: took 5 CPU-seconds or more (15 s or more of wall time) in the lane measured on 2026-12-21 with
#: ``CTXCTRL_TEST_TIMES`` (966 tests, 262 CPU-seconds in all; these took about a third of the lane's time).
#: `make test` (CI) runs them all. File -> test names (every case of a parametrised one); tests/test_cli.py checks
#: that each still exists. ``CTXCTRL_TEST_TIMES=<file>`` records every test's wall and CPU seconds (its own and
#: its waited-for children's): CPU seconds measure a lane on a busy machine.
SLOW_TESTS = {
    "test_compiled.py": (
        "test_compiled_controller_equals_the_eager_one_past_the_context",
        "test_a_second_controller_loads_the_package_without_compiling",
        "test_compiling_fails_the_eager_step_runs_with_a_notice",
        "test_large_batches_run_eager_with_fused_attention",
        "test_a_failing_package_mid_episode_hands_over_to_the_eager_step",
    ),
    "test_export.py": (
        "test_pt2_package_runs_with_torch_alone_and_equals_the_controller",
        "test_a_package_json_is_hashed_with_its_package",
    ),
    "test_train.py": (
        "test_compiled_rollout_equals_the_eager_one",
        "test_resume_after_a_simulated_kill_continues_identically",
        "test_loss_decreases_on_stage_one",
        "test_validate_start_lets_a_stage_hand_back_the_weights_it_started_from",
    ),
    "test_model.py": ("test_fused_attention_stays_compiled_across_many_window_patterns",),
    "test_training_jobs.py": (
        "test_a_launched_trainer_writes_each_progress_line_once",
        "test_a_launched_trainer_inherits_the_lock_and_training_lock_is_then_a_no_op",
    ),
    "test_serve.py": (
        "test_server_killed_then_back_resumes_bumpless",
        "test_pid_loop_equals_closed_loop",
        "test_node_deleted_mid_run_stops_naming_it",
        "test_cli_configuration_error_exits_2_naming_the_tag",
        "test_plant_server_holds_its_steady_state_until_a_first_mv_write",
        "test_bad_pv_holds_then_falls_back",
        "test_contextual_loop_equals_closed_loop",
    ),
    "test_evaluate_sections.py": ("test_disturbance_rejection_tiny_offset_free_beats_plain_nmpc",),
    "test_app.py": (
        "test_training_launch_finishes_and_its_checkpoint_reaches_the_sidebar",
        "test_second_training_launch_is_refused_with_a_clear_message",
        "test_stop_button_ends_a_running_training",
        "test_the_monitor_follows_a_new_launch",
        "test_training_progress_metric_bar_and_text_show_one_iteration",
        "test_closed_loop_compares_pid_and_both_nmpcs_side_by_side",
        "test_two_checkpoints_compare_side_by_side_on_the_closed_loop_and_a_broken_one_is_a_note",
    ),
    "test_evaluation_folder.py": (
        "test_sigkill_at_random_moments_leaves_the_old_run_or_the_whole_new_one",
        "test_disk_full_on_a_real_small_file_system",
        "test_two_concurrent_evaluate_processes_never_mix",
    ),
    "test_faults.py": ("test_sigint_saves_like_sigterm",),
    "test_new_class.py": ("test_the_dashboard_pages_render_with_the_class",),
}


def pytest_collection_modifyitems(config, items):
    for item in items:
        if getattr(item, "originalname", item.name) in SLOW_TESTS.get(item.path.name, ()):
            item.add_marker(pytest.mark.slow)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_call(item):
    record = os.environ.get("CTXCTRL_TEST_TIMES")
    if not record:
        yield
        return
    import json
    import resource
    import time

    def cpu():
        own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
        return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime

    wall, used = time.perf_counter(), cpu()
    yield
    with open(record, "a") as f:
        f.write(json.dumps({"test": item.nodeid, "wall_s": time.perf_counter() - wall, "cpu_s": cpu() - used}) + "\n")


@pytest.fixture
def rng():
    return np.random.default_rng(0)


@pytest.fixture
def tiny_model() -> dict:
    """:data:`TINY_MODEL`, a fresh copy."""
    return dict(TINY_MODEL)


@pytest.fixture
def tiny_training() -> dict:
    """:data:`TINY_TRAINING`, a fresh copy (a table for ``TrainConfig.from_dict`` with ``plant`` added)."""
    return {**TINY_TRAINING, "model": dict(TINY_MODEL), "stages": [dict(s) for s in TINY_TRAINING["stages"]]}


@pytest.fixture
def tiny_config():
    """``make(**settings) -> TrainConfig``: :data:`TINY_CURRICULUM` (a fresh copy) for the evaporator, with
    ``settings`` over it (``plant="cstr"`` for another class)."""
    from ctxctrl.training.config import TrainConfig

    def make(**settings):
        return TrainConfig.from_dict({"plant": "evaporator", **copy.deepcopy(TINY_CURRICULUM), **settings})

    return make


@pytest.fixture
def tiny_checkpoint(tmp_path):
    """``write(path=None, plant="evaporator", meta=None) -> path``: an untrained tiny controller saved as a
    deployable checkpoint (default ``tmp_path / "tiny" / "controller.pt"``)."""
    from ctxctrl.model.checkpoint import save_model
    from ctxctrl.model.transformer import ContextualControllerModel, ControllerConfig

    def write(path=None, plant="evaporator", meta=None):
        path = Path(tmp_path / "tiny" / "controller.pt" if path is None else path)
        torch.manual_seed(0)
        save_model(ContextualControllerModel(ControllerConfig(plant=plant, **TINY_MODEL)), path, meta=meta)
        return path

    return write


@pytest.fixture
def two_tank_file(tmp_path_factory, monkeypatch) -> Path:
    """:data:`TWO_TANK_FILE` written into a fresh temporary folder outside the repository; the test runs with
    no ``CTXCTRL_PLANTS`` of its own (restored afterwards) and the class is forgotten again at the end."""
    from ctxctrl import plants

    path = tmp_path_factory.mktemp("user") / "twotank.py"
    path.write_text(TWO_TANK_FILE)
    monkeypatch.setenv(plants.ENV_FILES, "")  # (setenv, not delenv: the value the import adds is undone too)
    yield path
    if "twotank" in plants.registry._REGISTRY:
        plants.unregister("twotank")


def snapshot(folder: Path) -> dict:
    """Every entry below ``folder``: links as their target text, files as bytes, folders as ``"folder"``."""
    out = {}
    for p in sorted(Path(folder).rglob("*")):
        rel = str(p.relative_to(folder))
        if p.is_symlink():
            out[rel] = ("link", os.readlink(p))
        elif p.is_file():
            out[rel] = p.read_bytes()
        else:
            out[rel] = "folder"
    return out


@pytest.fixture(name="snapshot")
def snapshot_fixture():
    """:func:`snapshot`: compare a folder before and after, byte for byte."""
    return snapshot
