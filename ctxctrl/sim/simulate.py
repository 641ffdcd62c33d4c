"""Closed-loop and open-loop runners: any controller, any batch of plants of any class, returning a Trajectory."""

from __future__ import annotations

import time

import numpy as np
import torch

from .disturbances import constants_over_time
from ..plants import InitialConditions, Noise, PlantBatch
from .trajectory import Trajectory
from ..core.validation import MAX_SIZE, check_int, check_seed

__all__ = ["Noise", "closed_loop", "open_loop", "loop_step", "constants_at", "PlantStepper"]


def loop_step(
    plant, x: torch.Tensor, u: torch.Tensor, theta: torch.Tensor, w: torch.Tensor | None = None, substeps: int = 1
):
    """One sample of the closed loop of a plant class, shared by the runner and the training rollout.

    The commanded input ``u (B, n_u)`` is saturated (:meth:`~ctxctrl.plants.PlantClass.saturate`), each plant
    ``theta (B, n_c)`` advances one sample from ``x (B, n_x)`` under the *applied* input, process noise
    ``w (B, n_x)`` (optional) is added, and an episode whose next state leaves the physical range (or is not
    finite) keeps its state: it is frozen there. Differentiable (the training rollout back-propagates
    through it). Returns ``(u_applied (B, n_u), x_next (B, n_x), ok (B,))``; the applied input is what the
    controller is told next sample.
    """
    u = plant.saturate(u)
    x_next = plant.torch_step(x, u, theta, substeps)
    if w is not None:
        x_next = x_next + w
    ok = plant.physical_ok(x_next)
    return u, torch.where(ok[:, None], x_next, x), ok


def constants_at(theta: torch.Tensor, k: int) -> torch.Tensor:
    """The plants' constants ``(B, n_c)`` during sample ``k``: ``theta (B, n_c)`` held, or row ``k`` of the
    constants over time ``(B, N, n_c)`` of a disturbed episode
    (:func:`~ctxctrl.sim.disturbances.constants_over_time`)."""
    return theta if theta.dim() == 2 else theta[:, k]


def _prepare(plants: PlantBatch, n_batch: int, initial: InitialConditions | None):
    if not isinstance(plants, PlantBatch):
        raise TypeError(f"plants must be a PlantBatch (see sample_plants); got {type(plants).__name__}")
    if len(plants) not in (1, n_batch):
        raise ValueError(f"{len(plants)} plants cannot serve {n_batch} episodes: give 1 or {n_batch}")
    if len(plants) == 1 and n_batch > 1:
        plants = PlantBatch(np.repeat(plants.theta, n_batch, 0), plants.plant)
    initial = plants.plant.initial_conditions(n_batch) if initial is None else initial
    if not isinstance(initial, InitialConditions):
        raise TypeError(f"initial must be InitialConditions; got {type(initial).__name__}")
    if initial.plant is not plants.plant:
        raise ValueError(
            f"initial conditions of the {initial.plant.name} cannot start plants of the {plants.plant.name}"
        )
    return plants, initial.broadcast(n_batch)


