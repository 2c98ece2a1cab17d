"""Camera image files beside a table log, registered as frame references.

A pose table (Parquet / CSV / Feather) holds no pixels; its camera frames are image files named
by their timestamp in nanoseconds, ``<t_ns>.jpg`` (``.jpeg``) or ``<t_ns>.png``, in one folder
per sensor. Two layouts are recognised, both if present:

- **Argoverse 2 sensor logs**: ``<log>/sensors/cameras/<camera>/<t_ns>.jpg`` beside
  ``<log>/city_SE3_egovehicle.feather`` (any table in ``<log>``); the sensor is the camera name
  (``ring_front_center`` ...).
- **generic**: ``<table stem>_frames/<sensor>/<t_ns>.<ext>`` beside the table. A table of several
  logs (a ``log_id`` column) may give each log its own folder,
  ``<table stem>_frames/<log_id>/<sensor>/<t_ns>.<ext>``, used when it exists.

Each image becomes a ``frames/`` row with ``source`` = the image's absolute path, ``format`` =
``jpeg`` / ``png`` and ``offset`` = -1; ``t_ns`` is the file name. Images more than
:data:`SLACK_NS` outside the log's pose times, and files whose name is not an integer, are
skipped with one warning line per sensor and reason.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np

from anchortools.ingest.base import FrameRefs

__all__ = ["IMAGE_SUFFIXES", "SLACK_NS", "camera_folders", "is_table_frame", "table_frames"]

#: Image file suffixes and the ``format`` they are registered with.
IMAGE_SUFFIXES = {".jpg": "jpeg", ".jpeg": "jpeg", ".png": "png"}
#: How far outside the log's first and last pose an image may be and still belong to it.
SLACK_NS = 1_000_000_000
_TABLE_SUFFIXES = (".parquet", ".feather", ".arrow", ".ipc", ".csv", ".tsv", ".txt")


def camera_folders(table: Path, log_id: str) -> list[tuple[str, Path]]:
    """``(sensor, folder)`` of every image folder of the log ``log_id`` of ``table``."""
    out: list[tuple[str, Path]] = []
    av2 = table.parent / "sensors" / "cameras"
    if av2.is_dir():
        out += [(d.name, d) for d in sorted(av2.iterdir()) if d.is_dir()]
    generic = table.parent / f"{table.stem}_frames"
    if generic.is_dir():
        base = generic / log_id if (generic / log_id).is_dir() else generic
        out += [(d.name, d) for d in sorted(base.iterdir())
                if d.is_dir() and not d.name.startswith(".")]
    return out


def _holds_table(folder: Path, stem: str | None = None) -> bool:
    """Whether ``folder`` holds a table file (named ``stem`` + a table suffix, if given)."""
    try:
        return any(f.suffix.lower() in _TABLE_SUFFIXES and (stem is None or f.stem == stem)
                   and f.is_file() for f in folder.iterdir())
    except OSError:
        return False


def is_table_frame(path: Path) -> bool:
    """Whether ``path`` is an image file of one of the layouts above (a table's sidecar, not a
    log of its own)."""
    p = Path(path)
    if p.suffix.lower() not in IMAGE_SUFFIXES:
        return False
    up = p.parents
    if len(up) > 3 and up[1].name == "cameras" and up[2].name == "sensors" and \
            _holds_table(up[3]):
        return True
    return any(a.name.endswith("_frames") and _holds_table(a.parent, a.name[: -len("_frames")])
               for a in list(up)[1:3])


def _scan_folder(folder: Path) -> tuple[list[tuple[int, str, str]], int]:
    """``([(t_ns, format, absolute path)], files with a non-integer name)`` of one folder."""
    found, odd = [], 0
    for f in sorted(folder.iterdir()):
        fmt = IMAGE_SUFFIXES.get(f.suffix.lower())
        if fmt is None or not f.is_file():
            continue
        try:
            t = int(f.stem)
        except ValueError:
            odd += 1
            continue
        found.append((t, fmt, str(f.absolute())))
    return found, odd


def table_frames(table: Path, log_id: str, pose_t_ns: np.ndarray
                 ) -> tuple[FrameRefs | None, list[str], dict[str, int]]:
    """The image files of one table log as frame references.

    Returns:
        ``(refs or None, warnings, {sensor: images registered})``.
    """
    t = np.asarray(pose_t_ns, dtype=np.int64)
    lo, hi = (int(t.min()) - SLACK_NS, int(t.max()) + SLACK_NS) if len(t) else (0, -1)
    rows: list[tuple[int, str, str, str]] = []
    skipped: Counter[tuple[str, str]] = Counter()
    per_sensor: Counter[str] = Counter()
    for sensor, folder in camera_folders(table, log_id):
        found, odd = _scan_folder(folder)
        if odd:
            skipped[str(folder), "not named <t_ns>.<ext>"] += odd
        for ts, fmt, path in found:
            if lo <= ts <= hi:
                rows.append((ts, sensor, fmt, path))
                per_sensor[sensor] += 1
            else:
                skipped[str(folder), "outside the log's time range"] += 1
    warnings = [f"{folder}: {n} image file(s) skipped ({why})"
                for (folder, why), n in sorted(skipped.items())]
    if not rows:
        return None, warnings, dict(per_sensor)
    refs = FrameRefs(np.array([r[0] for r in rows], np.int64), [r[1] for r in rows],
                     [r[2] for r in rows], np.full(len(rows), -1, np.int64),
                     source=[r[3] for r in rows])
    return refs, warnings, dict(per_sensor)
