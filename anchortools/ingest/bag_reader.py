"""ROS 1 bags and ROS 2 bags (sqlite3 or mcap storage) through ``rosbags``.

``read_ros1(path, options)`` reads a ``.bag`` file; ``read_ros2(path, options)`` a rosbag2
folder (``metadata.yaml``), a lone ``.db3`` or a lone rosbag2 ``.mcap``. Both yield one
:class:`~anchortools.ingest.base.RawLog`. Message types the bag defines itself are registered
from its connections' definitions (``rosbags.highlevel.AnyReader``).

Messages are streamed, never loaded whole. The pose topic takes a fast path: raw bytes in
batches (for uncompressed sqlite3 storage straight from the ``messages`` table) decoded with
the vectorised :mod:`anchortools.ingest.cdr_fast`; a batch that fails its layout check is
decoded message by message with rosbags instead. Uncompressed sqlite3 storage is read one
id range per query, SQLite concatenating the topic's timestamps, lengths and data into one row
(order and sizes checked; otherwise the row-by-row ``ORDER BY timestamp`` path). A ROS1 bag
whose index is cut or missing (truncated file) is read from its whole chunks with
:mod:`anchortools.ingest.ros1_scan`, with a warning ``truncated at byte N: read M messages
before the damage``; nothing whole before the damage is an InputError. Only the topics the
:class:`~anchortools.ingest.messages.LogAssembler` wants are read; camera frames are read as
references (header stamp and format), never decoded.
"""

from __future__ import annotations

import sqlite3
import tempfile
from collections.abc import Iterator
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from anchortools.errors import InputError
from anchortools.ingest import cdr_fast, ros1_scan
from anchortools.ingest.base import IngestOptions, RawLog
from anchortools.ingest.messages import LogAssembler, canonical_type
from anchortools.store import safe_id

__all__ = ["read_ros1", "read_ros2"]

BATCH = 65536
ROS1_MAGIC = b"#ROSBAG V2.0\n"
_IMAGE_TYPES = ("sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/Image")


