"""Table and pose-file readers: real files against independent computations, then mappings,
invariances and bad input."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.feather as pf
import pyarrow.parquet as pq
import pymap3d as pm
import pytest
from conftest import SHARED_DATA as DATA  # ../shared/data, or ANCHORTOOLS_SHARED_DATA
from scipy.spatial.transform import Rotation

from anchortools.errors import InputError
from anchortools.ingest import table_reader
from anchortools.ingest.base import IngestOptions, RawLog
from anchortools.ingest.table_reader import read_comma2k19, read_kitti, read_table_file

AV2_SCEN = (
    DATA
    / "av2-api/0a1e6f0a-1817-4a98-b02e-db8c9327d151"
    / "scenario_0a1e6f0a-1817-4a98-b02e-db8c9327d151.parquet"
)
AV2_SE3 = DATA / "av2-api/7fab2350-7eaf-3b7e-a39d-6937a4c1bede/city_SE3_egovehicle.feather"
INTERACTION = DATA / "interaction-dataset/vehicle_tracks_000.csv"
EUROC = DATA / "evo/V102_groundtruth.csv"
KITTI = DATA / "evo/KITTI_00_gt.txt"
KITTI_TIMES = DATA / "evo/KITTI_00_gt_times.txt"
COMMA = DATA / "comma2k19/b0c9d2329ad1606b_2018-08-02--08-34-47/40"

#: the real logs are required: a missing folder fails (naming it), as everywhere in the suite
pytestmark = pytest.mark.usefixtures("shared_data")

OPT = IngestOptions()


def read_all(path: Path, options: IngestOptions = OPT) -> list[RawLog]:
    return list(read_table_file(path, options))


def one(path: Path, options: IngestOptions = OPT) -> RawLog:
    logs = read_all(path, options)
    assert len(logs) == 1
    return logs[0]


def path_len(*cols: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(np.stack(cols, axis=1), axis=0), axis=1).sum())


def wrap(a: np.ndarray) -> np.ndarray:
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def yaw_from_wxyz(w, x, y, z) -> np.ndarray:
    """Heading of the body x axis, via scipy (independent of anchortools.geometry)."""
    m = Rotation.from_quat(np.stack([x, y, z, w], axis=1)).as_matrix()
    return np.arctan2(m[:, 1, 0], m[:, 0, 0])


def check_info(raw: RawLog) -> None:
    for key in ("pose_source", "clock", "candidates", "world_frame"):
        assert key in raw.info, key


# --- real files -----------------------------------------------------------------------------


def test_av2_scenario_real() -> None:
    ref = pq.read_table(AV2_SCEN).to_pandas()
    raw = one(AV2_SCEN)
    check_info(raw)
    assert raw.log_id == "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
    assert raw.info["world_frame"] == "city" and raw.info["city"] == "austin"
    ego = ref[ref.track_id == "AV"].sort_values("timestep")
    p = raw.poses
    assert len(p) == len(ego) == 110
    order = np.argsort(p.t_ns)
    start, end = int(ref.start_timestamp.iloc[0]), int(ref.end_timestamp.iloc[0])
    assert p.t_ns[order][0] == start and p.t_ns[order][-1] == end
    assert np.all(np.diff(p.t_ns[order]) == 100_000_000)  # 10 Hz: 110 poses cover 11 s
    assert (len(p)) * 0.1 == pytest.approx(11.0)
    np.testing.assert_allclose(p.x[order], ego.position_x.to_numpy())
    np.testing.assert_allclose(p.y[order], ego.position_y.to_numpy())
    np.testing.assert_allclose(p.yaw[order], ego.heading.to_numpy())
    np.testing.assert_allclose(
        p.speed[order], np.hypot(ego.velocity_x, ego.velocity_y).to_numpy(), rtol=1e-6
    )
    length = path_len(ego.position_x.to_numpy(), ego.position_y.to_numpy())
    assert length == pytest.approx(55.0, abs=1.0)
    assert path_len(p.x[order], p.y[order]) == pytest.approx(length)
    a = raw.agents
    others = ref[ref.track_id != "AV"]
    assert a is not None and len(a) == len(others) == 2324
    assert len(set(a.agent_id.tolist())) == others.track_id.nunique() == 57
    assert sorted(set(a.category.tolist())) == sorted(others.object_type.unique())
    assert np.isnan(a.length).all() and np.isnan(a.width).all()  # AV2 has no box sizes
    # one agent row, matched by (track, time)
    row = others.iloc[123]
    t = start + int(row.timestep) * 100_000_000
    k = np.flatnonzero((a.agent_id == row.track_id) & (a.t_ns == t))
    assert len(k) == 1
    assert a.x[k[0]] == row.position_x and a.yaw[k[0]] == row.heading
    assert a.vx[k[0]] == pytest.approx(row.velocity_x, rel=1e-6)


def test_av2_city_se3_real() -> None:
    ref = pf.read_table(AV2_SE3)
    raw = one(AV2_SE3)
    check_info(raw)
    assert raw.format == "feather" and raw.info["world_frame"] == "city"
    assert raw.log_id == "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"  # the log's folder
    p = raw.poses
    assert len(p) == ref.num_rows == 2706
    np.testing.assert_array_equal(p.t_ns, ref["timestamp_ns"].to_numpy())
    c = {n: ref[n].to_numpy() for n in ref.column_names}
    np.testing.assert_array_equal(p.x, c["tx_m"])
    np.testing.assert_array_equal(p.y, c["ty_m"])
    np.testing.assert_array_equal(p.z, c["tz_m"])
    yaw = yaw_from_wxyz(c["qw"], c["qx"], c["qy"], c["qz"])
    assert np.abs(wrap(p.yaw - yaw)).max() < 1e-9
    assert (p.t_ns[-1] - p.t_ns[0]) / 1e9 == pytest.approx(15.95, abs=0.01)
    assert 1e9 / np.median(np.diff(p.t_ns)) == pytest.approx(200, rel=0.05)
    assert path_len(p.x, p.y, p.z) == pytest.approx(74.9, abs=0.3)
    assert np.isnan(p.speed).all()


def test_interaction_real_ego_and_agents() -> None:
    ref = pl.read_csv(INTERACTION, infer_schema_length=None)
    raw = one(INTERACTION)
    check_info(raw)
    counts = ref.group_by("track_id").len()
    assert counts.height == 2
    # default ego: the track with the most frames (track 1, 100 rows)
    ego = ref.filter(pl.col("track_id") == 1)
    assert raw.info["pose_source"]["track_id"] == "1" and len(raw.poses) == ego.height == 100
    np.testing.assert_array_equal(raw.poses.t_ns, ego["timestamp_ms"].to_numpy() * 1_000_000)
    np.testing.assert_array_equal(raw.poses.x, ego["x"].cast(pl.Float64).to_numpy())
    np.testing.assert_array_equal(raw.poses.yaw, ego["psi_rad"].to_numpy())
    np.testing.assert_allclose(raw.poses.speed, np.hypot(ego["vx"], ego["vy"]))
    a = raw.agents
    assert a is not None and len(a) == 70 and set(a.agent_id.tolist()) == {"2"}
    # psi_rad is 0 for the first 100 rows and 3.1415 after: still read as a float
    np.testing.assert_allclose(a.yaw, 3.1415)
    np.testing.assert_allclose(a.length, 4.0)
    np.testing.assert_allclose(a.width, 1.8, rtol=1e-6)
    assert set(a.category.tolist()) == {"car"}


def test_interaction_ego_track_option() -> None:
    raw = one(INTERACTION, IngestOptions(mapping={"ego_track": "2"}))
    assert len(raw.poses) == 70 and raw.info["ego_rule"] == "option ego_track"
    np.testing.assert_allclose(raw.poses.yaw, 3.1415)
    assert raw.agents is not None and set(raw.agents.agent_id.tolist()) == {"1"}
    with pytest.raises(InputError, match="no track '9'"):
        one(INTERACTION, IngestOptions(mapping={"ego_track": "9"}))


def test_euroc_real() -> None:
    ref = np.loadtxt(EUROC, delimiter=",", comments="#")
    raw = one(EUROC)
    check_info(raw)
    assert raw.info["pose_source"]["preset"] == "euroc"
    p = raw.poses
    assert len(p) == len(ref) == 16702
    np.testing.assert_array_equal(p.t_ns, ref[:, 0].astype(np.int64))
    np.testing.assert_allclose(np.stack([p.x, p.y, p.z], 1), ref[:, 1:4])
    yaw = yaw_from_wxyz(ref[:, 4], ref[:, 5], ref[:, 6], ref[:, 7])
    assert np.abs(wrap(p.yaw - yaw)).max() < 1e-9
    np.testing.assert_allclose(p.speed, np.linalg.norm(ref[:, 8:11], axis=1), rtol=1e-6)
    assert (p.t_ns[-1] - p.t_ns[0]) / 1e9 == pytest.approx(83.5, abs=0.01)
    assert 1e9 / np.median(np.diff(p.t_ns)) == pytest.approx(200, rel=0.01)
    assert path_len(p.x, p.y, p.z) == pytest.approx(75.9, abs=0.1)


def test_kitti_real() -> None:
    m = np.loadtxt(KITTI).reshape(-1, 3, 4)
    ts = np.loadtxt(KITTI_TIMES)
    raws = list(read_kitti(KITTI, OPT))
    assert len(raws) == 1
    raw = raws[0]
    check_info(raw)
    p = raw.poses
    assert raw.log_id == "KITTI_00_gt" and raw.info["world_frame"] == "kitti_ground"
    assert len(p) == 4541
    assert (p.t_ns[-1] - p.t_ns[0]) / 1e9 == pytest.approx(470.58, abs=0.01)
    np.testing.assert_array_equal(p.t_ns, np.rint(ts * 1e9).astype(np.int64))
    tx, ty, tz = m[:, 0, 3], m[:, 1, 3], m[:, 2, 3]
    np.testing.assert_allclose(p.x, tz)  # forward
    np.testing.assert_allclose(p.y, -tx)  # left
    np.testing.assert_allclose(p.z, -ty)  # up
    assert path_len(tx, ty, tz) == pytest.approx(3724.2, abs=1.0)  # 3.72 km
    assert path_len(p.x, p.y, p.z) == pytest.approx(path_len(tx, ty, tz))
    # camera forward (third column of R) in the ground plane
    np.testing.assert_allclose(p.yaw, np.arctan2(-m[:, 0, 2], m[:, 2, 2]), atol=1e-12)
    assert abs(p.yaw[0]) < 1e-9
    # the car drives where the camera looks
    dx, dy = p.x[2:] - p.x[:-2], p.y[2:] - p.y[:-2]  # central differences
    moving = np.hypot(dx, dy) > 1.0
    err = np.degrees(np.abs(wrap(p.yaw[1:-1] - np.arctan2(dy, dx))))[moving]
    assert np.median(err) < 2.0 and np.percentile(err, 95) < 5.0


def test_comma2k19_real() -> None:
    gp = COMMA / "global_pose"
    pos = np.load(gp / "frame_positions")
    vel = np.load(gp / "frame_velocities")
    t = np.load(gp / "frame_times")
    raws = list(read_comma2k19(COMMA, OPT))
    assert len(raws) == 1
    raw = raws[0]
    check_info(raw)
    p = raw.poses
    assert raw.log_id == "b0c9d2329ad1606b_2018-08-02--08-34-47_40"
    assert len(p) == 1200
    assert 1e9 / np.median(np.diff(p.t_ns)) == pytest.approx(20, rel=0.01)
    assert (p.t_ns[-1] - p.t_ns[0]) / 1e9 == pytest.approx(59.95, abs=0.01)
    np.testing.assert_array_equal(p.t_ns, np.rint(t * 1e9).astype(np.int64))
    # origin on the San Francisco peninsula (I-280 at Daly City)
    o = raw.info["origin"]
    assert 37.5 < o["lat"] < 37.9 and -122.6 < o["lon"] < -122.3
    assert raw.info["world_frame"].startswith("enu@37.72")
    # ENU by an explicit rotation at the origin (pymap3d only for the origin's lat/lon)
    lat, lon = np.radians(o["lat"]), np.radians(o["lon"])
    enu = np.array(
        [
            [-np.sin(lon), np.cos(lon), 0.0],
            [-np.sin(lat) * np.cos(lon), -np.sin(lat) * np.sin(lon), np.cos(lat)],
            [np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)],
        ]
    )
    local = (pos - pos[0]) @ enu.T
    np.testing.assert_allclose(np.stack([p.x, p.y, p.z], 1), local, atol=1e-4)
    assert path_len(pos[:, 0], pos[:, 1], pos[:, 2]) == pytest.approx(1012, abs=5)
    np.testing.assert_allclose(p.speed, np.linalg.norm(vel, axis=1), rtol=1e-6)
    # heading agrees with the velocity direction and with the direction of motion
    v_enu = vel @ enu.T
    err = np.degrees(np.abs(wrap(p.yaw - np.arctan2(v_enu[:, 1], v_enu[:, 0]))))
    assert np.median(err) < 2.0 and err.max() < 5.0
    motion = np.arctan2(np.diff(p.y), np.diff(p.x))
    assert np.median(np.degrees(np.abs(wrap(p.yaw[:-1] - motion)))) < 3.0
    assert raw.info["heading_vs_velocity_deg"]["max"] < 5.0
    can = raw.info["can_speed"]
    assert can["overlap"] > 1000 and can["rms_diff_mps"] < 0.5
    assert pm.ecef2geodetic(*pos[0])[0] == pytest.approx(o["lat"])


def test_real_files_through_the_pipeline() -> None:
    from anchortools.ingest.detect import sniff_format
    from anchortools.ingest.pipeline import ingest_unit

    expect = {
        AV2_SCEN: 110,
        AV2_SE3: 2706,
        INTERACTION: 100,
        EUROC: 16702,
        KITTI: 4541,
        COMMA: 1200,
    }
    for path, n in expect.items():
        logs, _rec = ingest_unit(path, sniff_format(path))
        assert len(logs) == 1 and logs[0].poses.num_rows == n, path
        assert logs[0].record["counts"]["non_finite"] == 0


# --- mapped tables --------------------------------------------------------------------------


def write_table(df: pl.DataFrame, path: Path) -> Path:
    if path.suffix == ".csv":
        df.write_csv(path)
    elif path.suffix == ".parquet":
        df.write_parquet(path)
    else:
        pf.write_feather(df.to_arrow(), path)
    return path


def assert_same_poses(a: RawLog, b: RawLog, speed: bool = True) -> None:
    np.testing.assert_array_equal(a.poses.t_ns, b.poses.t_ns)
    for c in ("x", "y", "z"):
        np.testing.assert_allclose(getattr(a.poses, c), getattr(b.poses, c), rtol=0, atol=1e-9)
    assert np.abs(wrap(a.poses.yaw - b.poses.yaw)).max() < 1e-9
    if speed:
        np.testing.assert_allclose(a.poses.speed, b.poses.speed, rtol=1e-6, equal_nan=True)


@pytest.mark.parametrize("suffix", [".csv", ".parquet", ".feather"])
def test_mapping_matches_euroc_preset(tmp_path: Path, suffix: str) -> None:
    src = pl.read_csv(EUROC, infer_schema_length=None)
    cols = src.columns
    df = src.select(
        pl.col(cols[0]).alias("stamp"),
        *(pl.col(cols[i]).alias(n) for i, n in enumerate(["px", "py", "pz"], 1)),
        *(pl.col(cols[i]).alias(n) for i, n in enumerate(["w", "i", "j", "k"], 4)),
        *(pl.col(cols[i]).alias(n) for i, n in enumerate(["u", "v", "s"], 8)),
    )
    path = write_table(df, tmp_path / f"poses{suffix}")
    mapping = {
        "t_ns": "stamp",
        "x": "px",
        "y": "py",
        "z": "pz",
        "qw": "w",
        "qx": "i",
        "qy": "j",
        "qz": "k",
        "vx": "u",
        "vy": "v",
        "vz": "s",
    }
    got = one(path, IngestOptions(mapping=mapping))
    assert got.format == suffix[1:] and got.log_id == "poses"
    assert_same_poses(got, one(EUROC))


@pytest.mark.parametrize("suffix", [".csv", ".parquet", ".feather"])
def test_mapping_matches_av2_ego_with_time_units(tmp_path: Path, suffix: str) -> None:
    ref = one(AV2_SCEN)
    p = ref.poses
    df = pl.DataFrame(
        {
            "time_s": p.t_ns / 1e9,
            "east": p.x,
            "north": p.y,
            "heading": p.yaw,
            "v": p.speed.astype(np.float64),
            "alt": p.z,
        }
    )
    path = write_table(df, tmp_path / f"ego{suffix}")
    opts = IngestOptions(
        mapping={
            "t_ns": "time_s",
            "x": "east",
            "y": "north",
            "z": "alt",
            "yaw": "heading",
            "speed": "v",
        },
        time_unit="s",
    )
    got = one(path, opts)
    # float seconds near 3.16e8 s carry ~60 ns of resolution: compare to the microsecond
    assert np.abs(got.poses.t_ns - p.t_ns).max() < 1_000
    np.testing.assert_allclose(got.poses.x, p.x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.poses.yaw, p.yaw)
    np.testing.assert_allclose(got.poses.speed, p.speed)
    # integer milliseconds, no z column (z = 0)
    df_ms = df.with_columns((pl.col("time_s") * 1000).round(0).cast(pl.Int64).alias("ms"))
    path = write_table(df_ms.drop("alt", "time_s"), tmp_path / f"ms{suffix}")
    got = one(
        path,
        IngestOptions(
            mapping={"t_ns": "ms", "x": "east", "y": "north", "yaw": "heading"}, time_unit="ms"
        ),
    )
    assert np.all(np.diff(got.poses.t_ns) == 100_000_000)
    assert np.all(got.poses.z == 0) and np.isnan(got.poses.speed).all()


def test_mapping_datetime_column(tmp_path: Path) -> None:
    t = np.array([1_700_000_000_000_000_000 + k * 50_000_000 for k in range(5)], np.int64)
    df = pl.DataFrame(
        {
            "when": pl.Series(t).cast(pl.Datetime("ns")),
            "a": np.arange(5.0),
            "b": np.zeros(5),
            "h": np.full(5, 0.3),
        }
    )
    path = write_table(df, tmp_path / "dt.parquet")
    got = one(path, IngestOptions(mapping={"t_ns": "when", "x": "a", "y": "b", "yaw": "h"}))
    np.testing.assert_array_equal(got.poses.t_ns, t)


def store_frame(p, log_id: str) -> pl.DataFrame:
    return pl.DataFrame(
        {
            "log_id": [log_id] * len(p),
            "t_ns": p.t_ns,
            "x": p.x,
            "y": p.y,
            "z": p.z,
            "yaw": p.yaw,
            "speed": p.speed,
        },
    )


@pytest.mark.parametrize("suffix", [".csv", ".parquet", ".feather"])
def test_store_columns_two_logs(
    tmp_path: Path, suffix: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    se3 = one(AV2_SE3).poses
    av2 = one(AV2_SCEN).poses
    a, b = store_frame(se3, "city_log"), store_frame(av2, "scenario/1")
    # interleave the two logs and stream in small batches: each log must come back whole
    both = pl.concat([a, b]).with_row_index("i").sort(pl.col("i") % 7, "i").drop("i")
    monkeypatch.setattr(table_reader, "BATCH_ROWS", 97)
    path = write_table(both, tmp_path / f"store{suffix}")
    logs = {r.log_id: r for r in read_all(path)}
    assert set(logs) == {"city_log", "scenario_1"}  # ids made path-safe
    for raw, ref in ((logs["city_log"], se3), (logs["scenario_1"], av2)):
        assert raw.info["pose_source"]["preset"] == "store"
        order = np.argsort(raw.poses.t_ns, kind="stable")
        ref_order = np.argsort(ref.t_ns, kind="stable")
        np.testing.assert_array_equal(raw.poses.t_ns[order], ref.t_ns[ref_order])
        np.testing.assert_allclose(raw.poses.x[order], ref.x[ref_order], rtol=0, atol=1e-9)
        np.testing.assert_allclose(raw.poses.yaw[order], ref.yaw[ref_order], atol=1e-12)


def test_store_partition_file_reads_back(tmp_path: Path) -> None:
    """A log store's own poses/log_id=ID/part-0.parquet is a valid input."""
    from anchortools.ingest.pipeline import ingest_unit, write_log_tables

    logs, _ = ingest_unit(AV2_SE3, "feather")
    write_log_tables(tmp_path, logs[0])
    part = next((tmp_path / "poses").rglob("*.parquet"))
    raw = one(part)
    assert raw.log_id == logs[0].log_id
    np.testing.assert_array_equal(raw.poses.t_ns, logs[0].poses["t_ns"].to_numpy())


