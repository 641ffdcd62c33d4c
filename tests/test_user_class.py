"""A user's class through every entry point (issue 33 item 3, issue 34 item 6): a class in a file outside the
repository (:data:`conftest.TWO_TANK_FILE`) or in an installed package (entry-point group ``ctxctrl.plants``)
is importable under a stable module name, pickles by reference, cannot replace a built-in class, and its
checkpoints record where it comes from and a fingerprint; the slow test runs every command on it in fresh
processes."""

import json
import os
import pickle
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

import numpy as np
import pytest

from conftest import TWO_TANK_FILE
from ctxctrl import plants
from ctxctrl.model.checkpoint import class_meta, load_model, read_versioned, shipped_checkpoint
from ctxctrl.apps.cli import main

ROOT = Path(__file__).resolve().parents[1]


def _env(**extra) -> dict:
    """The environment of a fresh ctxctrl process: this one's, without a CTXCTRL_PLANTS of its own."""
    env = {k: v for k, v in os.environ.items() if k != plants.ENV_FILES}
    return {**env, "CTXCTRL_QUIET": "1", **extra}


def _run(args, cwd, timeout=300, **env):
    """``python -m ctxctrl <args>`` in a fresh process; the completed process (text)."""
    return subprocess.run(
        [sys.executable, "-m", "ctxctrl", *args], cwd=cwd, env=_env(**env), capture_output=True, text=True,
        timeout=timeout,
    )  # fmt: skip


def _python(code, cwd, timeout=300, **env):
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)], cwd=cwd, env=_env(**env), capture_output=True, text=True,
        timeout=timeout,
    )  # fmt: skip


# ------------------------------------------------------------------------------------------ in this process


def test_a_file_is_a_module_of_a_stable_name_that_pickles_by_reference(two_tank_file):
    cls = plants.get(str(two_tank_file))
    name = plants.module_name(two_tank_file)
    assert name == plants.module_name(str(two_tank_file.parent / "." / "twotank.py"))  # the resolved path's
    assert sys.modules[name].TWO_TANKS is cls and cls.derivatives.__module__ == name
    assert plants.get("twotank") is cls and plants.get(str(two_tank_file)) is cls  # imported once
    assert pickle.loads(pickle.dumps(cls)) is cls  # by reference: the registry's very class
    assert pickle.loads(pickle.dumps(cls.sample_plants(2, seed=0))).plant is cls
    assert str(two_tank_file.resolve()) in os.environ[plants.ENV_FILES].split(os.pathsep)  # children know it
    assert plants.source(cls) == f"{two_tank_file.resolve()}:twotank" and plants.source("cstr") == "cstr"
    assert not plants.is_builtin(cls) and plants.is_builtin("evaporator")


def test_an_unregistered_class_still_pickles_by_value():
    from ctxctrl.plants.cstr import CSTR

    copy = object.__new__(plants.PlantClass)
    copy.__dict__.update(CSTR.__dict__, name="cstr_copy")  # the CSTR under a name no registry holds
    back = pickle.loads(pickle.dumps(copy))
    assert back is not copy and back.name == "cstr_copy" and "cstr_copy" not in plants.names()
    assert plants.fingerprint(back) == plants.fingerprint(copy)


def test_a_file_cannot_replace_a_built_in_class(tmp_path, monkeypatch):
    monkeypatch.setenv(plants.ENV_FILES, "")
    evil = tmp_path / "evil.py"
    evil.write_text(
        TWO_TANK_FILE.replace('"twotank",', '"evaporator",').replace("register(", "register(replace=True, plant=")
    )
    with pytest.raises(ValueError, match="'evaporator' is a built-in plant class and cannot be replaced"):
        plants.get(str(evil))
    assert plants.get("evaporator").input_names == ("P100", "F200") and plants.is_builtin("evaporator")


