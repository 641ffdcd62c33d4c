import numpy as np
import pytest

from ctxctrl import PlantBatch, closed_loop, nominal_plant, plants, sample_plants, step_reference
from ctxctrl.controllers import nmpc as nmpc_module
from ctxctrl.controllers.nmpc import NMPC, identified_nmpc, oracle_nmpc
from ctxctrl.plants.evaporator import EVAPORATOR

PAPER_NOISE = EVAPORATOR.noise  # the paper's test noise
REFERENCE_MODEL = EVAPORATOR.reference_model  # the paper's M


def test_oracle_holds_a_constant_set_point_on_the_nominal_plant():
    t = closed_loop(oracle_nmpc(5, plant=EVAPORATOR), nominal_plant(plant=EVAPORATOR), np.full(30, 25.0))
    assert np.abs(t.y_true - 25.0).max() < 1e-3
    assert t.episode_info["infeasible solves"].tolist() == [0]
    assert t.name == "NMPC oracle N=5"


@pytest.mark.parametrize("horizon", [5, 10])
def test_tracks_a_step(horizon):
    r = step_reference([(0, 25.0), (10, 22.0)], length=40, plant=EVAPORATOR)
    t = closed_loop(NMPC(horizon, plant=EVAPORATOR), sample_plants(2, seed=3, plant=EVAPORATOR), r)
    assert np.abs(t.y_true[:, -5:] - 22.0).max() < 0.01
    assert np.all(t.m_rmse < 0.3)  # the feed-through floor of M is about 0.29 * 3 / sqrt(40)
    assert np.all(t.u >= 0) and np.all(t.u <= 400)


def test_identified_variant_uses_given_constants_and_ekf_runs_on_noise():
    plants = sample_plants(2, seed=1, plant=EVAPORATOR)
    ctrl = identified_nmpc(5, nominal_plant(plant=EVAPORATOR), state_estimate="ekf")
    t = closed_loop(ctrl, plants, np.full(25, 23.0), noise=PAPER_NOISE, seed=0)
    assert ctrl.name == "NMPC id N=5 EKF" and not t.diverged.any()
    assert np.all(np.abs(t.y_true[:, -5:] - 23.0) < 1.5)


def test_forced_solver_failure_is_recorded_and_survived():
    t = closed_loop(NMPC(5, max_iter=0, plant=EVAPORATOR), nominal_plant(2, plant=EVAPORATOR), np.full(10, 24.0))
    assert t.episode_info["infeasible solves"].tolist() == [10, 10]
    assert np.all(np.isfinite(t.u)) and not t.diverged.any()


def test_failure_falls_back_to_the_shifted_previous_plan(monkeypatch):
    ctrl = NMPC(5, plant=EVAPORATOR)
    ctrl.reset(1, plants=nominal_plant(plant=EVAPORATOR))
    x = np.array([[25.0, 49.743]])
    ctrl.step([23.0], [25.0], x=x)
    plan = ctrl.plan[0].copy()
    real = ctrl.solver

    class Failing:
        def __call__(self, **kw):
            return real(**kw)

        def stats(self):
            return {"success": False, "return_status": "Infeasible_Problem_Detected"}

    monkeypatch.setattr(ctrl, "solver", Failing())
    u = ctrl.step([23.0], [25.0], x=x)
    np.testing.assert_allclose(u[0], plan[1])
    assert ctrl.episode_info()["infeasible solves"].tolist() == [1]


def test_solver_is_built_once_per_horizon():
    tol = 1.2345e-6  # options no other test uses, so the first NMPC below must build its own solver
    before = nmpc_module.build_solver.cache_info()
    first, second = NMPC(3, tol=tol, plant=EVAPORATOR), NMPC(3, tol=tol, plant=EVAPORATOR)
    after = nmpc_module.build_solver.cache_info()
    assert first.solver is second.solver
    assert (after.misses - before.misses, after.hits - before.hits) == (1, 1)  # built once, then reused
    assert NMPC(4, tol=tol, plant=EVAPORATOR).solver is not first.solver  # another horizon is another problem


def test_preview_of_the_future_reference_helps_at_steps():
    r = step_reference([(0, 25.0), (15, 21.0)], length=40, plant=EVAPORATOR)
    plain = closed_loop(NMPC(5, plant=EVAPORATOR), nominal_plant(plant=EVAPORATOR), r).m_rmse[0]
    preview = closed_loop(NMPC(5, preview=r, plant=EVAPORATOR), nominal_plant(plant=EVAPORATOR), r).m_rmse[0]
    assert preview < plain


def test_reference_prediction_matches_the_reference_model():
    r = np.array([25.0, 22.0, 22.0, 22.0, 22.0])
    state = REFERENCE_MODEL.state_per_output * 25.0
    yd = REFERENCE_MODEL.simulate(r[None], [25.0])[0]
    np.testing.assert_allclose(REFERENCE_MODEL.predict(state, r), yd[1:])