# --- invariance -----------------------------------------------------------------------------


def rigid(x, y, theta, dx, dy):
    c, s = np.cos(theta), np.sin(theta)
    return c * x - s * y + dx, s * x + c * y + dy


def test_rigid_transform_av2_scenario(tmp_path: Path) -> None:
    theta, dx, dy = 0.7, 123.0, -45.0
    t = pq.read_table(AV2_SCEN)
    d = {n: t[n].to_numpy() for n in t.column_names}
    px, py = rigid(d["position_x"], d["position_y"], theta, dx, dy)
    vx, vy = rigid(d["velocity_x"], d["velocity_y"], theta, 0.0, 0.0)
    moved = t
    for name, arr in (
        ("position_x", px),
        ("position_y", py),
        ("velocity_x", vx),
        ("velocity_y", vy),
        ("heading", d["heading"] + theta),
    ):
        moved = moved.set_column(moved.schema.get_field_index(name), name, pa.array(arr))
    path = tmp_path / "moved.parquet"
    pq.write_table(moved, path)
    ref, got = one(AV2_SCEN), one(path)
    ex, ey = rigid(ref.poses.x, ref.poses.y, theta, dx, dy)
    np.testing.assert_allclose(got.poses.x, ex, atol=1e-9)
    np.testing.assert_allclose(got.poses.y, ey, atol=1e-9)
    assert np.abs(wrap(got.poses.yaw - ref.poses.yaw - theta)).max() < 1e-12
    np.testing.assert_allclose(got.poses.speed, ref.poses.speed, rtol=1e-6)
    ax, ay = rigid(ref.agents.x, ref.agents.y, theta, dx, dy)
    np.testing.assert_allclose(got.agents.x, ax, atol=1e-9)
    np.testing.assert_allclose(got.agents.y, ay, atol=1e-9)
    avx, avy = rigid(ref.agents.vx, ref.agents.vy, theta, 0, 0)
    np.testing.assert_allclose(got.agents.vx, avx, atol=1e-4)
    np.testing.assert_allclose(got.agents.vy, avy, atol=1e-4)


