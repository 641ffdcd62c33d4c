"""Nonlinear MPC on CasADi + IPOPT: the paper's optimal-control competitor, oracle and identified variants.

At every sample ``k`` the controller solves, for each episode of the batch (paper eq. OC_testing)::

    min_{u_k..u_{k+N-1}}  1/N sum_{j=1..N} ((y_d_{k+j} - y_{k+j}) / s_e)^2  +  rho sum_{j=0..N-1} |(u_{k+j} -
    u_{k+j-1}) / s_u|^2
    s.t.  x_{k+j+1} = F(x_{k+j}, u_{k+j}; theta)        (the class's casadi_step: one RK4 step per sample)
          u_low <= u_{k+j} <= u_high                   (the class's input range)

and applies ``u_k``; ``s_e`` is the class's error scale (:attr:`~ctxctrl.plants.ControllerDefaults.e_scale`;
one output unit gives the paper's cost) and ``s_u`` are the inputs' scales (:attr:`~ctxctrl.plants.Signal.scale`).
``y_d`` over the
horizon is predicted by propagating the class's reference model M forward from its current state with the
reference held at ``r_k`` (the contextual controller has no preview either), or with the true future reference
when a ``preview`` is given. ``y_{k+j}`` for ``j >= 1`` because ``u_k`` cannot change the current output.

Choices (see docs/baselines.md):

- **Move penalty** ``rho = 1e-4`` (per scaled input move², against scaled errors²): with more inputs than the
  one output (a class with :attr:`~ctxctrl.plants.PlantClass.free_states`) the minimiser is not unique without
  it (a valley of equally good input pairs) and IPOPT wanders along it. At 1e-4 the penalty is below 1e-3 of
  the tracking term for any move the plant needs; ``move_penalty=0`` gives the paper's pure cost.
- **Multiple shooting**: states ``x_{k+1..k+N}`` are decision variables tied by equality constraints;
  variables are scaled by the signals' scales.
- **One solver per class, horizon and options**, built once per process (``nlpsol`` of a parametric NLP with the
  initial state, the constants, the ``y_d`` targets and ``u_{k-1}`` as parameters; ``expand=True``) and
  reused across episodes and steps. Each episode keeps its own warm start: the previous primal and dual
  solution shifted by one sample.
- **Failed solves**: when IPOPT does not report success (infeasible, iteration limit, NaN), the controller
  applies the next input of its previous plan (shifted), or holds ``u_{k-1}`` if it has none, and counts
  the event; :meth:`NMPC.episode_info` returns the per-episode counts under ``"infeasible solves"``.
- **State**: the true plant state the runner passes (oracle information, as in the paper) or, with
  ``state_estimate="ekf"``, an extended Kalman filter on the measured output with the controller's own
  model constants.
- **Offset-free** (``state_estimate="offset-free"``): standard offset-free MPC (Muske & Badgwell 2002;
  Pannocchia & Rawlings 2003). The EKF estimates the augmented state ``[x, d]`` with the measured
  output ``y = x_out + d`` and an integrating output disturbance ``d`` (random walk of variance
  ``disturbance_var`` per sample); the prediction uses ``y_pred = x_out + d`` with ``d`` held over the
  horizon. A constant model error (wrong constants, an unmeasured step in a feed constant) ends up in
  ``d``, so the closed loop settles with zero offset in the output where a plain NMPC keeps one.
"""

from __future__ import annotations

import functools
import time
from typing import Callable

import numpy as np

from .names import NMPC_DISPLAY_SUFFIXES, nmpc_display_name
from .. import plants as _plants
from ..plants import PlantBatch
from ..plants.reference_model import ReferenceModel
from .base import Controller
from ..core.validation import MAX_SIZE, check_int, check_number

__all__ = [
    "NMPC",
    "oracle_nmpc",
    "identified_nmpc",
    "STATE_ESTIMATES",
    "DEFAULT_MOVE_PENALTY",
    "DEFAULT_DISTURBANCE_VAR",
]

STATE_ESTIMATES = tuple(NMPC_DISPLAY_SUFFIXES)  #: where the NMPC takes its initial state from: true, ekf, offset-free
DEFAULT_DISTURBANCE_VAR = 1e-3  #: random-walk variance of the offset-free output disturbance [output unit² per sample]
DEFAULT_MOVE_PENALTY = 1e-4  #: weight of the squared scaled input moves [output unit²], for well-posedness


