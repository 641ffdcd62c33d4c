"""Robust multi-stage (scenario-tree) NMPC over the class's uncertainty set, registered as ``"nmpc-robust-<N>"``.

It knows the class (its nominal constants and each constant's perturbation level), not the plant: every
solve optimises one first input ``u_0`` shared by ``S`` scenarios of the constants, each scenario with its own
later inputs ``u_1..u_{N-1}`` and states (robust horizon 1, the standard multi-stage MPC of Lucia, Finkler &
Engell 2013, what do-mpc builds with ``n_robust=1``), the cost the mean of the scenarios' NMPC costs (the
project's :class:`~ctxctrl.controllers.nmpc.NMPC` cost: tracking in units of the class's error scale plus the
move penalty). Scenarios (:func:`scenarios`): the nominal plant and the two opposite corners of the box of the
``n_sensitive`` most sensitive constants at their perturbation level, or with ``corners="all"`` every corner
(1 + 2^n scenarios); a constant's sensitivity is how far the rest input that holds the middle of the
set-point range moves when it alone is at its level (in units of the inputs' scales). The state comes from an
EKF on the nominal model and the measured output (the NMPC's ``state_estimate="ekf"``, the experiment's
noise variances).

Implementation: CasADi + IPOPT, one parametric NLP per class, horizon and scenario count (cached), the
scenarios' constants as parameters. Not do-mpc's ``MPC``: it is one object per problem with its own
state, time-varying-parameter callback and warm start, so a batch of episodes would need one NLP build per
episode and the project's EKF, failure fallback and reference prediction would be written a second time; the
project's own NMPC is pinned against do-mpc's nominal MPC instead (tests/test_baselines.py).
"""

from __future__ import annotations

import functools
import time
from itertools import product

import numpy as np

from .. import plants as _plants
from ..plants import PlantBatch
from .registry import EVERY_SECTION, ControllerKind, filter_variances, register
from ..core.validation import MAX_SIZE, check_int
from .nmpc import DEFAULT_MOVE_PENALTY, NMPC, _scales, ipopt_options

__all__ = ["RobustNMPC", "scenarios", "build_tree_solver", "sensitivities"]


def sensitivities(plant) -> np.ndarray:
    """Per constant of the PlantClass ``plant``: the move of the rest input holding the middle of the set-point
    range when that constant alone is at ``nominal × (1 + level)``, as the norm over inputs in units of their scales."""
    cls = _plants.require(plant, "sensitivities")
    y = np.array([float(np.mean(cls.setpoint_range))])
    _, u_nom = cls.operating_point(cls.nominal_plant(), y)
    theta = np.tile(cls.nominal, (cls.n_constants, 1)) * (1 + np.diag(cls.perturbation_levels))
    _, u = cls.operating_point(PlantBatch(theta, cls), np.full(cls.n_constants, y[0]))
    scale = np.array([s.scale for s in cls.inputs])
    out = np.linalg.norm((np.asarray(u) - np.asarray(u_nom)) / scale, axis=1)
    return np.where(np.isfinite(out), out, np.inf)


@functools.lru_cache(maxsize=8)
def scenarios(plant, n_sensitive: int = 2, corners: str = "opposite") -> PlantBatch:
    """The scenarios' constants of the PlantClass ``plant``: the nominal plant first, then corners of the
    ``n_sensitive`` most sensitive constants' box (``"opposite"``: the two corners that move the rest input most in
    either direction, ``"all"``: all ``2^n``)."""
    cls = _plants.require(plant, "scenarios")
    n_sensitive = check_int("n_sensitive", n_sensitive, 1, cls.n_constants)
    if corners not in ("opposite", "all"):
        raise ValueError(f"corners must be 'opposite' or 'all'; got {corners!r}")
    sens = sensitivities(cls)
    top = np.argsort(-sens)[:n_sensitive]
    y = np.array([float(np.mean(cls.setpoint_range))])
    _, u_nom = cls.operating_point(cls.nominal_plant(), y)
    # direction of each constant that raises the first input's rest value (so "+" corner pushes one way)
    up = np.tile(cls.nominal, (len(top), 1))
    up[np.arange(len(top)), top] *= 1 + cls.perturbation_levels[top]
    _, u_up = cls.operating_point(PlantBatch(up, cls), np.full(len(top), y[0]))
    direction = np.where(np.asarray(u_up)[:, 0] >= np.asarray(u_nom)[0, 0], 1.0, -1.0)
    signs = (
        [direction, -direction]
        if corners == "opposite"
        else [np.array(s) for s in product((1.0, -1.0), repeat=len(top))]
    )
    rows = [cls.nominal.copy()]
    for s in signs:
        th = cls.nominal.copy()
        th[top] *= 1 + s * cls.perturbation_levels[top]
        rows.append(th)
    return PlantBatch(np.array(rows), cls)


