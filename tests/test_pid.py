import numpy as np
import pytest

from ctxctrl import PID, closed_loop, nominal_plant, sample_plants, step_reference
from ctxctrl.controllers.pid import NOMINAL_TUNED_GAINS, tune_pid
from ctxctrl.references import random_step_references


def test_zero_steady_state_error_on_a_step():
    r = step_reference([(0, 25.0), (10, 22.0)], length=400)
    t = closed_loop(PID.nominal_tuned(), sample_plants(3, seed=0), r)
    assert np.abs(t.y_true[:, -10:] - 22.0).max() < 1e-3


def test_nominal_tuned_uses_the_documented_gains_on_p100_only():
    pid = PID.nominal_tuned()
    np.testing.assert_allclose([pid.kp[0], pid.ki[0], pid.kd[0]], NOMINAL_TUNED_GAINS)
    assert pid.kp[1] == pid.ki[1] == pid.kd[1] == 0


def test_anti_windup_keeps_the_integral_bounded_under_saturation():
    pid = PID(kp=(0.0, 0.0), ki=(50.0, 0.0))
    pid.reset(1)
    for _ in range(50):
        u = pid.step([60.0], [25.0])  # unreachable set-point: the input saturates high
    np.testing.assert_allclose(u[0, 0], 400.0)  # on the limit, not stuck below it
    assert pid.integral[0, 0] < 10  # and the integral stopped there
    u = pid.step([20.0], [25.0])  # the error changes sign: the input leaves the limit at once
    assert u[0, 0] < 400


def test_tuning_improves_on_its_start_and_is_reproducible():
    a = tune_pid(n_references=4, length=60, max_evaluations=12)
    b = tune_pid(n_references=4, length=60, max_evaluations=12)
    assert a == b and a.evaluations <= 12
    assert (a.kp, a.ki, a.kd) != (15.0, 5.0, 0.0)  # moved away from the default start
    assert a.m_rmse < 0.99 * a.start_m_rmse  # by a real improvement (about 4 % here), not a tie


def test_tuned_controller_has_the_tuned_gains_and_reproduces_the_reported_cost():
    a = tune_pid(n_references=4, length=60, max_evaluations=12)
    pid = a.controller()
    np.testing.assert_allclose([pid.kp, pid.ki, pid.kd], [[a.kp, 0.0], [a.ki, 0.0], [a.kd, 0.0]])
    refs = random_step_references(4, length=60, seed=0)  # the tuning set tune_pid draws by default
    np.testing.assert_allclose(closed_loop(pid, nominal_plant(), refs).m_rmse.mean(), a.m_rmse, rtol=1e-12)


def test_tuning_rejects_bad_settings():
    with pytest.raises(ValueError, match="max_evaluations"):
        tune_pid(max_evaluations=0)
    with pytest.raises(ValueError, match="start"):
        tune_pid(start=(1.0, 2.0))
