"""AnchorVLA end to end on the small backbone: stages, parameter groups, predictions, overfit."""

from __future__ import annotations

import pytest
import torch

from anchortools.model.config import ModelConfig
from anchortools.model.planner import AnchorVLA, paper_distance
from anchortools.model.processor import Processor
from anchortools.model.tokenizer import build_tokenizer
from anchortools.testing.batches import synthetic_anchors, synthetic_batch

K, T, H, A = 8, 6, 3, 2


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _setup(decision="ar", flow="residual", b=8, seed=4, **kw):
    torch.manual_seed(0)
    anchors = synthetic_anchors(K, T)
    batch = synthetic_batch(anchors, b, H, A, noise=0.5, seed=seed)
    tok = build_tokenizer(batch["prompt"] + batch["answer"], K)
    cfg = ModelConfig(num_anchors=K, steps=T, history_steps=H, max_agents=A, agent_features=8,
                      hidden=32, heads=4, decision=decision, flow=flow, **{"top_m": 3, **kw})
    return AnchorVLA(cfg, anchors, tok), Processor(tok, cfg)(batch), anchors


@pytest.mark.parametrize("decision", ["ar", "query", "none"])
def test_parameter_groups_partition_the_model(decision):
    model, _, _ = _setup(decision)
    groups = [model.backbone_parameters(), model.decision_parameters(), model.darf_parameters()]
    ids = [id(p) for g in groups for p in g]
    assert len(ids) == len(set(ids))
    assert set(ids) == {id(p) for p in model.parameters()}
    assert bool(groups[1]) == (decision in ("query", "none"))  # none: the auxiliary head


@pytest.mark.parametrize("decision", ["ar", "query", "none"])
def test_stage_gradients_stay_in_their_groups(decision):
    model, batch, _ = _setup(decision)
    loss, logs = model.stage1_loss(batch)
    loss.backward()
    assert all(p.grad is None for p in model.darf_parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.backbone_parameters())
    model.zero_grad(set_to_none=True)
    loss, logs = model.stage2_loss(batch)
    loss.backward()
    assert all(p.grad is None for p in model.backbone_parameters())
    assert all(p.grad is None for p in model.decision_parameters())
    assert all(p.grad is not None for p in model.darf.conf_layers.parameters())
    assert all(p.grad is not None for p in model.darf.z_mlp.parameters())
    assert set(logs) >= {"loss", "flow_l1", "conf_ce"}
    assert logs["loss"] == pytest.approx(logs["flow_l1"] + logs["conf_ce"], rel=1e-5)


@pytest.mark.parametrize("supervision", ["matched", "topm"])
@pytest.mark.parametrize("flow", ["residual", "full", "deterministic"])
def test_stage2_targets_of_every_flow_and_supervision(flow, supervision):
    """The flow's target per supervised candidate: ``tau - a_k`` (residual, deterministic) or
    ``tau`` itself (full), one per row (matched) or one per top-M candidate (topm)."""
    model, batch, anchors = _setup("query", flow, flow_supervision=supervision)
    gt = batch["trajectory"]
    a = anchors[:3][None].expand(8, 3, T, 2)
    r = model.flow_target(gt[:, None], a)
    assert r.shape == (8, 3, T, 2)
    want = gt[:, None].expand(8, 3, T, 2) if flow == "full" else gt[:, None] - a
    torch.testing.assert_close(model.flow_norm.decode(r), want.float(), rtol=1e-5, atol=1e-5)
    loss, logs = model.stage2_loss(batch)
    loss.backward()  # every combination trains
    assert torch.isfinite(loss) and logs["flow_l1"] > 0


