import numpy as np
import pytest
import torch

from ctxctrl.references import REFERENCE_MODEL, check_reference, random_step_references, step_reference


def test_reference_model_is_the_papers_and_has_unit_dc_gain():
    m = REFERENCE_MODEL
    assert tuple(round(v, 4) for v in (m.a, m.b, m.c, m.d)) == (0.4286, 0.7143, 0.5669, 0.2914)
    assert m.state_per_output == pytest.approx(1.25)
    yd = m.simulate(np.full((1, 200), 22.0), 22.0)
    np.testing.assert_allclose(yd, 22.0, atol=1e-12)  # starts at rest and stays there


def test_reference_model_step_response_and_feedthrough():
    r = np.r_[np.full(10, 25.0), np.full(40, 20.0)]
    yd = REFERENCE_MODEL.simulate(r[None], 25.0)[0]
    assert abs(yd[9] - 25.0) < 1e-3
    assert yd[10] == pytest.approx(25.0 - 0.2914 * 5, abs=1e-3)  # feed-through jump
    assert abs(yd[-1] - 20.0) < 1e-3


def test_reference_model_torch_numpy_and_inverse_agree():
    r = random_step_references(3, seed=1)
    yd = REFERENCE_MODEL.simulate(r, 25.0)
    yt = REFERENCE_MODEL.simulate(torch.tensor(r), 25.0).numpy()
    np.testing.assert_allclose(yd, yt)
    np.testing.assert_allclose(REFERENCE_MODEL.invert(yd, 25.0), r, atol=1e-9)


def test_random_references_follow_the_paper():
    r = random_step_references(200, seed=3)
    assert r.shape == (200, 100)
    assert r.min() >= 20 and r.max() <= 25
    np.testing.assert_array_equal(r, random_step_references(200, seed=3))
    for row in r[:50]:
        change = np.flatnonzero(np.diff(row)) + 1
        holds = np.diff(np.r_[0, change])
        assert np.all((holds >= 20) & (holds <= 50))


def test_step_reference_from_rows():
    r = step_reference([(0, 25), (30, 21.5), (60, 23)], length=100)
    assert r.shape == (100,) and r[29] == 25 and r[30] == 21.5 and r[99] == 23


@pytest.mark.parametrize("rows, match", [
    ([], "empty"), ([(5, 22)], "time 0"), ([(0, 22), (0, 23)], "increasing"), ([(0, 22), (50, 23), (40, 21)], "increasing"),
    ([(0, 22), (120, 23)], "below the episode length"), ([(0, float("nan"))], "finite"), ([(0, 150)], "levels"),
    ([(0, 22), (10.5, 23)], "whole seconds"),
])
def test_step_reference_rejects_bad_rows(rows, match):
    with pytest.raises(ValueError, match=match):
        step_reference(rows, length=100)


@pytest.mark.parametrize("bad, match", [([], "shape"), ([[np.inf, 1]], "finite"), ([-3.0], "levels"), (np.ones((2, 2, 2)), "shape")])
def test_check_reference_rejects(bad, match):
    with pytest.raises(ValueError, match=match):
        check_reference(bad)


def test_random_references_reject_bad_ranges():
    with pytest.raises(ValueError, match="levels"):
        random_step_references(2, levels=(30, 20))
    with pytest.raises(ValueError, match="durations"):
        random_step_references(2, durations=(0, 5))
