"""anchortools.images: the one decode / resize / encode path for frames."""

from __future__ import annotations

import numpy as np
import pytest

from anchortools.images import (
    IMAGE_STRUCT,
    ImageSpec,
    blank,
    decode_image,
    encode_image,
    materialise,
    parse_crop,
    parse_size,
    resize,
)


def _gradient(h: int = 60, w: int = 80) -> np.ndarray:
    y, x = np.mgrid[0:h, 0:w]
    return np.stack([x * 3 % 256, y * 4 % 256, (x + y) % 256], axis=2).astype(np.uint8)


def test_png_round_trip_is_exact() -> None:
    img = _gradient()
    assert np.array_equal(decode_image(encode_image(img, "png")), img)


def test_jpeg_round_trip_is_close() -> None:
    img = _gradient()
    out = decode_image(encode_image(img, "jpeg", quality=95))
    assert out.shape == img.shape
    assert np.abs(out.astype(int) - img.astype(int)).mean() < 4.0


def test_grey_and_rgba_become_rgb() -> None:
    grey = _gradient()[:, :, 0]
    out = decode_image(encode_image(grey, "png"))
    assert out.shape == (*grey.shape, 3)
    assert np.array_equal(out[:, :, 1], grey)


def test_corrupt_bytes_raise_value_error() -> None:
    data = encode_image(_gradient(), "jpeg")
    with pytest.raises(ValueError, match="not a readable image"):
        decode_image(b"\x00garbage" * 10)
    with pytest.raises(ValueError, match="not a readable image"):
        decode_image(data[: len(data) // 3])


def test_resize_and_crop_select_the_region() -> None:
    img = np.zeros((100, 200, 3), np.uint8)
    img[:, 100:] = 255  # right half white
    right = resize(img, (32, 16), crop=(0.5, 0.0, 1.0, 1.0))
    assert right.shape == (16, 32, 3)
    assert right.min() == 255
    whole = resize(img, (40, 20))
    assert whole[:, :15].max() == 0 and whole[:, 25:].min() == 255


def test_parse_size_and_crop() -> None:
    assert parse_size("224x128") == (224, 128)
    for bad in ("224", "ax3", "4x4", "10000x10"):
        with pytest.raises(ValueError):
            parse_size(bad)
    assert parse_crop("0,0.25,1,1") == (0.0, 0.25, 1.0, 1.0)
    for bad in ("0,0,1", "0.5,0,0.4,1", "a,b,c,d"):
        with pytest.raises(ValueError):
            parse_crop(bad)


def test_materialise_matches_its_parts_and_spec_round_trips() -> None:
    spec = ImageSpec(size=(48, 24), crop=(0.0, 0.5, 1.0, 1.0), format="png")
    img = _gradient()
    got = decode_image(materialise(img, spec))
    assert np.array_equal(got, resize(img, (48, 24), crop=(0.0, 0.5, 1.0, 1.0)))
    assert ImageSpec.from_dict(spec.as_dict()) == spec
    assert blank((8, 6)).shape == (6, 8, 3)
    assert IMAGE_STRUCT.names == ["bytes", "path"]
