"""Camera frame decoding: logs of every container written with known pixels, ingested by the
real pipeline, their ``frames/`` references decoded by ``read_frames`` and compared with the
source pixels (exactly for PNG and raw encodings, closely for JPEG); only the requested
messages are decoded; bad input costs only the frames it touches, with one warning each."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from anchortools.images import decode_image, encode_image
from anchortools.ingest import frame_decode, mcap_fast
from anchortools.ingest.frame_decode import read_frames
from anchortools.ingest.pipeline import ingest
from anchortools.testing.frame_logs import CAM_TOPIC, CameraLog, frame_pixels, write_camera_log

JPEG_TOL = 16  # max abs difference of a quality-95 JPEG of the test frames (mean < 3)


def _suffix(container: str) -> str:
    if container.startswith("ros1"):
        return ".bag"
    return "" if container.startswith("ros2") else ".mcap"


def _write(tmp: Path, container: str, name: str = "log", **kw) -> CameraLog:
    return write_camera_log(tmp / f"{name}{_suffix(container)}", container, **kw)


def _refs(log_path: Path, tmp: Path) -> list[dict]:
    """The frame references ``ingest`` records for one log, in offset order."""
    out = tmp / f"store_{log_path.name}"
    ingest([log_path], out, progress=False)
    rows = pq.read_table(out / "frames").to_pylist()
    for r in rows:
        r.pop("log_id", None)
    return sorted(rows, key=lambda r: r["offset"])


def _same(got: np.ndarray | None, want: np.ndarray, jpeg: bool) -> None:
    assert got is not None
    assert got.dtype == np.uint8 and got.shape == want.shape
    diff = np.abs(got.astype(int) - want.astype(int))
    if jpeg:
        assert diff.max() <= JPEG_TOL and diff.mean() < 3
    else:
        np.testing.assert_array_equal(got, want)


def _all_decoded(res, n: int) -> None:
    assert res.warnings == []
    assert res.counts["requested"] == n and res.counts["decoded"] == n


# --------------------------------------------------------------------------- MCAP

MCAP_KINDS = ["mcap", "mcap-ros1", "mcap-protobuf", "mcap-json"]


@pytest.mark.parametrize("container", MCAP_KINDS)
@pytest.mark.parametrize("image", ["jpeg", "png"])
def test_mcap_compressed_frames_round_trip(tmp_path: Path, container: str, image: str) -> None:
    log = _write(tmp_path, container, n=12, image=image)
    refs = _refs(log.path, tmp_path)
    assert [r["offset"] for r in refs] == list(range(12))
    assert {r["format"] for r in refs} == {image}
    assert all(r["source"] == str(log.path.absolute()) for r in refs)
    assert all(r["sensor"] == CAM_TOPIC for r in refs)
    res = read_frames(refs)
    _all_decoded(res, 12)
    for got, want in zip(res.frames, log.expected, strict=True):
        _same(got, want, image == "jpeg")
    # frame i is frame i: distinct blue levels
    assert len({int(f[0, 0, 2]) for f in res.frames}) == 12
    if image == "jpeg":  # exactly what the one decode path gives for the same bytes
        for k, got in enumerate(res.frames):
            want = decode_image(encode_image(frame_pixels(k, 64, 48), "jpeg", 95))
            np.testing.assert_array_equal(got, want)


RAW_CASES = [("rgb8", 0), ("bgr8", 5), ("rgba8", 0), ("bgra8", 4), ("mono8", 3), ("mono16", 2),
             ("mono16-be", 0), ("bayer_rggb8", 1)]


@pytest.mark.parametrize("container,image,pad", [
    (c, image, pad) for c in MCAP_KINDS for image, pad in RAW_CASES
    # Foxglove RawImage has no byte-order field
    if not (c in ("mcap-protobuf", "mcap-json") and image == "mono16-be")])
def test_mcap_raw_frames_exact_with_row_padding(tmp_path: Path, container: str, image: str,
                                                pad: int) -> None:
    log = _write(tmp_path, container, n=6, image=image, pad=pad, size=(30, 20))
    refs = _refs(log.path, tmp_path)
    assert {r["format"] for r in refs} == {image.removesuffix("-be")}
    res = read_frames(refs)
    _all_decoded(res, 6)
    for got, want in zip(res.frames, log.expected, strict=True):
        _same(got, want, False)


def test_mcap_sparse_request_decodes_only_those_and_skips_chunks(tmp_path: Path,
                                                                 monkeypatch) -> None:
    log = _write(tmp_path, "mcap", n=50, image="png", chunk_size=4096)
    refs = _refs(log.path, tmp_path)
    decoded, chunks = [], []
    real_rgb, real_chunk = frame_decode.to_rgb, mcap_fast._chunk_records

    def count_rgb(msg):
        decoded.append(msg.stamp_ns)
        return real_rgb(msg)

    def count_chunk(block, ci):
        chunks.append(ci.chunk_start_offset)
        return real_chunk(block, ci)

    monkeypatch.setattr(frame_decode, "to_rgb", count_rgb)
    monkeypatch.setattr(mcap_fast, "_chunk_records", count_chunk)
    pick = [refs[41], None, refs[7]]
    res = read_frames(pick)
    assert res.counts == {"requested": 2, "decoded": 2, "no_ref": 1, "missing": 0, "corrupt": 0,
                          "unknown_encoding": 0, "mismatch": 0}
    _same(res.frames[0], log.expected[41], False)
    assert res.frames[1] is None
    _same(res.frames[2], log.expected[7], False)
    assert sorted(decoded) == sorted([log.stamps[41], log.stamps[7]])
    assert len(chunks) == 2  # of many: only the chunks holding the two frames are read


def test_the_same_frame_twice_is_decoded_once(tmp_path: Path, monkeypatch) -> None:
    log = _write(tmp_path, "mcap", n=5, image="png")
    refs = _refs(log.path, tmp_path)
    calls = []
    real = frame_decode.to_rgb
    monkeypatch.setattr(frame_decode, "to_rgb", lambda m: calls.append(1) or real(m))
    res = read_frames([refs[3], refs[3], refs[1]])
    assert res.counts["decoded"] == 3 and len(calls) == 2
    _same(res.frames[0], log.expected[3], False)
    _same(res.frames[1], log.expected[3], False)


def test_unindexed_mcap_is_scanned(tmp_path: Path) -> None:
    from mcap.reader import make_reader
    from mcap.writer import IndexType, Writer

    log = _write(tmp_path, "mcap", n=8, image="png")
    refs = _refs(log.path, tmp_path)
    bare = tmp_path / "bare.mcap"  # the same records, no summary, no indexes
    with open(log.path, "rb") as src, open(bare, "wb") as fh:
        r = make_reader(src)
        w = Writer(fh, index_types=IndexType.NONE, use_summary_offsets=False,
                   use_statistics=False, repeat_channels=False, repeat_schemas=False)
        w.start()
        ids: dict[int, int] = {}
        for schema, ch, m in r.iter_messages(log_time_order=False):
            if ch.id not in ids:
                sid = w.register_schema(schema.name, schema.encoding, schema.data)
                ids[ch.id] = w.register_channel(ch.topic, ch.message_encoding, sid)
            w.add_message(ids[ch.id], m.log_time, m.data, m.publish_time)
        w.finish()
    res = read_frames([dict(r, source=str(bare)) for r in refs[::3]])
    _all_decoded(res, 3)
    for got, k in zip(res.frames, range(0, 8, 3), strict=True):
        _same(got, log.expected[k], False)


# --------------------------------------------------------------------------- bad input


def test_corrupt_jpeg_costs_only_its_frame(tmp_path: Path) -> None:
    log = _write(tmp_path, "mcap", n=10, image="jpeg", corrupt=frozenset({3, 6}))
    refs = _refs(log.path, tmp_path)
    assert len(refs) == 10  # ingest peeks headers: corrupt pixels are still referenced
    res = read_frames(refs)
    assert res.counts["decoded"] == 8 and res.counts["corrupt"] == 2
    assert res.frames[3] is None and res.frames[6] is None
    for k in (0, 1, 2, 4, 5, 7, 8, 9):
        _same(res.frames[k], log.expected[k], True)
    assert len(res.warnings) == 1
    w = res.warnings[0]
    assert str(log.path.absolute()) in w and CAM_TOPIC in w and "2 of 10" in w and "corrupt" in w


def test_unknown_raw_encoding_is_counted_and_named(tmp_path: Path) -> None:
    log = _write(tmp_path, "mcap", n=6, image="rgb8", relabel={2: "yuv420p", 4: "yuv420p"})
    refs = _refs(log.path, tmp_path)
    res = read_frames(refs)
    assert res.counts["unknown_encoding"] == 2 and res.counts["decoded"] == 4
    assert res.frames[2] is None and res.frames[4] is None
    _same(res.frames[5], log.expected[5], False)
    assert len(res.warnings) == 1 and "yuv420p" in res.warnings[0]
    assert "2 of 6" in res.warnings[0]


def test_topic_vanishing_mid_log_and_stale_indexes(tmp_path: Path) -> None:
    log = _write(tmp_path, "mcap", n=12, image="png", vanish_after=5)
    refs = _refs(log.path, tmp_path)
    assert len(refs) == 5  # the poses go on, the camera does not
    res = read_frames(refs)
    _all_decoded(res, 5)
    # references beyond the topic's end (a log cut after ingest, a hand-edited offset)
    beyond = [dict(refs[0], offset=k) for k in (5, 9)]
    res = read_frames([*refs[:2], *beyond])
    assert res.counts["decoded"] == 2 and res.counts["missing"] == 2
    assert len(res.warnings) == 1
    assert "2 of 4" in res.warnings[0] and "past the topic's 5 messages" in res.warnings[0]


@pytest.mark.parametrize("container", ["mcap-protobuf", "ros2-mcap"])
def test_a_log_cut_before_the_topic_is_reported_as_cut(tmp_path: Path, container: str) -> None:
    """Cut inside the chunk that holds the camera's channel record: every frame is missing
    because the log is cut there, which the warning says, not that the topic is absent."""
    log = _write(tmp_path, container, n=12, image="jpeg")
    refs = _refs(log.path, tmp_path)
    target = log.path if log.path.is_file() else next(log.path.glob("*.mcap"))
    data = target.read_bytes()
    target.write_bytes(data[: len(data) * 6 // 10])
    res = read_frames(refs)
    assert res.counts["missing"] == len(refs) and res.counts["decoded"] == 0
    assert len(res.warnings) == 1
    assert "past the end of the file" in res.warnings[0], res.warnings
    assert "not in the log" not in res.warnings[0]


def test_missing_source_topic_and_mismatched_frame(tmp_path: Path) -> None:
    log = _write(tmp_path, "mcap", n=4, image="png")
    refs = _refs(log.path, tmp_path)
    gone = [dict(r, source=str(tmp_path / "gone.mcap")) for r in refs[:3]]
    other = [dict(refs[0], sensor="/no/such/topic")]
    wrong = [dict(refs[1], offset=2)]  # the index of another message than the one at t_ns
    res = read_frames([*gone, *other, *wrong, refs[3]])
    assert res.counts == {"requested": 6, "decoded": 1, "no_ref": 0, "missing": 4,
                          "corrupt": 0, "unknown_encoding": 0, "mismatch": 1}
    _same(res.frames[5], log.expected[3], False)
    assert len(res.warnings) == 3
    text = "\n".join(res.warnings)
    assert "gone.mcap" in text and "3 of 3" in text and "missing" in text
    assert "/no/such/topic" in text and "not in the log" in text
    assert "mismatch" in text


def test_empty_and_malformed_requests() -> None:
    assert read_frames([]).frames == []
    res = read_frames([None, {"sensor": "x"}])
    assert res.frames == [None, None]
    assert res.counts["no_ref"] == 1 and res.counts["missing"] == 1
    assert "malformed" in res.warnings[0]


def _split_camera_channel(src_path: Path, out: Path) -> None:
    """``src_path`` rewritten with its camera topic on two channels, alternating (as a
    recorder that re-advertises a topic writes it)."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with open(src_path, "rb") as src, open(out, "wb") as fh:
        r = make_reader(src)
        w = Writer(fh, chunk_size=1 << 20)
        w.start()
        ids: dict[tuple[int, int], int] = {}
        k = 0
        for schema, ch, m in r.iter_messages(log_time_order=True):
            key = (ch.id, k % 2 if ch.topic == CAM_TOPIC else 0)
            k += ch.topic == CAM_TOPIC
            if key not in ids:
                sid = w.register_schema(schema.name, schema.encoding, schema.data)
                ids[key] = w.register_channel(ch.topic, ch.message_encoding, sid)
            w.add_message(ids[key], m.log_time, m.data, m.publish_time)
        w.finish()


