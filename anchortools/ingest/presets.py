"""Table presets: known dataset layouts, told apart by their column names.

Two kinds:

* **column maps** (``store``, ``av2-city-se3``, ``euroc``): one pose per row, read by the
  generic streaming table reader through a :class:`ColumnMap`;
* **track tables** (``av2-scenario``, ``interaction``): one row per (track, time), where one
  track is the ego and every other track is an agent. These are read here, whole (one scenario
  or recording per file is small), by :func:`read_av2_scenario` and :func:`read_interaction`.

Column names are matched after :func:`norm_name`: surrounding spaces, a leading ``#`` and a
trailing unit in brackets are ignored (EuRoC writes ``#timestamp [ns]``, `` p_RS_R_x [m]``).
"""

from __future__ import annotations

import re
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from anchortools.errors import InputError
from anchortools.ingest.base import AgentArrays, PoseArrays, RawLog
from anchortools.store import safe_id

__all__ = [
    "MAPPING_COLUMN_KEYS",
    "MAPPING_OPTION_KEYS",
    "TABLE_PRESETS",
    "ColumnMap",
    "detect_preset",
    "norm_name",
    "preset_column_map",
    "read_av2_scenario",
    "read_interaction",
    "resolve_column",
]

#: Presets the table reader knows (``kitti`` and ``comma2k19`` are pose files, not tables).
TABLE_PRESETS = ("store", "av2-scenario", "av2-city-se3", "interaction", "euroc")

#: Keys of ``IngestOptions.mapping`` that name columns.
MAPPING_COLUMN_KEYS = (
    "log_id",
    "t_ns",
    "x",
    "y",
    "z",
    "yaw",
    "qw",
    "qx",
    "qy",
    "qz",
    "speed",
    "vx",
    "vy",
    "vz",
)
#: Keys of ``IngestOptions.mapping`` that are settings, not columns.
MAPPING_OPTION_KEYS = ("ego_track", "rate_hz", "times", "world_frame")

_TIME_FACTORS = {"ns": 1, "us": 1_000, "ms": 1_000_000, "s": 1_000_000_000}

_UNIT = re.compile(r"\s*\[[^\]]*\]\s*$")


def norm_name(name: str) -> str:
    """A column name without surrounding spaces, a leading ``#`` or a trailing ``[unit]``."""
    return _UNIT.sub("", name.strip().lstrip("#").strip()).strip()


def resolve_column(columns: Sequence[str], wanted: str) -> str | None:
    """The actual column for ``wanted``: an exact match first, then by :func:`norm_name`."""
    if wanted in columns:
        return wanted
    target = norm_name(wanted)
    hits = [c for c in columns if norm_name(c) == target]
    return hits[0] if len(hits) == 1 else None


@dataclass(frozen=True)
class ColumnMap:
    """Which columns hold one pose per row, and how to read them.

    Attributes:
        name: ``mapping``, ``store`` or a preset name (recorded in ``info``).
        columns: role -> actual column name; roles are :data:`MAPPING_COLUMN_KEYS`. Needs
            ``t_ns``, ``x``, ``y`` and either ``yaw`` or all of ``qw qx qy qz``.
        time_unit: unit of the ``t_ns`` column when it is numeric (``ns``, ``us``, ``ms``, ``s``).
        world_frame: the table's fixed frame, as ``info["world_frame"]`` reports it.
        child_frame: the body whose pose the rows give.
        log_id: the id of a table without a ``log_id`` column.
    """

    name: str
    columns: dict[str, str]
    time_unit: str = "ns"
    world_frame: str = "table"
    child_frame: str = "ego"
    log_id: str = "log"
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def time_factor(self) -> int:
        return _TIME_FACTORS[self.time_unit]


def _missing(path: Path, what: str, missing: Sequence[str], columns: Sequence[str]) -> InputError:
    shown = ", ".join(repr(c) for c in columns[:40]) + (" ..." if len(columns) > 40 else "")
    return InputError(
        path,
        f"missing column(s) {', '.join(repr(m) for m in missing)} for {what}; "
        f"the table has columns: {shown}",
    )


