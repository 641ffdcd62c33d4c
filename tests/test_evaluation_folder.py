"""Fault tests of the evaluation folder (issue 13): a killed, failing, out-of-space or concurrent
``ctxctrl evaluate`` never leaves ``--out`` mixing two runs, and the previous files survive byte for byte."""

import errno
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ctxctrl.apps import cli
from ctxctrl.evaluation import folder as evaluation_folder
from ctxctrl.core import safe_io

ROOT = Path(__file__).resolve().parents[1]
TINY = [
    "--sections",
    "noise-free",
    "--controllers",
    "pid",
    "--noise-free-plants",
    "2",
    "--length",
    "10",
    "--no-html",
    "--workers",
    "1",
]


def _evaluate(out, seed, extra=()):
    return cli.main(["evaluate", "--out", str(out), "--seed", str(seed), *TINY, *extra])


def _snapshot(folder: Path) -> dict:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _consistent(folder: Path, seeds) -> int:
    """The seed of the complete run ``folder`` holds; fails if its files come from different runs."""
    index = json.loads((folder / evaluation_folder.INDEX).read_text())
    seed = index["args"]["seed"]
    assert seed in seeds
    data = json.loads((folder / "noise_free.json").read_text())
    assert data["settings"]["seed"] == seed + 1  # the noise-free section's own seed
    for kind, path in index["sections"]["noise-free"].items():
        if kind not in ("wall_s", "markdown"):
            assert (folder / Path(path).name).is_file(), path
    return seed


@pytest.fixture
def evaluated(tmp_path):
    out = tmp_path / "ev"
    assert _evaluate(out, 0) == 0
    return out, _snapshot(out)


def test_a_subset_of_sections_keeps_the_other_sections_files(tmp_path):
    out = tmp_path / "ev"
    assert (
        cli.main(
            [
                "evaluate",
                "--out",
                str(out),
                "--seed",
                "0",
                "--sections",
                "paper",
                "--controllers",
                "pid",
                "--paper-plants",
                "1",
                "--length",
                "5",
                "--no-html",
            ]
        )
        == 0
    )
    paper = _snapshot(out)
    assert _evaluate(out, 3) == 0
    after = _snapshot(out)
    assert all(after[name] == paper[name] for name in paper if name.startswith("paper_protocol"))
    index = evaluation_folder.read_index(out)
    assert set(index["sections"]) == {"paper", "noise-free"}
    summary = (out / evaluation_folder.SUMMARY).read_text()
    assert "## paper" in summary and "## noise-free" in summary


def test_a_bad_contextual_checkpoint_is_refused_before_the_folder_is_touched(evaluated, capsys):
    out, before = evaluated
    rc = cli.main(
        [
            "evaluate",
            "--out",
            str(out),
            "--sections",
            "noise-free",
            "--controllers",
            "contextual",
            "--contextual",
            str(out / "controler.pt"),
            "--noise-free-plants",
            "2",
            "--no-html",
        ]
    )
    assert rc == 2
    assert "controler.pt" in capsys.readouterr().err
    assert _snapshot(out) == before


def test_sigkill_at_random_moments_leaves_the_old_run_or_the_whole_new_one(evaluated):
    out, before = evaluated
    cmd = [sys.executable, "-m", "ctxctrl", "evaluate", "--out", str(out), "--seed", "5", *TINY]
    env = dict(os.environ, PYTHONPATH=str(ROOT), CTXCTRL_QUIET="1")
    t0 = time.perf_counter()
    subprocess.run(cmd, env=env, check=True, capture_output=True, cwd=out.parent)  # how long one run takes
    duration = time.perf_counter() - t0
    shutil.rmtree(out)
    assert _evaluate(out, 0) == 0
    before = _snapshot(out)
    rng = random.Random(13)
    outcomes = []
    for _ in range(6):
        proc = subprocess.Popen(cmd, env=env, cwd=out.parent, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(rng.uniform(0.5, 1.0) * duration)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        if _snapshot(out) == before:
            outcomes.append("old")
        else:
            assert _consistent(out, {5}) == 5  # the new run arrived whole
            outcomes.append("new")
            shutil.rmtree(out)
            assert _evaluate(out, 0) == 0
            before = _snapshot(out)
    assert "old" in outcomes, outcomes  # at least one kill landed inside a run
    assert _evaluate(out, 7) == 0  # a later run cleans up what the kills left beside the folder
    assert not list(out.parent.glob(".ev.staging-*"))


@pytest.mark.parametrize("fail_at", range(5))
def test_disk_full_at_any_write_leaves_the_previous_files_intact(evaluated, monkeypatch, capsys, fail_at):
    out, before = evaluated
    real = safe_io._atomic_write
    calls = []

    def full(path, write):
        calls.append(path)
        if len(calls) > fail_at:
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return real(path, write)

    monkeypatch.setattr(safe_io, "_atomic_write", full)
    assert _evaluate(out, 5) == 2
    assert "No space left" in capsys.readouterr().err
    assert _snapshot(out) == before
    assert not list(out.parent.glob(".ev.staging-*"))


def test_disk_full_on_a_real_small_file_system(tmp_path, capsys):
    mnt = tmp_path / "small"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=40k", "tmpfs", str(mnt)], capture_output=True).returncode:
        pytest.skip("cannot mount a tmpfs here (needs root); the monkeypatched ENOSPC test covers the logic")
    try:
        out = mnt / "ev"
        assert _evaluate(out, 0) == 0
        before = _snapshot(out)
        rc = cli.main(
            [
                "evaluate",
                "--out",
                str(out),
                "--seed",
                "1",
                "--sections",
                "noise-free",
                "--controllers",
                "pid",
                "--noise-free-plants",
                "60",
                "--length",
                "40",
                "--workers",
                "1",
            ]
        )  # too big to fit
        assert rc == 2
        assert "No space left" in capsys.readouterr().err
        assert _snapshot(out) == before
    finally:
        subprocess.run(["umount", str(mnt)], check=True)


def test_a_second_writer_is_refused_while_the_first_holds_the_folder(evaluated, capsys):
    out, before = evaluated
    with evaluation_folder.writing(out, []):  # rewrites no section: the folder comes back as it was
        assert _evaluate(out, 5) == 2
    assert "another `ctxctrl evaluate` is writing into" in capsys.readouterr().err
    assert _snapshot(out) == before


def test_two_concurrent_evaluate_processes_never_mix(evaluated):
    out, _ = evaluated
    env = dict(os.environ, PYTHONPATH=str(ROOT), CTXCTRL_QUIET="1")
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "ctxctrl", "evaluate", "--out", str(out), "--seed", str(s), *TINY],
            env=env,
            cwd=out.parent,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for s in (11, 12)
    ]
    results = [(p.wait(), p.stderr.read()) for p in procs]
    for rc, err in results:
        assert rc == 0 or (rc == 2 and "another `ctxctrl evaluate`" in err), err
    winners = {s for s, (rc, _) in zip((11, 12), results) if rc == 0}
    assert winners
    assert _consistent(out, winners) in winners


