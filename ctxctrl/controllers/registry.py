"""The controller registry: every kind of named controller registers itself once, and everyone reads it.

A kind (:class:`ControllerKind`) says how its names look (a regular expression with named groups), how a
name is shown (its display name, the one trajectories, tables and legends carry, and the expression that
reads a display name back), its colours, how it is built (``build(name, *, plant, identified,
contextual_path, noise, **options)``), the default controller sets of the ``ctxctrl evaluate`` sections it
joins (:func:`section_controllers`), whether it runs in the evaluation's NMPC process pool, whether it knows
the true plant (an oracle: left out of the "best non-oracle" comparison) and whether it needs identified
constants. :mod:`ctxctrl.controllers.names`, :mod:`ctxctrl.evaluation.comparison` and the dashboard's pages read it.

The kinds are registered by the modules of :mod:`ctxctrl.controllers`, which its ``__init__`` imports (so
they are registered once anything of the package is: :mod:`~ctxctrl.controllers.standard` holds ``contextual``,
``pid``, ``nmpc-oracle-<N>`` and ``nmpc-id-<N>``; the baselines :mod:`~ctxctrl.controllers.simc`,
:mod:`~ctxctrl.controllers.fixed_pid` and :mod:`~ctxctrl.controllers.robust_nmpc` one module each), so a new kind
is one new module there and its line in that ``__init__`` (or a call of :func:`register` from a user's own code).
A name of no registered kind is an error naming the allowed forms.

Also here: :func:`filter_variances` (an estimator's variances for an experiment's noise),
:func:`contextual_status` (whether the class's contextual controller loads, and why not) and the names of the
contextual controllers of given checkpoint files (:func:`contextual_name`: ``"contextual@runs/a/controller.pt"``,
shown as ``"contextual (runs/a)"``), so one comparison can hold several.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import PurePath
from typing import Callable, Mapping

import numpy as np

from .. import plants as _plants
from .contextual import load_controller
from ..plants import PlantBatch
from ..core.validation import MAX_SIZE, check_int

__all__ = [
    "ControllerKind",
    "register",
    "kinds",
    "kind",
    "find",
    "parse_controller_name",
    "ControllerSpec",
    "parse",
    "controller_names",
    "section_controllers",
    "EVERY_SECTION",
    "nmpc_state_estimate",
    "filter_variances",
    "contextual_status",
    "contextual_name",
    "contextual_checkpoint",
    "checkpoint_label",
    "make_controller",
    "is_oracle",
    "runs_in_pool",
    "allowed_forms",
    "MIN_FILTER_VAR",
    "CONTROLLER_NAMES",
]

#: Smallest variance a filter is given, as a share of the class's noise variances: noise-free experiments
#: still need a well-posed EKF (:attr:`~ctxctrl.plants.PlantClass.noise` for the class's variances).
MIN_FILTER_VAR = 1e-2


@dataclass(frozen=True)
class ControllerKind:
    """One kind of named controller, as it registers itself.

    Groups of ``pattern`` and ``display_pattern`` become the name's parameters (strings, or None when an optional
    group did not match); a group named ``horizon`` is checked as a horizon (1 to ``MAX_SIZE["horizon"]``).
    """

    kind: str  #: its identifier, e.g. "pid", "nmpc-oracle"
    label: str  #: what a widget offering the kind shows, e.g. "PID"
    pattern: str  #: full match of its registry names, e.g. r"nmpc-oracle-(?P<horizon>-?\d+)"
    form: str  #: the names as help text shows them, e.g. "nmpc-oracle-<N>[-ekf|-of]"
    build: Callable  #: build(name, *, plant, identified, contextual_path, noise, **options) -> Controller
    display: Callable  #: display(params: dict, ekf: bool) -> its display name
    display_pattern: str  #: full match of its display names (same group names as ``pattern``)
    color: Callable  #: color(params: dict) -> "#rrggbb"
    defaults: Mapping = field(default_factory=dict)  #: section (or EVERY_SECTION) -> names it adds to its default set
    pool: bool = False  #: runs in the NMPC process pool (one solve per episode and sample)
    oracle: bool | Callable = False  #: knows each plant's true constants or state (or oracle(params) says)
    needs_identified: bool = False  #: built from identified constants (the evaluation identifies first)
    example: Callable | None = None  #: example(horizon) -> a registry name (the closed-loop page's choice)
    state_estimate: Callable | None = None  #: state_estimate(params) -> where its name says the state comes from
    order: int = 100  #: position in listings (lower first)

    def match(self, name: str) -> dict | None:
        """Parameters of a registry name of this kind, None if it is not one."""
        m = re.fullmatch(self.pattern, name)
        return None if m is None else m.groupdict()

    def match_display(self, name: str) -> dict | None:
        """Parameters of a display name of this kind, None if it is not one."""
        m = re.fullmatch(self.display_pattern, name)
        return None if m is None else m.groupdict()


EVERY_SECTION = "*"  #: a ``defaults`` key: the names a kind adds to every section that does not list its own
_KINDS: dict[str, ControllerKind] = {}


def register(spec: ControllerKind, *, replace: bool = False) -> ControllerKind:
    """Add a kind (ValueError if its name is taken, unless ``replace``); returns it."""
    if not isinstance(spec, ControllerKind):
        raise ValueError(f"register takes a ControllerKind; got {type(spec).__name__}")
    if spec.kind in _KINDS and not replace:
        raise ValueError(f"controller kind {spec.kind!r} is registered already")
    re.compile(spec.pattern), re.compile(spec.display_pattern)  # a bad expression fails here, not at a look-up
    _KINDS[spec.kind] = spec
    return spec


def kinds() -> tuple[ControllerKind, ...]:
    """Every registered kind, in listing order."""
    return tuple(sorted(_KINDS.values(), key=lambda k: k.order))


def kind(name: str) -> ControllerKind:
    """The kind called ``name`` (e.g. ``"pid"``); ValueError if none is."""
    if name not in _KINDS:
        raise ValueError(f"unknown controller kind {name!r}; registered: {', '.join(k.kind for k in kinds())}")
    return _KINDS[name]


def allowed_forms() -> str:
    """The registered names as help text shows them."""
    return ", ".join(k.form for k in kinds())


def find(name: str) -> tuple[ControllerKind, dict] | None:
    """``(kind, parameters)`` of a registry or display name, None for a name of no registered kind."""
    name = str(name)
    for spec in kinds():
        params = spec.match(name)
        if params is None:
            params = spec.match_display(name)
        if params is not None:
            return spec, params
    return None


def _resolve(name) -> tuple[ControllerKind, dict]:
    """Kind and checked parameters of a registry name; ValueError naming the allowed forms otherwise."""
    if not isinstance(name, str):
        raise ValueError(f"a controller name must be a string; got {type(name).__name__} {name!r}")
    for spec in kinds():
        params = spec.match(name)
        if params is None:
            continue
        if params.get("horizon") is not None:
            try:
                params["horizon"] = check_int("the horizon", int(params["horizon"]), 1, MAX_SIZE["horizon"])
            except ValueError as exc:
                raise ValueError(f"controller {name!r}: {exc} (samples)") from None
        return spec, params
    raise ValueError(
        f"unknown controller {name!r}; allowed: {allowed_forms()} (N, a horizon, from 1 to "
        f"{MAX_SIZE['horizon']} samples), e.g. {', '.join(controller_names())}"
    )


@dataclass(frozen=True)
class ControllerSpec:
    """A controller name parsed once (:func:`parse`): what travels instead of the name, so no one reads a
    checkpoint path or a horizon back out of the text again."""

    name: str  #: the registry name as given, e.g. ``"contextual@runs/a/controller.pt"``, ``"nmpc-oracle-10-ekf"``
    kind: ControllerKind  #: its kind
    params: Mapping  #: the name's checked parameters (``horizon`` an int)

    @property
    def checkpoint(self):
        """The checkpoint file a contextual controller's name gives (``contextual@<path>``), else None."""
        return self.params.get("path")

    @property
    def horizon(self) -> int | None:
        """The horizon a name gives [samples] (``nmpc-oracle-10``), else None."""
        return self.params.get("horizon")


