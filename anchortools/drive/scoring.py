"""Bench2Drive's closed-loop metrics, adapted to highway-env (pure numpy; no simulator import).

Definitions follow Bench2Drive (``../shared/notes/simlingo.md`` §4); where highway-env differs
from CARLA the adaptation is said here and in docs/drive.md:

* **Route completion** (RC): the share of the route's length driven, by projecting the ego on
  the route polyline (the furthest projection so far; never decreasing). A route counts as
  completed at :data:`COMPLETE_RC` or more.
* **Infractions** with Bench2Drive's coefficients (:data:`PENALTIES`). highway-env freezes a
  crashed vehicle (it brakes to a stop and never drives again), so a collision also ends the
  route here (CARLA lets the agent drive on). Leaving the road, driving against the lane's
  direction and straying more than :data:`DEVIATION_M` from the route end the route like CARLA's
  route deviation; standing still for more than the blocked time ends it as agent-blocked; both
  have no coefficient (RC stops where they happened), as in CARLA. Running out of the episode's
  time limit is the scenario timeout (0.7).
* **Driving score** = RC x the product of the coefficients of every infraction.
* **Success** = route completed and no infraction at all.
* **Efficiency** = ego mean speed / mean speed of the surrounding traffic (vehicles within
  :data:`SURROUNDING_M`) in percent, as Bench2Drive's ``MinimumSpeedRouteTest``; values above
  1000 % are ignored (None).
* **Comfort** = share of 20-frame segments (10 Hz) whose six kinematic signals, after a
  Savitzky-Golay filter (window 7, order 2), stay inside Bench2Drive's bounds (:data:`COMFORT`).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from anchortools.geometry import to_ego

__all__ = [
    "COMFORT",
    "COMFORT_DT",
    "COMPLETE_RC",
    "DEVIATION_M",
    "ENDS_ROUTE",
    "PENALTIES",
    "SURROUNDING_M",
    "CollisionCounter",
    "Infraction",
    "RouteProgress",
    "comfort_score",
    "driving_score",
    "efficiency_pct",
    "mean_ci",
    "wilson_ci",
]

#: Bench2Drive / CARLA leaderboard penalty coefficients, by infraction kind.
PENALTIES: dict[str, float] = {
    "collision_pedestrian": 0.5,
    "collision_vehicle": 0.6,
    "collision_static": 0.65,
    "red_light": 0.7,
    "stop_sign": 0.8,
    "scenario_timeout": 0.7,
    "yield_emergency_vehicle": 0.7,
}
#: Infractions that end the route without a coefficient (RC stops where they happen).
ENDS_ROUTE: tuple[str, ...] = ("route_deviation", "off_road", "wrong_way", "agent_blocked",
                                "invalid_plan")
#: RC at or above which the route counts as completed.
COMPLETE_RC = 0.99
#: Distance from the route polyline (m) beyond which the ego has deviated from its route.
DEVIATION_M = 15.0
#: Other vehicles within this distance (m) are the "surrounding traffic" of efficiency.
SURROUNDING_M = 50.0
#: Bench2Drive's comfort bounds (``efficiency_smoothness_benchmark.py``): signal -> (lo, hi).
COMFORT: dict[str, tuple[float, float]] = {
    "lon_acc": (-4.05, 2.40),
    "lat_acc": (-4.89, 4.89),
    "jerk": (-8.37, 8.37),
    "lon_jerk": (-4.13, 4.13),
    "yaw_acc": (-1.93, 1.93),
    "yaw_rate": (-0.95, 0.95),
}
#: Frame spacing (s) of the comfort signals, segment length (frames), Savitzky-Golay window.
COMFORT_DT, COMFORT_SEGMENT, SAVGOL_WINDOW, SAVGOL_ORDER = 0.1, 20, 7, 2


@dataclass(frozen=True)
class Infraction:
    """One infraction: its kind (a key of :data:`PENALTIES` or one of :data:`ENDS_ROUTE`), the
    simulated time and a human-readable detail."""

    kind: str
    t: float
    detail: str = ""

    @property
    def penalty(self) -> float:
        """Its coefficient (1.0 for route-ending infractions without one)."""
        return PENALTIES.get(self.kind, 1.0)


def driving_score(route_completion: float, infractions: Iterable[Infraction]) -> dict[str, float]:
    """``{"penalty", "ds", "success"}`` of one episode (Bench2Drive's ``score_composed``)."""
    infs = list(infractions)
    penalty = float(np.prod([i.penalty for i in infs])) if infs else 1.0
    rc = float(min(max(route_completion, 0.0), 1.0))
    success = rc >= COMPLETE_RC and not infs
    return {"penalty": penalty, "ds": rc * penalty, "success": bool(success)}


class RouteProgress:
    """Progress of the ego along a route polyline (world or simulator frame, any).

    Args:
        points: ``(n, 2)`` route points in driving order.
    """

    def __init__(self, points: np.ndarray) -> None:
        pts = np.asarray(points, np.float64)
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2:
            raise ValueError(f"a route needs at least two (x, y) points, got shape {pts.shape}")
        keep = np.concatenate([[True], np.hypot(*np.diff(pts, axis=0).T) > 1e-9])
        self.points = pts[keep]
        seg = np.diff(self.points, axis=0)
        self._a, self._d = self.points[:-1], seg
        self._len2 = np.maximum((seg**2).sum(1), 1e-18)
        self._s = np.concatenate([[0.0], np.cumsum(np.sqrt(self._len2))])
        self.length = float(self._s[-1])
        self.best_s = 0.0

    def project(self, xy: Sequence[float]) -> tuple[float, float]:
        """``(s, distance)``: arc length of the nearest point of the route and the distance."""
        p = np.asarray(xy, np.float64)
        u = np.clip(((p - self._a) * self._d).sum(1) / self._len2, 0.0, 1.0)
        q = self._a + u[:, None] * self._d
        dist = np.hypot(*(p - q).T)
        j = int(np.argmin(dist))
        return float(self._s[j] + u[j] * math.sqrt(self._len2[j])), float(dist[j])

    def update(self, xy: Sequence[float], max_jump: float = 30.0) -> tuple[float, float]:
        """Advance with the ego at ``xy``: ``(route completion so far, distance to the route)``.

        Progress is monotone and may not jump more than ``max_jump`` metres in one update
        (a route that passes near itself cannot be short-cut).
        """
        s, dist = self.project(xy)
        if s > self.best_s and s - self.best_s <= max_jump:
            self.best_s = s
        return self.completion, dist

    @property
    def completion(self) -> float:
        return self.best_s / self.length if self.length > 0 else 1.0


@dataclass
class CollisionCounter:
    """Counts each collision once: contact with the same road user again within ``hold_s``
    seconds of the last contact is the same collision (CARLA's collision test ignores the
    repeated contact events of one crash the same way)."""

    hold_s: float = 2.0
    last_contact: dict[str, float] = field(default_factory=dict)
    events: list[Infraction] = field(default_factory=list)

    def contact(self, t: float, other_id: str, kind: str = "collision_vehicle",
                detail: str = "") -> Infraction | None:
        """Register a contact with road user ``other_id`` at ``t``; the new infraction or None."""
        last = self.last_contact.get(other_id)
        self.last_contact[other_id] = t
        if last is not None and t - last <= self.hold_s:
            return None
        inf = Infraction(kind, t, detail or f"collided with {other_id}")
        self.events.append(inf)
        return inf


def efficiency_pct(ego_speed: np.ndarray, surrounding_speed: np.ndarray) -> float | None:
    """Ego mean speed / surrounding traffic mean speed x 100 (None if no traffic, or > 1000 %).

    ``surrounding_speed`` is the per-step mean speed of the vehicles around the ego (NaN where
    there were none); only steps with traffic count, on both sides of the ratio.
    """
    ego = np.asarray(ego_speed, np.float64)
    sur = np.asarray(surrounding_speed, np.float64)
    ok = np.isfinite(sur) & np.isfinite(ego)
    if not ok.any() or np.mean(sur[ok]) <= 1e-6:
        return None
    pct = 100.0 * float(np.mean(ego[ok]) / np.mean(sur[ok]))
    return None if pct > 1000.0 else pct


def comfort_signals(x: np.ndarray, y: np.ndarray, yaw: np.ndarray,
                    dt: float = COMFORT_DT) -> dict[str, np.ndarray]:
    """The six comfort signals of one frame sequence (Savitzky-Golay derivatives)."""
    from scipy.signal import savgol_filter

    def d(v: np.ndarray, order: int = 1) -> np.ndarray:
        return savgol_filter(v, SAVGOL_WINDOW, SAVGOL_ORDER, deriv=order, delta=dt)

    yaw_u = np.unwrap(np.asarray(yaw, np.float64))
    ax, ay = d(np.asarray(x, np.float64), 2), d(np.asarray(y, np.float64), 2)
    lon, lat = to_ego(ax, ay, 0.0, 0.0, yaw_u)  # the acceleration in the ego frame
    jx, jy = d(ax), d(ay)
    yaw_rate = d(yaw_u)
    return {
        "lon_acc": lon,
        "lat_acc": lat,
        "jerk": np.hypot(jx, jy),
        "lon_jerk": d(lon),
        "yaw_acc": d(yaw_rate),
        "yaw_rate": yaw_rate,
    }


def comfort_score(x: np.ndarray, y: np.ndarray, yaw: np.ndarray,
                  dt: float = COMFORT_DT) -> float | None:
    """Share of full 20-frame segments inside every bound of :data:`COMFORT` (None if none)."""
    n = len(x)
    segs = n // COMFORT_SEGMENT
    if segs == 0:
        return None
    ok = 0
    for k in range(segs):
        sl = slice(k * COMFORT_SEGMENT, (k + 1) * COMFORT_SEGMENT)
        sig = comfort_signals(np.asarray(x)[sl], np.asarray(y)[sl], np.asarray(yaw)[sl], dt)
        ok += all(bool(((v > lo) & (v < hi)).all())
                  for name, (lo, hi) in COMFORT.items() for v in [sig[name]])
    return ok / segs


def mean_ci(values: Iterable[float | None]) -> dict[str, float | int | None]:
    """Mean and 95 % Student-t interval half-width over the finite values."""
    v = np.array([float(x) for x in values if x is not None and math.isfinite(float(x))])
    if len(v) == 0:
        return {"mean": None, "ci95": None, "n": 0}
    if len(v) == 1:
        return {"mean": float(v[0]), "ci95": None, "n": 1}
    from scipy.stats import t as student_t

    half = float(student_t.ppf(0.975, len(v) - 1) * v.std(ddof=1) / math.sqrt(len(v)))
    return {"mean": float(v.mean()), "ci95": half, "n": len(v)}


def wilson_ci(successes: int, n: int) -> dict[str, float | int | None]:
    """Success rate and its 95 % Wilson score interval ``[lo, hi]``."""
    if n == 0:
        return {"rate": None, "lo": None, "hi": None, "n": 0}
    z = 1.959963984540054
    p = successes / n
    den = 1 + z * z / n
    mid = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return {"rate": p, "lo": max(0.0, mid - half), "hi": min(1.0, mid + half), "n": n}
