"""Gymnasium interface: any plant class as an environment, and any ctxctrl controller as a policy.

Two directions, one closed loop:

- :class:`PlantEnv` (``make_env(plant)``, or ``gymnasium.make("ctxctrl/cstr-v0")`` once this module is
  imported): an episode of a class's tracking task. Each reset draws a member of the class, a random step
  reference and, if asked, a disturbance schedule (all seeded from the environment's generator); each step
  is one sample of the closed-loop runner's own plant (:func:`ctxctrl.sim.simulate.loop_step`: saturation,
  process noise, an episode that leaves the physical range stops), the reference model is the class's, and
  the reward is the negative squared matching error ``-((y_d - y) / error_scale)^2`` of the sample the action
  led to. With the same seeds an episode is sample for sample the :func:`ctxctrl.closed_loop` run
  (``tests/test_gym.py`` holds it to that).
- :class:`ControllerPolicy`: a ctxctrl controller (the one ``reset`` / ``step`` interface) as a policy
  ``action = policy(obs)`` for someone else's environment, told which observation entries are the output
  ``y`` and the reference ``r`` (and, for an oracle, the states), and how observations and actions are scaled;
  its ``predict`` is Stable-Baselines3's, which PC-Gym's ``policy_eval`` calls. :func:`pcgym_policy` reads
  all of that from a PC-Gym ``env_params`` dict (docs/gym.md).

Times are seconds, as everywhere in ctxctrl: one step is one sample :attr:`~ctxctrl.plants.PlantClass.ts`.

Examples
--------
>>> env = make_env("cstr", episode_length=5)
>>> obs, info = env.reset(seed=0)
>>> env.observation_names, obs.shape, info["sample"]
(('y', 'r'), (2,), 0)
>>> obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
>>> bool(reward <= 0), terminated, info["sample"]
(True, False, 1)
"""

from __future__ import annotations

from typing import Callable, Sequence

import gymnasium
import numpy as np
from gymnasium import spaces

from .. import plants as _plants
from ..sim.disturbances import constants_over_time, random_feed_disturbances
from ..plants import InitialConditions, Noise, PlantBatch
from ..sim.references import random_step_references
from ..sim.simulate import PlantStepper
from ..core.validation import MAX_SIZE, check_int, check_number

__all__ = [
    "PlantEnv",
    "make_env",
    "env_id",
    "register_env",
    "ControllerPolicy",
    "pcgym_policy",
    "OBSERVABLES",
]

#: What an observation can hold, in the order given to :class:`PlantEnv`'s ``observe``: the measured output,
#: the reference, the error ``r - y`` (measured), the reference model's desired output, the input applied at the
#: previous sample (one entry per input) and the true states (one entry per state).
OBSERVABLES = ("y", "r", "e", "y_d", "u_prev", "x")


def env_id(plant) -> str:
    """The Gymnasium id of a plant class's environment, ``"ctxctrl/<name>-v0"``.

    Parameters
    ----------
    plant : str or PlantClass
        The class (:func:`ctxctrl.plants.get`).

    Returns
    -------
    str
        Its id, e.g. ``"ctxctrl/cstr-v0"``.
    """
    return f"ctxctrl/{_plants.get(plant).name}-v0"  # the gym API is an edge: a user's name or class


