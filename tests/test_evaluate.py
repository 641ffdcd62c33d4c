import json

import numpy as np
import pytest

from ctxctrl import sample_plants
from ctxctrl.apps import cli
from ctxctrl.controllers import registry
from ctxctrl.evaluation import comparison, evaluate
from ctxctrl.controllers.nmpc import NMPC
from ctxctrl.controllers.pid import PID
from ctxctrl.plants.evaporator import EVAPORATOR

TINY_ID = {"n_samples": 60, "max_steps": 3}


@pytest.mark.parametrize(
    "name, kind, horizon",
    [
        ("pid", "pid", None),
        ("contextual", "contextual", None),
        ("nmpc-oracle-10", "nmpc-oracle", 10),
        ("nmpc-id-3", "nmpc-id", 3),
    ],
)
def test_parse_controller_name(name, kind, horizon):
    assert registry.parse_controller_name(name) == (kind, horizon)


@pytest.mark.parametrize(
    "name, word",
    [("lqr", "allowed"), ("nmpc-oracle-0", "horizon"), ("nmpc-id--2", "horizon"), ("nmpc-oracle-x", "allowed")],
)
def test_bad_controller_names_raise(name, word):
    with pytest.raises(ValueError, match=word):
        registry.make_controller(name, plant=EVAPORATOR)


def test_make_controller_builds_the_standard_set():
    assert isinstance(registry.make_controller("pid", plant=EVAPORATOR), PID)
    c = registry.make_controller("nmpc-oracle-5", plant=EVAPORATOR)
    assert isinstance(c, NMPC) and c.horizon == 5
    with pytest.raises(ValueError, match="identified"):
        registry.make_controller("nmpc-id-5", plant=EVAPORATOR)


def test_paper_protocol_tiny_end_to_end(tmp_path):
    calls = []
    res = evaluate.paper_protocol(
        ("pid", "nmpc-oracle-3", "nmpc-id-3", "contextual"),
        n_plants=2,
        length=15,
        workers=1,
        identification=TINY_ID,
        progress=lambda f, m: calls.append(f),
        plant=EVAPORATOR,
    )
    assert set(res.trajectories) >= {"PID", "NMPC oracle N=3", "NMPC id N=3"}
    summary = res.summary_frame()
    assert summary.loc[summary.controller == "NMPC oracle N=3", "infeasible solves"].item() == 0
    assert res.settings["process_var"] == EVAPORATOR.noise.process_var
    assert calls and calls[-1] == pytest.approx(1.0)
    assert "contextual" in res.trajectories  # the shipped checkpoint loads
    assert not any("contextual" in n for n in res.notes)
    paths = res.save(tmp_path)
    data = json.loads(paths["json"].read_text())
    assert data["summary"] and data["identification"]["plants"] == 2
    assert paths["html"].stat().st_size < 2_000_000
    assert len(res.metrics_frame()) == 2 * len(res.trajectories)


def test_a_contextual_checkpoint_that_does_not_load_is_skipped_with_a_note(tmp_path):
    res = comparison.compare(
        ("pid", "contextual"),
        sample_plants(2, seed=0, plant=EVAPORATOR),
        np.full(8, 24.0),
        workers=1,
        contextual_path=tmp_path / "missing.pt",
    )
    assert set(res.trajectories) == {"PID"}
    assert any("contextual" in n and "missing.pt" in n for n in res.notes)


@pytest.mark.parametrize("noisy", [True, False])
def test_identified_nmpc_gets_its_own_rows_in_blocks_of_episodes(noisy, monkeypatch):
    used = []  # (true constants, prediction constants) of every episode an identified NMPC was reset for
    reset = NMPC.reset

    def spy(self, batch_size, **kw):
        reset(self, batch_size, **kw)
        used.extend(zip(kw["plants"].theta.copy(), self.theta.copy()))

    monkeypatch.setattr(NMPC, "reset", spy)
    plants = sample_plants(5, seed=0, plant=EVAPORATOR)
    res = comparison.compare(
        ("nmpc-id-2",),
        plants,
        np.full(8, 24.0),
        workers=1,  # 1 worker: blocks of 2, 2, 1
        noise=EVAPORATOR.noise if noisy else None,
        identification=TINY_ID,
    )
    assert res.trajectories["NMPC id N=2"].batch_size == 5
    ident = res.identification
    np.testing.assert_array_equal(ident.true.theta, plants.theta)
    assert len(np.unique(ident.identified.theta, axis=0)) == 5  # five different rows: a mix-up would show
    episodes = [int(np.flatnonzero((plants.theta == true).all(1))[0]) for true, _ in used]
    assert sorted(episodes) == [0, 1, 2, 3, 4]  # every episode reset once
    for i, (_, constants) in zip(episodes, used):
        np.testing.assert_array_equal(constants, ident.identified.theta[i])  # episode i predicts with its own row


