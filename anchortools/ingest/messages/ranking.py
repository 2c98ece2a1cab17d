"""Which topic gives the ego poses, and which the route: candidates ranked by type and name."""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from anchortools.errors import InputError
from anchortools.ingest.messages.type_names import (
    _GNSS_TYPES,
    _POSE_TYPES,
    _ROUTE_TYPES,
    _TF_TYPES,
    canonical_type,
)

__all__ = [
    "PoseSource",
    "RouteSource",
    "choose_pose_source",
    "rank_pose_sources",
    "rank_route_sources",
]


@dataclass
class PoseSource:
    """A candidate source of ego poses.

    Attributes:
        topic: the topic (for a TF chain: the dynamic TF topic).
        type: canonical message type.
        role: ``pose``, ``tf`` or ``gnss``.
        count: messages on the topic (``-1`` when unknown).
        tier: type preference (0 best: Odometry ... 5 GNSS).
        name_score: +1 for names suggesting ground truth / ego localisation, -1 for SLAM/VO.
    """

    topic: str
    type: str
    role: str
    count: int
    tier: int
    name_score: int

    def as_dict(self) -> dict[str, Any]:
        return {"topic": self.topic, "type": self.type, "count": self.count}


_GOOD = ("groundtruth", "ground_truth", "odom", "ego", "localization", "localisation", "pose")
_BAD = ("slam", "estimate", "vo", "vio", "orb", "ptam")


def _name_score(topic: str) -> int:
    low = topic.lower()
    tokens = set(re.split(r"[^a-z0-9]+", low))
    if any(g in low for g in _GOOD) or "gt" in tokens:
        return 1
    if any(b in tokens for b in _BAD) or "slam" in low:
        return -1
    return 0


def _is_static_topic(topic: str) -> bool:
    return "static" in topic.lower()


def rank_pose_sources(
    topics: Mapping[str, str], counts: Mapping[str, int] | None = None
) -> list[PoseSource]:
    """Pose-source candidates, best first: by type, then name, then message count."""
    counts = counts or {}
    out = []
    for topic, typ in topics.items():
        ct = canonical_type(typ)
        n = int(counts.get(topic, -1))
        if ct in _POSE_TYPES:
            out.append(PoseSource(topic, ct, "pose", n, _POSE_TYPES[ct], _name_score(topic)))
        elif ct in _TF_TYPES and not _is_static_topic(topic):
            out.append(PoseSource(topic, ct, "tf", n, _TF_TYPES[ct], 0))
        elif ct in _GNSS_TYPES:
            out.append(PoseSource(topic, ct, "gnss", n, _GNSS_TYPES[ct], _name_score(topic)))
    out.sort(key=lambda s: (s.tier, -s.name_score, -s.count, s.topic))
    return out


def _topic_list(topics: Mapping[str, str]) -> str:
    return ", ".join(f"{t} [{canonical_type(y)}]" for t, y in sorted(topics.items())) or "none"


def choose_pose_source(
    path: str | Path,
    topics: Mapping[str, str],
    counts: Mapping[str, int] | None = None,
    topic: str | None = None,
) -> tuple[PoseSource, list[PoseSource]]:
    """The pose source to read and the ranked candidates.

    Raises:
        InputError: ``topic`` given but absent or not a pose type (lists the candidates), or
            no pose source at all (lists every topic with its type).
    """
    cands = rank_pose_sources(topics, counts)
    if topic is not None:
        names = [topic, "/" + topic.lstrip("/"), topic.lstrip("/")]
        for s in cands:
            if s.topic in names:
                return s, cands
        listed = ", ".join(f"{s.topic} [{s.type}]" for s in cands) or "none"
        why = "not in the log" if not any(n in topics for n in names) else "not a pose type"
        raise InputError(path, f"topic {topic!r} {why}; pose candidates: {listed}")
    if not cands:
        raise InputError(path, f"no pose source; topics: {_topic_list(topics)}")
    return cands[0], cands


@dataclass
class RouteSource:
    """A candidate route topic: ``tier`` 0 a route / global plan, 1 a plan or path, 2 a local
    plan or trajectory (the controller's short horizon, the least like a route)."""

    topic: str
    type: str
    count: int
    tier: int

    def as_dict(self) -> dict[str, Any]:
        return {"topic": self.topic, "type": self.type, "count": self.count}


_ROUTE_WORDS = ("route", "global", "mission")
_LOCAL_WORDS = ("local", "trajectory", "traj", "controller", "smoothed")


def _route_tier(topic: str) -> int:
    low = topic.lower()
    if any(w in low for w in _LOCAL_WORDS):
        return 2
    if any(w in low for w in _ROUTE_WORDS):
        return 0
    return 1


def rank_route_sources(
    topics: Mapping[str, str], counts: Mapping[str, int] | None = None
) -> list[RouteSource]:
    """Route candidates (``nav_msgs/Path`` topics), best first: by name tier, then topic."""
    counts = counts or {}
    out = [
        RouteSource(t, canonical_type(y), int(counts.get(t, -1)), _route_tier(t))
        for t, y in topics.items()
        if canonical_type(y) in _ROUTE_TYPES
    ]
    out.sort(key=lambda r: (r.tier, r.topic))
    return out