def test_topic_on_two_channels_same_offsets_on_fast_and_library_paths(tmp_path: Path) -> None:
    """The MCAP fast path used to number a topic's frames channel by channel, the library path
    in file order: the same log gave two meanings of ``offset``. Both are file order now."""
    from anchortools.ingest.base import IngestOptions
    from anchortools.ingest.mcap_reader import read_mcap

    log = _write(tmp_path, "mcap", n=10, image="png")
    two = tmp_path / "two_channels.mcap"
    _split_camera_channel(log.path, two)
    fast, slow = (next(read_mcap(two, IngestOptions(), fast=f)) for f in (True, False))
    assert fast.info["reader_path"] == "fast" and slow.info["reader_path"] == "library"
    for raw in (fast, slow):
        assert raw.frames is not None
        order = np.argsort(raw.frames.offset)
        np.testing.assert_array_equal(raw.frames.t_ns[order], log.stamps)
    refs = _refs(two, tmp_path)
    res = read_frames(refs)
    _all_decoded(res, 10)
    for got, want in zip(res.frames, log.expected, strict=True):
        _same(got, want, False)


# --------------------------------------------------------------------------- bags

BAG_KINDS = ["ros1", "ros1-lz4", "ros1-bz2", "ros2", "ros2-mcap", "ros2-zstd-message",
             "ros2-zstd-file"]