def _open_reader(src: Path, path: Path, stack: ExitStack, what: str, warnings: list[str]) -> Any:
    """An open AnyReader on ``src``, or for a ROS1 bag with a cut index a :class:`_ScannedBag`
    (with a warning appended to ``warnings``); rosbags' own errors become one-line InputErrors
    naming ``path``."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    try:
        reader = AnyReader([src], default_typestore=get_typestore(Stores.LATEST))
        stack.enter_context(reader)
    except InputError:
        raise
    except Exception as err:  # rosbags raises its own, struct, yaml, sqlite, lz4 ... errors
        msg = " ".join(str(err).split()) or type(err).__name__
        hint = ""
        if "not indexed" in msg:
            if what == "ROS1 bag":  # a recording that never closed: its chunks are all there
                return _scan_fallback(path, msg, warnings, unindexed=True)
            hint = " (reindex it with `rosbag reindex`)"
        elif "damaged" in msg or "could not be read" in msg.lower():
            if what == "ROS1 bag":
                return _scan_fallback(path, msg, warnings)
            hint = " (truncated or damaged; the index at the end of the file is unreadable)"
        raise InputError(path, f"not a readable {what}: {msg}{hint}") from None
    return reader


def _scan_fallback(
    path: Path, why: str, warnings: list[str], unindexed: bool = False
) -> _ScannedBag:
    """Read the whole chunks of a ROS1 bag whose index rosbags could not read (cut, damaged,
    or never written: ``unindexed``, as a recording that did not close leaves it)."""
    try:
        scan = ros1_scan.scan_ros1(path)
    except ros1_scan.BagDamage as err:
        raise InputError(path, f"truncated or damaged ROS1 bag: {err.why} at byte "
                               f"{err.offset}, no whole chunk before it") from None
    except OSError as err:
        raise InputError(path, f"not a readable ROS1 bag: {err}") from None
    if scan.damage_at is None and scan.end_whole >= scan.index_pos > 0:
        # every record is whole, yet rosbags refused the index: not a truncation
        raise InputError(path, f"not a readable ROS1 bag: {why}")
    where = (f"truncated at byte {scan.file_size}" if scan.truncated or scan.damage_at is None
             else f"damaged at byte {scan.damage_at} ({scan.damage})")
    if unindexed and scan.damage_at is None:
        where = "not indexed (the recording never closed)"
    if not scan.chunks or not scan.message_count:
        raise InputError(path, f"{where}: no whole chunk before the damage, nothing to read")
    warnings.append(f"{where}: read {scan.message_count} messages before the damage "
                    f"({len(scan.chunks)} whole chunk(s) up to byte {scan.end_whole}; the index "
                    "at the end of the file is missing or cut)")
    return _ScannedBag(scan)


@dataclass
class _TopicInfo:
    msgtype: str
    msgcount: int


@dataclass
class _Conn:
    id: int
    topic: str
    msgtype: str


class _ScannedBag:
    """The slice of AnyReader's interface :func:`_read` uses, over a :class:`Ros1Scan`."""

    is2 = False

    def __init__(self, scan: ros1_scan.Ros1Scan) -> None:
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore
        from rosbags.typesys.msg import normalize_msgtype

        self.scan = scan
        self.connections = [
            _Conn(c.id, _norm_topic(c.topic), normalize_msgtype(c.msgtype))
            for c in scan.connections.values()
        ]
        self._by_id = {c.id: c for c in self.connections}
        typs: dict[str, Any] = {}
        for raw, c in zip(scan.connections.values(), self.connections, strict=True):
            if raw.msgdef:
                typs.update(get_types_from_msg(raw.msgdef, c.msgtype))
        self.typestore = get_typestore(Stores.LATEST if not typs else Stores.EMPTY)
        self.typestore.register(typs)
        counts = scan.counts
        self.topics: dict[str, _TopicInfo] = {}
        for c in self.connections:
            ti = self.topics.setdefault(c.topic, _TopicInfo(c.msgtype, 0))
            ti.msgcount += counts[c.id]
        self.message_count = scan.message_count
        starts = [ch.start_ns for ch in scan.chunks if ch.start_ns is not None]
        ends = [ch.end_ns for ch in scan.chunks if ch.end_ns is not None]
        self.start_time = min(starts) if starts else 0
        self.end_time = max(ends) if ends else 0

    def messages(self, connections: list[_Conn]) -> Iterator[tuple[_Conn, int, bytes]]:
        """``(connection, log time ns, raw)`` of ``connections``, in file order."""
        for c, t, raw in self.scan.messages({c.id for c in connections}):
            yield self._by_id[c.id], t, raw

    def deserialize(self, raw: bytes, msgtype: str) -> Any:
        """One ROS 1 message decoded with the types the bag defines."""
        return self.typestore.deserialize_ros1(raw, msgtype)


def _norm_topic(name: str) -> str:
    return "/" * name.startswith("/") + "/".join(x for x in name.split("/") if x)


def _sqlite_files(path: Path, reader: Any) -> list[Path] | None:
    """The .db3 files to query directly, or None when rosbags must read (mcap, compressed)."""
    try:
        if reader.readers[0].compression_mode:
            return None
    except Exception:
        return None
    if path.is_file():
        return [path] if path.suffix == ".db3" else None
    dbs = sorted(path.glob("*.db3"))
    if not dbs or any(path.glob("*.mcap")):
        return None
    try:
        import ruamel.yaml as ry

        meta = ry.YAML(typ="safe").load((path / "metadata.yaml").read_text())
        info = meta["rosbag2_bagfile_information"]
        if info.get("storage_identifier") != "sqlite3" or info.get("compression_mode"):
            return None
        return [path / Path(p).name for p in info["relative_file_paths"]]
    except Exception:
        return None


_Payloads = tuple[bytes, np.ndarray, np.ndarray]  # (buffer, offsets, lengths), cdr_fast's form
_AGG_SQL = (
    "SELECT count(*), group_concat(timestamp), group_concat(length(data)), "
    "CAST(group_concat(data, x'') AS BLOB) FROM messages "
    "WHERE id >= ? AND id < ? AND topic_id = ?"
)


class _NotInOrder(Exception):
    """The aggregated sqlite path cannot vouch for this topic's order or bytes."""


