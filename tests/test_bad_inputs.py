"""The bad-input catalogue (issue "Reliability"): every row is a distinct bad input to the library, the CLI
or the dashboard's run launcher; each must raise a clear error naming what was wrong and what is allowed,
and leave no file behind. The README's Reliability section quotes the number of rows."""

import json
import os
import pickle

import numpy as np
import pytest
import torch

import ctxctrl
from ctxctrl.evaluation import folder as evaluation_folder
from ctxctrl.evaluation import evaluate
from ctxctrl.controllers import registry
from ctxctrl.apps import export
from ctxctrl.core import safe_io
from ctxctrl.training import run_folder
from ctxctrl.training import jobs as training_jobs
from ctxctrl.core import validation
from ctxctrl.training.config import load_config
from ctxctrl.model.checkpoint import shipped_checkpoints_dir
from ctxctrl.apps.cli import main as cli_main
from ctxctrl.controllers.contextual import load_controller, save_model
from ctxctrl.sim.disturbances import schedule_from_table
from ctxctrl.model.transformer import ContextualControllerModel, ControllerConfig
from ctxctrl.plants import InitialConditions, PlantBatch
from ctxctrl.plants.evaporator import EVAPORATOR

P = ctxctrl.sample_plants(2, seed=0, plant=EVAPORATOR)
R = np.full(20, 23.0)


def _closed(**kw):
    args = dict(controller=ctxctrl.PID(plant=EVAPORATOR), plants=P, reference=R)
    args.update(kw)
    return ctxctrl.closed_loop(**args)


class _Hostile:
    def __reduce__(self):
        return (os.system, ("touch pwned-marker",))


def _checkpoint_file(tmp, kind):
    path = tmp / f"{kind}.pt"
    if kind == "missing":
        return path
    torch.manual_seed(0)
    good = tmp / "good.pt"
    save_model(
        ContextualControllerModel(ControllerConfig(plant="evaporator", n_layer=1, n_head=2, n_embd=8, d_mlp=16)), good
    )
    if kind == "truncated":
        path.write_bytes(good.read_bytes()[:300])
    elif kind == "corrupt":
        path.write_bytes(b"\x00garbage" * 100)
    elif kind == "wrong-architecture":
        data = torch.load(good, weights_only=True)
        data["model"]["transformer.wte.weight"] = torch.zeros(4, 4)
        torch.save(data, path)
    elif kind == "hostile":
        path.write_bytes(pickle.dumps({"format": "ctxctrl-controller", "x": _Hostile()}, protocol=2))
    elif kind == "empty":
        path.write_bytes(b"")
    elif kind == "fifo":
        os.mkfifo(path)
    elif kind.startswith("meta-"):  # issue 26: meta = 5, [1, 2, 3], meta.stages = 5, ...
        data = torch.load(good, weights_only=True)
        data["meta"] = {
            "meta-5": 5,
            "meta-list": [1, 2, 3],
            "meta-stages-5": {"stages": 5},
            "meta-plant-5": {"plant": 5},
            "meta-signals-str": {"signals": "x"},
            "meta-deep": {"x": [[[[[[[[[[[1]]]]]]]]]]]},
        }[kind]
        torch.save(data, path)
    elif kind in ("int64-weights", "nan-weights", "huge-weights", "huge-config", "inf-e_scale"):
        data = torch.load(good, weights_only=True)
        key = "transformer.wte.weight" if "transformer.wte.weight" in data["model"] else next(iter(data["model"]))
        if kind == "int64-weights":
            data["model"][key] = data["model"][key].to(torch.int64)
        elif kind == "nan-weights":
            data["model"][key] = data["model"][key] * float("nan")
        elif kind == "huge-weights":
            data["model"][key] = data["model"][key] + 1e30
        elif kind == "huge-config":
            data["config"]["n_layer"] = 10**7
        else:
            data["config"]["e_scale"] = float("inf")
        torch.save(data, path)
    return path


def _scenario(data: bytes):
    """The dashboard's scenario reader (the upload callback's), its errors raised as the page shows them."""
    from ctxctrl.apps.dashboard.scenario import scenario_from_json

    errors = scenario_from_json(data, EVAPORATOR).errors
    if errors:
        raise ValueError("; ".join(errors))


def _very_deep_checkpoint(tmp, where: str):
    """A good checkpoint whose ``meta`` (or its config's ``u_nominal``) is a list nested 20 000 deep."""
    import sys

    data = torch.load(_checkpoint_file(tmp, "good"), weights_only=True)
    deep = []
    for _ in range(20_000):
        deep = [deep]
    if where == "meta":
        data["meta"] = {"stages": deep}
    else:
        data["config"]["u_nominal"] = deep
    path = tmp / f"deep-{where}.pt"
    limit = sys.getrecursionlimit()
    sys.setrecursionlimit(100_000)  # torch.save pickles recursively
    try:
        torch.save(data, path)
    finally:
        sys.setrecursionlimit(limit)
    return path


def _torch_hostile(tmp):
    """A torch archive (passes the zip check) whose pickle asks for os.system."""
    path = tmp / "hostile-torch.pt"
    torch.save({"format": "ctxctrl-controller", "x": _Hostile()}, path)
    return path