def parse(name) -> ControllerSpec:
    """``name`` (a registry name, or a :class:`ControllerSpec` returned as it is) parsed once; ValueError naming the
    allowed forms for a name of no registered kind (the command line's ``--controllers contextual@<path>`` is read
    here, at the edge)."""
    if isinstance(name, ControllerSpec):
        return name
    spec, params = _resolve(name)
    return ControllerSpec(name, spec, params)


def parse_controller_name(name: str) -> tuple[str, int | None]:
    """``"nmpc-oracle-10" -> ("nmpc-oracle", 10)`` (also ``"nmpc-oracle-10-ekf"``), ``"pid" -> ("pid", None)``;
    ValueError if no registered kind has the name."""
    spec, params = _resolve(name)
    return spec.kind, params.get("horizon")


def is_oracle(name: str) -> bool:
    """Whether the controller (registry or display name) knows the true plant; False for unknown names."""
    found = find(name)
    if found is None:
        return False
    spec, params = found
    return bool(spec.oracle(params) if callable(spec.oracle) else spec.oracle)


def runs_in_pool(name: str) -> bool:
    """Whether the evaluation runs the controller ``name`` in its NMPC process pool."""
    return _resolve(name)[0].pool


def nmpc_state_estimate(name: str) -> str | None:
    """Where the controller ``name`` takes its state from when its name says so (``"true"``, ``"ekf"`` or
    ``"offset-free"``: an NMPC name with or without ``-ekf`` / ``-of``), None when it does not."""
    spec, params = _resolve(name)
    return None if spec.state_estimate is None else spec.state_estimate(params)