# --- detection ----------------------------------------------------------------------------

_SIGNATURES: dict[str, tuple[str, ...]] = {
    "av2-scenario": (
        "scenario_id",
        "track_id",
        "object_type",
        "timestep",
        "position_x",
        "position_y",
        "heading",
        "velocity_x",
        "velocity_y",
        "start_timestamp",
        "end_timestamp",
        "num_timestamps",
    ),
    "av2-city-se3": ("timestamp_ns", "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m"),
    "interaction": ("track_id", "frame_id", "timestamp_ms", "x", "y", "vx", "vy"),
    "euroc": (
        "timestamp",
        "p_RS_R_x",
        "p_RS_R_y",
        "p_RS_R_z",
        "q_RS_w",
        "q_RS_x",
        "q_RS_y",
        "q_RS_z",
    ),
    "store": ("t_ns", "x", "y", "z", "yaw"),
}


def detect_preset(columns: Sequence[str]) -> str | None:
    """The preset whose signature columns are all present (most specific first), or ``None``."""
    names = {norm_name(c) for c in columns}
    for preset, sig in _SIGNATURES.items():
        if all(s in names for s in sig):
            return preset
    return None


def preset_column_map(
    preset: str, columns: Sequence[str], path: Path, mapping: Mapping[str, str] | None = None
) -> ColumnMap:
    """The column map of a one-pose-per-row preset (``store``, ``av2-city-se3``, ``euroc``).

    Raises:
        InputError: a column the preset needs is missing.
    """
    if preset == "store":
        want = {"t_ns": "t_ns", "x": "x", "y": "y", "z": "z", "yaw": "yaw"}
        opt = {"log_id": "log_id", "speed": "speed"}
        frame, child, log_id = "table", "ego", safe_id(path.stem)
    elif preset == "av2-city-se3":
        want = {
            "t_ns": "timestamp_ns",
            "x": "tx_m",
            "y": "ty_m",
            "z": "tz_m",
            "qw": "qw",
            "qx": "qx",
            "qy": "qy",
            "qz": "qz",
        }
        opt = {}
        # the log's folder is named by its uuid; that is the log id AV2 itself uses
        frame, child, log_id = "city", "egovehicle", safe_id(path.parent.name or path.stem)
    elif preset == "euroc":
        want = {
            "t_ns": "timestamp",
            "x": "p_RS_R_x",
            "y": "p_RS_R_y",
            "z": "p_RS_R_z",
            "qw": "q_RS_w",
            "qx": "q_RS_x",
            "qy": "q_RS_y",
            "qz": "q_RS_z",
        }
        opt = {"vx": "v_RS_R_x", "vy": "v_RS_R_y", "vz": "v_RS_R_z"}
        frame, child, log_id = "euroc_world", "imu", safe_id(path.stem)
    else:
        raise InputError(path, f"preset {preset!r} is not a one-pose-per-row table preset")
    got: dict[str, str] = {}
    missing = []
    for role, name in want.items():
        col = resolve_column(columns, name)
        if col is None:
            missing.append(name)
        else:
            got[role] = col
    if missing:
        raise _missing(path, f"preset {preset}", missing, columns)
    for role, name in opt.items():
        col = resolve_column(columns, name)
        if col is not None:
            got[role] = col
    if preset == "euroc" and not all(k in got for k in ("vx", "vy", "vz")):
        for k in ("vx", "vy", "vz"):
            got.pop(k, None)
    world = (mapping or {}).get("world_frame", frame)
    return ColumnMap(preset, got, "ns", world, child, log_id)


# --- track tables ---------------------------------------------------------------------------


def _f64(df: pl.DataFrame, col: str) -> np.ndarray:
    return df.get_column(col).cast(pl.Float64).to_numpy().astype(np.float64, copy=False)


