import subprocess
import sys

import pytest

from ctxctrl.cli import main


@pytest.mark.parametrize("argv, match", [
    (["train", "--out", "{tmp}/r", "--max-iters", "0"], "--max-iters must be an integer >= 1"),
    (["train", "--out", "{tmp}/r", "--stages", "7"], "run_stages"),
    (["train", "--out", "{tmp}/r", "--stages", "3,1"], "run_stages"),
    (["train", "--out", "{tmp}/r", "--batch-size", "-4"], "batch_size"),
    (["train", "--out", "{tmp}/r", "--config", "{tmp}/missing.toml"], "does not exist"),
    (["train", "--out", "{tmp}/r", "--set", "stage=2"], "unknown training setting"),
    (["train", "--out", "{tmp}/r", "--init", "{tmp}/nothing.pt", "--max-iters", "1"], "does not exist"),
    (["train", "--out", "{tmp}/r", "--plant", "nope"], "unknown plant class 'nope'"),
])
def test_train_command_errors_are_one_line_and_exit_2(tmp_path, capsys, argv, match):
    code = main([a.replace("{tmp}", str(tmp_path)) for a in argv])
    err = capsys.readouterr().err
    assert code == 2
    assert match in err and "Traceback" not in err and err.count("\n") == 1


def test_unwritable_output_folder(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    code = main(["train", "--out", str(blocker / "run"), "--max-iters", "1"])
    assert code == 2 and "file" in capsys.readouterr().err


def test_help_lists_every_command():
    out = subprocess.run([sys.executable, "-m", "ctxctrl", "--help"], capture_output=True, text=True, check=True).stdout
    for name in ("train", "evaluate", "reproduce", "plants"):
        assert name in out