@pytest.mark.parametrize("container", BAG_KINDS)
@pytest.mark.parametrize("image,pad", [("jpeg", 0), ("png", 0), ("bgr8", 3), ("mono16", 2),
                                       ("mono16-be", 0), ("bayer_rggb8", 0), ("rgba8", 1)])
def test_bag_frames_round_trip(tmp_path: Path, container: str, image: str, pad: int) -> None:
    log = _write(tmp_path, container, n=8, image=image, pad=pad, size=(40, 30))
    refs = _refs(log.path, tmp_path)
    assert [r["offset"] for r in refs] == list(range(8))
    assert all(r["source"] == str(log.path.absolute()) for r in refs)
    res = read_frames(refs)
    _all_decoded(res, 8)
    for got, want in zip(res.frames, log.expected, strict=True):
        _same(got, want, image == "jpeg")


def test_ros1_sparse_request_reads_only_chunks_with_requested_frames(tmp_path: Path,
                                                                    monkeypatch) -> None:
    from anchortools.ingest import frame_sources

    log = _write(tmp_path, "ros1-lz4", n=50, image="png", chunk_size=4096)
    refs = _refs(log.path, tmp_path)
    chunks: list[int] = []
    decoded: list[int | None] = []
    real_chunk, real_rgb = frame_sources.Ros1Source._chunk, frame_decode.to_rgb

    def count_chunk(self, pos):
        chunks.append(pos)
        return real_chunk(self, pos)

    monkeypatch.setattr(frame_sources.Ros1Source, "_chunk", count_chunk)
    monkeypatch.setattr(frame_decode, "to_rgb", lambda m: decoded.append(m.stamp_ns) or
                        real_rgb(m))
    res = read_frames([refs[44], refs[3]])
    _all_decoded(res, 2)
    _same(res.frames[0], log.expected[44], False)
    _same(res.frames[1], log.expected[3], False)
    assert sorted(decoded) == sorted([log.stamps[44], log.stamps[3]])
    assert len(chunks) == 2


