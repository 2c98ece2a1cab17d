"""The closed-loop tables of ``pipelines/vision.sh OUT`` that ``compare`` does not write: how
each driver's episodes ended, and each run's driving score against constant velocity, paired
over the episodes (bootstrap). Prints Markdown.

    python pipelines/vision_report.py OUT [--runs agents,camera,both] [--pair A:B ...]

``--pair A:B`` adds run A's driving score against run B's, paired over the episodes both drove.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from anchortools.evaluate.compare import paired_bootstrap

ENDS = ("completed", "off_road", "collision", "wrong_way")


def _line(label: str, d: dict) -> str:
    e = d["ends"]
    return (f"| {label} | " + " | ".join(str(int(e.get(k, 0))) for k in ENDS)
            + f" | {100 * d['ds']['mean']:.1f} | {100 * d['sr']['rate']:.1f} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--runs", default="agents,camera,both")
    ap.add_argument("--pair", action="append", default=[], help="A:B, two of --runs")
    args = ap.parse_args()
    runs = [r for r in args.runs.split(",") if r]
    reports = {r: args.out / "runs" / f"{r}.drive" for r in runs}
    metrics = {r: json.loads((p / "metrics.json").read_text()) for r, p in reports.items()}
    print("| driver | " + " | ".join(k.replace("_", " ") for k in ENDS) + " | DS | SR (%) |")
    print("|---|" + "---|" * (len(ENDS) + 2))
    first = metrics[runs[0]]["drivers"]
    for ref in ("constant-velocity", "expert"):
        print(_line(ref, first[ref]))
    for r in runs:
        print(_line(r, metrics[r]["drivers"][r]))
    print()
    print("| run | DS minus constant velocity, paired over episodes (95 % interval) | p |")
    print("|---|---|---|")
    for r, p in reports.items():
        print(_paired(r, _ds(p, r), _ds(p, "constant-velocity")))
    if args.pair:
        print()
        print("| a - b | DS, paired over episodes (95 % interval) | p |")
        print("|---|---|---|")
        for pair in args.pair:
            a, b = pair.split(":")
            print(_paired(f"{a} - {b}", _ds(reports[a], a), _ds(reports[b], b)))


def _ds(report: Path, driver: str) -> dict[tuple[int, int], float]:
    """A driver's driving score per episode ``(index, seed)`` in a drive report."""
    eps = pq.read_table(report / "episodes.parquet",
                        columns=["driver", "index", "seed", "ds"]).to_pylist()
    return {(e["index"], e["seed"]): e["ds"] for e in eps if e["driver"] == driver}


def _paired(label: str, a: dict[tuple[int, int], float], b: dict[tuple[int, int], float]) -> str:
    keys = sorted(set(a) & set(b))
    res = paired_bootstrap(100 * np.array([a[k] for k in keys]),
                           100 * np.array([b[k] for k in keys]))
    return f"| {label} | {res['mean']:+.1f} [{res['lo']:+.1f}, {res['hi']:+.1f}] | {res['p']:.3f} |"


if __name__ == "__main__":
    main()
