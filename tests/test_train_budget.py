"""The recipe that is the class's (issue #32): the loss in units of e_scale, stages ended by a relative tolerance,
by patience or by a share of a wall-clock budget, and ``ctxctrl train --budget``."""

import copy
import json

import pytest
import torch

from ctxctrl.apps import train_cli
from ctxctrl.apps.train_cli import parse_budget
from ctxctrl.training import config as config_mod
from ctxctrl.training.config import BUDGET_RECIPE, TrainConfig, load_config
from ctxctrl.training.rollout import draw_episodes, episode_loss
from ctxctrl.training.train import Trainer


def _config(tiny_training, **kw):
    return TrainConfig.from_dict({**copy.deepcopy(tiny_training), **kw})


@pytest.mark.parametrize("plant", ["evaporator", "cstr"])
def test_the_loss_is_in_units_of_e_scale(tiny_training, plant):
    config = _config(tiny_training, plant=plant, abs_error_weight=0.5)
    ep = draw_episodes(config, 3, 2, [0], "cpu")
    y = ep.y_d + 3.0 * config.model.e_scale  # three error scales off at every sample
    u = ep.u_init[:, None].expand(2, ep.r.shape[1], -1)
    assert float(episode_loss(config, y, u, ep)) == pytest.approx(9.0 + 0.5 * 3.0, rel=1e-5)


@pytest.mark.parametrize(
    "text, seconds", [("60min", 3600.0), ("1.5h", 5400.0), ("900s", 900.0), ("45", 2700.0), (" 2 m ", 120.0)]
)
def test_budget_forms(text, seconds):
    assert parse_budget(text) == pytest.approx(seconds)


@pytest.mark.parametrize("text", ["", "abc", "-5min", "0", "nan", "5 weeks", "1e99h"])
def test_bad_budgets_are_refused_naming_the_option(text):
    with pytest.raises(ValueError, match="--budget"):
        parse_budget(text)


def test_a_budget_is_shared_by_the_stages_run():
    config = load_config(None, ["run_stages=[3,4]"], budget_s=600.0)
    for key, value in BUDGET_RECIPE.items():
        if key != "model":
            assert getattr(config, key) == value, key
    assert config.model.observe == ("y",) and config.model.n_layer == 4
    assert [config.deadline_s(s) for s in (3, 4)] == pytest.approx([600.0 * 0.5 / 0.8, 600.0])
    assert config.stages[2].max_iters == config_mod.BUDGET_MAX_ITERS  # the clock ends it, not the iterations
    explicit = load_config(None, ["run_stages=[3]", "lr=1e-3", "model.observe=[]"], budget_s=60.0)
    assert explicit.lr == 1e-3 and explicit.model.observe == ()  # --set wins over the recipe
    with pytest.raises(ValueError, match="stage_shares"):
        load_config(None, ["stage_shares=[1,1,0,0]", "run_stages=[3,4]"], budget_s=60.0)


def test_under_a_budget_the_later_stages_keep_no_absolute_tolerance():
    """The class's tolerances are multiples of e_scale that a good start can meet at once (the bioreactor example's
    run ended on them after 13 of its 60 minutes); a budget's stages 2-4 end on the clock or on their patience."""
    default = load_config(None, ["plant=cstr"])
    budget = load_config(None, ["plant=cstr"], budget_s=600.0)
    assert all(s.tolerance > 0 for s in default.stages)
    assert budget.stages[0].tolerance == default.stages[0].tolerance  # stage 1 keeps its own and its 100 iterations
    assert [s.tolerance for s in budget.stages[1:]] == [0.0, 0.0, 0.0]
    mine = load_config(None, ["plant=cstr", "stages.2.tolerance=0.001"], budget_s=600.0)
    assert mine.stages[1].tolerance == 0.001  # --set still wins (stages.N counts from 1)


def test_a_stage_ends_on_its_wall_clock_share(tiny_training, tmp_path):
    config = _config(tiny_training, budget_s=1e-3, val_every=50)  # every iteration is past the share
    state = Trainer(config, tmp_path / "run", progress=False).train()
    (record,) = state.stages
    assert record["iters"] == 1 and record["reason"] == "wall-clock budget" and record["val_m_rmse"] is not None


def test_patience_and_the_relative_tolerance_end_a_stage(tiny_training, tmp_path):
    stages = copy.deepcopy(tiny_training["stages"])
    stages[2] = dict(tolerance=0.0, max_iters=40)
    config = _config(tiny_training, stages=stages, lr=1e-12, patience=2, val_every=1, validate_start=True)
    state = Trainer(config, tmp_path / "patient", progress=False).train()  # lr ~0: no validation improves
    assert state.stages[0]["reason"] == "patience" and state.stages[0]["iters"] == 2
    stages[2] = dict(tolerance=0.0, max_iters=40, tolerance_ratio=1.0)  # met by the start itself
    config = _config(tiny_training, stages=stages, validate_start=True)
    state = Trainer(config, tmp_path / "ratio", progress=False).train()
    assert state.stages[0]["reason"] == "tolerance ratio" and state.stages[0]["iters"] == 0


