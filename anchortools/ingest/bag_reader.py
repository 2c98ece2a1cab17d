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

A rosbag2 folder with uncompressed sqlite3 storage whose ``metadata.yaml`` rosbags would accept
is read without opening rosbags' reader (whose open counts every topic's messages and the
time range: O(messages) queries the metadata answers): topics, types and counts come from the
metadata, one aggregated pass over each database returns the pose topic's data and every
row's id, topic, timestamp and length (the counts are checked against the metadata; if they
disagree the bag is read the rosbags way with a warning), and camera messages are read
blob by blob, only their first bytes, parsed for all of them at once (:func:`frame_heads`).
rosbags' reader is opened only when a topic needs its deserializer (a TF topic, agents, a
batch that fails its layout check).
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

from anchortools.errors import InputError, one_line
from anchortools.ingest import cdr_fast, ros1_scan
from anchortools.ingest.base import IngestOptions, RawLog
from anchortools.ingest.messages import IMAGE_TYPES, LogAssembler, canonical_type
from anchortools.store import safe_id

__all__ = ["frame_heads", "read_ros1", "read_ros2"]

BATCH = 16384  # message ids per aggregated query (larger ones run slower)
ROS1_MAGIC = b"#ROSBAG V2.0\n"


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
        msg = one_line(err, limit=None)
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


# ----------------------------------------------------------------------------- rosbag2 sqlite3
# A rosbag2 folder with sqlite3 storage is read without rosbags when its metadata.yaml answers
# what rosbags' reader would take from it anyway (topics, types, counts, start and duration):
# rosbags' own open runs O(messages) queries (per-topic counts, min/max timestamp) that the
# metadata already answers. The counts are verified against the database during the one pass
# over it; rosbags' reader is opened only when a topic must be deserialised.

_HEAD = 256  # bytes of each camera message read: header stamp, frame id, format


@dataclass
class _Meta:
    """What rosbags' rosbag2 reader takes from ``metadata.yaml`` (sqlite3, uncompressed)."""

    dbs: list[Path]
    topics: dict[str, str]  # name -> message type, metadata order
    counts: dict[str, int]
    message_count: int
    start_time: int
    end_time: int


class _UseRosbags(Exception):
    """The metadata-only path cannot vouch for this bag: read it the rosbags way."""

    def __init__(self, why: str, warn: bool = False) -> None:
        super().__init__(why)
        self.why = why
        self.warn = warn


def _folder_meta(path: Path) -> _Meta | None:
    """The metadata of a rosbag2 folder with uncompressed sqlite3 storage whose metadata.yaml
    rosbags would accept as it is; ``None`` for anything else (a lone file, mcap storage,
    compression, a missing key or file, a non-CDR topic, a topic listed twice ...)."""
    if not path.is_dir() or any(path.glob("*.mcap")):
        return None
    try:
        import apsw  # noqa: F401  (comes with rosbags)
        import ruamel.yaml as ry

        info = ry.YAML(typ="safe").load((path / "metadata.yaml").read_text())
        info = info["rosbag2_bagfile_information"]
        if int(info["version"]) > 9 or info["storage_identifier"] != "sqlite3":
            return None
        if (info.get("compression_mode") or "").lower() not in ("", "none"):
            return None
        dbs = [path / Path(p).name for p in info["relative_file_paths"]]
        if not dbs or not all(db.is_file() and db.suffix == ".db3" for db in dbs):
            return None
        topics: dict[str, str] = {}
        counts: dict[str, int] = {}
        for x in info["topics_with_message_count"]:
            tm = x["topic_metadata"]
            name, typ = tm["name"], tm["type"]
            if (not isinstance(name, str) or not isinstance(typ, str) or name in topics
                    or tm["serialization_format"] != "cdr"):
                return None
            topics[name] = typ
            counts[name] = int(x["message_count"])
        n = int(info["message_count"])
        start = int(info["starting_time"]["nanoseconds_since_epoch"])
        duration = int(info["duration"]["nanoseconds"])
    except Exception:  # unreadable or odd metadata: rosbags decides (and names the problem)
        return None
    if n != sum(counts.values()) or n < 0 or min(counts.values(), default=0) < 0:
        return None
    return _Meta(dbs, topics, counts, n, start if n else 2**63 - 1,
                 start + duration + 1 if n else 0)


