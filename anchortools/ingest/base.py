"""What every log reader returns, and the options it is given.

A reader turns one log (a file, a bag folder, a comma2k19 segment folder ...) into one or more
:class:`RawLog` objects: ego poses in the log's own world frame, in the order they were read
(not yet sorted or cleaned), plus agents and camera-frame references where the log has them.
Cleaning, segmenting and writing are the ingest pipeline's job (``anchortools.ingest.clean``),
so every reader gets them the same.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Protocol

import numpy as np

__all__ = [
    "INT64_NS_MAX",
    "AgentArrays",
    "Clock",
    "FrameRefs",
    "IngestOptions",
    "PoseArrays",
    "PoseBuilder",
    "RawLog",
    "ReadFn",
    "RouteArrays",
    "seconds_to_ns",
]

Clock = Literal["auto", "header", "log"]


@dataclass
class PoseArrays:
    """Columns of ego poses: world frame, metres, radians, int64 nanoseconds.

    ``speed`` is NaN where the source has no speed.
    """

    t_ns: np.ndarray
    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray

    def __post_init__(self) -> None:
        self.t_ns = np.asarray(self.t_ns, dtype=np.int64)
        for name in ("x", "y", "z", "yaw"):
            setattr(self, name, np.asarray(getattr(self, name), dtype=np.float64))
        self.speed = np.asarray(self.speed, dtype=np.float32)
        n = len(self.t_ns)
        for name in ("x", "y", "z", "yaw", "speed"):
            if len(getattr(self, name)) != n:
                raise ValueError(
                    f"PoseArrays column {name} has {len(getattr(self, name))} rows, t_ns has {n}"
                )

    def __len__(self) -> int:
        return len(self.t_ns)

    @classmethod
    def empty(cls) -> PoseArrays:
        z = np.zeros(0)
        return cls(np.zeros(0, np.int64), z, z, z, z, z.astype(np.float32))

    def take(self, idx: np.ndarray) -> PoseArrays:
        """Rows at ``idx`` (an index or boolean mask)."""
        return PoseArrays(
            self.t_ns[idx], self.x[idx], self.y[idx], self.z[idx], self.yaw[idx], self.speed[idx]
        )


class PoseBuilder:
    """Append poses one at a time (amortised O(1)), then :meth:`build` the arrays."""

    def __init__(self) -> None:
        self._rows: list[tuple[int, float, float, float, float, float]] = []

    def add(
        self, t_ns: int, x: float, y: float, z: float, yaw: float, speed: float = float("nan")
    ) -> None:
        self._rows.append((int(t_ns), x, y, z, yaw, speed))

    def __len__(self) -> int:
        return len(self._rows)

    def build(self) -> PoseArrays:
        if not self._rows:
            return PoseArrays.empty()
        t = np.fromiter((r[0] for r in self._rows), dtype=np.int64, count=len(self._rows))
        a = np.array([r[1:] for r in self._rows], dtype=np.float64)
        return PoseArrays(t, a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4])


@dataclass
class AgentArrays:
    """Columns of other road users (world frame); string ids and categories as object arrays."""

    t_ns: np.ndarray
    agent_id: np.ndarray
    category: np.ndarray
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    length: np.ndarray
    width: np.ndarray
    vx: np.ndarray
    vy: np.ndarray

    def __post_init__(self) -> None:
        self.t_ns = np.asarray(self.t_ns, dtype=np.int64)
        self.agent_id = np.asarray(self.agent_id, dtype=object).astype(str).astype(object)
        self.category = np.asarray(self.category, dtype=object).astype(str).astype(object)
        for name in ("x", "y", "yaw"):
            setattr(self, name, np.asarray(getattr(self, name), dtype=np.float64))
        for name in ("length", "width", "vx", "vy"):
            setattr(self, name, np.asarray(getattr(self, name), dtype=np.float32))

    def __len__(self) -> int:
        return len(self.t_ns)


@dataclass
class FrameRefs:
    """Where camera frames are (never the pixels): time, sensor (topic), format, locator, and
    per frame its own file where it is one (``source``; else the log's file holds them)."""

    t_ns: np.ndarray
    sensor: list[str]
    format: list[str]
    offset: np.ndarray
    source: list[str] | None = None

    def __len__(self) -> int:
        return len(self.t_ns)


@dataclass
class RouteArrays:
    """Route messages (``nav_msgs/Path`` and the like), one row per route point, world frame.

    ``t_ns`` is the time of the message the point belongs to (the log's clock), ``seq`` numbers
    the messages in time order (0, 1, ...), ``point`` is the point's index within its message.
    """

    t_ns: np.ndarray
    seq: np.ndarray
    point: np.ndarray
    x: np.ndarray
    y: np.ndarray

    def __post_init__(self) -> None:
        self.t_ns = np.asarray(self.t_ns, dtype=np.int64)
        self.seq = np.asarray(self.seq, dtype=np.int32)
        self.point = np.asarray(self.point, dtype=np.int32)
        self.x = np.asarray(self.x, dtype=np.float64)
        self.y = np.asarray(self.y, dtype=np.float64)

    def __len__(self) -> int:
        return len(self.t_ns)


@dataclass
class RawLog:
    """One log as a reader found it.

    Attributes:
        log_id: unique, path-safe id (see ``anchortools.store.safe_id``).
        source: the file or folder read.
        format: the reader's format name (``mcap``, ``ros1``, ``ros2``, ``parquet`` ...).
        poses: ego poses in read order, uncleaned.
        agents: other road users, or ``None``.
        frames: camera frame references, or ``None``.
        routes: route messages in the poses' world frame, or ``None`` (see
            :class:`RouteArrays`); ``info["route_source"]`` says which topic they came from.
        info: what the manifest should say about how the poses were found: at least
            ``pose_source`` (e.g. ``{"topic": "/odom", "type": "nav_msgs/msg/Odometry",
            "frame": "odom", "child_frame": "base_link"}``), ``clock`` (the clock used),
            ``candidates`` (other pose sources seen) and ``world_frame``.
        warnings: one-line warnings (e.g. a truncated file read up to the damage).
    """

    log_id: str
    source: Path
    format: str
    poses: PoseArrays
    agents: AgentArrays | None = None
    frames: FrameRefs | None = None
    info: dict[str, Any] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    routes: RouteArrays | None = None


@dataclass(frozen=True)
class IngestOptions:
    """Options every reader receives.

    Attributes:
        topic: the pose topic to use (message logs); ``None`` picks the best one.
        clock: ``header`` stamps, ``log`` (receive) times, or ``auto`` (header where valid).
        mapping: table column mapping ``{"t_ns": "timestamp", "x": "px", ...}`` (tables).
        time_unit: unit of the mapped time column: ``ns``, ``us``, ``ms`` or ``s`` (tables).
        preset: a named table preset (``av2-scenario``, ``av2-city-se3``, ``interaction``,
            ``kitti``, ``comma2k19``, ``euroc``), ``None`` to detect from the content.
        agents_topic: the agents topic (message logs); ``None`` takes every detection topic.
        route_topic: the route topic (a ``nav_msgs/Path``; message logs); ``None`` picks the
            best-named one (see ``anchortools.ingest.messages.rank_route_sources``).
    """

    topic: str | None = None
    clock: Clock = "auto"
    mapping: dict[str, str] | None = None
    time_unit: str = "ns"
    preset: str | None = None
    agents_topic: str | None = None
    route_topic: str | None = None


class ReadFn(Protocol):
    """A reader: ``read(path, options) -> iterator of RawLog``; raises ``InputError``."""

    def __call__(self, path: Path, options: IngestOptions) -> Iterator[RawLog]: ...


#: Largest |time| in nanoseconds an int64 holds (float64 rounding kept on the safe side).
INT64_NS_MAX = float(2**63 - 1024)


def seconds_to_ns(t: Any, path: str | Path, column: str) -> np.ndarray:
    """Seconds (float) to int64 nanoseconds, refusing NaN/inf and values that would overflow.

    Raises:
        InputError: naming ``path``, the column and the range of its values.
    """
    from anchortools.errors import InputError

    t = np.asarray(t, np.float64)
    finite = np.isfinite(t)
    if not finite.all():
        raise InputError(path, f"{column}: {int((~finite).sum())} NaN or inf time value(s)")
    if len(t) and float(np.abs(t).max()) * 1e9 > INT64_NS_MAX:
        raise InputError(
            path,
            f"{column} spans {t.min():.6g} .. {t.max():.6g} s, which overflows int64 "
            "nanoseconds",
        )
    return np.rint(t * 1e9).astype(np.int64)
