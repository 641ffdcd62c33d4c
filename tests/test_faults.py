"""Fault tests of issue 26, one group per kind of data loss: symbolic links, foreign folders, a kill
between writes, a full disk, signals and racing writers. Each asserts that the files there before survive
byte for byte (and, where a write is meant to happen, that it did)."""

import errno
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from conftest import TINY_MODEL as TINY, snapshot as _snapshot
from ctxctrl.core import safe_io
from ctxctrl.training import run_folder
from ctxctrl.model.checkpoint import save_model, shipped_checkpoints_dir
from ctxctrl.apps.cli import main as cli_main
from ctxctrl.model.transformer import ContextualControllerModel, ControllerConfig

TINY_RUN = {
    "model": TINY,
    "batch_size": 2,
    "episode_length": 10,
    "val_size": 2,
    "val_every": 1,
    "checkpoint_every": 1,
    "threads": 1,
}


def _tiny_controller(path: Path) -> Path:
    torch.manual_seed(0)
    save_model(ContextualControllerModel(ControllerConfig(plant="evaporator", **TINY)), path, meta={"stage": 1})
    return path


@pytest.fixture
def victim(tmp_path):
    """A folder of precious files a link may point at (stands in for checkpoints/evaporator)."""
    folder = tmp_path / "precious"
    folder.mkdir()
    for name, text in (("config.toml", "lr = 1e-3\n"), ("stages.json", "[]\n"), ("log.jsonl", '{"event": "x"}\n')):
        (folder / name).write_text(text)
    return folder


# ------------------------------------------------------------------------------------------ symlinks


@pytest.mark.parametrize(
    "write",
    [
        lambda p: safe_io.atomic_write_text(p, "new"),
        lambda p: safe_io.atomic_write_bytes(p, b"new"),
        lambda p: safe_io.append_text(p, "new\n"),
        lambda p: safe_io.atomic_write_group({p: b"new"}),
        lambda p: run_folder.JsonlLog(p).write("iter", iter=1),
    ],
    ids=["text", "bytes", "append", "group", "log"],
)
def test_no_write_follows_a_link(tmp_path, victim, write):
    before = _snapshot(victim)
    link = tmp_path / "run" / "log.jsonl"
    link.parent.mkdir()
    link.symlink_to(victim / "log.jsonl")
    with pytest.raises(safe_io.UnsafeWriteError, match="symbolic link"):
        write(link)
    assert _snapshot(victim) == before
    assert link.is_symlink()


def test_a_run_folder_whose_files_link_elsewhere_is_never_written_through(tmp_path, victim, capsys):
    """Issue 26, case 3: config.json / stages.json / log.jsonl linking out of a run folder; a plain resume and
    --force both refuse, the linked files stay byte for byte."""
    config = tmp_path / "tiny.json"
    config.write_text(json.dumps(TINY_RUN))
    run = tmp_path / "run"
    args = ["train", "--out", str(run), "--config", str(config), "--max-iters", "1", "--stages", "1", "--quiet"]
    assert cli_main(args) == 0
    for name in ("config.json", "log.jsonl"):
        (run / name).unlink()
        (run / name).symlink_to(victim / ("config.toml" if name == "config.json" else name))
    before = _snapshot(victim)
    assert cli_main(args) == 2  # resume: the log (a link) is neither read nor written
    assert _snapshot(victim) == before
    assert cli_main(args + ["--force"]) == 0  # moves the links aside (as links), then trains afresh
    assert _snapshot(victim) == before
    aside = next(run.glob("replaced-*"))
    assert (aside / "log.jsonl").is_symlink() and not (run / "log.jsonl").is_symlink()
    assert "Traceback" not in capsys.readouterr().err


def test_reproduce_never_writes_through_a_linked_result(tmp_path, victim):
    out = tmp_path / "out"
    out.mkdir()
    (out / "fig3.csv").symlink_to(victim / "stages.json")
    before = _snapshot(victim)
    assert cli_main(["reproduce", "--what", "fig3", "--out", str(out), "--plants", "2"]) == 2
    assert _snapshot(victim) == before
    assert not (out / "fig3.html").exists()  # checked before the first write