def _sqlite_batches(db: Path, topic: str) -> Iterator[tuple[np.ndarray, list[bytes]]]:
    """Row by row, ``ORDER BY timestamp`` (the general path; ~3 us a row in Python)."""
    con = sqlite3.connect(f"file:{db}?mode=ro&immutable=1", uri=True)
    try:
        row = con.execute("SELECT id FROM topics WHERE name = ?", (topic,)).fetchone()
        if row is None:
            return
        cur = con.execute(
            "SELECT timestamp, data FROM messages WHERE topic_id = ? ORDER BY timestamp",
            (row[0],),
        )
        while rows := cur.fetchmany(BATCH):
            ts, data = zip(*rows, strict=True)
            yield np.fromiter(ts, dtype=np.int64, count=len(ts)), list(data)
    finally:
        con.close()


def _sqlite_agg_batches(db: Path, topic: str) -> Iterator[tuple[np.ndarray, _Payloads]]:
    """Each range of BATCH message ids as ONE row: the topic's timestamps, lengths and data
    concatenated by SQLite, so Python pays per batch instead of per message.

    All three aggregates run over the same rows in the same step, so they agree with each
    other whatever order SQLite visits the rows in. The order itself is checked: the
    timestamps must not decrease (within and across batches), which makes id order equal to
    ``ORDER BY timestamp`` (ties in id order, as rosbags' index walk gives them). Raises
    :class:`_NotInOrder` when that or any size check fails; the caller then discards what it
    read from this generator and uses :func:`_sqlite_batches`.
    """
    con = sqlite3.connect(f"file:{db}?mode=ro&immutable=1", uri=True)
    try:
        row = con.execute("SELECT id FROM topics WHERE name = ?", (topic,)).fetchone()
        if row is None:
            return
        tid = row[0]
        lo, hi = con.execute("SELECT min(id), max(id) FROM messages").fetchone()
        if lo is None:
            return
        last = None
        for start in range(int(lo), int(hi) + 1, BATCH):
            n, ts_s, len_s, blob = con.execute(_AGG_SQL, (start, start + BATCH, tid)).fetchone()
            if not n:
                continue
            if not isinstance(blob, bytes):
                raise _NotInOrder("data not concatenated as a blob")
            try:
                ts = np.fromstring(ts_s, dtype=np.int64, sep=",")
                lengths = np.fromstring(len_s, dtype=np.int64, sep=",")
            except (TypeError, ValueError):
                raise _NotInOrder("unparsable timestamps") from None
            if len(ts) != n or len(lengths) != n or int(lengths.sum()) != len(blob):
                raise _NotInOrder("sizes disagree")
            if np.any(np.diff(ts) < 0) or (last is not None and ts[0] < last):
                raise _NotInOrder("id order is not timestamp order")
            last = ts[-1]
            offsets = np.zeros(n, dtype=np.int64)
            np.cumsum(lengths[:-1], out=offsets[1:])
            yield ts, (blob, offsets, lengths)
    except sqlite3.Error as err:  # no id column, odd schema ...: the row path decides
        raise _NotInOrder(str(err)) from None
    finally:
        con.close()


def _sqlite_frame_heads(db: Path, topic: str, head: int = 256) -> Iterator[tuple[int, int, bytes]]:
    """``(message id, log time, first bytes)`` of every message of an image topic, in
    timestamp order, reading only each blob's first ``head`` bytes (the header and format),
    never the pixels: a camera topic is most of a bag's bytes."""
    con = sqlite3.connect(f"file:{db}?mode=ro&immutable=1", uri=True)
    try:
        row = con.execute("SELECT id FROM topics WHERE name = ?", (topic,)).fetchone()
        if row is None:
            return
        ids = con.execute(
            "SELECT id, timestamp FROM messages WHERE topic_id = ? ORDER BY timestamp", (row[0],)
        ).fetchall()
        for mid, t in ids:
            with con.blobopen("messages", "data", mid, readonly=True) as blob:
                yield mid, t, blob.read(head)
    finally:
        con.close()


def _sqlite_blob(db: Path, mid: int) -> bytes:
    con = sqlite3.connect(f"file:{db}?mode=ro&immutable=1", uri=True)
    try:
        return con.execute("SELECT data FROM messages WHERE id = ?", (mid,)).fetchone()[0]
    finally:
        con.close()


def _split(data: list[bytes] | _Payloads) -> list[bytes]:
    if isinstance(data, list):
        return data
    buf, off, ln = data
    return [buf[o : o + n] for o, n in zip(off.tolist(), ln.tolist(), strict=True)]


