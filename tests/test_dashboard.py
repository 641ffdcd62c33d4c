"""ctxctrl.apps.dashboard: what the pages show beside the experiments, tested without Streamlit."""

import io
import json

import numpy as np
import pandas as pd
import pytest

from ctxctrl import plants
from ctxctrl.apps.dashboard.checkpoints import checkpoint_caption, training_record
from ctxctrl.apps.dashboard.display import saturation_frame, saturation_message
from ctxctrl.apps.dashboard.downloads import csv_with_scenario, scenario_hash
from ctxctrl.apps.dashboard.limits import BENCHMARK_LIMITS, default_steps, robustness_levels
from ctxctrl.apps.dashboard.results import committed_evaluation, floor_frame, held_out_figure
from ctxctrl.apps.dashboard.scenario import (
    scenario_from_json,
    scenario_from_params,
    scenario_to_json,
    scenario_to_params,
    ScenarioReading,
)
from ctxctrl.apps.dashboard.text import metrics_help, perturbation_text
from ctxctrl.sim.trajectory import Trajectory
from ctxctrl.plants.evaporator import EVAPORATOR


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
    frame = saturation_frame([trajectory("PID", sat), trajectory("NMPC", np.zeros((2, 10, 2), bool))])
    row = frame.iloc[0]
    assert (row["saturated samples"], row["episodes saturated"], row["most in one episode"]) == (5, 2, 4)
    assert (row["P100 saturated samples"], row["F200 saturated samples"]) == (4, 1)
    message = saturation_message([trajectory("PID", sat), trajectory("NMPC", np.zeros((2, 10, 2), bool))])
    assert "PID: 5 samples in 2 of 2 episodes (P100, F200; at most 4 in one)" in message and "NMPC" not in message
    assert saturation_message([trajectory("NMPC", np.zeros((1, 4, 2), bool))]) is None


def test_saturation_of_a_one_input_class():
    sat = np.ones((1, 3, 1), bool)
    frame = saturation_frame([trajectory("PID", sat, "cstr")])
    assert list(frame["Tc saturated samples"]) == [3]


def test_a_csv_carries_its_scenario_and_reads_back():
    frame = pd.DataFrame({"a": [1, 2]})
    scenario = {"plant class": "cstr", "noise": "off", "controllers": ["PID", "contextual"], "seed": 3}
    text = csv_with_scenario(frame, scenario)
    assert text.startswith("# plant class: cstr\n# noise: off\n# controllers: PID; contextual\n# seed: 3\n")
    assert f"# scenario hash: {scenario_hash(scenario)}" in text
    assert pd.read_csv(io.StringIO(text), comment="#").equals(frame)
    table = csv_with_scenario(frame, {"reference": ((0, 25.0), (20, 21.0)), "disturbances": "none"})
    assert table.startswith("# reference:\n#   0, 25.0\n#   20, 21.0\n# disturbances: none\n")  # a row a line
    assert pd.read_csv(io.StringIO(table), comment="#").equals(frame)
    assert scenario_hash(scenario) != scenario_hash({**scenario, "noise": "0.1, 0.1"})
    assert scenario_hash(scenario) == scenario_hash(dict(reversed(list(scenario.items()))))


@pytest.mark.parametrize("name", plants.names())
def test_default_steps_are_whole_samples_inside_the_set_point_range(name):
    cls = plants.get(name)
    steps = default_steps(cls)
    lo, hi = cls.setpoint_range
    assert [t for t, _ in steps] == [0.0, 20 * cls.ts, 60 * cls.ts]
    assert all(lo <= v <= hi for _, v in steps)
    from ctxctrl.sim.references import step_reference

    assert step_reference(steps, 100, plant=cls).shape == (100,)


def test_metrics_help_speaks_the_class_units():
    assert "[mol/L]" in metrics_help("cstr") and "Tc 295-302 K" in metrics_help("cstr")
    assert "[%]" in metrics_help("evaporator")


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
    found = committed_evaluation("evaporator", root=tmp_path)
    assert list(found.sections) == ["noise-free"] and found.args == {"seed": 0}
    assert held_out_figure("evaporator", root=tmp_path) == "0.16 % median M-RMSE on 100 held-out plants, noise-free"
    assert committed_evaluation("cstr", root=tmp_path) is None
    assert held_out_figure("cstr", root=tmp_path) is None


