"""Sequential scan of a ROS 1 bag (format v2.0) that does not need the index at its end.

A bag whose recording was cut (disk full, crash, partial copy) has whole chunks up to the
damage and a missing or cut index, so index-based readers refuse it. :func:`scan_ros1` walks
the records from the start instead — bag header (op 3), chunks (op 5; compression ``none``,
``bz2`` or ``lz4``), index data (op 4), connections (op 7, with their message definitions),
chunk infos (op 6) — and stops at the first record that is not whole or does not parse.
Only whole chunks count; nothing after the damage is used.

Usage::

    scan = scan_ros1(path)                    # pass 1: connections, chunks, counts
    scan.damage_at, scan.truncated            # byte offset of the first bad record, or None
    for conn, t_ns, raw in scan.messages({conn_id, ...}):   # pass 2: file order
        ...

Message data records give ``(connection id, time)``; the payload is the ROS 1 serialised
message. Times are ``sec * 1e9 + nsec`` nanoseconds (the bag's record time).
"""

from __future__ import annotations

import bz2
import struct
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["MAGIC", "BagDamage", "Ros1Chunk", "Ros1Connection", "Ros1Scan", "scan_ros1"]

MAGIC = b"#ROSBAG V2.0\n"
_OP_MSG, _OP_HEADER, _OP_INDEX, _OP_CHUNK, _OP_CHUNK_INFO, _OP_CONN = 2, 3, 4, 5, 6, 7
_MAX_HEADER = 1 << 20  # record headers are a few hundred bytes; larger means garbage
_U32 = struct.Struct("<I")


class BagDamage(Exception):
    """A record that is cut or does not parse (``offset``: where it starts)."""

    def __init__(self, offset: int, why: str) -> None:
        super().__init__(why)
        self.offset = offset
        self.why = why


@dataclass
class Ros1Connection:
    """One connection record: ``id``, ``topic``, ROS 1 type (``pkg/Name``), md5, definition."""

    id: int
    topic: str
    msgtype: str
    md5sum: str
    msgdef: str
    callerid: str = ""


@dataclass
class Ros1Chunk:
    """A whole chunk: where its data lies in the file and what it holds."""

    offset: int  # start of the chunk record
    data_offset: int
    data_len: int
    compression: str
    size: int  # uncompressed size
    counts: Counter[int] = field(default_factory=Counter)
    start_ns: int | None = None
    end_ns: int | None = None


@dataclass
class Ros1Scan:
    """What a sequential scan found (see :func:`scan_ros1`)."""

    path: Path
    file_size: int
    index_pos: int
    connections: dict[int, Ros1Connection]
    chunks: list[Ros1Chunk]
    end_whole: int  # byte offset just past the last whole record
    damage_at: int | None  # start of the first cut / unparsable record; None if none
    damage: str = ""  # what is wrong there

    @property
    def truncated(self) -> bool:
        """Whether the file ends inside a record (rather than a record being garbage)."""
        return self.damage_at is not None and self.damage.startswith("cut")

    @property
    def counts(self) -> Counter[int]:
        """Messages per connection id in the whole chunks."""
        total: Counter[int] = Counter()
        for c in self.chunks:
            total.update(c.counts)
        return total

    @property
    def message_count(self) -> int:
        """Messages in the whole chunks."""
        return sum(self.counts.values())

    def messages(self, conn_ids: Iterable[int] | None = None
                 ) -> Iterator[tuple[Ros1Connection, int, bytes]]:
        """``(connection, time_ns, payload)`` of the wanted connections, in file order."""
        want = None if conn_ids is None else set(conn_ids)
        with open(self.path, "rb") as fh:
            for ch in self.chunks:
                if want is not None and not (want & set(ch.counts)):
                    continue
                data = _chunk_data(fh, ch)
                for op, hdr, lo, hi in _records(data, ch.data_offset):
                    if op != _OP_MSG:
                        continue
                    cid = _u32(hdr, b"conn")
                    if want is None or cid in want:
                        conn = self.connections.get(cid)
                        if conn is not None:
                            yield conn, _time(hdr), data[lo:hi]


def _fields(buf: bytes | memoryview, where: int, need_op: bool = True) -> dict[bytes, bytes]:
    out: dict[bytes, bytes] = {}
    i, n = 0, len(buf)
    while i < n:
        if i + 4 > n:
            raise BagDamage(where, "bad record header")
        (fl,) = _U32.unpack_from(buf, i)
        item = bytes(buf[i + 4 : i + 4 + fl])
        if fl > n - i - 4 or b"=" not in item:
            raise BagDamage(where, "bad record header")
        k, v = item.split(b"=", 1)
        out[k] = v
        i += 4 + fl
    if need_op and (b"op" not in out or len(out[b"op"]) != 1):
        raise BagDamage(where, "record without op")
    return out


def _u32(hdr: dict[bytes, bytes], key: bytes) -> int:
    return int(_U32.unpack(hdr[key][:4])[0])


def _time(hdr: dict[bytes, bytes]) -> int:
    sec, nsec = struct.unpack("<II", hdr[b"time"][:8])
    return sec * 1_000_000_000 + nsec


def _records(data: bytes, where: int) -> Iterator[tuple[int, dict[bytes, bytes], int, int]]:
    """``(op, header fields, data start, data end)`` of the records inside a chunk."""
    pos, n = 0, len(data)
    while pos < n:
        if pos + 4 > n:
            raise BagDamage(where, "bad chunk contents")
        (hl,) = _U32.unpack_from(data, pos)
        if hl > n - pos - 8:
            raise BagDamage(where, "bad chunk contents")
        hdr = _fields(memoryview(data)[pos + 4 : pos + 4 + hl], where)
        (dl,) = _U32.unpack_from(data, pos + 4 + hl)
        lo = pos + 8 + hl
        if dl > n - lo:
            raise BagDamage(where, "bad chunk contents")
        yield hdr[b"op"][0], hdr, lo, lo + dl
        pos = lo + dl


