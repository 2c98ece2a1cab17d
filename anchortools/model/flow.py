"""Stateless flow-matching math (paper, DARF: ``z_t = (1 - t) eps + t r``, ``v* = r - eps``).

``t`` tensors broadcast over the trailing ``(T, 2)`` of the trajectories: a ``t`` of shape
``(B, M)`` goes with trajectories ``(B, M, T, 2)``.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from torch import nn

__all__ = [
    "FlowNorm",
    "euler_integrate",
    "fit_flow_norm",
    "interpolate",
    "sample_noise",
    "sample_time",
    "target_velocity",
]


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


def fit_flow_norm(targets: np.ndarray, floor: float = 0.02, clip_pct: float = 1.0
                  ) -> tuple[list[float], list[float]]:
    """Robust per-coordinate centre and scale of the flow's targets ``(N, T, 2)`` (metres).

    Centre: the median of each waypoint coordinate; scale: the standard deviation after
    winsorising each coordinate at its ``clip_pct`` / ``100 - clip_pct`` percentiles (a few
    extreme rows do not set the scale, while the tails that matter — lane changes, hard stops —
    still do: a median absolute deviation would make the rare lateral manoeuvres tens of units
    large), floored at ``floor`` metres and at 5 % of the largest scale so that a coordinate
    that hardly varies is not blown up. Returns flattened ``T * 2`` lists.
    """
    x = np.asarray(targets, np.float64)
    if x.ndim != 3 or x.shape[-1] != 2 or len(x) == 0:
        raise ValueError(f"targets must be (N, T, 2) with N >= 1, got {x.shape}")
    if not np.isfinite(x).all():
        raise ValueError("targets hold non-finite values")
    center = np.median(x, axis=0)
    lo, hi = np.percentile(x, [clip_pct, 100.0 - clip_pct], axis=0)
    scale = np.clip(x, lo, hi).std(axis=0)
    scale = np.maximum(scale, max(float(floor), 0.05 * float(scale.max())))
    return center.reshape(-1).tolist(), scale.reshape(-1).tolist()


class FlowNorm(nn.Module):
    """The one pair of maps between metres and the flow's unit space:
    ``encode(x) = (x - center) / scale`` and ``decode(z) = z * scale + center``, per waypoint
    coordinate (``center``, ``scale``: ``(T, 2)``), broadcast over leading dimensions."""

    def __init__(self, center: torch.Tensor, scale: torch.Tensor) -> None:
        super().__init__()
        center = torch.as_tensor(center, dtype=torch.float32)
        scale = torch.as_tensor(scale, dtype=torch.float32)
        if center.shape != scale.shape or center.dim() != 2 or center.shape[-1] != 2:
            raise ValueError(f"center and scale must both be (T, 2), got {tuple(center.shape)}"
                             f" and {tuple(scale.shape)}")
        if not bool((scale > 0).all()):
            raise ValueError("every scale must be > 0")
        self.register_buffer("center", center, persistent=False)
        self.register_buffer("scale", scale, persistent=False)

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """Metres ``(..., T, 2)`` -> unit space."""
        return (x.float() - self.center) / self.scale

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """Unit space ``(..., T, 2)`` -> metres."""
        return z.float() * self.scale + self.center