@pytest.mark.parametrize("container", ["ros2", "ros2-mcap"])
def test_ros2_sparse_request_decodes_only_those(tmp_path: Path, container: str,
                                                monkeypatch) -> None:
    log = _write(tmp_path, container, n=50, image="jpeg", chunk_size=4096)
    refs = _refs(log.path, tmp_path)
    decoded: list[int | None] = []
    real = frame_decode.to_rgb
    monkeypatch.setattr(frame_decode, "to_rgb", lambda m: decoded.append(m.stamp_ns) or real(m))
    res = read_frames([refs[49], None, refs[0]])
    assert res.counts["decoded"] == 2 and res.counts["no_ref"] == 1
    _same(res.frames[0], log.expected[49], True)
    _same(res.frames[2], log.expected[0], True)
    assert sorted(decoded) == sorted([log.stamps[49], log.stamps[0]])


def test_ros1_bag_with_a_cut_index_reads_its_whole_chunks(tmp_path: Path) -> None:
    log = _write(tmp_path, "ros1", n=30, image="png", chunk_size=8192)
    cut = tmp_path / "cut.bag"
    data = log.path.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.7)])
    refs = _refs(cut, tmp_path)
    assert 5 < len(refs) < 30
    res = read_frames(refs)
    _all_decoded(res, len(refs))
    for got, r in zip(res.frames, refs, strict=True):
        _same(got, log.expected[r["offset"]], False)
    res = read_frames([dict(refs[0], offset=29)])
    assert res.counts["missing"] == 1 and "cut at byte" in res.warnings[0]


