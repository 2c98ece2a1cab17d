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
from anchortools.dataset.torch_dataset import AnchorDataset
from anchortools.evaluate.report import summary_markdown
from anchortools.evaluate.run import predict_split
from anchortools.model.run import load_run
from anchortools.testing.stores import write_synthetic_codebook, write_synthetic_stores
from anchortools.train.config import TrainConfig
from anchortools.train.loop import train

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
                                   "-o", str(root / "rep"), "--json", "--threads", "1"])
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
    run_cb = json.loads((setup["root"] / "run" / "codebook.json").read_text())
    labels = run_cb["labels"]
    assert (run_cb["frame"], run_cb["units"]) == ("rep103", "m")  # as codebook.json states them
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


def _report(setup: dict) -> tuple[dict, dict, np.ndarray]:
    rep, run = setup["root"] / "rep", setup["root"] / "run"
    m = json.loads((rep / "metrics.json").read_text())
    p = dict(np.load(rep / "predictions.npz"))
    return m, p, np.load(run / "anchors.npy").astype(np.float64)


def _ade_fde(plan: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    err = np.sqrt(((plan - gt) ** 2).sum(-1))
    return err.mean(1), err[:, -1]


def test_baselines_equal_an_independent_computation(setup: dict) -> None:
    m, p, anchors = _report(setup)
    gt = p["gt"].astype(np.float64)
    n, steps = gt.shape[:2]
    dt = m["dt"]
    dream = p["kind"] == "dream"
    assert set(m["methods"]) == {"model", "constant_velocity", "top1_anchor", "chosen_anchor",
                                 "oracle_anchor"}
    assert m["methods"]["oracle_anchor"]["upper_bound"] is True
    assert not any(v["upper_bound"] for k, v in m["methods"].items() if k != "oracle_anchor")
    # constant velocity: straight ahead at the row's speed
    t = (np.arange(steps) + 1) * dt
    cv = np.stack([p["speed"][:, None] * t, np.zeros((n, steps))], -1)
    top1 = anchors[p["topm_ids"][:, 0]]
    oracle = anchors[p["anchor_id"]]
    chosen = anchors[p["topm_ids"][np.arange(n), p["chosen"]]]
    for name, plan in (("constant_velocity", cv), ("top1_anchor", top1),
                       ("chosen_anchor", chosen), ("oracle_anchor", oracle),
                       ("model", p["trajectory"])):
        ade, fde = _ade_fde(plan, gt)
        for rows, sel in (("all", np.ones(n, bool)), ("expert", ~dream), ("dream", dream)):
            got = m["methods"][name]["rows"][rows]
            assert got["n"] == int(sel.sum())
            assert got["ade"] == pytest.approx(ade[sel].mean()), (name, rows)
            assert got["fde"] == pytest.approx(fde[sel].mean()), (name, rows)
            assert got["miss_rate"] == pytest.approx((fde[sel] > 2.0).mean())
    # the model's own "all" rows are the report's overall block
    assert m["methods"]["model"]["rows"]["all"]["ade"] == pytest.approx(m["overall"]["ade"])
    # minADE of the top-1 baseline: over the M selected anchors themselves
    cerr = np.sqrt(((anchors[p["topm_ids"]] - gt[:, None]) ** 2).sum(-1)).mean(-1).min(1)
    assert m["methods"]["top1_anchor"]["rows"]["all"]["min_ade"] == pytest.approx(cerr.mean())
    # the oracle's ADE is the dataset's own distance to the nearest anchor (make-dataset's)
    ds = AnchorDataset(setup["root"] / "ds", "test")
    assert m["methods"]["oracle_anchor"]["rows"]["all"]["ade"] == pytest.approx(
        np.asarray(ds.data["anchor_dist"], np.float64).mean(), abs=1e-5)
    oracle_all = m["methods"]["oracle_anchor"]["rows"]["all"]
    for name in ("top1_anchor", "chosen_anchor"):  # no single anchor beats the nearest one
        assert oracle_all["ade"] <= m["methods"][name]["rows"]["all"]["ade"] + 1e-9
    # a constant-velocity plan has no acceleration: it passes every comfort bound
    assert m["methods"]["constant_velocity"]["rows"]["all"]["comfort"]["pass_rate"] == 1.0
    # the ground truth's comfort is the same number beside every method
    gts = {v["rows"]["expert"]["comfort"]["gt_pass_rate"] for v in m["methods"].values()}
    assert len(gts) == 1


def test_row_groups_add_up_for_every_method(setup: dict) -> None:
    m, p, _ = _report(setup)
    n = len(p["gt"])
    assert 0 < int((p["kind"] == "dream").sum()) < n  # both kinds of rows are in the split
    for name, meth in m["methods"].items():
        r = meth["rows"]
        assert r["expert"]["n"] + r["dream"]["n"] == r["all"]["n"] == n, name
        weighted = r["expert"]["ade"] * r["expert"]["n"] + r["dream"]["ade"] * r["dream"]["n"]
        assert weighted == pytest.approx(r["all"]["ade"] * n)
        # make-dataset carries nav_source (the synthetic logs have no route: all "driven")
        groups = meth["by_nav_source"]
        assert set(groups) == {"driven"} and groups["driven"]["all"]["n"] == n, name
    assert sum(v["n"] for v in m["by_kind"].values()) == n


def test_nav_source_groups_when_the_dataset_has_the_column(setup: dict, tmp_path: Path) -> None:
    import shutil

    import pyarrow as pa
    import pyarrow.parquet as pq

    from anchortools.evaluate.run import compute_report, read_nav_source

    m, p, anchors = _report(setup)
    assert set(read_nav_source(setup["root"] / "ds", "test").tolist()) == {"driven"}
    ds = tmp_path / "ds"
    shutil.copytree(setup["root"] / "ds", ds)
    files = sorted((ds / "test").glob("part-*.parquet"))
    want = []
    for f in files:
        tab = pq.read_table(f)
        tab = tab.drop_columns(["nav_source"])  # relabel: two sources in one split
        src = ["route" if i % 3 else "driven" for i in range(tab.num_rows)]
        want += src
        pq.write_table(tab.append_column("nav_source", pa.array(src, pa.string())), f)
    nav = read_nav_source(ds, "test")
    assert nav is not None and nav.tolist() == want
    labels = json.loads((setup["root"] / "run" / "codebook.json").read_text())["labels"]
    rep, _ = compute_report(p, labels, m["dt"], anchors=anchors, nav_source=nav)
    jsonschema.validate(rep | {"split": "test", "flow_steps": 2, "model": {}, "throughput": {
        "batch_size": 64, "rows": len(nav), "wall_s": 1.0, "samples_per_s": 1.0}},
        json.loads((SCHEMAS / "eval_metrics.schema.json").read_text()))
    for meth in rep["methods"].values():
        by = meth["by_nav_source"]
        assert set(by) == {"route", "driven"}
        assert by["route"]["all"]["n"] + by["driven"]["all"]["n"] == len(nav)
        sel = (nav == "driven") & (p["kind"] != "dream")
        assert by["driven"]["expert"]["n"] == int(sel.sum())
    err = np.sqrt(((p["trajectory"] - p["gt"]) ** 2).sum(-1)).mean(1)
    assert rep["methods"]["model"]["by_nav_source"]["route"]["all"]["ade"] == pytest.approx(
        err[nav == "route"].mean())
    assert "### Rows whose nav inputs come from: driven" in summary_markdown(rep, ds, ds)


def test_sample_spread_equals_a_recomputation_from_the_samples(setup: dict) -> None:
    m, p, anchors = _report(setup)
    s = p["spread_samples"].astype(np.float64)
    n, steps = p["gt"].shape[:2]
    assert s.shape == (n, 8, steps, 2) and np.isfinite(s).all()
    a = anchors[p["topm_ids"][np.arange(n), p["chosen"]]]
    sp = m["sample_spread"]["all"]
    want_std = np.sqrt(s.var(1, ddof=1).mean(0))  # (T, 2)
    np.testing.assert_allclose(sp["sample_std"]["x"], want_std[:, 0], rtol=1e-5)
    np.testing.assert_allclose(sp["sample_std"]["y"], want_std[:, 1], rtol=1e-5)
    res = p["gt"] - a
    np.testing.assert_allclose(sp["residual_std"]["x"], res[..., 0].std(0, ddof=1), rtol=1e-5)
    assert sp["ratio"] == pytest.approx(want_std.mean() / res.std(0, ddof=1).mean(), rel=1e-5)
    rmse = np.sqrt(((s.mean(1) - p["gt"]) ** 2).mean(0)).mean()
    assert sp["gain"] == pytest.approx(1 - rmse / np.sqrt((res ** 2).mean(0)).mean(), rel=1e-4)
    # the flow samples with fresh noise: samples of one row differ, and each lies near its anchor
    assert want_std.mean() > 1e-4
    assert sp["n"] == n and sp["samples"] == 8
    e = m["sample_spread"]["expert"]
    assert e["n"] + m["sample_spread"]["dream"]["n"] == n


def test_latency_per_frame_and_throughput_are_reported_apart(setup: dict) -> None:
    m, p, _ = _report(setup)
    assert m["latency_frames"] == 32 and len(p["latency_total"]) == 32
    assert m["latency_threads"] == 1  # --threads 1
    parts = p["latency_backbone"] + p["latency_decision"] + p["latency_darf"]
    assert (p["latency_total"] >= parts - 1e-6).all()  # the whole call encloses its parts
    tp = m["throughput"]
    assert tp["batch_size"] == 64 and tp["rows"] == len(p["gt"])
    assert tp["samples_per_s"] == pytest.approx(tp["rows"] / p["batch_wall_s"].sum())
    assert p["batch_rows"].sum() == len(p["gt"])
    summary = (setup["root"] / "rep" / "summary.md").read_text()
    assert "## Latency per frame at batch size 1" in summary and "samples/s" in summary
    table = summary.split("## Baselines and model, same rows")[1].split("## DARF")[0]
    for title in ("| model | expert", "| constant velocity | dream",
                  "| top-1 anchor, no DARF | expert", "| oracle nearest anchor (upper bound) |",
                  "| ground truth | expert"):
        assert title in table
    cli = setup["cli"]
    assert set(cli["methods"]) == set(m["methods"]) and "sample_spread" in cli
