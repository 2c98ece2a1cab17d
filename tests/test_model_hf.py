"""The Hugging Face backbone: a tiny random Qwen2 saved locally, loaded through ``load_hf``."""

from __future__ import annotations

import pytest
import torch

transformers = pytest.importorskip("transformers")
tokenizers = pytest.importorskip("tokenizers")

from anchortools.dataset.prompts import TARGET_POINT_TOKEN, anchor_token  # noqa: E402
from anchortools.errors import InputError  # noqa: E402
from anchortools.model.config import ModelConfig  # noqa: E402
from anchortools.model.hf import load_hf  # noqa: E402
from anchortools.model.planner import AnchorVLA  # noqa: E402
from anchortools.model.processor import Processor  # noqa: E402
from anchortools.model.tokenizer import build_tokenizer  # noqa: E402
from anchortools.testing.batches import synthetic_anchors, synthetic_batch  # noqa: E402

K, T, H, A = 12, 6, 4, 3


def _save_tiny_qwen(path, texts):
    pieces = build_tokenizer(texts, 0).vocab  # the LM knows none of the <...> tokens
    words = ["<pad>", "<unk>", *(w for w in pieces if not w.startswith("<"))]
    vocab = {w: i for i, w in enumerate(words)}
    wl = tokenizers.Tokenizer(tokenizers.models.WordLevel(vocab, unk_token="<unk>"))
    wl.pre_tokenizer = tokenizers.pre_tokenizers.Whitespace()
    tok = transformers.PreTrainedTokenizerFast(tokenizer_object=wl, unk_token="<unk>",
                                               pad_token="<pad>")
    tok.save_pretrained(path)
    cfg = transformers.Qwen2Config(vocab_size=len(vocab), hidden_size=32, intermediate_size=64,
                                   num_hidden_layers=2, num_attention_heads=4,
                                   num_key_value_heads=2, max_position_embeddings=256,
                                   tie_word_embeddings=True)
    torch.manual_seed(0)
    transformers.Qwen2ForCausalLM(cfg).save_pretrained(path)
    return len(vocab)


@pytest.fixture(scope="module")
def hf_setup(tmp_path_factory):
    path = tmp_path_factory.mktemp("tiny_qwen")
    anchors = synthetic_anchors(K, T)
    batch = synthetic_batch(anchors, 6, H, A, seed=1)
    n_base = _save_tiny_qwen(path, batch["prompt"] + batch["answer"])
    lm, tok = load_hf(path, K)
    cfg = ModelConfig(num_anchors=K, steps=T, history_steps=H, max_agents=A, agent_features=8,
                      hidden=32, heads=4, top_m=3, backbone="hf", hf_path=str(path))
    return cfg, anchors, Processor(tok, cfg)(batch), lm, tok, n_base


def test_load_hf_adds_special_tokens(hf_setup):
    _, _, _batch, lm, tok, n_base = hf_setup
    ids = tok.anchor_ids
    assert len(set(ids)) == K and min(ids) >= n_base
    assert lm.get_input_embeddings().num_embeddings >= tok.vocab_size
    enc = tok.encode(f"go {TARGET_POINT_TOKEN}{TARGET_POINT_TOKEN} {anchor_token(3)}")
    assert enc[-1] == tok.token_id(anchor_token(3))
    assert enc.count(tok.token_id(TARGET_POINT_TOKEN)) == 2