@pytest.mark.parametrize(
    "kwargs, word",
    [
        ({"horizon": 0}, "horizon"),
        ({"horizon": -3}, "horizon"),
        ({"horizon": 2.5}, "horizon"),
        ({"constants": "truth"}, "constants"),
        ({"state_estimate": "kalman"}, "state_estimate"),
        ({"move_penalty": -1.0}, "move_penalty"),
        ({"max_iter": -1}, "max_iter"),
    ],
)
def test_bad_arguments_raise_value_error_naming_them(kwargs, word):
    with pytest.raises(ValueError, match=word):
        NMPC(**kwargs, plant=EVAPORATOR)


def test_oracle_needs_plants_and_true_state():
    ctrl = NMPC(5, plant=EVAPORATOR)
    with pytest.raises(ValueError, match="plants"):
        ctrl.reset(1)
    ctrl.reset(1, plants=nominal_plant(plant=EVAPORATOR))
    with pytest.raises(ValueError, match="true state"):
        ctrl.step([25.0], [25.0])


def _wrong_model():
    """The nominal plant's constants with X1 +8 %, UA2 -10 %, F1 -5 %: a deliberately mismatched model."""
    theta = nominal_plant(plant=EVAPORATOR).theta.copy()
    for name, factor in (("X1", 1.08), ("UA2", 0.9), ("F1", 0.95)):
        theta[:, EVAPORATOR.constant_names.index(name)] *= factor
    return PlantBatch(theta, EVAPORATOR)


def test_offset_free_removes_the_offset_a_wrong_model_leaves():
    r = np.full(90, 23.0)
    filt = dict(process_var=1e-3, measurement_var=1e-3)
    plain = closed_loop(NMPC(2, _wrong_model()), nominal_plant(plant=EVAPORATOR), r)
    free = closed_loop(
        NMPC(2, _wrong_model(), state_estimate="offset-free", **filt), nominal_plant(plant=EVAPORATOR), r
    )
    assert free.name == "NMPC id N=2 offset-free"
    assert abs(plain.y_true[0, -1] - 23.0) > 0.1  # the plain NMPC keeps a steady offset
    assert np.ptp(plain.y_true[0, -20:]) < 1e-3  # ... and it is steady
    assert np.abs(free.y_true[0, -10:] - 23.0).max() <= 0.02  # the offset-free one removes it


def test_offset_free_estimates_the_output_disturbance():
    ctrl = NMPC(2, _wrong_model(), state_estimate="offset-free", process_var=1e-3, measurement_var=1e-3)
    closed_loop(ctrl, nominal_plant(plant=EVAPORATOR), np.full(60, 23.0))
    assert ctrl.x_hat.shape == (1, 3) and abs(ctrl.x_hat[0, 2]) > 0.05  # the model error went into d


@pytest.mark.parametrize("value", [0.0, -1.0, float("nan"), True])
def test_bad_disturbance_var_is_refused(value):
    with pytest.raises(ValueError, match="disturbance_var"):
        NMPC(2, state_estimate="offset-free", disturbance_var=value, plant=EVAPORATOR)


def test_noise_variances_default_to_the_class_noise():
    ctrl = NMPC(2, plant=EVAPORATOR)
    np.testing.assert_array_equal(ctrl.process_var, [0.1, 0.1])
    assert ctrl.measurement_var == 0.1 and ctrl.reference_model is REFERENCE_MODEL
    cstr = plants.get("cstr")
    ctrl = NMPC(2, plant="cstr")
    np.testing.assert_array_equal(ctrl.process_var, cstr.noise.process_var)
    assert ctrl.measurement_var == cstr.noise.measurement_var and ctrl.reference_model is cstr.reference_model


def test_constants_of_another_class_are_refused():
    with pytest.raises(ValueError, match="constants of the cstr cannot drive an NMPC of the evaporator"):
        NMPC(2, nominal_plant(plant="cstr"), plant="evaporator")
    ctrl = NMPC(2, plant=EVAPORATOR)
    with pytest.raises(ValueError, match="cstr"):
        ctrl.reset(1, plants=nominal_plant(plant="cstr"))


def test_oracle_tracks_a_cstr_step_inside_the_coolant_range():
    cstr = plants.get("cstr")
    lo, hi = cstr.setpoint_range
    r = step_reference([(0, hi), (3 * cstr.ts, lo)], length=40, plant=cstr)
    t = closed_loop(NMPC(5, plant=cstr), sample_plants(2, seed=1, plant=cstr), r)
    assert t.name == "NMPC oracle N=5" and t.u.shape == (2, 40, 1)
    assert t.episode_info["infeasible solves"].tolist() == [0, 0]
    assert np.all(t.u >= cstr.input_low[0]) and np.all(t.u <= cstr.input_high[0])
    assert np.abs(t.y_true[:, -5:] - lo).max() < 2e-3
