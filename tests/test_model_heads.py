"""DAAR heads: soft-target CE against float64, the AR head against the LM logits, the LM loss."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from anchortools.model.config import ModelConfig
from anchortools.model.heads import soft_target_ce, soft_targets
from anchortools.model.planner import AnchorVLA
from anchortools.model.processor import Processor
from anchortools.model.tokenizer import build_tokenizer
from anchortools.testing.batches import synthetic_anchors, synthetic_batch

K, T, H, A = 16, 6, 4, 3


def _model(decision="ar", **kw):
    torch.manual_seed(0)
    anchors = synthetic_anchors(K, T)
    batch = synthetic_batch(anchors, 8, H, A, seed=3)
    tok = build_tokenizer(batch["prompt"] + batch["answer"], K)
    cfg = ModelConfig(num_anchors=K, steps=T, history_steps=H, max_agents=A, agent_features=8,
                      hidden=32, heads=4, top_m=4, decision=decision, **kw)
    return AnchorVLA(cfg, anchors, tok), Processor(tok, cfg)(batch), tok


def test_soft_targets_dense_and_ce_float64():
    g = torch.Generator().manual_seed(0)
    b, n = 5, 4
    ids = torch.stack([torch.randperm(K, generator=g)[:n] for _ in range(b)])
    w = torch.softmax(torch.randn(b, n, generator=g), 1)
    logits = torch.randn(b, K, generator=g) * 3
    q = soft_targets(ids, w, K)
    qn = np.zeros((b, K))
    for i in range(b):
        for j in range(n):
            qn[i, ids[i, j]] += float(w[i, j])
    np.testing.assert_allclose(q.numpy(), qn, rtol=1e-6, atol=1e-7)
    ln = logits.double().numpy()
    lse = np.log(np.exp(ln - ln.max(1, keepdims=True)).sum(1)) + ln.max(1)
    ref = float(np.mean([-(qn[i] * (ln[i] - lse[i])).sum() for i in range(b)]))
    assert float(soft_target_ce(logits, q)) == pytest.approx(ref, rel=1e-5)


def test_soft_target_ce_is_minimised_by_q():
    g = torch.Generator().manual_seed(1)
    q = torch.softmax(torch.randn(3, K, generator=g), 1).double()
    entropy = float(-(q * q.log()).sum(1).mean())
    at_q = soft_target_ce(q.log(), q)
    assert float(at_q) == pytest.approx(entropy, rel=1e-5)
    for _ in range(50):
        other = q.log() + 0.3 * torch.randn(3, K, generator=g, dtype=torch.float64)
        assert float(soft_target_ce(other, q)) > float(at_q)
    x = q.log().clone().requires_grad_(True)
    soft_target_ce(x, q).backward()
    assert float(x.grad.abs().max()) < 1e-6  # softmax(log q) - q = 0


@pytest.mark.parametrize("decision", ["ar", "query"])
def test_decision_logits_are_what_the_loss_uses(decision):
    # the no-reasoning layout: the decision reads the prompt only, in training and inference
    model, batch, tok = _model(decision, reason_first=False)
    b = model._batch(batch)
    seq = model._encode(b, None)
    with torch.no_grad():
        hidden = model.backbone(seq.embeds, seq.mask)
    rows = torch.arange(8)
    if decision == "ar":
        full = model.backbone.logits(hidden).detach()  # (B, L, V): every position
        expected = full[rows, seq.ctrl_pos][:, tok.anchor_ids]
    else:
        with torch.no_grad():
            expected = model.query_head.head(hidden[rows, seq.query_pos])
    pred = model.predict(batch)
    assert pred.answers == []  # nothing generated without reason_first
    torch.testing.assert_close(pred.anchor_logits, expected, rtol=0, atol=1e-6)
    assert torch.equal(pred.topm_ids, expected.topk(4, dim=1).indices)
    q = soft_targets(batch["topn_ids"], batch["topn_weights"], K)
    model.config.lm_loss_weight = 0.0
    _, logs = model.stage1_loss(batch)
    assert logs["decision_ce"] == pytest.approx(float(soft_target_ce(expected, q)), rel=1e-5)


@pytest.mark.parametrize("decision", ["ar", "query"])
def test_generated_answer_precedes_the_decision(decision):
    """reason_first: predict generates the answer, then reads the decision after it; the pass
    that ends a row's generation is the same computation as encoding its final answer."""
    model, batch, tok = _model(decision, max_answer_tokens=5)
    b = model._batch(batch)
    with torch.no_grad():
        hidden, _mask, seq, answers = model._generate(b)
        ref_seq = model._encode(b, answers)
        ref = model.backbone(ref_seq.embeds, ref_seq.mask)
    assert all(len(a) <= 5 for a in answers)
    assert not any(t in tok.anchor_ids or t == tok.pad_id for a in answers for t in a)
    assert torch.equal(seq.ctrl_pos, ref_seq.ctrl_pos)
    rows = torch.arange(8)
    torch.testing.assert_close(hidden[rows, seq.ctrl_pos], ref[rows, ref_seq.ctrl_pos],
                               rtol=1e-5, atol=1e-5)
    pred = model.predict(batch)
    assert len(pred.answers) == 8
    expected = model._decision_logits(ref, ref_seq)
    torch.testing.assert_close(pred.anchor_logits, expected, rtol=1e-5, atol=1e-5)


