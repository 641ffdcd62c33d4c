"""Display names and colours of the controllers, as their kinds register them (:mod:`ctxctrl.registry`).

A controller has a registry name (``"contextual"``, ``"pid"``, ``"nmpc-oracle-10"``, ``"pi-simc"``, see
:func:`ctxctrl.registry.parse_controller_name`) and a display name, the one its trajectories carry and
every table, legend and widget shows (``"contextual"``, ``"PID"``, ``"NMPC oracle N=10"``,
``"NMPC id N=5 EKF"``, ``"PI SIMC"``). Each kind registers how its names are shown and read back and its
colours; this module asks the registry, for registry and display names alike. It also holds the NMPC's
estimator suffixes (the NMPC and its kinds share them) and the colours of the reference and of y_d.
"""

from __future__ import annotations

from . import registry

__all__ = [
    "REFERENCE_COLOR",
    "DESIRED_COLOR",
    "BOUND_COLOR",
    "OTHER_COLORS",
    "PREDICTED_COLOR",
    "EPISODE_COLOR",
    "translucent",
    "NMPC_ESTIMATORS",
    "NMPC_DISPLAY_SUFFIXES",
    "nmpc_display_name",
    "kind_labels",
    "display_name",
    "kind_of",
    "color",
    "comparison_colors",
    "DISTINCT_COLORS",
]

# The signals' colours are apart from every controller's and from each other (tests/test_display_names.py holds
# them there): black for r, a magenta for y_d (a grey y_d looked black beside r in the reference preview, both
# thin and broken), a cyan no controller kind uses for a model's ŷ, and a light grey for an actuator's bounds.
REFERENCE_COLOR = "#000000"  #: the step reference r (dotted) and an observed output
DESIRED_COLOR = "#dd00dd"  #: the reference model's output y_d = M r (dashed)
BOUND_COLOR = "#9a9a9a"  #: an input's bounds (thin dotted lines on its panel)
PREDICTED_COLOR = "#17becf"  #: an identified model's predicted output ŷ
EPISODE_COLOR = "#404050"  #: the legend entries that name an episode by its dash style (a dark neutral)
OTHER_COLORS = ("#8c564b", "#e377c2", "#bcbd22")  #: names of no registered kind

#: Registry name suffix of an NMPC -> its ``state_estimate``.
NMPC_ESTIMATORS = {"": "true", "-ekf": "ekf", "-of": "offset-free"}
#: ``state_estimate`` of an NMPC -> the suffix of its display name.
NMPC_DISPLAY_SUFFIXES = {"true": "", "ekf": " EKF", "offset-free": " offset-free"}


def nmpc_display_name(kind: str, horizon: int, state_estimate: str = "true") -> str:
    """Display name of an NMPC: ``kind`` ``"oracle"`` or ``"id"``, e.g. ``"NMPC id N=5 EKF"``.

    Examples
    --------
    >>> nmpc_display_name("oracle", 10), nmpc_display_name("id", 5, "offset-free")
    ('NMPC oracle N=10', 'NMPC id N=5 offset-free')
    """
    return f"NMPC {kind} N={horizon}{NMPC_DISPLAY_SUFFIXES[state_estimate]}"


def kind_labels() -> dict[str, str]:
    """Registered kind -> what a widget offering it shows (``{"pid": "PID", ...}``), in listing order."""
    return {k.kind: k.label for k in registry.kinds()}


def display_name(name: str, ekf: bool = False) -> str:
    """Display name of a registry name (``"nmpc-oracle-10"`` -> ``"NMPC oracle N=10"``); a display name or a
    name of no registered kind is returned unchanged (``ekf``: an NMPC without a suffix gets the EKF's).

    Examples
    --------
    >>> display_name("nmpc-id-5", ekf=True), display_name("nmpc-oracle-10-of"), display_name("pid")
    ('NMPC id N=5 EKF', 'NMPC oracle N=10 offset-free', 'PID')
    """
    name = str(name)
    for spec in registry.kinds():
        params = spec.match(name)
        if params is not None:
            return spec.display(params, ekf)
    return name


def kind_of(name: str) -> str | None:
    """The registered kind of a registry or display name (``"NMPC id N=5"`` -> ``"nmpc-id"``), else None."""
    found = registry.find(name)
    return found[0].kind if found else None


def color(name: str) -> str:
    """The colour of a controller, from its registry or display name (the same for both).

    Examples
    --------
    >>> color("nmpc-oracle-10") == color("NMPC oracle N=10") != color("NMPC oracle N=5")
    True
    >>> color("nmpc-id-10-of") == color("NMPC id N=10 offset-free") != color("NMPC id N=10")
    True
    """
    found = registry.find(name)
    if found is None:  # a name of no registered kind: a stable colour from its characters
        return OTHER_COLORS[sum(map(ord, str(name))) % len(OTHER_COLORS)]
    spec, params = found
    return spec.color(params)


def translucent(color: str, alpha: float) -> str:
    """``"#rrggbb"`` as a Plotly ``"rgba(r,g,b,alpha)"`` (a band drawn in a line's own colour).

    Examples
    --------
    >>> translucent("#1f77b4", 0.2)
    'rgba(31,119,180,0.2)'
    """
    r, g, b = (int(color[i : i + 2], 16) for i in (1, 3, 5))
    return f"rgba({r},{g},{b},{alpha:g})"


def comparison_colors(names) -> dict[str, str]:
    """The colour of each controller of one comparison (registry or display names, in its order): each its
    :func:`color`, except the contextual controllers of named checkpoints, which take the checkpoint colours in
    turn (two checkpoints of one comparison are told apart; :func:`color` picks one from the label alone).

    Examples
    --------
    >>> c = comparison_colors(["contextual", "contextual (runs/a)", "contextual (runs/b)", "PID"])
    >>> c["contextual"] == color("contextual"), c["contextual (runs/a)"] != c["contextual (runs/b)"]
    (True, True)
    """
    from .controllers.standard import CHECKPOINT_COLORS

    out, checkpoints = {}, 0
    for name in dict.fromkeys(map(str, names)):
        found = registry.find(name)
        if found is not None and found[0].kind == "contextual" and (found[1].get("path") or found[1].get("label")):
            out[name] = CHECKPOINT_COLORS[checkpoints % len(CHECKPOINT_COLORS)]
            checkpoints += 1
        else:
            out[name] = color(name)
    return _distinct(out)


#: colours a comparison falls back on when two of its controllers' own colours are too alike (Plotly's qualitative
#: palette: no two of these are close)
DISTINCT_COLORS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#bcbd22", "#17becf")
MIN_COLOR_DISTANCE = 90.0  #: the least RGB distance (0-441) between two controllers' colours in one chart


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
