import pytest
import torch

from ctxctrl.model.transformer import ContextualControllerModel, ControllerConfig, add_gain_schedule

TINY = dict(n_layer=2, n_head=2, n_embd=8, d_mlp=16, n_ctx=12)


def _model(seed=0, **kw):
    torch.manual_seed(seed)
    m = ContextualControllerModel(ControllerConfig(plant="evaporator", **{**TINY, **kw})).double()
    heads = [h for h in (m.transformer.head, m.transformer.schedule) if h is not None]
    for p in (p for head in heads for p in head.parameters()):  # leave the PI start so the Transformer matters
        torch.nn.init.normal_(p, std=0.3)
    return m


def _incremental(m, e, u0):
    state, u_prev, out = m.start(u0), u0, []
    for k in range(e.shape[1]):
        u_prev = m.step(e[:, k], u_prev, state)
        out.append(u_prev)
    return torch.stack(out, 1)


@pytest.mark.parametrize("bumpless, ki_schedule", [(True, 1.0), (False, 1.0), (True, 3.0)])
@pytest.mark.parametrize("length", [5, 12, 40])  # below, at and past the context length
def test_kv_cache_equals_full_recompute(length, bumpless, ki_schedule):
    m = _model(bumpless=bumpless, ki_schedule=ki_schedule)
    e = torch.randn(3, length, dtype=torch.float64)
    u0 = torch.tensor([[191.7, 215.9], [180.0, 200.0], [200.0, 230.0]], dtype=torch.float64)
    u_inc = _incremental(m, e, u0)
    u_prev = torch.cat([u0[:, None], u_inc[:, :-1]], 1)
    torch.testing.assert_close(u_inc, m(e, u_prev, u0), rtol=0, atol=1e-5)


def test_past_the_context_only_the_last_window_matters():
    m = _model()
    u0 = torch.tensor([[191.7, 215.9]], dtype=torch.float64)
    e = torch.randn(1, 40, dtype=torch.float64)
    e2 = e.clone()
    e2[:, :5] += 3.0  # differs only long before the window
    o1 = m.transformer(m.tokens(e, u0[:, None].expand(1, 40, 2)))
    o2 = m.transformer(m.tokens(e2, u0[:, None].expand(1, 40, 2)))
    reach = 2 * (12 - 1)  # each of the 2 layers looks n_ctx - 1 samples back
    assert torch.allclose(o1[:, 5 + reach :], o2[:, 5 + reach :])
    assert not torch.allclose(o1[:, 4 + reach], o2[:, 4 + reach])
    assert not torch.allclose(o1[:, :5], o2[:, :5])


def test_untrained_controller_is_the_initial_pi():
    torch.manual_seed(0)
    m = ContextualControllerModel(ControllerConfig(plant="evaporator", **TINY)).double()
    e = torch.randn(2, 10, dtype=torch.float64)
    u0 = torch.tensor([[191.7, 215.9]] * 2, dtype=torch.float64)
    u = _incremental(m, e, u0)
    expected_p100 = u0[:, :1] + 50.0 * (0.3 * e + 0.1 * e.cumsum(1))
    torch.testing.assert_close(u[..., 0], expected_p100)
    torch.testing.assert_close(u[..., 1], u0[:, 1:].expand(2, 10))


@pytest.mark.parametrize("ki_schedule", [1.0, 3.0])
def test_bumpless_controller_switched_on_at_rest_stays_at_rest_past_the_context(ki_schedule):
    """Zero error, the input held: every token the same, so the output never moves the plant."""
    u0 = torch.tensor([[191.7, 215.9], [150.0, 260.0]], dtype=torch.float64)
    e = torch.zeros(2, 40, dtype=torch.float64)  # 40 samples: past the 12-sample window
    at_rest = _incremental(_model(ki_schedule=ki_schedule), e, u0)
    torch.testing.assert_close(at_rest, u0[:, None].expand(2, 40, 2), rtol=0, atol=1e-9)
    bumped = _incremental(_model(bumpless=False), e, u0)  # version-2 controllers moved at switch-on
    assert (bumped - u0[:, None]).abs().max() > 1e-3


