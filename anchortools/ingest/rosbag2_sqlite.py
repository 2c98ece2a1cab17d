"""rosbag2 sqlite3 storage read straight from its tables, through one SQLite driver (apsw,
which rosbags reads sqlite3 storage with too: the newer SQLite, and incremental blob reads).

A rosbag2 folder with sqlite3 storage is read without rosbags when its metadata.yaml answers
what rosbags' reader would take from it anyway (topics, types, counts, start and duration):
rosbags' own open runs O(messages) queries (per-topic counts, min/max timestamp) that the
metadata already answers. The counts are verified against the database during the one pass
over it; rosbags' reader is opened only when a topic must be deserialised.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from anchortools.ingest import cdr_fast
from anchortools.ingest.frame_heads import HEAD, frame_heads

__all__ = [
    "LazyRosbag2",
    "Meta",
    "NotInOrder",
    "Pass",
    "Payloads",
    "UseRosbags",
    "camera_frames",
    "connect",
    "db_camera_frames",
    "folder_meta",
    "sqlite_agg_batches",
    "sqlite_batches",
    "sqlite_files",
    "sqlite_pass",
]


def sqlite_files(path: Path, reader: Any) -> list[Path] | None:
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


Payloads = tuple[bytes, np.ndarray, np.ndarray]  # (buffer, offsets, lengths), cdr_fast's form
_AGG_SQL = (
    "SELECT count(*), group_concat(timestamp), group_concat(length(data)), "
    "CAST(group_concat(data, x'') AS BLOB) FROM messages "
    "WHERE id >= ? AND id < ? AND topic_id = ?"
)


class NotInOrder(Exception):
    """The aggregated sqlite path cannot vouch for this topic's order or bytes."""


def sqlite_batches(db: Path, topic: str, batch: int) -> Iterator[tuple[np.ndarray, list[bytes]]]:
    """Row by row, ``ORDER BY timestamp``, ``batch`` rows at a time (the general path; ~3 us a
    row in Python)."""
    con = connect(db)
    try:
        row = con.execute("SELECT id FROM topics WHERE name = ?", (topic,)).fetchone()
        if row is None:
            return
        cur = con.execute(
            "SELECT timestamp, data FROM messages WHERE topic_id = ? ORDER BY timestamp",
            (row[0],),
        )
        while rows := list(itertools.islice(cur, batch)):
            ts, data = zip(*rows, strict=True)
            yield np.fromiter(ts, dtype=np.int64, count=len(ts)), list(data)
    finally:
        con.close()


def sqlite_agg_batches(db: Path, topic: str, batch: int
                       ) -> Iterator[tuple[np.ndarray, Payloads]]:
    """Each range of ``batch`` message ids as ONE row: the topic's timestamps, lengths and data
    concatenated by SQLite, so Python pays per batch instead of per message.

    All three aggregates run over the same rows in the same step, so they agree with each
    other whatever order SQLite visits the rows in. The order itself is checked: the
    timestamps must not decrease (within and across batches), which makes id order equal to
    ``ORDER BY timestamp`` (ties in id order, as rosbags' index walk gives them). Raises
    :class:`NotInOrder` when that or any size check fails; the caller then discards what it
    read from this generator and uses :func:`sqlite_batches`.
    """
    import apsw

    con = connect(db)
    try:
        row = con.execute("SELECT id FROM topics WHERE name = ?", (topic,)).fetchone()
        if row is None:
            return
        tid = row[0]
        lo, hi = con.execute("SELECT min(id), max(id) FROM messages").fetchone()
        if lo is None:
            return
        last = None
        for start in range(int(lo), int(hi) + 1, batch):
            n, ts_s, len_s, blob = con.execute(_AGG_SQL, (start, start + batch, tid)).fetchone()
            if not n:
                continue
            if not isinstance(blob, bytes):
                raise NotInOrder("data not concatenated as a blob")
            try:
                ts = np.fromstring(ts_s, dtype=np.int64, sep=",")
                lengths = np.fromstring(len_s, dtype=np.int64, sep=",")
            except (TypeError, ValueError):
                raise NotInOrder("unparsable timestamps") from None
            if len(ts) != n or len(lengths) != n or int(lengths.sum()) != len(blob):
                raise NotInOrder("sizes disagree")
            if np.any(np.diff(ts) < 0) or (last is not None and ts[0] < last):
                raise NotInOrder("id order is not timestamp order")
            last = ts[-1]
            offsets = np.zeros(n, dtype=np.int64)
            np.cumsum(lengths[:-1], out=offsets[1:])
            yield ts, (blob, offsets, lengths)
    except apsw.Error as err:  # no id column, odd schema ...: the row path decides
        raise NotInOrder(str(err)) from None
    finally:
        con.close()


@dataclass
class Meta:
    """What rosbags' rosbag2 reader takes from ``metadata.yaml`` (sqlite3, uncompressed)."""

    dbs: list[Path]
    topics: dict[str, str]  # name -> message type, metadata order
    counts: dict[str, int]
    message_count: int
    start_time: int
    end_time: int


class UseRosbags(Exception):
    """The metadata-only path cannot vouch for this bag: read it the rosbags way."""

    def __init__(self, why: str, warn: bool = False) -> None:
        super().__init__(why)
        self.why = why
        self.warn = warn


def folder_meta(path: Path) -> Meta | None:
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
    return Meta(dbs, topics, counts, n, start if n else 2**63 - 1,
                start + duration + 1 if n else 0)


