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
    "fit_flow_basis",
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


def _winsorised(x: np.ndarray, clip_pct: float) -> tuple[np.ndarray, np.ndarray]:
    if x.ndim != 3 or x.shape[-1] != 2 or len(x) == 0:
        raise ValueError(f"targets must be (N, T, 2) with N >= 1, got {x.shape}")
    if not np.isfinite(x).all():
        raise ValueError("targets hold non-finite values")
    lo, hi = np.percentile(x, [clip_pct, 100.0 - clip_pct], axis=0)
    return np.median(x, axis=0), np.clip(x, lo, hi)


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
    center, x = _winsorised(np.asarray(targets, np.float64), clip_pct)
    scale = x.std(axis=0)
    scale = np.maximum(scale, max(float(floor), 0.05 * float(scale.max())))
    return center.reshape(-1).tolist(), scale.reshape(-1).tolist()


def fit_flow_basis(targets: np.ndarray, variance: float = 0.995, clip_pct: float = 1.0
                   ) -> tuple[list[float], list[float]]:
    """Robust centre and principal shapes of the flow's targets ``(N, T, 2)`` (metres).

    Centre: the per-coordinate median (as :func:`fit_flow_norm`); shapes: the leading
    eigenvectors of the second moment about it of the winsorised targets, as many as hold
    ``variance`` of the total (orthonormal, each with its largest entry positive). What lies
    outside them varies little across rows: the waypoint-to-waypoint wiggle that no input
    predicts, which a flow that generates every coordinate on its own turns into jerky plans.
    Returns ``(center, basis)``: ``T * 2`` values and ``k * T * 2`` values (``k`` rows).
    """
    if not 0.0 < float(variance) <= 1.0:
        raise ValueError(f"variance must be in (0, 1], got {variance}")
    center, x = _winsorised(np.asarray(targets, np.float64), clip_pct)
    d = (x - center).reshape(len(x), -1)
    lam, vec = np.linalg.eigh(d.T @ d / len(d))
    lam, vec = np.clip(lam[::-1], 0.0, None), vec[:, ::-1]
    total = float(lam.sum())
    if total <= 1e-12:
        raise ValueError("targets do not vary (every row is the same)")
    k = int(np.searchsorted(np.cumsum(lam) / total, float(variance) - 1e-12) + 1)
    vec = vec[:, :min(max(k, 1), len(lam))]
    vec = vec * np.where(vec[np.abs(vec).argmax(0), np.arange(vec.shape[1])] < 0, -1.0, 1.0)
    return center.reshape(-1).tolist(), vec.T.reshape(-1).tolist()


class FlowNorm(nn.Module):
    """The one pair of maps between metres ``(..., T, 2)`` and the flow's unit space (the
    same shape), per waypoint coordinate: ``encode(x) = (x - center) / scale``,
    ``decode(z) = z * scale + center``.

    With a ``basis`` ``(k, T, 2)`` of orthonormal shapes (:func:`fit_flow_basis`), both maps
    also project onto the shapes' span, ``P = basis^T basis``: ``encode(x) = P(x - center) /
    scale`` and ``decode(z) = P(z * scale) + center``. The flow is then trained on the targets'
    principal part and generates nothing outside it; ``decode(encode(x))`` is ``x``'s
    projection, the identity on the span.
    """

    # buffers (``projector`` only with a basis)
    center: torch.Tensor
    scale: torch.Tensor
    projector: torch.Tensor

    def __init__(self, center: torch.Tensor, scale: torch.Tensor,
                 basis: torch.Tensor | None = None) -> None:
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
        self.rank = 0
        if basis is None:
            return
        b = torch.as_tensor(basis, dtype=torch.float64)
        dim = center.numel()
        if b.dim() != 3 or tuple(b.shape[1:]) != tuple(center.shape) or not 1 <= len(b) <= dim:
            raise ValueError(f"basis must be (k, T, 2) with 1 <= k <= {dim} and (T, 2) = "
                             f"{tuple(center.shape)}, got {tuple(b.shape)}")
        b = b.reshape(len(b), dim)
        if not bool(torch.isfinite(b).all()) or not torch.allclose(
                b @ b.T, torch.eye(len(b), dtype=b.dtype), atol=1e-4):
            raise ValueError("basis rows must be finite and orthonormal")
        self.rank = len(b)
        self.register_buffer("projector", (b.T @ b).float(), persistent=False)

    def project(self, x: torch.Tensor) -> torch.Tensor:
        """``(..., T, 2)`` offsets in metres onto the basis' span (unchanged without one)."""
        if not self.rank:
            return x
        return (x.flatten(-2) @ self.projector).reshape(x.shape)

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """Metres ``(..., T, 2)`` -> unit space."""
        return self.project(x.float() - self.center) / self.scale

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """Unit space ``(..., T, 2)`` -> metres."""
        return self.project(z.float() * self.scale) + self.center
