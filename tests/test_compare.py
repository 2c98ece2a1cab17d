"""``compare``: variants grouped over seeds from real eval reports of tiny runs (and drive
reports written here with known scores); every figure against an independent computation."""

from __future__ import annotations

import json
from pathlib import Path

import jsonschema
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from typer.testing import CliRunner

from anchortools.cli.main import app
from anchortools.dataset.build import make_dataset
from anchortools.evaluate.compare import compare, paired_bootstrap, resolve_variant, variant_of
from anchortools.schema import FORMAT_VERSION
from anchortools.store import write_manifest
from anchortools.testing.stores import write_synthetic_codebook, write_synthetic_stores
from anchortools.train.config import TrainConfig
from anchortools.train.loop import train

SCHEMA = Path(__file__).resolve().parents[1] / "schemas" / "compare_metrics.schema.json"
TINY = {"hidden": 32, "layers": 1, "heads": 2, "darf_layers": 1, "top_m": 4,
        "max_prompt_tokens": 48}
RUNS = (("res", 0, "residual"), ("res", 1, "residual"), ("det", 0, "deterministic"))


def _ends(success: list[bool]) -> dict[str, int]:
    """How the episodes ended: the successful ones completed, the others collided."""
    return {"completed": sum(success), "collision": len(success) - sum(success)}


def _drive_report(path: Path, run: Path, ds: list[float], success: list[bool]) -> None:
    """A drive report of one run: metrics.json with its aggregate, episodes.parquet."""
    path.mkdir()
    n = len(ds)
    write_manifest(path, "drive", inputs={"runs": {"run": str(run)}})
    runs = {"run": {"episodes": n, "ds": {"mean": float(np.mean(ds))},
                    "sr": {"rate": float(np.mean(success))},
                    "efficiency": {"mean": 100.0}, "comfort": {"mean": 0.9},
                    "abilities": {"Merging": {"rate": float(np.mean(success))}},
                    "ends": _ends(success)},
            "expert": {"episodes": n, "ds": {"mean": 1.0}, "sr": {"rate": 1.0},
                       "efficiency": {"mean": 95.0}, "comfort": {"mean": 0.8},
                       "abilities": {"Merging": {"rate": 1.0}}}}
    (path / "metrics.json").write_text(json.dumps({"format_version": FORMAT_VERSION,
                                                     "drivers": runs}))
    rows = [{"driver": d, "index": i, "seed": 1000 + i, "ds": v if d == "run" else 1.0,
             "success": s if d == "run" else True, "efficiency": 100.0, "comfort": 0.9,
             "ability": "Merging"} for d in ("run", "expert")
            for i, (v, s) in enumerate(zip(ds, success, strict=True))]
    pq.write_table(pa.Table.from_pylist(rows), path / "episodes.parquet")


#: The reference drive's constant-velocity driver on the same four episodes.
CV_DS = [0.3, 0.3, 1.0, 0.6]


def _reference_report(path: Path) -> None:
    """The reference drivers' report (no trained run): constant velocity with known scores."""
    path.mkdir()
    write_manifest(path, "drive", inputs={"runs": {}})
    success = [v == 1.0 for v in CV_DS]
    cv = {"episodes": 4, "ds": {"mean": float(np.mean(CV_DS))},
          "sr": {"rate": float(np.mean(success))}, "efficiency": {"mean": 110.0},
          "comfort": {"mean": 0.95}, "abilities": {"Merging": {"rate": 0.25}},
          "ends": _ends(success)}
    (path / "metrics.json").write_text(json.dumps({"format_version": FORMAT_VERSION,
                                                     "drivers": {"constant-velocity": cv}}))
    rows = [{"driver": "constant-velocity", "index": i, "seed": 1000 + i, "ds": v,
             "success": s, "efficiency": 110.0, "comfort": 0.95, "ability": "Merging"}
            for i, (v, s) in enumerate(zip(CV_DS, success, strict=True))]
    pq.write_table(pa.Table.from_pylist(rows), path / "episodes.parquet")


