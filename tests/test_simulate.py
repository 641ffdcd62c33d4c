import numpy as np
import pytest
import torch

from ctxctrl import (
    PID,
    ConstantInput,
    InitialConditions,
    Noise,
    PlantBatch,
    closed_loop,
    initial_conditions,
    nominal_plant,
    open_loop,
    random_step_references,
    sample_plants,
)
from ctxctrl.controllers import Controller
from ctxctrl.plants import get

EVAPORATOR = get("evaporator")
PAPER_NOISE = EVAPORATOR.noise  # the paper's test noise, the evaporator's class noise
NOMINAL, PARAMETER_NAMES = EVAPORATOR.nominal, EVAPORATOR.constant_names


def test_constant_input_holds_the_nominal_plant_at_rest():
    t = closed_loop(ConstantInput(), nominal_plant(plant=EVAPORATOR), np.full(50, 25.0))
    assert np.abs(t.y_true - 25.0).max() < 1e-3
    assert t.m_rmse[0] < 1e-3


def test_closed_loop_shapes_and_metrics():
    plants = sample_plants(5, seed=0, plant=EVAPORATOR)
    r = random_step_references(5, length=60, seed=1, plant=EVAPORATOR)
    t = closed_loop(PID(plant=EVAPORATOR), plants, r)
    assert t.x.shape == (5, 60, 2) and t.u.shape == (5, 60, 2) and t.y_d.shape == (5, 60)
    np.testing.assert_allclose(t.matching_error, t.m_rmse * np.sqrt(60))
    assert np.all(t.m_rmse < 1.0)
    assert t.step_time_s.shape == (60,)


def test_noise_is_seeded_and_off_by_default():
    p = sample_plants(3, seed=0, plant=EVAPORATOR)
    a = closed_loop(PID(plant=EVAPORATOR), p, np.full(30, 23.0), noise=PAPER_NOISE, seed=5)
    b = closed_loop(PID(plant=EVAPORATOR), p, np.full(30, 23.0), noise=PAPER_NOISE, seed=5)
    c = closed_loop(PID(plant=EVAPORATOR), p, np.full(30, 23.0))
    np.testing.assert_array_equal(a.y, b.y)
    np.testing.assert_array_equal(c.y, c.y_true)
    assert np.std(a.y - a.y_true) > 0.1


class _Wild(Controller):
    name = "wild"

    def step(self, r, y, *, u_prev=None, x=None):
        return np.tile([1000.0, -5.0], (self.batch_size, 1))


def test_runner_saturates_and_records():
    t = closed_loop(_Wild(), nominal_plant(plant=EVAPORATOR), np.full(5, 25.0))
    assert np.all(t.u[..., 0] == 400) and np.all(t.u[..., 1] == 0)
    assert t.saturated.all()


class _Poison(Controller):
    name = "poison"

    def step(self, r, y, *, u_prev=None, x=None):
        u = np.tile(self.u_prev[0], (self.batch_size, 1))
        u[0] = np.nan
        return u


def test_a_bad_episode_does_not_poison_the_batch():
    t = closed_loop(_Poison(), nominal_plant(3, plant=EVAPORATOR), np.full(10, 25.0))
    assert t.diverged.tolist() == [True, False, False]
    assert np.isinf(t.m_rmse[0]) and np.all(np.isfinite(t.m_rmse[1:]))
    assert np.isnan(t.x[0, 1:]).all()


def _first_sample_out_of_range(theta, x0, u, n):
    """Index of the first sample whose state leaves (0, 100] % x (0, 1000] kPa, stepping the plant by hand."""
    x = torch.as_tensor(x0, dtype=torch.float64)[None]
    for k in range(1, n):
        x = EVAPORATOR.torch_step(x, torch.as_tensor(u, dtype=torch.float64)[None], torch.as_tensor(theta)[None])
        if not (0 < x[0, 0] <= 100 and 0 < x[0, 1] <= 1000):
            return k
    return None


