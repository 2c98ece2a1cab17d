"""``normalize``: a log store in, a sample store out (one unit of parallel work per log).

:func:`normalize_log` turns one log's poses (a pyarrow table with the log store's ``poses``
columns) into its sample rows and counts; map it with Ray or Dask as you like.
:func:`normalize` reads a whole log store, runs the logs in a process pool and writes the
sample store atomically.
"""

from __future__ import annotations

import concurrent.futures as cf
import os
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from anchortools.errors import InputError
from anchortools.normalize.nav import Route, SegmentNav, build_route, segment_nav
from anchortools.normalize.route_nav import RouteNav, prepare_route, route_nav_batch
from anchortools.normalize.smooth import smooth_xy
from anchortools.normalize.spec import TrajectorySpec
from anchortools.normalize.split import DEFAULT_FRACTIONS, assign_log_splits, split_counts
from anchortools.normalize.windows import KEPT, REASONS, candidate_grid, window_states
from anchortools.progress import progress_bar
from anchortools.schema import point_array, samples_schema, xy_array
from anchortools.store import (
    OutputDir,
    file_sha256,
    parts_sha256,
    read_manifest,
    read_parquet,
    table_logs,
    write_manifest,
    write_partition,
)
from anchortools.workers import process_pool

__all__ = [
    "NAV_COUNTS",
    "NavFn",
    "RouteNavFn",
    "log_routes",
    "normalize",
    "normalize_log",
    "normalize_log_with",
]

#: Per-sample notes (the sample is kept): what had to be padded or clamped.
NAV_COUNTS: tuple[str, ...] = (
    "path_padded",
    "target_point_short",
    "target_point_next_short",
    "command_route_short",
    "before_route",
    "route_far",
)
_REQUIRED = ("log_id", "segment", "t_ns", "x", "y", "yaw")
_ROW_KEYS = (
    "segment",
    "t0_ns",
    "history",
    "future",
    "path",
    "speed",
    "accel",
    "yaw_rate",
    "target_point",
    "target_point_next",
    "command",
    "nav_source",
)
#: The nav step: ``(route, t0_ns, x0, y0, yaw0, spec) -> SegmentNav`` for one segment's windows.
NavFn = Callable[
    [Route, np.ndarray, np.ndarray, np.ndarray, np.ndarray, TrajectorySpec], SegmentNav
]
#: The route nav step: ``(route, x0, y0, yaw0, spec) -> RouteNav`` for windows of one route.
RouteNavFn = Callable[[Route, np.ndarray, np.ndarray, np.ndarray, TrajectorySpec], RouteNav]


def _empty_counts() -> dict[str, Any]:
    return {
        "segments": 0,
        "too_short_segments": 0,
        "unsmoothed_segments": 0,
        "windows": 0,
        "samples": 0,
        "dropped": dict.fromkeys(REASONS, 0),
        "nav": dict.fromkeys(NAV_COUNTS, 0),
        "commands": {str(c): 0 for c in (1, 2, 3, 4, 5, 6)},
        "speed_from_log": 0,
        "nav_source": {"route": 0, "driven": 0},
    }


def log_routes(
    routes: pa.Table | None, spec: TrajectorySpec
) -> tuple[np.ndarray, list[Route | None]]:
    """One log's route messages: ``(t_ns (M,), routes)`` in time order (``None``: no length).

    ``routes`` holds the log store's ``routes`` rows of one log (any order).
    """
    if routes is None or routes.num_rows == 0:
        return np.zeros(0, np.int64), []
    seq = np.asarray(routes.column("seq").to_numpy(), np.int64)
    point = np.asarray(routes.column("point").to_numpy(), np.int64)
    t = np.asarray(routes.column("t_ns").to_numpy(), np.int64)
    x = np.asarray(routes.column("x").to_numpy(), np.float64)
    y = np.asarray(routes.column("y").to_numpy(), np.float64)
    order = np.lexsort((point, seq))
    seq, t, x, y = seq[order], t[order], x[order], y[order]
    starts = np.flatnonzero(np.r_[True, np.diff(seq) != 0])
    ends = np.r_[starts[1:], len(seq)]
    msg_t = t[starts]
    by_t = np.argsort(msg_t, kind="stable")
    out = [prepare_route(x[a:b], y[a:b], spec) for a, b in zip(starts, ends, strict=True)]
    return msg_t[by_t], [out[i] for i in by_t]


