"""The paper's controller kinds in the registry: ``contextual``, ``pid``, ``nmpc-oracle-<N>``, ``nmpc-id-<N>``.

``contextual`` is the experiment's checkpoint (``contextual_path``, else the class's shipped one);
``contextual@<path>`` the controller of that checkpoint file, shown as ``contextual (<its last two folders>)``
(:func:`~ctxctrl.controllers.registry.checkpoint_label`) in its own colour, so one comparison can hold several
checkpoints.

Each NMPC name may end in a state estimator suffix (:data:`~ctxctrl.controllers.names.NMPC_ESTIMATORS`): none (the
true plant state, the paper's oracle information), ``-ekf`` (an EKF on the measured output, what every other
controller sees) or ``-of`` (offset-free MPC: the EKF also estimates an integrating output disturbance), e.g.
``"nmpc-id-10-ekf"``; the filters' variances are the experiment's noise
(:func:`~ctxctrl.controllers.registry.filter_variances`).
Each kind has its colour, each NMPC state estimator its own variant of it (two NMPCs in one chart never share a
colour); horizons of 10 and more get the dark shade, shorter ones the light.
"""

from __future__ import annotations

import zlib

from .names import CHECKPOINT_COLORS, NMPC_DISPLAY_SUFFIXES, NMPC_ESTIMATORS, nmpc_display_name
from .registry import (
    CHECKPOINT_MARK,
    EVERY_SECTION,
    ControllerKind,
    checkpoint_label,
    contextual_checkpoint,
    contextual_status,
    filter_variances,
    register,
)
from .base import Handover
from .nmpc import NMPC
from .pid import PID

__all__ = ["CONTEXTUAL", "PID_KIND", "NMPC_ORACLE", "NMPC_ID", "NMPC_HANDOVER"]

_SUFFIX = "(?P<estimator>" + "|".join(filter(None, NMPC_ESTIMATORS)) + ")?"
_DISPLAY_SUFFIX = "(?P<estimator>" + "|".join(filter(None, NMPC_DISPLAY_SUFFIXES.values())) + ")?"
_ESTIMATE_OF_SUFFIX = {**NMPC_ESTIMATORS, **{v: k for k, v in NMPC_DISPLAY_SUFFIXES.items()}}


def _checkpoint_shown(params) -> str | None:
    """The label of a contextual name's checkpoint (registry form: from its path; display form: as written)."""
    return checkpoint_label(params["path"]) if params.get("path") else params.get("label")


def _contextual_display(params, ekf) -> str:
    label = _checkpoint_shown(params)
    return "contextual" if label is None else f"contextual ({label})"


def _contextual_color(params) -> str:
    label = _checkpoint_shown(params)
    if label is None:
        return "#1f77b4"
    return CHECKPOINT_COLORS[zlib.crc32(label.encode()) % len(CHECKPOINT_COLORS)]


def _build_contextual(name, *, plant, contextual_path=None, **_):
    params = CONTEXTUAL.match(name)
    ctrl, note = contextual_status(
        contextual_checkpoint(name, contextual_path), plant=plant, name=_contextual_display(params, False)
    )
    if ctrl is None:
        raise ValueError(note)
    return ctrl


CONTEXTUAL = register(
    ControllerKind(
        "contextual",
        "contextual",
        rf"contextual(?:{CHECKPOINT_MARK}(?P<path>.+))?",
        f"contextual[{CHECKPOINT_MARK}<checkpoint path>]",
        _build_contextual,
        display=_contextual_display,
        display_pattern=r"contextual(?: \((?P<label>.+)\))?",
        color=_contextual_color,
        defaults={EVERY_SECTION: ("contextual",)},
        example=lambda horizon: "contextual",
        order=0,
    )
)

PID_KIND = register(
    ControllerKind(
        "pid",
        "PID",
        "pid",
        "pid",
        lambda name, *, plant, **_: PID.nominal_tuned(name="PID", plant=plant),
        display=lambda p, ekf: "PID",
        display_pattern="PID",
        color=lambda p: "#2ca02c",
        defaults={EVERY_SECTION: ("pid",)},
        example=lambda horizon: "pid",
        order=10,
    )
)


def _estimate(params) -> str | None:
    suffix = params.get("estimator")
    return _ESTIMATE_OF_SUFFIX[suffix] if suffix else None


