"""What one training iteration computes (paper Algorithm 1): the episodes drawn for a curriculum stage
(:func:`draw_episodes`, a pure function of the seed), the differentiable closed loop (:class:`ClosedLoopRollout`),
the loss (:func:`episode_loss`), the validation metric (:func:`m_rmse`) and the step size (:func:`learning_rate`).

The trainer that calls them is :mod:`ctxctrl.training.train`; the settings they read are
:class:`~ctxctrl.training.config.TrainConfig`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn as nn

from ..model.kv_cache import EAGER_KERNELS, compiled_kernels
from ..model.transformer import ContextualControllerModel
from ..sim.disturbances import random_feed_disturbances
from .. import plants as _plants
from ..sim.references import hold_numbers, random_step_references
from ..sim.simulate import constants_at, loop_step
from .config import RELATIVE_WEIGHT_CAP, TrainConfig

__all__ = [
    "ClosedLoopRollout",
    "Episodes",
    "draw_episodes",
    "episode_loss",
    "headroom_band",
    "later_steps_weights",
    "learning_rate",
    "m_rmse",
]


class ClosedLoopRollout(nn.Module):
    """Algorithm 1 as a module: closed loop of the controller and a batch of plants of its class, differentiable.

    ``forward(theta, r (B, N), x0 (B, n_x), u_init (B, n_u)) -> (y (B, N), u (B, N, n_u))``: closed-loop
    outputs and applied inputs. ``theta`` is ``(B, n_c)``, or ``(B, N, n_c)`` constants of each sample (a
    disturbed plant). Each sample is the deployed controller's step followed by
    :func:`~ctxctrl.sim.simulate.loop_step`, exactly as in :func:`~ctxctrl.sim.simulate.closed_loop`. A module so
    that ``DistributedDataParallel`` can wrap it.
    """

    def __init__(self, model: ContextualControllerModel, substeps: int = 1, compile: bool = False):
        super().__init__()
        self.model = model
        self.plant = model.config.plant_class
        self.substeps = substeps
        # compile: the same loop step and attention kernels, fused by inductor (falls back to eager)
        self.kernels = (compiled_kernels() if compile else None) or EAGER_KERNELS
        self.loop_step = loop_step if self.kernels is EAGER_KERNELS else torch.compile(loop_step, dynamic=False)

    def forward(self, theta, r, x0, u_init, w=None, v=None):
        """Optional noise: ``w (B, N, n_x)`` added to the state after each sample, ``v (B, N)`` to the measured y.

        The controller sees ``y + v``; the returned output is the true one (the loss measures the plant).
        """
        n = r.shape[1]
        slots = max(n, self.model.config.n_ctx)  # a slot per sample
        state = self.model.start(u_init, slots=slots, kernels=self.kernels)
        x, u_prev, ys, us = x0, u_init, [], []
        out, observe = self.plant.output_index, bool(self.model.config.observe)
        for k in range(n):
            y = x[:, out]
            ys.append(y)
            y_meas = y if v is None else y + v[:, k]
            u = self.model.step(r[:, k] - y_meas, u_prev, state, y_meas[:, None] if observe else None)
            u_prev, x, _ = self.loop_step(
                self.plant, x, u, constants_at(theta, k), None if w is None else w[:, k], self.substeps
            )
            us.append(u_prev)
        return torch.stack(ys, dim=1), torch.stack(us, dim=1)


@dataclass
class Episodes:
    """A batch of training or validation episodes as tensors."""

    theta: torch.Tensor  # (B, n_c), or (B, N, n_c) constants of each sample when disturbed
    r: torch.Tensor  # (B, N) output unit
    x0: torch.Tensor  # (B, n_x)
    u_init: torch.Tensor  # (B, n_u)
    y_d: torch.Tensor  # (B, N) output unit
    w: torch.Tensor | None = None  # (B, N, n_x) process noise, or None
    v: torch.Tensor | None = None  # (B, N) measurement noise, or None
    weight: torch.Tensor | None = None  # (B,) loss weight of each episode, or None (all alike)
    sample_weight: torch.Tensor | None = None  # (B, N) loss weight of each sample, or None (all alike)


def draw_episodes(config: TrainConfig, stage: int, n: int, seed_words, device="cpu") -> Episodes:
    """``n`` episodes of a curriculum stage, a pure function of ``(config.seed, seed_words)``.

    From ``config.noise_from_stage`` on, a ``noise_fraction`` share of the episodes gets process and
    measurement noise whose variances are drawn per episode, independently, uniform in
    ``[0, max_process_var]`` and ``[0, max_measurement_var]``, or (``max_noise_level``) as ``U[0, max_noise_level]``
    times the class's noise (the controller must read the noise level from its context); from
    ``config.disturbance_from_stage`` on, a ``disturbance_fraction`` share gets one unmeasured step in one of the
    class's disturbance constants of up to ``±disturbance_max_change``, and a ``regulation_fraction`` share holds
    one set-point (the first level of its reference) and takes one such step in its first third.
    """
    plant = config.plant_class
    length = config.episode_length_of(stage)
    ss = np.random.SeedSequence([config.seed, *seed_words])
    s_plant, s_ref, s_ic, s_noise, s_dist = (int(s.generate_state(1)[0]) for s in ss.spawn(5))
    plants = plant.nominal_plant(n) if stage == 1 else plant.sample_plants(n, config.perturbation, seed=s_plant)
    if stage <= 2:  # the one fixed reference of stages 1-2
        fixed = np.random.SeedSequence([config.seed, 99])
        r = np.repeat(random_step_references(1, length, seed=int(fixed.generate_state(1)[0]), plant=plant), n, 0)
    else:
        r = random_step_references(n, length, seed=s_ref, plant=plant)
    ic = plant.sample_initial_conditions(n, seed=s_ic) if stage == 4 else plant.initial_conditions(n)
    t = lambda a: torch.tensor(np.asarray(a), dtype=torch.float32, device=device)  # noqa: E731
    theta = plants.theta
    if stage >= config.disturbance_from_stage and config.disturbance_fraction > 0:
        theta = random_feed_disturbances(
            theta,
            length,
            np.random.default_rng(s_dist),
            config.disturbance_fraction,
            config.disturbance_max_change,
            plant=plant,
        )
    weight, held = None, np.zeros(n, dtype=bool)
    if stage >= config.disturbance_from_stage and config.regulation_fraction > 0:
        r, theta, held = _regulation_episodes(config, plant, r, theta, ss.spawn(1)[0])
        if config.regulation_weight != 1.0:
            weight = t(np.where(held, config.regulation_weight, 1.0))
    y_d = plant.reference_model.simulate(r, ic.x0[:, plant.output_index])  # of the final references
    sample_weight = later_steps_weights(config, r)  # (B, N) or None
    w = v = None
    noisy_stage = stage >= config.noise_from_stage and config.noise_fraction > 0
    if noisy_stage and (config.max_process_var > 0 or config.max_measurement_var > 0 or config.max_noise_level > 0):
        rng = np.random.default_rng(s_noise)
        noisy = rng.random(n) < config.noise_fraction
        if not config.regulation_noise:
            noisy &= ~held
        if config.max_noise_level > 0:  # one level per episode, the class's noise shape
            level = rng.uniform(0, config.max_noise_level, n) * noisy
            sd_w = np.sqrt(level[:, None] * plant.noise.process_sd(plant.n_states)[None] ** 2)  # (n, n_x)
            sd_v = np.sqrt(level * plant.noise.measurement_var)
        else:
            sd_w = np.sqrt(rng.uniform(0, config.max_process_var, n) * noisy)[:, None]  # (n, 1) per-episode level
            sd_v = np.sqrt(rng.uniform(0, config.max_measurement_var, n) * noisy)
        w = t(rng.standard_normal((n, length, plant.n_states)) * sd_w[:, None, :])
        v = t(rng.standard_normal((n, length)) * sd_v[:, None])
    return Episodes(
        t(theta),
        t(r),
        t(ic.x0),
        t(ic.u_prev),
        t(y_d),
        w,
        v,
        weight,
        None if sample_weight is None else t(sample_weight),
    )


def later_steps_weights(config: TrainConfig, r: np.ndarray) -> np.ndarray | None:
    """``(B, N)`` each sample's loss weight for the references ``r (B, N)``: ``later_steps_weight`` in an episode's
    2nd and later set-point holds, 1 in its first; None where ``later_steps_weight`` is 1 (every sample alike)."""
    if config.later_steps_weight == 1.0:
        return None
    return np.where(hold_numbers(r) > 1, config.later_steps_weight, 1.0)


def _regulation_episodes(config: TrainConfig, plant, r: np.ndarray, theta: np.ndarray, seed) -> tuple:
    """``(r, theta, held)`` with a ``regulation_fraction`` share of the episodes (``held (B,)``) holding their first
    set-point and taking one disturbance step at a sample in ``[10, length / 3]`` (their constants ``(B, N, n_c)``)."""
    rng = np.random.default_rng(seed)
    n, length = r.shape
    held = rng.random(n) < config.regulation_fraction
    r = r.copy()
    r[held] = r[held, :1]
    theta = np.asarray(theta, dtype=float)
    if theta.ndim == 2:
        theta = np.repeat(theta[:, None], length, axis=1)
    if held.any():
        theta[held] = random_feed_disturbances(
            theta[held, 0],
            length,
            rng,
            1.0,
            config.disturbance_max_change,
            last_sample=max(11, length // 3),
            plant=plant,
        )
    return r, theta, held


def episode_loss(config: TrainConfig, y: torch.Tensor, u: torch.Tensor, ep: Episodes) -> torch.Tensor:
    """Mean squared matching error in units of the class's ``e_scale`` (so that every weight below means the same on
    every class, and Adam's gradients are of order one whatever the output's unit; with ``relative_loss`` each
    episode's term weighed by the mean over its own, held constant, so that its gradient is the mean log error's;
    each sample weighed by ``ep.sample_weight`` when given: :func:`later_steps_weights`),
    plus ``abs_error_weight`` times the mean absolute one (both means over the episodes weighted by ``ep.weight`` when
    given), plus ``move_penalty`` times the mean squared input move (the first move taken from ``u_{-1}``), plus
    ``headroom_penalty`` times the mean squared excursion of the inputs outside the band that keeps ``headroom`` of
    their range free at both ends; moves and excursions in units of ``u_scale``."""

    def mean(x):  # (B, N) -> (), each episode weighted by ep.weight
        return torch.mean(x) if ep.weight is None else torch.sum(x.mean(dim=1) * ep.weight) / torch.sum(ep.weight)

    error = (ep.y_d - y) / config.model.e_scale  # (B, N) in units of e_scale: one weight means one thing per class
    squared, absolute = error**2, torch.abs(error)  # (B, N)
    if ep.sample_weight is not None:  # later_steps_weight: the 2nd and later holds weigh more
        squared, absolute = squared * ep.sample_weight, absolute * ep.sample_weight
    loss = mean(squared)
    if config.relative_loss:  # the same value; each episode's gradient scaled by the mean over its own error
        relative = (loss / squared.mean(dim=1).clamp_min(1e-12)).detach().clamp(max=RELATIVE_WEIGHT_CAP)  # (B,)
        loss = mean(squared * relative[:, None])
    if config.abs_error_weight > 0:
        loss = loss + config.abs_error_weight * mean(absolute)
    scale = torch.as_tensor(config.model.u_scale, dtype=u.dtype, device=u.device)
    if config.move_penalty > 0:
        moves = torch.diff(torch.cat((ep.u_init[:, None], u), dim=1), dim=1) / scale
        loss = loss + config.move_penalty * torch.mean(moves**2)
    if config.headroom_penalty > 0:
        low, high = (
            torch.as_tensor(b, dtype=u.dtype, device=u.device)
            for b in headroom_band(config.headroom, config.plant_class)
        )
        excursion = (torch.relu(u - high) + torch.relu(low - u)) / scale
        loss = loss + config.headroom_penalty * torch.mean(excursion**2)
    return loss


def headroom_band(headroom: float, plant) -> tuple[np.ndarray, np.ndarray]:
    """The inputs' band ``(low, high)`` of the PlantClass ``plant`` that keeps a ``headroom`` share of their range
    free at both ends (0.25: the middle half)."""
    plant = _plants.require(plant, "headroom_band")
    span = plant.input_high - plant.input_low
    return plant.input_low + headroom * span, plant.input_high - headroom * span


def learning_rate(config: TrainConfig, stage_iter: int) -> float:
    """Linear warm-up, then cosine annealing with warm restarts (SGDR), restarted at every stage."""
    if stage_iter < config.warmup_iters:
        return config.lr * (stage_iter + 1) / config.warmup_iters
    t, period = stage_iter - config.warmup_iters, config.restart_iters
    while t >= period:
        t -= period
        period *= config.restart_mult
    floor = config.lr * config.min_lr_ratio
    return floor + 0.5 * (config.lr - floor) * (1 + math.cos(math.pi * t / period))


def m_rmse(y: torch.Tensor, y_d: torch.Tensor) -> torch.Tensor:
    """(B,) matching RMSE (output unit)."""
    return torch.sqrt(torch.mean((y_d - y) ** 2, dim=1))
