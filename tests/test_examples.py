"""The example classes of docs/examples: classes the project does not ship, each written in one file as a user would
(docs/plants.md) and trained by ``ctxctrl train --plant FILE --budget 60min`` alone (issue #32's held-out check).

Each file loads through the user's path, its torch and CasADi steps agree, its nominal plant rests at its start, and
the controller committed beside it (``docs/examples/<stem>/controller.pt``) is that class's, loads without a
changed-class warning and closes a loop on held-out members without leaving the plant's range."""

import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

import ctxctrl
from ctxctrl import plants
from ctxctrl.sim.trajectory import metric_column

EXAMPLES = sorted((Path(__file__).resolve().parents[1] / "docs" / "examples").glob("*.py"))


@pytest.fixture(params=EXAMPLES, ids=lambda p: p.stem)
def example(request, monkeypatch):
    """The class of one example file, loaded as a user's file; forgotten afterwards, its file too (loading adds it to
    ``CTXCTRL_PLANTS``, which every later lookup would read again): no test leaves it behind."""
    monkeypatch.setenv(plants.ENV_FILES, "")  # (setenv, not delenv: the value the import adds is undone too)
    plant = plants.get(str(request.param))
    yield request.param, plant
    plants.unregister(plant.name)


def test_the_examples_are_there():
    assert {p.stem for p in EXAMPLES} >= {"coupled_tanks", "bioreactor"}


def test_its_torch_and_casadi_steps_agree(example, rng):
    _, plant = example
    n = 20
    theta = plant.sample_plants(n, seed=3).theta
    x = plant.x0 * (1 + rng.uniform(-0.05, 0.05, (n, plant.n_states)))
    u = rng.uniform(plant.input_low, plant.input_high, (n, plant.n_inputs))
    xt = plant.torch_step(torch.tensor(x), torch.tensor(u), torch.tensor(theta)).numpy()
    f = plant.casadi_step()
    xc = np.stack([np.array(f(x[i], u[i], theta[i])).ravel() for i in range(n)])
    assert np.abs(xc - x).max() > 0  # the step moved the state: a real comparison
    np.testing.assert_allclose(xt, xc, rtol=1e-6, atol=0)


def test_its_nominal_plant_rests_at_its_start(example):
    _, plant = example
    th = dict(zip(plant.constant_names, plant.nominal))
    dx = np.array(plant.derivatives(tuple(plant.x0), tuple(plant.u0), th), dtype=float)
    assert np.abs(dx / np.array([s.scale for s in plant.states])).max() < 1e-9


def test_its_committed_controller_is_its_own_and_closes_the_loop(example):
    path, plant = example
    checkpoint = path.with_suffix("") / "controller.pt"
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a class edited since its controller was trained warns: that must not be
        controller = ctxctrl.load_controller(checkpoint, plant=plant)
    assert controller.plant is plant
    members = plant.sample_plants(8, seed=11)
    refs = ctxctrl.random_step_references(8, plant=plant, seed=12)
    metrics = ctxctrl.closed_loop(controller, members, refs).metrics_frame()
    assert not metrics["diverged"].any()
    rmse = metrics[metric_column("M-RMSE", plant)]
    assert np.isfinite(rmse).all() and (rmse < 0.5 * np.diff(plant.setpoint_range)[0]).all()