def controller_names() -> tuple[str, ...]:
    """The standard set: every registered kind's names in the noise-free comparison's default set."""
    return section_controllers("noise-free")


def section_controllers(section: str) -> tuple[str, ...]:
    """Default controllers of a ``ctxctrl evaluate`` section: what every kind adds to it, in listing order."""
    return tuple(
        dict.fromkeys(n for spec in kinds() for n in spec.defaults.get(section, spec.defaults.get(EVERY_SECTION, ())))
    )


def __getattr__(attr):  # CONTROLLER_NAMES reads the registry when asked (kinds may register late)
    if attr == "CONTROLLER_NAMES":
        return controller_names()
    raise AttributeError(f"module {__name__!r} has no attribute {attr!r}")


def filter_variances(noise, plant) -> dict:
    """EKF variances for an experiment's noise: ``{"process_var": ..., "measurement_var": ...}``, each the
    experiment's own variance (per state), floored at :data:`MIN_FILTER_VAR` times the PlantClass ``plant``'s
    (``noise`` None counts as noise-free)."""
    cls = _plants.require(plant, "filter_variances")
    floor_pv = MIN_FILTER_VAR * cls.noise.process_sd(cls.n_states) ** 2
    floor_mv = MIN_FILTER_VAR * cls.noise.measurement_var
    pv = np.zeros(cls.n_states) if noise is None else noise.process_sd(cls.n_states) ** 2
    mv = 0.0 if noise is None else float(noise.measurement_var)
    pv = np.maximum(pv, floor_pv)
    return {
        "process_var": float(pv[0]) if np.all(pv == pv[0]) else tuple(float(v) for v in pv),
        "measurement_var": max(mv, floor_mv),
    }


CHECKPOINT_MARK = "@"  #: ``"contextual@<path>"``: the contextual controller of the checkpoint file <path>
_CHECKPOINT_FILE = "controller.pt"  #: a checkpoint's usual file name (its folder names it)