class PlantStepper:
    """Steps a batch of plants (float64, no grad) with noise and stops episodes that leave their range: the
    plant side of :func:`closed_loop` and :func:`open_loop`, public so that a loop driven from outside (the
    gym environment) steps the same way.

    ``disturbances``: None (constants held), or anything :func:`~ctxctrl.sim.disturbances.constants_over_time`
    takes; the class is ``plants.plant``.
    """

    def __init__(
        self,
        plants: PlantBatch,
        initial: InitialConditions,
        noise: Noise,
        seed,
        substeps: int,
        length: int,
        disturbances=None,
    ):
        self.plant = plants.plant
        # (B, n_c), or (B, N, n_c) only when disturbed (a long undisturbed run stays small)
        self.theta = (
            plants.torch()
            if disturbances is None
            else torch.as_tensor(constants_over_time(plants.theta, length, disturbances, self.plant))
        )
        self.x = torch.as_tensor(initial.x0, dtype=torch.float64).clone()
        self.noise = noise or Noise()
        self.process_sd = torch.as_tensor(self.noise.process_sd(self.plant.n_states))
        if seed is not None and not isinstance(seed, np.random.SeedSequence):
            seed = check_seed("seed (of the noise)", seed)  # numpy's words named no setting
        self.gen = torch.Generator().manual_seed(int(np.random.SeedSequence(seed).generate_state(1)[0]))
        self.substeps = substeps
        self.diverged_at = np.full(len(plants), -1)

    def output(self) -> np.ndarray:
        """(B,) the true output."""
        return self.x[:, self.plant.output_index].numpy().copy()

    def measure(self) -> np.ndarray:
        y = self.x[:, self.plant.output_index].clone()
        if self.noise.measurement_var > 0:
            y += self.noise.measurement_var**0.5 * torch.randn(y.shape, generator=self.gen, dtype=y.dtype)
        return y.numpy()

    def advance(self, u: np.ndarray, k: int) -> np.ndarray:
        """Apply the commanded ``u (B, n_u)`` during sample ``k``; returns the applied (saturated) input."""
        w = None
        if bool((self.process_sd > 0).any()):
            w = self.process_sd * torch.randn(self.x.shape, generator=self.gen, dtype=self.x.dtype)
        live = torch.as_tensor(self.diverged_at < 0)
        applied, x_next, ok = loop_step(
            self.plant, self.x, torch.as_tensor(u), constants_at(self.theta, k), w, self.substeps
        )
        newly = (~ok & live).numpy()
        self.diverged_at[newly] = k + 1
        self.x = torch.where(live[:, None], x_next, self.x)  # a stopped episode stays frozen, the rest go on
        return applied.numpy()


def _mask_diverged(diverged_at, *arrays):
    for b, k in enumerate(diverged_at):
        if k >= 0:
            for a in arrays:
                a[b, k:] = np.nan


