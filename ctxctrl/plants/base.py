"""A plant class: everything plant-specific in one object, handed to every layer (as do-mpc hands its model).

A :class:`PlantClass` names its states, inputs and measured output (unit, physical bounds, display label),
holds one constants table and one right-hand side written in plain arithmetic (:attr:`PlantClass.derivatives`),
from which both the batched, differentiable torch step and the CasADi step are built by the same RK4, and
carries the class's defaults: how its members are drawn (perturbation of each constant), the set-point range
and reference model of its tracking task, its noise levels, which constants act as unmeasured disturbances,
and the scales a controller normalises with. A batch of members of the class is a :class:`PlantBatch` (one
row of constants per plant, the class attached); initial states and previous inputs are
:class:`InitialConditions`.

Times are seconds everywhere in ctxctrl. A class whose equations are written per minute says so with
``equation_time_unit_s = 60``; the integrator converts.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Callable, Mapping, Sequence

import numpy as np
import torch

from .reference_model import ReferenceModel
from ..core.validation import check_int, check_number, random_generator

__all__ = [
    "Signal",
    "Constant",
    "Noise",
    "ControllerDefaults",
    "PlantClass",
    "PlantBatch",
    "InitialConditions",
    "rk4",
    "MAX_PERTURBATION",
]

MAX_REDRAWS = 50  #: batches a sampler draws before it gives up finding enough admissible plants
MAX_PERTURBATION = 0.5  #: largest relative perturbation a sampler accepts (beyond it constants may change sign)
_FRACTION = "{} (a fraction, 0.05 = ±5 %)"  #: label of a perturbation setting in its error message


@dataclass(frozen=True)
class Signal:
    """A state or an input of a plant class: its name, unit, physical range and display label.

    For a state, leaving ``(low, high]`` stops an episode (the plant left its physical range); for an
    input, ``[low, high]`` is the actuator's range the closed loop saturates to. ``scale`` is a typical size
    of a change of the signal (same unit): the NMPC scales its decision variables by it.
    """

    name: str  #: identifier (columns, CasADi symbols, OPC UA tags)
    unit: str  #: physical unit, e.g. "%" or "kPa"
    low: float  #: physical lower bound
    high: float  #: physical upper bound
    label: str  #: what it is, e.g. "product composition"
    scale: float = 1.0  #: typical size of a change [unit]

    def __post_init__(self):
        check_number(f"{self.name}: low", self.low)
        check_number(f"{self.name}: high", self.high, self.low, low_open=True)
        check_number(f"{self.name}: scale", self.scale, 0.0, low_open=True)

    @property
    def column(self) -> str:
        """Its column name in tables and CSVs, ``"name [unit]"``."""
        return f"{self.name} [{self.unit}]"

    @property
    def title(self) -> str:
        """Its figure title, ``"label name [unit]"``."""
        return f"{self.label} {self.name} [{self.unit}]"


@dataclass(frozen=True)
class Constant:
    """One constant of a plant class's model."""

    name: str  #: identifier (tables, CSVs, CasADi symbols, disturbance rows)
    nominal: float  #: value of the nominal plant (nonzero: members are ``nominal * (1 + δ)``)
    unit: str  #: physical unit
    meaning: str  #: what it stands for
    perturbation: float | None = None  #: its own default half-width δ (a fraction); None: the class's level

    def __post_init__(self):
        check_number(f"constant {self.name}: nominal", self.nominal)
        if self.nominal == 0:
            raise ValueError(f"constant {self.name}: nominal must be nonzero (members are nominal * (1 + δ))")
        if self.perturbation is not None:
            check_number(
                _FRACTION.format(f"constant {self.name}: perturbation"), self.perturbation, 0, MAX_PERTURBATION
            )


@dataclass(frozen=True)
class Noise:
    """Gaussian white noise of a simulation; off by default.

    Parameters
    ----------
    process_var : float or tuple of float
        Variance added to the state every sample, >= 0: one number for every state, or one per state (each
        in its state's unit squared).
    measurement_var : float
        Variance of the noise on the measured output, >= 0 [output unit²].

    Raises
    ------
    ValueError
        For a negative or non-finite variance, or an empty tuple.

    Examples
    --------
    >>> Noise(process_var=(0.1, 0.2), measurement_var=0.1).process_sd(2).round(3).tolist()
    [0.316, 0.447]
    >>> Noise().active
    False
    """

    process_var: float | tuple = 0.0
    measurement_var: float = 0.0

    def __post_init__(self):
        pv = self.process_var
        if isinstance(pv, (list, tuple, np.ndarray)):
            pv = tuple(check_number(f"process_var[{i}] (a variance)", v, 0) for i, v in enumerate(pv))
            if not pv:
                raise ValueError("process_var must be a variance or one variance per state; got an empty list")
            object.__setattr__(self, "process_var", pv)
        else:
            check_number("process_var (a variance)", pv, 0)
        check_number("measurement_var (a variance)", self.measurement_var, 0)

    @property
    def active(self) -> bool:
        """Whether any variance is positive (False: a noise-free simulation)."""
        return bool(np.any(np.asarray(self.process_var) > 0)) or self.measurement_var > 0

    def process_sd(self, n_states: int) -> np.ndarray:
        """Standard deviations of the process noise, one per state.

        Parameters
        ----------
        n_states : int
            Number of states of the plant class.

        Returns
        -------
        numpy.ndarray
            ``(n_states,)`` standard deviations, each in its state's unit.

        Raises
        ------
        ValueError
            If ``process_var`` holds one variance per state of another number of states.
        """
        pv = np.asarray(self.process_var, dtype=float)
        if pv.ndim and pv.shape != (n_states,):
            raise ValueError(f"process_var has {pv.size} variances for a plant of {n_states} states")
        return np.sqrt(np.broadcast_to(pv, (n_states,)))

    def scaled(self, factor: float) -> "Noise":
        """Both variances times ``factor``.

        Parameters
        ----------
        factor : float
            Multiplier of both variances, >= 0 (the standard deviations scale by its square root).

        Returns
        -------
        Noise
            A new noise, ``process_var * factor`` and ``measurement_var * factor``.

        Raises
        ------
        ValueError
            For a negative or non-finite ``factor``.
        """
        check_number("noise factor", factor, 0)
        pv = self.process_var
        pv = tuple(v * factor for v in pv) if isinstance(pv, tuple) else pv * factor
        return Noise(pv, self.measurement_var * factor)


