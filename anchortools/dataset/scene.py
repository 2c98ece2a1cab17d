"""Scene context of a sample: the nearest agents in the ego frame, their logged future, the
camera frame nearest to ``t0``, and positions along the expert path.

Everything here is vectorised over the samples of one log. The log store's ``agents`` table is
sorted once by ``(frame time, agent)``; a sample's agents at any time are then found with one
``searchsorted`` on an integer key ``frame * n_agents + agent``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from anchortools.errors import InputError
from anchortools.geometry import to_ego, wrap_angle

__all__ = [
    "AGENT_FEATURES",
    "CATEGORIES",
    "EGO_SELF_RADIUS",
    "LogScene",
    "Scene",
    "category_ids",
    "empty_scene",
    "path_coordinates",
]

#: Per-agent features of the ``agents`` column, in this order (ego frame at t0, SI units).
#: ``vx, vy`` are the agent's own velocity expressed in the ego frame's axes.
AGENT_FEATURES: tuple[str, ...] = (
    "x",
    "y",
    "heading",
    "vx",
    "vy",
    "length",
    "width",
    "category_id",
)
#: Category ids of the ``category_id`` feature (index = id).
CATEGORIES: tuple[str, ...] = (
    "unknown",
    "car",
    "truck",
    "bus",
    "motorcycle",
    "bicycle",
    "pedestrian",
    "static",
)
#: Words in a log's category string that map to each category (first match wins).
_CATEGORY_WORDS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("pedestrian", ("pedestrian", "walker", "person", "human")),
    ("bicycle", ("bicycle", "cyclist", "bike")),
    ("motorcycle", ("motorcycl", "motorbike", "moped", "scooter")),
    ("bus", ("bus",)),
    ("truck", ("truck", "trailer", "lorry", "van")),
    ("static", ("static", "cone", "barrier", "construction", "obstacle", "debris", "sign")),
    ("car", ("car", "vehicle", "sedan", "suv", "taxi", "automobile")),
)
#: Default (length, width) in metres where the log has none, by category id.
_DEFAULT_SIZE = np.array(
    [
        [1.0, 1.0],
        [4.6, 1.9],
        [8.0, 2.5],
        [11.0, 2.6],
        [2.2, 0.8],
        [1.8, 0.6],
        [0.6, 0.6],
        [1.0, 1.0],
    ],
    dtype=np.float64,
)
#: An agent closer than this to the ego at t0 is the ego's own track (dropped), metres.
EGO_SELF_RADIUS = 1.0
#: How far beyond its last point the expert path is extended straight, metres.
PATH_EXTENSION_M = 100.0


def category_ids(names: np.ndarray) -> np.ndarray:
    """Map category strings (any source's vocabulary) to :data:`CATEGORIES` ids (int8)."""
    uniq, inv = np.unique(np.asarray(names, dtype=object).astype(str), return_inverse=True)
    ids = np.zeros(len(uniq), np.int8)
    for i, name in enumerate(uniq):
        low = name.lower()
        for cat, words in _CATEGORY_WORDS:
            if any(w in low for w in words):
                ids[i] = CATEGORIES.index(cat)
                break
    return ids[inv.reshape(-1)]


@dataclass
class Scene:
    """The scene of N samples (ego frame at each sample's t0).

    Attributes:
        agents: ``(N, S, F)`` float32 features (:data:`AGENT_FEATURES`), nearest first, zero-padded.
        mask: ``(N, S)`` bool, true for a real agent.
        future: ``(N, S, T, 2)`` float64 agent positions at ``t0 + k dt`` (k = 1..T), NaN where
            the log has no observation.
        future_heading: ``(N, S, T)`` float64 headings, NaN where unknown.
        n_within_20: ``(N,)`` int64 agents (all of them, not only the nearest S) within 20 m.
        has_log: ``(N,)`` bool, false where the sample's log is not in the log store.
    """

    agents: np.ndarray
    mask: np.ndarray
    future: np.ndarray
    future_heading: np.ndarray
    n_within_20: np.ndarray
    has_log: np.ndarray


def empty_scene(n: int, s: int, steps: int) -> Scene:
    """A scene without agents (no log store, or a log without agents)."""
    return Scene(
        agents=np.zeros((n, s, len(AGENT_FEATURES)), np.float32),
        mask=np.zeros((n, s), bool),
        future=np.full((n, s, steps, 2), np.nan),
        future_heading=np.full((n, s, steps), np.nan),
        n_within_20=np.zeros(n, np.int64),
        has_log=np.zeros(n, bool),
    )


def _nearest_index(times: np.ndarray, t: np.ndarray, tol_ns: int) -> tuple[np.ndarray, np.ndarray]:
    """Index of the nearest of sorted ``times`` to each ``t``, and whether it is within tol."""
    if len(times) == 0:
        z = np.zeros(np.shape(t), np.int64)
        return z, np.zeros(np.shape(t), bool)
    j = np.clip(np.searchsorted(times, t), 1, max(len(times) - 1, 1))
    j0 = np.clip(j - 1, 0, len(times) - 1)
    j1 = np.clip(j, 0, len(times) - 1)
    pick = np.where(np.abs(times[j1] - t) < np.abs(t - times[j0]), j1, j0)
    return pick, np.abs(times[pick] - t) <= tol_ns


class LogScene:
    """Poses, agents and frames of one log, prepared for vectorised look-ups.

    Args:
        log_id: the log.
        poses: the log's rows of the ``poses`` table (t_ns, x, y, yaw).
        agents: the log's rows of the ``agents`` table, or None.
        frames: the log's rows of the ``frames`` table, or None.
        source: the log store folder (for error messages).
        frame_tolerance_s: a camera frame farther than this from t0 is not referenced.
    """

    def __init__(
        self,
        log_id: str,
        poses: pa.Table,
        agents: pa.Table | None,
        frames: pa.Table | None,
        source: str | Path,
        frame_tolerance_s: float = 0.1,
    ) -> None:
        self.log_id = log_id
        self.source = Path(source)
        t = poses.column("t_ns").to_numpy().astype(np.int64)
        order = np.argsort(t, kind="stable")
        self.pose_t = t[order]
        self.pose_x = poses.column("x").to_numpy()[order].astype(np.float64)
        self.pose_y = poses.column("y").to_numpy()[order].astype(np.float64)
        self.pose_yaw = np.unwrap(poses.column("yaw").to_numpy()[order].astype(np.float64))
        self._prepare_agents(agents)
        self._prepare_frames(frames, frame_tolerance_s)

    # ----------------------------------------------------------------- ego pose
    def ego_pose(self, t0_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World ``(x, y, yaw)`` of the ego at each ``t0_ns`` (linear interpolation of poses).

        Raises:
            InputError: a ``t0`` outside the log's poses.
        """
        t0 = np.asarray(t0_ns, dtype=np.int64)
        if len(self.pose_t) == 0 or (t0 < self.pose_t[0]).any() or (t0 > self.pose_t[-1]).any():
            raise InputError(
                self.source / "poses" / f"log_id={self.log_id}",
                "sample t0_ns outside the log's poses (the sample store and the log store differ)",
            )
        tf = (t0 - self.pose_t[0]).astype(np.float64)
        pt = (self.pose_t - self.pose_t[0]).astype(np.float64)
        return (
            np.interp(tf, pt, self.pose_x),
            np.interp(tf, pt, self.pose_y),
            np.interp(tf, pt, self.pose_yaw),
        )

    # ----------------------------------------------------------------- agents
    def _prepare_agents(self, agents: pa.Table | None) -> None:
        self.has_agents = agents is not None and agents.num_rows > 0
        if not self.has_agents:
            return
        assert agents is not None
        t = agents.column("t_ns").to_numpy().astype(np.int64)
        codes_u, code = np.unique(
            agents.column("agent_id").to_numpy(zero_copy_only=False).astype(str),
            return_inverse=True,
        )
        self.n_codes = len(codes_u)
        self.frame_t, frame = np.unique(t, return_inverse=True)
        key = frame.astype(np.int64) * self.n_codes + code
        order = np.argsort(key, kind="stable")
        key = key[order]
        keep = np.ones(len(key), bool)
        keep[1:] = key[1:] != key[:-1]  # one row per (frame, agent)
        order, key = order[keep], key[keep]
        self.key = key
        self.code = (key % self.n_codes).astype(np.int64)
        fr = key // self.n_codes
        self.frame_start = np.searchsorted(fr, np.arange(len(self.frame_t)), side="left")
        self.frame_end = np.searchsorted(fr, np.arange(len(self.frame_t)), side="right")
        self.a_max = int((self.frame_end - self.frame_start).max())

        def col(name: str) -> np.ndarray:
            c = agents.column(name)
            return c.to_numpy(zero_copy_only=False).astype(np.float64)[order]

        self.ax, self.ay, self.ayaw = col("x"), col("y"), col("yaw")
        self.cat = category_ids(agents.column("category").to_numpy(zero_copy_only=False))[order]
        length, width = col("length"), col("width")
        length = np.where(np.isfinite(length) & (length > 0), length, _DEFAULT_SIZE[self.cat, 0])
        width = np.where(np.isfinite(width) & (width > 0), width, _DEFAULT_SIZE[self.cat, 1])
        self.alen, self.awid = length, width
        vx, vy = col("vx"), col("vy")
        missing = ~(np.isfinite(vx) & np.isfinite(vy))
        if missing.any():
            fvx, fvy = self._finite_difference_velocity(fr)
            vx = np.where(missing, fvx, vx)
            vy = np.where(missing, fvy, vy)
        self.avx, self.avy = vx, vy
        spacing = np.diff(self.frame_t)
        med = float(np.median(spacing)) if len(spacing) else 1e8
        self.agent_tol_ns = int(min(0.6 * med, 5e8))

    def _finite_difference_velocity(self, fr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World velocity of each row from its agent's neighbouring observations (0 if alone)."""
        t = self.frame_t[fr].astype(np.float64) * 1e-9
        order = np.lexsort((t, self.code))
        c, tt, x, y = self.code[order], t[order], self.ax[order], self.ay[order]
        nxt = np.r_[np.arange(1, len(c)), len(c) - 1]
        prv = np.r_[0, np.arange(len(c) - 1)]
        nxt = np.where(c[nxt] == c, nxt, np.arange(len(c)))
        prv = np.where(c[prv] == c, prv, np.arange(len(c)))
        dt = tt[nxt] - tt[prv]
        ok = dt > 0
        vx = np.where(ok, (x[nxt] - x[prv]) / np.where(ok, dt, 1.0), 0.0)
        vy = np.where(ok, (y[nxt] - y[prv]) / np.where(ok, dt, 1.0), 0.0)
        out_x, out_y = np.empty_like(vx), np.empty_like(vy)
        out_x[order], out_y[order] = vx, vy
        return out_x, out_y

    def gather(self, t0_ns: np.ndarray, steps: int, dt: float, n_agents: int) -> Scene:
        """The nearest ``n_agents`` agents of each sample at t0 and their logged future."""
        t0 = np.asarray(t0_ns, dtype=np.int64)
        n = len(t0)
        scene = empty_scene(n, n_agents, steps)
        scene.has_log[:] = True
        if not self.has_agents or n == 0:
            return scene
        ex, ey, eyaw = self.ego_pose(t0)

        f0, ok0 = _nearest_index(self.frame_t, t0, self.agent_tol_ns)
        rows = self.frame_start[f0][:, None] + np.arange(self.a_max)[None, :]
        valid = (rows < self.frame_end[f0][:, None]) & ok0[:, None]
        rows = np.where(valid, rows, 0)
        lag = (t0 - self.frame_t[f0]).astype(np.float64)[:, None] * 1e-9  # frame -> t0
        wx = self.ax[rows] + self.avx[rows] * lag
        wy = self.ay[rows] + self.avy[rows] * lag
        px, py = to_ego(wx, wy, ex, ey, eyaw)
        dist = np.hypot(px, py)
        valid &= dist >= EGO_SELF_RADIUS
        scene.n_within_20[:] = (valid & (dist <= 20.0)).sum(axis=1)
        dist = np.where(valid, dist, np.inf)
        take = np.argsort(dist, axis=1, kind="stable")[:, :n_agents]
        m = take.shape[1]
        sel_rows = np.take_along_axis(rows, take, axis=1)
        sel_valid = np.take_along_axis(valid, take, axis=1)
        feats = np.zeros((n, m, len(AGENT_FEATURES)))
        feats[..., 0] = np.take_along_axis(px, take, axis=1)
        feats[..., 1] = np.take_along_axis(py, take, axis=1)
        feats[..., 2] = wrap_angle(self.ayaw[sel_rows] - eyaw[:, None])
        vx, vy = self.avx[sel_rows], self.avy[sel_rows]
        feats[..., 3], feats[..., 4] = to_ego(vx, vy, 0.0, 0.0, eyaw)
        feats[..., 5] = self.alen[sel_rows]
        feats[..., 6] = self.awid[sel_rows]
        feats[..., 7] = self.cat[sel_rows]
        feats[~sel_valid] = 0.0
        scene.agents[:, :m] = feats.astype(np.float32)
        scene.mask[:, :m] = sel_valid
        # logged future of the selected agents, matched by agent id
        codes = self.code[sel_rows]
        for k in range(1, steps + 1):
            tk = t0 + round(k * dt * 1e9)
            fk, okk = _nearest_index(self.frame_t, tk, self.agent_tol_ns)
            key = fk[:, None] * self.n_codes + codes
            pos = np.clip(np.searchsorted(self.key, key), 0, len(self.key) - 1)
            found = (self.key[pos] == key) & okk[:, None] & sel_valid
            lagk = (tk - self.frame_t[fk]).astype(np.float64)[:, None] * 1e-9
            fx, fy = to_ego(
                self.ax[pos] + self.avx[pos] * lagk, self.ay[pos] + self.avy[pos] * lagk,
                ex, ey, eyaw,
            )
            scene.future[:, :m, k - 1, 0] = np.where(found, fx, np.nan)
            scene.future[:, :m, k - 1, 1] = np.where(found, fy, np.nan)
            scene.future_heading[:, :m, k - 1] = np.where(
                found, wrap_angle(self.ayaw[pos] - eyaw[:, None]), np.nan
            )
        return scene

    # ----------------------------------------------------------------- frames
    def _prepare_frames(self, frames: pa.Table | None, tol_s: float) -> None:
        self.frame_sensor: str | None = None
        if frames is None or frames.num_rows == 0:
            return
        sensors = frames.column("sensor").to_numpy(zero_copy_only=False).astype(str)
        uniq, counts = np.unique(sensors, return_counts=True)
        # the primary camera: the sensor with the most frames (ties: first by name)
        self.frame_sensor = str(uniq[np.argmax(counts)])
        sel = sensors == self.frame_sensor
        t = frames.column("t_ns").to_numpy()[sel].astype(np.int64)
        order = np.argsort(t, kind="stable")
        self.cam_t = t[order]
        self.cam_source = frames.column("source").to_numpy(zero_copy_only=False)[sel][order]
        self.cam_format = frames.column("format").to_numpy(zero_copy_only=False)[sel][order]
        self.cam_offset = frames.column("offset").to_numpy()[sel][order].astype(np.int64)
        self.cam_tol_ns = int(tol_s * 1e9)

    def _ref(self, i: int) -> dict[str, Any]:
        return {
            "source": str(self.cam_source[i]),
            "sensor": self.frame_sensor,
            "t_ns": int(self.cam_t[i]),
            "format": str(self.cam_format[i]),
            "offset": int(self.cam_offset[i]),
        }

    def frame_history_refs(self, t0_ns: np.ndarray, n: int) -> list[list[dict[str, Any] | None]]:
        """The ``n`` primary-camera frames before each row's frame (oldest first): the previous
        frames of the camera's own sequence, None before the log's first frame or where the row
        has no frame."""
        t0 = np.asarray(t0_ns, dtype=np.int64)
        if self.frame_sensor is None or n <= 0:
            return [[None] * max(n, 0) for _ in range(len(t0))]
        idx, ok = _nearest_index(self.cam_t, t0, self.cam_tol_ns)
        out: list[list[dict[str, Any] | None]] = []
        for i, good in zip(idx.tolist(), ok.tolist(), strict=True):
            out.append([self._ref(j) if good and j >= 0 else None for j in range(i - n, i)])
        return out

    def frame_refs(self, t0_ns: np.ndarray) -> list[dict[str, Any] | None]:
        """The primary camera's frame nearest to each t0 (within the tolerance), or None."""
        t0 = np.asarray(t0_ns, dtype=np.int64)
        if self.frame_sensor is None:
            return [None] * len(t0)
        idx, ok = _nearest_index(self.cam_t, t0, self.cam_tol_ns)
        return [self._ref(i) if good else None
                for i, good in zip(idx.tolist(), ok.tolist(), strict=True)]


def path_coordinates(points: np.ndarray, path: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Arc length ``s`` along, and signed lateral offset ``d`` (left positive) from, a path.

    Args:
        points: ``(N, S, 2)`` points in the ego frame (NaN allowed: NaN out).
        path: ``(N, P, 2)`` the expert path (1 m spacing); the polyline starts at the origin
            and is extended straight by :data:`PATH_EXTENSION_M` beyond its last point.

    Returns:
        ``s, d`` of shape ``(N, S)``. Points behind the origin get negative ``s`` (projected
        on the first segment's line).
    """
    n = path.shape[0]
    poly = np.concatenate([np.zeros((n, 1, 2)), path.astype(np.float64)], axis=1)
    end_dir = poly[:, -1] - poly[:, -2]
    norm = np.linalg.norm(end_dir, axis=1, keepdims=True)
    end_dir = np.where(norm > 1e-6, end_dir / np.maximum(norm, 1e-12), [1.0, 0.0])
    poly = np.concatenate([poly, poly[:, -1:] + PATH_EXTENSION_M * end_dir[:, None]], axis=1)
    a, b = poly[:, :-1], poly[:, 1:]  # (N, L, 2)
    seg = b - a
    seg_len = np.linalg.norm(seg, axis=2)
    seg_len_safe = np.maximum(seg_len, 1e-9)
    cum = np.concatenate([np.zeros((n, 1)), np.cumsum(seg_len, axis=1)[:, :-1]], axis=1)
    rel = points[:, :, None, :] - a[:, None, :, :]  # (N, S, L, 2)
    u = (rel * seg[:, None]).sum(-1) / seg_len_safe[:, None] ** 2
    nseg = seg.shape[1]
    lo = np.zeros(nseg)
    lo[0] = -np.inf  # the first segment extends backwards
    uc = np.clip(u, lo, 1.0)
    proj = a[:, None] + uc[..., None] * seg[:, None]
    dist = np.linalg.norm(points[:, :, None, :] - proj, axis=-1)
    dist = np.where(np.isfinite(dist), dist, np.inf)
    j = np.argmin(dist, axis=2)  # (N, S)
    nn = np.arange(n)[:, None]
    ss = np.arange(points.shape[1])[None, :]
    s = cum[nn, j] + uc[nn, ss, j] * seg_len[nn, j]
    segj, relj = seg[nn, j], rel[nn, ss, j]
    cross = segj[..., 0] * relj[..., 1] - segj[..., 1] * relj[..., 0]
    dmin = dist[nn, ss, j]
    d = np.sign(cross) * dmin
    bad = ~np.isfinite(points).all(-1)
    s[bad] = np.nan
    d[bad] = np.nan
    return s, d
