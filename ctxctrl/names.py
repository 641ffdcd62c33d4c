"""Display names and colours of the controllers: one name map and one colour map for every page and figure.

A controller has a registry name (``"contextual"``, ``"pid"``, ``"nmpc-oracle-10"``, ``"nmpc-id-5"``, see
:func:`ctxctrl.evaluate.parse_controller_name`) and a display name, the one its trajectories carry and
every table, legend and widget shows (``"contextual"``, ``"PID"``, ``"NMPC oracle N=10"``,
``"NMPC id N=5"``, with ``" EKF"`` or ``" offset-free"`` for the NMPC's state estimators, registry suffixes
``-ekf`` and ``-of``). Each kind has its colour, and each NMPC state estimator its own variant of it (two
NMPCs in one chart never share a colour); the NMPC horizons 10 and 5 get a dark and a light shade.
"""
from __future__ import annotations

import re

__all__ = ["KIND_LABELS", "REFERENCE_COLOR", "DESIRED_COLOR", "NMPC_ESTIMATORS", "NMPC_NAME_RE",
           "NMPC_DISPLAY_SUFFIXES", "nmpc_display_name", "display_name", "kind_of", "color"]

#: what a widget offering a kind of controller shows (the horizon is chosen beside it)
KIND_LABELS = {"contextual": "contextual", "pid": "PID", "nmpc-oracle": "NMPC oracle", "nmpc-id": "NMPC id"}
REFERENCE_COLOR = "#000000"  #: the step reference r (dotted)
DESIRED_COLOR = "#ff7f0e"    #: the reference model's output y_d = M r (dashed)
_KIND_COLORS = {"contextual": ("#1f77b4",), "pid": ("#2ca02c",), "nmpc-oracle": ("#d62728", "#ff9896"),
                "nmpc-id": ("#9467bd", "#c5b0d5")}
#: (kind, state estimate) -> shades of an NMPC fed by an estimator (horizon >= 10, < 10)
_ESTIMATE_COLORS = {("nmpc-oracle", "ekf"): ("#a50f15", "#fc9272"), ("nmpc-oracle", "offset-free"): ("#e6550d", "#fdae6b"),
                    ("nmpc-id", "ekf"): ("#54278f", "#bcbddc"), ("nmpc-id", "offset-free"): ("#8c6d31", "#e7cb94")}
_OTHER_COLORS = ("#8c564b", "#e377c2", "#17becf", "#bcbd22", "#7f7f7f")

#: The one definition of the NMPC names (registry, :class:`~ctxctrl.controllers.nmpc.NMPC` and display).
#: Registry name suffix of an NMPC -> its ``state_estimate``.
NMPC_ESTIMATORS = {"": "true", "-ekf": "ekf", "-of": "offset-free"}
#: ``state_estimate`` of an NMPC -> the suffix of its display name.
NMPC_DISPLAY_SUFFIXES = {"true": "", "ekf": " EKF", "offset-free": " offset-free"}
#: Registry name ``nmpc-<oracle|id>-<N>[-ekf|-of]``: groups kind, horizon (a sign is matched so that a
#: negative horizon gets a horizon error, not "unknown controller") and registry suffix.
NMPC_NAME_RE = re.compile(r"^nmpc-(oracle|id)-(-?\d+)(" + "|".join(filter(None, NMPC_ESTIMATORS)) + ")?$")
_DISPLAY_RE = re.compile(r"^NMPC (oracle|id) N=(\d+)(" + "|".join(filter(None, NMPC_DISPLAY_SUFFIXES.values())) + ")?$")
#: registry or display suffix -> ``state_estimate``
_ESTIMATE_OF_SUFFIX = {**NMPC_ESTIMATORS, **{v: k for k, v in NMPC_DISPLAY_SUFFIXES.items()}}


def nmpc_display_name(kind: str, horizon: int, state_estimate: str = "true") -> str:
    """Display name of an NMPC: ``kind`` ``"oracle"`` or ``"id"``, e.g. ``"NMPC id N=5 EKF"``.

    Examples
    --------
    >>> nmpc_display_name("oracle", 10), nmpc_display_name("id", 5, "offset-free")
    ('NMPC oracle N=10', 'NMPC id N=5 offset-free')
    """
    return f"NMPC {kind} N={horizon}{NMPC_DISPLAY_SUFFIXES[state_estimate]}"


def _parse(name: str) -> tuple[str, int | None, str] | None:
    """(kind, horizon, state estimate) of a registry or display name, None for a name of no known kind."""
    name = str(name)
    if name in ("contextual", "pid", "PID"):
        return name.lower(), None, "true"
    m = NMPC_NAME_RE.match(name) or _DISPLAY_RE.match(name)
    if m is None or m.group(2).startswith("-"):
        return None
    return f"nmpc-{m.group(1)}", int(m.group(2)), _ESTIMATE_OF_SUFFIX[m.group(3) or ""]


def display_name(name: str, ekf: bool = False) -> str:
    """Display name of a registry name (``"nmpc-oracle-10"`` -> ``"NMPC oracle N=10"``); others unchanged.

    Examples
    --------
    >>> display_name("nmpc-id-5", ekf=True), display_name("nmpc-oracle-10-of"), display_name("pid")
    ('NMPC id N=5 EKF', 'NMPC oracle N=10 offset-free', 'PID')
    """
    parsed = _parse(name)
    if parsed is None:
        return str(name)
    kind, horizon, estimate = parsed
    if horizon is None:
        return KIND_LABELS[kind]
    return nmpc_display_name(kind.removeprefix("nmpc-"), horizon, "ekf" if ekf and estimate == "true" else estimate)


def kind_of(name: str) -> str | None:
    """``"contextual"``, ``"pid"``, ``"nmpc-oracle"`` or ``"nmpc-id"`` for a registry or display name."""
    parsed = _parse(name)
    return parsed[0] if parsed else None


def color(name: str) -> str:
    """The colour of a controller, from its registry or display name (the same for both).

    Examples
    --------
    >>> color("nmpc-oracle-10") == color("NMPC oracle N=10") != color("NMPC oracle N=5")
    True
    >>> color("nmpc-id-10-of") == color("NMPC id N=10 offset-free") != color("NMPC id N=10")
    True
    """
    parsed = _parse(name)
    if parsed is None:  # a name of no known kind: a stable colour from its characters
        return _OTHER_COLORS[sum(map(ord, str(name))) % len(_OTHER_COLORS)]
    kind, horizon, estimate = parsed
    shades = _KIND_COLORS[kind] if estimate == "true" else _ESTIMATE_COLORS[(kind, estimate)]
    return shades[0] if horizon is None or horizon >= 10 or len(shades) == 1 else shades[1]