def test_an_observing_fine_tune_starts_from_the_checkpoint_loop(tiny_training, tiny_checkpoint, tmp_path):
    init = tiny_checkpoint()
    config = _config(tiny_training, model={**tiny_training["model"], "observe": ["y"]}, validate_start=True)
    trainer = Trainer(config, tmp_path / "run", init=str(init), progress=False)
    assert trainer.model.config.observe == ("y",)
    assert torch.count_nonzero(trainer.model.transformer.wte.weight[:, -1]) == 0  # the new column starts at zero
    state = trainer.train()
    log = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert state.done and any(r["event"] == "val" for r in log)


def test_a_budget_run_starts_as_the_class_best_fixed_pid():
    config = load_config(None, ["plant=cstr"], budget_s=60.0)  # the CSTR's hand-converted defaults are this start
    cstr = config.model.plant_class.controller
    for got, want in ((config.model.kp_init, cstr.kp_init), (config.model.ki_init, cstr.ki_init)):
        assert got == pytest.approx(want, rel=1e-3)
    assert config.model.kd_init == pytest.approx(cstr.kd_init, rel=0.02)
    mine = load_config(None, ["plant=cstr", "model.kp_init=[-1.0]"], budget_s=60.0)
    assert mine.model.kp_init == (-1.0,) and mine.model.ki_init == cstr.ki_init  # a gain given: the class's start


@pytest.fixture
def tuned_on_demand(tmp_path, monkeypatch):
    """The CSTR as a class without committed fixed-PID gains whose tuning is counted (and quick: it hands back the
    committed gains); returns the list of the classes tuned."""
    from ctxctrl import plants
    from ctxctrl.controllers import fixed_pid

    committed = fixed_pid.load_gains(plants.get("cstr"))
    tunings = []

    class Tuned:
        def to_json(self):
            return json.dumps(committed)

    def tune(cls, **_):
        tunings.append(cls.name)
        return Tuned()

    monkeypatch.setattr(fixed_pid, "gains_path", lambda plant: tmp_path / "no-committed" / fixed_pid.FILE)
    monkeypatch.setattr(fixed_pid, "tune_fixed_pid", tune)
    monkeypatch.setattr(fixed_pid, "_ON_DEMAND", {})
    return tunings


def test_a_budget_start_is_tuned_once_into_the_run_folder_and_a_resume_reads_it(tmp_path, monkeypatch, tuned_on_demand):
    from ctxctrl.controllers import fixed_pid

    run = tmp_path / "run"
    first = load_config(None, ["plant=cstr"], budget_s=60.0, gains_folder=run)
    assert tuned_on_demand == ["cstr"] and (run / fixed_pid.FILE).is_file()
    monkeypatch.setattr(fixed_pid, "_ON_DEMAND", {})  # a fresh process: a rank, or the resume
    again = load_config(None, ["plant=cstr"], budget_s=60.0, gains_folder=run)
    assert tuned_on_demand == ["cstr"] and again.model == first.model  # read, not tuned again


def test_the_ranks_are_launched_with_the_parsed_arguments_after_the_start_is_tuned(
    tmp_path, monkeypatch, tuned_on_demand
):
    import argparse
    import subprocess
    import sys
    import types

    from ctxctrl.controllers import fixed_pid

    parser = argparse.ArgumentParser()
    train_cli.configure_parser(parser)
    run = tmp_path / "run"
    given = ["--out", str(run), "--plant", "cstr", "--set", "seed=2", "--set", "lr=1e-3", "--budget", "10min"]
    args = parser.parse_args([*given, "--ranks", "2", "--quiet"])
    monkeypatch.setattr(sys, "argv", ["python", "-c", "not a train command"])  # what the ranks must not read
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    launched = []

    def launch(command, env):
        launched.append((command, (run / fixed_pid.FILE).is_file()))
        return types.SimpleNamespace(returncode=0)

    monkeypatch.setattr(subprocess, "run", launch)
    assert train_cli.run(args) == 0
    ((command, tuned_before),) = launched
    assert tuned_before and tuned_on_demand == ["cstr"]  # once, by the process that starts the ranks
    assert "--nproc_per_node=2" in command and command[command.index("ctxctrl") + 1] == "train"
    assert parser.parse_args(command[command.index("ctxctrl") + 2 :]) == args  # the ranks parse the same arguments
    assert "not a train command" not in command