@functools.lru_cache(maxsize=16)
def build_tree_solver(
    plant,
    horizon: int,
    n_scenarios: int,
    move_penalty: float = DEFAULT_MOVE_PENALTY,
    max_iter: int = 100,
    tol: float = 1e-6,
):
    """The scenario-tree NLP (robust horizon 1) and its IPOPT solver, cached per process.

    Parameters ``p = [x0 (n_x), theta_1..theta_S (n_c S), y_d (N), u_prev (n_u)]``; scaled variables
    ``w = [u_0 (n_u), per scenario: u_1..u_{N-1} (n_u (N-1)), x_1..x_N (n_x N)]``. Returns ``(solver, n_w)``.
    """
    import casadi as ca

    horizon = check_int("horizon", horizon, 1, MAX_SIZE["horizon"])
    nx, nu, nc, out = plant.n_states, plant.n_inputs, plant.n_constants, plant.output_index
    step = plant.casadi_step()
    per = nu * (horizon - 1) + nx * horizon
    n_w = nu + n_scenarios * per
    w = ca.SX.sym("w", n_w)
    p = ca.SX.sym("p", nx + nc * n_scenarios + horizon + nu)
    x0 = p[0:nx]
    y_d = p[nx + nc * n_scenarios : nx + nc * n_scenarios + horizon]
    u_prev = p[-nu:]
    u_scale, x_scale = _scales(plant)
    us, xs = ca.DM(u_scale), ca.DM(x_scale)
    e_scale = plant.controller.e_scale
    cost, g = 0, []
    for s in range(n_scenarios):
        theta = p[nx + nc * s : nx + nc * (s + 1)]
        base = nu + s * per
        x, u_last = x0, u_prev
        for j in range(horizon):
            u = (w[0:nu] if j == 0 else w[base + nu * (j - 1) : base + nu * j]) * us
            x_next = w[base + nu * (horizon - 1) + nx * j : base + nu * (horizon - 1) + nx * (j + 1)] * xs
            g.append((step(x, u, theta) - x_next) / xs)
            cost += ((y_d[j] - x_next[out]) / e_scale) ** 2 / (horizon * n_scenarios)
            cost += move_penalty * ca.sumsqr((u - u_last) / us) / n_scenarios
            x, u_last = x_next, u
    solver = ca.nlpsol(
        f"robust_nmpc_{plant.name}_N{horizon}_S{n_scenarios}",
        "ipopt",
        {"x": w, "p": p, "f": cost, "g": ca.vertcat(*g)},
        ipopt_options(max_iter, tol, warm_start=False),
    )
    return solver, n_w


