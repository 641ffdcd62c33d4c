import numpy as np
import pytest

from ctxctrl import PID, closed_loop, nominal_plant, plants, sample_plants, step_reference
from ctxctrl.controllers.pid import tune_pid
from ctxctrl.plants.evaporator import EVAPORATOR
from ctxctrl.sim.references import random_step_references

NOMINAL_TUNED_GAINS = EVAPORATOR.controller.pid_gains[0]  # (kp, ki, kd) of the P100 loop
PAPER_START, PAPER_STEP = (15.0, 5.0, 0.0), (8.0, 4.0, 4.0)  # the search that found them (plants/evaporator.py)


def test_zero_steady_state_error_on_a_step():
    r = step_reference([(0, 25.0), (10, 22.0)], length=400, plant=EVAPORATOR)
    t = closed_loop(PID.nominal_tuned(plant=EVAPORATOR), sample_plants(3, seed=0, plant=EVAPORATOR), r)
    assert np.abs(t.y_true[:, -10:] - 22.0).max() < 1e-3


def test_nominal_tuned_uses_the_documented_gains_on_p100_only():
    pid = PID.nominal_tuned(plant=EVAPORATOR)
    np.testing.assert_allclose([pid.kp[0], pid.ki[0], pid.kd[0]], NOMINAL_TUNED_GAINS)
    np.testing.assert_allclose(NOMINAL_TUNED_GAINS, (13.75, 3.90625, 1.5625))  # the documented gains
    assert pid.kp[1] == pid.ki[1] == pid.kd[1] == 0
    default = PID(plant=EVAPORATOR)  # gains not given are the class's tuned ones
    np.testing.assert_array_equal([default.kp, default.ki, default.kd], [pid.kp, pid.ki, pid.kd])


def test_anti_windup_keeps_the_integral_bounded_under_saturation():
    pid = PID(kp=(0.0, 0.0), ki=(50.0, 0.0), kd=(0.0, 0.0), plant=EVAPORATOR)
    pid.reset(1)
    for _ in range(50):
        u = pid.step([60.0], [25.0])  # unreachable set-point: the input saturates high
    np.testing.assert_allclose(u[0, 0], 400.0)  # on the limit, not stuck below it
    assert pid.integral[0, 0] < 10  # and the integral stopped there
    u = pid.step([20.0], [25.0])  # the error changes sign: the input leaves the limit at once
    assert u[0, 0] < 400


def test_tuning_improves_on_its_start_and_is_reproducible():
    a = tune_pid(n_references=4, length=60, max_evaluations=12, start=PAPER_START, step=PAPER_STEP, plant=EVAPORATOR)
    b = tune_pid(n_references=4, length=60, max_evaluations=12, start=PAPER_START, step=PAPER_STEP, plant=EVAPORATOR)
    assert a == b and a.evaluations <= 12 and a.channel == 0 and a.plant is EVAPORATOR
    assert (a.kp, a.ki, a.kd) != PAPER_START  # moved away from its start
    assert a.m_rmse < 0.99 * a.start_m_rmse  # by a real improvement (about 4 % here), not a tie


def test_tuned_controller_has_the_tuned_gains_and_reproduces_the_reported_cost():
    a = tune_pid(n_references=4, length=60, max_evaluations=12, start=PAPER_START, step=PAPER_STEP, plant=EVAPORATOR)
    pid = a.controller()
    np.testing.assert_allclose([pid.kp, pid.ki, pid.kd], [[a.kp, 0.0], [a.ki, 0.0], [a.kd, 0.0]])
    refs = random_step_references(4, length=60, seed=0, plant=EVAPORATOR)  # the tuning set tune_pid draws by default
    np.testing.assert_allclose(
        closed_loop(pid, nominal_plant(plant=EVAPORATOR), refs).m_rmse.mean(), a.m_rmse, rtol=1e-12
    )


def test_tuning_rejects_bad_settings():
    with pytest.raises(ValueError, match="max_evaluations"):
        tune_pid(max_evaluations=0, plant=EVAPORATOR)
    with pytest.raises(ValueError, match="start"):
        tune_pid(start=(1.0, 2.0), plant=EVAPORATOR)


def test_gains_need_one_value_per_input():
    with pytest.raises(ValueError, match="one value per input of the cstr"):
        PID(kp=(1.0, 2.0), plant="cstr")
    with pytest.raises(ValueError, match="finite"):
        PID(kp=(np.nan, 0.0), plant=EVAPORATOR)


def test_cstr_pid_holds_a_step_with_its_negative_gain():
    cstr = plants.get("cstr")
    pid = PID.nominal_tuned(plant="cstr")
    assert pid.plant is cstr and pid.ts == cstr.ts and pid.kp.shape == (1,) and pid.kp[0] < 0
    lo, hi = cstr.setpoint_range
    r = step_reference([(0, hi), (5 * cstr.ts, lo)], length=120, plant=cstr)
    t = closed_loop(pid, sample_plants(3, seed=0, plant=cstr), r)
    assert t.u.shape == (3, 120, 1)
    assert np.abs(t.y_true[:, -10:] - lo).max() < 1e-4


def test_cstr_tuning_keeps_the_sign_and_improves():
    a = tune_pid(plant=plants.get("cstr"), n_references=2, length=40, max_evaluations=8, start=(-40.0, -0.3, 0.0))
    assert a.plant is plants.get("cstr") and a.channel == 0 and a.evaluations <= 8
    assert a.kp <= 0 and a.ki <= 0 and a.kd <= 0  # never across zero
    assert a.m_rmse < a.start_m_rmse
    pid = a.controller()
    np.testing.assert_allclose([pid.kp[0], pid.ki[0], pid.kd[0]], [a.kp, a.ki, a.kd])
