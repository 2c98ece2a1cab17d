"""Pose tables: Parquet, CSV and Feather (Arrow IPC), by content rather than suffix.

A table is read one of three ways:

1. ``options.mapping`` names the columns (``{"t_ns": "timestamp", "x": "px", "y": "py",
   "z": "pz", "yaw": "heading"}``, or ``qw qx qy qz`` instead of ``yaw``; optional ``log_id``,
   ``speed`` or ``vx vy [vz]``; ``options.time_unit`` gives the unit of a numeric time column);
2. ``options.preset`` names a dataset layout (:mod:`anchortools.ingest.presets`);
3. neither: the preset is detected from the column names; a table already in the store's
   ``poses`` columns (``log_id, t_ns, x, y, z, yaw[, speed]``) is read as it is.

One-pose-per-row tables are streamed: only the mapped columns are read, in batches, and each
``log_id`` is yielded as soon as its last row has been read (a table sorted by log holds one log
in memory at a time). CSV is parsed by polars with ``infer_schema_length=None`` (a column that is
``0`` for a thousand rows and ``3.14`` later is still a float).

KITTI and comma2k19 pose files are read by :mod:`anchortools.ingest.pose_files`; they are
re-exported here because the format registry names this module.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any, cast

import numpy as np
import polars as pl
import pyarrow.feather as pf

from anchortools.errors import InputError, squash
from anchortools.geometry import quat_to_yaw
from anchortools.ingest.base import INT64_NS_MAX, IngestOptions, PoseArrays, RawLog
from anchortools.ingest.pose_files import read_comma2k19, read_kitti
from anchortools.ingest.presets import (
    MAPPING_COLUMN_KEYS,
    MAPPING_OPTION_KEYS,
    TABLE_PRESETS,
    ColumnMap,
    detect_preset,
    preset_column_map,
    read_av2_scenario,
    read_interaction,
    resolve_column,
)
from anchortools.ingest.table_frames import table_frames
from anchortools.store import safe_id

__all__ = ["read_comma2k19", "read_kitti", "read_table_file", "scan_table", "table_format"]

#: Rows per streamed batch.
BATCH_ROWS = 262_144


def table_format(path: Path) -> str:
    """``parquet``, ``feather`` or ``csv``, from the file's first bytes.

    Raises:
        InputError: the bytes are none of these.
    """
    try:
        with open(path, "rb") as fh:
            head = fh.read(8192)
    except OSError as err:
        raise InputError(path, f"cannot open: {err.strerror or err}") from None
    if not head:
        raise InputError(path, "file is empty (0 bytes)")
    if head.startswith(b"PAR1"):
        return "parquet"
    if head.startswith(b"ARROW1") or head.startswith(b"FEA1"):
        return "feather"
    try:
        text = head.decode("utf-8")
    except UnicodeDecodeError as err:
        if err.start < len(head) - 4:  # not just a character cut at the end of the sample
            raise InputError(
                path, "not a Parquet, Feather or CSV file (unrecognised binary content)"
            ) from None
        text = head[: err.start].decode("utf-8")
    if "\x00" in text:
        raise InputError(path, "not a Parquet, Feather or CSV file (unrecognised binary content)")
    return "csv"


def _csv_separator(path: Path) -> str:
    with open(path, "rb") as fh:
        first = fh.readline(65536).decode("utf-8", errors="replace")
    if path.suffix.lower() == ".tsv" or ("\t" in first and "," not in first):
        return "\t"
    if ";" in first and "," not in first:
        return ";"
    return ","


def scan_table(path: Path, fmt: str | None = None) -> tuple[pl.LazyFrame, str]:
    """A lazy polars scan of a table file and its format (``parquet``, ``feather``, ``csv``).

    Raises:
        InputError: unrecognised or unreadable content.
    """
    fmt = fmt or table_format(path)
    try:
        if fmt == "parquet":
            lf = pl.scan_parquet(path, hive_partitioning=False, glob=False)
        elif fmt == "feather":
            with open(path, "rb") as fh:
                v1 = fh.read(4) == b"FEA1"
            # Feather v1 predates Arrow IPC; pyarrow reads it, polars does not
            if v1:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", DeprecationWarning)
                    # a pyarrow Table converts to a DataFrame (a Series only from an array)
                    lf = cast(pl.DataFrame, pl.from_arrow(pf.read_table(path))).lazy()
            else:
                lf = pl.scan_ipc(path, glob=False)
        else:
            lf = pl.scan_csv(
                path, separator=_csv_separator(path), infer_schema_length=None, glob=False
            )
        lf.collect_schema()
    except (pl.exceptions.PolarsError, OSError, ValueError) as err:
        raise InputError(path, f"unreadable {fmt} table ({_one_line(err)})") from None
    return lf, fmt


def _one_line(err: BaseException) -> str:
    return f"{type(err).__name__}: {squash(err)[:300]}"


def _mapping_column_map(path: Path, columns: list[str], options: IngestOptions) -> ColumnMap:
    mapping = dict(options.mapping or {})
    unknown = sorted(set(mapping) - set(MAPPING_COLUMN_KEYS) - set(MAPPING_OPTION_KEYS))
    if unknown:
        raise InputError(
            path,
            f"unknown mapping key(s) {', '.join(unknown)} "
            f"(known: {', '.join(MAPPING_COLUMN_KEYS + MAPPING_OPTION_KEYS)})",
        )
    if options.time_unit not in ("ns", "us", "ms", "s"):
        raise InputError(path, f"time unit {options.time_unit!r} is not one of ns, us, ms, s")
    need = ["t_ns", "x", "y"]
    has_quat = any(k in mapping for k in ("qw", "qx", "qy", "qz"))
    need += ["qw", "qx", "qy", "qz"] if has_quat else ["yaw"]
    absent_keys = [k for k in need if k not in mapping]
    if absent_keys:
        raise InputError(path, f"the column mapping has no {', '.join(absent_keys)} entry")
    got: dict[str, str] = {}
    missing: list[str] = []
    for role in MAPPING_COLUMN_KEYS:
        if role not in mapping:
            continue
        col = resolve_column(columns, mapping[role])
        if col is None:
            missing.append(mapping[role])
        else:
            got[role] = col
    if missing:
        shown = ", ".join(repr(c) for c in columns[:40])
        raise InputError(
            path,
            f"missing mapped column(s) {', '.join(repr(m) for m in missing)}; "
            f"the table has columns: {shown}",
        )
    return ColumnMap(
        "mapping",
        got,
        options.time_unit,
        mapping.get("world_frame", "table"),
        "ego",
        safe_id(path.stem),
    )


def _time_expr(col: str, dtype: pl.DataType, factor: int, path: Path) -> pl.Expr:
    c = pl.col(col)
    if isinstance(dtype, pl.Datetime):
        return c.dt.epoch("ns")
    if isinstance(dtype, pl.Duration):
        return c.dt.total_nanoseconds()
    if dtype.is_integer():
        return c.cast(pl.Int64) * factor
    if dtype.is_float() or dtype.is_decimal():
        return (c.cast(pl.Float64) * factor).round(0).cast(pl.Int64, strict=False)
    raise InputError(path, f"time column {col!r} has type {dtype}, not a number or a datetime")


_RAW_T = "__t_raw"


def _check_time_range(raw: np.ndarray, cmap: ColumnMap, path: Path) -> None:
    """Refuse a time column whose values, in nanoseconds, do not fit an int64 (a wrong
    ``--time-unit``, or nonsense values) instead of letting them wrap."""
    raw = np.asarray(raw, np.float64)
    finite = raw[np.isfinite(raw)]
    if not len(finite):
        return
    lo, hi = float(finite.min()), float(finite.max())
    if max(abs(lo), abs(hi)) * cmap.time_factor > INT64_NS_MAX:
        raise InputError(
            path,
            f"time column {cmap.columns['t_ns']!r} spans {lo:.6g} .. {hi:.6g} {cmap.time_unit}, "
            f"which overflows int64 nanoseconds (is --time-unit {cmap.time_unit} right?)",
        )
    if len(finite) < len(raw):
        raise InputError(
            path,
            f"time column {cmap.columns['t_ns']!r} has {len(raw) - len(finite)} NaN or inf "
            "value(s)",
        )


def _select(cmap: ColumnMap, schema: pl.Schema, path: Path) -> list[pl.Expr]:
    cols = cmap.columns
    out = [_time_expr(cols["t_ns"], schema[cols["t_ns"]], cmap.time_factor, path).alias("t")]
    dtype = schema[cols["t_ns"]]
    if dtype.is_integer() or dtype.is_float() or dtype.is_decimal():  # for the range check
        out.append(pl.col(cols["t_ns"]).cast(pl.Float64).alias(_RAW_T))
    for role in ("x", "y", "z", "yaw", "qw", "qx", "qy", "qz", "speed", "vx", "vy", "vz"):
        if role in cols:
            out.append(pl.col(cols[role]).cast(pl.Float64, strict=False).alias(role))
    if "log_id" in cols:
        out.append(pl.col(cols["log_id"]).cast(pl.String).alias("log_id"))
    return out


def _to_raw(df: pl.DataFrame, log_id: str, cmap: ColumnMap, path: Path, fmt: str) -> RawLog:
    """One log's rows (standard names from :func:`_select`) -> RawLog."""
    n = df.height

    def col(name: str) -> np.ndarray:
        return df.get_column(name).to_numpy().astype(np.float64, copy=False)

    if _RAW_T in df.columns:
        _check_time_range(df.get_column(_RAW_T).to_numpy(), cmap, path)
    if df.get_column("t").null_count():
        raise InputError(path, f"log {log_id}: {df.get_column('t').null_count()} rows have no time")
    t = df.get_column("t").to_numpy()
    z = col("z") if "z" in df.columns else np.zeros(n)
    if "yaw" in df.columns:
        yaw = col("yaw")
    else:
        q = np.stack([col("qx"), col("qy"), col("qz"), col("qw")])
        q /= np.linalg.norm(q, axis=0)  # quat_to_yaw wants unit quaternions; tables round them
        yaw = quat_to_yaw(q[0], q[1], q[2], q[3])
    if "speed" in df.columns:
        speed = col("speed")
    elif "vx" in df.columns and "vy" in df.columns:
        sq = col("vx") ** 2 + col("vy") ** 2 + (col("vz") ** 2 if "vz" in df.columns else 0.0)
        speed = np.sqrt(sq)
    else:
        speed = np.full(n, np.nan)
    x, y = col("x"), col("y")
    finite = np.isfinite(x) & np.isfinite(y) & np.isfinite(yaw)
    if not finite.any():
        raise InputError(path, f"log {log_id}: no finite poses (all {n} rows have NaN in x/y/yaw)")
    info: dict[str, Any] = {
        "pose_source": {
            "table": path.name,
            "preset": cmap.name,
            "columns": dict(cmap.columns),
            "time_unit": cmap.time_unit,
            "frame": cmap.world_frame,
            "child_frame": cmap.child_frame,
        },
        "clock": "table",
        "candidates": [],
        "world_frame": cmap.world_frame,
    }
    if "yaw" not in df.columns:
        info["yaw_source"] = "quaternion: heading of the body x axis"
    if "speed" not in df.columns and "vx" in df.columns:
        info["speed_source"] = "norm of the velocity columns"
    return RawLog(log_id, path, fmt, PoseArrays(t, x, y, z, yaw, speed), info=info)