@pytest.mark.parametrize("flow", ["residual", "full", "deterministic"])
@pytest.mark.parametrize("decision", ["ar", "query", "none"])
def test_prediction_shapes_and_selection(decision, flow):
    model, batch, _anchors = _setup(decision, flow, residual_scale=0.5, full_scale=10.0)
    pred = model.predict(batch, generator=torch.Generator().manual_seed(0))
    m = K if decision == "none" else 3
    assert pred.anchor_logits.shape == (8, K)
    assert pred.topm_ids.shape == (8, m) and pred.confidence.shape == (8, m)
    assert pred.candidates.shape == (8, m, T, 2) and pred.trajectory.shape == (8, T, 2)
    assert torch.equal(pred.chosen, pred.confidence.argmax(1))
    assert torch.equal(pred.trajectory, pred.candidates[torch.arange(8), pred.chosen])
    if decision == "none":
        assert torch.equal(pred.topm_ids, torch.arange(K).expand(8, K))
    else:
        assert torch.equal(pred.topm_ids, pred.anchor_logits.topk(3, dim=1).indices)
    assert set(pred.timings) == {"backbone", "decision", "darf"}
    assert all(v >= 0 for v in pred.timings.values())
    again = model.predict(batch, generator=torch.Generator().manual_seed(0))
    other = model.predict(batch, flow_steps=3, generator=torch.Generator().manual_seed(1))
    assert torch.equal(again.candidates, pred.candidates)
    # the confidence branch never sees the noise or the number of steps
    torch.testing.assert_close(other.confidence, pred.confidence, rtol=0, atol=0)
    if flow == "deterministic":
        torch.testing.assert_close(other.candidates, pred.candidates, rtol=0, atol=1e-6)
    else:
        assert (other.candidates - pred.candidates).abs().max() > 1e-4


def test_stage2_matches_the_nearest_anchor_among_the_top_m():
    model, batch, anchors = _setup("ar", "deterministic", flow_supervision="matched")
    model.eval()  # the plain top-M (training draws candidates with candidate_temperature)
    gt = batch["trajectory"]
    # stage 2 reads the teacher-forced sequence (the logged answer before the control token)
    with torch.no_grad():
        ctx_hidden, mask, logits = model._context(model._batch(batch))
    topm = logits.topk(model.config.top_m, dim=1).indices
    d = paper_distance(gt, anchors[topm])
    d_manual = torch.stack([torch.stack([
        (gt[i] - anchors[k]).double().norm(dim=-1).mean() for k in topm[i]])
        for i in range(8)]).float()
    torch.testing.assert_close(d, d_manual, rtol=1e-5, atol=1e-6)
    # deterministic flow: the L1 target is (tau - a_match) / residual_scale, exactly
    match = d.argmin(1)
    a = anchors[topm[torch.arange(8), match]]
    ctx, mask = model.darf.context(ctx_hidden, mask, model.ego_state(model._batch(batch)))
    v = model.darf.velocity(torch.zeros(8, 1, T, 2), torch.zeros(8, 1), a[:, None], ctx, mask)
    ref = (v[:, 0] - (gt - a)).abs().mean().detach()
    _, logs = model.stage2_loss(batch)
    assert logs["flow_l1"] == pytest.approx(float(ref), rel=1e-5)


def test_topm_supervision_targets_every_candidates_residual():
    """``flow_supervision="topm"`` (the default): the L1 target is ``tau - a_k`` for every
    top-M candidate; the untrained deterministic head outputs exactly zero (zero-initialised
    head, skip ``-z`` at ``z = 0``), so the loss is the mean |residual| over all candidates."""
    model, batch, anchors = _setup("ar", "deterministic")
    assert model.config.flow_supervision == "topm"
    model.eval()
    gt = batch["trajectory"]
    with torch.no_grad():
        _, _, logits = model._context(model._batch(batch))
    cand = anchors[logits.topk(model.config.top_m, dim=1).indices]  # (B, M, T, 2)
    ref = (gt[:, None] - cand).abs().mean()
    _, logs = model.stage2_loss(batch)
    assert logs["flow_l1"] == pytest.approx(float(ref), rel=1e-5)
    matched = (gt - cand[torch.arange(8), paper_distance(gt, cand).argmin(1)]).abs().mean()
    assert float(ref) > float(matched)  # a different target from the matched one