def _scales(plant):
    """Decision-variable scaling of the inputs and of the states: the signals' scales."""
    return np.array([s.scale for s in plant.inputs]), np.array([s.scale for s in plant.states])


def ipopt_options(max_iter: int, tol: float, warm_start: bool) -> dict:
    """CasADi ``nlpsol`` options of the project's IPOPT solves: quiet, exact Hessian, adaptive barrier.

    ``warm_start``: start from the previous (shifted) primal and dual solution, with a small barrier
    parameter and bound pushes so the warm start is not pushed away from the bounds it sits on.
    """
    ipopt = {
        "print_level": 0,
        "sb": "yes",
        "max_iter": int(max_iter),
        "tol": tol,
        "hessian_approximation": "exact",
        "mu_strategy": "adaptive",
    }
    if warm_start:
        ipopt.update(
            warm_start_init_point="yes", warm_start_bound_push=1e-6, warm_start_mult_bound_push=1e-6, mu_init=1e-3
        )
    return {"expand": True, "print_time": False, "ipopt": ipopt}


@functools.lru_cache(maxsize=16)
def build_solver(
    plant, horizon: int, move_penalty: float = DEFAULT_MOVE_PENALTY, max_iter: int = 100, tol: float = 1e-6
):
    """The parametric NLP of one NMPC problem of a plant class and its IPOPT solver, cached per process.

    Returns ``(solver, n_w)``: a CasADi ``nlpsol`` with parameters ``p = [x0 (n_x), theta (n_c), y_d (N),
    u_prev (n_u), d (1)]`` and scaled decision variables ``w = [u_0 .. u_{N-1} (n_u N), x_1 .. x_N (n_x N)]``;
    ``d`` is the output disturbance of offset-free MPC (predicted output ``x_out + d``; 0 otherwise).
    """
    import casadi as ca

    horizon = check_int("horizon", horizon, 1, MAX_SIZE["horizon"])
    nx, nu, nc, out = plant.n_states, plant.n_inputs, plant.n_constants, plant.output_index
    step = plant.casadi_step()
    w = ca.SX.sym("w", (nu + nx) * horizon)
    p = ca.SX.sym("p", nx + nc + horizon + nu + 1)
    x0, theta = p[0:nx], p[nx : nx + nc]
    y_d = p[nx + nc : nx + nc + horizon]
    u_prev = p[nx + nc + horizon : nx + nc + horizon + nu]
    d_out = p[-1]
    u_scale, x_scale = _scales(plant)
    us, xs = ca.DM(u_scale), ca.DM(x_scale)
    e_scale = plant.controller.e_scale  # the tracking term in units of the class's error scale
    cost, g = 0, []
    x, u_last = x0, u_prev
    for j in range(horizon):
        u = w[nu * j : nu * j + nu] * us
        x_next = w[nu * horizon + nx * j : nu * horizon + nx * j + nx] * xs
        g.append((step(x, u, theta) - x_next) / xs)
        cost += ((y_d[j] - (x_next[out] + d_out)) / e_scale) ** 2 / horizon
        cost += move_penalty * ca.sumsqr((u - u_last) / us)
        x, u_last = x_next, u
    nlp = {"x": w, "p": p, "f": cost, "g": ca.vertcat(*g)}
    solver = ca.nlpsol(f"nmpc_{plant.name}_N{horizon}", "ipopt", nlp, ipopt_options(max_iter, tol, warm_start=True))
    return solver, (nu + nx) * horizon


@functools.lru_cache(maxsize=8)
def _ekf_functions(plant):
    import casadi as ca

    step = plant.casadi_step()
    x, u = ca.SX.sym("x", plant.n_states), ca.SX.sym("u", plant.n_inputs)
    theta = ca.SX.sym("theta", plant.n_constants)
    x_next = step(x, u, theta)
    return ca.Function("ekf_predict", [x, u, theta], [x_next, ca.jacobian(x_next, x)])


def _shift_w(v: np.ndarray, n: int, nu: int, nx: int) -> np.ndarray:
    """Shift a vector laid out like ``w = [u_0 .. u_{N-1}, x_1 .. x_N]`` by one sample, repeating the last
    input and the last state."""
    m = nu * n
    return np.concatenate([v[nu:m], v[m - nu : m], v[m + nx :], v[-nx:]])


