"""The shared cleaner: every rule, counted."""

from __future__ import annotations

import numpy as np
import pytest

from anchortools.errors import InputError
from anchortools.ingest.base import AgentArrays, PoseArrays
from anchortools.ingest.clean import CleanOptions, clean_agents, clean_poses


def poses(t_s, x=None) -> PoseArrays:
    t = (np.asarray(t_s, dtype=np.float64) * 1e9).astype(np.int64)
    x = np.arange(len(t), dtype=float) if x is None else np.asarray(x, float)
    z = np.zeros(len(t))
    return PoseArrays(t, x, 2 * x, z, z, np.full(len(t), np.nan))


def test_sorted_log_passes_unchanged() -> None:
    p = poses(np.arange(100) * 0.1)
    r = clean_poses(p, "f", CleanOptions())
    assert len(r.poses) == 100
    np.testing.assert_array_equal(r.poses.x, p.x)
    assert r.counts["segments"] == 1 and r.counts["duplicates"] == 0
    assert (r.segment == 0).all()


def test_gaps_split_segments_with_documented_threshold() -> None:
    t = np.concatenate([np.arange(50) * 0.1, 10 + np.arange(50) * 0.1, 30 + np.arange(5) * 0.1])
    r = clean_poses(poses(t), "f", CleanOptions(max_gap_s=0.5))
    assert r.counts["segments"] == 3 and r.counts["gaps"] == 2
    assert np.bincount(r.segment).tolist() == [50, 50, 5]
    # the threshold is max(max_gap, 5 x median step): a 2.5 Hz log is not split at 0.4 s
    r2 = clean_poses(poses(np.arange(30) * 0.4), "f", CleanOptions(max_gap_s=0.3))
    assert r2.counts["segments"] == 1 and r2.gap_ns == pytest.approx(2.0e9)


def test_duplicates_and_same_stamp_conflicts() -> None:
    t = [0.0, 0.1, 0.1, 0.2, 0.2, 0.3]
    x = [0.0, 1.0, 1.0, 2.0, 9.0, 3.0]
    r = clean_poses(poses(t, x), "f", CleanOptions())
    assert r.counts["duplicates"] == 1
    assert r.counts["same_stamp_conflicts"] == 1
    assert r.poses.x.tolist() == [0.0, 1.0, 2.0, 3.0]  # the first of a shared stamp is kept


def test_small_reordering_is_sorted_large_backstep_is_an_error() -> None:
    r = clean_poses(poses([0.0, 0.2, 0.1, 0.3]), "f", CleanOptions())
    assert r.counts["out_of_order"] == 1
    assert np.all(np.diff(r.poses.t_ns) > 0)
    assert r.poses.x.tolist() == [0.0, 2.0, 1.0, 3.0]  # poses travel with their stamps
    with pytest.raises(InputError, match=r"time goes backwards by 5\.000 s"):
        clean_poses(poses([0, 1, 2, 6, 1.0, 1.1]), "log.csv", CleanOptions())


def test_non_finite_dropped_or_rejected() -> None:
    x = np.arange(100, dtype=float)
    x[3] = np.nan
    r = clean_poses(poses(np.arange(100) * 0.1, x), "f", CleanOptions())
    assert r.counts["non_finite"] == 1 and len(r.poses) == 99
    x[:50] = np.nan
    with pytest.raises(InputError, match="50 of 100 poses are NaN"):
        clean_poses(poses(np.arange(100) * 0.1, x), "bad.csv", CleanOptions())
    with pytest.raises(InputError, match="no poses"):
        clean_poses(PoseArrays.empty(), "empty.csv", CleanOptions())


def test_agents_sorted_deduplicated() -> None:
    a = AgentArrays(
        t_ns=[2, 1, 1, 1],
        agent_id=["b", "a", "a", "c"],
        category=["car"] * 4,
        x=[0, 1, 1, np.nan],
        y=[0, 0, 0, 0],
        yaw=[0, 0, 0, 0],
        length=[4] * 4,
        width=[2] * 4,
        vx=[0] * 4,
        vy=[0] * 4,
    )
    out, counts = clean_agents(a)
    assert out.t_ns.tolist() == [1, 2] and out.agent_id.tolist() == ["a", "b"]
    assert counts == {"read": 4, "non_finite": 1, "duplicates": 1, "rows": 2, "agents": 2}
