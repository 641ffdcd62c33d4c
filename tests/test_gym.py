"""ctxctrl.apps.gym: the plant classes as Gymnasium environments, and ctxctrl's controllers as their policies."""

import re
from pathlib import Path

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import ctxctrl
from ctxctrl.apps.gym import OBSERVABLES, ControllerPolicy, PlantEnv, env_id, make_env, register_env

CLASSES = ("cstr", "evaporator")


@pytest.mark.parametrize("name", CLASSES)
@pytest.mark.parametrize(
    "settings",
    [
        {},
        {"observe": OBSERVABLES, "normalise_action": False, "disturbances": "random", "initial": "random"},
    ],
    ids=["default", "everything-observed"],
)
@pytest.mark.filterwarnings("ignore:.*symmetric and normalized space")  # actions in the inputs' units, on purpose
def test_check_env_passes(name, settings):
    check_env(make_env(name, episode_length=20, **settings), skip_render_check=True)


@pytest.mark.parametrize("name", CLASSES)
def test_registered_id_makes_the_class_environment(name):
    env = gymnasium.make(env_id(name), episode_length=7)
    assert env.spec.id == f"ctxctrl/{name}-v0"
    assert env.unwrapped.plant is ctxctrl.get_plant(name)
    env.reset(seed=3)
    steps = 0
    truncated = False
    while not truncated:
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        assert not terminated
        steps += 1
    assert steps == 7
    assert register_env(name) == env_id(name)  # idempotent


@pytest.mark.parametrize("name", CLASSES)
def test_random_policy_rollout(name):
    env = make_env(name, episode_length=30, error_scale=ctxctrl.get_plant(name).controller.e_scale)
    env.action_space.seed(0)
    obs, info = env.reset(seed=11)
    cls = env.plant
    y_d = cls.reference_model.simulate(env.reference[None], [cls.x0[cls.output_index]])[0]
    assert np.allclose(env.desired_output, y_d)
    rewards, inputs = [], []
    for k in range(30):
        assert env.observation_space.contains(obs)
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert not terminated and truncated == (k == 29)
        assert reward == pytest.approx(-(((info["y_d"] - info["y"]) / env.error_scale) ** 2))
        assert info["y_d"] == pytest.approx(y_d[k + 1]) and info["sample"] == k + 1
        rewards.append(reward)
        inputs.append(info["u_applied"])
    inputs = np.array(inputs)
    assert np.all(inputs >= cls.input_low) and np.all(inputs <= cls.input_high)
    assert np.ptp(inputs, axis=0).min() > 0  # random actions reach the plant
    assert np.all(np.array(rewards) < 0)
    with pytest.raises(RuntimeError, match="ended"):
        env.step(env.action_space.sample())


def test_seeding_draws_members_references_and_noise():
    env = make_env("cstr", episode_length=5)
    _, a = env.reset(seed=5)
    ref_a, theta_a, seed_a = env.reference.copy(), env.plants.theta.copy(), env.noise_seed
    _, b = env.reset(seed=5)
    assert np.array_equal(env.reference, ref_a) and np.array_equal(env.plants.theta, theta_a)
    assert env.noise_seed == seed_a and a["y_measured"] == b["y_measured"]
    env.reset()  # the next episode of the same generator: another member and reference
    assert not np.array_equal(env.plants.theta, theta_a) and not np.array_equal(env.reference, ref_a)
    nominal = make_env("cstr", perturbation=0.0)
    nominal.reset(seed=1)
    assert np.array_equal(nominal.plants.theta[0], nominal.plant.nominal)


def _rollout(env, policy, seed):
    obs, _ = env.reset(seed=seed)
    policy.reset()
    ys, us, xs = [], [], []
    done = False
    info = {"x": env._sim.x[0].numpy().copy()}
    while not done:
        xs.append(info["x"])
        ys.append(obs[env.observation_names.index("y")])
        action = policy(obs)
        obs, _, terminated, truncated, info = env.step(action)
        us.append(info["u_applied"])
        done = terminated or truncated
    return np.array(ys), np.array(us), np.array(xs)


def _closed_loop(env, controller):
    return ctxctrl.closed_loop(
        controller,
        env.plants,
        env.reference[: env.episode_length],
        initial=env.initial,
        noise=env.noise,
        seed=env.noise_seed,
        disturbances=env.constants,
    )