@pytest.fixture(scope="module")
def grid(tmp_path_factory: pytest.TempPathFactory) -> dict:
    torch.set_num_threads(2)
    root = tmp_path_factory.mktemp("compare")
    write_synthetic_stores(root, n_logs=5, duration_s=14.0, sample_every=4, seed=2)
    write_synthetic_codebook(root / "cb", k=48)
    make_dataset(root / "samples", root / "cb", root / "ds", logs_dir=root / "logs", seed=0)
    reports = []
    for name, seed, flow in RUNS:
        run = root / f"{name}_s{seed}"
        cfg = TrainConfig(stage1_epochs=1, stage2_epochs=1, batch_size=16, lr=3e-3, seed=seed,
                          model={**TINY, "flow": flow})
        train(root / "ds", root / "cb", run, cfg, progress=False)
        res = CliRunner().invoke(app, ["eval", str(run), "--dataset", str(root / "ds"),
                                       "-o", str(run) + ".eval", "--threads", "1",
                                       "--spread-samples", "0", "--latency-frames", "2"])
        assert res.exit_code == 0, res.output
        reports.append(Path(str(run) + ".eval"))
    drive = {"res_s0": [0.2, 0.6, 1.0, 0.4], "res_s1": [0.4, 0.8, 1.0, 0.2],
             "det_s0": [0.1, 0.5, 0.5, 0.1]}
    for name, ds in drive.items():
        _drive_report(root / f"{name}.drive", root / name, ds, [v == 1.0 for v in ds])
        reports.append(root / f"{name}.drive")
    _reference_report(root / "reference.drive")
    reports.append(root / "reference.drive")
    out = root / "cmp"
    res = CliRunner().invoke(app, ["compare", *map(str, reports), "-o", str(out), "--json",
                                   "--order", "ar / residual,ar / deterministic"])
    assert res.exit_code == 0, res.output
    return {"root": root, "out": out, "drive": drive,
            "metrics": json.loads((out / "metrics.json").read_text())}


def test_variants_are_grouped_over_seeds_with_their_means(grid: dict) -> None:
    m = grid["metrics"]
    jsonschema.validate(m, json.loads(SCHEMA.read_text()))
    assert list(m["variants"]) == ["ar / residual", "ar / deterministic"]
    res = m["variants"]["ar / residual"]
    assert res["seeds"] == [0, 1] and m["variants"]["ar / deterministic"]["seeds"] == [0]
    root = grid["root"]
    ades = [json.loads((root / f"res_s{s}.eval" / "metrics.json").read_text())
            ["methods"]["model"]["rows"]["expert"]["ade"] for s in (0, 1)]
    got = res["open_loop"]["model"]["expert"]["ade"]
    assert got["mean"] == pytest.approx(np.mean(ades))
    assert got["std"] == pytest.approx(np.std(ades, ddof=1))
    assert ades[0] != ades[1]  # two seeds really are two runs


def test_model_minus_cv_is_a_paired_per_row_difference(grid: dict) -> None:
    """Recomputed from predictions.npz: the seed-averaged model ADE per expert row minus the
    constant-velocity ADE, whose mean equals eval's own constant-velocity baseline."""
    root = grid["root"]
    per_seed, cv = [], None
    for s in (0, 1):
        z = np.load(root / f"res_s{s}.eval" / "predictions.npz")
        ex = np.asarray(z["kind"]).astype(str) != "dream"
        order = np.argsort(np.asarray(z["sample_id"]).astype(str)[ex])
        gt = z["gt"].astype(np.float64)[ex][order]
        per_seed.append(np.linalg.norm(z["trajectory"].astype(np.float64)[ex][order] - gt,
                                       axis=-1).mean(-1))
        t = np.arange(1, gt.shape[1] + 1) * 0.25
        line = np.stack([z["speed"].astype(np.float64)[ex][order][:, None] * t,
                         np.zeros((len(gt), gt.shape[1]))], -1)
        cv = np.linalg.norm(line - gt, axis=-1).mean(-1)
    ev = json.loads((root / "res_s0.eval" / "metrics.json").read_text())
    assert cv.mean() == pytest.approx(ev["methods"]["constant_velocity"]["rows"]["expert"]["ade"],
                                      rel=1e-5)
    t = grid["metrics"]["variants"]["ar / residual"]["model_minus_cv_expert_ade"]
    assert t["n"] == len(cv)
    assert t["mean"] == pytest.approx(float((np.mean(per_seed, 0) - cv).mean()), rel=1e-6)
    assert t["lo"] <= t["mean"] <= t["hi"]


