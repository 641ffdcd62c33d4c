"""The evaporation process: one constants table, one set of equations, a torch and a CasADi step.

The equations are written once, in :func:`derivatives`, with plain arithmetic only, so the very same code
runs on batched torch tensors (the differentiable training simulator) and on CasADi symbols (NMPC and
grey-box identification). Both discrete steps are built from it by :func:`rk4`.

Physics follows Newell & Lee (1989) / Amrit et al. (2013); three typos of the paper are corrected (see
``DEVIATIONS`` in the README): the T100 offset gamma is 90 (not 55), the composition balance is
``M dX2/dt = F1 X1 - F2 X2`` and the pressure balance ``C dP2/dt = F4 - F5``.

State ``x = (X2 [%], P2 [kPa])``, input ``u = (P100 [kPa], F200 [kg/min])``, output ``y = X2 [%]``.
"""
from __future__ import annotations

import functools

from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np
import torch

from .settings import check_int, check_number

__all__ = [
    "Parameter", "PARAMETERS", "PARAMETER_NAMES", "NOMINAL", "TS", "STATE_NAMES", "INPUT_NAMES",
    "INPUT_LOW", "INPUT_HIGH", "MAX_PERTURBATION",
    "derivatives", "rk4", "steady_state_input", "torch_step", "casadi_step",
    "PlantBatch", "nominal_plant", "sample_plants",
    "InitialConditions", "paper_initial_conditions", "sample_initial_conditions",
]


@dataclass(frozen=True)
class Parameter:
    """One constant of the evaporator model."""

    name: str      #: identifier used everywhere (tables, CSVs, CasADi symbols)
    nominal: float  #: value of the nominal plant (paper Table 1, gamma corrected to 90)
    unit: str      #: physical unit
    meaning: str   #: what it stands for


PARAMETERS: tuple[Parameter, ...] = (
    Parameter("a", 0.5616, "°C/kPa", "slope of T2 in P2"),
    Parameter("b", 0.3126, "°C/%", "slope of T2 in X2"),
    Parameter("c", 48.43, "°C", "offset of T2"),
    Parameter("d", 0.507, "°C/kPa", "slope of T3 in P2"),
    Parameter("e", 55.0, "°C", "offset of T3"),
    Parameter("phi", 0.1538, "°C/kPa", "slope of T100 in P100"),
    Parameter("gamma", 90.0, "°C", "offset of T100 (the paper misprints 55)"),
    Parameter("h", 0.16, "kW/(K·kg/min)", "UA1 per unit flow, UA1 = h (F1 + F3)"),
    Parameter("M", 20.0, "kg", "liquid holdup"),
    Parameter("C", 4.0, "kg/kPa", "vapour holdup per kPa"),
    Parameter("UA2", 6.84, "kW/K", "condenser heat-transfer coefficient"),
    Parameter("Cp", 0.07, "kW/(K·kg/min)", "heat capacity of liquor and water"),
    Parameter("lam", 38.5, "kW/(kg/min)", "latent heat of the liquor vapour"),
    Parameter("lam_s", 36.6, "kW/(kg/min)", "latent heat of the steam"),
    Parameter("F1", 10.0, "kg/min", "feed flow"),
    Parameter("X1", 5.0, "%", "feed composition"),
    Parameter("F3", 50.0, "kg/min", "circulating flow"),
    Parameter("T1", 40.0, "°C", "feed temperature"),
    Parameter("T200", 25.0, "°C", "cooling-water inlet temperature"),
)
PARAMETER_NAMES: tuple[str, ...] = tuple(p.name for p in PARAMETERS)
NOMINAL: np.ndarray = np.array([p.nominal for p in PARAMETERS])
N_PARAMETERS = len(PARAMETERS)

