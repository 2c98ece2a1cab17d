"""The simulated camera (:mod:`anchortools.sim.camera`): an ego-centred, heading-up top-down
render, the same function in ``simulate``'s logs and in ``drive``'s live rows."""

from __future__ import annotations

import json
import math
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("highway_env", reason="the sim extra (highway-env) is not installed")

from anchortools.schema import FORMAT_VERSION
from anchortools.sim.camera import CAMERA_VIEWS, CameraSpec, render_camera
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
    assert manifest["episodes"][0]["camera_view"] == "ego"
    jsonschema = pytest.importorskip("jsonschema")
    schema = json.loads((Path(__file__).resolve().parents[1] / "schemas" /
                         "sim_logs.manifest.schema.json").read_text())
    assert schema["$defs"]["camera_view"]["enum"] == list(CAMERA_VIEWS)
    assert schema["$defs"]["camera_spec"]["required"] == list(recorded)
    errors = [e.message for e in jsonschema.Draft202012Validator(schema).iter_errors(manifest)]
    assert not errors, errors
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


def test_a_dataset_row_holds_the_live_frame_of_its_t0(tmp_path: Path) -> None:
    """simulate --camera -> ingest -> normalize -> make-dataset --images: each row's frame is
    the one logged at exactly its t0, and its stored image and history are what drive's live
    camera gives for the same simulator state (one rendering function, one materialise)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from anchortools.dataset.build import make_dataset
    from anchortools.dataset.images import ImageOptions
    from anchortools.drive.inputs import LiveFrames
    from anchortools.images import ImageSpec, decode_image
    from anchortools.ingest.pipeline import ingest
    from anchortools.normalize.pipeline import normalize
    from anchortools.normalize.spec import TrajectorySpec
    from anchortools.sim import simulate
    from anchortools.sim.pipeline import plan_episodes
    from anchortools.testing.stores import write_synthetic_codebook

    spec = TrajectorySpec()
    simulate(tmp_path / "sim", "intersection", episodes=1, seed=2, duration=9.0, camera=True,
             progress=False)
    logs, samples, ds = tmp_path / "logs", tmp_path / "samples", tmp_path / "ds"
    ingest([tmp_path / "sim"], logs, progress=False)
    normalize(logs, samples, spec, progress=False)
    write_synthetic_codebook(tmp_path / "cb", steps=spec.steps, dt=spec.dt, k=16)
    image_spec = ImageSpec.from_dict(IMAGES)
    make_dataset(samples, tmp_path / "cb", ds, logs_dir=logs, mix="driving=1", max_agents=8,
                 images=ImageOptions(spec=image_spec, history_frames=2))
    table = pa.concat_tables([pq.read_table(f) for f in sorted(ds.rglob("part-*.parquet"))])
    rows = {r["t0_ns"]: r for r in table.to_pylist()}
    assert len(rows) >= 8
    for t0, r in rows.items():
        ref = r["frame_ref"]
        assert ref is not None and ref["sensor"] == "/camera/front/compressed"
        assert ref["t_ns"] == t0 and ref["format"] == "png"
    # replay the episode as simulate steps it; drive's live camera at each row's t0
    ep = plan_episodes("intersection", 1, 2, duration=9.0, camera=True)[0]
    scene = build_scene(ep.scenario, ep.seed, ep.driver, render=True, variant=ep.variant)
    live = LiveFrames(SPEC, image_spec, 2, 500_000_000)
    step_ns = 1_000_000_000 // ep.sim_hz
    live.observe(ep.t0_ns, scene)
    checked = 0
    for step in range(1, round(9.0 * ep.sim_hz) + 1):
        if scene.tick is not None and (step - 1) % ep.sim_hz == 0:
            scene.tick((step - 1) / ep.sim_hz)
        scene.road.act()
        scene.road.step(1.0 / ep.sim_hz)
        t = ep.t0_ns + step * step_ns
        if step % 5 == 0:
            live.observe(t, scene)
        if t not in rows:
            continue
        image, valid = live.window(t)
        r = rows[t]
        np.testing.assert_array_equal(image[-1].transpose(1, 2, 0),
                                      decode_image(r["image"]["bytes"]))
        hist = r["history_images"]
        assert [h is not None for h in hist] == valid[:-1].tolist() == [True, True]
        for k, h in enumerate(hist):
            np.testing.assert_array_equal(image[k].transpose(1, 2, 0), decode_image(h["bytes"]))
        checked += 1
    assert checked == len(rows)


# -- drive: the live camera of a vision run ----------------------------------------------------

IMAGES = {"size": [96, 64], "crop": [0.0, 0.0, 1.0, 0.75], "format": "jpeg", "quality": 90,
          "history_frames": 2}


def _step(scene, n: int, dt: float = 0.05) -> None:
    for _ in range(n):
        scene.road.act()
        scene.road.step(dt)


def test_the_live_frame_is_the_dataset_frame_of_the_render() -> None:
    from anchortools.drive.inputs import LiveFrames
    from anchortools.images import ImageSpec, decode_image, materialise

    spec = ImageSpec.from_dict(IMAGES)
    scene = build_scene("roundabout", 2)
    _step(scene, 30)
    live = LiveFrames(SPEC, spec, 2, 500_000_000)
    frame = live.frame(scene)
    want = decode_image(materialise(render_camera(scene, SPEC), spec))
    assert frame.shape == (64, 96, 3) and frame.dtype == np.uint8
    np.testing.assert_array_equal(frame, want)
    # the world view of older logs goes through the same path
    world = LiveFrames(CameraSpec(view="world"), spec, 0, 500_000_000).frame(scene)
    np.testing.assert_array_equal(world, decode_image(materialise(render_frame(scene), spec)))


def test_history_is_oldest_first_at_the_camera_period_and_invalid_before_the_start() -> None:
    from anchortools.drive.inputs import LiveFrames
    from anchortools.images import ImageSpec

    scene = build_scene("highway", 1)
    live = LiveFrames(SPEC, ImageSpec.from_dict(IMAGES), 2, 500_000_000)
    seen = {}
    for k in range(12):  # frames every 0.1 s for 1.1 s
        t = k * 100_000_000
        live.observe(t, scene)
        seen[t] = live.frame(scene).transpose(2, 0, 1)
        _step(scene, 2)
    assert len({v.tobytes() for v in seen.values()}) == len(seen)  # the ego moves
    with pytest.raises(KeyError):
        live.window(1_200_000_000)  # not observed
    image, valid = live.window(1_100_000_000)
    assert image.shape == (3, 3, 64, 96) and image.dtype == np.uint8 and valid.dtype == bool
    assert valid.tolist() == [True, True, True]
    for k, t in enumerate((100_000_000, 600_000_000, 1_100_000_000)):
        np.testing.assert_array_equal(image[k], seen[t])
    # frames older than the history needs are gone: an earlier t0 is not in the buffer
    with pytest.raises(KeyError):
        live.window(0)
    early = LiveFrames(SPEC, ImageSpec.from_dict(IMAGES), 2, 500_000_000)
    for t in (0, 100_000_000, 500_000_000):
        early.observe(t, scene)
    assert early.window(0)[1].tolist() == [False, False, True]
    assert early.window(500_000_000)[1].tolist() == [False, True, True]
    image, valid = early.window(100_000_000)
    assert valid.tolist() == [False, False, True] and not image[:2].any()  # black, not valid


class _FakeVisionPlanner:
    """The parts of a vision :class:`RunPlanner` ``drive_episode`` uses, without a model: it
    keeps every row it is asked to plan and plans to stand still."""

    def __init__(self, image_spec) -> None:
        from anchortools.normalize.spec import TrajectorySpec

        self.spec = TrajectorySpec()
        self.max_agents = 8
        self.image_spec = image_spec
        self.camera = SPEC
        self.camera_hz = 2.0
        self.history_frames = 2
        self.rows: list = []

    def plan(self, row):
        self.rows.append(row)
        traj = np.zeros((self.spec.steps, 2))
        return {"trajectory": traj, "candidates": traj[None], "anchor_ids": np.zeros(1, int),
                "chosen_anchor": 0, "anchor": traj, "model_s": 0.0}


@pytest.mark.parametrize("plan_hz", [10, 5])
def test_drive_gives_a_vision_run_its_frames(monkeypatch, plan_hz: int) -> None:
    import anchortools.drive.planners as planners
    from anchortools.drive.episode import Task, drive_episode, plan_drive_episodes
    from anchortools.images import ImageSpec

    fake = _FakeVisionPlanner(ImageSpec.from_dict(IMAGES))
    monkeypatch.setattr(planners, "load_planner", lambda driver, seed: fake)
    ep = next(e for e in plan_drive_episodes("all", 4, 1000) if e.scenario == "roundabout")
    drive_episode(Task(planners.DriverSpec("run", "run", "unused"), ep, plan_hz=plan_hz,
                       time_limit_s=1.6))
    rows = fake.rows
    assert len(rows) == round(1.6 * plan_hz) + 1
    half = 500_000_000
    for row in rows:
        assert row.image.shape == (3, 3, 64, 96) and row.image.dtype == np.uint8
        want = [row.t0_ns - k * half >= ep.t0_ns for k in (2, 1, 0)]
        assert row.image_valid.tolist() == want  # every history frame exists once it can
    by_t = {row.t0_ns: row for row in rows}
    for row in rows:  # a history frame is the frame of the row half a second earlier
        earlier = by_t.get(row.t0_ns - half)
        if earlier is not None:
            np.testing.assert_array_equal(row.image[1], earlier.image[2])


def test_probe_rows_of_a_reference_driver_carry_frames() -> None:
    from anchortools.drive.episode import Task, drive_episode, plan_drive_episodes
    from anchortools.drive.planners import DriverSpec
    from anchortools.images import ImageSpec
    from anchortools.normalize.spec import TrajectorySpec

    ep = next(e for e in plan_drive_episodes("all", 4, 1000) if e.scenario == "intersection")
    r = drive_episode(Task(DriverSpec("expert", "expert"), ep, probe_spec=TrajectorySpec(),
                           probe_camera=(SPEC, ImageSpec.from_dict(IMAGES), 1, 2.0),
                           time_limit_s=1.0))
    rows = r["rows"]
    assert len(rows) == 11  # every logged step, 10 Hz
    for row in rows:
        assert row.image.shape == (2, 3, 64, 96)
        assert row.image_valid.tolist() == [row.t0_ns - 500_000_000 >= ep.t0_ns, True]


def test_the_run_planner_batch_carries_image_and_image_valid() -> None:
    torch = pytest.importorskip("torch")
    from types import SimpleNamespace

    from anchortools.drive.inputs import Row
    from anchortools.drive.planners import RunPlanner
    from anchortools.images import ImageSpec

    seen = {}

    def predict(batch, flow_steps=None, generator=None):
        seen.update(batch)
        z = torch.zeros(1, 3, 10, 2)
        return SimpleNamespace(trajectory=z[:, 0], candidates=z, topm_ids=torch.zeros(1, 3),
                               chosen=torch.zeros(1, dtype=torch.long))

    planner = object.__new__(RunPlanner)
    planner.trained = SimpleNamespace(model=SimpleNamespace(predict=predict),
                                      processor=lambda b: b)
    planner.frame, planner.flow_steps = "rep103", 2
    planner.generator = torch.Generator()
    planner.anchors_rep103 = np.zeros((3, 10, 2))
    planner.image_spec = ImageSpec.from_dict(IMAGES)
    image = np.random.default_rng(0).integers(0, 255, (3, 3, 64, 96), dtype=np.uint8)
    row = Row(0, np.zeros((4, 2)), 5.0, 0.0, 0.0, np.ones(2), np.ones(2), 2,
              np.zeros((8, 8), np.float32), np.zeros(8, bool), "drive", (0.0, 0.0, 0.0),
              image, np.array([False, True, True]))
    planner.plan(row)
    assert seen["image"].dtype == torch.uint8 and tuple(seen["image"].shape) == (1, 3, 3, 64, 96)
    assert (seen["image"][0].numpy() == image).all()
    assert seen["image_valid"].dtype == torch.bool
    assert seen["image_valid"].tolist() == [[False, True, True]]
    with pytest.raises(ValueError, match="camera frames"):
        planner.plan(Row(*[getattr(row, f) for f in ("t0_ns", "history", "speed", "accel",
                                                     "yaw_rate", "target_point",
                                                     "target_point_next", "command", "agents",
                                                     "agents_mask", "prompt", "pose")]))
    # a run without vision gets no image keys
    seen.clear()
    planner.image_spec = None
    planner.plan(row)
    assert "image" not in seen and "image_valid" not in seen


def test_run_vision_reads_the_config_defensively() -> None:
    from enum import Enum
    from types import SimpleNamespace

    from anchortools.drive.planners import run_vision

    class Vision(str, Enum):
        none = "none"
        patch = "patch"

    assert run_vision(SimpleNamespace(model_config=SimpleNamespace())) == "none"
    assert run_vision(SimpleNamespace(model_config=SimpleNamespace(vision="hf"))) == "hf"
    assert run_vision(SimpleNamespace(model_config=SimpleNamespace(vision=Vision.none))) == "none"
    assert run_vision(SimpleNamespace(model=SimpleNamespace(
        config=SimpleNamespace(vision=Vision.patch)))) == "patch"
    assert run_vision(SimpleNamespace()) == "none"


def _chain(tmp: Path, sim_manifest: dict, name: str = "ep.mcap") -> Path:
    """A run -> dataset -> log store -> sim logs chain of manifests (no model, no data)."""
    sim, logs, ds, run = tmp / "sim", tmp / "logs", tmp / "ds", tmp / "run"
    for d in (sim, logs, ds, run):
        d.mkdir(parents=True)
    (sim / name).write_bytes(b"")
    (sim / "manifest.json").write_text(json.dumps({"format_version": FORMAT_VERSION,
                                                   "kind": "sim_logs", **sim_manifest}))
    (logs / "manifest.json").write_text(json.dumps({
        "format_version": FORMAT_VERSION, "kind": "log_store",
        "inputs": [{"path": str(sim / name)}]}))
    (ds / "info.json").write_text("{}")
    (ds / "manifest.json").write_text(json.dumps({
        "format_version": FORMAT_VERSION, "kind": "dataset",
        "inputs": {"logs": {"path": str(logs)}}}))
    (run / "manifest.json").write_text(json.dumps({
        "format_version": FORMAT_VERSION, "kind": "run", "inputs": {"dataset": {"path": str(ds)}}}))
    return run


def test_drive_reads_the_training_camera_back(tmp_path: Path) -> None:
    from anchortools.drive.planners import training_camera
    from anchortools.errors import InputError
    from anchortools.sim.pipeline import plan_episodes

    spec = plan_episodes("roundabout", 1, 0, camera=True)[0]
    entry = {**asdict(spec), "status": "written"}
    rec = {**CameraSpec(side_m=30.0).as_dict(), "hz": 2.0, "format": "png"}
    run = _chain(tmp_path / "a", {"parameters": {"camera": True, "camera_spec": rec},
                                  "episodes": [{**entry, "file": "ep.mcap"}]})
    cam, hz, how = training_camera(run)
    assert cam == CameraSpec(side_m=30.0) and hz == 2.0 and "camera" in how
    # logs from before the spec was recorded: highway-env's world view
    old = {k: v for k, v in entry.items() if k != "camera_view"}
    run = _chain(tmp_path / "b", {"parameters": {"camera": True},
                                  "episodes": [{**old, "file": "ep.mcap"}]})
    assert training_camera(run)[0] == CameraSpec(view="world")
    # no camera in the logs, or a chain that breaks: None, and why
    run = _chain(tmp_path / "c", {"parameters": {}, "episodes": [
        {**entry, "camera": False, "file": "ep.mcap"}]})
    assert training_camera(run)[0] is None and "no camera" in training_camera(run)[2]
    # two cameras in one dataset: refused
    run = _chain(tmp_path / "d", {"parameters": {}, "episodes": [
        {**entry, "file": "ep.mcap"}, {**old, "file": "ep.mcap"}]})
    with pytest.raises(InputError, match="different cameras"):
        training_camera(run)
