"""The controller and experiment registries: one registration per kind and section, read by names, evaluate,
the CLI and the pages; an unknown name is an error; a new kind is one registration."""

import numpy as np
import pytest

from ctxctrl import plants
from ctxctrl.controllers import names as display_names
from ctxctrl.apps import evaluate_cli
from ctxctrl.evaluation import comparison, evaluate
from ctxctrl.evaluation import experiments
from ctxctrl.controllers import registry
from ctxctrl.controllers.base import ConstantInput
from ctxctrl.evaluation.folder import SECTION_PREFIX
from ctxctrl.plants.evaporator import EVAPORATOR
from ctxctrl.controllers.registry import ControllerKind

BASELINES = ("pi-simc", "pid-fixed", "nmpc-robust-10")


@pytest.mark.parametrize("spec", registry.kinds(), ids=lambda k: k.kind)
def test_every_kind_parses_shows_and_colours_its_names(spec):
    name = spec.example(5)
    assert registry.parse_controller_name(name)[0] == spec.kind
    shown = display_names.display_name(name)
    assert display_names.kind_of(shown) == display_names.kind_of(name) == spec.kind  # the display name reads back
    assert display_names.color(shown) == display_names.color(name)
    assert display_names.display_name(shown) == shown  # a display name stays as it is
    assert spec.label == display_names.kind_labels()[spec.kind]


def test_kinds_are_unique_and_colours_distinct_per_default_row():
    kinds = [k.kind for k in registry.kinds()]
    assert len(kinds) == len(set(kinds)) >= 7
    rows = registry.section_controllers("paper")
    assert len({display_names.color(n) for n in rows}) == len(rows)


def test_unknown_names_are_errors_never_dropped():
    with pytest.raises(ValueError, match="allowed: .*pi-simc.*nmpc-robust-<N>"):
        registry.parse_controller_name("lqr")
    with pytest.raises(ValueError, match="horizon"):
        registry.make_controller("nmpc-robust-0", plant=EVAPORATOR)
    with pytest.raises(ValueError, match="unknown controller 'lqr'"):
        comparison.compare(["pid", "lqr"], EVAPORATOR.nominal_plant(), np.full(5, 25.0), workers=1)
    assert display_names.kind_of("LQR") is None and display_names.display_name("LQR") == "LQR"


def test_dead_names_are_gone():
    for attr in ("controller_kind", "CONTROLLER_KINDS", "DEFAULT_CONTROLLERS"):
        assert not hasattr(registry, attr)
    assert not hasattr(display_names, "_parse") and not hasattr(display_names, "KIND_LABELS")
    assert not hasattr(evaluate, "DEFAULT_CONTROLLERS")


@pytest.mark.parametrize("section", evaluate.SECTIONS)
def test_every_section_default_set_has_the_baselines(section):
    rows = evaluate.SECTION_CONTROLLERS[section]
    assert set(BASELINES) <= set(rows) and {"contextual", "pid"} <= set(rows)
    for name in rows:
        registry.parse_controller_name(name)


def test_oracles_are_marked():
    assert registry.is_oracle("nmpc-oracle-10-ekf") and registry.is_oracle("NMPC id N=10")
    assert not registry.is_oracle("NMPC id N=10 EKF") and not registry.is_oracle("PID fixed")
    assert not registry.is_oracle("NMPC robust N=10") and not registry.is_oracle("contextual")
    assert registry.runs_in_pool("nmpc-robust-5") and not registry.runs_in_pool("pid-fixed")


@pytest.fixture
def hold_kind():
    """A kind registered in the test: the input held (one registration, nothing else edited)."""
    spec = registry.register(
        ControllerKind(
            "hold",
            "hold",
            "hold",
            "hold",
            lambda name, *, plant, **_: _Hold(plant),
            display=lambda p, ekf: "hold",
            display_pattern="hold",
            color=lambda p: "#000001",
            defaults={"noise-free": ("hold",)},
            example=lambda horizon: "hold",
        )
    )
    yield spec
    registry._KINDS.pop("hold")


class _Hold(ConstantInput):
    name = "hold"

    def __init__(self, plant):
        self.plant = plant


def test_a_new_kind_is_one_registration(hold_kind):
    assert "hold" in evaluate.SECTION_CONTROLLERS["noise-free"] and "hold" in display_names.kind_labels()
    assert display_names.color("hold") == "#000001"
    res = evaluate.noise_free_comparison(["hold", "pid"], n_plants=2, length=10, workers=1, plant=EVAPORATOR)
    assert set(res.trajectories) == {"hold", "PID"}
    assert np.all(res.trajectories["hold"].u == EVAPORATOR.u0)
    with pytest.raises(ValueError, match="registered already"):
        registry.register(hold_kind)


