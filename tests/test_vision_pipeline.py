"""``pipelines/vision.sh --size small``: corpus with a camera, an --images dataset, the three
runs (agents only, camera only, both) evaluated and driven, one table and the closed-loop report;
a re-run skips what is complete."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from anchortools.testing.pipelines import run_pipeline

pytest.importorskip("highway_env")

REPO = Path(__file__).resolve().parents[1]


def _run(out: Path) -> subprocess.CompletedProcess:
    return run_pipeline(REPO / "pipelines" / "vision.sh", out, "--size", "small",
                        WORKERS="2", LANES="2", DRIVE_EPISODES="1", IMAGE_SIZE="64x64")


@pytest.fixture(scope="module")
def vis(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("vis") / "v"
    res = _run(out)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    return out


def test_three_variants_that_differ_in_what_they_read(vis: Path) -> None:
    m = json.loads((vis / "compare" / "metrics.json").read_text())
    names = list(m["variants"])
    assert names == ["ar / residual (scene=agents, vision=none)",
                     "ar / residual (scene=none, vision=patch)",
                     "ar / residual (scene=agents, vision=patch)"]
    info = json.loads((vis / "dataset" / "info.json").read_text())
    assert info["images"]["size"] == [64, 64] and info["images"]["rows_with_image"] == info["rows"]
    for run, vision, scene in (("agents", "none", "agents"), ("camera", "patch", "none"),
                               ("both", "patch", "agents")):
        cfg = json.loads((vis / "runs" / run / "manifest.json").read_text())
        model = cfg["parameters"]["train"]["model"]
        assert (model["vision"], model["scene"]) == (vision, scene)
        drive = json.loads((vis / "runs" / f"{run}.drive" / "metrics.json").read_text())
        assert drive["drivers"][run]["episodes"] == 1
    report = (vis / "closed_loop.md").read_text()
    for run in ("agents", "camera", "both", "constant-velocity"):
        assert f"| {run} |" in report


def test_a_rerun_skips_what_is_complete(vis: Path) -> None:
    res = _run(vis)
    assert res.returncode == 0, res.stderr[-2000:]
    for what in ("sim", "dataset", "agents.eval", "both.drive", "compare"):
        assert f"== {what}: complete, skipped" in res.stdout
    assert "camera: complete, skipped" in res.stdout + "".join(
        p.read_text() for p in (vis / "runs").glob("*.train.log"))