def test_preview_option_gives_each_episode_its_own_future_reference():
    plants, refs = (
        sample_plants(3, seed=0, plant=EVAPORATOR),
        np.array([[25.0] * 5 + [21.0] * 10, [25.0] * 8 + [23.0] * 7, [25.0] * 15]),
    )
    plain = comparison.compare(("nmpc-oracle-3",), plants, refs, workers=1)
    ahead = comparison.compare(("nmpc-oracle-3",), plants, refs, workers=1, nmpc_options={"preview": True})
    a, b = plain.trajectories["NMPC oracle N=3"].m_rmse, ahead.trajectories["NMPC oracle N=3"].m_rmse
    assert np.all(b[:2] < a[:2]) and b[2] == pytest.approx(a[2], abs=1e-6)


def test_noise_is_the_same_for_every_controller_and_batching():
    a = evaluate.paper_protocol(("pid",), n_plants=3, length=10, workers=1, seed=4, plant=EVAPORATOR)
    b = evaluate.paper_protocol(("pid", "nmpc-oracle-2"), n_plants=3, length=10, workers=2, seed=4, plant=EVAPORATOR)
    np.testing.assert_array_equal(a.trajectories["PID"].y, b.trajectories["PID"].y)
    noise_pid = b.trajectories["PID"].y - b.trajectories["PID"].y_true
    noise_nmpc = b.trajectories["NMPC oracle N=2"].y - b.trajectories["NMPC oracle N=2"].y_true
    np.testing.assert_allclose(noise_pid[:, 0], noise_nmpc[:, 0])  # same measurement noise at k = 0


def test_robustness_map_tiny(tmp_path):
    res = evaluate.robustness_map(
        ("pid", "nmpc-oracle-2"), levels=(0.0, 0.2), n_plants=2, length=12, workers=1, plant=EVAPORATOR
    )
    table = res.summary_frame()
    assert table["perturbation [%]"].tolist() == [0.0, 20.0]
    assert res.summary_frame("diverged").shape == (2, 3)
    assert res.save(tmp_path)["html"].is_file()
    with pytest.raises(ValueError, match="levels"):
        evaluate.robustness_map(("pid",), levels=(0.7,), plant=EVAPORATOR)


@pytest.mark.parametrize(
    "kwargs, word", [({"n_plants": 0}, "n_plants"), ({"workers": 0}, "workers"), ({"controllers": ()}, "controllers")]
)
def test_bad_experiment_settings_raise(kwargs, word):
    kwargs = {"controllers": ("pid",), **kwargs}
    with pytest.raises(ValueError, match=word):
        evaluate.paper_protocol(kwargs.pop("controllers"), length=5, plant=EVAPORATOR, **kwargs)


def test_compare_checks_reference_rows():
    with pytest.raises(ValueError, match="references"):
        comparison.compare(("pid",), sample_plants(3, seed=0, plant=EVAPORATOR), np.full((2, 5), 24.0))


def test_cli_evaluate_tiny(tmp_path, capsys):
    out = tmp_path / "ev"
    rc = cli.main(
        [
            "evaluate",
            "--out",
            str(out),
            "--sections",
            "paper,noise-free,robustness",
            "--controllers",
            "pid,nmpc-oracle-2",
            "--paper-plants",
            "2",
            "--noise-free-plants",
            "2",
            "--robustness-plants",
            "2",
            "--levels",
            "0,20",
            "--length",
            "10",
            "--workers",
            "1",
        ]
    )
    assert rc == 0
    text = capsys.readouterr().out
    assert "PID" in text and "NMPC oracle N=2" in text
    for name in ("paper_protocol.json", "noise_free_summary.csv", "robustness.html", "summary.md"):
        assert (out / name).is_file()
    rc = cli.main(
        [
            "evaluate",
            "--out",
            str(out),
            "--sections",
            "paper",
            "--controllers",
            "nmpc-oracle-2",
            "--paper-plants",
            "1",
            "--length",
            "5",
            "--workers",
            "1",
            "--state-estimate",
            "ekf",
            "--no-html",
        ]
    )
    assert rc == 0
    assert cli.main(["evaluate", "--out", str(out), "--controllers", "pid,mpc"]) == 2
    assert "allowed" in capsys.readouterr().err


def test_two_names_for_one_controller_run_once_with_a_note():
    """Under state_estimate="ekf", nmpc-oracle-2 and nmpc-oracle-2-ekf are one controller: one row, a note."""
    from ctxctrl.evaluation.comparison import compare
    from ctxctrl.plants import sample_plants

    res = compare(
        ["pid", "nmpc-oracle-2", "nmpc-oracle-2-ekf"],
        sample_plants(1, 0.05, seed=0, plant=EVAPORATOR),
        np.full(8, 24.0),
        workers=1,
        nmpc_options={"state_estimate": "ekf"},
    )
    assert len(res.trajectories) == 2
    assert any("nmpc-oracle-2-ekf skipped" in n for n in res.notes)


