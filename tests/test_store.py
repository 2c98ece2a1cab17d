"""Atomic output folders, manifests and their version check."""

from __future__ import annotations

import json

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from anchortools.cli.main import app
from anchortools.errors import CompatibilityError, InputError
from anchortools.schema import FORMAT_VERSION
from anchortools.store import OutputDir, read_manifest, safe_id, write_manifest
from anchortools.testing.futures import ego_futures, write_sample_store


def test_failed_stage_leaves_nothing(tmp_path) -> None:
    out = tmp_path / "store"
    with pytest.raises(RuntimeError), OutputDir(out) as tmp:
        (tmp / "half.parquet").write_bytes(b"x")
        raise RuntimeError("boom")
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []


def test_overwrite_replaces_and_refuses_without_flag(tmp_path) -> None:
    out = tmp_path / "store"
    with OutputDir(out) as tmp:
        write_manifest(tmp, "log_store", counts={"logs": 1})
    with pytest.raises(InputError, match="exists and is not empty"):
        OutputDir(out)
    with OutputDir(out, overwrite=True) as tmp:
        write_manifest(tmp, "log_store", counts={"logs": 2})
    assert read_manifest(out, "log_store")["counts"] == {"logs": 2}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["store"]


def test_unknown_version_is_refused_naming_both(tmp_path) -> None:
    (tmp_path / "manifest.json").write_text(json.dumps({"format_version": 99, "kind": "x"}))
    with pytest.raises(CompatibilityError,
                       match=rf"format_version 99.*reads format_version {FORMAT_VERSION}\)$"):
        read_manifest(tmp_path)
    with pytest.raises(InputError, match=r"no manifest\.json"):
        read_manifest(tmp_path / "nope")


def _as_format_1(folder) -> None:
    """Rewrite a sample store as format 1 wrote it: flat ``x0, y0, x1, y1, ...`` geometry
    lists and ``format_version`` 1 in the manifest."""
    for f in (folder / "samples").rglob("*.parquet"):
        t = pq.read_table(f, partitioning=None)
        for name in ("history", "future", "path"):
            i = t.schema.get_field_index(name)
            col = t.column(i).combine_chunks()
            flat = pa.FixedSizeListArray.from_arrays(col.flatten().flatten(),
                                                     2 * col.type.list_size)
            t = t.set_column(i, name, flat)
        pq.write_table(t, f)
    man = json.loads((folder / "manifest.json").read_text())
    man["format_version"] = 1
    (folder / "manifest.json").write_text(json.dumps(man))


def test_a_format_1_folder_is_refused_with_a_rebuild_line(tmp_path) -> None:
    """A folder of the previous format (flat trajectory lists) is refused in one line that
    names its manifest, says it is older, and says which command rebuilds it; exit 2, no
    output, and the same for a newer store a stage reads beside it."""
    assert FORMAT_VERSION == 2
    samples = write_sample_store(tmp_path / "samples", ego_futures(60, seed=0))
    runner = CliRunner()
    ok = runner.invoke(app, ["build-codebook", str(samples), "-o", str(tmp_path / "cb"),
                             "-k", "4", "--n-init", "1"])
    assert ok.exit_code == 0, ok.output
    _as_format_1(samples)
    for args, path, cmd in [
        (["build-codebook", str(samples), "-o", str(tmp_path / "out"), "-k", "4"],
         samples / "manifest.json", "normalize"),
        (["soft-targets", str(samples), "--codebook", str(tmp_path / "cb"), "-o",
          str(tmp_path / "out")], samples / "manifest.json", "normalize"),
    ]:
        res = runner.invoke(app, args)
        err = res.stderr.strip().splitlines()
        assert res.exit_code == 2, res.output
        assert len(err) == 1 and "Traceback" not in res.output, err
        assert err[0] == (f"error: {path}: format_version 1 is older than this anchortools "
                          "(it reads format_version 2: trajectories are nested (T, 2) lists "
                          f"since 2); rebuild the folder with anchortools {cmd}"), err[0]
        assert not (tmp_path / "out").exists()
    # the codebook's own manifest of format 1 names its own command
    cman = tmp_path / "cb" / "manifest.json"
    cman.write_text(json.dumps({**json.loads(cman.read_text()), "format_version": 1}))
    fresh = write_sample_store(tmp_path / "fresh", ego_futures(60, seed=1))
    res = runner.invoke(app, ["soft-targets", str(fresh), "--codebook", str(tmp_path / "cb"),
                              "-o", str(tmp_path / "out")])
    assert res.exit_code == 2, res.output
    assert res.stderr.strip().endswith("rebuild the folder with anchortools build-codebook")
    assert str(cman) in res.stderr and not (tmp_path / "out").exists()
    # the refused folder still holds its flat format-1 column (nothing rewrote it)
    f = next((samples / "samples").rglob("*.parquet"))
    assert pq.read_schema(f).field("future").type == pa.list_(pa.float32(), 20)