def _reader_batches(reader: Any, conns: list[Any]) -> Iterator[tuple[np.ndarray, list[bytes]]]:
    ts: list[int] = []
    data: list[bytes] = []
    for _, t, raw in reader.messages(connections=conns):
        ts.append(t)
        data.append(raw)
        if len(ts) >= BATCH:
            yield np.asarray(ts, dtype=np.int64), data
            ts, data = [], []
    if ts:
        yield np.asarray(ts, dtype=np.int64), data


def _decode_fast(reader: Any, ct: str, msgtype: str, batches: Any
                 ) -> Iterator[tuple[str, Any, Any]]:
    """Decode every batch of a fast-layout topic: ``("cols", columns, log_t)`` for a batch
    the vectorised decoder took, ``("msgs", [message, ...], log_t)`` for one decoded message
    by message. (The aggregated sqlite path takes the whole topic with ``list`` before handing
    anything to the assembler, so a :class:`_NotInOrder` from its batches leaves no trace.)"""
    dec = cdr_fast.decode_pose_cdr if reader.is2 else cdr_fast.decode_pose_ros1
    for log_t, data in batches:
        cols = dec(data, ct)
        if cols is not None:
            yield "cols", cols, log_t
        else:
            yield "msgs", [reader.deserialize(r, msgtype) for r in _split(data)], log_t


def _read(path: Path, options: IngestOptions, fmt: str) -> RawLog:
    with ExitStack() as stack:
        src = path
        if fmt == "ros1" and path.suffix != ".bag":  # AnyReader tells ROS1 by the suffix
            tmp = Path(stack.enter_context(tempfile.TemporaryDirectory()))
            src = tmp / (safe_id(path.stem) + ".bag")
            src.symlink_to(path.resolve())
        what = "ROS1 bag" if fmt == "ros1" else "ROS2 bag"
        warnings: list[str] = []
        reader = _open_reader(src, path, stack, what, warnings)
        if fmt == "ros2" and not reader.is2:
            raise InputError(path, "is a ROS1 bag, not a ROS2 bag")
        try:
            topics_info = reader.topics
        except Exception as err:
            raise InputError(path, f"not a readable {what}: {err}") from None
        topics = {t: (i.msgtype or "") for t, i in topics_info.items()}
        counts = {t: int(i.msgcount) for t, i in topics_info.items()}
        asm = LogAssembler(path, topics, options, counts)
        conns = {t: [c for c in reader.connections if c.topic == t] for t in asm.decode_topics}
        stats = {"vectorised": 0, "deserialized": 0, "frames_peeked": 0}
        try:
            # 1. the pose topic(s) with a fast layout: raw batches, vectorised decode
            fast_topics = [t for t in asm.decode_topics if asm.fast_type(t)]
            dbs = _sqlite_files(path, reader) if reader.is2 else None
            for topic in fast_topics:
                ct = asm.fast_type(topic)
                assert ct is not None
                if dbs is not None:
                    try:
                        todo: Any = list(_decode_fast(
                            reader, ct, conns[topic][0].msgtype,
                            (b for db in dbs for b in _sqlite_agg_batches(db, topic))))
                        stats["sqlite_path"] = "aggregated"
                    except _NotInOrder as why:
                        todo = _decode_fast(
                            reader, ct, conns[topic][0].msgtype,
                            (b for db in dbs for b in _sqlite_batches(db, topic)))
                        stats["sqlite_path"] = f"rows ({why})"
                else:
                    todo = _decode_fast(reader, ct, conns[topic][0].msgtype,
                                        _reader_batches(reader, conns[topic]))
                for kind, item, log_t in todo:
                    if kind == "cols":
                        asm.add_decoded(topic, item, log_t)
                        stats["vectorised"] += len(log_t)
                    else:
                        for msg, t in zip(item, log_t.tolist(), strict=True):
                            asm.add(topic, msg, t)
                        stats["deserialized"] += len(log_t)
            # 2. camera topics of sqlite bags: header and format from each blob's first bytes
            done = set(fast_topics)
            if dbs is not None and hasattr(sqlite3.Connection, "blobopen"):  # Python >= 3.11
                for topic in asm.decode_topics:
                    ct = canonical_type(topics[topic])
                    if topic in done or ct not in _IMAGE_TYPES:
                        continue
                    for db in dbs:
                        for mid, t, head in _sqlite_frame_heads(db, topic):
                            peek = cdr_fast.peek_image(head, ct, cdr=True)
                            if peek is None:  # a format string longer than the head read
                                peek = cdr_fast.peek_image(_sqlite_blob(db, mid), ct, cdr=True)
                            if peek is not None:
                                asm.add_frame(topic, t, peek[0], peek[1])
                                stats["frames_peeked"] += 1
                    done.add(topic)
            # 3. everything else the assembler wants, in one pass in log-time order
            rest = [c for t in asm.decode_topics if t not in done for c in conns[t]]
            ctypes = {c.id: canonical_type(c.msgtype) for c in rest}
            if rest:
                for conn, t, raw in reader.messages(connections=rest):
                    ct = ctypes[conn.id]
                    if ct in _IMAGE_TYPES:
                        peek = cdr_fast.peek_image(raw, ct, cdr=reader.is2)
                        if peek is not None:
                            asm.add_frame(conn.topic, t, peek[0], peek[1])
                            stats["frames_peeked"] += 1
                            continue
                    asm.add(conn.topic, reader.deserialize(raw, conn.msgtype), t)
                    stats["deserialized"] += 1
        except InputError:
            raise
        except Exception as err:
            msg = " ".join(str(err).split()) or type(err).__name__
            raise InputError(path, f"damaged {what}: {msg}") from None
        log_id = safe_id(path.stem if path.is_file() else path.name)
        try:
            raw_log = asm.finish(log_id, path, fmt)
        except InputError as err:
            if not warnings:
                raise
            raise InputError(path, f"{warnings[0]}; {err.message}") from None
        storage = "ros1" if fmt == "ros1" else ("sqlite3" if dbs is not None or
                                                  path.suffix == ".db3" else _storage(path))
        raw_log.info.update(
            container={
                "storage": storage,
                "message_count": int(reader.message_count),
                "start_ns": int(reader.start_time) if reader.message_count else None,
                "end_ns": int(reader.end_time) if reader.message_count else None,
                "topics": {t: {"type": canonical_type(y), "count": counts[t]}
                           for t, y in sorted(topics.items())},
            },
            decoding=stats,
        )
        if isinstance(reader, _ScannedBag):
            sc = reader.scan
            raw_log.info["container"]["recovered"] = {
                "file_size": sc.file_size, "damage_at": sc.damage_at, "damage": sc.damage,
                "whole_until": sc.end_whole, "chunks": len(sc.chunks),
                "index_pos": sc.index_pos,
            }
        raw_log.warnings.extend(warnings)
        return raw_log