def test_rigid_transform_quaternion_table(tmp_path: Path) -> None:
    theta, dx, dy = -2.1, 10.0, 5000.0
    t = pf.read_table(AV2_SE3)
    d = {n: t[n].to_numpy() for n in t.column_names}
    rot = Rotation.from_euler("z", theta) * Rotation.from_quat(
        np.stack([d["qx"], d["qy"], d["qz"], d["qw"]], 1)
    )
    q = rot.as_quat()  # x, y, z, w
    x, y = rigid(d["tx_m"], d["ty_m"], theta, dx, dy)
    df = pl.DataFrame(
        {
            "timestamp_ns": d["timestamp_ns"],
            "qw": q[:, 3],
            "qx": q[:, 0],
            "qy": q[:, 1],
            "qz": q[:, 2],
            "tx_m": x,
            "ty_m": y,
            "tz_m": d["tz_m"],
        }
    )
    folder = tmp_path / "moved-log"
    folder.mkdir()
    path = write_table(df, folder / "city_SE3_egovehicle.feather")
    ref, got = one(AV2_SE3), one(path)
    assert got.log_id == "moved-log"
    ex, ey = rigid(ref.poses.x, ref.poses.y, theta, dx, dy)
    np.testing.assert_allclose(got.poses.x, ex, atol=1e-8)
    np.testing.assert_allclose(got.poses.y, ey, atol=1e-8)
    assert np.abs(wrap(got.poses.yaw - ref.poses.yaw - theta)).max() < 1e-9


