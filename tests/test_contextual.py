import os
import pickle

import numpy as np
import pytest
import torch

from ctxctrl import closed_loop, random_step_references, sample_plants
from ctxctrl.controllers.contextual import ContextualController, load_controller, save_model
from ctxctrl.model import ContextualControllerModel, ControllerConfig

TINY = dict(n_layer=1, n_head=2, n_embd=8, d_mlp=16, n_ctx=16)


@pytest.fixture
def saved(tmp_path):
    torch.manual_seed(0)
    model = ContextualControllerModel(ControllerConfig(**TINY))
    path = tmp_path / "controller.pt"
    save_model(model, path, meta={"stage": 3})
    return path, model


def test_save_load_round_trip(saved):
    path, model = saved
    ctrl = load_controller(path)
    assert isinstance(ctrl, ContextualController) and ctrl.meta == {"stage": 3}
    for k, v in model.state_dict().items():
        assert torch.equal(ctrl.model.state_dict()[k], v)
    assert not any(p.name.endswith(".tmp") for p in path.parent.iterdir())


def test_controller_interface_in_closed_loop_matches_the_pi_it_starts_from(saved):
    from ctxctrl import PID

    path, _ = saved
    plants = sample_plants(3, seed=1)
    r = random_step_references(3, length=40, seed=2)
    t = closed_loop(load_controller(path), plants, r)
    pi = closed_loop(PID(kp=(15.0, 0.0), ki=(5.0, 0.0)), plants, r)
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


def test_device_is_checked_and_cpu_gives_the_same_controls(saved):
    path, _ = saved
    from ctxctrl.controllers.contextual import check_device

    with pytest.raises(ValueError, match="device"):
        load_controller(path, device="tpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="no CUDA device"):
            check_device("cuda")
    a, b = load_controller(path), load_controller(path, device="cpu")
    a.reset(2)
    b.reset(2)
    r, y = np.array([24.0, 22.0]), np.array([25.0, 21.5])
    np.testing.assert_array_equal(a.step(r, y), b.step(r, y))
