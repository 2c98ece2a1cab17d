"""Expert driving logs from a traffic simulator (highway-env), written as ROS2 MCAP files.

The simulator is an optional extra (``pip install 'anchortools[sim]'``): importing this package
does not import it; :func:`simulate` and :func:`simulate_episode` do, and raise
:class:`SimDependencyError` with the install line when it is missing.
"""

from __future__ import annotations

from anchortools.sim.pipeline import (
    DRIVERS,
    PRESETS,
    SCENARIO_CHOICES,
    EpisodeSpec,
    SimDependencyError,
    episode_seeds,
    plan_episodes,
    simulate,
    simulate_episode,
)

__all__ = [
    "DRIVERS",
    "PRESETS",
    "SCENARIO_CHOICES",
    "EpisodeSpec",
    "SimDependencyError",
    "episode_seeds",
    "plan_episodes",
    "simulate",
    "simulate_episode",
]
