"""The scenario catalogue: names, the ability each exercises, time limits, goals, corpus sizes.

Plain data (no simulator import), shared by ``simulate`` and the closed-loop ``drive``; the
builders are in :mod:`anchortools.sim.scenarios`.
"""

from __future__ import annotations

__all__ = ["ABILITIES", "ABILITY", "GOAL_M", "PRESETS", "SCENARIOS", "TIME_LIMIT_S", "VARIANTS"]

#: Scenario names, in the round-robin order of ``all``.
SCENARIOS = ("highway", "merge", "roundabout", "intersection", "emergency_brake", "cut_in",
             "overtaking", "merging", "give_way")

#: Bench2Drive's five abilities (``../shared/notes/simlingo.md`` §4) and ``Normal`` (plain
#: driving, which Bench2Drive does not score as an ability).
ABILITIES = ("Merging", "Overtaking", "Emergency_Brake", "Give_Way", "Traffic_Signs", "Normal")

#: Scenario -> the ability its episodes are scored under (docs/simulate.md has the table).
ABILITY = {
    "highway": "Normal",
    "merge": "Merging",
    "roundabout": "Merging",
    "intersection": "Traffic_Signs",
    "emergency_brake": "Emergency_Brake",
    "cut_in": "Emergency_Brake",
    "overtaking": "Overtaking",
    "merging": "Merging",
    "give_way": "Give_Way",
}

#: Scenario -> seconds an episode may take to reach its goal (the expert needs about half).
TIME_LIMIT_S = {
    "highway": 60.0, "merge": 60.0, "roundabout": 80.0, "intersection": 70.0,
    "emergency_brake": 70.0, "cut_in": 60.0, "overtaking": 70.0, "merging": 60.0,
    "give_way": 80.0,
}

#: Scenario -> route length (m) to the goal (or the route's end where it is shorter).
GOAL_M = {
    "highway": 800.0, "merge": 700.0, "roundabout": 300.0, "intersection": 300.0,
    "emergency_brake": 700.0, "cut_in": 700.0, "overtaking": 800.0, "merging": 700.0,
    "give_way": 300.0,
}

#: Scenario -> number of variants (turn, exit, side, junction) its ``variant`` cycles through.
VARIANTS = {"highway": 1, "merge": 1, "roundabout": 4, "intersection": 3, "emergency_brake": 1,
            "cut_in": 2, "overtaking": 1, "merging": 1, "give_way": 6}

#: Named corpus sizes for ``simulate --preset``: episodes and seconds per episode (``all``
#: scenarios, round robin). ``quickstart`` is pipelines/quickstart.sh's default; ``ablation``
#: gives >= 20,000 train windows after normalize's 70 % train split (docs/simulate.md).
PRESETS = {
    "quickstart": {"episodes": 48, "duration": 40.0},
    "ablation": {"episodes": 324, "duration": 60.0},
}
