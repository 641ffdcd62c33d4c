"""A plant class's defaults beside its equations: the noise of its simulations (:class:`Noise`) and how its
controllers are scaled and started (:class:`ControllerDefaults`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.validation import check_number

__all__ = ["Noise", "ControllerDefaults"]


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