@dataclass(frozen=True)
class ControllerDefaults:
    """How controllers of a class are scaled and started: the contextual controller's normalisation and
    initial PI, and the pairing and gains of the class's PID baseline.

    Every tuple has one entry per input. Gains of the PID are in input units per output unit (per second
    for the integral, times seconds for the derivative).
    """

    e_scale: float  #: tracking error [output unit] that maps to 1.0 in the token
    u_scale: tuple  #: input change [input units] per unit of the PID layer's output
    kp_init: tuple  #: the contextual controller's initial proportional gain per input (normalised)
    ki_init: tuple  #: its initial integral gain per input and sample (normalised)
    pid_gains: tuple  #: the class's nominal-tuned PID, ``(kp, ki, kd)`` per input (zeros: input held)
    kd_init: tuple | None = None  #: the contextual controller's initial derivative gain per input (None: zeros)


def rk4(f, x, h: float, substeps: int):
    """Classical Runge-Kutta over ``h`` (in the equations' time unit) in ``substeps`` equal steps; ``f``
    maps a tuple state to a tuple of derivatives."""
    h = h / substeps
    for _ in range(substeps):
        k1 = f(x)
        k2 = f(tuple(xi + 0.5 * h * ki for xi, ki in zip(x, k1)))
        k3 = f(tuple(xi + 0.5 * h * ki for xi, ki in zip(x, k2)))
        k4 = f(tuple(xi + h * ki for xi, ki in zip(x, k3)))
        x = tuple(xi + h / 6 * (a + 2 * b + 2 * c + d) for xi, a, b, c, d in zip(x, k1, k2, k3, k4))
    return x