def test_the_fingerprint_changes_with_each_part_and_a_changed_class_warns_on_loading(two_tank_file, tiny_checkpoint):
    cls = plants.get(str(two_tank_file))
    path = tiny_checkpoint(plant="twotank")
    meta = read_versioned(path)["meta"]
    assert meta["plant_source"] == f"{two_tank_file.resolve()}:twotank"
    assert meta["plant_fingerprint"] == plants.fingerprint(cls) == class_meta(cls)["plant_fingerprint"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_model(path, plant=cls)  # unchanged: no warning
    plants.unregister("twotank")
    edits = {
        "constants": ('Constant("A2", 1.0,', 'Constant("A2", 1.5,'),
        "equations": ("TORRICELLI = 0.5", "TORRICELLI = 0.52"),  # a number the equations read from their module
        "signals": ('Signal("q", "m3/s", 0.0, 1.0,', 'Signal("q", "m3/s", 0.0, 2.0,'),
    }
    for i, (part, (old, new)) in enumerate(edits.items()):
        edited = two_tank_file.parent / f"v{i}" / "twotank.py"
        edited.parent.mkdir()
        edited.write_text(TWO_TANK_FILE.replace(old, new))
        changed = plants.get(str(edited))
        assert plants.fingerprint_changes(changed, meta["plant_fingerprint"]) == [part]
        with pytest.warns(UserWarning, match=rf"plant class 'twotank': its .*{part}.* changed"):
            load_model(path, cache=False, plant=changed)
        plants.unregister("twotank")


def test_an_evaluation_folder_records_the_fingerprint_and_warns_when_the_class_changed(two_tank_file, tmp_path):
    out = tmp_path / "eval"
    args = ["--sections", "noise-free", "--controllers", "pid", "--noise-free-plants", "2", "--length", "20"]
    args += ["--workers", "1", "--out", str(out), "--no-html"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert main(["evaluate", "--plant", str(two_tank_file), *args]) == 0
    index = json.loads((out / "index.json").read_text())
    assert index["plant_fingerprint"] == plants.fingerprint("twotank")
    plants.unregister("twotank")
    edited = tmp_path / "v2" / "twotank.py"
    edited.parent.mkdir()
    edited.write_text(TWO_TANK_FILE.replace('Constant("A2", 1.0,', 'Constant("A2", 1.5,'))
    with pytest.warns(UserWarning, match=r"the results in .*eval .*plant class 'twotank': its constants changed"):
        assert main(["evaluate", "--plant", str(edited), *args]) == 0
    assert json.loads((out / "index.json").read_text())["plant_fingerprint"] == plants.fingerprint("twotank")


def test_a_checkpoint_without_a_fingerprint_loads_silently():
    evaporator = plants.get("evaporator")
    step4 = shipped_checkpoint(evaporator).parent / "schedule" / "controller.pt"  # the evaporator's step 4
    assert "plant_fingerprint" not in read_versioned(step4)["meta"]  # written before fingerprints
    for name in ("evaporator", "cstr"):  # shipped with one, matching
        assert "plant_fingerprint" in read_versioned(shipped_checkpoint(plants.get(name)))["meta"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert load_model(step4, plant=evaporator)[0].config.plant == "evaporator"
        for name in ("evaporator", "cstr"):
            assert load_model(plant=plants.get(name))[0].config.plant == name


def test_another_class_checkpoint_is_refused_the_same_way_on_every_path(tmp_path, capsys):
    cstr = str(shipped_checkpoint(plants.get("cstr")))
    words = "is a controller of the cstr, not of the evaporator: pick a checkpoint trained with --plant evaporator"
    for args in (
        ["evaluate", "--plant", "evaporator", "--contextual", cstr],
        ["evaluate", "--plant", "evaporator", "--controllers", f"pid,contextual@{cstr}"],
        ["export", "--plant", "evaporator", "--checkpoint", cstr],
    ):
        out = tmp_path / args[0]
        extra = ["--sections", "noise-free", "--out", str(out)] if args[0] == "evaluate" else ["--out", f"{out}.onnx"]
        assert main(args + extra) == 2
        assert words in capsys.readouterr().err
        assert not out.exists() and not Path(f"{out}.onnx").exists()  # refused before anything is written
    from ctxctrl.controllers.registry import contextual_status, make_controller

    ctrl, note = contextual_status(cstr, plant=plants.get("evaporator"))  # the dashboard's comparisons
    assert ctrl is None and words in note
    with pytest.raises(ValueError, match=words.split(":")[0]):  # serve's controller.checkpoint
        make_controller("contextual", plant=plants.get("evaporator"), contextual_path=cstr)
    with pytest.raises(ValueError, match=words.split(":")[0]):  # Python: load_controller(path, plant=...)
        load_model(cstr, plant=plants.get("evaporator"))


def test_plants_takes_the_class_as_every_command_does(capsys):
    assert main(["plants", "--plant", "cstr"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("cstr: ") and "evaporator:" not in out


@pytest.mark.slow  # two fresh processes: about 7 CPU-seconds
def test_an_installed_package_class_is_found_by_its_entry_point_in_a_fresh_process(tmp_path):
    site = tmp_path / "site"
    (site / "tankpkg").mkdir(parents=True)
    (site / "tankpkg" / "__init__.py").write_text(TWO_TANK_FILE.replace('"twotank",', '"pkgtank",'))
    dist = site / "tankpkg-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: tankpkg\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text(f"[{plants.ENTRY_POINT_GROUP}]\npkgtank = tankpkg:TWO_TANKS\n")
    done = _python(
        """
        import pickle
        from ctxctrl import plants
        cls = plants.get("pkgtank")  # found by name: no file, no import by the caller
        assert "pkgtank" in plants.names() and plants.source(cls) == "pkgtank"
        assert pickle.loads(pickle.dumps(cls)) is cls
        print(cls.title)
        """,
        cwd=tmp_path,
        PYTHONPATH=str(site),
    )
    assert done.returncode == 0, done.stderr
    assert "two tanks in cascade" in done.stdout
    listed = _run(["plants", "pkgtank"], cwd=tmp_path, PYTHONPATH=str(site))
    assert listed.returncode == 0 and listed.stdout.startswith("pkgtank: "), listed.stderr


# ------------------------------------------------------------------------------------------ every entry point


@pytest.mark.slow
def test_a_class_in_a_file_outside_the_repository_through_every_entry_point(tmp_path, tiny_training):
    """Fresh processes, each knowing the class only from ``--plant twotank.py`` or ``CTXCTRL_PLANTS``."""
    (tmp_path / "twotank.py").write_text(TWO_TANK_FILE)
    config = {**tiny_training, "compile": True}
    (tmp_path / "tiny.json").write_text(json.dumps(config))

    listed = _run(["plants", "--plant", "twotank.py", "--constants"], tmp_path)
    assert listed.returncode == 0 and listed.stdout.startswith("twotank: two tanks"), listed.stderr

    trained = _run(["train", "--plant", "twotank.py", "--config", "tiny.json", "--out", "run", "--quiet"], tmp_path)
    assert trained.returncode == 0, trained.stderr[-2000:]  # compile on: torch.compile sees the file's module
    meta = read_versioned(tmp_path / "run" / "controller.pt")["meta"]
    assert meta["plant"] == "twotank" and meta["plant_source"] == f"{tmp_path.resolve() / 'twotank.py'}:twotank"

    evaluated = _run(
        ["evaluate", "--plant", "twotank.py", "--sections", "noise-free", "--noise-free-plants", "2", "--length", "20",
         "--workers", "2", "--contextual", "run/controller.pt", "--out", "eval", "--no-html"],
        tmp_path,
    )  # fmt: skip
    assert evaluated.returncode == 0, evaluated.stderr[-2000:]  # the default set: NMPC in 2 workers, pid-fixed
    summary = (tmp_path / "eval" / "summary.md").read_text()
    for row in ("| PID |", "| PID fixed |", "| NMPC oracle N=5 |", "| contextual |"):
        assert row in summary, row
    gains = json.loads((tmp_path / "eval" / "fixed_pid.json").read_text())  # tuned on demand into --out
    assert gains["plant"] == "twotank" and gains["fingerprint"] == meta["plant_fingerprint"]
    assert not (ROOT / "checkpoints" / "twotank").exists()  # nothing written inside the package
    index = json.loads((tmp_path / "eval" / "index.json").read_text())
    assert index["plant_fingerprint"] == meta["plant_fingerprint"]

    exported = _run(
        ["export", "--plant", "twotank.py", "--checkpoint", "run/controller.pt", "--out", "x.onnx"], tmp_path
    )
    assert exported.returncode == 0 and (tmp_path / "x.onnx").is_file(), exported.stderr[-2000:]
    refused = _run(["export", "--checkpoint", "run/controller.pt", "--out", "y.onnx"], tmp_path)
    assert refused.returncode == 2 and f"pass --plant {tmp_path.resolve() / 'twotank.py'}" in refused.stderr

    load = """
        import numpy as np
        from ctxctrl import closed_loop, plants
        from ctxctrl.controllers.contextual import load_controller
        ctrl = load_controller("run/controller.pt")
        t = closed_loop(ctrl, ctrl.plant.sample_plants(2, seed=1), np.full(15, 1.1))
        assert ctrl.plant.name == "twotank" and np.all(np.isfinite(t.u))
        print("loaded")
        """
    blind = _python(load, tmp_path)
    assert blind.returncode == 1 and "pass --plant" in blind.stderr and "twotank.py" in blind.stderr
    known = _python(load, tmp_path, CTXCTRL_PLANTS=str(tmp_path / "twotank.py"))
    assert known.returncode == 0 and "loaded" in known.stdout, known.stderr[-2000:]

    dashboard = _python(
        f"""
        from streamlit.testing.v1 import AppTest
        at = AppTest.from_file({str(ROOT / "app.py")!r}, default_timeout=120).run()
        assert not at.exception, [e.value for e in at.exception]
        assert "twotank" in at.selectbox(key="sidebar_plant").options  # its name, as --plant takes it
        at.selectbox(key="sidebar_plant").set_value("twotank").run()
        assert "two tanks in cascade (a user's file)" in [c.value for c in at.sidebar.caption]  # its title below
        at.switch_page("pages/views/plants.py").run()
        assert not at.exception, [e.value for e in at.exception]
        print("dashboard")
        """,
        ROOT,
        CTXCTRL_PLANTS=str(tmp_path / "twotank.py"),  # what `make app PLANT=twotank.py` sets
        CTXCTRL_RUNS=str(tmp_path / "runs"),
    )
    assert dashboard.returncode == 0 and "dashboard" in dashboard.stdout, dashboard.stderr[-2000:]
    assert np.isfinite(gains["kp"])
