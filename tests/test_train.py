"""Two-stage training end to end on a tiny synthetic dataset (tiny model, CPU)."""

from __future__ import annotations

import contextlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file
from typer.testing import CliRunner

from anchortools.anchors.residuals import build_residual_stats
from anchortools.cli.main import app
from anchortools.dataset.build import make_dataset
from anchortools.errors import InputError
from anchortools.store import file_sha256
from anchortools.testing.stores import write_synthetic_codebook, write_synthetic_stores
from anchortools.train.config import TrainConfig
from anchortools.train.loop import train

TINY = {"hidden": 32, "layers": 1, "heads": 2, "darf_layers": 1, "top_m": 4,
        "max_prompt_tokens": 48}


def tiny_cfg(e1: int, e2: int, **kw) -> TrainConfig:
    model = kw.pop("model", dict(TINY))
    return TrainConfig(stage1_epochs=e1, stage2_epochs=e2, batch_size=16, lr=3e-3,
                       model=model, **kw)


def make_data(root: Path) -> dict[str, Path]:
    """Synthetic stores -> 48-anchor codebook -> dataset (with agents) -> residual stats."""
    write_synthetic_stores(root, n_logs=5, duration_s=14.0, sample_every=4, seed=1)
    write_synthetic_codebook(root / "cb", k=48)
    make_dataset(root / "samples", root / "cb", root / "ds", logs_dir=root / "logs", seed=0)
    build_residual_stats(root / "samples", root / "cb", root / "res")
    return {"ds": root / "ds", "cb": root / "cb", "res": root / "res"}


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    torch.set_num_threads(2)
    return make_data(tmp_path_factory.mktemp("train"))


