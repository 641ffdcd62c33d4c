"""Colours (ctxctrl.controllers.names, ctxctrl.sim.style): every controller's apart from the signals' (r, y_d, ŷ),
and the figures use them."""

import dataclasses

import numpy as np
import pytest

import ctxctrl
from ctxctrl.controllers import names as display_names
from ctxctrl.controllers import registry
from ctxctrl.evaluation.results import ComparisonResult
from ctxctrl.controllers.identify import identify
from ctxctrl.plants import Noise
from ctxctrl.sim.trajectory import style_figure
from ctxctrl.plants.evaporator import EVAPORATOR
from ctxctrl.sim.references import preview_figure

APART = 25.0  #: least CIE76 colour difference between a signal and a controller (about 2 is "just noticeable")


def lab(color: str) -> np.ndarray:
    """CIELAB (D65) of an sRGB ``"#rrggbb"``."""
    c = np.array([int(color[i : i + 2], 16) for i in (1, 3, 5)]) / 255
    c = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    xyz = np.array([[0.4124, 0.3576, 0.1805], [0.2126, 0.7152, 0.0722], [0.0193, 0.1192, 0.9505]]) @ c
    f = xyz / np.array([0.95047, 1.0, 1.08883])
    f = np.where(f > 0.008856, np.cbrt(f), 7.787 * f + 16 / 116)
    return np.array([116 * f[1] - 16, 500 * (f[0] - f[1]), 200 * (f[1] - f[2])])


def difference(a: str, b: str) -> float:
    return float(np.linalg.norm(lab(a) - lab(b)))


def controller_names() -> list[str]:
    """Every registered kind's names: short and long horizons, every estimator suffix its form offers."""
    names = set()
    for spec in registry.kinds():
        for horizon in (5, 10):
            base = spec.example(horizon)
            names.add(base)
            names.update(base + suffix for suffix in display_names.NMPC_ESTIMATORS if suffix and suffix in spec.form)
    return sorted(names)


SIGNALS = {
    "y_d": display_names.DESIRED_COLOR,
    "ŷ": display_names.PREDICTED_COLOR,
    "r": display_names.REFERENCE_COLOR,
}


@pytest.mark.parametrize("signal", SIGNALS)
def test_no_controller_is_drawn_in_a_colour_close_to_a_signals(signal):
    """Issue 27 item 10: the offset-free oracle NMPC's orange was close to y_d's orange (ΔE 18), the
    identification plot's ŷ the oracle NMPC's red (ΔE 0)."""
    names = controller_names()
    assert "nmpc-oracle-10-of" in names and "nmpc-id-5-ekf" in names and "pi-simc" in names
    colors = {n: display_names.color(n) for n in names} | {f"other {c}": c for c in display_names.OTHER_COLORS}
    close = {n: round(difference(SIGNALS[signal], c), 1) for n, c in colors.items()}
    assert min(close.values()) >= APART, sorted(close.items(), key=lambda kv: kv[1])[:3]


def test_the_signals_are_apart_from_each_other_and_the_preview_draws_them_so():
    """Issue 35: r (black) and y_d (grey then) both looked black in the reference preview."""
    pairs = [(a, b) for a in SIGNALS for b in SIGNALS if a < b]
    close = {(a, b): round(difference(SIGNALS[a], SIGNALS[b]), 1) for a, b in pairs}
    assert min(close.values()) >= APART, close
    assert difference(display_names.DESIRED_COLOR, display_names.EPISODE_COLOR) >= APART
    fig = preview_figure(ctxctrl.step_reference([(0, 25.0), (10, 22.0)], length=30, plant=EVAPORATOR), plant=EVAPORATOR)
    drawn = {t.name: t.line.color for t in fig.data}
    assert drawn["r"] == display_names.REFERENCE_COLOR and drawn["y_d (reference model)"] == display_names.DESIRED_COLOR


def _two_controllers():
    plants = ctxctrl.sample_plants(2, seed=0, plant=EVAPORATOR)
    r = ctxctrl.step_reference([(0, 25.0), (10, 24.0)], length=30, plant=EVAPORATOR)
    traj = ctxctrl.closed_loop(ctxctrl.PID.nominal_tuned(plant=EVAPORATOR), plants, r)
    return ComparisonResult("bands", {"contextual": traj, "PID": traj}, plants)


def test_fig6_bands_draw_each_controller_in_its_own_colour():
    """Issue 27 item 10: every panel's mean and band were the contextual controller's blue."""
    fig = _two_controllers().band_figure()
    for name in ("contextual", "PID"):
        mean = next(t for t in fig.data if t.name == f"{name}: X2 mean")
        band = next(t for t in fig.data if t.name == f"{name}: X2 ± std")
        assert mean.line.color == display_names.color(name)
        assert band.fillcolor == display_names.translucent(display_names.color(name), 0.2)
    assert {t.line.color for t in fig.data if t.name == "y_d mean"} == {display_names.DESIRED_COLOR}