def closed_loop(
    controller,
    plants: PlantBatch,
    reference,
    initial: InitialConditions | None = None,
    noise: Noise | None = None,
    seed: int | None = None,
    reference_model=None,
    substeps: int = 1,
    name: str | None = None,
    disturbances=None,
) -> Trajectory:
    """Run ``controller`` in closed loop on a batch of plants of one class.

    Every sample the controller gets ``r_k``, the measured ``y_k`` and the input the plant actually
    received at ``k - 1`` (``u_prev``, after saturation); the loop's step is :func:`loop_step`.

    Long because the numpydoc docstring (with Raises and an example) is half of it and the per-sample loop, the one
    place the closed loop is written, reads best whole.

    Parameters
    ----------
    controller : Controller
        Anything with ``reset(batch_size, u_prev=..., plants=...)`` and ``step(r, y, x=...) -> (B, n_u)``.
    plants : PlantBatch
        ``B`` plants, or one plant shared by every episode; their class (``plants.plant``) sets the signals,
        the input range, the sample time and the default reference model.
    reference : array_like
        ``(N,)`` reference shared by every episode, or ``(B, N)``, in the output's unit.
    initial : InitialConditions, optional
        Initial states and ``u_{-1}``; default the class's (:func:`~ctxctrl.plants.initial_conditions`).
    noise : Noise, optional
        Process and measurement noise; default none.
    seed : int, optional
        Seed of the noise.
    reference_model : ReferenceModel, optional
        M; default the class's.
    substeps : int
        RK4 sub-steps per sample of the plant, in ``[1, MAX_SIZE["substeps"]]``.
    name : str, optional
        Name of the trajectory; default the controller's ``name`` (else its type's name).
    disturbances : DisturbanceSchedule, list of them, or array, optional
        Changes of the plants' constants during the episode (rows of time, constant, change; or one
        schedule per episode), or the constants of every sample ``(B, N, n_c)``
        (:func:`~ctxctrl.sim.disturbances.constants_over_time`); the controller is never told.

    Returns
    -------
    Trajectory
        With ``r``, ``y_d`` (M started at rest at ``y_0``), inputs after saturation to the class's input
        range, which samples were saturated, the controller's time per sample [s], and the constants over
        time when disturbed.

    Raises
    ------
    TypeError
        If ``plants`` is not a :class:`~ctxctrl.plants.PlantBatch`.
    ValueError
        For a reference outside the output's range or with a row count other than 1 or ``B``, initial
        conditions of another batch size, ``substeps`` out of range, or a controller step of a shape other than
        ``(B, n_u)``.

    Examples
    --------
    >>> from ctxctrl import PID, nominal_plant
    >>> t = closed_loop(PID(plant="cstr"), nominal_plant(2, plant="cstr"), [0.85] * 10)
    >>> t.u.shape, float(t.time_s[-1])  # 2 episodes, 10 samples, one input; Ts = 15 s
    ((2, 10, 1), 135.0)
    """
    if not isinstance(plants, PlantBatch):
        raise TypeError(f"plants must be a PlantBatch (see sample_plants); got {type(plants).__name__}")
    cls = plants.plant
    ref = cls.check_reference(reference)
    n_batch = max(ref.shape[0], len(plants))
    if ref.shape[0] not in (1, n_batch):
        raise ValueError(f"reference has {ref.shape[0]} rows but there are {n_batch} episodes: give 1 or {n_batch}")
    ref = np.broadcast_to(ref, (n_batch, ref.shape[1]))
    plants, initial = _prepare(plants, n_batch, initial)
    check_int("substeps", substeps, 1, MAX_SIZE["substeps"])
    n, nx, nu = ref.shape[1], cls.n_states, cls.n_inputs
    plant = PlantStepper(plants, initial, noise, seed, substeps, n, disturbances)
    xs, ys = np.empty((n_batch, n, nx)), np.empty((n_batch, n))
    us, sat = np.empty((n_batch, n, nu)), np.zeros((n_batch, n, nu), bool)
    times = np.empty(n)
    controller.reset(n_batch, u_prev=initial.u_prev, plants=plants)
    u_last = initial.u_prev.copy()
    y_last = plant.output()
    for k in range(n):
        xs[:, k] = plant.x.numpy()
        y = plant.measure()
        live = plant.diverged_at < 0
        y = np.where(live, y, y_last)  # stopped episodes keep feeding their last finite output
        ys[:, k] = y
        t0 = time.perf_counter()
        u = np.asarray(controller.step(ref[:, k], y, u_prev=u_last, x=plant.x.numpy().copy()), dtype=float)
        times[k] = time.perf_counter() - t0
        if u.shape != (n_batch, nu):
            raise ValueError(
                f"controller {getattr(controller, 'name', controller)!r} returned shape {u.shape}; "
                f"expected ({n_batch}, {nu}) for the {cls.name}'s inputs {', '.join(cls.input_names)}"
            )
        bad = ~np.all(np.isfinite(u), axis=1)
        if np.any(bad & live):
            plant.diverged_at[bad & live] = k
        u = np.where(bad[:, None], u_last, u)
        applied = plant.advance(u, k)
        sat[:, k] = applied != u
        us[:, k] = applied
        u_last, y_last = applied, y
    _mask_diverged(plant.diverged_at, xs, ys, us)
    y_d = (reference_model or cls.reference_model).simulate(ref, initial.x0[:, cls.output_index])
    info = dict(getattr(controller, "episode_info", lambda: {})())
    constants = None if disturbances is None else plant.theta.numpy()
    return Trajectory(
        name=name or getattr(controller, "name", type(controller).__name__),
        time_s=np.arange(n) * cls.ts,
        x=xs,
        y=ys,
        u=us,
        saturated=sat,
        r=np.array(ref),
        y_d=y_d,
        diverged_at=plant.diverged_at.copy(),
        step_time_s=times,
        episode_info=info,
        constants=constants,
        plant=cls,
    )


