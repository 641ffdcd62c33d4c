"""Plant classes (ctxctrl/plants): every registered class's equations, rest points and samplers, the
evaporator's paper numbers, the CSTR's admissible members, the batch and registry checks."""

import casadi as ca
import numpy as np
import pytest
import torch

import ctxctrl
from ctxctrl import plants
from ctxctrl.plants import InitialConditions, PlantBatch, nominal_plant, sample_plants
from ctxctrl.plants.rest_points import _newton_rest_point
from ctxctrl.plants.cstr import CSTR, admissible
from ctxctrl.plants.evaporator import EVAPORATOR, derivatives

CLASSES = plants.names()
NOMINAL, PARAMETER_NAMES = EVAPORATOR.nominal, EVAPORATOR.constant_names
TH = dict(zip(PARAMETER_NAMES, NOMINAL))


def _random_states(plant, n, rng, spread=0.05):
    """States within ±spread of the class's x0 (the region its closed loops visit)."""
    return plant.x0 * (1 + rng.uniform(-spread, spread, (n, plant.n_states)))


def _random_inputs(plant, n, rng):
    return rng.uniform(plant.input_low, plant.input_high, (n, plant.n_inputs))


# ---- every class ------------------------------------------------------------------------------------------
def test_both_shipped_classes_are_registered():
    assert {"evaporator", "cstr"} <= set(CLASSES) and plants.DEFAULT == "evaporator"
    assert plants.get("evaporator") is EVAPORATOR and plants.get("cstr") is CSTR and plants.get(None) is EVAPORATOR


@pytest.mark.parametrize("name", CLASSES)
@pytest.mark.parametrize("substeps", [1, 3])
def test_torch_and_casadi_steps_agree(rng, name, substeps):
    plant, n = plants.get(name), 40
    theta = sample_plants(n, seed=3, plant=name).theta
    x, u = _random_states(plant, n, rng), _random_inputs(plant, n, rng)
    xt = plant.torch_step(torch.tensor(x), torch.tensor(u), torch.tensor(theta), substeps=substeps)
    assert xt.dtype == torch.float64
    f = plant.casadi_step(substeps=substeps)
    xc = np.stack([np.array(f(x[i], u[i], theta[i])).ravel() for i in range(n)])
    assert np.abs(xc - x).max() > 0  # the step moved the state: a real comparison
    np.testing.assert_allclose(xt.numpy(), xc, rtol=1e-6, atol=0)


@pytest.mark.parametrize("name", CLASSES)
def test_the_nominal_plant_rests_at_x0_u0(name):
    plant = plants.get(name)
    th = dict(zip(plant.constant_names, plant.nominal))
    dx = plant.derivatives(tuple(plant.x0), tuple(plant.u0), th)
    scales = np.array([s.scale for s in plant.states])
    assert np.abs(np.array(dx, dtype=float) / scales).max() < 1e-9
    x1 = plant.torch_step(torch.tensor(plant.x0[None]), torch.tensor(plant.u0[None]), nominal_plant(plant=name).torch())
    np.testing.assert_allclose(x1[0].numpy(), plant.x0, rtol=1e-9)
    ic = plant.initial_conditions(3)
    np.testing.assert_array_equal(ic.x0, np.tile(plant.x0, (3, 1)))
    np.testing.assert_array_equal(ic.u_prev, np.tile(plant.u0, (3, 1)))
    assert ic.plant is plant


@pytest.mark.parametrize("name", CLASSES)
def test_closed_form_operating_point_agrees_with_newton(rng, name):
    plant = plants.get(name)
    members = sample_plants(6, seed=11, plant=name)
    y = rng.uniform(*plant.setpoint_range, 6)
    free = {k: rng.uniform(*r, 6) for k, r in plant.free_states.items()}
    x, u = plant.operating_point(members, y, **free)
    assert x.shape == (6, plant.n_states) and u.shape == (6, plant.n_inputs)
    np.testing.assert_array_equal(x[:, plant.output_index], y)
    xn, un = _newton_rest_point(plant, members.theta, y, free)
    np.testing.assert_allclose(x, xn, rtol=1e-7)
    np.testing.assert_allclose(u, un, rtol=1e-7)
    th = {c: members.theta[:, i] for i, c in enumerate(plant.constant_names)}
    dx = np.array(plant.derivatives(tuple(x.T), tuple(u.T), th))
    assert np.abs(dx).max() < 1e-8  # a rest point indeed
    np.testing.assert_allclose(members.steady_state_input(y, **free), u)