def _require(df: pl.DataFrame, cols: Sequence[str], path: Path, what: str) -> None:
    missing = [c for c in cols if c not in df.columns]
    if missing:
        raise _missing(path, what, missing, df.columns)


def _pose_info(path: Path, preset: str, frame: str, child: str, **extra: Any) -> dict[str, Any]:
    return {
        "pose_source": {
            "table": path.name,
            "preset": preset,
            "frame": frame,
            "child_frame": child,
            **extra,
        },
        "clock": "table",
        "candidates": [],
        "world_frame": frame,
    }


def read_av2_scenario(df: pl.DataFrame, path: Path, fmt: str = "parquet") -> Iterator[RawLog]:
    """Argoverse 2 motion-forecasting scenarios: ego = track ``AV``, every other track an agent.

    Time of timestep ``k`` is ``start_timestamp + k * (end - start) / (num_timestamps - 1)``
    (how ``av2.datasets.motion_forecasting.scenario_serialization`` interpolates it; 0.1 s in
    the released data). AV2 gives no box sizes, so agents' ``length``/``width`` are left null.
    One log per ``scenario_id``; the ego's ``z`` is 0 (scenarios are 2-D).

    Raises:
        InputError: missing columns, no ``AV`` track, or inconsistent timestamps.
    """
    need = _SIGNATURES["av2-scenario"]
    _require(df, need, path, "preset av2-scenario")
    if df.height == 0:
        raise InputError(path, "no poses: the scenario table has no rows")
    for (scenario,), sdf in df.partition_by(
        "scenario_id", maintain_order=True, as_dict=True
    ).items():
        sid = str(scenario)
        start = sdf.get_column("start_timestamp").unique()
        end = sdf.get_column("end_timestamp").unique()
        num = sdf.get_column("num_timestamps").unique()
        if len(start) != 1 or len(end) != 1 or len(num) != 1:
            raise InputError(path, f"scenario {sid}: start/end_timestamp or num_timestamps vary")
        t0, t1, n = round(float(start[0])), round(float(end[0])), int(num[0])
        if n < 2 or t1 <= t0:
            raise InputError(path, f"scenario {sid}: bad time span start={t0} end={t1} n={n}")
        step = (t1 - t0) / (n - 1)
        ts = sdf.get_column("timestep").cast(pl.Int64).to_numpy()
        if ts.min() < 0 or ts.max() >= n:
            raise InputError(path, f"scenario {sid}: timestep outside 0..{n - 1}")
        t_ns = t0 + np.rint(ts * step).astype(np.int64)
        warnings = []
        if abs(step - 1e8) > 1e6:
            warnings.append(f"timestep is {step / 1e9:.4f} s, not AV2's 0.1 s")
        is_ego = (sdf.get_column("track_id").cast(pl.String) == "AV").to_numpy()
        if not is_ego.any():
            raise InputError(path, f"scenario {sid}: no ego track (track_id 'AV')")
        vx, vy = _f64(sdf, "velocity_x"), _f64(sdf, "velocity_y")
        x, y, h = _f64(sdf, "position_x"), _f64(sdf, "position_y"), _f64(sdf, "heading")
        e = is_ego
        poses = PoseArrays(
            t_ns[e], x[e], y[e], np.zeros(int(e.sum())), h[e], np.hypot(vx[e], vy[e])
        )
        o = ~e
        nan = np.full(int(o.sum()), np.nan, dtype=np.float32)
        agents = AgentArrays(
            t_ns[o],
            sdf.get_column("track_id").cast(pl.String).to_numpy()[o],
            sdf.get_column("object_type").cast(pl.String).to_numpy()[o],
            x[o],
            y[o],
            h[o],
            nan,
            nan,
            vx[o],
            vy[o],
        )
        first = sdf.row(0, named=True)
        info = _pose_info(path, "av2-scenario", "city", "AV", track_id="AV")
        info.update(
            city=first.get("city"),
            map_id=first.get("map_id"),
            focal_track_id=first.get("focal_track_id"),
            timestep_s=step / 1e9,
            agent_sizes="none: AV2 scenarios carry no box sizes (length/width left null)",
            agent_tracks=len(set(agents.agent_id.tolist())),
        )
        yield RawLog(safe_id(sid), path, fmt, poses, agents, None, info, warnings)