def test_switch_on_frame_separates_the_first_seconds_from_the_tracking():
    """The oracle holds the drifting plant from its first input; the PID meets the drift a sample later."""
    res = comparison.compare(
        ("pid", "nmpc-oracle-3"), sample_plants(3, seed=4, plant=EVAPORATOR), np.full(15, 23.0), workers=1
    )
    table = res.switch_on_frame().set_index("controller")
    assert list(table.columns) == [
        "M-RMSE from 0 s median [%]",
        "M-RMSE from 5 s median [%]",
        "M-RMSE from 10 s median [%]",
        "abs(y - y_d) at 1 s median [%]",
        "squared error in the first 5 s [share]",
    ]
    summary = res.summary_frame().set_index("controller")
    np.testing.assert_allclose(table["M-RMSE from 0 s median [%]"], summary.loc[table.index, "M-RMSE median [%]"])
    assert table.loc["NMPC oracle N=3", "abs(y - y_d) at 1 s median [%]"] < 0.01
    assert table.loc["PID", "abs(y - y_d) at 1 s median [%]"] > 0.1
    share = table["squared error in the first 5 s [share]"]
    assert ((share > 0) & (share <= 1)).all()
    assert res.fits_switch_on() and not res.fits_switch_on((0, 20))
    with pytest.raises(ValueError, match="15 samples"):
        res.switch_on_frame(starts=(0, 20))


def tiny_checkpoint(path, kp_scale=1.0):
    """A small untrained controller (a PI from its zero-initialised head) with its proportional gains scaled."""
    from ctxctrl.controllers.contextual import save_model
    from ctxctrl.model.transformer import ContextualControllerModel, ControllerConfig

    base = ControllerConfig(plant="evaporator", n_layer=1, n_head=2, n_embd=8, d_mlp=16, n_ctx=20)
    config = ControllerConfig(
        plant="evaporator",
        n_layer=1,
        n_head=2,
        n_embd=8,
        d_mlp=16,
        n_ctx=20,
        kp_init=tuple(kp_scale * k for k in base.kp_init),
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    save_model(ContextualControllerModel(config), path, meta={"stage": 1, "iter": 1})
    return path


def test_two_contextual_checkpoints_compare_side_by_side_and_a_bad_one_is_a_note(tmp_path):
    from ctxctrl.controllers import registry

    a = tiny_checkpoint(tmp_path / "runs" / "a" / "controller.pt")
    b = tiny_checkpoint(tmp_path / "runs" / "b" / "controller.pt", kp_scale=3.0)
    names = [registry.contextual_name(a), registry.contextual_name(b), registry.contextual_name(tmp_path / "gone.pt")]
    res = comparison.compare([*names, "pid"], sample_plants(2, seed=0, plant=EVAPORATOR), np.full(20, 24.0), workers=1)
    assert list(res.trajectories) == ["contextual (runs/a)", "contextual (runs/b)", "PID"]
    frame = res.summary_frame().set_index("controller")
    assert frame.loc["contextual (runs/a)", "M-RMSE mean [%]"] != frame.loc["contextual (runs/b)", "M-RMSE mean [%]"]
    assert len(res.notes) == 1 and "gone.pt) skipped: no checkpoint loaded (FileNotFoundError" in res.notes[0]
    both = comparison.compare(
        ["contextual", names[1]], sample_plants(2, seed=0, plant=EVAPORATOR), np.full(20, 24.0), contextual_path=a
    )
    assert list(both.trajectories) == ["contextual", "contextual (runs/b)"]
    np.testing.assert_array_equal(both.trajectories["contextual"].u, res.trajectories["contextual (runs/a)"].u)
    twin = tiny_checkpoint(tmp_path / "other" / "runs" / "a" / "controller.pt")
    with pytest.raises(ValueError, match=r"would all be shown as 'contextual \(runs/a\)'.*last two folders"):
        comparison.compare(
            [names[0], registry.contextual_name(twin)], sample_plants(1, plant=EVAPORATOR), np.full(20, 24.0)
        )


def test_progress_names_each_controller_as_the_pages_show_it(tmp_path):
    """Issue 27 item 10: the progress text said "nmpc-oracle-10: 5/5 episodes", "nmpc-id-10-of"; it now says
    what every table and legend says (ctxctrl.controllers.names.display_name), EKF suffix and checkpoint included."""
    from ctxctrl.controllers import registry

    a = registry.contextual_name(tiny_checkpoint(tmp_path / "runs" / "a" / "controller.pt"))
    messages = []
    comparison.compare(
        ["pid", "nmpc-oracle-2", "nmpc-id-2-of", a],
        sample_plants(1, seed=0, plant=EVAPORATOR),
        np.full(6, 24.0),
        workers=1,
        identification=TINY_ID,
        nmpc_options={"state_estimate": "ekf"},
        progress=lambda f, m: messages.append(m),
    )
    assert {"PID: 1/1 episode", "NMPC oracle N=2 EKF: 1/1 episode", "NMPC id N=2 offset-free: 1/1 episode"} <= set(
        messages
    ), messages
    assert "contextual (runs/a): 1/1 episode" in messages
    assert any(m.startswith("identified 1 plant for the NMPC id (fresh RMSE ") for m in messages), messages
    assert not any(word in m for m in messages for word in ("nmpc-", "pid:", "contextual@"))
