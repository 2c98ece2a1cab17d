"""The MCAP fast path: fetch one channel's raw message bytes straight out of indexed chunks.

The mcap library's reader builds a Python ``Message`` object for every record of every chunk it
opens (image records included, when they share chunks with the pose topic), which caps it near
120k records/s. Here the summary's chunk indexes say which chunks hold the wanted channels, each
chunk's message index says where in the decompressed chunk their records start, and the message
payloads are copied into one packed buffer per batch for a vectorised decoder
(:mod:`anchortools.ingest.cdr_fast`). No object is built per message.

Everything is checked against the file: record opcodes, channel ids, lengths, the compression,
the message counts of the statistics record. Any mismatch raises :class:`FastPathError`, and the
caller reads the file the slow way instead.
"""

from __future__ import annotations

import io
import struct
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, BinaryIO

import numpy as np

if TYPE_CHECKING:
    from mcap.records import ChunkIndex
    from mcap.summary import Summary

__all__ = [
    "Batch",
    "FastPathError",
    "Locations",
    "iter_channel_batches",
    "message_locations",
    "plan_chunks",
    "read_chunk_messages",
]

_CHUNK_OP = 0x06
_MESSAGE_OP = 0x05
_MESSAGE_INDEX_OP = 0x07
_MSG_HEAD = 9 + 22  # opcode + length, then channel_id u16, sequence u32, log/publish time u64
_COMPRESSIONS = ("", "zstd", "lz4")


class FastPathError(Exception):
    """The file cannot be read by the fast path (the caller falls back to the mcap library)."""


@dataclass
class Batch:
    """Raw payloads of messages of one channel, packed back to back, in file order.

    ``lengths`` may be shorter than the message where a ``prefix`` was asked for;
    ``full_lengths`` are the true payload sizes.
    """

    channel_id: int
    buf: bytes
    offsets: np.ndarray
    lengths: np.ndarray
    full_lengths: np.ndarray
    log_time: np.ndarray
    publish_time: np.ndarray
    chunk_offset: np.ndarray  # file offset of the chunk record that holds each message
    record_offset: np.ndarray  # offset of each message record in its decompressed chunk

    def __len__(self) -> int:
        return len(self.offsets)

    def payloads(self) -> tuple[bytes, np.ndarray, np.ndarray]:
        """``(buffer, offsets, lengths)``, as ``cdr_fast.decode_pose_cdr`` takes them."""
        return self.buf, self.offsets, self.lengths


def plan_chunks(summary: Summary | None, channel_ids: Sequence[int]) -> list[ChunkIndex]:
    """The chunk indexes holding any of ``channel_ids``, in file order.

    Raises:
        FastPathError: no summary, no chunk indexes, a chunk without message indexes (its
            content is unknown without scanning it), an unknown compression, or fewer chunk
            indexes than the statistics count.
    """
    if summary is None:
        raise FastPathError("no summary section")
    chunk_indexes = list(getattr(summary, "chunk_indexes", []) or [])
    if not chunk_indexes:
        raise FastPathError("no chunk indexes")
    stats = getattr(summary, "statistics", None)
    if stats is not None and stats.chunk_count != len(chunk_indexes):
        raise FastPathError("statistics count more chunks than the summary indexes")
    wanted = set(channel_ids)
    out = []
    for ci in chunk_indexes:
        if not ci.message_index_offsets:
            raise FastPathError("a chunk has no message index")
        if ci.compression not in _COMPRESSIONS:
            raise FastPathError(f"unknown chunk compression {ci.compression!r}")
        if wanted & set(ci.message_index_offsets):
            out.append(ci)
    out.sort(key=lambda c: c.chunk_start_offset)
    return out


def _decompress(compression: str, data: memoryview, size: int) -> bytes:
    if compression == "":
        return bytes(data)
    if compression == "zstd":
        import zstandard

        out = zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    else:
        import lz4.frame

        out = lz4.frame.decompress(bytes(data))
    if len(out) != size:
        raise FastPathError("chunk decompressed to the wrong size")
    return out


