"""Folders on disk: atomic output, ``manifest.json``, content hashes and Parquet tables.

Every stage writes one output folder through :class:`OutputDir`: files go to a temporary
sibling, which is renamed into place only when the stage succeeds. A failed or interrupted run
never leaves a folder that looks valid.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
import re
import shutil
import uuid
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from anchortools import __version__
from anchortools.errors import CompatibilityError, InputError, one_line
from anchortools.schema import FORMAT_VERSION

__all__ = [
    "STORE_KINDS",
    "OutputDir",
    "file_digest",
    "file_sha256",
    "load_npy",
    "parquet_rows",
    "parquet_schema",
    "read_json",
    "read_manifest",
    "read_parquet",
    "read_table",
    "safe_id",
    "write_manifest",
    "write_partition",
]

#: The ``kind`` of every folder anchortools writes.
STORE_KINDS = frozenset(
    {"sim_logs", "log_store", "samples", "codebook", "targets", "residuals", "dataset", "run",
     "eval"}
)

_SAFE = re.compile(r"[^A-Za-z0-9._-]+")


def safe_id(text: str) -> str:
    """A log or sample id safe for a file name and a Hive partition value."""
    out = _SAFE.sub("_", text).strip("._")
    return out or "log"


def _feed(path: str | Path, update: Any, chunk: int = 1 << 22) -> None:
    """Feed a file's bytes, or every file under a folder (sorted, each prefixed by its
    relative path), to a hash's ``update``."""
    p = Path(path)
    files = sorted(q for q in p.rglob("*") if q.is_file()) if p.is_dir() else [p]
    for f in files:
        if p.is_dir():
            update(str(f.relative_to(p)).encode() + b"\0")
        with open(f, "rb") as fh:
            while block := fh.read(chunk):
                update(block)


def file_sha256(path: str | Path) -> str:
    """SHA-256 of a file, or of every file under a folder (sorted by relative path)."""
    h = hashlib.sha256()
    _feed(path, h.update)
    return h.hexdigest()


def file_digest(path: str | Path) -> str:
    """Fast content hash of a raw input (file, or every file under a folder): ``xxh3_128:HEX``.

    Raw driving logs run to gigabytes; XXH3 hashes at memory speed (~10x SHA-256 here), which
    keeps hashing off the ingest's critical path. It identifies content; it is not a signature.
    """
    import xxhash

    h = xxhash.xxh3_128()
    _feed(path, h.update)
    return f"xxh3_128:{h.hexdigest()}"


class OutputDir:
    """Write a stage's output folder atomically.

    Use as a context manager: ``with OutputDir(out, overwrite=True) as tmp: ...``. Inside, write
    under ``tmp``; on a clean exit the folder is renamed to ``out`` (replacing an existing one
    when ``overwrite``), on an exception the temporary folder is removed and ``out`` is left as
    it was.

    Raises:
        InputError: ``out`` exists and is not empty while ``overwrite`` is false.
    """

    def __init__(self, out: str | Path, *, overwrite: bool = False) -> None:
        self.out = Path(out).absolute()
        self.overwrite = overwrite
        if self.out.exists() and not overwrite and any(self.out.iterdir()):
            raise InputError(self.out, "output folder exists and is not empty (use --overwrite)")
        self.tmp = self.out.parent / f".{self.out.name}.tmp-{uuid.uuid4().hex[:8]}"

    def __enter__(self) -> Path:
        self.out.parent.mkdir(parents=True, exist_ok=True)
        self.tmp.mkdir()
        return self.tmp

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if exc_type is not None:
            shutil.rmtree(self.tmp, ignore_errors=True)
            return
        if self.out.exists():
            old = self.out.parent / f".{self.out.name}.old-{uuid.uuid4().hex[:8]}"
            os.replace(self.out, old)
            os.replace(self.tmp, self.out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(self.tmp, self.out)


def write_manifest(folder: str | Path, kind: str, **fields: Any) -> dict[str, Any]:
    """Write ``manifest.json`` (format version, kind, tool version, time, then ``fields``)."""
    manifest: dict[str, Any] = {
        "format_version": FORMAT_VERSION,
        "kind": kind,
        "anchortools_version": __version__,
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
    }
    manifest.update(fields)
    path = Path(folder) / "manifest.json"
    path.write_text(json.dumps(manifest, indent=2, sort_keys=False, default=_json_default) + "\n")
    return manifest


def _json_default(obj: Any) -> Any:
    if isinstance(obj, Path):
        return str(obj)
    if hasattr(obj, "item"):  # numpy scalars
        return obj.item()
    if hasattr(obj, "tolist"):
        return obj.tolist()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def read_json(
    path: str | Path, kind: str | None = None, *, versioned: bool = True
) -> dict[str, Any]:
    """Read a metadata JSON file that must be an object; with ``versioned`` (the default) also
    check its ``format_version`` and, if given, its ``kind``.

    Raises:
        InputError: no such file, unreadable JSON, not an object, or another kind.
        CompatibilityError: no ``format_version``, or one this release does not know.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such file")
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as err:  # UnicodeDecodeError is a ValueError
        raise InputError(path, f"unreadable JSON: {one_line(err)}") from None
    if not isinstance(data, dict):
        raise InputError(path, f"is a JSON {type(data).__name__}, expected an object")
    if versioned:
        version = data.get("format_version")
        if version is None:
            raise CompatibilityError(path, "has no format_version (not an anchortools file?)")
        if version != FORMAT_VERSION or isinstance(version, bool):
            raise CompatibilityError(
                path,
                f"format_version {version!r} is not known to this anchortools "
                f"(it reads format_version {FORMAT_VERSION})",
            )
    if kind is not None and data.get("kind") != kind:
        raise InputError(path, f"kind is {data.get('kind')!r}, expected {kind!r}")
    return data


def read_manifest(
    folder: str | Path, kind: str | None = None, name: str = "manifest.json"
) -> dict[str, Any]:
    """Read and check a store's ``manifest.json`` (or another metadata file, e.g. a dataset's
    ``info.json``): see :func:`read_json`.

    Raises:
        InputError: no such file, unreadable JSON, not an object, or a store of another kind.
        CompatibilityError: no ``format_version``, or one this release does not know.
    """
    path = Path(folder) / name
    if not path.is_file():
        raise InputError(folder, f"not an anchortools store (no {name})")
    data = read_json(path, kind)
    if data.get("kind") not in STORE_KINDS:
        raise InputError(path, f"unknown store kind {data.get('kind')!r}")
    return data


def load_npy(path: str | Path) -> np.ndarray:
    """A finite numeric ``.npy`` array (no pickles).

    Raises:
        InputError: missing, truncated or not ``.npy``, pickled objects, or NaN/inf values.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such file")
    try:
        arr = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as err:
        raise InputError(path, f"unreadable .npy file: {one_line(err)}") from None
    if not isinstance(arr, np.ndarray) or arr.dtype.kind not in "iuf":
        raise InputError(path, "not a numeric .npy array")
    if not np.isfinite(arr).all():
        raise InputError(path, "holds NaN or inf values")
    return arr


