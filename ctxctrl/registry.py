"""The named controllers of the evaluation: names, parsing, building, and whether the contextual one loads.

Names: ``"contextual"``, ``"pid"``, ``"nmpc-oracle-<N>"`` and ``"nmpc-id-<N>"`` for any horizon ``N`` from 1 to
``settings.MAX_SIZE["horizon"]`` (100 samples), each NMPC optionally with a suffix for where its state comes from
(:data:`NMPC_ESTIMATORS`): none (the true plant state, the paper's oracle information), ``-ekf`` (an EKF on
the measured output, what every other controller sees) or ``-of`` (offset-free MPC: the EKF also estimates
an integrating output disturbance), e.g. ``"nmpc-id-10-ekf"``, ``"nmpc-oracle-10-of"``. The filters'
variances are the noise of the experiment (:func:`filter_variances`). :func:`make_controller` builds one for a
plant class; :func:`contextual_status` says whether the class's contextual controller's checkpoint loads (and
why not), so an experiment can skip it with a note instead of making a result up. The dashboard and the CLI
use the same functions (also re-exported by :mod:`ctxctrl.evaluate`).
"""
from __future__ import annotations

import numpy as np

from .controllers.nmpc import NMPC
from .controllers.pid import PID
from .names import KIND_LABELS, NMPC_ESTIMATORS, NMPC_NAME_RE
from . import plants as _plants
from .plants import PlantBatch
from .settings import MAX_SIZE, check_int

__all__ = ["CONTROLLER_NAMES", "DEFAULT_CONTROLLERS", "CONTROLLER_KINDS", "NMPC_ESTIMATORS", "MIN_FILTER_VAR",
           "parse_controller_name", "nmpc_state_estimate", "filter_variances", "controller_kind",
           "contextual_status", "make_controller"]

#: The standard controller set of the evaluation (any ``nmpc-oracle-<N>`` / ``nmpc-id-<N>`` also works).
CONTROLLER_NAMES = ("contextual", "nmpc-oracle-5", "nmpc-oracle-10", "nmpc-id-5", "nmpc-id-10", "pid")
DEFAULT_CONTROLLERS = CONTROLLER_NAMES
#: The kinds :func:`parse_controller_name` returns.
CONTROLLER_KINDS = tuple(KIND_LABELS)  # contextual, pid, nmpc-oracle, nmpc-id
#: Smallest variance a filter is given, as a share of the class's noise variances: noise-free experiments
#: still need a well-posed EKF (the evaporator's: 1e-3 %², kPa²).
MIN_FILTER_VAR = 1e-2


def parse_controller_name(name: str) -> tuple[str, int | None]:
    """``"nmpc-oracle-10" -> ("nmpc-oracle", 10)`` (also ``"nmpc-oracle-10-ekf"``), ``"pid" -> ("pid", None)``;
    ValueError if unknown."""
    if not isinstance(name, str):
        raise ValueError(f"a controller name must be a string; got {type(name).__name__} {name!r}")
    if name in ("contextual", "pid"):
        return name, None
    m = NMPC_NAME_RE.match(name)
    if m:
        try:
            horizon = check_int("the NMPC horizon", int(m.group(2)), 1, MAX_SIZE["horizon"])
        except ValueError as exc:
            raise ValueError(f"controller {name!r}: {exc} (samples)") from None
        return f"nmpc-{m.group(1)}", horizon
    raise ValueError(f"unknown controller {name!r}; allowed: contextual, pid, nmpc-oracle-<N>, nmpc-id-<N> "
                     f"(N from 1 to {MAX_SIZE['horizon']} samples), optionally ending in -ekf or -of (offset-free), e.g. "
                     f"{', '.join(CONTROLLER_NAMES)}, nmpc-id-10-ekf, nmpc-id-10-of")


def nmpc_state_estimate(name: str) -> str | None:
    """Where the NMPC ``name`` takes its state from: ``"true"``, ``"ekf"`` or ``"offset-free"`` when the
    name says so (suffix ``-ekf`` / ``-of``), None for a plain NMPC name or another controller."""
    parse_controller_name(name)
    m = NMPC_NAME_RE.match(name)
    return NMPC_ESTIMATORS[m.group(3)] if m and m.group(3) else None


