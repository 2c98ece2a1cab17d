"""`anchortools ingest` end to end: the CLI contract, folders, skip mode, workers, the manifest."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import jsonschema
import numpy as np
import polars as pl
import pytest
from typer.testing import CliRunner

from anchortools.cli.main import app
from anchortools.errors import InputError
from anchortools.ingest.pipeline import ingest

REPO = Path(__file__).resolve().parents[1]
runner = CliRunner()


def _schema() -> dict:
    return json.loads((REPO / "schemas" / "log_store.manifest.schema.json").read_text())


def _only_line(text: str) -> str:
    lines = [ln for ln in text.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, text
    return lines[0]


def test_zero_byte_file_is_one_line_exit_2_nothing_written(tmp_path: Path) -> None:
    bad = tmp_path / "empty.mcap"
    bad.touch()
    out = tmp_path / "store"
    res = runner.invoke(app, ["ingest", str(bad), "-o", str(out)])
    assert res.exit_code == 2
    line = _only_line(res.stderr)
    assert str(bad) in line and "empty" in line
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["empty.mcap"]


@pytest.mark.parametrize("name", ["random.mcap", "random.bag", "random.parquet", "random.db3"])
def test_random_bytes_named_like_a_log(tmp_path: Path, name: str) -> None:
    bad = tmp_path / name
    bad.write_bytes(np.random.default_rng(0).integers(0, 256, 5000, dtype=np.uint8).tobytes())
    out = tmp_path / "store"
    res = runner.invoke(app, ["ingest", str(bad), "-o", str(out)])
    assert res.exit_code == 2, res.output
    assert str(bad) in _only_line(res.stderr)
    assert not out.exists()


def test_skip_mode_writes_readable_logs_and_lists_the_rest(
    tmp_path: Path, shared_data: Path
) -> None:
    empty = tmp_path / "in" / "empty.bag"
    empty.parent.mkdir()
    empty.touch()
    good = shared_data / "evo" / "tf_example.bag"
    out = tmp_path / "store"
    res = runner.invoke(
        app,
        ["ingest", str(good), str(empty.parent), "-o", str(out), "--on-error", "skip", "--json"],
    )
    assert res.exit_code == 0, res.output
    manifest = json.loads(res.stdout)
    assert manifest["counts"]["logs"] == 1
    assert [s["path"] for s in manifest["skipped"]] == [str(empty)]
    assert "empty" in manifest["skipped"][0]["reason"]
    jsonschema.validate(manifest, _schema())
    # and without skip, the same inputs fail and write nothing
    out2 = tmp_path / "store2"
    res = runner.invoke(app, ["ingest", str(good), str(empty.parent), "-o", str(out2)])
    assert res.exit_code == 2 and not out2.exists()


def test_whole_shared_data_folder(tmp_path: Path, shared_data: Path) -> None:
    """Every real log in ../shared/data in one call; the conformance files hold no poses."""
    out = tmp_path / "store"
    manifest = ingest([shared_data], out, on_error="skip", progress=False)
    jsonschema.validate(manifest, _schema())
    by_source = {Path(r["source"]).name: r for r in manifest["logs"]}
    expected = {
        "nav2_turtlebot.mcap",
        "ROS_example.bag",
        "tf_example.bag",
        "tf_example",
        "test1.bag",
        "test2.bag",
        "KITTI_00_gt.txt",
        "V102_groundtruth.csv",
        "city_SE3_egovehicle.feather",
        "vehicle_tracks_000.csv",
        "40",
    }
    assert expected <= set(by_source) | {Path(r["source"]).parent.name for r in manifest["logs"]}
    skipped = {Path(s["path"]).parent.name for s in manifest["skipped"]}
    assert skipped == {"mcap-conformance"}, manifest["skipped"][:3]
    # (here the suite's files are Git LFS pointers, not MCAP: said so, one line each)
    assert all("Git LFS pointer" in s["reason"] for s in manifest["skipped"])
    ignored = {Path(i["path"]).suffix for i in manifest["ignored"]}
    assert ignored <= {".md", ".json"}
    # the store reads back with a plain glob, and its counts match the manifest
    poses = pl.read_parquet(out / "poses" / "**" / "*.parquet")
    assert poses.height == manifest["counts"]["poses"]
    assert poses["log_id"].n_unique() == manifest["counts"]["logs"]
    assert poses.group_by("log_id").agg(pl.col("t_ns").is_sorted().all())["t_ns"].all()
    kitti = next(r for r in manifest["logs"] if Path(r["source"]).name == "KITTI_00_gt.txt")
    assert kitti["counts"]["poses"] == 4541
    assert kitti["path_length_m"] == pytest.approx(3724, rel=0.005)


def test_two_workers_give_the_same_store(tmp_path: Path, shared_data: Path) -> None:
    inputs = [
        shared_data / "evo" / "tf_example.bag",
        shared_data / "evo" / "KITTI_00_gt.txt",
        shared_data / "robot_localization" / "test2.bag",
    ]
    m1 = ingest(inputs, tmp_path / "a", workers=1, progress=False)
    m2 = ingest(inputs, tmp_path / "b", workers=2, progress=False)
    assert [r["log_id"] for r in m1["logs"]] == [r["log_id"] for r in m2["logs"]]
    for log in m1["logs"]:
        rel = Path("poses") / f"log_id={log['log_id']}" / "part-0.parquet"
        a = pl.read_parquet(tmp_path / "a" / rel)
        b = pl.read_parquet(tmp_path / "b" / rel)
        assert a.equals(b)


def test_same_stem_logs_get_unique_ids(tmp_path: Path, shared_data: Path) -> None:
    for d in ("a", "b"):
        (tmp_path / d).mkdir()
        shutil.copy(shared_data / "evo" / "tf_example.bag", tmp_path / d / "drive.bag")
    m = ingest([tmp_path / "a", tmp_path / "b"], tmp_path / "store", progress=False)
    assert sorted(r["log_id"] for r in m["logs"]) == ["drive", "drive-2"]
    assert sorted(p.name for p in (tmp_path / "store" / "poses").iterdir()) == [
        "log_id=drive",
        "log_id=drive-2",
    ]


def test_existing_output_needs_overwrite(tmp_path: Path, shared_data: Path) -> None:
    src = shared_data / "evo" / "tf_example.bag"
    out = tmp_path / "store"
    assert runner.invoke(app, ["ingest", str(src), "-o", str(out)]).exit_code == 0
    res = runner.invoke(app, ["ingest", str(src), "-o", str(out)])
    assert res.exit_code == 2 and "--overwrite" in res.stderr
    assert runner.invoke(app, ["ingest", str(src), "-o", str(out), "--overwrite"]).exit_code == 0


def test_bad_input_in_a_worker_process_is_skipped_and_named(
    tmp_path: Path, shared_data: Path
) -> None:
    """An error raised inside a worker crosses the process boundary intact."""
    bad = tmp_path / "in" / "broken.mcap"
    bad.parent.mkdir()
    bad.write_bytes(b"\x89MCAP0\r\n" + bytes(range(256)) * 20)
    inputs = [shared_data / "evo" / "tf_example.bag", bad]
    m = ingest(inputs, tmp_path / "s", workers=2, on_error="skip", progress=False)
    assert m["counts"]["logs"] == 1
    assert [s["path"] for s in m["skipped"]] == [str(bad)]
    with pytest.raises(InputError) as ei:
        ingest(inputs, tmp_path / "s2", workers=2, progress=False)
    assert ei.value.path == str(bad) and not (tmp_path / "s2").exists()


def _bad_inputs(tmp: Path, shared: Path) -> dict[str, tuple[Path, str]]:
    """The issue's bad-input list, each as a file and a word its one-line error must hold."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    from mcap_ros2.writer import Writer as Ros2Writer

    out: dict[str, tuple[Path, str]] = {}
    src = (shared / "evo" / "nav2_turtlebot.mcap").read_bytes()
    cut = tmp / "truncated.mcap"
    cut.write_bytes(src[:600])  # inside the first chunk: nothing whole precedes the damage
    out["truncated mcap"] = (cut, "")
    bag = (shared / "robot_localization" / "test2.bag").read_bytes()
    (tmp / "truncated.bag").write_bytes(bag[: len(bag) // 20])
    out["truncated bag"] = (tmp / "truncated.bag", "truncated")
    t = pa.table({"stamp": [1, 2, 3], "px": [0.0, 1.0, 2.0]})
    pq.write_table(t, tmp / "unmapped.parquet")
    out["table without the mapped columns"] = (tmp / "unmapped.parquet", "t_ns")
    n = 200
    cols = {
        "log_id": ["a"] * n,
        "t_ns": np.arange(n, dtype=np.int64) * 100_000_000,
        "x": np.arange(n, dtype=float),
        "y": np.zeros(n),
        "z": np.zeros(n),
        "yaw": np.zeros(n),
    }
    nan = dict(cols, x=np.where(np.arange(n) % 2 == 0, np.nan, np.arange(n, dtype=float)))
    pq.write_table(pa.table(nan), tmp / "nan.parquet")
    out["NaN poses"] = (tmp / "nan.parquet", "NaN")
    back = dict(cols, t_ns=np.concatenate([cols["t_ns"][:100], cols["t_ns"][:100]]))
    pq.write_table(pa.table(back), tmp / "backwards.parquet")
    out["time going backwards"] = (tmp / "backwards.parquet", "backwards")
    # a ROS2 MCAP with only a message type nobody reads, and one with an unknown encoding
    with open(tmp / "no_pose.mcap", "wb") as fh:
        w = Ros2Writer(fh)
        schema = w.register_msgdef("std_msgs/msg/String", "string data\n")
        for i in range(3):
            w.write_message("/chatter", schema, {"data": "hi"}, log_time=i, publish_time=i)
        w.finish()
    out["no pose source"] = (tmp / "no_pose.mcap", "pose")
    from mcap.writer import Writer

    with open(tmp / "unknown_type.mcap", "wb") as fh:
        w = Writer(fh)
        w.start(profile="", library="test")
        sid = w.register_schema("acme.Pose", "flatbuffer", b"\x00")
        cid = w.register_channel("/pose", "flatbuffer", sid)
        for i in range(3):
            w.add_message(cid, log_time=i, data=b"\x01\x02", publish_time=i)
        w.finish()
    out["unknown message type"] = (tmp / "unknown_type.mcap", "")
    return out


def test_every_bad_input_is_one_line_exit_2_and_nothing_written(
    tmp_path: Path, shared_data: Path
) -> None:
    bad = _bad_inputs(tmp_path, shared_data)
    for what, (path, word) in bad.items():
        out = tmp_path / f"out_{path.stem}"
        res = runner.invoke(app, ["ingest", str(path), "-o", str(out)])
        assert res.exit_code == 2, (what, res.output)
        line = _only_line(res.stderr)
        assert line.startswith("error: ") and str(path) in line, (what, line)
        assert word in line, (what, line)
        assert not out.exists(), what
    # --on-error skip: each of them is listed with its reason, the good log is written
    res = runner.invoke(
        app,
        [
            "ingest",
            str(shared_data / "evo" / "tf_example.bag"),
            *(str(p) for p, _ in bad.values()),
            "-o",
            str(tmp_path / "all"),
            "--on-error",
            "skip",
            "--json",
        ],
    )
    assert res.exit_code == 0, res.output
    m = json.loads(res.stdout)
    assert m["counts"]["logs"] == 1
    assert sorted(s["path"] for s in m["skipped"]) == sorted(str(p) for p, _ in bad.values())


def test_cli_skip_summary_is_a_line_per_reason_not_per_file(tmp_path: Path,
                                                             shared_data: Path) -> None:
    """``ingest ../shared/data --on-error skip``: the 400-odd Git LFS pointers of the conformance
    suite are one stderr line with their count; a reason with few files lists each; the
    manifest still lists every skipped input."""
    from anchortools.cli.ingest import skip_lines

    out = tmp_path / "store"
    res = CliRunner().invoke(app, ["ingest", str(shared_data), "-o", str(out),
                                   "--on-error", "skip"])
    assert res.exit_code == 0, res.output
    manifest = json.loads((out / "manifest.json").read_text())
    n = len(manifest["skipped"])
    assert n > 100
    lines = [ln for ln in res.stderr.splitlines() if ln.startswith("skipped")]
    assert lines == [f"skipped {n} inputs: {manifest['skipped'][0]['reason']} (e.g. "
                     f"{manifest['skipped'][0]['path']}; the manifest's 'skipped' lists each)"]
    few = [{"path": "a.bag", "reason": "truncated"}, {"path": "b.bag", "reason": "truncated"},
           *({"path": f"{i}.mcap", "reason": "LFS"} for i in range(4))]
    assert skip_lines(few) == ["skipped: a.bag: truncated", "skipped: b.bag: truncated",
                               "skipped 4 inputs: LFS (e.g. 0.mcap; the manifest's 'skipped' "
                               "lists each)"]


def test_inputs_are_recorded_absolute(tmp_path: Path, shared_data: Path, monkeypatch) -> None:
    """An input given relative to the working directory is recorded absolute (as every later
    stage records its inputs), so what follows the chain — drive's held-out check — finds it
    from any directory."""
    monkeypatch.chdir(shared_data.parent)
    rel = Path(shared_data.name) / "evo" / "ROS_example.bag"
    manifest = ingest([rel], tmp_path / "store", progress=False)
    (rec,) = manifest["inputs"]
    assert Path(rec["path"]).is_absolute()
    assert Path(rec["path"]).resolve() == (shared_data.parent / rel).resolve()
    monkeypatch.chdir(tmp_path)
    assert Path(rec["path"]).is_file()
