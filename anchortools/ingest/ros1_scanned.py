"""A ROS1 bag whose index rosbags could not read (cut, damaged or never written), read from
its whole chunks with :mod:`anchortools.ingest.ros1_scan` behind the slice of rosbags'
AnyReader interface the bag reader uses."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from anchortools.errors import InputError
from anchortools.ingest import ros1_scan

__all__ = ["ScannedBag", "scan_fallback"]


def scan_fallback(
    path: Path, why: str, warnings: list[str], unindexed: bool = False
) -> ScannedBag:
    """Read the whole chunks of a ROS1 bag whose index rosbags could not read (cut, damaged,
    or never written: ``unindexed``, as a recording that did not close leaves it)."""
    try:
        scan = ros1_scan.scan_ros1(path)
    except ros1_scan.BagDamage as err:
        raise InputError(path, f"truncated or damaged ROS1 bag: {err.why} at byte "
                               f"{err.offset}, no whole chunk before it") from None
    except OSError as err:
        raise InputError(path, f"not a readable ROS1 bag: {err}") from None
    if scan.damage_at is None and scan.end_whole >= scan.index_pos > 0:
        # every record is whole, yet rosbags refused the index: not a truncation
        raise InputError(path, f"not a readable ROS1 bag: {why}")
    where = (f"truncated at byte {scan.file_size}" if scan.truncated or scan.damage_at is None
             else f"damaged at byte {scan.damage_at} ({scan.damage})")
    if unindexed and scan.damage_at is None:
        where = "not indexed (the recording never closed)"
    if not scan.chunks or not scan.message_count:
        raise InputError(path, f"{where}: no whole chunk before the damage, nothing to read")
    warnings.append(f"{where}: read {scan.message_count} messages before the damage "
                    f"({len(scan.chunks)} whole chunk(s) up to byte {scan.end_whole}; the index "
                    "at the end of the file is missing or cut)")
    return ScannedBag(scan)


@dataclass
class _TopicInfo:
    msgtype: str
    msgcount: int


@dataclass
class _Conn:
    id: int
    topic: str
    msgtype: str


class ScannedBag:
    """The slice of AnyReader's interface :func:`_read` uses, over a :class:`Ros1Scan`."""

    is2 = False

    def __init__(self, scan: ros1_scan.Ros1Scan) -> None:
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore
        from rosbags.typesys.msg import normalize_msgtype

        self.scan = scan
        self.connections = [
            _Conn(c.id, _norm_topic(c.topic), normalize_msgtype(c.msgtype))
            for c in scan.connections.values()
        ]
        self._by_id = {c.id: c for c in self.connections}
        typs: dict[str, Any] = {}
        for raw, c in zip(scan.connections.values(), self.connections, strict=True):
            if raw.msgdef:
                typs.update(get_types_from_msg(raw.msgdef, c.msgtype))
        self.typestore = get_typestore(Stores.LATEST if not typs else Stores.EMPTY)
        self.typestore.register(typs)
        counts = scan.counts
        self.topics: dict[str, _TopicInfo] = {}
        for c in self.connections:
            ti = self.topics.setdefault(c.topic, _TopicInfo(c.msgtype, 0))
            ti.msgcount += counts[c.id]
        self.message_count = scan.message_count
        starts = [ch.start_ns for ch in scan.chunks if ch.start_ns is not None]
        ends = [ch.end_ns for ch in scan.chunks if ch.end_ns is not None]
        self.start_time = min(starts) if starts else 0
        self.end_time = max(ends) if ends else 0

    def messages(self, connections: list[_Conn]) -> Iterator[tuple[_Conn, int, bytes]]:
        """``(connection, log time ns, raw)`` of ``connections``, in file order."""
        for c, t, raw in self.scan.messages({c.id for c in connections}):
            yield self._by_id[c.id], t, raw

    def deserialize(self, raw: bytes, msgtype: str) -> Any:
        """One ROS 1 message decoded with the types the bag defines."""
        return self.typestore.deserialize_ros1(raw, msgtype)


def _norm_topic(name: str) -> str:
    return "/" * name.startswith("/") + "/".join(x for x in name.split("/") if x)
