"""Does the planner steer toward its target points? A closed-loop probe.

Usage: python benchmarks/nav_sensitivity.py RUN [RUN ...] [--episodes 1] [--every 10]
       [--shift 1.0] [--scenarios highway,roundabout,intersection]

Each RUN drives its held-out episodes (as ``anchortools drive``). On every ``--every``-th plan
the same live row is planned again with both target points moved ``--shift`` metres to the left
and then to the right. The report gives, per run, the median over those rows of

    gain = (lateral end of the plan, left) - (right), divided by 2 x shift,

so 1.0 means the plan's end follows the target points one to one and 0 means it ignores them.
It also gives the share of episodes that ended off the road. A planner that ignores its target
points can only hold its lane by luck: nothing else in its inputs says where the lane is.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from typing import Any

import numpy as np


def probe(run: str, scenarios: list[str], episodes: int, every: int, shift: float
          ) -> dict[str, Any]:
    from anchortools.drive import planners as P
    from anchortools.drive.episode import Task, drive_episode, plan_drive_episodes

    gains: list[float] = []
    count = [0]
    base_plan = P.RunPlanner.plan

    def plan(self: Any, row: Any) -> dict[str, Any]:
        out = base_plan(self, row)
        if count[0] % every == 0:
            ends = []
            for dy in (shift, -shift):
                step = np.array([0.0, dy])
                moved = dataclasses.replace(row, target_point=row.target_point + step,
                                            target_point_next=row.target_point_next + step)
                ends.append(float(base_plan(self, moved)["trajectory"][-1, 1]))
            gains.append((ends[0] - ends[1]) / (2 * shift))
        count[0] += 1
        return out

    P.RunPlanner.plan = plan  # type: ignore[method-assign]
    ends: list[str] = []
    try:
        driver = P.DriverSpec(name="run", kind="run", run_dir=run)
        for sc in scenarios:
            for ep in plan_drive_episodes(sc, episodes, 1000):
                row = drive_episode(Task(driver, ep))
                ends.append(str(row["end"]))
    finally:
        P.RunPlanner.plan = base_plan  # type: ignore[method-assign]
    g = np.asarray(gains)
    return {"run": run, "rows": len(g), "median_gain": float(np.median(g)) if len(g) else None,
            "p90_abs_gain": float(np.quantile(abs(g), 0.9)) if len(g) else None,
            "episodes": len(ends), "off_road": sum(e == "off_road" for e in ends)}


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--episodes", type=int, default=1)
    ap.add_argument("--every", type=int, default=10)
    ap.add_argument("--shift", type=float, default=1.0)
    ap.add_argument("--scenarios", default="highway,roundabout,intersection")
    a = ap.parse_args(argv)
    print("| run | probed rows | median gain | p90 abs gain | off road |")
    print("|---|---:|---:|---:|---:|")
    for run in a.runs:
        r = probe(run, a.scenarios.split(","), a.episodes, a.every, a.shift)
        print(f"| {r['run']} | {r['rows']} | {r['median_gain']:.3f} | {r['p90_abs_gain']:.3f} | "
              f"{r['off_road']} of {r['episodes']} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