def _chunk_data(fh, ch: Ros1Chunk) -> bytes:
    fh.seek(ch.data_offset)
    raw = fh.read(ch.data_len)
    try:
        if ch.compression == "none":
            data = raw
        elif ch.compression == "bz2":
            data = bz2.decompress(raw)
        elif ch.compression == "lz4":
            import lz4.frame

            data = lz4.frame.decompress(raw)
        else:
            raise BagDamage(ch.offset, f"unknown chunk compression {ch.compression!r}")
    except BagDamage:
        raise
    except Exception as err:  # bz2 OSError, lz4 RuntimeError ...
        raise BagDamage(ch.offset, f"chunk does not decompress ({err})") from None
    if len(data) != ch.size:
        raise BagDamage(ch.offset, "chunk size differs from its header")
    return data


def _connection(hdr: dict[bytes, bytes], data: bytes, where: int) -> Ros1Connection:
    d = _fields(data, where, need_op=False)
    try:
        return Ros1Connection(
            id=_u32(hdr, b"conn"),
            topic=hdr[b"topic"].decode(),
            msgtype=d[b"type"].decode(),
            md5sum=d.get(b"md5sum", b"").decode(),
            msgdef=d.get(b"message_definition", b"").decode(),
            callerid=d.get(b"callerid", b"").decode(),
        )
    except (KeyError, UnicodeDecodeError, struct.error):
        raise BagDamage(where, "bad connection record") from None


def scan_ros1(path: str | Path) -> Ros1Scan:
    """Scan a ROS 1 v2.0 bag record by record, keeping every whole chunk before any damage.

    Raises:
        BagDamage: the file is not a v2.0 bag or its bag header record is unreadable
            (``offset`` 0 or 13).
    """
    path = Path(path)
    size = path.stat().st_size
    conns: dict[int, Ros1Connection] = {}
    chunks: list[Ros1Chunk] = []
    index_pos = 0
    with open(path, "rb") as fh:
        if fh.read(len(MAGIC)) != MAGIC:
            raise BagDamage(0, "file magic is not '#ROSBAG V2.0'")
        pos = len(MAGIC)
        damage_at: int | None = None
        why = ""
        while pos < size:
            try:
                op, hdr, dlo, dlen = _read_record_head(fh, pos, size)
                if op == _OP_HEADER:
                    index_pos = int(struct.unpack("<Q", hdr[b"index_pos"][:8])[0])
                elif op == _OP_CHUNK:
                    ch = Ros1Chunk(pos, dlo, dlen, hdr[b"compression"].decode(),
                                   _u32(hdr, b"size"))
                    _fill_chunk(fh, ch, conns)
                    chunks.append(ch)
                elif op == _OP_CONN:
                    fh.seek(dlo)
                    c = _connection(hdr, fh.read(dlen), pos)
                    conns.setdefault(c.id, c)
                elif op not in (_OP_INDEX, _OP_CHUNK_INFO, _OP_MSG):
                    raise BagDamage(pos, f"unknown record op {op}")
            except BagDamage as err:
                damage_at, why = err.offset, err.why
                break
            except (KeyError, struct.error, UnicodeDecodeError):
                damage_at, why = pos, "bad record header"
                break
            if pos == len(MAGIC) and op != _OP_HEADER:
                raise BagDamage(pos, "first record is not the bag header")
            pos = dlo + dlen
        if not chunks and damage_at == len(MAGIC):
            raise BagDamage(damage_at, f"bag header record unreadable ({why})")
    end = pos if damage_at is None else damage_at
    return Ros1Scan(path, size, index_pos, conns, chunks, end, damage_at, why)


def _read_record_head(fh, pos: int, size: int) -> tuple[int, dict[bytes, bytes], int, int]:
    """``(op, header, data offset, data length)`` of the record at ``pos``; checks it is whole."""
    fh.seek(pos)
    b = fh.read(4)
    if len(b) < 4:
        raise BagDamage(pos, "cut inside a record header")
    (hl,) = _U32.unpack(b)
    if hl > _MAX_HEADER:
        raise BagDamage(pos, "bad record header length")
    h = fh.read(hl + 4)
    if len(h) < hl + 4:
        raise BagDamage(pos, "cut inside a record header")
    hdr = _fields(h[:hl], pos)
    (dlen,) = _U32.unpack_from(h, hl)
    dlo = pos + 8 + hl
    if dlo + dlen > size:
        raise BagDamage(pos, "cut inside a record")
    return hdr[b"op"][0], hdr, dlo, dlen


def _fill_chunk(fh, ch: Ros1Chunk, conns: dict[int, Ros1Connection]) -> None:
    data = _chunk_data(fh, ch)
    for op, hdr, lo, hi in _records(data, ch.offset):
        if op == _OP_MSG:
            cid = _u32(hdr, b"conn")
            t = _time(hdr)
            ch.counts[cid] += 1
            ch.start_ns = t if ch.start_ns is None else min(ch.start_ns, t)
            ch.end_ns = t if ch.end_ns is None else max(ch.end_ns, t)
        elif op == _OP_CONN:
            c = _connection(hdr, data[lo:hi], ch.offset)
            conns.setdefault(c.id, c)