def test_rigid_transform_kitti(tmp_path: Path) -> None:
    """Turning the world about the camera's vertical (y, down) axis adds to the ground yaw."""
    theta = 0.4
    m = np.loadtxt(KITTI).reshape(-1, 3, 4)
    # a ground-yaw rotation of theta (CCW seen from above) is a camera-frame rotation about -y
    c, s = np.cos(theta), np.sin(theta)
    r = np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])
    moved = np.einsum("ij,njk->nik", r, m)
    moved[:, :, 3] += np.array([3.0, 0.0, -7.0])
    path = tmp_path / "moved.txt"
    np.savetxt(path, moved.reshape(-1, 12))
    shutil.copy(KITTI_TIMES, tmp_path / "moved_times.txt")
    ref, got = next(read_kitti(KITTI, OPT)), next(read_kitti(path, OPT))
    ex, ey = rigid(ref.poses.x, ref.poses.y, theta, -7.0, -3.0)
    np.testing.assert_allclose(got.poses.x, ex, atol=1e-6)
    np.testing.assert_allclose(got.poses.y, ey, atol=1e-6)
    np.testing.assert_allclose(got.poses.z, ref.poses.z, atol=1e-6)
    assert np.abs(wrap(got.poses.yaw - ref.poses.yaw - theta)).max() < 1e-6


