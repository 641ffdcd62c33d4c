"""ctxctrl.dashboard: what the pages show beside the experiments, tested without Streamlit."""

import io
import json

import numpy as np
import pandas as pd
import pytest

from ctxctrl import dashboard, plants
from ctxctrl.trajectory import Trajectory


def trajectory(name, saturated, plant="evaporator"):
    cls = plants.get(plant)
    b, n = saturated.shape[:2]
    return Trajectory(
        name,
        np.arange(n) * cls.ts,
        np.zeros((b, n, cls.n_states)),
        np.zeros((b, n)),
        np.zeros((b, n, cls.n_inputs)),
        saturated,
        plant=cls,
    )


def test_saturation_counts_per_controller_and_input():
    sat = np.zeros((2, 10, 2), bool)
    sat[0, 3:7, 0] = True  # P100 for 4 samples in episode 0
    sat[1, 5, 1] = True  # F200 once in episode 1
    frame = dashboard.saturation_frame([trajectory("PID", sat), trajectory("NMPC", np.zeros((2, 10, 2), bool))])
    row = frame.iloc[0]
    assert (row["saturated samples"], row["episodes saturated"], row["most in one episode"]) == (5, 2, 4)
    assert (row["P100 saturated samples"], row["F200 saturated samples"]) == (4, 1)
    message = dashboard.saturation_message([trajectory("PID", sat), trajectory("NMPC", np.zeros((2, 10, 2), bool))])
    assert "PID: 5 samples in 2 of 2 episodes (P100, F200; at most 4 in one)" in message and "NMPC" not in message
    assert dashboard.saturation_message([trajectory("NMPC", np.zeros((1, 4, 2), bool))]) is None


def test_saturation_of_a_one_input_class():
    sat = np.ones((1, 3, 1), bool)
    frame = dashboard.saturation_frame([trajectory("PID", sat, "cstr")])
    assert list(frame["Tc saturated samples"]) == [3]


def test_a_csv_carries_its_scenario_and_reads_back():
    frame = pd.DataFrame({"a": [1, 2]})
    scenario = {"plant class": "cstr", "noise": "off", "controllers": ["PID", "contextual"], "seed": 3}
    text = dashboard.csv_with_scenario(frame, scenario)
    assert text.startswith("# plant class: cstr\n# noise: off\n# controllers: PID; contextual\n# seed: 3\n")
    assert f"# scenario hash: {dashboard.scenario_hash(scenario)}" in text
    assert pd.read_csv(io.StringIO(text), comment="#").equals(frame)
    assert dashboard.scenario_hash(scenario) != dashboard.scenario_hash({**scenario, "noise": "0.1, 0.1"})
    assert dashboard.scenario_hash(scenario) == dashboard.scenario_hash(dict(reversed(list(scenario.items()))))


@pytest.mark.parametrize("name", plants.names())
def test_default_steps_are_whole_samples_inside_the_set_point_range(name):
    cls = plants.get(name)
    steps = dashboard.default_steps(cls)
    lo, hi = cls.setpoint_range
    assert [t for t, _ in steps] == [0.0, 20 * cls.ts, 60 * cls.ts]
    assert all(lo <= v <= hi for _, v in steps)
    from ctxctrl.references import step_reference

    assert step_reference(steps, 100, plant=cls).shape == (100,)


def test_metrics_help_speaks_the_class_units():
    assert "[mol/L]" in dashboard.metrics_help("cstr") and "Tc 295-302 K" in dashboard.metrics_help("cstr")
    assert "[%]" in dashboard.metrics_help("evaporator")


def test_committed_evaluation_and_held_out_figure(tmp_path):
    folder = tmp_path / "evaporator"
    folder.mkdir()
    (folder / "index.json").write_text(
        json.dumps(
            {
                "args": {"seed": 0},
                "sections": {"noise-free": {"markdown": "| controller |\n|---|\n| PID |"}, "bad": [1]},
            }
        )
    )
    pd.DataFrame(
        {"controller": ["contextual", "PID"], "episodes": [100, 100], "M-RMSE median [%]": [0.16, 0.2]}
    ).to_csv(folder / "noise_free_summary.csv", index=False)
    found = dashboard.committed_evaluation("evaporator", root=tmp_path)
    assert list(found.sections) == ["noise-free"] and found.args == {"seed": 0}
    assert (
        dashboard.held_out_figure("evaporator", root=tmp_path)
        == "0.16 % median M-RMSE on 100 held-out plants, noise-free"
    )
    assert dashboard.committed_evaluation("cstr", root=tmp_path) is None
    assert dashboard.held_out_figure("cstr", root=tmp_path) is None


def test_the_checkpoint_caption_names_its_validation_set_date_and_held_out_figure(tmp_path):
    meta = {"stage": 4, "iter": 50, "val_m_rmse": 0.30413, "plant": "evaporator"}
    (tmp_path / "log.jsonl").write_text(
        json.dumps({"event": "start", "time": 1797287140.0, "config": {"val_size": 128}}) + "\nnot json\n"
    )
    record = dashboard.training_record(tmp_path / "controller.pt")
    assert record["val_size"] == 128 and record["date"].startswith("2026-12")
    caption = dashboard.checkpoint_caption(meta, record, "0.16 % median M-RMSE on 100 held-out plants")
    assert "validation M-RMSE 0.304 % on stage 4's validation set" in caption and "128 episodes" in caption
    assert "trained 2026-12" in caption and caption.endswith("held-out: 0.16 % median M-RMSE on 100 held-out plants")
    assert dashboard.checkpoint_caption({"stage": 2, "iter": 3, "validated": False}).endswith(
        "not validated (stopped before its first validation)"
    )
    assert "mol/L" in dashboard.checkpoint_caption({**meta, "plant": "cstr"})
    assert dashboard.training_record(tmp_path / "missing" / "controller.pt") == {}


def test_accepts():
    def f(a, *, plant=None):
        pass

    def g(a, **kw):
        pass

    assert dashboard.accepts(f, "plant") and dashboard.accepts(g, "plant") and not dashboard.accepts(f, "seed")
