"""Pixels: the one place images are decoded, resized and encoded (Pillow).

A dataset stores each row's camera frame as encoded bytes in a column of type
:data:`IMAGE_STRUCT` (``struct<bytes: binary, path: string>``), which Hugging Face ``datasets``
opens as its ``Image`` feature. :func:`materialise` is the single function that turns a decoded
frame into those bytes, used by ``make-dataset --images`` and by ``drive`` for the live frame, so
the model sees the logged and the live camera through the same resize and encoding.

Arrays are ``(H, W, 3)`` ``uint8`` RGB; sizes are given as ``(width, height)`` like Pillow.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from typing import Any

import numpy as np
import pyarrow as pa

from anchortools.defaults import DEFAULT_IMAGE_QUALITY, DEFAULT_IMAGE_SIZE, IMAGE_ENCODINGS

__all__ = [
    "IMAGE_FORMATS",
    "IMAGE_STRUCT",
    "ImageSpec",
    "blank",
    "decode_image",
    "encode_image",
    "materialise",
    "parse_crop",
    "parse_size",
    "resize",
]

#: Arrow type of an encoded image cell (Hugging Face ``datasets``' ``Image`` feature).
IMAGE_STRUCT = pa.struct([pa.field("bytes", pa.binary()), pa.field("path", pa.string())])
#: Encodings a dataset may store its images in.
IMAGE_FORMATS = IMAGE_ENCODINGS


def parse_size(text: str) -> tuple[int, int]:
    """``"224x224"`` -> ``(224, 224)`` (width, height); each side 8 .. 4096 pixels."""
    parts = text.lower().replace("×", "x").split("x")
    try:
        w, h = (int(p) for p in parts)
    except ValueError:
        raise ValueError(f"image size {text!r} is not WIDTHxHEIGHT (e.g. 224x224)") from None
    if not (8 <= w <= 4096 and 8 <= h <= 4096):
        raise ValueError(f"image size {text!r}: each side must be 8 to 4096 pixels")
    return w, h


def parse_crop(text: str) -> tuple[float, float, float, float]:
    """``"left,top,right,bottom"`` as fractions of the frame (0..1), e.g. ``0,0.25,1,1``."""
    try:
        vals = tuple(float(p) for p in text.split(","))
    except ValueError:
        raise ValueError(f"crop {text!r} is not four fractions LEFT,TOP,RIGHT,BOTTOM") from None
    if len(vals) != 4:
        raise ValueError(f"crop {text!r} is not four fractions LEFT,TOP,RIGHT,BOTTOM")
    left, top, right, bottom = vals
    if not (0.0 <= left < right <= 1.0 and 0.0 <= top < bottom <= 1.0):
        raise ValueError(f"crop {text!r}: need 0 <= left < right <= 1 and 0 <= top < bottom <= 1")
    return left, top, right, bottom


#: The stored frame size of :class:`ImageSpec` by default (``make-dataset --image-size``'s).
_DEFAULT_SIZE = parse_size(DEFAULT_IMAGE_SIZE)


def _as_rgb(arr: np.ndarray) -> np.ndarray:
    a = np.asarray(arr)
    if a.ndim == 2:
        a = np.repeat(a[:, :, None], 3, axis=2)
    if a.ndim != 3 or a.shape[2] not in (3, 4):
        raise ValueError(f"an image must be (H, W), (H, W, 3) or (H, W, 4), got {a.shape}")
    if a.shape[2] == 4:
        a = a[:, :, :3]
    if a.dtype != np.uint8:
        raise ValueError(f"an image must be uint8, got {a.dtype}")
    return np.ascontiguousarray(a)


def decode_image(data: bytes) -> np.ndarray:
    """Decode JPEG / PNG (anything Pillow reads) bytes to ``(H, W, 3)`` uint8 RGB.

    Raises:
        ValueError: the bytes are not a readable image (truncated, corrupt, unknown format).
    """
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(io.BytesIO(data)) as im:
            im.load()
            return np.asarray(im.convert("RGB"), dtype=np.uint8)
    except (UnidentifiedImageError, OSError, SyntaxError) as e:
        raise ValueError(f"not a readable image ({e})") from None


def encode_image(arr: np.ndarray, fmt: str = "jpeg", quality: int = 90) -> bytes:
    """Encode ``(H, W[, 3])`` uint8 pixels as JPEG (``quality``) or PNG bytes."""
    from PIL import Image

    if fmt not in IMAGE_FORMATS:
        raise ValueError(f"unknown image format {fmt!r} (one of {', '.join(IMAGE_FORMATS)})")
    buf = io.BytesIO()
    im = Image.fromarray(_as_rgb(arr), "RGB")
    if fmt == "jpeg":
        im.save(buf, format="JPEG", quality=int(quality))
    else:
        im.save(buf, format="PNG")
    return buf.getvalue()


def resize(
    arr: np.ndarray, size: tuple[int, int],
    crop: tuple[float, float, float, float] | None = None,
) -> np.ndarray:
    """Crop (fractions ``left, top, right, bottom``) then resize to ``size`` = (width, height),
    bilinear with antialiasing; a no-op copy when nothing changes."""
    from PIL import Image

    a = _as_rgb(arr)
    h, w = a.shape[:2]
    if crop is not None:
        left, top, right, bottom = crop
        x0, x1 = round(left * w), max(round(left * w) + 1, round(right * w))
        y0, y1 = round(top * h), max(round(top * h) + 1, round(bottom * h))
        a = a[y0:y1, x0:x1]
    if (a.shape[1], a.shape[0]) == tuple(size):
        return np.array(a, copy=True)
    im = Image.fromarray(np.ascontiguousarray(a), "RGB").resize(
        (int(size[0]), int(size[1])), Image.Resampling.BILINEAR, reducing_gap=None)
    return np.asarray(im, dtype=np.uint8)


def blank(size: tuple[int, int]) -> np.ndarray:
    """A black ``(H, W, 3)`` frame of ``size`` = (width, height) (``--on-missing-image blank``)."""
    w, h = size
    return np.zeros((h, w, 3), dtype=np.uint8)


@dataclass(frozen=True)
class ImageSpec:
    """How a dataset's frames are materialised (recorded in ``info.json`` under ``images``).

    Attributes:
        size: (width, height) in pixels after the crop.
        crop: fractions ``left, top, right, bottom`` of the source frame, or None.
        format: ``jpeg`` or ``png``.
        quality: the JPEG quality.
    """

    size: tuple[int, int] = _DEFAULT_SIZE
    crop: tuple[float, float, float, float] | None = None
    format: str = IMAGE_ENCODINGS[0]
    quality: int = DEFAULT_IMAGE_QUALITY

    def as_dict(self) -> dict[str, object]:
        return {"size": list(self.size), "crop": None if self.crop is None else list(self.crop),
                "format": self.format, "quality": self.quality}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ImageSpec:
        size = d.get("size") or list(_DEFAULT_SIZE)
        crop = d.get("crop")
        return cls(size=(int(size[0]), int(size[1])),
                   crop=None if crop is None else (float(crop[0]), float(crop[1]),
                                                   float(crop[2]), float(crop[3])),
                   format=str(d.get("format", IMAGE_ENCODINGS[0])),
                   quality=int(d.get("quality", DEFAULT_IMAGE_QUALITY)))


def materialise(arr: np.ndarray, spec: ImageSpec) -> bytes:
    """A decoded frame as the bytes a dataset row (or ``drive``'s live row) stores."""
    return encode_image(resize(arr, spec.size, spec.crop), spec.format, spec.quality)
