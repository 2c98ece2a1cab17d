"""The report's Markdown summary and plots (matplotlib, Agg backend)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["METHOD_TITLES", "comparison_table", "plot_ade_hist", "plot_trajectories",
           "summary_markdown"]


def _f(v: Any, nd: int = 3) -> str:
    if v is None:
        return "–"
    return f"{v:.{nd}f}"


def _row(name: str, m: dict[str, Any], hz: list[str]) -> str:
    col = m.get("collision") or {}
    cells = [
        name, str(m["n"]), _f(m["ade"]), _f(m["fde"]),
        *[_f(m["l2_per_step"].get(h)) for h in hz],
        *[_f(m["l2_cumulative"].get(h)) for h in hz],
        _f(m.get("min_ade")), _f(m.get("min_fde")), _f(m["miss_rate"]),
        _f(m.get("anchor_top1")), _f(m.get("anchor_topm")),
        f"{_f(col.get('rate'))} ({col.get('samples_with_agents', 0)})",
        _f(m["comfort"]["pass_rate"]),
    ]
    return "| " + " | ".join(cells) + " |"


#: How the summary names each method.
METHOD_TITLES = {
    "model": "model",
    "constant_velocity": "constant velocity",
    "top1_anchor": "top-1 anchor, no DARF",
    "chosen_anchor": "DARF's chosen anchor, no residual",
    "oracle_anchor": "oracle nearest anchor (upper bound)",
}

_CMP_HEAD = ["method", "rows", "n", "ADE", "FDE", "minADE", "miss", "comfort", "comfort unfilt.",
             "collision (n agents)"]


def _cmp_row(method: str, rows: str, m: dict[str, Any]) -> str:
    col = m.get("collision") or {}
    c = m["comfort"]
    cells = [method, rows, str(m["n"]), _f(m["ade"]), _f(m["fde"]), _f(m.get("min_ade")),
             _f(m["miss_rate"]), _f(c["pass_rate"]), _f(c.get("unfiltered_pass_rate")),
             f"{_f(col.get('rate'))} ({col.get('samples_with_agents', 0)})"]
    return "| " + " | ".join(cells) + " |"


def _gt_row(rows: str, m: dict[str, Any]) -> str:
    c = m["comfort"]
    cells = ["ground truth", rows, str(m["n"]), "–", "–", "–", "–", _f(c.get("gt_pass_rate")),
             _f(c.get("gt_unfiltered_pass_rate")), "–"]
    return "| " + " | ".join(cells) + " |"


def comparison_table(groups: dict[str, dict[str, Any]],
                     rows: tuple[str, ...] = ("expert", "dream")) -> list[str]:
    """Markdown lines: every method (and the ground truth's comfort) per row group, side by
    side; ``groups`` maps a method to its ``{"all", "expert", "dream"}`` blocks."""
    lines = ["| " + " | ".join(_CMP_HEAD) + " |", "|" + "|".join("---" for _ in _CMP_HEAD) + "|"]
    for r in rows:
        for name, g in groups.items():
            if g[r]["n"]:
                lines.append(_cmp_row(METHOD_TITLES.get(name, name), r, g[r]))
        first = next(iter(groups.values()))[r]
        if first["n"]:
            lines.append(_gt_row(r, first))
    return lines


def _spread_lines(spread: dict[str, Any]) -> list[str]:
    lines = ["| rows | n | samples | sample std x | sample std y | residual std x | "
             "residual std y | ratio | sample-mean RMSE | residual RMS | gain |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, s in spread.items():
        if not s["n"]:
            continue
        ss, rs = s["sample_std"], s["residual_std"]
        lines.append("| " + " | ".join([
            name, str(s["n"]), str(s["samples"]), _f(ss["mean_x"]), _f(ss["mean_y"]),
            _f(rs["mean_x"]), _f(rs["mean_y"]), _f(s["ratio"]),
            _f(s["sample_mean_rmse"]["mean"]), _f(s["residual_rms"]["mean"]),
            _f(s.get("gain"))]) + " |")
    return lines


def summary_markdown(metrics: dict[str, Any], run_dir: Path, dataset_dir: Path) -> str:
    """Markdown summary: the baselines and the model side by side on expert and dream rows
    (and per ``nav_source``), DARF's sample spread, latency and throughput, then the model's
    per-maneuver and per-kind tables."""
    hz = list(metrics["horizons"])
    head = (
        ["", "n", "ADE", "FDE"]
        + [f"L2@{h} step" for h in hz]
        + [f"L2@{h} cum" for h in hz]
        + ["minADE", "minFDE", "miss", "top-1", "top-M", "collision (n agents)", "comfort"]
    )
    sep = "|" + "|".join("---" for _ in head) + "|"
    lines = [
        "# Open-loop evaluation",
        "",
        f"Run `{run_dir}` on `{dataset_dir}` split `{metrics.get('split')}`, "
        f"{metrics['steps']} x {metrics['dt']:g} s ({metrics['horizon_s']:g} s horizon), "
        f"{metrics.get('flow_steps')} flow steps.",
        "",
        "L2 \"step\": UniAD per-step protocol (L2 at that waypoint); \"cum\": VAD/DiffusionDrive "
        "cumulative protocol (mean L2 of all waypoints up to then). Distances in metres.",
    ]
    missing = metrics["overall"]["l2_unavailable"]
    if missing:
        lines.append(f"Not available at this horizon: L2@{', '.join(missing)}.")
    methods = metrics.get("methods") or {}
    if methods:
        lines += ["", "## Baselines and model, same rows", "",
                  "Expert rows: the target is the logged future (kind != dream); dream rows: "
                  "the instruction's rollout. The oracle looks at the answer (an upper bound, not "
                  "a baseline). Comfort: Bench2Drive's bounds after its Savitzky-Golay filter; "
                  "unfilt.: plain finite differences.", ""]
        lines += comparison_table({k: v["rows"] for k, v in methods.items()})
        navs = sorted({s for v in methods.values() for s in v.get("by_nav_source", {})})
        for src in navs:
            lines += ["", f"### Rows whose nav inputs come from: {src}", ""]
            lines += comparison_table({k: v["by_nav_source"][src] for k, v in methods.items()
                                       if src in v.get("by_nav_source", {})})
    spread = metrics.get("sample_spread")
    if spread:
        lines += ["", "## DARF sample spread (m)", "",
                  "Independent flow samples for the chosen anchor a_k, per row: their spread "
                  "(sample std) beside the spread of the true residual tau - a_k over the same "
                  "rows (residual std). gain = 1 - sample-mean RMSE / residual RMS: the share of "
                  "the anchor's error the samples' mean removes (0: none).",
                  "", *_spread_lines(spread)]
        steps = spread["all"]["sample_std"].get("x")
        if steps:
            ss, rs = spread["all"]["sample_std"], spread["all"]["residual_std"]
            lines += ["", "Per step (all rows), x / y: sample std "
                      + ", ".join(f"{a:.3f}/{b:.3f}" for a, b in zip(ss["x"], ss["y"], strict=True))
                      + "; residual std "
                      + ", ".join(f"{a:.3f}/{b:.3f}" for a, b in
                                  zip(rs["x"] or [], rs["y"] or [], strict=True)) + "."]
    table = ["| " + " | ".join(head) + " |", sep]
    lines += ["", "## Model, overall", "", *table, _row("all", metrics["overall"], hz)]
    lines += ["", "## By maneuver of the ground truth's anchor", "", *table]
    lines += [_row(k, v, hz) for k, v in metrics["by_maneuver"].items()]
    lines += ["", "## By row kind", "", *table]
    lines += [_row(k, v, hz) for k, v in metrics["by_kind"].items()]
    lines += ["", "## Comfort (share within each Bench2Drive bound)", "",
              "| bound | range | share |", "|---|---|---|"]
    comf = metrics["overall"]["comfort"]
    for name, share in comf["per_bound"].items():
        lo, hi = comf["bounds"][name]
        lines.append(f"| {name} | ({lo:g}, {hi:g}) | {_f(share)} |")
    nf = metrics.get("latency_frames", 0)
    threads = metrics.get("latency_threads")
    on = f", {threads} torch threads" if threads else ""
    lines += ["", f"## Latency per frame at batch size 1 (ms, {nf} frames after warm-up{on})", "",
              "| part | median | p95 |", "|---|---|---|"]
    for part, v in metrics["latency"].items():
        lines.append(f"| {part} | {v['median_s'] * 1e3:.3f} | {v['p95_s'] * 1e3:.3f} |")
    tp = metrics.get("throughput")
    if tp and tp.get("samples_per_s") is not None:
        lines += ["", f"Throughput at the eval batch size {tp['batch_size']}: "
                      f"{tp['samples_per_s']:.1f} samples/s ({tp['rows']} rows, "
                      f"{tp['wall_s']:.2f} s of predict calls)."]
    return "\n".join(lines) + "\n"


def plot_trajectories(
    path: Path, preds: dict[str, np.ndarray], anchors: np.ndarray, n: int = 6, dt: float = 0.25
) -> None:
    """Grid of the first ``n`` samples: ground truth, plan, the M candidates, chosen anchor and
    the constant-velocity baseline (waypoints ``dt`` apart)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = max(1, min(n, len(preds["gt"])))
    cols = min(3, n)
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 4 * rows), squeeze=False)
    for i, ax in enumerate(axes.ravel()):
        if i >= n:
            ax.axis("off")
            continue
        for c in preds["candidates"][i]:
            ax.plot(c[:, 1], c[:, 0], color="0.7", lw=0.8)
        aid = int(preds["topm_ids"][i][int(preds["chosen"][i])])
        a = anchors[aid]
        ax.plot(a[:, 1], a[:, 0], "--", color="tab:orange", label=f"anchor {aid}")
        steps = len(preds["gt"][i])
        cv_x = float(np.nan_to_num(preds["speed"][i])) * dt * (np.arange(steps) + 1)
        ax.plot(np.zeros(steps), cv_x, ":", color="tab:green", label="const. velocity")
        ax.plot(preds["gt"][i][:, 1], preds["gt"][i][:, 0], "-o", ms=3, color="k", label="gt")
        ax.plot(preds["trajectory"][i][:, 1], preds["trajectory"][i][:, 0], "-o", ms=3,
                color="tab:blue", label="plan")
        ax.set_title(str(preds["sample_id"][i])[:32], fontsize=8)
        ax.set_xlabel("y (m, left +)")
        ax.set_ylabel("x (m, forward)")
        ax.invert_xaxis()
        ax.set_aspect("equal", adjustable="datalim")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def plot_ade_hist(path: Path, ade: np.ndarray) -> None:
    """Histogram of per-sample ADE."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.hist(np.asarray(ade), bins=30, color="tab:blue")
    ax.set_xlabel("ADE (m)")
    ax.set_ylabel("samples")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