@pytest.mark.parametrize("name", CLASSES)
def test_an_episode_is_the_closed_loop_run(name):
    """The env steps the closed-loop runner's own plant: same member, reference, noise and disturbance give the
    same samples as ctxctrl.closed_loop, for the class's PID through the policy adapter."""
    env = make_env(name, episode_length=40, disturbances="random", dtype=np.float64)
    pid = ctxctrl.PID.nominal_tuned(plant=name)
    y, u, x = _rollout(env, ControllerPolicy.for_env(pid, env), seed=2)
    t = _closed_loop(env, pid)
    # equal to the float32 actions' rounding (1e-7 of the inputs' range)
    assert np.allclose(y, t.y[0], rtol=1e-6, atol=0)
    assert np.allclose(u, t.u[0], rtol=1e-6, atol=0)
    assert np.allclose(x, t.x[0], rtol=1e-6, atol=0)
    assert env.constants is not None and np.ptp(env.constants[0], axis=0).max() > 0  # a step happened


def test_the_shipped_contextual_controller_runs_as_a_policy():
    env = make_env("cstr", episode_length=50, dtype=np.float64, normalise_action=False)
    controller = ctxctrl.load_controller(plant="cstr")
    y, u, _ = _rollout(env, ControllerPolicy.for_env(controller, env), seed=4)
    t = _closed_loop(env, controller)
    assert np.allclose(y, t.y[0], atol=1e-6)
    assert np.allclose(u, t.u[0], atol=1e-3)


def test_the_oracle_nmpc_reads_the_true_plant_and_state_through_the_adapter():
    env = make_env("cstr", episode_length=20, observe=("y", "r", "x"), dtype=np.float64, noise=None)
    nmpc = ctxctrl.NMPC(5, plant="cstr")
    y, u, _ = _rollout(env, ControllerPolicy.for_env(nmpc, env), seed=6)
    t = _closed_loop(env, nmpc)
    assert np.allclose(u, t.u[0], atol=1e-4)
    assert float(t.m_rmse[0]) < 0.002


def test_normalised_observations_and_actions_give_the_same_input():
    cls = ctxctrl.get_plant("cstr")
    low, high = np.array([0.5, 300.0, 0.5]), np.array([1.0, 350.0, 1.0])
    plain = ControllerPolicy(ctxctrl.PID.nominal_tuned(plant=cls), y_index=0, r_index=2)
    scaled = ControllerPolicy(
        ctxctrl.PID.nominal_tuned(plant=cls),
        y_index=0,
        r_index=2,
        observation_bounds=(low, high),
        action_bounds=(cls.input_low, cls.input_high),
    )
    for obs in ([0.87, 320.0, 0.88], [0.89, 321.0, 0.86], [0.88, 319.0, 0.9]):
        obs = np.array(obs)
        u = plain(obs)
        a = scaled(2 * (obs - low) / (high - low) - 1)
        assert np.all(np.abs(a) <= 1)
        assert cls.input_low + (a + 1) / 2 * (cls.input_high - cls.input_low) == pytest.approx(u, abs=1e-4)


def test_a_policy_starts_a_new_episode_after_episode_length_calls():
    env = make_env("cstr", episode_length=10, noise=None, perturbation=0.0)
    policy = ControllerPolicy(ctxctrl.PID.nominal_tuned(plant="cstr"), y_index=0, r_index=1, episode_length=10)
    episodes = []
    for _ in range(2):
        obs, _ = env.reset(seed=1)  # the same episode twice; the policy is never reset by hand
        actions = []
        for _ in range(10):
            actions.append(policy(obs))
            obs, *_ = env.step(actions[-1])
        episodes.append(np.array(actions))
    assert np.array_equal(episodes[0], episodes[1])
    policy.predict(obs, episode_start=np.array([True]))
    assert policy._left == 9


@pytest.mark.parametrize(
    "settings, match",
    [
        ({"observe": ("y", "z")}, "observe"),
        ({"observe": "y"}, "observe"),
        ({"noise": "loud"}, "noise"),
        ({"disturbances": "sometimes"}, "disturbances"),
        ({"initial": "anywhere"}, "initial"),
        ({"error_scale": 0}, "error_scale"),
        ({"perturbation": 0.9}, "perturbation"),
        ({"episode_length": 0}, "episode_length"),
    ],
)
def test_bad_settings_are_refused(settings, match):
    with pytest.raises(ValueError, match=match):
        PlantEnv("cstr", **settings)


