"""The planner's training parts: flow normalisation, candidate draws and their calibration,
the learning-rate schedule, the ``none`` decision's supervision, DARF's ego token, the noise
scale."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch

from anchortools.model.config import ModelConfig
from anchortools.model.flow import FlowNorm, fit_flow_norm
from anchortools.model.planner import AnchorVLA, gumbel_topm
from anchortools.model.processor import Processor
from anchortools.model.tokenizer import build_tokenizer
from anchortools.testing.batches import synthetic_anchors, synthetic_batch
from anchortools.train.calibrate import nearest_in_topm_rate, temperature_for_rate
from anchortools.train.config import TrainConfig

K, T, H, A = 8, 6, 3, 2

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _setup(decision="ar", **kw):
    torch.manual_seed(0)
    anchors = synthetic_anchors(K, T)
    batch = synthetic_batch(anchors, 8, H, A, noise=0.5, seed=4)
    tok = build_tokenizer(batch["prompt"] + batch["answer"], K)
    cfg = ModelConfig(num_anchors=K, steps=T, history_steps=H, max_agents=A, agent_features=8,
                      hidden=32, heads=4, top_m=3, decision=decision, **kw)
    return AnchorVLA(cfg, anchors, tok), Processor(tok, cfg)(batch), anchors


def test_flow_norm_is_an_inverse_pair_and_fits_robustly():
    rng = np.random.default_rng(0)
    x = rng.normal([[1.0, 0.0]] * T, [[0.5, 0.05]] * T, size=(4000, T, 2))
    x[:10] = 1e3  # ten wild rows do not set the scale
    center, scale = fit_flow_norm(x)
    c, s = np.reshape(center, (T, 2)), np.reshape(scale, (T, 2))
    lo, hi = np.percentile(x, [1, 99], axis=0)
    ref = np.clip(x, lo, hi).std(0)
    np.testing.assert_allclose(s, np.maximum(ref, max(0.02, 0.05 * ref.max())), rtol=1e-9)
    assert np.all(np.abs(s[:, 0] - 0.5) < 0.05) and np.all(np.abs(c[:, 0] - 1.0) < 0.05)
    assert np.all(s[:, 1] >= 0.02)  # the floor: 0.05 m std is floored at 5 % of the max
    norm = FlowNorm(torch.tensor(c), torch.tensor(s))
    z = torch.randn(3, 4, T, 2)
    torch.testing.assert_close(norm.encode(norm.decode(z)), z, rtol=1e-5, atol=1e-5)
    y = torch.tensor(x[100:110], dtype=torch.float32)
    torch.testing.assert_close(norm.decode(norm.encode(y)), y, rtol=1e-5, atol=1e-4)
    with pytest.raises(ValueError):
        fit_flow_norm(np.full((3, T, 2), np.nan))
    with pytest.raises(ValueError):
        FlowNorm(torch.zeros(T, 2), torch.zeros(T, 2))


def test_model_decodes_what_it_encodes():
    center = list(np.linspace(-1, 1, 2 * T))
    scale = list(np.linspace(0.1, 2, 2 * T))
    for flow in ("residual", "full", "deterministic"):
        model, batch, anchors = _setup(flow=flow, flow_center=center, flow_scale=scale)
        gt = batch["trajectory"].float()
        a = anchors[:8]
        r = model.flow_target(gt, a)
        expect = (gt if flow == "full" else gt - a) - torch.tensor(center).reshape(T, 2)
        torch.testing.assert_close(r, (expect / torch.tensor(scale).reshape(T, 2)).float())
        torch.testing.assert_close(model.flow_output(r, a), gt, rtol=1e-5, atol=1e-5)


def test_gumbel_topm_draws_from_the_softmax():
    logits = torch.tensor([[math.log(0.6), math.log(0.3), math.log(0.1)]]).repeat(20000, 1)
    torch.testing.assert_close(gumbel_topm(logits, 2, 0.0), logits.topk(2).indices)
    first = gumbel_topm(logits, 1, 1.0, torch.Generator().manual_seed(0))[:, 0]
    freq = torch.bincount(first, minlength=3).float() / len(first)
    torch.testing.assert_close(freq, torch.tensor([0.6, 0.3, 0.1]), atol=0.015, rtol=0)
    two = gumbel_topm(logits, 2, 1.0, torch.Generator().manual_seed(1))
    assert bool((two[:, 0] != two[:, 1]).all())  # without replacement


def test_candidate_temperature_matches_the_target_rate():
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(2000, 20, generator=g) * 4
    nearest = logits.argmax(1)  # a confident, always-right head: plain top-3 rate 1
    assert nearest_in_topm_rate(logits, nearest, 3) == 1.0
    rates = [nearest_in_topm_rate(logits, nearest, 3, t) for t in (0.5, 2.0, 8.0)]
    assert rates[0] > rates[1] > rates[2]
    tau = temperature_for_rate(logits, nearest, 3, 0.9)
    assert nearest_in_topm_rate(logits, nearest, 3, tau) == pytest.approx(0.9, abs=0.01)
    assert temperature_for_rate(logits, (nearest + 1) % 20, 3, 0.99) == 0.0  # already harder


def test_cosine_schedule_warms_up_then_decays():
    cfg = TrainConfig(warmup=0.1)
    f = [cfg.lr_factor(i, 100) for i in range(100)]
    assert f[0] == pytest.approx(0.1) and f[9] == pytest.approx(1.0)
    assert all(b <= a + 1e-12 for a, b in itertools.pairwise(f[10:]))
    assert f[-1] == pytest.approx(0.1, abs=1e-3)
    assert TrainConfig(schedule="constant").lr_factor(57, 100) == 1.0
    with pytest.raises(ValueError):
        TrainConfig(schedule="step")


def test_none_decision_trains_the_backbone_with_the_anchor_targets():
    model, batch, _ = _setup("none", lm_loss_weight=0.0)
    loss, logs = model.stage1_loss(batch)
    assert "decision_ce" in logs and logs["decision_ce"] > 0
    loss.backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0
               for p in model.backbone_parameters())
    model.zero_grad(set_to_none=True)
    pred = model.predict(batch, generator=torch.Generator().manual_seed(0))
    assert torch.equal(pred.topm_ids, torch.arange(K).expand(8, K))  # all K at inference
    assert float(pred.anchor_logits.abs().sum()) == 0.0


def test_darf_reads_the_ego_state_through_its_own_token():
    model, batch, anchors = _setup(reason_first=False)
    b = model._batch(batch)
    with torch.no_grad():
        hidden, mask, _ = model._context(b)
        for p in model.darf.parameters():  # a non-trivial field (adaLN-zero starts at -z)
            p.add_(0.1 * torch.randn_like(p))
        z = torch.randn(8, 1, T, 2)
        t = torch.full((8, 1), 0.3)
        a = anchors[:8, None]

        def vel(batch_):
            ctx, m = model.darf.context(hidden, mask, model.ego_state(batch_))
            return model.darf.velocity(z, t, a, ctx, m)

        v0 = vel(b)
        v1 = vel(dict(b, speed=b["speed"] + 3.0))  # the same backbone features, faster ego
    assert (v0 - v1).abs().amax() > 1e-3
    off, _, _ = _setup(reason_first=False, darf_ego_token=False)
    assert off.darf.ego is None


def test_zero_noise_scale_gives_deterministic_candidates():
    model, batch, _ = _setup(reason_first=False, noise_scale=0.0)
    a = model.predict(batch, generator=torch.Generator().manual_seed(0))
    b = model.predict(batch, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(a.candidates, b.candidates, rtol=0, atol=0)
    model.config.noise_scale = 1.0
    c = model.predict(batch, generator=torch.Generator().manual_seed(1))
    assert (c.candidates - b.candidates).abs().amax() > 1e-4
    # the per-call override is the same computation as the config's setting
    d = model.predict(batch, generator=torch.Generator().manual_seed(1), noise_scale=0.0)
    torch.testing.assert_close(d.candidates, b.candidates, rtol=0, atol=0)
    assert model.config.noise_scale == 1.0  # the call leaves the config as it was


def test_joint_selection_multiplies_the_two_experts():
    model, _batch, _ = _setup(reason_first=False, selection="joint")
    conf = torch.tensor([[2.0, 0.0, 0.0], [0.0, 0.1, 0.0]])
    logits = torch.tensor([[0.0, 5.0, 0.0, 0.0], [3.0, 0.0, 0.0, 0.0]])
    topm = torch.tensor([[0, 1, 2], [0, 1, 2]])
    joint = torch.log_softmax(conf, 1) + torch.log_softmax(logits.gather(1, topm), 1)
    assert torch.equal(model.select(conf, logits, topm), joint.argmax(1))
    assert model.select(conf, logits, topm).tolist() == [1, 0]
    model.config.selection = "confidence"
    assert model.select(conf, logits, topm).tolist() == [0, 1]


def test_topm_supervision_trains_every_candidate():
    model, batch, anchors = _setup(reason_first=False, flow="deterministic",
                                   flow_supervision="topm")
    model.eval()
    b = model._batch(batch)
    with torch.no_grad():
        hidden, mask, logits = model._context(b)
        topm = logits.topk(3, dim=1).indices
        ctx, m = model.darf.context(hidden, mask, model.ego_state(b))
        cand = anchors[topm]
        v = model.darf.velocity(torch.zeros_like(cand), torch.zeros(8, 3), cand, ctx, m)
        ref = (v - model.flow_target(batch["trajectory"][:, None], cand)).abs().mean()
    _, logs = model.stage2_loss(batch)
    assert logs["flow_l1"] == pytest.approx(float(ref), rel=1e-5)


def test_anchor_offset_is_from_the_present_speed_only():
    model, batch, anchors = _setup(reason_first=False, dt=0.5)
    cand = anchors[:3][None].expand(8, 3, T, 2)
    off = model.anchor_offset(batch, cand)
    t = 0.5 * np.arange(1, T + 1)
    speed = batch["speed"].numpy()
    cv = np.zeros((8, 1, T, 2))
    cv[..., 0] = speed[:, None, None] * t
    np.testing.assert_allclose(off.numpy(), 0.1 * (cv - cand.numpy()), rtol=1e-5, atol=1e-5)
    # the confidence reads it: the same backbone features with another speed, other scores
    b = model._batch(batch)
    with torch.no_grad():
        hidden, mask, _ = model._context(b)
        ctx, m = model.darf.context(hidden, mask, None)
        c0 = model.darf.confidence(cand, ctx, m, off)
        c1 = model.darf.confidence(cand, ctx, m, model.anchor_offset(
            dict(batch, speed=batch["speed"] + 2.0), cand))
    assert (c0 - c1).abs().amax() > 1e-4
    off_model, _, _ = _setup(reason_first=False, darf_anchor_offset=False)
    assert off_model.anchor_offset(batch, cand) is None and off_model.darf.off_pos_mlp is None


def test_principal_flow_space_keeps_the_shapes_that_vary_and_drops_the_wiggle():
    """Targets built from three smooth shapes plus a millimetre per-waypoint wiggle: the fitted
    basis is three orthonormal rows spanning those shapes (checked against the shapes
    themselves); encode/decode is the projection onto them (idempotent, the wiggle gone) and
    whatever the flow outputs decodes into their span."""
    from anchortools.model.flow import fit_flow_basis

    rng = np.random.default_rng(1)
    t = np.linspace(0.1, 1.0, T)
    shapes = np.stack([np.stack([t, 0 * t], -1), np.stack([0 * t, t ** 2], -1),
                       np.stack([t ** 2, 0 * t], -1)])  # (3, T, 2)
    coef = rng.normal(size=(5000, 3)) * [2.0, 1.0, 0.5]
    wiggle = rng.normal(size=(5000, T, 2)) * 1e-3
    x = np.einsum("nk,ktc->ntc", coef, shapes) + 0.3 + wiggle
    center, basis = fit_flow_basis(x, variance=0.999)
    b = np.reshape(basis, (-1, 2 * T))
    assert len(b) == 3
    np.testing.assert_allclose(b @ b.T, np.eye(3), atol=1e-9)
    flat = shapes.reshape(3, -1)
    assert np.linalg.norm(flat - (flat @ b.T) @ b) < 0.02 * np.linalg.norm(flat)
    np.testing.assert_allclose(center, np.median(x, 0).reshape(-1), atol=1e-12)
    _, scale = fit_flow_norm(x)
    norm = FlowNorm(torch.tensor(center).reshape(T, 2), torch.tensor(scale).reshape(T, 2),
                    torch.tensor(b).reshape(3, T, 2))
    y = torch.tensor(x[:50], dtype=torch.float32)
    p = norm.decode(norm.encode(y))
    assert float((p - y).abs().max()) < 0.01  # only the millimetre wiggle is lost
    torch.testing.assert_close(norm.decode(norm.encode(p)), p, rtol=1e-4, atol=1e-4)
    out = norm.decode(torch.randn(200, T, 2)).numpy().reshape(200, -1) - np.asarray(center)
    np.testing.assert_allclose(out, (out @ b.T) @ b, atol=1e-4)  # in the span, whatever z
    with pytest.raises(ValueError):
        fit_flow_basis(np.ones((10, T, 2)))
    with pytest.raises(ValueError):  # not orthonormal
        FlowNorm(torch.zeros(T, 2), torch.ones(T, 2), torch.ones(2, T, 2))


def test_model_in_the_principal_space_decodes_what_it_encodes():
    from anchortools.model.flow import fit_flow_basis

    rng = np.random.default_rng(2)
    x = rng.normal(size=(500, T, 2))
    center, basis = fit_flow_basis(x, variance=1.0)
    assert len(basis) == 4 * T * T  # full rank on white noise: the projection is the identity
    _, scale = fit_flow_norm(x)
    model, batch, anchors = _setup(flow="residual", flow_center=center, flow_scale=scale,
                                   flow_basis=basis)
    assert model.flow_norm.rank == 2 * T
    gt = batch["trajectory"].float()
    a = anchors[:8]
    r = model.flow_target(gt, a)
    torch.testing.assert_close(model.flow_output(r, a), gt, rtol=1e-4, atol=1e-4)