class PlantClass:
    """A class of plants: signals, constants, equations and the defaults of its control task.

    Parameters
    ----------
    name : str
        Short identifier, e.g. ``"evaporator"`` (``ctxctrl plants``, ``--plant``, checkpoint files).
    title : str
        One line for people, e.g. ``"evaporation process (Newell & Lee 1989)"``.
    states, inputs : sequence of Signal
        The model's states and the manipulated inputs, in the order of ``x`` and ``u``.
    output : str
        Name of the measured, controlled state: ``y = x[output]``.
    constants : sequence of Constant
        The constants table, in the order of a row of :attr:`PlantBatch.theta`.
    derivatives : callable
        ``derivatives(x, u, th) -> dx``: ``x`` and ``u`` tuples of the states and inputs, ``th`` a mapping
        from constant name to value; plain arithmetic only, so that it runs element-wise on torch tensors,
        numpy arrays and CasADi symbols alike. Returns a tuple of the states' time derivatives.
    ts : float
        Sample time [s].
    x0 : sequence of float
        Default initial state (the nominal plant at rest there, with :attr:`u0`).
    setpoint_range : (float, float)
        Range of the random step references' levels [output unit].
    hold_range : (int, int)
        Range of the time a random reference holds a level [samples].
    reference_model : ReferenceModel
        The closed loop's target, ``y_d = M r``.
    controller : ControllerDefaults
        Scales and gains of the class's controllers.
    perturbation : float
        Default half-width of the uniform relative perturbation of every constant without its own.
    noise : Noise
        The class's test noise (one "× 1" level of the noise experiments).
    disturbances : mapping of str to float
        Constants that act as unmeasured disturbances (feed conditions and the like), each with the largest
        relative step it takes in the class's disturbance scenarios (0.2 = ±20 %).
    operating_point : callable, optional
        ``operating_point(th, y, free) -> (x, u)``, the state and input holding the output at ``y`` at rest,
        closed form, vectorised over numpy arrays (``th``: name -> (B,) values; ``free``: values of the
        states :attr:`free_states` names). Default: Newton's method on the equations.
    free_states : mapping of str to (float, float)
        States a rest point leaves free (two inputs for one output: a family of rest points), with the
        range :meth:`sample_initial_conditions` draws them from; their value at :attr:`x0` is the default.
    excitation : sequence of (float, float)
        Per input, the level range of the random steps of the grey-box identification experiment.
    admissible : callable, optional
        ``admissible(plants) -> (B,) bool``: which drawn members the class keeps (those that can be controlled
        over the set-point range inside the inputs' bounds); :meth:`sample_plants` redraws the others.
        Default: every member.
    equation_time_unit_s : float
        Seconds per time unit of :attr:`derivatives` (1: per second; 60: per minute).
    published : mapping of str to float, optional
        Figures published for the class that results are placed against (e.g. the paper's identification
        RMSE), by name.
    notes : str
        Where the class comes from and the choices made (shown by ``ctxctrl plants``).

    Raises
    ------
    ValueError
        For a table that does not fit together: a name that is not a lowercase identifier, duplicate or
        missing signals, an output that is not a state, per-input entries of another length, disturbances or
        free states that are not constants or states of the class, or an ``x0`` held by an input outside the
        inputs' range (each message names the class and what is allowed).

    Examples
    --------
    >>> from ctxctrl.plants import get
    >>> cstr = get("cstr")
    >>> cstr.output.column, cstr.input_names, cstr.ts
    ('Ca [mol/L]', ('Tc',), 15.0)
    """

    def __init__(
        self,
        name: str,
        title: str,
        *,
        states: Sequence[Signal],
        inputs: Sequence[Signal],
        output: str,
        constants: Sequence[Constant],
        derivatives: Callable,
        ts: float,
        x0: Sequence[float],
        setpoint_range: tuple,
        hold_range: tuple,
        reference_model: ReferenceModel,
        controller: ControllerDefaults,
        perturbation: float,
        noise: Noise,
        disturbances: Mapping[str, float] | None = None,
        operating_point: Callable | None = None,
        free_states: Mapping[str, tuple] | None = None,
        excitation: Sequence[tuple] | None = None,
        admissible: Callable | None = None,
        equation_time_unit_s: float = 1.0,
        published: Mapping[str, float] | None = None,
        notes: str = "",
    ):
        if not (isinstance(name, str) and name.isidentifier() and name == name.lower()):
            raise ValueError(f"a plant class name must be a lowercase identifier, e.g. 'cstr'; got {name!r}")
        self.name, self.title, self.notes = name, title, notes
        self.published = dict(published or {})
        self._set_signals(states, inputs, constants, output)
        self.derivatives = derivatives
        self._set_ranges(ts, equation_time_unit_s, perturbation, setpoint_range, hold_range)
        self.reference_model = reference_model
        self.noise = noise
        self.controller = controller
        for f in ("u_scale", "kp_init", "ki_init", "pid_gains") + (("kd_init",) if controller.kd_init else ()):
            if len(getattr(controller, f)) != len(self.inputs):
                raise ValueError(f"plant class {name}: controller.{f} needs one entry per input ({len(self.inputs)})")
        self._set_disturbances(disturbances, free_states, output)
        self._operating_point = operating_point
        self.admissible = admissible
        self._set_excitation_and_x0(excitation, x0)

    def _set_signals(self, states, inputs, constants, output: str) -> None:
        """The states, inputs and constants (none missing, no duplicate names) and the output among the states."""
        name = self.name
        self.states, self.inputs, self.constants = tuple(states), tuple(inputs), tuple(constants)
        for what, items in (("states", self.states), ("inputs", self.inputs), ("constants", self.constants)):
            if not items:
                raise ValueError(f"plant class {name}: needs at least one of {what}")
            names = [s.name for s in items]
            if len(set(names)) != len(names):
                raise ValueError(f"plant class {name}: duplicate names in {what}: {names}")
        self.state_names = tuple(s.name for s in self.states)
        self.input_names = tuple(s.name for s in self.inputs)
        self.constant_names = tuple(c.name for c in self.constants)
        if output not in self.state_names:
            raise ValueError(f"plant class {name}: output {output!r} must be one of its states {self.state_names}")
        self.output_index = self.state_names.index(output)
        self.output = self.states[self.output_index]

    def _set_ranges(self, ts, equation_time_unit_s, perturbation, setpoint_range, hold_range) -> None:
        """The sample time, the nominal constants, the signals' ranges, the perturbations and the references'."""
        name = self.name
        self.ts = check_number(f"plant class {name}: ts [s]", ts, 0, low_open=True)
        self.equation_time_unit_s = check_number(
            f"plant class {name}: equation_time_unit_s", equation_time_unit_s, 0, low_open=True
        )
        self.nominal = np.array([c.nominal for c in self.constants], dtype=float)
        self.nominal.setflags(write=False)
        self.state_low = np.array([s.low for s in self.states])
        self.state_high = np.array([s.high for s in self.states])
        self.input_low = np.array([s.low for s in self.inputs])
        self.input_high = np.array([s.high for s in self.inputs])
        for a in (self.state_low, self.state_high, self.input_low, self.input_high):
            a.setflags(write=False)
        self.perturbation = check_number(
            _FRACTION.format(f"plant class {name}: perturbation"), perturbation, 0, MAX_PERTURBATION
        )
        self.perturbation_levels = np.array(
            [self.perturbation if c.perturbation is None else c.perturbation for c in self.constants]
        )
        self.perturbation_levels.setflags(write=False)
        lo, hi = (float(v) for v in setpoint_range)
        if not (self.output.low <= lo <= hi <= self.output.high):
            raise ValueError(
                f"plant class {name}: setpoint_range {setpoint_range} must lie inside the output's "
                f"range [{self.output.low}, {self.output.high}] {self.output.unit}"
            )
        self.setpoint_range = (lo, hi)
        self.hold_range = (
            check_int(f"plant class {name}: hold_range[0]", hold_range[0]),
            check_int(f"plant class {name}: hold_range[1]", hold_range[1], hold_range[0]),
        )

    def _set_disturbances(self, disturbances, free_states, output: str) -> None:
        """The disturbance constants (with their largest relative steps) and the free states (not the output)."""
        name = self.name
        disturbances = dict(disturbances or {})
        unknown = sorted(set(disturbances) - set(self.constant_names))
        if unknown:
            raise ValueError(f"plant class {name}: disturbances {unknown} are not constants of the class")
        for k, v in disturbances.items():
            check_number(f"plant class {name}: largest relative step of disturbance {k}", v, 0, 0.9, low_open=True)
        self.disturbances = tuple(disturbances)  #: names of the disturbance constants
        self.disturbance_sizes = disturbances  #: name -> largest relative step
        self.free_states = dict(free_states or {})
        unknown = sorted(set(self.free_states) - set(self.state_names) | ({output} & set(self.free_states)))
        if unknown:
            raise ValueError(f"plant class {name}: free_states {unknown} must be states other than the output")

    def _set_excitation_and_x0(self, excitation, x0) -> None:
        """The excitation ranges, ``x0`` and the input ``u0`` that holds it (inside the inputs' range)."""
        name = self.name
        self.excitation = tuple(tuple(map(float, e)) for e in (excitation or zip(self.input_low, self.input_high)))
        if len(self.excitation) != len(self.inputs):
            raise ValueError(f"plant class {name}: excitation needs one (low, high) range per input")
        x0 = np.asarray(x0, dtype=float)
        if x0.shape != (len(self.states),):
            raise ValueError(f"plant class {name}: x0 needs one value per state {self.state_names}")
        self.x0 = x0
        self.x0.setflags(write=False)
        self.u0 = self.operating_point(
            self.nominal_plant(),
            float(x0[self.output_index]),
            **{k: float(x0[self.state_names.index(k)]) for k in self.free_states},
        )[1][0]
        self.u0.setflags(write=False)
        if not (np.all(self.u0 >= self.input_low) and np.all(self.u0 <= self.input_high)):
            raise ValueError(f"plant class {name}: the input {self.u0} holding x0 lies outside the inputs' range")

    # ---- sizes and names
    @property
    def n_states(self) -> int:
        """Number of states ``n_x``."""
        return len(self.states)

    @property
    def n_inputs(self) -> int:
        """Number of inputs ``n_u``."""
        return len(self.inputs)

    @property
    def n_constants(self) -> int:
        """Number of constants ``n_c`` (the width of a row of :attr:`PlantBatch.theta`)."""
        return len(self.constants)

    def __repr__(self) -> str:
        return f"PlantClass({self.name!r}: {', '.join(self.state_names)} <- {', '.join(self.input_names)})"

    def constant(self, name: str) -> Constant:
        """The constant called ``name``.

        Parameters
        ----------
        name : str
            One of :attr:`constant_names`.

        Returns
        -------
        Constant
            Its row of the constants table.

        Raises
        ------
        ValueError
            For an unknown name (the message lists the allowed ones).
        """
        if name not in self.constant_names:
            raise ValueError(f"unknown constant {name!r} of the {self.name}; allowed: {', '.join(self.constant_names)}")
        return self.constants[self.constant_names.index(name)]

    def signal_layout(self) -> dict:
        """Plain description of the signals (stored in checkpoints, shown by ``ctxctrl plants``).

        Returns
        -------
        dict
            ``"plant"`` (the class's name), ``"states"`` and ``"inputs"`` (lists of names), ``"output"`` (its
            name) and ``"units"`` (name -> unit of every state and input).
        """
        return {
            "plant": self.name,
            "states": list(self.state_names),
            "inputs": list(self.input_names),
            "output": self.output.name,
            "units": {s.name: s.unit for s in self.states + self.inputs},
        }

    # ---- the equations, for torch and CasADi
    def columns(self, theta) -> dict:
        """The constants of ``theta`` by name, as :attr:`derivatives` takes them.

        Parameters
        ----------
        theta : torch.Tensor, numpy.ndarray or CasADi vector
            ``(..., n_c)`` constants (a CasADi vector: ``(n_c,)``), in the order of :attr:`constant_names`.

        Returns
        -------
        dict
            ``{constant name: theta[..., i]}`` (a CasADi vector: ``theta[i]``).
        """
        return {
            name: theta[..., i] if not _is_casadi(theta) else theta[i] for i, name in enumerate(self.constant_names)
        }

    def torch_step(self, x: torch.Tensor, u: torch.Tensor, theta: torch.Tensor, substeps: int = 1) -> torch.Tensor:
        """One sample of a batch of plants, ``x_k -> x_{k+1}``: RK4 with the input held over the sample.

        Differentiable; any float dtype; the same step as :meth:`casadi_step`.

        Parameters
        ----------
        x : torch.Tensor
            ``(B, n_x)`` states at sample ``k``, in the states' units.
        u : torch.Tensor
            ``(B, n_u)`` inputs, held from ``k`` to ``k + 1`` (zero-order hold), in the inputs' units.
        theta : torch.Tensor
            ``(B, n_c)`` constants (:meth:`PlantBatch.torch`).
        substeps : int
            Equal RK4 steps per sample time :attr:`ts`.

        Returns
        -------
        torch.Tensor
            ``(B, n_x)`` states at sample ``k + 1``.
        """
        th = self.columns(theta)
        us = tuple(u[..., j] for j in range(self.n_inputs))
        xs = tuple(x[..., i] for i in range(self.n_states))
        out = rk4(lambda s: self.derivatives(s, us, th), xs, self.ts / self.equation_time_unit_s, substeps)
        return torch.stack(out, dim=-1)

    @functools.lru_cache(maxsize=8)
    def casadi_step(self, substeps: int = 1):
        """The step of :meth:`torch_step` as a CasADi function, built once per ``substeps`` (cached).

        Parameters
        ----------
        substeps : int
            Equal RK4 steps per sample time :attr:`ts`.

        Returns
        -------
        casadi.Function
            ``<name>_step(x (n_x), u (n_u), theta (n_c)) -> x_next (n_x)``.
        """
        import casadi as ca

        x, u = ca.SX.sym("x", self.n_states), ca.SX.sym("u", self.n_inputs)
        theta = ca.SX.sym("theta", self.n_constants)
        th = {name: theta[i] for i, name in enumerate(self.constant_names)}
        out = rk4(
            lambda s: self.derivatives(s, tuple(u[j] for j in range(self.n_inputs)), th),
            tuple(x[i] for i in range(self.n_states)),
            self.ts / self.equation_time_unit_s,
            substeps,
        )
        return ca.Function(f"{self.name}_step", [x, u, theta], [ca.vertcat(*out)], ["x", "u", "theta"], ["x_next"])

    def saturate(self, u):
        """Clip inputs to the actuators' range, ``[low, high]`` of each input.

        Parameters
        ----------
        u : numpy.ndarray or torch.Tensor
            ``(..., n_u)`` inputs, in the inputs' units.

        Returns
        -------
        numpy.ndarray or torch.Tensor
            The clipped inputs, of the type of ``u`` (a tensor stays differentiable inside the range).
        """
        if isinstance(u, torch.Tensor):
            if torch.compiler.is_compiling():  # traced once: constants of the graph
                return u.clip(
                    torch.tensor(self.input_low, dtype=u.dtype, device=u.device),
                    torch.tensor(self.input_high, dtype=u.dtype, device=u.device),
                )
            return u.clip(*self._input_range(u.dtype, u.device))
        return np.clip(u, self.input_low, self.input_high)

    @functools.lru_cache(maxsize=None)
    def _input_range(self, dtype: torch.dtype, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
        """The input range as tensors, made once per dtype and device (at batch 1 building them would cost as
        much as clipping); normal tensors even when first asked for inside ``torch.inference_mode``."""
        with torch.inference_mode(False):
            return (
                torch.tensor(self.input_low, dtype=dtype, device=device),
                torch.tensor(self.input_high, dtype=dtype, device=device),
            )

    def physical_ok(self, x: torch.Tensor) -> torch.Tensor:
        """Which states are finite and inside every state's physical range ``(low, high]``.

        Parameters
        ----------
        x : torch.Tensor
            ``(B, n_x)`` states, in the states' units.

        Returns
        -------
        torch.Tensor
            ``(B,)`` bool, True where every state is finite and inside its range.
        """
        lo = torch.tensor(self.state_low, dtype=x.dtype, device=x.device)
        hi = torch.tensor(self.state_high, dtype=x.dtype, device=x.device)
        return torch.isfinite(x).all(-1) & (x > lo).all(-1) & (x <= hi).all(-1)

    # ---- members of the class
    def nominal_plant(self, n: int = 1) -> "PlantBatch":
        """``n`` copies of the nominal plant.

        Parameters
        ----------
        n : int
            Number of plants, >= 1.

        Returns
        -------
        PlantBatch
            ``n`` rows of :attr:`nominal`.
        """
        return PlantBatch(np.tile(self.nominal, (check_int("n (number of plants)", n), 1)), self)

    def sample_plants(
        self,
        n: int,
        perturbation: float | None = None,
        seed: int | None = None,
        only: Sequence[str] | None = None,
        levels: Mapping[str, float] | None = None,
    ) -> "PlantBatch":
        """Draw ``n`` plants of the class: each constant ``nominal * (1 + U[-p, p])``, independently.

        Parameters
        ----------
        n : int
            Number of plants, >= 1.
        perturbation : float, optional
            One half-width ``p`` for every constant, in ``[0, MAX_PERTURBATION]`` (0.05 = ±5 %); ``0`` gives
            the nominal plant. Default: the class's own levels (:attr:`perturbation_levels`).
        seed : int, optional
            Seed of a private generator: the same seed gives the same plants.
        only : sequence of str, optional
            Perturb only these constants; the others stay nominal.
        levels : mapping of str to float, optional
            Per-constant half-widths replacing the others for those constants, e.g. ``{"UA2": 0.2}`` with
            ``perturbation=0``.

        Returns
        -------
        PlantBatch
            ``n`` plants (only admissible ones where the class has :attr:`admissible`).

        Raises
        ------
        ValueError
            For a half-width outside ``[0, MAX_PERTURBATION]``, an unknown constant in ``only`` or ``levels``,
            ``only`` given as one string, or when fewer than ``n`` of ``MAX_REDRAWS * n`` drawn plants are
            admissible.
        """
        check_int("n (number of plants)", n)
        if perturbation is None:
            half = self.perturbation_levels.copy()
        else:
            half = np.full(
                self.n_constants, check_number(_FRACTION.format("perturbation"), perturbation, 0, MAX_PERTURBATION)
            )
        for name, level in (levels or {}).items():
            self.constant(name)
            half[self.constant_names.index(name)] = check_number(
                _FRACTION.format(f"level of {name}"), level, 0, MAX_PERTURBATION
            )
        if isinstance(only, str):
            raise ValueError(
                f"only must be a list of constant names, e.g. [{only!r}]; got the string {only!r}; "
                f"allowed names: {', '.join(self.constant_names)}"
            )
        if only is not None:
            for name in only:
                self.constant(name)
            half = half * np.isin(self.constant_names, list(only))
        top = float(half.max())
        if top == 0.0:
            return self.nominal_plant(n)
        # one uniform draw at the widest level, rescaled per constant: the draw of a single level is
        # exactly that of sample_plants(n, level, seed), whatever the others
        rng = random_generator(seed)  # a bad seed named, not numpy's words
        kept = np.empty((0, self.n_constants))
        for _ in range(MAX_REDRAWS):
            delta = rng.uniform(-top, top, size=(n, self.n_constants)) * (half / top)
            drawn = PlantBatch(self.nominal * (1.0 + delta), self)
            if self.admissible is None:
                return drawn
            kept = np.vstack([kept, drawn.theta[np.asarray(self.admissible(drawn), dtype=bool)]])
            if len(kept) >= n:
                return PlantBatch(kept[:n], self)
        raise ValueError(
            f"{self.name}: fewer than {n} of {MAX_REDRAWS * n} drawn plants are admissible (controllable "
            "over the set-point range inside the inputs' bounds) at these perturbation levels; use "
            "smaller levels"
        )

    # ---- rest points and initial conditions
    def operating_point(self, plants: "PlantBatch", y, **free) -> tuple[np.ndarray, np.ndarray]:
        """The state and input holding each plant's output at ``y`` at rest.

        Closed form where the class gives one (its ``operating_point``), else Newton's method on the equations.

        Parameters
        ----------
        plants : PlantBatch or array_like
            The plants (or their ``(B, n_c)`` constants).
        y : float or array_like
            Output level, one for all or ``(B,)`` [output unit].
        **free
            Values of the states a rest point leaves free (:attr:`free_states`), one for all or ``(B,)`` each,
            in their units; default their value in :attr:`x0`.

        Returns
        -------
        x : numpy.ndarray
            ``(B, n_x)`` rest states, in the states' units.
        u : numpy.ndarray
            ``(B, n_u)`` inputs holding them, in the inputs' units.

        Raises
        ------
        ValueError
            For a keyword that is not a free state, or where Newton's method finds no rest point.
        """
        unknown = sorted(set(free) - set(self.free_states))
        if unknown:
            raise ValueError(
                f"{self.name}: {unknown} are not free states of a rest point; allowed: "
                f"{sorted(self.free_states) or 'none'}"
            )
        theta = plants.theta if isinstance(plants, PlantBatch) else np.atleast_2d(plants)
        b = theta.shape[0]
        values = {
            k: np.broadcast_to(np.asarray(free.get(k, self.x0[self.state_names.index(k)]), float), (b,))
            for k in self.free_states
        }
        y = np.broadcast_to(np.asarray(y, dtype=float), (b,))
        if self._operating_point is not None:
            th = {name: theta[:, i] for i, name in enumerate(self.constant_names)}
            x, u = self._operating_point(th, y, values)
            x = np.stack(np.broadcast_arrays(*x), axis=-1).astype(float)
            u = np.stack(np.broadcast_arrays(*u), axis=-1).astype(float)
        else:
            x, u = _newton_rest_point(self, theta, y, values)
        return x, u

    def initial_conditions(self, n: int = 1) -> "InitialConditions":
        """The class's default start of ``n`` episodes: :attr:`x0`, with the nominal input holding it.

        Parameters
        ----------
        n : int
            Number of episodes, >= 1.

        Returns
        -------
        InitialConditions
            ``n`` equal rows: :attr:`x0` and, as ``u_{-1}``, :attr:`u0`.
        """
        check_int("n", n)
        return InitialConditions(np.tile(self.x0, (n, 1)), np.tile(self.u0, (n, 1)), self)

    def sample_initial_conditions(
        self, n: int, seed: int | None = None, output_range=None, **free_ranges
    ) -> "InitialConditions":
        """Random *consistent* initial conditions (curriculum stage 4): rest points of the nominal plant.

        The output is drawn uniformly in ``output_range`` (default the set-point range), each free state in
        its range (default :attr:`free_states`), and ``u_{-1}`` is the nominal input that holds the point,
        so a controller starting there starts at rest. Points whose input leaves the actuators' range (or
        whose state leaves its physical range) are redrawn.

        Parameters
        ----------
        n : int
            Number of episodes, >= 1.
        seed : int, optional
            Seed of a private generator: the same seed gives the same conditions.
        output_range : (float, float), optional
            Range of the output [output unit]; default :attr:`setpoint_range`.
        **free_ranges
            ``(low, high)`` range of a free state (:attr:`free_states`), in its unit; default the class's.

        Returns
        -------
        InitialConditions
            ``n`` rest points, each with the input that holds it as ``u_{-1}``.

        Raises
        ------
        ValueError
            For a keyword that is not a free state, a range that is not finite with ``low <= high``, or when
            100 draws of ``n`` points give fewer than ``n`` inside the ranges.
        """
        check_int("n", n)
        ranges = {self.output.name: tuple(output_range or self.setpoint_range)}
        for k, rng_ in {**self.free_states, **free_ranges}.items():
            if k not in self.free_states:
                raise ValueError(
                    f"{self.name}: {k!r} is not a free state; allowed: {sorted(self.free_states) or 'none'}"
                )
            ranges[k] = tuple(rng_)
        for k, (lo, hi) in ranges.items():
            if not (np.isfinite(lo) and np.isfinite(hi) and lo <= hi):
                raise ValueError(f"range of {k} must be (low, high) with low <= high; got {(lo, hi)}")
        rng = random_generator(seed)  # a bad seed named, not numpy's words
        nominal = self.nominal_plant(n)
        x_all, u_all = np.empty((0, self.n_states)), np.empty((0, self.n_inputs))
        for _ in range(100):
            draw = {k: rng.uniform(lo, hi, size=n) for k, (lo, hi) in ranges.items()}
            with np.errstate(all="ignore"):
                try:
                    x, u = self.operating_point(nominal, draw.pop(self.output.name), **draw)
                except ValueError:
                    continue
            ok = (
                np.all((u > self.input_low) & (u < self.input_high), axis=1)
                & np.all(np.isfinite(x), axis=1)
                & np.all((x > self.state_low) & (x <= self.state_high), axis=1)
            )
            x_all, u_all = np.vstack([x_all, x[ok]]), np.vstack([u_all, u[ok]])
            if len(x_all) >= n:
                return InitialConditions(x_all[:n], u_all[:n], self)
        raise ValueError(
            f"{self.name}: no consistent initial condition in {ranges} has its holding input inside "
            "the actuators' range"
        )

    # ---- references
    def check_reference(self, r, name: str = "reference") -> np.ndarray:
        """Check references against the output's physical range, as a ``(B, N)`` array.

        Parameters
        ----------
        r : array_like
            ``(N,)`` or ``(B, N)`` levels of the output, ``N >= 1`` [output unit].
        name : str
            What ``r`` is called in the error messages.

        Returns
        -------
        numpy.ndarray
            ``(B, N)`` float array (``(1, N)`` for one reference).

        Raises
        ------
        ValueError
            For values that are not real numbers, another shape, NaN or inf, or a level outside the output's
            range ``[low, high]``.
        """
        out = self.output
        raw = np.asarray(r)
        if raw.dtype.kind not in "iuf":  # bool, complex, strings, objects: not levels
            raise ValueError(
                f"{name} must hold real numbers (levels of {out.name} in {out.unit}); got dtype {raw.dtype}"
            )
        arr = raw.astype(float)
        if arr.ndim == 1:
            arr = arr[None]
        if arr.ndim != 2 or arr.shape[0] == 0 or arr.shape[1] == 0:
            raise ValueError(f"{name} must have shape (N,) or (B, N) with B, N >= 1; got {np.shape(r)}")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} must be finite; it holds NaN or inf")
        if np.any(arr < out.low) or np.any(arr > out.high):
            raise ValueError(
                f"{name} must lie in [{out.low:g}, {out.high:g}] {out.unit} ({out.name}); got "
                f"{arr.min():.4g} to {arr.max():.4g}"
            )
        return arr

    def desired_output(self, r, y0):
        """The desired output ``y_d`` of the class's reference model (:meth:`ReferenceModel.simulate`).

        Parameters
        ----------
        r : numpy.ndarray or torch.Tensor
            ``(B, N)`` references [output unit].
        y0 : array_like or torch.Tensor
            ``(B,)`` initial outputs [output unit]: M starts at rest there.

        Returns
        -------
        numpy.ndarray or torch.Tensor
            ``(B, N)`` desired output [output unit], of the type of ``r``.
        """
        return self.reference_model.simulate(r, y0)


