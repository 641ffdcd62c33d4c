import os
import pickle

import numpy as np
import pytest
import torch

from ctxctrl import closed_loop, random_step_references, sample_plants
from ctxctrl.controllers.contextual import ContextualController, load_controller, save_model
from ctxctrl.model.transformer import ContextualControllerModel, ControllerConfig
from ctxctrl.plants import nominal_plant
from ctxctrl.plants.evaporator import EVAPORATOR

PAPER_X0 = EVAPORATOR.x0  # the paper's operating point (footnote 4)

TINY = dict(n_layer=1, n_head=2, n_embd=8, d_mlp=16, n_ctx=16)


@pytest.fixture
def saved(tmp_path):
    torch.manual_seed(0)
    model = ContextualControllerModel(ControllerConfig(plant="evaporator", **TINY))
    path = tmp_path / "controller.pt"
    save_model(model, path, meta={"stage": 3})
    return path, model


def test_save_load_round_trip(saved):
    path, model = saved
    ctrl = load_controller(path)
    assert isinstance(ctrl, ContextualController) and ctrl.meta["stage"] == 3  # the caller's meta, kept
    assert ctrl.meta["plant"] == "evaporator" and set(ctrl.meta["plant_fingerprint"]) == {
        "constants",
        "equations",
        "signals",
    }
    for k, v in model.state_dict().items():
        assert torch.equal(ctrl.model.state_dict()[k], v)
    assert not any(p.name.endswith(".tmp") for p in path.parent.iterdir())


def test_controller_interface_in_closed_loop_matches_the_pi_it_starts_from(saved):
    from ctxctrl import PID

    path, _ = saved
    plants = sample_plants(3, seed=1, plant=EVAPORATOR)
    r = random_step_references(3, length=40, seed=2, plant=EVAPORATOR)
    t = closed_loop(load_controller(path), plants, r)
    pi = closed_loop(PID(kp=(15.0, 0.0), ki=(5.0, 0.0), kd=(0.0, 0.0), plant=EVAPORATOR), plants, r)
    assert t.u.shape == (3, 40, 2)
    np.testing.assert_allclose(t.m_rmse, pi.m_rmse, rtol=1e-3)  # zero-initialised head: exactly the PI


def test_step_before_reset_and_bad_shapes(saved):
    ctrl = load_controller(saved[0])
    with pytest.raises(RuntimeError, match="reset"):
        ctrl.step(np.zeros(1), np.zeros(1))
    ctrl.reset(2)
    with pytest.raises(ValueError, match="shape"):
        ctrl.step(np.zeros(3), np.zeros(3))


