"""The simulated camera (:mod:`anchortools.sim.camera`): an ego-centred, heading-up top-down
render, the same function in ``simulate``'s logs and in ``drive``'s live rows."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("highway_env", reason="the sim extra (highway-env) is not installed")

from anchortools.sim.camera import CameraSpec, render_camera
from anchortools.sim.pipeline import require_simulator

require_simulator()

from highway_env.vehicle.kinematics import Vehicle  # noqa: E402

from anchortools.sim.scenarios import build_scene, render_frame  # noqa: E402

SPEC = CameraSpec()
GREEN = (50, 200, 0)  # the ego (anchortools.sim.scene.install_ego)


def _mask(img: np.ndarray, color: tuple[int, int, int], tol: int = 30) -> np.ndarray:
    return (np.abs(img.astype(int) - np.array(color)) <= tol).all(axis=2)


def _centroid(mask: np.ndarray) -> tuple[float, float]:
    """Centre of a blob in continuous pixel coordinates (pixel i spans [i, i + 1))."""
    ys, xs = np.nonzero(mask)
    assert len(xs) > 0, "blob not in the image"
    return float(xs.mean()) + 0.5, float(ys.mean()) + 0.5


def _marker(scene, fwd: float, left: float, color: tuple[int, int, int],
            heading: float | None = None) -> Vehicle:
    """A parked car at (fwd, left) metres in the ego's frame (x forward, y left)."""
    ego = scene.ego
    h = float(ego.heading)
    f = np.array([math.cos(h), math.sin(h)])
    lft = np.array([math.sin(h), -math.cos(h)])  # the ego's left on highway-env's y-down plane
    v = Vehicle(scene.road, ego.position + fwd * f + left * lft,
                heading=h if heading is None else heading, speed=0.0)
    v.color = color
    scene.road.vehicles.append(v)
    return v


def _expected_pixel(fwd: float, left: float, spec: CameraSpec = SPEC) -> tuple[float, float]:
    u0, v0 = spec.ego_pixel
    return u0 - left * spec.px_per_m, v0 - fwd * spec.px_per_m


@pytest.fixture(scope="module")
def highway():
    return build_scene("highway", 3)


def test_shape_dtype_and_the_world_view(highway) -> None:
    img = render_camera(highway)
    w, h = SPEC.size
    assert img.shape == (h, w, 3) and img.dtype == np.uint8
    assert (w, h) == (320, 320) and SPEC.ego_pixel == (160.0, 240.0)
    world = render_camera(highway, CameraSpec(view="world"))
    np.testing.assert_array_equal(world, render_frame(highway))
    assert world.shape != img.shape
    # the crop never reaches past the rendered square: no fill colour at the corners
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 3


def test_spec_round_trips_and_refuses_bad_values() -> None:
    s = CameraSpec(view="world", ahead_m=50.0, px_per_m=3.0)
    assert CameraSpec.from_dict(json.loads(json.dumps(s.as_dict()))) == s
    assert CameraSpec.from_dict({**SPEC.as_dict(), "hz": 2.0, "format": "png"}) == SPEC
    with pytest.raises(ValueError, match="view"):
        CameraSpec(view="fisheye")
    with pytest.raises(ValueError, match="px_per_m"):
        CameraSpec(px_per_m=0.0)


@pytest.mark.parametrize("heading", [0.0, 0.3, 1.0, math.pi / 2, 2.5, -1.2, -3.0])
def test_heading_up_whatever_the_heading(highway, heading: float) -> None:
    scene = highway
    scene.ego.heading = heading
    keep = list(scene.road.vehicles)
    try:
        # markers in the ego frame: ahead, ahead-left, right-behind
        _marker(scene, 20.0, 0.0, (255, 0, 255))
        _marker(scene, 35.0, 12.0, (255, 128, 0))
        _marker(scene, -10.0, -8.0, (0, 0, 255), heading=heading + 0.7)
        img = render_camera(scene)
    finally:
        scene.road.vehicles = keep
    ego = _mask(img, GREEN)
    cx, cy = _centroid(ego)
    u0, v0 = SPEC.ego_pixel
    assert abs(cx - u0) <= 1.5 and abs(cy - v0) <= 1.5
    # the ego's own box stands upright: long axis vertical, its length by its width
    ys, xs = np.nonzero(ego)
    _evals, evecs = np.linalg.eigh(np.cov(np.stack([xs, ys]).astype(float)))
    assert abs(evecs[1, 1]) > math.cos(math.radians(3))  # the major axis is along the image y
    length, width = (scene.ego.LENGTH * SPEC.px_per_m, scene.ego.WIDTH * SPEC.px_per_m)
    assert abs(np.ptp(ys) + 1 - length) <= 4 and abs(np.ptp(xs) + 1 - width) <= 3
    for (fwd, left), color in (((20.0, 0.0), (255, 0, 255)), ((35.0, 12.0), (255, 128, 0)),
                               ((-10.0, -8.0), (0, 0, 255))):
        px, py = _centroid(_mask(img, color))
        ex, ey = _expected_pixel(fwd, left)
        assert abs(px - ex) <= 2 and abs(py - ey) <= 2, (fwd, left, heading)  # 0.5 m


