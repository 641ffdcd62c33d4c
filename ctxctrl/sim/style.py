"""The figures' colours: the signals' (r, y_d, ŷ), and each controller's as the controller kinds give them.

The figures of the simulation layer (:mod:`ctxctrl.sim.trajectory`, :mod:`ctxctrl.sim.references`) colour a
controller's traces without knowing the controllers: the kinds' colours are registered here from above
(:func:`register_controller_colors`, called by :mod:`ctxctrl.controllers.names`, which every ``import ctxctrl``
loads); a name of no controller gets one of :data:`OTHER_COLORS` from its characters. Two controllers of one
chart whose colours are too alike are told apart (:func:`comparison_colors`).
"""

from __future__ import annotations

from typing import Callable, Iterable

__all__ = [
    "REFERENCE_COLOR",
    "DESIRED_COLOR",
    "BOUND_COLOR",
    "OTHER_COLORS",
    "PREDICTED_COLOR",
    "EPISODE_COLOR",
    "DISTINCT_COLORS",
    "translucent",
    "other_color",
    "register_controller_colors",
    "controller_colors",
    "comparison_colors",
]

# The signals' colours are apart from every controller's and from each other (tests/test_display_names.py holds
# them there): black for r, a magenta for y_d (a grey y_d looked black beside r in the reference preview, both
# thin and broken), a cyan no controller kind uses for a model's ŷ, and a light grey for an actuator's bounds.
REFERENCE_COLOR = "#000000"  #: the step reference r (dotted) and an observed output
DESIRED_COLOR = "#dd00dd"  #: the reference model's output y_d = M r (dashed)
BOUND_COLOR = "#9a9a9a"  #: an input's bounds (thin dotted lines on its panel) and the shaded set-point range
PREDICTED_COLOR = "#17becf"  #: an identified model's predicted output ŷ
EPISODE_COLOR = "#404050"  #: the legend entries that name an episode by its dash style (a dark neutral)
OTHER_COLORS = ("#8c564b", "#e377c2", "#bcbd22")  #: names of no registered kind

#: colours a comparison falls back on when two of its controllers' own colours are too alike (Plotly's qualitative
#: palette: no two of these are close)
DISTINCT_COLORS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#bcbd22", "#17becf")
MIN_COLOR_DISTANCE = 90.0  #: the least RGB distance (0-441) between two controllers' colours in one chart

#: ``colors(names) -> {name: "#rrggbb"}`` for the names of controllers among ``names`` (registered from above)
_CONTROLLER_COLORS: Callable[[list[str]], dict[str, str]] | None = None


def register_controller_colors(colors: Callable[[list[str]], dict[str, str]]) -> None:
    """Set how controllers are coloured: ``colors(names)`` gives ``{name: "#rrggbb"}`` for the names among
    ``names`` (distinct strings, in order) that name a controller, the others left out."""
    global _CONTROLLER_COLORS
    _CONTROLLER_COLORS = colors


def other_color(name: str) -> str:
    """The colour of a name of no controller: a stable one of :data:`OTHER_COLORS` from its characters."""
    return OTHER_COLORS[sum(map(ord, str(name))) % len(OTHER_COLORS)]


def translucent(color: str, alpha: float) -> str:
    """``"#rrggbb"`` as a Plotly ``"rgba(r,g,b,alpha)"`` (a band drawn in a line's own colour).

    Examples
    --------
    >>> translucent("#1f77b4", 0.2)
    'rgba(31,119,180,0.2)'
    """
    r, g, b = (int(color[i : i + 2], 16) for i in (1, 3, 5))
    return f"rgba({r},{g},{b},{alpha:g})"


def _own_colors(names: Iterable) -> tuple[list[str], dict[str, str]]:
    names = list(dict.fromkeys(map(str, names)))
    return names, ({} if _CONTROLLER_COLORS is None else _CONTROLLER_COLORS(names))


def controller_colors(names) -> dict[str, str]:
    """The colour of each name of ``names`` that names a controller (the others left out), as in
    :func:`comparison_colors`."""
    return _distinct(_own_colors(names)[1])


def comparison_colors(names) -> dict[str, str]:
    """The colour of each controller of one comparison (registry or display names, in its order): each its
    kind's (:func:`ctxctrl.controllers.names.color`; the contextual controllers of named checkpoints take the
    checkpoint colours in turn), a name of no controller :func:`other_color`; then two too alike are told apart.

    Examples
    --------
    >>> c = comparison_colors(["contextual", "contextual (runs/a)", "contextual (runs/b)", "PID"])
    >>> c["contextual (runs/a)"] != c["contextual (runs/b)"], len(set(c.values()))
    (True, 4)
    """
    names, own = _own_colors(names)
    return _distinct({name: own.get(name) or other_color(name) for name in names})


def _rgb_distance(a: str, b: str) -> float:
    def rgb(c: str) -> list[int]:
        return [int(c[i : i + 2], 16) for i in (1, 3, 5)]

    return sum((x - y) ** 2 for x, y in zip(rgb(a), rgb(b))) ** 0.5


def _distinct(colors: dict[str, str]) -> dict[str, str]:
    """``colors`` in order, each one too close to an earlier one (three greens of PID, fixed PID and SIMC, say)
    replaced by the first of :data:`DISTINCT_COLORS` far from all taken and from the signals' colours."""
    taken, out = [REFERENCE_COLOR, DESIRED_COLOR, PREDICTED_COLOR], {}
    for name, c in colors.items():
        if not (isinstance(c, str) and len(c) == 7 and c.startswith("#")):
            out[name] = c
            continue
        if any(_rgb_distance(c, t) < MIN_COLOR_DISTANCE for t in taken[3:]):
            c = next((p for p in DISTINCT_COLORS if all(_rgb_distance(p, t) >= MIN_COLOR_DISTANCE for t in taken)), c)
        taken.append(c)
        out[name] = c
    return out
