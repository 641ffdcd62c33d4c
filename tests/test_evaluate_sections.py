"""The noise-sweep, long-run and disturbance sections of ``ctxctrl evaluate`` and the estimator names.

Everything is tiny (1-2 plants, short episodes, NMPC horizon 2): the point is that each number means what
its column says, not the size of the experiment.
"""

import json

import numpy as np
import pytest

from ctxctrl import get_plant
from ctxctrl.apps import cli
from ctxctrl.evaluation import evaluate
from ctxctrl.controllers import registry
from ctxctrl.controllers.nmpc import NMPC
from ctxctrl.sim.simulate import Noise
from ctxctrl.plants.evaporator import EVAPORATOR


@pytest.mark.parametrize(
    "name, estimate",
    [("nmpc-oracle-10-ekf", "ekf"), ("nmpc-id-3-of", "offset-free"), ("nmpc-oracle-10", None), ("pid", None)],
)
def test_estimator_suffixes(name, estimate):
    assert registry.nmpc_state_estimate(name) == estimate
    assert registry.parse_controller_name(name)[1] in (None, 3, 10)


def test_ekf_name_takes_the_experiments_noise_floored_when_noise_free():
    c = registry.make_controller("nmpc-oracle-2-ekf", noise=Noise(0.2, 0.3), plant=EVAPORATOR)
    assert (
        isinstance(c, NMPC)
        and c.state_estimate == "ekf"
        and np.allclose(c.process_var, [0.2, 0.2])
        and c.measurement_var == 0.3
    )  # one variance per state
    c = registry.make_controller("nmpc-oracle-2-of", noise=Noise(), plant=EVAPORATOR)
    assert (
        c.state_estimate == "offset-free"
        and c.measurement_var == registry.MIN_FILTER_VAR * c.plant.noise.measurement_var
    )
    assert c.name == "NMPC oracle N=2 offset-free"


@pytest.mark.parametrize("name", ["nmpc-oracle-2-kf", "nmpc-id-2-ekf-of", "pid-ekf"])
def test_bad_estimator_suffix_is_refused(name):
    with pytest.raises(ValueError, match="allowed"):
        registry.parse_controller_name(name)


def test_noise_sweep_tiny(tmp_path):
    res = evaluate.noise_sweep(
        ["pid", "nmpc-oracle-2-ekf"], levels=(0, 1, 2), n_plants=2, length=20, workers=1, plant=EVAPORATOR
    )
    table = res.summary_frame()
    assert table["noise [× class variances]"].tolist() == [0, 1, 2]
    assert set(table.columns) == {"noise [× class variances]", "PID", "NMPC oracle N=2 EKF"}
    assert table["PID"].iloc[2] > table["PID"].iloc[0]  # more noise, larger error
    assert res.results[1].settings["process_var"] == pytest.approx(0.1)
    assert res.results[2].settings["measurement_var"] == pytest.approx(0.2)
    paths = res.save(tmp_path, "noise_sweep")
    assert json.loads(paths["json"].read_text())["levels"] == [0, 1, 2]
    assert paths["html"].exists() and paths["episodes_csv"].exists()


@pytest.mark.parametrize(
    "levels, word",
    [
        ((0, -0.5), "noise levels"),
        ((0, 11), "noise levels"),
        ((1, float("nan")), "noise levels"),
        ((1, 1), "distinct"),
        ((), "noise"),
    ],
)
def test_bad_noise_levels(levels, word):
    with pytest.raises(ValueError, match=word):
        evaluate.check_noise_levels(levels)


def test_long_run_references_hold_the_same_set_point_at_both_drift_moments():
    refs, (ta, tb) = evaluate.long_run_references(
        5, length=3600, step_s=120, drift_start_s=600, seed=0, plant=EVAPORATOR
    )
    assert refs.shape == (5, 3600) and (ta, tb) == (599, 3599)
    np.testing.assert_array_equal(refs[:, ta], refs[:, tb])
    assert np.all((refs >= 20) & (refs <= 25))
    assert np.all(np.diff(refs[:, :120], axis=1) == 0) and np.any(refs[:, 119] != refs[:, 120])


