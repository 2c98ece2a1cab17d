"""The containers camera frames live in, opened once, each able to hand over the raw bytes of
chosen messages of a topic by their index within the topic.

The index (the ``offset`` column of the store's ``frames/`` table) counts a topic's messages
in the order its reader reads them at ingest, which this module reproduces per container:

- **MCAP** (:func:`~anchortools.ingest.mcap_reader.read_mcap`): file order (chunks by their
  start offset, then records within the chunk), all channels of the topic together;
- **ROS 1 bag**: rosbags' index order (log time, the connections of the topic merged in the
  bag's connection order); a bag whose index is cut: file order of its whole chunks;
- **rosbag2 sqlite3**: each database in ``metadata.yaml`` order, rows by ``(timestamp, id)``;
- **rosbag2 mcap**: each file in ``metadata.yaml`` order, rosbags' order within a file (log
  time, then chunk start, then position in the chunk).

Only the requested messages' payloads are copied: indexed MCAP files are located from their
message index records (chunks without a requested message are never read or decompressed),
ROS 1 bags from rosbags' chunk index, sqlite3 rows by id.
"""

from __future__ import annotations

import heapq
import json
import os
import struct
from collections import defaultdict
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from anchortools.ingest.messages import canonical_type

__all__ = [
    "FrameSource",
    "RawFrame",
    "SourceError",
    "TopicMissing",
    "open_source",
]

MCAP_MAGIC = b"\x89MCAP0\r\n"
ROS1_MAGIC = b"#ROSBAG V2.0\n"
SQLITE_MAGIC = b"SQLite format 3\x00"


class SourceError(Exception):
    """The source cannot be opened (missing, not a log, unreadable): every frame of it is lost."""


class TopicMissing(Exception):
    """The source has no messages of the topic."""


@dataclass
class RawFrame:
    """One message's payload and what is needed to decode it.

    ``encoding`` is the message encoding (``cdr``, ``ros1``, ``protobuf``, ``json``);
    ``decode`` turns the payload into a message object for encodings other than ``cdr`` and
    ``ros1`` (whose images are parsed straight from their bytes); it raises
    :class:`~anchortools.ingest.image_messages.UnknownEncoding` where no decoder exists.
    """

    index: int
    payload: bytes | memoryview
    log_time: int
    ctype: str
    encoding: str
    decode: Callable[[bytes], Any] | None = None
    error: str | None = None  # the message was found but its record cannot be read


def _unreadable(index: int, why: str) -> RawFrame:
    return RawFrame(index, b"", -1, "", "", error=why)


@dataclass
class FrameSource:
    """Base of the containers: :meth:`fetch` yields the wanted messages of a topic (in the
    container's read order, not the request order); afterwards ``totals[topic]`` is the
    number of messages the topic has (or had, before damage: ``damage`` says why)."""

    path: Path
    totals: dict[str, int] = field(default_factory=dict)
    damage: dict[str, str] = field(default_factory=dict)

    def fetch(self, topic: str, wanted: Iterable[int]) -> Iterator[RawFrame]:
        raise NotImplementedError

    def close(self) -> None:
        """Release the open files."""


# --------------------------------------------------------------------------- MCAP


