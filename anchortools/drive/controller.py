"""Tracking a plan: lateral pure pursuit on a look-ahead point, longitudinal PID on its speed.

As SimLingo / TransFuser track their waypoints: the lateral controller aims at a point of the
plan a speed-dependent distance ahead; the longitudinal PID drives the speed the waypoints imply
over the next second; when that speed is below :attr:`Gains.brake_speed`, or the ego is more
than :attr:`Gains.brake_ratio` times faster, it brakes. highway-env takes an acceleration
(m/s^2) and a front-wheel angle (rad) instead of CARLA's throttle / brake / steer, so:

* **steering**: pure pursuit gives the path curvature ``k = 2 sin(alpha) / L_d`` to the aim
  point; highway-env's bicycle model (reference point at the centre, slip angle
  ``beta = atan(tan(delta) / 2)``, heading rate ``v sin(beta) / (length / 2)``) turns at
  ``k`` for ``beta = asin(k length / 2)``, so ``delta = atan(2 tan(beta))`` exactly, with no
  gain to tune. The look-ahead ``L_d = clip(0.5 s x speed, 3 m, 15 m)`` starts at SimLingo's
  low-speed aim distances (2.25-3 m below 15 m/s) and grows to a half-second preview at highway
  speeds, where a 3-7 m aim point makes the car weave on a plan that is re-drawn 10 times a
  second.
* **speed**: ``a = Kp e + Ki mean(e over the last 20 steps)`` with ``Kp = 2 /s`` (a 0.5 s time
  constant: TransFuser's ``K_P = 5`` per m/s, clipped at 0.25 m/s of error, is nearly bang-bang
  on throttle; on an acceleration input a linear gain keeps comfort), ``Ki = 0.5`` and its
  20-sample window as TransFuser's, no D term (highway-env has no sensor noise, a derivative
  only amplifies the jump between two plans). Acceleration is limited to ``[-6, 3] m/s^2``
  (highway-env's braking limit, the expert's comfortable acceleration).
* **brake**: SimLingo's ``brake_speed = 0.4 m/s`` and ``brake_ratio = 1.1``; braking is the P
  term alone, at most 6 m/s^2.

Frames: the plan is given in the ego's current REP-103 frame (x forward, y left); the returned
steering is REP-103 too (left positive) - highway-env's is the opposite sign (y down).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

__all__ = ["Gains", "PlanController", "aim_point", "plan_speed"]


@dataclass(frozen=True)
class Gains:
    """Controller parameters (SI units); see the module docstring for why these values."""

    lookahead_s: float = 0.5
    lookahead_min_m: float = 3.0
    lookahead_max_m: float = 15.0
    speed_kp: float = 2.0
    speed_ki: float = 0.5
    speed_window: int = 20
    speed_horizon_s: float = 1.0
    brake_speed: float = 0.4
    brake_ratio: float = 1.1
    acc_max: float = 3.0
    brake_max: float = 6.0
    steer_max: float = math.pi / 3


def plan_speed(plan: np.ndarray, dt: float, since: float, horizon: float) -> float:
    """Mean speed the plan implies over ``[since, since + horizon]`` seconds after it was made.

    ``plan`` is ``(T, 2)`` waypoints at ``dt, 2 dt, ...`` in the frame it was made in (origin =
    the ego at ``t = 0``); arc length is interpolated linearly in time along the polyline.
    """
    pts = np.vstack([[0.0, 0.0], np.asarray(plan, np.float64)])
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(pts, axis=0).T))])
    t = np.arange(len(pts)) * dt
    a, b = since, since + horizon
    if a >= t[-1]:
        return 0.0
    b = min(b, t[-1])
    return float((np.interp(b, t, s) - np.interp(a, t, s)) / max(b - a, 1e-9))


def aim_point(points: np.ndarray, distance: float) -> np.ndarray:
    """The point of polyline ``points`` (ego frame, driving order) at Euclidean ``distance``
    from the origin: the first crossing of that circle, else the end extended straight."""
    pts = np.asarray(points, np.float64)
    r = np.hypot(pts[:, 0], pts[:, 1])
    far = np.flatnonzero(r >= distance)
    if len(far):
        k = int(far[0])
        if k == 0:
            return pts[0] * (distance / max(r[0], 1e-9))
        p, q = pts[k - 1], pts[k]
        d = q - p
        # |p + u d| = distance on the segment (the larger root: moving outwards)
        a, b, c = float(d @ d), float(2 * p @ d), float(p @ p - distance**2)
        disc = max(b * b - 4 * a * c, 0.0)
        u = (-b + math.sqrt(disc)) / (2 * a) if a > 0 else 0.0
        return p + min(max(u, 0.0), 1.0) * d
    # The plan ends inside the circle: extend its last direction (straight ahead if none).
    end = pts[-1]
    if len(pts) >= 2 and np.hypot(*(pts[-1] - pts[-2])) > 1e-3:
        heading = pts[-1] - pts[-2]
    else:
        heading = end if np.hypot(*end) > 1e-3 else np.array([1.0, 0.0])
    heading = heading / np.hypot(*heading)
    # solve |end + u h| = distance for u >= 0
    b = float(2 * end @ heading)
    c = float(end @ end - distance**2)
    u = (-b + math.sqrt(max(b * b - 4 * c, 0.0))) / 2
    return end + max(u, 0.0) * heading


class PlanController:
    """Pure pursuit + PID for one ego (state: the PID's error window).

    Args:
        gains: the parameters.
        length: the vehicle's length (highway-env's bicycle model turns about its centre).
    """

    def __init__(self, gains: Gains | None = None, length: float = 5.0) -> None:
        self.gains = gains or Gains()
        self.length = float(length)
        self._errors: deque[float] = deque(maxlen=self.gains.speed_window)

    def reset(self) -> None:
        self._errors.clear()

    def steering(self, ahead: np.ndarray, speed: float) -> float:
        """Front-wheel angle (rad, REP-103: left positive) towards the plan ``ahead`` (ego
        frame, the part of the plan still ahead in driving order)."""
        g = self.gains
        ld = min(max(g.lookahead_s * max(speed, 0.0), g.lookahead_min_m), g.lookahead_max_m)
        p = aim_point(ahead, ld)
        alpha = math.atan2(p[1], p[0])
        kappa = 2.0 * math.sin(alpha) / ld
        sin_beta = min(max(kappa * self.length / 2.0, -1.0), 1.0)
        delta = math.atan(2.0 * math.tan(math.asin(sin_beta)))
        return float(min(max(delta, -g.steer_max), g.steer_max))

    def acceleration(self, desired: float, speed: float) -> float:
        """Longitudinal command (m/s^2) for the plan's speed ``desired``."""
        g = self.gains
        err = desired - speed
        self._errors.append(err)
        brake = desired < g.brake_speed or speed > g.brake_ratio * max(desired, 1e-6)
        if brake:
            return float(max(min(g.speed_kp * err, 0.0), -g.brake_max))
        a = g.speed_kp * err + g.speed_ki * float(np.mean(self._errors))
        return float(min(max(a, -g.brake_max), g.acc_max))