def filter_variances(noise, plant=None) -> dict:
    """EKF variances for an experiment's noise: ``{"process_var": ..., "measurement_var": ...}``, each the
    experiment's own variance (per state), floored at :data:`MIN_FILTER_VAR` times the class's
    (``noise`` None counts as noise-free)."""
    cls = _plants.get(plant)
    floor_pv = MIN_FILTER_VAR * cls.noise.process_sd(cls.n_states) ** 2
    floor_mv = MIN_FILTER_VAR * cls.noise.measurement_var
    pv = np.zeros(cls.n_states) if noise is None else noise.process_sd(cls.n_states) ** 2
    mv = 0.0 if noise is None else float(noise.measurement_var)
    pv = np.maximum(pv, floor_pv)
    return {"process_var": float(pv[0]) if np.all(pv == pv[0]) else tuple(float(v) for v in pv),
            "measurement_var": max(mv, floor_mv)}


def controller_kind(name: str) -> str:
    """The kind of a controller name (one of :data:`CONTROLLER_KINDS`); ValueError if the name is unknown."""
    return parse_controller_name(name)[0]


def contextual_status(path=None, device: str = "cpu", plant=None) -> tuple[object | None, str]:
    """``(controller, note)``: the loaded contextual controller of a plant class (on ``device``; ``path``
    None: the class's shipped one), or None and why not (also when the checkpoint is another class's)."""
    from .controllers.contextual import load_controller

    cls = _plants.get(plant)
    try:
        ctrl = load_controller(path, device=device, plant=cls)
    except (FileNotFoundError, ValueError, OSError, RuntimeError, KeyError) as exc:
        return None, f"contextual controller skipped: no checkpoint loaded ({type(exc).__name__}: {exc})"
    return ctrl, ""


def make_controller(name: str, *, plant=None, identified: PlantBatch | None = None, contextual_path=None,
                    noise=None, **nmpc_options):
    """Build one standard controller by name.

    Parameters
    ----------
    name : str
        ``"contextual"``, ``"pid"`` (:meth:`PID.nominal_tuned`), ``"nmpc-oracle-<N>"`` or
        ``"nmpc-id-<N>"`` (N = horizon, 1 to 100), optionally ending in ``-ekf`` or ``-of``.
    plant : str or PlantClass, optional
        The class controlled (default: that of ``identified``, else the evaporator).
    identified : PlantBatch, optional
        Identified constants, one row per episode; required for ``nmpc-id-<N>``.
    contextual_path : path, optional
        Checkpoint of the contextual controller (None: the shipped one).
    noise : Noise, optional
        The experiment's noise: an NMPC with an estimator gets its variances (:func:`filter_variances`)
        unless ``process_var`` / ``measurement_var`` are given.
    **nmpc_options
        Passed to :class:`~ctxctrl.controllers.nmpc.NMPC` (e.g. ``state_estimate="ekf"``); a name's
        ``-ekf`` / ``-of`` suffix overrides ``state_estimate``.

    Raises
    ------
    ValueError
        Unknown name, bad horizon, missing identified constants, or an unavailable contextual controller.
    """
    kind, horizon = parse_controller_name(name)
    cls = identified.plant if plant is None and isinstance(identified, PlantBatch) else _plants.get(plant)
    if kind == "pid":
        return PID.nominal_tuned(name="PID", plant=cls)
    if kind == "contextual":
        ctrl, note = contextual_status(contextual_path, plant=cls)
        if ctrl is None:
            raise ValueError(note)
        return ctrl
    options = dict(nmpc_options)
    estimate = nmpc_state_estimate(name)
    if estimate is not None:
        options["state_estimate"] = estimate
    if options.get("state_estimate", "true") != "true":
        options = {**filter_variances(noise, cls), **options}
    if kind == "nmpc-oracle":
        return NMPC(horizon, "oracle", plant=cls, **options)
    if identified is None:
        raise ValueError(f"controller {name!r} needs identified constants: pass identified=PlantBatch "
                         "(see ctxctrl.identify.identify)")
    return NMPC(horizon, identified, plant=cls, **options)