class _LazyRosbag2:
    """The slice of AnyReader's interface :func:`_read` uses, answered from metadata.yaml;
    rosbags' AnyReader is opened on first need (deserialising a message, its connections)."""

    is2 = True

    def __init__(self, meta: _Meta, open_real: Any) -> None:
        self.meta = meta
        self.message_count = meta.message_count
        self.start_time = meta.start_time
        self.end_time = meta.end_time
        self._open_real = open_real
        self._real: Any = None

    @property
    def opened(self) -> bool:
        """Whether rosbags' reader was needed."""
        return self._real is not None

    @property
    def real(self) -> Any:
        """rosbags' AnyReader on the bag, opened now if not yet."""
        if self._real is None:
            self._real = self._open_real()
        return self._real

    @property
    def connections(self) -> list[Any]:
        return self.real.connections

    def messages(self, connections: list[Any]) -> Iterator[tuple[Any, int, bytes]]:
        return self.real.messages(connections=connections)

    def deserialize(self, raw: bytes, msgtype: str) -> Any:
        return self.real.deserialize(raw, msgtype)


def _connect(db: Path) -> Any:
    """A read-only apsw connection on ``db`` (apsw comes with rosbags; its SQLite is the
    newer one, and one connection serves the aggregated pass and the incremental blob reads).
    No mmap: faulting in a fresh mapping of every page costs more than it saves here."""
    import apsw

    return apsw.Connection(f"file:{db}?mode=ro&immutable=1",
                           flags=apsw.SQLITE_OPEN_READONLY | apsw.SQLITE_OPEN_URI)


def _ints(text: Any, n: int) -> np.ndarray:
    """A group_concat of ``n`` integers back as int64 (raises _UseRosbags if it is not)."""
    try:
        out = np.fromstring(text, dtype=np.int64, sep=",") if n else np.zeros(0, np.int64)
    except (TypeError, ValueError):
        raise _UseRosbags("unparsable aggregate") from None
    if len(out) != n:
        raise _UseRosbags("aggregate sizes disagree")
    return out


@dataclass
class _Camera:
    """One camera topic's rows in one database, in id order."""

    ids: list[np.ndarray]
    ts: list[np.ndarray]
    lengths: list[np.ndarray]


@dataclass
class _Pass:
    """What one pass over a database's messages table found."""

    counts: dict[str, int]
    total: int
    poses: dict[str, list[tuple[str, Any, np.ndarray]]]  # topic -> decoded batches
    unordered: dict[str, str]  # pose topic -> why the id order cannot be used
    cameras: dict[str, _Camera]


