"""`anchortools simulate`: expert episodes from highway-env written as ROS2 MCAP logs."""

from __future__ import annotations

import hashlib
import io
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("highway_env", reason="the sim extra (highway-env) is not installed")

from mcap.reader import make_reader
from mcap_ros2.reader import read_ros2_messages

from anchortools.geometry import quat_to_yaw, wrap_angle
from anchortools.sim import SimDependencyError, simulate
from anchortools.sim.recorder import sim_to_world

DT = 0.1
TYPES = {
    "/route": "nav_msgs/msg/Path",
    "/ego/odom": "nav_msgs/msg/Odometry",
    "/perception/objects": "vision_msgs/msg/Detection3DArray",
}


def _ns(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _read(path: Path) -> dict:
    """Everything a log holds, decoded with mcap_ros2 (independent of our writer)."""
    odom, dets, route, images, types = [], [], [], [], {}
    for m in read_ros2_messages(str(path)):
        types[m.channel.topic] = m.schema.name
        msg = m.ros_msg
        if m.channel.topic == "/ego/odom":
            p, q = msg.pose.pose.position, msg.pose.pose.orientation
            tw = msg.twist.twist
            odom.append((m.log_time_ns, _ns(msg.header.stamp), msg.header.frame_id,
                         msg.child_frame_id, p.x, p.y, float(quat_to_yaw(q.x, q.y, q.z, q.w)),
                         tw.linear.x, tw.linear.y))
        elif m.channel.topic == "/perception/objects":
            for d in msg.detections:
                c, q = d.bbox.center.position, d.bbox.center.orientation
                dets.append((_ns(msg.header.stamp), d.id, d.results[0].hypothesis.class_id,
                             c.x, c.y, float(quat_to_yaw(q.x, q.y, q.z, q.w)), d.bbox.size.x,
                             d.bbox.size.y))
        elif m.channel.topic == "/route":
            route.append(msg)
        else:
            images.append(msg)
    o = odom
    return {
        "types": types,
        "log_t": np.array([r[0] for r in o]), "t": np.array([r[1] for r in o]),
        "frames": {(r[2], r[3]) for r in o},
        "x": np.array([r[4] for r in o]), "y": np.array([r[5] for r in o]),
        "yaw": np.array([r[6] for r in o]), "vbx": np.array([r[7] for r in o]),
        "vby": np.array([r[8] for r in o]), "dets": dets, "route": route, "images": images,
    }


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim") / "logs"
    summary = simulate(out, "all", episodes=4, seed=3, duration=15.0, progress=False)
    return out, summary


def test_manifest_and_files(run):
    out, summary = run
    man = json.loads((out / "manifest.json").read_text())
    assert man["kind"] == "sim_logs"
    assert man["counts"]["requested"] == 4
    assert man["counts"]["written"] + man["counts"]["dropped"] == 4
    assert [e["scenario"] for e in man["episodes"]] == ["highway", "merge", "roundabout",
                                                        "intersection"]
    files = sorted(p.name for p in out.glob("*.mcap"))
    assert files == sorted(summary["files"])
    assert len({e["seed"] for e in man["episodes"]}) == 4
    assert man["speed"]["sim_steps_per_s"] > 0


def test_valid_ros2_mcap_at_10_hz(run):
    out, _ = run
    for path in sorted(out.glob("*.mcap")):
        with open(path, "rb") as fh:
            reader = make_reader(fh)
            assert reader.get_header().profile == "ros2"
            summary = reader.get_summary()
            assert {c.message_encoding for c in summary.channels.values()} == {"cdr"}
            assert {ci.compression for ci in summary.chunk_indexes} == {"zstd"}
            qos = {c.topic: c.metadata["offered_qos_profiles"] for c in summary.channels.values()}
        assert "durability: 1" in qos["/route"]  # latched (transient local)
        log = _read(path)
        assert log["types"] == TYPES
        assert log["frames"] == {("map", "base_link")}
        assert len(log["route"]) == 1 and len(log["route"][0].poses) > 10
        n = len(log["t"])
        assert n == 151  # 15 s at 10 Hz, both ends included
        assert np.all(np.diff(log["t"]) == 100_000_000)
        assert np.array_equal(log["t"], log["log_t"])


def test_yaw_follows_motion_and_speed_matches_positions(run):
    out, _ = run
    turned = 0.0
    for path in sorted(out.glob("*.mcap")):
        log = _read(path)
        x, y, yaw = log["x"], log["y"], log["yaw"]
        dx, dy = x[2:] - x[:-2], y[2:] - y[:-2]
        moving = np.hypot(dx, dy) > 2 * DT * 1.0
        motion = np.arctan2(dy, dx)
        assert moving.sum() > 50
        # The simulator's reference point is the car's centre, which moves at the bicycle
        # model's slip angle off the heading (up to ~0.3 rad in a tight turn); the logged
        # body-frame twist carries that slip. At the default rates (one simulator step per log
        # step) each step moves the car along its yaw at the start plus the slip of the step,
        # which the twist logged at its end reports: that holds to rounding.
        slip = np.arctan2(log["vby"], log["vbx"])
        fwd = np.arctan2(np.diff(y), np.diff(x))
        step_moving = np.hypot(np.diff(x), np.diff(y)) > DT * 1.0
        err = np.abs(wrap_angle(fwd - yaw[:-1] - slip[1:]))[step_moving]
        assert np.max(err) < 1e-6, path.name
        raw = np.abs(wrap_angle(motion - yaw[1:-1]))[moving]
        assert np.median(raw) < 0.02 and np.max(raw) < 0.35, path.name
        # speed in the body frame vs central differences of the positions
        speed = np.hypot(log["vbx"], log["vby"])[1:-1]
        d_speed = np.hypot(dx, dy) / (2 * DT)
        assert np.median(np.abs(speed - d_speed)) < 0.1, path.name
        assert np.max(np.abs(speed - d_speed)) < 0.6, path.name
        # and exactly (Euler step): each step covers the speed logged at its start times dt
        fwd_speed = np.hypot(np.diff(x), np.diff(y)) / DT
        assert np.allclose(fwd_speed, np.hypot(log["vbx"], log["vby"])[:-1], atol=1e-6)
        # body-frame twist rotated by yaw = world velocity
        c, s = np.cos(yaw), np.sin(yaw)
        vwx = (c * log["vbx"] - s * log["vby"])[1:-1]
        vwy = (s * log["vbx"] + c * log["vby"])[1:-1]
        assert np.median(np.hypot(vwx - dx / (2 * DT), vwy - dy / (2 * DT))) < 0.1
        turned = max(turned, float(np.max(np.abs(np.unwrap(yaw) - yaw[0]))))
    assert turned > np.radians(45), "no episode turned: the yaw sign test would be vacuous"


def test_detections_carry_stable_ids(run):
    out, _ = run
    for path in sorted(out.glob("*.mcap")):
        log = _read(path)
        tracks: dict[str, list] = defaultdict(list)
        per_msg: dict[int, list[str]] = defaultdict(list)
        for t, aid, cat, x, y, yaw, length, width in log["dets"]:
            tracks[aid].append((t, cat, x, y, yaw, length, width))
            per_msg[t].append(aid)
        assert tracks, path.name
        assert "0" not in tracks  # the ego is not a detection
        assert all(len(ids) == len(set(ids)) for ids in per_msg.values())
        for aid, rows in tracks.items():
            t = np.array([r[0] for r in rows])
            assert len({r[1] for r in rows}) == 1 and rows[0][1] in ("car", "truck", "barrier")
            assert len({(r[5], r[6]) for r in rows}) == 1
            xy = np.array([(r[2], r[3]) for r in rows])
            step = np.diff(t) == 100_000_000  # consecutive sightings
            jump = np.hypot(*np.diff(xy, axis=0).T)[step]
            assert np.all(jump < 40.0 * DT + 0.5), (path.name, aid)  # <= 40 m/s, no id swap


def test_route_and_frame_conversion():
    # highway-env: y down the screen, heading clockwise; world: y up, yaw counter-clockwise.
    x, y, yaw = sim_to_world(10.0, 4.0, 0.3)
    assert (x, y) == (10.0, -4.0) and yaw == pytest.approx(-0.3)
    # moving along +heading in the simulator moves along +yaw in the world
    h, step = 0.7, 1.0
    x1, y1, _ = sim_to_world(step * np.cos(h), step * np.sin(h), h)
    assert np.arctan2(y1, x1) == pytest.approx(yaw_w := sim_to_world(0, 0, h)[2])
    assert yaw_w == pytest.approx(-0.7)


def test_crashed_episode_is_dropped(tmp_path):
    out = tmp_path / "reckless"
    summary = simulate(out, "highway", episodes=2, seed=1, duration=15.0, driver="reckless",
                       progress=False)
    man = json.loads((out / "manifest.json").read_text())
    assert man["counts"]["dropped"] >= 1
    assert man["counts"]["written"] + man["counts"]["dropped"] == 2
    for d in man["dropped"]:
        assert "collided" in d["reason"]
        assert not (out / d["file"]).exists()
    assert len(list(out.glob("*.mcap"))) == summary["counts"]["written"]


def test_same_seed_same_bytes(tmp_path):
    a = simulate(tmp_path / "a", "roundabout", episodes=1, seed=7, duration=4.0, progress=False)
    b = simulate(tmp_path / "b", "roundabout", episodes=1, seed=7, duration=4.0, progress=False)
    c = simulate(tmp_path / "c", "roundabout", episodes=1, seed=8, duration=4.0, progress=False)

    def digest(folder: Path) -> str:
        return hashlib.sha256((folder / a["files"][0]).read_bytes()).hexdigest()

    assert a["files"] == b["files"]
    assert digest(tmp_path / "a") == digest(tmp_path / "b")
    la = _read(tmp_path / "a" / a["files"][0])
    lc = _read(tmp_path / "c" / c["files"][0])
    assert not np.allclose(np.c_[la["x"], la["y"]], np.c_[lc["x"], lc["y"]])


def test_camera_frames(tmp_path):
    from PIL import Image

    summary = simulate(tmp_path / "cam", "intersection", episodes=1, seed=0, duration=3.0,
                       camera=True, progress=False)
    log = _read(tmp_path / "cam" / summary["files"][0])
    assert len(log["images"]) == 7  # 2 Hz over 3 s, both ends
    img = np.asarray(Image.open(io.BytesIO(bytes(log["images"][0].data))))
    assert log["images"][0].format == "png"
    assert img.ndim == 3 and img.shape[2] == 3 and len(np.unique(img.reshape(-1, 3), axis=0)) > 3


def test_ingest_reads_back_what_was_logged(run, tmp_path):
    from anchortools.ingest.pipeline import ingest
    from anchortools.store import read_table, safe_id

    out, summary = run
    ingest([out], tmp_path / "store", progress=False)
    poses = read_table(tmp_path / "store", "poses").to_pandas()
    agents = read_table(tmp_path / "store", "agents").to_pandas()
    for name in summary["files"]:
        log = _read(out / name)
        lid = safe_id(Path(name).stem)
        p = poses[poses.log_id == lid].sort_values("t_ns")
        assert np.array_equal(p.t_ns.to_numpy(), log["t"])
        assert np.allclose(p.x, log["x"]) and np.allclose(p.y, log["y"])
        assert np.allclose(wrap_angle(p.yaw.to_numpy() - log["yaw"]), 0.0, atol=1e-9)
        a = agents[agents.log_id == lid].sort_values(["t_ns", "agent_id"])
        ref = sorted(log["dets"], key=lambda r: (r[0], r[1]))
        assert len(a) == len(ref)
        assert list(a.agent_id) == [r[1] for r in ref]
        assert list(a.category) == [r[2] for r in ref]
        assert np.allclose(a.x, [r[3] for r in ref]) and np.allclose(a.y, [r[4] for r in ref])
        assert np.allclose(a.length, [r[6] for r in ref], atol=1e-5)


def test_cli_runs_and_refuses_existing_output(tmp_path):
    from typer.testing import CliRunner

    from anchortools.cli.main import app

    out = tmp_path / "cli"
    runner = CliRunner()
    res = runner.invoke(app, ["simulate", "-o", str(out), "--scenario", "merge",
                              "--episodes", "1", "--duration", "2", "--json"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert summary["counts"]["requested"] == 1
    res = runner.invoke(app, ["simulate", "-o", str(out), "--episodes", "1", "--duration", "2"])
    assert res.exit_code == 2
    assert "exists" in res.output and len(res.output.strip().splitlines()) == 1


def test_missing_simulator_is_one_clear_error(monkeypatch, tmp_path):
    from anchortools.sim.pipeline import require_simulator

    monkeypatch.setitem(sys.modules, "highway_env", None)
    with pytest.raises(SimDependencyError, match=r"pip install 'anchortools\[sim\]'"):
        require_simulator()
    with pytest.raises(SimDependencyError):
        simulate(tmp_path / "x", "highway", episodes=1, duration=1.0, progress=False)
    assert not (tmp_path / "x").exists()


def test_expert_never_reverses_or_teleports(tmp_path):
    """highway-env lets IDM brake through zero speed (Vehicle.MIN_SPEED = -40) and pushes
    vehicles apart before a contact: the expert ego does neither. An intersection episode
    stopped and then backed up ~12 m before the fix; here every turn (left, straight, right),
    each of which stops and yields at the junction."""
    from anchortools.sim.pipeline import plan_episodes, simulate_episode

    written = 0
    for spec in plan_episodes("intersection", 3, 0, duration=25.0):
        entry = simulate_episode(spec, tmp_path)
        if entry["status"] != "written":
            continue
        written += 1
        log = _read(tmp_path / spec.file)
        assert np.all(log["vbx"] >= 0.0)
        step = np.stack([np.diff(log["x"]), np.diff(log["y"])], 1)
        heading = np.stack([np.cos(log["yaw"][:-1]), np.sin(log["yaw"][:-1])], 1)
        assert np.all(np.sum(step * heading, 1) >= -1e-9)  # never a step backwards
        assert np.max(np.hypot(*step.T)) <= DT * 40.0 + 1e-9  # no jump beyond MAX_SPEED * dt
    assert written >= 2
