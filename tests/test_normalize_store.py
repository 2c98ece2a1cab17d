"""`normalize` on real logs and whole stores: invariances, plausibility, the CLI contract."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import typer
from typer.testing import CliRunner

from anchortools import store
from anchortools.cli.normalize import register
from anchortools.geometry import wrap_angle
from anchortools.normalize import TrajectorySpec, from_preset, normalize, normalize_log
from anchortools.schema import POSES_SCHEMA, samples_schema

runner = CliRunner()
VECTORS = ("history", "future", "path", "target_point", "target_point_next")
SCALARS = ("speed", "accel", "yaw_rate")


def cli() -> typer.Typer:
    app = typer.Typer()

    @app.callback()
    def _root() -> None:
        """Test root."""

    register(app)
    return app


def kitti_arrays(shared: Path, n: int | None = None) -> dict[str, np.ndarray]:
    """KITTI 00 ground truth read directly: camera (z fwd, x right) to ground (x fwd, y left)."""
    p = np.loadtxt(shared / "evo" / "KITTI_00_gt.txt").reshape(-1, 3, 4)
    t = np.loadtxt(shared / "evo" / "KITTI_00_gt_times.txt")
    if n:
        p, t = p[:n], t[:n]
    return {
        "t_ns": np.round(t * 1e9).astype(np.int64),
        "x": p[:, 2, 3],
        "y": -p[:, 0, 3],
        "yaw": np.arctan2(-p[:, 0, 2], p[:, 2, 2]),
    }


def table(a: dict[str, np.ndarray], log_id: str = "kitti00", segment=None) -> pa.Table:
    n = len(a["t_ns"])
    return pa.table(
        {
            "log_id": [log_id] * n,
            "segment": np.zeros(n, np.int32) if segment is None else segment,
            "t_ns": a["t_ns"],
            "x": a["x"],
            "y": a["y"],
            "z": np.zeros(n),
            "yaw": a["yaw"],
            "speed": pa.nulls(n, pa.float32()),
        },
        schema=POSES_SCHEMA,
    )


def log_store(folder: Path, tables: dict[str, pa.Table]) -> Path:
    for lid, t in tables.items():
        store.write_partition(folder, "poses", lid, t)
    store.write_manifest(folder, "log_store", logs=[{"log_id": lid} for lid in tables])
    return folder


def vec(t: pa.Table, col: str) -> np.ndarray:
    return np.asarray(t.column(col).to_pylist(), np.float64)


@pytest.fixture(scope="module")
def kitti(shared_data: Path) -> dict[str, np.ndarray]:
    return kitti_arrays(shared_data)


@pytest.mark.parametrize("smooth", ["none", "savgol"])
def test_rigid_motion_and_clock_shift_leave_samples_unchanged(kitti, smooth: str) -> None:
    a = {k: v[:1600] for k, v in kitti.items()}
    spec = from_preset(smooth=smooth)
    ref, c_ref = normalize_log(table(a), spec)
    th, tx, ty, dt_ns = 2.1, 31234.5, -12001.25, 1_234_567_891
    c, s = math.cos(th), math.sin(th)
    moved = {
        "t_ns": a["t_ns"] + dt_ns,
        "x": c * a["x"] - s * a["y"] + tx,
        "y": s * a["x"] + c * a["y"] + ty,
        "yaw": wrap_angle(a["yaw"] + th),
    }
    out, c_out = normalize_log(table(moved), spec)
    assert c_out == c_ref and out.num_rows == ref.num_rows > 300
    for col in VECTORS + SCALARS:
        np.testing.assert_allclose(vec(out, col), vec(ref, col), atol=1e-5, rtol=0, err_msg=col)
    assert out.column("command").to_pylist() == ref.column("command").to_pylist()
    np.testing.assert_array_equal(
        out.column("t0_ns").to_numpy() - dt_ns, ref.column("t0_ns").to_numpy()
    )


def test_kitti_00_plausible_and_matches_an_independent_resampling(kitti) -> None:
    out, c = normalize_log(table(kitti), TrajectorySpec())
    speed = out.column("speed").to_numpy()
    assert 5 <= np.median(speed) <= 15 and speed.max() < 30
    assert c["dropped"]["implausible_speed"] == c["dropped"]["implausible_accel"] == 0
    assert np.abs(out.column("accel").to_numpy()).max() < 8  # a car, not a rocket
    cmds = c["commands"]
    assert cmds["1"] > 50 and cmds["2"] > 50 and cmds["4"] > cmds["1"] and cmds["3"] == 0
    path = vec(out, "path").reshape(-1, 20, 2)
    np.testing.assert_allclose(path[:, 0], 0, atol=1e-6)
    gaps = np.linalg.norm(np.diff(path, axis=1), axis=-1)
    moving = speed > 3
    # 1 m of arc between points: the chord is 1 m on straights, a little less across corners.
    assert (gaps[moving] <= 1 + 1e-5).all() and (gaps[moving] > 0.9).all()
    assert np.median(gaps[moving]) > 0.9999
    tp = vec(out, "target_point")
    d = np.linalg.norm(tp, axis=1)
    assert (d[moving] > 7.5).all() and (d[moving] <= 17.5 + 1e-3).all()
    # Independent float64 reference: scipy interpolation and an explicit rotation per sample.
    from scipy.interpolate import interp1d

    ts = kitti["t_ns"] / 1e9
    fx, fy = interp1d(ts, kitti["x"]), interp1d(ts, kitti["y"])
    fyaw = interp1d(ts, np.unwrap(kitti["yaw"]))
    fut = vec(out, "future").reshape(-1, 10, 2)
    hist = vec(out, "history").reshape(-1, 4, 2)
    rng = np.random.default_rng(7)
    for i in rng.choice(out.num_rows, 40, replace=False):
        t0 = out.column("t0_ns")[int(i)].as_py() / 1e9
        tq = t0 + np.arange(-4, 11) * 0.25
        yaw0 = float(fyaw(t0))
        rot = np.array([[math.cos(yaw0), math.sin(yaw0)], [-math.sin(yaw0), math.cos(yaw0)]])
        e = (np.stack([fx(tq), fy(tq)], -1) - [fx(t0), fy(t0)]) @ rot.T
        np.testing.assert_allclose(fut[i], e[5:], atol=1e-4)
        np.testing.assert_allclose(hist[i], e[:4], atol=1e-4)
        v = np.linalg.norm(e[5] - e[3]) / 0.5
        assert abs(speed[i] - v) < 1e-4


def test_savgol_reduces_noise_against_the_truth() -> None:
    rng = np.random.default_rng(1)
    t = np.arange(0, 60.0001, 0.05)
    r, v = 60.0, 10.0
    phi = v / r * t
    x, y = r * np.sin(phi), r * (1 - np.cos(phi))
    a = {"t_ns": np.round(t * 1e9).astype(np.int64), "x": x, "y": y, "yaw": phi}
    noisy = dict(a, x=x + rng.normal(0, 0.15, len(t)), y=y + rng.normal(0, 0.15, len(t)))
    truth, _ = normalize_log(table(a), TrajectorySpec())
    raw, _ = normalize_log(table(noisy), TrajectorySpec())
    smooth, _ = normalize_log(table(noisy), from_preset(smooth="savgol"))

    # Noise of 15 cm at 20 Hz makes some raw windows exceed 15 m/s^2 (dropped): compare the
    # windows all three kept.
    common = set(truth.column("t0_ns").to_pylist())
    for o in (raw, smooth):
        common &= set(o.column("t0_ns").to_pylist())
    assert len(common) > 40

    def rms(o: pa.Table, col: str) -> float:
        keep = np.isin(o.column("t0_ns").to_numpy(), list(common))
        ref = np.isin(truth.column("t0_ns").to_numpy(), list(common))
        return float(np.sqrt(np.mean((vec(o, col)[keep] - vec(truth, col)[ref]) ** 2)))

    assert rms(smooth, "future") < 0.6 * rms(raw, "future")
    assert rms(smooth, "speed") < 0.5 * rms(raw, "speed")


def test_store_end_to_end_cli_json_manifest_and_workers(tmp_path: Path, kitti) -> None:
    a = {k: v[:900] for k, v in kitti.items()}
    t = np.arange(0, 40.0001, 0.1)
    b = {"t_ns": np.round(t * 1e9).astype(np.int64), "x": 8 * t, "y": 0 * t, "yaw": 0 * t}
    seg = (t > 20).astype(np.int32)  # two segments: windows must not straddle them
    b_tab = table(
        {k: np.delete(v, [200, 201]) for k, v in b.items()}, "line", np.delete(seg, [200, 201])
    )
    logs = log_store(tmp_path / "logs", {"kitti00": table(a), "line": b_tab})
    out = tmp_path / "samples"
    res = runner.invoke(cli(), ["normalize", str(logs), "-o", str(out), "--json", "--workers", "2"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    m = store.read_manifest(out, kind="samples")
    assert summary["counts"] == m["counts"]
    assert (
        m["spec"]["steps"] == 10 and m["spec"]["dt"] == 0.25 and m["spec"]["preset"] == "simlingo"
    )
    assert m["spec"]["path_spacing_m"] == 1.0 and m["spec"]["target_min_m"] == 7.5
    assert m["inputs"]["manifest_sha256"] == store.file_sha256(logs / "manifest.json")
    for lid in ("kitti00", "line"):
        p = logs / m["inputs"]["poses"][lid]["path"]
        assert m["inputs"]["poses"][lid]["sha256"] == store.file_sha256(p)
        lc = m["logs"][lid]
        assert lc["windows"] == lc["samples"] + sum(lc["dropped"].values())
        assert sum(lc["commands"].values()) == lc["samples"]
    tot = m["counts"]
    assert tot["samples"] == sum(m["logs"][k]["samples"] for k in m["logs"])
    assert tot["dropped"]["gap"] == m["logs"]["line"]["dropped"]["gap"] > 0
    samples = store.read_table(out, "samples")
    assert samples.schema.equals(samples_schema(4, 10, 20))
    assert samples.num_rows == tot["samples"]
    assert len(set(samples.column("sample_id").to_pylist())) == samples.num_rows
    # One worker gives the same rows.
    res1 = runner.invoke(cli(), ["normalize", str(logs), "-o", str(tmp_path / "s1"), "--json"])
    assert res1.exit_code == 0, res1.output
    one = store.read_table(tmp_path / "s1", "samples")
    assert one.equals(samples)
    # Existing output: refused (one line, exit 2) unless --overwrite.
    res2 = runner.invoke(cli(), ["normalize", str(logs), "-o", str(out)])
    assert res2.exit_code == 2 and len(res2.stderr.strip().splitlines()) == 1
    res3 = runner.invoke(
        cli(),
        [
            "normalize",
            str(logs),
            "-o",
            str(out),
            "--overwrite",
            "--preset",
            "navsim",
            "--path-points",
            "10",
            "--stride",
            "1.0",
        ],
    )
    assert res3.exit_code == 0, res3.output
    nav = store.read_table(out, "samples")
    assert nav.schema.equals(samples_schema(4, 8, 10))
    assert nav.num_rows < samples.num_rows
    assert "samples from" in res3.stdout


def test_bad_inputs_one_line_exit_2_nothing_written(tmp_path: Path) -> None:
    out = tmp_path / "out"
    res = runner.invoke(cli(), ["normalize", str(tmp_path / "missing"), "-o", str(out)])
    assert res.exit_code == 2 and "no manifest.json" in res.stderr and not out.exists()
    # A store of another kind.
    other = tmp_path / "other"
    other.mkdir()
    store.write_manifest(other, "samples")
    res = runner.invoke(cli(), ["normalize", str(other), "-o", str(out)])
    assert res.exit_code == 2 and "log_store" in res.stderr and not out.exists()
    # A poses partition without the yaw column.
    bad = tmp_path / "bad"
    t = np.arange(0, 10.0, 0.1)
    tab = table({"t_ns": (t * 1e9).astype(np.int64), "x": t, "y": t, "yaw": t}, "a")
    tab = tab.drop_columns(["yaw"])
    store.write_partition(bad, "poses", "a", tab)
    store.write_manifest(bad, "log_store", logs=[{"log_id": "a"}])
    res = runner.invoke(cli(), ["normalize", str(bad), "-o", str(out)])
    assert res.exit_code == 2 and "part-0.parquet" in res.stderr and "yaw" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and not out.exists()
    # Unsorted rows.
    uns = tmp_path / "uns"
    tab = table({"t_ns": (t[::-1] * 1e9).astype(np.int64), "x": t, "y": t, "yaw": t}, "a")
    store.write_partition(uns, "poses", "a", tab)
    store.write_manifest(uns, "log_store", logs=[{"log_id": "a"}])
    res = runner.invoke(cli(), ["normalize", str(uns), "-o", str(out)])
    assert res.exit_code == 2 and "sorted" in res.stderr and not out.exists()
    # Logs too short for one window: an error naming the store, nothing written.
    a = {"t_ns": (t[:20] * 1e9).astype(np.int64), "x": t[:20], "y": 0 * t[:20], "yaw": 0 * t[:20]}
    short = log_store(tmp_path / "short", {"a": table(a, "a")})
    res = runner.invoke(cli(), ["normalize", str(short), "-o", str(out)])
    assert res.exit_code == 2 and "too_short_segment" in res.stderr and not out.exists()
    # An invalid spec.
    res = runner.invoke(cli(), ["normalize", str(short), "-o", str(out), "--steps", "0"])
    assert res.exit_code == 2 and "steps" in res.stderr and not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad", "other", "short", "uns"]


def test_library_entry_returns_the_manifest_and_reads_partition_without_log_id(
    tmp_path: Path,
) -> None:
    t = np.arange(0, 30.0001, 0.1)
    tab = table({"t_ns": (t * 1e9).astype(np.int64), "x": 9 * t, "y": 0 * t, "yaw": 0 * t}, "a")
    d = tmp_path / "logs" / "poses" / "log_id=a"
    d.mkdir(parents=True)
    pq.write_table(tab.drop_columns(["log_id"]), d / "part-0.parquet")  # Hive-style
    store.write_manifest(tmp_path / "logs", "log_store", logs=[{"log_id": "a"}, {"log_id": "b"}])
    m = normalize(tmp_path / "logs", tmp_path / "s", progress=False)
    assert m["kind"] == "samples" and m["counts"]["samples"] > 0
    assert any("b" in w for w in m["warnings"])
    got = store.read_table(tmp_path / "s", "samples")
    assert set(got.column("log_id").to_pylist()) == {"a"}


def test_through_ingest_on_real_logs(tmp_path: Path, shared_data: Path) -> None:
    from anchortools.ingest import pipeline as ingest_mod

    src = tmp_path / "kitti"
    src.mkdir()
    for name in ("KITTI_00_gt.txt", "KITTI_00_gt_times.txt"):
        (src / name).write_bytes((shared_data / "evo" / name).read_bytes())
    comma = shared_data / "comma2k19" / "b0c9d2329ad1606b_2018-08-02--08-34-47" / "40"
    logs = tmp_path / "logs"
    ingest_mod.ingest([src / "KITTI_00_gt.txt", comma], logs, progress=False)
    m = normalize(logs, tmp_path / "samples", progress=False)
    samples = store.read_table(tmp_path / "samples", "samples")
    assert m["counts"]["logs_with_samples"] == 2
    for lid in m["logs"]:
        part = samples.filter(pa.compute.equal(samples.column("log_id"), lid))
        speed = part.column("speed").to_numpy()
        assert part.num_rows > 50 and speed.max() < 40, lid
        if "kitti" in lid.lower():
            assert 5 <= np.median(speed) <= 15
        else:  # comma2k19 segment 40: highway, CAN speed 8-20 m/s
            assert 7 <= np.median(speed) <= 21


@pytest.mark.parametrize("smooth", ["none", "savgol"])
def test_kitti_00_fast_nav_identical_to_the_per_window_reference(kitti, smooth: str) -> None:
    """The vectorised nav step against its per-window definition on the whole of KITTI 00
    (float64 nav outputs to 1e-6 m, commands and counts equal), and the tables they make."""
    from anchortools.normalize.nav import segment_nav, segment_nav_reference
    from anchortools.normalize.pipeline import normalize_log_with

    spec = from_preset(smooth=smooth)
    checked = [0]

    def both(route, t0, x0, y0, yaw0, sp):
        fast = segment_nav(route, t0, x0, y0, yaw0, sp)
        ref = segment_nav_reference(route, t0, x0, y0, yaw0, sp)
        for k in ("path", "path_length", "target_point", "target_point_next"):
            np.testing.assert_allclose(getattr(fast, k), getattr(ref, k), rtol=0, atol=1e-6)
        for k in ("path_padded", "target_point_short", "target_point_next_short", "command"):
            np.testing.assert_array_equal(getattr(fast, k), getattr(ref, k), err_msg=k)
        np.testing.assert_array_equal(fast.command_short, ref.command_short)
        checked[0] += len(t0)
        return fast

    out, c = normalize_log(table(kitti), spec)
    mixed, c_mixed = normalize_log_with(table(kitti), spec, both)
    ref, c_ref = normalize_log_with(table(kitti), spec, segment_nav_reference)
    assert c == c_mixed == c_ref and checked[0] == c["samples"] == out.num_rows > 800
    assert out.equals(mixed)
    assert c["commands"]["1"] > 50 and c["commands"]["2"] > 50  # turns were compared, not only 4
    for col in ("sample_id", "t0_ns", "command"):
        assert out.column(col).to_pylist() == ref.column(col).to_pylist(), col
    for col in VECTORS + SCALARS:
        np.testing.assert_allclose(vec(out, col), vec(ref, col), rtol=2.4e-7, atol=1e-6)