def _sqlite_pass(con: Any, ids_of: dict[str, int], pose_topics: list[str],
                 camera_topics: list[str], decode: Any) -> _Pass:
    """One scan of ``messages`` in id ranges of BATCH: every row's id, topic id, timestamp and
    length (per-topic counts for the metadata check; the camera rows), and the data of the
    pose topics concatenated by SQLite, handed to ``decode(topic, log_t, payloads)`` range by
    range (the raw bytes are not kept). Camera data is not read here: SQLite would load each
    whole blob (its overflow chain) for any expression on it."""
    pose_ids = [ids_of[t] for t in pose_topics if t in ids_of]
    data = (f"CAST(group_concat(CASE WHEN topic_id IN ({','.join(map(str, pose_ids))}) "
            "THEN data END, x'') AS BLOB)") if pose_ids else "NULL"
    sql = ("SELECT count(*), group_concat(id), group_concat(topic_id), group_concat(timestamp),"
           f" group_concat(length(data)), {data} FROM messages WHERE id >= ? AND id < ?")
    name_of = {i: t for t, i in ids_of.items()}
    out = _Pass({}, 0, {t: [] for t in pose_topics}, {},
                {t: _Camera([], [], []) for t in camera_topics})
    counts: dict[int, int] = {}
    last: dict[str, int] = {}
    lo, hi = con.execute("SELECT min(id), max(id) FROM messages").fetchone()
    if lo is None:
        return out
    prev_id = None
    for start in range(int(lo), int(hi) + 1, BATCH):
        n, id_s, tid_s, ts_s, len_s, blob = con.execute(sql, (start, start + BATCH)).fetchone()
        if not n:
            continue
        ids, tids, ts, lengths = (_ints(s, n) for s in (id_s, tid_s, ts_s, len_s))
        if np.any(np.diff(ids) <= 0) or (prev_id is not None and ids[0] <= prev_id):
            raise _UseRosbags("rows not visited in id order")
        prev_id = int(ids[-1])
        u, c = np.unique(tids, return_counts=True)
        for k, v in zip(u.tolist(), c.tolist(), strict=True):
            counts[k] = counts.get(k, 0) + v
        out.total += n
        blob = blob if blob is not None else b""
        if not isinstance(blob, bytes):
            raise _UseRosbags("data not concatenated as a blob")
        is_pose = np.isin(tids, pose_ids)
        if int(lengths[is_pose].sum()) != len(blob):
            raise _UseRosbags("data sizes disagree")
        offsets = np.zeros(n, dtype=np.int64)
        offsets[is_pose] = np.cumsum(lengths[is_pose]) - lengths[is_pose]
        for topic in pose_topics:
            sel = np.flatnonzero(tids == ids_of.get(topic, -1))
            if not len(sel) or topic in out.unordered:
                continue
            t = ts[sel]
            if np.any(np.diff(t) < 0) or (topic in last and t[0] < last[topic]):
                out.unordered[topic] = "id order is not timestamp order"
                out.poses[topic] = []
                continue
            last[topic] = int(t[-1])
            out.poses[topic].extend(decode(topic, t, (blob, offsets[sel], lengths[sel])))
        for topic, cam in out.cameras.items():
            sel = np.flatnonzero(tids == ids_of.get(topic, -1))
            if len(sel):
                cam.ids.append(ids[sel])
                cam.ts.append(ts[sel])
                cam.lengths.append(lengths[sel])
    unknown = set(counts) - set(name_of)
    if unknown:
        raise _UseRosbags(f"messages of topic ids {sorted(unknown)} not in the topics table",
                          warn=True)
    out.counts = {name_of[i]: c for i, c in counts.items()}
    return out


def _read_heads(con: Any, ids: np.ndarray, lengths: np.ndarray, head: int) -> np.ndarray:
    """The first ``head`` bytes of the data of each row ``ids`` (zero-padded where shorter),
    one incremental blob read each: only the pages of the head are touched (any SQL expression
    on the column would load the whole blob, its overflow chain included)."""
    n = len(ids)
    buf = bytearray(n * head)
    if n:
        rows = ids.tolist()
        blob = con.blob_open("main", "messages", "data", rows[0], False)
        try:
            for k, (mid, a) in enumerate(zip(rows, np.minimum(lengths, head).tolist(),
                                             strict=True)):
                blob.reopen(mid)
                blob.read_into(buf, k * head, a)
        finally:
            blob.close()
    return np.frombuffer(bytes(buf), dtype=np.uint8).reshape(n, head)


def _u4(mat: np.ndarray, col: np.ndarray) -> np.ndarray:
    """Little-endian uint32 at byte ``col`` of each row (``col`` clipped into the row)."""
    c = np.clip(col, 0, mat.shape[1] - 4)[:, None] + np.arange(4)
    b = np.take_along_axis(mat, c, axis=1).astype(np.int64)
    return b[:, 0] | (b[:, 1] << 8) | (b[:, 2] << 16) | (b[:, 3] << 24)