def test_closed_loop_and_the_paired_episode_test(grid: dict) -> None:
    m, drive = grid["metrics"], grid["drive"]
    cl = m["variants"]["ar / residual"]["closed_loop"]
    means = [100 * np.mean(drive[k]) for k in ("res_s0", "res_s1")]
    assert cl["ds"]["mean"] == pytest.approx(np.mean(means))
    assert cl["ds"]["std"] == pytest.approx(np.std(means, ddof=1))
    assert m["baselines"]["expert"]["closed_loop"]["ds"]["mean"] == pytest.approx(100.0)
    (t,) = m["paired_tests"]
    assert (t["a"], t["b"]) == ("ar / residual", "ar / deterministic")
    res = (np.asarray(drive["res_s0"]) + np.asarray(drive["res_s1"])) / 2
    assert t["ds"]["n"] == 4
    assert t["ds"]["mean"] == pytest.approx(100 * float((res - drive["det_s0"]).mean()))
    assert "expert_ade" in t and t["expert_ade"]["n"] > 0
    summary = (grid["out"] / "summary.md").read_text()
    assert "constant velocity" in summary and "ar / deterministic" in summary
    assert (grid["out"] / "variants.png").stat().st_size > 5_000


def test_closed_loop_ends_and_the_paired_test_against_constant_velocity(grid: dict) -> None:
    """How episodes ended, per run over seeds, and each variant minus the reference drive's
    constant-velocity driver on the same episodes, recomputed from the scores written."""
    m, drive = grid["metrics"], grid["drive"]
    res = m["variants"]["ar / residual"]
    completed = [sum(v == 1.0 for v in drive[k]) for k in ("res_s0", "res_s1")]
    assert res["closed_loop"]["ends"]["completed"]["mean"] == pytest.approx(np.mean(completed))
    assert res["closed_loop"]["ends"]["collision"]["mean"] == pytest.approx(
        4 - np.mean(completed))
    cv = m["baselines"]["constant_velocity"]["closed_loop"]
    assert cv["ds"]["mean"] == pytest.approx(100 * np.mean(CV_DS))
    assert cv["ends"]["completed"]["mean"] == 1.0
    seed_mean = (np.asarray(drive["res_s0"]) + np.asarray(drive["res_s1"])) / 2
    t = res["model_minus_cv_closed_loop"]
    assert t["ds"]["n"] == 4
    assert t["ds"]["mean"] == pytest.approx(100 * float((seed_mean - CV_DS).mean()))
    succ = np.mean([[v == 1.0 for v in drive[k]] for k in ("res_s0", "res_s1")], 0)
    assert t["success"]["mean"] == pytest.approx(
        100 * float((succ - np.equal(CV_DS, 1.0)).mean()))
    det = m["variants"]["ar / deterministic"]["model_minus_cv_closed_loop"]["ds"]
    assert det["mean"] == pytest.approx(100 * float((np.asarray(drive["det_s0"]) - CV_DS).mean()))
    summary = (grid["out"] / "summary.md").read_text()
    assert "How the episodes ended" in summary and "| driver | collision | completed |" in summary
    assert f"- ar / residual: DS {t['ds']['mean']:+.1f}" in summary


def test_paired_bootstrap_properties() -> None:
    rng = np.random.default_rng(0)
    a = rng.normal(size=400)
    shift = paired_bootstrap(a + 0.5, a)  # a constant difference: no spread at all
    assert shift["mean"] == pytest.approx(0.5) and shift["lo"] == pytest.approx(0.5)
    assert shift["hi"] == pytest.approx(0.5) and shift["p"] == 0.0
    noise = paired_bootstrap(a, rng.normal(size=400))
    assert noise["lo"] < 0 < noise["hi"] and noise["p"] > 0.05
    # the interval's half-width is about 1.96 standard errors
    d = a - rng.normal(size=400)
    t = paired_bootstrap(d, np.zeros(400), n=4000)
    assert (t["hi"] - t["lo"]) / 2 == pytest.approx(1.96 * d.std() / np.sqrt(400), rel=0.1)