def parquet_schema(path: str | Path, columns: Iterable[str] = ()) -> pa.Schema:
    """The schema of a Parquet file, checked to have ``columns``.

    Raises:
        InputError: an unreadable (truncated, not Parquet) file or a missing column.
    """
    try:
        schema = pq.read_schema(path)
    except (OSError, pa.ArrowException) as err:
        raise InputError(path, f"unreadable Parquet file: {one_line(err)}") from None
    missing = [c for c in columns if c not in schema.names]
    if missing:
        raise InputError(path, f"missing column(s) {', '.join(map(repr, missing))}")
    return schema


def parquet_rows(path: str | Path) -> int:
    """Row count of a Parquet file from its footer (InputError if unreadable)."""
    try:
        return int(pq.ParquetFile(path).metadata.num_rows)
    except (OSError, pa.ArrowException) as err:
        raise InputError(path, f"unreadable Parquet file: {one_line(err)}") from None


def read_parquet(
    path: str | Path, columns: Iterable[str] | None = None, *, required: Iterable[str] = ()
) -> pa.Table:
    """Read a Parquet file (``columns``, or all); every name in ``columns`` and ``required``
    must be there.

    Raises:
        InputError: an unreadable (truncated, not Parquet) file or a missing column.
    """
    cols = list(columns) if columns is not None else None
    parquet_schema(path, [*(cols or []), *required])
    try:
        return pq.read_table(path, columns=cols)
    except (OSError, pa.ArrowException) as err:
        raise InputError(path, f"unreadable Parquet file: {one_line(err)}") from None


def write_partition(
    folder: str | Path, table_name: str, log_id: str, table: pa.Table, part: int = 0
) -> Path:
    """Write one log's rows of a table as ``TABLE/log_id=ID/part-N.parquet``."""
    d = Path(folder) / table_name / f"log_id={log_id}"
    d.mkdir(parents=True, exist_ok=True)
    path = d / f"part-{part}.parquet"
    pq.write_table(table, path, compression="zstd")
    return path


def read_table(
    folder: str | Path, table_name: str, columns: Iterable[str] | None = None
) -> pa.Table:
    """Read every ``TABLE/**/*.parquet`` file of a store as one Arrow table (empty if none)."""
    files = sorted((Path(folder) / table_name).rglob("*.parquet"))
    if not files:
        raise InputError(folder, f"store has no {table_name!r} table")
    cols = list(columns) if columns is not None else None
    tables = [read_parquet(f, cols) for f in files]
    try:
        return pa.concat_tables(tables)
    except pa.ArrowException as err:
        raise InputError(Path(folder) / table_name, f"parts differ: {one_line(err)}") from None