TS = 1.0  #: sampling time [s]; the model's time unit is the sample, as in the paper's discretisation
STATE_NAMES = ("X2", "P2")
INPUT_NAMES = ("P100", "F200")
INPUT_LOW = np.array([0.0, 0.0])      #: physical input range [kPa, kg/min]
INPUT_HIGH = np.array([400.0, 400.0])
MAX_PERTURBATION = 0.5  #: largest relative perturbation a sampler accepts (beyond it constants change sign)
_FRACTION = "{} (a fraction, 0.05 = ±5 %)"  #: label of a perturbation setting in its error message


def derivatives(x2, p2, p100, f200, th: Mapping[str, object]):
    """Right-hand side ``(dX2/dt, dP2/dt)`` of the evaporator, in plain arithmetic.

    Works element-wise on torch tensors, numpy arrays and CasADi symbols alike. ``th`` maps each name of
    :data:`PARAMETER_NAMES` to a value of the same kind. ``Q200`` is written in a form that stays finite
    at ``F200 = 0``.
    """
    t2 = th["a"] * p2 + th["b"] * x2 + th["c"]
    t3 = th["d"] * p2 + th["e"]
    t100 = th["phi"] * p100 + th["gamma"]
    ua1 = th["h"] * (th["F1"] + th["F3"])
    q100 = ua1 * (t100 - t2)
    f4 = (q100 - th["F1"] * th["Cp"] * (t2 - th["T1"])) / th["lam"]
    two_cp_f200 = 2 * th["Cp"] * f200
    q200 = th["UA2"] * (t3 - th["T200"]) * two_cp_f200 / (two_cp_f200 + th["UA2"])
    f5 = q200 / th["lam"]
    f2 = th["F1"] - f4
    dx2 = (th["F1"] * th["X1"] - f2 * x2) / th["M"]
    dp2 = (f4 - f5) / th["C"]
    return dx2, dp2


def rk4(f, x, ts: float, substeps: int):
    """Classical Runge-Kutta over ``ts`` in ``substeps`` equal steps; ``f`` maps a tuple state to a tuple."""
    h = ts / substeps
    for _ in range(substeps):
        k1 = f(x)
        k2 = f(tuple(xi + 0.5 * h * ki for xi, ki in zip(x, k1)))
        k3 = f(tuple(xi + 0.5 * h * ki for xi, ki in zip(x, k2)))
        k4 = f(tuple(xi + h * ki for xi, ki in zip(x, k3)))
        x = tuple(xi + h / 6 * (a + 2 * b + 2 * c + d) for xi, a, b, c, d in zip(x, k1, k2, k3, k4))
    return x


def steady_state_input(x2, p2, th: Mapping[str, object]):
    """Inputs ``(P100 [kPa], F200 [kg/min])`` that hold the state ``(X2, P2)`` at rest (closed form).

    Solves ``derivatives(...) = 0`` for the inputs; same plain arithmetic as :func:`derivatives`.
    """
    t2 = th["a"] * p2 + th["b"] * x2 + th["c"]
    t3 = th["d"] * p2 + th["e"]
    f4 = th["F1"] - th["F1"] * th["X1"] / x2
    q100 = th["lam"] * f4 + th["F1"] * th["Cp"] * (t2 - th["T1"])
    t100 = t2 + q100 / (th["h"] * (th["F1"] + th["F3"]))
    p100 = (t100 - th["gamma"]) / th["phi"]
    q200 = th["lam"] * f4
    f200 = q200 * th["UA2"] / (2 * th["Cp"] * (th["UA2"] * (t3 - th["T200"]) - q200))
    return p100, f200


def saturate(u):
    """Inputs ``u (..., 2)`` clipped to their physical range :data:`INPUT_LOW` .. :data:`INPUT_HIGH`.

    The one saturation of the project (numpy arrays or torch tensors, differentiable inside the range):
    the closed-loop step applies it, controllers never do.
    """
    if isinstance(u, torch.Tensor):
        if torch.compiler.is_compiling():  # traced once: constants of the graph, no cache needed
            return u.clip(torch.as_tensor(INPUT_LOW, dtype=u.dtype, device=u.device),
                          torch.as_tensor(INPUT_HIGH, dtype=u.dtype, device=u.device))
        return u.clip(*_input_range(u.dtype, u.device))
    return np.clip(u, INPUT_LOW, INPUT_HIGH)


