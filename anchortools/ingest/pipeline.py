"""``ingest``: driving logs of any supported format -> one log store.

The store (DESIGN.md, "Stores"): ``manifest.json``, ``poses/log_id=ID/part-0.parquet``
(:data:`~anchortools.schema.POSES_SCHEMA`), and where the logs have them ``agents/``,
``frames/`` and ``routes/`` (:data:`~anchortools.schema.ROUTES_SCHEMA`), partitioned the same
way. One log is one unit of work: :func:`ingest_unit` reads,
cleans and returns one input's logs as Arrow tables, so a user with thousands of logs can map it
over machines (Ray, Dask) and write the results with :func:`write_log_tables`.
"""

from __future__ import annotations

import concurrent.futures as cf
import functools
import os
import threading
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pyarrow as pa

from anchortools.errors import InputError
from anchortools.ingest.base import IngestOptions, RawLog
from anchortools.ingest.clean import CleanOptions, clean_agents, clean_poses
from anchortools.ingest.detect import AV2_PASSED, FORMATS, find_logs, sniff_format
from anchortools.ingest.registry import CHUNK_PARALLEL, reader_for
from anchortools.progress import progress_bar
from anchortools.schema import AGENTS_SCHEMA, FRAMES_SCHEMA, POSES_SCHEMA, ROUTES_SCHEMA
from anchortools.store import (
    OutputDir,
    arrow_from_numpy,
    arrow_strings,
    file_digest,
    safe_id,
    write_manifest,
    write_partition,
)
from anchortools.workers import process_pool

__all__ = ["LogTables", "discover", "ingest", "ingest_unit", "write_log_tables"]

OnError = Literal["fail", "skip"]

#: Suffixes of files that, found while searching a folder, are expected to be logs: one that
#: cannot be read is bad input, not an unrelated file to ignore.
LOG_SUFFIXES = {".mcap", ".bag", ".db3", ".parquet", ".feather", ".arrow"}


@dataclass
class LogTables:
    """One cleaned log, ready to write: Arrow tables plus its manifest record."""

    log_id: str
    poses: pa.Table
    agents: pa.Table | None
    frames: pa.Table | None
    record: dict[str, Any] = field(default_factory=dict)
    routes: pa.Table | None = None


def discover(
    inputs: Sequence[str | Path], fmt: str = "auto"
) -> tuple[list[tuple[Path, str]], list[dict[str, str]], list[dict[str, str]]]:
    """Expand inputs into log units.

    Returns:
        ``(units, bad, ignored)``: ``units`` are ``(path, format)``; ``bad`` are files that look
        like logs but cannot be identified (``{"path", "reason"}``); ``ignored`` are other files
        met while searching folders.

    Raises:
        InputError: an input does not exist, or an input named explicitly is not a log.
    """
    if fmt != "auto" and fmt not in FORMATS:
        raise InputError(fmt, f"unknown --format (choose auto or one of: {', '.join(FORMATS)})")
    units: list[tuple[Path, str]] = []
    bad: list[dict[str, str]] = []
    ignored: list[dict[str, str]] = []
    for raw in inputs:
        p = Path(raw)
        if not p.exists():
            raise InputError(p, "no such file or folder")
        explicit = p.is_file() or sniff_format(p) is not None
        passed: list[tuple[Path, str]] = []
        for unit, found, problem in find_logs(p, passed):
            if problem is not None:
                bad.append({"path": str(unit), "reason": problem})
            elif fmt != "auto":
                if explicit or found is not None:
                    units.append((unit, fmt))
            elif found is None:
                if explicit:
                    raise InputError(
                        unit,
                        "not a driving log anchortools can read (unknown content; try --format)",
                    )
                if unit.suffix.lower() in LOG_SUFFIXES:
                    bad.append({"path": str(unit), "reason": f"not a valid {unit.suffix} file"})
                else:
                    ignored.append({"path": str(unit), "reason": "not a log"})
            else:
                units.append((unit, found))
        ignored += [{"path": str(q), "reason": why} for q, why in passed]
    return units, bad, ignored


