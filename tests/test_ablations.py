"""``pipelines/ablations.sh --size small``: the whole grid end to end, its table against the
per-run reports, and a re-run that resumes instead of redoing."""

from __future__ import annotations

import json
import shutil
import subprocess
from itertools import pairwise
from pathlib import Path

import pytest

from anchortools.testing.pipelines import run_pipeline

REPO = Path(__file__).resolve().parents[1]
VARIANTS = ["none / residual (candidate_sample=12)", "query / residual", "ar / residual",
            "ar / full",
            "ar / deterministic"]


def _run(out: Path) -> subprocess.CompletedProcess:
    return run_pipeline(REPO / "pipelines" / "ablations.sh", out, "--size", "small",
                        "--seeds", "1", "--workers", "2", WORKERS="2")


@pytest.fixture(scope="module")
def grid(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("abl") / "grid"
    res = _run(out)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    return out


def test_the_table_holds_every_variant_from_its_own_reports(grid: Path) -> None:
    m = json.loads((grid / "compare" / "metrics.json").read_text())
    assert list(m["variants"]) == VARIANTS
    for name, v in m["variants"].items():
        decision, flow = (s.strip() for s in name.split(" (")[0].split("/"))
        run = grid / "runs" / f"{decision}_{flow}_s0"
        ev = json.loads((Path(f"{run}.eval") / "metrics.json").read_text())
        assert v["open_loop"]["model"]["expert"]["ade"]["mean"] == pytest.approx(
            ev["methods"]["model"]["rows"]["expert"]["ade"])
        dr = json.loads((Path(f"{run}.drive") / "metrics.json").read_text())
        assert v["closed_loop"]["ds"]["mean"] == pytest.approx(
            100 * dr["drivers"][run.name]["ds"]["mean"])
        manifest = json.loads((run / "manifest.json").read_text())
        assert manifest["parameters"]["model"]["decision"] == decision
        assert manifest["parameters"]["model"]["flow"] == flow
        # decision none's stage 2 trains on 12 sampled candidates of its K = 16
        state = json.loads((run / "checkpoints/last/state.json").read_text())
        assert state["model_config"]["candidate_sample"] == (12 if decision == "none" else 0)
    assert {"constant_velocity", "expert"} <= set(m["baselines"])
    assert [(t["a"], t["b"]) for t in m["paired_tests"]] == list(pairwise(VARIANTS))
    assert (grid / "compare" / "wall.txt").read_text().startswith("wall:")
    orders = (grid / "compare" / "orders.md").read_text()
    assert orders.count("| closed-loop SR (%) |") == 2  # both of the paper's tables judged


def test_a_rerun_resumes_and_redoes_nothing(grid: Path) -> None:
    before = {p: p.stat().st_mtime_ns for p in (grid / "runs").glob("*/manifest.json")}
    res = _run(grid)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "== sim: complete, skipped" in res.stdout
    after = {p: p.stat().st_mtime_ns for p in (grid / "runs").glob("*/manifest.json")}
    assert before == after  # no run, eval or drive report was written again
    runs = [p for p in before if p.parent.name.endswith("_s0")]
    assert len(runs) == len(VARIANTS) and len(before) == 3 * len(VARIANTS) + 1  # + reference
    logs = "".join(p.read_text() for p in (grid / "runs").glob("*_s0.log"))
    assert logs.count("complete, skipped") >= 3 * len(VARIANTS)  # run, eval, drive each
    # the re-run appended to each run's log: what the first one did is still there
    q = (grid / "runs" / "query_residual_s0.log").read_text()
    assert q.count("ablations.sh") == 2 and "== query_residual_s0: train" in q


def test_runs_that_share_a_stage1_start_from_their_source(grid: Path) -> None:
    """none/residual starts from query/residual's stage 1, ar/full and ar/deterministic from
    ar/residual's: each records its source and trained stage 2 only; the sources trained both."""
    runs = grid / "runs"
    sources = {"none_residual": "query_residual", "ar_full": "ar_residual",
               "ar_deterministic": "ar_residual"}
    for name in ("none_residual", "query_residual", "ar_residual", "ar_full",
                 "ar_deterministic"):
        state = json.loads((runs / f"{name}_s0" / "checkpoints" / "last" / "state.json")
                           .read_text())
        stages = [e["stage"] for e in json.loads((runs / f"{name}_s0" / "manifest.json")
                                                 .read_text())["epochs"]]
        if name in sources:
            assert Path(state["stage1_from"]["path"]) == (runs / f"{sources[name]}_s0").resolve()
            assert "from_run" in json.loads((runs / f"{name}_s0" / "manifest.json").read_text()
                                            )["epochs"][0]
        else:
            assert not state.get("stage1_from")
        assert stages == [1, 2]
    assert not list(runs.glob("*.failed"))


def test_where_the_time_went_is_read_from_the_stages_records(grid: Path) -> None:
    """``compare/times.md`` (pipelines/grid_times.py): a row per run whose seconds are those
    its manifests and drive metrics recorded, a shared stage 1 named instead of timed."""
    import sys

    sys.path.insert(0, str(REPO / "pipelines"))
    import grid_times

    text = (grid / "compare" / "times.md").read_text()
    assert text == grid_times.markdown(grid)
    rows = {r["run"]: r for r in grid_times.run_times(grid)}
    assert sorted(rows) == sorted(f"{v.split(' (')[0].replace(' / ', '_')}_s0" for v in VARIANTS)
    q = rows["query_residual_s0"]
    ev = json.loads((grid / "runs" / "query_residual_s0.eval" / "manifest.json").read_text())
    assert q["eval_s"] == pytest.approx(ev["wall_s"]) and q["eval_s"] > 0
    dr = json.loads((grid / "runs" / "query_residual_s0.drive" / "metrics.json").read_text())
    assert q["drive_s"] == pytest.approx(dr["drivers"]["query_residual_s0"]["speed"]["wall_s"])
    epochs = json.loads((grid / "runs" / "query_residual_s0" / "manifest.json").read_text()
                        )["epochs"]
    assert q["stage1_s"] == pytest.approx(sum(e["wall_s"] for e in epochs if e["stage"] == 1))
    assert rows["none_residual_s0"]["stage1_from"] == "query_residual_s0"
    assert rows["none_residual_s0"]["stage1_s"] == 0.0
    assert "| none_residual_s0 | from query_residual_s0 |" in text
    assert "Lane time of the runs" in text


def test_a_failed_source_stops_the_runs_that_share_it_and_a_rerun_recovers(
        grid: Path, tmp_path: Path) -> None:
    """A stage-1 source whose training fails is marked ``NAME.failed`` and the run waiting for
    it stops with one line instead of waiting; once the cause is gone, a re-run trains both
    (the stale markers cleared)."""
    out = tmp_path / "grid"
    (out / "runs").mkdir(parents=True)
    for stage in ("sim", "logs", "samples", "codebook", "residuals", "dataset"):
        (out / stage).symlink_to(grid / stage)
    (out / "runs" / "reference.drive").symlink_to(grid / "runs" / "reference.drive")
    (out / "runs" / "query_residual_s0").mkdir()  # a run folder with no checkpoint: --resume fails

    def run() -> subprocess.CompletedProcess:
        return run_pipeline(REPO / "pipelines" / "ablations.sh", out, "--size", "small",
                            "--seeds", "1", "--workers", "2", WORKERS="2",
                            VARIANTS="query:residual none:residual")

    res = run()
    assert res.returncode == 1 and "a run failed" in res.stderr
    runs = out / "runs"
    assert (runs / "query_residual_s0.failed").exists()
    assert (runs / "none_residual_s0.failed").exists()
    assert "cannot start from its stage 1" in (runs / "none_residual_s0.log").read_text()
    assert not (runs / "none_residual_s0").exists()
    shutil.rmtree(runs / "query_residual_s0")
    res = run()
    assert res.returncode == 0, res.stderr[-2000:]
    assert not list(runs.glob("*.failed"))
    state = json.loads((runs / "none_residual_s0" / "checkpoints" / "last" / "state.json")
                       .read_text())
    assert Path(state["stage1_from"]["path"]) == (runs / "query_residual_s0").resolve()
