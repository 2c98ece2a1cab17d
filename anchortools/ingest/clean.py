"""The cleaning every log gets, whatever its format: one place, counted in the manifest.

Order: drop non-finite poses; check the clock in read order (a large step backwards means two
recordings or a clock reset in one log: bad input); sort by time (stable); drop exact
duplicates; keep the first of poses sharing a stamp; split into segments at gaps. Poses are never
invented: no interpolation, no filling.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from anchortools.errors import InputError
from anchortools.ingest.base import AgentArrays, PoseArrays

__all__ = ["CleanOptions", "CleanResult", "clean_agents", "clean_poses", "gap_threshold_ns"]


@dataclass(frozen=True)
class CleanOptions:
    """Thresholds of the cleaner.

    Attributes:
        max_gap_s: a step longer than ``max(max_gap_s, gap_factor * median step)`` splits the
            log into segments (default 0.5 s, factor 5: a 2.5 Hz GNSS log keeps its 0.4 s steps).
        gap_factor: see ``max_gap_s``.
        max_backstep_s: in read order, a step back in time longer than this is an error (two
            recordings or a clock reset in one file); shorter ones are reordering and are sorted.
        max_invalid_fraction: more non-finite poses than this share of the log is an error.
    """

    max_gap_s: float = 0.5
    gap_factor: float = 5.0
    max_backstep_s: float = 1.0
    max_invalid_fraction: float = 0.05


@dataclass
class CleanResult:
    poses: PoseArrays
    segment: np.ndarray
    counts: dict[str, int] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    gap_ns: int = 0


def gap_threshold_ns(t_sorted: np.ndarray, opts: CleanOptions) -> int:
    """The step (ns) beyond which two consecutive poses belong to different segments."""
    steps = np.diff(t_sorted)
    steps = steps[steps > 0]
    median = float(np.median(steps)) if len(steps) else 0.0
    return int(max(opts.max_gap_s * 1e9, opts.gap_factor * median))


def clean_poses(poses: PoseArrays, source: str | Path, opts: CleanOptions) -> CleanResult:
    """Clean one log's poses; see the module docstring for the rules.

    Raises:
        InputError: no poses, too many non-finite poses, or the clock steps far backwards.
    """
    counts: dict[str, int] = {"read": len(poses)}
    warnings: list[str] = []
    if len(poses) == 0:
        raise InputError(source, "no poses in the pose source")

    finite = (
        np.isfinite(poses.x) & np.isfinite(poses.y) & np.isfinite(poses.z) & np.isfinite(poses.yaw)
    )
    n_bad = int((~finite).sum())
    counts["non_finite"] = n_bad
    if n_bad:
        share = n_bad / len(poses)
        if share > opts.max_invalid_fraction or n_bad == len(poses):
            raise InputError(
                source,
                f"{n_bad} of {len(poses)} poses are NaN or infinite "
                f"(more than {opts.max_invalid_fraction:.0%})",
            )
        warnings.append(f"dropped {n_bad} non-finite poses")
        poses = poses.take(finite)

    steps = np.diff(poses.t_ns)
    back = steps < 0
    counts["out_of_order"] = int(back.sum())
    if back.any():
        worst = int(np.argmin(steps))
        if -steps[worst] > opts.max_backstep_s * 1e9:
            raise InputError(
                source,
                f"time goes backwards by {-steps[worst] / 1e9:.3f} s at pose {worst + 1} "
                f"(more than {opts.max_backstep_s} s: two recordings or a clock reset?)",
            )
        warnings.append(f"sorted {int(back.sum())} poses that arrived out of time order")

    order = np.argsort(poses.t_ns, kind="stable")
    poses = poses.take(order)
    # exact duplicates, then distinct poses that share a stamp (keep the first)
    same_t = np.concatenate([[False], np.diff(poses.t_ns) == 0])
    prev = np.concatenate([[0], np.arange(len(poses) - 1)])
    same_pose = (
        same_t
        & (poses.x == poses.x[prev])
        & (poses.y == poses.y[prev])
        & (poses.z == poses.z[prev])
        & (poses.yaw == poses.yaw[prev])
    )
    counts["duplicates"] = int(same_pose.sum())
    counts["same_stamp_conflicts"] = int((same_t & ~same_pose).sum())
    if counts["same_stamp_conflicts"]:
        warnings.append(
            f"kept the first of {counts['same_stamp_conflicts']} poses sharing a stamp "
            "with a different pose"
        )
    poses = poses.take(~same_t)

    gap_ns = gap_threshold_ns(poses.t_ns, opts)
    breaks = np.diff(poses.t_ns) > gap_ns
    segment = np.concatenate([[0], np.cumsum(breaks)]).astype(np.int32)
    counts["gaps"] = int(breaks.sum())
    counts["segments"] = int(segment[-1]) + 1
    counts["poses"] = len(poses)
    return CleanResult(poses, segment, counts, warnings, gap_ns)


def clean_agents(agents: AgentArrays) -> tuple[AgentArrays, dict[str, int]]:
    """Drop non-finite agent states, sort by (time, id), drop exact duplicate (time, id) rows."""
    n = len(agents)
    ok = np.isfinite(agents.x) & np.isfinite(agents.y) & np.isfinite(agents.yaw)
    idx = np.flatnonzero(ok)
    ids = agents.agent_id[idx].astype(str)
    order = np.lexsort((ids, agents.t_ns[idx]))
    idx, ids = idx[order], ids[order]
    t = agents.t_ns[idx]
    keep = np.ones(len(idx), dtype=bool)
    keep[1:] = (t[1:] != t[:-1]) | (ids[1:] != ids[:-1])
    idx = idx[keep]
    out = AgentArrays(
        *(
            getattr(agents, f)[idx]
            for f in (
                "t_ns",
                "agent_id",
                "category",
                "x",
                "y",
                "yaw",
                "length",
                "width",
                "vx",
                "vy",
            )
        )
    )
    return out, {
        "read": n,
        "non_finite": int((~ok).sum()),
        "duplicates": int((~keep).sum()),
        "rows": len(out),
        "agents": len(set(out.agent_id.tolist())),
    }
