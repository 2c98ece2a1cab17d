"""Driving facts computed from a sample and its scene, and SimLingo-style commentary.

Commentary is ``"{route action} and {speed action}{reason}."``, e.g. ``"Follow the route and
decelerate due to the car 12 m ahead."``. Each meaning has several phrasings; the seed picks one.

Thresholds (all documented in docs/dataset.md):

- speeds: ``v0`` is the sample's speed, ``v_end`` the expert's speed over the last step of the
  future (``|p_T - p_{T-1}| / dt``);
- speed action: *remain stopped* if ``v0 < STOPPED`` and ``v_end < STOPPED``; *stop now* if
  ``v0 >= STOPPED`` and ``v_end < STOPPED``; *accelerate* if ``v_end - v0 > change``;
  *decelerate* if ``v0 - v_end > change``; else *maintain speed*; with
  ``change = max(SPEED_CHANGE_MIN, SPEED_CHANGE_REL * v0)``;
- route action: *turn left / right* if the expert path's heading at its end is more than
  ``TURN_ANGLE`` to the left / right; else *change lanes* for commands 5 / 6, *go straight at the
  intersection* for command 3, *follow the route* otherwise;
- reason: the leading vehicle (car, truck, bus, motorcycle or bicycle) in the ego lane — lateral
  offset from the expert path under half a lane, ahead along the path — within
  ``LEAD_RADIUS`` metres; it explains stopping, remaining stopped, decelerating or keeping the
  speed. Accelerating with no vehicle within ``CLEAR_RADIUS`` gets "as the road ahead is clear".
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from anchortools.dataset.safety import LANE_WIDTH
from anchortools.dataset.scene import CATEGORIES, Scene, path_coordinates
from anchortools.dataset.seeding import choice

__all__ = [
    "CLEAR_RADIUS",
    "LEAD_RADIUS",
    "OBJECT_WORDS",
    "ROUTE_ACTIONS",
    "ROUTE_PHRASES",
    "SPEED_ACTIONS",
    "SPEED_PHRASES",
    "STOPPED",
    "TURN_ANGLE",
    "Facts",
    "commentary_texts",
    "driving_facts",
    "speed_action_of",
]

STOPPED = 0.5
SPEED_CHANGE_MIN = 1.0
SPEED_CHANGE_REL = 0.15
TURN_ANGLE = np.deg2rad(20.0)
LEAD_RADIUS = 30.0
CLEAR_RADIUS = 40.0
VEHICLES = tuple(CATEGORIES.index(c) for c in ("car", "truck", "bus", "motorcycle", "bicycle"))

SPEED_ACTIONS: tuple[str, ...] = ("remain_stopped", "stop", "maintain", "accelerate", "decelerate")
ROUTE_ACTIONS: tuple[str, ...] = (
    "follow",
    "turn_left",
    "turn_right",
    "straight",
    "lane_change_left",
    "lane_change_right",
)
SPEED_PHRASES: dict[str, tuple[str, ...]] = {
    "remain_stopped": ("remain stopped", "stay stopped", "keep standing still"),
    "stop": ("stop now", "come to a stop", "brake to a stop"),
    "maintain": ("maintain your speed", "keep your speed", "hold the current speed"),
    "accelerate": ("accelerate", "speed up", "increase your speed"),
    "decelerate": ("decelerate", "slow down", "reduce your speed"),
}
ROUTE_PHRASES: dict[str, tuple[str, ...]] = {
    "follow": ("Follow the route", "Keep following the road", "Continue along the road"),
    "turn_left": ("Turn left", "Take the left turn", "Go left"),
    "turn_right": ("Turn right", "Take the right turn", "Go right"),
    "straight": (
        "Go straight at the intersection",
        "Drive straight through the intersection",
        "Continue straight across the intersection",
    ),
    "lane_change_left": (
        "Change to the left lane",
        "Prepare to do a lane change to the left",
        "Move over to the left lane",
    ),
    "lane_change_right": (
        "Change to the right lane",
        "Prepare to do a lane change to the right",
        "Move over to the right lane",
    ),
}
_REASON_SLOW = (
    " due to the {obj} {d} m ahead",
    " because of the {obj} {d} m ahead",
    " since there is a {obj} {d} m ahead",
)
_REASON_KEEP = (
    " to stay behind the {obj} {d} m ahead",
    " following the {obj} {d} m ahead",
    " behind the {obj} {d} m ahead",
)
_REASON_CLEAR = (
    " as the road ahead is clear",
    " since the road ahead is free",
    " because nothing is in front",
)
#: The word for each category in language answers.
OBJECT_WORDS: tuple[str, ...] = (
    "object",
    "car",
    "truck",
    "bus",
    "motorcycle",
    "cyclist",
    "pedestrian",
    "object",
)


@dataclass
class Facts:
    """What the language rows say, per sample (all ``(N,)``).

    Attributes:
        speed_action, route_action: indices into :data:`SPEED_ACTIONS` / :data:`ROUTE_ACTIONS`.
        v_end: expert speed at the end of the horizon.
        lead_slot: index into the scene's agents of the leading vehicle in the ego lane within
            :data:`LEAD_RADIUS` (-1: none); lead_dist: its distance along the path (m).
        clear: no vehicle in the ego lane within :data:`CLEAR_RADIUS`.
        ahead_slot, ahead_dist: nearest vehicle ahead (x > 0, |y| <= x) within 50 m, Euclidean.
    """

    speed_action: np.ndarray
    route_action: np.ndarray
    v_end: np.ndarray
    lead_slot: np.ndarray
    lead_dist: np.ndarray
    clear: np.ndarray
    ahead_slot: np.ndarray
    ahead_dist: np.ndarray


def speed_action_of(v0: np.ndarray, v_end: np.ndarray) -> np.ndarray:
    """Speed-action index of each sample from its current and final speed."""
    v0 = np.asarray(v0, np.float64)
    v_end = np.asarray(v_end, np.float64)
    change = np.maximum(SPEED_CHANGE_MIN, SPEED_CHANGE_REL * v0)
    out = np.full(v0.shape, SPEED_ACTIONS.index("maintain"), np.int64)
    out[v_end - v0 > change] = SPEED_ACTIONS.index("accelerate")
    out[v0 - v_end > change] = SPEED_ACTIONS.index("decelerate")
    out[(v0 >= STOPPED) & (v_end < STOPPED)] = SPEED_ACTIONS.index("stop")
    out[(v0 < STOPPED) & (v_end < STOPPED)] = SPEED_ACTIONS.index("remain_stopped")
    return out


def driving_facts(
    future: np.ndarray,
    path: np.ndarray,
    speed: np.ndarray,
    command: np.ndarray,
    dt: float,
    scene: Scene,
) -> Facts:
    """Compute :class:`Facts` for N samples (future ``(N, T, 2)``, path ``(N, P, 2)``)."""
    future = np.asarray(future, np.float64)
    n = len(future)
    prev = np.concatenate([np.zeros((n, 1, 2)), future], axis=1)[:, -2]
    v_end = np.linalg.norm(future[:, -1] - prev, axis=1) / dt
    speed_action = speed_action_of(speed, v_end)
    path = np.asarray(path, np.float64)
    poly = np.concatenate([np.zeros((n, 1, 2)), path], axis=1)
    end_vec = poly[:, -1] - poly[:, -2]
    heading = np.where(
        np.linalg.norm(end_vec, axis=1) > 1e-3, np.arctan2(end_vec[:, 1], end_vec[:, 0]), 0.0
    )
    command = np.asarray(command, np.int64)
    route = np.full(n, ROUTE_ACTIONS.index("follow"), np.int64)
    route[command == 3] = ROUTE_ACTIONS.index("straight")
    route[command == 5] = ROUTE_ACTIONS.index("lane_change_left")
    route[command == 6] = ROUTE_ACTIONS.index("lane_change_right")
    route[heading > TURN_ANGLE] = ROUTE_ACTIONS.index("turn_left")
    route[heading < -TURN_ANGLE] = ROUTE_ACTIONS.index("turn_right")
    # vehicles in the ego lane
    veh = scene.mask & np.isin(scene.agents[..., 7].astype(np.int64), VEHICLES)
    pts = np.where(veh[..., None], scene.agents[..., :2].astype(np.float64), np.nan)
    s, d = path_coordinates(pts, path) if pts.shape[1] else (np.zeros((n, 0)), np.zeros((n, 0)))
    in_lane = veh & (np.abs(d) < 0.5 * LANE_WIDTH) & (s > 0)
    s_lane = np.where(in_lane, s, np.inf)
    if s_lane.shape[1]:
        lead = np.argmin(s_lane, axis=1)
        lead_s = s_lane[np.arange(n), lead]
    else:
        lead = np.zeros(n, np.int64)
        lead_s = np.full(n, np.inf)
    has_lead = lead_s <= LEAD_RADIUS
    # nearest vehicle ahead (a 90 degree cone), Euclidean distance
    ax, ay = scene.agents[..., 0].astype(np.float64), scene.agents[..., 1].astype(np.float64)
    dist = np.hypot(ax, ay)
    ahead = veh & (ax > 0) & (np.abs(ay) <= ax) & (dist <= 50.0)
    da = np.where(ahead, dist, np.inf)
    if da.shape[1]:
        ahead_slot = np.argmin(da, axis=1)
        ahead_dist = da[np.arange(n), ahead_slot]
    else:
        ahead_slot, ahead_dist = np.zeros(n, np.int64), np.full(n, np.inf)
    return Facts(
        speed_action=speed_action,
        route_action=route,
        v_end=v_end,
        lead_slot=np.where(has_lead, lead, -1),
        lead_dist=np.where(has_lead, lead_s, np.nan),
        clear=lead_s > CLEAR_RADIUS,
        ahead_slot=np.where(np.isfinite(ahead_dist), ahead_slot, -1),
        ahead_dist=np.where(np.isfinite(ahead_dist), ahead_dist, np.nan),
    )


def object_word(scene: Scene, i: int, slot: int) -> str:
    """The language word of agent ``slot`` of sample ``i``."""
    return OBJECT_WORDS[int(scene.agents[i, slot, 7])]


def commentary_texts(facts: Facts, scene: Scene, keys: np.ndarray, stream: int) -> list[str]:
    """One commentary sentence per sample; phrasings drawn from ``keys`` (per-sample seeds)."""
    n = len(keys)
    pick_r = choice(keys, stream, 3)
    pick_s = choice(keys, stream + 1, 3)
    pick_x = choice(keys, stream + 2, 3)
    out = []
    for i in range(n):
        sa = SPEED_ACTIONS[facts.speed_action[i]]
        route = ROUTE_PHRASES[ROUTE_ACTIONS[facts.route_action[i]]][pick_r[i]]
        speed = SPEED_PHRASES[sa][pick_s[i]]
        reason = ""
        slot = int(facts.lead_slot[i])
        if slot >= 0 and sa in ("remain_stopped", "stop", "decelerate", "maintain"):
            table = _REASON_KEEP if sa == "maintain" else _REASON_SLOW
            reason = table[pick_x[i]].format(
                obj=object_word(scene, i, slot), d=round(float(facts.lead_dist[i]))
            )
        elif sa == "accelerate" and facts.clear[i] and scene.has_log[i]:
            reason = _REASON_CLEAR[pick_x[i]]
        out.append(f"{route} and {speed}{reason}.")
    return out
