"""The ahead-of-time compiled controller step: equal to the eager one, cached on disk, eager on failure."""

import numpy as np
import pytest
import torch

from ctxctrl.model import compiled
from ctxctrl.controllers.contextual import ContextualController
from ctxctrl.model.transformer import ContextualControllerModel, ControllerConfig
from ctxctrl.plants import sample_plants
from ctxctrl.plants.evaporator import EVAPORATOR
from ctxctrl.sim.references import random_step_references
from ctxctrl.sim.simulate import closed_loop


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    m = ContextualControllerModel(
        ControllerConfig(plant="evaporator", n_layer=1, n_head=2, n_embd=8, d_mlp=16, n_ctx=10)
    )
    for p in m.transformer.head.parameters():  # a controller whose Transformer matters
        torch.nn.init.normal_(p, std=0.3)
    return m


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    folder = tmp_path_factory.mktemp("aoti")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv(compiled.CACHE_ENV, str(folder))
        yield folder


def test_compiled_controller_equals_the_eager_one_past_the_context(model, cache):
    """compile=True: the same step, compiled ahead of time; equal over 3 x n_ctx samples (the ring wraps)."""
    plants, r = (
        sample_plants(2, 0.05, seed=1, plant=EVAPORATOR),
        random_step_references(2, 30, seed=2, plant=EVAPORATOR),
    )
    eager = closed_loop(ContextualController(model), plants, r)
    ctrl = ContextualController(model, compile=True)
    fast = closed_loop(ctrl, plants, r)
    assert ctrl._compiled is not None and ctrl._compiled.compiled_now  # it really ran compiled
    assert np.ptp(eager.u[..., 0]) > 1.0
    np.testing.assert_allclose(fast.u, eager.u, rtol=1e-5, atol=1e-4)
    assert [p.name for p in cache.iterdir()] == [ctrl._compiled.path.name]  # one package, no temporary left


def test_a_second_controller_loads_the_package_without_compiling(model, cache, monkeypatch):
    plants, r = (
        sample_plants(2, 0.05, seed=1, plant=EVAPORATOR),
        random_step_references(2, 12, seed=3, plant=EVAPORATOR),
    )
    closed_loop(ContextualController(model, compile=True), plants, r)  # compiled (or cached by the test above)

    def refuse(*args, **kwargs):
        raise AssertionError("compiled again")

    monkeypatch.setattr(compiled, "compile_package", refuse)
    ctrl = ContextualController(model, compile=True)
    again = closed_loop(ctrl, plants, r)
    assert ctrl._compiled is not None and not ctrl._compiled.compiled_now
    np.testing.assert_allclose(again.u, closed_loop(ContextualController(model), plants, r).u, rtol=1e-5, atol=1e-4)


def test_the_package_key_follows_weights_and_batch(model):
    other = ContextualControllerModel(model.config)
    other.load_state_dict(model.state_dict())
    assert compiled.package_key(other, 1) == compiled.package_key(model, 1) != compiled.package_key(model, 2)
    with torch.no_grad():
        other.pid.kp += 1e-3
    assert compiled.package_key(other, 1) != compiled.package_key(model, 1)


def test_compiling_fails_the_eager_step_runs_with_a_notice(model, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv(compiled.CACHE_ENV, str(tmp_path))

    def broken(*args, **kwargs):
        raise RuntimeError("no C++ compiler")

    monkeypatch.setattr(compiled, "compile_package", broken)
    plants, r = (
        sample_plants(2, 0.05, seed=1, plant=EVAPORATOR),
        random_step_references(2, 12, seed=3, plant=EVAPORATOR),
    )
    ctrl = ContextualController(model, compile=True)
    traj = closed_loop(ctrl, plants, r)
    assert ctrl._compiled is None
    assert (
        "compiled controller step unavailable (RuntimeError: no C++ compiler); using eager" in capsys.readouterr().err
    )
    np.testing.assert_allclose(traj.u, closed_loop(ContextualController(model), plants, r).u, rtol=1e-6)
    assert list(tmp_path.iterdir()) == []


def test_large_batches_run_eager_with_fused_attention(model, monkeypatch):
    """Past COMPILED_MAX_BATCH the compiled step would be slower: no package is built, the eager step runs
    with the fused attention kernels, and the loop is the plain eager one's."""
    from ctxctrl.model import kv_cache
    from ctxctrl.controllers import contextual

    built = []  # batch sizes a compiled step was made for (compiled or loaded from the cache)
    monkeypatch.setattr(contextual, "CompiledStep", lambda model, batch: built.append(batch))
    ctrl = ContextualController(model, compile=True)
    plants = sample_plants(contextual.COMPILED_MAX_BATCH + 1, 0.05, seed=1, plant=EVAPORATOR)
    r = random_step_references(len(plants.theta), 30, seed=2, plant=EVAPORATOR)  # past the context: the window slides
    eager = closed_loop(ContextualController(model), plants, r)
    assert not closed_loop(ctrl, plants, r).diverged.any()
    assert built == [] and ctrl._compiled is None
    assert ctrl._state["cache"].kernels is kv_cache.compiled_kernels() is not None
    ctrl.reset(len(plants.theta))  # on the eager loop's measurements: the same inputs, sample by sample
    for k in range(r.shape[1]):
        u = ctrl.step(r[:, k], eager.y[:, k], u_prev=eager.u[:, k - 1] if k else None)
        np.testing.assert_allclose(
            np.clip(u, EVAPORATOR.input_low, EVAPORATOR.input_high), eager.u[:, k], rtol=1e-5, atol=1e-4
        )


def test_a_failing_package_mid_episode_hands_over_to_the_eager_step(model, cache, capsys):
    """The compiled step leaves the state untouched when it fails: the eager step continues the episode."""
    plants, r = (
        sample_plants(2, 0.05, seed=1, plant=EVAPORATOR),
        random_step_references(2, 25, seed=4, plant=EVAPORATOR),
    )
    ctrl = ContextualController(model, compile=True)
    ctrl.reset(2)
    run = ctrl._compiled._run
    calls = []

    def flaky(*args):
        calls.append(1)
        if len(calls) > 13:
            raise RuntimeError("package failed")
        return run(*args)

    ctrl._compiled._run = flaky
    ctrl.reset = lambda *a, **k: None  # keep this episode's state for closed_loop
    ctrl.batch_size = 2
    mixed = closed_loop(ctrl, plants, r)
    assert "package failed" in capsys.readouterr().err and ctrl._compiled is None
    np.testing.assert_allclose(mixed.u, closed_loop(ContextualController(model), plants, r).u, rtol=1e-5, atol=1e-4)
