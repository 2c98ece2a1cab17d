"""The simulated camera: one function, :func:`render_camera`, for ``simulate`` and ``drive``.

The "camera" is a top-down bird's-eye render of the scene by highway-env's own viewer (lanes,
road markings, road objects, vehicles as coloured boxes; the ego green), not a perspective
camera. Its default view is **ego-centred and heading-up**: the world-aligned render is drawn
large enough around the ego, rotated (Pillow) about the ego's pixel so that the ego's heading
points **up** the image, and cropped, so that the image is in the ego's frame whatever the
road does (the ego turns in a roundabout, the image does not): forward is up, the ego's left is
the image's left (a true top view, not mirrored), :attr:`CameraSpec.px_per_m` pixels a metre
both ways. The ego sits :attr:`CameraSpec.ahead_m` metres below the top edge, so most of the
image shows the road ahead.

``CameraSpec(view="world")`` is the earlier view for comparison: highway-env's render as it
comes (world-aligned, the road's x to the right, the window centred near the ego, the
scenario's own size and scale; :func:`anchortools.sim.scenarios.render_frame`).

``simulate --camera`` logs these frames (PNG) with the spec in each log's metadata and in the
manifest; ``drive`` reads the spec back and renders the live frame with the same function.

Importing this module does not import highway-env: :func:`render_camera` does (the ``sim``
extra).
"""

from __future__ import annotations

import contextlib
import functools
import math
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from anchortools.sim.scene import Scene

__all__ = ["CAMERA_VIEWS", "EGO_COLOR", "CameraSpec", "render_camera"]

#: The views :class:`CameraSpec` offers.
CAMERA_VIEWS = ("ego", "world")
#: The ego's colour in every frame (:func:`anchortools.sim.scene.install_ego` paints it so).
EGO_COLOR = (50, 200, 0)


@dataclass(frozen=True)
class CameraSpec:
    """What the simulated camera shows (recorded with the logs; ``drive`` reads it back).

    Attributes:
        view: ``ego`` (ego-centred, heading up) or ``world`` (highway-env's world-aligned
            render, the scenario's own window; the other fields do not apply).
        ahead_m: metres shown ahead of the ego's centre (above it in the image).
        behind_m: metres shown behind it (below).
        side_m: metres shown to each side.
        px_per_m: the scale, pixels per metre (both axes).
    """

    view: str = "ego"
    ahead_m: float = 60.0
    behind_m: float = 20.0
    side_m: float = 40.0
    px_per_m: float = 4.0

    def __post_init__(self) -> None:
        if self.view not in CAMERA_VIEWS:
            raise ValueError(f"unknown camera view {self.view!r} (one of "
                             f"{', '.join(CAMERA_VIEWS)})")
        for name in ("ahead_m", "behind_m", "side_m", "px_per_m"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"camera {name} must be positive, got {v}")

    @property
    def size(self) -> tuple[int, int]:
        """``(width, height)`` of an ``ego`` frame in pixels."""
        return (round(2 * self.side_m * self.px_per_m),
                round((self.ahead_m + self.behind_m) * self.px_per_m))

    @property
    def ego_pixel(self) -> tuple[float, float]:
        """Where the ego's centre is in an ``ego`` frame: ``(x, y)`` in continuous pixel
        coordinates (pixel ``i`` spans ``[i, i + 1)``; x to the right, y down)."""
        return self.side_m * self.px_per_m, self.ahead_m * self.px_per_m

    @property
    def centre_m(self) -> tuple[float, float]:
        """The crop's centre from the ego's centre: ``(forward, left)`` metres."""
        return 0.5 * (self.ahead_m - self.behind_m), 0.0

    @property
    def radius_m(self) -> float:
        """The crop's half diagonal (the world render covers this disc about its centre)."""
        return math.hypot(0.5 * (self.ahead_m + self.behind_m), self.side_m)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None) -> CameraSpec:
        """The spec of a log's metadata or a manifest (unknown keys ignored)."""
        d = dict(d or {})
        kw: dict[str, Any] = {"view": str(d.get("view", "ego"))}
        for name in ("ahead_m", "behind_m", "side_m", "px_per_m"):
            if d.get(name) is not None:
                kw[name] = float(d[name])
        return cls(**kw)


