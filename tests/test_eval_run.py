"""``eval`` end to end: metrics.json equals a recomputation from the saved predictions, and a
trained tiny model beats its own untrained initialisation."""

from __future__ import annotations

import json
from pathlib import Path

import jsonschema
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from anchortools.anchors.residuals import build_residual_stats
from anchortools.cli.main import app
from anchortools.dataset.build import make_dataset
from anchortools.dataset.synthetic import write_synthetic_codebook, write_synthetic_stores
from anchortools.dataset.torch_dataset import AnchorDataset
from anchortools.evaluate.run import predict_split
from anchortools.train.config import TrainConfig
from anchortools.train.loop import train
from anchortools.train.restore import load_run

SCHEMAS = Path(__file__).resolve().parents[1] / "schemas"
TINY = {"hidden": 32, "layers": 1, "heads": 2, "darf_layers": 1, "top_m": 4,
        "max_prompt_tokens": 48}


@pytest.fixture(scope="module")
def setup(tmp_path_factory: pytest.TempPathFactory) -> dict:
    torch.set_num_threads(2)
    root = tmp_path_factory.mktemp("eval")
    write_synthetic_stores(root, n_logs=5, duration_s=14.0, sample_every=4, seed=2)
    write_synthetic_codebook(root / "cb", k=48)
    make_dataset(root / "samples", root / "cb", root / "ds", logs_dir=root / "logs", seed=0)
    build_residual_stats(root / "samples", root / "cb", root / "res")
    cfg = TrainConfig(stage1_epochs=4, stage2_epochs=4, batch_size=16, lr=3e-3,
                      model=dict(TINY))
    train(root / "ds", root / "cb", root / "run", cfg, residuals=root / "res", progress=False)
    res = CliRunner().invoke(app, ["eval", str(root / "run"), "--dataset", str(root / "ds"),
                                   "-o", str(root / "rep"), "--json"])
    assert res.exit_code == 0, res.output
    return {"root": root, "cli": json.loads(res.stdout), "cfg": cfg}


def test_metrics_equal_a_recomputation_from_predictions(setup: dict) -> None:
    rep = setup["root"] / "rep"
    m = json.loads((rep / "metrics.json").read_text())
    jsonschema.validate(m, json.loads((SCHEMAS / "eval_metrics.schema.json").read_text()))
    run_man = json.loads((setup["root"] / "run" / "manifest.json").read_text())
    jsonschema.validate(run_man, json.loads((SCHEMAS / "run.manifest.schema.json").read_text()))
    p = np.load(rep / "predictions.npz")
    pred, gt = p["trajectory"].astype(np.float64), p["gt"].astype(np.float64)
    n = len(gt)
    err = np.sqrt(((pred - gt) ** 2).sum(-1))
    o = m["overall"]
    assert o["n"] == n == setup["cli"]["overall"]["n"]
    assert o["ade"] == pytest.approx(err.mean())
    assert o["fde"] == pytest.approx(err[:, -1].mean())
    assert o["l2_per_step"]["1s"] == pytest.approx(err[:, 3].mean())
    assert o["l2_per_step"]["2s"] == pytest.approx(err[:, 7].mean())
    assert o["l2_cumulative"]["2s"] == pytest.approx(err[:, :8].mean())
    assert o["l2_unavailable"] == ["3s"] and m["horizon_s"] == 2.5
    cerr = np.sqrt(((p["candidates"] - gt[:, None]) ** 2).sum(-1))
    assert o["min_ade"] == pytest.approx(cerr.mean(-1).min(1).mean())
    assert o["min_ade"] <= o["ade"] + 1e-9
    assert o["miss_rate"] == pytest.approx((err[:, -1] > 2.0).mean())
    top1 = p["anchor_logits"].argmax(1) == p["anchor_id"]
    assert o["anchor_top1"] == pytest.approx(top1.mean())
    assert o["anchor_topm"] == pytest.approx(
        np.mean([a in row for a, row in zip(p["anchor_id"], p["topm_ids"], strict=True)])
    )
    # the chosen trajectory is the candidate the confidence picked
    np.testing.assert_allclose(p["trajectory"], p["candidates"][np.arange(n), p["chosen"]])
    assert o["collision"]["samples_with_agents"] == int(p["agents_mask"].any(1).sum()) > 0
    assert 0.0 <= o["comfort"]["pass_rate"] <= 1.0
    # per-maneuver table: labels of the gt anchors, counts add up
    labels = json.loads((setup["root"] / "run" / "codebook.json").read_text())["labels"]
    assert set(m["by_maneuver"]) == {labels[a] for a in p["anchor_id"]}
    assert sum(v["n"] for v in m["by_maneuver"].values()) == n
    for part in ("backbone", "decision", "darf", "total"):
        lat = m["latency"][part]
        assert 0 < lat["median_s"] <= lat["p95_s"]
    summary = (rep / "summary.md").read_text()
    assert "## By maneuver" in summary and "L2@1s step" in summary and "3s" in summary
    for f in ("trajectories.png", "ade_hist.png"):
        assert (rep / f).read_bytes()[:4] == b"\x89PNG"
    man = json.loads((rep / "manifest.json").read_text())
    assert man["kind"] == "eval" and man["counts"]["samples"] == n


def test_trained_beats_untrained_initialisation(setup: dict) -> None:
    root = setup["root"]
    trained = load_run(root / "run")
    ds = AnchorDataset(root / "ds", "test")
    torch.manual_seed(setup["cfg"].seed)  # the init train() started from
    fresh = type(trained.model)(trained.model_config, torch.as_tensor(trained.anchors),
                                trained.model.tokenizer).eval()
    trained.model = fresh
    torch.manual_seed(0)
    p0 = predict_split(trained, ds, 64, 2, torch.device("cpu"), progress=False)
    ade0 = np.sqrt(((p0["trajectory"] - p0["gt"]) ** 2).sum(-1)).mean()
    m = json.loads((root / "rep" / "metrics.json").read_text())
    assert m["overall"]["ade"] < 0.8 * ade0, (m["overall"]["ade"], ade0)


def test_eval_refuses_bad_inputs(setup: dict, tmp_path: Path) -> None:
    root = setup["root"]
    r = CliRunner().invoke(app, ["eval", str(root / "run"), "--dataset", str(root / "ds"),
                                 "-o", str(root / "rep")])
    assert r.exit_code == 2 and "exists" in r.stderr
    r = CliRunner().invoke(app, ["eval", str(tmp_path), "--dataset", str(root / "ds"),
                                 "-o", str(tmp_path / "rep")])
    assert r.exit_code == 2 and len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "rep").exists()
