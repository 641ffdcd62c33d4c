import numpy as np
import pytest

from ctxctrl import Noise, nominal_plant, sample_plants
from ctxctrl.identify import _loss_grad, excitation_inputs, identify
from ctxctrl.plant import NOMINAL


def test_excitation_is_seeded_random_steps_in_range():
    u = excitation_inputs(2, 200, seed=0)
    assert u.shape == (2, 200, 2) and u.min() >= 150 and u.max() <= 250
    np.testing.assert_array_equal(u, excitation_inputs(2, 200, seed=0))
    changes = np.flatnonzero(np.diff(u[0, :, 0]) != 0)
    assert np.diff(changes).max() <= 10


def test_recovers_the_nominal_constants_from_noise_free_data():
    res = identify(nominal_plant(2), n_samples=200, max_steps=20, noise=Noise(), seed=0)
    np.testing.assert_allclose(res.identified.theta, np.tile(NOMINAL, (2, 1)), rtol=1e-9)
    assert res.steps.tolist() == [0, 0]  # output MSE already below 1e-4 at the start: stops at once
    assert res.fresh_rmse.max() < 1e-6


def test_fit_reduces_the_output_error_of_a_perturbed_plant():
    res = identify(sample_plants(2, seed=4), n_samples=200, max_steps=30, noise=Noise(), seed=0)
    assert np.all(res.loss_history[-1] < 0.5 * res.loss_history[0])
    assert np.all(res.fresh_rmse_noise_free < res.nominal_fresh_rmse)
    frame = res.to_frame()
    assert len(frame) == 2 and "fresh RMSE [%]" in frame
    assert res.parameter_frame().shape[0] == 19
    assert res.figure() is not None


def test_torch_and_casadi_gradients_agree():
    plants = sample_plants(2, seed=2)
    u = excitation_inputs(2, 30, seed=1)
    from ctxctrl import open_loop

    y = open_loop(plants, u).y
    x0 = np.tile([25.0, 49.743], (2, 1))
    theta = np.tile(NOMINAL, (2, 1))
    lc, gc = _loss_grad("casadi", x0, u, y, theta)
    lt, gt = _loss_grad("torch", x0, u, y, theta)
    np.testing.assert_allclose(lc, lt, rtol=1e-8)
    np.testing.assert_allclose(gc, gt, rtol=1e-6, atol=1e-10)


@pytest.mark.parametrize("kwargs, word", [
    ({"n_samples": 1}, "n_samples"), ({"max_steps": -1}, "max_steps"), ({"learning_rate": 0.0}, "learning_rate"),
    ({"backend": "jax"}, "backend"), ({"tolerance": -1.0}, "tolerance"),
])
def test_bad_arguments_raise_value_error(kwargs, word):
    with pytest.raises(ValueError, match=word):
        identify(nominal_plant(), **kwargs)