@pytest.fixture(scope="module")
def run(data: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> dict:
    out = tmp_path_factory.mktemp("run") / "run"
    summary = train(data["ds"], data["cb"], out, tiny_cfg(2, 2), residuals=data["res"],
                    progress=False)
    return {"dir": out, "summary": summary}


def _weights(run_dir: Path) -> dict[str, torch.Tensor]:
    return load_file(str(run_dir / "checkpoints" / "last" / "model.safetensors"))


def test_losses_decrease_and_files_exist(run: dict, data: dict[str, Path]) -> None:
    hist = run["summary"]["history"]
    assert [h["stage"] for h in hist] == [1, 1, 2, 2]
    for stage in (1, 2):
        tr = [h["train_loss"] for h in hist if h["stage"] == stage]
        va = [h["val_loss"] for h in hist if h["stage"] == stage]
        assert tr[-1] < tr[0] and va[-1] < va[0], (stage, tr, va)
    d = run["dir"]
    for f in ("checkpoints/last/model.safetensors", "checkpoints/last/optimizer.pt",
              "checkpoints/last/state.json", "tokenizer.json", "manifest.json", "anchors.npy"):
        assert (d / f).is_file(), f
    state = json.loads((d / "checkpoints/last/state.json").read_text())
    cb_meta = json.loads((data["cb"] / "codebook.json").read_text())
    assert state["codebook_sha256"] == cb_meta["anchors_sha256"]
    assert state["dataset_info_sha256"] == file_sha256(data["ds"] / "info.json")
    assert state["stage"] == 2 and state["epochs_done"] == 4 and state["step"] == hist[-1]["step"]
    assert state["model_config"]["hidden"] == 32 and state["model_config"]["num_anchors"] == 48
    res = json.loads((data["res"] / "residuals.json").read_text())
    assert state["model_config"]["residual_scale"] == pytest.approx(res["scales"]["residual_std"])
    man = json.loads((d / "manifest.json").read_text())
    assert man["kind"] == "run" and man["complete"] and len(man["epochs"]) == 4
    assert man["inputs"]["codebook"]["anchors_sha256"] == state["codebook_sha256"]
    np.testing.assert_array_equal(np.load(d / "anchors.npy"), np.load(data["cb"] / "anchors.npy"))


def test_resume_gives_the_uninterrupted_weights(data: dict[str, Path], tmp_path: Path) -> None:
    # growing the epoch counts on resume: a constant rate (a cosine schedule spans the counts)
    full, part = tmp_path / "full", tmp_path / "part"
    const = {"schedule": "constant"}
    s_full = train(data["ds"], data["cb"], full, tiny_cfg(1, 2, **const), residuals=data["res"],
                   progress=False)
    # stage 1 only, then resume into stage 2 (new optimizer), then resume inside stage 2
    s1 = train(data["ds"], data["cb"], part, tiny_cfg(1, 0, **const), residuals=data["res"],
               progress=False)
    w1 = _weights(part)
    train(data["ds"], data["cb"], part, tiny_cfg(1, 1, **const), resume=True, progress=False)
    w2 = _weights(part)
    changed = {k for k in w1 if not torch.equal(w1[k], w2[k])}
    assert changed and all(k.startswith("darf.") for k in changed), sorted(changed)[:5]
    s3 = train(data["ds"], data["cb"], part, tiny_cfg(1, 2, **const), resume=True,
               progress=False)
    assert s3["step"] == s_full["step"] == 3 * s1["step"]
    assert len(s3["history"]) == 3 and s3["history"][:1] == s1["history"]
    wf, wp = _weights(full), _weights(part)
    assert wf.keys() == wp.keys()
    for k in wf:
        assert torch.equal(wf[k], wp[k]), k
    assert s3["history"][-1]["train_loss"] == s_full["history"][-1]["train_loss"]


def test_interrupted_run_resumes_to_the_same_weights(data: dict[str, Path],
                                                     tmp_path: Path) -> None:
    """The default schedule (warm-up + cosine), best-epoch selection and the calibrated stage-2
    candidates: a run stopped after each epoch and resumed equals the uninterrupted one."""
    full, part = tmp_path / "full", tmp_path / "part"
    cfg = tiny_cfg(2, 2)
    s_full = train(data["ds"], data["cb"], full, cfg, progress=False)

    def stop(_rec: dict) -> None:
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(data["ds"], data["cb"], part, cfg, progress=False, on_epoch=stop)
    for _ in range(3):
        with contextlib.suppress(KeyboardInterrupt):
            train(data["ds"], data["cb"], part, cfg, resume=True, progress=False, on_epoch=stop)
    wf, wp = _weights(full), _weights(part)
    for k in wf:
        assert torch.equal(wf[k], wp[k]), k
    mf = json.loads((full / "manifest.json").read_text())
    mp = json.loads((part / "manifest.json").read_text())
    assert mf["selected"] == mp["selected"] and mf["selected"]["stage"] == 2
    assert mf["calibration"] == mp["calibration"]
    lrs = [h["lr_last"] for h in s_full["history"]]
    assert lrs[1] < lrs[0] and lrs[3] < lrs[2]  # each stage decays from its own peak
    best = load_file(str(full / "checkpoints/best/model.safetensors"))
    sel = mf["selected"]["epoch"]
    vals = [h["val_loss"] for h in mf["epochs"] if h["stage"] == 2]
    assert mf["epochs"][sel - 1]["val_loss"] == min(vals)
    if sel == 4:
        assert all(torch.equal(best[k], wf[k]) for k in wf)


def test_resume_refuses_another_codebook(run: dict, data: dict[str, Path],
                                         tmp_path: Path) -> None:
    # the run's state says it was trained with another codebook than the dataset's
    copy = tmp_path / "run"
    shutil.copytree(run["dir"], copy)
    sp = copy / "checkpoints/last/state.json"
    state = json.loads(sp.read_text())
    state["codebook_sha256"] = "0" * 64
    sp.write_text(json.dumps(state))
    before = file_sha256(copy)
    with pytest.raises(InputError, match="cannot resume"):
        train(data["ds"], data["cb"], copy, tiny_cfg(2, 3), resume=True, progress=False)
    res = CliRunner().invoke(app, ["train", str(data["ds"]), "--codebook", str(data["cb"]),
                                   "-o", str(copy), "--resume", "--stage2-epochs", "4"])
    assert res.exit_code == 2 and "cannot resume" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1
    assert file_sha256(copy) == before
    # a codebook other than the dataset's is refused up front as well
    other = tmp_path / "cb2"
    write_synthetic_codebook(other, k=30)
    res = CliRunner().invoke(app, ["train", str(data["ds"]), "--codebook", str(other),
                                   "-o", str(copy), "--resume"])
    assert res.exit_code == 2 and "codebook" in res.stderr


def test_cli_train_json_and_existing_run(data: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "cli_run"
    args = ["train", str(data["ds"]), "--codebook", str(data["cb"]), "--residuals",
            str(data["res"]), "-o", str(out), "--hidden", "32", "--stage1-epochs", "1",
            "--stage2-epochs", "1", "--batch-size", "32", "--decision", "query", "--json"]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    assert summary["epochs"] == 2 and summary["model_config"]["decision"] == "query"
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 2 and "exists" in res.stderr
    res = CliRunner().invoke(app, [*args[:-1], "--lr", "-1"])
    assert res.exit_code == 2 and "lr" in res.stderr
    res = CliRunner().invoke(app, [*args, "--overwrite", "--flow", "sideways"])
    assert res.exit_code == 2 and "flow" in res.stderr
    res = CliRunner().invoke(app, [*args, "--overwrite", "--candidate-sample", "1"])
    assert res.exit_code == 2 and "candidate_sample" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1
    assert (out / "checkpoints/last/state.json").is_file()  # the old run is still there


def test_inference_settings_are_chosen_on_validation(run: dict, data: dict[str, Path],
                                                     tmp_path: Path) -> None:
    man = json.loads((run["dir"] / "manifest.json").read_text())
    inf = man["inference"]
    table = inf["table"]
    assert [(r["noise_scale"], r["selection"]) for r in table] == [
        (1.0, "confidence"), (0.0, "confidence"), (1.0, "joint"), (0.0, "joint")]
    best = min(table, key=lambda r: r["ade"])
    assert inf["chosen"] == {"noise_scale": best["noise_scale"], "selection": best["selection"]}
    for name in ("last", "best"):
        state = json.loads((run["dir"] / "checkpoints" / name / "state.json").read_text())
        assert state["model_config"]["noise_scale"] == best["noise_scale"]
        assert state["model_config"]["selection"] == best["selection"]
    from anchortools.model.run import load_run

    cfg = load_run(run["dir"]).model_config
    assert (cfg.noise_scale, cfg.selection) == (best["noise_scale"], best["selection"])
    # a setting the user gave is kept: only the other knob is compared
    kept = tmp_path / "kept"
    train(data["ds"], data["cb"], kept, tiny_cfg(1, 1, model={**TINY, "noise_scale": 1.0}),
          progress=False)
    inf2 = json.loads((kept / "manifest.json").read_text())["inference"]
    assert {r["noise_scale"] for r in inf2["table"]} == {1.0} and len(inf2["table"]) == 2


def test_metrics_jsonl_logs_steps_and_epochs(tmp_path: Path) -> None:
    """``RUN/metrics.jsonl``: a step line every ``log_every`` steps and one line per epoch whose
    figures equal the manifest's epoch records."""
    import polars as pl

    write_synthetic_stores(tmp_path, n_logs=3, duration_s=12.0, sample_every=4, seed=5)
    write_synthetic_codebook(tmp_path / "cb", k=16)
    make_dataset(tmp_path / "samples", tmp_path / "cb", tmp_path / "ds", seed=0)
    cfg = TrainConfig(stage1_epochs=1, stage2_epochs=1, batch_size=8, log_every=2,
                      model={"hidden": 32, "layers": 1, "heads": 2, "darf_layers": 1,
                             "top_m": 4, "max_prompt_tokens": 48})
    train(tmp_path / "ds", None, tmp_path / "run", cfg, progress=False)
    lines = pl.read_ndjson(tmp_path / "run" / "metrics.jsonl")
    epochs = lines.filter(pl.col("type") == "epoch")
    steps = lines.filter(pl.col("type") == "step")
    manifest = json.loads((tmp_path / "run" / "manifest.json").read_text())
    assert epochs["epoch"].to_list() == [1, 2] == [e["epoch"] for e in manifest["epochs"]]
    assert epochs["train_loss"].to_list() == pytest.approx(
        [e["train_loss"] for e in manifest["epochs"]])
    total = manifest["epochs"][-1]["step"]
    assert steps["step"].to_list() == list(range(2, total + 1, 2))
    assert set(steps["stage"].to_list()) == {1, 2} and steps["lr"].min() > 0


def test_stage1_from_shares_the_backbone_and_trains_darf_only(tmp_path: Path) -> None:
    """A flow variant started from another run's stage 1 holds exactly that run's backbone and
    decision weights, trains stage 2 only, records where stage 1 came from, and a run that
    differs in a stage-1 setting is refused naming it."""
    write_synthetic_stores(tmp_path, n_logs=3, duration_s=12.0, sample_every=4, seed=5)
    write_synthetic_codebook(tmp_path / "cb", k=16)
    make_dataset(tmp_path / "samples", tmp_path / "cb", tmp_path / "ds", seed=0)
    tiny = {"hidden": 32, "layers": 1, "heads": 2, "darf_layers": 1, "top_m": 4,
            "max_prompt_tokens": 48}
    src = tmp_path / "res"
    train(tmp_path / "ds", None, src, TrainConfig(stage1_epochs=2, stage2_epochs=1,
                                                   batch_size=8, model=tiny), progress=False)
    det = tmp_path / "det"
    epochs: list[dict] = []
    cfg = TrainConfig(stage1_epochs=2, stage2_epochs=1, batch_size=8, stage1_from=str(src),
                      model={**tiny, "flow": "deterministic"})
    train(tmp_path / "ds", None, det, cfg, progress=False, on_epoch=epochs.append)
    assert [e["stage"] for e in epochs] == [2]  # only stage 2 ran
    a = load_file(str(src / "checkpoints" / "last" / "model.safetensors"))
    b = load_file(str(det / "checkpoints" / "last" / "model.safetensors"))
    shared = [k for k in a if not k.startswith("darf.")]
    assert shared and all(torch.equal(a[k], b[k]) for k in shared)
    assert any(not torch.equal(a[k], b[k]) for k in a if k.startswith("darf.") and k in b)
    manifest = json.loads((det / "manifest.json").read_text())
    assert [e["stage"] for e in manifest["epochs"]] == [1, 1, 2]
    assert manifest["epochs"][0]["from_run"] == str(src)
    state = json.loads((det / "checkpoints" / "last" / "state.json").read_text())
    assert state["stage1_from"]["path"] == str(src)
    with pytest.raises(InputError, match="hidden"):
        train(tmp_path / "ds", None, tmp_path / "bad",
              TrainConfig(stage1_epochs=2, stage2_epochs=1, stage1_from=str(src),
                          model={**tiny, "hidden": 64}), progress=False)
    with pytest.raises(InputError, match="--stage1-epochs"):
        train(tmp_path / "ds", None, tmp_path / "bad2",
              TrainConfig(stage1_epochs=3, stage2_epochs=1, stage1_from=str(src), model=tiny),
              progress=False)
    assert not (tmp_path / "bad").exists() and not (tmp_path / "bad2").exists()


def test_decision_none_trains_the_stage1_of_query_and_may_share_it(tmp_path: Path) -> None:
    """Decision ``none`` trains in stage 1 what ``query`` trains: from scratch with one seed the
    two stage-1 weights are equal, so ``none`` may start from ``query``'s stage 1 (and holds
    exactly its weights), while ``ar`` may not."""
    write_synthetic_stores(tmp_path, n_logs=3, duration_s=12.0, sample_every=4, seed=5)
    write_synthetic_codebook(tmp_path / "cb", k=16)
    make_dataset(tmp_path / "samples", tmp_path / "cb", tmp_path / "ds", seed=0)
    tiny = {"hidden": 32, "layers": 1, "heads": 2, "darf_layers": 1, "top_m": 4,
            "max_prompt_tokens": 48}

    def weights(run: Path) -> dict[str, torch.Tensor]:
        w = load_file(str(run / "checkpoints" / "last" / "model.safetensors"))
        return {k: v for k, v in w.items() if not k.startswith("darf.")}

    runs = {}
    for decision in ("query", "none"):
        runs[decision] = tmp_path / decision
        train(tmp_path / "ds", None, runs[decision],
              TrainConfig(stage1_epochs=2, stage2_epochs=1, batch_size=8,
                          model={**tiny, "decision": decision}), progress=False)
    q, n = weights(runs["query"]), weights(runs["none"])
    assert q.keys() == n.keys() and any(k.startswith("query_head.") for k in q)
    assert all(torch.equal(q[k], n[k]) for k in q)
    shared = tmp_path / "none_shared"
    epochs: list[dict] = []
    # a stage-2 setting such as the sampled candidates does not stop the sharing
    train(tmp_path / "ds", None, shared,
          TrainConfig(stage1_epochs=2, stage2_epochs=1, batch_size=8,
                      stage1_from=str(runs["query"]),
                      model={**tiny, "decision": "none", "candidate_sample": 5}),
          progress=False, on_epoch=epochs.append)
    assert [e["stage"] for e in epochs] == [2]
    s = weights(shared)
    assert all(torch.equal(q[k], s[k]) for k in q)
    state = json.loads((shared / "checkpoints/last/state.json").read_text())
    assert state["model_config"]["candidate_sample"] == 5
    with pytest.raises(InputError, match="decision"):
        train(tmp_path / "ds", None, tmp_path / "ar",
              TrainConfig(stage1_epochs=2, stage2_epochs=1, stage1_from=str(runs["query"]),
                          model={**tiny, "decision": "ar"}), progress=False)
    assert not (tmp_path / "ar").exists()


def test_config_file_trains_and_the_saved_config_repeats_the_run(data: dict[str, Path],
                                                                 tmp_path: Path) -> None:
    """``--config`` (TOML): its settings reach the run, flags win over it, the run saves its
    resolved settings as RUN/config.toml, and training again from that file gives the same
    weights; bad files are one line naming the file, exit 2, nothing written."""
    cfg_file = tmp_path / "exp.toml"
    cfg_file.write_text('stage1_epochs = 1\nstage2_epochs = 1\nbatch_size = 16\nseed = 3\n'
                        'lr = 3e-3\n\n[model]\nhidden = 32\nlayers = 1\nheads = 2\n'
                        'darf_layers = 1\ntop_m = 4\nmax_prompt_tokens = 48\n'
                        'decision = "query"\n')
    base = ["train", str(data["ds"]), "--codebook", str(data["cb"]), "--json"]
    res = CliRunner().invoke(app, [*base, "-o", str(tmp_path / "a"), "--config", str(cfg_file),
                                   "--seed", "4"])
    assert res.exit_code == 0, res.output
    man = json.loads((tmp_path / "a" / "manifest.json").read_text())["parameters"]["train"]
    assert man["seed"] == 4 and man["batch_size"] == 16 and man["stage1_epochs"] == 1
    assert man["model"]["decision"] == "query" and man["model"]["hidden"] == 32
    saved = tmp_path / "a" / "config.toml"
    assert saved.is_file() and not (tmp_path / "a" / "config.json").exists()
    import tomllib

    resolved = tomllib.loads(saved.read_text())
    assert resolved["seed"] == 4 and resolved["model"]["top_m"] == 4
    def set_only(d: dict) -> dict:  # TOML holds no nulls: unset settings are left out
        return {k: set_only(v) if isinstance(v, dict) else v for k, v in d.items()
                if v is not None}

    assert set_only(TrainConfig(**resolved).to_dict()) == set_only(man)
    res = CliRunner().invoke(app, [*base, "-o", str(tmp_path / "b"), "--config", str(saved)])
    assert res.exit_code == 0, res.output
    wa, wb = _weights(tmp_path / "a"), _weights(tmp_path / "b")
    assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)
    for text, why in [("stage1_epoch = 1\n", "unknown setting 'stage1_epoch'"),
                      ("[model]\nsteps = 4\n", "model.steps is set by the dataset"),
                      ("[model]\nwidth = 4\n", "model.width is not a model setting"),
                      ("lr = \n", "not valid TOML"), ("lr = -1.0\n", "lr must be > 0"),
                      ('seed = "x"\n', "seed must be an integer, got 'x'")]:
        bad = tmp_path / "bad.toml"
        bad.write_text(text)
        out = tmp_path / "never"
        res = CliRunner().invoke(app, [*base[:-1], "-o", str(out), "--config", str(bad)])
        assert res.exit_code == 2, res.output
        assert str(bad) in res.stderr and why in res.stderr, res.stderr
        assert len(res.stderr.strip().splitlines()) == 1 and not out.exists()
    plain = tmp_path / "c"
    res = CliRunner().invoke(app, [*base, "-o", str(plain), "--hidden", "32",
                                   "--stage1-epochs", "1", "--stage2-epochs", "0"])
    assert res.exit_code == 0, res.output
    saved_json = json.loads((plain / "config.json").read_text())  # no --config: JSON
    assert saved_json["stage2_epochs"] == 0 and saved_json["model"]["hidden"] == 32


def test_log_tensorboard_without_the_package_is_one_clear_error(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Without the ``tensorboard`` package (its import made to fail here), ``--log
    tensorboard`` is one line naming the package, exit 2, before any input is read; the
    library raises MissingPackage likewise."""
    import sys

    from anchortools.train.metrics_log import MissingPackage

    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)  # import -> ImportError
    out = tmp_path / "run"
    res = CliRunner().invoke(app, ["train", str(tmp_path / "no_dataset"), "-o", str(out),
                                   "--log", "tensorboard"])
    assert res.exit_code == 2, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "'tensorboard'" in lines[0]
    assert not out.exists()
    with pytest.raises(MissingPackage, match="'tensorboard' package"):
        train(tmp_path / "no_dataset", None, out, tiny_cfg(1, 0), log="tensorboard")
    res = CliRunner().invoke(app, ["train", str(tmp_path / "no_dataset"), "-o", str(out),
                                   "--log", "wandb"])
    assert res.exit_code == 2 and "--log" in res.stderr


def test_log_tensorboard_writes_the_metrics_scalars(tmp_path: Path) -> None:
    """``--log tensorboard``: ``RUN/tensorboard/`` holds the step losses and each epoch's train
    and validation loss, the values of ``RUN/metrics.jsonl``."""
    pytest.importorskip("tensorboard")
    import polars as pl
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    write_synthetic_stores(tmp_path, n_logs=3, duration_s=12.0, sample_every=4, seed=5)
    write_synthetic_codebook(tmp_path / "cb", k=16)
    make_dataset(tmp_path / "samples", tmp_path / "cb", tmp_path / "ds", seed=0)
    res = CliRunner().invoke(app, ["train", str(tmp_path / "ds"), "-o", str(tmp_path / "run"),
                                   "--hidden", "32", "--stage1-epochs", "1", "--stage2-epochs",
                                   "1", "--batch-size", "8", "--log", "tensorboard"])
    assert res.exit_code == 0, res.output
    lines = pl.read_ndjson(tmp_path / "run" / "metrics.jsonl")
    epochs = lines.filter(pl.col("type") == "epoch")
    steps = lines.filter(pl.col("type") == "step")
    acc = EventAccumulator(str(tmp_path / "run" / "tensorboard"))
    acc.Reload()

    def scalars(tag: str) -> list[tuple[int, float]]:
        return [(e.step, e.value) for e in acc.Scalars(tag)]

    assert scalars("step/loss") == [
        (s, pytest.approx(v, rel=1e-6)) for s, v in zip(steps["step"], steps["loss"],
                                                         strict=True)]
    for key in ("train_loss", "val_loss"):
        assert scalars(f"epoch/{key}") == [
            (e, pytest.approx(v, rel=1e-6)) for e, v in zip(epochs["epoch"], epochs[key],
                                                            strict=True)]


def test_tensorboard_scalars_are_the_metrics_records(tmp_path: Path,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """The scalars MetricsLog hands the SummaryWriter (a stand-in here, so this runs without
    the package): ``step/loss`` at the global step, ``epoch/train_loss`` and
    ``epoch/val_loss`` at the epoch, the JSON lines' values; a run folder that moved gets a
    writer in its new place."""
    from anchortools.train import metrics_log

    made: list[dict] = []

    class FakeWriter:
        def __init__(self, log_dir: str) -> None:
            self.rec = {"log_dir": log_dir, "scalars": [], "closed": False}
            made.append(self.rec)

        def add_scalar(self, tag: str, value: float, step: int) -> None:
            self.rec["scalars"].append((tag, value, step))

        def flush(self) -> None:
            pass

        def close(self) -> None:
            self.rec["closed"] = True

    monkeypatch.setattr(metrics_log, "require_tensorboard", lambda: FakeWriter)
    where = {"path": tmp_path / "tmp_run"}
    for p in (tmp_path / "tmp_run", tmp_path / "run"):
        p.mkdir()
    log = metrics_log.MetricsLog(lambda: where["path"], log="tensorboard")
    log.write("step", {"step": 2, "epoch": 1, "stage": 1, "loss": 1.5, "lr": 0.1})
    log.write("epoch", {"epoch": 1, "stage": 1, "train_loss": 1.25, "val_loss": None})
    where["path"] = tmp_path / "run"
    log.write("epoch", {"epoch": 2, "stage": 2, "train_loss": 0.5, "val_loss": 0.75})
    log.close()
    assert [m["log_dir"] for m in made] == [str(tmp_path / "tmp_run" / "tensorboard"),
                                            str(tmp_path / "run" / "tensorboard")]
    assert made[0]["scalars"] == [("step/loss", 1.5, 2), ("epoch/train_loss", 1.25, 1)]
    assert made[1]["scalars"] == [("epoch/train_loss", 0.5, 2), ("epoch/val_loss", 0.75, 2)]
    assert all(m["closed"] for m in made)
    plain = metrics_log.MetricsLog(lambda: where["path"])  # no log: only the JSON lines
    plain.write("step", {"step": 4, "loss": 1.0})
    assert len(made) == 2
    assert (tmp_path / "run" / "metrics.jsonl").read_text().count("\n") == 2
    with pytest.raises(ValueError, match="log"):
        metrics_log.MetricsLog(lambda: tmp_path, log="wandb")