class McapSource(FrameSource):
    """An MCAP file. ``time_order``: rosbags' order (a rosbag2 storage file), else file order."""

    def __init__(self, path: Path, time_order: bool = False) -> None:
        from anchortools.ingest.mcap_reader import _Decoders, _summary

        super().__init__(path)
        self.time_order = time_order
        self.fh = open(path, "rb")  # noqa: SIM115  (closed by close())
        self.size = os.fstat(self.fh.fileno()).st_size
        self.summary, _ = _summary(self.fh, self.size)
        self.decoders = _Decoders()
        self._channels: dict[int, Any] | None = None
        self._schemas: dict[int, Any] = {}
        if self.summary is not None and self.summary.channels:
            self._channels = dict(self.summary.channels)
            self._schemas = dict(self.summary.schemas)

    def close(self) -> None:
        self.fh.close()

    def _frame(self, index: int, channel: Any, log_time: int, payload: Any) -> RawFrame:
        sch = self._schemas.get(channel.schema_id) if channel.schema_id else None
        ct = canonical_type(sch.name) if sch is not None else ""
        enc = channel.message_encoding
        dec: Callable[[bytes], Any] | None = None
        if enc == "json":
            dec = json.loads
        elif enc not in ("cdr", "ros1"):
            dec = self._decoder(channel, sch)
        return RawFrame(index, payload, log_time, ct, enc, dec)

    def _decoder(self, channel: Any, schema: Any) -> Callable[[bytes], Any]:
        """The mcap decoder factories' decoder of ``channel``, or one that raises
        UnknownEncoding (no factory reads its encoding / schema)."""
        from anchortools.errors import InputError
        from anchortools.ingest.image_messages import UnknownEncoding

        try:
            return self.decoders.get(self.path, channel, schema)
        except InputError as err:
            why = err.message

            def refuse(_data: bytes) -> Any:
                raise UnknownEncoding(why)

            return refuse

    def fetch(self, topic: str, wanted: Iterable[int]) -> Iterator[RawFrame]:
        from anchortools.ingest.mcap_fast import FastPathError

        want = set(wanted)
        if self._channels is not None and self.summary.chunk_indexes:
            try:
                locations = self._locate(topic)
            except FastPathError:
                locations = None  # an index the file disagrees with: scan it
            if locations is not None:
                yield from self._fetch_indexed(topic, want, *locations)
                return
        yield from self._fetch_scan(topic, want)

    def _locate(self, topic: str) -> tuple[list[int], Any]:
        """The topic's channels and their messages' locations (FastPathError: no index)."""
        from anchortools.ingest.mcap_fast import message_locations

        assert self._channels is not None
        cids = sorted(c for c, ch in self._channels.items() if ch.topic == topic)
        if not cids:
            raise TopicMissing(topic)
        return cids, message_locations(self.fh, self.summary, cids)

    def _fetch_indexed(self, topic: str, want: set[int], cids: list[int], loc: Any
                       ) -> Iterator[RawFrame]:
        from anchortools.ingest.mcap_fast import read_chunk_messages

        assert self._channels is not None
        order = np.arange(len(loc))
        if self.time_order:
            order = np.lexsort((order, loc.chunk_pos, loc.log_time))  # stable
        self.totals[topic] = len(loc)
        picks = sorted((int(order[i]), i) for i in want if 0 <= i < len(loc))
        by_chunk: dict[int, list[tuple[int, int]]] = defaultdict(list)
        for row, index in picks:
            by_chunk[int(loc.chunk_pos[row])].append((int(loc.record[row]), index))
        for k in sorted(by_chunk):
            recs = by_chunk[k]
            try:
                msgs = read_chunk_messages(self.fh, loc.chunk[k], [r for r, _ in recs], cids)
            except Exception as err:  # a damaged chunk (zstd / lz4 errors vary): its frames
                why = f"{type(err).__name__}: {err}"
                for _, index in recs:
                    yield _unreadable(index, f"chunk at byte {loc.chunk[k].chunk_start_offset} "
                                             f"unreadable ({why})")
                continue
            for (_, index), (cid, log_t, payload) in zip(recs, msgs, strict=True):
                yield self._frame(index, self._channels[cid], log_t, payload)

    def _fetch_scan(self, topic: str, want: set[int]) -> Iterator[RawFrame]:
        """File order through every record (an unindexed, unchunked or damaged file)."""
        from mcap.records import Channel, Message, Schema

        from anchortools.ingest.mcap_reader import _Damaged, _stream_records

        channels: dict[int, Any] = {}
        k = 0
        try:
            for rec in _stream_records(self.fh, self.size):
                if isinstance(rec, Schema):
                    self._schemas.setdefault(rec.id, rec)
                elif isinstance(rec, Channel):
                    channels.setdefault(rec.id, rec)
                elif isinstance(rec, Message):
                    ch = channels.get(rec.channel_id)
                    if ch is None or ch.topic != topic:
                        continue
                    if k in want:
                        yield self._frame(k, ch, rec.log_time, rec.data)
                    k += 1
        except _Damaged as err:
            self.damage[topic] = str(err)
        if not any(ch.topic == topic for ch in channels.values()):
            if topic in self.damage:  # cut or damaged before the topic's channel record
                raise SourceError(f"the topic's channel is not in the part of the log that "
                                  f"can be read ({self.damage[topic]})")
            raise TopicMissing(topic)
        self.totals[topic] = k


# --------------------------------------------------------------------------- ROS 1


