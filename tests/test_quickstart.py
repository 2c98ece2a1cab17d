"""The quickstart pipeline end to end (a smaller run), its resumption, and the notebook on it."""

from __future__ import annotations

import json
import os
from pathlib import Path

import nbformat
import polars as pl
import pytest
from nbclient import NotebookClient

from anchortools.testing.pipelines import run_pipeline

REPO = Path(__file__).resolve().parents[1]
#: (soft-targets is an export for other trainers: make-dataset labels its rows itself, so the
#: quickstart writes no targets/)
STAGES = ["sim", "logs", "samples", "codebook", "residuals", "dataset"]
#: The model stages the quickstart ends with (tiny settings in the test).
MODEL_STAGES = ["run", "eval", "drive"]
TINY_TRAIN = {"STAGE1_EPOCHS": "1", "STAGE2_EPOCHS": "1", "HIDDEN": "32", "DRIVE_EPISODES": "2"}


@pytest.fixture(scope="module")
def quickstart(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    out = tmp_path_factory.mktemp("qs") / "run"
    res = run_pipeline(REPO / "pipelines" / "quickstart.sh", out, timeout=600, EPISODES="6",
                       DURATION="12", K="8", WORKERS="2", SEED="1", **TINY_TRAIN)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    return out, res.stdout


def test_every_stage_is_complete_and_chained(quickstart: tuple[Path, str]) -> None:
    out, stdout = quickstart
    for stage in STAGES + MODEL_STAGES:
        assert (out / stage / "manifest.json").is_file(), stage
    assert f"codebook plot:  {out}/codebook/fan.png" in stdout
    assert f"closed loop: {out}/drive/summary.md" in stdout
    run = json.loads((out / "run" / "manifest.json").read_text())
    assert run["complete"] and len(run["epochs"]) == 2
    ev = json.loads((out / "eval" / "metrics.json").read_text())
    assert {"model", "constant_velocity", "oracle_anchor"} <= set(ev["methods"])
    drv = json.loads((out / "drive" / "metrics.json").read_text())
    assert {"expert", "constant-velocity"} <= set(drv["drivers"]) and len(drv["drivers"]) == 3
    assert (out / "codebook" / "fan.png").is_file()
    sim = json.loads((out / "sim" / "manifest.json").read_text())
    logs = json.loads((out / "logs" / "manifest.json").read_text())
    # every simulated episode written is one ingested log, with its agents and camera frames
    assert (
        logs["counts"]["logs"]
        == sim["counts"]["written"]
        == len(list((out / "sim").glob("*.mcap")))
    )
    assert logs["counts"]["agent_rows"] > 0 and logs["counts"]["frames"] > 0
    info = json.loads((out / "dataset" / "info.json").read_text())
    cb = json.loads((out / "codebook" / "codebook.json").read_text())
    assert info["codebook"]["sha256"] == cb["anchors_sha256"]
    rows = pl.read_parquet(out / "dataset" / "*" / "*.parquet")
    samples = pl.read_parquet(out / "samples" / "samples" / "**" / "*.parquet")
    assert rows.height == samples.height
    assert set(rows["kind"]) <= {"driving", "commentary", "vqa", "dream"} and "dream" in set(
        rows["kind"]
    )
    assert rows["frame_ref"].is_not_null().any()  # the simulator's camera frames are referenced


def test_rerun_skips_complete_stages(quickstart: tuple[Path, str]) -> None:
    out, _ = quickstart
    before = {s: (out / s / "manifest.json").stat().st_mtime_ns for s in STAGES}
    res = run_pipeline(REPO / "pipelines" / "quickstart.sh", out, timeout=300, EPISODES="6",
                       DURATION="12", K="8", **TINY_TRAIN)
    assert res.returncode == 0, res.stderr[-2000:]
    # every stage skipped, the finished run resumed with nothing to do
    assert res.stdout.count("complete, skipped") == len(STAGES) + 2
    assert "nothing to do" in res.stderr
    done = [*STAGES, "eval", "drive"]
    assert {s: (out / s / "manifest.json").stat().st_mtime_ns for s in STAGES} == {
        s: before[s] for s in STAGES}
    assert all((out / s / "manifest.json").is_file() for s in done)


def test_notebook_runs_on_the_quickstart(quickstart: tuple[Path, str]) -> None:
    out, _ = quickstart
    nb = nbformat.read(REPO / "notebooks" / "quickstart_tour.ipynb", as_version=4)
    assert all(not c.get("outputs") for c in nb.cells if c.cell_type == "code"), "outputs committed"
    old = os.environ.get("ANCHORTOOLS_RUN")
    os.environ["ANCHORTOOLS_RUN"] = str(out)
    try:
        NotebookClient(
            nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(REPO)}}
        ).execute()
    finally:
        if old is None:
            os.environ.pop("ANCHORTOOLS_RUN")
        else:
            os.environ["ANCHORTOOLS_RUN"] = old
    text = "".join(
        o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
    )
    assert "samples; commands:" in text and "[dream]" in text


def test_own_logs_pipeline_on_real_logs(tmp_path: Path, shared_data: Path) -> None:
    """pipelines/own_logs.sh from a folder of a user's logs (real ones, in three formats)."""
    logs = tmp_path / "my_logs"
    logs.mkdir()
    for rel in (
        "evo/KITTI_00_gt.txt",
        "evo/KITTI_00_gt_times.txt",
        "robot_localization/test1.bag",
        "evo/nav2_turtlebot.mcap",
    ):
        (logs / Path(rel).name).symlink_to(shared_data / rel)
    out = tmp_path / "run"
    res = run_pipeline(REPO / "pipelines" / "own_logs.sh", logs, out, timeout=600, K="16",
                       WORKERS="2")
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    m = json.loads((out / "logs" / "manifest.json").read_text())
    assert sorted(r["format"] for r in m["logs"]) == ["kitti", "mcap", "ros1"]
    for stage in STAGES[2:]:
        assert (out / stage / "manifest.json").is_file(), stage
    assert json.loads((out / "codebook" / "codebook.json").read_text())["K"] == 16
