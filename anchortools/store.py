"""Folders on disk: atomic output, ``manifest.json``, content hashes and Parquet tables.

Every stage writes one output folder through :class:`OutputDir`: files go to a temporary
sibling, which is renamed into place only when the stage succeeds. A failed or interrupted run
never leaves a folder that looks valid; ``--overwrite`` replaces only an earlier anchortools
output, never a command's input; one process at a time writes a given output.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import hashlib
import json
import os
import re
import shutil
import signal
import threading
import time
import uuid
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from types import FrameType
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from anchortools import __version__
from anchortools.arrow_numpy import arrow_from_numpy, arrow_strings, numpy_from_arrow
from anchortools.background import Background
from anchortools.errors import CompatibilityError, InputError, one_line
from anchortools.schema import FORMAT_VERSION

__all__ = [
    "KINDS",
    "LOG_ID_TYPE",
    "STORE_KINDS",
    "Background",
    "OutputDir",
    "OutputLock",
    "arrow_from_numpy",
    "arrow_strings",
    "check_not_input",
    "check_output",
    "clean_stale",
    "file_digest",
    "file_sha256",
    "load_npy",
    "numpy_from_arrow",
    "parquet_rows",
    "parquet_schema",
    "partition_log",
    "parts_sha256",
    "plain_log_id",
    "read_json",
    "read_manifest",
    "read_parquet",
    "read_table",
    "safe_id",
    "sibling_name",
    "stale_siblings",
    "table_logs",
    "table_parts",
    "with_log_id",
    "write_manifest",
    "write_partition",
]

#: The ``kind`` of every folder anchortools writes.
STORE_KINDS = frozenset(
    {"sim_logs", "log_store", "samples", "codebook", "targets", "residuals", "dataset", "run",
     "eval", "drive", "compare", "hf_export"}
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


#: ``manifest.json`` kinds that anchortools writes; ``--overwrite`` replaces only these.
#: The kinds ``--overwrite`` may replace (each only by an output of its own kind).
KINDS = STORE_KINDS

_SIBLING = re.compile(r"^\.(?P<name>.+)\.(?P<what>tmp|old)-(?P<pid>\d+)-[0-9a-f]{8}$")


def _pid_alive(pid: int) -> bool:
    """Whether a process ``pid`` exists (a zombie counts as alive until it is reaped)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    return True


def sibling_name(out: Path, what: str) -> Path:
    """``.NAME.tmp-PID-HEX`` / ``.NAME.old-PID-HEX`` beside ``out``: the owner's PID lets a
    later run tell a dead run's leftover from a live run's folder."""
    return out.parent / f".{out.name}.{what}-{os.getpid()}-{uuid.uuid4().hex[:8]}"


def stale_siblings(out: Path) -> list[Path]:
    """Temporary siblings of ``out`` whose owner process is gone (e.g. killed by SIGKILL)."""
    out = Path(os.path.abspath(out))
    found = []
    try:
        entries = list(out.parent.iterdir())
    except OSError:
        return []
    for p in entries:
        m = _SIBLING.match(p.name)
        if m and m["name"] == out.name and not _pid_alive(int(m["pid"])):
            found.append(p)
    return sorted(found)


def _relation(out: Path, inp: Path) -> str | None:
    if out == inp:
        return "is"
    if inp in out.parents:
        return "lies inside"
    if out in inp.parents:
        return "contains"
    return None


def check_not_input(out: str | Path, inputs: Iterable[str | Path | None]) -> None:
    """Refuse an output that is, contains or lies inside one of ``inputs`` (links resolved).

    Raises:
        InputError: naming ``out`` and the input.
    """
    real = Path(os.path.realpath(Path(out).absolute()))
    for inp in inputs:
        if inp is None:
            continue
        rel = _relation(real, Path(os.path.realpath(Path(inp).absolute())))
        if rel is not None:
            raise InputError(out, f"output {rel} the input {inp}; choose another -o")