def _is_casadi(a) -> bool:
    return type(a).__module__.startswith("casadi")


def _newton_rest_point(plant: PlantClass, theta: np.ndarray, y: np.ndarray, free: Mapping[str, np.ndarray]):
    """Rest points by damped Newton (least norm where underdetermined) on ``derivatives = 0``, unknowns the
    states other than the output and the free ones, and the inputs; started at the nominal rest point."""
    fixed = {plant.output_index: y, **{plant.state_names.index(k): v for k, v in free.items()}}
    unknown_x = [i for i in range(plant.n_states) if i not in fixed]
    b = theta.shape[0]
    th = {name: torch.tensor(theta[:, i], dtype=torch.float64) for i, name in enumerate(plant.constant_names)}
    z = torch.tensor(
        np.hstack(
            [
                np.tile(plant.x0[unknown_x], (b, 1)),
                np.tile(getattr(plant, "u0", (plant.input_low + plant.input_high) / 2), (b, 1)),
            ]
        )
    )
    scale = torch.tensor(
        [plant.states[i].scale for i in unknown_x] + [s.scale for s in plant.inputs], dtype=torch.float64
    )

    def residual(zb):  # zb (B, n_unknown) scaled
        zz = zb * scale
        xs, k = [], 0
        for i in range(plant.n_states):
            if i in fixed:
                xs.append(torch.tensor(np.array(fixed[i], dtype=float)))  # a copy: fixed values may be read-only views
            else:
                xs.append(zz[:, k])
                k += 1
        us = tuple(zz[:, len(unknown_x) + j] for j in range(plant.n_inputs))
        dx = plant.derivatives(tuple(xs), us, th)
        return torch.stack([d / plant.states[i].scale for i, d in enumerate(dx)], dim=-1)

    zb = z / scale
    for _ in range(50):
        res = residual(zb)
        if float(res.abs().max()) < 1e-12:
            break
        jac = _batched_jacobian(residual, zb)  # (B, n_x, n_unknown)
        zb = zb + (torch.linalg.pinv(jac) @ -res[..., None])[..., 0]  # least norm where underdetermined
    res = residual(zb)
    if not bool(torch.isfinite(res).all()) or float(res.abs().max()) > 1e-6:
        raise ValueError(
            f"{plant.name}: no rest point found for output {y.min():.4g}..{y.max():.4g} "
            f"{plant.output.unit} (Newton's method did not converge)"
        )
    zz = (zb * scale).numpy()
    x = np.empty((b, plant.n_states))
    for i, v in fixed.items():
        x[:, i] = v
    x[:, unknown_x] = zz[:, : len(unknown_x)]
    return x, zz[:, len(unknown_x) :]