@pytest.mark.parametrize("name", CLASSES)
def test_sampler_is_seeded_and_respects_each_constants_level(name):
    plant = plants.get(name)
    a, b = sample_plants(300, seed=7, plant=name), sample_plants(300, seed=7, plant=name)
    np.testing.assert_array_equal(a.theta, b.theta)
    assert a.plant is plant and not np.array_equal(a.theta, sample_plants(300, seed=8, plant=name).theta)
    dev = np.abs(a.relative_deviation())
    levels = plant.perturbation_levels
    assert np.all(dev <= levels + 1e-12)
    assert np.all(dev.max(0) > 0.8 * levels)  # each constant spreads over its own level
    np.testing.assert_allclose(sample_plants(3, 0.0, seed=1, plant=name).theta, nominal_plant(3, plant=name).theta)
    one = plant.constant_names[0]
    only = sample_plants(20, seed=2, only=[one], plant=name)
    moved = np.abs(only.relative_deviation()) > 0
    assert set(np.array(plant.constant_names)[moved.any(0)]) == {one}


@pytest.mark.parametrize("name", CLASSES)
def test_initial_condition_sampler_is_seeded_and_consistent(name):
    plant = plants.get(name)
    s = plants.sample_initial_conditions(30, seed=4, plant=name)
    np.testing.assert_array_equal(s.x0, plants.sample_initial_conditions(30, seed=4, plant=name).x0)
    th = dict(zip(plant.constant_names, plant.nominal))
    dx = np.array(plant.derivatives(tuple(s.x0.T), tuple(s.u_prev.T), th))
    assert np.abs(dx).max() < 1e-9
    y = s.x0[:, plant.output_index]
    lo, hi = plant.setpoint_range
    assert y.min() >= lo and y.max() <= hi and np.ptp(y) > 0.5 * (hi - lo)
    assert np.all(s.u_prev >= plant.input_low) and np.all(s.u_prev <= plant.input_high)


@pytest.mark.parametrize("name", CLASSES)
def test_plant_batch_refuses_a_wrong_width_or_sign_with_a_clear_message(name):
    plant = plants.get(name)
    n = plant.n_constants
    with pytest.raises(ValueError, match=rf"theta must have shape \(B, {n}\) with B >= 1 for the {name}; got \(2, 5\)"):
        PlantBatch(np.ones((2, 5)), plant)
    flipped = np.tile(plant.nominal, (3, 1))
    flipped[1, 0] *= -1
    with pytest.raises(ValueError, match=rf"every constant of the {name} must keep the sign .* rows \[1\]"):
        PlantBatch(flipped, plant)
    with pytest.raises(ValueError, match="finite"):
        PlantBatch(np.full((1, n), np.nan), plant)
    assert PlantBatch(np.tile(plant.nominal, (2, 1)), plant).plant is plant


@pytest.mark.parametrize(
    "build",
    [
        lambda plant: PlantBatch(plant.nominal),
        lambda plant: PlantBatch(plant.nominal, plant.name),
        lambda plant: InitialConditions(plant.x0, plant.u0),
        lambda plant: InitialConditions(plant.x0, plant.u0, None),
    ],
    ids=["batch without a class", "batch with a name", "conditions without a class", "conditions with None"],
)
def test_a_batch_or_initial_conditions_without_a_class_object_is_refused_naming_the_lookup(build):
    with pytest.raises(TypeError, match=r"PlantClass object.*ctxctrl\.plants\.get.*known: .*cstr.*evaporator"):
        build(plants.get("cstr"))


# ---- the registry -----------------------------------------------------------------------------------------
def test_register_refuses_a_duplicate_name_and_get_lists_the_known_names():
    copy = plants.PlantClass(
        "evaporator",
        "a second evaporator",
        states=EVAPORATOR.states,
        inputs=EVAPORATOR.inputs,
        output="X2",
        constants=EVAPORATOR.constants,
        derivatives=derivatives,
        ts=1.0,
        x0=EVAPORATOR.x0,
        setpoint_range=EVAPORATOR.setpoint_range,
        hold_range=EVAPORATOR.hold_range,
        reference_model=EVAPORATOR.reference_model,
        controller=EVAPORATOR.controller,
        perturbation=0.05,
        noise=EVAPORATOR.noise,
        free_states={"P2": (45.0, 55.0)},
    )
    with pytest.raises(ValueError, match="'evaporator' is a built-in plant class and cannot be replaced"):
        plants.register(copy)
    with pytest.raises(ValueError, match="built-in plant class and cannot be replaced"):
        plants.register(copy, replace=True)  # not even on purpose: a user's file cannot replace a built-in
    assert plants.get("evaporator") is EVAPORATOR
    assert plants.register(EVAPORATOR) is EVAPORATOR  # the same object again is no duplicate
    with pytest.raises(TypeError, match="PlantClass"):
        plants.register("evaporator")
    with pytest.raises(ValueError, match="unknown plant class 'nope'; known: .*cstr.*evaporator"):
        plants.get("nope")