def _edited_export(tmp, patch: bool = False):
    """An ONNX export of a tiny controller whose .json says another buffer shape, or whose graph has a byte
    flipped (``patch``)."""
    out = export.export_onnx(_checkpoint_file(tmp, "good"), tmp / "x.onnx")
    if patch:
        data = bytearray(out.read_bytes())
        data[len(data) // 2] ^= 0x01
        out.write_bytes(bytes(data))
    else:
        meta = json.loads(out.with_suffix(".json").read_text())
        meta["buffer_shape"][3] += 1
        out.with_suffix(".json").write_text(json.dumps(meta))
    return out


# (id, call, expected exception, words the message must contain)
LIBRARY = [
    ("reference NaN", lambda t: _closed(reference=np.full(20, np.nan)), ValueError, "finite"),
    ("reference inf", lambda t: _closed(reference=np.r_[np.full(19, 23.0), np.inf]), ValueError, "finite"),
    ("reference empty", lambda t: _closed(reference=[]), ValueError, "shape"),
    ("reference 3-D", lambda t: _closed(reference=np.ones((2, 2, 2))), ValueError, "shape"),
    ("reference rows vs plants", lambda t: _closed(reference=np.full((3, 20), 23.0)), ValueError, "cannot serve"),
    ("reference level above 100 %", lambda t: _closed(reference=np.full(20, 130.0)), ValueError, "[0, 100] % (X2)"),
    ("reference level negative", lambda t: _closed(reference=np.full(20, -1.0)), ValueError, "[0, 100] % (X2)"),
    ("step rows empty", lambda t: ctxctrl.step_reference([], plant=EVAPORATOR), ValueError, "empty"),
    (
        "step rows unsorted",
        lambda t: ctxctrl.step_reference([(0, 22), (50, 23), (30, 21)], plant=EVAPORATOR),
        ValueError,
        "increasing",
    ),
    (
        "step rows overlapping",
        lambda t: ctxctrl.step_reference([(0, 22), (30, 23), (30, 21)], plant=EVAPORATOR),
        ValueError,
        "duplicate",
    ),
    ("step first time not 0", lambda t: ctxctrl.step_reference([(10, 22)], plant=EVAPORATOR), ValueError, "time 0"),
    (
        "step time past the episode",
        lambda t: ctxctrl.step_reference([(0, 22), (200, 23)], plant=EVAPORATOR),
        ValueError,
        "below the episode's end",
    ),
    (
        "step time fractional",
        lambda t: ctxctrl.step_reference([(0, 22), (10.5, 23)], plant=EVAPORATOR),
        ValueError,
        "whole samples",
    ),
    ("step level NaN", lambda t: ctxctrl.step_reference([(0, float("nan"))], plant=EVAPORATOR), ValueError, "finite"),
    (
        "perturbation negative",
        lambda t: ctxctrl.sample_plants(3, -0.01, plant=EVAPORATOR),
        ValueError,
        ">= 0 and <= 0.5",
    ),
    (
        "perturbation above 50 %",
        lambda t: ctxctrl.sample_plants(3, 0.8, plant=EVAPORATOR),
        ValueError,
        ">= 0 and <= 0.5",
    ),
    (
        "perturbation NaN",
        lambda t: ctxctrl.sample_plants(3, float("nan"), plant=EVAPORATOR),
        ValueError,
        "perturbation",
    ),
    ("zero plants", lambda t: ctxctrl.sample_plants(0, plant=EVAPORATOR), ValueError, ">= 1"),
    ("unknown constant", lambda t: ctxctrl.sample_plants(3, only=["gama"], plant=EVAPORATOR), ValueError, "allowed"),
    ("plant constants wrong shape", lambda t: PlantBatch(np.ones((2, 7)), EVAPORATOR), ValueError, "shape"),
    ("plant constant negative", lambda t: PlantBatch(-EVAPORATOR.nominal, EVAPORATOR), ValueError, "keep the sign"),
    (
        "initial input out of range",
        lambda t: InitialConditions([[25, 50]], [[500, 200]], EVAPORATOR),
        ValueError,
        "[0, 400]",
    ),
    ("noise variance negative", lambda t: ctxctrl.Noise(process_var=-0.1), ValueError, ">= 0"),
    ("noise variance inf", lambda t: ctxctrl.Noise(measurement_var=float("inf")), ValueError, "finite"),
    (
        "open-loop input out of range",
        lambda t: ctxctrl.open_loop(P, np.full((5, 2), 450.0)),
        ValueError,
        "P100 in [0, 400] kPa",
    ),
    ("RK4 sub-steps zero", lambda t: _closed(substeps=0), ValueError, "substeps"),
    ("NMPC horizon zero", lambda t: ctxctrl.NMPC(0, plant=EVAPORATOR), ValueError, "horizon"),
    ("NMPC horizon negative", lambda t: ctxctrl.NMPC(-5, plant=EVAPORATOR), ValueError, "horizon"),
    ("unknown controller name", lambda t: registry.parse_controller_name("lqr"), ValueError, "allowed"),
    (
        "checkpoint missing",
        lambda t: load_controller(_checkpoint_file(t, "missing")),
        FileNotFoundError,
        "does not exist",
    ),
    ("checkpoint empty", lambda t: load_controller(_checkpoint_file(t, "empty")), ValueError, "empty.pt"),
    ("checkpoint truncated", lambda t: load_controller(_checkpoint_file(t, "truncated")), ValueError, "truncated.pt"),
    ("checkpoint corrupt", lambda t: load_controller(_checkpoint_file(t, "corrupt")), ValueError, "corrupt.pt"),
    (
        "checkpoint wrong architecture",
        lambda t: load_controller(_checkpoint_file(t, "wrong-architecture")),
        ValueError,
        "architecture",
    ),
    (
        "checkpoint carrying a pickle payload",
        lambda t: load_controller(_checkpoint_file(t, "hostile")),
        ValueError,
        "hostile.pt",
    ),
    (
        "checkpoint with int64 weights",
        lambda t: load_controller(_checkpoint_file(t, "int64-weights")),
        ValueError,
        "float32 or float64",
    ),
    ("checkpoint with NaN weights", lambda t: load_controller(_checkpoint_file(t, "nan-weights")), ValueError, "NaN"),
    (
        "checkpoint with 1e30 weights",
        lambda t: load_controller(_checkpoint_file(t, "huge-weights")),
        ValueError,
        "beyond",
    ),
    (
        "checkpoint config n_layer=1e7",
        lambda t: load_controller(_checkpoint_file(t, "huge-config")),
        ValueError,
        "[1, 64]",
    ),
    (
        "checkpoint config e_scale=inf",
        lambda t: load_controller(_checkpoint_file(t, "inf-e_scale")),
        ValueError,
        "e_scale",
    ),
    (
        "checkpoint that is a FIFO (never waits)",
        lambda t: load_controller(_checkpoint_file(t, "fifo")),
        ValueError,
        "not a regular file",
    ),
    (
        "checkpoint meta = 5",
        lambda t: load_controller(_checkpoint_file(t, "meta-5")),
        ValueError,
        "meta must be a table",
    ),
    (
        "checkpoint meta = [1, 2, 3]",
        lambda t: load_controller(_checkpoint_file(t, "meta-list")),
        ValueError,
        "meta must be a table",
    ),
    (
        "checkpoint meta.stages = 5",
        lambda t: load_controller(_checkpoint_file(t, "meta-stages-5")),
        ValueError,
        "meta.stages must be a list",
    ),
    (
        "checkpoint meta.plant = 5",
        lambda t: load_controller(_checkpoint_file(t, "meta-plant-5")),
        ValueError,
        "meta.plant",
    ),
    (
        "checkpoint meta.signals a string",
        lambda t: load_controller(_checkpoint_file(t, "meta-signals-str")),
        ValueError,
        "meta.signals",
    ),
    (
        "checkpoint meta nested 11 deep",
        lambda t: load_controller(_checkpoint_file(t, "meta-deep")),
        ValueError,
        "meta.x",
    ),
    (
        "rollout 64 layers x 64 heads x 256 x 10000 x 10 episodes",
        lambda t: validation.check_rollout_memory(
            ControllerConfig(plant="evaporator", n_layer=64, n_head=64, n_embd=256, n_ctx=10_000), 10
        ),
        ValueError,
        "MAX_MEMORY_BYTES",
    ),
    (
        "setting batch 16384 x episode_length 10000",
        lambda t: load_config(None, ["batch_size=16384", "episode_length=10000"]),
        ValueError,
        "batch_size x episode_length",
    ),
    ("setting run_stages empty", lambda t: load_config(None, ['run_stages=""']), ValueError, "run_stages"),
    (
        "run log that is a FIFO (never waits)",
        lambda t: (os.mkfifo(t / "log.jsonl"), run_folder.read_log(t / "log.jsonl")),
        ValueError,
        "not a regular file",
    ),
    (
        "run log that is a link",
        lambda t: ((t / "log.jsonl").symlink_to(t / "afile"), run_folder.read_log(t / "log.jsonl")),
        ValueError,
        "symbolic link",
    ),
    (
        "JSON nested 100000 deep",
        lambda t: safe_io.parse_json("[" * 100_000 + "]" * 100_000),
        ValueError,
        "nests deeper",
    ),
    ("JSON number 1e400", lambda t: safe_io.parse_json('{"loss": 1e400}'), ValueError, "float range"),
    ("JSON integer of 401 digits", lambda t: safe_io.parse_json('{"iter": ' + "9" * 401 + "}"), ValueError, "digits"),
    ("JSON NaN", lambda t: safe_io.parse_json('{"loss": NaN}'), ValueError, "not a finite number"),
    ("evaluation folder ''", lambda t: evaluation_folder.check_out(""), ValueError, "not a folder name"),
    ("evaluation folder '.'", lambda t: evaluation_folder.check_out("."), ValueError, "not a folder name"),
    ("evaluation folder holding a .git", lambda t: evaluation_folder.check_out(t / "project"), ValueError, ".git"),
    (
        "export beside a foreign .json",
        lambda t: export.export_onnx(None, t / "list.onnx"),
        ValueError,
        "not part of a ctxctrl export",
    ),
    (
        "write through a link",
        lambda t: ((t / "link.txt").symlink_to(t / "afile"), safe_io.atomic_write_text(t / "link.txt", "x")),
        ValueError,
        "symbolic link",
    ),
    ("robustness levels repeated", lambda t: evaluate.check_levels([0.05, 0.05]), ValueError, "distinct"),
    (
        "sample_plants only= a bare string",
        lambda t: ctxctrl.sample_plants(2, only="abc", plant=EVAPORATOR),
        ValueError,
        "list of constant names",
    ),
    ("reference complex", lambda t: _closed(reference=np.full(20, 23.0 + 1j)), ValueError, "real numbers"),
    ("reference bool", lambda t: _closed(reference=np.ones(20, bool)), ValueError, "real numbers"),
    (
        "setting stages.0 (no stage 0)",
        lambda t: load_config(None, ["stages.0.max_iters=7"]),
        ValueError,
        "from 1 to 4",
    ),
    ("setting stages.5", lambda t: load_config(None, ["stages.5.max_iters=3"]), ValueError, "from 1 to 4"),
    ("setting into a number (lr.foo)", lambda t: load_config(None, ["lr.foo=1"]), ValueError, "single value"),
    ("setting model=5", lambda t: load_config(None, ["model=5"]), ValueError, "is a table"),
    ("setting model.n_layer=1e6", lambda t: load_config(None, ["model.n_layer=1000000"]), ValueError, "[1, 64]"),
    (
        "setting episode_length=1e8",
        lambda t: load_config(None, ["episode_length=100000000"]),
        ValueError,
        "[1, 10000]",
    ),
    ("setting model.e_scale=inf", lambda t: load_config(None, ["model.e_scale=1e999"]), ValueError, "finite"),
    (
        "unknown model setting",
        lambda t: load_config(None, ["model.n_layers=4"]),
        ValueError,
        "unknown model setting",
    ),
    (
        "NMPC horizon without an upper bound",
        lambda t: registry.parse_controller_name("nmpc-oracle-99999999"),
        ValueError,
        "[1, 100]",
    ),
    ("NMPC object horizon 101", lambda t: ctxctrl.NMPC(101, plant=EVAPORATOR), ValueError, "[1, 100]"),
    (
        "setting stages.2.episode_length=1e8",
        lambda t: load_config(None, ["stages.2.episode_length=100000000"]),
        ValueError,
        "[1, 10000]",
    ),
    (
        "setting stages.3.batch_size=1e9",
        lambda t: load_config(None, ["stages.3.batch_size=1000000000"]),
        ValueError,
        "[1, 16384]",
    ),
    ("setting max_process_var=1e9", lambda t: load_config(None, ["max_process_var=1e9"]), ValueError, "<= 100.0"),
    (
        "setting max_measurement_var=true",
        lambda t: load_config(None, ["max_measurement_var=true"]),
        ValueError,
        "finite number",
    ),
    ("setting noise_fraction=1.5", lambda t: load_config(None, ["noise_fraction=1.5"]), ValueError, "<= 1.0"),
    (
        "setting disturbance_fraction=-0.1",
        lambda t: load_config(None, ["disturbance_fraction=-0.1"]),
        ValueError,
        ">= 0.0",
    ),
    (
        "setting disturbance_max_change=1",
        lambda t: load_config(None, ["disturbance_max_change=1"]),
        ValueError,
        "< 1.0",
    ),
    ("setting noise_from_stage=5", lambda t: load_config(None, ["noise_from_stage=5"]), ValueError, "[1, 4]"),
    (
        "setting disturbance_from_stage=0",
        lambda t: load_config(None, ["disturbance_from_stage=0"]),
        ValueError,
        "[1, 4]",
    ),
    ("setting move_penalty=-1", lambda t: load_config(None, ["move_penalty=-1"]), ValueError, ">= 0.0"),
    ("setting headroom_penalty=-1", lambda t: load_config(None, ["headroom_penalty=-1"]), ValueError, ">= 0.0"),
    (
        "setting headroom=0.5 (no band left)",
        lambda t: load_config(None, ["headroom=0.5"]),
        ValueError,
        "headroom",
    ),
    ("setting compile=1 (not a bool)", lambda t: load_config(None, ["compile=1"]), ValueError, "true or false"),
    ("setting lr=true", lambda t: load_config(None, ["lr=true"]), ValueError, "lr must be a finite number"),
    (
        "setting stages.1.tolerance a string",
        lambda t: load_config(None, ['stages.1.tolerance="x"']),
        ValueError,
        "tolerance",
    ),
    ("controller name not a string", lambda t: registry.parse_controller_name(5), ValueError, "string"),
    (
        "train into a folder with run files but no ckpt.pt",
        lambda t: run_folder.check_run_folder(t / "shipped"),
        ValueError,
        "--force",
    ),
    (
        "train into the shipped checkpoints folder",
        lambda t: run_folder.check_run_folder(shipped_checkpoints_dir() / "evaporator", force=True),
        ValueError,
        "never writes",
    ),
    ("run name traversal", lambda t: training_jobs.run_path("../../etc", root=t), ValueError, "not allowed"),
    ("run name absolute path", lambda t: training_jobs.run_path("/tmp/x", root=t), ValueError, "not allowed"),
    # issue 34: bounded readers, folders of a class, an export that is one thing, messages that name the setting
    ("train config TOML nested 5000 deep", lambda t: load_config(t / "deep.toml"), ValueError, "nests deeper"),
    ("train config dotted key 5000 deep", lambda t: load_config(t / "dotted.toml"), ValueError, "nests deeper"),
    ("train config JSON nested 5000 deep", lambda t: load_config(t / "deep.json"), ValueError, "nests deeper"),
    ("train config binary", lambda t: load_config(t / "binary.toml"), ValueError, "binary.toml is not a text"),
    ("train config over 1 MiB", lambda t: load_config(t / "big.toml"), ValueError, "at most 1048576"),
    ("config TOML inf", lambda t: safe_io.parse_toml("lr = inf", "x.toml"), ValueError, "x.toml: number inf"),
    ("scenario nested 50 000 deep", lambda t: _scenario(b"[" * 50_000 + b"]" * 50_000), ValueError, "nests deeper"),
    ("scenario number 1e999", lambda t: _scenario(b'{"a": 1e999}'), ValueError, "1e999"),
    ("[model] u_nominal = 5", lambda t: load_config(t / "u5.toml"), ValueError, "model.u_nominal must be a list"),
    ("[model] u_nominal = 'ab'", lambda t: load_config(None, ['model.u_nominal="ab"']), ValueError, "u_nominal"),
    ("[model] kp_init = {}", lambda t: load_config(None, ["model.kp_init={}"]), ValueError, "model.kp_init"),
    ("seed 1e20", lambda t: load_config(None, ["seed=100000000000000000000"]), ValueError, "[0, 4294967295]"),
    ("val_seed -1", lambda t: load_config(None, ["val_seed=-1"]), ValueError, "val_seed must be an integer"),
    (
        "library seed -1",
        lambda t: evaluate.noise_free_comparison(["pid"], n_plants=1, length=5, seed=-1, plant=EVAPORATOR),
        ValueError,
        "seed must be an integer in [0",
    ),
    (
        "checkpoint with a torch-pickled object",
        lambda t: load_controller(_torch_hostile(t)),
        ValueError,
        "never loads, since loading them could run code; use a checkpoint written by ctxctrl",
    ),
    (
        "evaluation folder of another class",
        lambda t: evaluation_folder.check_out(t / "evap", "cstr"),
        ValueError,
        "evaporator class, this run is of the cstr class",
    ),
    ("resume with a linked config.json", lambda t: run_folder.check_run_files(t / "linked-run"), ValueError, "link"),
    (
        "export with an edited .json",
        lambda t: export.check_export(_edited_export(t)),
        ValueError,
        "not the description",
    ),
    ("export byte-patched", lambda t: export.load_onnx(_edited_export(t, patch=True)), ValueError, "SHA-256"),
    ("export without a description", lambda t: export.check_export(t / "afile.onnx"), ValueError, "no ctxctrl descr"),
    ("load_onnx of a .json", lambda t: export.load_onnx(t / "list.json"), ValueError, "reads an .onnx"),
    (
        "disturbance rows None",
        lambda t: schedule_from_table(None, 100, plant=EVAPORATOR),
        ValueError,
        "must be a list of rows",
    ),
    (
        "disturbance row a number",
        lambda t: schedule_from_table([5], 100, plant=EVAPORATOR),
        ValueError,
        "row 1 must be a table",
    ),
    (
        "checkpoint meta nested 20 000 deep",
        lambda t: load_controller(_very_deep_checkpoint(t, "meta")),
        ValueError,
        "meta nests deeper than 64",
    ),
    (
        "checkpoint config nested 20 000 deep",
        lambda t: load_controller(_very_deep_checkpoint(t, "config")),
        ValueError,
        "settings nests deeper than 64",
    ),
    (
        "references seed -1",
        lambda t: ctxctrl.random_step_references(1, 10, seed=-1, plant=EVAPORATOR),
        ValueError,
        "seed must be",
    ),
    (
        "references of 1e12 samples",
        lambda t: ctxctrl.random_step_references(1, 10**12, plant=EVAPORATOR),
        ValueError,
        "MAX_SIZE['reference_samples']",
    ),
]


def _cli(argv):
    def call(t):
        code = cli_main([a.replace("{tmp}", str(t)) for a in argv])
        if code != 0:
            raise SystemExit(code)

    return call


CLI = [
    ("train: zero iterations", _cli(["train", "--out", "{tmp}/r", "--max-iters", "0"]), SystemExit, "--max-iters"),
    ("train: negative batch", _cli(["train", "--out", "{tmp}/r", "--batch-size", "-2"]), SystemExit, "batch_size"),
    ("train: unknown stage", _cli(["train", "--out", "{tmp}/r", "--stages", "5"]), SystemExit, "run_stages"),
    (
        "train: horizon-like junk setting",
        _cli(["train", "--out", "{tmp}/r", "--set", "horizon=3"]),
        SystemExit,
        "unknown training setting",
    ),
    (
        "train: wrong type in a setting",
        _cli(["train", "--out", "{tmp}/r", "--set", "batch_size=\"big\""]),
        SystemExit,
        "batch_size",
    ),
    (
        "train: config with unknown keys",
        _cli(["train", "--out", "{tmp}/r", "--config", "{tmp}/unknown.toml"]),
        SystemExit,
        "unknown training setting",
    ),
    (
        "train: config with a wrong type",
        _cli(["train", "--out", "{tmp}/r", "--config", "{tmp}/wrongtype.toml"]),
        SystemExit,
        "lr",
    ),
    (
        "train: unwritable output folder",
        _cli(["train", "--out", "{tmp}/afile/r", "--max-iters", "1"]),
        SystemExit,
        "afile",
    ),
    (
        "evaluate: unknown controller",
        _cli(["evaluate", "--out", "{tmp}/e", "--controllers", "lqr"]),
        SystemExit,
        "unknown controller",
    ),
    (
        "evaluate: unknown device",
        _cli(["evaluate", "--out", "{tmp}/e", "--device", "tpu", "--controllers", "pid"]),
        SystemExit,
        "device must be",
    ),
    (
        "evaluate: zero plants",
        _cli(["evaluate", "--out", "{tmp}/e", "--noise-free-plants", "0", "--sections", "noise-free"]),
        SystemExit,
        "plants",
    ),
    (
        "train: JSON config that is a list",
        _cli(["train", "--out", "{tmp}/r", "--config", "{tmp}/list.json"]),
        SystemExit,
        "table of training settings",
    ),
    (
        "train: JSON config that is null",
        _cli(["train", "--out", "{tmp}/r", "--config", "{tmp}/null.json"]),
        SystemExit,
        "table of training settings",
    ),
    (
        "train: JSON config that is a number",
        _cli(["train", "--out", "{tmp}/r", "--config", "{tmp}/number.json"]),
        SystemExit,
        "table of training settings",
    ),
    (
        "train: batch size 1e9",
        _cli(["train", "--out", "{tmp}/r", "--batch-size", "1000000000"]),
        SystemExit,
        "[1, 16384]",
    ),
    (
        "train: into a run folder it did not create",
        _cli(["train", "--out", "{tmp}/shipped", "--max-iters", "1"]),
        SystemExit,
        "--force",
    ),
    (
        "evaluate: repeated levels",
        _cli(["evaluate", "--out", "{tmp}/e", "--sections", "robustness", "--levels", "5,5", "--controllers", "pid"]),
        SystemExit,
        "distinct",
    ),
    (
        "evaluate: contextual checkpoint mistyped",
        _cli(
            [
                "evaluate",
                "--out",
                "{tmp}/e",
                "--sections",
                "noise-free",
                "--controllers",
                "contextual",
                "--contextual",
                "{tmp}/controler.pt",
                "--noise-free-plants",
                "2",
            ]
        ),
        SystemExit,
        "controler.pt",
    ),
    (
        "evaluate: zero length",
        _cli(["evaluate", "--out", "{tmp}/e", "--sections", "noise-free", "--controllers", "pid", "--length", "0"]),
        SystemExit,
        "--length",
    ),
    ("train: --stages ''", _cli(["train", "--out", "{tmp}/r", "--stages", ""]), SystemExit, "run_stages"),
    (
        "train: batch 16384 x 10000-s episodes",
        _cli(["train", "--out", "{tmp}/r", "--batch-size", "16384", "--set", "episode_length=10000"]),
        SystemExit,
        "GiB",
    ),
    (
        "train: into the shipped folder, CTXCTRL_CHECKPOINTS elsewhere",
        _cli(["train", "--out", str(shipped_checkpoints_dir() / "evaporator"), "--force", "--max-iters", "1"]),
        SystemExit,
        "shipped checkpoints",
    ),
    (
        "evaluate: --length 1e8",
        _cli(
            [
                "evaluate",
                "--out",
                "{tmp}/e",
                "--sections",
                "noise-free",
                "--controllers",
                "pid",
                "--length",
                "100000000",
            ]
        ),
        SystemExit,
        "plant-samples",
    ),
    (
        "evaluate: --paper-plants 1e9",
        _cli(
            [
                "evaluate",
                "--out",
                "{tmp}/e",
                "--sections",
                "paper",
                "--controllers",
                "pid",
                "--paper-plants",
                "1000000000",
            ]
        ),
        SystemExit,
        "plant-samples",
    ),
    (
        "evaluate: --out .",
        _cli(["evaluate", "--out", ".", "--sections", "noise-free", "--controllers", "pid"]),
        SystemExit,
        "not a folder name",
    ),
    (
        "evaluate: --out ''",
        _cli(["evaluate", "--out", "", "--sections", "noise-free", "--controllers", "pid"]),
        SystemExit,
        "not a folder name",
    ),
    (
        "evaluate: --out the working folder",
        _cli(["evaluate", "--out", "{tmp}", "--sections", "noise-free", "--controllers", "pid"]),
        SystemExit,
        "working folder",
    ),
    (
        "evaluate: --out a project with .git",
        _cli(["evaluate", "--out", "{tmp}/project", "--sections", "noise-free", "--controllers", "pid"]),
        SystemExit,
        "did not write",
    ),
    (
        "reproduce: --log missing",
        _cli(["reproduce", "--out", "{tmp}/rep", "--log", "{tmp}/runs/missing/log.jsonl"]),
        SystemExit,
        "not found",
    ),
    (
        "reproduce: --log a FIFO",
        _cli(["reproduce", "--out", "{tmp}/rep", "--what", "table3", "--log", "{tmp}/fifo.jsonl"]),
        SystemExit,
        "not a regular file",
    ),
    (
        "export: --out beside a foreign index.json",
        _cli(["export", "--out", "{tmp}/list.onnx"]),
        SystemExit,
        "not part of a ctxctrl export",
    ),
    ("export: --out a link", _cli(["export", "--out", "{tmp}/linked.onnx"]), SystemExit, "symbolic link"),
    (
        "evaluate: unwritable output folder",
        _cli(
            [
                "evaluate",
                "--out",
                "{tmp}/afile/e",
                "--sections",
                "noise-free",
                "--controllers",
                "pid",
                "--noise-free-plants",
                "1",
            ]
        ),
        SystemExit,
        "afile",
    ),
    # issue 34
    (
        "train: seed beyond the range",
        _cli(["train", "--out", "{tmp}/r", "--set", "seed=99999999999999999999"]),
        SystemExit,
        "seed must be an integer in [0, 4294967295]",
    ),
    (
        "train: [model] u_nominal = 5",
        _cli(["train", "--out", "{tmp}/r", "--config", "{tmp}/u5.toml"]),
        SystemExit,
        "model.u_nominal must be a list",
    ),
    ("train: binary config", _cli(["train", "--out", "{tmp}/r", "--config", "{tmp}/binary.toml"]), SystemExit, "text"),
    ("train: config 5000 deep", _cli(["train", "--out", "{tmp}/r", "--config", "{tmp}/deep.toml"]), SystemExit, "deep"),
    ("train: config a folder", _cli(["train", "--out", "{tmp}/r", "--config", "{tmp}/project"]), SystemExit, "folder"),
    (
        "evaluate: --seed -2",
        _cli(["evaluate", "--out", "{tmp}/e", "--seed", "-2", "--sections", "paper", "--controllers", "pid"]),
        SystemExit,
        "--seed must be an integer in [0, 4294967295]; got -2",
    ),
    (
        "evaluate: --workers 100000",
        _cli(["evaluate", "--out", "{tmp}/e", "--workers", "100000", "--sections", "noise-free"]),
        SystemExit,
        "--workers must be an integer in [1, 256]",
    ),
    (
        "evaluate: --drift-start beyond the run",
        _cli(["evaluate", "--out", "{tmp}/e", "--drift-start", "99999999999", "--sections", "long-run"]),
        SystemExit,
        "--drift-start 99999999999 s",
    ),
    (
        "evaluate: --out of another class",
        _cli(
            ["evaluate", "--plant", "cstr", "--out", "{tmp}/evap", "--sections", "noise-free", "--controllers", "pid"]
        ),
        SystemExit,
        "evaporator class, this run is of the cstr class",
    ),
    (
        "evaluate: --device cuda:x",
        _cli(["evaluate", "--out", "{tmp}/e", "--device", "cuda:x", "--sections", "noise-free"]),
        SystemExit,
        "device must be 'cpu', 'cuda' or 'cuda:N' (N a GPU index from 0); got 'cuda:x'",
    ),
    (
        "evaluate: --noise-levels abc",
        _cli(["evaluate", "--out", "{tmp}/e", "--noise-levels", "abc", "--sections", "noise-sweep"]),
        SystemExit,
        "--noise-levels must be numbers separated by commas",
    ),
    (
        "evaluate: --contextual unused",
        _cli(["evaluate", "--out", "{tmp}/e", "--contextual", "{tmp}/good.pt", "--controllers", "pid"]),
        SystemExit,
        "good.pt is given but no chosen controller is the contextual one (--controllers pid)",
    ),
    (
        "evaluate: --levels unused",
        _cli(["evaluate", "--out", "{tmp}/e", "--levels", "0,10", "--sections", "noise-free"]),
        SystemExit,
        "--levels 0,10 is given but --sections noise-free has no robustness section",
    ),
    (
        "reproduce: --seed beyond the range",
        _cli(["reproduce", "--out", "{tmp}/rep", "--seed", "99999999999999999999999"]),
        SystemExit,
        "--seed must be an integer in [0, 4294967295]",
    ),
]


@pytest.mark.parametrize("name, call, exc, words", LIBRARY + CLI, ids=[row[0] for row in LIBRARY + CLI])
def test_bad_input_gets_a_clear_error(tmp_path, capsys, monkeypatch, name, call, exc, words):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "afile").write_text("a file where a folder is expected")
    (tmp_path / "unknown.toml").write_text("batch_sise = 4\n")
    (tmp_path / "wrongtype.toml").write_text('lr = "fast"\n')
    for file_name, text in (("list.json", "[1, 2]"), ("null.json", "null"), ("number.json", "5")):
        (tmp_path / file_name).write_text(text)
    (tmp_path / "shipped").mkdir()
    (tmp_path / "shipped" / "controller.pt").write_text("a shipped controller")
    (tmp_path / "project" / ".git").mkdir(parents=True)
    os.mkfifo(tmp_path / "fifo.jsonl")
    (tmp_path / "deep.toml").write_text("x = " + "[" * 5000 + "]" * 5000 + "\n")
    (tmp_path / "dotted.toml").write_text(".".join(["a"] * 5000) + " = 1\n")
    (tmp_path / "deep.json").write_text("[" * 5000 + "]" * 5000)
    (tmp_path / "binary.toml").write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR")
    (tmp_path / "big.toml").write_text("# padding\n" * 110_000)
    (tmp_path / "u5.toml").write_text("[model]\nu_nominal = 5\n")
    (tmp_path / "afile.onnx").write_bytes(b"\x08\x07")
    (tmp_path / "evap").mkdir()
    (tmp_path / "evap" / "index.json").write_text('{"plant": "evaporator", "args": {}, "sections": {}}')
    (tmp_path / "linked-run").mkdir()
    (tmp_path / "linked-run" / "config.json").symlink_to(tmp_path / "afile")
    (tmp_path / "linked.onnx").symlink_to(tmp_path / "afile")
    monkeypatch.setenv("CTXCTRL_CHECKPOINTS", str(tmp_path / "elsewhere"))
    before = {p for p in tmp_path.rglob("*")}
    with pytest.raises(exc) as info:
        call(tmp_path)
    message = capsys.readouterr().err if exc is SystemExit else str(info.value)
    assert words in message, message
    assert "Traceback" not in message
    assert not (tmp_path / "pwned-marker").exists()
    fixtures = {
        "good.pt",
        "empty.pt",
        "truncated.pt",
        "corrupt.pt",
        "wrong-architecture.pt",
        "hostile.pt",
        "int64-weights.pt",
        "nan-weights.pt",
        "huge-weights.pt",
        "huge-config.pt",
        "inf-e_scale.pt",
        "fifo.pt",
        "meta-5.pt",
        "meta-list.pt",
        "meta-stages-5.pt",
        "meta-plant-5.pt",
        "meta-signals-str.pt",
        "meta-deep.pt",
        "hostile-torch.pt",
        "deep-meta.pt",
        "deep-config.pt",
    }
    left = [p for p in set(tmp_path.rglob("*")) - before if p.is_file() and p.name not in fixtures]
    assert not [p for p in left if p.suffix in (".pt", ".tmp")], left  # no half-written checkpoint
    assert not (tmp_path / "e").exists()  # a refused evaluate never creates --out
    assert not (tmp_path / "rep").exists()  # nor a refused reproduce
    assert (tmp_path / "afile").read_text() == "a file where a folder is expected"  # never written through a link
    assert (tmp_path / "shipped" / "controller.pt").read_text() == "a shipped controller"


