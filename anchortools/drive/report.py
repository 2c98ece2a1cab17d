"""The ``drive`` report: per-driver aggregates, ``metrics.json``, ``summary.md``, episodes table.

``summary.md`` has the paper's Table 2 layout (DS, SR, efficiency, comfort, then the success
rate of each Bench2Drive ability and their mean), one row per driver, and the planner latency
beside it.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from anchortools.drive.episode import ABILITIES
from anchortools.drive.scoring import mean_ci, wilson_ci

__all__ = ["PROTOCOLS", "aggregate", "summary_markdown", "write_episodes", "write_report"]

PROTOCOLS = {
    "rc": "route completion: furthest projection of the ego on the route polyline / its length",
    "ds": "driving score: RC x product of the infraction coefficients (Bench2Drive)",
    "sr": "success rate: route completed (RC >= 0.99) with no infraction; 95 % Wilson interval",
    "efficiency": "ego mean speed / mean speed of vehicles within 50 m x 100 (Bench2Drive "
                  "MinimumSpeedRouteTest); > 1000 % ignored",
    "comfort": "share of 20-frame (10 Hz) segments inside Bench2Drive's six bounds after a "
               "Savitzky-Golay filter (window 7, order 2)",
    "ci95": "half-width of the 95 % Student-t interval of the mean over episodes",
    "abilities": "success rate per Bench2Drive ability over its episodes; mean over the "
                 "abilities that have episodes",
    "latency": "wall seconds per planning step: building the input row + the model "
               "(planner_step), the model alone (model)",
}


def _pct(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"median_s": None, "p95_s": None, "n": 0}
    v = np.asarray(values, np.float64)
    return {"median_s": float(np.median(v)), "p95_s": float(np.percentile(v, 95)),
            "n": len(v)}


def aggregate(results: list[dict[str, Any]]) -> dict[str, Any]:
    """Per driver: DS, SR, efficiency, comfort (mean and 95 % interval), abilities, latency."""
    out: dict[str, Any] = {}
    for name in dict.fromkeys(r["driver"] for r in results):
        rs = [r for r in results if r["driver"] == name]
        succ = [bool(r["success"]) for r in rs]
        abilities: dict[str, Any] = {}
        for ab in ABILITIES:
            sub = [bool(r["success"]) for r in rs if r["ability"] == ab]
            abilities[ab] = wilson_ci(sum(sub), len(sub))
        present = [a["rate"] for a in abilities.values() if a["n"]]
        infr = Counter(k for r in rs for k in r["infractions"])
        steps = sum(r["steps"] for r in rs)
        wall = sum(r["wall_s"] for r in rs)
        planner = [s for r in rs for s in r["planner_s"]]
        model = [s for r in rs for s in r["model_s"]]
        out[name] = {
            "planner": rs[0]["planner"],
            "episodes": len(rs),
            "ds": mean_ci(r["ds"] for r in rs),
            "rc": mean_ci(r["rc"] for r in rs),
            "sr": wilson_ci(sum(succ), len(succ)),
            "efficiency": mean_ci(r["efficiency"] for r in rs),
            "comfort": mean_ci(r["comfort"] for r in rs),
            "abilities": abilities,
            "ability_mean": float(np.mean(present)) if present else None,
            "infractions": dict(sorted(infr.items())),
            "ends": dict(sorted(Counter(r["end"] for r in rs).items())),
            "latency": {"planner_step": _pct(planner), "model": _pct(model)},
            "speed": {"sim_steps": int(steps), "wall_s": float(wall),
                      "sim_steps_per_s": float(steps / wall) if wall > 0 else None,
                      "planner_share": float(sum(planner) / wall) if wall > 0 else None},
        }
    return out


def _fmt(ci: dict[str, Any], scale: float = 1.0, digits: int = 1) -> str:
    if ci.get("mean") is None:
        return "–"
    s = f"{ci['mean'] * scale:.{digits}f}"
    if ci.get("ci95") is not None:
        s += f" ± {ci['ci95'] * scale:.{digits}f}"
    return s


def summary_markdown(metrics: dict[str, Any]) -> str:
    """The report's table (Table 2 layout) and its notes."""
    drivers = metrics["drivers"]
    head = ["Driver", "DS ↑", "SR (%) ↑", "Efficiency ↑", "Comfort ↑",
            *(a.replace("_", " ") for a in ABILITIES), "Mean", "Latency p50 / p95 (ms)"]
    lines = [
        f"# drive: {metrics['episodes']} episodes per driver "
        f"({', '.join(f'{k} {v}' for k, v in metrics['scenarios'].items())})",
        "",
        "| " + " | ".join(head) + " |",
        "|" + "|".join(["---"] + ["---:"] * (len(head) - 1)) + "|",
    ]
    for name, d in drivers.items():
        sr = d["sr"]
        srs = (f"{100 * sr['rate']:.1f} [{100 * sr['lo']:.0f}, {100 * sr['hi']:.0f}]"
               if sr["rate"] is not None else "–")
        abil = [f"{100 * d['abilities'][a]['rate']:.1f}" if d["abilities"][a]["n"] else "–"
                for a in ABILITIES]
        mean = f"{100 * d['ability_mean']:.1f}" if d["ability_mean"] is not None else "–"
        lat = d["latency"]["planner_step"]
        lats = (f"{1e3 * lat['median_s']:.1f} / {1e3 * lat['p95_s']:.1f}"
                if lat["median_s"] is not None else "–")
        lines.append("| " + " | ".join([name, _fmt(d["ds"], 100), srs,
                                        _fmt(d["efficiency"]), _fmt(d["comfort"], 100),
                                        *abil, mean, lats]) + " |")
    lines += ["", "| Driver | RC (%) | Infractions | Episode ends |", "|---|---:|---|---|"]
    for name, d in drivers.items():
        inf = ", ".join(f"{k} {v}" for k, v in d["infractions"].items()) or "none"
        ends = ", ".join(f"{k} {v}" for k, v in d["ends"].items())
        lines.append(f"| {name} | {_fmt(d['rc'], 100)} | {inf} | {ends} |")
    held = metrics["held_out"]
    lines += [
        "",
        "DS, comfort and abilities in percent; ± is the 95 % interval over episodes (SR: "
        "Wilson interval in brackets). Ability columns are success rates; – = no episode of "
        "that ability. Scored as Bench2Drive, adapted to highway-env (docs/drive.md).",
        f"Seeds: {metrics['seed']} -> {len(metrics['seeds'])} episode seeds; held out from "
        f"the runs' training data: {held['status']}.",
        "",
    ]
    return "\n".join(lines)