def test_long_run_tiny(tmp_path):
    res = evaluate.long_run(
        ["pid"],
        n_plants=2,
        length=160,
        step_s=40,
        block_s=80,
        warmup_s=20,
        drift_start_s=80,
        workers=1,
        plant=EVAPORATOR,
    )
    frame, t = res.to_frame(), res.comparison.trajectories["PID"]
    assert [c for c in frame.columns if c.startswith("M-RMSE")] == ["M-RMSE 0-80 s [%]", "M-RMSE 80-160 s [%]"]
    np.testing.assert_allclose(frame["M-RMSE 0-80 s [%]"], np.sqrt(np.mean((t.y_d - t.y_true)[:, :80] ** 2, axis=1)))
    np.testing.assert_allclose(frame["F200 drift [kg/min]"], np.abs(t.u[:, 159, 1] - t.u[:, 79, 1]))
    np.testing.assert_allclose(frame["max P100 after warm-up [kPa]"], t.u[:, 20:, 0].max(axis=1))
    row = res.summary_frame().iloc[0]
    assert row["diverged"] == 0 and row["saturated samples mean [%]"] == 0
    paths = res.save(tmp_path)
    assert paths["html"].exists() and json.loads(paths["json"].read_text())["settings"]["drift_s"] == [79, 159]


@pytest.mark.parametrize(
    "kwargs, word",
    [
        ({"length": 50, "step_s": 40}, "length"),
        ({"drift_start_s": 70}, "multiple"),
        ({"drift_start_s": 160}, "drift_start_s"),
        ({"length": 10**6}, "length"),
        ({"step_s": 0}, "step_s"),
    ],
)
def test_bad_long_run_durations(kwargs, word):
    base = {"length": 160, "step_s": 40, "drift_start_s": 80}
    with pytest.raises(ValueError, match=word):
        evaluate.long_run_references(1, plant=EVAPORATOR, **{**base, **kwargs})


def test_disturbance_scenarios_cover_steps_mixed_and_hold():
    rows, refs, schedules = evaluate.disturbance_scenarios(
        2, length=90, constants=("F1", "T200"), changes=(-0.5, 1.0), seed=0, plant=EVAPORATOR
    )
    assert len(rows) == 2 * (4 + 2) and refs.shape == (12, 90)
    kinds = [r["scenario"] for r in rows]
    # changes are shares of each constant's largest step (0.2 for both): -10 % and +20 %
    assert sorted({r["change"] for r in rows if r["scenario"] == "step"}) == pytest.approx([-0.1, 0.2])
    assert kinds.count("step") == 8 and kinds.count("mixed") == 2 and kinds.count("hold") == 2
    for r, ref, sch in zip(rows, refs, schedules):
        if r["scenario"] == "hold":
            assert len(sch) == 0 and r["disturbance time [s]"] == 0
        else:
            assert 30 <= r["disturbance time [s]"] <= 45 and sch.changes[0].constant == r["constant"]
        assert np.all(ref == ref[0]) == (r["scenario"] != "mixed")


def test_disturbance_rejection_tiny_offset_free_beats_plain_nmpc(tmp_path):
    res = evaluate.disturbance_rejection(
        ["pid", "nmpc-oracle-2", "nmpc-oracle-2-of"],
        n_plants=1,
        length=150,
        constants=("X1",),
        changes=(1.0,),
        workers=1,
        plant=EVAPORATOR,
    )  # +20 %
    frame = res.to_frame()
    step = frame[frame["scenario"] == "step"].set_index("controller")
    # the oracle knew the constants before the step; after it its model is wrong and it keeps an offset
    assert step.loc["NMPC oracle N=2", "steady offset [%]"] > 0.1
    assert (
        step.loc["NMPC oracle N=2 offset-free", "steady offset [%]"]
        < 0.5 * step.loc["NMPC oracle N=2", "steady offset [%]"]
    )
    t = res.comparison.trajectories["PID"]
    assert "X1 [kg/kg]" in t.to_frame().columns or any(c.startswith("X1 [") for c in t.to_frame().columns)
    e = t.r[0] - t.y_true[0]
    k0 = int(frame.iloc[0]["disturbance time [s]"])
    assert frame.iloc[0]["IAE [%·s]"] == pytest.approx(np.abs(e[k0:]).sum())
    assert frame.iloc[0]["peak deviation [%]"] == pytest.approx(np.abs(e[k0:]).max())
    summary = res.summary_frame()
    assert "hold offset max [%]" in summary.columns and len(summary) == 3
    paths = res.save(tmp_path)
    assert json.loads(paths["json"].read_text())["hold"][0]["plant"] == 0 and paths["html"].exists()