def _route_inputs(
    msg_t: np.ndarray,
    msgs: list[Route | None],
    t0: np.ndarray,
    x0: np.ndarray,
    y0: np.ndarray,
    yaw0: np.ndarray,
    spec: TrajectorySpec,
    route_fn: RouteNavFn,
    nv: SegmentNav,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Replace ``nv``'s target points and command by the route's where a route applies.

    Each window uses the latest route message at or before its t0 (never a later one). Returns
    the windows' nav source (``route`` / ``driven``) and two masks: windows before the first
    route message, and windows whose route was farther than ``route_max_offset_m``.
    """
    src = np.full(len(t0), "driven", dtype=object)
    far = np.zeros(len(t0), bool)
    if not msgs:
        return src, far.copy(), far
    m = np.searchsorted(msg_t, t0, side="right") - 1
    for k in np.unique(m[m >= 0]):
        route = msgs[int(k)]
        w = np.flatnonzero(m == k)
        if route is None:
            continue
        rn = route_fn(route, x0[w], y0[w], yaw0[w], spec)
        near = rn.offset <= spec.route_max_offset_m
        far[w[~near]] = True
        u = w[near]
        nv.target_point[u] = rn.target_point[near]
        nv.target_point_next[u] = rn.target_point_next[near]
        nv.target_point_short[u] = rn.target_point_short[near]
        nv.target_point_next_short[u] = rn.target_point_next_short[near]
        nv.command[u] = rn.command[near]
        nv.command_short[u] = rn.command_short[near]
        src[u] = "route"
    return src, m < 0, far


def _columns(table: pa.Table) -> dict[str, np.ndarray]:
    missing = [c for c in _REQUIRED if c not in table.column_names]
    if missing:
        raise ValueError(f"poses table lacks column(s) {missing}")
    ids = table.column("log_id").unique().to_pylist()
    if len(ids) > 1:
        raise ValueError(f"poses table holds {len(ids)} logs; pass one log at a time")
    out: dict[str, np.ndarray] = {"log_id": np.asarray(ids, dtype=object)}
    for name, dtype in (
        ("segment", np.int64),
        ("t_ns", np.int64),
        ("x", np.float64),
        ("y", np.float64),
        ("yaw", np.float64),
    ):
        col = table.column(name)
        if col.null_count:
            raise ValueError(f"column {name} has {col.null_count} null value(s)")
        out[name] = np.asarray(col.to_numpy(), dtype=dtype)
    if "speed" in table.column_names:
        out["speed"] = np.asarray(
            table.column("speed").to_numpy(zero_copy_only=False), dtype=np.float64
        )
    else:
        out["speed"] = np.full(table.num_rows, np.nan)
    for name in ("x", "y", "yaw"):
        if not np.isfinite(out[name]).all():
            raise ValueError(f"column {name} has non-finite values")
    seg, t = out["segment"], out["t_ns"]
    order_ok = np.all((np.diff(seg) > 0) | ((np.diff(seg) == 0) & (np.diff(t) > 0)))
    if len(t) > 1 and not order_ok:
        raise ValueError("rows are not sorted by (segment, t_ns) without duplicates")
    return out


def normalize_log(
    poses: pa.Table,
    spec: TrajectorySpec,
    routes: pa.Table | None = None,
    split: str = "train",
) -> tuple[pa.Table, dict[str, Any]]:
    """Samples and counts of one log.

    Args:
        poses: one log's rows of the log store's ``poses`` table (``log_id, segment, t_ns, x,
            y, yaw`` required, ``speed`` optional), sorted by ``(segment, t_ns)``.
        spec: the trajectory spec.
        routes: the log's rows of the log store's ``routes`` table, or ``None``. Where a
            route applies, the target points and the command come from it
            (:mod:`anchortools.normalize.route_nav`); elsewhere from the driven path. The
            ``nav_source`` column says which.
        split: the log's split, written in every row's ``split`` column.

    Returns:
        ``(table, counts)``: rows with :func:`anchortools.schema.samples_schema` of the spec,
        sorted by ``(segment, t0_ns)``, and this log's counts (windows, samples, dropped per
        reason, nav notes, commands).

    Raises:
        ValueError: the table lacks columns, holds several logs, or is unsorted.
    """
    return normalize_log_with(poses, spec, segment_nav, routes=routes, split=split)


def normalize_log_with(
    poses: pa.Table,
    spec: TrajectorySpec,
    nav: NavFn,
    *,
    routes: pa.Table | None = None,
    route_fn: RouteNavFn = route_nav_batch,
    split: str = "train",
) -> tuple[pa.Table, dict[str, Any]]:
    """:func:`normalize_log` with the nav steps ``nav`` and ``route_fn`` (e.g.
    :func:`anchortools.normalize.nav.segment_nav_reference` and
    :func:`anchortools.normalize.route_nav.route_nav_batch_reference`, the per-window
    definitions)."""
    msg_t, msgs = log_routes(routes, spec)
    schema = samples_schema(spec.history_steps, spec.steps, spec.path_points)
    counts = _empty_counts()
    if poses.num_rows == 0:
        return schema.empty_table(), counts
    cols = _columns(poses)
    log_id = str(cols["log_id"][0])
    seg_all = cols["segment"]
    bounds = np.flatnonzero(np.diff(seg_all)) + 1
    starts = np.concatenate([[0], bounds])
    ends = np.concatenate([bounds, [len(seg_all)]])
    counts["segments"] = len(starts)

    parts: dict[str, list[np.ndarray]] = {k: [] for k in _ROW_KEYS}
    dropped = np.zeros(len(REASONS), np.int64)
    nav_counts: Counter[str] = Counter()
    commands = np.zeros(7, np.int64)
    for i, (a, b) in enumerate(zip(starts, ends, strict=True)):
        t = cols["t_ns"][a:b]
        x, y = cols["x"][a:b], cols["y"][a:b]
        segment = int(seg_all[a])
        t0, reason = candidate_grid(t, spec, first=i == 0, last=i == len(starts) - 1)
        counts["windows"] += len(t0)
        if reason[0] == REASONS.index("too_short_segment"):
            counts["too_short_segments"] += 1
        if spec.smooth == "savgol":
            x, y, applied = smooth_xy(t, x, y, spec.savgol_window_s, spec.savgol_polyorder)
            counts["unsmoothed_segments"] += int(not applied)
        ok = reason == KEPT
        if ok.any():
            yaw_u = np.unwrap(cols["yaw"][a:b])
            st = window_states(t, x, y, yaw_u, cols["speed"][a:b], t0[ok], spec)
            sub = np.full(ok.sum(), KEPT, np.int8)
            sub[st.max_step_speed > spec.max_speed] = REASONS.index("implausible_speed")
            bad_acc = (sub == KEPT) & (st.max_accel > spec.max_accel)
            sub[bad_acc] = REASONS.index("implausible_accel")
            if spec.drop_stationary:
                still = (sub == KEPT) & (st.max_displacement < spec.stationary_m)
                sub[still] = REASONS.index("stationary")
            w = np.flatnonzero(sub == KEPT)
            if len(w):
                route = build_route(t, x, y, spec)
                nv = nav(route, t0[ok][w], st.x0[w], st.y0[w], st.yaw0[w], spec)
                src, before, far = _route_inputs(msg_t, msgs, t0[ok][w], st.x0[w], st.y0[w],
                                                 st.yaw0[w], spec, route_fn, nv)
                padded = nv.path_padded
                keep = np.ones(len(w), bool)
                if spec.path_short == "drop":
                    sub[w[padded]] = REASONS.index("path_short")
                    keep = ~padded
                else:
                    nav_counts["path_padded"] += int(padded.sum())
                wk = w[keep]
                nav_counts["target_point_short"] += int(nv.target_point_short[keep].sum())
                nav_counts["target_point_next_short"] += int(nv.target_point_next_short[keep].sum())
                nav_counts["command_route_short"] += int(nv.command_short[keep].sum())
                nav_counts["before_route"] += int(before[keep].sum())
                nav_counts["route_far"] += int(far[keep].sum())
                commands += np.bincount(nv.command[keep], minlength=7)[:7]
                parts["segment"].append(np.full(len(wk), segment, np.int32))
                parts["t0_ns"].append(t0[ok][wk])
                parts["history"].append(st.history[wk])
                parts["future"].append(st.future[wk])
                parts["path"].append(nv.path[keep])
                parts["speed"].append(st.speed[wk])
                parts["accel"].append(st.accel[wk])
                parts["yaw_rate"].append(st.yaw_rate[wk])
                parts["target_point"].append(nv.target_point[keep])
                parts["target_point_next"].append(nv.target_point_next[keep])
                parts["command"].append(nv.command[keep])
                parts["nav_source"].append(src[keep])
                counts["speed_from_log"] += int(st.speed_from_log[wk].sum())
            reason[np.flatnonzero(ok)] = sub
        dropped += np.bincount(reason[reason != KEPT], minlength=len(REASONS))

    counts["dropped"].update({r: int(c) for r, c in zip(REASONS, dropped, strict=True) if c})
    counts["nav"].update(nav_counts)
    counts["commands"].update({str(c): int(commands[c]) for c in range(1, 7) if commands[c]})
    n = sum(len(v) for v in parts["t0_ns"])
    counts["samples"] = n
    if n == 0:
        return schema.empty_table(), counts
    rows = {k: np.concatenate(v) for k, v in parts.items()}
    n_route = int((rows["nav_source"] == "route").sum())
    counts["nav_source"] = {"route": n_route, "driven": n - n_route}
    h, f, p = spec.history_steps, spec.steps, spec.path_points
    t0_arr, seg_arr = rows["t0_ns"], rows["segment"]
    ids = [f"{log_id}:{s}:{t}" for s, t in zip(seg_arr.tolist(), t0_arr.tolist(), strict=True)]
    arrays = [
        pa.array(ids, pa.string()),
        pa.array([log_id] * n, pa.string()),
        pa.array(seg_arr, pa.int32()),
        pa.array(t0_arr, pa.int64()),
        xy_array(rows["history"].reshape(n, h, 2)),
        xy_array(rows["future"].reshape(n, f, 2)),
        xy_array(rows["path"].reshape(n, p, 2)),
        pa.array(rows["speed"].astype(np.float32)),
        pa.array(rows["accel"].astype(np.float32)),
        pa.array(rows["yaw_rate"].astype(np.float32)),
        point_array(rows["target_point"]),
        point_array(rows["target_point_next"]),
        pa.array(rows["command"].astype(np.int8)),
        pa.array(rows["nav_source"].tolist(), pa.string()),
        pa.array([split] * n, pa.string()),
    ]
    return pa.Table.from_arrays(arrays, schema=schema), counts


def _add_counts(total: dict[str, Any], part: dict[str, Any]) -> None:
    for k, v in part.items():
        if isinstance(v, dict):
            for kk, vv in v.items():
                total[k][kk] = total[k].get(kk, 0) + vv
        else:
            total[k] += v


def _log_partitions(
    logs_dir: Path, manifest: dict[str, Any]
) -> tuple[dict[str, list[Path]], list[str]]:
    """``{log_id: [poses part, ...]}`` of a log store (:func:`anchortools.store.table_logs`),
    and warnings."""
    warnings: list[str] = []
    found = table_logs(logs_dir, "poses")
    listed = [rec.get("log_id") for rec in manifest.get("logs", []) if isinstance(rec, dict)]
    listed_set = {x for x in listed if isinstance(x, str)}
    if listed_set:
        for lid in sorted(listed_set - set(found)):
            warnings.append(f"log {lid} is listed in the manifest but has no poses partition")
        for lid in sorted(set(found) - listed_set):
            warnings.append(f"log {lid} has a poses partition but is not listed in the manifest")
    return found, warnings


def _read_log(paths: list[str], log_id: str) -> pa.Table:
    """One log's parts of a table, read in order as one table (a part whose columns differ
    from the first's refused, naming it)."""
    tables = [_read_part(p, log_id) for p in paths]
    for p, t in zip(paths[1:], tables[1:], strict=True):
        if not t.schema.equals(tables[0].schema):
            raise InputError(p, f"its columns differ from those of {paths[0]}")
    return pa.concat_tables(tables)


