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

This module reads; the jobs it draws on have their own: :mod:`~anchortools.ingest.ros1_scanned`
(a ROS1 bag with a cut index), :mod:`~anchortools.ingest.rosbag2_sqlite` (the sqlite3 tables,
through apsw, the one SQLite driver) and :mod:`~anchortools.ingest.frame_heads` (camera
headers from the first bytes of many messages).
"""

from __future__ import annotations

import tempfile
from collections.abc import Iterator
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import numpy as np

from anchortools.errors import InputError, one_line
from anchortools.ingest import cdr_fast
from anchortools.ingest.base import IngestOptions, RawLog
from anchortools.ingest.frame_heads import HEAD as _HEAD  # noqa: F401  (its name here before)
from anchortools.ingest.frame_heads import frame_heads
from anchortools.ingest.messages import IMAGE_TYPES, LogAssembler, canonical_type
from anchortools.ingest.ros1_scanned import ScannedBag, scan_fallback
from anchortools.ingest.rosbag2_sqlite import (
    LazyRosbag2,
    Meta,
    NotInOrder,
    Pass,
    Payloads,
    UseRosbags,
    camera_frames,
    connect,
    db_camera_frames,
    folder_meta,
    sqlite_agg_batches,
    sqlite_batches,
    sqlite_files,
    sqlite_pass,
)
from anchortools.store import safe_id

__all__ = ["frame_heads", "read_ros1", "read_ros2"]

BATCH = 16384  # message ids per aggregated query (larger ones run slower)
ROS1_MAGIC = b"#ROSBAG V2.0\n"


def _open_reader(src: Path, path: Path, stack: ExitStack, what: str, warnings: list[str]) -> Any:
    """An open AnyReader on ``src``, or for a ROS1 bag with a cut index a :class:`ScannedBag`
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
                return scan_fallback(path, msg, warnings, unindexed=True)
            hint = " (reindex it with `rosbag reindex`)"
        elif "damaged" in msg or "could not be read" in msg.lower():
            if what == "ROS1 bag":
                return scan_fallback(path, msg, warnings)
            hint = " (truncated or damaged; the index at the end of the file is unreadable)"
        raise InputError(path, f"not a readable {what}: {msg}{hint}") from None
    return reader


def _split(data: list[bytes] | Payloads) -> list[bytes]:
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
    anything to the assembler, so a :class:`NotInOrder` from its batches leaves no trace.)"""
    dec = cdr_fast.decode_pose_cdr if reader.is2 else cdr_fast.decode_pose_ros1
    for log_t, data in batches:
        cols = dec(data, ct)
        if cols is not None:
            yield "cols", cols, log_t
        else:
            yield "msgs", [reader.deserialize(r, msgtype) for r in _split(data)], log_t


def _read(path: Path, options: IngestOptions, fmt: str, meta: Meta | None = None,
          warnings: list[str] | None = None) -> RawLog:
    """Read one bag. ``meta``: a rosbag2 sqlite3 folder's metadata (see :func:`folder_meta`):
    topics and counts from it, rosbags opened only on need; raises :class:`UseRosbags` when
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
            reader = LazyRosbag2(meta, lambda: _open_reader(src, path, stack, what, warnings))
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
                dbs = sqlite_files(path, reader) if reader.is2 else None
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
        except (InputError, UseRosbags):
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
        if isinstance(reader, ScannedBag):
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
                    (b for db in dbs for b in sqlite_agg_batches(db, topic, BATCH))))
                stats["sqlite_path"] = "aggregated"
            except NotInOrder as why:
                todo = _decode_fast(reader, ct, msgtype_of(topic),
                                    (b for db in dbs for b in sqlite_batches(db, topic, BATCH)))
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
            base = 0  # the topic's messages in the earlier databases
            for db in dbs:
                frames, n = db_camera_frames(db, topic, ct)
                for k, t, stamp, fmt in frames:
                    asm.add_frame(topic, t, stamp, fmt, offset=base + k)
                stats["frames_peeked"] += len(frames)
                base += n
            done.add(topic)
    return done


