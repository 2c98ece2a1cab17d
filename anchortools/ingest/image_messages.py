"""One camera message to ``(H, W, 3)`` uint8 RGB pixels.

Message side: :func:`parse_ros_image` reads a ``sensor_msgs/Image`` or
``sensor_msgs/CompressedImage`` straight from its serialised bytes (ROS 2 CDR, either byte order,
or ROS 1), without building a message object; :func:`image_from_object` takes an already
decoded message (Foxglove ``CompressedImage`` / ``RawImage`` from protobuf or JSON, or any
object with the ROS field names). Both give an :class:`ImageMsg`.

Pixel side: :func:`to_rgb` decodes compressed data through :func:`anchortools.images.decode_image`
(the project's one JPEG / PNG path) and converts raw buffers of the encodings in
:data:`RAW_ENCODINGS`, honouring ``step`` (row padding) and ``is_bigendian``.
"""

from __future__ import annotations

import base64
import struct
from dataclasses import dataclass
from typing import Any

import numpy as np

from anchortools.images import decode_image
from anchortools.ingest.messages.duck import _g, _header

__all__ = [
    "RAW_ENCODINGS",
    "CorruptFrame",
    "ImageMsg",
    "UnknownEncoding",
    "image_from_object",
    "parse_ros_image",
    "raw_to_rgb",
    "to_rgb",
]

_MAX_STRING = 4096


class CorruptFrame(ValueError):
    """The message or its pixel data cannot be read (truncated, inconsistent sizes, bad JPEG)."""


class UnknownEncoding(ValueError):
    """A raw image encoding (or compressed format) this module does not convert."""


@dataclass
class ImageMsg:
    """The fields of one camera message needed for its pixels.

    ``compressed``: ``data`` is a JPEG / PNG ... file (``encoding`` is then the message's
    ``format`` text); otherwise ``data`` is ``height`` rows of ``step`` bytes in ``encoding``.
    ``stamp_ns`` is the header (Foxglove: ``timestamp``) stamp, ``None`` if absent.
    """

    stamp_ns: int | None
    encoding: str
    data: bytes | memoryview
    compressed: bool
    width: int = 0
    height: int = 0
    step: int = 0
    bigendian: bool = False


# --------------------------------------------------------------------------- ROS bytes


class _Cursor:
    """Sequential reads of a CDR (aligned, either endianness) or ROS 1 (packed, little) body."""

    def __init__(self, raw: bytes | memoryview, cdr: bool) -> None:
        mv = memoryview(raw)
        if cdr:
            if len(mv) < 4 or mv[0] != 0 or mv[1] > 1:
                raise CorruptFrame("not a CDR message (unknown encapsulation header)")
            self.end = "<" if mv[1] == 1 else ">"
            mv = mv[4:]
        else:
            self.end = "<"
        self.buf, self.pos, self.cdr = mv, 0, cdr

    def _align(self, n: int) -> None:
        if self.cdr:
            self.pos = (self.pos + n - 1) & ~(n - 1)

    def u32(self) -> int:
        self._align(4)
        if self.pos + 4 > len(self.buf):
            raise CorruptFrame("message ends inside a field")
        (v,) = struct.unpack_from(self.end + "I", self.buf, self.pos)
        self.pos += 4
        return int(v)

    def i32(self) -> int:
        v = self.u32()
        return v - (1 << 32) if v >= 1 << 31 else v

    def u8(self) -> int:
        if self.pos >= len(self.buf):
            raise CorruptFrame("message ends inside a field")
        v = self.buf[self.pos]
        self.pos += 1
        return int(v)

    def string(self) -> str:
        n = self.u32()
        if n > _MAX_STRING or self.pos + n > len(self.buf):
            raise CorruptFrame("a string runs past the message")
        b = bytes(self.buf[self.pos : self.pos + n])
        self.pos += n
        if self.cdr and b.endswith(b"\x00"):
            b = b[:-1]
        return b.decode("utf-8", "replace")

    def blob(self) -> memoryview:
        n = self.u32()
        if self.pos + n > len(self.buf):
            raise CorruptFrame(f"pixel data of {n} bytes runs past the message")
        out = self.buf[self.pos : self.pos + n]
        self.pos += n
        return out


def parse_ros_image(raw: bytes | memoryview, canonical_type: str, cdr: bool) -> ImageMsg:
    """A serialised ``sensor_msgs/msg/Image`` or ``CompressedImage`` (``cdr``: ROS 2, else ROS 1).

    Raises:
        CorruptFrame: the bytes are not such a message.
    """
    c = _Cursor(raw, cdr)
    if not cdr:
        c.u32()  # header.seq
    sec, nsec = c.i32(), c.u32()
    c.string()  # frame_id
    stamp = sec * 1_000_000_000 + nsec
    if canonical_type.endswith("/CompressedImage"):
        fmt = c.string()
        return ImageMsg(stamp, fmt, c.blob(), True)
    height, width = c.u32(), c.u32()
    enc = c.string()
    big = bool(c.u8())
    step = c.u32()
    return ImageMsg(stamp, enc, c.blob(), False, width, height, step, big)