def _ignored_summary(ignored: list[dict[str, str]]) -> list[str]:
    """One warning per kind of entry the folder search passed over (not one per file)."""
    out = []
    hidden = [i["path"] for i in ignored if i["reason"] == "hidden"]
    if hidden:
        names = ", ".join(Path(h).name for h in hidden[:3]) + (", ..." if len(hidden) > 3 else "")
        out.append(f"ignored {len(hidden)} hidden file(s) or folder(s) ({names}); "
                   "listed under 'ignored' in manifest.json")
    loops = [i["path"] for i in ignored if i["reason"].startswith("folder already searched")]
    if loops:
        out.append(f"did not re-enter {len(loops)} folder(s) already searched "
                   f"(symbolic-link loops?): {', '.join(loops[:3])}" + (", ..." if len(loops) > 3
                                                                       else ""))
    av2 = [i["path"] for i in ignored if i["reason"] == AV2_PASSED]
    if av2:
        logs = sorted({str(Path(a).parent) for a in av2})
        out.append(f"passed over the sensor data of {len(logs)} Argoverse 2 log(s) "
                   f"({', '.join(sorted({Path(a).name for a in av2}))}): not logs; the camera "
                   "images are the log's frames")
    return out


# The tables are built from their buffers: ``pa.array`` (and ``pa.scalar``) import pandas on
# their first call, to ask whether the values are pandas objects, which costs 0.2-0.9 s of a
# command that reads a large log in about a second. The arrays are the same.


_NUMPY = {pa.int32(): "int32", pa.int64(): "int64", pa.float32(): "float32",
          pa.float64(): "float64"}


def _numeric(values: Any, dtype: str, mask: np.ndarray | None = None) -> pa.Array:
    """A numeric Arrow array of ``values`` as numpy ``dtype``; ``mask`` (True: null)."""
    return arrow_from_numpy(np.asarray(values, dtype=np.dtype(dtype)), mask)


def _repeated(value: str, n: int) -> pa.Array:
    """An Arrow string array of ``value`` ``n`` times."""
    raw = value.encode("utf-8")
    if len(raw) * n >= 2**31 - 1:
        return pa.array([value] * n, pa.string())
    off = np.arange(n + 1, dtype=np.int32) * np.int32(len(raw))
    return pa.Array.from_buffers(pa.string(), n, [None, pa.py_buffer(off),
                                                  pa.py_buffer(raw * n)], null_count=0)


def _poses_table(log_id: str, result: Any, speed: np.ndarray) -> pa.Table:
    p = result.poses
    return pa.Table.from_arrays(
        [
            _repeated(log_id, len(p)),
            _numeric(result.segment, "int32"),
            _numeric(p.t_ns, "int64"),
            _numeric(p.x, "float64"),
            _numeric(p.y, "float64"),
            _numeric(p.z, "float64"),
            _numeric(p.yaw, "float64"),
            _numeric(speed, "float32", mask=~np.isfinite(speed)),
        ],
        schema=POSES_SCHEMA,
    )


def _agents_table(log_id: str, raw: RawLog) -> tuple[pa.Table | None, dict[str, int] | None]:
    if raw.agents is None or len(raw.agents) == 0:
        return None, None
    a, counts = clean_agents(raw.agents)
    cols: list[pa.Array] = [_repeated(log_id, len(a))]
    for name in AGENTS_SCHEMA.names[1:]:
        v = getattr(a, name)
        if name in ("agent_id", "category"):
            cols.append(arrow_strings([str(x) for x in v.tolist()]))
        elif v.dtype == np.float32:
            cols.append(_numeric(v, "float32", mask=~np.isfinite(v)))
        else:
            cols.append(_numeric(v, _NUMPY[AGENTS_SCHEMA.field(name).type]))
    return pa.Table.from_arrays(cols, schema=AGENTS_SCHEMA), counts


