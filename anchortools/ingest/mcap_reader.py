"""MCAP logs: ROS 2 (CDR), ROS 1, protobuf (Foxglove schemas) and JSON channels.

``read_mcap(path, options)`` yields one :class:`~anchortools.ingest.base.RawLog` per file.
Message semantics (which topic is the ego pose, TF chains, GNSS to ENU, the clock) belong to
:class:`~anchortools.ingest.messages.LogAssembler`; this module is the container side.

Three ways through a file, chosen from what the file offers:

1. **fast** (indexed file, summary + chunk and message indexes): the topics are decided from the
   summary (channels, schemas, message counts) before anything is read. Pose topics with a
   fixed CDR / ROS 1 layout and camera topics are fetched by :mod:`anchortools.ingest.mcap_fast`
   straight out of the chunks that hold them and decoded vectorised
   (:func:`~anchortools.ingest.cdr_fast.decode_pose_cdr`); camera frames are only peeked at
   (stamp and format), never decoded. The other wanted topics (TF, agents, protobuf / JSON
   poses) go through the mcap library's indexed reader and its decoder factories.
   ``workers=N``: the chunks the fast path reads are cut into N contiguous ranges of about
   equal bytes, the first read and decoded here, each other one by a forked process (no
   imports to pay), into columns and frame references, merged in chunk order. Anything that
   could make the result differ from one process (a range that fails, a pose topic over
   several channels or with changing frame ids, counts that disagree with the statistics)
   reads the file again in one process, so the log, its warnings and the path taken are
   those of ``workers=1``.
2. **library** (indexed, but the fast path refused: a layout check failed, an index disagrees
   with the data ...): every wanted topic through the mcap library's indexed reader.
3. **stream** (no usable summary: an unindexed or truncated file): the records are streamed
   twice with the mcap library's ``StreamReader``, once to learn the channels and counts (and
   where the damage is, if any), once to decode. A truncated or damaged file yields what
   precedes the damage, with a warning; nothing readable before it is an ``InputError``.

Memory stays bounded by one chunk plus the output columns, whatever the file size.
"""

from __future__ import annotations

import importlib
import itertools
import json
import multiprocessing as mp
import sys
import warnings
from collections import Counter, defaultdict
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from anchortools.errors import InputError, one_line
from anchortools.ingest import cdr_fast
from anchortools.ingest.base import IngestOptions, RawLog
from anchortools.ingest.mcap_fast import FastPathError, iter_channel_batches, plan_chunks
from anchortools.ingest.messages import IMAGE_TYPES, LogAssembler, canonical_type
from anchortools.store import safe_id

__all__ = ["read_mcap"]

MAGIC = b"\x89MCAP0\r\n"
_FOOTER_LEN = 1 + 8 + 8 + 8 + 4  # opcode, length, summary_start, summary_offset_start, crc
#: Bytes of an image message enough for its header and format (both strings <= 4096 bytes).
_IMAGE_PREFIX = 4 + 12 + 4096 + 3 + 8 + 4 + 4096 + 8
_RECORD_LIMIT = 1 << 32


class _Damaged(Exception):
    """The record stream ended before the footer, or a record could not be read."""


# --------------------------------------------------------------------------- file checks


def _check_file(path: Path) -> int:
    if not path.exists():
        raise InputError(path, "no such file")
    if not path.is_file():
        raise InputError(path, "not a file (an MCAP log is one file)")
    size = path.stat().st_size
    if size == 0:
        raise InputError(path, "not an MCAP file: file is empty (0 bytes)")
    with open(path, "rb") as fh:
        head = fh.read(len(MAGIC))
        if head != MAGIC:
            fh.seek(0)
            text = fh.read(200)
            if text.startswith(b"version https://git-lfs.github.com/spec/"):
                raise InputError(path, "is a Git LFS pointer, not MCAP data (fetch it with "
                                       "`git lfs pull`)")
            raise InputError(path, f"not an MCAP file: no MCAP magic at the start ({size} bytes)")
    return size