class NMPC(Controller):
    """Receding-horizon NMPC of a plant class (one IPOPT solve per episode per sample).

    Parameters
    ----------
    horizon : int
        Prediction horizon ``N_H`` [samples], from 1 to ``validation.MAX_SIZE["horizon"]`` (the paper uses 5
        and 10).
    constants : "oracle", PlantBatch or callable
        Constants the controller predicts with. ``"oracle"``: each episode's true constants (the
        ``plants`` the runner gives to :meth:`reset`). A :class:`~ctxctrl.plants.PlantBatch`: fixed
        constants, one row per episode (or one row for all), e.g. identified ones. A callable
        ``plants -> PlantBatch`` is called at every :meth:`reset` with the true plants (e.g. an
        identification routine that experiments on them).
    preview : array_like, optional
        The true future reference ``(N,)`` or ``(B, N)`` of the episodes; when given, ``y_d`` over the
        horizon is predicted from it instead of from ``r_k`` held constant.
    move_penalty : float
        Weight ``rho >= 0`` of the squared input moves (inputs in units of their scales);
        default :data:`DEFAULT_MOVE_PENALTY`.
    state_estimate : {"true", "ekf", "offset-free"}
        Initial state of each solve: the true plant state passed by the runner, an EKF estimate from the
        measured output, or the EKF of offset-free MPC (state and an integrating output disturbance ``d``,
        predicted output ``x_out + d``).
    process_var, measurement_var : float or tuple, optional
        EKF noise variances (per state and sample, one number or one per state; output); default the class's
        noise (:attr:`~ctxctrl.plants.PlantClass.noise`).
    disturbance_var : float
        Offset-free only: random-walk variance of ``d`` [output unit² per sample] (> 0); default
        :data:`DEFAULT_DISTURBANCE_VAR`. Larger: faster offset removal, more measurement noise passed on.
    max_iter : int
        IPOPT iteration limit per solve (>= 0; 0 forces every solve to fail, for tests).
    tol : float
        IPOPT convergence tolerance (> 0).
    reference_model : ReferenceModel, optional
        M, default the class's.
    name : str, optional
        Default ``"NMPC oracle N=10"`` or ``"NMPC id N=10"``, with ``" EKF"`` appended when the state is
        estimated and ``" offset-free"`` for the offset-free variant.
    plant : str or PlantClass, optional
        The class: an object, or a name or file for :func:`ctxctrl.plants.get` (the public API, a user's edge).
        Required unless ``constants`` is a PlantBatch (then its class); there is no default class.

    Raises
    ------
    ValueError
        For a horizon, penalty, variance, iteration limit or tolerance out of range, ``constants`` that are
        none of the three forms or of another class, an unknown ``state_estimate``, or a preview that is not a
        finite ``(N,)`` or ``(B, N)`` reference; at :meth:`reset`, an oracle without the true plants.

    Examples
    --------
    >>> NMPC(5, state_estimate="ekf", plant="cstr").name
    'NMPC oracle N=5 EKF'
    """

    def __init__(
        self,
        horizon: int = 10,
        constants="oracle",
        *,
        preview=None,
        move_penalty: float = DEFAULT_MOVE_PENALTY,
        state_estimate: str = "true",
        process_var=None,
        measurement_var: float | None = None,
        disturbance_var: float = DEFAULT_DISTURBANCE_VAR,
        max_iter: int = 100,
        tol: float = 1e-6,
        reference_model: ReferenceModel | None = None,
        name: str | None = None,
        plant=None,
    ):
        self.horizon = check_int("horizon", horizon, 1, MAX_SIZE["horizon"])
        if (
            not (isinstance(constants, str) and constants == "oracle")
            and not isinstance(constants, PlantBatch)
            and not callable(constants)
        ):
            raise ValueError(
                f"constants must be 'oracle', a PlantBatch or a callable plants -> PlantBatch; got {constants!r}"
            )
        self.constants = constants
        if plant is None and not isinstance(constants, PlantBatch):
            raise TypeError(
                f"NMPC needs its plant class: plant=<a PlantClass or one of {', '.join(_plants.names())}> "
                "(or constants=<a PlantBatch>, whose class it takes)"
            )
        # the public API: a user's name or file resolved here
        self.plant = constants.plant if plant is None else _plants.get(plant)
        cls = self.plant
        if isinstance(constants, PlantBatch) and constants.plant is not cls:
            raise ValueError(f"constants of the {constants.plant.name} cannot drive an NMPC of the {cls.name}")
        self.move_penalty = check_number("move_penalty", move_penalty, 0)
        if state_estimate not in STATE_ESTIMATES:
            raise ValueError(f"state_estimate must be one of {STATE_ESTIMATES}; got {state_estimate!r}")
        self.state_estimate = state_estimate
        pv = cls.noise.process_var if process_var is None else process_var
        mv = cls.noise.measurement_var if measurement_var is None else measurement_var
        self.process_var = np.broadcast_to(np.asarray(pv, dtype=float), (cls.n_states,)).copy()
        for i, v in enumerate(self.process_var):
            check_number(f"process_var[{cls.state_names[i]}] (a variance)", float(v), 0, low_open=True)
        self.measurement_var, self.disturbance_var = (
            check_number(f"{label} (a variance)", v, 0, low_open=True)
            for label, v in (("measurement_var", mv), ("disturbance_var", disturbance_var))
        )
        self.max_iter = check_int("max_iter", max_iter, 0)
        self.tol = check_number("tol", tol, 0, low_open=True)
        self.preview = None
        if preview is not None:
            arr = np.asarray(preview, dtype=float)
            if arr.ndim not in (1, 2) or arr.shape[-1] == 0 or not np.all(np.isfinite(arr)):
                raise ValueError(f"preview must be a finite (N,) or (B, N) reference; got shape {arr.shape}")
            self.preview = np.atleast_2d(arr)
        self.reference_model = reference_model or cls.reference_model
        kind = "oracle" if isinstance(constants, str) else "id"
        self.name = name or nmpc_display_name(kind, self.horizon, state_estimate)
        self.solver, self.n_w = build_solver(cls, self.horizon, self.move_penalty, self.max_iter, self.tol)
        n = self.horizon  # bounds of the scaled decision variables: the same for every solve
        self._u_scale, self._x_scale = _scales(cls)
        self._lbw = np.concatenate([np.tile(cls.input_low / self._u_scale, n), np.full(cls.n_states * n, -np.inf)])
        self._ubw = np.concatenate([np.tile(cls.input_high / self._u_scale, n), np.full(cls.n_states * n, np.inf)])

    # -- episode bookkeeping -------------------------------------------------------------------------
    def reset(self, batch_size: int, *, u_prev=None, plants=None) -> None:
        """Start ``batch_size`` episodes: the constants to predict with; warm starts, estimates and counts cleared.

        Parameters
        ----------
        batch_size : int
            Number of episodes ``B``, in ``[1, MAX_SIZE["batch_size"]]``.
        u_prev : array_like, optional
            ``(B, n_u)`` (or ``(n_u,)``) input before the first sample, in the inputs' units and range; default
            the class's nominal input.
        plants : PlantBatch, optional
            The true plants: an oracle's constants (required then), the argument of a ``constants`` callable.

        Raises
        ------
        ValueError
            As :meth:`Controller.reset`; also for an oracle without ``plants``, a ``constants`` callable that
            returns no PlantBatch, constants of another class or of neither 1 nor ``B`` rows, or a preview of
            neither 1 nor ``B`` rows.
        """
        super().reset(batch_size, u_prev=u_prev, plants=plants)
        b = self.batch_size
        if isinstance(self.constants, str):
            if plants is None:
                raise ValueError("the oracle NMPC needs the true plants: reset(batch_size, plants=PlantBatch)")
            constants = plants
        elif isinstance(self.constants, PlantBatch):
            constants = self.constants
        else:
            constants = self.constants(plants)
            if not isinstance(constants, PlantBatch):
                raise ValueError(f"constants callable must return a PlantBatch; got {type(constants).__name__}")
        if constants.plant is not self.plant:
            raise ValueError(
                f"{self.name} predicts with the {self.plant.name}'s model; got constants of the {constants.plant.name}"
            )
        if len(constants) not in (1, b):
            raise ValueError(
                f"{self.name}: {len(constants)} rows of constants cannot serve {b} episodes; give 1 or {b}"
            )
        self.theta = np.broadcast_to(constants.theta, (b, self.plant.n_constants)).copy()
        if self.preview is not None and self.preview.shape[0] not in (1, b):
            raise ValueError(f"preview has {self.preview.shape[0]} rows; give 1 or {b}")
        self.k = 0
        self.u_last = self.u_prev.copy()
        self.w = [None] * b  # warm start: scaled primal solution per episode
        self.lam_g = [None] * b
        self.lam_x = [None] * b
        self.plan = [None] * b  # (N, n_u) last accepted input plan
        self.m_state = None  # reference-model state per episode
        self.x_hat = None  # EKF estimate (B, n_x) or (B, n_x + 1) offset-free, and its covariance
        self.p_hat = None
        self.infeasible = np.zeros(b, dtype=int)
        self.solve_time = np.zeros(b)

    def episode_info(self) -> dict:
        """Per-episode counts of the current episodes (the runner puts them in :attr:`Trajectory.episode_info`).

        Returns
        -------
        dict
            ``"infeasible solves"``: ``(B,)`` failed solves (each applied the previous plan's next input, or
            held ``u_{k-1}``); ``"NMPC solve time [ms]"``: ``(B,)`` mean solve time per sample [ms]. Empty
            before :meth:`reset`.
        """
        if not hasattr(self, "infeasible"):
            return {}
        return {
            "infeasible solves": self.infeasible.copy(),
            "NMPC solve time [ms]": self.solve_time / max(self.k, 1) * 1e3,
        }

    # -- state and reference -------------------------------------------------------------------------
    def _current_state(self, y, x) -> tuple[np.ndarray, np.ndarray]:
        """``(x0 (B, n_x), d (B,))``: the initial state of each solve and the output disturbance
        (zero unless offset-free)."""
        b, cls = self.batch_size, self.plant
        nx, out = cls.n_states, cls.output_index
        if self.state_estimate == "true":
            if x is None:
                raise ValueError(
                    f"{self.name} uses the true state: the runner must pass x=(B, {nx}); or use state_estimate='ekf'"
                )
            return np.asarray(x, dtype=float).reshape(b, nx), np.zeros(b)
        offset_free = self.state_estimate == "offset-free"
        if self.x_hat is None:  # start at the measured output, the class's x0 elsewhere, no disturbance
            self.x_hat = np.tile(np.append(cls.x0, [0.0] if offset_free else []), (b, 1))
            self.x_hat[:, out] = y
            diag = np.ones(nx + (1 if offset_free else 0))  # 1 unit² on the unmeasured states
            diag[nx:] = self.measurement_var
            diag[out] = self.measurement_var
            self.p_hat = np.tile(np.diag(diag), (b, 1, 1))
        # measurement update: y = H x_hat, H = e_out (or e_out + e_d offset-free: y = x_out + d)
        h = np.zeros(nx + (1 if offset_free else 0))
        h[out] = 1.0
        if offset_free:
            h[-1] = 1.0
        ph = self.p_hat @ h  # (B, n)
        s = ph @ h + self.measurement_var  # (B,)
        gain = ph / s[:, None]  # (B, n)
        self.x_hat = self.x_hat + gain * (y - self.x_hat @ h)[:, None]
        self.p_hat = self.p_hat - gain[:, :, None] * ph[:, None, :]
        d = self.x_hat[:, nx].copy() if offset_free else np.zeros(b)
        return self.x_hat[:, :nx].copy(), d

    def _ekf_predict(self, u) -> None:
        f = _ekf_functions(self.plant)
        nx = self.plant.n_states
        n = self.x_hat.shape[1]  # n_x, or n_x + 1 with the output disturbance (a random walk: identity block)
        q = np.diag(list(self.process_var) + [self.disturbance_var] * (n - nx))
        a = np.eye(n)
        for i in range(self.batch_size):
            x_next, jac = f(self.x_hat[i, :nx], u[i], self.theta[i])
            a[:nx, :nx] = np.asarray(jac)
            self.x_hat[i, :nx] = np.asarray(x_next).ravel()
            self.p_hat[i] = a @ self.p_hat[i] @ a.T + q

    def _future_reference(self, i: int, r_k: float) -> np.ndarray:
        n = self.horizon + 1
        if self.preview is None:
            return np.full(n, r_k)
        row = self.preview[i if self.preview.shape[0] > 1 else 0]
        idx = np.minimum(np.arange(self.k, self.k + n), row.shape[0] - 1)
        out = row[idx]
        out[0] = r_k
        return out

    # -- the control step ----------------------------------------------------------------------------
    def _solve_one(self, i: int, x0: np.ndarray, y_d: np.ndarray, d: float = 0.0) -> np.ndarray:
        n, nu, nx = self.horizon, self.plant.n_inputs, self.plant.n_states
        if self.w[i] is None:
            w0 = np.concatenate([np.tile(self.u_last[i] / self._u_scale, n), np.tile(x0 / self._x_scale, n)])
            kw = {}
        else:
            w0 = _shift_w(self.w[i], n, nu, nx)
            lg = self.lam_g[i]
            kw = {"lam_g0": np.concatenate([lg[nx:], lg[-nx:]]), "lam_x0": _shift_w(self.lam_x[i], n, nu, nx)}
        p = np.concatenate([x0, self.theta[i], y_d, self.u_last[i], [d]])
        t0 = time.perf_counter()
        ok = False
        try:
            sol = self.solver(x0=w0, p=p, lbx=self._lbw, ubx=self._ubw, lbg=0, ubg=0, **kw)
            ok = bool(self.solver.stats().get("success", False))
            w_opt = np.asarray(sol["x"]).ravel()
            ok = ok and bool(np.all(np.isfinite(w_opt)))
        except RuntimeError:  # CasADi raises on NaN in function evaluations
            ok = False
        self.solve_time[i] += time.perf_counter() - t0
        if ok:
            self.w[i] = w_opt
            self.lam_g[i] = np.asarray(sol["lam_g"]).ravel()
            self.lam_x[i] = np.asarray(sol["lam_x"]).ravel()
            self.plan[i] = w_opt[: nu * n].reshape(n, nu) * self._u_scale
            return self.plan[i][0].copy()  # inside the input bounds of the NLP
        self.infeasible[i] += 1
        if self.plan[i] is None:
            return self.u_last[i].copy()
        self.plan[i] = np.vstack([self.plan[i][1:], self.plan[i][-1:]])  # shift: its next input now
        if self.w[i] is not None:  # shift the warm start with it
            self.w[i] = _shift_w(self.w[i], n, nu, nx)
            self.lam_g[i] = np.concatenate([self.lam_g[i][nx:], self.lam_g[i][-nx:]])
            self.lam_x[i] = _shift_w(self.lam_x[i], n, nu, nx)
        return self.plan[i][0].copy()

    def step(self, r, y, *, u_prev=None, x=None) -> np.ndarray:
        """Solve each episode's NMPC problem from its current state and apply the plan's first input.

        Parameters
        ----------
        r : array_like
            ``(B,)`` reference at this sample [output unit], held over the horizon unless a ``preview`` was given.
        y : array_like
            ``(B,)`` measured output [output unit]: the EKF's measurement (with the true state, only checked).
        u_prev : array_like, optional
            ``(B, n_u)`` input the plant received at the previous sample, the start of the input moves;
            default the last output.
        x : array_like, optional
            ``(B, n_x)`` true state, required with ``state_estimate="true"``.

        Returns
        -------
        numpy.ndarray
            ``(B, n_u)`` input inside the inputs' range, in their units (after a failed solve: the previous
            plan's next input, or ``u_{k-1}``).
        """
        r, y = self._check_step(r, y)
        if u_prev is not None:  # what the plant really got (the runner's saturation), not our own plan
            self.u_last = np.asarray(u_prev, dtype=float).reshape(self.batch_size, self.plant.n_inputs).copy()
        x0, d = self._current_state(y, x)
        m = self.reference_model
        if self.m_state is None:  # M starts consistent with the initial output, as the runner's y_d does
            self.m_state = m.initial_state(x0[:, self.plant.output_index])
        u = np.empty((self.batch_size, self.plant.n_inputs))
        for i in range(self.batch_size):
            y_d = m.predict(self.m_state[i], self._future_reference(i, r[i]))
            u[i] = self._solve_one(i, x0[i], y_d, d[i])
        self.m_state = m.step(self.m_state, r)[1]
        if self.state_estimate != "true":
            self._ekf_predict(u)
        self.u_last = u.copy()
        self.k += 1
        return u


def oracle_nmpc(horizon: int = 10, **kwargs) -> NMPC:
    """NMPC with each plant's true constants (``constants="oracle"``), named ``"NMPC oracle N=<horizon>"``."""
    return NMPC(horizon, "oracle", **kwargs)


def identified_nmpc(horizon: int, constants: PlantBatch | Callable, **kwargs) -> NMPC:
    """NMPC with identified constants (a PlantBatch, one row per episode, or a callable ``plants ->
    PlantBatch``), named ``"NMPC id N=<horizon>"``."""
    return NMPC(horizon, constants, **kwargs)
