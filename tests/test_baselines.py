"""The baselines of issue 24: SIMC PI from a step test, the best fixed PID for the class, the robust
multi-stage NMPC, and the project's NMPC pinned against do-mpc's nominal MPC on the same problem."""

import json

import numpy as np
import pytest

from ctxctrl import plants
from ctxctrl.evaluation import comparison, evaluate
from ctxctrl.controllers import registry
from ctxctrl.controllers import fixed_pid, robust_nmpc, simc
from ctxctrl.controllers.nmpc import NMPC, _scales
from ctxctrl.controllers.pid import PID
from ctxctrl.sim.references import random_step_references
from ctxctrl.sim.simulate import closed_loop

EVAP, CSTR = plants.get("evaporator"), plants.get("cstr")


# ------------------------------------------------------------------------------------------------- SIMC


def test_fopdt_fit_recovers_a_first_order_plus_dead_time_response():
    t = np.arange(0, 400.0)
    k, tau, theta = -2.0, 30.0, 7.0
    y = 5 + k * 0.5 * np.where(t > theta, 1 - np.exp(-(t - theta) / tau), 0.0)
    fit = simc.fit_fopdt(t, y, 0.5, "u")
    assert fit.gain == pytest.approx(k, rel=1e-3) and fit.settled
    assert fit.time_constant == pytest.approx(tau, rel=0.03) and fit.dead_time == pytest.approx(theta, abs=1.0)
    with pytest.raises(ValueError, match="did not move"):
        simc.fit_fopdt(t, np.ones_like(t), 1.0)


def test_simc_formulas_and_the_half_rule():
    fit = simc.FOPDT("u", gain=2.0, time_constant=10.0, dead_time=0.0, step=1.0, settled=True)
    kc, ki, tau_c = simc.simc_pi(fit, ts=1.0)
    assert tau_c == 0.5  # theta ~ 0: tau_c = the hold's half sample, not zero
    assert kc == pytest.approx(10 / (2 * 1.0)) and ki == pytest.approx(kc / min(10, 4 * 1.0))


def test_simc_pairs_the_evaporators_output_with_p100_and_holds_f200():
    tuning = simc.simc_tuning(EVAP)
    p100, f200 = tuning.fits
    assert tuning.channel == 0 and p100.scaled_gain(EVAP) > f200.scaled_gain(EVAP) and p100.settled
    ctrl = registry.make_controller("pi-simc", plant=EVAP)
    assert isinstance(ctrl, PID) and ctrl.name == "PI SIMC" and ctrl.kp[1] == ctrl.ki[1] == ctrl.kd[1] == 0
    assert ctrl.kp[0] > 0 and ctrl.kd[0] == 0


def test_simc_on_the_cstr_has_negative_gains_and_tracks():
    ctrl = registry.make_controller("pi-simc", plant=CSTR)
    assert ctrl.kp[0] < 0 and ctrl.ki[0] < 0
    t = closed_loop(ctrl, CSTR.sample_plants(3, seed=1), random_step_references(3, length=60, seed=2, plant=CSTR))
    assert not t.diverged.any() and np.all(t.m_rmse < 0.02)


# ------------------------------------------------------------------------------------------ fixed PID


@pytest.mark.parametrize("cls", [EVAP, CSTR], ids=lambda c: c.name)
def test_committed_fixed_pid_gains_load_and_say_what_they_were_tuned_on(cls):
    data = fixed_pid.load_gains(cls)
    assert data["plant"] == cls.name and data["tuned_on"]["seed root"] == fixed_pid.TUNING_SEED
    assert data["seconds"] > 0 and data["evaluations"] > 0 and data["objective"] <= 1.0
    ctrl = registry.make_controller("pid-fixed", plant=cls)
    assert ctrl.name == "PID fixed" and ctrl.kp[data["channel"]] == data["kp"]