def test_ros2_unreadable_camera_message_keeps_later_offsets(tmp_path: Path) -> None:
    """A camera message whose header does not parse is left out of the references; the frames
    after it used to shift down one index (each then named its predecessor's message)."""
    log = _write(tmp_path, "ros2", n=10, image="png", garbage=frozenset({4}))
    refs = _refs(log.path, tmp_path)
    assert [r["offset"] for r in refs] == [0, 1, 2, 3, 5, 6, 7, 8, 9]
    res = read_frames(refs)
    _all_decoded(res, 9)
    for got, r in zip(res.frames, refs, strict=True):
        _same(got, log.expected[r["offset"]], False)


def test_corrupt_frames_in_a_bag(tmp_path: Path) -> None:
    log = _write(tmp_path, "ros2", n=6, image="jpeg", corrupt=frozenset({1}),
                 relabel={5: "yuv420p"})
    refs = _refs(log.path, tmp_path)
    res = read_frames(refs)
    assert res.counts["decoded"] == 5 and res.counts["corrupt"] == 1
    # a compressed format that names no known codec, with a readable JPEG inside: decoded
    _same(res.frames[5], frame_pixels(5, 64, 48), True)
    assert res.frames[1] is None and len(res.warnings) == 1


# --------------------------------------------------------------------------- table logs

AV2_LOG = "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"