def test_the_catalogue_is_large_enough():
    assert len(LIBRARY) + len(CLI) >= 169


def test_log_lines_with_a_bad_iter_are_skipped_on_resume(tmp_path):
    from ctxctrl.training.run_folder import JsonlLog, read_log

    log = tmp_path / "log.jsonl"
    log.write_text(
        '{"event": "iter", "iter": 1}\n{"event": "iter", "iter": "7"}\n{"event": "iter", "iter": null}\n'
        '{"event": "iter", "iter": 3}\n{"event": "done", "iter": 2}\n'
    )
    JsonlLog(log).truncate_after(2)
    assert read_log(log) == [{"event": "iter", "iter": 1}]


def test_resuming_a_finished_run_with_other_stages_is_refused_and_changes_nothing(tmp_path, capsys, monkeypatch):
    """Issue 13: resuming a finished stage-1 run with ``--stages 3`` used to report "done" at once while its
    ``controller.pt`` said stage 1; now it is refused, naming how to resume or start the new stages."""
    monkeypatch.chdir(tmp_path)
    config = tmp_path / "tiny.json"
    config.write_text(
        json.dumps(
            {
                "model": dict(n_layer=1, n_head=2, n_embd=8, d_mlp=16, n_ctx=16),
                "batch_size": 2,
                "episode_length": 10,
                "val_size": 2,
                "val_every": 1,
                "checkpoint_every": 1,
                "threads": 1,
            }
        )
    )
    run = tmp_path / "run"
    args = ["train", "--out", str(run), "--config", str(config), "--max-iters", "1", "--quiet"]
    assert cli_main(args + ["--stages", "1"]) == 0
    capsys.readouterr()
    before = {p.name: p.read_bytes() for p in run.iterdir()}
    assert {"ckpt.pt", "controller.pt", "log.jsonl"} <= set(before)
    code = cli_main(args + ["--stages", "3"])
    err = capsys.readouterr().err
    assert code != 0, err
    assert "stages [1] (finished" in err and "--stages 1" in err and "--init" in err, err
    assert "Traceback" not in err
    assert {p.name: p.read_bytes() for p in run.iterdir()} == before  # the finished run is untouched