# --------------------------------------------------------------------------- decoded objects


def _bytes(v: Any) -> bytes:
    """A bytes field of a decoded message (protobuf bytes, ROS uint8 arrays, JSON base64)."""
    if v is None:
        return b""
    if isinstance(v, (bytes, bytearray, memoryview)):
        return bytes(v)
    if isinstance(v, str):  # Foxglove JSON encoding: bytes fields as base64
        try:
            return base64.b64decode(v, validate=True)
        except ValueError:
            raise CorruptFrame("image data is not base64") from None
    if isinstance(v, np.ndarray):
        return v.astype(np.uint8, copy=False).tobytes()
    return bytes(bytearray(v))


def image_from_object(canonical_type: str, msg: Any) -> ImageMsg:
    """An :class:`ImageMsg` of a decoded camera message: Foxglove ``CompressedImage`` /
    ``RawImage`` (protobuf object or JSON dict), or ROS ``Image`` / ``CompressedImage`` objects."""
    stamp, _ = _header(msg)
    data = _bytes(_g(msg, "data"))
    if canonical_type.endswith("CompressedImage"):
        return ImageMsg(stamp, str(_g(msg, "format") or ""), data, True)
    width, height = int(_g(msg, "width") or 0), int(_g(msg, "height") or 0)
    big = bool(_g(msg, "is_bigendian") or False)
    return ImageMsg(stamp, str(_g(msg, "encoding") or ""), data, False, width, height,
                    int(_g(msg, "step") or 0), big)


# --------------------------------------------------------------------------- pixels

#: bytes per pixel and channel order of the raw encodings converted (names lower-cased;
#: OpenCV-style aliases as ROS' cv_bridge reads them).
RAW_ENCODINGS: dict[str, tuple[int, str]] = {
    "rgb8": (3, "rgb"), "bgr8": (3, "bgr"), "rgba8": (4, "rgb"), "bgra8": (4, "bgr"),
    "mono8": (1, "mono"), "8uc1": (1, "mono"), "mono16": (2, "mono16"), "16uc1": (2, "mono16"),
    "8uc3": (3, "bgr"), "8uc4": (4, "bgr"),
    "bayer_rggb8": (1, "rggb"), "bayer_bggr8": (1, "bggr"), "bayer_gbrg8": (1, "gbrg"),
    "bayer_grbg8": (1, "grbg"), "bayer_rggb16": (2, "rggb"), "bayer_bggr16": (2, "bggr"),
    "bayer_gbrg16": (2, "gbrg"), "bayer_grbg16": (2, "grbg"),
    "yuv422": (2, "uyvy"), "uyvy": (2, "uyvy"), "yuyv": (2, "yuyv"), "yuv422_yuy2": (2, "yuyv"),
}

_COMPRESSED = ("jpeg", "jpg", "png")


def _rows(data: bytes | memoryview, height: int, width: int, bpp: int, step: int) -> np.ndarray:
    """``(height, width * bpp)`` uint8 view of the pixel rows, padding (``step``) dropped."""
    row = width * bpp
    step = step or row
    if width <= 0 or height <= 0 or step < row:
        raise CorruptFrame(f"bad image geometry {width}x{height}, step {step} (row {row} bytes)")
    need = step * (height - 1) + row
    if len(data) < need:
        raise CorruptFrame(f"pixel data has {len(data)} bytes, {width}x{height} needs {need}")
    buf = np.frombuffer(data, dtype=np.uint8, count=need)
    return np.lib.stride_tricks.as_strided(buf, (height, row), (step, 1))


