import casadi as ca
import numpy as np
import pytest
import torch

from ctxctrl import plant
from ctxctrl.plant import (NOMINAL, PARAMETER_NAMES, casadi_step, nominal_plant, paper_initial_conditions,
                           sample_initial_conditions, sample_plants, torch_step)


def test_table_has_19_named_constants_with_units():
    assert len(plant.PARAMETERS) == 19
    assert len(set(PARAMETER_NAMES)) == 19
    assert all(p.unit and p.meaning for p in plant.PARAMETERS)
    assert dict(zip(PARAMETER_NAMES, NOMINAL))["gamma"] == 90.0


def test_nominal_steady_state_of_the_paper():
    th = dict(zip(PARAMETER_NAMES, NOMINAL))
    dx2, dp2 = plant.derivatives(25.0, 49.743, 191.713, 215.888, th)
    assert abs(dx2) < 2e-5 and abs(dp2) < 2e-5
    u = nominal_plant().steady_state_input(25.0, 49.743)[0]
    np.testing.assert_allclose(u, [191.713, 215.888], atol=1e-2)


def test_gamma_55_would_not_be_a_steady_state():
    th = dict(zip(PARAMETER_NAMES, NOMINAL), gamma=55.0)
    dx2, dp2 = plant.derivatives(25.0, 49.743, 191.713, 215.888, th)
    assert max(abs(dx2), abs(dp2)) > 1e-2


@pytest.mark.parametrize("substeps", [1, 3])
def test_torch_and_casadi_steps_agree(rng, substeps):
    n = 50
    theta = sample_plants(n, 0.2, seed=3).theta
    x = np.stack([rng.uniform(10, 40, n), rng.uniform(30, 80, n)], 1)
    u = rng.uniform(0, 400, (n, 2))
    xt = torch_step(torch.tensor(x), torch.tensor(u), torch.tensor(theta), substeps=substeps).numpy()
    f = casadi_step(substeps=substeps)
    xc = np.stack([np.array(f(x[i], u[i], theta[i])).ravel() for i in range(n)])
    np.testing.assert_allclose(xt, xc, rtol=1e-6, atol=0)


def test_torch_step_float32_and_gradient():
    theta = torch.tensor(sample_plants(4, seed=0).theta, dtype=torch.float32)
    x = torch.tensor([[25.0, 49.743]] * 4)
    u = torch.tensor([[191.7, 215.9]] * 4, requires_grad=True)
    x1 = torch_step(x, u, theta)
    assert x1.dtype == torch.float32
    x1[:, 0].sum().backward()
    assert torch.all(u.grad[:, 0] > 0)  # more steam raises the composition


def test_zero_cooling_flow_is_finite():
    x1 = torch_step(torch.tensor([[25.0, 49.743]]), torch.tensor([[191.7, 0.0]]), nominal_plant().torch())
    assert torch.isfinite(x1).all()


def test_sampler_is_seeded_bounded_and_optionally_partial():
    a, b = sample_plants(100, 0.05, seed=7), sample_plants(100, 0.05, seed=7)
    np.testing.assert_array_equal(a.theta, b.theta)
    dev = a.relative_deviation()
    assert np.abs(dev).max() <= 0.05 + 1e-12 and np.abs(dev).max() > 0.04
    np.testing.assert_allclose(sample_plants(3, 0.0, seed=1).theta, nominal_plant(3).theta)
    only = sample_plants(20, 0.1, seed=2, only=["UA2", "h"])
    moved = np.abs(only.relative_deviation()) > 0
    assert set(np.array(PARAMETER_NAMES)[moved.any(0)]) == {"UA2", "h"}


@pytest.mark.parametrize("kwargs, match", [
    (dict(n=0), "n"), (dict(n=2.5), "n"), (dict(n=3, perturbation=-0.1), "perturbation"),
    (dict(n=3, perturbation=0.9), "perturbation"), (dict(n=3, perturbation=float("nan")), "perturbation"),
    (dict(n=3, only=["nope"]), "unknown constants"),
])
def test_sampler_rejects_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        sample_plants(**kwargs)


def test_plant_batch_rejects_bad_theta():
    with pytest.raises(ValueError, match="shape"):
        plant.PlantBatch(np.ones((2, 5)))
    with pytest.raises(ValueError, match="finite"):
        plant.PlantBatch(np.full((1, 19), np.nan))


def test_initial_conditions_paper_and_sampled_are_consistent():
    ic = paper_initial_conditions(3)
    np.testing.assert_allclose(ic.x0, [[25.0, 49.743]] * 3)
    s = sample_initial_conditions(30, seed=4)
    assert np.array_equal(s.x0, sample_initial_conditions(30, seed=4).x0)
    th = dict(zip(PARAMETER_NAMES, NOMINAL))
    dx2, dp2 = plant.derivatives(s.x0[:, 0], s.x0[:, 1], s.u_prev[:, 0], s.u_prev[:, 1], th)
    assert np.abs(dx2).max() < 1e-9 and np.abs(dp2).max() < 1e-9
    assert (s.x0[:, 0] >= 20).all() and (s.x0[:, 0] <= 25).all()


def test_casadi_function_is_named_and_symbolic():
    f = casadi_step()
    assert f.name() == "evaporator_step" and f.n_in() == 3
    out = f(ca.MX.sym("x", 2), ca.MX.sym("u", 2), ca.DM(NOMINAL))
    assert out.shape == (2, 1)


def test_saturate_after_a_deployed_step_still_trains():
    """The bounds saturate caches are normal tensors even when first built in inference mode."""
    import torch

    from ctxctrl.plant import _input_range, saturate

    _input_range.cache_clear()
    with torch.inference_mode():
        saturate(torch.zeros(1, 2))
    u = torch.full((1, 2), 500.0, requires_grad=True)
    (saturate(u * 0.5) - 1.0).sum().backward()  # inside the range: gradient 0.5
    assert u.grad.tolist() == [[0.5, 0.5]]