def test_a_resume_with_other_settings_is_refused_naming_them_unless_asked_for(tmp_path, capsys, monkeypatch):
    """Issue 26: resuming with another seed/lr/perturbation was accepted while the log said "resumed exactly";
    now it is refused naming the keys, files untouched, or accepted with --resume-with-changes and logged."""
    monkeypatch.chdir(tmp_path)
    config = tmp_path / "tiny.json"
    config.write_text(
        json.dumps(
            {
                "model": dict(n_layer=1, n_head=2, n_embd=8, d_mlp=16, n_ctx=16),
                "batch_size": 2,
                "episode_length": 10,
                "val_size": 2,
                "val_every": 1,
                "checkpoint_every": 1,
                "threads": 1,
            }
        )
    )
    run = tmp_path / "run"
    args = ["train", "--out", str(run), "--config", str(config), "--max-iters", "1", "--stages", "1", "--quiet"]
    assert cli_main(args) == 0
    capsys.readouterr()
    before = {p.name: p.read_bytes() for p in run.iterdir()}
    assert cli_main(args + ["--set", "seed=5", "--set", "lr=0.01"]) == 2
    err = capsys.readouterr().err
    assert "seed: 0 -> 5" in err and "lr: 0.001 -> 0.01" in err and "--resume-with-changes" in err, err
    assert {p.name: p.read_bytes() for p in run.iterdir()} == before
    assert cli_main(args + ["--set", "seed=5", "--resume-with-changes"]) == 0
    resume = [e for e in run_folder.read_log(run / "log.jsonl") if e["event"] == "resume"][-1]
    assert resume["changed_settings"] == {"seed": [0, 5]}