def test_control_position_holds_the_control_token_and_ignores_the_answer():
    model, batch, tok = _model("ar", reason_first=False)
    b = model._batch(batch)
    with_ans = model._encode(b, model.answer_ids(b))
    without = model._encode(b, None)
    emb_ctrl = model.backbone.embed_tokens(torch.tensor(tok.control_id))
    rows = torch.arange(8)
    torch.testing.assert_close(without.embeds[rows, without.ctrl_pos], emb_ctrl.expand(8, -1))
    assert torch.equal(with_ans.ctrl_pos, without.ctrl_pos)
    assert with_ans.embeds.shape[1] > without.embeds.shape[1]
    h1 = model.backbone(with_ans.embeds, with_ans.mask)[rows, with_ans.ctrl_pos]
    h0 = model.backbone(without.embeds, without.mask)[rows, without.ctrl_pos]
    torch.testing.assert_close(h1, h0, rtol=1e-5, atol=1e-5)  # causal: answer comes later


def test_reason_first_decision_sees_the_answer():
    model, batch, tok = _model("ar")
    b = model._batch(batch)
    ans = model.answer_ids(b)
    seq = model._encode(b, ans)
    emb_ctrl = model.backbone.embed_tokens(torch.tensor(tok.control_id))
    rows = torch.arange(8)
    torch.testing.assert_close(seq.embeds[rows, seq.ctrl_pos], emb_ctrl.expand(8, -1))
    lens = torch.tensor([len(a) for a in ans])
    n_prompt = seq.ctrl_pos - model.scene_len - lens  # the control token right after the answer
    assert torch.equal(n_prompt, torch.tensor([len(tok.encode(p)[:96]) for p in batch["prompt"]]))
    other = [[*a[:-1], tok.token_id("<unk>")] if a else a for a in ans]
    seq2 = model._encode(b, other)
    with torch.no_grad():
        h1 = model.backbone(seq.embeds, seq.mask)[rows, seq.ctrl_pos]
        h2 = model.backbone(seq2.embeds, seq2.mask)[rows, seq2.ctrl_pos]
    changed = (h1 - h2).abs().amax(1) > 1e-5
    assert torch.equal(changed, lens > 0)  # another answer, another decision