def _read_exact(fh: BinaryIO, offset: int, n: int, file_size: int) -> bytes:
    if offset < 0 or n < 0 or offset + n > file_size:
        raise FastPathError("index points past the end of the file")
    fh.seek(offset, io.SEEK_SET)
    data = fh.read(n)
    if len(data) != n:
        raise FastPathError("short read")
    return data


def _chunk_records(block: bytes, ci: ChunkIndex) -> bytes:
    """The decompressed records of the chunk record at the start of ``block``."""
    if len(block) < 9 + 32 or block[0] != _CHUNK_OP:
        raise FastPathError("chunk index does not point at a chunk record")
    (rec_len,) = struct.unpack_from("<Q", block, 1)
    if 9 + rec_len != ci.chunk_length:
        raise FastPathError("chunk record length disagrees with its index")
    _start, _end, usize, _crc, clen = struct.unpack_from("<QQQII", block, 9)
    pos = 9 + 28 + 4
    compression = bytes(block[pos : pos + clen]).decode("utf-8", "replace")
    if compression != ci.compression:
        raise FastPathError("chunk compression disagrees with its index")
    pos += clen
    (records_len,) = struct.unpack_from("<Q", block, pos)
    pos += 8
    if pos + records_len > 9 + rec_len:
        raise FastPathError("chunk records run past the chunk")
    return _decompress(compression, memoryview(block)[pos : pos + records_len], usize)