def test_the_shipped_checkpoints_are_never_written_whatever_the_environment(tmp_path, monkeypatch, capsys):
    """Issue 26, case 2: CTXCTRL_CHECKPOINTS pointing elsewhere does not open checkpoints/ to training."""
    shipped = shipped_checkpoints_dir() / "evaporator"
    before = _snapshot(shipped)
    monkeypatch.setenv("CTXCTRL_CHECKPOINTS", str(tmp_path / "elsewhere"))
    code = cli_main(["train", "--out", str(shipped), "--force", "--max-iters", "1", "--quiet"])
    assert code == 2 and "shipped checkpoints" in capsys.readouterr().err
    probe = shipped / "fault-test-probe.txt"
    try:
        with pytest.raises(safe_io.UnsafeWriteError, match=safe_io.WRITE_SHIPPED_ENV):
            safe_io.atomic_write_text(probe, "x")
    finally:
        if probe.exists():
            probe.unlink()
    assert _snapshot(shipped) == before


# ------------------------------------------------------------------------------------------ foreign folders


@pytest.mark.parametrize("content", [".git", ".env", "notes.txt", "sub"])
def test_evaluate_refuses_a_folder_holding_foreign_entries_before_any_work(tmp_path, monkeypatch, capsys, content):
    """Issue 26, case 1: `evaluate --out "$PWD"` deleted every dot-entry; now any foreign entry refuses."""
    out = tmp_path / "project"
    out.mkdir()
    (out / "noise_free.json").write_text("{}")
    if content in (".git", "sub"):
        (out / content).mkdir()
        (out / content / "HEAD").write_text("ref: refs/heads/main\n")
    else:
        (out / content).write_text("SECRET=1\n")
    before = _snapshot(out)
    monkeypatch.chdir(tmp_path)
    code = cli_main(
        [
            "evaluate",
            "--out",
            str(out),
            "--sections",
            "noise-free",
            "--controllers",
            "pid",
            "--noise-free-plants",
            "1",
            "--length",
            "5",
        ]
    )
    err = capsys.readouterr().err
    assert code == 2 and "did not write" in err and content in err, err
    assert _snapshot(out) == before
    assert not list(tmp_path.glob(".project.*"))  # no lock, no staging folder


@pytest.mark.parametrize("out", [".", "", "..", "HOME"])
def test_evaluate_refuses_the_working_folder_empty_names_and_home(tmp_path, monkeypatch, capsys, out):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    (tmp_path / "home").mkdir()
    (tmp_path / "keep.txt").write_text("kept")
    out = str(tmp_path / "home") if out == "HOME" else out
    before = _snapshot(tmp_path)
    code = cli_main(
        [
            "evaluate",
            "--out",
            out,
            "--sections",
            "noise-free",
            "--controllers",
            "pid",
            "--noise-free-plants",
            "1",
            "--length",
            "5",
        ]
    )
    assert code == 2, capsys.readouterr()
    assert _snapshot(tmp_path) == before


def test_export_never_replaces_a_json_it_did_not_write(tmp_path, capsys):
    """Issue 26, case 4: `export --out results/evaluate/evaporator/index.onnx` replaced the evaluation's index.json."""
    ckpt = _tiny_controller(tmp_path / "c.pt")
    (tmp_path / "index.json").write_text('{"args": {}, "sections": {}}')
    before = _snapshot(tmp_path)
    code = cli_main(["export", "--checkpoint", str(ckpt), "--out", str(tmp_path / "index.onnx")])
    assert code == 2 and "not part of a ctxctrl export" in capsys.readouterr().err
    assert _snapshot(tmp_path) == before


# ------------------------------------------------------------------------------------------ kill between writes


def test_export_pair_from_different_runs_is_detected(tmp_path, monkeypatch):
    """A kill between the pair's two renames: the .json's SHA-256 tells the .onnx is not its own."""
    from ctxctrl.apps import export

    out = tmp_path / "controller.onnx"
    export.export_onnx(_tiny_controller(tmp_path / "a.pt"), out)
    assert export.check_export(out)["format"] == "ctxctrl-onnx-step"
    real, calls = os.replace, {"n": 0}

    def killed_after_first(src, dst):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt("killed between the renames")
        return real(src, dst)

    torch.manual_seed(1)
    other = tmp_path / "b.pt"
    save_model(ContextualControllerModel(ControllerConfig(plant="evaporator", **{**TINY, "n_ctx": 8})), other)
    monkeypatch.setattr(os, "replace", killed_after_first)
    with pytest.raises(KeyboardInterrupt):
        export.export_onnx(other, out)
    monkeypatch.setattr(os, "replace", real)
    with pytest.raises(ValueError, match="different exports"):
        export.check_export(out)
    export.export_onnx(other, out)  # the next export repairs it
    assert export.check_export(out)["config"]["n_ctx"] == 8
    assert not list(tmp_path.glob(".*.tmp-*"))