def test_force_starts_a_clean_run_and_keeps_the_old_one_aside(tmp_path, capsys):
    """Issue 26: --force appended the new run after the old log (the dashboard showed the old settings)."""
    config = tmp_path / "tiny.json"
    config.write_text(
        json.dumps(
            {
                "model": dict(n_layer=1, n_head=2, n_embd=8, d_mlp=16, n_ctx=16),
                "batch_size": 2,
                "episode_length": 10,
                "val_size": 2,
                "val_every": 1,
                "checkpoint_every": 1,
                "threads": 1,
            }
        )
    )
    run = tmp_path / "run"
    args = ["train", "--out", str(run), "--config", str(config), "--max-iters", "1", "--stages", "1", "--quiet"]
    assert cli_main(args) == 0
    before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
    capsys.readouterr()
    assert cli_main(args[:-3] + ["--stages", "2", "--quiet", "--force"]) == 0
    assert "moved its files to" in capsys.readouterr().err
    aside = next(run.glob("replaced-*"))
    assert {p.name: p.read_bytes() for p in aside.iterdir()} == before
    starts = [e for e in run_folder.read_log(run / "log.jsonl") if e["event"] == "start"]
    assert len(starts) == 1 and starts[0]["config"]["run_stages"] == [2]


@pytest.mark.parametrize(
    "value, words",
    [("[" * 100_000 + "]" * 100_000, "nests deeper than 64"), ("1e400", "1e400"), ("NaN", "not a finite number")],
    ids=["nested 100 000 deep", "1e400", "NaN"],
)
def test_a_set_value_beyond_the_json_bounds_is_refused_naming_the_setting(value, words):
    """`--set model.u_nominal=[[[[...` raised RecursionError out of json.loads."""
    with pytest.raises(ValueError, match="setting 'model.u_nominal'") as info:
        load_config(None, [f"model.u_nominal={value}"])
    assert words in str(info.value)
    assert load_config(None, ["plant=cstr"]).plant == "cstr"  # text that is not JSON stays text