def _batched_jacobian(f, z: torch.Tensor) -> torch.Tensor:
    """``(B, m, n)`` Jacobians of a row-wise function ``f (B, n) -> (B, m)``."""
    z = z.detach().requires_grad_(True)
    out = f(z)
    rows = [torch.autograd.grad(out[:, i].sum(), z, retain_graph=True)[0] for i in range(out.shape[1])]
    return torch.stack(rows, dim=1).detach()


def _check_finite(name: str, value: np.ndarray) -> None:
    if not np.all(np.isfinite(value)):
        raise ValueError(f"{name} must be finite; got NaN or inf in {value!r}")


def _no_class_names() -> tuple[str, ...]:
    return ()


#: the names of the known classes, for :func:`require`'s message: :mod:`ctxctrl.plants` (the registry, which sits
#: above this module and imports it) sets it to its ``names``
class_names: Callable[[], tuple[str, ...]] = _no_class_names


def require(plant, what: str) -> PlantClass:
    """Return ``plant`` if it is a :class:`PlantClass`; below the edge a class travels as the object, never as a
    name or None (no lookup here, no default class).

    Parameters
    ----------
    plant : PlantClass
        The class the caller got from :func:`ctxctrl.plants.get` (the command line, the dashboard, a config) or
        from an object it already holds (a :class:`PlantBatch`, a Trajectory, a checkpoint).
    what : str
        What needs it, for the message (e.g. ``"check_reference"``).

    Raises
    ------
    TypeError
        If ``plant`` is None, a name or anything else; the message names the known classes and the lookup.

    Examples
    --------
    >>> from ctxctrl.plants import get
    >>> require(get("cstr"), "an example").name
    'cstr'
    """
    if isinstance(plant, PlantClass):
        return plant
    raise TypeError(
        f"{what} takes the plant class as a PlantClass object, got {str(plant)[:100]!r}: turn a name or file into "
        f"one with ctxctrl.plants.get(...) (known: {', '.join(class_names())})"
    )