def test_force_interrupted_while_moving_the_old_run_aside_loses_nothing(tmp_path, monkeypatch):
    run = tmp_path / "run"
    run.mkdir()
    for name in ("ckpt.pt", "controller.pt", "log.jsonl", "stages.json"):
        (run / name).write_bytes(name.encode() * 10)
    before = {p.name: p.read_bytes() for p in run.iterdir()}
    real, calls = os.rename, {"n": 0}

    def killed(src, dst):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real(src, dst)

    monkeypatch.setattr(os, "rename", killed)
    with pytest.raises(KeyboardInterrupt):
        run_folder.set_aside(run)
    monkeypatch.setattr(os, "rename", real)
    found = {p.name: p.read_bytes() for p in run.rglob("*") if p.is_file()}
    assert found == before  # every file in the run folder or in the staging folder, unchanged
    moved = run_folder.set_aside(run)  # the next --force finishes the job
    assert {p.name for p in moved.iterdir()} | {p.name for p in run.glob(".replaced-*/*")} == set(before)


# ------------------------------------------------------------------------------------------ full disk


def _disk_full(monkeypatch, after: int = 0):
    """Make the ``after``-th and later fsyncs of a file fail with ENOSPC (where a full disk shows)."""
    real, calls = os.fsync, {"n": 0}

    def fsync(fd):
        calls["n"] += 1
        if calls["n"] > after:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(fd)

    monkeypatch.setattr(os, "fsync", fsync)


def test_reproduce_on_a_full_disk_keeps_the_previous_results(tmp_path, monkeypatch, capsys):
    """Issue 26, case 5: reproduce wrote in place; a full disk left fig3.csv cut mid-row."""
    out = tmp_path / "out"
    assert cli_main(["reproduce", "--what", "fig3", "--out", str(out), "--plants", "2"]) == 0
    before = _snapshot(out)
    _disk_full(monkeypatch)
    assert cli_main(["reproduce", "--what", "fig3", "--out", str(out), "--plants", "3"]) == 2
    assert "No space left" in capsys.readouterr().err
    assert _snapshot(out) == before  # no temporary file left either


@pytest.mark.parametrize("after", [0, 1])
def test_a_group_on_a_full_disk_changes_none_of_its_files(tmp_path, monkeypatch, after):
    a, b = tmp_path / "x.onnx", tmp_path / "x.json"
    a.write_bytes(b"old graph")
    b.write_bytes(b"old meta")
    before = _snapshot(tmp_path)
    _disk_full(monkeypatch, after)
    with pytest.raises(OSError):
        safe_io.atomic_write_group({a: b"new graph", b: b"new meta"})
    assert _snapshot(tmp_path) == before


def test_a_checkpoint_and_a_log_on_a_full_disk_stay_as_they_were(tmp_path, monkeypatch):
    ckpt = _tiny_controller(tmp_path / "controller.pt")
    log = tmp_path / "log.jsonl"
    log.write_text('{"event": "iter", "iter": 1}\n{"event": "iter", "iter": 2}\n')
    before = _snapshot(tmp_path)
    _disk_full(monkeypatch)
    with pytest.raises(OSError):
        save_model(ContextualControllerModel(ControllerConfig(plant="evaporator", **TINY)), ckpt, meta={"stage": 2})
    with pytest.raises(OSError):
        run_folder.JsonlLog(log).truncate_after(1)
    assert _snapshot(tmp_path) == before


# ------------------------------------------------------------------------------------------ signals