class _ExactIO:
    """A file view whose ``read(n)`` returns exactly ``n`` bytes or raises ``_Damaged``.

    It never reads past the end: a record length larger than what is left of the file is
    damage, found without allocating it.
    """

    def __init__(self, fh: BinaryIO, size: int) -> None:
        self._fh = fh
        self._size = size

    def tell(self) -> int:
        return self._fh.tell()

    def read(self, n: int = -1) -> bytes:
        pos = self._fh.tell()
        if n is None or n < 0:
            n = self._size - pos
        if pos + n > self._size:
            raise _Damaged(f"record runs past the end of the file at byte {pos}")
        data = self._fh.read(n)
        if len(data) != n:
            raise _Damaged(f"short read at byte {pos}")
        return data


def _summary(fh: BinaryIO, size: int) -> tuple[Any, str]:
    """The file's Summary, or ``(None, why)`` when there is none or it cannot be read."""
    from mcap.reader import SeekingReader

    if size < 2 * len(MAGIC) + _FOOTER_LEN:
        return None, "file too short for a footer"
    fh.seek(size - len(MAGIC))
    if fh.read(len(MAGIC)) != MAGIC:
        return None, "no MCAP magic at the end (truncated?)"
    fh.seek(size - len(MAGIC) - _FOOTER_LEN)
    foot = fh.read(_FOOTER_LEN)
    if foot[0] != 0x02:
        return None, "no footer record at the end"
    summary_start = int.from_bytes(foot[9:17], "little")
    if summary_start == 0:
        return None, "no summary section"
    if summary_start >= size:
        return None, "footer points past the end of the file"
    try:
        fh.seek(0)
        summary = SeekingReader(fh, record_size_limit=_RECORD_LIMIT).get_summary()
    except Exception as err:  # any damage in the summary section
        return None, f"summary unreadable ({one_line(err, limit=None)})"
    if summary is None:
        return None, "no summary section"
    return summary, ""


# --------------------------------------------------------------------------- decoders


class _Decoders:
    """Per-channel message decoders from the mcap decoder factories (JSON by ``json.loads``)."""

    #: The factories, tried in this order; each imported on first need (a ROS 2 log never
    #: imports the ROS 1 and protobuf decoders, ~30 ms).
    _FACTORIES = ("mcap_ros2.decoder", "mcap_ros1.decoder", "mcap_protobuf.decoder")

    def __init__(self) -> None:
        self._factories: dict[str, Any] = {}
        self._cache: dict[int, Callable[[bytes], Any]] = {}

    def _factory(self, module: str) -> Any:
        if module not in self._factories:
            self._factories[module] = importlib.import_module(module).DecoderFactory()
        return self._factories[module]

    def get(self, path: Path, channel: Any, schema: Any) -> Callable[[bytes], Any]:
        """The decoder of ``channel``; InputError naming the topic and encoding if none."""
        dec = self._cache.get(channel.id)
        if dec is not None:
            return dec
        enc = channel.message_encoding
        if enc == "json":
            dec = json.loads
        else:
            err: BaseException | None = None
            for module in self._FACTORIES:
                try:
                    dec = self._factory(module).decoder_for(enc, schema)
                except Exception as e:  # a schema the factory cannot parse
                    err = e
                    dec = None
                if dec is not None:
                    break
            if dec is None:
                sname = schema.name if schema is not None else "none"
                senc = schema.encoding if schema is not None else "none"
                why = f": {one_line(err, limit=None)}" if err is not None else ""
                raise InputError(
                    path,
                    f"topic {channel.topic}: cannot decode message encoding {enc!r} "
                    f"(schema {sname!r}, schema encoding {senc!r}){why}",
                )
        self._cache[channel.id] = dec
        return dec


def _decode(path: Path, dec: Callable[[bytes], Any], channel: Any, data: bytes) -> Any:
    try:
        return dec(data)
    except Exception as err:
        raise InputError(
            path,
            f"topic {channel.topic}: message ({channel.message_encoding}) does not decode with "
            f"its schema: {one_line(err, limit=None)}",
        ) from None


def _is_raw_image(ct: str, enc: str) -> bool:
    return ct in IMAGE_TYPES and enc in ("cdr", "ros1")


# --------------------------------------------------------------------------- the log


