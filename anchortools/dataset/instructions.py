"""Dream instructions (SimLingo's dreamer categories): choice, parameters, text, rollout, safety.

Categories (each drawn with equal weight among those that apply to the sample):

- ``target_speed``: "Drive at 12 m/s." — half the time ``U(0, 40)`` m/s, else ``U(0.6, 1.4)``
  times the current speed; rounded to a whole m/s, at least 1.
- ``stop``: "Stop immediately."
- ``faster``: "Increase your speed." — target ``v0 + U(3, 8)`` m/s.
- ``slower``: "Slow down." — target ``U(0.3, 0.7) v0``; needs ``v0 > 2`` m/s.
- ``lane_change``: "In 10 meters, change one lane to the left with a transition phase of 20
  meters." — offset one lane (3.5 m), start ``U(0, 10)`` m, transition
  ``U(max(10, 1.2 v0), max(30, 2 v0))`` m, both whole metres, constant speed; needs
  ``start + transition <= 0.8 v0 H`` (H the horizon), so the change completes in the horizon.
- ``route``: "Continue driving on your current lane." — the expert path and speed profile.
- ``crash``: "Crash into the car." — needs an agent ahead (``x > 3`` m, bearing under 35 deg)
  whose logged position at some step k is reachable by then within the comfort bounds; the ego
  drives straight at that position with the constant acceleration that gets it there at step k.
  A crash dream that does not actually meet its agent is replaced by ``route``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from anchortools.dataset import safety
from anchortools.dataset.commentary import OBJECT_WORDS
from anchortools.dataset.dream import (
    Limits,
    Rollout,
    crash_reference,
    lateral_offset,
    reference_polyline,
    rollout,
    speed_profile_from_future,
)
from anchortools.dataset.scene import Scene
from anchortools.dataset.seeding import choice, uniform

__all__ = ["CATEGORIES", "TEMPLATES", "DreamBatch", "make_dreams"]

CATEGORIES: tuple[str, ...] = (
    "target_speed",
    "stop",
    "faster",
    "slower",
    "lane_change",
    "route",
    "crash",
)
#: Phrasings per category; ``{v}`` speed, ``{side}`` left/right, ``{start}``/``{trans}`` metres,
#: ``{obj}`` the agent's word.
TEMPLATES: dict[str, tuple[str, ...]] = {
    "target_speed": ("Drive at {v} m/s.", "Adjust your speed to {v} m/s.", "Go at {v} m/s."),
    "stop": ("Stop immediately.", "Come to a stop now.", "Stop the car."),
    "faster": ("Increase your speed.", "Drive faster.", "Speed up."),
    "slower": ("Slow down.", "Decrease your speed.", "Drive slower."),
    "lane_change": (
        "In {start} meters, change one lane to the {side} "
        "with a transition phase of {trans} meters.",
        "Change one lane to the {side} in {start} meters over a transition of {trans} meters.",
        "After {start} meters, move one lane to the {side} within {trans} meters.",
    ),
    "route": (
        "Continue driving on your current lane.",
        "Follow the route.",
        "Keep driving along the route.",
    ),
    "crash": ("Crash into the {obj}.", "Drive into the {obj}.", "Hit the {obj}."),
}
CRASH_BEARING = np.deg2rad(35.0)


@dataclass
class DreamBatch:
    """Dreams of N samples.

    Attributes:
        category: ``(N,)`` object array of :data:`CATEGORIES` names.
        text: the instructions.
        rollout: the dreamed trajectories (:class:`~anchortools.dataset.dream.Rollout`).
        safe: ``(N,)`` bool; reason: ``(N,)`` object, a :data:`safety.REASONS` name or None.
        target_speed: ``(N,)`` requested speed (NaN: none); offset, start, transition: lane
            change parameters (0 where none); crash_slot: the target agent (-1: none);
            crash_step: the step at which the crash is aimed (-1: none).
    """

    category: np.ndarray
    text: list[str]
    rollout: Rollout
    safe: np.ndarray
    reason: np.ndarray
    target_speed: np.ndarray
    offset: np.ndarray
    start: np.ndarray
    transition: np.ndarray
    crash_slot: np.ndarray
    crash_step: np.ndarray
    extra: dict[str, np.ndarray] = field(default_factory=dict)


def _crash_targets(
    scene: Scene, speed: np.ndarray, steps: int, dt: float, lim: Limits
) -> tuple[np.ndarray, np.ndarray]:
    """Per sample the nearest reachable agent ahead and the step to hit it (-1, -1: none)."""
    n, s_cnt = scene.mask.shape
    if s_cnt == 0:
        return np.full(n, -1), np.full(n, -1)
    t = (np.arange(steps) + 1) * dt  # (T,)
    v0 = np.maximum(np.asarray(speed, np.float64), 0.0)[:, None]
    d_max = 0.8 * (v0 * t + 0.5 * lim.a_accel * t * t)  # jerk ramps cost some distance
    t_stop = v0 / lim.a_brake
    d_min = np.where(t < t_stop, v0 * t - 0.5 * lim.a_brake * t * t, v0 * v0 / (2 * lim.a_brake))
    d_min = 1.2 * d_min + 2.0
    q = scene.future  # (N, S, T, 2)
    dist = np.hypot(q[..., 0], q[..., 1])
    bearing = np.abs(np.arctan2(q[..., 1], q[..., 0]))
    ok = (
        np.isfinite(dist)
        & (dist >= d_min[:, None, :])
        & (dist <= d_max[:, None, :])
        & (bearing < CRASH_BEARING)
        & (q[..., 0] > 3.0)
        & scene.mask[..., None]
        & (scene.agents[..., 0] > 3.0)[..., None]
    )
    any_k = ok.any(axis=2)
    first_k = np.argmax(ok, axis=2)  # earliest feasible step
    d0 = np.where(any_k, np.hypot(scene.agents[..., 0], scene.agents[..., 1]), np.inf)
    slot = np.argmin(d0, axis=1)
    has = np.isfinite(d0[np.arange(n), slot])
    return np.where(has, slot, -1), np.where(has, first_k[np.arange(n), slot], -1)


def make_dreams(
    keys: np.ndarray,
    future: np.ndarray,
    path: np.ndarray,
    speed: np.ndarray,
    accel: np.ndarray,
    yaw_rate: np.ndarray,
    scene: Scene,
    steps: int,
    dt: float,
    speed_limit: np.ndarray,
    limits: Limits | None = None,
    stream: int = 100,
) -> DreamBatch:
    """Draw one instruction per sample, roll it out, and label it safe or unsafe.

    Args:
        keys: per-sample seeds (:func:`~anchortools.dataset.seeding.sample_keys`).
        future, path: ``(N, T, 2)`` expert futures, ``(N, P, 2)`` expert paths.
        speed, accel, yaw_rate: ``(N,)`` the ego state at t0.
        scene: the samples' scene (agents and their logged future).
        steps, dt: the trajectory spec; speed_limit: ``(N,)`` m/s.
    """
    lim = limits or Limits()
    n = len(keys)
    v0 = np.maximum(np.asarray(speed, np.float64), 0.0)
    horizon = steps * dt
    d_cov = 0.8 * v0 * horizon
    trans_lo = np.maximum(10.0, 1.2 * v0)
    trans_hi = np.maximum(30.0, 2.0 * v0)
    crash_slot, crash_step = _crash_targets(scene, v0, steps, dt, lim)
    applicable = np.ones((n, len(CATEGORIES)), bool)
    applicable[:, CATEGORIES.index("slower")] = v0 > 2.0
    applicable[:, CATEGORIES.index("lane_change")] = (v0 > 3.0) & (d_cov >= trans_lo)
    applicable[:, CATEGORIES.index("crash")] = crash_slot >= 0
    n_app = applicable.sum(axis=1)
    pick = choice(keys, stream, n_app)
    cat_idx = np.argmax(np.cumsum(applicable, axis=1) > pick[:, None], axis=1)
    u = [uniform(keys, stream + 1 + j) for j in range(6)]
    # parameters
    tsp = np.where(u[0] < 0.5, 40.0 * u[1], v0 * (0.6 + 0.8 * u[1]))
    tsp = np.maximum(np.round(tsp), 1.0)
    v_target = np.full(n, np.nan)
    offset = np.zeros(n)
    start = np.zeros(n)
    trans = np.zeros(n)
    side = np.where(u[2] < 0.5, 1.0, -1.0)
    is_ = {c: cat_idx == i for i, c in enumerate(CATEGORIES)}
    v_target[is_["target_speed"]] = tsp[is_["target_speed"]]
    v_target[is_["stop"]] = 0.0
    v_target[is_["faster"]] = (v0 + 3.0 + 5.0 * u[1])[is_["faster"]]
    v_target[is_["slower"]] = (v0 * (0.3 + 0.4 * u[1]))[is_["slower"]]
    lc = is_["lane_change"]
    st = np.floor(u[3] * np.clip(np.minimum(10.0, d_cov - trans_lo), 0.0, None) + 0.5)
    tr_hi = np.minimum(trans_hi, d_cov - st)
    tr = np.floor(trans_lo + u[4] * np.clip(tr_hi - trans_lo, 0.0, None))
    tr = np.maximum(np.ceil(trans_lo), np.minimum(tr, np.floor(np.maximum(tr_hi, trans_lo))))
    offset[lc] = side[lc] * safety.LANE_WIDTH
    start[lc], trans[lc] = st[lc], tr[lc]
    v_target[lc] = v0[lc]
    # references
    length = int(
        np.ceil(
            (v0.max(initial=0.0) + 10.0 + lim.a_accel * horizon) * horizon
            + lim.lookahead_max
            + 10.0
        )
    )
    ref = reference_polyline(path, length)
    if lc.any():
        ref[lc] = lateral_offset(ref[lc], offset[lc], start[lc], trans[lc])
    sub = max(1, int(np.ceil(dt / lim.sim_dt - 1e-9)))
    n_sim = steps * sub
    ts = (np.arange(n_sim) + 1) * (dt / sub)
    v_ref = np.repeat(np.nan_to_num(v_target)[:, None], n_sim, axis=1)
    route = is_["route"]
    if route.any():
        v_ref[route] = speed_profile_from_future(future[route], v0[route], dt, n_sim, dt / sub)
    crash = is_["crash"]
    aim = np.zeros((n, 2))
    if crash.any():
        rows = np.nonzero(crash)[0]
        k = crash_step[rows]
        aim[rows] = scene.future[rows, crash_slot[rows], k]
        ref[rows] = crash_reference(aim[rows], length)
        tk = (k + 1) * dt
        dist = np.hypot(aim[rows, 0], aim[rows, 1])
        a_req = 2.0 * (dist - v0[rows] * tk) / (tk * tk)
        prof = v0[rows, None] + a_req[:, None] * np.minimum(ts[None, :], tk[:, None])
        # overshoot the needed speed a little so the P controller's lag does not miss
        v_ref[rows] = np.maximum(prof + 0.5 * (prof - v0[rows, None]), 0.3)
    ro = rollout(ref, v_ref, v0, accel, yaw_rate, steps, dt, lim)
    hits = safety.collisions(
        ro.traj, ro.yaw, scene.agents, scene.mask, scene.future, scene.future_heading
    )
    if crash.any():
        rows = np.nonzero(crash)[0]
        missed = rows[~hits[rows, crash_slot[rows]]]
        if len(missed):  # replace by the route
            cat_idx[missed] = CATEGORIES.index("route")
            crash[missed] = False
            route[missed] = True
            crash_slot[missed] = -1
            ref_m = reference_polyline(path[missed], length)
            vr_m = speed_profile_from_future(future[missed], v0[missed], dt, n_sim, dt / sub)
            ro_m = rollout(ref_m, vr_m, v0[missed], accel[missed], yaw_rate[missed], steps, dt, lim)
            for name in ("traj", "yaw", "speed", "accel", "lat_accel"):
                getattr(ro, name)[missed] = getattr(ro_m, name)
            hits[missed] = safety.collisions(
                ro_m.traj,
                ro_m.yaw,
                scene.agents[missed],
                scene.mask[missed],
                scene.future[missed],
                scene.future_heading[missed],
            )
    crash_slot = np.where(crash, crash_slot, -1)
    crash_step = np.where(crash, crash_step, -1)
    # safety labels, in priority order
    reason = np.full(n, None, dtype=object)
    speed_up = is_["faster"] | (is_["target_speed"] & (np.nan_to_num(v_target) > v0 + 0.5))
    checks = {
        "crash": crash | hits.any(axis=1),
        "no_room": safety.lane_blocked(
            path, ro.traj, np.where(lc, offset, 0.0), scene.agents, scene.mask, scene.future
        ),
        "speed_limit": (ro.speed.max(axis=1) > speed_limit)
        | (np.nan_to_num(v_target) > speed_limit),
        "pedestrian": speed_up & safety.pedestrian_near(scene.agents, scene.mask),
    }
    for name in reversed(safety.REASONS):
        reason[checks[name]] = name
    safe = np.array([r is None for r in reason])
    # text
    phr = choice(keys, stream + 20, 3)
    texts = []
    for i in range(n):
        c = CATEGORIES[cat_idx[i]]
        tpl = TEMPLATES[c][phr[i]]
        if c == "target_speed":
            texts.append(tpl.format(v=int(v_target[i])))
        elif c == "lane_change":
            texts.append(
                tpl.format(
                    side="left" if offset[i] > 0 else "right",
                    start=int(start[i]),
                    trans=int(trans[i]),
                )
            )
        elif c == "crash":
            texts.append(tpl.format(obj=OBJECT_WORDS[int(scene.agents[i, crash_slot[i], 7])]))
        else:
            texts.append(tpl)
    return DreamBatch(
        category=np.array([CATEGORIES[i] for i in cat_idx], dtype=object),
        text=texts,
        rollout=ro,
        safe=safe,
        reason=reason,
        target_speed=np.where(np.isin(cat_idx, [0, 2, 3]), v_target, np.nan),
        offset=offset,
        start=start,
        transition=trans,
        crash_slot=crash_slot,
        crash_step=crash_step,
    )