#: stands for a missing ``plant`` argument (required: no class is meant by default), so that the message says what
#: to pass rather than Python's bare "missing argument"
_REQUIRED = "<no class given>"


@dataclass(frozen=True)
class PlantBatch:
    """A batch of plants of one class, one row of its constants each.

    Parameters
    ----------
    theta : array_like
        ``(B, n_c)`` constants (or one plant's ``(n_c,)``), in the units and order of the class's table
        (:attr:`PlantClass.constant_names`); each keeps the sign of its nominal value.
    plant : PlantClass
        The class, required (``ctxctrl.plants.get(name)`` turns a name or file into one).

    Raises
    ------
    TypeError
        If ``plant`` is missing or not a :class:`PlantClass` (a name, None).
    ValueError
        For a wrong shape, a non-finite constant, or one whose sign differs from its nominal value's.

    Examples
    --------
    >>> from ctxctrl.plants import get
    >>> cstr = get("cstr")
    >>> len(PlantBatch(cstr.nominal, cstr))
    1
    """

    theta: np.ndarray  #: (B, n_c) constants in the units of the class's table
    plant: PlantClass = field(default=_REQUIRED)  #: the class (required)

    def __post_init__(self):
        plant = require(self.plant, "PlantBatch(theta, plant)")
        theta = np.array(self.theta, dtype=float)
        if theta.ndim == 1:
            theta = theta[None]
        nc = plant.n_constants
        if theta.ndim != 2 or theta.shape[1] != nc or theta.shape[0] == 0:
            raise ValueError(
                f"theta must have shape (B, {nc}) with B >= 1 for the {plant.name}; got {np.shape(self.theta)}"
            )
        _check_finite("theta", theta)
        bad = np.sign(theta) != np.sign(plant.nominal)
        if np.any(bad):
            raise ValueError(
                f"every constant of the {plant.name} must keep the sign of its nominal value (and be "
                f"nonzero); got other values in rows {sorted({int(i) for i in np.nonzero(bad)[0]})}"
            )
        theta.setflags(write=False)
        object.__setattr__(self, "theta", theta)

    def __len__(self) -> int:
        return self.theta.shape[0]

    def __getitem__(self, index) -> "PlantBatch":
        return PlantBatch(self.theta[np.atleast_1d(np.arange(len(self))[index])], self.plant)

    def torch(self, dtype=torch.float64, device=None) -> torch.Tensor:
        """The constants as a tensor.

        Parameters
        ----------
        dtype : torch.dtype
            Its dtype.
        device : torch.device or str, optional
            Its device; default torch's default device.

        Returns
        -------
        torch.Tensor
            ``(B, n_c)`` copy of :attr:`theta`.
        """
        return torch.tensor(self.theta, dtype=dtype, device=device)

    def relative_deviation(self) -> np.ndarray:
        """The relative deviation of each constant from its nominal value.

        Returns
        -------
        numpy.ndarray
            ``(B, n_c)`` ``theta / nominal - 1`` (0.05: 5 % above nominal).
        """
        return self.theta / self.plant.nominal - 1.0

    def steady_state_input(self, y, **free) -> np.ndarray:
        """The inputs holding each plant's output at ``y`` at rest (:meth:`PlantClass.operating_point`).

        Parameters
        ----------
        y : float or array_like
            Output level, one for all or ``(B,)`` [output unit].
        **free
            Values of the class's free states (:attr:`PlantClass.free_states`), in their units.

        Returns
        -------
        numpy.ndarray
            ``(B, n_u)`` inputs, in the inputs' units.
        """
        return self.plant.operating_point(self, y, **free)[1]

    def to_frame(self):
        """The constants as a table.

        Returns
        -------
        pandas.DataFrame
            One row per plant (index ``plant``), one column ``name [unit]`` per constant.
        """
        import pandas as pd

        frame = pd.DataFrame(self.theta, columns=[f"{c.name} [{c.unit}]" for c in self.plant.constants])
        frame.index.name = "plant"
        return frame


