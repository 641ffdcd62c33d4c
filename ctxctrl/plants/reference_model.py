"""The reference model M that the closed loop must match: one first-order recursion, for every consumer.

``x+ = a x + b r``, ``y_d = c x + d r``. :meth:`ReferenceModel.step` is the recursion; the desired output of
a whole episode (:meth:`~ReferenceModel.simulate`), its inverse (:meth:`~ReferenceModel.invert`, VRFT's
``M^{-1}``) and the NMPC's prediction over its horizon (:meth:`~ReferenceModel.predict`) all run it.

Initial state (a documented choice; the paper's ``x^M_0 <- x_0`` is ambiguous): ``x^M_0`` is M's steady
state for a constant reference equal to the initial output, so ``y_d`` starts at the plant's initial output
instead of jumping. With direct feed-through (``d > 0``) ``y_d`` moves at once by ``d Δr`` at every reference
step, and no controller of a plant without feed-through can follow in that sample.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

__all__ = ["ReferenceModel"]


@dataclass(frozen=True)
class ReferenceModel:
    """First-order discrete reference model ``x+ = a x + b r, y_d = c x + d r`` (output units).

    Build it with :meth:`tustin`; the paper prints its M's coefficients rounded to four digits (0.4286,
    0.7143, 0.5669, 0.2914), whose DC gain is 1.000075 instead of 1; :meth:`tustin` keeps the exact values.

    Parameters
    ----------
    a, b, c, d : float
        The state-space coefficients (dimensionless: the state is in the output's unit, scaled by
        :attr:`state_per_output`).

    Examples
    --------
    >>> import numpy as np
    >>> m = ReferenceModel.tustin(0.4, 1.0, 1.0)  # (0.4 s + 1) / (s + 1) at Ts = 1 s
    >>> np.round(m.simulate(np.ones((1, 3)), np.zeros(1)), 4).tolist()
    [[0.6, 0.8667, 0.9556]]
    """

    a: float
    b: float
    c: float
    d: float

    @classmethod
    def tustin(cls, tau_num: float, tau_den: float, ts: float) -> "ReferenceModel":
        """Tustin discretisation of ``(tau_num s + 1) / (tau_den s + 1)`` at the sample time ``ts``.

        The state realisation is the paper's: ``b = 2 tau_den / (2 tau_den + ts)``.

        Parameters
        ----------
        tau_num : float
            Time constant of the numerator [s], >= 0.
        tau_den : float
            Time constant of the denominator [s], > 0.
        ts : float
            Sample time [s], > 0.

        Returns
        -------
        ReferenceModel
            The exact (unrounded) coefficients.

        Raises
        ------
        ValueError
            For a negative ``tau_num``, or a ``tau_den`` or ``ts`` that is not positive.
        """
        if not (tau_num >= 0 and tau_den > 0 and ts > 0):
            raise ValueError("need tau_num >= 0 s, tau_den > 0 s and ts > 0 s")
        n, m = 2 * tau_num / ts, 2 * tau_den / ts
        a = (m - 1) / (m + 1)
        d = (n + 1) / (m + 1)
        b = m / (m + 1)
        c = ((1 - n) / (m + 1) + d * a) / b
        return cls(a, b, c, d)

    @property
    def state_per_output(self) -> float:
        """Steady-state ``x / y_d`` for a constant reference (1.25 for the paper's M)."""
        dc_gain = self.c * self.b / (1.0 - self.a) + self.d
        return self.b / (1.0 - self.a) / dc_gain

    def initial_state(self, y0):
        """M's state at rest at the output ``y0``: ``state_per_output * y0``.

        Parameters
        ----------
        y0 : float, numpy.ndarray or torch.Tensor
            Output level(s) [output unit].

        Returns
        -------
        float, numpy.ndarray or torch.Tensor
            The state, of the type and shape of ``y0``.
        """
        return self.state_per_output * y0

    def step(self, x, r):
        """One sample of the recursion: ``y_d = c x + d r``, ``x_next = a x + b r``.

        Parameters
        ----------
        x : float, numpy.ndarray or torch.Tensor
            M's state at this sample (:meth:`initial_state` at the start).
        r : float, numpy.ndarray or torch.Tensor
            Reference at this sample [output unit], of the shape of ``x``.

        Returns
        -------
        y_d : float, numpy.ndarray or torch.Tensor
            Desired output at this sample [output unit].
        x_next : float, numpy.ndarray or torch.Tensor
            M's state at the next sample.
        """
        return self.c * x + self.d * r, self.a * x + self.b * r

    def simulate(self, r, y0):
        """Desired output of whole episodes: the recursion from M at rest at ``y0``.

        Parameters
        ----------
        r : array_like or torch.Tensor
            ``(B, N)`` references [output unit].
        y0 : float, array_like or torch.Tensor
            ``(B,)`` initial outputs (or one for all) [output unit].

        Returns
        -------
        numpy.ndarray or torch.Tensor
            ``(B, N)`` desired output ``y_d`` [output unit]: numpy for an array ``r``, a tensor (differentiable)
            for a tensor.
        """
        is_numpy = not isinstance(r, torch.Tensor)
        rt = torch.tensor(np.asarray(r, dtype=float)) if is_numpy else r
        x = self.initial_state(torch.as_tensor(y0, dtype=rt.dtype, device=rt.device) * torch.ones_like(rt[..., 0]))
        out = []
        for k in range(rt.shape[-1]):
            y_d, x = self.step(x, rt[..., k])
            out.append(y_d)
        yd = torch.stack(out, dim=-1)
        return yd.numpy() if is_numpy else yd

    def invert(self, y_d, y0):
        """Virtual reference under which M would output ``y_d`` (VRFT's ``M^{-1}``; needs ``d != 0``).

        Starts M at the same state as :meth:`simulate` does, so ``simulate(invert(y, y0), y0) == y``.

        Parameters
        ----------
        y_d : array_like or torch.Tensor
            ``(B, N)`` desired output [output unit].
        y0 : float, array_like or torch.Tensor
            ``(B,)`` initial outputs (or one for all) [output unit].

        Returns
        -------
        numpy.ndarray or torch.Tensor
            ``(B, N)`` references [output unit], of the type of ``y_d``.
        """
        is_numpy = not isinstance(y_d, torch.Tensor)
        yt = torch.tensor(np.asarray(y_d, dtype=float)) if is_numpy else y_d
        x = self.initial_state(torch.as_tensor(y0, dtype=yt.dtype, device=yt.device) * torch.ones_like(yt[..., 0]))
        out = []
        for k in range(yt.shape[-1]):
            r = (yt[..., k] - self.c * x) / self.d
            out.append(r)
            _, x = self.step(x, r)
        r = torch.stack(out, dim=-1)
        return r.numpy() if is_numpy else r

    def predict(self, state: float, r_future) -> np.ndarray:
        """M's output one to ``N = len(r_future) - 1`` samples ahead of its current state.

        ``y_d_{k+j} = c x_{k+j} + d r_{k+j}`` for ``j = 1 .. N`` (``r_k`` moves the state to ``x_{k+1}``).

        Parameters
        ----------
        state : float
            M's state ``x_k`` of one episode.
        r_future : array_like
            ``(N + 1,)`` references ``r_k, r_{k+1} .. r_{k+N}`` [output unit].

        Returns
        -------
        numpy.ndarray
            ``(N,)`` desired outputs ``y_d_{k+1} .. y_d_{k+N}`` [output unit].
        """
        out = np.empty(len(r_future) - 1)
        x = state
        for j in range(1, len(r_future)):
            _, x = self.step(x, r_future[j - 1])
            out[j - 1] = self.step(x, r_future[j])[0]
        return out
