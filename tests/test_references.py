import numpy as np
import pytest
import torch

from ctxctrl import plants
from ctxctrl.sim.references import (
    check_reference,
    preview_figure,
    random_step_references,
    step_reference,
    step_reference_from_rows,
)
from ctxctrl.plants.evaporator import EVAPORATOR

REFERENCE_MODEL = plants.get("evaporator").reference_model  # the evaporator's: the paper's M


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
    r = random_step_references(3, seed=1, plant=EVAPORATOR)
    yd = REFERENCE_MODEL.simulate(r, 25.0)
    yt = REFERENCE_MODEL.simulate(torch.tensor(r), 25.0).numpy()
    np.testing.assert_allclose(yd, yt)
    np.testing.assert_allclose(REFERENCE_MODEL.invert(yd, 25.0), r, atol=1e-9)


def test_random_references_follow_the_paper():
    r = random_step_references(200, seed=3, plant=EVAPORATOR)
    assert r.shape == (200, 100)
    assert r.min() >= 20 and r.max() <= 25
    np.testing.assert_array_equal(r, random_step_references(200, seed=3, plant=EVAPORATOR))
    for row in r[:50]:
        change = np.flatnonzero(np.diff(row)) + 1
        holds = np.diff(np.r_[0, change])
        assert np.all((holds >= 20) & (holds <= 50))


def test_step_reference_from_rows():
    r = step_reference([(0, 25), (30, 21.5), (60, 23)], length=100, plant=EVAPORATOR)
    assert r.shape == (100,) and r[29] == 25 and r[30] == 21.5 and r[99] == 23


@pytest.mark.parametrize(
    "rows, match",
    [
        ([], "empty"),
        ([(5, 22)], "time 0"),
        ([(0, 22), (0, 23)], "increasing"),
        ([(0, 22), (50, 23), (40, 21)], "increasing"),
        ([(0, 22), (120, 23)], "below the episode.s end 100 s"),
        ([(0, float("nan"))], "finite"),
        ([(0, 150)], "outside what X2 can take"),
        ([(0, 22), (10.5, 23)], "whole samples"),
    ],
)
def test_step_reference_rejects_bad_rows(rows, match):
    with pytest.raises(ValueError, match=match):
        step_reference(rows, length=100, plant=EVAPORATOR)


def test_a_level_out_of_range_names_its_rows_and_the_range():
    """Issue 27 item 10: "step levels levels must lie in [0.0, 100.0] % (X2); got 22 to 150" named no row."""
    with pytest.raises(ValueError) as one:
        step_reference_from_rows([(0, 22), (2, 150)], plant=EVAPORATOR)
    assert str(one.value) == (
        "the level of the 2nd row from the top (150 % at 2 s) is outside what X2 can take: "
        "each level must lie in [0, 100] %"
    )
    with pytest.raises(ValueError) as two:  # an empty row still counts: the rows as the user sees them
        step_reference_from_rows([(0, 150), (None, None), (2, 22), (4, -1)], plant=EVAPORATOR)
    assert "levels of the 1st and 4th rows from the top (150 % at 0 s, -1 % at 4 s) are outside" in str(two.value)
    with pytest.raises(ValueError, match=r"the 2nd row from the top \(2.5 mol/L at 30 s\).*\[0, 1.5\] mol/L"):
        step_reference([(0, 0.9), (30, 2.5)], length=4, plant="cstr")


@pytest.mark.parametrize(
    "bad, match",
    [([], "shape"), ([[np.inf, 1]], "finite"), ([-3.0], r"lie in \[0, 100\] %"), (np.ones((2, 2, 2)), "shape")],
)
def test_check_reference_rejects(bad, match):
    with pytest.raises(ValueError, match=match):
        check_reference(bad, plant=EVAPORATOR)


def test_random_references_reject_bad_ranges():
    with pytest.raises(ValueError, match="levels"):
        random_step_references(2, levels=(30, 20), plant=EVAPORATOR)
    with pytest.raises(ValueError, match="durations"):
        random_step_references(2, durations=(0, 5), plant=EVAPORATOR)


def test_default_class_is_the_evaporator():
    assert plants.get(None) is plants.get("evaporator") and plants.DEFAULT == "evaporator"
    np.testing.assert_array_equal(
        random_step_references(4, seed=2, plant=EVAPORATOR), random_step_references(4, seed=2, plant="evaporator")
    )


@pytest.mark.parametrize("name", plants.names())
def test_random_references_follow_each_class(name):
    plant = plants.get(name)
    r = random_step_references(40, length=120, seed=5, plant=name)
    lo, hi = plant.setpoint_range
    assert r.shape == (40, 120) and r.min() >= lo and r.max() <= hi
    for row in r:
        holds = np.diff(np.r_[0, np.flatnonzero(np.diff(row)) + 1])
        assert np.all((holds >= plant.hold_range[0]) & (holds <= plant.hold_range[1]))
    yd = plant.reference_model.simulate(np.full((1, 50), lo), lo)
    np.testing.assert_allclose(yd, lo, rtol=1e-12)  # unit DC gain, starts at rest


@pytest.mark.parametrize("name", plants.names())
def test_step_reference_uses_the_class_sample_time_and_range(name):
    plant = plants.get(name)
    lo, hi = plant.setpoint_range
    r = step_reference([(0, lo), (10 * plant.ts, hi)], length=30, plant=name)
    assert r[9] == lo and r[10] == hi
    if plant.ts > 1:
        with pytest.raises(ValueError, match="whole samples"):
            step_reference([(0, lo), (1.0, hi)], length=30, plant=name)
    with pytest.raises(ValueError, match=f"lie in .*{plant.output.unit}"):
        step_reference([(0, plant.output.high + 1)], length=30, plant=name)


@pytest.mark.parametrize("name", plants.names())
def test_preview_figure_plots_the_reference_and_the_desired_output(name):
    plant = plants.get(name)
    lo, hi = plant.setpoint_range
    r = step_reference([(0, lo), (10 * plant.ts, hi)], length=40, plant=name)
    fig = preview_figure(r, plant=plants.get(name))
    assert len(fig.data) == 2
    np.testing.assert_array_equal(fig.data[0].y, r)
    np.testing.assert_allclose(fig.data[1].y, plant.reference_model.simulate(r[None], plant.x0[plant.output_index])[0])
    np.testing.assert_allclose(fig.data[0].x, np.arange(40) * plant.ts)
    assert fig.layout.yaxis.title.text == plant.output.column