def test_variant_names_ignore_the_seed_and_name_what_differs() -> None:
    base = TrainConfig(seed=3, model={"decision": "query", "flow": "full"}).to_dict()
    assert variant_of(base) == "query / full"
    assert variant_of(base, [{**base, "seed": 9}]) == "query / full"
    # the stage-2 cache is exact: its size makes no other variant
    assert variant_of(base, [{**base, "stage2_cache_mb": 0.0}]) == "query / full"
    other = {**base, "lr": 5e-4}
    assert variant_of(other, [base, other]) == "query / full (lr=0.0005)"
    assert variant_of(base, [base, other]) == "query / full (lr=0.001)"
    # what the vision reads is a variant; the frame size the dataset fixes is not
    cam = {**base, "model": {**base["model"], "vision": "patch", "scene": "none",
                             "image_size": [224, 224]}}
    assert variant_of(cam, [base, cam]) == "query / full (scene=none, vision=patch)"
    # a setting that differs only from another decision's runs names the run that departs
    # from the default, not the one that keeps it (an ablation grid's none alone samples)
    none = {**base, "model": {**base["model"], "decision": "none", "candidate_sample": 12}}
    assert variant_of(none, [base, none]) == "none / full (candidate_sample=12)"
    assert variant_of(base, [base, none]) == "query / full"
    # ... and among runs of the same decision and flow it names both sides, as before
    none0 = {**none, "model": {**none["model"], "candidate_sample": 0}}
    assert variant_of(none0, [base, none, none0]) == "none / full (candidate_sample=0)"
    # a bare decision / flow stands for the one variant of it (compare's --order)
    names = ["none / full (candidate_sample=12)", "query / full"]
    assert resolve_variant("none / full", names) == names[0]
    assert resolve_variant("query / full", names) == "query / full"
    assert resolve_variant("ar / full", names) == "ar / full"  # none: left to be refused
    two = ["ar / full (lr=0.001)", "ar / full (lr=0.0005)"]
    assert resolve_variant("ar / full", two) == "ar / full"  # ambiguous: not guessed
    # a training setting (no model default to depart from) is named on both
    fast = {**base, "model": {**base["model"], "decision": "ar"}, "lr": 5e-4}
    assert variant_of(fast, [base, fast]) == "ar / full (lr=0.0005)"
    assert variant_of(base, [base, fast]) == "query / full (lr=0.001)"


def test_bad_reports_are_one_line_errors(grid: dict, tmp_path: Path) -> None:
    res = CliRunner().invoke(app, ["compare", str(grid["root"] / "ds"), "-o",
                                   str(tmp_path / "c")])
    assert res.exit_code == 2 and "expected eval or drive" in res.output
    assert not (tmp_path / "c").exists()
    res = CliRunner().invoke(app, ["compare", str(grid["root"] / "res_s0.eval"), "-o",
                                   str(tmp_path / "c"), "--order", "nope"])
    assert res.exit_code == 2 and "unknown variant" in res.output
    with pytest.raises(Exception, match="no reports"):
        compare([], tmp_path / "d")
    import shutil

    bad = tmp_path / "bad.eval"
    shutil.copytree(grid["root"] / "res_s0.eval", bad)
    (bad / "predictions.npz").write_bytes(b"garbage")
    res = CliRunner().invoke(app, ["compare", str(bad), "-o", str(tmp_path / "e")])
    assert res.exit_code == 2 and "predictions.npz: not an .npz archive" in res.output
    assert not (tmp_path / "e").exists()