def _read_sqlite_folder(path: Path, meta: Meta, reader: LazyRosbag2, asm: LogAssembler,
                        fast_topics: list[str], camera_topics: list[str],
                        stats: dict[str, Any], msgtype_of: Any) -> set[str]:
    """Steps 1 and 2 for a rosbag2 sqlite3 folder read from its metadata: one pass over each
    database (pose data, camera rows, every topic's count), the metadata counts checked, the
    camera heads read blob by blob. Raises :class:`UseRosbags` where the database and the
    metadata disagree or the tables are odd."""
    import apsw

    def decode(topic: str, log_t: np.ndarray, payloads: Payloads) -> list[Any]:
        ct = asm.fast_type(topic)
        assert ct is not None
        return list(_decode_fast(reader, ct, msgtype_of(topic), [(log_t, payloads)]))

    passes: list[Pass] = []
    frames: dict[tuple[int, str], tuple[list[tuple[int, int, int, str]], int]] = {}
    try:
        for k, db in enumerate(meta.dbs):
            con = connect(db)
            try:
                rows = con.execute("SELECT id, name, type FROM topics").fetchall()
                ids_of: dict[str, int] = {}
                for tid, name, typ in rows:
                    if meta.topics.get(name) != typ or name in ids_of:
                        raise UseRosbags(f"{db.name}: topic {name} [{typ}] is not in "
                                          "metadata.yaml as such", warn=True)
                    ids_of[name] = int(tid)
                p = sqlite_pass(con, ids_of, fast_topics, camera_topics, decode, BATCH)
                passes.append(p)
                for topic in camera_topics:
                    cam = p.cameras[topic]
                    if cam.ids:  # timestamp order, ties in id order
                        ids, ts, lengths = (np.concatenate(a)
                                            for a in (cam.ids, cam.ts, cam.lengths))
                        o = np.argsort(ts, kind="stable")
                        frames[k, topic] = (camera_frames(con, ids[o], ts[o], lengths[o],
                                                          canonical_type(asm.topics[topic])),
                                            len(ids))
                    else:
                        frames[k, topic] = ([], 0)
            finally:
                con.close()
    except apsw.Error as err:  # no id column, odd schema ...: rosbags decides
        raise UseRosbags(f"sqlite: {err}") from None
    found: dict[str, int] = {}
    for p in passes:
        for t, c in p.counts.items():
            found[t] = found.get(t, 0) + c
    bad = [f"{t}: {meta.counts[t]} listed, {found.get(t, 0)} stored"
           for t in meta.topics if found.get(t, 0) != meta.counts[t]]
    total = sum(p.total for p in passes)
    if bad or total != meta.message_count:
        raise UseRosbags("metadata.yaml disagrees with the database ("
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
                                (b for db in meta.dbs for b in sqlite_batches(db, topic, BATCH)))
            stats["sqlite_path"] = f"rows ({why})"
        _feed(asm, topic, todo, stats)
    # 2. the camera topics: each blob's head, parsed for all messages at once
    for topic in camera_topics:
        base = 0  # the topic's messages in the earlier databases
        for k in range(len(meta.dbs)):
            peeked, n = frames[k, topic]
            for index, log_t, stamp, fmt in peeked:
                asm.add_frame(topic, log_t, stamp, fmt, offset=base + index)
            stats["frames_peeked"] += len(peeked)
            base += n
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
    meta = folder_meta(path)
    if meta is not None:
        try:
            yield _read(path, options, "ros2", meta)
            return
        except UseRosbags as why:  # the database disagrees with metadata.yaml: rosbags' way
            warns = [f"{why.why}; read through rosbags"] if why.warn else []
    else:
        warns = []
    yield _read(path, options, "ros2", warnings=warns)