def write_episodes(path: Path, results: list[dict[str, Any]]) -> None:
    """``episodes.parquet``: one row per driver x episode."""
    rows = []
    for r in results:
        p = r["planner_s"]
        rows.append({
            "driver": r["driver"], "planner": r["planner"], "index": r["index"],
            "scenario": r["scenario"], "ability": r["ability"], "seed": r["seed"],
            "rc": r["rc"], "infractions": r["infractions"],
            "infraction_details": r["infraction_details"],
            "n_infractions": len(r["infractions"]), "penalty": r["penalty"], "ds": r["ds"],
            "success": r["success"], "efficiency": r["efficiency"], "comfort": r["comfort"],
            "steps": r["steps"], "sim_s": r["sim_s"], "end": r["end"],
            "distance_m": r["distance_m"], "mean_speed": r["mean_speed"], "wall_s": r["wall_s"],
            "planner_median_s": float(np.median(p)) if p else None,
            "planner_p95_s": float(np.percentile(p, 95)) if p else None,
            "record": r.get("record"), "video": r.get("video"),
        })
    schema = pa.schema([
        ("driver", pa.string()), ("planner", pa.string()), ("index", pa.int32()),
        ("scenario", pa.string()), ("ability", pa.string()), ("seed", pa.int64()),
        ("rc", pa.float64()), ("infractions", pa.list_(pa.string())),
        ("infraction_details", pa.list_(pa.string())), ("n_infractions", pa.int32()),
        ("penalty", pa.float64()), ("ds", pa.float64()), ("success", pa.bool_()),
        ("efficiency", pa.float64()), ("comfort", pa.float64()), ("steps", pa.int32()),
        ("sim_s", pa.float64()), ("end", pa.string()), ("distance_m", pa.float64()),
        ("mean_speed", pa.float64()), ("wall_s", pa.float64()),
        ("planner_median_s", pa.float64()), ("planner_p95_s", pa.float64()),
        ("record", pa.string()), ("video", pa.string()),
    ])
    pq.write_table(pa.Table.from_pylist(rows, schema=schema), path)


def write_report(folder: Path, metrics: dict[str, Any], results: list[dict[str, Any]]) -> None:
    """Write ``metrics.json``, ``summary.md`` and ``episodes.parquet`` into ``folder``."""
    (folder / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    (folder / "summary.md").write_text(summary_markdown(metrics))
    write_episodes(folder / "episodes.parquet", results)