class RobustNMPC(NMPC):
    """Multi-stage NMPC over the class's scenarios with an EKF on the nominal model (see the module docstring).

    Parameters
    ----------
    horizon : int
        Prediction horizon [samples].
    n_sensitive : int
        How many of the most sensitive constants span the scenarios (default 2).
    corners : {"opposite", "all"}
        Two opposite corners (3 scenarios with the nominal) or all ``2^n_sensitive`` corners.
    **kwargs
        Of :class:`~ctxctrl.controllers.nmpc.NMPC` (``plant``, ``move_penalty``, ``process_var``,
        ``measurement_var``, ``preview``, ``max_iter``, ``tol``, ``name``); the state is always the EKF's.
    """

    def __init__(
        self,
        horizon: int = 10,
        *,
        n_sensitive: int = 2,
        corners: str = "opposite",
        plant,
        name: str | None = None,
        **kwargs,
    ):
        cls = _plants.get(plant)  # the public API as NMPC's: a user's name or file resolved here
        kwargs.pop("state_estimate", None)
        super().__init__(
            horizon,
            cls.nominal_plant(),
            state_estimate="ekf",
            plant=cls,
            name=name or f"NMPC robust N={horizon}",
            **kwargs,
        )
        self.scenarios = scenarios(cls, n_sensitive, corners)
        self.tree, self.n_w = build_tree_solver(
            cls, self.horizon, len(self.scenarios), self.move_penalty, self.max_iter, self.tol
        )
        n, s = self.horizon, len(self.scenarios)
        nx = cls.n_states
        u_lo, u_hi = cls.input_low / self._u_scale, cls.input_high / self._u_scale
        block_lo = np.concatenate([np.tile(u_lo, n - 1), np.full(nx * n, -np.inf)])
        block_hi = np.concatenate([np.tile(u_hi, n - 1), np.full(nx * n, np.inf)])
        self._lbw = np.concatenate([u_lo] + [block_lo] * s)
        self._ubw = np.concatenate([u_hi] + [block_hi] * s)

    def _shift_tree(self, w: np.ndarray) -> np.ndarray:
        """The previous solution one sample on: the nominal scenario's u_1 becomes u_0, each scenario's inputs
        and states move up one, repeating the last."""
        nu, nx, n = self.plant.n_inputs, self.plant.n_states, self.horizon
        per = nu * (n - 1) + nx * n
        blocks = [w[nu + s * per : nu + (s + 1) * per] for s in range(len(self.scenarios))]
        u0 = blocks[0][:nu] if n > 1 else w[:nu]
        out = [u0]
        for b in blocks:
            u, x = b[: nu * (n - 1)], b[nu * (n - 1) :]
            if n > 1:
                u = np.concatenate([u[nu:], u[-nu:]])
            out.append(np.concatenate([u, x[nx:], x[-nx:]]))
        return np.concatenate(out)

    def _solve_one(self, i: int, x0: np.ndarray, y_d: np.ndarray, d: float = 0.0) -> np.ndarray:
        n, nu = self.horizon, self.plant.n_inputs
        if self.w[i] is None:
            block = np.concatenate([np.tile(self.u_last[i] / self._u_scale, n - 1), np.tile(x0 / self._x_scale, n)])
            w0 = np.concatenate([self.u_last[i] / self._u_scale] + [block] * len(self.scenarios))
        else:
            w0 = self._shift_tree(self.w[i])
        p = np.concatenate([x0, self.scenarios.theta.ravel(), y_d, self.u_last[i]])
        t0 = time.perf_counter()
        ok = False
        try:
            sol = self.tree(x0=w0, p=p, lbx=self._lbw, ubx=self._ubw, lbg=0, ubg=0)
            w_opt = np.asarray(sol["x"]).ravel()
            ok = bool(self.tree.stats().get("success", False)) and bool(np.all(np.isfinite(w_opt)))
        except RuntimeError:
            ok = False
        self.solve_time[i] += time.perf_counter() - t0
        if ok:
            self.w[i] = w_opt
            self.plan[i] = w_opt[:nu][None] * self._u_scale
            return self.plan[i][0].copy()
        self.infeasible[i] += 1
        return self.u_last[i].copy()  # hold the applied input


def _build(name, *, plant, noise=None, identified=None, contextual_path=None, **options):
    horizon = int(ROBUST_KIND.match(name)["horizon"])
    options = {k: v for k, v in options.items() if k not in ("state_estimate", "device")}
    return RobustNMPC(horizon, plant=plant, **{**filter_variances(noise, plant), **options})


ROBUST_KIND = register(
    ControllerKind(
        "nmpc-robust",
        "NMPC robust",
        r"nmpc-robust-(?P<horizon>-?\d+)",
        "nmpc-robust-<N>",
        _build,
        display=lambda p, ekf: f"NMPC robust N={int(p['horizon'])}",
        display_pattern=r"NMPC robust N=(?P<horizon>\d+)",
        color=lambda p: "#e7298a" if int(p["horizon"]) >= 10 else "#f4a6c9",
        defaults={EVERY_SECTION: ("nmpc-robust-10",)},
        pool=True,
        example=lambda horizon: f"nmpc-robust-{horizon}",
        order=25,
    )
)