def _nmpc_kind(which: str, colors: dict, defaults: dict, order: int, oracle: bool) -> ControllerKind:
    """An NMPC kind: ``oracle`` (the true constants) or identified constants; either is an oracle when it
    takes the true state (no estimator suffix)."""

    def build(name, *, plant, identified=None, noise=None, contextual_path=None, **options):
        params = spec.match(name)
        estimate = _estimate(params)
        if estimate is not None:
            options["state_estimate"] = estimate
        if options.get("state_estimate", "true") != "true":
            options = {**filter_variances(noise, plant), **options}
        return NMPC(int(params["horizon"]), "oracle" if oracle else identified, plant=plant, **options)

    def display(params, ekf):
        estimate = _estimate(params) or "true"
        return nmpc_display_name(which, int(params["horizon"]), "ekf" if ekf and estimate == "true" else estimate)

    def color(params):
        shades = colors[_estimate(params) or "true"]
        return shades[0] if int(params["horizon"]) >= 10 else shades[1]

    spec = ControllerKind(
        f"nmpc-{which}",
        f"NMPC {which}",
        rf"nmpc-{which}-(?P<horizon>-?\d+){_SUFFIX}",
        f"nmpc-{which}-<N>[-ekf|-of]",
        build,
        display=display,
        display_pattern=rf"NMPC {which} N=(?P<horizon>\d+){_DISPLAY_SUFFIX}",
        color=color,
        defaults=defaults,
        pool=True,
        oracle=True if oracle else (lambda params: (_estimate(params) or "true") == "true"),
        needs_identified=not oracle,
        example=lambda horizon: f"nmpc-{which}-{horizon}",
        state_estimate=_estimate,
        order=order,
    )
    return register(spec)


NMPC_ORACLE = _nmpc_kind(
    "oracle",
    {"true": ("#d62728", "#ff9896"), "ekf": ("#a50f15", "#fc9272"), "offset-free": ("#e6550d", "#fdae6b")},
    {
        "paper": ("nmpc-oracle-5", "nmpc-oracle-10", "nmpc-oracle-10-ekf"),
        "paper-sd": ("nmpc-oracle-5", "nmpc-oracle-10", "nmpc-oracle-10-ekf"),
        "noise-free": ("nmpc-oracle-5", "nmpc-oracle-10"),
        "robustness": ("nmpc-oracle-5", "nmpc-oracle-10"),
        "noise-sweep": ("nmpc-oracle-10", "nmpc-oracle-10-ekf"),
        "long-run": ("nmpc-oracle-10",),
        "disturbances": ("nmpc-oracle-10", "nmpc-oracle-10-of"),
    },
    order=20,
    oracle=True,
)
NMPC_ID = _nmpc_kind(
    "id",
    {"true": ("#9467bd", "#c5b0d5"), "ekf": ("#54278f", "#bcbddc"), "offset-free": ("#8c6d31", "#e7cb94")},
    {
        "paper": ("nmpc-id-5", "nmpc-id-10", "nmpc-id-10-ekf"),
        "paper-sd": ("nmpc-id-5", "nmpc-id-10", "nmpc-id-10-ekf"),
        "noise-free": ("nmpc-id-5", "nmpc-id-10"),
        "robustness": ("nmpc-id-5", "nmpc-id-10"),
        "noise-sweep": ("nmpc-id-10-ekf", "nmpc-id-10-of"),
        "long-run": ("nmpc-id-10", "nmpc-id-10-of"),
        "disturbances": ("nmpc-id-10", "nmpc-id-10-of"),
    },
    order=30,
    oracle=False,
)


def _build_handover(name, *, plant, identified=None, noise=None, contextual_path=None, **options):
    """The nominal model's NMPC for ``at`` samples, then the oracle (both horizon 10, the true state)."""
    at = int(NMPC_HANDOVER.match(name)["at"])
    nominal = NMPC(10, lambda plants: plants.plant.nominal_plant(len(plants)), plant=plant, **options)
    return Handover(nominal, NMPC(10, "oracle", plant=plant, **options), at=at, name=f"NMPC handover k={at}")


#: The physical bound of learning a plant in context (issue #32): an NMPC that knows only the class's nominal
#: constants for its first ``at`` samples and each plant's true constants from then on — what knowing the plant
#: after ``at`` samples is worth. It is an oracle from sample ``at`` on; a controller that learns its plant from
#: the context can at best approach it.
NMPC_HANDOVER = register(
    ControllerKind(
        "nmpc-handover",
        "NMPC handover",
        r"nmpc-handover-(?P<at>\d+)",
        "nmpc-handover-<k>",
        _build_handover,
        display=lambda p, ekf: f"NMPC handover k={int(p['at'])}",
        display_pattern=r"NMPC handover k=(?P<at>\d+)",
        color=lambda p: "#ff7f0e" if int(p["at"]) <= 1 else "#ffbb78",
        defaults={"noise-free": ("nmpc-handover-1", "nmpc-handover-5")},
        pool=True,
        oracle=True,
        example=lambda horizon: "nmpc-handover-1",
        order=25,
    )
)