def test_the_checkpoint_caption_names_its_validation_set_date_and_held_out_figure(tmp_path):
    meta = {"stage": 4, "iter": 50, "val_m_rmse": 0.30413, "plant": "evaporator"}
    (tmp_path / "log.jsonl").write_text(
        json.dumps({"event": "start", "time": 1797287140.0, "config": {"val_size": 128}}) + "\nnot json\n"
    )
    record = training_record(tmp_path / "controller.pt")
    assert record["val_size"] == 128 and record["date"].startswith("2026-12")
    caption = checkpoint_caption(meta, record, "0.16 % median M-RMSE on 100 held-out plants")
    assert "validation M-RMSE 0.304 % on stage 4's validation set" in caption and "128 episodes" in caption
    assert "trained 2026-12" in caption and caption.endswith("held-out: 0.16 % median M-RMSE on 100 held-out plants")
    assert checkpoint_caption({"stage": 2, "iter": 3, "validated": False}).endswith(
        "not validated (stopped before its first validation)"
    )
    assert "mol/L" in checkpoint_caption({**meta, "plant": "cstr"})
    assert training_record(tmp_path / "missing" / "controller.pt") == {}


SCENARIO = {
    "plant": "evaporator",
    "seed": 3,
    "checkpoint": "checkpoints/evaporator/controller.pt",
    "length": 80.0,
    "steps": [[0.0, 25.0], [20.0, 21.5]],
    "disturbances": [[30.0, "F1", 0.2, "relative", 0.0]],
    "plants": "sampled",
    "level": 7.5,
    "n": 3,
    "pick": "all",
    "noise": True,
    "pvar": [0.2],
    "mvar": 0.1,
    "controllers": ["contextual", "pid"],
    "checkpoints": ["runs/a/controller.pt"],
    "horizon": 5,
    "ekf": False,
}


def test_a_scenario_survives_the_url_and_a_file():
    params = scenario_to_params(SCENARIO)
    assert all(isinstance(v, str) for v in params.values())
    assert params["steps"] == "0:25,20:21.5" and params["noise"] == "1" and params["controllers"] == "contextual,pid"
    assert scenario_from_params(params, EVAPORATOR) == ScenarioReading(SCENARIO)
    assert scenario_from_json(scenario_to_json(SCENARIO), EVAPORATOR) == ScenarioReading(SCENARIO)
    cstr = {"plant": "cstr", "pvar": [0.0, 0.5], "length": 150.0, "steps": [[0.0, 0.87]]}
    assert scenario_from_params(scenario_to_params(cstr), EVAPORATOR).values == cstr


def test_a_scenario_is_read_for_the_class_it_names_else_for_the_pages_and_a_page_names_its_class():
    cstr = plants.get("cstr")
    two = {"pvar": "0,0.5"}  # the CSTR has two states, the evaporator one
    assert scenario_from_params(two, cstr).values == {"pvar": [0.0, 0.5]}  # the page's class
    assert "needs 1 number" in scenario_from_params(two, EVAPORATOR).errors[0]
    named = scenario_from_params({"plant": "cstr", **two}, EVAPORATOR)  # the frame switches to it
    assert named == ScenarioReading({"plant": "cstr", "pvar": [0.0, 0.5]})
    text = scenario_to_json({"plant": "cstr", "pvar": [0.0, 0.5]})
    assert scenario_from_json(text, EVAPORATOR).values["plant"] == "cstr"
    for read in (scenario_from_params, scenario_from_json):  # a name is not the class
        with pytest.raises(TypeError, match=r"PlantClass object.*ctxctrl\.plants\.get"):
            read({} if read is scenario_from_params else text, "evaporator")
    with pytest.raises(TypeError, match="floor_frame takes the plant class"):
        floor_frame(None)