def _frames_table(log_id: str, raw: RawLog) -> pa.Table | None:
    f = raw.frames
    if f is None or len(f) == 0:
        return None
    order = np.argsort(np.asarray(f.t_ns), kind="stable")
    n = len(f)
    own = str(Path(raw.source).absolute())
    return pa.Table.from_arrays(
        [
            _repeated(log_id, n),
            _numeric(np.asarray(f.t_ns, np.int64)[order], "int64"),
            arrow_strings([f.sensor[i] for i in order]),
            _repeated(own, n) if f.source is None else arrow_strings([f.source[i] for i in order]),
            arrow_strings([f.format[i] for i in order]),
            _numeric(np.asarray(f.offset, np.int64)[order], "int64"),
        ],
        schema=FRAMES_SCHEMA,
    )


def _routes_table(log_id: str, raw: RawLog) -> pa.Table | None:
    r = raw.routes
    if r is None or len(r) == 0:
        return None
    return pa.Table.from_arrays(
        [
            _repeated(log_id, len(r)),
            _numeric(r.t_ns, "int64"),
            _numeric(r.seq, "int32"),
            _numeric(r.point, "int32"),
            _numeric(r.x, "float64"),
            _numeric(r.y, "float64"),
        ],
        schema=ROUTES_SCHEMA,
    )


def _summary(
    raw: RawLog, counts: dict[str, int], gap_ns: int, t: np.ndarray, xy: np.ndarray
) -> dict[str, Any]:
    length = float(np.sum(np.hypot(*np.diff(xy, axis=0).T))) if len(t) > 1 else 0.0
    return {
        "log_id": raw.log_id,
        "source": str(raw.source),
        "format": raw.format,
        **{k: v for k, v in raw.info.items()},
        "counts": counts,
        "gap_threshold_s": gap_ns / 1e9,
        "t_start_ns": int(t[0]),
        "t_end_ns": int(t[-1]),
        "duration_s": float((t[-1] - t[0]) / 1e9),
        "path_length_m": length,
        "warnings": list(raw.warnings),
    }


def ingest_unit(
    path: str | Path,
    fmt: str,
    options: IngestOptions | None = None,
    clean: CleanOptions | None = None,
    workers: int = 1,
) -> tuple[list[LogTables], dict[str, Any]]:
    """Read, check and clean every log in one input (a file or a bag/segment folder).

    ``workers > 1``: a format in :data:`~anchortools.ingest.registry.CHUNK_PARALLEL` (MCAP)
    splits the file between that many processes (the same logs as one process).

    Returns:
        The cleaned logs and the input's record (path, format, size, content hash).

    Raises:
        InputError: the input is bad (the message names the file and the problem).
    """
    path = Path(path)
    options = options or IngestOptions()
    clean = clean or CleanOptions()
    digest: dict[str, str] = {}
    hasher = threading.Thread(target=lambda: digest.setdefault("hash", file_digest(path)))
    hasher.start()  # hashing overlaps with decoding (hashlib releases the GIL)
    reader: Callable[..., Iterator[RawLog]] = reader_for(fmt, path)
    if workers > 1 and fmt in CHUNK_PARALLEL:
        reader = functools.partial(reader, workers=workers)
    out: list[LogTables] = []
    try:
        for raw in reader(path, options):
            res = clean_poses(raw.poses, raw.source, clean)
            speed = res.poses.speed
            poses = _poses_table(raw.log_id, res, speed)
            agents, agent_counts = _agents_table(raw.log_id, raw)
            frames = _frames_table(raw.log_id, raw)
            raw.warnings.extend(res.warnings)
            xy = np.stack([res.poses.x, res.poses.y], axis=1)
            record = _summary(raw, res.counts, res.gap_ns, res.poses.t_ns, xy)
            if agent_counts is not None:
                record["agents"] = agent_counts
            if frames is not None:
                record["frames"] = {"rows": frames.num_rows}
            routes = _routes_table(raw.log_id, raw)
            record.setdefault("route_source", None)
            if routes is not None and raw.routes is not None:
                record["routes"] = {"rows": routes.num_rows,
                                    "messages": len(np.unique(raw.routes.seq))}
            out.append(LogTables(raw.log_id, poses, agents, frames, record, routes))
    except InputError:
        raise
    except Exception as err:  # a library choking on damaged bytes is bad input, said in one line
        raise InputError(
            path, f"could not be read as {fmt} ({type(err).__name__}: {err})"
        ) from None
    finally:
        hasher.join()
    if not out:
        raise InputError(path, "no log found in this input")
    size = (
        sum(f.stat().st_size for f in path.rglob("*") if f.is_file())
        if path.is_dir()
        else path.stat().st_size
    )
    return out, {
        "path": os.path.abspath(path),  # absolute, as the later stages record their inputs
        "format": fmt,
        "bytes": size,
        "content_hash": digest.get("hash"),
    }


