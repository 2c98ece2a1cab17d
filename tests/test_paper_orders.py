"""pipelines/paper_orders.py: the paper's two orders judged from a compare metrics file."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "pipelines" / "paper_orders.py"
spec = importlib.util.spec_from_file_location("paper_orders", SCRIPT)
assert spec is not None and spec.loader is not None
po = importlib.util.module_from_spec(spec)
spec.loader.exec_module(po)


def _variant(sr: float, ds: float, ade: float, dream: float) -> dict:
    m = {"mean": 0.0, "std": 0.0, "n": 3}
    return {
        "closed_loop": {"sr": {**m, "mean": sr}, "ds": {**m, "mean": ds}},
        "open_loop": {"model": {"expert": {"ade": {**m, "mean": ade}},
                                "dream": {"ade": {**m, "mean": dream}}}},
    }


def _metrics() -> dict:
    v = {
        "none / residual": _variant(10.0, 40.0, 0.50, 0.60),
        "query / residual": _variant(20.0, 45.0, 0.40, 0.70),
        "ar / residual": _variant(30.0, 44.0, 0.30, 0.50),
        "ar / full": _variant(35.0, 50.0, 0.35, 0.40),
        "ar / deterministic": _variant(5.0, 30.0, 0.25, 0.30),
    }
    tests = [{"a": "none / residual", "b": "query / residual",
              "expert_ade": {"mean": 0.1, "lo": 0.05, "hi": 0.15},
              "success": {"mean": -0.1, "lo": -0.3, "hi": 0.1}}]
    return {"variants": v, "paired_tests": tests}


def test_orders_are_judged_from_the_means() -> None:
    text = po.orders(_metrics())
    lines = {ln.split(" | ")[0].lstrip("| "): ln for ln in text.splitlines() if ln.startswith("|")}
    t3, t4 = text.split("### Table 4")
    # Table 3: SR 10 < 20 < 30 follows the paper, DS 40 < 45 > 44 only partly, ADE falls: yes
    assert "| closed-loop SR (%) | 10.000 | 20.000 | 30.000 | yes |" in t3
    assert "| closed-loop DS | 40.000 | 45.000 | 44.000 | partly |" in t3
    assert "| expert ADE (m) | 0.500 | 0.400 | 0.300 | yes | 1 of 2 |" in t3
    assert "| instruction ADE (m) | 0.600 | 0.700 | 0.500 | partly | – |" in t3
    # Table 4 in the paper's order deterministic, full, residual: SR 5 < 35 > 30
    assert "| closed-loop SR (%) | 5.000 | 35.000 | 30.000 | partly |" in t4
    assert "| expert ADE (m) | 0.250 | 0.350 | 0.300 | partly |" in t4
    assert "| instruction ADE (m) | 0.300 | 0.400 | 0.500 | no |" in t4
    assert lines  # the tables are Markdown rows


def test_a_tie_in_the_means_is_no_step_and_resolution_counts_the_paper_side() -> None:
    """Two seeds of SR 61.1 % against 66.7 % and 55.6 %: equal means up to rounding, which is
    not a step in either direction; an interval that excludes 0 against the paper's order is
    resolved, but not for it."""
    m = _metrics()
    m["variants"]["ar / full"]["closed_loop"]["sr"]["mean"] = (100 * 12 / 18 + 100 * 10 / 18) / 2
    m["variants"]["ar / residual"]["closed_loop"]["sr"]["mean"] = 100 * 11 / 18 + 1e-12
    m["variants"]["ar / deterministic"]["closed_loop"]["sr"]["mean"] = 50.0
    m["paired_tests"].append({"a": "ar / full", "b": "ar / deterministic",
                              "success": {"mean": 0.11, "lo": 0.01, "hi": 0.2}})
    m["paired_tests"].append({"a": "query / residual", "b": "ar / residual",
                              "success": {"mean": 0.2, "lo": 0.1, "hi": 0.3}})
    t3, t4 = po.orders(m).split("### Table 4")
    sr4 = next(ln for ln in t4.splitlines() if ln.startswith("| closed-loop SR"))
    assert sr4.split(" | ")[4:6] == ["partly", "1 of 2"]  # 50 < 61.1 = 61.1; full - det
    sr3 = next(ln for ln in t3.splitlines() if ln.startswith("| closed-loop SR"))
    # none - query tested (not resolved), query - ar resolved against the paper: 0 of 2
    assert sr3.split(" | ")[5] == "0 of 2"


def test_paired_tests_are_signed_better_minus_worse() -> None:
    text = po.orders(_metrics())
    # compare tested none - query; the report gives query - none: the sign flips, and the
    # interval that excludes 0 keeps its star
    assert "-0.100 [-0.150, -0.050]*" in text
    assert "+0.100 [-0.100, +0.300] |" in text
    assert "not tested" in text


def test_missing_variants_and_a_bad_file(tmp_path: Path) -> None:
    m = _metrics()
    del m["variants"]["ar / full"]
    assert "not measured: no runs of ar / full" in po.orders(m)
    bad = tmp_path / "metrics.json"
    bad.write_text(json.dumps({"variants": 3}))
    assert po.main([str(bad)]) == 2