@pytest.mark.parametrize(
    "params, text",
    [
        ({"n": "500"}, "n (the number of plants): must be a whole number in [1, 32]; got '500'"),
        (
            {"steps": "0:25,20:150"},
            "steps (the step reference, rows of time [s] and level): the level of the 2nd row from the top "
            "(150 % at 20 s) is outside what X2 can take: each level must lie in [0, 100] %",
        ),
        (
            {"steps": "0:25,20"},
            "steps (the step reference, rows of time [s] and level): row 2 has 1 cells; each row needs 2",
        ),
        ({"length": "1"}, "length (the episode length [s]): must be a number in [2, 3600]; got '1'"),
        ({"length": "70.5"}, "must be a multiple of the sample time 1 s; got 70.5"),
        ({"noise": "maybe"}, "noise (noise on or off): must be on or off (1/0, true/false); got 'maybe'"),
        ({"controllers": "pid,lqr"}, "controllers (the controllers): each must be one of contextual, pid"),
        ({"plants": "many"}, "plants (the plants): must be one of nominal, sampled, previous; got 'many'"),
        ({"plant": "boiler"}, "plant (the plant class): must be one of cstr, evaporator; got 'boiler'"),
        ({"disturbances": "30:UA9:0.2:relative:0"}, "disturbances (the disturbances, rows of time"),
        ({"pvar": "1,2"}, "pvar (the process noise variances): needs 1 number; got '1,2'"),
        ({"plant": "cstr", "pvar": "1"}, "needs 2 numbers (one per state: Ca, T)"),
        ({"mvar": "-1"}, "mvar (the measurement noise variance): must be a number in [0, 10]; got '-1'"),
        ({"horizon": "x"}, "horizon (the NMPC horizon [samples]): must be a whole number in [1, 30]; got 'x'"),
        ({"bogus": "1"}, "unknown field bogus: allowed are plant, seed"),
    ],
)
def test_a_bad_scenario_field_names_itself_and_what_is_allowed_and_the_others_stay(params, text):
    reading = scenario_from_params({**params, "seed": "4", "ekf": "on"}, EVAPORATOR)
    assert len(reading.errors) == 1 and text in reading.errors[0], reading.errors
    assert reading.values["seed"] == 4 and reading.values["ekf"] is True  # the good fields are kept
    assert reading.errors[0].split(" ")[0] not in reading.values  # the bad field is not


def test_a_bad_scenario_file_is_one_clear_error():
    assert "not JSON" in scenario_from_json(b"{nope", EVAPORATOR).errors[0]
    assert (
        'must be a JSON object with "ctxctrl closed-loop scenario": 1'
        in scenario_from_json("[1]", EVAPORATOR).errors[0]
    )
    text = json.dumps({"ctxctrl closed-loop scenario": 1, "n": 0, "seed": 2})
    assert scenario_from_json(text, EVAPORATOR) == ScenarioReading(
        {"seed": 2}, ("n (the number of plants): must be a whole number in [1, 32]; got 0",)
    )


BENCHMARK = {
    "plant": "evaporator",
    "seed": 5,
    "checkpoint": "checkpoints/evaporator/controller.pt",
    "experiment": "robustness",
    "n": 150,
    "levels": [0, 5, 10],
    "controllers": ["contextual", "nmpc-oracle-10-ekf"],
    "checkpoints": ["runs/a/controller.pt"],
}


def test_a_benchmark_scenario_survives_the_url_and_a_file_with_the_closed_loops_code():
    params = scenario_to_params(BENCHMARK, "benchmark")
    assert params["levels"] == "0,5,10" and params["controllers"] == "contextual,nmpc-oracle-10-ekf"
    assert scenario_from_params(params, EVAPORATOR, "benchmark") == ScenarioReading(BENCHMARK)
    text = scenario_to_json(BENCHMARK, "benchmark")
    assert json.loads(text)["ctxctrl benchmark scenario"] == 1
    assert scenario_from_json(text, EVAPORATOR, "benchmark") == ScenarioReading(BENCHMARK)
    long = {"plant": "cstr", "experiment": "long-run", "long_length": 720 * 15.0, "disturbance_length": 900.0}
    assert scenario_from_params(scenario_to_params(long, "benchmark"), EVAPORATOR, "benchmark").values == long
    # a file of one page is refused by the other, saying where it belongs
    refused = scenario_from_json(text, EVAPORATOR).errors
    assert refused and "this is a Benchmark scenario: load it on that page" in refused[0]


@pytest.mark.parametrize(
    "params, text",
    [
        ({"n": "201"}, "n (the number of plants): must be a whole number in [1, 200]; got '201'"),
        ({"experiment": "paper-sd"}, "experiment (the experiment, an evaluate section): must be one of paper, "),
        ({"levels": "5,7"}, "levels (the robustness map's perturbation levels [± %]): each must be one of 0, 2.5, 5"),
        ({"long_length": "300"}, "long_length (the long run's length [s]): must be a number in [720, 3600]; got '300'"),
        ({"disturbance_length": "59"}, "must be a number in [60, 1200]; got '59'"),
        ({"controllers": "pid,lqr"}, "controllers (the controllers): each must be one of contextual, pid, pi-simc"),
        ({"horizon": "5"}, "unknown field horizon: allowed are plant, seed, checkpoint, experiment"),
    ],
)
def test_a_bad_benchmark_field_names_itself_and_the_others_stay(params, text):
    reading = scenario_from_params({**params, "seed": "4", "experiment": "paper", **params}, EVAPORATOR, "benchmark")
    assert len(reading.errors) == 1 and text in reading.errors[0], reading.errors
    assert reading.values["seed"] == 4


