"""ROS 1 bags and ROS 2 bags (sqlite3 or mcap storage) through ``rosbags``.

``read_ros1(path, options)`` reads a ``.bag`` file; ``read_ros2(path, options)`` a rosbag2
folder (``metadata.yaml``), a lone ``.db3`` or a lone rosbag2 ``.mcap``. Both yield one
:class:`~anchortools.ingest.base.RawLog`. Message types the bag defines itself are registered
from its connections' definitions (``rosbags.highlevel.AnyReader``).

Messages are streamed, never loaded whole. The pose topic takes a fast path: raw bytes in
batches (for uncompressed sqlite3 storage straight from the ``messages`` table) decoded with
the vectorised :mod:`anchortools.ingest.cdr_fast`; a batch that fails its layout check is
decoded message by message with rosbags instead. Only the topics the
:class:`~anchortools.ingest.messages.LogAssembler` wants are read; camera frames are read as
references (header stamp and format), never decoded.
"""

from __future__ import annotations

import sqlite3
import tempfile
from collections.abc import Iterator
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import numpy as np

from anchortools.errors import InputError
from anchortools.ingest import cdr_fast
from anchortools.ingest.base import IngestOptions, RawLog
from anchortools.ingest.messages import LogAssembler, canonical_type
from anchortools.store import safe_id

__all__ = ["read_ros1", "read_ros2"]

BATCH = 65536
ROS1_MAGIC = b"#ROSBAG V2.0\n"
_IMAGE_TYPES = ("sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/Image")


def _open_reader(path: Path, stack: ExitStack, what: str) -> Any:
    """An open AnyReader; rosbags' own errors become one-line InputErrors."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    try:
        reader = AnyReader([path], default_typestore=get_typestore(Stores.LATEST))
        stack.enter_context(reader)
    except InputError:
        raise
    except Exception as err:  # rosbags raises its own, struct, yaml, sqlite, lz4 ... errors
        msg = " ".join(str(err).split()) or type(err).__name__
        hint = ""
        if "not indexed" in msg:
            hint = " (reindex it with `rosbag reindex`)"
        elif "damaged" in msg or "could not be read" in msg.lower():
            hint = " (truncated or damaged; the index at the end of the file is unreadable)"
        raise InputError(path, f"not a readable {what}: {msg}{hint}") from None
    return reader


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


def _sqlite_batches(db: Path, topic: str) -> Iterator[tuple[np.ndarray, list[bytes]]]:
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


def _read(path: Path, options: IngestOptions, fmt: str) -> RawLog:
    with ExitStack() as stack:
        src = path
        if fmt == "ros1" and path.suffix != ".bag":  # AnyReader tells ROS1 by the suffix
            tmp = Path(stack.enter_context(tempfile.TemporaryDirectory()))
            src = tmp / (safe_id(path.stem) + ".bag")
            src.symlink_to(path.resolve())
        what = "ROS1 bag" if fmt == "ros1" else "ROS2 bag"
        reader = _open_reader(src, stack, what)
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
        warnings: list[str] = []
        try:
            # 1. the pose topic(s) with a fast layout: raw batches, vectorised decode
            fast_topics = [t for t in asm.decode_topics if asm.fast_type(t)]
            dbs = _sqlite_files(path, reader) if reader.is2 else None
            for topic in fast_topics:
                ct = asm.fast_type(topic)
                assert ct is not None
                msgtype = conns[topic][0].msgtype
                if dbs is not None:
                    batches: Any = (b for db in dbs for b in _sqlite_batches(db, topic))
                else:
                    batches = _reader_batches(reader, conns[topic])
                for log_t, data in batches:
                    dec = cdr_fast.decode_pose_cdr if reader.is2 else cdr_fast.decode_pose_ros1
                    cols = dec(data, ct)
                    if cols is not None:
                        asm.add_decoded(topic, cols, log_t)
                        stats["vectorised"] += len(data)
                        continue
                    for t, raw in zip(log_t.tolist(), data, strict=True):
                        asm.add(topic, reader.deserialize(raw, msgtype), t)
                    stats["deserialized"] += len(data)
            # 2. everything else the assembler wants, in one pass in log-time order
            rest = [c for t in asm.decode_topics if t not in fast_topics for c in conns[t]]
            if rest:
                for conn, t, raw in reader.messages(connections=rest):
                    ct = canonical_type(conn.msgtype)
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
        raw_log = asm.finish(log_id, path, fmt)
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