def test_bad_actions_and_options_are_refused():
    env = make_env("cstr", episode_length=3)
    with pytest.raises(RuntimeError, match="reset"):
        env.step([0.0])
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step([0.0, 1.0])
    with pytest.raises(ValueError, match="plants"):
        env.reset(options={"plants": ctxctrl.nominal_plant(plant="evaporator")})
    with pytest.raises(ValueError, match="reference"):
        env.reset(options={"reference": [0.88] * 3})


@pytest.mark.slow
def test_the_docs_rl_example_runs(capsys):
    """docs/gym.md's Stable-Baselines3 block, at a budget of 1 000 steps and on 3 test episodes."""
    pytest.importorskip("stable_baselines3")
    text = (Path(__file__).resolve().parents[1] / "docs" / "gym.md").read_text()
    code = re.search(r"<!-- rl-example -->\n```python\n(.*?)```", text, re.S).group(1)
    for before, after in (("TIMESTEPS = 20_000", "TIMESTEPS = 1_000"), ("range(1000, 1008)", "range(1000, 1003)")):
        assert before in code
        code = code.replace(before, after)
    exec(compile(code, "docs/gym.md", "exec"), {"__name__": "docs_gym"})
    printed = capsys.readouterr().out
    scores = dict(re.findall(r"^(PPO|contextual|PID fixed)\s+([0-9.]+) mol/L$", printed, re.M))
    assert set(scores) == {"PPO", "contextual", "PID fixed"}
    assert float(scores["contextual"]) < float(scores["PPO"])  # 10 episodes of PPO learn next to nothing


def _overflowing_tank():
    """A test's own class: a tank of 2 m whose largest inflow fills it past its rim in a few samples."""
    from ctxctrl.plants import Constant, ControllerDefaults, Noise, PlantClass, Signal

    return PlantClass(
        "gym_tank_test",
        "one tank with a Torricelli outflow (a test's own class)",
        states=(Signal("h", "m", 0.0, 2.0, "level", scale=0.2),),
        inputs=(Signal("q", "m3/s", 0.0, 1.0, "inflow", scale=0.1),),
        output="h",
        constants=(Constant("A", 0.5, "m2", "area"), Constant("a", 0.5, "m2.5/s", "outflow coefficient")),
        derivatives=lambda x, u, th: ((u[0] - th["a"] * x[0] ** 0.5) / th["A"],),
        ts=1.0,
        x0=(1.0,),
        setpoint_range=(0.8, 1.2),
        hold_range=(5, 10),
        reference_model=ctxctrl.ReferenceModel.tustin(0.0, 5.0, 1.0),
        perturbation=0.05,
        noise=Noise(0.0, 1e-6),
        controller=ControllerDefaults(
            e_scale=0.1, u_scale=(0.1,), kp_init=(1.0,), ki_init=(0.1,), pid_gains=((1, 0.1, 0),)
        ),
    )


def test_a_users_class_registers_and_an_episode_that_overflows_ends_charged_for_the_rest():
    tank = ctxctrl.register_plant(_overflowing_tank())
    try:
        name = register_env(tank)
        assert name == "ctxctrl/gym_tank_test-v0"
        env = gymnasium.make(name, episode_length=50, noise=None).unwrapped
        assert env.plant is tank
        env.reset(seed=0)
        for k in range(1, 51):
            _, reward, terminated, truncated, info = env.step([1.0])  # the largest inflow
            if terminated:
                break
        assert terminated and not truncated and info["diverged"] and k < 10
        assert info["x"][0] <= 2.0  # frozen inside its range
        assert reward == pytest.approx(-(info["matching_error"] ** 2) * (50 - k + 1))
        with pytest.raises(RuntimeError, match="ended"):
            env.step([0.0])
    finally:
        ctxctrl.plants.unregister(tank.name)
        gymnasium.registry.pop("ctxctrl/gym_tank_test-v0", None)


def test_a_reward_of_ones_own_and_random_starts():
    env = make_env("cstr", episode_length=5, initial="random", reward=lambda info: -abs(info["matching_error"]))
    _, info = env.reset(seed=3)
    assert env.initial.x0[0, 0] != ctxctrl.get_plant("cstr").x0[0]  # a drawn rest point
    _, reward, *_, info = env.step([0.0])
    assert reward == -abs(info["matching_error"])


def test_the_module_path_id_imports_ctxctrl_gym_itself():
    assert gymnasium.make("ctxctrl.apps.gym:ctxctrl/cstr-v0").spec.id == "ctxctrl/cstr-v0"