class PlantEnv(gymnasium.Env):
    """One episode of a plant class's tracking task as a Gymnasium environment.

    At :meth:`reset` the environment draws, from its generator (``reset(seed=...)``): a member of the class
    (:meth:`~ctxctrl.plants.PlantClass.sample_plants`), a random step reference of ``episode_length + 1``
    samples (:func:`~ctxctrl.sim.references.random_step_references`, the class's levels and hold times), the
    noise's seed and, with ``disturbances="random"``, one step in one of the class's disturbance constants
    (:func:`~ctxctrl.sim.disturbances.random_feed_disturbances`). The desired output ``y_d`` is the class's
    reference model run on that reference from the initial output. Each :meth:`step` applies the action as the
    input during one sample, through the closed-loop runner's plant (saturation to the inputs' range, the
    process noise, a state that leaves its physical range freezes and ends the episode) and measures the
    output (the measurement noise). ``episode_length`` steps make an episode (then ``truncated``).

    Parameters
    ----------
    plant : str or PlantClass
        The class (:func:`ctxctrl.plants.get`).
    episode_length : int
        Steps per episode [samples], in ``[1, MAX_SIZE["episode_length"]]``; 100 is the classes' task.
    perturbation : float, optional
        Half-width of the members' relative perturbation, one for every constant (0: the nominal plant);
        default the class's own levels.
    noise : Noise, "class" or None
        Process and measurement noise: ``"class"`` the class's test noise
        (:attr:`~ctxctrl.plants.PlantClass.noise`), None none.
    disturbances : None, "random" or a schedule
        Changes of the constants during the episode: None none; ``"random"`` one step (drawn per episode) in
        one of the class's disturbance constants, of up to its largest size, at a random sample; or anything
        :func:`~ctxctrl.sim.disturbances.constants_over_time` takes (a schedule for every episode).
    initial : "class", "random" or InitialConditions
        The start of each episode: the class's default (:meth:`~ctxctrl.plants.PlantClass.initial_conditions`),
        a rest point of the nominal plant drawn per episode
        (:meth:`~ctxctrl.plants.PlantClass.sample_initial_conditions`), or given (one row).
    observe : sequence of str
        What an observation holds, in this order, from :data:`OBSERVABLES` (``"u_prev"`` and ``"x"`` one entry
        per input and state); :attr:`observation_names` names each entry.
    normalise_action : bool
        True: actions in ``[-1, 1]`` per input, mapped linearly onto the input's range; False: in the input's
        units. Either way the plant gets the action saturated to the inputs' range.
    error_scale : float
        Matching error [output unit] that costs a reward of -1 (> 0); 1 gives the plain negative squared
        matching error, the class's :attr:`~ctxctrl.plants.ControllerDefaults.e_scale` a reward of order 1.
    reward : callable, optional
        ``reward(info) -> float`` from the step's ``info`` (replaces the default).
    substeps : int
        RK4 sub-steps per sample, in ``[1, MAX_SIZE["substeps"]]``.
    dtype : numpy dtype
        Of the observation (float32 by default, as reinforcement-learning libraries expect; float64 keeps the
        closed loop's numbers exactly).

    Raises
    ------
    ValueError
        For an unknown class, an ``observe`` entry not in :data:`OBSERVABLES`, an out-of-range size,
        perturbation or error scale, an unknown ``noise``, ``disturbances`` or ``initial`` form, or a class
        without disturbance constants given ``disturbances="random"``.

    Notes
    -----
    The observation's entries are clipped to the observation space (a noisy measurement at the edge of the
    output's range). An episode whose state leaves its physical range ends (``terminated``); that step is
    charged its reward once for every sample the episode had left, so ending early never pays.

    ``info`` of :meth:`reset` and :meth:`step`: ``"sample"`` (k), ``"time_s"``, ``"x"`` (the true state),
    ``"y"`` (true output), ``"y_measured"``, ``"r"``, ``"y_d"`` and ``"matching_error"`` (``y_d - y``) at
    sample k; :meth:`step` adds ``"u_applied"``, ``"saturated"`` and ``"diverged"``, :meth:`reset` the drawn
    ``"constants"`` (name -> value).

    Examples
    --------
    >>> env = PlantEnv("cstr", episode_length=3, observe=("y", "r", "x"), noise=None)
    >>> env.observation_names
    ('y', 'r', 'x:Ca', 'x:T')
    >>> obs, info = env.reset(seed=1)
    >>> bool(np.isclose(obs[0], info["y"])), obs[2:].tolist() == info["x"].astype("float32").tolist()
    (True, True)
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        plant,
        *,
        episode_length: int = 100,
        perturbation: float | None = None,
        noise="class",
        disturbances=None,
        initial="class",
        observe: Sequence[str] = ("y", "r"),
        normalise_action: bool = True,
        error_scale: float = 1.0,
        reward: Callable | None = None,
        substeps: int = 1,
        dtype=np.float32,
    ):
        self.plant = cls = _plants.get(plant)  # an edge: gymnasium.make passes the class by name
        self.episode_length = check_int("episode_length", episode_length, 1, MAX_SIZE["episode_length"])
        self.perturbation = perturbation
        cls.sample_plants(1, perturbation, seed=0)  # checks the level now rather than at the first reset
        if isinstance(noise, str) and noise == "class":
            noise = cls.noise
        if noise is not None and not isinstance(noise, Noise):
            raise ValueError(f"noise must be 'class', a Noise or None; got {noise!r}")
        self.noise = noise
        if isinstance(disturbances, str) and disturbances != "random":
            raise ValueError(f"disturbances must be None, 'random' or a schedule; got {disturbances!r}")
        if isinstance(disturbances, str) and not cls.disturbances:
            raise ValueError(f"the {cls.name} names no disturbance constants: disturbances='random' needs some")
        self.disturbances = disturbances
        if not (
            isinstance(initial, InitialConditions) or (isinstance(initial, str) and initial in ("class", "random"))
        ):
            raise ValueError(f"initial must be 'class', 'random' or InitialConditions; got {initial!r}")
        if isinstance(initial, InitialConditions) and (initial.plant is not cls or len(initial) != 1):
            raise ValueError(f"initial conditions must be one row of the {cls.name}'s")
        self.initial_spec = initial
        unknown = [o for o in observe if o not in OBSERVABLES]
        if isinstance(observe, str) or unknown or not observe:
            raise ValueError(f"observe must be a non-empty sequence of {OBSERVABLES}; got {observe!r}")
        self.observe = tuple(observe)
        self.normalise_action = bool(normalise_action)
        self.error_scale = check_number("error_scale [output unit]", error_scale, 0, low_open=True)
        self.reward_fn = reward
        self.substeps = check_int("substeps", substeps, 1, MAX_SIZE["substeps"])
        self.dtype = np.dtype(dtype)
        names, low, high = self._observation_layout()
        self.observation_names = tuple(names)
        self.observation_space = spaces.Box(np.array(low, self.dtype), np.array(high, self.dtype), dtype=self.dtype)
        if self.normalise_action:
            self.action_space = spaces.Box(-1.0, 1.0, (cls.n_inputs,), dtype=np.float32)
        else:
            self.action_space = spaces.Box(cls.input_low.astype(np.float32), cls.input_high.astype(np.float32))
        self._sim = None

    def _observation_layout(self):
        cls, out = self.plant, self.plant.output
        span = out.high - out.low
        rows = {
            "y": [("y", out.low, out.high)],
            "r": [("r", out.low, out.high)],
            "e": [("e", -span, span)],
            "y_d": [("y_d", out.low, out.high)],
            "u_prev": [(f"u_prev:{s.name}", s.low, s.high) for s in cls.inputs],
            "x": [(f"x:{s.name}", s.low, s.high) for s in cls.states],
        }
        entries = [row for o in self.observe for row in rows[o]]
        return zip(*entries)

    # -- the inputs
    def action_to_input(self, action) -> np.ndarray:
        """The commanded input of an action (before the plant's saturation).

        Parameters
        ----------
        action : array_like
            ``(n_u,)`` action: in ``[-1, 1]`` per input when normalised, else in the inputs' units.

        Returns
        -------
        numpy.ndarray
            ``(n_u,)`` input in the inputs' units (not yet saturated).

        Raises
        ------
        ValueError
            For an action of another shape or not finite.
        """
        a = np.asarray(action, dtype=float).reshape(-1)
        if a.shape != (self.plant.n_inputs,) or not np.all(np.isfinite(a)):
            raise ValueError(f"an action must be {self.plant.n_inputs} finite numbers; got {action!r}")
        if not self.normalise_action:
            return a
        return self.plant.input_low + (a + 1.0) / 2.0 * (self.plant.input_high - self.plant.input_low)

    def input_to_action(self, u) -> np.ndarray:
        """The action that commands the input ``u`` (the inverse of :meth:`action_to_input`).

        Parameters
        ----------
        u : array_like
            ``(n_u,)`` input in the inputs' units.

        Returns
        -------
        numpy.ndarray
            ``(n_u,)`` action (float32), normalised when the environment's actions are.
        """
        u = np.asarray(u, dtype=float).reshape(-1)
        if self.normalise_action:
            u = 2.0 * (u - self.plant.input_low) / (self.plant.input_high - self.plant.input_low) - 1.0
        return u.astype(np.float32)

    # -- the episode
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode: a member of the class, a reference, the noise's seed and any disturbance, drawn.

        Parameters
        ----------
        seed : int, optional
            Seeds the environment's generator (Gymnasium's convention: once, then episodes follow from it).
        options : dict, optional
            ``"plants"`` (a one-row PlantBatch of the class), ``"reference"`` (``(episode_length + 1,)``
            levels) or ``"initial"`` (InitialConditions, one row) replace the draws of this episode.

        Returns
        -------
        observation : numpy.ndarray
            The observation at sample 0.
        info : dict
            See the class's Notes.

        Raises
        ------
        ValueError
            For options of another class, length or form.
        """
        super().reset(seed=seed)
        cls, n, options = self.plant, self.episode_length, dict(options or {})
        seeds = self.np_random.integers(0, 2**32, size=5)
        plants = options.get("plants")
        if plants is None:
            plants = cls.sample_plants(1, self.perturbation, seed=int(seeds[0]))
        if not isinstance(plants, PlantBatch) or plants.plant is not cls or len(plants) != 1:
            raise ValueError(f"options['plants'] must be one plant of the {cls.name} (a PlantBatch of one row)")
        reference = options.get("reference")
        if reference is None:
            reference = random_step_references(1, n + 1, seed=int(seeds[1]), plant=cls)[0]
        reference = cls.check_reference(reference, "options['reference']")[0]
        if reference.shape != (n + 1,):
            raise ValueError(f"options['reference'] needs episode_length + 1 = {n + 1} levels; got {reference.size}")
        initial = options.get("initial", self.initial_spec)
        if isinstance(initial, str):
            initial = (
                cls.initial_conditions(1)
                if initial == "class"
                else cls.sample_initial_conditions(1, seed=int(seeds[2]))
            )
        if not isinstance(initial, InitialConditions) or initial.plant is not cls or len(initial) != 1:
            raise ValueError(f"options['initial'] must be one row of InitialConditions of the {cls.name}")
        if isinstance(self.disturbances, str):
            constants = random_feed_disturbances(
                plants.theta, n, np.random.default_rng(int(seeds[3])), share=1.0, plant=cls
            )
        elif self.disturbances is not None:
            constants = constants_over_time(plants.theta, n, self.disturbances, cls)
        else:
            constants = None
        self.plants, self.reference, self.initial = plants, reference, initial
        self.noise_seed = int(seeds[4])
        self.constants = constants  #: (1, N, n_c) constants over time, or None when held
        self._sim = PlantStepper(plants, initial, self.noise, self.noise_seed, self.substeps, n, constants)
        self.desired_output = cls.desired_output(reference[None], initial.x0[:, cls.output_index])[0]
        self.k = 0
        self._u_last = initial.u_prev[0].copy()
        self._y = float(self._sim.measure()[0])
        info = self._info()
        info["constants"] = dict(zip(cls.constant_names, plants.theta[0].tolist()))
        return self._observation(), info

    def step(self, action):
        """Apply the action during one sample; observe the next.

        Parameters
        ----------
        action : array_like
            ``(n_u,)`` action (normalised or in the inputs' units, as the environment was made).

        Returns
        -------
        observation : numpy.ndarray
            The observation at the next sample.
        reward : float
            Default ``-((y_d - y) / error_scale)^2`` at the next sample, on the true output (charged for every
            sample left when the episode diverges).
        terminated : bool
            True when the state left its physical range (the episode's state is frozen there).
        truncated : bool
            True after ``episode_length`` steps.
        info : dict
            See the class's Notes.

        Raises
        ------
        RuntimeError
            Before :meth:`reset`, or after the episode ended.
        ValueError
            For an action of another shape or not finite.
        """
        if self._sim is None:
            raise RuntimeError("call reset() before step()")
        if self.k >= self.episode_length or self._sim.diverged_at[0] >= 0:
            raise RuntimeError("the episode has ended: call reset()")
        u = self.action_to_input(action)
        applied = self._sim.advance(u[None], self.k)[0]
        self.k += 1
        self._u_last = applied
        diverged = bool(self._sim.diverged_at[0] >= 0)
        self._y = float(self._sim.measure()[0])
        info = self._info()
        info.update(u_applied=applied.copy(), saturated=applied != u, diverged=diverged)
        reward = (
            float(self.reward_fn(info))
            if self.reward_fn is not None
            else -((info["matching_error"] / self.error_scale) ** 2)
        )
        if diverged:
            reward *= self.episode_length - self.k + 1
        truncated = self.k >= self.episode_length and not diverged
        return self._observation(), float(reward), diverged, truncated, info

    def _info(self) -> dict:
        cls, k = self.plant, self.k
        x = self._sim.x[0].numpy().copy()
        y = float(x[cls.output_index])
        y_d = float(self.desired_output[k])
        return {
            "sample": k,
            "time_s": k * cls.ts,
            "x": x,
            "y": y,
            "y_measured": self._y,
            "r": float(self.reference[k]),
            "y_d": y_d,
            "matching_error": y_d - y,
        }

    def _observation(self) -> np.ndarray:
        k, y, r = self.k, self._y, float(self.reference[self.k])
        parts = {
            "y": [y],
            "r": [r],
            "e": [r - y],
            "y_d": [float(self.desired_output[k])],
            "u_prev": list(self._u_last),
            "x": list(self._sim.x[0].numpy()),
        }
        obs = np.array([v for o in self.observe for v in parts[o]], dtype=float)
        return np.clip(obs, self.observation_space.low, self.observation_space.high).astype(self.dtype)


def make_env(plant, **kwargs) -> PlantEnv:
    """A plant class's tracking task as a Gymnasium environment (:class:`PlantEnv`).

    Parameters
    ----------
    plant : str or PlantClass
        The class (:func:`ctxctrl.plants.get`).
    **kwargs
        The settings of :class:`PlantEnv` (episode length, perturbation, noise, disturbances, observation,
        action scaling, reward).

    Returns
    -------
    PlantEnv
        The environment (not wrapped; ``gymnasium.make(env_id(plant))`` gives Gymnasium's wrapped one).

    Examples
    --------
    >>> make_env("cstr", normalise_action=False).action_space
    Box(295.0, 302.0, (1,), float32)
    """
    return PlantEnv(plant, **kwargs)


def register_env(plant) -> str:
    """Register a plant class's environment with Gymnasium under :func:`env_id` (idempotent).

    The shipped classes are registered when this module is imported; a user's own class
    (:func:`ctxctrl.plants.register`) is registered by calling this.

    Parameters
    ----------
    plant : str or PlantClass
        The class.

    Returns
    -------
    str
        Its id, for ``gymnasium.make(id, **settings)``.
    """
    cls = _plants.get(plant)  # the gym API is an edge: a user's name or class
    name = env_id(cls)
    if name not in gymnasium.registry:
        gymnasium.register(name, entry_point=PlantEnv, kwargs={"plant": cls.name})
    return name


class ControllerPolicy:
    """A ctxctrl controller as a policy of a Gymnasium environment: ``action = policy(observation)``.

    Every call reads the output ``y`` and the reference ``r`` (and, with ``state_index``, the states) from the
    observation, steps the controller for one episode (batch 1) with the input it commanded last, saturated,
    as the applied one, and returns its input saturated to the class's range (and to ``action_bounds``).

    Parameters
    ----------
    controller : Controller
        Anything with ctxctrl's ``reset(batch_size, u_prev=..., plants=...)`` and ``step(r, y, u_prev=...,
        x=...)``: :func:`ctxctrl.load_controller`, :class:`ctxctrl.PID`, :class:`ctxctrl.NMPC`, ...
    y_index, r_index : int
        Positions of the measured output and of the reference in the observation.
    plant : str or PlantClass, optional
        The class (default the controller's own ``plant``; required for a controller of any class: no default
        class).
    state_index : sequence of int, optional
        Positions of the states (in the class's state order): passed as ``x`` (an oracle NMPC needs them).
    plants : PlantBatch or callable, optional
        The true plant (one row), or a callable returning it at every reset: an oracle's constants.
    u_prev : array_like or callable, optional
        ``(n_u,)`` input before the first sample [input units] (or a callable returning it at every reset);
        default the class's :attr:`~ctxctrl.plants.PlantClass.u0`.
    observation_bounds : (array_like, array_like), optional
        ``(low, high)`` of the observation when it is normalised to ``[-1, 1]`` over that box (PC-Gym's
        ``normalise_o``); None: observations in the signals' units.
    action_bounds : (array_like, array_like), optional
        ``(low, high)`` of the input [input units] when actions are normalised to ``[-1, 1]`` over that box;
        None: actions in the inputs' units.
    episode_length : int, optional
        Calls per episode, after which the next call starts a new one (for loops that never say when an
        episode starts, e.g. PC-Gym's ``policy_eval``: its episode's ``N`` calls); None: only :meth:`reset`
        (and the first call) start one.
    name : str, optional
        Display name; default the controller's.

    Raises
    ------
    ValueError
        For indices of another length than the class's states, bounds of another width than the observation
        indices or the inputs, or an episode length out of range.

    Examples
    --------
    >>> from ctxctrl import PID
    >>> env = make_env("cstr", episode_length=4, noise=None)
    >>> policy = ControllerPolicy(PID.nominal_tuned(plant="cstr"), y_index=0, r_index=1,
    ...                           action_bounds=(env.plant.input_low, env.plant.input_high))
    >>> obs, _ = env.reset(seed=0)
    >>> policy.reset()
    >>> action = policy(obs)
    >>> action.shape, bool(env.action_space.contains(action))
    ((1,), True)
    """

    def __init__(
        self,
        controller,
        *,
        y_index: int,
        r_index: int,
        plant=None,
        state_index: Sequence[int] | None = None,
        plants=None,
        u_prev=None,
        observation_bounds=None,
        action_bounds=None,
        episode_length: int | None = None,
        name: str | None = None,
    ):
        self.controller = controller
        self.plant = cls = _policy_class(plant, controller, "ControllerPolicy")
        self.y_index, self.r_index = int(y_index), int(r_index)
        self.state_index = None if state_index is None else [int(i) for i in state_index]
        if self.state_index is not None and len(self.state_index) != cls.n_states:
            raise ValueError(f"state_index needs one position per state of the {cls.name} {cls.state_names}")
        self.plants, self.u_prev_spec = plants, u_prev
        self.observation_bounds = None
        if observation_bounds is not None:
            low, high = (np.asarray(b, dtype=float).reshape(-1) for b in observation_bounds)
            if low.shape != high.shape or np.any(high <= low):
                raise ValueError("observation_bounds must be (low, high) of one width with high > low")
            if max([self.y_index, self.r_index] + (self.state_index or [])) >= low.size:
                raise ValueError(f"observation_bounds have {low.size} entries; the indices reach past them")
            self.observation_bounds = (low, high)
        self.action_bounds = None
        if action_bounds is not None:
            low, high = (np.asarray(b, dtype=float).reshape(-1) for b in action_bounds)
            if low.shape != (cls.n_inputs,) or high.shape != low.shape or np.any(high <= low):
                raise ValueError(f"action_bounds must be (low, high) of the {cls.n_inputs} inputs with high > low")
            self.action_bounds = (low, high)
        self.episode_length = (
            None
            if episode_length is None
            else check_int("episode_length", episode_length, 1, MAX_SIZE["episode_length"])
        )
        self.name = name or getattr(controller, "name", type(controller).__name__)
        self._started = False
        self._left = None  # calls left in this episode (None: no limit)

    @classmethod
    def for_env(cls, controller, env: PlantEnv, name: str | None = None) -> "ControllerPolicy":
        """The policy of a controller on a :class:`PlantEnv`, its layout taken from the environment.

        The indices of ``y``, ``r`` and the states, the action scaling, the true plant and ``u_{-1}`` of each
        episode are the environment's.

        Parameters
        ----------
        controller : Controller
            The controller, of the environment's class.
        env : PlantEnv
            The environment; its observation must hold ``"y"`` and ``"r"`` (and ``"x"`` for a controller that
            reads the true state). The true plant and the initial input are read from it at every reset.
        name : str, optional
            Display name; default the controller's.

        Returns
        -------
        ControllerPolicy
            Reset it after each ``env.reset``.

        Raises
        ------
        ValueError
            If the observation lacks ``"y"`` or ``"r"``.
        """
        names = env.observation_names
        if "y" not in names or "r" not in names:
            raise ValueError(f"the environment's observation {names} must hold 'y' and 'r'")
        states = [f"x:{s}" for s in env.plant.state_names]
        bounds = (env.plant.input_low, env.plant.input_high) if env.normalise_action else None
        return cls(
            controller,
            y_index=names.index("y"),
            r_index=names.index("r"),
            plant=env.plant,
            state_index=[names.index(s) for s in states] if states[0] in names else None,
            plants=lambda: env.plants,
            u_prev=lambda: env.initial.u_prev[0],
            action_bounds=bounds,
            name=name,
        )

    def reset(self) -> None:
        """Start an episode: the controller reset for one episode with ``u_prev`` and the true plant."""
        u_prev = self.u_prev_spec() if callable(self.u_prev_spec) else self.u_prev_spec
        u_prev = self.plant.u0 if u_prev is None else np.asarray(u_prev, dtype=float).reshape(-1)
        plants = self.plants() if callable(self.plants) else self.plants
        self.controller.reset(1, u_prev=u_prev[None], plants=plants)
        self._u_applied = u_prev[None].copy()
        self._started, self._left = True, self.episode_length

    def __call__(self, observation) -> np.ndarray:
        """The controller's next input for an observation, as an action.

        Parameters
        ----------
        observation : array_like
            The environment's observation (normalised when ``observation_bounds`` were given).

        Returns
        -------
        numpy.ndarray
            ``(n_u,)`` action (float32): the input saturated to the class's range (and ``action_bounds``),
            normalised when ``action_bounds`` were given.
        """
        if not self._started or self._left == 0:
            self.reset()
        obs = np.asarray(observation, dtype=float).reshape(-1)
        if self.observation_bounds is not None:
            low, high = self.observation_bounds
            obs = low + (obs + 1.0) / 2.0 * (high - low)
        x = None if self.state_index is None else obs[self.state_index][None]
        r, y = obs[[self.r_index]], obs[[self.y_index]]
        u = np.asarray(self.controller.step(r, y, u_prev=self._u_applied, x=x), dtype=float).reshape(1, -1)
        u = self.plant.saturate(u)
        if self.action_bounds is not None:
            low, high = self.action_bounds
            u = np.clip(u, low, high)
        self._u_applied = u
        if self._left is not None:
            self._left -= 1
        if self.action_bounds is None:
            return u[0].astype(np.float32)
        low, high = self.action_bounds
        return (2.0 * (u[0] - low) / (high - low) - 1.0).astype(np.float32)

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        """Stable-Baselines3's policy call (what PC-Gym's ``policy_eval`` calls).

        Parameters
        ----------
        observation : array_like
            The observation.
        state : object, optional
            Ignored (the controller keeps its own state).
        episode_start : array_like of bool, optional
            True starts a new episode before this observation.
        deterministic : bool
            Ignored (the controllers are deterministic).

        Returns
        -------
        action : numpy.ndarray
            As :meth:`__call__`.
        state : None
            No recurrent state is handed out.
        """
        if episode_start is not None and bool(np.any(episode_start)):
            self.reset()
        return self(observation), None


def _policy_class(plant, controller, what: str):
    """The class a policy runs: ``plant`` (a class, or a name resolved here: the gym API is an edge), else the
    controller's own; a TypeError when neither names one (no default class)."""
    plant = plant if plant is not None else getattr(controller, "plant", None)
    if plant is None:
        raise TypeError(
            f"{what}: the controller runs any plant class; name it with plant=<a PlantClass or one of "
            f"{', '.join(_plants.names())}>"
        )
    return _plants.get(plant)  # the gym API is an edge: a user's name or class


def pcgym_policy(controller, env_params: dict, *, plant=None, plants=None, u_prev=None, name=None) -> ControllerPolicy:
    """A ctxctrl controller as a policy of a PC-Gym environment, from its ``env_params`` dict.

    The observation is PC-Gym's: the model's states, then the set-points, normalised to ``[-1, 1]`` over
    ``o_space`` (unless ``normalise_o`` is False); actions are normalised over ``a_space`` (unless
    ``normalise_a`` is False). The set-point must be the class's output (PC-Gym's ``SP`` key), the states are
    the class's, in its order, and PC-Gym's sample time ``tsim / N`` [min] must be the class's. One episode is
    ``N`` calls, as ``policy_eval`` makes them.

    Parameters
    ----------
    controller : Controller
        The controller.
    env_params : dict
        The PC-Gym environment's parameters (``N``, ``tsim``, ``SP``, ``o_space``, ``a_space``, ...).
    plant : str or PlantClass, optional
        The class (default the controller's; required for a controller of any class).
    plants : PlantBatch or callable, optional
        The true plant, for an oracle (see :class:`ControllerPolicy`).
    u_prev : array_like or callable, optional
        Input before the first sample; default the class's ``u0``.
    name : str, optional
        Display name.

    Returns
    -------
    ControllerPolicy
        With the states passed as ``x`` (an oracle's information; other controllers ignore it).

    Raises
    ------
    ValueError
        If the set-points are not the class's output alone, the observation is narrower than the states and
        set-point, or the sample times differ.
    """
    cls = _policy_class(plant, controller, "pcgym_policy")
    sp = list(env_params["SP"])
    if sp != [cls.output.name]:
        raise ValueError(f"the PC-Gym set-points {sp} must be the {cls.name}'s output [{cls.output.name!r}] alone")
    ts_s = float(env_params["tsim"]) / int(env_params["N"]) * cls.equation_time_unit_s
    if abs(ts_s - cls.ts) > 1e-9 * cls.ts:
        raise ValueError(f"PC-Gym's sample time is {ts_s:g} s; the {cls.name}'s controllers run at {cls.ts:g} s")
    low, high = (np.asarray(env_params["o_space"][k], dtype=float) for k in ("low", "high"))
    if low.size < cls.n_states + 1:
        raise ValueError(f"o_space has {low.size} entries; the states and the set-point need {cls.n_states + 1}")
    normalised_o, normalised_a = env_params.get("normalise_o", True), env_params.get("normalise_a", True)
    a = env_params["a_space"]
    return ControllerPolicy(
        controller,
        y_index=cls.output_index,
        r_index=cls.n_states,
        plant=cls,
        state_index=list(range(cls.n_states)),
        plants=plants,
        u_prev=u_prev,
        observation_bounds=(low, high) if normalised_o else None,
        action_bounds=(a["low"], a["high"]) if normalised_a else None,
        episode_length=int(env_params["N"]),
        name=name,
    )


def _register_shipped() -> None:
    for name in _plants.names():
        register_env(name)


_register_shipped()