def test_the_newton_solver_finds_the_evaporators_rest_point_without_its_closed_form():
    """Newton's default (a class without ``operating_point``) from the same equations: the same u0."""
    newton = plants.PlantClass(
        "evaporator_newton",
        "the evaporator without its closed form",
        states=EVAPORATOR.states,
        inputs=EVAPORATOR.inputs,
        output="X2",
        constants=EVAPORATOR.constants,
        derivatives=derivatives,
        ts=1.0,
        x0=EVAPORATOR.x0,
        setpoint_range=EVAPORATOR.setpoint_range,
        hold_range=EVAPORATOR.hold_range,
        reference_model=EVAPORATOR.reference_model,
        controller=EVAPORATOR.controller,
        perturbation=0.05,
        noise=EVAPORATOR.noise,
        free_states={"P2": (45.0, 55.0)},
    )
    np.testing.assert_allclose(newton.u0, EVAPORATOR.u0, rtol=1e-9)
    assert "evaporator_newton" not in plants.names()  # built, not registered


# ---- the evaporator (the paper's class) -------------------------------------------------------------------
def test_table_has_19_named_constants_with_units():
    assert len(EVAPORATOR.constants) == 19 == EVAPORATOR.n_constants
    assert len(set(PARAMETER_NAMES)) == 19
    assert all(p.unit and p.meaning for p in EVAPORATOR.constants)
    assert TH["gamma"] == 90.0 and EVAPORATOR.constant("gamma").nominal == 90.0
    with pytest.raises(ValueError, match="unknown constant 'nope' of the evaporator; allowed: a, b"):
        EVAPORATOR.constant("nope")


def test_nominal_steady_state_of_the_paper():
    """Footnote 4: X2 = 25 %, P2 = 49.743 kPa held by P100 = 191.713 kPa, F200 = 215.888 kg/min (gamma 90)."""
    dx2, dp2 = derivatives((25.0, 49.743), (191.713, 215.888), TH)
    assert abs(dx2) < 2e-5 and abs(dp2) < 2e-5
    u = nominal_plant(plant=EVAPORATOR).steady_state_input(25.0, P2=49.743)[0]
    np.testing.assert_allclose(u, [191.713, 215.888], atol=1e-2)
    np.testing.assert_allclose(EVAPORATOR.x0, [25.0, 49.743])
    np.testing.assert_allclose(EVAPORATOR.u0, [191.713, 215.888], atol=1e-2)


def test_gamma_55_would_not_be_a_steady_state():
    dx2, dp2 = derivatives((25.0, 49.743), (191.713, 215.888), dict(TH, gamma=55.0))
    assert max(abs(dx2), abs(dp2)) > 1e-2


def test_torch_step_float32_and_gradient():
    theta = torch.tensor(sample_plants(4, seed=0, plant=EVAPORATOR).theta, dtype=torch.float32)
    x = torch.tensor([[25.0, 49.743]] * 4)
    u = torch.tensor([[191.7, 215.9]] * 4, requires_grad=True)
    x1 = EVAPORATOR.torch_step(x, u, theta)
    assert x1.dtype == torch.float32
    x1[:, 0].sum().backward()
    assert torch.all(u.grad[:, 0] > 0)  # more steam raises the composition


def test_zero_cooling_flow_is_finite():
    x1 = EVAPORATOR.torch_step(
        torch.tensor([[25.0, 49.743]]), torch.tensor([[191.7, 0.0]]), nominal_plant(plant=EVAPORATOR).torch()
    )
    assert torch.isfinite(x1).all()


def test_evaporator_sampler_is_bounded_and_optionally_partial():
    a = sample_plants(100, 0.05, seed=7, plant=EVAPORATOR)
    dev = a.relative_deviation()
    assert np.abs(dev).max() <= 0.05 + 1e-12 and np.abs(dev).max() > 0.04
    only = sample_plants(20, 0.1, seed=2, only=["UA2", "h"], plant=EVAPORATOR)
    moved = np.abs(only.relative_deviation()) > 0
    assert set(np.array(PARAMETER_NAMES)[moved.any(0)]) == {"UA2", "h"}
    wide = sample_plants(200, 0.0, seed=1, levels={"UA2": 0.2}, plant=EVAPORATOR)
    dev = np.abs(wide.relative_deviation())
    i = PARAMETER_NAMES.index("UA2")
    assert dev[:, i].max() > 0.18 and dev[:, i].max() <= 0.2 and np.delete(dev, i, axis=1).max() == 0


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(n=0), "n"),
        (dict(n=2.5), "n"),
        (dict(n=3, perturbation=-0.1), "perturbation"),
        (dict(n=3, perturbation=0.9), "perturbation"),
        (dict(n=3, perturbation=float("nan")), "perturbation"),
        (dict(n=3, only=["nope"]), "unknown constant 'nope'"),
        (dict(n=3, only="UA2"), "list of constant names"),
        (dict(n=3, levels={"nope": 0.1}), "unknown constant 'nope'"),
        (dict(n=3, levels={"UA2": 0.8}), "level of UA2"),
    ],
)
def test_sampler_rejects_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        sample_plants(**kwargs, plant=EVAPORATOR)