def frame_heads(heads: np.ndarray, lengths: np.ndarray, canonical_type: str
                ) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Vectorised :func:`cdr_fast.peek_image` over the first bytes of many CDR messages.

    ``heads``: ``(n, H)`` uint8, each message's first ``min(H, length)`` bytes; ``lengths``:
    the whole sizes. Returns ``(ok, stamp_ns, formats)``: ``ok`` is False for a message this
    cannot vouch for (big endian, too short, format string not inside its head), to be peeked
    from its whole blob; ``stamp_ns`` and ``formats`` are meaningful where ``ok``.
    """
    n, width = heads.shape
    avail = np.minimum(np.asarray(lengths, np.int64), width)
    ok = (avail >= 16) & (heads[:, 0] == 0) & (heads[:, 1] == 1)
    sec = _u4(heads, np.full(n, 4))
    sec = np.where(sec >= 2**31, sec - 2**32, sec)  # int32
    nsec = _u4(heads, np.full(n, 8))
    pos = 12 + _u4(heads, np.full(n, 12))  # after the frame id, relative to the CDR body
    if canonical_type.endswith("/Image"):
        pos = ((pos + 3) & ~3) + 8  # height, width
    at = ((pos + 3) & ~3) + 4  # the format's length, absolute
    ok &= at + 4 <= avail
    m = _u4(heads, at)
    ok &= m <= cdr_fast._MAX_STRING
    flen = np.maximum(m - 1, 0)
    ok &= at + 4 + flen <= avail
    flen = np.where(ok, flen, 0)
    wmax = int(flen.max()) if n else 0
    cols = np.arange(wmax)
    mask = cols[None, :] < flen[:, None]
    idx = np.where(mask, (at + 4)[:, None] + cols[None, :], 0)
    key = np.zeros((n, wmax + 2), dtype=np.uint8)
    key[:, :wmax] = np.where(mask, np.take_along_axis(heads, np.clip(idx, 0, width - 1), 1), 0)
    key[:, wmax] = flen & 0xFF
    key[:, wmax + 1] = flen >> 8
    uniq, inv = np.unique(key.view(np.dtype((np.void, wmax + 2)))[:, 0], return_inverse=True)
    names = []
    for u in uniq:
        row = np.frombuffer(u.tobytes(), dtype=np.uint8)
        k = int(row[wmax]) | (int(row[wmax + 1]) << 8)
        names.append(bytes(row[:k]).decode("utf-8", "replace"))
    fmts = [names[i] for i in inv.ravel().tolist()]
    return ok, sec * 1_000_000_000 + nsec, fmts


def _camera_frames(con: Any, ids: np.ndarray, ts: np.ndarray, lengths: np.ndarray, ct: str
                   ) -> list[tuple[int, int, str]]:
    """``(log time, header stamp, format)`` of camera messages (rows ``ids``, in the order
    given), parsed for all of them at once from their heads; a message the vectorised parse
    cannot vouch for is peeked from its whole blob (and left out, as before, if even that
    fails)."""
    if not len(ids):
        return []
    ok, stamps, fmts = frame_heads(_read_heads(con, ids, lengths, _HEAD), lengths, ct)
    if ok.all():
        return list(zip(ts.tolist(), stamps.tolist(), fmts, strict=True))
    out = []
    for k, (t, good, st, f) in enumerate(zip(ts.tolist(), ok.tolist(), stamps.tolist(), fmts,
                                             strict=True)):
        if not good:
            raw = con.execute("SELECT data FROM messages WHERE id = ?", (int(ids[k]),))
            peek = cdr_fast.peek_image(raw.fetchone()[0], ct, cdr=True)
            if peek is None:
                continue
            st, f = peek
        out.append((t, st, f))
    return out


def _db_camera_frames(db: Path, topic: str, ct: str) -> list[tuple[int, int, str]]:
    """:func:`_camera_frames` of one topic of a database, ``ORDER BY timestamp``."""
    con = _connect(db)
    try:
        row = con.execute("SELECT id FROM topics WHERE name = ?", (topic,)).fetchone()
        if row is None:
            return []
        rows = con.execute("SELECT id, timestamp, length(data) FROM messages "
                           "WHERE topic_id = ? ORDER BY timestamp", (row[0],)).fetchall()
        a = np.array(rows, dtype=np.int64).reshape(-1, 3)
        return _camera_frames(con, a[:, 0], a[:, 1], a[:, 2], ct)
    finally:
        con.close()


def _read(path: Path, options: IngestOptions, fmt: str, meta: _Meta | None = None,
          warnings: list[str] | None = None) -> RawLog:
    """Read one bag. ``meta``: a rosbag2 sqlite3 folder's metadata (see :func:`_folder_meta`):
    topics and counts from it, rosbags opened only on need; raises :class:`_UseRosbags` when
    the database disagrees with it (the caller then reads with ``meta=None``)."""
    with ExitStack() as stack:
        src = path
        if fmt == "ros1" and path.suffix != ".bag":  # AnyReader tells ROS1 by the suffix
            tmp = Path(stack.enter_context(tempfile.TemporaryDirectory()))
            src = tmp / (safe_id(path.stem) + ".bag")
            src.symlink_to(path.resolve())
        what = "ROS1 bag" if fmt == "ros1" else "ROS2 bag"
        warnings = list(warnings or [])
        reader: Any
        if meta is not None:
            reader = _LazyRosbag2(meta, lambda: _open_reader(src, path, stack, what, warnings))
            topics, counts = dict(meta.topics), dict(meta.counts)
        else:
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

        def conns_of(topic: str) -> list[Any]:
            return [c for c in reader.connections if c.topic == topic]

        def msgtype_of(topic: str) -> str:
            return topics[topic] if meta is not None else conns_of(topic)[0].msgtype

        stats: dict[str, Any] = {"vectorised": 0, "deserialized": 0, "frames_peeked": 0}
        try:
            fast_topics = [t for t in asm.decode_topics if asm.fast_type(t)]
            camera_topics = [t for t in asm.decode_topics if t not in fast_topics
                             and canonical_type(topics[t]) in IMAGE_TYPES]
            if meta is not None:
                dbs: list[Path] | None = meta.dbs
                done = _read_sqlite_folder(path, meta, reader, asm, fast_topics, camera_topics,
                                           stats, msgtype_of)
            else:
                dbs = _sqlite_files(path, reader) if reader.is2 else None
                done = _read_fast_and_cameras(reader, asm, dbs, fast_topics, camera_topics,
                                              stats, msgtype_of)
            # 3. everything else the assembler wants, in one pass in log-time order
            rest = [c for t in asm.decode_topics if t not in done for c in conns_of(t)]
            ctypes = {c.id: canonical_type(c.msgtype) for c in rest}
            if rest:
                for conn, t, raw in reader.messages(connections=rest):
                    ct = ctypes[conn.id]
                    if ct in IMAGE_TYPES:
                        peek = cdr_fast.peek_image(raw, ct, cdr=reader.is2)
                        if peek is not None:
                            asm.add_frame(conn.topic, t, peek[0], peek[1])
                            stats["frames_peeked"] += 1
                            continue
                    asm.add(conn.topic, reader.deserialize(raw, conn.msgtype), t)
                    stats["deserialized"] += 1
        except (InputError, _UseRosbags):
            raise
        except Exception as err:
            msg = one_line(err, limit=None)
            raise InputError(path, f"damaged {what}: {msg}") from None
        if meta is not None:
            stats["metadata"] = "metadata.yaml (counts checked against the database)"
            stats["rosbags_opened"] = reader.opened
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


def _feed(asm: LogAssembler, topic: str, todo: Any, stats: dict[str, Any]) -> None:
    """Hand :func:`_decode_fast`'s batches to the assembler."""
    for kind, item, log_t in todo:
        if kind == "cols":
            asm.add_decoded(topic, item, log_t)
            stats["vectorised"] += len(log_t)
        else:
            for msg, t in zip(item, log_t.tolist(), strict=True):
                asm.add(topic, msg, t)
            stats["deserialized"] += len(log_t)