def test_the_identification_plot_draws_the_prediction_in_no_controllers_colour():
    res = identify(ctxctrl.sample_plants(2, seed=4, plant=EVAPORATOR), n_samples=60, max_steps=2, noise=Noise(), seed=0)
    fig = res.figure()
    mean = next(t for t in fig.data if t.name == "predicted ŷ mean")
    assert mean.line.color == display_names.PREDICTED_COLOR
    assert mean.line.color not in {display_names.color(n) for n in controller_names()}


def test_two_checkpoints_of_one_comparison_never_share_a_colour():
    """Issue 27: a checkpoint's colour came from its label alone, so two chosen checkpoints shared one about 1
    time in 8 ("runs/a" and "runs/r4" do); one comparison now gives its checkpoints the colours in turn."""
    a, b = "contextual (runs/a)", "contextual (runs/r4)"
    assert display_names.color(a) == display_names.color(b)  # the pair the label alone cannot tell apart
    plants = ctxctrl.sample_plants(2, seed=0, plant=EVAPORATOR)
    r = ctxctrl.step_reference([(0, 25.0), (10, 24.0)], length=20, plant=EVAPORATOR)
    traj = ctxctrl.closed_loop(ctxctrl.PID.nominal_tuned(plant=EVAPORATOR), plants, r)
    named = {n: dataclasses.replace(traj, name=n) for n in ("contextual", a, b, "PID")}
    result = ComparisonResult("checkpoints", named, plants)
    colors = display_names.comparison_colors(named)
    assert len(set(colors.values())) == 4 and colors["contextual"] == display_names.color("contextual")
    assert colors["PID"] == display_names.color("PID")
    figures = {
        "responses": ctxctrl.comparison_figure(list(named.values())),
        "bands": result.band_figure(),
        "boxes": style_figure(result.boxplot_figure("M-RMSE [%]")),  # the pages style every figure they show
    }
    for what, fig in figures.items():
        drawn = {}
        for t in fig.data:
            line = t.line.color if t.type != "box" else t.marker.color
            name = str(t.name).split(": ")[0]
            if name in (a, b) and line:
                drawn.setdefault(name, set()).add(line)
        assert drawn[a] == {colors[a]} and drawn[b] == {colors[b]}, (what, drawn)


def test_the_episode_legend_colour_is_apart_from_every_signal_and_controller():
    """Issue 27: episode_styles drew its 'episode j' legend entries in #7f7f7f, y_d's grey."""
    from ctxctrl.controllers.names import CHECKPOINT_COLORS

    colors = [display_names.color(n) for n in controller_names()] + list(CHECKPOINT_COLORS)
    colors += [*display_names.OTHER_COLORS, *SIGNALS.values()]
    assert min(difference(display_names.EPISODE_COLOR, c) for c in colors) >= APART
    from ctxctrl.apps.dashboard.display import episode_styles

    plants = ctxctrl.sample_plants(2, seed=0, plant=EVAPORATOR)
    traj = ctxctrl.closed_loop(
        ctxctrl.PID.nominal_tuned(plant=EVAPORATOR),
        plants,
        ctxctrl.step_reference([(0, 25.0)], length=10, plant=EVAPORATOR),
    )
    fig = ctxctrl.comparison_figure([traj], episodes=[0, 1])
    episode_styles(fig, [traj], [0, 1])
    legend = [t.line.color for t in fig.data if str(t.name).startswith("episode ")]
    assert legend == [display_names.EPISODE_COLOR] * 2


def test_a_comparison_never_draws_two_controllers_in_alike_colours():
    """Issue 35: PID, fixed PID and SIMC were all greens; in one comparison each controller's colour stays apart
    from the earlier ones' (and from r, y_d and ŷ) whenever the palette allows."""
    from ctxctrl.controllers.names import DISTINCT_COLORS, comparison_colors
    from ctxctrl.sim.style import _rgb_distance

    names = ["contextual", "PID", "PI SIMC", "NMPC oracle N=10", "NMPC id N=10"]
    colors = list(comparison_colors(names).values())
    assert all(_rgb_distance(a, b) >= 90 for i, a in enumerate(colors) for b in colors[:i]), colors
    assert comparison_colors(["contextual", "PID"]) == {n: display_names.color(n) for n in ("contextual", "PID")}
    assert (
        _rgb_distance(display_names.color("PID"), display_names.color("PI SIMC")) < 90
        and comparison_colors(names)["PI SIMC"] in DISTINCT_COLORS
    )
