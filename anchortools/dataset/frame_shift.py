"""The camera half of SimLingo's shift augmentation, for a top-down frame in the ego's frame.

A recovery row (:mod:`anchortools.dataset.augment`) moves the ego to ``delta`` (metres, in the
old ego frame) and turns it by ``psi``; its geometry goes through ``x' = R(-psi)(x - delta)``.
For a heading-up top-down frame (``simulate --camera``'s ``ego`` view:
:class:`anchortools.sim.camera.CameraSpec`) the same rigid transform is an affine warp of the
pixels about the ego, exact wherever the old frame saw the ground:

* forward is up and the ego's left is the image's left, ``px_per_m`` pixels a metre, the ego's
  centre at ``ego_pixel`` ``(u0, v0)``: a point ``(f, l)`` of the ego frame is at pixel
  ``(u0 - l px, v0 - f px)``;
* each output pixel takes the colour of the old pixel its ground point was at (bilinear); ground
  the old frame did not show gets the road's grey;
* the ego's own box is drawn by the renderer at ``ego_pixel`` in every frame. It is lifted out
  before the warp (its pixels given the surrounding grey) and put back at ``ego_pixel`` after
  it, so the shifted frame shows the ego where a frame rendered at the shifted pose would.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from anchortools.sim.camera import CameraSpec

__all__ = ["EGO_RGB", "ego_mask", "log_store_camera", "shift_topdown"]

#: The ego's colour in the simulated frames (``anchortools.sim.camera.EGO_COLOR``).
EGO_RGB = (50, 200, 0)


def _dilate(mask: np.ndarray, steps: int = 1, diagonal: bool = False) -> np.ndarray:
    """``mask`` grown by ``steps`` pixels (4-neighbours; with ``diagonal`` 8-neighbours)."""
    out = mask.copy()
    for _ in range(steps):
        grown = out.copy()
        grown[1:] |= out[:-1]
        grown[:-1] |= out[1:]
        src = grown if diagonal else out
        grown[:, 1:] |= src[:, :-1]
        grown[:, :-1] |= src[:, 1:]
        out = grown
    return out


def ego_mask(img: np.ndarray, ego_pixel: tuple[float, float], radius_px: float) -> np.ndarray:
    """Pixels of the ego's box: green like :data:`EGO_RGB` within ``radius_px`` of the ego's
    pixel, with a one-pixel rim (the box's outline, and JPEG's blur of its edge)."""
    a = img.astype(np.int16)
    r, g, b = a[..., 0], a[..., 1], a[..., 2]
    green = (g > 120) & (g - r > 60) & (g - b > 60)
    h, w = green.shape
    vv, uu = np.mgrid[0:h, 0:w]
    near = np.hypot(uu + 0.5 - ego_pixel[0], vv + 0.5 - ego_pixel[1]) <= radius_px
    return _dilate(green & near, 1, diagonal=True)


def _background(img: np.ndarray, mask: np.ndarray) -> tuple[int, int, int]:
    """The median colour just around ``mask`` (the road under the ego); grey without a mask."""
    if not mask.any():
        flat = img.reshape(-1, 3)
        return tuple(int(c) for c in np.median(flat, axis=0))  # type: ignore[return-value]
    ring = _dilate(mask, 3) & ~mask
    return tuple(int(c) for c in np.median(img[ring], axis=0))  # type: ignore[return-value]


def shift_topdown(
    img: np.ndarray,
    delta: tuple[float, float] | np.ndarray,
    psi: float,
    px_per_m: float,
    ego_pixel: tuple[float, float],
    ego_radius_m: float = 3.5,
) -> np.ndarray:
    """The heading-up top-down frame ``img`` ``(H, W, 3)`` uint8 seen from the ego moved to
    ``delta`` = ``(forward, left)`` metres and turned ``psi`` radians (counter-clockwise).

    Args:
        img: the frame (heading up, forward up, left to the left).
        delta: the new ego origin in the old ego frame, metres.
        psi: the new ego's heading relative to the old one, radians.
        px_per_m: the frame's scale.
        ego_pixel: ``(u, v)`` of the ego's centre, continuous pixel coordinates.
        ego_radius_m: the ego's box is looked for within this distance of ``ego_pixel``.
    """
    from PIL import Image

    img = np.ascontiguousarray(img, dtype=np.uint8)
    u0, v0 = float(ego_pixel[0]), float(ego_pixel[1])
    mask = ego_mask(img, (u0, v0), ego_radius_m * px_per_m)
    road = _background(img, mask)
    lifted = img.copy()
    lifted[mask] = road
    c, s = math.cos(psi), math.sin(psi)
    df, dl = float(delta[0]) * px_per_m, float(delta[1]) * px_per_m
    # output pixel (u', v') -> source pixel (u, v); Pillow samples at pixel centres
    coeffs = (c, s, u0 - c * u0 - s * v0 - dl,
              -s, c, v0 - c * v0 + s * u0 - df)
    h, w = img.shape[:2]
    warped = np.asarray(
        Image.fromarray(lifted, "RGB").transform(
            (w, h), Image.Transform.AFFINE, coeffs, resample=Image.Resampling.BILINEAR,
            fillcolor=road),
        dtype=np.uint8).copy()
    warped[mask] = img[mask]
    return warped


def log_store_camera(logs_dir: Path) -> tuple[CameraSpec | None, str]:
    """The simulated camera the log store's frames were rendered with, from the ``sim_logs``
    manifests of the folders its inputs came from: ``(spec, how)``; ``spec`` is None (``how``
    says why) when an input is not a simulated log with a recorded camera, or two differ."""
    from anchortools.provenance import log_store_sources
    from anchortools.sim.camera import CameraSpec

    sources, how = log_store_sources([Path(logs_dir)])
    if sources is None:
        return None, how
    found: set[CameraSpec] = set()
    for src in sources:
        cam = ((src.manifest or {}).get("parameters") or {}).get("camera_spec")
        if not cam:
            return None, f"{src.files[0]} is not a simulated log with a recorded camera"
        found.add(CameraSpec.from_dict(cam))
    if len(found) != 1:
        return None, f"the log store's inputs hold {len(found)} different cameras"
    return found.pop(), f"the camera of the simulated logs of {how}"