def _read_fast_and_cameras(reader: Any, asm: LogAssembler, dbs: list[Path] | None,
                           fast_topics: list[str], camera_topics: list[str],
                           stats: dict[str, Any], msgtype_of: Any) -> set[str]:
    """Steps 1 and 2 with rosbags' reader open: the fast-layout pose topics (from the sqlite
    tables where ``dbs``, else rosbags' raw messages), then for sqlite bags the camera topics
    from each blob's head. Returns the topics done."""
    # 1. the pose topic(s) with a fast layout: raw batches, vectorised decode
    for topic in fast_topics:
        ct = asm.fast_type(topic)
        assert ct is not None
        if dbs is not None:
            try:
                todo: Any = list(_decode_fast(
                    reader, ct, msgtype_of(topic),
                    (b for db in dbs for b in _sqlite_agg_batches(db, topic))))
                stats["sqlite_path"] = "aggregated"
            except _NotInOrder as why:
                todo = _decode_fast(reader, ct, msgtype_of(topic),
                                    (b for db in dbs for b in _sqlite_batches(db, topic)))
                stats["sqlite_path"] = f"rows ({why})"
        else:
            todo = _decode_fast(reader, ct, msgtype_of(topic),
                                _reader_batches(reader, [c for c in reader.connections
                                                         if c.topic == topic]))
        _feed(asm, topic, todo, stats)
    # 2. camera topics of sqlite bags: header and format from each blob's first bytes
    done = set(fast_topics)
    if dbs is not None:
        for topic in camera_topics:
            ct = canonical_type(asm.topics[topic])
            for db in dbs:
                frames = _db_camera_frames(db, topic, ct)
                for t, stamp, fmt in frames:
                    asm.add_frame(topic, t, stamp, fmt)
                stats["frames_peeked"] += len(frames)
            done.add(topic)
    return done