def test_the_benchmark_limits_are_what_the_library_enforces():
    """Issue 27 item 10: the Benchmark page allowed long runs of 240-719 samples that evaluate.long_run refuses."""
    from ctxctrl.evaluation import evaluate

    low, high = BENCHMARK_LIMITS["long_samples"]
    evaluate.long_run_references(1, length=low, plant=EVAPORATOR)
    with pytest.raises(ValueError, match="drift_start_s"):
        evaluate.long_run_references(1, length=low - 1, plant=EVAPORATOR)
    low, high = BENCHMARK_LIMITS["disturbance_samples"]
    with pytest.raises(ValueError, match="length"):
        evaluate.disturbance_rejection(["pid"], n_plants=1, length=low - 1, plant=EVAPORATOR)
    assert robustness_levels("evaporator")[:4] == [0, 2.5, 5, 10]


def test_the_perturbation_text_comes_from_the_class():
    """Issue 35: the CSTR Overview said "± 5 %" (its k0's level) where the class is ± 2 %."""
    assert perturbation_text("cstr") == "± 2 % (k0 ± 5 %, EA_over_R and Ti ± 0.2 %)"
    assert perturbation_text("evaporator") == "± 5 %"


def test_comparison_charts_draw_the_actuator_range_and_mark_saturated_samples():
    """Issue 35: each input panel shows its bounds; the samples where an input was clipped are marked."""
    from ctxctrl.sim.trajectory import comparison_figure

    sat = np.zeros((1, 10, 2), bool)
    sat[0, 3:5, 1] = True
    fig = comparison_figure([trajectory("PID", sat)])
    marks = [d for d in fig.data if d.name == "saturated"]
    assert len(marks) == 1 and list(marks[0].x) == [3.0, 4.0] and marks[0].yaxis == "y3"  # the second input's panel
    cls = plants.get("evaporator")
    bounds = sorted((shape.y0, shape.yref) for shape in fig.layout.shapes if shape.type == "line")  # not the SP band
    assert bounds == sorted((b, f"y{2 + j}") for j, s in enumerate(cls.inputs) for b in (s.low, s.high))
    assert not [d for d in comparison_figure([trajectory("PID", sat & False)]).data if d.name == "saturated"]


def test_the_floor_frame_puts_each_controllers_score_beside_the_oracles(tmp_path):
    """Issue 35 item 3: the Overview's numbers: the excess over the oracle's M-RMSE (about the feed-through floor)
    and the share of the PID-to-oracle gap closed, from the committed summary; None where nothing is committed."""
    folder = tmp_path / "cstr"
    folder.mkdir()
    (folder / "noise_free_summary.csv").write_text(
        "# made by a test\ncontroller,episodes,M-RMSE median [mol/L]\n"
        "contextual,4,0.003\nNMPC oracle N=5,4,0.0021\nNMPC oracle N=10,4,0.002\nPID,4,0.004\nNMPC id N=5,4,0.005\n"
    )
    frame = floor_frame(plants.get("cstr"), "noise-free", root=tmp_path).set_index("controller")
    assert list(frame.columns) == [
        "M-RMSE median [mol/L]",
        "the oracle's [mol/L]",
        "above the oracle's [mol/L]",
        "PID-to-oracle gap closed [%]",
    ]
    assert (frame["the oracle's [mol/L]"] == 0.002).all()
    assert frame.loc["contextual", "above the oracle's [mol/L]"] == pytest.approx(0.001)
    assert frame.loc["contextual", "PID-to-oracle gap closed [%]"] == pytest.approx(50.0)
    assert frame.loc["NMPC id N=5", "PID-to-oracle gap closed [%]"] == pytest.approx(-50.0)  # worse than the PID
    assert np.isnan(frame.loc["PID", "PID-to-oracle gap closed [%]"])
    assert floor_frame(plants.get("cstr"), "paper", root=tmp_path) is None


def test_the_output_panels_shade_the_class_set_point_range():
    """Issue 35 item 3: the comparison chart and the reference preview shade the class's set-points."""
    import ctxctrl
    from ctxctrl.sim.references import preview_figure

    cls = plants.get("evaporator")
    r = ctxctrl.step_reference([(0, 25.0), (10, 22.0)], length=30, plant=cls)
    traj = ctxctrl.closed_loop(ctxctrl.PID.nominal_tuned(plant=cls), ctxctrl.sample_plants(1, seed=0, plant=cls), r)
    for fig in (ctxctrl.comparison_figure([traj]), preview_figure(r, plant=cls)):
        rects = [s for s in fig.layout.shapes if s.type == "rect"]
        assert [(s.y0, s.y1, s.yref) for s in rects] == [(*cls.setpoint_range, "y")]