@dataclass(frozen=True)
class InitialConditions:
    """Initial states and previous inputs of a batch of episodes of one plant class.

    Parameters
    ----------
    x0 : array_like
        ``(B, n_x)`` initial states, in the states' units, inside their physical range.
    u_prev : array_like
        ``(B, n_u)`` inputs before the first sample, ``u_{-1}``, in the inputs' units and range.
    plant : PlantClass
        The class, required (``ctxctrl.plants.get(name)`` turns a name or file into one).

    Raises
    ------
    TypeError
        If ``plant`` is missing or not a :class:`PlantClass` (a name, None).
    ValueError
        For wrong shapes, non-finite values, or a state or input outside its range (the message names the
        ranges).
    """

    x0: np.ndarray  #: (B, n_x) initial state, in the states' units
    u_prev: np.ndarray  #: (B, n_u) input before the first sample, u_{-1}
    plant: PlantClass = field(default=_REQUIRED)  #: the class (required)

    def __post_init__(self):
        plant = require(self.plant, "InitialConditions(x0, u_prev, plant)")
        x0 = np.atleast_2d(np.asarray(self.x0, dtype=float))
        u_prev = np.atleast_2d(np.asarray(self.u_prev, dtype=float))
        if x0.shape[1:] != (plant.n_states,) or u_prev.shape != (x0.shape[0], plant.n_inputs):
            raise ValueError(
                f"x0 and u_prev must have shapes (B, {plant.n_states}) and (B, {plant.n_inputs}) for "
                f"the {plant.name}; got {x0.shape} and {u_prev.shape}"
            )
        _check_finite("x0", x0)
        _check_finite("u_prev", u_prev)
        if np.any(x0 <= plant.state_low) or np.any(x0 > plant.state_high):
            ranges = ", ".join(f"{s.name} in ({s.low:g}, {s.high:g}] {s.unit}" for s in plant.states)
            raise ValueError(f"initial states must lie in their physical range: {ranges}")
        if np.any(u_prev < plant.input_low) or np.any(u_prev > plant.input_high):
            ranges = ", ".join(f"{s.name} in [{s.low:g}, {s.high:g}] {s.unit}" for s in plant.inputs)
            raise ValueError(f"u_prev must lie in the inputs' range: {ranges}")
        object.__setattr__(self, "x0", x0)
        object.__setattr__(self, "u_prev", u_prev)

    def __len__(self) -> int:
        return self.x0.shape[0]

    def broadcast(self, n: int) -> "InitialConditions":
        """The same conditions for ``n`` episodes.

        Parameters
        ----------
        n : int
            Number of episodes.

        Returns
        -------
        InitialConditions
            ``self`` if it has ``n`` rows, else its one row repeated ``n`` times.

        Raises
        ------
        ValueError
            If it has neither one row nor ``n``.
        """
        if len(self) == n:
            return self
        if len(self) != 1:
            raise ValueError(f"initial conditions for {len(self)} episodes cannot serve a batch of {n}")
        return InitialConditions(np.repeat(self.x0, n, 0), np.repeat(self.u_prev, n, 0), self.plant)
