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

This module holds the class's constructor and what makes its members (:meth:`PlantClass.sample_plants`, the
rest points, the initial conditions) together with the objects they make (:class:`PlantBatch` and
:class:`InitialConditions` check their class with :func:`require`, so they and the class live in one module);
:class:`PlantClass` inherits the rest: its checked description (:mod:`ctxctrl.plants.description`), its torch
and CasADi steps (:mod:`ctxctrl.plants.equations`) and its tracking task (:mod:`ctxctrl.plants.tracking`). The
rows of its tables are in :mod:`ctxctrl.plants.signals`, its noise and controller defaults in
:mod:`ctxctrl.plants.defaults`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Mapping, Sequence

import numpy as np
import torch

from .defaults import ControllerDefaults, Noise
from .description import ClassDescription
from .equations import ClassEquations
from .reference_model import ReferenceModel
from .rest_points import _newton_rest_point
from .signals import FRACTION, MAX_PERTURBATION, Constant, Signal
from .tracking import ClassTracking
from ..core.validation import check_int, check_number, random_generator

__all__ = ["PlantClass", "PlantBatch", "InitialConditions", "require"]

MAX_REDRAWS = 50  #: batches a sampler draws before it gives up finding enough admissible plants


class PlantClass(ClassDescription, ClassEquations, ClassTracking):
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

    def __repr__(self) -> str:
        return f"PlantClass({self.name!r}: {', '.join(self.state_names)} <- {', '.join(self.input_names)})"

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
                self.n_constants, check_number(FRACTION.format("perturbation"), perturbation, 0, MAX_PERTURBATION)
            )
        for name, level in (levels or {}).items():
            self.constant(name)
            half[self.constant_names.index(name)] = check_number(
                FRACTION.format(f"level of {name}"), level, 0, MAX_PERTURBATION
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
