"""Where an ablation grid's time went, run by run, read from what each stage recorded.

Usage: python pipelines/grid_times.py OUT > OUT/compare/times.md

For every run of ``OUT/runs`` (``ablations.sh``'s layout): the seconds of its stage-1 and stage-2
epochs (a stage 1 taken from another run with ``--stage1-from`` costs this run nothing and is
named), its last ``train`` call (``wall_s.this_invocation`` of the run's manifest: the epochs it
ran plus loading, the stage-2 cache, calibration and saving), ``eval`` (its manifest's
``wall_s``) and ``drive`` (the episodes' own seconds in ``metrics.json``). A run's total takes
the larger of its epochs and its last call (a resumed run's earlier calls record only their
epochs), plus eval and drive. The sum is the grid's lane time: with ``--workers N``
the runs share the machine's cores, so it exceeds the wall time (``OUT/compare/wall.txt``)
roughly N-fold. Every number comes from the files; nothing is typed by hand.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any


def _json(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _drive_s(report: Path, driver: str) -> float | None:
    m = _json(report / "metrics.json")
    if not m:
        return None
    d = m.get("drivers", {}).get(driver)
    if d is None:
        return None
    return float(d["speed"]["wall_s"])


def _train_s(manifest: dict[str, Any]) -> float | None:
    """The seconds of the run's last ``train`` call (loading, the epochs it ran, the stage-2
    cache, calibration, saving; a resumed run's earlier calls are not recorded)."""
    wall = manifest.get("wall_s")
    if not isinstance(wall, dict) or wall.get("this_invocation") is None:
        return None
    return float(wall["this_invocation"])


def run_times(out: Path) -> list[dict[str, Any]]:
    """One record per trained run of ``out/runs``, in name order."""
    rows = []
    for manifest in sorted((out / "runs").glob("*/manifest.json")):
        run = manifest.parent
        m = _json(manifest)
        if not m or m.get("kind") != "run":
            continue
        epochs = m.get("epochs", [])
        own1 = [e for e in epochs if e.get("stage") == 1 and "from_run" not in e]
        shared = sorted({Path(e["from_run"]).name for e in epochs if "from_run" in e})
        ev = _json(Path(f"{run}.eval") / "manifest.json")
        rows.append({
            "run": run.name,
            "complete": bool(m.get("complete")),
            "stage1_s": sum(float(e["wall_s"]) for e in own1),
            "stage1_from": shared[0] if shared else None,
            "stage2_s": sum(float(e["wall_s"]) for e in epochs if e.get("stage") == 2),
            "train_s": _train_s(m),
            "eval_s": float(ev["wall_s"]) if ev and ev.get("wall_s") is not None else None,
            "drive_s": _drive_s(Path(f"{run}.drive"), run.name),
        })
    return rows


def _s(v: float | None) -> str:
    return "–" if v is None else f"{v:,.0f}"


def markdown(out: Path) -> str:
    rows = run_times(out)
    lines = ["| run | stage 1 (s) | stage 2 (s) | last train call (s) | eval (s) | drive (s) | "
             "run total (s) |", "|---|---:|---:|---:|---:|---:|---:|"]
    total = 0.0
    for r in rows:
        s1 = f"from {r['stage1_from']}" if r["stage1_from"] else _s(r["stage1_s"])
        epochs = r["stage1_s"] + r["stage2_s"]
        parts = [max(epochs, r["train_s"] or 0.0), r["eval_s"], r["drive_s"]]
        run_total = sum(p for p in parts if p is not None)
        total += run_total
        name = r["run"] + ("" if r["complete"] else " (training not complete)")
        lines.append(f"| {name} | {s1} | {_s(r['stage2_s'])} | {_s(r['train_s'])} | "
                     f"{_s(r['eval_s'])} | {_s(r['drive_s'])} | {_s(run_total)} |")
    ref = out / "runs" / "reference.drive"
    ref_s = [s for s in (_drive_s(ref, d) for d in ("expert", "constant-velocity")) if s]
    if ref_s:
        total += sum(ref_s)
        lines.append(f"| reference drivers (expert, constant velocity) | | | | | "
                     f"{_s(sum(ref_s))} | {_s(sum(ref_s))} |")
    lines += ["", f"Lane time of the runs and reference drives: {total / 3600:.2f} h "
              f"({len(rows)} runs)."]
    wall = out / "compare" / "wall.txt"
    if wall.is_file():
        lines.append(f"The last invocation's `{wall.read_text().strip()}`.")
    return "\n".join(lines) + "\n"


def main(argv: list[str]) -> int:
    if len(argv) != 1 or not (Path(argv[0]) / "runs").is_dir():
        print("usage: python pipelines/grid_times.py OUT  (the folder ablations.sh wrote)",
              file=sys.stderr)
        return 2
    sys.stdout.write(markdown(Path(argv[0])))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
