"""Flow matching in latent space (``docs/design.md#conventions``, paper Eq. 4 and App. B.2).

Time runs from noise to data: ``t = 0`` is noise ``eps``, ``t = 1`` is data ``z*``.

    z_t = (1 - t) * eps + t * z*          (interpolate)
    v*  = z* - eps                        (velocity_target)
    dz/dt = v(z, t),  z(0) = eps  ->  z(1)  (integrate)

Other code bases (pi0-style action heads) run time the other way; this kit does not.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

METHODS = ("euler", "midpoint", "heun")


def _broadcast_time(t: Tensor | float, like: Tensor) -> Tensor:
    """``t`` as a tensor of shape ``(B, 1, ..., 1)`` broadcasting against ``like`` (B, ...)."""
    t = torch.as_tensor(t, dtype=like.dtype, device=like.device)
    if t.dim() == 0:
        return t
    if t.shape[0] != like.shape[0]:
        raise ValueError(f"t has {t.shape[0]} entries for a batch of {like.shape[0]}")
    return t.reshape(-1, *([1] * (like.dim() - 1)))


def interpolate(noise: Tensor, data: Tensor, t: Tensor | float) -> Tensor:
    """``z_t = (1 - t) * noise + t * data``; ``t`` is a scalar or ``(B,)``."""
    if noise.shape != data.shape:
        raise ValueError(f"noise {tuple(noise.shape)} and data {tuple(data.shape)} differ in shape")
    t = _broadcast_time(t, data)
    return (1 - t) * noise + t * data


def velocity_target(noise: Tensor, data: Tensor) -> Tensor:
    """``v* = data - noise``, the (constant in t) velocity of the straight path."""
    if noise.shape != data.shape:
        raise ValueError(f"noise {tuple(noise.shape)} and data {tuple(data.shape)} differ in shape")
    return data - noise


VelocityFn = Callable[[Tensor, Tensor], Tensor]


def integrate(velocity_fn: VelocityFn, noise: Tensor, steps: int, method: str = "euler",
              return_trajectory: bool = False) -> Tensor:
    """Integrate ``dz/dt = velocity_fn(z, t)`` from ``t = 0`` (``z = noise``) to ``t = 1``.

    velocity_fn(z (B, ...), t (B,)) -> (B, ...). ``steps`` uniform steps of size ``1/steps``;
    ``euler`` uses one evaluation a step, ``midpoint`` and ``heun`` two (second order).
    Returns ``z(1)`` of shape ``noise.shape``, or with ``return_trajectory`` the states at
    ``t = 0, 1/steps, ..., 1``: ``(steps + 1, *noise.shape)``.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise ValueError(f"steps must be a positive integer, got {steps!r}")
    B = noise.shape[0]
    h = 1.0 / steps
    z = noise
    traj = [z] if return_trajectory else None

    def time(value: float) -> Tensor:
        return torch.full((B,), value, dtype=noise.dtype, device=noise.device)  # (B,)

    for k in range(steps):
        t0 = k * h
        v0 = velocity_fn(z, time(t0))
        if method == "euler":
            z = z + h * v0
        elif method == "midpoint":
            z = z + h * velocity_fn(z + 0.5 * h * v0, time(t0 + 0.5 * h))
        else:  # heun: trapezoid of the slopes at both ends of the Euler step
            v1 = velocity_fn(z + h * v0, time(t0 + h))
            z = z + 0.5 * h * (v0 + v1)
        if traj is not None:
            traj.append(z)
    return torch.stack(traj) if traj is not None else z