def _save(path: Path, rgb: np.ndarray, fmt: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(encode_image(rgb, fmt, 95))


def test_av2_sensor_log_camera_images(tmp_path: Path, shared_data: Path) -> None:
    import pyarrow.feather as pf

    src = shared_data / "av2-api" / AV2_LOG / "city_SE3_egovehicle.feather"
    log = tmp_path / AV2_LOG
    log.mkdir()
    table = log / src.name
    table.write_bytes(src.read_bytes())
    ts = pf.read_table(table).column("timestamp_ns").to_numpy()
    cams = log / "sensors" / "cameras"
    want: dict[tuple[str, int], np.ndarray] = {}
    for k, t in enumerate(ts[::200]):
        rgb = frame_pixels(k, 48, 32)
        _save(cams / "ring_front_center" / f"{int(t)}.jpg", rgb, "jpeg")
        want["ring_front_center", int(t)] = rgb
    for k, t in enumerate(ts[100::400]):
        rgb = frame_pixels(50 + k, 32, 24)
        _save(cams / "stereo_front_left" / f"{int(t)}.png", rgb, "png")
        want["stereo_front_left", int(t)] = rgb
    bad_t = int(ts[5])
    (cams / "ring_front_center" / f"{bad_t}.jpg").write_bytes(b"\xff\xd8\xff\xe0 not a jpeg")
    (cams / "ring_front_center" / "thumbnail.jpg").write_bytes(b"x")  # not <t_ns>.jpg
    _save(cams / "ring_front_center" / f"{int(ts[-1]) + 5 * 10**9}.jpg",  # after the log
          frame_pixels(0, 8, 8), "jpeg")

    out = tmp_path / "store"
    manifest = ingest([log], out, progress=False)  # the folder: the images are no logs
    assert not any("cameras" in i["path"] for i in manifest["ignored"])
    rows = pq.read_table(out / "frames").to_pylist()
    assert len(rows) == len(want) + 1  # the corrupt file is referenced, not pre-judged
    assert {r["offset"] for r in rows} == {-1}
    assert {r["sensor"] for r in rows} == {"ring_front_center", "stereo_front_left"}
    for r in rows:
        p = Path(r["source"])
        assert p.is_absolute() and p.is_file() and int(p.stem) == r["t_ns"]
        assert r["format"] == ("jpeg" if p.suffix == ".jpg" else "png")
    res = read_frames(rows)
    assert res.counts["decoded"] == len(want) and res.counts["corrupt"] == 1
    for r, got in zip(rows, res.frames, strict=True):
        if r["t_ns"] == bad_t:
            assert got is None
        else:
            _same(got, want[r["sensor"], r["t_ns"]], r["format"] == "jpeg")
    assert len(res.warnings) == 1
    assert "ring_front_center" in res.warnings[0] and "1 of" in res.warnings[0]
    log_warn = " ".join(m for lg in manifest["logs"] for m in lg.get("warnings", []))
    assert "not named <t_ns>" in log_warn and "outside the log's time range" in log_warn
    # an image deleted after ingest: that frame is missing, the rest still decode
    gone = next(r for r in rows if r["sensor"] == "stereo_front_left")
    Path(gone["source"]).unlink()
    res = read_frames(rows)
    assert res.counts["missing"] == 1 and res.counts["decoded"] == len(want) - 1


def test_av2_sensor_log_folder_with_lidar_calibration_and_map(tmp_path: Path,
                                                              shared_data: Path) -> None:
    """A whole Argoverse 2 sensor log as it is downloaded: its lidar sweeps, calibration, map and
    annotations are Feather / JSON files that are not logs; ingesting the folder takes the poses
    and the camera frames, passes the rest over with one warning, and fails on nothing."""
    import pyarrow as pa
    import pyarrow.feather as pf

    src = shared_data / "av2-api" / AV2_LOG / "city_SE3_egovehicle.feather"
    log = tmp_path / "logs" / AV2_LOG
    log.mkdir(parents=True)
    (log / src.name).write_bytes(src.read_bytes())
    t0 = int(pf.read_table(log / src.name).column("timestamp_ns")[10].as_py())
    _save(log / "sensors" / "cameras" / "ring_front_center" / f"{t0}.jpg",
          frame_pixels(1, 16, 16), "jpeg")
    (log / "sensors" / "lidar").mkdir(parents=True)
    sweep = pa.table({"x": [1.0], "y": [2.0], "z": [0.5], "intensity": pa.array([3], pa.uint8()),
                      "laser_number": pa.array([0], pa.uint8()), "offset_ns": [0]})
    pf.write_feather(sweep, log / "sensors" / "lidar" / f"{t0}.feather")
    (log / "calibration").mkdir()
    pf.write_feather(pa.table({"sensor_name": ["ring_front_center"], "qw": [1.0]}),
                     log / "calibration" / "egovehicle_SE3_sensor.feather")
    (log / "map").mkdir()
    (log / "map" / "log_map_archive_x.json").write_text("{}")
    pf.write_feather(pa.table({"timestamp_ns": [t0], "track_uuid": ["a"]}),
                     log / "annotations.feather")

    manifest = ingest([tmp_path / "logs"], tmp_path / "store", progress=False)
    assert [i["path"] for i in manifest["inputs"]] == [str(log / src.name)]
    passed = {Path(i["path"]).name for i in manifest["ignored"]
              if i["reason"].startswith("Argoverse 2")}
    assert passed == {"sensors", "calibration", "map", "annotations.feather"}
    assert sum("Argoverse 2 log" in w for w in manifest["warnings"]) == 1
    frames = pq.read_table(tmp_path / "store" / "frames").to_pylist()
    assert [(r["sensor"], r["t_ns"]) for r in frames] == [("ring_front_center", t0)]


def test_generic_table_layout_one_folder_per_log(tmp_path: Path) -> None:
    import pyarrow as pa

    t = np.arange(40, dtype=np.int64) * 100_000_000 + 10**18
    n = len(t)
    tab = pa.table({"log_id": ["a"] * n + ["b"] * n, "t_ns": np.concatenate([t, t + 10**12]),
                    "x": np.tile(np.arange(n) * 1.0, 2), "y": np.zeros(2 * n),
                    "z": np.zeros(2 * n), "yaw": np.zeros(2 * n)})
    path = tmp_path / "drives.parquet"
    pq.write_table(tab, path)
    frames = tmp_path / "drives_frames"
    want = {}
    for log_id, base in (("a", t), ("b", t + 10**12)):
        for k in range(0, n, 10):
            rgb = frame_pixels(k + (0 if log_id == "a" else 100), 40, 30)
            _save(frames / log_id / "front" / f"{int(base[k])}.png", rgb, "png")
            want[log_id, int(base[k])] = rgb
    out = tmp_path / "store"
    ingest([path], out, progress=False)
    rows = pq.read_table(out / "frames").to_pylist()
    assert len(rows) == len(want)
    assert {(r["log_id"], r["sensor"]) for r in rows} == {("a", "front"), ("b", "front")}
    res = read_frames(rows)
    _all_decoded(res, len(rows))
    for r, got in zip(rows, res.frames, strict=True):
        assert Path(r["source"]).parts[-3] == r["log_id"]
        _same(got, want[r["log_id"], r["t_ns"]], False)


def test_generic_table_layout_flat(tmp_path: Path) -> None:
    import pyarrow as pa

    t = np.arange(30, dtype=np.int64) * 100_000_000 + 5 * 10**17
    tab = pa.table({"t_ns": t, "x": np.arange(30) * 1.0, "y": np.zeros(30), "z": np.zeros(30),
                    "yaw": np.zeros(30)})
    path = tmp_path / "run.feather"
    import pyarrow.feather as pf

    pf.write_feather(tab, path)
    for k in (0, 13, 29):
        _save(tmp_path / "run_frames" / "cam0" / f"{int(t[k])}.jpg", frame_pixels(k, 40, 30),
              "jpeg")
    rows = _refs(path, tmp_path)
    assert [r["t_ns"] for r in rows] == [int(t[k]) for k in (0, 13, 29)]
    res = read_frames(rows)
    _all_decoded(res, 3)
    for k, got in zip((0, 13, 29), res.frames, strict=True):
        _same(got, frame_pixels(k, 40, 30), True)


# --------------------------------------------------------------------------- raw encodings


@pytest.mark.parametrize("pattern", ["rggb", "bggr", "gbrg", "grbg"])
@pytest.mark.parametrize("bits", [8, 16])
def test_bayer_patterns_demosaic_cell_constant_frames(pattern: str, bits: int) -> None:
    from anchortools.ingest.image_messages import raw_to_rgb

    rgb = frame_pixels(3, 10, 6)
    m = np.empty((6, 10), np.uint16)
    for k, ch in enumerate(pattern):
        i, j = divmod(k, 2)
        m[i::2, j::2] = rgb[i::2, j::2, "rgb".index(ch)]
    data = (m * 257).astype("<u2").tobytes() if bits == 16 else m.astype(np.uint8).tobytes()
    got = raw_to_rgb(data, 10, 6, f"bayer_{pattern}{bits}")
    np.testing.assert_array_equal(got, rgb)


@pytest.mark.parametrize("order", ["uyvy", "yuyv", "yuv422"])
def test_packed_yuv422(order: str) -> None:
    from anchortools.ingest.image_messages import raw_to_rgb

    y = np.array([[16, 235, 30, 126]], np.uint8)  # grey (U = V = 128), studio swing
    quad = [(128, y[0, 2 * k], 128, y[0, 2 * k + 1]) for k in range(2)]
    if order == "yuyv":
        quad = [(a, b, c, d) for b, a, d, c in quad]
    data = bytes(int(v) for q in quad for v in q)
    got = raw_to_rgb(data, 4, 1, order)
    grey = np.array([[0, 255, 16, 128]], np.uint8)  # round(1.164 * (Y - 16))
    np.testing.assert_array_equal(got, np.repeat(grey[:, :, None], 3, axis=2))
    red = raw_to_rgb(bytes([90, 81, 240, 81] if order != "yuyv" else [81, 90, 81, 240]), 2, 1,
                     order)  # BT.601 red
    assert red[0, 0, 0] > 240 and red[0, 0, 1] < 10 and red[0, 0, 2] < 10


def test_short_pixel_data_and_nonsense_geometry_are_corrupt() -> None:
    from anchortools.ingest.image_messages import CorruptFrame, UnknownEncoding, raw_to_rgb

    with pytest.raises(CorruptFrame):
        raw_to_rgb(bytes(10), 4, 4, "rgb8")
    with pytest.raises(CorruptFrame):
        raw_to_rgb(bytes(100), 4, 4, "rgb8", step=5)  # step shorter than a row
    with pytest.raises(UnknownEncoding):
        raw_to_rgb(bytes(100), 4, 4, "nv12")


def test_damaged_mcap_chunk_costs_only_its_frames(tmp_path: Path) -> None:
    from mcap.reader import make_reader

    log = _write(tmp_path, "mcap", n=30, image="png", chunk_size=4096)
    refs = _refs(log.path, tmp_path)
    with open(log.path, "rb") as fh:
        chunks = sorted(make_reader(fh).get_summary().chunk_indexes,
                        key=lambda c: c.chunk_start_offset)
    ci = chunks[len(chunks) // 2]
    data = bytearray(log.path.read_bytes())
    mid = ci.chunk_start_offset + ci.chunk_length // 2
    data[mid : mid + 64] = bytes(64)  # zstd cannot decompress it now
    log.path.write_bytes(bytes(data))
    res = read_frames(refs)
    assert 1 <= res.counts["corrupt"] < 30
    assert res.counts["decoded"] + res.counts["corrupt"] == 30
    assert len(res.warnings) == 1 and "unreadable" in res.warnings[0]
    for k, got in enumerate(res.frames):
        if got is not None:
            _same(got, log.expected[k], False)


def test_a_topic_that_is_not_a_camera(tmp_path: Path) -> None:
    log = _write(tmp_path, "mcap", n=3, image="png")
    refs = _refs(log.path, tmp_path)
    res = read_frames([dict(refs[0], sensor="/odom")])
    assert res.counts["unknown_encoding"] == 1
    assert "no camera image" in res.warnings[0] and "/odom" in res.warnings[0]


def test_simulated_camera_log_matches_an_independent_decode(tmp_path: Path) -> None:
    """``simulate --camera`` writes real camera frames: ours equal mcap_ros2 + Pillow's."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    from anchortools.sim.pipeline import simulate

    s = simulate(tmp_path / "cam", "intersection", episodes=1, seed=0, duration=3.0,
                 camera=True, progress=False)
    path = tmp_path / "cam" / s["files"][0]
    refs = _refs(path, tmp_path)
    res = read_frames(refs)
    _all_decoded(res, len(refs))
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        want = [decode_image(bytes(msg.data)) for *_, msg in reader.iter_decoded_messages(
            topics=[refs[0]["sensor"]], log_time_order=False)]
    assert len(want) == len(refs) > 3
    for got, w in zip(res.frames, want, strict=True):
        np.testing.assert_array_equal(got, w)


@pytest.mark.parametrize("container", ["mcap", "mcap-json", "ros1", "ros2", "ros2-mcap"])
def test_frames_written_out_of_time_order(tmp_path: Path, container: str) -> None:
    """Each reader's order (MCAP: file order; bags: log time) is the one ``offset`` counts in,
    whatever order the recorder wrote the frames."""
    log = _write(tmp_path, container, n=12, image="png", late=frozenset({2, 7}))
    refs = _refs(log.path, tmp_path)
    by_stamp = dict(zip(log.stamps, log.expected, strict=True))
    file_order = container.startswith("mcap")
    stamps = [r["t_ns"] for r in sorted(refs, key=lambda r: r["offset"])]
    assert (stamps != sorted(stamps)) == file_order
    res = read_frames(refs)
    _all_decoded(res, 12)
    for r, got in zip(refs, res.frames, strict=True):
        _same(got, by_stamp[r["t_ns"]], False)