def _message_index(block: bytes, rel: int, channel_id: int) -> np.ndarray:
    """(n, 2) uint64 ``(log_time, offset)`` entries of the message index record at ``rel``."""
    if rel < 0 or rel + 15 > len(block) or block[rel] != _MESSAGE_INDEX_OP:
        raise FastPathError("message index offset does not point at a message index")
    rec_len, ch, n_bytes = struct.unpack_from("<QHI", block, rel + 1)
    if ch != channel_id or n_bytes % 16 or 6 + n_bytes > rec_len or rel + 15 + n_bytes > len(block):
        raise FastPathError("bad message index record")
    return np.frombuffer(block, dtype="<u8", count=n_bytes // 8, offset=rel + 15).reshape(-1, 2)


def _u(data: np.ndarray, pos: np.ndarray, nbytes: int, dtype: str) -> np.ndarray:
    idx = pos[:, None] + np.arange(nbytes, dtype=np.int64)
    return np.ascontiguousarray(data[idx]).view(dtype).reshape(-1)


class _Acc:
    """Accumulates one channel's payloads until a batch is full."""

    def __init__(self, channel_id: int, prefix: int | None) -> None:
        self.channel_id = channel_id
        self.prefix = prefix
        self.reset()

    def reset(self) -> None:
        self.parts: list[bytes] = []
        self.lengths: list[np.ndarray] = []
        self.full: list[np.ndarray] = []
        self.log: list[np.ndarray] = []
        self.pub: list[np.ndarray] = []
        self.chunk: list[np.ndarray] = []
        self.record: list[np.ndarray] = []
        self.nbytes = 0
        self.count = 0

    def add(self, data: bytes, starts: np.ndarray, lens: np.ndarray,
            log_t: np.ndarray, pub_t: np.ndarray, chunk_off: int, records: np.ndarray) -> None:
        take = lens if self.prefix is None else np.minimum(lens, self.prefix)
        mv = memoryview(data)
        pairs = zip(starts.tolist(), take.tolist(), strict=True)
        self.parts.append(b"".join(mv[s : s + n] for s, n in pairs))
        self.lengths.append(take)
        self.full.append(lens)
        self.log.append(log_t)
        self.pub.append(pub_t)
        self.chunk.append(np.full(len(starts), chunk_off, dtype=np.int64))
        self.record.append(records)
        self.nbytes += int(take.sum())
        self.count += len(starts)

    def flush(self) -> Batch | None:
        if not self.count:
            return None
        lengths = np.concatenate(self.lengths).astype(np.int64)
        offsets = np.zeros(len(lengths), dtype=np.int64)
        np.cumsum(lengths[:-1], out=offsets[1:])
        batch = Batch(
            self.channel_id,
            b"".join(self.parts),
            offsets,
            lengths,
            np.concatenate(self.full).astype(np.int64),
            np.concatenate(self.log).astype(np.int64),
            np.concatenate(self.pub).astype(np.int64),
            np.concatenate(self.chunk),
            np.concatenate(self.record).astype(np.int64),
        )
        self.reset()
        return batch


def iter_channel_batches(
    fh: BinaryIO,
    summary: Summary | None,
    channel_ids: Sequence[int],
    *,
    prefix: dict[int, int] | None = None,
    batch_bytes: int = 2 << 20,
    expected_counts: dict[int, int] | None = None,
    chunks: Sequence[ChunkIndex] | None = None,
) -> Iterator[Batch]:
    """Yield batches of the raw payloads of ``channel_ids``, chunk by chunk, in file order.

    Memory stays bounded: one chunk and at most ``batch_bytes`` of payloads per channel are held.

    Args:
        fh: the open MCAP file (seekable).
        summary: the file's ``mcap.summary.Summary``.
        channel_ids: channels to fetch.
        prefix: per channel, keep only the first N bytes of each payload (image headers).
        batch_bytes: flush a channel's batch once it holds this many payload bytes.
        expected_counts: per channel, the message count the file's statistics record states;
            a different total raises :class:`FastPathError` (at the end).
        chunks: read only these chunk indexes (a contiguous part of :func:`plan_chunks`'s
            list, in file order) instead of every chunk holding the channels.

    Raises:
        FastPathError: anything in the file disagrees with its indexes.
    """
    prefix = prefix or {}
    fh.seek(0, io.SEEK_END)
    file_size = fh.tell()
    if chunks is None:
        chunks = plan_chunks(summary, channel_ids)
    accs = {ch: _Acc(ch, prefix.get(ch)) for ch in channel_ids}
    seen = dict.fromkeys(channel_ids, 0)
    for ci in chunks:
        span = ci.chunk_length + ci.message_index_length
        block = _read_exact(fh, ci.chunk_start_offset, span, file_size)
        data = _chunk_records(block, ci)
        arr = np.frombuffer(data, dtype=np.uint8)
        for ch in channel_ids:
            mi_off = ci.message_index_offsets.get(ch)
            if mi_off is None:
                continue
            rel = mi_off - ci.chunk_start_offset
            if rel >= 0 and rel + 15 <= len(block):
                entries = _message_index(block, rel, ch)
            else:
                head = _read_exact(fh, mi_off, 15, file_size)
                (rec_len,) = struct.unpack_from("<Q", head, 1)
                entries = _message_index(_read_exact(fh, mi_off, 9 + rec_len, file_size), 0, ch)
            if len(entries) == 0:
                continue
            order = np.argsort(entries[:, 1], kind="stable")
            offs = entries[order, 1].astype(np.int64)
            if offs[-1] + _MSG_HEAD > len(data) or offs[0] < 0:
                raise FastPathError("message index offset past the chunk")
            if np.any(arr[offs] != _MESSAGE_OP):
                raise FastPathError("message index does not point at message records")
            rec_len = _u(arr, offs + 1, 8, "<u8").astype(np.int64)
            chan = _u(arr, offs + 9, 2, "<u2")
            bad = np.any(chan != ch) or np.any(rec_len < 22)
            if bad or np.any(offs + 9 + rec_len > len(data)):
                raise FastPathError("message record disagrees with its index")
            log_t = _u(arr, offs + 15, 8, "<u8").astype(np.int64)
            pub_t = _u(arr, offs + 23, 8, "<u8").astype(np.int64)
            acc = accs[ch]
            acc.add(data, offs + _MSG_HEAD, rec_len - 22, log_t, pub_t, ci.chunk_start_offset,
                    offs)
            seen[ch] += len(offs)
            if acc.nbytes >= batch_bytes:
                batch = acc.flush()
                if batch is not None:
                    yield batch
    for acc in accs.values():
        batch = acc.flush()
        if batch is not None:
            yield batch
    if expected_counts:
        for ch, n in seen.items():
            want = expected_counts.get(ch)
            if want is not None and want != n:
                raise FastPathError(f"channel {ch}: indexes list {n} messages, statistics {want}")


# --------------------------------------------------------------------------- single messages


@dataclass
class Locations:
    """Where each message of some channels is, from the message indexes alone, in file order
    (chunk start, then position in the chunk); one row per message."""

    chunk: list[ChunkIndex]  # the chunks holding the channels, in file order
    chunk_pos: np.ndarray  # index into ``chunk`` of each message
    record: np.ndarray  # offset of the message record in its decompressed chunk
    log_time: np.ndarray
    channel_id: np.ndarray

    def __len__(self) -> int:
        return len(self.record)


def message_locations(fh: BinaryIO, summary: Summary | None,
                      channel_ids: Sequence[int]) -> Locations:
    """Every message of ``channel_ids``, located through the message index records that follow
    each chunk: one small read per chunk that holds the channels, no chunk decompressed.

    Raises:
        FastPathError: as :func:`plan_chunks`, or a message index that disagrees with the file.
    """
    fh.seek(0, io.SEEK_END)
    file_size = fh.tell()
    chunks = plan_chunks(summary, channel_ids)
    parts: list[tuple[int, np.ndarray, int]] = []
    for k, ci in enumerate(chunks):
        if not ci.message_index_length:
            raise FastPathError("a chunk has no message index records")
        start = ci.chunk_start_offset + ci.chunk_length
        block = _read_exact(fh, start, ci.message_index_length, file_size)
        for ch in channel_ids:
            off = ci.message_index_offsets.get(ch)
            if off is not None:
                parts.append((k, _message_index(block, off - start, ch), ch))
    if not parts:
        z = np.zeros(0, np.int64)
        return Locations(chunks, z, z, z, z)
    pos = np.concatenate([np.full(len(e), k, np.int64) for k, e, _ in parts])
    rec = np.concatenate([e[:, 1] for _, e, _ in parts]).astype(np.int64)
    log_t = np.concatenate([e[:, 0] for _, e, _ in parts]).astype(np.int64)
    chan = np.concatenate([np.full(len(e), ch, np.int64) for _, e, ch in parts])
    order = np.lexsort((rec, pos))
    return Locations(chunks, pos[order], rec[order], log_t[order], chan[order])


def read_chunk_messages(fh: BinaryIO, ci: ChunkIndex, records: Sequence[int],
                        channel_ids: Sequence[int]) -> list[tuple[int, int, memoryview]]:
    """``(channel id, log time, payload)`` of the message records at ``records`` (offsets in
    the decompressed chunk, e.g. :attr:`Locations.record`): the chunk is read and decompressed
    once, only those records are parsed.

    Raises:
        FastPathError: an offset does not hold a message record of one of ``channel_ids``.
    """
    fh.seek(0, io.SEEK_END)
    file_size = fh.tell()
    data = memoryview(_chunk_records(
        _read_exact(fh, ci.chunk_start_offset, ci.chunk_length, file_size), ci))
    out = []
    wanted = set(channel_ids)
    for r in records:
        if r < 0 or r + _MSG_HEAD > len(data) or data[r] != _MESSAGE_OP:
            raise FastPathError("message index does not point at a message record")
        rec_len, ch, _seq, log_t = struct.unpack_from("<QHIQ", data, r + 1)
        if ch not in wanted or rec_len < 22 or r + 9 + rec_len > len(data):
            raise FastPathError("message record disagrees with its index")
        out.append((int(ch), int(log_t), data[r + _MSG_HEAD : r + 9 + rec_len]))
    return out
