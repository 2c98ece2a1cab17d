"""Ego poses from a TF tree: the chain from the fixed frame to the vehicle body."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from anchortools.geometry import quat_to_rotmat, rotmat_to_yaw

__all__ = ["solve_tf_chain"]


@dataclass
class _Edge:
    h: list[int] = field(default_factory=list)
    log: list[int] = field(default_factory=list)
    v: list[tuple[float, ...]] = field(default_factory=list)


def _slerp(q0: np.ndarray, q1: np.ndarray, w: np.ndarray) -> np.ndarray:
    q0 = q0 / np.linalg.norm(q0, axis=1, keepdims=True)
    q1 = q1 / np.linalg.norm(q1, axis=1, keepdims=True)
    dot = np.sum(q0 * q1, axis=1)
    q1 = np.where(dot[:, None] < 0, -q1, q1)
    dot = np.clip(np.abs(dot), -1.0, 1.0)
    theta = np.arccos(dot)
    s = np.sin(theta)
    small = s < 1e-9
    a = np.where(small, 1.0 - w, np.sin((1.0 - w) * theta) / np.where(small, 1.0, s))
    b = np.where(small, w, np.sin(w * theta) / np.where(small, 1.0, s))
    q = a[:, None] * q0 + b[:, None] * q1
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _interp_edge(t_edge: np.ndarray, v: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Translation and quaternion of an edge at times ``t`` (inside its range), plus validity."""
    order = np.argsort(t_edge, kind="stable")
    te, ve = t_edge[order], v[order]
    keep = np.r_[te[1:] != te[:-1], True]  # last of equal stamps
    te, ve = te[keep], ve[keep]
    ok = (t >= te[0]) & (t <= te[-1])
    out = np.full((len(t), 7), np.nan)
    if not ok.any():
        return out, ok
    tt = t[ok]
    if len(te) == 1:
        out[ok] = ve[0]
        return out, ok
    j = np.clip(np.searchsorted(te, tt, side="right") - 1, 0, len(te) - 2)
    w = ((tt - te[j]) / np.maximum(te[j + 1] - te[j], 1)).astype(np.float64)
    out[ok, :3] = ve[j, :3] + w[:, None] * (ve[j + 1, :3] - ve[j, :3])
    out[ok, 3:] = _slerp(ve[j, 3:], ve[j + 1, 3:], w)
    return out, ok


_BASE_NAMES = ("base_link", "base_footprint", "base", "ego", "ego_vehicle", "vehicle", "body",
               "chassis")


def solve_tf_chain(
    dynamic: Mapping[tuple[str, str], tuple[np.ndarray, np.ndarray]],
    static: Mapping[tuple[str, str], np.ndarray],
) -> dict[str, Any] | None:
    """Ego poses from a TF tree.

    Args:
        dynamic: ``(parent, child) -> (t_ns (n,), values (n, 7) tx ty tz qx qy qz qw)``.
        static: ``(parent, child) -> values (7,)``.

    The base frame is the end of the longest dynamic chain, preferring frames named like a
    vehicle body (``base_link``, ``base_footprint`` ...) and never a wheel; from there static
    links down to ``base_link`` are followed. The chain runs from the tree's root (the fixed
    frame). Other dynamic links are interpolated (linear / slerp) at the stamps of the link
    nearest the base; poses outside any link's time range are dropped, never extrapolated.

    Returns:
        ``None`` when there is no dynamic link, else a dict with ``t_ns``, ``x y z yaw``,
        ``chain`` (frames root -> base), ``static_links``, ``dropped`` (poses outside a link's
        range), ``root``, ``base``.
    """
    if not dynamic:
        return None
    parent_of: dict[str, tuple[str, bool]] = {}
    weight: dict[str, int] = {}
    for (p, c), (t, _) in dynamic.items():
        if c not in parent_of or len(t) > weight[c]:
            parent_of[c], weight[c] = (p, False), len(t)
    for p, c in static:
        if c not in parent_of:
            parent_of[c], weight[c] = (p, True), 0

    def chain_of(frame: str) -> list[tuple[str, str, bool]]:
        links, seen = [], {frame}
        while frame in parent_of:
            p, st = parent_of[frame]
            if p in seen:
                break
            links.append((p, frame, st))
            seen.add(p)
            frame = p
        return links[::-1]

    def score(frame: str) -> tuple[int, int, int]:
        n_dyn = sum(1 for *_, st in chain_of(frame) if not st)
        low = frame.lower().lstrip("/")
        named = 2 if low in _BASE_NAMES else (1 if low.startswith("base") else 0)
        if "wheel" in low:
            named = -1
        return (named, n_dyn, weight.get(frame, 0))

    ends = sorted({c for (_, c) in dynamic}, key=lambda f: (score(f), f), reverse=True)
    end = ends[0]
    # follow static links down to base_link when the end is not itself base_link
    base = end
    if end.lstrip("/") != "base_link":
        for c, (_p, st) in parent_of.items():
            if c.lstrip("/") == "base_link" and st:
                links = chain_of(c)
                frames = [links[0][0]] + [lk[1] for lk in links] if links else []
                idx = frames.index(end) if end in frames else -1
                if idx >= 0 and all(lk[2] for lk in links[idx:]):
                    base = c
                break
    links = chain_of(base)
    dyn_links = [(p, c) for p, c, st in links if not st]
    t_base = np.asarray(dynamic[dyn_links[-1]][0], dtype=np.int64)
    order = np.argsort(t_base, kind="stable")
    t_base = t_base[order]
    n = len(t_base)
    rot = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    pos = np.zeros((n, 3))
    ok = np.ones(n, dtype=bool)
    static_links = []
    for p, c, st in links:
        if st:
            v = np.broadcast_to(np.asarray(static[(p, c)], dtype=np.float64), (n, 7))
            static_links.append(f"{p}->{c}")
        elif (p, c) == dyn_links[-1]:
            v = np.asarray(dynamic[(p, c)][1], dtype=np.float64)[order]
        else:
            te, ve = dynamic[(p, c)]
            v, inside = _interp_edge(np.asarray(te, np.int64), np.asarray(ve, np.float64), t_base)
            ok &= inside
            v = np.where(inside[:, None], v, np.array([0, 0, 0, 0, 0, 0, 1.0]))
        r = quat_to_rotmat(v[:, 3], v[:, 4], v[:, 5], v[:, 6])
        pos = pos + np.einsum("nij,nj->ni", rot, v[:, :3])
        rot = rot @ r
    return {
        "t_ns": t_base[ok],
        "x": pos[ok, 0], "y": pos[ok, 1], "z": pos[ok, 2],
        "yaw": rotmat_to_yaw(rot[ok]),
        "chain": [links[0][0]] + [c for _, c, _ in links],
        "static_links": static_links,
        "dropped": int((~ok).sum()),
        "root": links[0][0],
        "base": base,
        "stamp_edge": dyn_links[-1],
    }