def _stream_logs(lf: pl.LazyFrame, cmap: ColumnMap, path: Path, fmt: str) -> Iterator[RawLog]:
    """Yield one RawLog per log id, reading the selected columns in batches."""
    sel = lf.select(_select(cmap, lf.collect_schema(), path))
    if "log_id" not in cmap.columns:
        df = sel.collect()
        if df.height == 0:
            raise InputError(path, "no poses: the table has no rows")
        yield _to_raw(df, cmap.log_id, cmap, path, fmt)
        return
    # pass 1 (log id column only): where each log's rows end
    spans = (
        sel.select("log_id")
        .with_row_index("i")
        .group_by("log_id")
        .agg(pl.col("i").max().alias("last"))
        .sort("last")
        .collect()
    )
    if spans.height == 0:
        raise InputError(path, "no poses: the table has no rows")
    if spans.get_column("log_id").null_count():
        raise InputError(path, f"column {cmap.columns['log_id']!r} has empty log ids")
    last = dict(
        zip(spans.get_column("log_id").to_list(), spans.get_column("last").to_list(), strict=True)
    )
    order = spans.get_column("log_id").to_list()
    pending: dict[str, list[pl.DataFrame]] = {}
    done = 0  # logs in ``order`` already yielded
    offset = 0
    for batch in sel.collect_batches(chunk_size=BATCH_ROWS, maintain_order=True):
        if batch.height == 0:
            continue
        for (key,), part in batch.partition_by("log_id", maintain_order=True, as_dict=True).items():
            pending.setdefault(key, []).append(part)
        offset += batch.height
        while done < len(order) and last[order[done]] < offset:
            key = order[done]
            df = pl.concat(pending.pop(key))
            done += 1
            yield _to_raw(df, safe_id(str(key)), cmap, path, fmt)
    if done < len(order):  # the file changed between the passes
        raise InputError(path, "table changed while being read")