def check_output(
    out: str | Path,
    *,
    overwrite: bool = False,
    inputs: Iterable[str | Path | None] = (),
    kind: str | None = None,
) -> Path:
    """Check that a command may write (or replace) the output folder ``out``; returns it
    absolute.

    ``out`` must not exist, be an empty folder, or (with ``overwrite``) be a folder whose
    ``manifest.json`` names an anchortools kind (``kind``, when given: an earlier output of the
    same kind); it may not be, contain or lie inside any of ``inputs`` (symbolic links
    resolved).

    Raises:
        InputError: naming ``out`` and what is wrong.
    """
    out = Path(os.path.abspath(out))
    check_not_input(out, inputs)
    if out.is_symlink():
        raise InputError(out, "output is a symbolic link; name the folder itself")
    if not out.exists():
        parent = next((p for p in out.parents if p.exists()), None)
        if parent is not None and not parent.is_dir():
            raise InputError(out, f"the output's parent {parent} is a file, not a folder")
        return out
    if not out.is_dir():
        raise InputError(out, "output exists and is a file, not a folder")
    try:
        empty = not any(out.iterdir())
    except OSError as err:
        raise InputError(out, f"unreadable output folder: {err.strerror or err}") from None
    if empty:
        return out
    if not overwrite:
        raise InputError(out, "output folder exists and is not empty (use --overwrite)")
    found = kind_of(out)
    if found not in KINDS or (kind is not None and found != kind):
        what = "no readable manifest.json" if found is None else f"manifest kind {found!r}"
        wanted = "an anchortools output" if kind is None else f"an earlier {kind!r} output"
        raise InputError(out, f"--overwrite replaces only {wanted}, and this folder has {what}")
    return out


def kind_of(folder: Path) -> str | None:
    """The ``kind`` in ``folder/manifest.json``, None if there is none (or it is unreadable)."""
    try:
        manifest = json.loads((Path(folder) / "manifest.json").read_text())
    except (OSError, ValueError):
        return None
    kind = manifest.get("kind") if isinstance(manifest, dict) else None
    return kind if isinstance(kind, str) else None


def _identity(path: Path) -> tuple[int, int] | None:
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return None
    return (st.st_dev, st.st_ino)


class OutputLock:
    """One writer per output: an exclusive advisory lock (``fcntl.flock``) on ``.NAME.lock``
    beside ``out``, removed on release.

    Raises:
        InputError: another process holds the lock (its PID is named when known).
    """

    def __init__(self, out: str | Path) -> None:
        self.out = Path(os.path.abspath(out))
        self.path = self.out.parent / f".{self.out.name}.lock"
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def acquire(self) -> OutputLock:
        import fcntl

        while True:
            try:
                self.out.parent.mkdir(parents=True, exist_ok=True)
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            except OSError as err:
                raise InputError(self.out, f"cannot write beside the output: "
                                 f"{err.strerror or err}") from None
            if not _flock_soon(fd, fcntl.LOCK_EX):
                try:
                    raise self._busy(_lock_owner(fd)) from None
                finally:
                    os.close(fd)
            # the previous holder may have removed the file between our open and our lock
            if _identity(self.path) == (os.fstat(fd).st_dev, os.fstat(fd).st_ino):
                break
            os.close(fd)
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self._fd = fd
        return self

    def check_free(self) -> None:
        """Fail now, without taking the lock, when another process holds it: a stage checks
        this before its work, so that a second run of it stops at once rather than at the
        end. (The lock itself is taken when the output is written; this is no promise.)

        Raises:
            InputError: another process holds the lock.
        """
        import fcntl

        try:
            fd = os.open(self.path, os.O_RDONLY)
        except OSError:
            return  # no lock file, so no holder (one that cannot be read: acquire() says so)
        try:
            if not _flock_soon(fd, fcntl.LOCK_SH):
                owner = _lock_owner(fd)
                if owner != str(os.getpid()):  # (this process's own lock is no holder)
                    raise self._busy(owner) from None
        finally:
            os.close(fd)  # a shared lock taken here goes with the descriptor

    def _busy(self, owner: str) -> InputError:
        who = f" (pid {owner})" if owner.isdigit() else ""
        return InputError(self.out, f"another anchortools run{who} is writing this output; "
                          "wait for it to finish or choose another -o")

    def release(self) -> None:
        if self._fd is None:
            return
        try:
            self.path.unlink(missing_ok=True)
        finally:
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> OutputLock:
        return self.acquire()

    def __exit__(self, *exc: Any) -> None:
        self.release()


def _lock_owner(fd: int) -> str:
    """The PID a lock's holder wrote into its lock file (as text; empty when none)."""
    return os.read(fd, 32).decode(errors="replace").strip()


def _flock_soon(fd: int, kind: int, tries: int = 5, pause_s: float = 0.02) -> bool:
    """``flock(fd, kind)`` without blocking, tried a few times: another run's
    :meth:`OutputLock.check_free` holds a shared lock for an instant, which is not a
    writer."""
    import fcntl

    for i in range(tries):
        try:
            fcntl.flock(fd, kind | fcntl.LOCK_NB)
            return True
        except BlockingIOError:
            if i + 1 < tries:
                time.sleep(pause_s)
    return False


