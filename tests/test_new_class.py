"""A new class is one file: a two-tank plant defined here, registered from here, and run through sampling,
the closed loop with a PID and with a contextual controller, the oracle NMPC, two training iterations, a short
evaluation and every dashboard page (AppTest), touching no file of ctxctrl.

The class is built at import (building registers nothing); the ``tanks`` fixture registers it for this
module and removes it again afterwards, so other test files never see it. A test of another layer with the
class takes ``tanks`` and ``NAME`` like the tests below.
"""

import json

import numpy as np
import pytest
import torch

from conftest import TINY_MODEL

from ctxctrl import PID, closed_loop, plants
from ctxctrl.controllers.contextual import ContextualController, load_controller
from ctxctrl.controllers.nmpc import NMPC
from ctxctrl.model.transformer import ContextualControllerModel, ControllerConfig
from ctxctrl.plants import Constant, ControllerDefaults, Noise, PlantClass, Signal
from ctxctrl.plants.reference_model import ReferenceModel
from ctxctrl.sim.references import random_step_references, step_reference
from ctxctrl.training.config import TrainConfig
from ctxctrl.training.run_folder import read_log
from ctxctrl.training.train import Trainer

NAME = "twotank_test"


def derivatives(x, u, th):
    """Two tanks in cascade, Torricelli outflows: ``A dh/dt = inflow - a sqrt(h)`` (plain arithmetic)."""
    h1, h2 = x
    (q,) = u
    out1 = th["a1"] * h1**0.5
    return (q - out1) / th["A1"], (out1 - th["a2"] * h2**0.5) / th["A2"]