def test_missing_truncated_corrupt_and_wrong_architecture_files(tmp_path, saved):
    path, _ = saved
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_controller(tmp_path / "nope.pt")
    cut = tmp_path / "cut.pt"
    cut.write_bytes(path.read_bytes()[:200])
    with pytest.raises(ValueError, match="cut.pt"):
        load_controller(cut)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(os.urandom(1000))
    with pytest.raises(ValueError, match="junk.pt"):
        load_controller(junk)
    data = torch.load(path, weights_only=True)
    data["config"]["n_embd"] = 16
    wrong = tmp_path / "wrong.pt"
    torch.save(data, wrong)
    with pytest.raises(ValueError, match="architecture"):
        load_controller(wrong)
    torch.save({"format": "something-else"}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a ctxctrl controller"):
        load_controller(tmp_path / "other.pt")


def test_the_shipped_controller_switched_on_at_rest_leaves_the_plant_there():
    """Nominal plant at its steady state, the set-point held there for 150 s (past the context)."""
    traj = closed_loop(
        load_controller(plant=EVAPORATOR), nominal_plant(1, plant=EVAPORATOR), np.full((1, 150), PAPER_X0[0])
    )
    assert np.abs(traj.u[0] - traj.u[0, 0]).max() < 1e-3  # kPa, kg/min (float32 rounding)
    assert np.abs(traj.y_true[0] - PAPER_X0[0]).max() < 1e-4  # %


def test_version_2_files_run_as_trained_older_ones_are_refused(tmp_path, saved):
    """Version 2 predates model.bumpless: it is read as the controller it was trained as (bumpless off)."""
    path, _ = saved
    assert load_controller(path).model.config.bumpless
    data = torch.load(path, weights_only=True)
    assert data["version"] == 3 and data["config"]["bumpless"] is True
    del data["config"]["bumpless"]
    torch.save({**data, "version": 2}, tmp_path / "v2.pt")
    assert load_controller(tmp_path / "v2.pt").model.config.bumpless is False
    torch.save({**data, "version": 1}, tmp_path / "v1.pt")
    with pytest.raises(ValueError, match="version-1 checkpoint; this ctxctrl reads versions 2 and 3"):
        load_controller(tmp_path / "v1.pt")


class _Payload:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_hostile_pickle_is_refused_without_running_it(tmp_path):
    marker = tmp_path / "pwned"
    evil = tmp_path / "evil.pt"
    with open(evil, "wb") as f:
        pickle.dump({"format": "ctxctrl-controller", "x": _Payload(str(marker))}, f, protocol=2)
    pickle.loads(evil.read_bytes())  # positive control: unpickled naively, the payload does run
    assert marker.exists()
    marker.unlink()
    with pytest.raises(ValueError, match="evil.pt"):
        load_controller(evil)
    torch.save({"format": "ctxctrl-controller", "payload": _Payload(str(marker))}, tmp_path / "evil2.pt")
    with pytest.raises(ValueError, match="evil2.pt"):
        load_controller(tmp_path / "evil2.pt")
    assert not marker.exists()


@pytest.mark.parametrize("device", ["tpu", "gpu", "cuda0", 0, None])
def test_unknown_device_names_are_refused(saved, device):
    with pytest.raises(ValueError, match="device"):
        load_controller(saved[0], device=device)


def test_cuda_is_refused_without_a_cuda_device_and_accepted_with_one(monkeypatch):
    from ctxctrl.controllers.contextual import check_device

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(ValueError, match="no CUDA device"):
        check_device("cuda:0")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    assert check_device("cuda:1") == torch.device("cuda", 1)
    with pytest.raises(ValueError, match="2 GPU"):
        check_device("cuda:2")
    assert check_device("cpu") == torch.device("cpu")


def _random_network(tmp_path):
    """A saved controller whose Transformer really contributes (random weights, not the zero-initialised PI)."""
    torch.manual_seed(1)
    model = ContextualControllerModel(ControllerConfig(plant="evaporator", **TINY))
    with torch.no_grad():
        for p in model.parameters():
            p.normal_(0.0, 0.3)
    path = tmp_path / "random.pt"
    save_model(model, path)
    return path


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device (none on this machine)")
def test_cuda_controller_runs_on_the_gpu_and_gives_the_cpu_controls(tmp_path):
    path = _random_network(tmp_path)
    cpu, gpu = load_controller(path, device="cpu"), load_controller(path, device="cuda")
    assert all(p.device.type == "cuda" for p in gpu.model.parameters())
    plants, r = (
        sample_plants(3, seed=1, plant=EVAPORATOR),
        random_step_references(3, length=40, seed=2, plant=EVAPORATOR),
    )
    a, b = closed_loop(cpu, plants, r), closed_loop(gpu, plants, r)
    assert not a.diverged.any() and not b.diverged.any()  # NaN would compare equal below
    assert isinstance(b.u, np.ndarray)  # inputs and outputs stay numpy on the host
    np.testing.assert_allclose(b.u, a.u, rtol=1e-4, atol=1e-3)  # float32 on two devices: close, not bitwise


def test_an_untrained_cstr_controller_is_the_pi_of_the_class_defaults():
    from ctxctrl import PID, plants

    cstr = plants.get("cstr")
    torch.manual_seed(0)
    assert cstr.controller.kd_init == (-3.7,)  # the class starts with a derivative on the output ...
    ctrl = ContextualController(ContextualControllerModel(ControllerConfig(plant="cstr", kd_init=(0.0,), **TINY)))
    # ... without it the untrained controller is the class's PI
    assert ctrl.plant is cstr and ctrl.model.config.n_inputs == 1
    d = cstr.controller  # normalised gains: per e_scale of error, in u_scale of input; integral per sample
    kp = d.kp_init[0] * d.u_scale[0] / d.e_scale
    ki = d.ki_init[0] * d.u_scale[0] / d.e_scale / cstr.ts
    pi = PID(kp=kp, ki=ki, kd=0.0, plant=cstr)
    members = sample_plants(3, seed=1, plant=cstr)
    r = random_step_references(3, length=40, seed=2, plant=cstr)
    t, ref = closed_loop(ctrl, members, r), closed_loop(pi, members, r)
    assert t.u.shape == (3, 40, 1) and np.ptp(t.u) > 0.1
    inside = ~t.saturated.any(axis=(1, 2))  # (the PID's anti-windup differs from the plain sum on the limits)
    assert inside.sum() >= 2
    np.testing.assert_allclose(t.u[inside], ref.u[inside], rtol=1e-6, atol=1e-4)  # float32 model
    with pytest.raises(ValueError, match="cannot run plants of the evaporator"):
        ctrl.reset(1, plants=nominal_plant(plant=EVAPORATOR))
