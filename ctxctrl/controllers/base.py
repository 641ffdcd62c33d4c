"""The one controller interface every controller of ctxctrl implements.

The closed-loop runner calls, for a batch of ``B`` episodes::

    controller.reset(B, u_prev=u_prev, plants=plants)   # once per batch
    u_k = controller.step(r_k, y_k, u_prev=u_applied, x=x_k)  # every sample

``r_k`` and ``y_k`` are ``(B,)`` arrays in the plant class's output unit, ``u_k`` a ``(B, n_u)`` array of its
inputs: the commanded input, which the runner saturates to the inputs' range before the plant gets it; ``u_prev``
is the input the plant actually received at ``k - 1`` (after saturation), so no controller re-clamps
(called by hand without it, a controller takes its own last output, saturated, as applied).
``u_prev`` (the input before the first sample), ``plants`` (the true constants) and ``x`` (the true state)
are information the runner offers; a controller uses only what it is entitled to. The contextual controller
and the PID use ``u_prev`` only; the oracle NMPC uses all three, which is what makes it an oracle.

A controller belongs to one plant class (``self.plant``, default `plants.DEFAULT`): :meth:`Controller.reset`
refuses plants of another class with a clear error.
"""

from __future__ import annotations

import numpy as np

from .. import plants as _plants
from ..plants import InitialConditions, PlantBatch
from ..core.validation import MAX_SIZE, check_int

__all__ = ["Controller", "ConstantInput", "Handover"]


class Controller:
    """Base class of every controller: one ``reset`` / ``step`` interface for the closed loop.

    It stores the plant class, the batch size and ``u_prev``; a subclass implements :meth:`step` (and extends
    :meth:`reset` when it keeps state). Set ``plant`` (a :class:`~ctxctrl.plants.PlantClass`) for a controller
    made for one class; None runs any class, that of the plants it is reset with.

    See Also
    --------
    ctxctrl.closed_loop : Runs a controller on a batch of plants.
    """

    name: str = "controller"
    plant = None  #: the PlantClass it controls (None: any class, that of the plants it is reset with)

    @property
    def plant_class(self):
        """The plant class of the current episodes (before any reset: the controller's own).

        Raises
        ------
        ValueError
            For a controller of any class (``plant`` None) not yet reset with plants: it has no class yet.
        """
        cls = getattr(self, "_episode_plant", None) or self.plant
        if cls is None:
            raise ValueError(
                f"{self.name} runs any plant class and has none yet: reset it with plants=<a PlantBatch> (or "
                "give the controller its class) first"
            )
        return _plants.require(cls, f"{type(self).__name__}.plant")

    def reset(self, batch_size: int, *, u_prev=None, plants=None) -> None:
        """Start ``batch_size`` new episodes.

        Parameters
        ----------
        batch_size : int
            Number of episodes ``B``, in ``[1, MAX_SIZE["batch_size"]]``.
        u_prev : array_like, optional
            ``(B, n_u)`` (or ``(n_u,)``) input before the first sample, in the inputs' units and range;
            default the class's nominal input (:meth:`PlantClass.initial_conditions`).
        plants : PlantBatch, optional
            The plants the episodes run on (an oracle reads their constants); their class is the episodes'.

        Raises
        ------
        ValueError
            For a batch size out of range, plants of another class than the controller's own, or ``u_prev`` of
            a wrong width, not finite or outside the inputs' range.
        """
        check_int("batch_size", batch_size, 1, MAX_SIZE["batch_size"])
        own = None if self.plant is None else _plants.require(self.plant, f"{type(self).__name__}.plant")
        if isinstance(plants, PlantBatch):
            if own is not None and plants.plant is not own:
                raise ValueError(
                    f"{self.name} controls the {own.name}; it cannot run plants of the {plants.plant.name}"
                )
            own = plants.plant
        self._episode_plant = own
        cls = self.plant_class
        if u_prev is None:
            u_prev = cls.initial_conditions(batch_size).u_prev
        u_prev = np.asarray(u_prev, dtype=float)
        if u_prev.shape[-1:] != (cls.n_inputs,):
            raise ValueError(
                f"{self.name}: u_prev must have {cls.n_inputs} columns ({', '.join(cls.input_names)}); "
                f"got shape {u_prev.shape}"
            )
        u_prev = np.broadcast_to(u_prev, (batch_size, cls.n_inputs)).copy()
        InitialConditions(np.tile(cls.x0, (batch_size, 1)), u_prev, cls)  # validates range and finiteness
        self.batch_size = int(batch_size)
        self.u_prev = u_prev

    def step(self, r, y, *, u_prev=None, x=None) -> np.ndarray:
        """Compute the next input from the reference and the measured output.

        Parameters
        ----------
        r : array_like
            ``(B,)`` reference at this sample [output unit].
        y : array_like
            ``(B,)`` measured output [output unit].
        u_prev : array_like, optional
            ``(B, n_u)`` input applied at the previous sample, after saturation (the runner passes it).
        x : array_like, optional
            ``(B, n_x)`` true state (the runner passes it; only an oracle reads it).

        Returns
        -------
        numpy.ndarray
            ``(B, n_u)`` input, in the inputs' units (the runner saturates it to their range).

        Raises
        ------
        NotImplementedError
            On the base class: every controller implements it.
        RuntimeError
            In every controller of ctxctrl, when called before :meth:`reset`.
        ValueError
            In every controller of ctxctrl, for ``r`` or ``y`` that is not a finite ``(B,)`` array.
        """
        raise NotImplementedError

    def _check_step(self, r, y) -> tuple[np.ndarray, np.ndarray]:
        if not hasattr(self, "batch_size"):
            raise RuntimeError(f"{self.name}: call reset(batch_size) before step()")
        r = np.asarray(r, dtype=float).reshape(-1)
        y = np.asarray(y, dtype=float).reshape(-1)
        if r.shape != (self.batch_size,) or y.shape != (self.batch_size,):
            raise ValueError(f"{self.name}: r and y must have shape ({self.batch_size},); got {r.shape}, {y.shape}")
        if not (np.isfinite(r).all() and np.isfinite(y).all()):
            raise ValueError(f"{self.name}: r and y must be finite")
        return r, y


