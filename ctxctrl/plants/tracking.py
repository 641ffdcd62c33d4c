"""A plant class's tracking task: references checked against the output's physical range, and the desired
output of the class's reference model.

:class:`ClassTracking` holds these methods of :class:`~ctxctrl.plants.PlantClass` (which inherits them).
"""

from __future__ import annotations

import numpy as np

__all__ = ["ClassTracking"]


class ClassTracking:
    """References of a plant class's output and its reference model's ``y_d`` (methods of
    :class:`~ctxctrl.plants.PlantClass`)."""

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