class _Log:
    """Channels, schemas and counts of one file, and the assembler built from them."""

    def __init__(self, path: Path, channels: dict[int, Any], schemas: dict[int, Any],
                 counts: dict[int, int] | None, options: IngestOptions) -> None:
        self.path = path
        self.channels = channels
        self.schemas = schemas
        self.topic_type: dict[str, str] = {}
        self.topic_channels: dict[str, list[int]] = defaultdict(list)
        for cid, ch in sorted(channels.items()):
            sch = schemas.get(ch.schema_id) if ch.schema_id else None
            self.topic_type.setdefault(ch.topic, sch.name if sch is not None else "")
            self.topic_channels[ch.topic].append(cid)
        self.counts: dict[str, int] | None = None
        if counts is not None:
            c: Counter[str] = Counter()
            for cid, n in counts.items():
                if cid in channels:
                    c[channels[cid].topic] += int(n)
            self.counts = {t: c.get(t, 0) for t in self.topic_type}
        self.asm = LogAssembler(path, self.topic_type, options, self.counts)
        self.decoders = _Decoders()
        self.stats = {"vectorised": 0, "deserialized": 0, "frames_peeked": 0}

    def schema(self, channel: Any) -> Any:
        return self.schemas.get(channel.schema_id) if channel.schema_id else None

    def check_decodable(self) -> None:
        """Every wanted topic must have a decoder (camera frames in CDR / ROS 1 are peeked)."""
        for topic in self.asm.decode_topics:
            for cid in self.topic_channels.get(topic, []):
                ch = self.channels[cid]
                if _is_raw_image(canonical_type(self.topic_type[topic]), ch.message_encoding):
                    continue
                self.decoders.get(self.path, ch, self.schema(ch))

    def add_message(self, channel: Any, message: Any) -> None:
        """Decode (or peek at) one message of a wanted topic and give it to the assembler."""
        topic = channel.topic
        ct = canonical_type(self.topic_type.get(topic, ""))
        if _is_raw_image(ct, channel.message_encoding):
            peek = cdr_fast.peek_image(message.data, ct, cdr=channel.message_encoding == "cdr")
            if peek is not None:
                self.asm.add_frame(topic, message.log_time, peek[0], peek[1])
                self.stats["frames_peeked"] += 1
                return
        dec = self.decoders.get(self.path, channel, self.schema(channel))
        msg = _decode(self.path, dec, channel, message.data)
        self.asm.add(topic, msg, message.log_time, message.publish_time)
        self.stats["deserialized"] += 1


def _topics_info(log: _Log) -> dict[str, dict[str, Any]]:
    out = {}
    for topic, cids in sorted(log.topic_channels.items()):
        ch = log.channels[cids[0]]
        sch = log.schema(ch)
        out[topic] = {
            "type": canonical_type(log.topic_type[topic]) if log.topic_type[topic] else "",
            "encoding": ch.message_encoding,
            "schema_encoding": sch.encoding if sch is not None else "",
            "count": log.counts.get(topic, -1) if log.counts is not None else -1,
        }
    return out


# --------------------------------------------------------------------------- fast path


def _fast_plan(log: _Log) -> tuple[dict[int, str], dict[int, str]]:
    """``{channel: canonical type}`` of the pose channels and of the camera channels to fetch."""
    pose: dict[int, str] = {}
    frames: dict[int, str] = {}
    for topic in log.asm.decode_topics:
        ct = log.asm.fast_type(topic)
        for cid in log.topic_channels.get(topic, []):
            enc = log.channels[cid].message_encoding
            if ct is not None and enc in ("cdr", "ros1"):
                pose[cid] = ct
            elif log.asm.role(topic) == "frames" and _is_raw_image(
                canonical_type(log.topic_type[topic]), enc
            ):
                frames[cid] = canonical_type(log.topic_type[topic])
    return pose, frames


#: ``--workers N`` on one file: the fast path splits the chunks it reads into N contiguous
#: ranges, one forked process each, when they hold at least this many bytes ...
PARALLEL_MIN_BYTES = 64 << 20
#: ... and at least this many chunks a process.
PARALLEL_MIN_CHUNKS = 4


#: ``{channel: (canonical type, message encoding, topic)}`` of the channels the fast path reads.
_Fast = dict[int, tuple[str, str, str]]


