"""``ingest --workers N`` on one MCAP: the fast path's chunks read by N forked processes.

Everything is compared with one process: the store's Parquet files byte for byte, the logs'
manifest records, the warnings; on real logs (``../shared/data``), on multi-chunk files made
of the real nav2 odometry messages (their CDR bytes as recorded) plus camera frames, with
chunks that overlap in time, a damaged chunk, a message that fails the layout check, and
frame ids that change within the topic."""

from __future__ import annotations

import itertools
import struct
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer
from typer.testing import CliRunner

from anchortools.cli.main import app
from anchortools.errors import InputError
from anchortools.ingest import mcap_reader
from anchortools.ingest.base import IngestOptions
from anchortools.ingest.pipeline import ingest

pytestmark = pytest.mark.skipif(not mcap_reader._can_fork(), reason="fork start method only")

IMAGE = "/camera/image/compressed"
IMAGE_SCHEMA = ("std_msgs/Header header\nstring format\nuint8[] data\n" + "=" * 80 +
                "\nMSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n" +
                "=" * 80 + "\nMSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n")


@pytest.fixture(scope="module")
def nav2_odom(shared_data: Path) -> tuple[str, bytes, list[tuple[int, bytes]]]:
    """The real /odom of the nav2 log: schema name, schema text, ``(log time, CDR bytes)``."""
    with open(shared_data / "evo" / "nav2_turtlebot.mcap", "rb") as fh:
        rows = []
        schema = None
        for sch, _ch, msg in make_reader(fh).iter_messages(topics=["/odom"]):
            schema = sch
            rows.append((msg.log_time, bytes(msg.data)))
    assert schema is not None and len(rows) > 100
    return schema.name, schema.data, rows


