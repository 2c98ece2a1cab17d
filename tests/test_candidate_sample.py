"""Stage 2 on a sampled subset of the candidates (``candidate_sample``): the subset keeps the
match and draws the rest uniformly, the confidence CE over it estimates the full one, and
validation and inference are untouched."""

from __future__ import annotations

import math

import pytest
import torch

from anchortools.model.config import ModelConfig
from anchortools.model.planner import AnchorVLA, paper_distance, sample_candidates
from anchortools.model.processor import Processor
from anchortools.model.tokenizer import build_tokenizer
from anchortools.testing.batches import synthetic_anchors, synthetic_batch

K, T, H, A = 8, 6, 3, 2

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _setup(b: int = 8, **kw):
    torch.manual_seed(0)
    anchors = synthetic_anchors(K, T)
    batch = synthetic_batch(anchors, b, H, A, noise=0.5, seed=4)
    tok = build_tokenizer(batch["prompt"] + batch["answer"], K)
    cfg = ModelConfig(num_anchors=K, steps=T, history_steps=H, max_agents=A, agent_features=8,
                      hidden=32, heads=4, decision="none", **kw)
    return AnchorVLA(cfg, anchors, tok), Processor(tok, cfg)(batch), anchors


def test_the_subset_keeps_the_nearest_and_draws_the_rest_uniformly():
    b, m, s = 6000, 10, 5
    gen = torch.Generator().manual_seed(1)
    dist = torch.rand((b, m), generator=gen)
    idx, pos, log_w = sample_candidates(dist, s, gen)
    assert idx.shape == (b, s) and pos.shape == (b,) and log_w.shape == (b, s)
    assert bool((idx[:, 1:] > idx[:, :-1]).all())  # ascending, so no repeats
    rows = torch.arange(b)
    assert bool((idx[rows, pos] == dist.argmin(1)).all())
    h = s // 2
    hard = dist.topk(h, dim=1, largest=False).indices
    hits = torch.zeros(b, m).scatter_(1, idx, 1.0)
    assert bool((hits.gather(1, hard) == 1).all())  # the h nearest always
    w = torch.full((b, m), float("nan")).scatter_(1, idx, log_w)
    assert bool((w.gather(1, hard) == 0).all())
    rest = torch.ones(b, m, dtype=torch.bool).scatter_(1, hard, False)
    assert torch.allclose(w[rest & (hits == 1)], torch.tensor(math.log((m - h) / (s - h))))
    # every other candidate is drawn with probability (s - h) / (m - h) = 3/8
    rate = (hits * rest).sum(0) / rest.sum(0)
    assert float((rate - (s - h) / (m - h)).abs().max()) < 0.03
    # ties: the match (the first nearest) is kept even where others are as near
    tied = torch.zeros((4, m))
    idx, pos, _ = sample_candidates(tied, s, gen)
    assert bool((idx[torch.arange(4), pos] == 0).all())


def test_the_sampled_confidence_ce_estimates_the_full_partition_sum():
    """One row: ``exp(conf_ce + conf[match])`` is the corrected partition sum over the subset;
    its mean over draws is the full ``sum_k exp(conf_k)`` over all K (the candidates are scored
    independently, so a subset's logits are the full pass's)."""
    model, batch, anchors = _setup(b=1, candidate_sample=3)
    model.eval()
    with torch.no_grad():
        hidden, mask, _ = model.stage2_context(batch)
        ctx, cmask = model.darf.context(hidden, mask, model.ego_state(model._batch(batch)))
        cand = anchors[None]
        conf = model.darf.confidence(cand, ctx, cmask, model.anchor_offset(
            model._batch(batch), cand))[0].double()
        match = int(paper_distance(batch["trajectory"].float(), cand).argmin(1))
        full_ce = float(torch.logsumexp(conf, 0) - conf[match])
        _, logs = model.stage2_loss(batch)  # eval: every candidate
        assert logs["conf_ce"] == pytest.approx(full_ce, rel=1e-4, abs=1e-5)
        model.train()
        gen = torch.Generator().manual_seed(0)
        sums = []
        for _ in range(600):
            _, logs = model.stage2_loss(batch, generator=gen)
            sums.append(math.exp(logs["conf_ce"] + float(conf[match])))
    est = sum(sums) / len(sums)
    assert est == pytest.approx(float(torch.exp(conf).sum()), rel=0.05)
    # uncorrected, the others' share would shrink to (s - 1) / (m - 1) of it
    assert min(sums) < max(sums)  # the subsets differ


def test_training_scores_only_the_subset_and_validation_every_candidate(monkeypatch):
    model, batch, _ = _setup(candidate_sample=3)
    seen: list[int] = []
    real = model.darf.confidence

    def spy(anchors, *a, **kw):
        seen.append(anchors.shape[1])
        return real(anchors, *a, **kw)

    monkeypatch.setattr(model.darf, "confidence", spy)
    model.train()
    loss, _ = model.stage2_loss(batch, generator=torch.Generator().manual_seed(0))
    loss.backward()
    model.eval()
    with torch.no_grad():
        model.stage2_loss(batch)
        pred = model.predict(batch)
    assert seen == [3, K, K]
    assert pred.candidates.shape[1] == K


def test_a_subset_as_large_as_the_candidates_changes_nothing():
    """``candidate_sample`` >= M (every ``ar`` / ``query`` run at M = 6) is the plain loss."""
    a, batch, _ = _setup(candidate_sample=K)
    b, _, _ = _setup()
    a.train()
    b.train()
    la, _ = a.stage2_loss(batch, generator=torch.Generator().manual_seed(3))
    lb, _ = b.stage2_loss(batch, generator=torch.Generator().manual_seed(3))
    assert float(la.detach()) == pytest.approx(float(lb.detach()), rel=1e-6)


@pytest.mark.parametrize("bad", [1, -1, True, 2.5])
def test_bad_candidate_sample_is_refused(bad):
    with pytest.raises(ValueError, match="candidate_sample"):
        ModelConfig(num_anchors=K, steps=T, history_steps=H, max_agents=A, agent_features=8,
                    candidate_sample=bad)
