"""Rest points of a plant class without a closed form: damped Newton on its equations (least norm where the
rest point is underdetermined), with the batched Jacobians it needs. :meth:`PlantClass.operating_point` uses it
where the class gives no ``operating_point`` of its own.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np
import torch


def _newton_rest_point(plant, theta: np.ndarray, y: np.ndarray, free: Mapping[str, np.ndarray]):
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
