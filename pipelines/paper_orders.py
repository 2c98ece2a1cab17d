"""Whether the paper's two ablation orders appear in a `compare` of the ablation grid.

Usage: python pipelines/paper_orders.py COMPARE/metrics.json > COMPARE/orders.md

AnchorVLA's Table 3 (the decision) orders `none < query < ar` and its Table 4 (the flow)
`deterministic < full < residual`, both by Bench2Drive success rate. For each order and each
measure (closed loop: success rate, driving score; open loop: expert and instruction ADE, lower
is better) this prints the measured means in the paper's order, whether they follow it, how
many of its steps the paired tests resolve, and the paired test of each adjacent pair that
`compare` ran (`*`: its 95 % interval excludes 0). Every
number comes from the metrics file; nothing is typed by hand.
"""

from __future__ import annotations

import itertools
import json
import sys
from pathlib import Path
from typing import Any

from anchortools.evaluate.compare import resolve_variant

ORDERS = {
    "Table 3, the decision (paper SR 70.91 < 73.81 < 77.28)":
        ["none / residual", "query / residual", "ar / residual"],
    "Table 4, the flow (paper SR 70.45 < 72.73 < 77.28)":
        ["ar / deterministic", "ar / full", "ar / residual"],
}
# (label, how to read it from a variant, higher is better, paired-test key)
MEASURES: list[tuple[str, Any, bool, str | None]] = [
    ("closed-loop SR (%)", lambda v: ((v.get("closed_loop") or {}).get("sr") or {}).get("mean"),
     True, "success"),
    ("closed-loop DS", lambda v: ((v.get("closed_loop") or {}).get("ds") or {}).get("mean"),
     True, "ds"),
    ("expert ADE (m)", lambda v: v["open_loop"]["model"]["expert"]["ade"]["mean"], False,
     "expert_ade"),
    ("instruction ADE (m)", lambda v: v["open_loop"]["model"]["dream"]["ade"]["mean"], False,
     "dream_ade"),
]


def _test(tests: list[dict[str, Any]], a: str, b: str, key: str, higher: bool
          ) -> tuple[str, bool | None]:
    """``better - worse`` as the paper orders them (a is the paper's worse), from either
    direction compare ran it, and whether its interval puts it in the paper's order (excludes
    0 on the paper's side; None: not tested)."""
    for t in tests:
        for x, y, sign in ((t["a"], t["b"], 1.0), (t["b"], t["a"], -1.0)):
            if (x, y) == (b, a) and key in t:
                r = t[key]
                lo, hi = sorted((sign * r["lo"], sign * r["hi"]))
                star = "*" if lo > 0 or hi < 0 else ""
                in_order = lo > 0 if higher else hi < 0
                return f"{sign * r['mean']:+.3f} [{lo:+.3f}, {hi:+.3f}]{star}", in_order
    return "not tested", None


def _better(a: float, b: float, higher: bool) -> bool:
    """b beats a, beyond the rounding of a mean (two seeds' 61.1 % and 66.7 % / 55.6 % tie)."""
    if abs(b - a) <= 1e-9 * max(1.0, abs(a), abs(b)):
        return False
    return b > a if higher else b < a


def orders(metrics: dict[str, Any]) -> str:
    """The Markdown report of :data:`ORDERS` on a compare ``metrics.json``."""
    variants = metrics["variants"]
    tests = metrics.get("paired_tests") or []
    out: list[str] = []
    for title, paper_chain in ORDERS.items():
        out += [f"### {title}", ""]
        chain = [resolve_variant(c, variants) for c in paper_chain]
        missing = [c for c in chain if c not in variants]
        if missing:
            out += [f"not measured: no runs of {', '.join(missing)}", ""]
            continue
        out += ["| measure | " + " | ".join(chain) + " | paper's order? | resolved | "
                + " | ".join(f"{b} - {a}" for a, b in itertools.pairwise(chain))
                + " |",
                "|---" * (len(chain) + 3 + len(chain) - 1) + "|"]
        for label, get, higher, key in MEASURES:
            vals = [get(variants[c]) for c in chain]
            if any(v is None for v in vals):
                continue
            steps = [_better(a, b, higher) for a, b in itertools.pairwise(vals)]
            verdict = "yes" if all(steps) else ("partly" if any(steps) else "no")
            pairs = [_test(tests, a, b, key, higher) if key else ("–", None)
                     for a, b in itertools.pairwise(chain)]
            tested = [ok for _, ok in pairs if ok is not None]
            resolved = f"{sum(tested)} of {len(steps)}" if tested else "–"
            out.append(f"| {label} | " + " | ".join(f"{v:.3f}" for v in vals)
                       + f" | {verdict} | {resolved} | " + " | ".join(c for c, _ in pairs)
                       + " |")
        out += ["", "paper's order?: the means, step by step (a tie is no step). resolved: the "
                "steps whose paired interval excludes 0 on the paper's side. Paired columns: the "
                "paper's better variant minus its worse one, mean and 95 % bootstrap interval "
                "(closed loop per episode, SR as a 0/1 success; open loop per row). For ADE a "
                "negative difference favours the paper's order.", ""]
    return "\n".join(out).rstrip() + "\n"


def main(argv: list[str]) -> int:
    if len(argv) != 1:
        print("usage: python pipelines/paper_orders.py COMPARE/metrics.json", file=sys.stderr)
        return 2
    path = Path(argv[0])
    try:
        metrics = json.loads(path.read_text())
        text = orders(metrics)
    except (OSError, ValueError, KeyError, TypeError) as err:
        print(f"error: {path}: not a compare metrics.json ({err})", file=sys.stderr)
        return 2
    sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
