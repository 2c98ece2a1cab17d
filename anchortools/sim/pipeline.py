"""``simulate``: expert driving episodes from highway-env, one ROS2 MCAP log per episode.

One episode is one unit of work: :func:`simulate_episode` (a plain, picklable function of an
:class:`EpisodeSpec` and a folder) can be mapped with a process pool, Ray or Dask;
:func:`simulate` plans the episodes from a seed, runs them (``workers`` processes), and writes
the output folder atomically with its ``manifest.json`` (kind ``sim_logs``).

The simulator is stepped directly (``road.act(); road.step(dt)``, the environment's own inner
loop) at ``sim_hz``, logged at ``log_hz``; frames are rendered only for ``camera``. Time in the
logs is simulated time from a fixed epoch (no wall clock), so a seed always gives the same
bytes.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Iterator
from concurrent.futures import Executor, as_completed
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from anchortools.errors import AnchortoolsError, InputError
from anchortools.sim.camera import CAMERA_VIEWS, CameraSpec
from anchortools.sim.catalog import ABILITY, PRESETS, SCENARIOS
from anchortools.store import OutputDir, write_manifest
from anchortools.workers import process_pool

__all__ = [
    "CAMERA_VIEWS",
    "DRIVERS",
    "EPOCH_NS",
    "PRESETS",
    "SCENARIO_CHOICES",
    "EpisodeSpec",
    "SimDependencyError",
    "camera_every",
    "episode_seeds",
    "plan_episodes",
    "require_simulator",
    "simulate",
    "simulate_episode",
]

#: Scenario names accepted by :func:`simulate` (``all`` = round robin over every scenario).
SCENARIO_CHOICES = (*SCENARIOS, "all")
_SCENARIOS = SCENARIOS

#: Ego drivers (see :mod:`anchortools.sim.expert`).
DRIVERS = ("expert", "idm", "reckless")

#: Time of the first episode's start (2023-11-14T22:13:20Z); episode i starts i hours later.
EPOCH_NS = 1_700_000_000 * 1_000_000_000
_EPISODE_SPACING_NS = 3600 * 1_000_000_000

_INSTALL_HINT = "pip install 'anchortools[sim]' (highway-env==1.12.1 with pygame-ce)"


class SimDependencyError(AnchortoolsError):
    """The optional simulator (the ``sim`` extra) is not installed."""


def require_simulator() -> dict[str, str]:
    """Import highway-env headless; the versions of the simulator stack.

    Raises:
        SimDependencyError: highway-env (or pygame) is missing.
    """
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    try:
        import gymnasium
        import highway_env  # noqa: F401
        import pygame
    except ImportError as err:
        raise SimDependencyError(
            f"simulate needs the optional simulator ({err.name or err} is missing): "
            f"{_INSTALL_HINT}"
        ) from None
    from importlib.metadata import PackageNotFoundError, version

    def ver(dist: str) -> str:
        try:
            return version(dist)
        except PackageNotFoundError:
            return "unknown"

    return {"highway-env": ver("highway-env"), "gymnasium": gymnasium.__version__,
            "pygame": pygame.version.ver}


@dataclass(frozen=True)
class EpisodeSpec:
    """Everything that determines one episode (and so its bytes).

    Attributes:
        index: the episode's number in its run (sets its start time).
        scenario: one of :data:`anchortools.sim.catalog.SCENARIOS`.
        seed: the episode's own seed.
        file: the MCAP file name to write.
        variant: the scenario's turn / exit / side (``build_scene``'s ``variant``);
            :func:`plan_episodes` numbers each scenario's episodes 0, 1, 2, ...
        run_seed: the seed of the run the episode belongs to (recorded, not used).
        duration: seconds to simulate (less if the ego reaches the end of its route).
        camera: also log camera frames (:func:`anchortools.sim.camera.render_camera`, PNG) on
            ``/camera/front/compressed``.
        camera_view: the camera's view, ``ego`` (ego-centred, heading up; the default
            :class:`~anchortools.sim.camera.CameraSpec`) or ``world`` (highway-env's own).
        driver: ``expert``, ``idm`` (highway-env's plain IDMVehicle) or ``reckless``.
        log_hz / sim_hz / camera_hz: logging, simulation and camera rates (``sim_hz`` must be a
            multiple of ``log_hz``, and the camera period a whole number of logged steps). The
            camera's first frame is at the episode's first pose, where the dataset's t0 grid
            starts: at the default 2 Hz every t0 of the default 0.5 s stride has its frame.
        sensor_range: road users within this distance of the ego are logged (m).
    """

    index: int
    scenario: str
    seed: int
    file: str
    variant: int = 0
    run_seed: int | None = None
    duration: float = 40.0
    camera: bool = False
    camera_view: str = "ego"
    driver: str = "expert"
    log_hz: int = 10
    sim_hz: int = 10
    camera_hz: float = 2.0
    sensor_range: float = 100.0

    @property
    def t0_ns(self) -> int:
        return EPOCH_NS + self.index * _EPISODE_SPACING_NS

    @property
    def camera_spec(self) -> CameraSpec:
        """The :class:`~anchortools.sim.camera.CameraSpec` of the frames (``camera``)."""
        return CameraSpec(view=self.camera_view)


def plan_episodes(scenario: str, episodes: int, seed: int, **options: Any) -> list[EpisodeSpec]:
    """The episodes of a run: scenario (round robin for ``all``), seed, variant and file of each.

    Episode ``i``'s seed depends on ``(seed, i)`` only; its variant is the number of earlier
    episodes of the same scenario in the run, so turns, exits and sides come in equal shares.
    """
    specs = []
    seen: dict[str, int] = {}
    for i in range(episodes):
        name = _SCENARIOS[i % len(_SCENARIOS)] if scenario == "all" else scenario
        ep_seed = int(np.random.SeedSequence([seed, i]).generate_state(1)[0])
        variant = seen.get(name, 0)
        seen[name] = variant + 1
        specs.append(EpisodeSpec(index=i, scenario=name, seed=ep_seed, variant=variant,
                                 run_seed=seed, file=f"{name}_seed{seed}_{i:04d}.mcap",
                                 **options))
    return specs


def episode_seeds(manifest: dict[str, Any]) -> set[int]:
    """The episode seeds of a ``sim_logs`` manifest (written and dropped): the seeds a model
    trained on these logs has seen, which a closed-loop evaluation must not reuse."""
    return {int(e["seed"]) for e in manifest.get("episodes", [])}


def camera_every(sim_hz: int, log_hz: int, camera_hz: float) -> int:
    """Simulator steps between camera frames.

    Raises:
        ValueError: the camera period is not a whole number of logged steps (a frame would
            fall between logged states).
    """
    if not (math.isfinite(camera_hz) and camera_hz > 0):
        raise ValueError(f"camera_hz must be positive, got {camera_hz}")
    steps = sim_hz / camera_hz
    log_every = sim_hz // log_hz
    if abs(steps - round(steps)) > 1e-9 or round(steps) % log_every:
        raise ValueError(f"camera_hz {camera_hz:g}: the camera period is not a whole number of "
                         f"logged steps (log_hz {log_hz}, sim_hz {sim_hz})")
    return round(steps)


def _goal_reached(ego: Any) -> bool:
    """At the end of the last lane of the network along the ego's way."""
    net = ego.road.network
    _from, _to, _ = ego.lane_index
    if net.graph.get(_to):
        return False
    return ego.lane.local_coordinates(ego.position)[0] >= ego.lane.length - 1.0


def _crash_reason(ego: Any, road: Any, rec: Any, t: float) -> str:
    others = [o for o in road.vehicles + road.objects if o is not ego]
    if not others:
        return f"ego crashed at t={t:.1f} s"
    near = min(others, key=lambda o: float(np.hypot(*(o.position - ego.position))))
    from anchortools.sim.recorder import category_of

    return (f"ego collided with {category_of(near)} {rec.id_of(near)} at t={t:.1f} s, "
            f"{ego.speed:.1f} m/s")


def _run(spec: EpisodeSpec) -> tuple[list[Any], dict[str, Any]]:
    """Simulate one episode; its messages and facts (``dropped`` set when the ego failed)."""
    require_simulator()
    from anchortools.sim.camera import render_camera
    from anchortools.sim.mcap_writer import Message
    from anchortools.sim.recorder import Recorder
    from anchortools.sim.scenarios import build_scene

    if spec.sim_hz % spec.log_hz:
        raise ValueError(f"sim_hz {spec.sim_hz} is not a multiple of log_hz {spec.log_hz}")
    cam_every = camera_every(spec.sim_hz, spec.log_hz, spec.camera_hz) if spec.camera else 0
    cam_spec = spec.camera_spec
    scene = build_scene(spec.scenario, spec.seed, spec.driver, render=spec.camera,
                        variant=spec.variant)
    road, ego = scene.road, scene.ego
    rec = Recorder(sensor_range=spec.sensor_range)
    step_ns = 1_000_000_000 // spec.sim_hz
    log_every = spec.sim_hz // spec.log_hz
    n_steps = round(spec.duration * spec.sim_hz)
    dt = 1.0 / spec.sim_hz
    t0 = spec.t0_ns

    pts, heads = scene.route(spec.duration * 40.0)
    msgs: list[Any] = [Message("/route", t0, rec.path(t0, pts, heads))]

    def log(step: int) -> None:
        t = t0 + step * step_ns
        if step % log_every == 0:
            msgs.append(Message("/ego/odom", t, rec.odometry(t, ego)))
            msgs.append(Message("/perception/objects", t,
                                rec.detections(t, ego, road.vehicles + road.objects)))
        if spec.camera and step % cam_every == 0:
            msgs.append(Message("/camera/front/compressed", t,
                                rec.image(t, render_camera(scene, cam_spec))))

    facts: dict[str, Any] = {"dropped": None, "end": "duration"}
    log(0)
    offroad = 0
    yield_steps = 0
    lane_changes = 0
    last_target = ego.target_lane_index
    dist = 0.0
    t_wall = time.perf_counter()
    step = 0
    for step in range(1, n_steps + 1):
        if scene.tick is not None and (step - 1) % spec.sim_hz == 0:
            scene.tick((step - 1) * dt)
        before = ego.position.copy()
        road.act()
        road.step(dt)
        dist += float(np.hypot(*(ego.position - before)))
        if ego.crashed:
            facts["dropped"] = _crash_reason(ego, road, rec, step * dt)
            facts["end"] = "crash"
            break
        offroad = 0 if ego.on_road else offroad + 1
        if offroad > spec.sim_hz:
            facts["dropped"] = f"ego left the road at t={step * dt:.1f} s"
            facts["end"] = "offroad"
            break
        if getattr(ego, "yielding_to", None) is not None:
            yield_steps += 1
        tl = ego.target_lane_index
        if tl[:2] == last_target[:2] and tl[2] != last_target[2]:
            lane_changes += 1
        last_target = tl
        log(step)
        if _goal_reached(ego):
            facts["end"] = "goal"
            break
    wall = time.perf_counter() - t_wall
    if spec.camera:
        scene.env.close()
    sim_s = step * dt
    facts.update({
        "sim_steps": step, "sim_s": round(sim_s, 3), "wall_s": round(wall, 3),
        "steps_per_s": round(step / wall, 1) if wall > 0 else None,
        "logged_s": round((step - step % log_every) * dt, 3),
        "distance_m": round(dist, 1), "mean_speed": round(dist / sim_s, 2) if sim_s else 0.0,
        "lane_changes": lane_changes, "yield_share": round(yield_steps / max(step, 1), 3),
        "destination": scene.destination, **scene.info,
    })
    return msgs, facts


def simulate_episode(spec: EpisodeSpec, out_dir: str | Path) -> dict[str, Any]:
    """Simulate one episode and write ``out_dir/spec.file`` unless it was dropped.

    Returns the episode's manifest entry: the spec, ``status`` (``written`` or ``dropped``),
    ``reason`` for a drop, message counts and driving facts (distance, lane changes, share of
    time spent yielding, speed of the simulation).
    """
    from anchortools.sim.mcap_writer import write_mcap

    msgs, facts = _run(spec)
    entry: dict[str, Any] = {**asdict(spec), "t0_ns": spec.t0_ns}
    dropped = facts.pop("dropped")
    if dropped:
        entry.update(status="dropped", reason=dropped, **facts)
        return entry
    meta = {"scenario": spec.scenario, "seed": spec.seed, "run_seed": spec.run_seed,
            "episode_index": spec.index, "variant": spec.variant,
            "ability": ABILITY[spec.scenario], "driver": spec.driver,
            "duration": spec.duration, "destination": facts["destination"],
            "time_limit_s": facts.get("time_limit_s"), "goal": facts.get("goal"),
            "frame": "map (x, y up = -y_sim, yaw = -heading_sim)", "t0_ns": spec.t0_ns}
    if spec.camera:
        meta["camera"] = json.dumps(_camera_record(spec), sort_keys=True)
    counts = write_mcap(Path(out_dir) / spec.file, msgs, meta)
    entry.update(status="written", messages=counts, **facts)
    return entry


def _execute(
    specs: list[EpisodeSpec], folder: Path, workers: int, executor: Executor | None = None
) -> Iterator[dict[str, Any]]:
    if executor is None and (workers <= 1 or len(specs) <= 1):
        for spec in specs:
            yield simulate_episode(spec, folder)
        return
    own = executor is None
    pool = executor or process_pool(min(workers, len(specs)))
    try:
        futures = [pool.submit(simulate_episode, spec, folder) for spec in specs]
        for fut in as_completed(futures):
            yield fut.result()
    finally:
        if own:
            pool.shutdown(wait=True, cancel_futures=True)


#: Longest episode ``simulate`` accepts (seconds; one day).
MAX_DURATION_S = 86400.0


def simulate(
    out: str | Path,
    scenario: str = "all",
    episodes: int | None = None,
    seed: int = 0,
    *,
    workers: int = 1,
    camera: bool = False,
    camera_view: str = "ego",
    duration: float | None = None,
    preset: str | None = None,
    driver: str = "expert",
    overwrite: bool = False,
    progress: bool = True,
    executor: Executor | None = None,
    **spec_options: Any,
) -> dict[str, Any]:
    """Simulate ``episodes`` expert episodes into folder ``out`` (one MCAP per episode).

    Args:
        out: output folder (written atomically; ``manifest.json`` kind ``sim_logs``).
        scenario: one of :data:`SCENARIO_CHOICES` (``all``: round robin over every scenario).
        episodes: episodes to simulate (crashed ones are dropped, not replaced); default: the
            preset's, else 4.
        seed: run seed; episode i's seed is derived from (seed, i).
        workers: processes (one episode each at a time).
        camera: log camera frames (PNG, ``camera_hz`` = 2 Hz) on ``/camera/front/compressed``.
        camera_view: ``ego`` (ego-centred, heading up) or ``world`` (highway-env's own view);
            see :mod:`anchortools.sim.camera`. The camera's spec is recorded in the manifest's
            ``parameters.camera_spec`` and in each log's metadata (``camera``).
        duration: seconds per episode; default: the preset's, else 40.
        preset: a named corpus size from :data:`PRESETS` (``quickstart``, ``ablation``);
            explicit ``episodes`` / ``duration`` win over it.
        driver: ``expert`` (default), ``idm`` (highway-env's plain IDM ego) or ``reckless``.
        overwrite: replace an existing ``out``.
        progress: a progress bar on stderr (lines off a terminal, :mod:`anchortools.progress`).
        executor: run the episodes on this ``concurrent.futures.Executor`` instead of a local
            process pool (e.g. a Dask cluster's ``Client.get_executor()``; the workers must
            see ``out``'s parent folder, as on a shared file system).
        **spec_options: other :class:`EpisodeSpec` fields (``log_hz``, ``sim_hz``, ...).

    Returns:
        The run summary (also in the manifest).

    Raises:
        InputError: bad parameters, or ``out`` exists and ``overwrite`` is false.
        SimDependencyError: highway-env is not installed.
    """
    out = Path(out)
    if preset is not None and preset not in PRESETS:
        raise InputError(out, f"unknown preset {preset!r} (one of {', '.join(PRESETS)})")
    size = PRESETS.get(preset or "", {})
    episodes = int(episodes if episodes is not None else size.get("episodes", 4))
    duration = float(duration if duration is not None else size.get("duration", 40.0))
    if scenario not in SCENARIO_CHOICES:
        choices = ", ".join(SCENARIO_CHOICES)
        raise InputError(out, f"unknown scenario {scenario!r} (one of {choices})")
    if episodes < 1:
        raise InputError(out, f"episodes must be at least 1, got {episodes}")
    if not duration > 0:
        raise InputError(out, f"duration must be positive, got {duration}")
    if not np.isfinite(duration) or duration > MAX_DURATION_S:
        raise InputError(
            out, f"duration must be finite and at most {MAX_DURATION_S:g} s, got {duration}"
        )
    if workers < 1:
        raise InputError(out, f"workers must be at least 1, got {workers}")
    if driver not in DRIVERS:
        raise InputError(out, f"unknown driver {driver!r} (one of {', '.join(DRIVERS)})")
    if camera_view not in CAMERA_VIEWS:
        raise InputError(out, f"unknown camera view {camera_view!r} (one of "
                              f"{', '.join(CAMERA_VIEWS)})")
    versions = require_simulator()
    specs = plan_episodes(scenario, episodes, seed, duration=float(duration), camera=camera,
                          camera_view=camera_view, driver=driver, **spec_options)
    first = specs[0]
    if camera:
        try:
            camera_every(first.sim_hz, first.log_hz, first.camera_hz)
        except ValueError as err:
            raise InputError(out, str(err)) from None
    from anchortools.progress import progress_bar

    t_start = time.perf_counter()
    results: list[dict[str, Any]] = []
    with OutputDir(out, overwrite=overwrite, kind="sim_logs") as tmp:
        bar = progress_bar(total=len(specs), desc="simulate", unit="episode", enabled=progress)
        for entry in _execute(specs, tmp, workers, executor):
            results.append(entry)
            bar.update(1)
            bar.set_postfix(dropped=sum(r["status"] == "dropped" for r in results))
        bar.close()
        wall = time.perf_counter() - t_start
        results.sort(key=lambda r: r["index"])
        summary = _summary(out, results, wall, workers)
        warnings = []
        if summary["counts"]["written"] == 0:
            warnings.append("every episode was dropped: no log written")
        write_manifest(
            tmp, "sim_logs",
            parameters={"scenario": scenario, "episodes": episodes, "seed": seed,
                        "preset": preset,
                        "workers": workers, "camera": camera,
                        "camera_spec": _camera_record(first) if camera else None,
                        "duration": float(duration),
                        "driver": driver, **{k: v for k, v in asdict(specs[0]).items()
                                             if k in ("log_hz", "sim_hz", "camera_hz",
                                                      "sensor_range")}},
            inputs=[],
            simulator=versions,
            topics=_topics(camera),
            counts=summary["counts"],
            scenarios=summary["scenarios"],
            dropped=summary["dropped"],
            speed=summary["speed"],
            episodes=results,
            warnings=warnings,
        )
    summary["warnings"] = warnings
    return summary


def _camera_record(spec: EpisodeSpec) -> dict[str, Any]:
    """The camera as the logs record it: the :class:`~anchortools.sim.camera.CameraSpec`,
    its rate and the encoding of the frames."""
    return {**spec.camera_spec.as_dict(), "hz": spec.camera_hz, "format": "png"}


def _topics(camera: bool) -> dict[str, str]:
    from anchortools.sim.mcap_writer import TOPICS

    return {t: ty for t, ty in TOPICS.items() if camera or not t.startswith("/camera")}


def _summary(out: Path, results: list[dict[str, Any]], wall: float, workers: int) -> dict[str, Any]:
    written = [r for r in results if r["status"] == "written"]
    dropped = [r for r in results if r["status"] == "dropped"]
    per: dict[str, dict[str, Any]] = {}
    for r in results:
        s = per.setdefault(r["scenario"], {"episodes": 0, "written": 0, "dropped": 0,
                                           "logged_s": 0.0})
        s["episodes"] += 1
        s["written" if r["status"] == "written" else "dropped"] += 1
        if r["status"] == "written":
            s["logged_s"] = round(s["logged_s"] + r["logged_s"], 3)
    steps = sum(r["sim_steps"] for r in results)
    sim_wall = sum(r["wall_s"] for r in results)
    return {
        "out": str(out.absolute()),
        "counts": {"requested": len(results), "written": len(written),
                   "dropped": len(dropped),
                   "logged_s": round(sum(r["logged_s"] for r in written), 3)},
        "scenarios": per,
        "dropped": [{"file": r["file"], "scenario": r["scenario"], "seed": r["seed"],
                     "reason": r["reason"]} for r in dropped],
        "speed": {"sim_steps_per_s": round(steps / sim_wall, 1) if sim_wall else None,
                  "wall_s": round(wall, 3), "workers": workers,
                  "episodes_per_min": round(60.0 * len(results) / wall, 2) if wall else None},
        "files": [r["file"] for r in written],
    }