@dataclass
class _Staged:
    """What the fast path read from a run of chunks, before it is given to the assembler."""

    pose: list[tuple[int, dict[str, Any], np.ndarray]] = field(default_factory=list)
    """``(channel, columns, log times)`` per decoded batch, in read order."""
    frames: list[tuple[int, int, int, int, int, str]] = field(default_factory=list)
    """``(chunk offset, record offset, channel, log time, header stamp, format)`` per frame."""
    seen: Counter[int] = field(default_factory=Counter)
    """Messages read per channel."""
    strings: dict[int, set[tuple[str, str]]] = field(default_factory=dict)
    """Per pose channel, the ``(frame_id, child_frame_id)`` of its batches."""
    uniform: bool = True
    """Every batch had one frame id (and one CDR byte order) for all its messages."""


def _stage(fh: BinaryIO, summary: Any, pose: _Fast, frames: _Fast, *,
           chunks: list[Any] | None = None, expected: dict[int, int] | None = None) -> _Staged:
    """Fetch and decode the fast channels of ``chunks`` (default: every chunk that holds
    them).

    Raises:
        FastPathError: anything disagrees (the caller reads these topics the library way).
    """
    staged = _Staged()
    channels = sorted(pose) + sorted(frames)
    prefix = dict.fromkeys(frames, _IMAGE_PREFIX)
    for batch in iter_channel_batches(fh, summary, channels, prefix=prefix,
                                      expected_counts=expected, chunks=chunks):
        cid = batch.channel_id
        staged.seen[cid] += len(batch)
        if cid in pose:
            ct, enc, topic = pose[cid]
            dec = cdr_fast.decode_pose_cdr if enc == "cdr" else cdr_fast.decode_pose_ros1
            cols = dec(batch.payloads(), ct, full_lengths=batch.full_lengths)
            if cols is None:
                raise FastPathError(f"{topic}: a batch failed the {ct} layout check")
            staged.uniform &= bool(cols.get("uniform", False))
            staged.strings.setdefault(cid, set()).add(
                (cols.get("frame_id", ""), cols.get("child_frame_id", "")))
            staged.pose.append((cid, cols, batch.log_time))
        else:
            ct, enc, topic = frames[cid]
            view = memoryview(batch.buf)
            where = zip(batch.chunk_offset.tolist(), batch.record_offset.tolist(), strict=True)
            for (chunk, rec), off, n, t in zip(where, batch.offsets.tolist(),
                                               batch.lengths.tolist(), batch.log_time.tolist(),
                                               strict=True):
                peek = cdr_fast.peek_image(view[off : off + n], ct, cdr=enc == "cdr")
                if peek is None:
                    raise FastPathError(f"{topic}: an image header did not parse")
                staged.frames.append((chunk, rec, cid, t, peek[0], peek[1]))
    return staged


def _stage_range(path: str, chunks: list[Any], pose: _Fast, frames: _Fast) -> _Staged:
    """:func:`_stage` of one range of chunks, in a worker process (opens the file itself)."""
    with open(path, "rb") as fh:
        return _stage(fh, None, pose, frames, chunks=chunks)