def _read_sqlite_folder(path: Path, meta: _Meta, reader: _LazyRosbag2, asm: LogAssembler,
                        fast_topics: list[str], camera_topics: list[str],
                        stats: dict[str, Any], msgtype_of: Any) -> set[str]:
    """Steps 1 and 2 for a rosbag2 sqlite3 folder read from its metadata: one pass over each
    database (pose data, camera rows, every topic's count), the metadata counts checked, the
    camera heads read blob by blob. Raises :class:`_UseRosbags` where the database and the
    metadata disagree or the tables are odd."""
    import apsw

    def decode(topic: str, log_t: np.ndarray, payloads: _Payloads) -> list[Any]:
        ct = asm.fast_type(topic)
        assert ct is not None
        return list(_decode_fast(reader, ct, msgtype_of(topic), [(log_t, payloads)]))

    passes: list[_Pass] = []
    frames: dict[tuple[int, str], list[tuple[int, int, str]]] = {}
    try:
        for k, db in enumerate(meta.dbs):
            con = _connect(db)
            try:
                rows = con.execute("SELECT id, name, type FROM topics").fetchall()
                ids_of: dict[str, int] = {}
                for tid, name, typ in rows:
                    if meta.topics.get(name) != typ or name in ids_of:
                        raise _UseRosbags(f"{db.name}: topic {name} [{typ}] is not in "
                                          "metadata.yaml as such", warn=True)
                    ids_of[name] = int(tid)
                p = _sqlite_pass(con, ids_of, fast_topics, camera_topics, decode)
                passes.append(p)
                for topic in camera_topics:
                    cam = p.cameras[topic]
                    if cam.ids:  # timestamp order, ties in id order
                        ids, ts, lengths = (np.concatenate(a)
                                            for a in (cam.ids, cam.ts, cam.lengths))
                        o = np.argsort(ts, kind="stable")
                        frames[k, topic] = _camera_frames(con, ids[o], ts[o], lengths[o],
                                                          canonical_type(asm.topics[topic]))
                    else:
                        frames[k, topic] = []
            finally:
                con.close()
    except apsw.Error as err:  # no id column, odd schema ...: rosbags decides
        raise _UseRosbags(f"sqlite: {err}") from None
    found: dict[str, int] = {}
    for p in passes:
        for t, c in p.counts.items():
            found[t] = found.get(t, 0) + c
    bad = [f"{t}: {meta.counts[t]} listed, {found.get(t, 0)} stored"
           for t in meta.topics if found.get(t, 0) != meta.counts[t]]
    total = sum(p.total for p in passes)
    if bad or total != meta.message_count:
        raise _UseRosbags("metadata.yaml disagrees with the database ("
                          + "; ".join(bad or [f"{meta.message_count} messages listed, {total} "
                                              "stored"]) + ")", warn=True)
    # 1. the pose topic(s): the pass's batches, vectorised decode
    for topic in fast_topics:
        ct = asm.fast_type(topic)
        assert ct is not None
        why = next((p.unordered[topic] for p in passes if topic in p.unordered), None)
        if why is None:
            todo: Any = (b for p in passes for b in p.poses[topic])
            stats["sqlite_path"] = "aggregated"
        else:
            todo = _decode_fast(reader, ct, msgtype_of(topic),
                                (b for db in meta.dbs for b in _sqlite_batches(db, topic)))
            stats["sqlite_path"] = f"rows ({why})"
        _feed(asm, topic, todo, stats)
    # 2. the camera topics: each blob's head, parsed for all messages at once
    for topic in camera_topics:
        for k in range(len(meta.dbs)):
            for log_t, stamp, fmt in frames[k, topic]:
                asm.add_frame(topic, log_t, stamp, fmt)
            stats["frames_peeked"] += len(frames[k, topic])
    stats["frame_heads"] = "vectorised" if camera_topics else None
    return set(fast_topics) | set(camera_topics)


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
    meta = _folder_meta(path)
    if meta is not None:
        try:
            yield _read(path, options, "ros2", meta)
            return
        except _UseRosbags as why:  # the database disagrees with metadata.yaml: rosbags' way
            warns = [f"{why.why}; read through rosbags"] if why.warn else []
    else:
        warns = []
    yield _read(path, options, "ros2", warnings=warns)
