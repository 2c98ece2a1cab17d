"""The scenarios: a highway-env road each, set up for long expert episodes, with a route, a goal,
a time limit and the Bench2Drive ability it exercises.

Every scenario builds its road with the environment's own ``reset`` (so the road geometry and
the initial traffic are highway-env's), then changes what an expert log needs: longer exits,
traffic that keeps coming, a random ego start and destination, the scripted road users of its
critical event, and the expert in place of the agent's vehicle. :func:`build_scene` returns a
:class:`~anchortools.sim.scene.Scene` whose ``tick`` hook runs the scenario's own per-second
traffic logic (spawning, clearing) while the caller steps the road; ``scene.route(length)`` is
the route and ``scene.info`` holds ``ability``, ``time_limit_s``, ``route_length_m`` and
``goal``. The builders live in :mod:`anchortools.sim.straight_roads` and
:mod:`anchortools.sim.junctions`.

Importing this module imports highway-env (the ``sim`` extra).
"""

from __future__ import annotations

import numpy as np
from highway_env.vehicle.behavior import IDMVehicle

from anchortools.sim import junctions, straight_roads
from anchortools.sim.catalog import (
    ABILITIES,
    ABILITY,
    GOAL_M,
    PRESETS,
    SCENARIOS,
    TIME_LIMIT_S,
    VARIANTS,
)
from anchortools.sim.scene import Scene, route_points

__all__ = [
    "ABILITIES",
    "ABILITY",
    "GOAL_M",
    "PRESETS",
    "SCENARIOS",
    "TIME_LIMIT_S",
    "VARIANTS",
    "Scene",
    "build_scene",
    "render_frame",
    "route_points",
]

_BUILDERS = {
    "highway": straight_roads.highway,
    "merge": junctions.merge,
    "roundabout": junctions.roundabout,
    "intersection": junctions.intersection,
    "emergency_brake": straight_roads.emergency_brake,
    "cut_in": straight_roads.cut_in,
    "overtaking": straight_roads.overtaking,
    "merging": junctions.merging,
    "give_way": junctions.give_way,
}

# highway-env's intersection sets these on the IDMVehicle class itself (for every later road in
# the process): each scene starts from the values they had at import, so an episode does not
# depend on the ones a process ran before it.
_IDM_CLASS_DEFAULTS = {k: getattr(IDMVehicle, k)
                       for k in ("DISTANCE_WANTED", "COMFORT_ACC_MAX", "COMFORT_ACC_MIN")}


def build_scene(name: str, seed: int, driver: str = "expert", render: bool = False, *,
                variant: int | None = None) -> Scene:
    """Build scenario ``name`` for one episode.

    Args:
        name: one of :data:`SCENARIOS`.
        seed: the episode's seed (highway-env's reset and every choice made here).
        driver: the ego driver (``expert``, ``idm`` or ``reckless``).
        render: create the environment with ``render_mode="rgb_array"`` for camera frames.
        variant: which turn / exit / side / junction (cycles through :data:`VARIANTS`);
            default: derived from ``seed``. ``simulate`` numbers each scenario's episodes so
            that a corpus has every variant in equal shares.
    """
    if name not in _BUILDERS:
        raise ValueError(f"unknown scenario {name!r} (choose from {', '.join(SCENARIOS)})")
    for k, v in _IDM_CLASS_DEFAULTS.items():
        setattr(IDMVehicle, k, v)
    if variant is None:
        variant = int(seed) % VARIANTS[name]
    rng = np.random.default_rng([seed, 0])
    scene = _BUILDERS[name](seed, driver, render, rng, int(variant))
    scene.set_goal(ABILITY[name], TIME_LIMIT_S[name], GOAL_M[name])
    return scene


def render_frame(scene: Scene) -> np.ndarray:
    """The scene drawn by highway-env's viewer, centred on the ego, as (H, W, 3) uint8.

    highway-env's viewer switches itself off when ``SDL_VIDEODRIVER=dummy`` (headless); it
    draws on an off-screen surface all the same, so it is switched back on here.
    """
    from highway_env.envs.common.graphics import EnvViewer

    env = scene.env
    if env.viewer is None:
        env.viewer = EnvViewer(env)
    env.viewer.enabled = True
    env.viewer.observer_vehicle = scene.ego
    env.viewer.display()
    return env.viewer.get_image()