@pytest.mark.parametrize(
    "kwargs, word",
    [
        ({"constants": ("F9",)}, "unknown constant"),
        ({"changes": (-5.0,)}, "<= 0"),
        ({"changes": (float("nan"),)}, "finite"),
        ({"length": 30}, "length"),
        ({"band_pct": 0}, "band_pct"),
    ],
)
def test_bad_disturbance_settings_name_the_problem(kwargs, word):
    with pytest.raises(ValueError, match=word):
        evaluate.disturbance_rejection(["pid"], n_plants=1, plant=EVAPORATOR, **{"length": 60, **kwargs})


@pytest.mark.parametrize(
    "argv, word",
    [
        (["--sections", "noise-sweep", "--noise-levels", "0,-1"], "--noise-levels"),
        (["--sections", "noise-sweep", "--noise-levels", "0,x"], "--noise-levels"),
        (["--sections", "long-run", "--long-length", "0"], "--long-length"),
        (["--sections", "long-run", "--long-length", "100000"], "--long-length"),
        (["--sections", "long-run", "--drift-start", "650"], "drift_start_s"),
        (["--sections", "disturbances", "--disturbance-length", "10"], "--disturbance-length"),
        (["--sections", "disturbances", "--controllers", "pid,nmpc-id-2-xx"], "unknown controller"),
    ],
)
def test_cli_bad_section_options_touch_nothing(tmp_path, capsys, argv, word):
    out = tmp_path / "out"
    assert cli.main(["evaluate", "--out", str(out), *argv]) == 2
    assert word in capsys.readouterr().err and not out.exists()


