import json

import numpy as np
import pytest

from ctxctrl.apps import cli
from ctxctrl.evaluation.reproduce import fig3, fig3_figure, table3
from ctxctrl.plants.evaporator import EVAPORATOR


def test_fig3_same_input_spreads_the_class():
    t = fig3(n_plants=5, length=40, plant=EVAPORATOR)
    assert t.x.shape == (5, 40, 2)
    np.testing.assert_allclose(t.u[:, 0], [[191.713, 215.888]] * 5, atol=1e-2)
    assert np.ptp(t.y_true[:, -1]) > 0.5
    assert len(fig3_figure(t).data) == 5


def _log(path, lines):
    path.write_text("\n".join(json.dumps(x) for x in lines) + "\n")
    return path


def test_table3_from_a_training_log(tmp_path):
    log = _log(
        tmp_path / "log.jsonl",
        [
            {"event": "start"},
            {
                "event": "stage_end",
                "stage": 1,
                "iters": 120,
                "wall_s": 3600.0,
                "val_m_rmse": 0.05,
                "reason": "tolerance",
            },
            {"event": "stage_end", "stage": 2, "iters": 80, "wall_s": 1800.0, "val_m_rmse": 0.1, "reason": "budget"},
        ],
    )
    table = table3(log)
    assert table["iterations"].tolist() == [120, 80]
    np.testing.assert_allclose(table["training time [h]"], [1.0, 0.5])
    assert table["paper iterations"].tolist() == [19780, 6279]


def test_table3_tolerates_a_cut_last_line(tmp_path):
    log = _log(
        tmp_path / "log.jsonl",
        [{"event": "stage_end", "stage": 1, "iters": 3, "wall_s": 36.0, "val_m_rmse": 0.2, "reason": "budget"}],
    )
    with open(log, "a") as f:
        f.write('{"event": "iter", "it')  # a run killed mid-write
    assert table3(log)["iterations"].tolist() == [3]


def test_table3_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        table3(tmp_path / "missing.jsonl")
    with pytest.raises(ValueError, match="stage_end"):
        table3(_log(tmp_path / "empty.jsonl", [{"event": "start"}]))


def test_cli_reproduce_writes_files(tmp_path, capsys):
    log = _log(
        tmp_path / "log.jsonl",
        [{"event": "stage_end", "stage": 1, "iters": 3, "wall_s": 36.0, "val_m_rmse": 0.2, "reason": "budget"}],
    )
    assert cli.main(["reproduce", "--out", str(tmp_path / "out"), "--log", str(log), "--plants", "3"]) == 0
    assert (tmp_path / "out" / "fig3.html").is_file() and (tmp_path / "out" / "table3.csv").is_file()
    assert cli.main(["reproduce", "--what", "fig9", "--out", str(tmp_path)]) == 2
    assert "fig9" in capsys.readouterr().err


def test_a_missing_log_fails_before_anything_is_written(tmp_path, capsys):
    """Issue 26, case 5: `--log runs/missing/log.jsonl` replaced fig3.csv / fig3.html before failing."""
    from ctxctrl.apps.cli import main

    out = tmp_path / "out"
    out.mkdir()
    (out / "fig3.csv").write_text("committed\n")
    (out / "fig3.html").write_text("<p>committed</p>")
    code = main(["reproduce", "--out", str(out), "--log", str(tmp_path / "runs" / "missing" / "log.jsonl")])
    assert code == 2 and "not found" in capsys.readouterr().err
    assert (out / "fig3.csv").read_text() == "committed\n" and (out / "fig3.html").read_text() == "<p>committed</p>"
    assert sorted(p.name for p in out.iterdir()) == ["fig3.csv", "fig3.html"]


def test_table3_of_a_log_with_hostile_lines_gives_the_trainer_s_records_only(tmp_path):
    from ctxctrl.evaluation.reproduce import table3

    log = tmp_path / "log.jsonl"
    good = '{"event": "stage_end", "stage": 1, "name": "s", "iters": 5, "wall_s": 7.2, "val_m_rmse": 0.1}\n'
    log.write_text(
        "[" * 100_000
        + "]" * 100_000
        + "\n"
        + '{"event": "stage_end", "stage": 1e400}\n'
        + '{"event": "stage_end", "stage": "2"}\n'
        + '{"event": "stage_end", "stage": '
        + "9" * 401
        + "}\n"
        + good
    )
    table = table3(log)
    assert list(table["stage"]) == [1] and list(table["iterations"]) == [5]