def open_loop(
    plants: PlantBatch,
    inputs,
    initial: InitialConditions | None = None,
    noise: Noise | None = None,
    seed: int | None = None,
    substeps: int = 1,
    name: str = "open loop",
) -> Trajectory:
    """Apply given input sequences to a batch of plants of one class.

    Long because the numpydoc docstring is half of it; the body is one straight-line simulation.

    Parameters
    ----------
    plants : PlantBatch
        ``B`` plants, or one plant shared by every sequence.
    inputs : array_like
        ``(N, n_u)`` inputs shared by every plant, or ``(B, N, n_u)``, in the inputs' units and range.
    initial : InitialConditions, optional
        Initial states (and ``u_{-1}``); default the class's (:func:`~ctxctrl.plants.initial_conditions`).
    noise : Noise, optional
        Process and measurement noise; default none.
    seed : int, optional
        Seed of the noise.
    substeps : int
        RK4 sub-steps per sample of the plant.
    name : str
        Name of the trajectory.

    Returns
    -------
    Trajectory
        The states, measured output and inputs; no reference, nothing saturated.

    Raises
    ------
    TypeError
        If ``plants`` is not a :class:`~ctxctrl.plants.PlantBatch`.
    ValueError
        For inputs of a wrong shape, not finite or outside their range (the message names the ranges), or
        with a row count other than 1 or ``B``.

    Examples
    --------
    >>> from ctxctrl import initial_conditions, nominal_plant
    >>> cstr = nominal_plant(plant="cstr")
    >>> t = open_loop(cstr, initial_conditions(plant="cstr").u_prev.repeat(5, 0))  # held at rest
    >>> bool(abs(t.y - t.y[0, 0]).max() < 1e-9)
    True
    """
    if not isinstance(plants, PlantBatch):
        raise TypeError(f"plants must be a PlantBatch (see sample_plants); got {type(plants).__name__}")
    cls = plants.plant
    u = np.asarray(inputs, dtype=float)
    if u.ndim == 2:
        u = u[None]
    if u.ndim != 3 or u.shape[2] != cls.n_inputs or u.shape[1] == 0:
        raise ValueError(
            f"inputs must have shape (N, {cls.n_inputs}) or (B, N, {cls.n_inputs}) with N >= 1 for the "
            f"{cls.name}; got {np.shape(inputs)}"
        )
    if not np.all(np.isfinite(u)):
        raise ValueError("inputs must be finite")
    if np.any(cls.saturate(u) != u):
        ranges = ", ".join(f"{s.name} in [{s.low:g}, {s.high:g}] {s.unit}" for s in cls.inputs)
        raise ValueError(f"inputs must lie in their range: {ranges}")
    n_batch = max(u.shape[0], len(plants))
    if u.shape[0] not in (1, n_batch):
        raise ValueError(f"inputs have {u.shape[0]} rows but there are {n_batch} plants: give 1 or {n_batch}")
    u = np.broadcast_to(u, (n_batch,) + u.shape[1:]).copy()
    plants, initial = _prepare(plants, n_batch, initial)
    n = u.shape[1]
    plant = PlantStepper(plants, initial, noise, seed, substeps, n)
    xs, ys = np.empty((n_batch, n, cls.n_states)), np.empty((n_batch, n))
    for k in range(n):
        xs[:, k] = plant.x.numpy()
        ys[:, k] = plant.measure()
        plant.advance(u[:, k], k)
    _mask_diverged(plant.diverged_at, xs, ys, u)
    return Trajectory(
        name=name,
        time_s=np.arange(n) * cls.ts,
        x=xs,
        y=ys,
        u=u,
        saturated=np.zeros_like(u, bool),
        diverged_at=plant.diverged_at.copy(),
        plant=cls,
    )
