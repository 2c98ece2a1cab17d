"""Stateless flow-matching math (paper, DARF: ``z_t = (1 - t) eps + t r``, ``v* = r - eps``).

``t`` tensors broadcast over the trailing ``(T, 2)`` of the trajectories: a ``t`` of shape
``(B, M)`` goes with trajectories ``(B, M, T, 2)``.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

__all__ = ["euler_integrate", "interpolate", "sample_noise", "sample_time", "target_velocity"]


def _gen_device(generator: torch.Generator | None) -> torch.device:
    return generator.device if generator is not None else torch.device("cpu")


def sample_time(shape: tuple[int, ...], device: torch.device | str = "cpu",
                generator: torch.Generator | None = None) -> torch.Tensor:
    """``t ~ U(0, 1)`` of ``shape`` (drawn on the generator's device, moved to ``device``)."""
    return torch.rand(shape, generator=generator, device=_gen_device(generator)).to(device)


def sample_noise(shape: tuple[int, ...], device: torch.device | str = "cpu",
                 generator: torch.Generator | None = None) -> torch.Tensor:
    """``eps ~ N(0, I)`` of ``shape``."""
    return torch.randn(shape, generator=generator, device=_gen_device(generator)).to(device)


def _bt(t: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    return t.reshape(*t.shape, *([1] * (x.dim() - t.dim())))


def interpolate(eps: torch.Tensor, r: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """The flow path ``z_t = (1 - t) eps + t r``."""
    tb = _bt(t, r)
    return (1 - tb) * eps + tb * r


def target_velocity(eps: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
    """The path's velocity ``v* = r - eps``."""
    return r - eps


def euler_integrate(velocity: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
                    z0: torch.Tensor, steps: int, t_shape: tuple[int, ...]) -> torch.Tensor:
    """``z_{t+dt} = z_t + dt v(z_t, t)`` from ``t = 0`` to 1 in ``steps`` equal steps.

    ``velocity(z, t)`` gets ``t`` as a tensor of ``t_shape`` (all entries equal).
    """
    if steps < 1:
        raise ValueError(f"steps must be >= 1 (got {steps})")
    z = z0
    dt = 1.0 / steps
    for i in range(steps):
        t = torch.full(t_shape, i * dt, device=z0.device, dtype=z0.dtype)
        z = z + dt * velocity(z, t)
    return z