# --- KITTI times ----------------------------------------------------------------------------


def test_kitti_times_options(tmp_path: Path) -> None:
    lines = KITTI.read_text().splitlines()[:50]
    path = tmp_path / "seq.txt"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(InputError, match="no times file") as err:
        next(read_kitti(path, OPT))
    assert str(path) in str(err.value)
    raw = next(read_kitti(path, IngestOptions(mapping={"rate_hz": "10"})))
    assert np.all(np.diff(raw.poses.t_ns) == 100_000_000) and raw.warnings
    (tmp_path / "times.txt").write_text("\n".join(str(0.1 * k) for k in range(49)) + "\n")
    with pytest.raises(InputError, match="49 times for 50 poses"):
        next(read_kitti(path, OPT))
    (tmp_path / "times.txt").write_text("\n".join(str(0.1 * k) for k in range(50)) + "\n")
    assert len(next(read_kitti(path, OPT)).poses) == 50
    bad = tmp_path / "bad.txt"
    bad.write_text("1 2 3 4 5 6\n")
    with pytest.raises(InputError, match="expected 12"):
        next(read_kitti(bad, IngestOptions(mapping={"rate_hz": "10"})))


def test_comma_missing_array(tmp_path: Path) -> None:
    seg = tmp_path / "route" / "3"
    shutil.copytree(COMMA, seg)
    (seg / "global_pose" / "frame_velocities").unlink()
    with pytest.raises(InputError, match="frame_velocities"):
        next(read_comma2k19(seg, OPT))
    np.save(seg / "global_pose" / "frame_velocities.npy", np.zeros((5, 3)))
    (seg / "global_pose" / "frame_velocities.npy").rename(seg / "global_pose" / "frame_velocities")
    with pytest.raises(InputError, match="has 5 rows, frame_times has 1200"):
        next(read_comma2k19(seg, OPT))


