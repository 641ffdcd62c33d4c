"""`ctxctrl export`: the ONNX step, run by onnxruntime alone, equals load_controller() in a closed loop."""

import json

import numpy as np
import pytest
import torch

from ctxctrl.cli import main
from ctxctrl.controllers.contextual import load_controller, save_model
from ctxctrl.model import ContextualControllerModel, ControllerConfig
from ctxctrl.plants import sample_plants
from ctxctrl.plants.evaporator import EVAPORATOR
from ctxctrl.references import random_step_references
from ctxctrl.simulate import closed_loop

ort = pytest.importorskip("onnxruntime")


class OnnxController:
    """What a user without ctxctrl writes: feed the step its own outputs back (as in the README)."""

    def __init__(self, path, meta, u_init):
        self.session = ort.InferenceSession(str(path))
        shape = meta["buffer_shape"]
        u = np.asarray(u_init, np.float32).reshape(1, 2)
        self.inputs = {
            "u_prev": u,
            "u_init": u,
            "keys": np.zeros(shape, np.float32),
            "values": np.zeros(shape, np.float32),
            "pid_sum": np.zeros((1, 1), np.float32),
            "pid_prev": np.full((1, 2), np.nan, np.float32),
            "pid_origin": np.full((1, 2), np.nan, np.float32),
            "t": np.array(0, np.int64),
        }

    def step(self, e, u_applied):
        self.inputs["e"] = np.array([e], np.float32)
        self.inputs["u_prev"] = np.asarray(u_applied, np.float32).reshape(1, 2)
        u, k, v, s, p, c = self.session.run(None, self.inputs)
        self.inputs.update(
            keys=k, values=v, pid_sum=s, pid_prev=p, pid_origin=c, t=np.array(self.inputs["t"] + 1, np.int64)
        )
        return u[0].astype(float)


@pytest.mark.parametrize("ki_schedule", [1.0, 3.0])  # fixed gains, and the integral gain scheduled
def test_exported_step_equals_the_controller_over_a_200_sample_closed_loop(tmp_path, ki_schedule):
    torch.manual_seed(0)
    config = ControllerConfig(n_layer=2, n_head=2, n_embd=8, d_mlp=16, n_ctx=30, ki_schedule=ki_schedule)
    model = ContextualControllerModel(config)
    for p in model.transformer.head.parameters():  # a Transformer that matters
        torch.nn.init.normal_(p, std=0.3)
    save_model(model, tmp_path / "c.pt")
    assert main(["export", "--checkpoint", str(tmp_path / "c.pt"), "--out", str(tmp_path / "c.onnx")]) == 0
    meta = json.loads((tmp_path / "c.json").read_text())
    plants = sample_plants(1, 0.05, seed=3)
    r = random_step_references(1, 200, seed=4)[0]
    ref = closed_loop(load_controller(tmp_path / "c.pt"), plants, r)
    ctrl = OnnxController(tmp_path / "c.onnx", meta, [191.713, 215.888])
    x = torch.tensor([[25.0, 49.743]], dtype=torch.float64)
    u_applied, us = np.array([191.713, 215.888]), []
    for k in range(200):
        u_applied = EVAPORATOR.saturate(ctrl.step(r[k] - float(x[0, 0]), u_applied))
        us.append(u_applied)
        x = EVAPORATOR.torch_step(x, torch.as_tensor(u_applied[None]), plants.torch())
    np.testing.assert_allclose(np.array(us), ref.u[0], rtol=1e-5, atol=1e-3)
    assert np.ptp(ref.u[0, :, 0]) > 1.0  # the loop moved: the comparison is not of two constants


def test_export_refuses_a_wrong_suffix_and_a_missing_checkpoint(tmp_path, capsys):
    assert main(["export", "--out", str(tmp_path / "c.bin")]) == 2
    assert ".onnx" in capsys.readouterr().err
    assert main(["export", "--checkpoint", str(tmp_path / "none.pt"), "--out", str(tmp_path / "c.onnx")]) == 2
    assert not (tmp_path / "c.onnx").exists()


def test_pt2_package_runs_with_torch_alone_and_equals_the_controller(tmp_path):
    """`ctxctrl export --out X.pt2`: the AOTInductor package, loaded by torch alone, equals load_controller()."""
    torch.manual_seed(0)
    model = ContextualControllerModel(ControllerConfig(n_layer=1, n_head=2, n_embd=8, d_mlp=16, n_ctx=10))
    for p in model.transformer.head.parameters():
        torch.nn.init.normal_(p, std=0.3)
    save_model(model, tmp_path / "c.pt")
    assert main(["export", "--checkpoint", str(tmp_path / "c.pt"), "--out", str(tmp_path / "c.pt2")]) == 0
    meta = json.loads((tmp_path / "c.json").read_text())
    assert meta["format"] == "ctxctrl-aoti-step" and meta["inputs"][0] == "e"
    step = torch._inductor.aoti_load_package(str(tmp_path / "c.pt2"))
    plants, r = sample_plants(1, 0.05, seed=3), random_step_references(1, 40, seed=4)[0]
    ref = closed_loop(load_controller(tmp_path / "c.pt"), plants, r)
    u0 = torch.tensor([[191.713, 215.888]])
    state = [
        u0,
        torch.zeros(meta["buffer_shape"]),
        torch.zeros(meta["buffer_shape"]),
        torch.zeros(1, 1),
        torch.full((1, 2), float("nan")),
        torch.full((1, 2), float("nan")),
    ]
    x, u_applied, us = torch.tensor([[25.0, 49.743]], dtype=torch.float64), u0.clone(), []
    for k in range(40):
        u, *state[1:] = step(
            torch.tensor([r[k] - float(x[0, 0])], dtype=torch.float32), u_applied, *state, torch.tensor(k)
        )
        u_applied = EVAPORATOR.saturate(u)
        us.append(u_applied[0].numpy())
        x = EVAPORATOR.torch_step(x, u_applied.double(), plants.torch())
    np.testing.assert_allclose(np.array(us), ref.u[0], rtol=1e-5, atol=1e-3)
    assert np.ptp(ref.u[0, :, 0]) > 1.0