def test_a_kill_between_the_fallback_renames_is_repaired_by_the_next_writer(evaluated, monkeypatch):
    out, before = evaluated
    monkeypatch.setattr(evaluation_folder, "_exchange", lambda a, b: False)  # a file system without RENAME_EXCHANGE
    real_rename = os.rename
    calls = []

    def killed_after_first(src, dst):
        calls.append(src)
        if len(calls) == 2:
            raise KeyboardInterrupt("killed between the two renames")
        return real_rename(src, dst)

    monkeypatch.setattr(evaluation_folder.os, "rename", killed_after_first)
    monkeypatch.setattr(evaluation_folder.shutil, "rmtree", lambda *a, **k: None)  # a killed process cleans nothing
    with pytest.raises(KeyboardInterrupt):
        with evaluation_folder.writing(out, ["noise-free"]) as staged:
            (staged.path / "noise_free.json").write_text("{}")
    assert not out.exists()
    monkeypatch.undo()
    with evaluation_folder.writing(out, []):  # the next writer restores the backup first
        assert _snapshot(out) == before
    assert _snapshot(out) == before


def test_a_folder_of_one_class_refuses_another_class_run_before_any_write(evaluated, capsys):
    """Issue 34: `evaluate --plant cstr --out <an evaporator folder>` exited 0 and replaced its section."""
    out, before = evaluated
    assert evaluation_folder.read_index(out)["plant"] == "evaporator"
    parent = sorted(os.listdir(out.parent))
    assert _evaluate(out, 1, ["--plant", "cstr"]) == 2
    err = capsys.readouterr().err
    assert "evaporator" in err and "cstr" in err and "another --out" in err, err
    assert _snapshot(out) == before
    assert sorted(os.listdir(out.parent)) == parent  # no lock, staging folder or backup left either


def test_a_folder_written_before_the_index_recorded_its_class_is_known_by_its_sections(evaluated, capsys):
    out, _ = evaluated
    index = json.loads((out / evaluation_folder.INDEX).read_text())
    del index["plant"]  # as the committed folders of earlier versions
    (out / evaluation_folder.INDEX).write_text(json.dumps(index))
    assert evaluation_folder.folder_plants(out) == {"evaporator"}  # from noise_free.json's settings
    before = _snapshot(out)
    with pytest.raises(ValueError, match="evaporator class, this run is of the cstr class"):
        evaluation_folder.check_out(out, "cstr")
    with pytest.raises(ValueError, match="cstr"):
        with evaluation_folder.writing(out, ["noise-free"], plant="cstr"):
            pytest.fail("the body must not run")
    assert _snapshot(out) == before
    evaluation_folder.check_out(out, "evaporator")  # its own class is welcome
    assert _evaluate(out, 2) == 0
    assert evaluation_folder.read_index(out)["plant"] == "evaporator"  # recorded from now on


def test_the_committed_folders_know_their_class():
    for name, plant in (("cstr", "cstr"), ("evaporator", "evaporator"), ("evaporator-baselines", "evaporator")):
        assert evaluation_folder.folder_plants(ROOT / "results" / "evaluate" / name) == {plant}
