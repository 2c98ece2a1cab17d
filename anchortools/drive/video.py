"""Episode videos: highway-env's view of the scene with the route and the plan drawn over it.

Each frame is :func:`anchortools.sim.scenarios.render_frame` (centred on the ego) with the route
(yellow) and, when the driver is a run, the M candidates (grey), the chosen anchor (blue) and the
executed plan (red), drawn in the viewer's own world-to-pixel transform. Written as an animated
GIF (Pillow), or an MP4 where ``imageio-ffmpeg`` is installed.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from anchortools.geometry import to_world

__all__ = ["draw_frame", "write_video"]


def _world_to_sim_pix(scene: Any, pts: np.ndarray, pose: tuple[float, float, float]) -> list:
    wx, wy = to_world(pts[:, 0], pts[:, 1], *pose)
    surf = scene.env.viewer.sim_surface
    return [surf.pos2pix(float(a), float(-b)) for a, b in zip(wx, wy, strict=True)]


def draw_frame(scene: Any, plan: dict[str, Any] | None,
               route: np.ndarray | None = None) -> np.ndarray:
    """One (H, W, 3) uint8 frame of the scene with the route (yellow, world frame) and ``plan``
    (the last plan) over it."""
    from PIL import Image, ImageDraw

    from anchortools.sim.scenarios import render_frame

    img = Image.fromarray(render_frame(scene))
    draw = ImageDraw.Draw(img)
    if route is not None and len(route) > 1:
        surf = scene.env.viewer.sim_surface
        draw.line([surf.pos2pix(float(x), float(-y)) for x, y in route], fill=(240, 200, 0),
                  width=1)
    if plan is not None:
        out, pose = plan["out"], plan["pose"]
        origin = np.zeros((1, 2))
        for cand in out["candidates"]:
            draw.line(_world_to_sim_pix(scene, np.vstack([origin, cand]), pose),
                      fill=(150, 150, 150), width=1)
        draw.line(_world_to_sim_pix(scene, np.vstack([origin, out["anchor"]]), pose),
                  fill=(40, 90, 255), width=2)
        draw.line(_world_to_sim_pix(scene, np.vstack([origin, plan["traj"]]), pose),
                  fill=(230, 30, 30), width=2)
        draw.text((4, 4), f"anchor {out['chosen_anchor']}", fill=(0, 0, 0))
    return np.asarray(img)


def write_video(stem: Path, frames: list[np.ndarray], fps: float) -> str:
    """Write ``stem.mp4`` (imageio-ffmpeg installed) or ``stem.gif``; the file's name."""
    try:
        import imageio.v2 as imageio
        import imageio_ffmpeg  # noqa: F401

        path = stem.with_suffix(".mp4")
        imageio.mimwrite(path, frames, fps=fps)
        return path.name
    except ImportError:
        from PIL import Image

        path = stem.with_suffix(".gif")
        imgs = [Image.fromarray(f) for f in frames]
        imgs[0].save(path, save_all=True, append_images=imgs[1:], loop=0,
                     duration=round(1000 / fps))
        return path.name