def test_hf_backbone_losses_and_predict(hf_setup):
    cfg, anchors, batch, lm, tok, _ = hf_setup
    model = AnchorVLA(cfg, anchors, tok, lm=lm)
    loss1, logs1 = model.stage1_loss(batch)
    assert torch.isfinite(loss1) and logs1["lm_tokens"] > 0
    loss1.backward()
    assert model.backbone.lm.get_input_embeddings().weight.grad is not None
    model.zero_grad(set_to_none=True)
    loss2, _ = model.stage2_loss(batch)
    loss2.backward()
    assert all(p.grad is None for p in model.backbone_parameters())
    assert any(p.grad is not None for p in model.darf_parameters())
    pred = model.predict(batch, generator=torch.Generator().manual_seed(0))
    assert pred.candidates.shape == (6, 3, T, 2)
    rows = torch.arange(6)
    assert torch.equal(pred.trajectory, pred.candidates[rows, pred.chosen])
    # the AR head reads the LM's own logits at the control position, after the generated answer
    assert len(pred.answers) == 6
    b = model._batch(batch)
    with torch.no_grad():
        answers = model._generate(b)[3]
    seq = model._encode(b, answers)
    hidden = model.backbone(seq.embeds, seq.mask)
    full = lm(inputs_embeds=seq.embeds, attention_mask=seq.mask.long()).logits
    ar = full[rows, seq.ctrl_pos][:, tok.anchor_ids]
    torch.testing.assert_close(pred.anchor_logits, ar, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(model.backbone.logits(hidden), full, rtol=1e-4, atol=1e-5)


def test_hf_model_loads_from_config_path(hf_setup):
    cfg, anchors, batch, _, tok, _ = hf_setup
    model = AnchorVLA(cfg, anchors, tok)  # loads hf_path itself
    assert model.predict(batch).trajectory.shape == (6, T, 2)


def test_load_hf_bad_path(tmp_path):
    with pytest.raises(InputError):
        load_hf(tmp_path / "missing", K)
    with pytest.raises(InputError):
        load_hf(tmp_path, K)


def test_hf_run_is_portable_and_exports_a_from_pretrained_folder(tmp_path):
    """A run trained on a local HF LM keeps the tokenizer (with the anchor tokens) and the LM's
    config in RUN/hf: with the source folder deleted, load_run rebuilds the same model (same
    predictions); export_hf writes a folder that transformers' from_pretrained loads with the
    fine-tuned weights."""
    import shutil

    import numpy as np

    from anchortools.dataset.build import make_dataset
    from anchortools.model.run import export_hf, load_run
    from anchortools.testing.stores import write_synthetic_codebook, write_synthetic_stores
    from anchortools.train.config import TrainConfig
    from anchortools.train.loop import train

    write_synthetic_stores(tmp_path, n_logs=3, duration_s=12.0, sample_every=6, seed=2)
    write_synthetic_codebook(tmp_path / "cb", k=16)
    make_dataset(tmp_path / "samples", tmp_path / "cb", tmp_path / "ds",
                 logs_dir=tmp_path / "logs", seed=0)
    import polars as pl

    rows = pl.read_parquet(tmp_path / "ds" / "train" / "part-0.parquet",
                           columns=["prompt", "answer"])
    src = tmp_path / "qwen"
    _save_tiny_qwen(src, [*rows["prompt"].to_list(), *rows["answer"].to_list()])
    cfg = TrainConfig(stage1_epochs=1, stage2_epochs=1, batch_size=16,
                      model={"backbone": "hf", "hf_path": str(src), "hidden": 32, "heads": 4,
                             "darf_layers": 1, "top_m": 3, "max_prompt_tokens": 48})
    run = tmp_path / "run"
    train(tmp_path / "ds", None, run, cfg, progress=False)
    assert (run / "hf" / "config.json").is_file() and (run / "hf" / "tokenizer.json").is_file()
    before = load_run(run)
    from anchortools.dataset.torch_dataset import AnchorDataset

    ds = AnchorDataset(tmp_path / "ds", "val")
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=4)))
    gen = torch.Generator().manual_seed(0)
    want = before.model.predict(before.processor(batch), generator=gen).trajectory
    shutil.rmtree(src)  # the source LM is gone
    after = load_run(run)
    gen = torch.Generator().manual_seed(0)
    torch.testing.assert_close(after.model.predict(after.processor(batch), generator=gen)
                               .trajectory, want)
    out = export_hf(run, tmp_path / "export")
    lm = transformers.AutoModelForCausalLM.from_pretrained(str(out), local_files_only=True)
    tok = transformers.AutoTokenizer.from_pretrained(str(out), local_files_only=True)
    assert tok.convert_tokens_to_ids(anchor_token(5)) == after.model.tokenizer.anchor_ids[5]
    ours = after.model.backbone.lm.state_dict()
    for name, value in lm.state_dict().items():
        np.testing.assert_array_equal(value.numpy(), ours[name].numpy())
    with pytest.raises(InputError):  # exists: not replaced without overwrite
        export_hf(run, out)