def test_every_section_is_an_experiment_with_its_prefix_and_figures():
    assert [e.section for e in experiments.experiments()] == list(evaluate.SECTIONS) == list(SECTION_PREFIX)
    for e in experiments.experiments():
        assert e.prefix == SECTION_PREFIX[e.section] and callable(e.run) and callable(e.function)
    assert experiments.get("paper-sd").applies(EVAPORATOR) and not experiments.get("paper-sd").applies(
        plants.get("cstr")
    )
    with pytest.raises(ValueError, match="unknown section"):
        experiments.get("nope")


def test_comparison_markdown_has_the_best_non_oracle_line():
    res = evaluate.noise_free_comparison(
        ["pid", "pi-simc", "nmpc-oracle-2"], n_plants=2, length=12, workers=1, plant=EVAPORATOR
    )
    assert experiments.for_result(res).section == "paper"
    line = experiments.best_non_oracle_line(res)
    assert line.startswith("best non-oracle (M-RMSE median [%]): ") and "NMPC oracle" not in line


def test_paper_protocol_under_the_authors_noise_reading_shows_their_figures():
    res = evaluate.paper_protocol(["pid"], n_plants=2, length=10, workers=1, noise_reading="sd", plant=EVAPORATOR)
    assert (res.settings["process_var"], res.settings["measurement_var"]) == pytest.approx((0.01, 0.01))
    text = evaluate_cli._section_text(res)
    assert "| authors (published) | 0.2344 (0.0369) | 0.4097 (0.5288) | 0.5071 (0.3984) |" in text
    assert "best non-oracle" in text
    assert "authors (published)" not in evaluate_cli._section_text(
        evaluate.paper_protocol(["pid"], n_plants=2, length=10, workers=1, plant=EVAPORATOR)
    )
    with pytest.raises(ValueError, match="noise_reading"):
        evaluate.paper_protocol(["pid"], n_plants=1, length=5, noise_reading="std", plant=EVAPORATOR)


def test_cli_refuses_a_section_that_does_not_apply(tmp_path, capsys):
    from ctxctrl.apps import cli

    assert cli.main(["evaluate", "--plant", "cstr", "--sections", "paper-sd", "--out", str(tmp_path / "o")]) == 2
    assert "do not apply to the cstr" in capsys.readouterr().err and not (tmp_path / "o").exists()


def test_contextual_names_of_checkpoint_files_show_their_folder_and_build_their_own_controller(tmp_path):
    from test_evaluate import tiny_checkpoint

    a = registry.contextual_name("runs/walk1/controller.pt")
    b = registry.contextual_name("/srv/ctxctrl/checkpoints/evaporator/controller.pt")
    assert (a, registry.contextual_name(None)) == ("contextual@runs/walk1/controller.pt", "contextual")
    assert [display_names.display_name(n) for n in (a, b)] == [
        "contextual (runs/walk1)",
        "contextual (checkpoints/evaporator)",
    ]
    assert display_names.display_name("contextual@/tmp/x/best.pt") == "contextual (x/best.pt)"
    for name in (a, b):
        shown = display_names.display_name(name)
        assert display_names.kind_of(shown) == display_names.kind_of(name) == "contextual"
        assert display_names.color(shown) == display_names.color(name) != display_names.color("contextual")
    assert display_names.color(a) != display_names.color(b)
    assert registry.contextual_checkpoint(a) == "runs/walk1/controller.pt"
    assert registry.contextual_checkpoint("contextual", "x.pt") == "x.pt"
    path = tiny_checkpoint(tmp_path / "runs" / "mine" / "controller.pt")
    ctrl = registry.make_controller(registry.contextual_name(path), contextual_path="ignored.pt", plant=EVAPORATOR)
    assert ctrl.name == "contextual (runs/mine)" and ctrl.meta["iter"] == 1
    with pytest.raises(ValueError, match=r"contextual \(.*missing.pt\) skipped: no checkpoint loaded"):
        registry.make_controller(registry.contextual_name(tmp_path / "missing.pt"), plant=EVAPORATOR)
    with pytest.raises(ValueError, match="non-empty file path on one line"):
        registry.contextual_name("")


def test_a_controller_name_is_parsed_once_into_a_spec_that_carries_its_checkpoint(tmp_path):
    path = str(tmp_path / "a" / "controller.pt")
    spec = registry.parse(registry.contextual_name(path))
    assert (spec.kind.kind, spec.checkpoint, spec.horizon) == ("contextual", path, None)
    assert registry.parse(spec) is spec  # an object travels as it is
    nmpc = registry.parse("nmpc-oracle-10-ekf")
    assert (nmpc.kind.kind, nmpc.horizon, nmpc.checkpoint) == ("nmpc-oracle", 10, None)
    with pytest.raises(ValueError, match="unknown controller 'nope'"):
        registry.parse("nope")


def test_the_in_context_baseline_and_oracles_are_registry_names():
    from ctxctrl.evaluation.results import FIXED_PID, ORACLES

    assert registry.kind(FIXED_PID).kind == "pid-fixed"
    assert [registry.parse(o).kind.kind for o in ORACLES] == ["nmpc-oracle", "nmpc-oracle"]
    assert display_names.display_name(FIXED_PID) == "PID fixed"  # what committed results call it, unchanged