class LazyRosbag2:
    """The slice of AnyReader's interface :func:`_read` uses, answered from metadata.yaml;
    rosbags' AnyReader is opened on first need (deserialising a message, its connections)."""

    is2 = True

    def __init__(self, meta: Meta, open_real: Any) -> None:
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


def connect(db: Path) -> Any:
    """A read-only apsw connection on ``db``: the one SQLite driver of the bag reader (apsw
    comes with rosbags; its SQLite is the newer one, and one connection serves the aggregated
    pass and the incremental blob reads).
    No mmap: faulting in a fresh mapping of every page costs more than it saves here."""
    import apsw

    return apsw.Connection(f"file:{db}?mode=ro&immutable=1",
                           flags=apsw.SQLITE_OPEN_READONLY | apsw.SQLITE_OPEN_URI)


def _ints(text: Any, n: int) -> np.ndarray:
    """A group_concat of ``n`` integers back as int64 (raises UseRosbags if it is not)."""
    try:
        out = np.fromstring(text, dtype=np.int64, sep=",") if n else np.zeros(0, np.int64)
    except (TypeError, ValueError):
        raise UseRosbags("unparsable aggregate") from None
    if len(out) != n:
        raise UseRosbags("aggregate sizes disagree")
    return out


@dataclass
class _Camera:
    """One camera topic's rows in one database, in id order."""

    ids: list[np.ndarray]
    ts: list[np.ndarray]
    lengths: list[np.ndarray]


@dataclass
class Pass:
    """What one pass over a database's messages table found."""

    counts: dict[str, int]
    total: int
    poses: dict[str, list[tuple[str, Any, np.ndarray]]]  # topic -> decoded batches
    unordered: dict[str, str]  # pose topic -> why the id order cannot be used
    cameras: dict[str, _Camera]


def sqlite_pass(con: Any, ids_of: dict[str, int], pose_topics: list[str],
                camera_topics: list[str], decode: Any, batch: int) -> Pass:
    """One scan of ``messages`` in id ranges of ``batch``: every row's id, topic id, timestamp and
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
    out = Pass({}, 0, {t: [] for t in pose_topics}, {},
               {t: _Camera([], [], []) for t in camera_topics})
    counts: dict[int, int] = {}
    last: dict[str, int] = {}
    lo, hi = con.execute("SELECT min(id), max(id) FROM messages").fetchone()
    if lo is None:
        return out
    prev_id = None
    for start in range(int(lo), int(hi) + 1, batch):
        n, id_s, tid_s, ts_s, len_s, blob = con.execute(sql, (start, start + batch)).fetchone()
        if not n:
            continue
        ids, tids, ts, lengths = (_ints(s, n) for s in (id_s, tid_s, ts_s, len_s))
        if np.any(np.diff(ids) <= 0) or (prev_id is not None and ids[0] <= prev_id):
            raise UseRosbags("rows not visited in id order")
        prev_id = int(ids[-1])
        u, c = np.unique(tids, return_counts=True)
        for k, v in zip(u.tolist(), c.tolist(), strict=True):
            counts[k] = counts.get(k, 0) + v
        out.total += n
        blob = blob if blob is not None else b""
        if not isinstance(blob, bytes):
            raise UseRosbags("data not concatenated as a blob")
        is_pose = np.isin(tids, pose_ids)
        if int(lengths[is_pose].sum()) != len(blob):
            raise UseRosbags("data sizes disagree")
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
        raise UseRosbags(f"messages of topic ids {sorted(unknown)} not in the topics table",
                         warn=True)
    out.counts = {name_of[i]: c for i, c in counts.items()}
    return out


def read_heads(con: Any, ids: np.ndarray, lengths: np.ndarray, head: int) -> np.ndarray:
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


def camera_frames(con: Any, ids: np.ndarray, ts: np.ndarray, lengths: np.ndarray, ct: str
                   ) -> list[tuple[int, int, int, str]]:
    """``(index, log time, header stamp, format)`` of camera messages (rows ``ids``, in the order
    given; ``index`` is the position in that order), parsed for all of them at once from their
    heads; a message the vectorised parse cannot vouch for is peeked from its whole blob (and
    left out if even that fails: the others keep their index, the locator of their frame)."""
    if not len(ids):
        return []
    ok, stamps, fmts = frame_heads(read_heads(con, ids, lengths, HEAD), lengths, ct)
    if ok.all():
        return list(zip(range(len(ids)), ts.tolist(), stamps.tolist(), fmts, strict=True))
    out = []
    for k, (t, good, st, f) in enumerate(zip(ts.tolist(), ok.tolist(), stamps.tolist(), fmts,
                                             strict=True)):
        if not good:
            raw = con.execute("SELECT data FROM messages WHERE id = ?", (int(ids[k]),))
            peek = cdr_fast.peek_image(raw.fetchone()[0], ct, cdr=True)
            if peek is None:
                continue
            st, f = peek
        out.append((k, t, st, f))
    return out


def db_camera_frames(db: Path, topic: str, ct: str) -> tuple[list[tuple[int, int, int, str]], int]:
    """:func:`camera_frames` of one topic of a database, ``ORDER BY timestamp, id``, and the
    topic's number of rows there."""
    con = connect(db)
    try:
        row = con.execute("SELECT id FROM topics WHERE name = ?", (topic,)).fetchone()
        if row is None:
            return [], 0
        rows = con.execute("SELECT id, timestamp, length(data) FROM messages "
                           "WHERE topic_id = ? ORDER BY timestamp, id", (row[0],)).fetchall()
        a = np.array(rows, dtype=np.int64).reshape(-1, 3)
        return camera_frames(con, a[:, 0], a[:, 1], a[:, 2], ct), len(a)
    finally:
        con.close()