def _image_cdr(stamp_ns: int, payload: bytes, fmt: str = "jpeg", frame: str = "cam") -> bytes:
    """A little-endian CDR ``sensor_msgs/msg/CompressedImage``, written by hand."""
    def string(s: str, pos: int) -> tuple[bytes, int]:
        pad = (-pos) % 4
        raw = s.encode() + b"\0"
        return b"\0" * pad + struct.pack("<I", len(raw)) + raw, pos + pad + 4 + len(raw)

    body = struct.pack("<iI", stamp_ns // 10**9, stamp_ns % 10**9)
    part, pos = string(frame, len(body))
    body += part
    part, pos = string(fmt, pos)
    body += part
    pad = (-pos) % 4
    body += b"\0" * pad + struct.pack("<I", len(payload)) + payload
    return b"\x00\x01\x00\x00" + body


def _write(path: Path, odom: tuple[str, bytes, list[tuple[int, bytes]]], *, repeat: int = 4,
           chunk_size: int = 16 * 1024, compression: CompressionType = CompressionType.ZSTD,
           overlap: bool = False, edit=None) -> None:
    """The real odometry ``repeat`` times over (each copy later in time) with a camera frame
    every third message, in chunks of ``chunk_size``. ``overlap``: messages are written out of
    time order, in blocks spanning several chunks, so neighbouring chunks overlap in time.
    ``edit(i, data) -> data`` may alter the i-th odometry payload."""
    name, text, rows = odom
    span = rows[-1][0] - rows[0][0] + 10**9
    msgs = []
    for r in range(repeat):
        for j, (t, data) in enumerate(rows):
            msgs.append((t + r * span, data, len(msgs), j))
    if overlap:  # reverse every block of 200 messages: log times go back within each block
        blocks = [msgs[i:i + 200][::-1] for i in range(0, len(msgs), 200)]
        msgs = [m for b in blocks for m in b]
    blob = bytes(np.random.default_rng(0).integers(0, 256, 6000, dtype=np.uint8))
    with open(path, "wb") as fh:
        w = Writer(fh, chunk_size=chunk_size, compression=compression)
        w.start(profile="ros2", library="test")
        sid = w.register_schema(name, "ros2msg", text)
        cid = w.register_channel("/odom", "cdr", sid)
        isid = w.register_schema("sensor_msgs/msg/CompressedImage", "ros2msg",
                                 IMAGE_SCHEMA.encode())
        icid = w.register_channel(IMAGE, "cdr", isid)
        for k, (t, data, i, _j) in enumerate(msgs):
            if edit is not None:
                data = edit(i, data)
            w.add_message(cid, t, data, t, sequence=k)
            if i % 3 == 0:
                w.add_message(icid, t + 1, _image_cdr(t - 2_000_000, blob), t + 1, sequence=k)
        w.finish()


@pytest.fixture()
def small_files_parallel(monkeypatch: pytest.MonkeyPatch) -> list[bool]:
    """Split files of any size; record whether each parallel read was used (True) or gave way
    to one process (False)."""
    monkeypatch.setattr(mcap_reader, "PARALLEL_MIN_BYTES", 0)
    monkeypatch.setattr(mcap_reader, "PARALLEL_MIN_CHUNKS", 1)
    calls: list[bool] = []
    orig = mcap_reader._stage_parallel

    def spy(*a, **k):
        out = orig(*a, **k)
        calls.append(out is not None)
        return out

    monkeypatch.setattr(mcap_reader, "_stage_parallel", spy)
    return calls


def _read(path: Path, workers: int):
    """The RawLog, or the InputError's message."""
    try:
        logs = list(mcap_reader.read_mcap(path, IngestOptions(), workers=workers))
    except InputError as err:
        return err.message
    assert len(logs) == 1
    return logs[0]


def _same_log(a, b) -> None:
    if isinstance(a, str) or isinstance(b, str):
        assert a == b
        return
    for f in ("t_ns", "x", "y", "z", "yaw", "speed"):
        np.testing.assert_array_equal(getattr(a.poses, f), getattr(b.poses, f), err_msg=f)
    assert (a.frames is None) == (b.frames is None)
    if a.frames is not None:
        for f in ("t_ns", "offset", "format", "sensor", "source"):
            assert np.array_equal(np.asarray(getattr(a.frames, f)),
                                  np.asarray(getattr(b.frames, f))), f
    assert a.warnings == b.warnings
    assert a.info == b.info
    assert a.log_id == b.log_id and a.source == b.source


def _store_files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*.parquet"))}


def _ingest_both(path: Path, tmp_path: Path) -> tuple[dict, dict]:
    out = {}
    for w in (1, 2):
        m = ingest([path], tmp_path / f"store{w}", workers=w, progress=False)
        out[w] = (m, _store_files(tmp_path / f"store{w}"))
    (m1, f1), (m2, f2) = out[1], out[2]
    assert f1 and f1.keys() == f2.keys()
    for k in f1:
        assert f1[k] == f2[k], k  # byte for byte
    assert m1["logs"] == m2["logs"] and m1["warnings"] == m2["warnings"]
    assert m1["counts"] == m2["counts"]
    assert m2["parameters"]["workers"] == 2
    return m1, m2


# --------------------------------------------------------------------------- the split


def test_ranges_are_contiguous_balanced_and_skip_small_files(monkeypatch) -> None:
    class C:
        def __init__(self, n: int) -> None:
            self.chunk_length, self.message_index_length = n, 10

    rng = np.random.default_rng(1)
    chunks = [C(int(n)) for n in rng.integers(1 << 20, 3 << 20, 100)]
    for workers in (2, 3, 4):
        parts = mcap_reader._ranges(chunks, workers)
        assert len(parts) == workers
        assert [c for p in parts for c in p] == chunks  # every chunk once, in file order
        sizes = [sum(c.chunk_length + 10 for c in p) for p in parts]
        assert max(sizes) - min(sizes) <= 2 * (3 << 20)  # within a chunk or two of equal
    assert mcap_reader._ranges(chunks[:7], 2) == [chunks[:7]]  # < 4 chunks a worker
    small = [C(1000) for _ in range(40)]
    assert mcap_reader._ranges(small, 2) == [small]  # < PARALLEL_MIN_BYTES
    monkeypatch.setattr(mcap_reader, "PARALLEL_MIN_BYTES", 0)
    assert len(mcap_reader._ranges(small, 2)) == 2


# --------------------------------------------------------------------------- same output


def test_store_identical_and_parallel_used(nav2_odom, tmp_path, small_files_parallel) -> None:
    p = tmp_path / "drive.mcap"
    _write(p, nav2_odom)
    with open(p, "rb") as fh:
        assert len(make_reader(fh).get_summary().chunk_indexes) > 20
    m1, _ = _ingest_both(p, tmp_path)
    assert small_files_parallel == [True]
    rec = m1["logs"][0]
    assert rec["frames"]["rows"] == (len(nav2_odom[2]) * 4 + 2) // 3
    # and both equal the mcap library's own decoding (no fast path at all)
    slow = next(mcap_reader.read_mcap(p, IngestOptions(), fast=False))
    par = _read(p, 2)
    np.testing.assert_array_equal(slow.poses.t_ns, par.poses.t_ns)
    np.testing.assert_array_equal(slow.poses.x, par.poses.x)
    np.testing.assert_array_equal(slow.frames.t_ns, par.frames.t_ns)
    assert par.info["reader_path"] == "fast"


@pytest.mark.parametrize("workers", [2, 3, 5])
def test_chunks_overlapping_in_time_keep_order(nav2_odom, tmp_path, small_files_parallel,
                                               workers) -> None:
    p = tmp_path / "overlap.mcap"
    _write(p, nav2_odom, overlap=True, chunk_size=8 * 1024)
    with open(p, "rb") as fh:
        ci = sorted(make_reader(fh).get_summary().chunk_indexes,
                    key=lambda c: c.chunk_start_offset)
    assert any(a.message_end_time > b.message_start_time for a, b in itertools.pairwise(ci))
    one, many = _read(p, 1), _read(p, workers)
    _same_log(one, many)
    assert small_files_parallel == [True]
    # frames keep their file order: offset k is the k-th frame message of the file
    with open(p, "rb") as fh:
        file_order = [m.log_time for _s, _c, m in make_reader(fh).iter_messages(
            topics=[IMAGE], log_time_order=False)]
    by_offset = np.asarray(many.frames.t_ns)[np.argsort(np.asarray(many.frames.offset))]
    np.testing.assert_array_equal(by_offset, file_order)


def test_real_logs_same_with_two_workers(shared_data, tmp_path, small_files_parallel) -> None:
    files = sorted(shared_data.rglob("*.mcap"))
    assert len(files) > 10
    for f in files:
        _same_log(_read(f, 1), _read(f, 2))
    _ingest_both(shared_data / "evo" / "nav2_turtlebot.mcap", tmp_path)


# --------------------------------------------------------------------------- damage


def _chunks(p: Path) -> list:
    with open(p, "rb") as fh:
        return sorted(make_reader(fh).get_summary().chunk_indexes,
                      key=lambda c: c.chunk_start_offset)


@pytest.mark.parametrize("where", [0.25, 0.75])
def test_damaged_chunk_gives_the_same_warnings(nav2_odom, tmp_path, small_files_parallel,
                                               where) -> None:
    good = tmp_path / "good.mcap"
    _write(good, nav2_odom)
    chunks = _chunks(good)
    data = bytearray(good.read_bytes())
    # garble the start of the zstd frame of a chunk in the first range (read by the calling
    # process) or the second (a worker): opcode, length, start/end times, size, crc, "zstd",
    # records length, then the frame
    c = chunks[int(where * len(chunks))]
    records = c.chunk_start_offset + 9 + 8 + 8 + 8 + 4 + 4 + 4 + 8
    assert data[records:records + 4] == b"\x28\xb5\x2f\xfd"  # zstd magic
    data[records:records + 64] = bytes(64)
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    one, two = _read(bad, 1), _read(bad, 2)
    assert not isinstance(one, str) and any("damaged MCAP" in w for w in one.warnings)
    _same_log(one, two)
    assert len(two.poses) < len(_read(good, 1).poses)
    assert small_files_parallel == [False]  # the failed range sent it back to one process
    m1, _ = _ingest_both(bad, tmp_path)
    assert any("damaged MCAP" in w for w in m1["warnings"])


def test_layout_failure_and_mixed_frame_ids_fall_back_alike(nav2_odom, tmp_path,
                                                            small_files_parallel) -> None:
    n = len(nav2_odom[2]) * 4

    def broken(i: int, data: bytes) -> bytes:  # 16 bytes too long, late in the file (the
        return data + bytes(16) if i == n - 50 else data  # library's decoder ignores them)

    p = tmp_path / "layout.mcap"
    _write(p, nav2_odom, compression=CompressionType.NONE, edit=broken)
    one, two = _read(p, 1), _read(p, 2)
    _same_log(one, two)
    assert not isinstance(two, str) and two.info["reader_path"] == "library"
    assert "layout check" in two.info["container"]["fast_path_refused"]

    def renamed(i: int, data: bytes) -> bytes:  # frame id "odom" -> "odo2" in the second half
        return data.replace(b"odom\0", b"odo2\0", 1) if i >= n // 2 else data

    q = tmp_path / "frames.mcap"
    _write(q, nav2_odom, edit=renamed)
    assert b"\x05\x00\x00\x00odom\x00" in nav2_odom[2][0][1][:24]  # the header's frame id
    before = len(small_files_parallel)
    _same_log(_read(q, 1), _read(q, 2))
    assert small_files_parallel[before:] == [False]  # two frame ids: one process decides
    _ingest_both(q, tmp_path / "q")


def test_cli_workers_two_on_one_file(nav2_odom, tmp_path, small_files_parallel) -> None:
    p = tmp_path / "drive.mcap"
    _write(p, nav2_odom, repeat=2)
    runner = CliRunner()
    for w in ("1", "2"):
        res = runner.invoke(app, ["ingest", str(p), "-o", str(tmp_path / f"o{w}"),
                                  "--workers", w, "--json"])
        assert res.exit_code == 0, res.output
    assert _store_files(tmp_path / "o1") == _store_files(tmp_path / "o2")
    assert small_files_parallel == [True]