def read_table_file(path: Path, options: IngestOptions) -> Iterator[RawLog]:
    """Read a Parquet / CSV / Feather pose table: one RawLog per log.

    See the module docstring for how the columns are chosen. ``options.preset`` may be
    ``store``, ``av2-scenario``, ``av2-city-se3``, ``interaction`` or ``euroc``. Camera image
    files beside the table (:mod:`anchortools.ingest.table_frames`) become the log's frame
    references.

    Raises:
        InputError: unreadable bytes, missing columns (the message lists the table's columns),
            a table with no rows ("no poses"), or a log with no finite pose.
    """
    path = Path(path)
    for raw in _read_table_logs(path, options):
        refs, warnings, per_sensor = table_frames(path, raw.log_id, raw.poses.t_ns)
        if refs is not None:
            raw.frames = refs
            raw.info["frame_files"] = per_sensor
        raw.warnings.extend(warnings)
        yield raw


def _read_table_logs(path: Path, options: IngestOptions) -> Iterator[RawLog]:
    """The logs of :func:`read_table_file`, without their frames."""
    lf, fmt = scan_table(path)
    columns = list(lf.collect_schema().names())
    try:
        empty = lf.head(1).collect().height == 0
    except pl.exceptions.PolarsError as err:
        raise InputError(path, f"unreadable {fmt} table ({_one_line(err)})") from None
    if empty:
        shown = ", ".join(repr(c) for c in columns[:40])
        raise InputError(path, f"no poses: the table has no rows (columns: {shown})")
    mapping = dict(options.mapping or {})
    preset = options.preset
    if preset in ("kitti", "comma2k19"):
        raise InputError(path, f"preset {preset} is a pose-file format, not a table preset")
    if preset is not None and preset not in TABLE_PRESETS:
        raise InputError(
            path, f"unknown table preset {preset!r} (known: {', '.join(TABLE_PRESETS)})"
        )
    mapped = sorted(k for k in mapping if k in MAPPING_COLUMN_KEYS)
    if preset is not None and mapped:
        raise InputError(
            path, f"give a preset or a column mapping, not both (preset {preset}, mapping {mapped})"
        )
    try:
        if mapped:
            yield from _stream_logs(lf, _mapping_column_map(path, columns, options), path, fmt)
            return
        if preset is None:
            preset = detect_preset(columns)
        if preset is None:
            shown = ", ".join(repr(c) for c in columns[:40])
            raise InputError(
                path,
                "no column mapping given and the columns match no preset "
                f"({', '.join(TABLE_PRESETS)}); give a mapping such as "
                f"t_ns=...,x=...,y=...,yaw=...; the table has columns: {shown}",
            )
        if preset == "av2-scenario":
            yield from read_av2_scenario(lf.collect(), path, fmt)
        elif preset == "interaction":
            yield from read_interaction(lf.collect(), path, fmt, mapping)
        else:
            cmap = preset_column_map(preset, columns, path, mapping)
            yield from _stream_logs(lf, cmap, path, fmt)
    except pl.exceptions.PolarsError as err:
        raise InputError(path, f"unreadable {fmt} table ({_one_line(err)})") from None
