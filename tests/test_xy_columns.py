"""The (x, y) column helpers of :mod:`anchortools.schema`: nested ``(points, 2)`` fixed-size
lists written from numpy and read back as numpy, without copies where Arrow allows it."""

from __future__ import annotations

import pickle

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from anchortools.schema import (
    is_point_type,
    is_xy_type,
    point_array,
    point_field,
    xy_array,
    xy_field,
    xy_numpy,
    xy_type,
)


def _values(n: int, points: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(n, points, 2)).astype(np.float32)


def test_round_trip_keeps_every_value_in_row_major_order(tmp_path) -> None:
    v = _values(7, 5)
    col = xy_array(v)
    assert col.type == xy_type(5)
    assert (col.type.list_size, col.type.value_type.list_size) == (5, 2)
    assert col.type.value_type.value_type == pa.float32()
    # a pickled type (what worker processes send back) is the same type
    assert pickle.loads(pickle.dumps(col)).type == col.type
    assert is_xy_type(col.type, 5) and not is_xy_type(col.type, 4)
    # row i, point t is [x, y]: Arrow's own nested lists, compared in Python
    assert col.to_pylist() == [[[float(x), float(y)] for x, y in row] for row in v]
    np.testing.assert_array_equal(xy_numpy(col), v)
    # through a Parquet file (the field's metadata survives the round trip)
    field = xy_field("future", 5)
    pq.write_table(pa.table([col], schema=pa.schema([field])), tmp_path / "t.parquet")
    back = pq.read_table(tmp_path / "t.parquet")
    assert back.schema.field("future").metadata == field.metadata
    assert is_xy_type(back.schema.field("future").type, 5)
    np.testing.assert_array_equal(xy_numpy(back.column("future")), v)


def test_one_chunk_without_nulls_is_a_view_of_the_arrow_buffer() -> None:
    v = _values(1000, 10)
    col = xy_array(v)
    a, b = xy_numpy(col), xy_numpy(col)
    assert np.shares_memory(a, b) and not a.flags.writeable  # no copy: the Arrow buffer
    leaf = col.values.values.to_numpy()
    assert np.shares_memory(a, leaf)
    np.testing.assert_array_equal(a, v)
    # float64 values (another writer's file) come back as float32
    wide = pa.FixedSizeListArray.from_arrays(
        pa.FixedSizeListArray.from_arrays(pa.array(v.ravel().astype(np.float64)), 2), 10)
    assert is_xy_type(wide.type, 10)
    np.testing.assert_array_equal(xy_numpy(wide), v)


def test_slices_chunks_and_nulls() -> None:
    v = _values(20, 3, seed=1)
    mask = np.zeros(20, bool)
    mask[[2, 11]] = True
    col = xy_array(v, mask=mask)
    got = xy_numpy(col)
    assert np.isnan(got[mask]).all()
    np.testing.assert_array_equal(got[~mask], v[~mask])
    # a slice starts at its own offset (null rows before it included)
    np.testing.assert_array_equal(xy_numpy(col.slice(5, 10))[~mask[5:15]], v[5:15][~mask[5:15]])
    np.testing.assert_array_equal(xy_numpy(xy_array(v).slice(13, 4)), v[13:17])
    chunked = pa.chunked_array([xy_array(v[:8]), xy_array(v[8:])])
    np.testing.assert_array_equal(xy_numpy(chunked), v)
    assert xy_numpy(pa.chunked_array([], xy_type(3))).shape == (0, 3, 2)
    # a null point inside a row, and a null value, read as NaN
    inner = pa.array([[1.0, 2.0], None, [5.0, None]], pa.list_(pa.float32(), 2))
    one = pa.FixedSizeListArray.from_arrays(inner, type=xy_type(3))
    np.testing.assert_array_equal(xy_numpy(one)[0], [[1, 2], [np.nan, np.nan], [5, np.nan]])


def test_points_and_refusals() -> None:
    p = point_array(np.array([[1.0, -2.0], [3.0, 4.0]]))
    assert is_point_type(p.type) and not is_xy_type(p.type)
    assert p.to_pylist() == [[1.0, -2.0], [3.0, 4.0]]
    meta = point_field("target_point", "carla").metadata
    assert meta[b"shape"] == b"[2]" and meta[b"frame"] == b"ego at t0, CARLA: x forward, y right"
    assert xy_field("path", 20).metadata[b"shape"] == b"[20, 2]"
    flat = pa.FixedSizeListArray.from_arrays(pa.array(np.zeros(20, np.float32)), 20)
    assert not is_xy_type(flat.type)  # format 1's flat list
    with pytest.raises(TypeError, match="not an xy column"):
        xy_numpy(flat)
    with pytest.raises(ValueError, match=r"\(rows, points, 2\)"):
        xy_array(np.zeros((3, 20)))
    with pytest.raises(ValueError, match="at least one point"):
        xy_type(0)