def test_sigint_saves_like_sigterm(tmp_path):
    """Issue 26, case 6: Ctrl-C exited 130 with ckpt.pt at iteration 0 and no controller.pt."""
    config = tmp_path / "tiny.json"
    config.write_text(json.dumps({**TINY_RUN, "val_every": 1000, "checkpoint_every": 1000}))
    out = tmp_path / "run"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "ctxctrl",
            "train",
            "--out",
            str(out),
            "--config",
            str(config),
            "--stages",
            "2",
            "--max-iters",
            "100000",
            "--quiet",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=dict(os.environ, CTXCTRL_QUIET="1"),
    )
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if sum(e.get("event") == "iter" for e in run_folder.read_log(out / "log.jsonl")) >= 3:
            break
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 0, stderr.decode()
    log = run_folder.read_log(out / "log.jsonl")
    stopped = [e for e in log if e["event"] == "stopped"]
    last = max(e["iter"] for e in log if e["event"] == "iter")
    assert len(stopped) == 1 and stopped[0]["iter"] == last >= 3
    state = json.loads(torch.load(out / "ckpt.pt", weights_only=True)["state"])
    assert state["iter"] == last and (out / "controller.pt").is_file()


# ------------------------------------------------------------------------------------------ racing writers


def test_an_inherited_descriptor_counts_only_when_it_holds_that_very_lock(tmp_path, monkeypatch):
    """Issue 26, case 7: any open descriptor in CTXCTRL_TRAINING_LOCK_FD skipped the lock."""
    other = tmp_path / "unrelated.txt"
    other.write_text("x")
    with run_folder.exclusive_lock(tmp_path) as held:
        for fd in (os.open(other, os.O_RDONLY), os.open(run_folder.lock_path(tmp_path), os.O_RDONLY)):
            monkeypatch.setenv(run_folder.LOCK_FD_ENV, str(fd))
            with pytest.raises(run_folder.TrainingBusyError):  # another file, or the lock file not holding it
                with run_folder.training_lock(tmp_path / "run", lock_wait_s=0.0):
                    pass
            os.close(fd)
        monkeypatch.setenv(run_folder.LOCK_FD_ENV, str(held))  # the descriptor that holds it: accepted
        with run_folder.training_lock(tmp_path / "run", lock_wait_s=0.0):
            assert run_folder.lock_held(tmp_path)


def test_a_second_trainer_with_a_forged_descriptor_is_refused_and_changes_nothing(tmp_path, capsys, monkeypatch):
    config = tmp_path / "tiny.json"
    config.write_text(json.dumps(TINY_RUN))
    run = tmp_path / "run"
    args = ["train", "--out", str(run), "--config", str(config), "--max-iters", "1", "--stages", "1", "--quiet"]
    assert cli_main(args) == 0
    before = _snapshot(run)
    with run_folder.exclusive_lock(tmp_path):  # the first trainer, still training
        monkeypatch.setenv(run_folder.LOCK_FD_ENV, "0")
        assert cli_main(args) == 3
    assert "already going on" in capsys.readouterr().err
    assert _snapshot(run) == before


@pytest.mark.parametrize("name", ["config.json", "stages.json", "controller.pt", "ckpt.pt"])
def test_a_finished_run_with_a_linked_file_is_refused_before_its_log_is_rewritten(tmp_path, victim, capsys, name):
    """Issue 34: `train --out done` on a finished run whose config.json is a link was refused only after
    log.jsonl had been rewritten (its `done` replaced by `resume`)."""
    config = tmp_path / "tiny.json"
    config.write_text(json.dumps(TINY_RUN))
    run = tmp_path / "done"
    args = ["train", "--out", str(run), "--config", str(config), "--max-iters", "1", "--stages", "1", "--quiet"]
    assert cli_main(args) == 0
    (victim / name).write_bytes((run / name).read_bytes())
    (run / name).unlink()
    (run / name).symlink_to(victim / name)
    before, precious = _snapshot(run), _snapshot(victim)
    capsys.readouterr()
    assert cli_main(args) == 2
    err = capsys.readouterr().err
    assert f"{run / name} is a symbolic link" in err and "nothing was written" in err and "--force" in err, err
    assert _snapshot(run) == before  # log.jsonl still ends in "done"
    assert _snapshot(victim) == precious
    assert [e["event"] for e in run_folder.read_log(run / "log.jsonl")][-1] == "done"