@functools.lru_cache(maxsize=None)
def _input_range(dtype: torch.dtype, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """:data:`INPUT_LOW`, :data:`INPUT_HIGH` as tensors, made once per dtype and device (a step at batch 1
    would spend as long building them as clipping). Normal tensors even when first asked for inside
    ``torch.inference_mode`` (a deployed step), so that training can save them for its backward pass."""
    with torch.inference_mode(False):
        return (torch.as_tensor(INPUT_LOW, dtype=dtype, device=device),
                torch.as_tensor(INPUT_HIGH, dtype=dtype, device=device))


def _columns(theta: torch.Tensor) -> dict[str, torch.Tensor]:
    return {name: theta[..., i] for i, name in enumerate(PARAMETER_NAMES)}


def torch_step(x: torch.Tensor, u: torch.Tensor, theta: torch.Tensor, ts: float = TS, substeps: int = 1):
    """One sample of a batch of plants: ``x (B, 2), u (B, 2), theta (B, 19) -> x_next (B, 2)``.

    Differentiable; any float dtype; one RK4 step per sample by default (NOTES: sub-steps change X2 by
    about 1e-4 %). The input is held constant over the sample (zero-order hold).
    """
    th = _columns(theta)
    p100, f200 = u[..., 0], u[..., 1]
    x2, p2 = rk4(lambda s: derivatives(s[0], s[1], p100, f200, th), (x[..., 0], x[..., 1]), ts, substeps)
    return torch.stack((x2, p2), dim=-1)


def casadi_step(ts: float = TS, substeps: int = 1):
    """CasADi ``Function('evaporator_step', [x(2), u(2), theta(19)], [x_next(2)])`` of the same step."""
    import casadi as ca

    x, u, theta = ca.SX.sym("x", 2), ca.SX.sym("u", 2), ca.SX.sym("theta", N_PARAMETERS)
    th = {name: theta[i] for i, name in enumerate(PARAMETER_NAMES)}
    x2, p2 = rk4(lambda s: derivatives(s[0], s[1], u[0], u[1], th), (x[0], x[1]), ts, substeps)
    return ca.Function("evaporator_step", [x, u, theta], [ca.vertcat(x2, p2)],
                       ["x", "u", "theta"], ["x_next"])


def _check_finite(name: str, value: np.ndarray) -> None:
    if not np.all(np.isfinite(value)):
        raise ValueError(f"{name} must be finite; got NaN or inf in {value!r}")


@dataclass(frozen=True)
class PlantBatch:
    """A batch of evaporators, one row of the 19 constants (order :data:`PARAMETER_NAMES`) each."""

    theta: np.ndarray  #: (B, 19) constants in the units of :data:`PARAMETERS`

    def __post_init__(self):
        theta = np.array(self.theta, dtype=float)
        if theta.ndim == 1:
            theta = theta[None]
        if theta.ndim != 2 or theta.shape[1] != N_PARAMETERS or theta.shape[0] == 0:
            raise ValueError(f"theta must have shape (B, {N_PARAMETERS}) with B >= 1; got {np.shape(self.theta)}")
        _check_finite("theta", theta)
        if np.any(theta <= 0):
            raise ValueError("every evaporator constant must be positive; "
                             f"got non-positive values in rows {sorted(set(np.nonzero(theta <= 0)[0]))}")
        theta.setflags(write=False)
        object.__setattr__(self, "theta", theta)

    def __len__(self) -> int:
        return self.theta.shape[0]

    def __getitem__(self, index) -> "PlantBatch":
        return PlantBatch(self.theta[np.atleast_1d(np.arange(len(self))[index])])

    def torch(self, dtype=torch.float64, device=None) -> torch.Tensor:
        """Constants as a ``(B, 19)`` tensor."""
        return torch.tensor(self.theta, dtype=dtype, device=device)

    def relative_deviation(self) -> np.ndarray:
        """``(B, 19)`` relative deviation of each constant from its nominal value."""
        return self.theta / NOMINAL - 1.0

    def steady_state_input(self, x2: float, p2: float) -> np.ndarray:
        """``(B, 2)`` inputs [kPa, kg/min] holding each plant at ``(X2 [%], P2 [kPa])``."""
        th = {name: self.theta[:, i] for i, name in enumerate(PARAMETER_NAMES)}
        return np.stack(steady_state_input(x2, p2, th), axis=-1)

    def to_frame(self):
        """Table of constants, one row per plant, columns ``name [unit]``."""
        import pandas as pd

        cols = [f"{p.name} [{p.unit}]" for p in PARAMETERS]
        frame = pd.DataFrame(self.theta, columns=cols)
        frame.index.name = "plant"
        return frame


def nominal_plant(n: int = 1) -> PlantBatch:
    """``n`` copies of the nominal evaporator."""
    return PlantBatch(np.tile(NOMINAL, (n, 1)))


def sample_plants(n: int, perturbation: float = 0.05, seed: int | None = None,
                  only: Sequence[str] | None = None, levels: Mapping[str, float] | None = None) -> PlantBatch:
    """Draw ``n`` plants of the class: each constant ``nominal * (1 + U[-p, p])``, independently.

    Parameters
    ----------
    n : int
        Number of plants, >= 1.
    perturbation : float
        Relative half-width ``p`` of the uniform perturbation, in ``[0, MAX_PERTURBATION]`` (0.05 = ±5 %,
        the paper's class). ``p = 0`` gives the nominal plant.
    seed : int, optional
        Seed of a private generator: the same seed gives the same plants.
    only : sequence of str, optional
        Perturb only these constants (names of :data:`PARAMETER_NAMES`); the others stay nominal.
    levels : mapping of str to float, optional
        Per-constant half-widths (name -> fraction in ``[0, MAX_PERTURBATION]``) replacing ``perturbation``
        for those constants, e.g. ``{"UA2": 0.2}`` with ``perturbation=0``. Without it the draw is exactly
        the one of ``sample_plants(n, perturbation, seed)``; with it that draw is rescaled per constant.

    Examples
    --------
    >>> deviation = sample_plants(4, 0.0, seed=1, levels={"UA2": 0.2}).relative_deviation()
    >>> int(deviation.std(0).argmax()) == PARAMETER_NAMES.index("UA2")
    True
    """
    check_int("n (number of plants)", n)
    half = np.full(N_PARAMETERS, check_number(_FRACTION.format("perturbation"), perturbation, 0, MAX_PERTURBATION))
    for name, level in (levels or {}).items():
        if name not in PARAMETER_NAMES:
            raise ValueError(f"unknown constant {name!r} in levels; allowed: {', '.join(PARAMETER_NAMES)}")
        half[PARAMETER_NAMES.index(name)] = check_number(_FRACTION.format(f"level of {name}"), level, 0,
                                                         MAX_PERTURBATION)
    if levels:
        top = float(half.max())
        if top == 0.0:
            return nominal_plant(n)
        drawn = sample_plants(n, top, seed, only)
        return PlantBatch(NOMINAL * (1.0 + drawn.relative_deviation() * (half / top)))
    mask = np.ones(N_PARAMETERS, dtype=bool)
    if isinstance(only, str):
        raise ValueError(f"only must be a list of constant names, e.g. [{only!r}]; got the string {only!r}; "
                         f"allowed names: {', '.join(PARAMETER_NAMES)}")
    if only is not None:
        unknown = [name for name in only if name not in PARAMETER_NAMES]
        if unknown:
            raise ValueError(f"unknown constants {unknown}; allowed: {', '.join(PARAMETER_NAMES)}")
        mask = np.isin(PARAMETER_NAMES, list(only))
    rng = np.random.default_rng(seed)
    delta = rng.uniform(-perturbation, perturbation, size=(n, N_PARAMETERS)) * mask
    return PlantBatch(NOMINAL * (1.0 + delta))


@dataclass(frozen=True)
class InitialConditions:
    """Initial states and previous inputs of a batch of episodes."""

    x0: np.ndarray      #: (B, 2) initial state [X2 %, P2 kPa]
    u_prev: np.ndarray  #: (B, 2) input before the first sample, u_{-1} [P100 kPa, F200 kg/min]

    def __post_init__(self):
        x0 = np.atleast_2d(np.asarray(self.x0, dtype=float))
        u_prev = np.atleast_2d(np.asarray(self.u_prev, dtype=float))
        if x0.shape[1:] != (2,) or u_prev.shape != x0.shape:
            raise ValueError(f"x0 and u_prev must both have shape (B, 2); got {x0.shape} and {u_prev.shape}")
        _check_finite("x0", x0)
        _check_finite("u_prev", u_prev)
        if np.any(x0 <= 0):
            raise ValueError("initial X2 [%] and P2 [kPa] must be positive")
        if np.any(u_prev < INPUT_LOW) or np.any(u_prev > INPUT_HIGH):
            raise ValueError(f"u_prev must lie in the physical input range [0, 400] kPa and [0, 400] kg/min")
        object.__setattr__(self, "x0", x0)
        object.__setattr__(self, "u_prev", u_prev)

    def __len__(self) -> int:
        return self.x0.shape[0]

    def broadcast(self, n: int) -> "InitialConditions":
        """The same conditions for ``n`` episodes (from one row), or ``self`` if it already has ``n``."""
        if len(self) == n:
            return self
        if len(self) != 1:
            raise ValueError(f"initial conditions for {len(self)} episodes cannot serve a batch of {n}")
        return InitialConditions(np.repeat(self.x0, n, 0), np.repeat(self.u_prev, n, 0))


#: The paper's operating point (footnote 4): X2 = 25 %, P2 = 49.743 kPa, nominal steady-state input.
PAPER_X0 = (25.0, 49.743)


def paper_initial_conditions(n: int = 1) -> InitialConditions:
    """The paper's fixed initial condition for ``n`` episodes (u_{-1} = nominal steady-state input)."""
    u = nominal_plant().steady_state_input(*PAPER_X0)
    return InitialConditions(np.tile(PAPER_X0, (n, 1)), np.repeat(u, n, 0))


def sample_initial_conditions(n: int, seed: int | None = None, x2_range=(20.0, 25.0),
                              p2_range=(45.0, 55.0)) -> InitialConditions:
    """Random *consistent* initial conditions (curriculum stage 4).

    Each is a steady state of the nominal plant: ``(X2, P2)`` uniform in the given ranges [%, kPa] and
    ``u_{-1}`` the nominal input that holds it (so a controller starting there starts at rest, as in the
    paper's fixed condition). Pairs whose input leaves the physical range are redrawn.
    """
    check_int("n", n)
    for name, (lo, hi) in (("x2_range", x2_range), ("p2_range", p2_range)):
        if not (np.isfinite(lo) and np.isfinite(hi) and 0 < lo <= hi):
            raise ValueError(f"{name} must be (low, high) with 0 < low <= high; got {(lo, hi)}")
    rng = np.random.default_rng(seed)
    plant = nominal_plant()
    x0 = np.empty((0, 2))
    u = np.empty((0, 2))
    for _ in range(100):
        cand = np.stack([rng.uniform(*x2_range, size=n), rng.uniform(*p2_range, size=n)], axis=1)
        cu = np.stack([plant.steady_state_input(c[0], c[1])[0] for c in cand])
        ok = np.all((cu > INPUT_LOW) & (cu < INPUT_HIGH), axis=1)
        x0, u = np.vstack([x0, cand[ok]]), np.vstack([u, cu[ok]])
        if len(x0) >= n:
            return InitialConditions(x0[:n], u[:n])
    raise ValueError(f"no consistent initial condition in X2 {x2_range} %, P2 {p2_range} kPa "
                     "has its holding input inside the physical range")
