"""`ctxctrl export`: the ONNX step, run by onnxruntime alone, equals load_controller() in a closed loop."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from ctxctrl.apps import export
from ctxctrl.apps.cli import main
from ctxctrl.controllers.contextual import load_controller, save_model
from ctxctrl.model.transformer import ContextualControllerModel, ControllerConfig
from ctxctrl.plants import sample_plants
from ctxctrl.plants.evaporator import EVAPORATOR
from ctxctrl.sim.references import random_step_references
from ctxctrl.sim.simulate import closed_loop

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

    def step(self, e, u_applied, y=None):
        self.inputs["e"] = np.array([e], np.float32)
        if y is not None:  # a controller whose token observes the measured output (model.observe)
            self.inputs["observed"] = np.array([[y]], np.float32)
        self.inputs["u_prev"] = np.asarray(u_applied, np.float32).reshape(1, 2)
        u, k, v, s, p, c = self.session.run(None, self.inputs)
        self.inputs.update(
            keys=k, values=v, pid_sum=s, pid_prev=p, pid_origin=c, t=np.array(self.inputs["t"] + 1, np.int64)
        )
        return u[0].astype(float)


@pytest.mark.parametrize(  # fixed gains, the integral gain scheduled, the measured output in the token
    "ki_schedule, observe", [(1.0, ()), (3.0, ()), (1.0, ("y",))]
)
def test_exported_step_equals_the_controller_over_a_200_sample_closed_loop(tmp_path, ki_schedule, observe):
    torch.manual_seed(0)
    config = ControllerConfig(
        plant="evaporator", n_layer=2, n_head=2, n_embd=8, d_mlp=16, n_ctx=30, ki_schedule=ki_schedule, observe=observe
    )
    model = ContextualControllerModel(config)
    for p in model.transformer.head.parameters():  # a Transformer that matters
        torch.nn.init.normal_(p, std=0.3)
    if observe:  # and the observed output with it
        torch.nn.init.normal_(model.transformer.wte.weight[:, -1:], std=0.03)
    save_model(model, tmp_path / "c.pt")
    assert main(["export", "--checkpoint", str(tmp_path / "c.pt"), "--out", str(tmp_path / "c.onnx")]) == 0
    meta = json.loads((tmp_path / "c.json").read_text())
    plants = sample_plants(1, 0.05, seed=3, plant=EVAPORATOR)
    r = random_step_references(1, 200, seed=4, plant=EVAPORATOR)[0]
    ref = closed_loop(load_controller(tmp_path / "c.pt"), plants, r)
    ctrl = OnnxController(tmp_path / "c.onnx", meta, [191.713, 215.888])
    x = torch.tensor([[25.0, 49.743]], dtype=torch.float64)
    u_applied, us = np.array([191.713, 215.888]), []
    for k in range(200):
        y = float(x[0, 0])
        u_applied = EVAPORATOR.saturate(ctrl.step(r[k] - y, u_applied, y if observe else None))
        us.append(u_applied)
        x = EVAPORATOR.torch_step(x, torch.as_tensor(u_applied[None]), plants.torch())
    # float32 in both; the observed output's larger token entries carry rounding a little further (2e-5 at worst)
    np.testing.assert_allclose(np.array(us), ref.u[0], rtol=3e-5 if observe else 1e-5, atol=1e-3)
    assert np.ptp(ref.u[0, :, 0]) > 1.0  # the loop moved: the comparison is not of two constants
    assert ("observed" in [i.name for i in ctrl.session.get_inputs()]) == bool(observe)


def test_export_refuses_a_wrong_suffix_and_a_missing_checkpoint(tmp_path, capsys):
    assert main(["export", "--out", str(tmp_path / "c.bin")]) == 2
    assert ".onnx" in capsys.readouterr().err
    assert main(["export", "--checkpoint", str(tmp_path / "none.pt"), "--out", str(tmp_path / "c.onnx")]) == 2
    assert not (tmp_path / "c.onnx").exists()


def _tiny_checkpoint(path):
    """A one-block controller whose Transformer matters (its head not zero), saved at ``path``."""
    torch.manual_seed(0)
    model = ContextualControllerModel(
        ControllerConfig(plant="evaporator", n_layer=1, n_head=2, n_embd=8, d_mlp=16, n_ctx=10)
    )
    for p in model.transformer.head.parameters():
        torch.nn.init.normal_(p, std=0.3)
    save_model(model, path)
    return path


def test_pt2_package_runs_with_torch_alone_and_equals_the_controller(tmp_path):
    """`ctxctrl export --out X.pt2`: the AOTInductor package, loaded by torch alone, equals load_controller()."""
    _tiny_checkpoint(tmp_path / "c.pt")
    assert main(["export", "--checkpoint", str(tmp_path / "c.pt"), "--out", str(tmp_path / "c.pt2")]) == 0
    meta = json.loads((tmp_path / "c.json").read_text())
    assert meta["format"] == "ctxctrl-aoti-step" and meta["inputs"][0] == "e"
    step = torch._inductor.aoti_load_package(str(tmp_path / "c.pt2"))
    plants, r = (
        sample_plants(1, 0.05, seed=3, plant=EVAPORATOR),
        random_step_references(1, 40, seed=4, plant=EVAPORATOR)[0],
    )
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


@pytest.fixture
def exported(tmp_path):
    return export.export_onnx(_tiny_checkpoint(tmp_path / "c.pt"), tmp_path / "c.onnx")


def _first_u(session, meta, t):
    inputs = export.initial_onnx_state(meta, [191.713, 215.888]) | {"e": np.array([0.5], np.float32)}
    inputs["t"] = np.array(t, np.int64)
    return session.run(None, inputs)[0]


def test_the_onnx_carries_its_description_and_loads_checked_without_the_json(exported):
    """Issue 34: the metadata inside the .onnx (metadata_props), the loader the README uses."""
    described = json.loads(exported.with_suffix(".json").read_text())
    session, meta = export.load_onnx(exported)
    assert meta == described and meta["plant"]["plant"] == "evaporator"
    assert json.loads(ort.InferenceSession(str(exported)).get_modelmeta().custom_metadata_map["ctxctrl"]) == meta
    assert [i.name for i in session.get_inputs()] == meta["inputs"] == export.INPUT_NAMES
    exported.with_suffix(".json").unlink()  # the .onnx alone is complete
    assert export.load_onnx(exported)[1] == meta


def test_a_negative_sample_index_is_the_first_sample_not_nan(exported):
    session, meta = export.load_onnx(exported)
    u0 = _first_u(session, meta, 0)
    assert np.isfinite(u0).all()
    for t in (-1, -5, -(2**40)):
        np.testing.assert_array_equal(_first_u(session, meta, t), u0)
    assert "negative t" in meta["units"]["t"]


def test_a_byte_patched_onnx_is_refused(exported):
    data = bytearray(exported.read_bytes())
    graph_end = len(data) - len(
        export._metadata_bytes(json.dumps(export.check_export(exported), separators=(",", ":")))
    )
    for at in (graph_end // 3, graph_end // 2, graph_end - 1, len(data) - 3):  # weights, graph, description
        patched = bytearray(data)
        patched[at] ^= 0x01
        exported.write_bytes(bytes(patched))
        with pytest.raises(ValueError, match="export"):
            export.load_onnx(exported)
    exported.write_bytes(bytes(data))
    export.load_onnx(exported)


@pytest.mark.parametrize(
    "edit",
    [
        lambda m: m["buffer_shape"].__setitem__(3, 5),
        lambda m: m["plant"].__setitem__("plant", "cstr"),
        lambda m: m["units"].__setitem__("e", "mol/L (r - y)"),
        lambda m: m.pop("sha256"),
    ],
    ids=["buffer_shape", "plant", "units", "no hash"],
)
def test_an_edited_json_is_refused(exported, edit):
    """`check_export` hashed only the .onnx and passed an edited .json."""
    path = exported.with_suffix(".json")
    meta = json.loads(path.read_text())
    edit(meta)
    path.write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="not the description inside"):
        export.check_export(exported)
    with pytest.raises(ValueError, match="not the description inside"):
        export.load_onnx(exported)


def test_an_onnx_without_a_description_is_refused_naming_what_to_do(exported, tmp_path):
    graph = tmp_path / "bare.onnx"
    graph.write_bytes(
        export.onnx_graph(
            ContextualControllerModel(ControllerConfig(plant="evaporator", n_layer=1, n_head=2, n_embd=8))
        )
    )
    with pytest.raises(ValueError, match="holds no ctxctrl description.*ctxctrl export --out"):
        export.load_onnx(graph)
    (tmp_path / "link.onnx").symlink_to(exported)
    with pytest.raises(ValueError, match="symbolic link"):
        export.load_onnx(tmp_path / "link.onnx")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        export.load_onnx(tmp_path / "none.onnx")


def test_a_package_json_is_hashed_with_its_package(tmp_path):
    out = tmp_path / "c.pt2"
    export._write_pair(out, b"a package", {"format": "ctxctrl-aoti-step", "buffer_shape": [1, 1, 2, 10, 4]})
    assert export.check_export(out)["buffer_shape"] == [1, 1, 2, 10, 4]
    meta = json.loads(out.with_suffix(".json").read_text())
    meta["buffer_shape"][3] = 5
    out.with_suffix(".json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="SHA-256"):
        export.check_export(out)


def test_the_readme_onnx_example_runs_checked(exported, tmp_path, monkeypatch):
    """The README's ONNX loop, as printed, on an export named as there; it refuses a patched one."""
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    start = readme.index("```python\nimport numpy as np\nfrom ctxctrl.apps.export import")
    code = readme[start + len("```python\n") : readme.index("```\n", start + 10)]
    assert "load_onnx(" in code
    folder = tmp_path / "user"
    folder.mkdir()
    (folder / "controller.onnx").write_bytes(exported.read_bytes())
    monkeypatch.chdir(folder)
    scope = {}
    exec(compile(code, "README.md", "exec"), scope)
    assert np.isfinite(scope["u"]).all() and int(scope["s"]["t"]) == 200
    data = bytearray(exported.read_bytes())
    data[len(data) // 2] ^= 0x01
    (folder / "controller.onnx").write_bytes(bytes(data))
    with pytest.raises(ValueError, match="SHA-256"):
        exec(compile(code, "README.md", "exec"), {})
