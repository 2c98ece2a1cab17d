"""Read a sample store's ego futures as a ``(N, T, 2)`` float32 array (plus sample ids).

The sample store is ``normalize``'s output: ``manifest.json`` (kind ``"samples"``, with a
``spec`` ``{"steps": T, "dt": ..., "history_steps": H, "path_points": P, ...}``) and
``samples/log_id=ID/part-N.parquet`` files whose ``future`` column is a fixed-size list of
``T`` fixed-size lists of 2 float32 (shape ``(T, 2)``; ego frame, t0 excluded).
"""

from __future__ import annotations

import concurrent.futures as cf
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from anchortools.errors import InputError
from anchortools.schema import is_xy_type, xy_numpy
from anchortools.store import file_sha256, read_manifest, read_parquet, table_parts

__all__ = [
    "FIT_SPLITS",
    "FutureTable",
    "Futures",
    "check_spec_match",
    "fit_selection",
    "iter_future_chunks",
    "read_future_table",
    "read_futures",
    "sample_files",
    "samples_spec",
    "store_inputs",
]


#: Sample files read at once by :func:`read_futures`.
READ_THREADS = 4


@dataclass
class Futures:
    """The futures of a sample store.

    Attributes:
        traj: ``(N, T, 2)`` float32, ego frame (x forward, y left), metres.
        sample_ids: ``(N,)`` object array of ``sample_id`` strings.
        log_ids: ``(N,)`` object array of ``log_id`` strings.
        spec: the store's trajectory spec (``steps``, ``dt``, ...).
        manifest: the store's whole ``manifest.json``.
    """

    traj: np.ndarray
    sample_ids: np.ndarray
    log_ids: np.ndarray
    spec: dict[str, Any]
    manifest: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.traj.shape[0])


def samples_spec(folder: str | Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """The checked ``(spec, manifest)`` of a sample store.

    Raises:
        InputError: not a sample store, or a spec without a positive integer ``steps`` / a
            positive ``dt``.
    """
    manifest = read_manifest(folder, kind="samples")
    spec = manifest.get("spec")
    mpath = Path(folder) / "manifest.json"
    if not isinstance(spec, dict):
        raise InputError(mpath, "sample manifest has no 'spec' object")
    steps, dt = spec.get("steps"), spec.get("dt")
    if not isinstance(steps, int) or isinstance(steps, bool) or steps < 1:
        raise InputError(mpath, f"spec.steps must be a positive integer, got {steps!r}")
    if not isinstance(dt, (int, float)) or isinstance(dt, bool) or not dt > 0:
        raise InputError(mpath, f"spec.dt must be a positive number, got {dt!r}")
    return spec, manifest


#: Values of ``--fit-split``: the train logs of the sample store's split, or every log.
FIT_SPLITS: tuple[str, ...] = ("train", "all")


def fit_selection(
    folder: str | Path, fit_split: str = "train"
) -> tuple[set[str] | None, dict[str, Any], list[str]]:
    """The logs a stage may fit on: ``(log ids or None for all, manifest record, warnings)``.

    ``train`` takes the sample store's train logs (``manifest.json`` ``split.logs``, decided
    by ``normalize``); ``all`` takes every log and says so. A store without a split (written
    before splits were assigned in ``normalize``) is fitted on all logs, with a warning.

    Raises:
        InputError: an unknown ``fit_split``, or a split with no train log.
    """
    if fit_split not in FIT_SPLITS:
        raise InputError(
            folder, f"unknown --fit-split {fit_split!r} (one of {', '.join(FIT_SPLITS)})"
        )
    _, manifest = samples_spec(folder)
    split = manifest.get("split")
    logs = split.get("logs") if isinstance(split, dict) else None
    record: dict[str, Any] = {"fit_split": fit_split}
    if fit_split == "all":
        record["logs"] = "all"
        return None, record, [f"fitted on all splits (--fit-split all): val and test logs of "
                              f"{folder} shape this output"]
    if not isinstance(logs, dict):
        record.update(fit_split="all", logs="all", requested="train")
        return None, record, [f"{folder} records no split (made before normalize assigned "
                              "one): fitted on all its logs"]
    train = {str(k) for k, v in logs.items() if v == "train"}
    if not train:
        raise InputError(Path(folder) / "manifest.json", "the split has no train log")
    record.update(logs=sorted(train), n_logs=len(train),
                  held_out=sorted(str(k) for k, v in logs.items() if v != "train"))
    return train, record, []


def sample_files(folder: str | Path) -> list[Path]:
    """The store's ``samples`` part files in order (:func:`anchortools.store.table_parts`;
    raises InputError if none)."""
    return table_parts(folder, "samples")


def store_inputs(folder: str | Path, table: str = "samples") -> dict[str, Any]:
    """Path and content hashes of a store (manifest and table), for an output manifest."""
    folder = Path(folder).absolute()
    return {
        "path": str(folder),
        "manifest_sha256": file_sha256(folder / "manifest.json"),
        f"{table}_sha256": file_sha256(folder / table),
    }


def _future_array(table: pa.Table, path: Path, steps: int) -> np.ndarray:
    col = table.column("future")
    typ = col.type
    if not is_xy_type(typ, steps):
        raise InputError(
            path, f"column 'future' is {typ}, expected "
            f"fixed_size_list<fixed_size_list<float>[2]>[{steps}]"
        )
    if col.null_count:
        raise InputError(path, f"column 'future' has {col.null_count} null rows")
    # a view of the file's buffer where it is one chunk (xy_numpy); NaN stands for a null value
    arr = xy_numpy(col)
    bad = ~np.isfinite(arr).all(axis=(1, 2))
    if bad.any():
        raise InputError(path, f"column 'future' has {int(bad.sum())} rows with NaN or inf")
    return arr


def _read_file(path: Path, steps: int, columns: list[str]) -> pa.Table:
    return read_parquet(path, columns)


def iter_future_chunks(
    folder: str | Path, *, with_ids: bool = False, logs: set[str] | None = None
) -> Iterator[tuple[np.ndarray, np.ndarray | None, Path]]:
    """Yield ``(traj (n, T, 2) float32, sample_ids or None, file)`` one parquet file at a time
    (only the rows of ``logs`` when given).

    For data too large to hold in memory (``build-codebook --method minibatch``).
    """
    spec, _ = samples_spec(folder)
    steps = int(spec["steps"])
    cols = ["sample_id", "future"] if with_ids else ["future"]
    if logs is not None:
        cols = [*cols, "log_id"]
    for f in sample_files(folder):
        table = _read_file(f, steps, cols)
        if logs is not None:
            lid = table.column("log_id").to_numpy(zero_copy_only=False).astype(str)
            table = table.filter(pa.array(np.isin(lid, sorted(logs))))
            if table.num_rows == 0:
                continue
        ids = table.column("sample_id").to_numpy(zero_copy_only=False) if with_ids else None
        yield _future_array(table, f, steps), ids, f


@dataclass
class FutureTable:
    """The futures of a sample store with their ids kept as Arrow columns (no Python strings:
    what the stages that only pass the ids through use).

    Attributes:
        traj: ``(N, T, 2)`` float32, ego frame (x forward, y left), metres.
        sample_ids: ``(N,)`` Arrow strings.
        log_ids: ``(N,)`` Arrow strings.
        spec: the store's trajectory spec. manifest: its whole ``manifest.json``.
    """

    traj: np.ndarray
    sample_ids: pa.ChunkedArray
    log_ids: pa.ChunkedArray
    spec: dict[str, Any]
    manifest: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.traj.shape[0])