def test_bumpless_shifts_the_proportional_term_by_the_output_at_rest_only():
    """Same weights and inputs: the bumpless input differs by the constant -u_scale Kp c per episode, c the
    Transformer's output for the resting token (0, u_{-1})."""
    on, off = _model(), _model(bumpless=False)
    off.load_state_dict(on.state_dict())
    e = torch.randn(2, 20, dtype=torch.float64)
    u0 = torch.tensor([[191.7, 215.9], [150.0, 260.0]], dtype=torch.float64)
    u_prev = torch.cat([u0[:, None], u0[:, None] + torch.randn(2, 19, 2, dtype=torch.float64)], 1)
    with torch.no_grad():
        rest = on.transformer(on.tokens(torch.zeros(2, 1, dtype=torch.float64), u0[:, None]))[:, 0]
        shift = on(e, u_prev, u0) - off(e, u_prev, u0)
        torch.testing.assert_close(shift, (-on.u_scale * on.pid.kp * rest)[:, None].expand(2, 20, 2))
    assert rest.abs().min() > 1e-3  # a Transformer whose resting output matters


def test_paper_size_is_about_1e5_parameters():
    n = ContextualControllerModel(ControllerConfig(plant="evaporator")).num_parameters()
    assert 0.9e5 < n < 1.1e5


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(n_layer=0), "n_layer"),
        (dict(n_embd=10, n_head=4), "multiple"),
        (dict(e_scale=0), "e_scale"),
        (dict(u_scale=(1.0,)), "u_scale"),
        (dict(kp_init=(float("nan"), 0)), "kp_init"),
        (dict(bumpless="yes"), "bumpless"),
        (dict(ki_schedule=0.5), "ki_schedule"),
        (dict(ki_schedule=100.0), "ki_schedule"),
    ],
)
def test_config_rejects_bad_values(kw, match):
    with pytest.raises(ValueError, match=match):
        ControllerConfig(plant="evaporator", **kw)


def test_a_config_built_in_python_names_its_class_and_one_read_from_an_old_file_is_the_evaporators():
    from ctxctrl import plants

    with pytest.raises(TypeError, match="plant"):
        ControllerConfig(**TINY)  # no default class
    with pytest.raises(ValueError, match="model.plant must be the plant class"):
        ControllerConfig(plant=None, **TINY)  # not the evaporator either
    assert ControllerConfig(plant=plants.get("cstr"), **TINY).plant == "cstr"  # a class object, kept by its name
    old = ControllerConfig(plant="evaporator", **TINY).to_dict()
    del old["plant"]  # a checkpoint written before the field: every one was the evaporator's
    assert ControllerConfig.from_dict(old).plant == "evaporator"
    assert ControllerConfig.from_checked_dict(old).plant == "evaporator"


def test_config_round_trip_and_unknown_keys():
    c = ControllerConfig(plant="evaporator", **TINY)
    assert ControllerConfig.from_dict(c.to_dict()) == c
    with pytest.raises(ValueError, match="unknown model setting"):
        ControllerConfig.from_dict({"n_layers": 3})


@pytest.mark.parametrize("slots", [12, 16, 40])  # the ring wraps (12, 16) or holds the whole sequence (40)
def test_ring_buffer_cache_any_length_equals_full_recompute(slots):
    m = _model()
    e = torch.randn(2, 37, dtype=torch.float64)
    u0 = torch.tensor([[191.7, 215.9], [180.0, 200.0]], dtype=torch.float64)
    state, u_prev, out = m.start(u0, slots=slots), u0, []
    with torch.no_grad():
        for k in range(e.shape[1]):
            u_prev = m.step(e[:, k], u_prev, state)
            out.append(u_prev)
        u_inc = torch.stack(out, 1)
        u_prev = torch.cat([u0[:, None], u_inc[:, :-1]], 1)
        torch.testing.assert_close(u_inc, m(e, u_prev, u0), rtol=0, atol=1e-5)


