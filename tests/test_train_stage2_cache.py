"""Stage 2's cached context: the same losses and DARF gradients as running the frozen parts,
for the default decision with and without the patch vision stem; the trainer with and
without it; its memory bound and the refusals."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from anchortools.dataset.build import make_dataset
from anchortools.dataset.torch_dataset import AnchorDataset
from anchortools.model.config import ModelConfig
from anchortools.model.planner import AnchorVLA
from anchortools.model.processor import Processor
from anchortools.model.tokenizer import build_tokenizer
from anchortools.testing.images import add_images
from anchortools.testing.stores import write_synthetic_codebook, write_synthetic_stores
from anchortools.train import loop
from anchortools.train.batches import SplitBatches
from anchortools.train.config import TrainConfig
from anchortools.train.loop import train
from anchortools.train.stage2_cache import Stage2Cache, cache_problem, estimate_mb

SIZE = 64
K = 16
pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("s2cache")
    write_synthetic_stores(root, n_logs=4, duration_s=12.0, sample_every=4, seed=3)
    write_synthetic_codebook(root / "cb", k=K)
    make_dataset(root / "samples", root / "cb", root / "plain", logs_dir=root / "logs", seed=0)
    shutil.copytree(root / "plain", root / "img")
    add_images(root / "img", size=(SIZE, SIZE), history_frames=1, missing=0.2, seed=0)
    return {"plain": root / "plain", "img": root / "img", "cb": root / "cb"}


def _model(ds_dir: Path, vision: str) -> tuple[AnchorVLA, SplitBatches]:
    ds = AnchorDataset(ds_dir, "train", images=vision != "none")
    anchors = torch.from_numpy(np.load(ds_dir / "codebook" / "anchors.npy"))
    k = int(anchors.shape[0])
    texts = [str(t) for t in ds.data["prompt"]] + [str(t) for t in ds.data["answer"]]
    tok = build_tokenizer(texts, k)
    cfg = ModelConfig(num_anchors=k, steps=int(anchors.shape[1]), history_steps=4,
                      max_agents=int(ds.data["agents"].shape[1]),
                      agent_features=int(ds.data["agents"].shape[2]), hidden=32, heads=2,
                      layers=1, darf_layers=1, top_m=4, max_prompt_tokens=32,
                      candidate_temperature=1.0, vision=vision,
                      image_size=None if vision == "none" else [SIZE, SIZE], history_frames=1)
    torch.manual_seed(0)
    model = AnchorVLA(cfg, anchors.float(), tok)
    with torch.no_grad():  # DARF's velocity head starts at zero: let the context show
        for p in model.darf.vel_head[2].parameters():
            p.normal_(0, 0.1)
    return model, SplitBatches(ds, Processor(tok, cfg).table(ds.data), agents=True)


@pytest.mark.parametrize("vision", ["none", "patch"])
def test_cached_context_gives_the_same_losses_and_darf_gradients(data, vision) -> None:
    model, sb = _model(data["img" if vision == "patch" else "plain"], vision)
    assert model.config.decision == ModelConfig.decision  # the default decision
    assert cache_problem(model) is None
    params = loop._stage_params(model, 2)
    model.train()
    cache = Stage2Cache(model, sb, 8, torch.device("cpu"))
    real = cache.counts.sum()
    assert cache.states.shape == (real, 32) and cache.logits is not None
    assert cache.nbytes <= estimate_mb(model, [sb]) * 2 ** 20
    order = sb.epoch(8, torch.Generator().manual_seed(5), length_buckets=2)
    assert len(order) > 2
    for i, rows in enumerate(order):
        batch = sb.batch(rows)
        grads, losses = [], []
        for ctx in (None, cache.context(rows)):
            torch.manual_seed(100 + i)  # the Gumbel top-M and the flow draws: the same
            loss, logs = model(batch, 2, context=ctx)
            model.zero_grad(set_to_none=True)
            loss.backward()
            grads.append([p.grad.clone() for p in params])
            losses.append((float(loss.detach()), logs["nearest_in_topm"]))
        assert losses[0][0] == pytest.approx(losses[1][0], abs=1e-6)
        assert losses[0][1] == losses[1][1]
        for a, b in zip(*grads, strict=True):
            torch.testing.assert_close(a, b, atol=1e-6, rtol=1e-5)
        # the frozen parts do not run: a cached context alone makes the loss
        hidden, mask, logits = model.stage2_context(batch)
        ch, cm, cl = cache.context(rows)
        assert cm.dtype == torch.bool and torch.equal(cm, mask.bool())
        torch.testing.assert_close(ch, hidden * mask[..., None], atol=1e-6, rtol=1e-5)
        torch.testing.assert_close(cl, logits, atol=1e-6, rtol=1e-5)


def test_dropout_in_a_frozen_part_is_not_cached(data) -> None:
    model, _ = _model(data["plain"], "none")
    model.scene.extra = nn.Dropout(0.1)
    assert "dropout 0.1" in str(cache_problem(model))
    model.scene.extra = nn.Dropout(0.0)
    assert cache_problem(model) is None


def _train(data, out: Path, **kw) -> tuple[dict, dict]:
    cfg = TrainConfig(stage1_epochs=1, stage2_epochs=2, batch_size=16, lr=3e-3,
                      tune_inference=False, schedule="constant",
                      model={"hidden": 32, "layers": 1, "heads": 2, "darf_layers": 1,
                             "top_m": 4, "max_prompt_tokens": 32}, **kw)
    s = train(data["plain"], data["cb"], out, cfg, progress=False)
    return s, json.loads((out / "manifest.json").read_text())


def test_trainer_with_and_without_the_cache_agree(data, tmp_path) -> None:
    s_on, m_on = _train(data, tmp_path / "on")
    s_off, m_off = _train(data, tmp_path / "off", stage2_cache_mb=0.0)
    s_small, m_small = _train(data, tmp_path / "small", stage2_cache_mb=1e-6)
    assert not any("not cached" in w for w in m_on["warnings"] + m_off["warnings"])
    assert any("not cached" in w and "stage2_cache_mb" in w for w in m_small["warnings"])
    for s in (s_off, s_small):
        assert len(s["history"]) == len(s_on["history"]) == 3
        for a, b in zip(s_on["history"], s["history"], strict=True):
            assert a["train_loss"] == pytest.approx(b["train_loss"], abs=1e-5)
            assert a["val_loss"] == pytest.approx(b["val_loss"], abs=1e-5)
    from safetensors.torch import load_file

    w_on = load_file(str(tmp_path / "on/checkpoints/last/model.safetensors"))
    w_off = load_file(str(tmp_path / "off/checkpoints/last/model.safetensors"))
    # a few parameters get a gradient that is 0 but for rounding (the key biases of the
    # attention and the confidence head's output bias shift every logit of a softmax alike),
    # which AdamW scales up to steps of the learning rate: those drift by at most lr per
    # stage-2 step; every other weight agrees
    assert w_on.keys() == w_off.keys()
    steps2 = s_on["step"] - s_on["history"][0]["step"]
    diff = torch.cat([(w_on[k] - w_off[k]).abs().flatten() for k in w_on if k.startswith("darf.")])
    assert float(diff.max()) <= 3e-3 * steps2 * 1.01
    assert float((diff <= 1e-5).float().mean()) > 0.95
    for k in w_on:
        if not k.startswith("darf."):  # frozen in stage 2, the same stage 1
            assert torch.equal(w_on[k], w_off[k]), k


def test_stage2_cache_mb_must_not_be_negative() -> None:
    with pytest.raises(ValueError, match="stage2_cache_mb"):
        TrainConfig(stage2_cache_mb=-1.0)


def test_a_split_without_rows_is_cached_empty(tmp_path) -> None:
    """Two logs: the val split holds no row. Its cache is empty and stage 2 still trains (it
    failed with 'a batch needs at least one row')."""
    write_synthetic_stores(tmp_path, n_logs=2, duration_s=10.0, sample_every=8, seed=1)
    write_synthetic_codebook(tmp_path / "cb", k=K)
    make_dataset(tmp_path / "samples", tmp_path / "cb", tmp_path / "ds",
                 logs_dir=tmp_path / "logs", seed=0, mix="driving=1")
    assert len(AnchorDataset(tmp_path / "ds", "val", images=False)) == 0
    cfg = TrainConfig(stage1_epochs=1, stage2_epochs=1, batch_size=16, lr=3e-3,
                      model={"hidden": 16, "layers": 1, "heads": 2, "darf_layers": 1,
                             "top_m": 3, "max_prompt_tokens": 48})
    out = train(tmp_path / "ds", tmp_path / "cb", tmp_path / "run", cfg, progress=False)
    assert len(out["history"]) == 2
    man = json.loads((tmp_path / "run" / "manifest.json").read_text())
    assert not any("not cached" in w for w in man["warnings"])


def test_the_cli_flag_sets_the_cache_and_a_tiny_one_warns(data, tmp_path) -> None:
    """``train --stage2-cache-mb``: the value reaches the run's saved config; a cache too small
    for the split is refused with the manifest's warning, 0 turns it off without one; a
    negative value is a usage error (exit 2, nothing written)."""
    from typer.testing import CliRunner

    from anchortools.cli.main import app

    base = ["train", str(data["plain"]), "--codebook", str(data["cb"]), "--stage1-epochs", "1",
            "--stage2-epochs", "1", "--hidden", "32", "--batch-size", "16"]
    for mb, warned in (("0", False), ("0.000001", True)):
        out = tmp_path / f"mb{mb}"
        res = CliRunner().invoke(app, [*base, "-o", str(out), "--stage2-cache-mb", mb])
        assert res.exit_code == 0, res.output
        state = json.loads((out / "checkpoints" / "last" / "state.json").read_text())
        assert state["train_config"]["stage2_cache_mb"] == float(mb)
        warnings = json.loads((out / "manifest.json").read_text())["warnings"]
        assert any("not cached" in w for w in warnings) == warned
    res = CliRunner().invoke(app, [*base, "-o", str(tmp_path / "neg"), "--stage2-cache-mb", "-1"])
    assert res.exit_code == 2 and not (tmp_path / "neg").exists()