class Ros1Source(FrameSource):
    """A ROS 1 bag, through rosbags' chunk index; a bag whose index is cut, from its chunks."""

    def __init__(self, path: Path) -> None:
        from rosbags.rosbag1 import Reader

        super().__init__(path)
        self.reader: Any = None
        self.scan: Any = None
        try:
            self.reader = Reader(path)
            self.reader.open()
        except Exception:  # a cut or missing index: what ingest read, the whole chunks
            self.reader = None
            self._open_scan()

    def _open_scan(self) -> None:
        from anchortools.ingest import ros1_scan
        from anchortools.ingest.ros1_scanned import ScannedBag

        try:
            self.scan = ScannedBag(ros1_scan.scan_ros1(self.path))
        except (ros1_scan.BagDamage, OSError) as err:
            raise SourceError(f"not a readable ROS1 bag ({err})") from None

    def close(self) -> None:
        if self.reader is not None:
            self.reader.close()

    def fetch(self, topic: str, wanted: Iterable[int]) -> Iterator[RawFrame]:
        want = set(wanted)
        if self.reader is None:
            yield from self._fetch_scan(topic, want)
            return
        conns = [c for c in self.reader.connections if c.topic == topic]
        if not conns:
            raise TopicMissing(topic)
        entries = list(heapq.merge(*(self.reader.indexes[c.id] for c in conns)))
        self.totals[topic] = len(entries)
        types = {c.id: canonical_type(c.msgtype) for c in conns}
        picks = sorted((entries[i].chunk_pos, entries[i].offset, i) for i in want
                        if 0 <= i < len(entries))
        chunk_pos, data, bad = None, b"", ""
        for pos, off, index in picks:
            if pos != chunk_pos:
                chunk_pos, bad = pos, ""
                try:
                    data = self._chunk(pos)
                except Exception as err:  # a damaged chunk (decompressor errors vary)
                    bad = f"chunk at byte {pos} unreadable ({type(err).__name__}: {err})"
            if bad:
                yield _unreadable(index, bad)
                continue
            try:
                conn, payload = _ros1_record(data, off)
            except ValueError as err:
                yield _unreadable(index, str(err))
                continue
            yield RawFrame(index, payload, entries[index].time, types.get(conn, ""), "ros1")

    def _chunk(self, pos: int) -> bytes:
        from rosbags.rosbag1.reader import read_bytes

        head = self.reader.chunks[pos]
        self.reader.bio.seek(head.datapos)
        return bytes(head.decompressor(read_bytes(self.reader.bio, head.datasize)))

    def _fetch_scan(self, topic: str, want: set[int]) -> Iterator[RawFrame]:
        """File order of the whole chunks, as ingest read the bag (:class:`ScannedBag`)."""
        conns = [c for c in self.scan.connections if c.topic == topic]
        if not conns:
            raise TopicMissing(topic)
        k = 0
        for c, t, raw in self.scan.messages(conns):
            if k in want:
                yield RawFrame(k, raw, t, canonical_type(c.msgtype), "ros1")
            k += 1
        self.totals[topic] = k
        sc = self.scan.scan
        if sc.damage_at is not None or sc.truncated:
            self.damage[topic] = f"the bag is cut at byte {sc.end_whole}"


def _ros1_record(chunk: bytes, offset: int) -> tuple[int, memoryview]:
    """``(connection id, payload)`` of the message data record at ``offset`` of a ROS 1 chunk
    (connection records before it skipped, as rosbags does).

    Raises:
        ValueError: no message data record there.
    """
    mv = memoryview(chunk)
    pos = offset
    try:
        while True:
            (hlen,) = struct.unpack_from("<I", mv, pos)
            fields = _ros1_header(mv[pos + 4 : pos + 4 + hlen])
            pos += 4 + hlen
            (dlen,) = struct.unpack_from("<I", mv, pos)
            pos += 4
            op = fields.get("op")
            if op == b"\x07":  # a connection record: skip it
                pos += dlen
                continue
            if op != b"\x02" or "conn" not in fields or pos + dlen > len(mv):
                raise ValueError("the index does not point at a message record")
            return struct.unpack("<I", fields["conn"])[0], mv[pos : pos + dlen]
    except struct.error:
        raise ValueError("the index points past the chunk") from None


def _ros1_header(mv: memoryview) -> dict[str, bytes]:
    """The ``name=value`` fields of a ROS 1 record header."""
    out = {}
    p = 0
    while p + 4 <= len(mv):
        (n,) = struct.unpack_from("<I", mv, p)
        k, _, v = bytes(mv[p + 4 : p + 4 + n]).partition(b"=")
        p += 4 + n
        out[k.decode("ascii", "replace")] = v
    return out


# --------------------------------------------------------------------------- rosbag2