def test_safe_id() -> None:
    assert (
        safe_id("b0c9d2329ad1606b|2018-08-02--08-34-47/40")
        == "b0c9d2329ad1606b_2018-08-02--08-34-47_40"
    )
    assert safe_id("..") == "log"


def test_numpy_arrow_buffers_round_trip() -> None:
    import numpy as np
    import pyarrow as pa

    from anchortools.store import arrow_from_numpy, arrow_strings, numpy_from_arrow

    for dtype in (np.int8, np.int16, np.int32, np.int64, np.uint16, np.float32, np.float64):
        a = (np.arange(11) * 3 - 7).astype(dtype)
        arr = arrow_from_numpy(a)
        assert arr.type == pa.from_numpy_dtype(dtype) and arr.to_pylist() == a.tolist()
        np.testing.assert_array_equal(numpy_from_arrow(arr), a)
        # a slice keeps its offset; chunks are joined in order
        np.testing.assert_array_equal(numpy_from_arrow(arr.slice(3, 5)), a[3:8])
        chunked = pa.chunked_array([arr.slice(0, 4), arr.slice(6)])
        np.testing.assert_array_equal(numpy_from_arrow(chunked), np.r_[a[:4], a[6:]])
    assert numpy_from_arrow(pa.chunked_array([], pa.float32())).dtype == np.float32
    assert len(numpy_from_arrow(arrow_from_numpy(np.zeros(0, np.int16)))) == 0
    # strided input is copied contiguous, a 2-D or object array refused
    np.testing.assert_array_equal(numpy_from_arrow(arrow_from_numpy(np.arange(10)[::3])),
                                  [0, 3, 6, 9])
    with pytest.raises(TypeError):
        arrow_from_numpy(np.zeros((2, 2)))
    # nulls and other types fall back to pyarrow's own conversion
    with_null = pa.array([1.0, None, 3.0], pa.float64())
    assert np.isnan(numpy_from_arrow(with_null)[1])
    assert numpy_from_arrow(pa.array(["a", "b"])).tolist() == ["a", "b"]
    words = ["log000", "", "héllo", "x" * 300]
    assert arrow_strings(words).to_pylist() == words and arrow_strings([]).to_pylist() == []


def test_read_and_write_partitions_without_pandas(tmp_path) -> None:
    """The Parquet path of the stages (write a partition, read it back, move columns to numpy)
    never imports pandas: pyarrow's conversions would, at 0.3-0.4 s a process."""
    import subprocess
    import sys

    code = f"""
import sys
import numpy as np, pyarrow as pa
from anchortools.store import (arrow_from_numpy, arrow_strings, numpy_from_arrow,
                               read_parquet, write_partition)
t = pa.table({{"sample_id": arrow_strings(["a", "b", "c"]),
               "v": arrow_from_numpy(np.array([1.5, 2.5, 3.5], np.float32))}})
p = write_partition({str(tmp_path)!r}, "t", "log1", t)
back = read_parquet(p, ["sample_id", "v", "log_id"])
assert back.column("log_id").type == pa.string(), back.schema
assert numpy_from_arrow(back.column("v")).tolist() == [1.5, 2.5, 3.5]
assert back.column("sample_id").to_pylist() == ["a", "b", "c"]
print("pandas" in sys.modules)
"""
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "False"