def clean_stale(out: Path) -> bool:
    """Remove temporary siblings of ``out`` left by dead runs (call with the lock held); a dead
    run's ``.old`` folder is moved back to ``out`` when it was killed mid-replace (returns
    True then)."""
    restored = False
    for p in stale_siblings(out):
        if ".old-" in p.name and not out.exists() and p.is_dir():
            os.replace(p, out)  # the previous output, killed between the two renames
            restored = True
        else:
            shutil.rmtree(p, ignore_errors=True)
    return restored


class OutputDir:
    """Write a stage's output folder atomically, one writer at a time.

    Use as a context manager: ``with OutputDir(out, overwrite=True, inputs=[src]) as tmp:``.
    Inside, write under ``tmp`` (``.NAME.tmp-PID-HEX`` beside ``out``); on a clean exit it is
    renamed to ``out`` (replacing an earlier anchortools output, of ``kind`` when given, if
    ``overwrite``), on an exception it is removed and ``out`` is left as it was. Constructing
    it checks ``out`` (see :func:`check_output`) and that no other run holds its lock (so a
    second run stops before its work); entering takes the output's lock (:class:`OutputLock`,
    unless ``lock`` is one already held), removes dead runs' siblings and checks again that no
    other run has written ``out`` since.

    Raises:
        InputError: ``out`` may not be written (see :func:`check_output`), another run is
            writing it, or another run wrote it while this one was working.
    """

    def __init__(
        self,
        out: str | Path,
        *,
        overwrite: bool = False,
        inputs: Iterable[str | Path | None] = (),
        kind: str | None = None,
        lock: OutputLock | None = None,
    ) -> None:
        self.inputs = list(inputs)
        self.kind = kind
        self.out = check_output(out, overwrite=overwrite, inputs=self.inputs, kind=kind)
        self.overwrite = overwrite
        self._seen = _identity(self.out)
        self._lock = lock
        self._own_lock = lock is None
        if self._own_lock:
            OutputLock(self.out).check_free()  # a second run stops before its work
        self.tmp = sibling_name(self.out, "tmp")

    def __enter__(self) -> Path:
        if self._own_lock:
            self._lock = OutputLock(self.out).acquire()
        try:
            if clean_stale(self.out):  # undo a killed replace, then decide as usual
                self._seen = _identity(self.out)
            if _identity(self.out) != self._seen:
                raise InputError(self.out, "another run wrote this output while this one was "
                                 "working; not replacing it")
            check_output(self.out, overwrite=self.overwrite, inputs=self.inputs, kind=self.kind)
            self.tmp.mkdir()
        except BaseException:
            self._release()
            raise
        return self.tmp

    def _release(self) -> None:
        if self._own_lock and self._lock is not None:
            self._lock.release()

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        old: Path | None = None
        try:
            if exc_type is not None:
                shutil.rmtree(self.tmp, ignore_errors=True)
                return
            with _signals_deferred():  # the renames are not cut in half by Ctrl-C or SIGTERM
                if self.out.exists():
                    old = sibling_name(self.out, "old")
                    os.replace(self.out, old)
                    try:
                        os.replace(self.tmp, self.out)
                    except BaseException:
                        os.replace(old, self.out)
                        raise
                else:
                    os.replace(self.tmp, self.out)
                WRITTEN.append((time.monotonic(), self.out))
        except BaseException:
            shutil.rmtree(self.tmp, ignore_errors=True)
            raise
        finally:
            if old is not None and self.out.exists():
                shutil.rmtree(old, ignore_errors=True)
            self._release()


#: ``(time.monotonic(), folder)`` of every output this process has moved into place, so an
#: interrupt after a commit can say what was written.
WRITTEN: list[tuple[float, Path]] = []