def _traffic_in_view(scene) -> list[tuple[Vehicle, float, float]]:
    """Road users inside the crop: ``(vehicle, fwd, left)`` in the ego's frame."""
    ego = scene.ego
    h = float(ego.heading)
    out = []
    for v in scene.road.vehicles:
        if v is ego:
            continue
        dx, dy = v.position - ego.position
        fwd = dx * math.cos(h) + dy * math.sin(h)
        left = dx * math.sin(h) - dy * math.cos(h)
        if -SPEC.behind_m + 4 < fwd < SPEC.ahead_m - 4 and abs(left) < SPEC.side_m - 4:
            out.append((v, fwd, left))
    return out


@pytest.mark.parametrize("name", ["roundabout", "intersection"])
def test_turning_scenes_stay_in_the_ego_frame(name: str) -> None:
    """The ego turns; its image does not: the ego stays upright at its pixel and every road user
    is drawn where its ego-frame position says (ahead = above the ego)."""
    from highway_env.vehicle.graphics import VehicleGraphics

    scene = build_scene(name, 5)
    h0 = float(scene.ego.heading)
    seen = 0
    turned = 0.0
    for step in range(1, 121):
        if scene.tick is not None and (step - 1) % 10 == 0:
            scene.tick((step - 1) * 0.1)
        scene.road.act()
        scene.road.step(0.1)
        if step % 10:
            continue
        img = render_camera(scene)
        cx, cy = _centroid(_mask(img, GREEN))
        u0, v0 = SPEC.ego_pixel
        assert abs(cx - u0) <= 1.5 and abs(cy - v0) <= 1.5
        for v, fwd, left in _traffic_in_view(scene):
            color = VehicleGraphics.get_color(v)
            ex, ey = _expected_pixel(fwd, left)
            patch = img[int(ey) - 2:int(ey) + 3, int(ex) - 2:int(ex) + 3]
            assert _mask(patch, color).any(), (name, step, fwd, left)
            if fwd > 5:
                assert ey < v0  # ahead in the ego frame: above the ego
            seen += 1
        turned = max(turned, abs(math.remainder(float(scene.ego.heading) - h0, 2 * math.pi)))
    assert turned > math.radians(30)  # the ego did turn
    assert seen > 0


def test_simulate_logs_the_live_render_on_the_row_grid(tmp_path: Path) -> None:
    """A logged frame is exactly :func:`render_camera` of the simulator state at its time,
    and the frames fall on the dataset's t0 grid (every row t0 has its frame)."""
    from mcap.reader import make_reader
    from mcap_ros2.reader import read_ros2_messages

    from anchortools.images import decode_image
    from anchortools.normalize.spec import TrajectorySpec
    from anchortools.normalize.windows import KEPT, candidate_grid
    from anchortools.sim import simulate
    from anchortools.sim.pipeline import plan_episodes

    summary = simulate(tmp_path / "sim", "roundabout", episodes=1, seed=4, duration=6.0,
                       camera=True, progress=False)
    path = tmp_path / "sim" / summary["files"][0]
    manifest = json.loads((tmp_path / "sim" / "manifest.json").read_text())
    recorded = manifest["parameters"]["camera_spec"]
    assert CameraSpec.from_dict(recorded) == SPEC and recorded["hz"] == 2.0
    with open(path, "rb") as fh:
        meta = {m.name: m.metadata for m in make_reader(fh).iter_metadata()}
    assert json.loads(meta["anchortools.sim"]["camera"]) == recorded
    odom_t, frames = [], {}
    for m in read_ros2_messages(str(path)):
        if m.channel.topic == "/ego/odom":
            odom_t.append(m.log_time_ns)
        elif m.channel.topic == "/camera/front/compressed":
            assert m.ros_msg.format == "png"
            frames[m.log_time_ns] = decode_image(bytes(m.ros_msg.data))
    # every kept t0 of the default stride grid has a frame at exactly t0
    t0s, reason = candidate_grid(np.array(odom_t), TrajectorySpec(), first=True, last=True)
    assert (reason == KEPT).any()
    assert set(t0s.tolist()) <= set(frames)
    # replay the episode (same seed, same stepping as simulate) and re-render at a frame time
    spec = plan_episodes("roundabout", 1, 4, duration=6.0, camera=True)[0]
    scene = build_scene(spec.scenario, spec.seed, spec.driver, render=True,
                        variant=spec.variant)
    dt = 1.0 / spec.sim_hz
    checked = 0
    for step in range(1, 41):
        if scene.tick is not None and (step - 1) % spec.sim_hz == 0:
            scene.tick((step - 1) * dt)
        scene.road.act()
        scene.road.step(dt)
        t = spec.t0_ns + step * (1_000_000_000 // spec.sim_hz)
        if t in frames:
            np.testing.assert_array_equal(render_camera(scene, SPEC), frames[t])
            checked += 1
    assert checked == 8
