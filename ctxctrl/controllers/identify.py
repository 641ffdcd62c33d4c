"""Grey-box identification of a plant class's constants from open-loop data (paper footnotes 2-3).

Recipe (the paper's, as defaults): excite each plant from the class's initial condition with every input as
random steps uniform in the class's excitation range (:attr:`~ctxctrl.plants.PlantClass.excitation`), each held
a whole number of samples uniform in [1, 10], for 1000 samples; then fit the constants
``theta = nominal * (1 + delta)`` by at most 100 gradient steps on the output mean squared error (output-error
simulation of the whole record from the known initial state), starting from the nominal values, and stop a
plant as soon as its MSE is below 1e-4 (output unit²). The optimiser is Adam on ``delta`` with a
cosine-annealed step size (one SGDR cycle; the paper cites SGDR); each constant's step is scaled by its
perturbation level relative to the widest (the class's prior: a constant known to 0.2 % moves a tenth as far
as one known to 2 %; all equal for `plants.DEFAULT`).

Choices (see docs/baselines.md):

- **Noise**: by default the data carry the class's test noise (:attr:`~ctxctrl.plants.PlantClass.noise`,
  process and measurement), because the identified NMPC is tested on noisy plants (for the paper's class
  the paper's fresh-data RMSE of 0.7479 matches what open-loop process noise alone produces). With that noise the
  MSE can never reach 1e-4, so all 100 steps run. ``noise=Noise()`` gives noise-free data.
- **Gradients**: the same equations (:mod:`ctxctrl.plants`) through CasADi's reverse-mode AD by default
  (``backend="casadi"``), or through the differentiable torch simulator batched over all plants
  (``backend="torch"``, slower: 1000 sequential samples of tiny tensor ops are dominated by per-op overhead).
  Both give the same gradient; the optimiser loop is shared.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from .. import plants as _plants
from ..plants import Noise, PlantBatch
from ..sim.simulate import open_loop
from ..sim.style import PREDICTED_COLOR, REFERENCE_COLOR, translucent
from ..core.validation import check_int, check_number

__all__ = ["IdentificationResult", "excitation_inputs", "identify", "BACKENDS", "PUBLISHED_FRESH_RMSE"]

BACKENDS = ("casadi", "torch")  #: how the gradient of the output MSE is computed
PUBLISHED_FRESH_RMSE = "identification fresh RMSE"  #: key of a class's published figure this is compared with


def excitation_inputs(
    n_plants: int, n_samples: int = 1000, seed: int | None = None, input_range=None, hold_range=(1, 10), *, plant
) -> np.ndarray:
    """Random-step excitation ``(n_plants, n_samples, n_u)`` of the PlantClass ``plant`` (required; paper
    footnote 3).

    Each input of each plant independently holds a level uniform in its range (``input_range``: one
    ``(low, high)`` for every input or one per input; default the class's excitation ranges) for a whole
    number of samples uniform in ``hold_range``, then draws the next.
    """
    plant = _plants.require(plant, "excitation_inputs")
    check_int("n_plants", n_plants, 1)
    check_int("n_samples", n_samples, 1)
    ranges = np.array(plant.excitation if input_range is None else input_range, dtype=float).reshape(-1, 2)
    ranges = np.broadcast_to(ranges, (plant.n_inputs, 2))
    for j, (lo, hi) in enumerate(ranges):
        s = plant.inputs[j]
        if not (s.low <= lo <= hi <= s.high):
            raise ValueError(
                f"input_range of {s.name} must be (low, high) inside [{s.low:g}, {s.high:g}] {s.unit} "
                f"with low <= high; got {(lo, hi)}"
            )
    hlo, hhi = hold_range
    if not (1 <= hlo <= hhi) or int(hlo) != hlo or int(hhi) != hhi:
        raise ValueError(f"hold_range must be whole samples (low, high) with 1 <= low <= high; got {hold_range}")
    rng = np.random.default_rng(seed)
    u = np.empty((n_plants, n_samples, plant.n_inputs))
    for b in range(n_plants):
        for j in range(plant.n_inputs):
            lo, hi = ranges[j]
            k = 0
            while k < n_samples:
                hold = int(rng.integers(int(hlo), int(hhi) + 1))
                u[b, k : k + hold, j] = rng.uniform(lo, hi)
                k += hold
    return u


@functools.lru_cache(maxsize=4)
def _casadi_loss_grad(plant, n_samples: int):
    """CasADi ``(x0, U (n_u, N), theta, y (N)) -> (mse, d mse / d theta)`` of the output-error simulation."""
    import casadi as ca

    step = plant.casadi_step()
    out = plant.output_index
    x0, u = ca.SX.sym("x0", plant.n_states), ca.SX.sym("U", plant.n_inputs, n_samples)
    theta, y = ca.SX.sym("theta", plant.n_constants), ca.SX.sym("y", n_samples)
    sim = step.mapaccum("simulate", n_samples - 1)
    xs = sim(x0, u[:, : n_samples - 1], ca.repmat(theta, 1, n_samples - 1))  # x_1 .. x_{N-1}
    y_hat = ca.horzcat(x0[out], xs[out, :]).T
    mse = ca.sumsqr(y - y_hat) / n_samples
    return ca.Function("output_mse", [x0, u, theta, y], [mse, ca.gradient(mse, theta)]).expand()


def _simulate_torch(plant, x0, u, theta):
    """(B, N) output of an output-error simulation (differentiable)."""
    import torch

    out = plant.output_index
    x, ys = x0, [x0[:, out]]
    for k in range(u.shape[1] - 1):
        x = plant.torch_step(x, u[:, k], theta)
        ys.append(x[:, out])
    return torch.stack(ys, dim=1)


def _loss_grad(plant, backend: str, x0: np.ndarray, u: np.ndarray, y: np.ndarray, theta: np.ndarray):
    """Per-plant output MSE ``(B,)`` and its gradient w.r.t. the constants ``(B, n_c)``."""
    if backend == "casadi":
        f = _casadi_loss_grad(plant, u.shape[1])
        loss, grad = np.empty(len(theta)), np.empty_like(theta)
        for b in range(len(theta)):
            mse, g = f(x0[b], u[b].T, theta[b], y[b])
            loss[b], grad[b] = float(mse), np.asarray(g).ravel()
        return loss, grad
    import torch

    th = torch.tensor(theta, requires_grad=True)
    y_hat = _simulate_torch(plant, torch.as_tensor(x0), torch.as_tensor(u), th)
    loss = ((torch.as_tensor(y) - y_hat) ** 2).mean(dim=1)
    loss.sum().backward()
    return loss.detach().numpy(), th.grad.numpy()


def _predict(identified: PlantBatch, u: np.ndarray, initial) -> np.ndarray:
    return open_loop(identified, u, initial=initial).y


@dataclass(frozen=True)
class IdentificationResult:
    """Constants identified for a batch of plants, with the fit history and fresh-data errors."""

    true: PlantBatch  #: the plants experimented on (their true constants)
    identified: PlantBatch  #: the identified constants, one row per plant
    loss_history: np.ndarray  #: (steps + 1, B) training output MSE (output unit²) before each step (NaN once stopped)
    steps: np.ndarray  #: (B,) gradient steps taken per plant
    train_mse: np.ndarray  #: (B,) final training output MSE (output unit²)
    fresh_rmse: np.ndarray  #: (B,) output RMSE on fresh data, measured as the data were (noise incl.)
    fresh_rmse_noise_free: np.ndarray  #: (B,) RMSE of the identified vs the true noise-free output
    nominal_fresh_rmse: np.ndarray  #: (B,) the same noise-free RMSE of the nominal model (no fit)
    fresh_time_s: np.ndarray = field(repr=False)  #: (N,) time [s] of the fresh record
    fresh_y: np.ndarray = field(repr=False)  #: (B, N) measured fresh output
    fresh_y_hat: np.ndarray = field(repr=False)  #: (B, N) predicted fresh output
    settings: dict = field(default_factory=dict)  #: the recipe that produced it

    @property
    def parameter_error(self) -> np.ndarray:
        """(B, n_c) relative error of each identified constant, ``identified / true - 1``."""
        return self.identified.theta / self.true.theta - 1.0

    @property
    def pooled_fresh_rmse(self) -> float:
        """Output RMSE on the fresh data pooled over all plants (the paper's 0.7479 % statistic)."""
        return float(np.sqrt(np.mean(self.fresh_rmse**2)))

    def to_frame(self):
        """One row per plant: steps, training MSE, fresh RMSEs, largest and mean |parameter error| [%]."""
        import pandas as pd

        err = np.abs(self.parameter_error) * 100
        u = self.true.plant.output.unit
        return pd.DataFrame(
            {
                "plant": np.arange(len(self.steps)),
                "gradient steps": self.steps,
                f"train MSE [{u}²]": self.train_mse,
                f"fresh RMSE [{u}]": self.fresh_rmse,
                f"fresh RMSE noise-free [{u}]": self.fresh_rmse_noise_free,
                f"nominal model fresh RMSE noise-free [{u}]": self.nominal_fresh_rmse,
                "max |parameter error| [%]": err.max(axis=1),
                "mean |parameter error| [%]": err.mean(axis=1),
            }
        )

    def parameter_frame(self):
        """One row per constant: true perturbation and error after identification, mean over plants [%]."""
        import pandas as pd

        return pd.DataFrame(
            {
                "constant": self.true.plant.constant_names,
                "unit": [c.unit for c in self.true.plant.constants],
                "mean |true deviation from nominal| [%]": np.abs(self.true.relative_deviation()).mean(0) * 100,
                "mean |identification error| [%]": np.abs(self.parameter_error).mean(0) * 100,
            }
        )

    def summary(self) -> dict:
        """Scalars for a report: pooled fresh RMSE (noisy and noise-free), steps, parameter errors."""
        u = self.true.plant.output.unit
        out = {
            "plants": int(len(self.steps)),
            f"fresh RMSE pooled [{u}]": self.pooled_fresh_rmse,
        }
        if PUBLISHED_FRESH_RMSE in self.true.plant.published:
            out[f"paper fresh RMSE [{u}]"] = self.true.plant.published[PUBLISHED_FRESH_RMSE]
        return {
            **out,
            f"fresh RMSE noise-free pooled [{u}]": float(np.sqrt(np.mean(self.fresh_rmse_noise_free**2))),
            f"nominal model fresh RMSE noise-free pooled [{u}]": float(np.sqrt(np.mean(self.nominal_fresh_rmse**2))),
            "mean gradient steps": float(np.mean(self.steps)),
            "mean |parameter error| [%]": float(np.mean(np.abs(self.parameter_error)) * 100),
            "mean |true deviation| [%]": float(np.mean(np.abs(self.true.relative_deviation())) * 100),
        }

    def figure(self):
        """Plotly figure like the paper's identification figure: fresh observed vs predicted output,
        mean (lines) and ± one standard deviation (bands) over the plants."""
        import plotly.graph_objects as go

        fig = go.Figure()
        t = self.fresh_time_s
        for label, data, color in (
            ("observed y", self.fresh_y, REFERENCE_COLOR),
            ("predicted ŷ", self.fresh_y_hat, PREDICTED_COLOR),  # no controller's colour: ŷ is a model's, not a loop's
        ):
            mean, std = data.mean(0), data.std(0)
            fig.add_scatter(
                x=np.concatenate([t, t[::-1]]),
                y=np.concatenate([mean + std, (mean - std)[::-1]]),
                fill="toself",
                fillcolor=translucent(color, 0.15),
                line=dict(width=0),
                name=f"{label} ± std",
                hoverinfo="skip",
            )
            fig.add_scatter(x=t, y=mean, name=f"{label} mean", line=dict(color=color))
        cls = self.true.plant
        paper = cls.published.get(PUBLISHED_FRESH_RMSE)
        fig.update_layout(
            title=f"identification, fresh data: pooled RMSE {self.pooled_fresh_rmse:.4g} "
            f"{cls.output.unit}" + ("" if paper is None else f" (paper {paper})"),
            xaxis_title="time [s]",
            yaxis_title=cls.output.column,
        )
        return fig


def _fit(cls, backend: str, x0, u, y, max_steps: int, tolerance: float, learning_rate: float, progress):
    """``(delta, loss history, steps, final MSE)``: Adam on each plant's relative deviations from the nominal.

    A plant stops once its output MSE is below ``tolerance`` (or is not finite); the history has one row per
    step taken, NaN for a plant that had stopped.
    """
    nominal = cls.nominal
    n = len(x0)
    # each constant moves in proportion to its prior range (all equal: plain Adam on delta)
    reach = (
        cls.perturbation_levels / cls.perturbation_levels.max()
        if cls.perturbation_levels.max() > 0
        else np.ones(cls.n_constants)
    )
    delta = np.zeros((n, cls.n_constants))
    m, v = np.zeros_like(delta), np.zeros_like(delta)
    beta1, beta2, eps = 0.9, 0.999, 1e-8
    active = np.ones(n, dtype=bool)
    steps = np.zeros(n, dtype=int)
    history = np.full((max_steps + 1, n), np.nan)
    loss = np.full(n, np.nan)
    for it in range(max_steps + 1):
        idx = np.nonzero(active)[0]
        if len(idx) == 0:
            break
        lo, g = _loss_grad(cls, backend, x0[idx], u[idx], y[idx], nominal * (1 + delta[idx]))
        loss[idx] = lo
        history[it, idx] = lo
        done = ~np.isfinite(lo) | (lo < tolerance)
        active[idx[done]] = False
        if it == max_steps:
            break
        keep = idx[~done]
        if len(keep) == 0:
            break
        grad = g[~done] * nominal  # d mse / d delta
        lr = learning_rate * 0.5 * (1 + np.cos(np.pi * it / max_steps))
        t = it + 1
        m[keep] = beta1 * m[keep] + (1 - beta1) * grad
        v[keep] = beta2 * v[keep] + (1 - beta2) * grad**2
        m_hat, v_hat = m[keep] / (1 - beta1**t), v[keep] / (1 - beta2**t)
        delta[keep] -= lr * reach * m_hat / (np.sqrt(v_hat) + eps)
        delta[keep] = np.maximum(delta[keep], -0.5)  # constants keep their sign (PlantBatch requires it)
        steps[keep] += 1
        if progress is not None:
            progress(it + 1, max_steps)
    return delta, history[: it + 1], steps, loss


def _score_fresh(plants, identified, initial, noise, seeds, n_samples: int, input_range, hold_range) -> dict:
    """The fresh-record fields of :class:`IdentificationResult`: a new excitation, scored noisy and noise-free."""
    cls = plants.plant
    n = len(plants)
    u_fresh = excitation_inputs(n, n_samples, seeds[0], input_range, hold_range, plant=cls)
    fresh = open_loop(plants, u_fresh, initial=initial, noise=noise, seed=int(seeds[1]))
    y_true = open_loop(plants, u_fresh, initial=initial).y
    y_hat = _predict(identified, u_fresh, initial)
    y_nominal = _predict(cls.nominal_plant(n), u_fresh, initial)
    rms = lambda a, b: np.sqrt(np.mean((a - b) ** 2, axis=1))  # noqa: E731
    return dict(
        fresh_rmse=rms(fresh.y, y_hat),
        fresh_rmse_noise_free=rms(y_true, y_hat),
        nominal_fresh_rmse=rms(y_true, y_nominal),
        fresh_time_s=fresh.time_s,
        fresh_y=fresh.y,
        fresh_y_hat=y_hat,
    )


def identify(
    plants: PlantBatch,
    *,
    seed: int | None = 0,
    n_samples: int = 1000,
    max_steps: int = 100,
    tolerance: float = 1e-4,
    learning_rate: float = 0.02,
    noise: Noise | None = None,
    input_range=None,
    hold_range=(1, 10),
    backend: str = "casadi",
    progress: Callable[[int, int], None] | None = None,
) -> IdentificationResult:
    """Identify the constants of each plant from its own open-loop experiment.

    Long because the numpydoc docstring documents eleven parameters; the fit (:func:`_fit`) and the fresh record's
    scores (:func:`_score_fresh`) are helpers.

    Parameters
    ----------
    plants : PlantBatch
        The plants to experiment on (their constants are used only to generate the data and to score);
        their class gives the model fitted.
    seed : int, optional
        Seeds the excitation, the noise and the fresh test record (``seed + 1``).
    n_samples : int
        Length of the identification record [samples], >= 2 (paper 1000).
    max_steps : int
        Largest number of gradient steps, >= 0 (paper 100).
    tolerance : float
        Stop a plant once its output MSE is below this (output unit²; paper 1e-4).
    learning_rate : float
        Initial Adam step size on the relative deviations ``delta`` (0.02 = 2 % per step) of the constants with
        the widest perturbation (the others in proportion), > 0; cosine-annealed to 0 over ``max_steps``.
    noise : Noise, optional
        Noise of the identification and fresh records; default the class's test noise (None).
    input_range, hold_range : tuple
        Excitation levels (default the class's) and hold times [samples].
    backend : {"casadi", "torch"}
        How the gradient is computed (same equations, same result; CasADi is much faster here).
    progress : callable, optional
        Called as ``progress(step, max_steps)`` after each gradient step.

    Returns
    -------
    IdentificationResult
    """
    if not isinstance(plants, PlantBatch):
        raise TypeError(f"plants must be a PlantBatch; got {type(plants).__name__}")
    check_int("n_samples", n_samples, 2)
    check_int("max_steps", max_steps, 0)
    check_number("tolerance (an MSE) [%²]", tolerance, 0)
    check_number("learning_rate", learning_rate, 0, low_open=True)
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}; got {backend!r}")
    cls = plants.plant
    noise = cls.noise if noise is None else noise
    nominal = cls.nominal
    n = len(plants)
    initial = cls.initial_conditions(n)
    seeds = np.random.SeedSequence(seed).generate_state(4)
    u = excitation_inputs(n, n_samples, seeds[0], input_range, hold_range, plant=cls)
    y = open_loop(plants, u, initial=initial, noise=noise, seed=int(seeds[1])).y
    x0 = initial.x0

    delta, history, steps, loss = _fit(cls, backend, x0, u, y, max_steps, tolerance, learning_rate, progress)
    identified = PlantBatch(nominal * (1 + delta), cls)

    scores = _score_fresh(plants, identified, initial, noise, seeds[2:], n_samples, input_range, hold_range)
    return IdentificationResult(
        true=plants,
        identified=identified,
        loss_history=history,
        steps=steps,
        train_mse=loss,
        **scores,
        settings=dict(
            seed=seed,
            n_samples=n_samples,
            max_steps=max_steps,
            tolerance=tolerance,
            learning_rate=learning_rate,
            process_var=noise.process_var,
            measurement_var=noise.measurement_var,
            input_range=[
                list(r)
                for r in (
                    cls.excitation
                    if input_range is None
                    else np.array(input_range, dtype=float).reshape(-1, 2).tolist()
                )
            ],
            hold_range=list(hold_range),
            backend=backend,
        ),
    )