def read_interaction(
    df: pl.DataFrame, path: Path, fmt: str, mapping: Mapping[str, str] | None = None
) -> Iterator[RawLog]:
    """INTERACTION track CSVs: one track is the ego, the others are agents.

    The ego is ``mapping["ego_track"]`` when given, else the track with the most rows (ties:
    the one seen first). With a ``case_id`` column (the prediction splits) each case is a log,
    ``<stem>_<case>``; else the file is one log. Yaw is ``psi_rad``, or the velocity direction
    where a file has no ``psi_rad`` (pedestrian tracks); ``timestamp_ms`` gives the time.

    Raises:
        InputError: missing columns, no rows, or an ``ego_track`` that is not in the file.
    """
    need = ("track_id", "timestamp_ms", "x", "y", "vx", "vy")
    _require(df, need, path, "preset interaction")
    if df.height == 0:
        raise InputError(path, "no poses: the track table has no rows")
    ego_opt = (mapping or {}).get("ego_track")
    if "case_id" in df.columns:
        case = df.get_column("case_id")
        if case.dtype.is_float() and bool((case == case.round(0)).all()):
            df = df.with_columns(pl.col("case_id").cast(pl.Int64))  # "1.0" -> "1"
        groups = df.partition_by("case_id", maintain_order=True, as_dict=True)
        parts = [(f"{path.stem}_{k[0]}", g) for k, g in groups.items()]
    else:
        parts = [(path.stem, df)]
    for log_name, g in parts:
        tid = g.get_column("track_id").cast(pl.String).to_numpy()
        if ego_opt is not None:
            ego, rule = str(ego_opt), "option ego_track"
            if not (tid == ego).any():
                known = ", ".join(dict.fromkeys(tid.tolist()))
                raise InputError(path, f"{log_name}: no track {ego!r} (tracks: {known})")
        else:
            names, first, counts = np.unique(tid, return_index=True, return_counts=True)
            best = np.flatnonzero(counts == counts.max())
            ego = str(names[best[np.argmin(first[best])]])
            rule = "track with the most frames"
        t_ns = g.get_column("timestamp_ms").cast(pl.Int64).to_numpy() * 1_000_000
        x, y, vx, vy = (_f64(g, c) for c in ("x", "y", "vx", "vy"))
        yaw = _f64(g, "psi_rad") if "psi_rad" in g.columns else np.arctan2(vy, vx)
        e = tid == ego
        o = ~e
        poses = PoseArrays(
            t_ns[e], x[e], y[e], np.zeros(int(e.sum())), yaw[e], np.hypot(vx[e], vy[e])
        )

        def opt(col: str, mask: np.ndarray, g: pl.DataFrame = g) -> np.ndarray:
            if col in g.columns:
                return _f64(g, col)[mask]
            return np.full(int(mask.sum()), np.nan)

        cat = (
            g.get_column("agent_type").cast(pl.String).fill_null("unknown").to_numpy()
            if "agent_type" in g.columns
            else np.full(len(tid), "unknown", dtype=object)
        )
        agents = AgentArrays(
            t_ns[o],
            tid[o],
            cat[o],
            x[o],
            y[o],
            yaw[o],
            opt("length", o),
            opt("width", o),
            vx[o],
            vy[o],
        )
        info = _pose_info(path, "interaction", "interaction_map", f"track {ego}", track_id=ego)
        info.update(ego_rule=rule, ego_category=str(cat[e][0]), agent_tracks=len(set(tid[o])))
        if "psi_rad" not in g.columns:
            info["yaw_source"] = "velocity direction (no psi_rad column)"
        yield RawLog(
            safe_id(log_name), path, fmt, poses, agents if len(agents) else None, None, info
        )
