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

import pyarrow as pa
import pyarrow.parquet as pq

from anchortools import __version__
from anchortools.errors import CompatibilityError, InputError
from anchortools.schema import FORMAT_VERSION

__all__ = [
    "OutputDir",
    "file_digest",
    "file_sha256",
    "read_manifest",
    "read_table",
    "safe_id",
    "write_manifest",
    "write_partition",
]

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


def read_manifest(
    folder: str | Path, kind: str | None = None, name: str = "manifest.json"
) -> dict[str, Any]:
    """Read and check a store's ``manifest.json`` (or another metadata file, e.g. a dataset's
    ``info.json``).

    Raises:
        InputError: no such file, unreadable JSON, or a store of another kind.
        CompatibilityError: a ``format_version`` this release does not know.
    """
    path = Path(folder) / name
    if not path.is_file():
        raise InputError(folder, f"not an anchortools store (no {name})")
    try:
        manifest = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise InputError(path, f"unreadable {name}: {err}") from None
    version = manifest.get("format_version")
    if version != FORMAT_VERSION:
        raise CompatibilityError(
            path,
            f"format_version {version!r} is not known to this anchortools "
            f"(it reads format_version {FORMAT_VERSION})",
        )
    if kind is not None and manifest.get("kind") != kind:
        raise InputError(folder, f"is a {manifest.get('kind')!r} store, expected {kind!r}")
    return manifest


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
    tables = [pq.read_table(f, columns=cols) for f in files]
    return pa.concat_tables(tables)
