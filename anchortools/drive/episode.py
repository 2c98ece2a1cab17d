"""One closed-loop episode: a driver on a scenario, stepped, scored and (optionally) recorded.

:func:`drive_episode` is a plain, picklable function of a :class:`Task` (a process pool, Ray or
Dask can map it). The simulator steps at :data:`SIM_HZ` (highway-env's ``road.act();
road.step(dt)``, as ``simulate``); the log stream (odometry, detections) and the scores' 10 Hz
signals are taken at :data:`LOG_HZ`; a ``run`` driver replans at ``plan_hz`` and its controller
acts at every simulator step.

Each episode drives the scenario's own route, goal and time limit from the catalogue
(:mod:`anchortools.sim.catalog`): ``scene.route(...)`` of the scene
:func:`anchortools.sim.scenarios.build_scene` builds, the route ``simulate`` publishes on
``/route`` (so a run's live target points come from the route its training logs carried). The
route is scored up to its goal (``GOAL_M`` along it, or its end) within ``TIME_LIMIT_S``.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from anchortools.drive.planners import DriverSpec
from anchortools.geometry import to_ego, to_world
from anchortools.sim import catalog

__all__ = [
    "ABILITIES",
    "LOG_HZ",
    "NAV_SPEED",
    "SIM_HZ",
    "Episode",
    "Task",
    "ability_of",
    "drive_episode",
    "plan_drive_episodes",
]

SIM_HZ = 20
LOG_HZ = 10
#: Bench2Drive's five abilities (the columns of the multi-ability table); the catalogue's
#: ``Normal`` (plain driving) is not one.
ABILITIES = tuple(a for a in catalog.ABILITIES if a != "Normal")
#: The published route is ``NAV_SPEED`` x the time limit long, as ``simulate`` publishes
#: ``duration`` x 40 m: the live target points near the goal see the route beyond it.
NAV_SPEED = 40.0
#: Standing still (< 0.5 m/s) this long, away from the goal, is agent-blocked.
BLOCKED_S = 20.0
#: Off the road / against the lane's direction this long ends the route.
OFF_ROAD_S, WRONG_WAY_S = 0.5, 1.0
EPOCH_NS = 1_700_000_000 * 1_000_000_000


def ability_of(scenario: str) -> str:
    """The Bench2Drive ability a scenario's episodes are scored under (the catalogue's)."""
    return catalog.ABILITY[scenario]


@dataclass(frozen=True)
class Episode:
    """One episode every driver drives: scenario, seed, variant, goal distance and time limit
    (the catalogue's ``GOAL_M`` and ``TIME_LIMIT_S``)."""

    index: int
    scenario: str
    seed: int
    route_m: float
    time_limit_s: float
    ability: str
    variant: int = 0

    @property
    def t0_ns(self) -> int:
        return EPOCH_NS + self.index * 3600 * 1_000_000_000


def plan_drive_episodes(scenario: str, episodes: int, seed: int) -> list[Episode]:
    """Round robin over the selected scenarios (``all``, a scenario name, or an ability name
    such as ``Give_Way``); episode i's seed is derived from ``(seed, i)`` and its variant is
    the number of earlier episodes of its scenario, as ``simulate`` plans its own."""
    names = catalog.SCENARIOS
    if scenario == "all":
        chosen = list(names)
    elif scenario in names:
        chosen = [scenario]
    else:
        chosen = [n for n in names if ability_of(n).lower() == scenario.lower()]
    if not chosen:
        raise ValueError(f"unknown scenario or ability {scenario!r} (scenarios: "
                         f"{', '.join(names)}; abilities: {', '.join(catalog.ABILITIES)})")
    out = []
    seen: dict[str, int] = {}
    for i in range(episodes):
        name = chosen[i % len(chosen)]
        ep_seed = int(np.random.SeedSequence([seed, i]).generate_state(1)[0])
        variant = seen.get(name, 0)
        seen[name] = variant + 1
        out.append(Episode(i, name, ep_seed, catalog.GOAL_M[name], catalog.TIME_LIMIT_S[name],
                           ability_of(name), variant))
    return out


@dataclass(frozen=True)
class Task:
    """One driver on one episode, and what to write."""

    driver: DriverSpec
    episode: Episode
    plan_hz: int = 10
    record_dir: str | None = None
    video_dir: str | None = None
    probe_spec: Any = None  # a TrajectorySpec: build the live rows for any driver (tests)
    probe_agents: int = 16
    # (CameraSpec, ImageSpec, history_frames, camera_hz): the probe rows carry frames (tests)
    probe_camera: Any = None
    time_limit_s: float | None = None  # override (tests)


@dataclass
class _Log:
    x: list[float] = field(default_factory=list)
    y: list[float] = field(default_factory=list)
    yaw: list[float] = field(default_factory=list)
    speed: list[float] = field(default_factory=list)
    surrounding: list[float] = field(default_factory=list)


def _world(ego: Any) -> tuple[float, float, float]:
    from anchortools.sim.recorder import sim_to_world

    return sim_to_world(ego.position[0], ego.position[1], ego.heading)


def _to_world(pts: np.ndarray, pose: tuple[float, float, float]) -> np.ndarray:
    p = np.asarray(pts, np.float64)
    return np.stack(to_world(p[..., 0], p[..., 1], *pose), -1)


def _to_ego(pts: np.ndarray, pose: tuple[float, float, float]) -> np.ndarray:
    return np.stack(to_ego(pts[..., 0], pts[..., 1], *pose), -1)


def _collision(ego: Any, road: Any) -> tuple[str, str]:
    """``(infraction kind, other's id)`` of the ego's crash: the nearest crashed road user."""
    from anchortools.sim.recorder import category_of

    others = [o for o in road.vehicles + road.objects if o is not ego]
    if not others:
        return "collision_vehicle", "?"
    hit = [o for o in others if getattr(o, "crashed", False)] or others
    near = min(hit, key=lambda o: float(np.hypot(*(o.position - ego.position))))
    cat = category_of(near)
    kind = "collision_vehicle" if cat in ("car", "truck") else "collision_static"
    return kind, f"{cat} {getattr(near, 'anchor_id', id(near))}"


def _clear_npc_crashes(road: Any, ego: Any) -> None:
    """Remove background vehicles that crashed into each other away from the ego.

    highway-env's traffic crashes among itself at junctions and then stands there forever,
    blocking the route; CARLA's background traffic does not crash. A crashed vehicle touching
    the ego's box stays (the ego's own collision is counted when the boxes meet).
    """
    keep = []
    for v in road.vehicles:
        if v is ego or not v.crashed:
            keep.append(v)
            continue
        if float(np.hypot(*(v.position - ego.position))) <= ego.diagonal + v.diagonal:
            keep.append(v)
    if len(keep) != len(road.vehicles):
        road.vehicles = keep


def _wrong_way(ego: Any) -> bool:
    lane = ego.lane
    if lane is None:
        return False
    s, _ = lane.local_coordinates(ego.position)
    d = math.remainder(float(ego.heading) - float(lane.heading_at(s)), 2 * math.pi)
    return abs(d) > math.radians(135) and ego.speed > 1.0


def drive_episode(task: Task) -> dict[str, Any]:
    """Drive one episode; its result row (scores, infractions, timings) and latencies."""
    from anchortools.drive.controller import PlanController, plan_speed
    from anchortools.drive.inputs import LiveInputs
    from anchortools.drive.planners import install_driver, load_planner
    from anchortools.drive.scoring import (
        COMPLETE_RC,
        DEVIATION_M,
        SURROUNDING_M,
        CollisionCounter,
        Infraction,
        RouteProgress,
        comfort_score,
        driving_score,
        efficiency_pct,
    )
    from anchortools.sim.mcap_writer import Message
    from anchortools.sim.pipeline import require_simulator
    from anchortools.sim.recorder import Recorder
    from anchortools.sim.scenarios import build_scene

    require_simulator()
    ep, drv = task.episode, task.driver
    video = task.video_dir is not None
    planner = load_planner(drv, ep.seed)
    plan_every = max(1, SIM_HZ // task.plan_hz)
    log_every = SIM_HZ // LOG_HZ
    camera, render_every = _live_frames(planner, task, plan_every, log_every)
    scene = build_scene(ep.scenario, ep.seed, "idm" if drv.kind == "idm" else "expert",
                        render=video or camera is not None, variant=ep.variant)
    install_driver(scene, drv.kind)
    road, ego = scene.road, scene.ego
    limit = task.time_limit_s if task.time_limit_s is not None else ep.time_limit_s
    # the published route (live inputs, /route) and its prefix up to the goal (scored)
    pts, heads = scene.route(max(ep.time_limit_s * NAV_SPEED, ep.route_m))
    route_w = np.stack([pts[:, 0], -pts[:, 1]], 1)
    goal, _ = scene.route(ep.route_m)
    progress = RouteProgress(route_w[:len(goal)])
    rec = Recorder(sensor_range=100.0)
    spec = planner.spec if planner is not None else task.probe_spec
    live = None
    if spec is not None:
        n_agents = planner.max_agents if planner is not None else task.probe_agents
        live = LiveInputs(spec, route_w[:, 0], route_w[:, 1], n_agents)
    controller = PlanController(length=float(ego.LENGTH))
    dt = 1.0 / SIM_HZ
    step_ns = 1_000_000_000 // SIM_HZ
    n_steps = round(limit * SIM_HZ)
    t0 = ep.t0_ns
    record = task.record_dir is not None
    msgs: list[Any] = [Message("/route", t0, rec.path(t0, pts, heads))] if record else []
    log = _Log()
    rows: list[Any] = []
    frames: list[Any] = []
    collisions = CollisionCounter()
    infractions: list[Infraction] = []
    plan: dict[str, Any] | None = None
    planner_s: list[float] = []
    model_s: list[float] = []
    off_road = wrong = still = 0
    max_dist = 0.0
    end = "timeout"
    t_wall = time.perf_counter()
    step = 0
    for step in range(n_steps + 1):
        t_ns = t0 + step * step_ns
        t = step * dt
        if camera is not None and step % render_every == 0:
            camera.observe(t_ns, scene)
        if step % log_every == 0:
            odom = rec.odometry(t_ns, ego)
            det = rec.detections(t_ns, ego, road.vehicles + road.objects)
            if record:
                msgs.append(Message("/ego/odom", t_ns, odom))
                msgs.append(Message("/perception/objects", t_ns, det))
            wx, wy, wyaw = _world(ego)
            log.x.append(wx)
            log.y.append(wy)
            log.yaw.append(wyaw)
            log.speed.append(float(ego.speed))
            near = [float(v.speed) for v in road.vehicles if v is not ego
                    and float(np.hypot(*(v.position - ego.position))) <= SURROUNDING_M]
            log.surrounding.append(float(np.mean(near)) if near else float("nan"))
            if live is not None:
                if step == 0:
                    live.prefill(odom, 1.0 / LOG_HZ)
                live.observe(odom, det)
                if planner is None:
                    rows.append(_with_frames(live.row(), camera))
        if planner is not None and live is not None and step % plan_every == 0:
            tp0 = time.perf_counter()
            row = _with_frames(live.row(), camera)
            out = planner.plan(row)
            if not np.isfinite(np.asarray(out["trajectory"], np.float64)).all():
                # a planner failure ends the route (scored as such), not the whole command
                infractions.append(Infraction("invalid_plan", t, "the planner returned a "
                                              "non-finite trajectory"))
                end = "invalid_plan"
                break
            planner_s.append(time.perf_counter() - tp0)
            model_s.append(out["model_s"])
            plan = {"t": t, "pose": row.pose, "traj": out["trajectory"], "out": out}
            if record:
                wpts = _to_world(out["trajectory"], row.pose)
                msgs.append(Message("/plan", t_ns, _path_msg(rec, t_ns, wpts)))
                msgs.append(Message("/plan/anchor", t_ns, {"data": out["chosen_anchor"]}))
            rows.append(row)
        if video and step % (2 * log_every) == 0:
            frames.append(_frame(scene, plan, route_w))
        if planner is not None and plan is not None:
            pose = _world(ego)
            tau = t - plan["t"]
            traj = plan["traj"]
            times = np.arange(1, len(traj) + 1) * planner.spec.dt
            full = np.vstack([[0.0, 0.0], traj])
            ft = np.concatenate([[0.0], times])
            here = np.array([np.interp(tau, ft, full[:, 0]), np.interp(tau, ft, full[:, 1])])
            ahead_plan = np.vstack([here, traj[times > tau]])
            ahead = _to_ego(_to_world(ahead_plan, plan["pose"]), pose)
            desired = plan_speed(traj, planner.spec.dt, tau, controller.gains.speed_horizon_s)
            steer = controller.steering(ahead, float(ego.speed))
            acc = controller.acceleration(desired, float(ego.speed))
            ego.command = {"steering": -steer, "acceleration": acc}  # highway-env: y down
        if step == n_steps:
            infractions.append(Infraction("scenario_timeout", t, f"route not done in {limit} s"))
            break
        if scene.tick is not None and step % SIM_HZ == 0:
            scene.tick(t)
        road.act()
        road.step(dt)
        t = (step + 1) * dt
        wx, wy, _ = _world(ego)
        if not (np.isfinite(wx) and np.isfinite(wy) and np.isfinite(float(ego.speed))):
            infractions.append(Infraction("invalid_plan", t, "the ego's state became "
                                          "non-finite under the planner's commands"))
            end = "invalid_plan"
            break
        rc, dist = progress.update((wx, wy))
        max_dist = max(max_dist, dist)
        if ego.crashed:
            kind, other = _collision(ego, road)
            inf = collisions.contact(t, other, kind, f"{kind.replace('_', ' ')} with {other} "
                                                   f"at {ego.speed:.1f} m/s")
            if inf is not None:
                infractions.append(inf)
            end = "collision"  # highway-env freezes a crashed vehicle: the route ends
            break
        _clear_npc_crashes(road, ego)
        if rc >= COMPLETE_RC:
            end = "completed"
            break
        off_road = 0 if ego.on_road else off_road + 1
        wrong = wrong + 1 if _wrong_way(ego) else 0
        still = still + 1 if ego.speed < 0.5 else 0
        ended = None
        if off_road > OFF_ROAD_S * SIM_HZ:
            ended = Infraction("off_road", t, "left the road")
        elif wrong > WRONG_WAY_S * SIM_HZ:
            ended = Infraction("wrong_way", t, "drove against the lane's direction")
        elif dist > DEVIATION_M:
            ended = Infraction("route_deviation", t, f"{dist:.0f} m from the route")
        elif still > BLOCKED_S * SIM_HZ:
            ended = Infraction("agent_blocked", t, f"stood still for {BLOCKED_S:.0f} s")
        if ended is not None:
            infractions.append(ended)
            end = ended.kind
            break
    wall = time.perf_counter() - t_wall
    if video and scene.env.viewer is not None:
        scene.env.close()
    rc = 1.0 if end == "completed" else progress.completion  # the goal reached: 100 %
    score = driving_score(rc, infractions)
    result: dict[str, Any] = {
        "driver": drv.name,
        "planner": drv.kind,
        "index": ep.index,
        "scenario": ep.scenario,
        "ability": ep.ability,
        "seed": ep.seed,
        "route_m": round(progress.length, 2),
        "time_limit_s": limit,
        "rc": rc,
        "infractions": [i.kind for i in infractions],
        "infraction_details": [f"{i.kind} at {i.t:.1f} s: {i.detail}" for i in infractions],
        "penalty": score["penalty"],
        "ds": score["ds"],
        "success": score["success"],
        "efficiency": efficiency_pct(np.array(log.speed), np.array(log.surrounding)),
        "comfort": comfort_score(np.array(log.x), np.array(log.y), np.array(log.yaw)),
        "end": end,
        "steps": step,
        "sim_s": round(step * dt, 3),
        "distance_m": round(float(np.sum(np.hypot(np.diff(log.x), np.diff(log.y)))), 2),
        "mean_speed": float(np.mean(log.speed)) if log.speed else 0.0,
        "max_route_distance_m": round(max_dist, 3),
        "wall_s": wall,
        "planner_s": planner_s,
        "model_s": model_s,
        "destination": scene.destination,
    }
    name = f"{_safe(drv.name)}_{ep.scenario}_{ep.index:04d}"
    if task.record_dir is not None:
        result["record"] = f"{name}.mcap"
        _write_record(Path(task.record_dir) / f"{name}.mcap", msgs, ep, drv, result)
    if task.video_dir is not None and frames:
        from anchortools.drive.video import write_video

        result["video"] = write_video(Path(task.video_dir) / name, frames, fps=LOG_HZ / 2)
    if task.probe_spec is not None:
        result["rows"] = rows
    return result


def _live_frames(planner: Any, task: Task, plan_every: int, log_every: int
                 ) -> tuple[Any, int]:
    """The episode's :class:`~anchortools.drive.inputs.LiveFrames` (None unless a vision run
    drives, or the probe rows ask for frames) and every how many simulator steps to render:
    every step a row is built at (its frame) or that a later row's history will need (``t0``
    minus whole camera periods), so every history frame is the one at its exact time."""
    from anchortools.drive.inputs import LiveFrames

    if planner is not None and planner.image_spec is not None:
        camera, image_spec = planner.camera, planner.image_spec
        history, hz, row_every = planner.history_frames, planner.camera_hz, plan_every
    elif planner is None and task.probe_spec is not None and task.probe_camera is not None:
        camera, image_spec, history, hz = task.probe_camera
        row_every = log_every
    else:
        return None, 0
    cam_steps = SIM_HZ / float(hz)
    if abs(cam_steps - round(cam_steps)) > 1e-9 or round(cam_steps) < 1:
        raise ValueError(f"the camera rate {hz:g} Hz is not a whole number of simulator steps "
                         f"(1/{SIM_HZ} s)")
    period_ns = round(cam_steps) * (1_000_000_000 // SIM_HZ)
    every = math.gcd(row_every, round(cam_steps)) if history else row_every
    return LiveFrames(camera, image_spec, int(history), period_ns), every


def _with_frames(row: Any, frames: Any) -> Any:
    """The row with its camera frames (``image``, ``image_valid``) when there is a camera."""
    if frames is not None:
        row.image, row.image_valid = frames.window(row.t0_ns)
    return row


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "-" for c in name)


def _path_msg(rec: Any, t_ns: int, world: np.ndarray) -> dict[str, Any]:
    from anchortools.sim.recorder import yaw_quaternion

    header = {"stamp": {"sec": t_ns // 1_000_000_000, "nanosec": t_ns % 1_000_000_000},
              "frame_id": rec.frame_id}
    d = np.diff(np.vstack([world, world[-1:] + (world[-1:] - world[-2:-1])]), axis=0)
    poses = [{"header": header,
              "pose": {"position": {"x": float(p[0]), "y": float(p[1]), "z": 0.0},
                       "orientation": yaw_quaternion(math.atan2(v[1], v[0]))}}
             for p, v in zip(world, d, strict=True)]
    return {"header": header, "poses": poses}


#: Topics of a recorded drive episode beyond simulate's.
PLAN_TOPICS = {"/plan": "nav_msgs/msg/Path", "/plan/anchor": "std_msgs/msg/Int32"}


def _write_record(path: Path, msgs: list[Any], ep: Episode, drv: DriverSpec,
                  result: dict[str, Any]) -> None:
    from anchortools.sim.mcap_writer import TOPICS, write_mcap

    msgs.sort(key=lambda m: m.t_ns)
    meta = {"scenario": ep.scenario, "seed": ep.seed, "driver": drv.name,
            "duration": result["sim_s"], "destination": result["destination"],
            "frame": "map (x, y up = -y_sim, yaw = -heading_sim)", "t0_ns": ep.t0_ns,
            "episode": asdict(ep)}
    write_mcap(path, msgs, meta, topics={**TOPICS, **PLAN_TOPICS})


def _frame(scene: Any, plan: dict[str, Any] | None, route: np.ndarray) -> Any:
    from anchortools.drive.video import draw_frame

    return draw_frame(scene, plan, route)
