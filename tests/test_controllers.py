"""The shared controller interface's compositions (ctxctrl/controllers/base.py)."""
import numpy as np
import pytest

from ctxctrl import PID, ConstantInput, Handover, closed_loop, sample_plants, step_reference


def test_handover_applies_the_first_controller_before_and_the_second_from_the_handover_sample():
    plants = sample_plants(3, seed=0)
    ref = step_reference([(0, 22.0)], length=12)
    pid = closed_loop(PID(), plants, ref)
    held = closed_loop(Handover(ConstantInput(), PID(), at=4), plants, ref)
    np.testing.assert_array_equal(held.u[:, :4], np.broadcast_to(held.u[:, :1], held.u[:, :4].shape))
    assert not np.allclose(held.u[:, 4:], held.u[:, :1])  # the PID acts from sample 4 on...
    assert not np.allclose(held.u[:, 4:], pid.u[:, 4:])   # ...on the error the held input left behind
    at_zero = closed_loop(Handover(ConstantInput(), PID(), at=0), plants, ref)
    np.testing.assert_allclose(at_zero.u, pid.u)  # handover at 0: the second controller all along


def test_handover_refuses_what_is_not_a_controller_and_a_negative_sample():
    with pytest.raises(ValueError, match="then must be a controller"):
        Handover(PID(), "pid")
    with pytest.raises(ValueError, match="at"):
        Handover(PID(), PID(), at=-1)
