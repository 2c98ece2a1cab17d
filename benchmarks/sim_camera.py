"""The simulated camera's cost and size: ms/frame and bytes/frame by scenario (Markdown).

Run: ``SDL_VIDEODRIVER=dummy python benchmarks/sim_camera.py [FRAMES] [EXAMPLE.png]``. For every
scenario it steps the expert for ``FRAMES`` camera periods (0.5 s each) and times the old world
view (highway-env's render, ``CameraSpec(view="world")``) against the default ego view, and
encodes each frame as PNG and as JPEG (quality 90). With ``EXAMPLE.png`` it also writes
docs/simulate.md's example image: the ego view of a roundabout beside its world view.
docs/simulate.md's camera table is this script's output.
"""

from __future__ import annotations

import sys
import time

import numpy as np


def main(frames: int = 20, example: str | None = None) -> None:
    from anchortools.images import encode_image
    from anchortools.sim.camera import CameraSpec, render_camera
    from anchortools.sim.pipeline import require_simulator
    from anchortools.sim.scenarios import SCENARIOS, build_scene

    require_simulator()
    ego, world = CameraSpec(), CameraSpec(view="world")
    print("| scenario | world view ms/frame | ego view ms/frame | world PNG / JPEG bytes | "
          "ego PNG / JPEG bytes |")
    print("| --- | --- | --- | --- | --- |")
    totals: dict[str, list[float]] = {}
    for name in SCENARIOS:
        scene = build_scene(name, 1, render=True)
        render_camera(scene, ego)
        render_camera(scene, world)  # the viewers exist before the clock starts
        got: dict[str, list[float]] = {}
        for k in range(frames):
            for step in range(5):
                if scene.tick is not None and (5 * k + step) % 10 == 0:
                    scene.tick((5 * k + step) * 0.1)
                scene.road.act()
                scene.road.step(0.1)
            for label, spec in (("world", world), ("ego", ego)):
                t = time.perf_counter()
                img = render_camera(scene, spec)
                got.setdefault(f"{label}_ms", []).append(1000 * (time.perf_counter() - t))
                got.setdefault(f"{label}_png", []).append(len(encode_image(img, "png")))
                got.setdefault(f"{label}_jpeg", []).append(len(encode_image(img, "jpeg", 90)))
        scene.env.close()
        for key, vals in got.items():
            totals.setdefault(key, []).extend(vals)
        _row(name, got)
    _row("**all**", totals)
    if example:
        _example(example)


def _row(name: str, got: dict[str, list[float]]) -> None:
    m = {k: float(np.median(v)) if k.endswith("_ms") else float(np.mean(v))
         for k, v in got.items()}
    print(f"| {name} | {m['world_ms']:.1f} | {m['ego_ms']:.1f} | "
          f"{m['world_png']:,.0f} / {m['world_jpeg']:,.0f} | "
          f"{m['ego_png']:,.0f} / {m['ego_jpeg']:,.0f} |")


def _example(path: str) -> None:
    """A roundabout 16 s in, the ego in the ring: the ego view (left) and the world view
    (right), side by side."""
    from PIL import Image

    from anchortools.sim.camera import CameraSpec, render_camera
    from anchortools.sim.scenarios import build_scene

    scene = build_scene("roundabout", 5)
    for step in range(160):
        if scene.tick is not None and step % 10 == 0:
            scene.tick(step * 0.1)
        scene.road.act()
        scene.road.step(0.1)
    ego = render_camera(scene, CameraSpec())
    world = render_camera(scene, CameraSpec(view="world"))
    scale = ego.shape[0] / world.shape[0]
    w = Image.fromarray(world).resize((round(world.shape[1] * scale), ego.shape[0]),
                                      Image.Resampling.BILINEAR)
    out = Image.new("RGB", (ego.shape[1] + 8 + w.width, ego.shape[0]), (255, 255, 255))
    out.paste(Image.fromarray(ego), (0, 0))
    out.paste(w, (ego.shape[1] + 8, 0))
    out.save(path, optimize=True)
    print(f"wrote {path} ({out.width}x{out.height})")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 20, sys.argv[2] if len(sys.argv) > 2 else None)