@functools.cache
def _viewer_class() -> type:
    from highway_env.envs.common.graphics import EnvViewer

    class CameraViewer(EnvViewer):  # type: ignore[misc]
        """highway-env's viewer, its window centred on ``centre`` (the crop's centre, set
        before each ``display``) instead of on the ego."""

        centre = np.zeros(2)

        def window_position(self) -> np.ndarray:
            return self.centre

    return CameraViewer


def _viewer(scene: Scene, spec: CameraSpec) -> Any:
    """The scene's viewer for ``spec``: a highway-env ``EnvViewer`` of its own (not
    ``env.viewer``, which stays the world view) on a square surface that covers the crop
    under any rotation (:attr:`CameraSpec.radius_m` about its centre) at ``px_per_m``."""
    side = 2 * math.ceil(spec.radius_m * spec.px_per_m) + 4
    key = (side, spec.px_per_m)
    viewer = scene.cameras.get(key)
    if viewer is None:
        config = {**scene.env.config, "screen_width": side, "screen_height": side,
                  "scaling": float(spec.px_per_m), "centering_position": [0.5, 0.5],
                  "offscreen_rendering": True, "render_agent": False}
        viewer = _viewer_class()(scene.env, config=config)
        scene.cameras[key] = viewer
    return viewer


def render_camera(scene: Scene, spec: CameraSpec | None = None) -> np.ndarray:
    """The scene's camera frame, ``(H, W, 3)`` uint8 RGB (see the module's docstring).

    Args:
        scene: the scene (any scenario; built with or without ``render``).
        spec: the view (default :class:`CameraSpec` ``()``: ego-centred, heading up).
    """
    spec = spec or CameraSpec()
    with _ego_drawn_green(scene.ego):
        if spec.view == "world":
            from anchortools.sim.scenarios import render_frame

            return render_frame(scene)
        return _ego_view(scene, spec)


@contextlib.contextmanager
def _ego_drawn_green(ego: Any) -> Iterator[None]:
    """The ego in :data:`EGO_COLOR` while it is drawn: highway-env's regulated roads (the
    intersection) recolour a vehicle they make yield and later delete its colour, which would
    draw the ego like traffic. The ego's attribute is put back as it was."""
    had = "color" in vars(ego)
    old = vars(ego).get("color")
    ego.color = EGO_COLOR
    try:
        yield
    finally:
        if had:
            ego.color = old
        else:
            del ego.color


def _ego_view(scene: Scene, spec: CameraSpec) -> np.ndarray:
    import pygame
    from PIL import Image

    viewer = _viewer(scene, spec)
    ego = scene.ego
    h = float(ego.heading)
    c, s = math.cos(h), math.sin(h)
    fwd, _left = spec.centre_m
    viewer.centre = np.asarray(ego.position, np.float64) + fwd * np.array([c, s])
    viewer.enabled = True  # highway-env disables it under SDL_VIDEODRIVER=dummy
    viewer.display()
    surf = viewer.sim_surface
    # the ego's pixel as the viewer drew it (vehicles are blitted centred on pos2pix)
    ex, ey = surf.vec2pix(ego.position)
    src = Image.frombytes("RGB", surf.get_size(), pygame.image.tobytes(surf, "RGB"))
    # output pixel (u, v) -> source pixel: ego + (u - u0) * right - (v - v0) * forward, with
    # forward = (cos h, sin h) and the ego's right = (-sin h, cos h) on the y-down surface
    u0, v0 = spec.ego_pixel
    a, b, d, e = -s, -c, c, -s
    coeffs = (a, b, ex - a * u0 - b * v0, d, e, ey - d * u0 - e * v0)
    out = src.transform(spec.size, Image.Transform.AFFINE, coeffs,
                        resample=Image.Resampling.BILINEAR, fillcolor=(100, 100, 100))
    return np.asarray(out, dtype=np.uint8)