def _storage(path: Path) -> str:
    if path.is_file():
        return path.suffix.lstrip(".")
    try:
        import ruamel.yaml as ry

        meta = ry.YAML(typ="safe").load((path / "metadata.yaml").read_text())
        return str(meta["rosbag2_bagfile_information"]["storage_identifier"])
    except Exception:
        return "unknown"


def read_ros1(path: Path, options: IngestOptions) -> Iterator[RawLog]:
    """Read a ROS 1 ``.bag``: one RawLog. Raises InputError on an unreadable bag."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such file" if not path.exists() else "not a file")
    if path.stat().st_size == 0:
        raise InputError(path, "not a readable ROS1 bag: file is empty (0 bytes)")
    with open(path, "rb") as fh:
        if fh.read(len(ROS1_MAGIC)) != ROS1_MAGIC:
            raise InputError(path, "not a ROS1 bag: file magic is not '#ROSBAG V2.0'")
    yield _read(path, options, "ros1")


def read_ros2(path: Path, options: IngestOptions) -> Iterator[RawLog]:
    """Read a rosbag2 folder, a lone ``.db3`` or a rosbag2 ``.mcap``: one RawLog."""
    path = Path(path)
    if not path.exists():
        raise InputError(path, "no such file or folder")
    if path.is_dir() and not (path / "metadata.yaml").is_file():
        raise InputError(path, "not a rosbag2 folder: no metadata.yaml")
    if path.is_file() and path.suffix not in (".db3", ".mcap"):
        raise InputError(path, "not a rosbag2 file: expected a .db3 or .mcap")
    if path.is_file() and path.stat().st_size == 0:
        raise InputError(path, "not a readable ROS2 bag: file is empty (0 bytes)")
    yield _read(path, options, "ros2")