#: Per table, the columns worth dictionary-encoding (few distinct values). The others (times,
#: coordinates) are written plain: building a dictionary for 200k distinct doubles, only to
#: drop it, made up most of the write time of a poses table (about 5x faster now, and smaller).
DICTIONARY_COLUMNS: dict[str, tuple[str, ...]] = {
    "poses": ("log_id", "segment"),
    "agents": ("log_id", "agent_id", "category"),
    "frames": ("log_id", "sensor", "source", "format"),
    "routes": ("log_id", "t_ns", "seq"),
}


def write_log_tables(folder: str | Path, log: LogTables) -> None:
    """Write one cleaned log's tables into a (temporary) store folder."""
    tables = {"poses": log.poses, "agents": log.agents, "frames": log.frames,
              "routes": log.routes}
    for name, table in tables.items():
        if table is not None:
            write_partition(folder, name, log.log_id, table,
                            dictionary=DICTIONARY_COLUMNS[name])


def _unique_id(log_id: str, taken: set[str]) -> str:
    base = safe_id(log_id)
    cand, n = base, 1
    while cand in taken:
        n += 1
        cand = f"{base}-{n}"
    taken.add(cand)
    return cand


def _rename(log: LogTables, new_id: str) -> LogTables:
    if new_id == log.log_id:
        return log

    def relabel(t: pa.Table | None) -> pa.Table | None:
        if t is None:
            return None
        return t.set_column(0, "log_id", _repeated(new_id, t.num_rows))

    log.record["log_id"] = new_id
    log.record.setdefault("warnings", []).append(f"log id {log.log_id!r} was taken; renamed")
    return LogTables(
        new_id, relabel(log.poses), relabel(log.agents), relabel(log.frames), log.record,
        relabel(log.routes),
    )