def test_a_gpu_index_beyond_the_machine_is_refused_naming_the_range(monkeypatch):
    """`--device cuda:99` on a machine with one GPU (torch's 'invalid device ordinal' comes only at first use)."""
    from ctxctrl.controllers.contextual import check_device

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    with pytest.raises(ValueError, match="'cuda:99': this machine has 1 GPU\\(s\\); use cuda:0 to cuda:0"):
        check_device("cuda:99")
    assert check_device("cuda:0") == torch.device("cuda:0")


def test_resuming_a_run_of_another_class_names_the_class_and_what_to_pass(tmp_path, capsys):
    """A resume with another model config said only 'another model config'."""
    config = tmp_path / "tiny.json"
    tiny = {"n_layer": 1, "n_head": 2, "n_embd": 8, "d_mlp": 16, "n_ctx": 16}
    config.write_text(json.dumps({"model": tiny, "batch_size": 2, "episode_length": 10, "val_size": 2, "threads": 1}))
    args = ["train", "--out", str(tmp_path / "run"), "--config", str(config), "--max-iters", "1", "--stages", "1"]
    assert cli_main(args + ["--quiet"]) == 0
    before = {p.name: p.read_bytes() for p in (tmp_path / "run").iterdir() if p.is_file()}
    capsys.readouterr()
    assert cli_main(args + ["--quiet", "--plant", "cstr"]) == 2
    err = capsys.readouterr().err
    assert "another model config (model.plant: 'evaporator' (run) vs 'cstr' (now)" in err, err
    assert "--plant evaporator" in err
    assert {p.name: p.read_bytes() for p in (tmp_path / "run").iterdir() if p.is_file()} == before