def test_cli_disturbances_prints_the_table(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("CTXCTRL_QUIET", "1")
    out = tmp_path / "out"
    rc = cli.main(
        [
            "evaluate",
            "--out",
            str(out),
            "--sections",
            "disturbances",
            "--controllers",
            "pid",
            "--disturbance-plants",
            "1",
            "--disturbance-length",
            "60",
            "--workers",
            "1",
            "--no-html",
        ]
    )
    text = capsys.readouterr().out
    assert rc == 0 and "IAE median [%·s]" in text and "undisturbed 60-sample hold" in text
    assert (out / "disturbances.json").exists() and (out / "disturbances_episodes.csv").exists()


# ---- the same sections on the CSTR (one input, mol/L, 15-s samples): units from the class, times in seconds

CSTR_TINY = dict(plant=get_plant("cstr"), n_plants=2, workers=1)


def _cstr():
    from ctxctrl.plants import get

    return get("cstr")


def _no_percent(columns):
    return [c for c in columns if "[%" in c and "saturated" not in c]  # only the saturated share is a percentage


def test_cstr_paper_protocol_tiny_in_mol_per_litre(tmp_path):
    res = evaluate.paper_protocol(["pid", "nmpc-oracle-3"], length=20, **CSTR_TINY)
    summary = res.summary_frame().set_index("controller")
    assert res.unit == "mol/L" and res.settings["plant"] == "cstr"
    assert res.settings["process_var"] == _cstr().noise.process_var  # the class's own noise, per state
    assert {"M-RMSE median [mol/L]", "ε median [mol/L]"} <= set(summary.columns) and not _no_percent(summary.columns)
    m_rmse = summary["M-RMSE median [mol/L]"]
    assert np.all(np.isfinite(m_rmse)) and np.all(m_rmse < 0.04)  # below the set-point range's width: mol/L
    assert (summary["diverged"] == 0).all() and summary.loc["NMPC oracle N=3", "infeasible solves"] == 0
    paths = res.save(tmp_path)
    assert "M-RMSE [mol/L]" in paths["episodes_csv"].read_text()


def test_cstr_noise_free_tiny_in_mol_per_litre():
    res = evaluate.noise_free_comparison(["pid", "nmpc-oracle-3"], length=20, **CSTR_TINY)
    frame = res.metrics_frame()
    assert {"M-RMSE [mol/L]", "ε [mol/L]"} <= set(frame.columns) and not _no_percent(frame.columns)
    t = res.trajectories["PID"]
    np.testing.assert_allclose(
        frame.loc[frame.controller == "PID", "M-RMSE [mol/L]"], np.sqrt(np.mean((t.y_d - t.y_true) ** 2, axis=1))
    )
    assert np.array_equal(t.y, t.y_true)  # noise-free
    assert np.all(np.diff(t.time_s) == _cstr().ts)


def test_cstr_robustness_tiny_keeps_the_class_s_per_constant_levels():
    cstr = _cstr()
    widest = float(cstr.perturbation_levels.max())
    res = evaluate.robustness_map(["pid"], levels=(0.0, widest), length=20, **CSTR_TINY)
    table = res.summary_frame()
    assert table["perturbation [%]"].tolist() == pytest.approx([0.0, 100 * widest])
    assert np.isfinite(table["PID"]).all()
    assert "M-RMSE [mol/L]" in res.results[1].metrics_frame().columns
    np.testing.assert_array_equal(res.results[0].plants.theta, cstr.nominal_plant(2).theta)
    deviation = np.abs(res.results[1].plants.relative_deviation())
    assert np.all(deviation <= cstr.perturbation_levels + 1e-12) and deviation.max() > 0


def test_cstr_noise_sweep_tiny_in_multiples_of_the_class_s_noise():
    cstr = _cstr()
    res = evaluate.noise_sweep(["pid"], levels=(0, 1, 2), length=20, **CSTR_TINY)
    table = res.summary_frame()
    assert table["noise [× class variances]"].tolist() == [0, 1, 2] and np.isfinite(table["PID"]).all()
    assert res.results[1].settings["process_var"] == pytest.approx(cstr.noise.process_var)
    assert res.results[2].settings["measurement_var"] == pytest.approx(2 * cstr.noise.measurement_var)
    assert "M-RMSE [mol/L]" in res.results[1].metrics_frame().columns


def test_cstr_long_run_tiny_labels_blocks_in_seconds_and_the_input_in_kelvin():
    res = evaluate.long_run(["pid"], length=160, step_s=40, block_s=80, warmup_s=20, drift_start_s=80, **CSTR_TINY)
    frame, t = res.to_frame(), res.comparison.trajectories["PID"]
    # blocks of 80 samples of 15 s
    assert [c for c in frame.columns if c.startswith("M-RMSE")] == [
        "M-RMSE 0-1200 s [mol/L]",
        "M-RMSE 1200-2400 s [mol/L]",
    ]
    np.testing.assert_allclose(
        frame["M-RMSE 1200-2400 s [mol/L]"], np.sqrt(np.mean((t.y_d - t.y_true)[:, 80:] ** 2, axis=1))
    )
    np.testing.assert_allclose(frame["Tc drift [K]"], np.abs(t.u[:, 159, 0] - t.u[:, 79, 0]))
    np.testing.assert_allclose(frame["max Tc after warm-up [K]"], t.u[:, 20:, 0].max(axis=1))
    assert not [c for c in frame.columns if "P100" in c or "F200" in c]
    assert res.summary_frame().iloc[0]["diverged"] == 0


def test_cstr_disturbances_tiny_steps_the_class_s_feed_and_integrates_over_seconds(tmp_path):
    cstr = _cstr()
    res = evaluate.disturbance_rejection(["pid"], length=60, **CSTR_TINY)
    frame = res.to_frame()
    steps = frame[frame["scenario"] == "step"]
    expected = {
        (c, round(share * size, 9))
        for c, size in cstr.disturbance_sizes.items()
        for share in evaluate.DISTURBANCE_CHANGES
    }
    assert {(c, round(ch, 9)) for c, ch in zip(steps["constant"], steps["change"])} == expected
    assert {"IAE [mol/L·s]", "peak deviation [mol/L]", "steady offset [mol/L]", "set-point [mol/L]"} <= set(
        frame.columns
    )
    assert not _no_percent(frame.columns)
    t = res.comparison.trajectories["PID"]
    e = t.r - t.y_true
    k0 = (frame["disturbance time [s]"].to_numpy() / cstr.ts).astype(int)
    assert np.all(frame["disturbance time [s]"] % cstr.ts == 0)  # a sample's time, in seconds
    np.testing.assert_allclose(frame["IAE [mol/L·s]"], [cstr.ts * np.abs(e[i, k:]).sum() for i, k in enumerate(k0)])
    settle = frame["settling time [s]"].to_numpy()
    assert np.all(np.where(np.isinf(settle), 0.0, settle) % cstr.ts == 0)  # whole samples of 15 s (inf: unsettled)
    summary = res.summary_frame()
    assert "hold offset max [mol/L]" in summary.columns and summary.iloc[0]["diverged"] == 0
    assert res.save(tmp_path, html=False)["json"].exists()
