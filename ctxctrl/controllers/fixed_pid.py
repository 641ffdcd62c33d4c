"""The best fixed PID for a plant class, registered as ``"pid-fixed"``: one gain set for every member.

The fairest linear competitor of "one controller for a class": gains chosen by optimisation over a sample of
plants of the class (never the evaluation's), then held fixed for every plant. :func:`tune_fixed_pid` tunes
them and says on what and how long it took; the gains of a shipped class are stored in
``checkpoints/<class>/fixed_pid.json`` (:func:`save_gains`, through :func:`ctxctrl.core.safe_io.atomic_write_text`;
the shipped folder takes writes only with ``CTXCTRL_WRITE_SHIPPED=1``), so building the controller only reads
them. A class without committed gains (a user's) is tuned on demand, once per process and class version
(:func:`on_demand_gains`, a smaller budget: :data:`ON_DEMAND`), and ``ctxctrl evaluate`` writes those gains
into its output folder (:func:`provide_gains`): never a file inside the package.

The tuning set (seeded, :data:`TUNING_SEED`): ``n_plants`` members of the class drawn from
``SeedSequence([TUNING_SEED, 1])`` (the evaluation's plants come from ``SeedSequence([seed, ...])`` with its
``--seed`` + 0..5, small numbers: the sets never share a seed), ``n_references`` random step references, and the
disturbance section's scenarios (:func:`ctxctrl.sim.disturbances.disturbance_scenarios`: a step in each of the class's
disturbance constants, a mixed case and a hold) on ``n_disturbance_plants`` of them. The objective is the mean
of four ratios to the class's nominal-tuned PID (:meth:`PID.nominal_tuned`, the start): tracking mean M-RMSE
noise-free and under the class's noise, feed-disturbance mean IAE noise-free and under the class's noise; a
diverged episode makes a trial infinitely bad. Search: Nelder-Mead on the logarithms of the gains' magnitudes
(signs kept from the start; the class's pairing, the other inputs held).
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .. import plants as _plants
from ..sim.disturbances import constants_over_time, disturbance_scenarios
from ..core.paths import shipped_checkpoints_dir
from ..plants import PlantBatch
from ..sim.references import random_step_references
from ..core.safe_io import atomic_write_text, read_json
from .registry import EVERY_SECTION, ControllerKind, register
from ..sim.simulate import closed_loop
from .pid import PID, _channel_pid

__all__ = [
    "TUNING_SEED",
    "ON_DEMAND",
    "FixedPIDTuning",
    "tune_fixed_pid",
    "gains_path",
    "save_gains",
    "load_gains",
    "on_demand_gains",
    "provide_gains",
    "fixed_pid",
]

TUNING_SEED = 24_000_024  #: root of the tuning set's seeds (issue 24), never one of the evaluation's
FILE = "fixed_pid.json"  #: the gains' file in the class's checkpoint folder
FORMAT = "ctxctrl-fixed-pid"
#: The budget of a tuning on demand (a class without committed gains): 16 objective evaluations (the committed
#: tunings spend 120) on half their plants and shorter disturbance episodes, about 20 s on one core for a
#: small class: a coarse fixed PID, so that an evaluation of a new class does not wait minutes (tune_fixed_pid
#: with its defaults and save_gains make a committed one).
ON_DEMAND = {"n_plants": 8, "n_disturbance_plants": 1, "disturbance_length": 200, "max_evaluations": 16}


@dataclass(frozen=True)
class FixedPIDTuning:
    """Outcome of :func:`tune_fixed_pid`: the gains and what they were tuned on."""

    plant: str  #: the class
    channel: int  #: the input the PID drives (the others held)
    kp: float  #: [input unit per output unit]
    ki: float  #: [input unit per output unit and second]
    kd: float  #: [input unit times second per output unit]
    objective: float  #: mixed objective at the tuned gains (1 = the nominal-tuned PID)
    terms: dict  #: each term's ratio to the start at the tuned gains
    start: tuple  #: the starting (kp, ki, kd): the class's nominal-tuned PID
    tuned_on: dict = field(default_factory=dict)  #: sizes, seeds, noise of the tuning set
    evaluations: int = 0  #: objective evaluations spent
    seconds: float = 0.0  #: wall time of the tuning [s]
    fingerprint: dict = field(default_factory=dict)  #: the class's :func:`ctxctrl.plants.fingerprint` when tuned

    def to_json(self) -> str:
        return json.dumps({"format": FORMAT, **asdict(self)}, indent=1)


def _seed(*keys) -> int:
    return int(np.random.SeedSequence([TUNING_SEED, *keys]).generate_state(1)[0])


def _pid(cls, channel: int, gains) -> PID:
    return _channel_pid(gains, channel, cls, "PID fixed")


def _tuning_set(cls, n_plants: int, length: int, n_disturbance_plants: int, disturbance_length: int):
    plants = cls.sample_plants(n_plants, seed=_seed(1))
    tracking = (plants, random_step_references(n_plants, length=length, seed=_seed(2), plant=cls))
    disturbed = None
    if cls.disturbances and n_disturbance_plants:
        rows, refs, schedules = disturbance_scenarios(
            n_disturbance_plants, plant=cls, length=disturbance_length, seed=_seed(3)
        )
        keep = [i for i, r in enumerate(rows) if r["scenario"] != "hold"]
        base = PlantBatch(plants.theta[[rows[i]["plant"] for i in keep]], cls)
        starts = np.array([int(round(rows[i]["disturbance time [s]"] / cls.ts)) for i in keep])
        disturbed = (
            base,
            refs[keep],
            constants_over_time(base.theta, disturbance_length, [schedules[i] for i in keep], cls),
            starts,
        )
    return tracking, disturbed


def _costs(ctrl, cls, tracking, disturbed, noise) -> dict:
    """Mean M-RMSE of the tracking set and mean IAE after each disturbance, noise-free and noisy."""
    out = {}
    for label, nz in (("noise-free", None), ("noisy", noise)):
        t = closed_loop(ctrl, tracking[0], tracking[1], noise=nz, seed=_seed(4))
        out[f"tracking M-RMSE {label}"] = np.inf if t.diverged.any() else float(np.mean(t.m_rmse))
        if disturbed is not None:
            plants, refs, constants, starts = disturbed
            d = closed_loop(ctrl, plants, refs, noise=nz, seed=_seed(5), disturbances=constants)
            err = np.abs(d.r - d.y_true) * cls.ts
            after = np.arange(err.shape[1])[None, :] >= starts[:, None]
            out[f"disturbance IAE {label}"] = np.inf if d.diverged.any() else float(np.mean(np.sum(err * after, 1)))
    return out


def tune_fixed_pid(
    plant,
    *,
    n_plants: int = 16,
    length: int = 100,
    n_disturbance_plants: int = 2,
    disturbance_length: int = 300,
    max_evaluations: int = 120,
    tune_kd: bool = True,
    progress=None,
) -> FixedPIDTuning:
    """Tune the class's fixed PID on its tuning set (see the module docstring); nothing is written.

    Long because the search is one Nelder-Mead run whose objective closure shares the start's costs and the best so
    far with the result it builds; split, that state would travel through arguments.

    Parameters
    ----------
    plant : PlantClass
        The class (required; no default class).
    n_plants, length : int
        Tracking set: plants, one random step reference each, of ``length`` samples.
    n_disturbance_plants, disturbance_length : int
        Disturbance set: the disturbance section's scenarios on this many of the plants, episodes of
        ``disturbance_length`` samples (0 plants: tracking only).
    max_evaluations : int
        Budget of objective evaluations (each: 2 or 4 batched closed loops).
    tune_kd : bool
        False: a PI (kd held at the start's).
    progress : callable, optional
        ``progress(evaluations, best_objective)``.
    """
    from scipy.optimize import minimize

    cls = _plants.require(plant, "tune_fixed_pid")
    t0 = time.perf_counter()
    table = np.asarray(cls.controller.pid_gains, dtype=float)
    channel = int(np.flatnonzero(np.any(table != 0, axis=1))[0])
    start = table[channel].copy()
    if start[2] == 0:  # a start without derivative: search from a small one of the proportional's sign
        start[2] = 0.01 * start[0]
    sign = np.sign(start)
    tracking, disturbed = _tuning_set(cls, n_plants, length, n_disturbance_plants, disturbance_length)
    noise = cls.noise
    base = _costs(_pid(cls, channel, table[channel]), cls, tracking, disturbed, noise)
    evaluations, best = 0, [np.inf, None]

    def gains_of(z):
        g = sign * np.exp(z)
        return g if tune_kd else np.array([g[0], g[1], table[channel, 2]])

    def objective(z):
        nonlocal evaluations
        evaluations += 1
        costs = _costs(_pid(cls, channel, gains_of(z)), cls, tracking, disturbed, noise)
        value = float(np.mean([costs[k] / base[k] for k in base]))
        if value < best[0]:
            best[:] = [value, costs]
        if progress is not None:
            progress(evaluations, best[0])
        return value if np.isfinite(value) else 1e9

    z0 = np.log(np.abs(start))
    res = minimize(
        objective,
        z0,
        method="Nelder-Mead",
        options={
            "maxfev": int(max_evaluations),
            "xatol": 0.02,
            "fatol": 1e-4,
            "initial_simplex": np.vstack([z0] + [z0 + 0.5 * np.eye(3)[i] for i in range(3)]),
        },
    )
    gains = gains_of(res.x)
    costs = _costs(_pid(cls, channel, gains), cls, tracking, disturbed, noise)
    terms = {k: costs[k] / base[k] for k in base}
    pv = noise.process_var
    return FixedPIDTuning(
        plant=cls.name,
        channel=channel,
        kp=float(gains[0]),
        ki=float(gains[1]),
        kd=float(gains[2]),
        objective=float(np.mean(list(terms.values()))),
        terms=terms,
        start=tuple(float(g) for g in table[channel]),
        tuned_on={
            "tracking plants": n_plants,
            "reference length [samples]": length,
            "disturbance plants": n_disturbance_plants if disturbed is not None else 0,
            "disturbance episodes": 0 if disturbed is None else len(disturbed[0]),
            "disturbance length [samples]": disturbance_length,
            "seed root": TUNING_SEED,
            "noise (process var, measurement var)": [list(pv) if isinstance(pv, tuple) else pv, noise.measurement_var],
            "start objective terms": base,
            "search": "Nelder-Mead on log |gains|",
        },
        evaluations=evaluations,
        seconds=round(time.perf_counter() - t0, 1),
        fingerprint=_plants.fingerprint(cls),
    )


def gains_path(plant) -> Path:
    """``<shipped checkpoints>/<class>/fixed_pid.json`` of the PlantClass ``plant``."""
    return shipped_checkpoints_dir() / _plants.require(plant, "gains_path").name / FILE


def save_gains(tuning: FixedPIDTuning, path=None) -> Path:
    """Write a tuning's JSON atomically (default :func:`gains_path` of its class)."""
    if path is None:  # the tuning record names its class (as its JSON file does): resolved once, here
        path = gains_path(_plants.get(tuning.plant))
    return atomic_write_text(path, tuning.to_json() + "\n")


def load_gains(plant, path=None) -> dict:
    """The stored gains of the PlantClass ``plant`` (ValueError naming the file and how to make it, if absent or
    not ours); a warning when the class changed since they were tuned (:func:`ctxctrl.plants.warn_if_changed`)."""
    cls = _plants.require(plant, "load_gains")
    path = gains_path(cls) if path is None else Path(path)
    try:
        data = read_json(path)
    except (FileNotFoundError, OSError, ValueError) as exc:
        raise ValueError(
            f"no fixed PID gains for the {cls.name} ({path}: {exc}); tune them with "
            "ctxctrl.controllers.fixed_pid.tune_fixed_pid and save_gains"
        ) from None
    if not isinstance(data, dict) or data.get("format") != FORMAT or data.get("plant") != cls.name:
        raise ValueError(f"{path} holds no fixed PID gains of the {cls.name}")
    for key in ("kp", "ki", "kd"):
        if not isinstance(data.get(key), (int, float)) or not np.isfinite(data[key]):
            raise ValueError(f"{path}: {key} must be a finite number")
    if not isinstance(data.get("channel"), int) or not 0 <= data["channel"] < cls.n_inputs:
        raise ValueError(f"{path}: channel must be an input index of the {cls.name}")
    _plants.warn_if_changed(cls, data.get("fingerprint"), f"the fixed PID gains {path}")
    return data


_ON_DEMAND: dict = {}  #: (class name, fingerprint) -> gains tuned or read in this process


def _key(cls) -> tuple:
    return cls.name, tuple(sorted(_plants.fingerprint(cls).items()))


def on_demand_gains(plant) -> dict:
    """The fixed PID gains of a class without committed ones: those :func:`provide_gains` read or tuned in
    this process, else tuned now with :data:`ON_DEMAND` (once per process and class version)."""
    cls = _plants.require(plant, "on_demand_gains")
    key = _key(cls)
    if key not in _ON_DEMAND:
        _ON_DEMAND[key] = json.loads(tune_fixed_pid(cls, **ON_DEMAND).to_json())
    return _ON_DEMAND[key]


def provide_gains(plant, folder) -> Path | None:
    """For an evaluation or a training run written into ``folder``: None for a class with committed gains; else
    the gains in ``folder/fixed_pid.json`` (those of an earlier run there, when they are this version of the
    class's, left as they are; else tuned on demand now and written there), known to :func:`fixed_pid` in this
    process; returns that file."""
    cls = _plants.require(plant, "provide_gains")
    if gains_path(cls).is_file():
        return None
    path = Path(folder) / FILE
    if path.is_file():
        try:
            data = load_gains(cls, path)
        except ValueError:
            data = None
        if data is not None and not _plants.fingerprint_changes(cls, data.get("fingerprint")):
            _ON_DEMAND[_key(cls)] = data
            return path  # read, not tuned: nothing to write (a rank or a resume reading the run's gains)
    atomic_write_text(path, json.dumps(on_demand_gains(cls), indent=1) + "\n")
    return path


def fixed_pid(plant, path=None) -> PID:
    """The fixed PID of the PlantClass ``plant``: from ``path``, else its committed gains (:func:`gains_path`),
    else tuned on demand (:func:`on_demand_gains`)."""
    cls = _plants.require(plant, "fixed_pid")
    if path is None and not gains_path(cls).is_file():
        g = on_demand_gains(cls)
    else:
        g = load_gains(cls, path)
    return _pid(cls, g["channel"], (g["kp"], g["ki"], g["kd"]))


FIXED_PID_KIND = register(
    ControllerKind(
        "pid-fixed",
        "PID fixed (class)",
        "pid-fixed",
        "pid-fixed",
        lambda name, *, plant, **_: fixed_pid(plant),
        display=lambda p, ekf: "PID fixed",
        display_pattern="PID fixed",
        color=lambda p: "#74c476",
        defaults={EVERY_SECTION: ("pid-fixed",)},
        example=lambda horizon: "pid-fixed",
        order=12,
    )
)
