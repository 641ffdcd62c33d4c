import subprocess
import sys

import pytest

from ctxctrl.apps.cli import main


@pytest.mark.parametrize(
    "argv, match",
    [
        (["train", "--out", "{tmp}/r", "--max-iters", "0"], "--max-iters must be an integer in [1, 1000000]"),
        (["train", "--out", "{tmp}/r", "--stages", "7"], "run_stages"),
        (["train", "--out", "{tmp}/r", "--stages", "3,1"], "run_stages"),
        (["train", "--out", "{tmp}/r", "--batch-size", "-4"], "batch_size"),
        (["train", "--out", "{tmp}/r", "--config", "{tmp}/missing.toml"], "does not exist"),
        (["train", "--out", "{tmp}/r", "--set", "stage=2"], "unknown training setting"),
        (["train", "--out", "{tmp}/r", "--init", "{tmp}/nothing.pt", "--max-iters", "1"], "does not exist"),
        (["train", "--out", "{tmp}/r", "--plant", "nope"], "unknown plant class 'nope'"),
    ],
)
def test_train_command_errors_are_one_line_and_exit_2(tmp_path, capsys, argv, match):
    code = main([a.replace("{tmp}", str(tmp_path)) for a in argv])
    err = capsys.readouterr().err
    assert code == 2
    assert match in err and "Traceback" not in err and err.count("\n") == 1


def test_unwritable_output_folder(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    code = main(["train", "--out", str(blocker / "run"), "--max-iters", "1"])
    err = capsys.readouterr().err
    assert code == 2  # one line: the command, what went wrong and where
    assert err.startswith("ctxctrl train: error: ") and err.count("\n") == 1
    assert "Not a directory" in err and str(blocker / "run") in err


def test_help_lists_every_command():
    out = subprocess.run([sys.executable, "-m", "ctxctrl", "--help"], capture_output=True, text=True, check=True).stdout
    expected = ("train", "evaluate", "reproduce", "plants", "export", "serve", "plant-server")
    assert "{" + ",".join(expected) + "}" in out  # the usage line names each command once, no other
    listed = [line.split()[0] for line in out.splitlines() if line.startswith("    ") and not line.startswith("     ")]
    assert listed == list(expected)  # each with its own help line


def test_plants_lists_both_classes_with_their_units(capsys):
    assert main(["plants"]) == 0
    out = capsys.readouterr().out
    blocks = {b.split(":", 1)[0]: b for b in out.strip().split("\n\n")}
    assert {"evaporator", "cstr"} <= set(blocks)
    for block in blocks.values():
        assert "states:" in block and "inputs:" in block and "sample time" in block
    for text in ("X2 [%]", "P2 [kPa]", "P100 [kPa]", "F200 [kg/min]", "output:  X2 [%]", "sample time 1 s"):
        assert text in blocks["evaporator"], text
    for text in ("Ca [mol/L]", "T [K]", "Tc [K] [295, 302]", "output:  Ca [mol/L]", "sample time 15 s"):
        assert text in blocks["cstr"], text
    assert main(["plants", "cstr", "--constants"]) == 0
    out = capsys.readouterr().out
    assert "evaporator:" not in out and "EA_over_R" in out and "1/min" in out
    assert main(["plants", "nope"]) == 2 and "unknown plant class 'nope'" in capsys.readouterr().err


def test_evaluate_plant_cstr_tiny_writes_mol_per_litre_into_its_class_folder(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("CTXCTRL_QUIET", "1")
    code = main(
        [
            "evaluate",
            "--plant",
            "cstr",
            "--sections",
            "noise-free",
            "--controllers",
            "pid",
            "--noise-free-plants",
            "2",
            "--length",
            "20",
            "--workers",
            "1",
            "--no-html",
        ]
    )
    assert code == 0, capsys.readouterr().err
    text = capsys.readouterr().out
    assert "M-RMSE median [mol/L]" in text and "[%]" not in text
    out = tmp_path / "results" / "evaluate" / "cstr"  # the default --out: results/evaluate/<class>
    assert (out / "noise_free_summary.csv").is_file() and (out / "index.json").is_file()
    assert "M-RMSE [mol/L]" in (out / "noise_free_episodes.csv").read_text().splitlines()[0]
    assert not (tmp_path / "results" / "evaluate" / "evaporator").exists()
    # a section of the evaporator's authors only is refused for the CSTR, before anything is written
    assert (
        main(
            [
                "evaluate",
                "--plant",
                "cstr",
                "--out",
                str(tmp_path / "sd"),
                "--sections",
                "paper-sd",
                "--controllers",
                "pid",
            ]
        )
        == 2
    )
    assert "do not apply to the cstr" in capsys.readouterr().err and not (tmp_path / "sd").exists()


def test_the_fast_lane_leaves_out_only_tests_that_exist():
    """conftest.SLOW_TESTS names tests by file and name: a renamed or removed test must leave the list too."""
    import ast
    from pathlib import Path

    from conftest import SLOW_TESTS

    for file, names in SLOW_TESTS.items():
        tree = ast.parse((Path(__file__).parent / file).read_text())
        defined = {n.name for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))}
        assert set(names) <= defined, (file, sorted(set(names) - defined))
