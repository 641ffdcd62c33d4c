"""A plant class's equations as steps: the one right-hand side (:attr:`PlantClass.derivatives`) integrated by
the same RK4 (:func:`rk4`) into the batched, differentiable torch step and the CasADi step, and the inputs'
saturation and the states' physical range on either side.

:class:`ClassEquations` holds these methods of :class:`~ctxctrl.plants.PlantClass` (which inherits them); they
read the class's signals and constants (:class:`~ctxctrl.plants.description.ClassDescription`).
"""

from __future__ import annotations

import functools

import numpy as np
import torch

__all__ = ["ClassEquations", "rk4"]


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


def _is_casadi(a) -> bool:
    return type(a).__module__.startswith("casadi")


class ClassEquations:
    """The torch and CasADi steps of a plant class, its inputs' saturation and its states' range check (methods
    of :class:`~ctxctrl.plants.PlantClass`)."""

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
