import json

import numpy as np
import pytest
import torch

from ctxctrl import plants
from ctxctrl.training import config as config_mod
from ctxctrl.training import rollout as rollout_mod
from ctxctrl.training import train as train_mod
from ctxctrl.controllers.contextual import load_controller, read_checkpoint
from ctxctrl.plants.evaporator import EVAPORATOR
from ctxctrl.model.transformer import ContextualControllerModel
from ctxctrl.training.config import TrainConfig, load_config
from ctxctrl.training.rollout import learning_rate
from ctxctrl.training.run_folder import read_log
from ctxctrl.training.train import Trainer


def test_loss_decreases_on_stage_one(tmp_path, tiny_config):
    cfg = tiny_config(
        run_stages=[1],
        lr=3e-3,
        stages=[dict(tolerance=0.0, max_iters=25, batch_size=1)] + [dict(tolerance=0.0, max_iters=1)] * 3,
    )
    Trainer(cfg, tmp_path, progress=False).train()
    losses = [e["loss"] for e in read_log(tmp_path / "log.jsonl") if e["event"] == "iter"]
    assert len(losses) == 25
    assert sum(losses[-5:]) / 5 < 0.9 * sum(losses[:5]) / 5


def _final_state(out):
    return read_checkpoint(out / "ckpt.pt")["model"]