def _log_folder(parts: list[str] | list[Path]) -> Path:
    """The one part of a log, or the folder that holds its several parts."""
    return Path(parts[0]) if len(parts) == 1 else Path(os.path.commonpath(parts))


def _inputs_entry(logs_dir: Path, parts: list[Path]) -> dict[str, str]:
    """A log's table in the manifest's ``inputs``: its one part file and that file's SHA-256,
    or the folder of its parts and the SHA-256 of its parts in order (:func:`parts_sha256`)."""
    where = _log_folder(parts)
    digest = file_sha256(where) if len(parts) == 1 else parts_sha256(where, parts)
    return {"path": str(where.relative_to(logs_dir)), "sha256": digest}


def _read_part(path: str, log_id: str) -> pa.Table:
    table = read_parquet(path)
    if "log_id" not in table.column_names:  # Hive partition column dropped by the writer
        table = table.append_column("log_id", pa.array([log_id] * table.num_rows, pa.string()))
    ids = set(table.column("log_id").unique().to_pylist())
    if ids and ids != {log_id}:
        raise InputError(path, f"holds log_id(s) {sorted(ids)} but sits in log_id={log_id}")
    return table


def _run_one(
    log_id: str,
    paths: list[str],
    spec: TrajectorySpec,
    routes_paths: list[str] | None = None,
    split: str = "train",
) -> tuple[str, pa.Table, dict[str, Any]]:
    table = _read_log(paths, log_id)
    routes = None
    if routes_paths:
        routes = _read_log(routes_paths, log_id)
        missing = [c for c in ("t_ns", "seq", "point", "x", "y") if c not in routes.column_names]
        if missing:
            raise InputError(routes_paths[0], f"routes partition lacks column(s) {missing}")
    try:
        out, counts = normalize_log(table, spec, routes=routes, split=split)
    except ValueError as err:
        raise InputError(_log_folder(paths), str(err)) from None
    return log_id, out, counts