class Rosbag2Source(FrameSource):
    """A rosbag2 folder (``metadata.yaml``) or a lone ``.db3``: sqlite3 rows by id, mcap files
    through :class:`McapSource` in rosbags' order, compressed bags through rosbags."""

    def __init__(self, path: Path) -> None:
        super().__init__(path)
        self.storage, self.files, self.compression = _rosbag2_layout(path)
        self.parts: list[FrameSource] = []
        if self.storage == "mcap" and not self.compression:
            self.parts = [McapSource(f, time_order=True) for f in self.files]

    def close(self) -> None:
        for p in self.parts:
            p.close()

    def fetch(self, topic: str, wanted: Iterable[int]) -> Iterator[RawFrame]:
        want = set(wanted)
        if self.compression:
            yield from self._fetch_rosbags(topic, want)
        elif self.parts:
            yield from self._fetch_parts(topic, want)
        else:
            yield from self._fetch_sqlite(topic, want)

    def _fetch_parts(self, topic: str, want: set[int]) -> Iterator[RawFrame]:
        base, found = 0, False
        for part in self.parts:
            mine = {i - base for i in want}
            try:
                for f in part.fetch(topic, mine):
                    f.index += base
                    yield f
                found = True
            except TopicMissing:
                continue
            base += part.totals.get(topic, 0)
            if topic in part.damage:
                self.damage[topic] = part.damage[topic]
        if not found:
            raise TopicMissing(topic)
        self.totals[topic] = base

    def _fetch_sqlite(self, topic: str, want: set[int]) -> Iterator[RawFrame]:
        from anchortools.ingest.rosbag2_sqlite import connect

        base, found = 0, False
        for db in self.files:
            con = connect(db)
            try:
                row = con.execute("SELECT id, type FROM topics WHERE name = ?", (topic,)).fetchone()
                if row is None:
                    continue
                found = True
                ct = canonical_type(row[1])
                ids = [r[0] for r in con.execute(
                    "SELECT id FROM messages WHERE topic_id = ? ORDER BY timestamp, id", (row[0],))]
                for i in sorted(w for w in want if base <= w < base + len(ids)):
                    t, data = con.execute("SELECT timestamp, data FROM messages WHERE id = ?",
                                          (ids[i - base],)).fetchone()
                    yield RawFrame(i, data, int(t), ct, "cdr")
                base += len(ids)
            finally:
                con.close()
        if not found:
            raise TopicMissing(topic)
        self.totals[topic] = base

    def _fetch_rosbags(self, topic: str, want: set[int]) -> Iterator[RawFrame]:
        """A compressed bag: rosbags' reader decompresses (every message of the topic passes)."""
        from rosbags.rosbag2 import Reader

        with Reader(self.path) as reader:
            conns = [c for c in reader.connections if c.topic == topic]
            if not conns:
                raise TopicMissing(topic)
            k = 0
            for conn, t, raw in reader.messages(connections=conns):
                if k in want:
                    yield RawFrame(k, raw, t, canonical_type(conn.msgtype), "cdr")
                k += 1
        self.totals[topic] = k


def _rosbag2_layout(path: Path) -> tuple[str, list[Path], str]:
    """``(storage, files, compression mode)`` of a rosbag2 folder or lone ``.db3``."""
    if path.is_file():
        return "sqlite3", [path], ""
    try:
        import ruamel.yaml as ry

        meta = ry.YAML(typ="safe").load((path / "metadata.yaml").read_text())
        info = meta["rosbag2_bagfile_information"]
        files = [path / Path(p).name for p in info["relative_file_paths"]]
        mode = str(info.get("compression_mode") or "").lower()
        storage = str(info.get("storage_identifier") or "sqlite3")
    except Exception as err:  # an odd metadata.yaml: nothing to read the folder by
        raise SourceError(f"unreadable metadata.yaml ({type(err).__name__}: {err})") from None
    return storage, files, "" if mode in ("", "none") else mode


# --------------------------------------------------------------------------- opening


def open_source(path: str | Path) -> FrameSource:
    """The container at ``path`` (a log's absolute path as ingest recorded it).

    Raises:
        SourceError: the path is missing, or is no MCAP, ROS 1 bag or rosbag2 log.
    """
    p = Path(path)
    if not p.exists():
        raise SourceError("the file is missing")
    if p.is_dir():
        if (p / "metadata.yaml").is_file():
            return Rosbag2Source(p)
        raise SourceError("a folder that is not a rosbag2 bag (no metadata.yaml)")
    try:
        with open(p, "rb") as fh:
            head = fh.read(16)
    except OSError as err:
        raise SourceError(f"cannot open ({err.strerror or err})") from None
    if head.startswith(MCAP_MAGIC):
        return McapSource(p)
    if head.startswith(ROS1_MAGIC):
        return Ros1Source(p)
    if head.startswith(SQLITE_MAGIC):
        return Rosbag2Source(p)
    raise SourceError("not an MCAP, ROS 1 bag or rosbag2 log")