@pytest.mark.parametrize("seed", [4, 5, 6])
def test_residual_flow_overfits_a_fixed_batch(seed):
    # the appendix's DARF alone: no generated text, no ego token or anchor offsets (whose
    # extra inputs carry nothing in this toy)
    model, batch, anchors = _setup("ar", "residual", residual_scale=0.5, seed=seed,
                                   reason_first=False, darf_ego_token=False,
                                   darf_anchor_offset=False)
    opt = torch.optim.Adam(model.darf_parameters(), lr=2e-3)
    gen = torch.Generator().manual_seed(0)
    first = None
    for _ in range(450):
        loss, logs = model.stage2_loss(batch, generator=gen)
        first = first if first is not None else logs["flow_l1"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    pred = model.predict(batch, generator=torch.Generator().manual_seed(1))
    gt = batch["trajectory"]
    rows = torch.arange(8)
    d = paper_distance(gt, anchors[pred.topm_ids])
    match = d.argmin(1)
    anchor_err = float(d[rows, match].mean())
    pred_err = float((pred.candidates[rows, match] - gt).norm(dim=-1).mean())
    final_err = float((pred.trajectory - gt).norm(dim=-1).mean())
    # a velocity that ignores z_t moves eps by the mean residual: error = scale * |eps| of the
    # very noise predict drew (same generator, same shape)
    eps = torch.randn(pred.candidates.shape, generator=torch.Generator().manual_seed(1))
    ignore_noise_err = float(0.5 * eps[rows, match].norm(dim=-1).mean())
    assert logs["flow_l1"] < 0.5 * first
    assert torch.equal(pred.chosen, match)  # confidence learned the matched anchor
    assert pred_err < 0.45 * anchor_err, (pred_err, anchor_err)
    assert pred_err < 0.5 * ignore_noise_err, (pred_err, ignore_noise_err)
    assert pred_err < 0.35 * anchor_err, (pred_err, anchor_err)
    assert final_err == pytest.approx(pred_err)


def _bimodal_model(flow, d=1.5, b=32, k0=1):
    """One context and one anchor, ``tau = a_k0 +/- d`` laterally with probability 1/2 each."""
    torch.manual_seed(0)
    k = 4
    i = torch.arange(1, T + 1).float()
    anchors = torch.stack([torch.stack([i * (2.0 + j), torch.full((T,), 8.0 * (j - 1.5))], -1)
                           for j in range(k)])  # straight anchors 8 m apart laterally
    one = synthetic_batch(anchors, 1, H, A, seed=0)
    batch = {key: v.expand(b, *v.shape[1:]).clone() if torch.is_tensor(v) else v * b
             for key, v in one.items()}
    traj = anchors[k0].expand(b, T, 2).clone()
    traj[..., 1] += d * torch.tensor([1.0, -1.0]).repeat(b // 2)[:, None]
    batch["trajectory"] = traj
    tok = build_tokenizer(batch["prompt"] + batch["answer"], k)
    cfg = ModelConfig(num_anchors=k, steps=T, history_steps=H, max_agents=A, agent_features=8,
                      hidden=32, heads=4, top_m=2, decision="none", flow=flow, residual_scale=d,
                      flow_supervision="matched")
    model = AnchorVLA(cfg, anchors, tok)
    batch = Processor(tok, cfg)(batch)
    opt = torch.optim.Adam(model.darf_parameters(), lr=2e-3)
    gen = torch.Generator().manual_seed(0)
    for _ in range(300):
        loss, _ = model.stage2_loss(batch, generator=gen)
        opt.zero_grad()
        loss.backward()
        opt.step()
    offsets = []  # mean lateral offset of the anchor-k0 candidate from its anchor, per sample
    for s in range(4):
        pred = model.predict(batch, generator=torch.Generator().manual_seed(50 + s))
        assert torch.equal(pred.topm_ids, torch.arange(k).expand(b, k))
        assert bool((pred.chosen == k0).all())
        offsets.append((pred.candidates[:, k0] - anchors[k0]).mean(1))
    return torch.cat(offsets)  # (4 b, 2)


def test_residual_flow_samples_both_modes():
    d = 1.5
    off = _bimodal_model("residual", d)
    y = off[:, 1]
    up = float(((y - d).abs() < 0.5 * d).float().mean())
    down = float(((y + d).abs() < 0.5 * d).float().mean())
    middle = float((y.abs() < 0.5 * d).float().mean())
    assert 0.25 <= up <= 0.75 and 0.25 <= down <= 0.75, (up, down)
    assert middle < 0.1, middle
    assert float(off[:, 0].abs().mean()) < 0.3 * d  # no longitudinal residual


def test_deterministic_flow_predicts_between_the_modes():
    d = 1.5
    off = _bimodal_model("deterministic", d)
    assert float(off[:, 1].abs().max()) < 0.5 * d  # the L1 regression lands between the modes
    assert float(off.std(0).max()) < 1e-5  # and is the same for every sample


def test_deterministic_flow_overfits_tightly():
    model, batch, anchors = _setup("query", "deterministic", residual_scale=0.5, reason_first=False)
    opt = torch.optim.Adam(model.darf_parameters(), lr=2e-3)
    for _ in range(200):
        loss, _ = model.stage2_loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    pred = model.predict(batch)
    gt = batch["trajectory"]
    d = paper_distance(gt, anchors[pred.topm_ids]).min(1).values
    err = (pred.trajectory - gt).norm(dim=-1).mean(-1)
    assert float(err.mean()) < 0.1 * float(d.mean())


def test_stage1_trains_the_decision():
    model, batch, _ = _setup("ar", lm_loss_weight=0.0)
    opt = torch.optim.Adam(model.backbone_parameters() + model.decision_parameters(), lr=3e-3)
    first = model.stage1_loss(batch)[1]["decision_ce"]
    for _ in range(60):
        loss, logs = model.stage1_loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert logs["decision_ce"] < 0.5 * first
    assert logs["decision_top1"] == 1.0


def test_wrong_anchor_shape_is_rejected():
    model, _batch, anchors = _setup()
    with pytest.raises(ValueError, match="anchors"):
        AnchorVLA(model.config, anchors[:, :-1], model.tokenizer)


@pytest.mark.parametrize("flow", ["residual", "deterministic"])
def test_samples_share_the_backbone_pass_and_equal_separate_predictions(flow):
    """``sample_generators``: each draw equals a whole ``predict`` with that generator and
    noise scale 1 (the spread no longer generates the answer once per sample)."""
    model, batch, _ = _setup("ar", flow)
    model.eval()
    gens = tuple(torch.Generator().manual_seed(10 + k) for k in range(3))
    pred = model.predict(batch, noise_scale=0.0, sample_generators=gens)
    assert pred.samples is not None and pred.samples.shape == (3, *pred.candidates.shape)
    for k in range(3):
        alone = model.predict(batch, generator=torch.Generator().manual_seed(10 + k),
                              noise_scale=1.0)
        torch.testing.assert_close(pred.samples[k], alone.candidates, rtol=1e-5, atol=1e-5)
    if flow == "residual":
        assert (pred.samples[0] - pred.samples[1]).abs().max() > 1e-4
    assert model.predict(batch).samples is None



def test_predict_builds_no_autograd_graph():
    """Inference runs under ``torch.no_grad`` whatever the caller does: no output (samples of
    one anchor included) carries a graph back to the weights."""
    model, batch, _ = _setup("ar", "residual")
    model.eval()
    pred = model.predict(batch, sample_generators=(torch.Generator().manual_seed(1),),
                         sample_anchor_ids=torch.zeros(len(batch["anchor_id"]), dtype=torch.long))
    outs = [pred.trajectory, pred.candidates, pred.confidence, pred.anchor_logits, pred.samples]
    assert all(t is not None and not t.requires_grad for t in outs)


@pytest.mark.parametrize("flow", ["residual", "deterministic"])
def test_samples_of_one_anchor_run_the_flow_on_that_candidate_only(flow):
    """``sample_anchor_ids``: with M = 1 the samples equal the whole top-M's; with M = 3 a
    deterministic head's samples are the chosen anchor's candidates; a flow's differ per
    generator; an anchor outside a row's top-M gives that row NaN."""
    model, batch, _ = _setup("ar", flow, top_m=1)
    model.eval()

    def gens() -> tuple[torch.Generator, ...]:
        return tuple(torch.Generator().manual_seed(10 + k) for k in range(3))

    full = model.predict(batch, noise_scale=0.0, sample_generators=gens())
    one = model.predict(batch, noise_scale=0.0, sample_generators=gens(),
                        sample_anchor_ids=full.topm_ids[:, 0])
    assert full.samples is not None and one.samples is not None
    torch.testing.assert_close(one.samples, full.samples, rtol=1e-6, atol=1e-6)
    model, batch, _ = _setup("ar", flow, top_m=3)
    model.eval()
    pred = model.predict(batch, noise_scale=0.0)
    rows = torch.arange(len(pred.chosen))
    want = pred.topm_ids[rows, 2].clone()  # the third candidate of each row
    outside = next(k for k in range(K) if k not in pred.topm_ids[0].tolist())
    want[0] = outside
    got = model.predict(batch, noise_scale=0.0, sample_generators=gens(),
                        sample_anchor_ids=want)
    assert got.samples is not None and got.samples.shape == (3, len(rows), 1, T, 2)
    assert torch.isnan(got.samples[:, 0]).all() and torch.isfinite(got.samples[:, 1:]).all()
    if flow == "deterministic":
        for k in range(3):
            torch.testing.assert_close(got.samples[k, 1:, 0], pred.candidates[1:, 2])
    else:
        assert (got.samples[0, 1:] - got.samples[1, 1:]).abs().max() > 1e-4