class ConstantInput(Controller):
    """Hold the input at ``u_prev`` (open loop at the operating point): the do-nothing baseline.

    Examples
    --------
    >>> import numpy as np
    >>> from ctxctrl import nominal_plant
    >>> c = ConstantInput()  # any class: that of the plants it is reset with
    >>> c.reset(2, u_prev=[[300.0], [301.5]], plants=nominal_plant(2, plant="cstr"))
    >>> c.step(np.zeros(2), np.zeros(2)).tolist()
    [[300.0], [301.5]]
    """

    name = "constant input"

    def step(self, r, y, *, u_prev=None, x=None) -> np.ndarray:
        """Hold each episode's input at its ``u_prev`` of :meth:`reset`.

        Parameters
        ----------
        r : array_like
            ``(B,)`` reference at this sample [output unit].
        y : array_like
            ``(B,)`` measured output [output unit].
        u_prev : array_like, optional
            Ignored: the input stays at the one before the first sample.
        x : array_like, optional
            Ignored.

        Returns
        -------
        numpy.ndarray
            ``(B, n_u)`` copy of the input before the first sample, in the inputs' units.
        """
        self._check_step(r, y)
        return self.u_prev.copy()


class Handover(Controller):
    """Switch from one controller to another at a fixed sample.

    ``first`` runs the first ``at`` samples, ``then`` from sample ``at`` on (e.g. from a controller that does
    not know the plant to an oracle). Both are reset with the same information; ``then`` is stepped at every
    sample with the input the plant actually received (called by hand without ``u_prev``: the last input,
    saturated), so it takes over with its state (estimate, integrator, context) up to date; ``first`` is not
    stepped after the handover.

    Parameters
    ----------
    first : Controller
        The controller of samples ``0 .. at - 1``.
    then : Controller
        The controller from sample ``at`` on.
    at : int
        The sample of the handover [samples], in ``[0, MAX_SIZE["episode_length"]]``.
    name : str, optional
        Default ``"<first>, then <then> from sample <at>"`` (a count: its time is ``at`` times the class's ``ts``).

    Raises
    ------
    ValueError
        If ``first`` or ``then`` has no ``reset`` and ``step``, or ``at`` is out of range.
    """

    def __init__(self, first: Controller, then: Controller, at: int = 1, name: str | None = None):
        for label, c in (("first", first), ("then", then)):
            if not (callable(getattr(c, "reset", None)) and callable(getattr(c, "step", None))):
                raise ValueError(f"Handover: {label} must be a controller (reset and step); got {c!r}")
        self.first, self.then = first, then
        self.at = check_int("at (the sample the handover happens at)", at, 0, MAX_SIZE["episode_length"])
        self.name = name or f"{first.name}, then {then.name} from sample {self.at}"

    def reset(self, batch_size: int, *, u_prev=None, plants=None) -> None:
        """Start ``batch_size`` episodes of both controllers, each reset with the same information.

        Parameters
        ----------
        batch_size : int
            Number of episodes ``B``, in ``[1, MAX_SIZE["batch_size"]]``.
        u_prev : array_like, optional
            ``(B, n_u)`` (or ``(n_u,)``) input before the first sample, in the inputs' units and range; default
            the class's nominal input.
        plants : PlantBatch, optional
            The plants the episodes run on, passed to both controllers.
        """
        super().reset(batch_size, u_prev=u_prev, plants=plants)
        for c in (self.first, self.then):
            c.reset(batch_size, u_prev=self.u_prev, plants=plants)
        self.k = 0
        self._u_applied = self.u_prev

    def step(self, r, y, *, u_prev=None, x=None) -> np.ndarray:
        """The input of ``first`` before sample ``at``, that of ``then`` from ``at`` on (``then`` steps every sample).

        Parameters
        ----------
        r : array_like
            ``(B,)`` reference at this sample [output unit].
        y : array_like
            ``(B,)`` measured output [output unit].
        u_prev : array_like, optional
            ``(B, n_u)`` input applied at the previous sample, after saturation, passed to both controllers;
            default the last output, saturated.
        x : array_like, optional
            ``(B, n_x)`` true state, passed to both controllers.

        Returns
        -------
        numpy.ndarray
            ``(B, n_u)`` input, in the inputs' units.
        """
        r, y = self._check_step(r, y)
        applied = (
            self._u_applied
            if u_prev is None
            else np.reshape(np.asarray(u_prev, dtype=float), (-1, self.plant_class.n_inputs))
        )
        u = self.then.step(r, y, u_prev=applied, x=x)
        if self.k < self.at:
            u = self.first.step(r, y, u_prev=applied, x=x)
        self.k += 1
        u = np.asarray(u, dtype=float)
        self._u_applied = self.plant_class.saturate(u)
        return u