def test_initial_conditions_paper_and_sampled_are_consistent():
    ic = plants.initial_conditions(3, plant=EVAPORATOR)
    np.testing.assert_allclose(ic.x0, [[25.0, 49.743]] * 3)
    s = plants.sample_initial_conditions(30, seed=4, P2=(48.0, 52.0), plant=EVAPORATOR)
    assert (s.x0[:, 1] >= 48).all() and (s.x0[:, 1] <= 52).all()
    dx2, dp2 = derivatives((s.x0[:, 0], s.x0[:, 1]), (s.u_prev[:, 0], s.u_prev[:, 1]), TH)
    assert np.abs(dx2).max() < 1e-9 and np.abs(dp2).max() < 1e-9
    assert (s.x0[:, 0] >= 20).all() and (s.x0[:, 0] <= 25).all()
    with pytest.raises(ValueError, match="'T' is not a free state"):
        plants.sample_initial_conditions(2, seed=0, plant="cstr", T=(300.0, 310.0))


def test_casadi_function_is_named_and_symbolic():
    f = EVAPORATOR.casadi_step()
    assert f.name() == "evaporator_step" and f.n_in() == 3
    out = f(ca.MX.sym("x", 2), ca.MX.sym("u", 2), ca.DM(NOMINAL))
    assert out.shape == (2, 1)
    assert CSTR.casadi_step().name() == "cstr_step"


def test_saturate_after_a_deployed_step_still_trains():
    """The bounds saturate caches are normal tensors even when first built in inference mode."""
    type(EVAPORATOR)._input_range.cache_clear()
    with torch.inference_mode():
        EVAPORATOR.saturate(torch.zeros(1, 2))
    u = torch.full((1, 2), 500.0, requires_grad=True)
    (EVAPORATOR.saturate(u * 0.5) - 1.0).sum().backward()  # inside the range: gradient 0.5
    assert u.grad.tolist() == [[0.5, 0.5]]


# ---- the CSTR ---------------------------------------------------------------------------------------------
def test_every_sampled_cstr_is_admissible():
    members = sample_plants(200, seed=5, plant="cstr")
    assert admissible(members).all()
    for ca_ in CSTR.setpoint_range:
        tc = members.steady_state_input(ca_)[:, 0]
        assert np.all((tc > CSTR.input_low[0]) & (tc < CSTR.input_high[0]))


def test_a_drawn_inadmissible_cstr_is_redrawn():
    """The sampler's first draw, made by hand: its inadmissible rows are dropped, the admissible kept in order,
    and the batch is topped up from the next draw."""
    n, seed = 20, 3
    half = CSTR.perturbation_levels
    top = half.max()
    rng = np.random.default_rng(seed)
    raw = PlantBatch(CSTR.nominal * (1 + rng.uniform(-top, top, (n, CSTR.n_constants)) * (half / top)), CSTR)
    keep = admissible(raw)
    assert 0 < keep.sum() < n  # some of the first draw are refused
    got = sample_plants(n, seed=seed, plant="cstr")
    assert len(got) == n and admissible(got).all()
    np.testing.assert_array_equal(got.theta[: keep.sum()], raw.theta[keep])
    for row in raw.theta[~keep]:
        assert not (got.theta == row).all(1).any()


def test_a_class_whose_members_are_never_admissible_says_so():
    never = plants.PlantClass(
        "cstr_never",
        "no admissible member",
        states=CSTR.states,
        inputs=CSTR.inputs,
        output="Ca",
        constants=CSTR.constants,
        derivatives=CSTR.derivatives,
        operating_point=CSTR._operating_point,
        admissible=lambda p: np.zeros(len(p), bool),
        ts=CSTR.ts,
        equation_time_unit_s=60.0,
        x0=CSTR.x0,
        setpoint_range=CSTR.setpoint_range,
        hold_range=CSTR.hold_range,
        reference_model=CSTR.reference_model,
        controller=CSTR.controller,
        perturbation=CSTR.perturbation,
        noise=CSTR.noise,
    )
    with pytest.raises(ValueError, match="fewer than 2 of 100 drawn plants are admissible"):
        never.sample_plants(2, seed=0)
    assert len(never.sample_plants(2, 0.0)) == 2  # the nominal plant is not drawn


