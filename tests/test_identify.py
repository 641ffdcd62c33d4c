import numpy as np
import pytest

from ctxctrl import Noise, nominal_plant, plants, sample_plants
from ctxctrl.controllers.identify import PUBLISHED_FRESH_RMSE, _loss_grad, excitation_inputs, identify
from ctxctrl.plants.evaporator import EVAPORATOR

NOMINAL = EVAPORATOR.nominal


def test_excitation_is_seeded_random_steps_in_range():
    u = excitation_inputs(2, 200, seed=0, plant=EVAPORATOR)
    assert u.shape == (2, 200, 2) and u.min() >= 150 and u.max() <= 250
    np.testing.assert_array_equal(u, excitation_inputs(2, 200, seed=0, plant=EVAPORATOR))
    changes = np.flatnonzero(np.diff(u[0, :, 0]) != 0)
    assert np.diff(changes).max() <= 10


def test_recovers_the_nominal_constants_from_noise_free_data():
    res = identify(nominal_plant(2, plant=EVAPORATOR), n_samples=200, max_steps=20, noise=Noise(), seed=0)
    np.testing.assert_allclose(res.identified.theta, np.tile(NOMINAL, (2, 1)), rtol=1e-9)
    assert res.steps.tolist() == [0, 0]  # output MSE already below 1e-4 at the start: stops at once
    assert res.fresh_rmse.max() < 1e-6


def test_fit_reduces_the_output_error_of_a_perturbed_plant():
    res = identify(sample_plants(2, seed=4, plant=EVAPORATOR), n_samples=200, max_steps=30, noise=Noise(), seed=0)
    assert np.all(res.loss_history[-1] < 0.5 * res.loss_history[0])
    assert np.all(res.fresh_rmse_noise_free < res.nominal_fresh_rmse)
    frame = res.to_frame()
    assert len(frame) == 2 and "fresh RMSE [%]" in frame
    assert res.parameter_frame().shape[0] == 19
    fig = res.figure()  # the fresh record, observed vs predicted: mean lines over ± std bands of the plants
    assert [tr.name for tr in fig.data] == [
        "observed y ± std",
        "observed y mean",
        "predicted ŷ ± std",
        "predicted ŷ mean",
    ]
    for band, mean, data in ((fig.data[0], fig.data[1], res.fresh_y), (fig.data[2], fig.data[3], res.fresh_y_hat)):
        np.testing.assert_array_equal(mean.x, res.fresh_time_s)
        np.testing.assert_allclose(mean.y, data.mean(0))
        upper = np.asarray(band.y)[: len(res.fresh_time_s)]
        np.testing.assert_allclose(upper, data.mean(0) + data.std(0))
    assert (
        f"pooled RMSE {res.pooled_fresh_rmse:.4g} %" in fig.layout.title.text
        and "(paper 0.7479)" in fig.layout.title.text
    )
    assert fig.layout.yaxis.title.text == "X2 [%]" and fig.layout.xaxis.title.text == "time [s]"
    assert res.summary()["paper fresh RMSE [%]"] == EVAPORATOR.published[PUBLISHED_FRESH_RMSE] == 0.7479


def test_torch_and_casadi_gradients_agree():
    plants = sample_plants(2, seed=2, plant=EVAPORATOR)
    u = excitation_inputs(2, 30, seed=1, plant=EVAPORATOR)
    from ctxctrl import open_loop

    y = open_loop(plants, u).y
    x0 = np.tile([25.0, 49.743], (2, 1))
    theta = np.tile(NOMINAL, (2, 1))
    lc, gc = _loss_grad(EVAPORATOR, "casadi", x0, u, y, theta)
    lt, gt = _loss_grad(EVAPORATOR, "torch", x0, u, y, theta)
    np.testing.assert_allclose(lc, lt, rtol=1e-8)
    np.testing.assert_allclose(gc, gt, rtol=1e-6, atol=1e-10)


@pytest.mark.parametrize(
    "kwargs, word",
    [
        ({"n_samples": 1}, "n_samples"),
        ({"max_steps": -1}, "max_steps"),
        ({"learning_rate": 0.0}, "learning_rate"),
        ({"backend": "jax"}, "backend"),
        ({"tolerance": -1.0}, "tolerance"),
    ],
)
def test_bad_arguments_raise_value_error(kwargs, word):
    with pytest.raises(ValueError, match=word):
        identify(nominal_plant(plant=EVAPORATOR), **kwargs)


def test_excitation_follows_the_class_and_refuses_ranges_outside_the_inputs():
    cstr = plants.get("cstr")
    u = excitation_inputs(3, 50, seed=0, plant=cstr)
    ((lo, hi),) = cstr.excitation
    assert u.shape == (3, 50, 1) and u.min() >= lo and u.max() <= hi
    with pytest.raises(ValueError, match=r"input_range of Tc must be \(low, high\) inside \[295, 302\] K"):
        excitation_inputs(1, 10, input_range=(290.0, 300.0), plant=cstr)


def test_cstr_identification_improves_on_the_nominal_model_and_has_no_paper_figure():
    res = identify(sample_plants(2, seed=3, plant="cstr"), n_samples=60, max_steps=10, noise=Noise(), seed=0)
    assert res.identified.plant is plants.get("cstr") and res.identified.theta.shape == (2, 10)
    assert np.all(res.fresh_rmse_noise_free < res.nominal_fresh_rmse)
    summary = res.summary()
    assert "fresh RMSE pooled [mol/L]" in summary and not any(k.startswith("paper") for k in summary)
    assert "paper" not in res.figure().layout.title.text