@pytest.mark.parametrize("runner", ["closed loop", "open loop"])
def test_plant_leaving_its_range_is_stopped(runner):
    theta = np.repeat(NOMINAL[None], 3, 0)
    theta[1, PARAMETER_NAMES.index("X1")] *= 10  # a feed ten times too concentrated: X2 climbs past 100 %
    theta[2] = sample_plants(1, seed=4, plant=EVAPORATOR).theta[0]
    ic, n = initial_conditions(3, plant=EVAPORATOR), 60

    def run(plants, initial):
        if runner == "closed loop":  # ConstantInput holds u_prev: the same inputs as the open loop below
            return closed_loop(ConstantInput(), plants, np.full(n, 25.0), initial=initial)
        return open_loop(plants, np.tile(initial.u_prev[0], (n, 1)), initial=initial)

    t = run(PlantBatch(theta, EVAPORATOR), ic)
    stop = _first_sample_out_of_range(theta[1], ic.x0[1], ic.u_prev[1], n)
    assert stop is not None and 5 < stop < n - 5  # the bad plant really leaves its range, mid-episode
    assert t.diverged_at.tolist() == [-1, stop, -1] and t.diverged.tolist() == [False, True, False]
    assert np.isfinite(t.x[1, :stop]).all() and np.isfinite(t.y[1, :stop]).all()
    assert np.isnan(t.x[1, stop:]).all() and np.isnan(t.y[1, stop:]).all() and np.isnan(t.u[1, stop:]).all()
    rest = run(PlantBatch(theta[[0, 2]], EVAPORATOR), InitialConditions(ic.x0[[0, 2]], ic.u_prev[[0, 2]], EVAPORATOR))
    np.testing.assert_array_equal(t.x[[0, 2]], rest.x)  # the other episodes ran on, unchanged
    np.testing.assert_array_equal(t.u[[0, 2]], rest.u)


def test_trajectory_frame_csv_and_figure(tmp_path):
    t = closed_loop(PID(plant=EVAPORATOR), sample_plants(2, seed=0, plant=EVAPORATOR), np.full(20, 24.0))
    frame = t.to_frame()
    assert len(frame) == 40 and {"time [s]", "X2 [%]", "P100 [kPa]", "F200 [kg/min]", "y_d [%]"} <= set(frame)
    path = tmp_path / "t.csv"
    t.to_csv(path)
    assert path.read_text().splitlines()[0].startswith("controller,episode,time [s]")
    fig = t.figure()
    # per episode: r and y_d, the output, then each input on its own row, all from the trajectory's arrays
    assert [tr.name for tr in fig.data] == ["r", "y_d (reference model)", "PID #0", "PID #0", "PID #0"] + [
        "r",
        "y_d (reference model)",
        "PID #1",
        "PID #1",
        "PID #1",
    ]
    for ep in (0, 1):
        r, y_d, y, u0, u1 = fig.data[5 * ep : 5 * ep + 5]
        np.testing.assert_array_equal(r.y, t.r[ep])
        np.testing.assert_array_equal(y_d.y, t.y_d[ep])
        np.testing.assert_array_equal(y.y, t.y_true[ep])
        np.testing.assert_array_equal(u0.y, t.u[ep, :, 0])
        np.testing.assert_array_equal(u1.y, t.u[ep, :, 1])
        assert (y.yaxis, u0.yaxis, u1.yaxis) == ("y", "y2", "y3")
    assert [a.text for a in fig.layout.annotations] == [s.title for s in (t.plant.output,) + t.plant.inputs]
    assert fig.layout.title.text == "PID" and fig.layout.xaxis3.title.text == "time [s]"
    m = t.metrics_frame()
    assert list(m["episode"]) == [0, 1] and "M-RMSE [%]" in m


def test_open_loop_matches_between_shared_and_batched_inputs():
    plants = sample_plants(4, seed=2, plant=EVAPORATOR)
    u = np.tile([200.0, 210.0], (30, 1))
    a = open_loop(plants, u)
    b = open_loop(plants, np.broadcast_to(u, (4, 30, 2)))
    np.testing.assert_array_equal(a.x, b.x)
    with pytest.raises(ValueError, match="metrics|open loop"):
        a.m_rmse


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(reference=np.full(10, np.nan)), "finite"),
        (dict(reference=np.full((3, 10), 22.0)), "rows|plants"),
        (dict(reference=[]), "shape"),
        (dict(reference=np.full(10, 120.0)), r"lie in \[0, 100\] % \(X2\)"),
        (dict(reference=np.full(10, 22.0), substeps=0), "substeps"),
    ],
)
def test_closed_loop_rejects_bad_input(kwargs, match):
    with pytest.raises(ValueError, match=match):
        closed_loop(PID(plant=EVAPORATOR), sample_plants(2, seed=0, plant=EVAPORATOR), **kwargs)


@pytest.mark.parametrize("kwargs", [dict(process_var=-1.0), dict(measurement_var=float("inf"))])
def test_noise_rejects_bad_variance(kwargs):
    with pytest.raises(ValueError, match="variance"):
        Noise(**kwargs)


def test_open_loop_rejects_bad_inputs():
    with pytest.raises(ValueError, match=r"inputs must lie in their range: P100 in \[0, 400\] kPa"):
        open_loop(nominal_plant(plant=EVAPORATOR), np.full((5, 2), 500.0))
    with pytest.raises(ValueError, match="shape"):
        open_loop(nominal_plant(plant=EVAPORATOR), np.ones((5, 3)))