def normalize(
    logs_dir: str | Path,
    out_dir: str | Path,
    spec: TrajectorySpec | None = None,
    *,
    workers: int = 1,
    overwrite: bool = False,
    progress: bool = True,
    executor: cf.Executor | None = None,
    split: tuple[float, float, float] = DEFAULT_FRACTIONS,
    split_seed: int = 0,
) -> dict[str, Any]:
    """Make a sample store from a log store.

    Args:
        logs_dir: a log store (``manifest.json`` of kind ``log_store`` and ``poses/``).
        out_dir: the sample store to write (``manifest.json`` + ``samples/log_id=ID/``).
        spec: the trajectory spec (default: the ``simlingo`` preset).
        workers: processes; each log is one unit of work.
        overwrite: replace an existing ``out_dir``.
        progress: show a progress bar on stderr (auto-hidden when not a terminal).
        executor: run the logs on this ``concurrent.futures.Executor`` instead of a local
            process pool (e.g. a Dask cluster's ``Client.get_executor()``); one log per task.
        split: fractions of logs for train / val / test
            (:func:`anchortools.normalize.split.assign_log_splits`, stratified by the log
            store's ``scenario`` of each log where it records one).
        split_seed: seed of the split's hash.

    Returns:
        The manifest written (spec, inputs, split, nav sources, counts in total and per log,
        warnings).

    Raises:
        InputError: not a log store, unreadable or malformed partitions, an existing output
            without ``overwrite``, or no window survived (nothing is written).
    """
    spec = spec or TrajectorySpec()
    logs_dir, out_dir = Path(logs_dir), Path(out_dir)
    if workers < 1:
        raise InputError(out_dir, f"workers must be >= 1, got {workers}")
    # refuse a bad -o before the work
    OutputDir(out_dir, overwrite=overwrite, inputs=[logs_dir], kind="samples")
    manifest_in = read_manifest(logs_dir, kind="log_store")
    parts, warnings = _log_partitions(logs_dir, manifest_in)
    route_parts = table_logs(logs_dir, "routes", optional=True)
    records = {r.get("log_id"): r for r in manifest_in.get("logs", []) if isinstance(r, dict)}
    groups = {lid: (records.get(lid) or {}).get("scenario") for lid in parts}
    try:
        assignment, split_warnings = assign_log_splits(list(parts), split, split_seed, groups)
    except ValueError as err:
        raise InputError(out_dir, f"--split: {err}") from None
    warnings.extend(split_warnings)
    inputs = {
        "logs_dir": str(logs_dir.absolute()),
        "manifest_sha256": file_sha256(logs_dir / "manifest.json"),
        "poses": {lid: _inputs_entry(logs_dir, p) for lid, p in parts.items()},
        "routes": {lid: _inputs_entry(logs_dir, p) for lid, p in route_parts.items()},
    }

    def job(lid: str) -> tuple[Any, ...]:
        rp = route_parts.get(lid)
        return (lid, [str(p) for p in parts[lid]], spec,
                None if rp is None else [str(p) for p in rp], assignment[lid])

    results: dict[str, tuple[pa.Table, dict[str, Any]]] = {}
    bar = progress_bar(total=len(parts), desc="normalize", unit="log", enabled=progress)
    try:
        if executor is None and (workers == 1 or len(parts) == 1):
            for lid in parts:
                _, table, counts = _run_one(*job(lid))
                results[lid] = (table, counts)
                bar.update()
        else:
            own = executor is None
            pool = executor or process_pool(workers, "spawn")
            try:
                futs = [pool.submit(_run_one, *job(lid)) for lid in parts]
                for fut in cf.as_completed(futs):
                    lid, table, counts = fut.result()
                    results[lid] = (table, counts)
                    bar.update()
            finally:
                if own:
                    pool.shutdown(wait=True, cancel_futures=True)
    finally:
        bar.close()

    total = _empty_counts()
    total["logs"] = len(parts)
    total["logs_with_samples"] = 0
    per_log: dict[str, dict[str, Any]] = {}
    for lid in sorted(results):
        table, counts = results[lid]
        per_log[lid] = counts
        _add_counts(total, counts)
        total["logs_with_samples"] += int(table.num_rows > 0)
        if table.num_rows == 0:
            warnings.append(f"log {lid}: no sample survived ({counts['windows']} windows)")
    if total["samples"] == 0:
        raise InputError(
            logs_dir,
            f"no sample survived: {total['windows']} windows, dropped "
            f"{ {k: v for k, v in total['dropped'].items() if v} }",
        )
    if total["unsmoothed_segments"]:
        warnings.append(
            f"{total['unsmoothed_segments']} segment(s) shorter than the Savitzky-Golay window "
            "were left unsmoothed"
        )
    nav_per_log = {}
    for lid, c in per_log.items():
        ns = c["nav_source"]
        nav_per_log[lid] = ("route" if ns["route"] and not ns["driven"] else
                            "driven" if ns["driven"] and not ns["route"] else
                            "mixed" if ns["route"] else "none")
        c["split"] = assignment[lid]
        c["route_topic"] = ((records.get(lid) or {}).get("route_source") or {}).get("topic")
    driven_logs = sorted(lid for lid, v in nav_per_log.items() if v in ("driven", "mixed"))
    if driven_logs:
        warnings.append(
            f"{len(driven_logs)} log(s) have samples whose target points and command come from "
            "the driven path (no usable route): their rows carry nav_source='driven'"
        )
    split_info = {
        "by": "log",
        "method": "sha256(seed:log_id) order within each group; n >= 3 logs: "
                  "max(1, round(n*f)) to val and test",
        "seed": int(split_seed),
        "fractions": dict(zip(("train", "val", "test"), (float(f) for f in split), strict=True)),
        "stratify_by": "scenario" if any(groups.values()) else None,
        "groups": {lid: g for lid, g in sorted(groups.items()) if g},
        "logs": dict(sorted(assignment.items())),
        "counts": split_counts(assignment),
        "samples": {s_: sum(per_log[lid]["samples"] for lid in per_log if assignment[lid] == s_)
                    for s_ in ("train", "val", "test")},
    }
    with OutputDir(out_dir, overwrite=overwrite, inputs=[logs_dir], kind="samples") as tmp:
        for lid in sorted(results):
            table = results[lid][0]
            if table.num_rows:
                write_partition(tmp, "samples", lid, table)
        return write_manifest(
            tmp,
            "samples",
            spec=spec.to_dict(),
            schema={
                "history_steps": spec.history_steps,
                "steps": spec.steps,
                "path_points": spec.path_points,
                "frame": "ego REP-103 (x forward, y left)",
            },
            inputs=inputs,
            parameters={"workers": workers, "split": list(split), "split_seed": split_seed},
            counts=total,
            logs=per_log,
            split=split_info,
            nav={
                "sources": nav_per_log,
                "rule": "target points and command from the log's route (the latest route "
                        "message at or before t0, within route_max_offset_m of the ego) where "
                        "there is one; else from the driven path",
            },
            warnings=warnings,
        )
