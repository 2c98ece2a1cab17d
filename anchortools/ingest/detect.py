"""Find logs under a path and tell their format from their content, not only their suffix."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

from anchortools.errors import InputError

__all__ = ["FORMATS", "find_logs", "sniff_format"]

#: Format names accepted by ``--format`` (besides ``auto``).
FORMATS = ("mcap", "ros1", "ros2", "parquet", "csv", "feather", "kitti", "comma2k19")

MCAP_MAGIC = b"\x89MCAP0\r\n"
ROS1_MAGIC = b"#ROSBAG V2.0\n"
SQLITE_MAGIC = b"SQLite format 3\x00"
PARQUET_MAGIC = b"PAR1"
ARROW_MAGIC = b"ARROW1"
LFS_MAGIC = b"version https://git-lfs.github.com/spec/"

_TABLE_SUFFIXES = {".csv": "csv", ".tsv": "csv", ".txt": "csv"}


def _head(path: Path, n: int = 4096) -> bytes:
    with open(path, "rb") as fh:
        return fh.read(n)


def _is_comma_segment(path: Path) -> bool:
    return path.is_dir() and (path / "global_pose" / "frame_positions").is_file()


def _is_ros2_bag_dir(path: Path) -> bool:
    return path.is_dir() and (path / "metadata.yaml").is_file()


def _looks_like_kitti(head: bytes) -> bool:
    try:
        lines = [ln for ln in head.decode("ascii").splitlines()[:5] if ln.strip()]
    except UnicodeDecodeError:
        return False
    if not lines:
        return False
    try:
        return all(len([float(v) for v in ln.split()]) == 12 for ln in lines[:-1] or lines)
    except ValueError:
        return False


def sniff_format(path: str | Path) -> str | None:
    """The format of one log unit (file or folder), from its content; ``None`` if unknown.

    Raises:
        InputError: the path is missing, or a zero-byte file.
    """
    p = Path(path)
    if not p.exists():
        raise InputError(p, "no such file or folder")
    if p.is_dir():
        if _is_ros2_bag_dir(p):
            return "ros2"
        if _is_comma_segment(p):
            return "comma2k19"
        return None
    if p.stat().st_size == 0:
        raise InputError(p, "file is empty (0 bytes)")
    head = _head(p)
    if head.startswith(LFS_MAGIC):
        raise InputError(p, "is a Git LFS pointer, not the log itself (fetch it: git lfs pull)")
    if head.startswith(MCAP_MAGIC):
        return "mcap"
    if head.startswith(ROS1_MAGIC):
        return "ros1"
    if head.startswith(SQLITE_MAGIC):
        return "ros2"
    if head.startswith(PARQUET_MAGIC):
        return "parquet"
    if head.startswith(ARROW_MAGIC):
        return "feather"
    if _looks_like_kitti(head):
        return "kitti"
    suffix = p.suffix.lower()
    if suffix in _TABLE_SUFFIXES:
        try:
            head.decode("utf-8")
        except UnicodeDecodeError:
            return None
        return "csv"
    return None


def _is_sidecar(p: Path) -> bool:
    """Files read as part of another log (KITTI times, a bag's own storage files, a table's
    camera images)."""
    from anchortools.ingest.table_frames import is_table_frame

    if p.name.endswith("_times.txt") or p.name == "times.txt" or is_table_frame(p):
        return True
    parent = p.parent
    return _is_ros2_bag_dir(parent) or any(_is_comma_segment(a) for a in p.parents[:3])


#: An Argoverse 2 sensor log is a folder holding its ego poses in this file.
AV2_POSES = "city_SE3_egovehicle.feather"
#: What else an Argoverse 2 sensor log folder holds that is not a log of its own: lidar sweeps
#: and camera images (``sensors/``; the images are read as the log's frames), the sensors'
#: calibration, the map, the 3D cuboid annotations (not read).
AV2_SENSOR_DATA = frozenset({"sensors", "calibration", "map", "annotations.feather"})
#: The reason find_logs records for them.
AV2_PASSED = "Argoverse 2 sensor data, calibration, map or annotations (not a log)"


def find_logs(
    path: str | Path,
    passed: list[tuple[Path, str]] | None = None,
    _seen: set[Path] | None = None,
) -> Iterator[tuple[Path, str | None, str | None]]:
    """Yield ``(log_unit, format, problem)`` for a path: itself if a log, else every log below.

    Files found while searching a folder that are not logs are yielded with format ``None`` so
    the caller can list them as ignored; files that cannot even be sniffed (empty, a Git LFS
    pointer) come with the ``problem``. A bag folder or comma2k19 segment is one unit.
    Hidden entries (names starting with ``.``), folders already searched (symbolic-link
    loops such as ``ln -s . again``) and the sensor data beside an Argoverse 2 log's poses
    (:data:`AV2_SENSOR_DATA`) are not entered; they are appended to ``passed`` as
    ``(path, reason)``.
    """
    p = Path(path)
    if not p.exists():
        raise InputError(p, "no such file or folder")
    if p.is_file() or _is_ros2_bag_dir(p) or _is_comma_segment(p):
        yield p, sniff_format(p), None
        return
    seen = _seen if _seen is not None else set()
    real = p.resolve()
    if real in seen:
        if passed is not None:
            passed.append((p, "folder already searched (a symbolic-link loop?)"))
        return
    seen.add(real)
    try:
        children = sorted(p.iterdir())
    except OSError as err:
        raise InputError(p, f"cannot list the folder: {err.strerror or err}") from None
    av2 = (p / AV2_POSES).is_file()
    for child in children:
        if child.name.startswith("."):
            if passed is not None:
                passed.append((child, "hidden"))
            continue
        if av2 and child.name in AV2_SENSOR_DATA:
            if passed is not None:
                passed.append((child, AV2_PASSED))
            continue
        if child.is_dir():
            yield from find_logs(child, passed, seen)
        elif not _is_sidecar(child):
            try:
                yield child, sniff_format(child), None
            except InputError as err:
                yield child, None, err.message