def test_cstr_is_stable_with_a_negative_gain_over_its_set_point_range():
    lo, hi = CSTR.setpoint_range
    u_lo, u_hi = (nominal_plant(plant="cstr").steady_state_input(y)[0, 0] for y in (lo, hi))
    assert CSTR.input_low[0] < u_hi < u_lo < CSTR.input_high[0]  # more coolant temperature, less Ca
    x = torch.tensor([[0.8, 330.0]], dtype=torch.float64)  # PC-Gym's start
    u = torch.tensor([[CSTR.u0[0]]], dtype=torch.float64)
    for _ in range(200):  # 50 min open loop: settles at the rest point of u0
        x = CSTR.torch_step(x, u, nominal_plant(plant="cstr").torch())
    np.testing.assert_allclose(x[0].numpy(), CSTR.x0, rtol=1e-6)


def _below_the_edge():
    """Functions below the edge, each called with everything but its class (``plant``)."""
    from ctxctrl.model import checkpoint
    from ctxctrl.sim import references
    from ctxctrl.controllers import registry
    from ctxctrl.sim import trajectory
    from ctxctrl.controllers import fixed_pid, simc
    from ctxctrl.sim.disturbances import DisturbanceSchedule, constants_over_time
    from ctxctrl.evaluation.evaluate import long_run_references

    r = np.full((1, 5), 25.0)
    return {
        "check_reference": lambda plant: references.check_reference(r, plant),
        "metric_column": lambda plant: trajectory.metric_column("M-RMSE", plant),
        "constants_over_time": lambda plant: constants_over_time(EVAPORATOR.nominal[None], 3, None, plant),
        "DisturbanceSchedule": lambda plant: DisturbanceSchedule([], plant=plant),
        "shipped_checkpoint": lambda plant: checkpoint.shipped_checkpoint(plant),
        "fixed_pid": lambda plant: fixed_pid.fixed_pid(plant),
        "simc_controller": lambda plant: simc.simc_controller(plant),
        "filter_variances": lambda plant: registry.filter_variances(None, plant),
        "make_controller": lambda plant: registry.make_controller("pid", plant=plant),
        "long_run_references": lambda plant: long_run_references(1, plant=plant),
    }


@pytest.mark.parametrize("name", sorted(_below_the_edge()))
def test_below_the_edge_a_call_without_its_class_is_a_type_error_not_the_evaporator(name):
    call = _below_the_edge()[name]
    for missing in (None, "evaporator"):  # no class, or a name that should have been resolved at the edge
        with pytest.raises(TypeError, match="PlantClass object.*plants.get.*known: cstr, evaporator"):
            call(missing)
    call(EVAPORATOR)  # the object works


@pytest.mark.parametrize(
    "call",
    [
        lambda: plants.nominal_plant(2),
        lambda: plants.sample_plants(2, seed=0),
        lambda: ctxctrl.random_step_references(2, 10),
        lambda: ctxctrl.step_reference([(0, 25.0)], length=4),
        lambda: ctxctrl.PID(),
        lambda: ctxctrl.PID.nominal_tuned(),
    ],
)
def test_the_public_api_needs_its_class_named(call):
    with pytest.raises(TypeError, match="plant"):
        call()


def test_load_controller_and_nmpc_without_a_class_name_the_choices():
    with pytest.raises(TypeError, match="plant=<one of cstr, evaporator, or a PlantClass>"):
        ctxctrl.load_controller()
    with pytest.raises(TypeError, match="NMPC needs its plant class: plant=<a PlantClass or one of cstr, evaporator>"):
        ctxctrl.NMPC(5)
    assert ctxctrl.NMPC(5, EVAPORATOR.nominal_plant()).plant is EVAPORATOR  # the constants carry the class
    assert ctxctrl.load_controller(plant="cstr").plant.name == "cstr"  # a name at the public API


def test_a_controller_of_any_class_has_none_before_it_is_reset_with_plants():
    from ctxctrl.controllers import ConstantInput

    held = ConstantInput()
    with pytest.raises(ValueError, match="runs any plant class and has none yet"):
        held.plant_class
    held.reset(1, plants=EVAPORATOR.nominal_plant())
    assert held.plant_class is EVAPORATOR
