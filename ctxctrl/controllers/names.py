"""Display names and colours of the controllers, as their kinds register them (:mod:`ctxctrl.controllers.registry`).

A controller has a registry name (``"contextual"``, ``"pid"``, ``"nmpc-oracle-10"``, ``"pi-simc"``, see
:func:`ctxctrl.controllers.registry.parse_controller_name`) and a display name, the one its trajectories carry and
every table, legend and widget shows (``"contextual"``, ``"PID"``, ``"NMPC oracle N=10"``,
``"NMPC id N=5 EKF"``, ``"PI SIMC"``). Each kind registers how its names are shown and read back and its
colours; this module asks the registry, for registry and display names alike, and registers the kinds' colours
with :mod:`ctxctrl.sim.style` (which holds the signals' colours, re-exported here), so the figures below the
controllers colour them. It also holds the NMPC's estimator suffixes (the NMPC and its kinds share them) and the
colours of the contextual controllers of named checkpoints.
"""

from __future__ import annotations

from . import registry
from ..sim import style
from ..sim.style import (
    BOUND_COLOR,
    DESIRED_COLOR,
    DISTINCT_COLORS,
    EPISODE_COLOR,
    OTHER_COLORS,
    PREDICTED_COLOR,
    REFERENCE_COLOR,
    other_color,
    translucent,
)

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
    "CHECKPOINT_COLORS",
]

#: Colours of the contextual controllers of named checkpoints (``"contextual@<path>"``), blues and teals, one per
#: checkpoint from its label (the same checkpoint has the same colour on every page and in every file).
CHECKPOINT_COLORS = ("#08519c", "#6baed6", "#00868b", "#41b6c4", "#253494", "#9ecae1", "#005a5a", "#4a6fe3")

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
        return other_color(name)
    spec, params = found
    return spec.color(params)


def _kind_colors(names: list[str]) -> dict[str, str]:
    """The colour of each controller among ``names`` (distinct, in order; the others left out): each its
    :func:`color`, except the contextual controllers of named checkpoints, which take the checkpoint colours in
    turn (two checkpoints of one comparison are told apart; :func:`color` picks one from the label alone)."""
    out, checkpoints = {}, 0
    for name in names:
        found = registry.find(name)
        if found is None:
            continue
        if found[0].kind == "contextual" and (found[1].get("path") or found[1].get("label")):
            out[name] = CHECKPOINT_COLORS[checkpoints % len(CHECKPOINT_COLORS)]
            checkpoints += 1
        else:
            out[name] = color(name)
    return out


style.register_controller_colors(_kind_colors)


def comparison_colors(names) -> dict[str, str]:
    """The colour of each controller of one comparison (:func:`ctxctrl.sim.style.comparison_colors`): each its
    :func:`color`, except the contextual controllers of named checkpoints, which take the checkpoint colours in
    turn; two too alike are told apart.

    Examples
    --------
    >>> c = comparison_colors(["contextual", "contextual (runs/a)", "contextual (runs/b)", "PID"])
    >>> c["contextual"] == color("contextual"), c["contextual (runs/a)"] != c["contextual (runs/b)"]
    (True, True)
    """
    return style.comparison_colors(names)
