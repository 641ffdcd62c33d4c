"""ctxctrl's CSTR against PC-Gym's own (pcgym, the optional extra ``.[pcgym]``): the same equations, and
ctxctrl's controllers on PC-Gym's environment through ``pcgym_policy``; skipped where pcgym is not installed."""

import importlib.util
import warnings
from pathlib import Path

import numpy as np
import pytest

pcgym = pytest.importorskip("pcgym")

import casadi as ca  # noqa: E402  (after the skip: pcgym brings it anyway)

import ctxctrl  # noqa: E402
from ctxctrl.apps.gym import pcgym_policy  # noqa: E402

CSTR = ctxctrl.get_plant("cstr")
pytestmark = [
    pytest.mark.filterwarnings("ignore::FutureWarning"),  # casadi on PC-Gym's np.exp of a symbol
    pytest.mark.filterwarnings("ignore::UserWarning"),  # gymnasium on PC-Gym's float64 spaces
]


def _example():
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "pcgym_example.py"
    spec = importlib.util.spec_from_file_location("pcgym_example", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


EXAMPLE = _example()


def _pcgym_engine(theta):
    """PC-Gym's integration engine of a CSTR with these constants: its right-hand side and its CVODES step."""
    from pcgym.integrator import integration_engine

    params = EXAMPLE.env_params()
    params["custom_model"] = EXAMPLE.pcgym_model(theta)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        engine = integration_engine(pcgym.make_env, params)
    return engine, engine.discretise_model(engine.casadi_model_func, engine.env.dt)


@pytest.fixture(scope="module")
def members():
    return CSTR.sample_plants(4, seed=7)  # the class's own levels


def test_ctxctrl_cstr_equations_are_pcgyms():
    rng = np.random.default_rng(0)
    wide = CSTR.nominal * (1 + rng.uniform(-0.3, 0.3, (4, CSTR.n_constants)))  # far beyond the class's levels
    for theta in wide:
        engine, _ = _pcgym_engine(theta)
        th = dict(zip(CSTR.constant_names, theta))
        for _ in range(5):
            x = np.array([rng.uniform(0.1, 1.0), rng.uniform(300.0, 400.0)])
            u = np.array([rng.uniform(*CSTR.excitation[0])])
            theirs = np.asarray(engine.casadi_model_func(x, u)).ravel()  # per minute
            ours = np.array(CSTR.derivatives(tuple(x), tuple(u), th))  # per equation_time_unit_s = 60 s
            assert CSTR.equation_time_unit_s == 60.0
            np.testing.assert_allclose(ours, theirs, rtol=1e-12, atol=1e-12 * np.abs(theirs).max())


def test_ctxctrl_cstr_step_matches_pcgyms_integration(members):
    """ctxctrl's RK4 step (the class's sample time, 15 s) against PC-Gym's CVODES over tsim / N = 0.25 min, one
    step at a time along a run under random inputs. PC-Gym's integrator as it runs (CasADi's default
    tolerances) is itself accurate to about 6e-6 of the state; with PC-Gym's right-hand side integrated at
    tolerance 1e-12 the two agree to 1e-9 (16 RK4 sub-steps), the class's own step (one) to 1e-5."""
    assert EXAMPLE.T_SIM_MIN / EXAMPLE.N_SAMPLES * 60.0 == CSTR.ts
    rng = np.random.default_rng(1)
    for theta in members.theta:
        engine, as_run = _pcgym_engine(theta)
        x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
        dae = {"x": x, "p": u, "ode": engine.casadi_model_func(x, u)}
        tight = ca.integrator("tight", "cvodes", dae, 0, engine.env.dt, {"abstol": 1e-12, "reltol": 1e-12})
        state, errors = CSTR.x0.copy(), {"as run": [], "one step": [], "16 sub-steps": []}
        for _ in range(40):
            u_k = np.array([rng.uniform(*CSTR.excitation[0])])
            exact = np.asarray(tight(x0=state, p=u_k)["xf"]).ravel()
            for key, x_next in (
                ("as run", as_run(x0=state, p=u_k)["xf"]),
                ("one step", CSTR.casadi_step(1)(state, u_k, theta)),
                ("16 sub-steps", CSTR.casadi_step(16)(state, u_k, theta)),
            ):
                errors[key].append(np.abs(np.asarray(x_next).ravel() / exact - 1).max())
            state = exact
        worst = {k: max(v) for k, v in errors.items()}
        assert worst["16 sub-steps"] < 1e-9
        assert worst["one step"] < 1e-5
        assert worst["as run"] < 2e-5


def test_one_integrator_per_member_gives_pcgyms_states(members):
    """The example's environment (one CVODES integrator per member) steps as PC-Gym's own (one per step)."""
    params = EXAMPLE.env_params()
    fast = EXAMPLE.member_env_class(members[:1])(params)
    params_own = EXAMPLE.env_params()
    params_own["custom_model"] = EXAMPLE.pcgym_model(members.theta[0])
    own = pcgym.make_env(params_own)
    actions = np.random.default_rng(2).uniform(-1, 1, (8, 1))
    for env in (fast, own):
        env.reset()
    for a in actions:
        o_fast, r_fast, *_ = fast.step(a)
        o_own, r_own, *_ = own.step(a)
        np.testing.assert_allclose(o_fast, o_own, rtol=1e-12)
        assert r_fast == pytest.approx(r_own, rel=1e-12)


def _pcgym_rollout(env, policy):
    """A rollout as PC-Gym's policy_eval makes it: N policy calls, states de-normalised from the observation."""
    low, high = env.observation_space_base.low, env.observation_space_base.high
    obs, _ = env.reset()
    states = [(obs + 1) / 2 * (high - low) + low]
    for _ in range(env.N - 1):
        action, _ = policy.predict(obs, deterministic=True)
        obs, *_ = env.step(action)
        states.append((obs + 1) / 2 * (high - low) + low)
    policy.predict(obs, deterministic=True)  # policy_eval's last call (its action is logged, not applied)
    return np.array(states)  # (N, n_x + 1): Ca, T, the set-point shown


@pytest.mark.parametrize("which", ["pid", "contextual"])
def test_a_controller_on_pcgyms_cstr_is_its_ctxctrl_closed_loop(which):
    """pcgym_policy's glue (normalised observations and actions, units, sample time, the set-point PC-Gym shows
    one sample late): the PC-Gym rollout is ctxctrl's closed loop on the nominal plant, to integration accuracy."""
    nominal = CSTR.nominal_plant()
    params = EXAMPLE.env_params()
    env = EXAMPLE.member_env_class(nominal)(params)
    make = {
        "pid": lambda: ctxctrl.PID.nominal_tuned(plant=CSTR),
        "contextual": lambda: ctxctrl.load_controller(plant=CSTR),
    }
    states = _pcgym_rollout(env, pcgym_policy(make[which](), params))
    shown = states[:, 2]
    assert shown[1] == params["SP"]["Ca"][0] and shown[26] == params["SP"]["Ca"][25]  # one sample late
    t = ctxctrl.closed_loop(make[which](), nominal, shown)
    np.testing.assert_allclose(states[:, 0], t.y[0], atol=2e-5)
    # T [K] to 5e-3 (1.5e-5 relative): the two integrators' differences go round the loop, and a controller of
    # higher gain (the shipped CSTR controller's step 3: 2.5e-3 K at one sample) passes more of them on
    np.testing.assert_allclose(states[:, 1], t.x[0, :, 1], atol=5e-3)
    assert np.ptp(t.y[0]) > 0.02  # it tracked the steps


def test_pcgym_policy_refuses_another_task():
    params = EXAMPLE.env_params()
    with pytest.raises(ValueError, match="sample time"):
        pcgym_policy(ctxctrl.PID(plant=CSTR), {**params, "tsim": 50.0})
    with pytest.raises(ValueError, match="set-points"):
        pcgym_policy(ctxctrl.PID(plant=CSTR), {**params, "SP": {"T": [320.0] * 100}})


@pytest.mark.slow
def test_the_example_runs_and_scores_the_policies(tmp_path):
    rows, info = EXAMPLE.run(reps=2, horizon=5, out=tmp_path)
    by_name = {row["policy"]: row for row in rows}
    assert set(by_name) == {"contextual", "PID fixed", "NMPC oracle N=5", "NMPC oracle N=5, set-point"}
    assert (tmp_path / "rollouts.png").stat().st_size > 10_000
    assert (tmp_path / "metrics.csv").read_text().count("\n") == 5
    assert info["PC-Gym oracle"].startswith(("ran", "failed"))
    # each oracle is best on its own objective: PC-Gym's reward (the set-point) and ctxctrl's y_d = M r
    returns = {k: v["PC-Gym return, mean"] for k, v in by_name.items()}
    m_rmse = {k: v["M-RMSE [mol/L]"] for k, v in by_name.items()}
    assert max(returns, key=returns.get) == "NMPC oracle N=5, set-point"
    assert min(m_rmse, key=m_rmse.get) == "NMPC oracle N=5"
    assert all(v < 0 for v in returns.values())