def test_cache_too_short_for_backpropagation_is_refused():
    m = _model()
    state = m.start(torch.tensor([[191.7, 215.9]], dtype=torch.float64))  # 12 slots (n_ctx)
    u, us = state["u_init"], []
    for k in range(13):
        u = m.step(torch.ones(1, dtype=torch.float64), u, state)
        us.append(u)
    with pytest.raises(RuntimeError, match="slots >= the episode length"):
        torch.stack(us).sum().backward()


def test_closed_loop_gradient_through_the_cache_is_exact():
    """The hand-written attention backward (gradient buffers) against finite differences, closed loop."""
    m = _model()
    u0 = torch.tensor([[191.7, 215.9], [185.0, 210.0]], dtype=torch.float64)

    def loop(e0, w):  # the next error depends on the last input: a closed loop through the cache
        state, u, e, out = m.start(u0, slots=20), u0, e0, []
        for k in range(15):
            u = m.step(e, u, state)
            e = e0 * 0.5 + (u - u0) @ w
            out.append(u)
        return torch.stack(out, 1)

    e0 = torch.randn(2, dtype=torch.float64, requires_grad=True)
    w = (1e-2 * torch.randn(2, dtype=torch.float64)).requires_grad_()
    assert torch.autograd.gradcheck(loop, (e0, w), eps=1e-6, atol=1e-6)
    params = [p for p in m.parameters()]
    g_cache = torch.autograd.grad(loop(e0, w).pow(2).sum(), params)
    # the same loop with the teacher-forced model re-run over the prefix each sample (plain autograd)
    e, u, us = e0, u0, []
    es, u_prevs = [], [u0]
    for k in range(15):
        es.append(e)
        u = m(torch.stack(es, 1), torch.stack(u_prevs, 1), u0)[:, -1]
        u_prevs.append(u)
        e = e0 * 0.5 + (u - u0) @ w
        us.append(u)
    g_full = torch.autograd.grad(torch.stack(us, 1).pow(2).sum(), params)
    for a, b in zip(g_cache, g_full):
        torch.testing.assert_close(a, b, rtol=1e-7, atol=1e-9)


def test_fused_attention_stays_compiled_across_many_window_patterns():
    """Each pattern of the window (batch or width 1, all slots or a slice, another slot count) compiles a
    graph of its own; more than dynamo's default 8 of them still run compiled, with eager's results."""
    from torch._dynamo.utils import counters

    from ctxctrl.model.kv_cache import cached_attention, compiled_kernels

    kernels = compiled_kernels()
    assert kernels is not None
    torch.manual_seed(0)
    before = sum(counters["unimplemented"].values())
    for b, slots, lo, hi in [
        (1, 4, 0, 1),
        (1, 4, 0, 3),
        (1, 4, 0, 4),
        (1, 6, 2, 6),
        (3, 4, 0, 1),
        (3, 4, 0, 3),
        (3, 4, 0, 4),
        (3, 6, 2, 6),
        (3, 7, 0, 7),
        (5, 9, 3, 8),
    ]:
        buf = torch.randn(2, b, 2, slots, 4)
        q, bias = torch.randn(b, 2, 4), torch.randn(2, slots)[:, lo:hi]
        k, v = buf[0, :, :, lo:hi], buf[1, :, :, lo:hi]
        torch.testing.assert_close(kernels.forward(q, k, v, bias, 0.5), cached_attention(q, k, v, bias, 0.5))
    assert sum(counters["unimplemented"].values()) == before  # no pattern fell back for the recompile limit


