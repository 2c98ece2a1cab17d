"""The log store's tables are built from Arrow buffers (no ``pa.array``, which imports pandas):
the same arrays and Parquet bytes as ``pa.array``, and an ingest that never imports pandas."""

from __future__ import annotations

import io
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from anchortools.ingest import pipeline as P
from anchortools.store import arrow_strings

REPO = Path(__file__).resolve().parents[1]


def _parquet(arr: pa.Array) -> bytes:
    sink = io.BytesIO()
    pq.write_table(pa.table({"c": arr}), sink, compression="zstd")
    return sink.getvalue()


def test_numeric_arrays_equal_pa_array() -> None:
    rng = np.random.default_rng(3)
    for dtype in ("int32", "int64", "float32", "float64"):
        v = (rng.normal(size=517) * 1000).astype(dtype)
        ref = pa.array(v, pa.from_numpy_dtype(np.dtype(dtype)))
        got = P._numeric(v, dtype)
        assert got.equals(ref) and got.null_count == 0
        assert _parquet(got) == _parquet(ref)
    v = rng.normal(size=1001).astype(np.float32)
    v[::7] = np.nan
    v[5] = np.inf
    mask = ~np.isfinite(v)
    ref = pa.array(v, pa.float32(), mask=mask)
    got = P._numeric(v, "float32", mask=mask)
    assert got.null_count == int(mask.sum()) == ref.null_count
    assert got.equals(ref) and _parquet(got) == _parquet(ref)
    assert got.to_pylist() == ref.to_pylist()
    # a float64 NaN without a mask stays a value, as with pa.array
    nan = np.array([1.0, np.nan])
    assert P._numeric(nan, "float64").null_count == 0
    np.testing.assert_array_equal(P._numeric(nan, "float64").to_numpy(), nan)
    assert _parquet(P._numeric(nan, "float64")) == _parquet(pa.array(nan))
    assert P._numeric(np.zeros(0), "float64").equals(pa.array(np.zeros(0)))


def test_string_arrays_equal_pa_array() -> None:
    values = ["cam_front", "ünïcode ✓", "", "a" * 300, "cam_front"]
    assert arrow_strings(values).equals(pa.array(values, pa.string()))
    assert _parquet(arrow_strings(values)) == _parquet(pa.array(values, pa.string()))
    assert arrow_strings([]).equals(pa.array([], pa.string()))
    for s, n in (("log-1", 1000), ("ø", 3), ("x", 0), ("", 4)):
        assert P._repeated(s, n).equals(pa.array([s] * n, pa.string())), (s, n)


def test_ingest_does_not_import_pandas(shared_data: Path, tmp_path: Path) -> None:
    code = (
        "import sys\n"
        "from anchortools.ingest.pipeline import ingest\n"
        f"ingest([{str(shared_data / 'evo' / 'nav2_turtlebot.mcap')!r}], "
        f"{str(tmp_path / 'out')!r}, progress=False)\n"
        "print('pandas' in sys.modules)\n"
    )
    res = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True,
                         env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"})
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "False"
    assert any((tmp_path / "out" / "poses").rglob("*.parquet"))