@pytest.mark.parametrize("reason_first", [False, True])
def test_lm_loss_is_next_token_ce_on_answer_text(reason_first):
    model, batch, tok = _model("ar", reason_first=reason_first)
    i = batch["kind"].index("vqa")
    one = {k: v[i : i + 1] for k, v in batch.items()}
    _, logs = model.stage1_loss(one)
    answer_text = one["answer"][0].rsplit("<ANCHOR>", 1)[0].strip()
    ans = tok.encode(answer_text)
    b = model._batch(one)
    seq = model._encode(b, model.answer_ids(b))
    hidden = model.backbone(seq.embeds, seq.mask)[0]
    logp = torch.log_softmax(model.backbone.logits(hidden).detach().double(), -1)
    if reason_first:  # every answer token and the closing <ANCHOR>, from the token before it
        labels = [*ans, tok.control_id]
        start = int(seq.ctrl_pos[0]) - len(ans)  # first answer position
        ref = -np.mean([float(logp[start + j - 1, labels[j]]) for j in range(len(labels))])
        assert logs["lm_tokens"] == len(ans) + 1
    else:  # answer tokens after the first, after the control token
        start = int(seq.ctrl_pos[0]) + 1
        ref = -np.mean([float(logp[start + j - 1, ans[j]]) for j in range(1, len(ans))])
        assert logs["lm_tokens"] == len(ans) - 1
    assert logs["lm_ce"] == pytest.approx(ref, rel=1e-5)
    drive = batch["kind"].index("driving")
    _, logs_d = model.stage1_loss({k: v[drive : drive + 1] for k, v in batch.items()})
    if reason_first:  # a driving row learns its short answer and where the decision starts
        assert logs_d["lm_tokens"] >= 1 and "lm_ce" in logs_d
    else:
        assert logs_d["lm_tokens"] == 0 and "lm_ce" not in logs_d


def test_target_points_enter_only_through_their_placeholders():
    model, batch, _ = _model("ar")
    has_tp = torch.tensor(["<TARGET_POINT>" in p for p in batch["prompt"]])
    assert has_tp.any() and (~has_tp).any()
    moved = dict(batch, target_point=batch["target_point"] + 5.0)
    a = model.predict(batch).anchor_logits
    b = model.predict(moved).anchor_logits
    torch.testing.assert_close(a[~has_tp], b[~has_tp], rtol=0, atol=1e-6)
    assert (a[has_tp] - b[has_tp]).abs().amax(1).min() > 1e-4


def test_masked_agent_slots_are_ignored():
    model, batch, _ = _model("query")
    mask = batch["agents_mask"]
    assert (~mask).any() and mask.any()
    changed = batch["agents"] + 7.0 * (~mask)[..., None]
    a = model.predict(batch)
    b = model.predict(dict(batch, agents=changed))
    torch.testing.assert_close(a.anchor_logits, b.anchor_logits, rtol=0, atol=1e-5)
    torch.testing.assert_close(a.confidence, b.confidence, rtol=0, atol=1e-5)
    moved_real = batch["agents"] + 7.0 * mask[..., None]
    c = model.predict(dict(batch, agents=moved_real))
    assert not torch.allclose(a.anchor_logits, c.anchor_logits, atol=1e-4)


def test_processor_tokenises_and_pads_outside_the_model():
    """The processor's padded ids are the tokenizer's (prompts cut at ``max_prompt_tokens``,
    answers without their anchor suffix); the model reads ``ids[:len]`` only, so another pad
    value changes nothing; a batch that skipped the processor is refused by name."""
    from anchortools.model.processor import PROCESSED_KEYS

    model, batch, tok = _model("ar", max_prompt_tokens=12)
    assert set(PROCESSED_KEYS) <= set(batch)
    for i, p in enumerate(batch["prompt"]):
        n = int(batch["prompt_len"][i])
        assert batch["prompt_ids"][i, :n].tolist() == tok.encode(p)[:12]
        assert bool((batch["prompt_ids"][i, n:] == tok.pad_id).all())
        text = batch["answer"][i].rsplit("<ANCHOR>", 1)[0].strip()
        assert batch["answer_ids"][i, : int(batch["answer_len"][i])].tolist() == tok.encode(text)
    other = dict(batch, prompt_ids=batch["prompt_ids"].masked_fill(
        torch.arange(batch["prompt_ids"].shape[1])[None] >= batch["prompt_len"][:, None], 7))
    torch.manual_seed(1)
    a, _ = model.stage1_loss(batch)
    torch.manual_seed(1)
    b, _ = model.stage1_loss(other)
    assert torch.equal(a, b)
    raw = {k: v for k, v in batch.items() if k not in PROCESSED_KEYS}
    with pytest.raises(ValueError, match="Processor"):
        model.stage1_loss(raw)