def _ranges(chunks: list[Any], workers: int) -> list[list[Any]]:
    """``chunks`` (file order) cut into at most ``workers`` contiguous runs of about equal
    bytes; one run where the file is small (:data:`PARALLEL_MIN_BYTES`,
    :data:`PARALLEL_MIN_CHUNKS`)."""
    sizes = np.array([c.chunk_length + c.message_index_length for c in chunks], np.int64)
    total = int(sizes.sum())
    n = min(workers, len(chunks) // PARALLEL_MIN_CHUNKS)
    if n < 2 or total < PARALLEL_MIN_BYTES:
        return [chunks]
    ends = np.cumsum(sizes)
    cuts = np.searchsorted(ends, total * np.arange(1, n) / n, side="left") + 1
    bounds = [0, *sorted(set(int(c) for c in cuts)), len(chunks)]
    return [chunks[a:b] for a, b in itertools.pairwise(bounds) if b > a]


def _can_fork() -> bool:
    return sys.platform.startswith("linux") and "fork" in mp.get_all_start_methods()


def _stage_parallel(path: Path, ranges: list[list[Any]], pose: _Fast,
                    frames: _Fast) -> _Staged | None:
    """:func:`_stage` of each range (the first in this process, each other one in a forked
    process), merged in chunk order; ``None``
    where any range failed or the merge could differ from one sequential read (the caller
    then reads sequentially, which gives exactly the sequential result, errors included)."""
    from anchortools.workers import process_pool

    # The workers are forked: no imports to pay, but they must not import a module another
    # thread of this process may be importing (its lock would never be released there), so
    # every module they use is imported here first.
    compressions = {c.compression for r in ranges for c in r}
    if "zstd" in compressions:
        import zstandard  # noqa: F401
    if "lz4" in compressions:
        import lz4.frame  # noqa: F401
    parts: list[_Staged] = []
    try:
        with warnings.catch_warnings():
            # Python >= 3.12 warns that fork() in a threaded process may deadlock the child;
            # the children run only the code above, whose modules are all imported
            warnings.simplefilter("ignore", DeprecationWarning)
            pool = process_pool(len(ranges) - 1, "fork")
            futs = [pool.submit(_stage_range, str(path), r, pose, frames) for r in ranges[1:]]
        try:  # the first range is read here, while the workers read theirs
            parts = [_stage_range(str(path), ranges[0], pose, frames)]
            parts += [f.result() for f in futs]
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
    except Exception:  # a range failed (damage, a layout check, a dead worker): read again
        return None
    out = _Staged()
    for part in parts:
        out.pose += part.pose
        out.frames += part.frames
        out.seen.update(part.seen)
        out.uniform &= part.uniform
        for cid, names in part.strings.items():
            out.strings.setdefault(cid, set()).update(names)
    # One frame id per pose channel, same in every batch: then how the batches are cut does
    # not change what the assembler counts.
    if not out.uniform or any(len(v) > 1 for v in out.strings.values()):
        return None
    return out


def _read_fast(fh: BinaryIO, summary: Any, log: _Log, workers: int = 1) -> set[str]:
    """Fetch and decode the fast channels; return the topics done. All or nothing.

    ``workers > 1``: the chunks are read by that many forked processes, each a contiguous
    range, and merged in chunk order (the same result as one process).

    Raises:
        FastPathError: anything disagrees (the caller reads these topics the library way).
    """
    pose_types, frame_types = _fast_plan(log)
    if not pose_types and not frame_types:
        return set()
    pose = {c: (t, log.channels[c].message_encoding, log.channels[c].topic)
            for c, t in pose_types.items()}
    frames = {c: (t, log.channels[c].message_encoding, log.channels[c].topic)
              for c, t in frame_types.items()}
    channels = sorted(pose) + sorted(frames)
    expected = dict(summary.statistics.channel_message_counts) if summary.statistics else None
    staged: _Staged | None = None
    # a pose topic of several channels takes its batches in read order, which the ranges
    # would change: such files are read by one process
    one_channel = all(len(log.topic_channels[log.channels[c].topic]) == 1 for c in pose)
    if workers > 1 and one_channel and _can_fork():
        ranges = _ranges(plan_chunks(summary, channels), workers)
        if len(ranges) > 1:
            staged = _stage_parallel(log.path, ranges, pose, frames)
            if staged is not None and expected is not None and any(
                    expected.get(c, n) != n for c, n in staged.seen.items()):
                staged = None  # the sequential read raises the mismatch
    if staged is None:
        staged = _stage(fh, summary, pose, frames, expected=expected)
    # A topic split over several channels comes channel by channel (read order; the pipeline
    # sorts by time). Frames are added in file order, as the library path adds them: their
    # index within the topic is the locator ``frame_decode`` finds them by.
    for cid, cols, log_t in staged.pose:
        log.asm.add_decoded(log.channels[cid].topic, cols, log_t)
        log.stats["vectorised"] += len(log_t)
    staged.frames.sort(key=lambda f: (f[0], f[1]))
    for _chunk, _rec, cid, t, stamp, fmt in staged.frames:
        log.asm.add_frame(log.channels[cid].topic, t, stamp, fmt)
        log.stats["frames_peeked"] += 1
    return {log.channels[c].topic for c in channels}


# --------------------------------------------------------------------------- library paths


def _read_indexed(fh: BinaryIO, size: int, summary: Any, log: _Log, topics: Iterable[str]) -> None:
    """Decode ``topics`` with the mcap library's record parser, chunk by chunk in file order.

    (``SeekingReader.iter_messages(log_time_order=False)`` decompresses every chunk before it
    yields the first message, so it is not used: memory must stay at one chunk.)
    """
    from mcap.data_stream import ReadDataStream
    from mcap.records import Chunk, Message
    from mcap.stream_reader import breakup_chunk

    wanted = {cid for t in topics for cid in log.topic_channels.get(t, [])}
    if not wanted:
        return
    if not summary.chunk_indexes:  # an unchunked file: the messages are in the data section
        for rec in _stream_records(fh, size):
            if isinstance(rec, Message) and rec.channel_id in wanted:
                log.add_message(log.channels[rec.channel_id], rec)
        return
    for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
        if ci.message_index_offsets and not wanted & set(ci.message_index_offsets):
            continue
        fh.seek(ci.chunk_start_offset + 9)
        # mcap annotates its stream argument IO[bytes] but only calls read() on it
        chunk = Chunk.read(ReadDataStream(_ExactIO(fh, size)))  # type: ignore[arg-type]
        for rec in breakup_chunk(chunk):
            if isinstance(rec, Message) and rec.channel_id in wanted:
                log.add_message(log.channels[rec.channel_id], rec)


def _stream_records(fh: BinaryIO, size: int) -> Iterator[Any]:
    """Records in file order (chunk contents expanded); raises ``_Damaged`` at damage."""
    from mcap.stream_reader import StreamReader

    fh.seek(0)
    # mcap annotates its input IO[bytes] but only calls read() on it
    reader = StreamReader(_ExactIO(fh, size),  # type: ignore[arg-type]
                          record_size_limit=_RECORD_LIMIT)
    it = reader.records
    while True:
        try:
            rec = next(it)
        except StopIteration:
            return
        except _Damaged:
            raise
        except Exception as err:  # bad magic, zstd/lz4 error, struct error, bad record ...
            why = one_line(err, limit=None)
            raise _Damaged(f"unreadable record near byte {fh.tell()}: {why}") from None
        yield rec


def _scan(fh: BinaryIO, size: int) -> tuple[dict[int, Any], dict[int, Any], dict[int, int],
                                              str | None, int]:
    """Pass 1 of the stream path: channels, schemas, message counts, damage (if any)."""
    from mcap.records import Channel, Footer, Message, Schema

    channels: dict[int, Any] = {}
    schemas: dict[int, Any] = {}
    counts: Counter[int] = Counter()
    damage: str | None = None
    footer = False
    try:
        for rec in _stream_records(fh, size):
            if isinstance(rec, Message):
                if rec.channel_id in channels:
                    counts[rec.channel_id] += 1
            elif isinstance(rec, Channel):
                channels.setdefault(rec.id, rec)
            elif isinstance(rec, Schema):
                schemas.setdefault(rec.id, rec)
            elif isinstance(rec, Footer):
                footer = True
    except _Damaged as err:
        damage = str(err)
    if damage is None and not footer:
        damage = "the file ends before its footer (truncated)"
    return channels, schemas, dict(counts), damage, sum(counts.values())


def _read_stream(fh: BinaryIO, size: int, path: Path, options: IngestOptions,
                 why: str) -> tuple[_Log, list[str], str]:
    from mcap.records import Message

    channels, schemas, counts, damage, n_messages = _scan(fh, size)
    try:
        log = _Log(path, channels, schemas, counts, options)
    except InputError as err:
        if damage is not None:
            raise InputError(path, f"damaged MCAP ({damage}); nothing usable before the damage: "
                                   f"{err.message}") from None
        raise
    log.check_decodable()
    wanted = set(log.asm.decode_topics)
    try:
        for rec in _stream_records(fh, size):
            if isinstance(rec, Message):
                ch = channels.get(rec.channel_id)
                if ch is not None and ch.topic in wanted:
                    log.add_message(ch, rec)
    except _Damaged:
        pass  # the same damage pass 1 found
    warnings = []
    if damage is not None:
        warnings.append(f"damaged MCAP: {damage}; read the {n_messages} messages before it")
    return log, warnings, f"stream ({why})"


# --------------------------------------------------------------------------- entry point


def _finish(log: _Log, path: Path, damage_warnings: list[str], path_used: str,
            container: dict[str, Any]) -> RawLog:
    try:
        raw = log.asm.finish(safe_id(path.stem), path, "mcap")
    except InputError as err:
        if damage_warnings:
            raise InputError(path, f"{damage_warnings[0]}; {err.message}") from None
        raise
    raw.info.update(reader_path=path_used, decoding=log.stats,
                    container={**container, "topics": _topics_info(log)})
    raw.info.setdefault("clock_note", {
        "header": "message header stamps", "log": "MCAP log (receive) times",
    }.get(raw.info.get("clock", ""), ""))
    raw.warnings.extend(damage_warnings)
    return raw


def _scenario(fh: BinaryIO, summary: Any) -> dict[str, str]:
    """``{"scenario": name}`` where a metadata record of the file names one (``simulate``'s
    ``anchortools.sim`` record does), else ``{}``: the log's group for a stratified split."""
    if not getattr(summary, "metadata_indexes", None):
        return {}
    try:
        from mcap.reader import SeekingReader

        fh.seek(0)
        for rec in SeekingReader(fh, record_size_limit=_RECORD_LIMIT).iter_metadata():
            name = rec.metadata.get("scenario")
            if name:
                return {"scenario": str(name)}
    except Exception:  # metadata is optional: a log without readable metadata has no group
        return {}
    return {}


def read_mcap(path: Path, options: IngestOptions, *, fast: bool = True,
              workers: int = 1) -> Iterator[RawLog]:
    """Read one MCAP file: one :class:`RawLog` (see the module docstring).

    ``fast=False`` skips the fast path (every topic through the mcap library's decoders).
    ``workers > 1``: the fast path's chunks are read by that many forked processes, each a
    contiguous range of chunks, merged in chunk order: the same log as ``workers=1``, warnings
    included (Linux only, and files of at least :data:`PARALLEL_MIN_BYTES`; otherwise, or
    where a range fails, one process reads the file).

    Raises:
        InputError: empty or not MCAP, nothing readable before damage, no pose source (the
            message lists the topics), or a wanted topic whose encoding / schema cannot be
            decoded (the message names the topic and the encoding).
    """
    path = Path(path)
    size = _check_file(path)
    options = options or IngestOptions()
    with open(path, "rb") as fh:
        summary, why = _summary(fh, size)
        container: dict[str, Any] = {"size_bytes": size, "indexed": summary is not None}
        try:
            fh.seek(0)
            from mcap.reader import SeekingReader

            header = SeekingReader(fh).get_header()
            container.update(profile=header.profile, library=header.library)
        except Exception:
            container.update(profile="", library="")
        if summary is not None and summary.channels:
            counts = dict(summary.statistics.channel_message_counts) if summary.statistics \
                else None
            container.update(
                chunks=len(summary.chunk_indexes),
                compression=sorted({c.compression or "none" for c in summary.chunk_indexes}),
                message_count=summary.statistics.message_count if summary.statistics else -1,
            )
            log = _Log(path, dict(summary.channels), dict(summary.schemas), counts, options)
            log.check_decodable()
            try:
                done: set[str] = set()
                path_used = "library"
                if summary.chunk_indexes and fast:
                    try:
                        done = _read_fast(fh, summary, log, workers)
                        path_used = "fast" if done else "library"
                    except FastPathError as err:
                        container["fast_path_refused"] = str(err)
                        log = _Log(path, dict(summary.channels), dict(summary.schemas), counts,
                                   options)
                        done = set()
                _read_indexed(fh, size, summary, log, set(log.asm.decode_topics) - done)
                raw = _finish(log, path, [], path_used, container)
                raw.info.update(_scenario(fh, summary))
                yield raw
                return
            except InputError:
                raise
            except Exception as err:  # damage the summary did not show: stream what precedes
                why = f"indexed read failed: {one_line(err, limit=None)}"
        log, damage, path_used = _read_stream(fh, size, path, options, why)
        yield _finish(log, path, damage, path_used, container)