def test_the_cstr_contextual_controller_starts_as_the_committed_fixed_pid():
    data, d = fixed_pid.load_gains(CSTR), CSTR.controller  # physical gains; the layer's per-sample, normalised
    per_unit = d.e_scale / d.u_scale[0]
    np.testing.assert_allclose(d.kp_init[0], data["kp"] * per_unit, rtol=1e-3)
    np.testing.assert_allclose(d.ki_init[0], data["ki"] * CSTR.ts * per_unit, rtol=1e-3)
    np.testing.assert_allclose(d.kd_init[0], data["kd"] / CSTR.ts * per_unit, rtol=0.02)  # rounded to -3.7


def test_tune_fixed_pid_tiny_reports_its_set_and_time_and_round_trips(tmp_path):
    tuning = fixed_pid.tune_fixed_pid(
        EVAP, n_plants=2, length=20, n_disturbance_plants=1, disturbance_length=60, max_evaluations=4
    )
    assert tuning.evaluations >= 4 and tuning.seconds >= 0 and tuning.channel == 0
    assert tuning.tuned_on["tracking plants"] == 2 and tuning.tuned_on["disturbance episodes"] == 17
    assert set(tuning.terms) == {
        "tracking M-RMSE noise-free",
        "tracking M-RMSE noisy",
        "disturbance IAE noise-free",
        "disturbance IAE noisy",
    }
    path = fixed_pid.save_gains(tuning, tmp_path / "fixed_pid.json")
    ctrl = fixed_pid.fixed_pid(EVAP, path)
    assert ctrl.kp[0] == pytest.approx(tuning.kp) and ctrl.kp[1] == 0
    with pytest.raises(ValueError, match="no fixed PID gains of the cstr"):
        fixed_pid.load_gains(CSTR, path)
    (tmp_path / "bad.json").write_text(json.dumps({**json.loads(path.read_text()), "kp": "x"}))
    with pytest.raises(ValueError, match="kp must be a finite number"):
        fixed_pid.load_gains(EVAP, tmp_path / "bad.json")


def test_tuning_plants_are_not_the_evaluations():
    tuning = EVAP.sample_plants(16, seed=fixed_pid._seed(1)).theta
    for seed in range(6):  # the sections' seeds for --seed 0
        evaluation = EVAP.sample_plants(20, seed=comparison.sub_seed(seed, 1)).theta
        assert not np.isclose(tuning[:, None, :], evaluation[None]).all(axis=2).any()


# -------------------------------------------------------------------------------------------- robust NMPC


def test_scenarios_are_the_nominal_and_opposite_corners_of_the_most_sensitive_constants():
    sc = robust_nmpc.scenarios(EVAP)
    dev = sc.relative_deviation()
    assert len(sc) == 3 and np.all(dev[0] == 0)
    moved = np.flatnonzero(np.abs(dev[1]) > 0)
    assert len(moved) == 2 and np.allclose(np.abs(dev[1:, moved]), 0.05) and np.allclose(dev[1], -dev[2])
    top = np.argsort(-robust_nmpc.sensitivities(EVAP))[:2]
    assert set(moved) == set(top)
    assert len(robust_nmpc.scenarios(EVAP, 2, "all")) == 5


def test_robust_nmpc_runs_with_an_ekf_and_one_shared_first_input():
    ctrl = registry.make_controller("nmpc-robust-3", plant=EVAP, noise=EVAP.noise)
    assert ctrl.state_estimate == "ekf" and ctrl.name == "NMPC robust N=3"
    assert np.allclose(ctrl.scenarios.theta[0], EVAP.nominal) and ctrl.measurement_var == EVAP.noise.measurement_var
    t = closed_loop(ctrl, EVAP.sample_plants(2, seed=3), np.full(12, 24.0), noise=EVAP.noise, seed=1)
    assert not t.diverged.any() and t.episode_info["infeasible solves"].sum() == 0
    res = evaluate.noise_free_comparison(["nmpc-robust-2"], plant=CSTR, n_plants=1, length=8, workers=1)
    assert list(res.trajectories) == ["NMPC robust N=2"]