def test_config_takes_its_scales_and_sizes_from_the_plant_class():
    from ctxctrl import plants

    evap, cstr = plants.get("evaporator"), plants.get("cstr")
    c = ControllerConfig(plant="evaporator", **TINY)
    assert c.plant == "evaporator" and c.plant_class is evap and c.n_inputs == 2
    assert c.u_nominal == tuple(evap.u0) and c.u_scale == evap.controller.u_scale
    assert c.kp_init == evap.controller.kp_init and c.kd_init == (0.0, 0.0)
    k = ControllerConfig(plant="cstr", **TINY)
    assert k.plant_class is cstr and k.n_inputs == 1 and k.e_scale == cstr.controller.e_scale
    assert k.u_nominal == tuple(cstr.u0) and k.ki_init == cstr.controller.ki_init
    assert ControllerConfig.from_dict(k.to_dict()) == k
    m = ContextualControllerModel(k)
    assert m.transformer.wte.in_features == 2 and m.transformer.head.out_features == 1  # token 1 + n_u, n_u heads
    assert m.pid.kp.shape == (1,)
    u0 = torch.tensor([cstr.u0] * 2, dtype=torch.float32)
    e = torch.full((2, 6), 0.01)
    state, out = m.start(u0), []
    for i in range(6):
        out.append(m.step(e[:, i], u0, state))
    assert torch.stack(out, 1).shape == (2, 6, 1)
    with pytest.raises(ValueError, match=r"model.kp_init must be 1 finite numbers \(Tc\)"):
        ControllerConfig(plant="cstr", kp_init=(0.3, 0.0))
    with pytest.raises(ValueError, match="unknown plant class 'nope'"):
        ControllerConfig(plant="nope")


def test_a_zero_schedule_controls_exactly_as_the_unscheduled_model():
    """add_gain_schedule: the schedule channel starts at zero, so the factor is 1 at every sample."""
    m = _model()
    scheduled = add_gain_schedule(m, 4.0)
    assert scheduled.config.ki_schedule == 4.0 and scheduled.transformer.schedule.out_features == 1
    e = torch.randn(2, 30, dtype=torch.float64)
    u0 = torch.tensor([[191.7, 215.9], [150.0, 260.0]], dtype=torch.float64)
    torch.testing.assert_close(_incremental(scheduled, e, u0), _incremental(m, e, u0), rtol=0, atol=1e-9)
    with pytest.raises(ValueError, match="schedules its integral gain already"):
        add_gain_schedule(scheduled, 2.0)


@pytest.mark.parametrize("g, factor", [(50.0, 4.0), (-50.0, 0.25)])
def test_the_schedule_scales_each_integral_increment_within_its_range(g, factor):
    """A saturated schedule channel: the integral term is Ki R^±1 sum(ẽ), the rest of the layer unchanged."""
    m = add_gain_schedule(_model(), 4.0)
    with torch.no_grad():
        m.transformer.schedule.bias.fill_(g)
    base = _model()
    e = torch.randn(2, 20, dtype=torch.float64)
    u0 = torch.tensor([[191.7, 215.9], [150.0, 260.0]], dtype=torch.float64)
    u_prev = u0[:, None] + torch.randn(2, 20, 2, dtype=torch.float64)  # the same tokens for both
    extra = m.u_scale * m.pid.ki * (factor - 1.0) * e.cumsum(1)[..., None]  # (B, T, n_u)
    with torch.no_grad():
        torch.testing.assert_close(m(e, u_prev, u0), base(e, u_prev, u0) + extra)


def test_a_scheduled_loop_is_still_offset_free():
    """Whatever the schedule, a steady state forces Ki m ẽ = 0 with m > 0: the integral state stops moving only
    at zero error (a constant error keeps it, and the input, moving)."""
    m = add_gain_schedule(_model(), 4.0)
    with torch.no_grad():
        m.transformer.schedule.bias.fill_(-50.0)  # the smallest factor, 1/4
    e = torch.full((1, 30), 0.2, dtype=torch.float64)
    u0 = torch.tensor([[191.7, 215.9]], dtype=torch.float64)
    with torch.no_grad():  # every token (0.2, u0): a constant output o, so only the integral moves the input
        u = m(e, u0[:, None].expand(1, 30, 2), u0)
    ramp = torch.diff(u[0, :, 0])
    torch.testing.assert_close(ramp, torch.full_like(ramp, float(50.0 * m.pid.ki[0] * 0.25 * 0.2)))


