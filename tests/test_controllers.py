"""The shared controller interface's compositions (ctxctrl/controllers/base.py)."""

import numpy as np
import pytest

from ctxctrl import PID, ConstantInput, Controller, Handover, closed_loop, sample_plants, step_reference
from ctxctrl.plants.evaporator import EVAPORATOR


def test_handover_applies_the_first_controller_before_and_the_second_from_the_handover_sample():
    plants = sample_plants(3, seed=0, plant=EVAPORATOR)
    ref = step_reference([(0, 22.0)], length=12, plant=EVAPORATOR)
    pid = closed_loop(PID(plant=EVAPORATOR), plants, ref)
    held = closed_loop(Handover(ConstantInput(), PID(plant=EVAPORATOR), at=4), plants, ref)
    np.testing.assert_array_equal(held.u[:, :4], np.broadcast_to(held.u[:, :1], held.u[:, :4].shape))
    assert not np.allclose(held.u[:, 4:], held.u[:, :1])  # the PID acts from sample 4 on...
    assert not np.allclose(held.u[:, 4:], pid.u[:, 4:])  # ...on the error the held input left behind
    at_zero = closed_loop(Handover(ConstantInput(), PID(plant=EVAPORATOR), at=0), plants, ref)
    np.testing.assert_allclose(at_zero.u, pid.u)  # handover at 0: the second controller all along


class _Recorder(Controller):
    """Asks for 500 kPa / kg/min (beyond the range) and records the applied inputs it is told."""

    def reset(self, batch_size, *, u_prev=None, plants=None):
        super().reset(batch_size, u_prev=u_prev, plants=plants)
        self.told = []

    def step(self, r, y, *, u_prev=None, x=None):
        self._check_step(r, y)
        self.told.append(np.array(u_prev))
        return np.full((self.batch_size, 2), 500.0)


def test_handover_called_by_hand_tells_both_controllers_the_last_input_saturated():
    first, then = _Recorder(), _Recorder()
    h = Handover(first, then, at=1)
    h.reset(2, u_prev=[[150.0, 200.0], [160.0, 210.0]], plants=EVAPORATOR.nominal_plant(2))
    for _ in range(3):
        h.step([22.0, 22.0], [25.0, 25.0])
    np.testing.assert_array_equal(first.told[0], [[150.0, 200.0], [160.0, 210.0]])
    assert len(first.told) == 1  # not stepped after the handover
    np.testing.assert_array_equal(then.told[0], first.told[0])
    np.testing.assert_array_equal(then.told[1], np.full((2, 2), 400.0))  # the first's 500, saturated
    h.step([22.0, 22.0], [25.0, 25.0], u_prev=[[100.0, 100.0], [120.0, 130.0]])  # the runner's applied input wins
    np.testing.assert_array_equal(then.told[-1], [[100.0, 100.0], [120.0, 130.0]])


def test_handover_refuses_what_is_not_a_controller_and_a_negative_sample():
    with pytest.raises(ValueError, match="then must be a controller"):
        Handover(PID(plant=EVAPORATOR), "pid")
    with pytest.raises(ValueError, match="at"):
        Handover(PID(plant=EVAPORATOR), PID(plant=EVAPORATOR), at=-1)


def test_a_controller_of_one_class_refuses_plants_of_another():
    cstr = sample_plants(2, seed=0, plant="cstr")
    with pytest.raises(ValueError, match="PID controls the evaporator; it cannot run plants of the cstr"):
        PID(plant=EVAPORATOR).reset(2, plants=cstr)
    with pytest.raises(ValueError, match="cannot run plants of the evaporator"):
        closed_loop(
            PID(plant="cstr"),
            sample_plants(2, seed=0, plant=EVAPORATOR),
            step_reference([(0, 22.0)], length=5, plant=EVAPORATOR),
        )


def test_classless_controllers_follow_the_plants_class():
    from ctxctrl import plants

    cstr = plants.get("cstr")
    ref = step_reference([(0, float(cstr.x0[0]))], length=20, plant=cstr)
    held = closed_loop(ConstantInput(), plants.nominal_plant(plant=cstr), ref)
    assert held.u.shape == (1, 20, 1) and np.all(held.u == cstr.u0[0])
    assert np.abs(held.y_true - cstr.x0[0]).max() < 1e-9  # x0, u0 is a rest point of the nominal plant
    hand = closed_loop(
        Handover(ConstantInput(), PID(plant=cstr), at=3), sample_plants(2, seed=1, plant=cstr), np.full(20, 0.87)
    )
    assert np.all(hand.u[:, :3] == cstr.u0[0]) and not np.allclose(hand.u[:, 3:], cstr.u0[0])