@contextlib.contextmanager
def _signals_deferred() -> Iterator[None]:
    """Hold SIGINT and SIGTERM until the block ends, then act on them as before (main thread; a
    no-op elsewhere)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[int] = []
    previous: dict[int, Callable[[int, FrameType | None], Any] | int | None] = {}
    for s in (signal.SIGINT, signal.SIGTERM):
        previous[s] = signal.getsignal(s)
        signal.signal(s, lambda signum, frame: caught.append(signum))
    try:
        yield
    finally:
        for num, handler in previous.items():
            signal.signal(num, handler if handler is not None else signal.SIG_DFL)
        for signum in caught[:1]:
            handler = previous[signum]
            if callable(handler):
                handler(signum, None)
            elif handler == signal.SIG_DFL:
                os.kill(os.getpid(), signum)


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
    text = json.dumps(manifest, indent=2, sort_keys=False, default=_json_default) + "\n"
    tmp = path.with_name(f".manifest.json.tmp-{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)  # a run updated in place never holds half a manifest
    return manifest


def _json_default(obj: Any) -> Any:
    if isinstance(obj, Path):
        return str(obj)
    if hasattr(obj, "item"):  # numpy scalars
        return obj.item()
    if hasattr(obj, "tolist"):
        return obj.tolist()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


#: The command that writes each kind of folder (what to rerun for a folder of an older format).
_WRITER = {"sim_logs": "simulate", "log_store": "ingest", "samples": "normalize",
           "codebook": "build-codebook", "targets": "soft-targets", "residuals": "residual-stats",
           "dataset": "make-dataset", "run": "train", "checkpoint_state": "train",
           "run_codebook": "train", "eval": "eval", "drive": "drive", "compare": "compare"}


def _version_message(version: object, kind: object) -> str:
    """Why a ``format_version`` is refused; an older one says to rebuild the folder."""
    if (isinstance(version, int) and not isinstance(version, bool)
            and 1 <= version < FORMAT_VERSION):
        cmd = _WRITER.get(kind) if isinstance(kind, str) else None
        how = f"anchortools {cmd}" if cmd else "the command that wrote it"
        return (f"format_version {version} is older than this anchortools (it reads "
                f"format_version {FORMAT_VERSION}: trajectories are nested (T, 2) lists since "
                f"2); rebuild the folder with {how}")
    return (f"format_version {version!r} is not known to this anchortools "
            f"(it reads format_version {FORMAT_VERSION})")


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
            raise CompatibilityError(path, _version_message(version, data.get("kind")))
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
        # ParquetFile, not read_table: read_table goes through pyarrow.dataset, whose import
        # imports pandas (0.3-0.9 s), for a single file it reads the same way
        with pq.ParquetFile(path, pre_buffer=True) as pf:
            return plain_log_id(pf.read(columns=cols))
    except (OSError, pa.ArrowException) as err:
        raise InputError(path, f"unreadable Parquet file: {one_line(err)}") from None


def write_partition(
    folder: str | Path, table_name: str, log_id: str, table: pa.Table, part: int = 0,
    *, dictionary: Iterable[str] | None = None,
) -> Path:
    """Write one log's rows of a table as ``TABLE/log_id=ID/part-N.parquet``.

    ``dictionary``: the columns to dictionary-encode (default: Parquet's rule, every column
    until its dictionary grows too large; names the table lacks are ignored). Naming only the
    repetitive ones (``log_id``) spares the writer building dictionaries for columns of
    distinct values (ids, weights, coordinates): 40 % of the write time of a soft-target
    table, 80 % of a poses table's, and smaller files.
    """
    d = Path(folder) / table_name / f"log_id={log_id}"
    d.mkdir(parents=True, exist_ok=True)
    path = d / f"part-{part}.parquet"
    use_dictionary: bool | list[str] = (
        True if dictionary is None else [c for c in dictionary if c in table.column_names
                                         or c == "log_id"])
    pq.write_table(with_log_id(table, log_id), path, compression="zstd",
                   use_dictionary=use_dictionary)
    return path


#: How ``log_id`` is stored inside every partition file: the type a hive reader (pyarrow,
#: pandas, DuckDB) infers for the ``log_id=ID`` folder, so the file's column and the folder's
#: key merge instead of clashing (``string vs dictionary``).
LOG_ID_TYPE = pa.dictionary(pa.int32(), pa.string())


def with_log_id(table: pa.Table, log_id: str) -> pa.Table:
    """``table`` with its ``log_id`` column (added if missing, checked if present) stored as
    :data:`LOG_ID_TYPE`, first in the schema if it was added."""
    if "log_id" in table.column_names:
        col = table.column("log_id")
        plain = col.cast(pa.string()) if pa.types.is_dictionary(col.type) else col
        bad = set(plain.unique().to_pylist()) - {log_id}
        if bad:
            raise ValueError(f"rows of log_id(s) {sorted(map(str, bad))} in the partition of "
                             f"{log_id!r}")
        i = table.column_names.index("log_id")
        field = table.schema.field(i).with_type(LOG_ID_TYPE)
        return table.set_column(i, field, plain.cast(LOG_ID_TYPE))
    ids = pa.DictionaryArray.from_arrays(arrow_from_numpy(np.zeros(table.num_rows, np.int32)),
                                         arrow_strings([log_id]))
    return table.add_column(0, pa.field("log_id", LOG_ID_TYPE, nullable=False), ids)


def plain_log_id(table: pa.Table) -> pa.Table:
    """``table`` with a dictionary-encoded ``log_id`` (as partitions store it) as plain
    strings, the type every stage works with."""
    if "log_id" not in table.column_names:
        return table
    i = table.column_names.index("log_id")
    field = table.schema.field(i)
    if not pa.types.is_dictionary(field.type):
        return table
    return table.set_column(i, field.with_type(pa.string()),
                            table.column(i).cast(pa.string()))


def _part_key(rel: Path) -> tuple[tuple[int, str] | tuple[int, int], ...]:
    """Sort key of a part file's path inside its table: by partition, then file name, numbers
    compared as numbers (``part-2`` before ``part-10``)."""
    return tuple((0, int(tok)) if tok.isdigit() else (1, tok)
                 for tok in re.split(r"(\d+)", rel.as_posix()) if tok)


def table_parts(folder: str | Path, table_name: str, *, optional: bool = False) -> list[Path]:
    """Every part file of a store's table, ``TABLE/**/*.parquet`` (Hive ``log_id=ID/``
    partitions or not), in order: by partition, then file name (``part-2`` before
    ``part-10``). Files and folders whose names start with ``.`` or ``_`` (a writer's
    temporary files, ``_SUCCESS``, ``_metadata``) are not parts, as for pyarrow's dataset
    discovery.

    The one way every stage finds a table's files.

    Args:
        optional: a table the store may lack: no folder (or no part) gives ``[]``.

    Raises:
        InputError: naming the table's folder, when it is missing or holds no part file (and
            not ``optional``), or when it is a file.
    """
    root = Path(folder) / table_name
    if root.exists() and not root.is_dir():
        raise InputError(root, f"the {table_name!r} table is a file, not a folder")
    files = [] if not root.is_dir() else [
        f for f in root.rglob("*.parquet")
        if f.is_file() and not any(c[:1] in "._" for c in f.relative_to(root).parts)
    ]
    if not files and not optional:
        raise InputError(root, f"the store has no {table_name!r} table" if not root.is_dir()
                         else f"the {table_name!r} table holds no part file "
                              f"({table_name}/**/*.parquet)")
    return sorted(files, key=lambda f: _part_key(f.relative_to(root)))


def partition_log(path: Path) -> str | None:
    """The ``log_id`` of the nearest ``log_id=ID`` folder above a part file (None outside)."""
    for d in path.parents:
        if d.name.startswith("log_id="):
            return d.name.split("=", 1)[1]
    return None


def table_logs(
    folder: str | Path, table_name: str, *, optional: bool = False
) -> dict[str, list[Path]]:
    """``{log_id: [part, ...]}`` of a store's table (:func:`table_parts`, grouped by log; logs
    in the order of their first part, each log's parts in file-name order).

    Every log may have any number of parts; a reader reads them in this order. A part outside
    ``log_id=ID/`` must hold the rows of one log (its ``log_id`` column says which).

    Raises:
        InputError: as :func:`table_parts`; a part outside ``log_id=ID/`` with no ``log_id``
            column or several logs, naming that file.
    """
    root = Path(folder) / table_name
    groups: dict[str, list[Path]] = {}
    for f in table_parts(folder, table_name, optional=optional):
        log = partition_log(f.relative_to(root))
        if log is None:
            vals = read_parquet(f, ["log_id"]).column("log_id").unique().to_pylist()
            if len(vals) != 1:
                raise InputError(f, f"a {table_name} file outside log_id=ID/ must hold one log, "
                                 f"holds {len(vals)}")
            log = str(vals[0])
        groups.setdefault(log, []).append(f)
    return groups


def parts_sha256(root: str | Path, files: Iterable[str | Path]) -> str:
    """SHA-256 of part files in the given order, each prefixed by its path relative to
    ``root`` (:func:`file_sha256` of a folder that holds only those files)."""
    h = hashlib.sha256()
    for f in files:
        h.update(str(Path(f).relative_to(root)).encode() + b"\0")
        with open(f, "rb") as fh:
            while block := fh.read(1 << 22):
                h.update(block)
    return h.hexdigest()


def read_table(
    folder: str | Path, table_name: str, columns: Iterable[str] | None = None
) -> pa.Table:
    """Read every part of a store's table (:func:`table_parts`, in that order) as one Arrow
    table.

    Raises:
        InputError: no such table or no part (naming its folder), an unreadable part, or parts
            whose columns differ.
    """
    files = table_parts(folder, table_name)
    cols = list(columns) if columns is not None else None
    tables = [read_parquet(f, cols) for f in files]
    try:
        return pa.concat_tables(tables)
    except pa.ArrowException as err:
        raise InputError(Path(folder) / table_name, f"parts differ: {one_line(err)}") from None
