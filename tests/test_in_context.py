"""The measures of in-context learning (issue #32): the share of the fixed-PID -> oracle gap closed, the learning
curve over an episode's reference steps, and the NMPC handover bound."""

import numpy as np
import pytest

from ctxctrl import closed_loop, plants
from ctxctrl.evaluation import evaluate
from ctxctrl.controllers.nmpc import NMPC
from ctxctrl.evaluation.results import ComparisonResult
from ctxctrl.sim.references import hold_numbers, step_reference
from ctxctrl.sim.trajectory import Trajectory


def test_hold_numbers_count_the_set_point_holds():
    r = np.array([[1, 1, 2, 2, 2, 1], [3, 3, 3, 3, 3, 3]], float)
    np.testing.assert_array_equal(hold_numbers(r), [[1, 1, 2, 2, 2, 3], [1] * 6])


def _result(errors: dict) -> ComparisonResult:
    """Made-up trajectories of the evaporator whose matching error on each hold is given (per controller: a list of
    one error per hold, the same on every sample of the hold and every episode)."""
    cls = plants.get("evaporator")
    r = step_reference([(0, 25.0), (10, 22.0), (20, 24.0), (30, 21.0)], length=40, plant=cls)[None].repeat(3, 0)
    y_d = r.copy()
    trajectories = {}
    for name, per_hold in errors.items():
        e = np.asarray(per_hold)[hold_numbers(r) - 1]  # (3, 40)
        x = np.tile(cls.x0, (3, 40, 1))
        x[..., cls.output_index] = y_d + e
        trajectories[name] = Trajectory(
            name=name,
            time_s=np.arange(40.0),
            x=x,
            y=x[..., cls.output_index],
            u=np.tile(cls.u0, (3, 40, 1)),
            saturated=np.zeros((3, 40, 2), bool),
            r=r,
            y_d=y_d,
            diverged_at=np.full(3, -1),
            step_time_s=np.zeros(40),
            plant=cls,
        )
    return ComparisonResult("test", trajectories, cls.nominal_plant(3))


def test_the_learning_curve_and_the_gap_closed():
    res = _result(
        {
            "contextual": [0.4, 0.2, 0.2, 0.1],  # as good as the PID on the first step, better and better later
            "PID fixed": [0.4, 0.4, 0.4, 0.4],
            "NMPC oracle N=10": [0.1, 0.1, 0.1, 0.1],
        }
    )
    curve = res.learning_curve_frame().set_index(["controller", "step"])
    ratio = curve["× PID fixed"]
    assert ratio["contextual", "1"] == pytest.approx(1.0)
    assert ratio["contextual", "2"] == pytest.approx(0.5) and ratio["contextual", "4+"] == pytest.approx(0.25)
    assert ratio["contextual", "2+"] == pytest.approx(np.sqrt((0.04 + 0.04 + 0.01) / 3) / 0.4)
    assert curve.loc[("contextual", "2"), "holds"] == 3
    gap = res.gap_frame().set_index("controller")["gap closed [share]"]
    contextual = np.sqrt((0.16 + 0.04 + 0.04 + 0.01) / 4)
    assert gap["contextual"] == pytest.approx((0.4 - contextual) / 0.3)
    assert gap["PID fixed"] == 0 and gap["NMPC oracle N=10"] == pytest.approx(1.0)
    text = res.in_context_text()
    assert "gap closed" in text and "step 2+ × PID fixed" in text
    assert _result({"contextual": [0.1] * 4}).in_context_text() == ""  # nothing to measure against


@pytest.mark.slow
def test_the_handover_runs_the_nominal_nmpc_then_the_oracle():
    res = evaluate.noise_free_comparison(
        ["nmpc-oracle-10", "nmpc-handover-5"], plant=plants.get("cstr"), n_plants=2, length=30, workers=1
    )
    handover, oracle = res.trajectories["NMPC handover k=5"], res.trajectories["NMPC oracle N=10"]
    assert np.median(oracle.m_rmse) < np.median(handover.m_rmse)  # the nominal model costs something
    nominal = closed_loop(NMPC(10, lambda p: p.plant.nominal_plant(len(p)), plant="cstr"), res.plants, handover.r)
    np.testing.assert_allclose(handover.u[:, :5], nominal.u[:, :5], rtol=1e-6)  # the nominal model's first 5
    assert not np.allclose(handover.u[:, 5:], nominal.u[:, 5:], rtol=1e-6)
    assert np.median(handover.m_rmse) < np.median(nominal.m_rmse)  # knowing the plant from sample 5 on pays