def test_paired_comfort_test_matches_an_independent_count(grid: dict) -> None:
    """The adjacent-variant comfort test: per expert row, the share of a variant's seeds whose
    plan passes Bench2Drive's bounds (recomputed here from the predictions), a - b in points."""
    from anchortools.evaluate.comfort import comfort_pass

    root = grid["root"]

    def per_row(name: str) -> dict[str, float]:
        z = np.load(root / f"{name}.eval" / "predictions.npz")
        ex = np.asarray(z["kind"]).astype(str) != "dream"
        ok = comfort_pass(z["trajectory"].astype(np.float64)[ex], 0.25, "savgol")["all"]
        ids = np.asarray(z["sample_id"]).astype(str)[ex].tolist()
        return dict(zip(ids, ok.astype(float), strict=True))

    r0, r1, d0 = per_row("res_s0"), per_row("res_s1"), per_row("det_s0")
    keys = sorted(set(r0) & set(r1) & set(d0))
    want = 100 * np.mean([(r0[k] + r1[k]) / 2 - d0[k] for k in keys])
    (t,) = grid["metrics"]["paired_tests"]
    assert t["expert_comfort"]["n"] == len(keys)
    assert t["expert_comfort"]["mean"] == pytest.approx(want, abs=1e-9)
    assert "expert comfort (points)" in (grid["out"] / "summary.md").read_text()


def test_runs_of_the_same_flags_from_code_with_other_defaults_are_told_apart(
        grid: dict, tmp_path: Path) -> None:
    """Variants come from the resolved model settings, not only the flags given: a run whose
    resolved config differs in a default (here the flow space) is its own variant, while the
    fitted values that differ between seeds (scales, temperature) never split one."""
    import shutil

    root = grid["root"]
    alt_run, alt_eval = tmp_path / "alt_run", tmp_path / "alt.eval"
    shutil.copytree(root / "res_s0", alt_run)
    shutil.copytree(root / "res_s0.eval", alt_eval)
    man = json.loads((alt_run / "manifest.json").read_text())
    man["parameters"]["model"]["flow_space"] = "coordinate"
    man["parameters"]["model"].pop("flow_basis", None)
    (alt_run / "manifest.json").write_text(json.dumps(man))
    ev = json.loads((alt_eval / "manifest.json").read_text())
    ev["inputs"]["run"]["path"] = str(alt_run)
    (alt_eval / "manifest.json").write_text(json.dumps(ev))
    m = compare([root / "res_s0.eval", root / "res_s1.eval", alt_eval], tmp_path / "cmp")
    assert set(m["variants"]) == {"ar / residual (flow_space=coordinate)",
                                  "ar / residual (flow_space=principal)"}
    assert m["variants"]["ar / residual (flow_space=principal)"]["seeds"] == [0, 1]


def test_runs_on_datasets_built_otherwise_are_other_variants(grid: dict, tmp_path: Path
                                                             ) -> None:
    """Two runs of the same flags, one on a dataset with recovery rows: the dataset's build
    parameters (read from the dataset the run's manifest names) tell them apart."""
    import shutil

    root = grid["root"]
    shutil.copytree(root / "ds", tmp_path / "ds_shift")
    man = json.loads((tmp_path / "ds_shift" / "manifest.json").read_text())
    assert man["parameters"]["augment"] is None
    man["parameters"]["augment"] = {"kind": "shift", "lateral_m": 1.0}
    man["parameters"]["seed"] = 7  # a per-seed dataset is not a variant
    (tmp_path / "ds_shift" / "manifest.json").write_text(json.dumps(man))
    shutil.copytree(root / "res_s1", tmp_path / "res_s1")
    run_man = json.loads((tmp_path / "res_s1" / "manifest.json").read_text())
    run_man["inputs"]["dataset"]["path"] = str(tmp_path / "ds_shift")
    (tmp_path / "res_s1" / "manifest.json").write_text(json.dumps(run_man))
    shutil.copytree(root / "res_s1.eval", tmp_path / "res_s1.eval")
    ev_man = json.loads((tmp_path / "res_s1.eval" / "manifest.json").read_text())
    ev_man["inputs"]["run"]["path"] = str(tmp_path / "res_s1")
    (tmp_path / "res_s1.eval" / "manifest.json").write_text(json.dumps(ev_man))

    out = compare([root / "res_s0.eval", tmp_path / "res_s1.eval"], tmp_path / "cmp")
    names = set(out["variants"])
    assert names == {"ar / residual (data.augment=none)",
                     "ar / residual (data.augment=shift)"}, names
    # the same two runs on one dataset are one variant over two seeds
    out = compare([root / "res_s0.eval", root / "res_s1.eval"], tmp_path / "cmp1")
    assert len(out["variants"]) == 1