def read_future_table(folder: str | Path, logs: set[str] | None = None) -> FutureTable:
    """:func:`read_futures` with the ids as Arrow string columns.

    Raises:
        InputError: as :func:`read_futures`.
    """
    spec, manifest = samples_spec(folder)
    steps = int(spec["steps"])
    keep = None if logs is None else pa.array(sorted(logs), pa.string())

    def read(f: Path) -> tuple[np.ndarray, pa.ChunkedArray, pa.ChunkedArray]:
        table = _read_file(f, steps, ["sample_id", "log_id", "future"])
        if keep is not None:
            table = table.filter(pc.is_in(table.column("log_id"), value_set=keep))
        return _future_array(table, f, steps), table.column("sample_id"), table.column("log_id")

    # files in parallel, results in file order: a file's decode is one thread per column, so
    # a store of many files reads faster with several open at once (Arrow releases the GIL)
    files = sample_files(folder)
    with cf.ThreadPoolExecutor(max(1, min(READ_THREADS, len(files)))) as ex:
        parts = list(ex.map(read, files))
    trajs = [p[0] for p in parts]
    sids = [p[1] for p in parts]
    lids = [p[2] for p in parts]
    traj = np.concatenate(trajs) if trajs else np.zeros((0, steps, 2), np.float32)
    sample_ids = pa.chunked_array([c for s in sids for c in s.chunks], pa.string())
    # Arrow's hash kernel, not a sort of N Python strings
    if len(pc.unique(sample_ids)) != len(sample_ids):
        raise InputError(Path(folder) / "samples", "duplicate sample_id values")
    return FutureTable(
        traj=np.ascontiguousarray(traj, dtype=np.float32),
        sample_ids=sample_ids,
        log_ids=pa.chunked_array([c for s in lids for c in s.chunks], pa.string()),
        spec=spec,
        manifest=manifest,
    )


def read_futures(folder: str | Path, logs: set[str] | None = None) -> Futures:
    """Read every sample's future of a sample store (only those of ``logs`` when given).

    Raises:
        InputError: not a sample store, no parquet files, a ``future`` column of the wrong size,
            null or non-finite values, or duplicate ``sample_id`` values.
    """
    ft = read_future_table(folder, logs)
    return Futures(
        traj=ft.traj,
        sample_ids=_objects(ft.sample_ids),
        log_ids=_objects(ft.log_ids),
        spec=ft.spec,
        manifest=ft.manifest,
    )


def _objects(col: pa.ChunkedArray) -> np.ndarray:
    """``(N,)`` object array of the column's Python strings."""
    return np.asarray(col.to_numpy(zero_copy_only=False), dtype=object) if len(col) else (
        np.zeros(0, object))


def check_spec_match(
    samples_spec_: dict[str, Any], samples_path: str | Path,
    codebook_spec: dict[str, Any], codebook_path: str | Path,
) -> None:
    """Raise InputError naming both stores when their ``steps`` / ``dt`` differ."""
    a = (int(samples_spec_.get("steps", -1)), float(samples_spec_.get("dt", -1.0)))
    b = (int(codebook_spec.get("steps", -1)), float(codebook_spec.get("dt", -1.0)))
    if a[0] != b[0] or not np.isclose(a[1], b[1], rtol=1e-9, atol=1e-12):
        raise InputError(
            samples_path,
            f"trajectory spec steps={a[0]} dt={a[1]:g} does not match codebook {codebook_path} "
            f"(steps={b[0]} dt={b[1]:g})",
        )
