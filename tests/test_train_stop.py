"""Stop (SIGTERM) at any moment leaves a selectable controller.pt, marked "not validated" when it never was."""

import torch

from ctxctrl.training import train as train_mod
from ctxctrl.controllers.contextual import load_model
from ctxctrl.training.config import TrainConfig
from ctxctrl.training.run_folder import read_log
from ctxctrl.training.train import Trainer

TINY_MODEL = dict(n_layer=1, n_head=2, n_embd=8, d_mlp=16, n_ctx=16)


def _config(val_every):
    return TrainConfig.from_dict(
        dict(
            model=TINY_MODEL,
            batch_size=2,
            episode_length=20,
            val_size=2,
            val_every=val_every,
            checkpoint_every=50,
            warmup_iters=0,
            threads=1,
            run_stages=[2],
            stages=[dict(tolerance=0.0, max_iters=10)] * 4,
        )
    )


def _stop_after(monkeypatch, trainer, n_draws):
    """Make ``trainer`` receive a stop request during its ``n_draws``-th training iteration."""
    real, calls = train_mod.draw_episodes, {"n": 0}

    def draw(config, stage, n, seed_words, device="cpu"):
        if seed_words[0] == 0 and len(seed_words) == 3:  # a training batch, not the validation set
            calls["n"] += 1
            if calls["n"] == n_draws:
                trainer.request_stop()
        return real(config, stage, n, seed_words, device)

    monkeypatch.setattr(train_mod, "draw_episodes", draw)


def test_stop_before_the_first_validation_saves_the_current_weights_marked_not_validated(tmp_path, monkeypatch):
    trainer = Trainer(_config(val_every=25), tmp_path, progress=False)
    _stop_after(monkeypatch, trainer, 3)
    state = trainer.train()
    assert state.iter == 3 and not state.done
    model, meta = load_model(tmp_path / "controller.pt")
    assert meta["validated"] is False and meta["val_m_rmse"] is None and meta["iter"] == 3
    for k, v in trainer.model.state_dict().items():  # the weights of the moment of the stop
        assert torch.equal(model.state_dict()[k], v.cpu())
    stopped = [e for e in read_log(tmp_path / "log.jsonl") if e["event"] == "stopped"]
    assert stopped[-1]["controller"] == str(tmp_path / "controller.pt") and stopped[-1]["validated"] is False


def test_stop_after_a_validation_keeps_the_validated_controller(tmp_path, monkeypatch):
    trainer = Trainer(_config(val_every=2), tmp_path, progress=False)
    _stop_after(monkeypatch, trainer, 3)
    trainer.train()
    _, meta = load_model(tmp_path / "controller.pt")
    assert meta["validated"] is True and meta["iter"] == 2 and meta["val_m_rmse"] is not None
    stopped = [e for e in read_log(tmp_path / "log.jsonl") if e["event"] == "stopped"]
    assert stopped[-1]["validated"] is True
