"""Vectorised decoding of fixed-layout pose messages from raw CDR (ROS 2) or ROS 1 bytes.

Decoding one message at a time into Python objects (``deserialize_cdr``, ``mcap_ros2``) costs
5-50 microseconds a message. The pose messages we need have a fixed layout apart from their
frame-id strings, so a batch of them can be decoded with a handful of numpy gathers.

API (used by the bag reader and the MCAP reader alike)::

    cols = decode_pose_cdr(payloads, "nav_msgs/msg/Odometry")            # ROS 2 / CDR
    cols = decode_pose_cdr((buffer, offsets, lengths), canonical_type)   # zero-copy variant
    cols = decode_pose_ros1(payloads, "geometry_msgs/msg/PoseStamped")   # ROS 1 serialisation

``payloads`` is a list of ``bytes`` (one message each) or a tuple ``(buffer, offsets,
lengths)`` where ``buffer`` is any bytes-like object holding the messages back to back.
``full_lengths`` (optional) gives the true sizes when only message prefixes were copied.
``canonical_type`` is a :func:`anchortools.ingest.messages.canonical_type` spelling; the types
in :data:`FAST_TYPES` are supported. The result is ``None`` when the type is not supported or
ANY message fails the layout check (unknown encapsulation, string running past the end, wrong
total size ...): the caller then decodes that batch the slow way. Otherwise a dict of arrays,
one row per message:

- ``stamp_ns`` int64 (header stamp), ``frame_id`` / ``child_frame_id``: the most common string
  (``child_frame_id`` only for Odometry / TransformStamped); ``uniform`` (bool): every message
  of the batch has these same strings (and CDR byte order), so the batch's split into smaller
  batches would give the same strings;
- poses: ``x y z qx qy qz qw`` float64; Odometry adds ``vx vy vz`` (twist.twist.linear);
- ``sensor_msgs/msg/NavSatFix``: ``status`` int8, ``latitude longitude altitude`` float64.

CDR rules applied: a 4-byte encapsulation header (``00 00`` big endian, ``00 01`` little
endian; other representations are refused), primitives aligned to their size relative to the
end of that header, strings as uint32 length (NUL included) + bytes. ROS 1: little endian, no
alignment, header ``seq`` first, strings without NUL.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = ["FAST_TYPES", "decode_pose_cdr", "decode_pose_ros1", "pack_payloads", "peek_image"]

_POSE7 = ("x", "y", "z", "qx", "qy", "qz", "qw")

# A layout is a list of ops: ("header",), ("string", name), ("f64", names), ("skip", n_doubles),
# ("navstatus",), ("u8",).
_LAYOUTS: dict[str, list[tuple[Any, ...]]] = {
    "geometry_msgs/msg/PoseStamped": [("header",), ("f64", _POSE7)],
    "geometry_msgs/msg/PoseWithCovarianceStamped": [("header",), ("f64", _POSE7), ("skip", 36)],
    "geometry_msgs/msg/TransformStamped": [
        ("header",),
        ("string", "child_frame_id"),
        ("f64", _POSE7),
    ],
    "nav_msgs/msg/Odometry": [
        ("header",),
        ("string", "child_frame_id"),
        ("f64", _POSE7),
        ("skip", 36),
        ("f64", ("vx", "vy", "vz")),
        ("skip", 3 + 36),
    ],
    "sensor_msgs/msg/NavSatFix": [
        ("header",),
        ("navstatus",),
        ("f64", ("latitude", "longitude", "altitude")),
        ("skip", 9),
        ("u8",),
    ],
}

#: Canonical types :func:`decode_pose_cdr` / :func:`decode_pose_ros1` can decode.
FAST_TYPES = frozenset(_LAYOUTS)

_MAX_STRING = 4096


def pack_payloads(payloads: Sequence[bytes]) -> tuple[bytes, np.ndarray, np.ndarray]:
    """Join messages into one buffer: ``(buffer, offsets, lengths)``."""
    lengths = np.fromiter(map(len, payloads), dtype=np.int64, count=len(payloads))
    offsets = np.zeros(len(payloads), dtype=np.int64)
    if len(payloads) > 1:
        np.cumsum(lengths[:-1], out=offsets[1:])
    return b"".join(payloads), offsets, lengths


def _as_packed(payloads: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if isinstance(payloads, tuple) and len(payloads) == 3:
        buf, off, ln = payloads
    else:
        buf, off, ln = pack_payloads(payloads)
    arr = np.frombuffer(buf, dtype=np.uint8)
    return arr, np.asarray(off, dtype=np.int64), np.asarray(ln, dtype=np.int64)


class _Bad(Exception):
    """A message failed the layout check."""


class _Walker:
    """Walk one field at a time through every message of a batch at once."""

    def __init__(self, buf: np.ndarray, base: np.ndarray, limit: np.ndarray, big: bool, cdr: bool):
        self.buf = buf
        self.base = base  # absolute offset of the CDR body (alignment origin)
        self.limit = limit  # body length of each message
        self.pos = np.zeros(len(base), dtype=np.int64)  # relative to base
        self.cdr = cdr
        self.e = ">" if big else "<"
        self._cache: dict[int, np.ndarray] = {}
        self.mixed = False  # a string differed between messages
        # uniform batch (equal sizes, back to back): a 2-D view, fields read as column slices
        self.mat: np.ndarray | None = None
        n = len(base)
        if n and np.all(limit == limit[0]):
            size = int(limit[0])
            stride = int(base[1] - base[0]) if n > 1 else size
            if stride >= size and np.all(np.diff(base) == stride):
                start = int(base[0])
                end = start + stride * (n - 1) + size
                if end <= len(buf):
                    self.mat = np.lib.stride_tricks.as_strided(
                        buf[start:], shape=(n, size), strides=(stride, 1), writeable=False
                    )

    def _uniform_pos(self) -> int | None:
        if self.mat is None:
            return None
        p0 = int(self.pos[0])
        return p0 if np.all(self.pos == p0) else None

    def _align(self, n: int) -> None:
        if self.cdr and n > 1:
            self.pos = (self.pos + (n - 1)) & ~np.int64(n - 1)

    def _gather(self, nbytes: int) -> np.ndarray:
        if np.any(self.pos + nbytes > self.limit):
            raise _Bad
        p0 = self._uniform_pos()
        if p0 is not None:
            assert self.mat is not None
            return self.mat[:, p0 : p0 + nbytes]
        idx = self._cache.get(nbytes)
        if idx is None:
            idx = self._cache[nbytes] = np.arange(nbytes, dtype=np.int64)
        return self.buf[(self.base + self.pos)[:, None] + idx]

    def read(self, dtype: str, count: int = 1) -> np.ndarray:
        dt = np.dtype(self.e + dtype)
        self._align(dt.itemsize)
        raw = self._gather(dt.itemsize * count)
        self.pos = self.pos + dt.itemsize * count
        return np.ascontiguousarray(raw).view(dt).reshape(len(self.pos), count)

    def skip(self, dtype: str, count: int = 1) -> None:
        """Advance past fields not needed (checked against the true size at the end)."""
        size = np.dtype(dtype).itemsize
        self._align(size)
        self.pos = self.pos + size * count

    def string(self) -> str:
        """Skip a string in every message; return the most common value."""
        n = self.read("u4")[:, 0].astype(np.int64)
        if self.cdr:
            if np.any(n < 1):
                raise _Bad
            body = n - 1  # without the NUL
        else:
            body = n
        if np.any(n > _MAX_STRING) or np.any(self.pos + n > self.limit):
            raise _Bad
        if self.cdr and np.any(self.buf[self.base + self.pos + n - 1] != 0):
            raise _Bad
        start = self.base + self.pos
        p0 = self._uniform_pos()
        self.pos = self.pos + n
        if len(n) == 0:
            return ""
        width = int(body.max())
        if width == 0:
            return ""
        if p0 is not None and self.mat is not None and np.all(body == width):
            sl = self.mat[:, p0 : p0 + width]
            if np.all(sl == sl[0]):
                return bytes(sl[0]).decode("utf-8", "replace")
        cols = np.arange(width, dtype=np.int64)
        mask = cols[None, :] < body[:, None]
        idx = np.where(mask, start[:, None] + cols[None, :], 0)
        mat = np.where(mask, self.buf[idx], 0).astype(np.uint8)
        same = np.all(mat == mat[0], axis=1)
        if same.all():
            best = bytes(mat[0])
        else:  # rare: several frame ids in one batch; the most common one
            self.mixed = True
            rows, counts = np.unique(mat.view(np.dtype((np.void, width)))[:, 0],
                                     return_counts=True)
            best = bytes(rows[int(np.argmax(counts))])
        return best.rstrip(b"\x00").decode("utf-8", "replace")


def _decode(walker: _Walker, layout: list[tuple[Any, ...]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for op in layout:
        kind = op[0]
        if kind == "header":
            if not walker.cdr:
                walker.read("u4")  # seq
                sec = walker.read("u4")[:, 0].astype(np.int64)
            else:
                sec = walker.read("i4")[:, 0].astype(np.int64)
            nsec = walker.read("u4")[:, 0].astype(np.int64)
            out["stamp_ns"] = sec * 1_000_000_000 + nsec
            out["frame_id"] = walker.string()
        elif kind == "string":
            out[op[1]] = walker.string()
        elif kind == "f64":
            vals = walker.read("f8", len(op[1]))
            for i, name in enumerate(op[1]):
                out[name] = vals[:, i].astype(np.float64)
        elif kind == "skip":
            walker.skip("f8", op[1])
        elif kind == "navstatus":
            out["status"] = walker.read("i1")[:, 0].astype(np.int8)
            walker.skip("u2")
        elif kind == "u8":
            walker.skip("u1")
    return out


def _run(
    payloads: Any, canonical_type: str, cdr: bool, full_lengths: Any = None
) -> dict[str, Any] | None:
    layout = _LAYOUTS.get(canonical_type)
    if layout is None:
        return None
    buf, off, ln = _as_packed(payloads)
    n = len(off)
    if n == 0:
        return None
    full = ln if full_lengths is None else np.asarray(full_lengths, dtype=np.int64)
    if len(full) != n or np.any(full < ln):
        return None
    if not cdr:
        walker = _Walker(buf, off, ln, big=False, cdr=False)
        try:
            out = _decode(walker, layout)
        except _Bad:
            return None
        out["uniform"] = not walker.mixed
        return out if np.all(walker.pos == full) else None
    if np.any(ln < 4):
        return None
    b0 = buf[off]
    b1 = buf[off + 1]
    if np.any(b0 != 0) or np.any(b1 > 1):
        return None  # not plain CDR (PL_CDR, XCDR2 ...)
    parts: list[tuple[np.ndarray, dict[str, Any]]] = []
    for big in (False, True):
        sel = np.flatnonzero(b1 == (0 if big else 1))
        if len(sel) == 0:
            continue
        walker = _Walker(buf, off[sel] + 4, ln[sel] - 4, big=big, cdr=True)
        try:
            out = _decode(walker, layout)
        except _Bad:
            return None
        pad = full[sel] - 4 - walker.pos
        if np.any(pad < 0) or np.any(pad > 7):
            return None
        out["uniform"] = not walker.mixed
        parts.append((sel, out))
    if len(parts) == 1:
        return parts[0][1]
    merged: dict[str, Any] = {}
    for key, val in parts[0][1].items():
        if isinstance(val, np.ndarray):
            col = np.empty(n, dtype=val.dtype)
            for sel, out in parts:
                col[sel] = out[key]
            merged[key] = col
        else:
            merged[key] = val
    merged["uniform"] = False  # both byte orders: the strings are those of the little-endian part
    return merged


def decode_pose_cdr(
    payloads: Any, canonical_type: str, full_lengths: Any = None
) -> dict[str, Any] | None:
    """Decode a batch of CDR messages of one fixed-layout type (see the module docstring).

    ``full_lengths``: the true message sizes when ``payloads`` hold only prefixes of the
    messages (the fields read must lie in the prefix; the size check uses the true size).
    """
    return _run(payloads, canonical_type, cdr=True, full_lengths=full_lengths)


def decode_pose_ros1(
    payloads: Any, canonical_type: str, full_lengths: Any = None
) -> dict[str, Any] | None:
    """Decode a batch of ROS 1 serialised messages of one fixed-layout type."""
    return _run(payloads, canonical_type, cdr=False, full_lengths=full_lengths)


def peek_image(raw: bytes | memoryview, canonical_type: str, cdr: bool
               ) -> tuple[int, str] | None:
    """``(header stamp ns, format)`` of one Image / CompressedImage without touching pixels.

    ``format`` is CompressedImage ``format`` or Image ``encoding``; ``None`` if unparsable.
    """
    import struct

    try:
        if cdr:
            if len(raw) < 16 or raw[0] != 0 or raw[1] > 1:
                return None
            e = ">" if raw[1] == 0 else "<"
            body = memoryview(raw)[4:]
            sec, nsec, n = struct.unpack_from(e + "iII", body, 0)
            pos = 12 + n
            if canonical_type.endswith("/Image"):
                pos = (pos + 3) & ~3
                pos += 8  # height, width
            pos = (pos + 3) & ~3
            (m,) = struct.unpack_from(e + "I", body, pos)
            fmt = bytes(body[pos + 4 : pos + 4 + max(m - 1, 0)]).decode("utf-8", "replace")
        else:
            _, sec, nsec, n = struct.unpack_from("<IIII", raw, 0)
            pos = 16 + n
            if canonical_type.endswith("/Image"):
                pos += 8
            (m,) = struct.unpack_from("<I", raw, pos)
            fmt = bytes(raw[pos + 4 : pos + 4 + m]).decode("utf-8", "replace")
    except (struct.error, ValueError):
        return None
    if m > _MAX_STRING:
        return None
    return int(sec) * 1_000_000_000 + int(nsec), fmt