def ingest(
    inputs: Iterable[str | Path],
    out: str | Path,
    *,
    fmt: str = "auto",
    options: IngestOptions | None = None,
    clean: CleanOptions | None = None,
    workers: int = 1,
    on_error: OnError = "fail",
    overwrite: bool = False,
    progress: bool = True,
    executor: cf.Executor | None = None,
) -> dict[str, Any]:
    """Ingest driving logs into a log store at ``out``.

    Args:
        inputs: files or folders (folders are searched for logs).
        out: the store folder to create.
        fmt: ``auto`` (by content) or a format name forced for every input.
        options: reader options (topic, clock, table mapping, preset).
        clean: cleaning thresholds.
        workers: processes reading inputs in parallel (one input per task); a single input
            of a format that can (MCAP) is split between them (chunk ranges, merged in order:
            the same store as one process).
        on_error: ``fail`` stops at the first bad input and writes nothing; ``skip`` writes the
            readable logs and lists each skipped input with its reason in the manifest.
        overwrite: replace an existing ``out``.
        progress: show a progress bar on stderr.
        executor: run the inputs on this ``concurrent.futures.Executor`` instead of a local
            process pool, e.g. a Dask cluster's ``Client.get_executor()``; one input is one
            task, and the store is assembled here, identical to a local run.

    Returns:
        The manifest written.

    Raises:
        InputError: bad input (with ``on_error="fail"``), or nothing readable at all.
    """
    options = options or IngestOptions()
    clean = clean or CleanOptions()
    inputs = list(inputs)
    # refuse a bad -o before the work
    OutputDir(out, overwrite=overwrite, inputs=inputs, kind="log_store")
    units, bad, ignored = discover(inputs, fmt)
    if bad and on_error == "fail":
        raise InputError(bad[0]["path"], bad[0]["reason"])
    skipped: list[dict[str, str]] = list(bad)
    if not units:
        raise InputError(", ".join(str(i) for i in inputs), "no driving logs found")

    with OutputDir(out, overwrite=overwrite, inputs=inputs, kind="log_store") as tmp:
        results: dict[int, tuple[list[LogTables], dict[str, Any]]] = {}
        bar = progress_bar(total=len(units), desc="ingest", unit="log", enabled=progress)

        def handle(i: int, fut_result: Any) -> None:
            results[i] = fut_result

        def record_error(i: int, err: InputError) -> None:
            if on_error == "fail":
                raise err
            skipped.append({"path": str(units[i][0]), "reason": err.message})

        if executor is None and (workers <= 1 or len(units) == 1):
            for i, (path, f) in enumerate(units):
                bar.set_postfix_str(path.name, refresh=False)
                try:
                    handle(i, ingest_unit(path, f, options, clean, workers))
                except InputError as err:
                    record_error(i, err)
                bar.update()
        else:
            own = executor is None
            pool = executor or process_pool(workers, "spawn")
            futs = {
                pool.submit(ingest_unit, path, f, options, clean): i
                for i, (path, f) in enumerate(units)
            }
            try:
                for fut in cf.as_completed(futs):
                    i = futs[fut]
                    try:
                        handle(i, fut.result())
                    except InputError as err:
                        record_error(i, err)
                    bar.update()
            finally:
                for f_ in futs:
                    f_.cancel()
                if own:
                    pool.shutdown(wait=True, cancel_futures=True)
        bar.close()

        if not results:
            first = skipped[0] if skipped else {"path": str(out), "reason": "nothing read"}
            raise InputError(first["path"], f"no readable log ({first['reason']})")

        taken: set[str] = set()
        logs: list[dict[str, Any]] = []
        input_records: list[dict[str, Any]] = []
        for i in sorted(results):  # deterministic ids whatever the completion order
            tables, rec = results[i]
            rec["logs"] = []
            for log in tables:
                log = _rename(log, _unique_id(log.log_id, taken))
                write_log_tables(tmp, log)
                logs.append(log.record)
                rec["logs"].append(log.log_id)
            input_records.append(rec)

        totals = {
            "inputs": len(units) + len(bad),
            "inputs_read": len(results),
            "inputs_skipped": len(skipped),
            "logs": len(logs),
            "poses": sum(r["counts"]["poses"] for r in logs),
            "segments": sum(r["counts"]["segments"] for r in logs),
            "agent_rows": sum(r.get("agents", {}).get("rows", 0) for r in logs),
            "frames": sum(r.get("frames", {}).get("rows", 0) for r in logs),
            "route_points": sum(r.get("routes", {}).get("rows", 0) for r in logs),
            "logs_with_route": sum(1 for r in logs if r.get("routes")),
        }
        warnings = [f"{r['log_id']}: {w}" for r in logs for w in r.get("warnings", [])]
        warnings += _ignored_summary(ignored)
        manifest = write_manifest(
            tmp,
            "log_store",
            parameters={
                "format": fmt,
                "options": asdict(options),
                "clean": asdict(clean),
                "on_error": on_error,
                "workers": workers,
            },
            inputs=input_records,
            counts=totals,
            logs=logs,
            skipped=skipped,
            ignored=ignored,
            warnings=warnings,
        )
    return manifest