TWO_TANKS = PlantClass(
    NAME,
    "two tanks in cascade (a test's own class)",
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
    derivatives=derivatives,  # no closed-form rest point: Newton's method finds u0 and the rest points
    ts=1.0,
    x0=(0.64, 1.0),  # at rest with q = 0.4: h1 = (q / a1)^2, h2 = (q / a2)^2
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


@pytest.fixture(scope="module")
def tanks():
    """The class, registered by name for the tests of this module only."""
    assert NAME not in plants.names()
    plants.register(TWO_TANKS, replace=True)
    yield plants.get(NAME)
    plants.unregister(NAME)  # a test must not leave its class behind


def test_the_class_is_registered_by_name_and_rests_where_it_says(tanks):
    assert tanks is TWO_TANKS and NAME in plants.names()
    np.testing.assert_allclose(tanks.u0, [0.4], rtol=1e-9)  # found by Newton from the equations alone
    x, u = tanks.operating_point(tanks.nominal_plant(), 1.2)
    np.testing.assert_allclose(u[0], [0.4 * 1.2**0.5], rtol=1e-9)
    np.testing.assert_allclose(x[0], [(0.4 * 1.2**0.5 / 0.5) ** 2, 1.2], rtol=1e-9)
    f = tanks.casadi_step()
    x1 = tanks.torch_step(
        torch.tensor([[0.7, 0.9]], dtype=torch.float64),
        torch.tensor([[0.3]], dtype=torch.float64),
        tanks.nominal_plant().torch(),
    )
    np.testing.assert_allclose(np.array(f([0.7, 0.9], [0.3], tanks.nominal)).ravel(), x1[0].numpy(), rtol=1e-9)


def test_sampling(tanks):
    members = plants.sample_plants(50, seed=1, plant=NAME)
    assert members.plant is tanks and members.theta.shape == (50, 4)
    np.testing.assert_array_equal(members.theta, plants.sample_plants(50, seed=1, plant=NAME).theta)
    dev = np.abs(members.relative_deviation())
    assert dev.max() <= 0.1 + 1e-12 and dev.max() > 0.08
    ic = plants.sample_initial_conditions(10, seed=2, plant=NAME)
    assert np.all((ic.x0[:, 1] >= 0.8) & (ic.x0[:, 1] <= 1.2)) and ic.plant is tanks
    r = random_step_references(5, length=60, seed=3, plant=NAME)
    assert r.shape == (5, 60) and r.min() >= 0.8 and r.max() <= 1.2


def test_closed_loop_with_the_class_pid(tanks):
    r = step_reference([(0, 1.0), (10, 1.15)], length=150, plant=NAME)
    t = closed_loop(PID(plant=NAME), plants.sample_plants(3, seed=4, plant=NAME), r)
    assert t.u.shape == (3, 150, 1) and not t.diverged.any()
    assert np.abs(t.y_true[:, -10:] - 1.15).max() < 1e-3  # the integral removes the offset
    frame = t.to_frame()
    assert {"h1 [m]", "h2 [m]", "q [m3/s]"} <= set(frame)


def test_closed_loop_with_an_untrained_contextual_controller_is_the_class_pi(tanks):
    torch.manual_seed(0)
    ctrl = ContextualController(ContextualControllerModel(ControllerConfig(plant=NAME, **TINY_MODEL)))
    assert ctrl.plant is tanks
    members = plants.sample_plants(2, seed=5, plant=NAME)
    r = random_step_references(2, length=40, seed=6, plant=NAME)
    t = closed_loop(ctrl, members, r)
    d = tanks.controller
    pi = PID(
        kp=d.kp_init[0] * d.u_scale[0] / d.e_scale,
        ki=d.ki_init[0] * d.u_scale[0] / d.e_scale / tanks.ts,
        kd=0.0,
        plant=NAME,
    )
    ref = closed_loop(pi, members, r)
    assert not t.saturated.any() and np.ptp(t.u) > 0.01
    np.testing.assert_allclose(t.u, ref.u, rtol=1e-5, atol=1e-6)


def test_oracle_nmpc_n3_on_two_plants(tanks):
    members = plants.sample_plants(2, seed=7, plant=NAME)
    x0 = tanks.operating_point(members, 1.0)[0]
    u0 = members.steady_state_input(1.0)
    initial = plants.InitialConditions(x0, u0, tanks)
    t = closed_loop(NMPC(3, plant=NAME), members, np.full(10, 1.1), initial=initial)
    assert t.name == "NMPC oracle N=3" and t.u.shape == (2, 10, 1)
    assert t.episode_info["infeasible solves"].tolist() == [0, 0]
    assert np.all(t.u >= 0.0) and np.all(t.u <= 1.0)
    assert np.all(np.abs(t.y_true[:, -1] - 1.1) < np.abs(t.y_true[:, 0] - 1.1))  # on its way to the set-point


def test_two_training_iterations(tanks, tmp_path, tiny_training):
    cfg = TrainConfig.from_dict(dict(plant=NAME, **tiny_training))
    state = Trainer(cfg, tmp_path, progress=False).train()
    assert state.done
    iters = [e for e in read_log(tmp_path / "log.jsonl") if e["event"] == "iter"]
    assert len(iters) == 2 and all(np.isfinite(e["loss"]) for e in iters)
    ctrl = load_controller(tmp_path / "controller.pt", plant=NAME)
    assert ctrl.plant is tanks and ctrl.model.config.n_inputs == 1
    t = closed_loop(ctrl, plants.sample_plants(2, seed=8, plant=NAME), np.full(20, 1.1))
    assert np.all(np.isfinite(t.u)) and not t.diverged.any()
    with pytest.raises(ValueError, match=NAME):
        load_controller(tmp_path / "controller.pt", plant="evaporator")


def test_a_short_evaluation_runs_on_the_class(tanks):
    from ctxctrl.evaluation import evaluate

    res = evaluate.noise_free_comparison(["pid", "nmpc-oracle-3"], plant=tanks, n_plants=2, length=20, workers=1)
    frame = res.summary_frame()
    assert list(frame["controller"]) == ["PID", "NMPC oracle N=3"]
    assert "M-RMSE median [m]" in frame.columns and np.all(np.isfinite(frame["M-RMSE median [m]"]))
    sweep = evaluate.noise_sweep(["pid"], plant=tanks, levels=(0.0, 1.0), n_plants=2, length=20, workers=1)
    assert sweep.summary_frame("median").shape == (2, 2)


def test_the_dashboard_pages_render_with_the_class(tanks, tmp_path, monkeypatch):
    from pathlib import Path

    from streamlit.testing.v1 import AppTest

    root = Path(__file__).resolve().parents[1]
    monkeypatch.setenv("CTXCTRL_RUNS", str(tmp_path / "runs"))
    monkeypatch.chdir(root)
    at = AppTest.from_file(str(root / "app.py"), default_timeout=120).run()
    assert NAME in at.selectbox(key="sidebar_plant").options or any(
        tanks.title in o for o in at.selectbox(key="sidebar_plant").options
    )
    at.selectbox(key="sidebar_plant").set_value(NAME).run()
    for page in ("overview", "plants", "closed_loop", "benchmark", "training", "live"):
        at.switch_page(f"pages/views/{page}.py").run()
        assert not at.exception, (page, [e.value for e in at.exception])
    at.switch_page("pages/views/closed_loop.py").run()
    labels = [n.label for n in at.number_input]
    assert any("[m²]" in label for label in labels), labels  # the noise variances in the class's units
    assert json.loads(at.get("plotly_chart")[0].proto.spec)["layout"]["yaxis"]["title"]["text"] == "h2 [m]"