# -------------------------------------------------------------- cross-check: the project's NMPC vs do-mpc


def _do_mpc_first_input(cls, horizon: int, r: float, x0, u_prev, move_penalty: float):
    """do-mpc's nominal MPC of the same problem: the class's step as a discrete model, the same cost (tracking
    of the next state's output against the reference model's prediction, the move penalty on scaled inputs)."""
    import casadi as ca
    import do_mpc

    step, theta = cls.casadi_step(), ca.DM(cls.nominal)
    model = do_mpc.model.Model("discrete")
    x = model.set_variable("_x", "x", (cls.n_states, 1))
    u = model.set_variable("_u", "u", (cls.n_inputs, 1))
    y_d = model.set_variable("_tvp", "y_d")
    model.set_rhs("x", step(x, u, theta))
    model.setup()
    mpc = do_mpc.controller.MPC(model)
    mpc.settings.n_horizon, mpc.settings.t_step, mpc.settings.n_robust = horizon, cls.ts, 0
    mpc.settings.store_full_solution = False
    mpc.settings.supress_ipopt_output()
    u_scale, x_scale = _scales(cls)
    mpc.scaling["_u", "u"], mpc.scaling["_x", "x"] = u_scale, x_scale
    mpc.set_objective(
        lterm=((y_d - step(x, u, theta)[cls.output_index]) / cls.controller.e_scale) ** 2 / horizon, mterm=ca.DM(0)
    )
    mpc.set_rterm(u=move_penalty)  # do-mpc penalises the scaled moves, as the project's NMPC does
    mpc.bounds["lower", "_u", "u"], mpc.bounds["upper", "_u", "u"] = cls.input_low, cls.input_high
    m = cls.reference_model
    target = m.predict(m.initial_state(np.array([x0[cls.output_index]]))[0], np.full(horizon + 1, r))
    template = mpc.get_tvp_template()

    def tvp(_):
        for k in range(horizon + 1):
            template["_tvp", k, "y_d"] = target[min(k, horizon - 1)]
        return template

    mpc.set_tvp_fun(tvp)
    mpc.setup()
    mpc.x0, mpc.u0 = np.asarray(x0, float), np.asarray(u_prev, float)
    mpc.set_initial_guess()
    return mpc.make_step(np.asarray(x0, float)).ravel()


@pytest.mark.parametrize("cls, r", [(EVAP, 22.0), (CSTR, 0.9)], ids=["evaporator", "cstr"])
def test_project_nmpc_first_input_matches_do_mpc(cls, r):
    """Same NLP, two implementations: both IPOPT at tol 1e-6 on scaled variables. The first input agrees to
    1e-3 of each input's scale (0.1 kPa, 0.1 kg/min; 0.002 K): far below any move that matters, and above the
    spread of two converged IPOPT runs along the evaporator's valley of input pairs, which only the 1e-4 move
    penalty pins (measured: 2e-6 kPa in P100, 5e-4 kg/min in F200)."""
    pytest.importorskip("do_mpc")
    horizon, x0, u_prev = 5, np.array(cls.x0, float), np.array(cls.u0, float)
    ours = NMPC(horizon, cls.nominal_plant(), plant=cls)
    ours.reset(1, u_prev=u_prev[None], plants=cls.nominal_plant())
    u_ours = ours.step([r], [x0[cls.output_index]], x=x0[None])[0]
    u_theirs = _do_mpc_first_input(cls, horizon, r, x0, u_prev, ours.move_penalty)
    scale = _scales(cls)[0]
    assert np.all(np.abs(u_ours - u_theirs) <= 1e-3 * scale), (u_ours, u_theirs)
    assert np.any(np.abs(u_ours - u_prev) > 1e-2 * scale)  # the step moved the input: not a trivial agreement