def contextual_name(path=None) -> str:
    """The registry name of the contextual controller of the checkpoint file ``path``:
    ``"contextual@runs/a/controller.pt"``; ``path`` None: ``"contextual"`` (the experiment's ``contextual_path``,
    else the class's shipped controller). Its display name is ``"contextual (runs/a)"``
    (:func:`checkpoint_label`)."""
    if path is None:
        return "contextual"
    path = str(path)
    if not path or "\n" in path:
        raise ValueError(f"a checkpoint path must be a non-empty file path on one line; got {path!r}")
    return f"contextual{CHECKPOINT_MARK}{path}"


def contextual_checkpoint(name: str, default=None):
    """The checkpoint file a contextual controller's registry name names (``"contextual@<path>"`` -> ``<path>``),
    else ``default`` (plain ``"contextual"``)."""
    params = _resolve(name)[1]
    return params.get("path") or default


def checkpoint_label(path) -> str:
    """How a checkpoint file is shown in its controller's display name: the last two folders of a
    ``controller.pt`` (``runs/a/controller.pt`` -> ``runs/a``, wherever the runs folder lies), else the folder
    and the file name (``/tmp/x/best.pt`` -> ``x/best.pt``)."""
    p = PurePath(str(path))
    parts = p.parent.parts[-2:] if p.name == _CHECKPOINT_FILE else (*p.parent.parts[-1:], p.name)
    return "/".join(q for q in parts if q != p.anchor) or str(path)


def contextual_status(path, device: str = "cpu", *, plant, name: str | None = None) -> tuple[object | None, str]:
    """``(controller, note)``: the loaded contextual controller of the PlantClass ``plant`` (on ``device``; ``path``
    None: the class's shipped one; ``name``: its display name, default ``"contextual"``), or None and why not
    (also when the checkpoint is another class's)."""
    cls = _plants.require(plant, "contextual_status")
    try:
        ctrl = load_controller(path, name=name, device=device, plant=cls)
    except (FileNotFoundError, ValueError, OSError, RuntimeError, KeyError) as exc:
        who = name or "contextual controller"
        return None, f"{who} skipped: no checkpoint loaded ({type(exc).__name__}: {exc})"
    return ctrl, ""


def make_controller(
    name: str, *, plant=None, identified: PlantBatch | None = None, contextual_path=None, noise=None, **options
):
    """Build one controller by its registry name.

    Parameters
    ----------
    name : str
        A registered name (:func:`allowed_forms`): ``"contextual"``, ``"contextual@<checkpoint path>"``, ``"pid"``,
        ``"nmpc-oracle-<N>"``, ``"nmpc-id-<N>"`` (N = horizon, 1 to 100; optionally ending in ``-ekf`` or ``-of``),
        ``"pi-simc"``, ``"pid-fixed"``, ``"nmpc-robust-<N>"``, ...
    plant : PlantClass, optional
        The class controlled; required unless ``identified`` is given (then its class). No default class.
    identified : PlantBatch, optional
        Identified constants, one row per episode; required by the kinds that need them (``nmpc-id-<N>``).
    contextual_path : path, optional
        Checkpoint of ``"contextual"`` (None: the shipped one); ``"contextual@<path>"`` names its own.
    noise : Noise, optional
        The experiment's noise: controllers with an estimator take its variances (:func:`filter_variances`)
        unless ``process_var`` / ``measurement_var`` are given.
    **options
        Passed to the kind's builder (e.g. the NMPC's ``state_estimate``; a name's ``-ekf`` / ``-of`` suffix
        overrides it).

    Raises
    ------
    ValueError
        Unknown name, bad horizon, missing identified constants, or an unavailable contextual controller.
    """
    spec, _ = _resolve(name)
    if plant is None and isinstance(identified, PlantBatch):
        cls = identified.plant
    else:
        cls = _plants.require(plant, f"make_controller({name!r}) without identified constants")
    if spec.needs_identified and identified is None:
        raise ValueError(
            f"controller {name!r} needs identified constants: pass identified=PlantBatch "
            "(see ctxctrl.controllers.identify.identify)"
        )
    return spec.build(name, plant=cls, identified=identified, contextual_path=contextual_path, noise=noise, **options)