def test_resume_after_a_simulated_kill_continues_identically(tmp_path, monkeypatch, tiny_config):
    cfg = tiny_config()
    Trainer(cfg, tmp_path / "a", progress=False).train()

    real_draw = train_mod.draw_episodes
    calls = {"n": 0}

    def dying_draw(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 9:  # mid stage 2, one iteration after a checkpoint: that work is lost
            raise KeyboardInterrupt("simulated kill")
        return real_draw(*args, **kwargs)

    monkeypatch.setattr(train_mod, "draw_episodes", dying_draw)
    with pytest.raises(KeyboardInterrupt):
        Trainer(cfg, tmp_path / "b", progress=False).train()
    monkeypatch.setattr(train_mod, "draw_episodes", real_draw)
    state = Trainer(cfg, tmp_path / "b", progress=False).train()
    assert state.done and state.iter == 14
    a, b = _final_state(tmp_path / "a"), _final_state(tmp_path / "b")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    la = [(e["iter"], e["loss"]) for e in read_log(tmp_path / "a" / "log.jsonl") if e["event"] == "iter"]
    lb = [(e["iter"], e["loss"]) for e in read_log(tmp_path / "b" / "log.jsonl") if e["event"] == "iter"]
    assert la == lb
    stages = json.loads((tmp_path / "b" / "stages.json").read_text())
    assert [s["stage"] for s in stages] == [1, 2, 3, 4]


def test_init_carries_the_weights_over_and_the_run_chooses_bumpless(tmp_path, tiny_config, tiny_model):
    """A fine-tune may switch the bumpless term on over weights trained without it and takes the weights'
    normalisation over with them; the architecture must match, and the error names what differs."""
    first = Trainer(
        tiny_config(run_stages=[1], model={**tiny_model, "bumpless": False}), tmp_path / "a", progress=False
    )
    first.train()
    init = tmp_path / "a" / "controller.pt"
    second = Trainer(tiny_config(run_stages=[2]), tmp_path / "b", init=str(init), progress=False)
    assert second.model.config.bumpless
    weights = load_controller(init).model.state_dict()
    assert all(torch.equal(v, weights[k]) for k, v in second.model.state_dict().items())
    shifted = tiny_config(run_stages=[2], model={**tiny_model, "u_nominal": [190.0, 215.0]})
    third = Trainer(shifted, tmp_path / "d", init=str(init), progress=False)
    assert third.model.config.u_nominal == load_controller(init).model.config.u_nominal != (190.0, 215.0)
    with pytest.raises(ValueError, match=r"another architecture.*d_mlp 16 \(run: 8\)"):
        Trainer(
            tiny_config(run_stages=[2], model={**tiny_model, "d_mlp": 8}),
            tmp_path / "c",
            init=str(init),
            progress=False,
        )


def test_validate_start_lets_a_stage_hand_back_the_weights_it_started_from(tmp_path, tiny_config):
    """With validate_start the stage's start is validated too: a fine-tune whose steps only make it worse (a
    huge step size) hands back its initial weights; a start that meets the tolerance ends the stage at once."""
    first = Trainer(tiny_config(run_stages=[1]), tmp_path / "a", progress=False)
    first.train()
    init = str(tmp_path / "a" / "controller.pt")
    start = load_controller(init).model.state_dict()
    worse = dict(run_stages=[3], validate_start=True, lr=50.0, grad_clip=100.0, warmup_iters=0)
    Trainer(tiny_config(**worse), tmp_path / "b", init=init, progress=False).train()
    vals = [e for e in read_log(tmp_path / "b" / "log.jsonl") if e["event"] == "val"]
    assert vals[0]["iter"] == 0 and len(vals) == 2  # the start, then the stage's end (3 iterations)
    assert vals[1]["val_m_rmse"] > vals[0]["val_m_rmse"]  # the steps made it worse
    got = load_controller(tmp_path / "b" / "controller.pt").model.state_dict()
    assert all(torch.equal(got[k], start[k]) for k in start)
    last = dict(worse, keep_best=False)  # keep_best off: the stage hands back its last weights, worse or not
    Trainer(tiny_config(**last), tmp_path / "e", init=init, progress=False).train()
    handed = read_checkpoint(tmp_path / "e" / "controller.pt")
    last_val = [e for e in read_log(tmp_path / "e" / "log.jsonl") if e["event"] == "val"][-1]
    assert handed["meta"]["iter"] == last_val["iter"] == 3  # the last validation's weights, not the start's
    assert not all(torch.equal(handed["model"][k], start[k]) for k in start)
    met = tiny_config(run_stages=[3], validate_start=True, stages=[dict(tolerance=1e9, max_iters=3)] * 4)
    state = Trainer(met, tmp_path / "c", init=init, progress=False).train()
    assert state.done and state.stages[0]["iters"] == 0 and state.stages[0]["reason"] == "tolerance"
    with pytest.raises(ValueError, match="validate_start must be true or false"):
        tiny_config(validate_start="yes")


def test_init_gains_restart_a_fine_tune_from_other_gains_and_gain_lr_scale_moves_them_faster(
    tmp_path, tiny_config, tiny_model
):
    """init_gains sets the named PID gains from the run's model config (the other weights stay the checkpoint's);
    gain_lr_scale gives the gains their own step size (one group, as before, when it is 1)."""
    Trainer(tiny_config(run_stages=[1]), tmp_path / "a", progress=False).train()
    init = str(tmp_path / "a" / "controller.pt")
    start = load_controller(init).model.state_dict()
    model = {**tiny_model, "ki_init": [0.3, 0.2]}
    runs = {}
    for scale in (1.0, 20.0):
        cfg = tiny_config(run_stages=[2], init_gains=["ki"], gain_lr_scale=scale, model=model, lr=1e-3)
        t = Trainer(cfg, tmp_path / f"b{scale}", init=init, progress=False)
        assert t.model.pid.ki.tolist() == pytest.approx([0.3, 0.2]) and t.config.model.ki_init == (0.3, 0.2)
        assert torch.equal(t.model.pid.kp, start["pid.kp"]) and torch.equal(
            t.model.transformer.wte.weight, start["transformer.wte.weight"]
        )
        assert len(t.opt.param_groups) == (1 if scale == 1.0 else 2)
        t.train()
        runs[scale] = (t.model.pid.ki.detach() - torch.tensor([0.3, 0.2])).abs().max().item()
    assert runs[20.0] > 5 * runs[1.0]  # Adam moves a parameter by about its step size per iteration
    with pytest.raises(ValueError, match="init_gains must be a list of kp, ki, kd"):
        tiny_config(init_gains=["kq"])
    with pytest.raises(ValueError, match="gain_lr_scale"):
        tiny_config(gain_lr_scale=0.0)


def test_the_controller_file_names_the_iteration_its_weights_are_from(tmp_path, monkeypatch, tiny_config):
    scores = iter([0.3, 0.1, 0.2])  # validations at iterations 2, 4, 6: the best is at 4
    monkeypatch.setattr(Trainer, "validate", lambda self, stage: (next(scores), 0.0))
    cfg = tiny_config(
        run_stages=[2], val_every=2, stages=[dict(tolerance=0.0, max_iters=1)] + [dict(tolerance=0.0, max_iters=6)] * 3
    )
    Trainer(cfg, tmp_path, progress=False).train()
    meta = load_controller(tmp_path / "controller.pt").meta
    assert meta["iter"] == 4 and meta["val_m_rmse"] == 0.1


def test_checkpoints_round_trip_with_weights_only(tmp_path, tiny_config):
    cfg = tiny_config(run_stages=[1])
    Trainer(cfg, tmp_path, progress=False).train()
    data = torch.load(tmp_path / "ckpt.pt", weights_only=True)
    assert data["format"] == "ctxctrl-train" and isinstance(data["config"], dict)
    ctrl = load_controller(tmp_path / "controller.pt")
    assert ctrl.model.config.n_layer == 1
    assert ctrl.meta["stage"] == 1 and ctrl.meta["val_m_rmse"] is not None
    ctrl_from_ckpt = load_controller(tmp_path / "ckpt.pt")
    assert ctrl_from_ckpt.model.config == ctrl.model.config


def test_stage_advances_on_tolerance(tmp_path, tiny_config):
    cfg = tiny_config(
        run_stages=[1, 2],
        stages=[
            dict(tolerance=10.0, max_iters=50, batch_size=1),
            dict(tolerance=10.0, max_iters=50),
            dict(tolerance=0.0, max_iters=1),
            dict(tolerance=0.0, max_iters=1),
        ],
    )
    state = Trainer(cfg, tmp_path, progress=False).train()
    assert [(s["stage"], s["iters"], s["reason"]) for s in state.stages] == [(1, 3, "tolerance"), (2, 3, "tolerance")]


def test_learning_rate_warmup_and_restarts(tiny_config):
    cfg = tiny_config(lr=1.0, min_lr_ratio=0.0, warmup_iters=2, restart_iters=4, restart_mult=2)
    lrs = [learning_rate(cfg, i) for i in range(14)]
    assert lrs[0] == 0.5 and lrs[1] == 1.0 and lrs[2] == 1.0
    assert lrs[6] == 1.0  # warm restart after the first period of 4
    assert min(lrs[2:6]) < 0.2


def test_non_finite_loss_rolls_back_and_never_reaches_a_checkpoint(tmp_path, monkeypatch, tiny_config):
    cfg = tiny_config(run_stages=[1], max_rollbacks=2)
    real = rollout_mod.ClosedLoopRollout.forward

    def nan_forward(self, *args):
        y, u = real(self, *args)
        return y * float("nan"), u

    monkeypatch.setattr(rollout_mod.ClosedLoopRollout, "forward", nan_forward)
    with pytest.raises(train_mod.TrainingDiverged, match="diverged"):
        Trainer(cfg, tmp_path, progress=False).train()
    events = [e["event"] for e in read_log(tmp_path / "log.jsonl")]
    assert events.count("rollback") == 3 and events[-1] == "error"
    rollbacks = [e for e in read_log(tmp_path / "log.jsonl") if e["event"] == "rollback"]
    assert [e["lr_scale"] for e in rollbacks] == [0.5, 0.25, 0.125] and all(e["loss"] is None for e in rollbacks)
    saved = read_checkpoint(tmp_path / "ckpt.pt")  # only the initial state, written before iteration 1
    assert json.loads(saved["state"])["iter"] == 0
    assert all(torch.isfinite(v).all() for v in saved["model"].values())


def test_a_gradient_spike_is_skipped_and_the_run_goes_on(tmp_path, monkeypatch, tiny_config):
    stages = [dict(tolerance=0.0, max_iters=14, batch_size=1)] + [dict(tolerance=0.0, max_iters=1)] * 3
    cfg = tiny_config(run_stages=[1], stages=stages, max_grad_ratio=100.0)
    real, calls = rollout_mod.ClosedLoopRollout.forward, []

    def spiking_forward(self, *args):  # the 12th training rollout's error is 1e6 times larger (its gradient too)
        y, u = real(self, *args)
        if torch.is_grad_enabled():
            calls.append(1)
            if len(calls) == 12:
                return y + 1e6 * (y - y.detach()) + 1.0, u
        return y, u

    monkeypatch.setattr(rollout_mod.ClosedLoopRollout, "forward", spiking_forward)
    trainer = Trainer(cfg, tmp_path, progress=False)
    steps, step = [], trainer.opt.step
    monkeypatch.setattr(trainer.opt, "step", lambda *a, **k: (steps.append(1), step(*a, **k))[1])
    state = trainer.train()
    iters = [e for e in read_log(tmp_path / "log.jsonl") if e["event"] == "iter"]
    assert [e["iter"] for e in iters if e.get("skipped")] == [12] and state.skipped == 1
    assert len(iters) == 14 and len(steps) == 13  # the batch is spent, the weights stay
    assert iters[11]["grad_norm"] > 100 * max(e["grad_norm"] for e in iters[:11])
    assert state.grad_norms == []  # the stage's norms end with it
    assert json.loads(read_checkpoint(tmp_path / "ckpt.pt")["state"])["skipped"] == 1


def test_a_lasting_rise_of_the_gradient_norm_is_taken_as_its_new_level_not_skipped_forever(tmp_path, tiny_config):
    trainer = Trainer(tiny_config(run_stages=[1], max_grad_ratio=10.0), tmp_path, progress=False)
    state = trainer.state
    state.grad_norms = [1.0] * 9
    assert not trainer._spike(1e6)  # fewer than 10 known: no skip
    state.grad_norms.append(1.0)
    assert trainer._spike(11.0) and not trainer._spike(9.0)
    state.skips_in_row = config_mod.MAX_SKIPS_IN_ROW
    assert not trainer._spike(1e6)  # five in a row: the norm's new level
    off = Trainer(tiny_config(run_stages=[1]), tmp_path / "off", progress=False)
    off.state.grad_norms = [1.0] * 10
    assert not off._spike(1e6)  # off by default


@pytest.mark.parametrize(
    "overrides, match",
    [
        (["nope=1"], "unknown training setting"),
        (["max_grad_ratio=0.5"], "max_grad_ratio"),
        (["batch_size=0"], "batch_size"),
        (["lr=-1"], "lr"),
        (["run_stages=[5]"], "run_stages"),
        (["model.n_layers=2"], "unknown model setting"),
        (["stages.2.max_iters=-3"], "max_iters"),
        (["batch_size"], "key=value"),
        (["device=\"tpu\""], "device"),
    ],
)
def test_bad_config_is_refused_with_a_clear_message(overrides, match):
    with pytest.raises(ValueError, match=match):
        load_config(None, overrides)


def test_a_train_config_built_in_python_names_its_class_and_an_old_or_classless_file_is_the_evaporators(tmp_path):
    with pytest.raises(TypeError, match="plant"):
        TrainConfig()  # no default class
    with pytest.raises(ValueError, match="plant must be the plant class"):
        TrainConfig(None)
    cstr = TrainConfig(plants.get("cstr"))  # a class object, kept by its name; the model follows it
    assert cstr.plant == "cstr" and cstr.model.plant == "cstr"
    old = TrainConfig(EVAPORATOR).to_dict()
    del old["plant"], old["model"]["plant"]  # a checkpoint's config written before the field
    assert TrainConfig.from_dict(old).plant == "evaporator"
    file = tmp_path / "classless.toml"
    file.write_text("batch_size = 3\n")
    assert load_config(file).plant == "evaporator"  # a config file naming no class: the format's default


def test_config_file_unknown_keys_and_bad_syntax(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("batch_sise = 3\n")
    with pytest.raises(ValueError, match="unknown training setting"):
        load_config(bad)
    broken = tmp_path / "broken.toml"
    broken.write_text("batch_size = [\n")
    with pytest.raises(ValueError, match="not valid TOML"):
        load_config(broken)
    with pytest.raises(FileNotFoundError):
        load_config(tmp_path / "missing.toml")


def test_read_log_tolerates_a_cut_last_line(tmp_path):
    p = tmp_path / "log.jsonl"
    p.write_text('{"event": "iter", "iter": 1}\n{"event": "iter", "it')
    assert read_log(p) == [{"event": "iter", "iter": 1}]


KILL_ARGS = [
    "--quiet",
    "--max-iters",
    "40",
    "--stages",
    "1,2",
    "--batch-size",
    "4",
    "--set",
    "model.n_layer=1",
    "--set",
    "model.n_embd=8",
    "--set",
    "model.n_head=2",
    "--set",
    "model.d_mlp=16",
    "--set",
    "episode_length=30",
    "--set",
    "val_size=4",
    "--set",
    "val_every=4",
    "--set",
    "checkpoint_every=1",
    "--set",
    "threads=1",
    "--set",
    "stages.1.batch_size=1",
]


def _train_cmd(out):
    import sys

    return [sys.executable, "-m", "ctxctrl", "train", "--out", str(out), *KILL_ARGS]


@pytest.mark.slow
def test_sigkill_at_random_moments_then_resume_equals_an_uninterrupted_run(tmp_path):
    import random
    import signal
    import subprocess
    import time

    subprocess.run(_train_cmd(tmp_path / "ref"), check=True, capture_output=True, timeout=300)
    rng = random.Random(0)
    out = tmp_path / "killed"
    kills = 0

    def saved_iter() -> int:  # the iteration of the last checkpoint (0: none yet)
        try:
            return json.loads(read_checkpoint(out / "ckpt.pt")["state"])["iter"]
        except (FileNotFoundError, ValueError):
            return 0

    for _ in range(3):
        before = saved_iter()
        proc = subprocess.Popen(_train_cmd(out), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.time() + 120
        while proc.poll() is None and saved_iter() <= before and time.time() < deadline:
            time.sleep(0.1)  # each process gets at least one checkpoint further: the next one has to resume
        time.sleep(rng.uniform(0.0, 1.0))  # then a random moment: mid-iteration, mid-write or between
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
            kills += 1
        proc.wait()
        if (out / "ckpt.pt").exists():
            read_checkpoint(out / "ckpt.pt")  # never unreadable, whatever the moment of the kill
        out.mkdir(exist_ok=True)  # a kill during start-up may come before the trainer made the folder
        with open(out / "log.jsonl", "a") as f:
            f.write('{"event": "iter", "it')  # a cut last line, as a kill mid-write leaves it
    assert kills >= 1
    subprocess.run(_train_cmd(out), check=True, capture_output=True, timeout=300)
    resumed = [e["iter"] for e in read_log(out / "log.jsonl") if e["event"] == "resume"]
    assert len(resumed) >= kills and min(resumed) >= 1  # every restart resumed from a checkpoint, none from scratch
    a, b = _final_state(tmp_path / "ref"), _final_state(out)
    assert all(torch.equal(a[k], b[k]) for k in a)
    la = [(e["iter"], e["loss"]) for e in read_log(tmp_path / "ref" / "log.jsonl") if e["event"] == "iter"]
    lb = [(e["iter"], e["loss"]) for e in read_log(out / "log.jsonl") if e["event"] == "iter"]
    assert la == lb


@pytest.mark.slow
def test_sigterm_saves_a_checkpoint_and_stops_cleanly(tmp_path):
    import signal
    import subprocess
    import time

    out = tmp_path / "run"
    proc = subprocess.Popen(_train_cmd(out), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while time.time() < deadline and not any(e["event"] == "iter" for e in read_log(out / "log.jsonl")):
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)  # after the first of 80 iterations: the run cannot have finished
    stdout, _ = proc.communicate(timeout=120)
    assert proc.returncode == 0
    log = read_log(out / "log.jsonl")
    assert log[-1]["event"] == "stopped" and "done" not in [e["event"] for e in log]
    stopped = log[-1]["iter"]
    state = json.loads(read_checkpoint(out / "ckpt.pt")["state"])
    assert 1 <= stopped < 80 and state["iter"] == stopped and not state.get("done")
    subprocess.run(_train_cmd(out), check=True, capture_output=True, timeout=300)  # the same command resumes
    log = read_log(out / "log.jsonl")
    resumes = [i for i, e in enumerate(log) if e["event"] == "resume"]
    assert len(resumes) == 1 and log[resumes[0]]["iter"] == stopped
    assert next(e["iter"] for e in log[resumes[0] :] if e["event"] == "iter") == stopped + 1
    assert log[-1]["event"] == "done" and json.loads(read_checkpoint(out / "ckpt.pt")["state"])["iter"] == 80


def test_a_second_training_in_the_same_runs_folder_is_refused(tmp_path, capsys):
    from ctxctrl.training import jobs as training_jobs
    from ctxctrl.apps.cli import main

    with training_jobs.training_lock(tmp_path / "first"):
        code = main(["train", "--out", str(tmp_path / "second"), "--max-iters", "1", "--quiet"])
    assert code == 3 and "already going on" in capsys.readouterr().err
    assert not (tmp_path / "second" / "ckpt.pt").exists()


def test_training_noise_levels_are_drawn_per_episode_seeded_and_start_at_their_stage(tiny_config):
    cfg = tiny_config(max_process_var=0.15, max_measurement_var=0.15, noise_fraction=0.5, batch_size=64)
    a = rollout_mod.draw_episodes(cfg, 3, 64, [0, 3, 7])
    b = rollout_mod.draw_episodes(cfg, 3, 64, [0, 3, 7])
    assert torch.equal(a.v, b.v) and torch.equal(a.w, b.w)
    sd = a.v.std(dim=1)  # per-episode measurement-noise level
    quiet = sd == 0
    assert 15 < int(quiet.sum()) < 49  # about half the episodes are noise-free
    assert float(sd.max()) < 0.15**0.5 * 1.4 and float(sd[~quiet].std()) > 0.03  # levels differ
    assert rollout_mod.draw_episodes(cfg, 2, 4, [0, 2, 7]).v is None  # noise from noise_from_stage (3) on
    assert rollout_mod.draw_episodes(tiny_config(), 3, 4, [0, 3, 7]).v is None
    torch.testing.assert_close(rollout_mod.draw_episodes(tiny_config(), 3, 64, [0, 3, 7]).r, a.r)
    rollout = rollout_mod.ClosedLoopRollout(ContextualControllerModel(cfg.model))
    with torch.no_grad():
        clean, _ = rollout(a.theta, a.r, a.x0, a.u_init)
        noisy, _ = rollout(a.theta, a.r, a.x0, a.u_init, a.w, a.v)
    assert torch.equal(clean[quiet], noisy[quiet]) and not torch.equal(clean[~quiet], noisy[~quiet])


def test_two_seeds_draw_different_batches_in_every_stage_one_seed_the_same(tiny_config):
    for stage in (1, 2, 3, 4):
        a = rollout_mod.draw_episodes(tiny_config(seed=1, disturbance_fraction=1.0), stage, 4, [0, stage, 5])
        b = rollout_mod.draw_episodes(tiny_config(seed=1, disturbance_fraction=1.0), stage, 4, [0, stage, 5])
        c = rollout_mod.draw_episodes(tiny_config(seed=2, disturbance_fraction=1.0), stage, 4, [0, stage, 5])
        assert all(torch.equal(getattr(a, f), getattr(b, f)) for f in ("theta", "r", "x0"))
        assert not all(torch.equal(getattr(a, f), getattr(c, f)) for f in ("theta", "r", "x0")), stage


def test_disturbance_episodes_change_a_feed_constant_once(tiny_config):
    cfg = tiny_config(disturbance_fraction=1.0, disturbance_max_change=0.2)
    ep = rollout_mod.draw_episodes(cfg, 3, 8, [0, 3, 1])
    assert ep.theta.shape == (8, 30, 19)
    changed = (ep.theta != ep.theta[:, :1]).any(dim=1)  # (B, 19) constants that moved
    from ctxctrl.plants.evaporator import EVAPORATOR

    assert EVAPORATOR.disturbances == ("F1", "X1", "T1", "T200")
    allowed = torch.tensor([n in EVAPORATOR.disturbances for n in EVAPORATOR.constant_names])
    assert not changed[:, ~allowed].any() and (changed.sum(1) <= 1).all() and changed.any()
    assert rollout_mod.draw_episodes(cfg, 2, 8, [0, 2, 1]).theta.dim() == 2  # from disturbance_from_stage on

    with pytest.raises(ValueError, match="noise_fraction"):
        tiny_config(noise_fraction=2.0)


def test_regulation_episodes_hold_one_set_point_and_take_one_early_step(tiny_config):
    """A regulation share holds its first set-point (y_d follows it) and takes one disturbance step in its first
    third; the other episodes and the draws without regulation are untouched."""
    cfg = tiny_config(regulation_fraction=0.5, episode_length=60)
    plain = rollout_mod.draw_episodes(tiny_config(episode_length=60), 3, 16, [0, 3, 1])
    ep = rollout_mod.draw_episodes(cfg, 3, 16, [0, 3, 1])
    held = (ep.r == ep.r[:, :1]).all(dim=1)
    assert 0 < held.sum() < 16 and torch.equal(ep.r[~held], plain.r[~held]) and torch.equal(ep.r[:, 0], plain.r[:, 0])
    moved = (ep.theta != ep.theta[:, :1]).any(dim=2)  # (B, N) samples after a step
    assert moved[held].any(dim=1).all() and not moved[~held].any()
    first = moved[held].float().argmax(dim=1)
    assert (first >= 10).all() and (first <= 20).all()
    expected = plant_reference(ep.r, ep.x0)
    assert torch.allclose(ep.y_d, expected, atol=1e-4)
    assert rollout_mod.draw_episodes(cfg, 2, 16, [0, 2, 1]).theta.dim() == 2  # from disturbance_from_stage on


def test_regulation_weight_weighs_each_regulation_episode_against_a_tracking_one(tiny_config):
    """regulation_weight: the held episodes carry it as their loss weight (the others 1), the loss is the
    weighted mean over episodes, and at 1 the draw carries no weight at all (the plain mean)."""
    from ctxctrl.training.rollout import Episodes, episode_loss

    cfg = tiny_config(regulation_fraction=0.5, regulation_weight=4.0, episode_length=60)
    ep = rollout_mod.draw_episodes(cfg, 3, 16, [0, 3, 1])
    held = (ep.r == ep.r[:, :1]).all(dim=1)
    assert 0 < held.sum() < 16 and torch.equal(ep.weight, torch.where(held, 4.0, 1.0))
    assert rollout_mod.draw_episodes(tiny_config(regulation_fraction=0.5), 3, 16, [0, 3, 1]).weight is None
    y, y_d = torch.tensor([[0.2, 0.2], [0.1, -0.1]]), torch.zeros(2, 2)
    two = Episodes(theta=None, r=None, x0=None, u_init=torch.zeros(2, 2), y_d=y_d, weight=torch.tensor([3.0, 1.0]))
    got = episode_loss(TrainConfig(EVAPORATOR, abs_error_weight=1.0), y, torch.full((2, 2, 2), 200.0), two)
    assert torch.isclose(got, torch.tensor((3 * 0.04 + 0.01) / 4 + (3 * 0.2 + 0.1) / 4))
    with pytest.raises(ValueError, match="regulation_weight"):
        tiny_config(regulation_weight=0.0)


def test_regulation_episodes_can_be_noise_free_and_the_others_keep_their_noise(tiny_config):
    noisy = dict(regulation_fraction=0.5, episode_length=60, max_process_var=0.1, max_measurement_var=0.1)
    ep = rollout_mod.draw_episodes(tiny_config(**noisy), 3, 16, [0, 3, 1])
    quiet = rollout_mod.draw_episodes(tiny_config(**noisy, regulation_noise=False), 3, 16, [0, 3, 1])
    held = (quiet.r == quiet.r[:, :1]).all(dim=1)
    assert (ep.v[held] != 0).any() and not quiet.v[held].any() and not quiet.w[held].any()
    assert torch.equal(quiet.v[~held], ep.v[~held]) and torch.equal(quiet.w[~held], ep.w[~held])
    with pytest.raises(ValueError, match="regulation_noise must be true or false"):
        tiny_config(regulation_noise="no")


def test_init_into_a_scheduled_run_adds_a_zero_schedule_and_keeps_the_loop(tmp_path, tiny_config, tiny_model):
    """A run with model.ki_schedule > 1 takes an unscheduled checkpoint: the schedule channel starts at zero (the
    checkpoint's loop exactly); the other way round is refused, naming both settings."""
    Trainer(tiny_config(run_stages=[1]), tmp_path / "a", progress=False).train()
    init = str(tmp_path / "a" / "controller.pt")
    start = load_controller(init).model.state_dict()
    run = tiny_config(run_stages=[2], model={**tiny_model, "ki_schedule": 3.0})
    second = Trainer(run, tmp_path / "b", init=init, progress=False)
    assert second.model.config.ki_schedule == 3.0
    got = second.model.state_dict()
    assert all(torch.equal(got[k], v) for k, v in start.items())
    assert not got["transformer.schedule.weight"].any() and got["transformer.schedule.bias"] == 0
    assert len(second.opt.param_groups) == 1  # schedule_lr_scale 1: the head is a network weight like any
    fast_run = tiny_config(run_stages=[2], schedule_lr_scale=40.0, model=run.model.to_dict())
    fast = Trainer(fast_run, tmp_path / "e", progress=False)
    schedule = {id(p) for p in fast.model.transformer.schedule.parameters()}
    assert [({id(p) for p in g["params"]} == schedule, g["lr_mult"]) for g in fast.opt.param_groups] == [
        (False, 1.0),
        (True, 40.0),
    ]
    second.train()
    scheduled = str(tmp_path / "b" / "controller.pt")
    assert load_controller(scheduled).model.config.ki_schedule == 3.0  # saved and loaded with its channel
    with pytest.raises(ValueError, match=r"schedules its integral gain \(ki_schedule 3\).*not 1"):
        Trainer(tiny_config(run_stages=[2]), tmp_path / "c", init=scheduled, progress=False)


def plant_reference(r, x0):
    from ctxctrl.plants.evaporator import EVAPORATOR

    y_d = EVAPORATOR.reference_model.simulate(r.numpy(), x0[:, EVAPORATOR.output_index].numpy())
    return torch.tensor(y_d, dtype=torch.float32)


def test_episode_loss_can_add_an_absolute_error_term():
    from ctxctrl.training.rollout import Episodes, episode_loss

    y_d, y = torch.zeros(1, 4), torch.tensor([[0.0, 0.1, -0.2, 0.0]])
    ep = Episodes(theta=None, r=None, x0=None, u_init=torch.zeros(1, 2), y_d=y_d)
    u = torch.full((1, 4, 2), 200.0)
    got = episode_loss(TrainConfig(EVAPORATOR, abs_error_weight=2.0), y, u, ep)
    assert torch.isclose(got, torch.mean(y**2) + 2.0 * torch.mean(y.abs()))
    with pytest.raises(ValueError, match="abs_error_weight"):
        TrainConfig(EVAPORATOR, abs_error_weight=-1.0)


def test_relative_loss_keeps_the_value_and_weighs_each_episode_by_the_mean_over_its_own():
    from ctxctrl.training.config import RELATIVE_WEIGHT_CAP
    from ctxctrl.training.rollout import Episodes, episode_loss

    # squared errors of 4.0 (a noisy episode), 1.0 and 0.0025 (one the loop matches almost exactly): mean 1.667
    y_d = torch.zeros(3, 2)
    base = torch.tensor([[2.0, -2.0], [1.0, 1.0], [0.05, -0.05]])
    u = torch.full((3, 2, 2), 200.0)
    ep = Episodes(theta=None, r=None, x0=None, u_init=torch.zeros(3, 2), y_d=y_d)

    def loss_and_grad(relative: bool):
        y = base.clone().requires_grad_(True)
        loss = episode_loss(TrainConfig(EVAPORATOR, relative_loss=relative), y, u, ep)
        loss.backward()
        return float(loss), y.grad

    plain, plain_grad = loss_and_grad(False)
    got, got_grad = loss_and_grad(True)
    mean = float(torch.mean(base**2))
    assert plain == pytest.approx(mean, rel=1e-6)
    scale = got_grad / plain_grad  # (B, N) each episode's factor on its gradient
    assert torch.allclose(scale[0], torch.tensor(mean / 4.0)) and torch.allclose(scale[1], torch.tensor(mean / 1.0))
    assert torch.allclose(scale[2], torch.tensor(RELATIVE_WEIGHT_CAP))  # 667 x its own, capped
    # the value is the mean where no episode is capped; the capped one counts its error times the cap
    assert got == pytest.approx((mean + mean + 0.0025 * RELATIVE_WEIGHT_CAP) / 3, rel=1e-5)
    with pytest.raises(ValueError, match="relative_loss"):
        TrainConfig(EVAPORATOR, relative_loss=1)


def test_later_steps_weight_weighs_the_samples_from_the_first_reference_change_on():
    import dataclasses

    from ctxctrl.training.rollout import Episodes, episode_loss, later_steps_weights

    # episode 0 changes its reference at sample 2 (and back at 3: still a later hold); episode 1 holds its set-point
    r = torch.tensor([[20.0, 20.0, 22.0, 20.0], [25.0, 25.0, 25.0, 25.0]])
    y = torch.tensor([[0.1, 0.2, 0.3, 0.4], [0.1, 0.2, 0.3, 0.4]])
    config = TrainConfig(EVAPORATOR, later_steps_weight=3.0, abs_error_weight=0.5)
    weight = torch.tensor([[1.0, 1.0, 3.0, 3.0], [1.0, 1.0, 1.0, 1.0]])
    got_weight = later_steps_weights(config, r.numpy())
    np.testing.assert_array_equal(got_weight, weight.numpy())
    assert later_steps_weights(TrainConfig(EVAPORATOR), r.numpy()) is None  # 1: every sample alike
    ep = Episodes(theta=None, r=r, x0=None, u_init=torch.zeros(2, 2), y_d=torch.zeros(2, 4))
    u = torch.full((2, 4, 2), 200.0)
    weighted = dataclasses.replace(ep, sample_weight=torch.tensor(got_weight, dtype=torch.float32))
    got = episode_loss(config, y, u, weighted)
    want = torch.mean(weight * y**2) + 0.5 * torch.mean(weight * y.abs())
    assert torch.isclose(got, want)
    assert torch.isclose(episode_loss(TrainConfig(EVAPORATOR), y, u, ep), torch.mean(y**2))  # 1: every sample alike
    with pytest.raises(ValueError, match="later_steps_weight"):
        TrainConfig(EVAPORATOR, later_steps_weight=0.0)


def test_draw_episodes_carries_the_later_steps_weights_of_its_references():
    from ctxctrl.sim.references import hold_numbers
    from ctxctrl.training.rollout import draw_episodes

    ep = draw_episodes(TrainConfig(EVAPORATOR, later_steps_weight=2.0), 3, 4, [0])
    assert ep.sample_weight is not None and ep.sample_weight.shape == ep.r.shape
    np.testing.assert_array_equal(ep.sample_weight.numpy(), np.where(hold_numbers(ep.r.numpy()) > 1, 2.0, 1.0))
    assert (ep.sample_weight == 2.0).any() and (ep.sample_weight == 1.0).any()  # stage 3's references step
    assert draw_episodes(TrainConfig(EVAPORATOR), 3, 4, [0]).sample_weight is None


def test_training_rollout_equals_the_deployed_controller_in_the_runner(tiny_config):
    """One closed-loop step: the training rollout and closed_loop(ContextualController) agree (noise, disturbance,
    saturation)."""
    import numpy as np

    from ctxctrl.controllers.contextual import ContextualController
    from ctxctrl.plants import InitialConditions, PlantBatch
    from ctxctrl.sim.simulate import closed_loop

    cfg = tiny_config(disturbance_fraction=1.0, max_process_var=0.1, max_measurement_var=0.1, episode_length=40)
    torch.manual_seed(0)
    model = ContextualControllerModel(cfg.model)
    with torch.no_grad():
        model.pid.kp[1] = 2.0  # drive F200 hard so that some samples saturate
    ep = rollout_mod.draw_episodes(cfg, 4, 3, [0, 4, 0])
    with torch.no_grad():
        y, u = rollout_mod.ClosedLoopRollout(model)(ep.theta, ep.r, ep.x0, ep.u_init, ep.w, ep.v)

    class Replay(ContextualController):  # the runner's noise is its own: feed the rollout's instead
        def step(self, r, y, *, u_prev=None, x=None):
            k = self.k = getattr(self, "k", -1) + 1
            return super().step(r, y + ep.v[:, k].double().numpy(), u_prev=u_prev, x=x)

    theta = ep.theta.double().numpy()
    traj = closed_loop(
        Replay(model),
        PlantBatch(theta[:, 0], EVAPORATOR),
        ep.r.double().numpy(),
        initial=InitialConditions(ep.x0.double().numpy(), ep.u_init.double().numpy(), EVAPORATOR),
        disturbances=theta,
    )
    # the process noise enters as a state offset each sample: compare with it removed from the rollout
    with torch.no_grad():
        y0, u0 = rollout_mod.ClosedLoopRollout(model)(ep.theta, ep.r, ep.x0, ep.u_init, None, ep.v)
    assert traj.saturated.any()
    np.testing.assert_allclose(traj.x[..., 0], y0.double().numpy(), atol=1e-4)
    np.testing.assert_allclose(traj.u, u0.double().numpy(), atol=1e-3, rtol=1e-5)
    assert not torch.allclose(y, y0)  # the process noise was there in the first rollout


def test_compiled_rollout_equals_the_eager_one(tiny_config):
    """compile = true fuses the same loop step and attention kernels: same outputs and gradients."""
    from ctxctrl.model import kv_cache

    cfg = tiny_config(episode_length=20)
    torch.manual_seed(0)
    model = ContextualControllerModel(cfg.model)
    ep = rollout_mod.draw_episodes(cfg, 3, 3, [0, 3, 0])

    def run(compile):
        model.zero_grad()
        y, _ = rollout_mod.ClosedLoopRollout(model, compile=compile)(ep.theta, ep.r, ep.x0, ep.u_init)
        ((y - ep.y_d) ** 2).mean().backward()
        return y.detach(), [p.grad.clone() for p in model.parameters()]

    y_eager, g_eager = run(False)
    y_comp, g_comp = run(True)
    assert rollout_mod.ClosedLoopRollout(model, compile=True).kernels is kv_cache.compiled_kernels() is not None
    assert model.start(ep.u_init)["cache"].kernels is kv_cache.EAGER_KERNELS  # nothing global was switched
    torch.testing.assert_close(y_comp, y_eager, rtol=1e-5, atol=1e-5)
    for a, b in zip(g_comp, g_eager):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)


def test_episode_loss_adds_the_move_and_headroom_penalties_in_units_of_u_scale():
    """The matching error alone by default; a move penalty on every input change (the first from u_{-1}); a
    headroom penalty only where an input leaves the band that keeps 25 % of its range free (100-300)."""
    from ctxctrl.training.rollout import Episodes, episode_loss, headroom_band

    n = 4
    y_d, y = torch.zeros(1, n), torch.tensor([[0.0, 0.1, 0.2, 0.0]])
    u = torch.tensor([[[200.0, 200.0], [250.0, 200.0], [250.0, 350.0], [90.0, 200.0]]])
    ep = Episodes(theta=None, r=None, x0=None, u_init=torch.tensor([[200.0, 150.0]]), y_d=y_d)
    mse = torch.mean(y**2)
    assert torch.isclose(episode_loss(TrainConfig(EVAPORATOR), y, u, ep), mse)
    moves = torch.tensor([[0.0, 50.0], [50.0, 0.0], [0.0, 150.0], [-160.0, -150.0]]) / 50.0
    got = episode_loss(TrainConfig(EVAPORATOR, move_penalty=0.5), y, u, ep)
    assert torch.isclose(got, mse + 0.5 * torch.mean(moves**2))
    low, high = headroom_band(0.25, plant=EVAPORATOR)
    np.testing.assert_allclose(low, [100.0, 100.0])
    np.testing.assert_allclose(high, [300.0, 300.0])
    excursion = torch.zeros(n, 2)
    excursion[2, 1], excursion[3, 0] = 50.0 / 50.0, 10.0 / 50.0  # F200 at 350 and P100 at 90
    got = episode_loss(TrainConfig(EVAPORATOR, headroom_penalty=3.0), y, u, ep)
    assert torch.isclose(got, mse + 3.0 * torch.mean(excursion**2))
    inside = torch.full_like(u, 200.0)
    assert torch.isclose(
        episode_loss(TrainConfig(EVAPORATOR, headroom_penalty=3.0), y, inside, ep), mse
    )  # no cost inside


def test_a_run_killed_before_its_first_checkpoint_starts_again_and_keeps_its_files(tmp_path):
    import json as _json

    from ctxctrl.training.run_folder import check_run_folder, stopped_before_first_checkpoint

    out = tmp_path / "run"
    out.mkdir()
    (out / "config.json").write_text("{}")
    (out / "log.jsonl").write_text(_json.dumps({"event": "start", "iter": 0}) + "\n" + '{"event": "iter", "it')
    assert stopped_before_first_checkpoint(out)
    check_run_folder(out)  # not refused: nothing of that run is worth keeping
    with open(out / "log.jsonl", "a") as f:
        f.write("\n" + _json.dumps({"event": "checkpoint", "iter": 3}) + "\n")
    assert not stopped_before_first_checkpoint(out)
    with pytest.raises(ValueError, match="no ckpt.pt"):
        check_run_folder(out)  # a run that checkpointed and lost its ckpt.pt is not thrown away


def test_a_config_listing_three_stages_runs_three(tmp_path):
    """A config that runs stages 1-3 lists 3 [[stages]] tables; the 4th is the class's default (it failed with
    'stages must list exactly 4 curriculum stages')."""
    path = tmp_path / "three.toml"
    tables = "".join("[[stages]]\ntolerance = 0.0\nmax_iters = 1\n" for _ in range(3))
    path.write_text(
        "run_stages = [1, 2, 3]\nbatch_size = 2\nepisode_length = 20\nval_size = 2\nval_every = 1\nthreads = 1\n"
        "[model]\nn_layer = 1\nn_head = 2\nn_embd = 8\nd_mlp = 16\nn_ctx = 16\n" + tables
    )
    config = load_config(path)
    assert config.run_stages == [1, 2, 3] and [s.max_iters for s in config.stages[:3]] == [1, 1, 1]
    assert config.stages[3] == config_mod._default_stages(EVAPORATOR)[3]  # the curriculum's own stage 4
    state = Trainer(config, tmp_path / "run", progress=False).train()
    assert [r["stage"] for r in state.stages] == [1, 2, 3] and state.done


def test_a_config_listing_more_than_four_stages_is_refused(tiny_config):
    with pytest.raises(ValueError, match="at most the 4 curriculum stages; got 5"):
        tiny_config(stages=[dict(tolerance=0.0, max_iters=1)] * 5)


def test_train_plant_is_resolved_once_and_wins_over_the_config(tmp_path):
    from ctxctrl.plants import get

    path = tmp_path / "c.toml"
    path.write_text('plant = "evaporator"\n')
    cstr = get("cstr")
    config = load_config(path, ["batch_size=2"], plant=cstr)
    assert config.plant == "cstr" and config.plant_class is cstr and config.model.plant == "cstr"
    with pytest.raises(TypeError, match="PlantClass object"):
        load_config(path, plant="cstr")  # below the edge a class travels as the object