def _incremental_observed(m, e, y, u0):
    state, u_prev, out = m.start(u0), u0, []
    for k in range(e.shape[1]):
        u_prev = m.step(e[:, k], u_prev, state, y[:, k, None])
        out.append(u_prev)
    return torch.stack(out, 1)


@pytest.mark.parametrize("length", [5, 40])  # below and past the context length
def test_observed_output_kv_cache_equals_full_recompute(length):
    m = _model(observe=("y",))
    with torch.no_grad():
        torch.nn.init.normal_(m.transformer.wte.weight, std=0.3)  # the observed column matters
    e = torch.randn(3, length, dtype=torch.float64)
    y = 25.0 + torch.randn(3, length, dtype=torch.float64)
    u0 = torch.tensor([[191.7, 215.9], [180.0, 200.0], [200.0, 230.0]], dtype=torch.float64)
    u_inc = _incremental_observed(m, e, y, u0)
    u_prev = torch.cat([u0[:, None], u_inc[:, :-1]], 1)
    torch.testing.assert_close(u_inc, m(e, u_prev, u0, y[..., None]), rtol=0, atol=1e-5)
    y2 = y.clone()
    y2[:, 1:] += 1.0  # the same errors at another operating point: another input
    assert not torch.allclose(_incremental_observed(m, e, y2, u0)[:, 1:], u_inc[:, 1:])


def test_observed_output_token_and_its_normalisation():
    m = _model(observe=("y",))
    assert m.config.token_width == 4 and m.config.obs_nominal == (25.0,) and m.config.obs_scale == (1.0,)
    tok = m.float().tokens(torch.tensor([0.5]), torch.tensor([[191.713, 215.888]]), torch.tensor([[23.0]]))
    torch.testing.assert_close(tok[0, [0, 3]], torch.tensor([0.5, -2.0]))
    with pytest.raises(ValueError, match="pass obs"):
        m.tokens(torch.tensor([0.5]), torch.tensor([[191.7, 215.9]]))
    for bad in (("T",), ("y", "y")):
        with pytest.raises(ValueError, match="model.observe"):
            ControllerConfig(plant="evaporator", **TINY, observe=bad)


def test_observed_output_at_rest_stays_at_rest():
    m = _model(observe=("y",))
    with torch.no_grad():
        torch.nn.init.normal_(m.transformer.wte.weight, std=0.3)
    u0 = torch.tensor([[191.7, 215.9]], dtype=torch.float64)
    e = torch.zeros(1, 30, dtype=torch.float64)
    y = torch.full((1, 30), 22.0, dtype=torch.float64)  # at rest away from the nominal output
    torch.testing.assert_close(_incremental_observed(m, e, y, u0), u0[:, None].expand(1, 30, 2))


def test_add_observed_keeps_the_loop_exactly():
    from ctxctrl.model.transformer import add_observed

    m = _model()
    obs = add_observed(m, ("y",))
    e = torch.randn(2, 20, dtype=torch.float64)
    y = 25.0 + torch.randn(2, 20, dtype=torch.float64)
    u0 = torch.tensor([[191.7, 215.9]] * 2, dtype=torch.float64)
    torch.testing.assert_close(_incremental_observed(obs, e, y, u0), _incremental(m, e, u0))
    assert obs.transformer.wte.weight.shape[1] == m.transformer.wte.weight.shape[1] + 1
    with pytest.raises(ValueError, match="observes"):
        add_observed(obs, ("y",))