# --- bad input ------------------------------------------------------------------------------


def test_missing_mapped_columns(tmp_path: Path) -> None:
    path = write_table(
        pl.DataFrame({"stamp": [1, 2], "px": [0.0, 1.0], "py": [0.0, 0.0]}), tmp_path / "t.csv"
    )
    opts = IngestOptions(mapping={"t_ns": "stamp", "x": "px", "y": "py", "yaw": "heading"})
    with pytest.raises(InputError) as err:
        read_all(path, opts)
    msg = str(err.value)
    assert str(path) in msg and "'heading'" in msg and "'stamp'" in msg and "\n" not in msg
    with pytest.raises(InputError, match="match no preset"):
        read_all(path)
    with pytest.raises(InputError, match="unknown mapping key"):
        read_all(path, IngestOptions(mapping={"t": "stamp", "x": "px"}))
    with pytest.raises(InputError, match="unknown table preset"):
        read_all(path, IngestOptions(preset="nuscenes"))
    with pytest.raises(InputError, match=r"missing column.*preset av2-city-se3"):
        read_all(path, IngestOptions(preset="av2-city-se3"))


def test_unreadable_bytes(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    junk = tmp_path / "junk.parquet"
    junk.write_bytes(rng.integers(0, 256, 4096, dtype=np.uint8).tobytes())
    with pytest.raises(InputError, match="not a Parquet, Feather or CSV"):
        read_all(junk)
    fake = tmp_path / "fake.parquet"
    fake.write_bytes(b"PAR1" + rng.integers(0, 256, 4096, dtype=np.uint8).tobytes())
    with pytest.raises(InputError, match="unreadable parquet") as err:
        read_all(fake)
    assert str(fake) in str(err.value)
    cut = tmp_path / "cut.feather"
    cut.write_bytes(AV2_SE3.read_bytes()[:5000])
    with pytest.raises(InputError):
        read_all(cut)


def test_header_only_and_nan_tables(tmp_path: Path) -> None:
    head = tmp_path / "head.csv"
    head.write_text("log_id,t_ns,x,y,z,yaw\n")
    with pytest.raises(InputError, match="no poses"):
        read_all(head)
    empty_map = tmp_path / "empty.csv"
    empty_map.write_text("stamp,px,py,h\n")
    with pytest.raises(InputError, match="no poses"):
        read_all(
            empty_map, IngestOptions(mapping={"t_ns": "stamp", "x": "px", "y": "py", "yaw": "h"})
        )
    n = 20
    nan = pl.DataFrame(
        {
            "t_ns": np.arange(n) * 10**8,
            "x": np.full(n, np.nan),
            "y": np.full(n, np.nan),
            "z": np.zeros(n),
            "yaw": np.zeros(n),
        }
    )
    path = write_table(nan, tmp_path / "nan.parquet")
    with pytest.raises(InputError, match="no finite poses"):
        read_all(path)
    # partial NaN passes through for the pipeline to count and drop
    x = np.arange(n, dtype=float)
    x[3] = np.nan
    part = write_table(nan.with_columns(x=x, y=np.zeros(n)), tmp_path / "part.parquet")
    raw = one(part)
    assert np.isnan(raw.poses.x).sum() == 1 and len(raw.poses) == n


def test_interaction_cases_and_feather_v1(tmp_path: Path) -> None:
    """Prediction-split CSVs carry a case_id: one log per case. Feather v1 is read too."""
    src = pl.read_csv(INTERACTION, infer_schema_length=None)
    two = pl.concat(
        [
            src.with_columns(case_id=pl.lit(1.0), x=pl.col("x").cast(pl.Float64)),
            src.with_columns(case_id=pl.lit(2.0), x=pl.col("x") + 100.0),
        ]
    )
    path = write_table(two, tmp_path / "val.csv")
    logs = read_all(path)
    assert [r.log_id for r in logs] == ["val_1", "val_2"]
    np.testing.assert_allclose(logs[1].poses.x, logs[0].poses.x + 100.0)
    v1 = tmp_path / "v1.feather"
    with pytest.warns(DeprecationWarning):
        pf.write_feather(pf.read_table(AV2_SE3), v1, version=1)
    assert v1.read_bytes()[:4] == b"FEA1"
    assert_same_poses(one(v1), one(AV2_SE3), speed=False)
    with pytest.raises(InputError, match="not both"):
        read_all(v1, IngestOptions(preset="av2-city-se3", mapping={"x": "tx_m"}))