def _to8(a16: np.ndarray) -> np.ndarray:
    """16-bit samples scaled to 8 bits (the full 0..65535 range onto 0..255)."""
    return ((a16.astype(np.uint32) + 128) // 257).astype(np.uint8)


def _samples16(rows: np.ndarray, bigendian: bool) -> np.ndarray:
    dt = np.dtype(">u2" if bigendian else "<u2")
    return np.ascontiguousarray(rows).view(dt)


def _demosaic(m: np.ndarray, pattern: str) -> np.ndarray:
    """Bayer mosaic (8-bit) to RGB: each 2x2 cell's R, mean G and B, on all four pixels."""
    h, w = m.shape
    h2, w2 = h - h % 2, w - w % 2
    if h2 == 0 or w2 == 0:
        raise CorruptFrame(f"a {w}x{h} Bayer image has no whole 2x2 cell")
    at = dict(zip(pattern, ((0, 0), (0, 1), (1, 0), (1, 1)), strict=False))  # r, b: one each
    r0, c0 = at["r"]
    b0, c1 = at["b"]
    g = [p for p, ch in zip(((0, 0), (0, 1), (1, 0), (1, 1)), pattern, strict=True) if ch == "g"]
    sub = m[:h2, :w2].astype(np.uint16)
    red = sub[r0::2, c0::2]
    blue = sub[b0::2, c1::2]
    green = (sub[g[0][0]::2, g[0][1]::2] + sub[g[1][0]::2, g[1][1]::2] + 1) // 2
    rgb = np.stack([red, green, blue], axis=-1).astype(np.uint8)
    out = np.repeat(np.repeat(rgb, 2, axis=0), 2, axis=1)
    if (h2, w2) != (h, w):
        out = np.pad(out, ((0, h - h2), (0, w - w2), (0, 0)), mode="edge")
    return out


def _yuv422(rows: np.ndarray, order: str) -> np.ndarray:
    """Packed 4:2:2 (``uyvy``: U Y0 V Y1; ``yuyv``: Y0 U Y1 V) to RGB: BT.601 studio swing
    (Y 16..235), as OpenCV (and so ``cv_bridge``) converts it."""
    h, n = rows.shape
    w = n // 2
    q = np.ascontiguousarray(rows[:, : (w // 2) * 4]).reshape(h, -1, 4).astype(np.float32)
    if order == "uyvy":
        u, y0, v, y1 = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    else:
        y0, u, y1, v = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    y = 1.164 * (np.stack([y0, y1], axis=-1).reshape(h, -1) - 16.0)
    u = np.repeat(u, 2, axis=1) - 128.0
    v = np.repeat(v, 2, axis=1) - 128.0
    rgb = np.stack([y + 1.596 * v, y - 0.392 * u - 0.813 * v, y + 2.017 * u], axis=-1)
    return np.clip(np.rint(rgb), 0, 255).astype(np.uint8)


def raw_to_rgb(data: bytes | memoryview, width: int, height: int, encoding: str, step: int = 0,
               bigendian: bool = False) -> np.ndarray:
    """Raw pixel rows to ``(height, width, 3)`` uint8 RGB.

    Grey (``mono8``, ``mono16`` scaled to 8 bits) is repeated on three channels; alpha is
    dropped; Bayer mosaics are demosaiced per 2x2 cell; ``yuv422`` (UYVY) and ``yuyv`` convert
    with BT.601 (studio swing). ``step`` = 0 means rows without padding.

    Raises:
        UnknownEncoding: ``encoding`` is not in :data:`RAW_ENCODINGS`.
        CorruptFrame: the data is shorter than ``height`` rows of ``step`` bytes, or the
            geometry is nonsense.
    """
    spec = RAW_ENCODINGS.get(encoding.strip().lower())
    if spec is None:
        raise UnknownEncoding(f"raw image encoding {encoding!r}")
    bpp, kind = spec
    rows = _rows(data, height, width, bpp, step)
    if kind in ("uyvy", "yuyv"):
        return _yuv422(rows, kind)
    if bpp == 2:
        rows = _to8(_samples16(rows, bigendian)).reshape(height, width)
        bpp = 1
    px = rows.reshape(height, width, bpp)
    if kind in ("mono", "mono16"):
        return np.repeat(px, 3, axis=2)
    if kind in ("rgb", "bgr"):
        out = px[:, :, :3]
        return np.ascontiguousarray(out[:, :, ::-1] if kind == "bgr" else out)
    return _demosaic(px[:, :, 0], kind)


def to_rgb(msg: ImageMsg) -> np.ndarray:
    """The pixels of one camera message, ``(H, W, 3)`` uint8 RGB.

    Raises:
        UnknownEncoding: a raw encoding not in :data:`RAW_ENCODINGS`, or a compressed format
            that names neither JPEG nor PNG and whose bytes are no image either.
        CorruptFrame: the data does not decode.
    """
    if msg.compressed:
        try:
            return decode_image(bytes(msg.data))
        except ValueError as err:
            fmt = msg.encoding.lower()
            if fmt and not any(k in fmt for k in _COMPRESSED):
                raise UnknownEncoding(f"compressed format {msg.encoding!r}") from None
            raise CorruptFrame(str(err)) from None
    return raw_to_rgb(msg.data, msg.width, msg.height, msg.encoding, msg.step, msg.bigendian)
