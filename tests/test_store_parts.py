"""How every stage finds a store table's part files (``store.table_parts`` / ``table_logs``),
and the one rule for a log's parts: any number, read in file-name order."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from anchortools import store
from anchortools.anchors.io import read_futures
from anchortools.dataset.inputs import log_partitions, sample_groups
from anchortools.errors import InputError
from anchortools.normalize import normalize
from anchortools.testing.stores import write_synthetic_stores


def _part(path: Path, rows: list[dict]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(rows), path)
    return path


def test_table_parts_order_and_hidden_files(tmp_path: Path) -> None:
    t = tmp_path / "s" / "samples"
    names = ["log_id=b/part-10.parquet", "log_id=b/part-2.parquet", "log_id=a/part-0.parquet",
             "log_id=a/sub/part-1.parquet"]
    for i, n in enumerate(names):
        _part(t / n, [{"log_id": n[7], "v": i}])
    # not parts: a writer's temporary file, hidden folders, _SUCCESS / _metadata, other suffixes
    for n in ["log_id=a/.part-3.parquet.tmp-1", "log_id=a/.part-3.parquet",
              ".tmp-9/log_id=c/part-0.parquet", "_metadata/part-0.parquet",
              "log_id=a/_common.parquet", "log_id=a/notes.txt"]:
        _part(t / n, [{"log_id": "x", "v": -1}])
    got = [p.relative_to(t).as_posix() for p in store.table_parts(tmp_path / "s", "samples")]
    assert got == ["log_id=a/part-0.parquet", "log_id=a/sub/part-1.parquet",
                   "log_id=b/part-2.parquet", "log_id=b/part-10.parquet"]
    groups = store.table_logs(tmp_path / "s", "samples")
    assert list(groups) == ["a", "b"]
    assert [p.name for p in groups["b"]] == ["part-2.parquet", "part-10.parquet"]
    # every stage sees the same files
    assert sample_groups(tmp_path / "s") == groups
    assert log_partitions(tmp_path / "s", "samples") == groups
    table = store.read_table(tmp_path / "s", "samples")
    assert table.column("v").to_pylist() == [2, 3, 1, 0]  # file order, no hidden file's rows


def test_table_parts_missing_or_empty_table(tmp_path: Path) -> None:
    s = tmp_path / "s"
    s.mkdir()
    for setup, words in [(lambda: None, "has no 'poses' table"),
                         (lambda: (s / "poses" / "log_id=a").mkdir(parents=True),
                          "holds no part file"),
                         (lambda: _part(s / "poses" / "log_id=a" / ".part-0.parquet",
                                        [{"log_id": "a"}]), "holds no part file")]:
        setup()
        with pytest.raises(InputError) as err:
            store.table_parts(s, "poses")
        msg = str(err.value)
        assert msg.startswith(f"{s / 'poses'}: ") and words in msg and "\n" not in msg
        assert store.table_parts(s, "poses", optional=True) == []
        assert store.table_logs(s, "poses", optional=True) == {}
    (s / "agents").write_text("")
    with pytest.raises(InputError, match="is a file"):
        store.table_parts(s, "agents", optional=True)


def test_table_logs_part_outside_partitions(tmp_path: Path) -> None:
    s = tmp_path / "s"
    _part(s / "samples" / "part-0.parquet", [{"log_id": "q", "v": 0}, {"log_id": "q", "v": 1}])
    _part(s / "samples" / "log_id=p" / "part-0.parquet", [{"log_id": "p", "v": 2}])
    groups = store.table_logs(s, "samples")
    assert {k: [p.relative_to(s).as_posix() for p in v] for k, v in groups.items()} == {
        "p": ["samples/log_id=p/part-0.parquet"], "q": ["samples/part-0.parquet"]}
    _part(s / "samples" / "part-1.parquet", [{"log_id": "q"}, {"log_id": "r"}])
    with pytest.raises(InputError, match=r"part-1.parquet: .*must hold one log, holds 2"):
        store.table_logs(s, "samples")


def _split_parts(folder: Path, pieces: int) -> list[Path]:
    """Rewrite the one part of a partition ``folder`` as ``pieces`` parts (``part-0`` ...,
    consecutive rows), removing the original."""
    (orig,) = folder.glob("*.parquet")
    table = pq.read_table(orig, partitioning=None)
    orig.unlink()
    bounds = np.linspace(0, table.num_rows, pieces + 1).astype(int)
    out = []
    for i in range(pieces):
        path = folder / f"part-{i}.parquet"
        pq.write_table(table.slice(bounds[i], bounds[i + 1] - bounds[i]), path)
        out.append(path)
    return out


def test_normalize_reads_every_part_of_a_log(tmp_path: Path) -> None:
    """A log whose poses are 11 part files normalizes to the same samples as the log in one
    (``part-10`` read after ``part-9``: read in name order it would be unsorted)."""
    write_synthetic_stores(tmp_path / "one", n_logs=3, with_agents=False)
    shutil.copytree(tmp_path / "one" / "logs", tmp_path / "many")
    parts = _split_parts(tmp_path / "many" / "poses" / "log_id=log001", 11)
    # a writer's leftover beside the parts is no part
    pq.write_table(pq.read_table(parts[0]), parts[0].parent / ".part-11.parquet")
    m1 = normalize(tmp_path / "one" / "logs", tmp_path / "s1", progress=False)
    m2 = normalize(tmp_path / "many", tmp_path / "s2", progress=False)
    a = store.read_table(tmp_path / "s1", "samples")
    b = store.read_table(tmp_path / "s2", "samples")
    assert a.num_rows > 0 and a.equals(b)
    assert m1["counts"] == m2["counts"] and m1["logs"] == m2["logs"]
    assert m1["split"]["logs"] == m2["split"]["logs"]
    # the manifest names the partition folder and hashes its parts, in order
    entry = m2["inputs"]["poses"]["log001"]
    assert entry["path"] == "poses/log_id=log001"
    assert entry["sha256"] == store.parts_sha256(parts[0].parent, parts)
    assert entry["sha256"] != store.file_sha256(parts[0].parent)  # the leftover is not hashed
    assert m2["inputs"]["poses"]["log000"] == m1["inputs"]["poses"]["log000"]
    # later stages read the multi-part sample store as they read the single-part one
    _split_parts(tmp_path / "s2" / "samples" / "log_id=log001", 2)
    fa, fb = read_futures(tmp_path / "s1"), read_futures(tmp_path / "s2")
    np.testing.assert_array_equal(fa.traj, fb.traj)
    assert list(fa.sample_ids) == list(fb.sample_ids)


def test_normalize_refuses_parts_out_of_time_order(tmp_path: Path) -> None:
    write_synthetic_stores(tmp_path / "one", n_logs=1, with_agents=False)
    logs = tmp_path / "one" / "logs"
    parts = _split_parts(logs / "poses" / "log_id=log000", 2)
    # swap the two parts' names: read in name order, the log's rows go back in time
    tmp = parts[0].with_name("swap.parquet")
    parts[0].rename(tmp)
    parts[1].rename(parts[0])
    tmp.rename(parts[1])
    with pytest.raises(InputError) as err:
        normalize(logs, tmp_path / "s", progress=False)
    assert str(err.value).startswith(str(logs / "poses" / "log_id=log000"))
    assert not (tmp_path / "s").exists()


def test_normalize_refuses_a_part_whose_columns_differ(tmp_path: Path) -> None:
    write_synthetic_stores(tmp_path / "one", n_logs=1, with_agents=False)
    logs = tmp_path / "one" / "logs"
    parts = _split_parts(logs / "poses" / "log_id=log000", 2)
    pq.write_table(pq.read_table(parts[1]).drop_columns(["speed"]), parts[1])
    with pytest.raises(InputError) as err:
        normalize(logs, tmp_path / "s", progress=False)
    assert str(err.value).startswith(f"{parts[1]}: its columns differ from those of {parts[0]}")
