"""Flow-matching math on analytic fields; DARF's two branches and what each may see."""

from __future__ import annotations

import math

import pytest
import torch

from anchortools.model import flow as fm
from anchortools.model.darf import DARF, sincos_embed

T = 5


def test_path_endpoints_and_velocity():
    g = torch.Generator().manual_seed(0)
    eps, r = torch.randn(3, 4, T, 2, generator=g), torch.randn(3, 4, T, 2, generator=g)
    zeros, ones = torch.zeros(3, 4), torch.ones(3, 4)
    torch.testing.assert_close(fm.interpolate(eps, r, zeros), eps)
    torch.testing.assert_close(fm.interpolate(eps, r, ones), r)
    t = torch.rand(3, 4, generator=g)
    z = fm.interpolate(eps, r, t).double()
    manual = (1 - t.double())[..., None, None] * eps.double() + t.double()[..., None, None] * r
    torch.testing.assert_close(z, manual, rtol=1e-6, atol=1e-6)
    h = 1e-3
    e64, r64, t64 = eps.double(), r.double(), t.double()
    dz = (fm.interpolate(e64, r64, t64 + h) - fm.interpolate(e64, r64, t64)) / h
    torch.testing.assert_close(dz, fm.target_velocity(eps, r).double(), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("steps", [1, 2, 3, 7])
def test_euler_on_analytic_fields(steps):
    g = torch.Generator().manual_seed(1)
    eps, r = torch.randn(2, 3, T, 2, generator=g).double(), torch.randn(2, 3, T, 2, generator=g)
    r = r.double()
    const = fm.euler_integrate(lambda z, t: r - eps, eps, steps, (2, 3))
    torch.testing.assert_close(const, r, rtol=0, atol=1e-12)
    # the conditional optimal field (r - z) / (1 - t) is constant along the path: exact too
    seen = []

    def cond(z, t):
        seen.append(t.clone())
        return (r - z) / (1 - t)[..., None, None]

    torch.testing.assert_close(fm.euler_integrate(cond, eps, steps, (2, 3)), r, atol=1e-12,
                               rtol=0)
    assert [float(t[0, 0]) for t in seen] == pytest.approx([i / steps for i in range(steps)])
    assert all(t.shape == (2, 3) for t in seen)
    # v = z: Euler gives (1 + 1/n)^n z0
    lin = fm.euler_integrate(lambda z, t: z, eps, steps, (2, 3))
    torch.testing.assert_close(lin, eps * (1 + 1 / steps) ** steps, rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError):
        fm.euler_integrate(lambda z, t: z, eps, 0, (2, 3))


def test_noise_and_time_are_seedable():
    a = fm.sample_noise((4, T, 2), generator=torch.Generator().manual_seed(5))
    b = fm.sample_noise((4, T, 2), generator=torch.Generator().manual_seed(5))
    assert torch.equal(a, b)
    t = fm.sample_time((1000,), generator=torch.Generator().manual_seed(5))
    assert float(t.min()) >= 0 and float(t.max()) < 1 and abs(float(t.mean()) - 0.5) < 0.05


def test_sincos_embed_values():
    x = torch.tensor([[0.7, -2.0]])
    e = sincos_embed(x, num_feats=4, temperature=100.0)
    assert e.shape == (1, 16)
    for c, v in enumerate((0.7, -2.0)):
        for i in range(4):
            ang = 2 * math.pi * v / 100.0 ** (i / 4)
            assert float(e[0, c * 8 + i]) == pytest.approx(math.sin(ang), abs=1e-5)
            assert float(e[0, c * 8 + 4 + i]) == pytest.approx(math.cos(ang), abs=1e-5)


def _darf_inputs():
    torch.manual_seed(0)
    darf = DARF(ctx_dim=24, steps=T, hidden=32, heads=4, layers=2)
    with torch.no_grad():  # the FiLM and head start at zero: randomise them to test the wiring
        for p in darf.parameters():
            if not p.any():
                p.normal_(0.0, 0.2)
    g = torch.Generator().manual_seed(2)
    b, m, length = 3, 4, 7
    anchors = torch.randn(b, m, T, 2, generator=g) * 5
    mask = torch.ones(b, length, dtype=torch.bool)
    mask[0, 5:] = False
    ctx, mask = darf.context(torch.randn(b, length, 24, generator=g), mask)
    ctx = ctx.detach()
    return darf, anchors, ctx, mask, g


def test_confidence_branch_never_sees_z_or_t():
    darf, anchors, ctx, mask, g = _darf_inputs()
    conf = darf.confidence(anchors, ctx, mask)
    assert conf.shape == (3, 4)
    conf.sum().backward()
    for mod in (darf.z_mlp, darf.t_mlp, darf.mods, darf.vel_layers, darf.vel_head,
                darf.a_pos_mlp):
        assert all(p.grad is None for p in mod.parameters())
    assert all(p.grad is not None for p in darf.conf_layers.parameters())
    darf.zero_grad(set_to_none=True)
    z = torch.randn(3, 4, T, 2, generator=g)
    t = torch.rand(3, 4, generator=g)
    v1 = darf.velocity(z, t, anchors, ctx, mask)
    assert v1.shape == (3, 4, T, 2)
    v1.sum().backward()
    assert all(p.grad is None for p in darf.conf_layers.parameters())
    assert all(p.grad is None for p in darf.a_conf_mlp.parameters())
    with torch.no_grad():
        v_z = darf.velocity(z + 0.5, t, anchors, ctx, mask)
        v_t = darf.velocity(z, 1 - t, anchors, ctx, mask)
        v_a = darf.velocity(z, t, anchors + 1.0, ctx, mask)
        c_a = darf.confidence(anchors + 1.0, ctx, mask)
    for other in (v_z, v_t, v_a):
        assert (other - v1).abs().max() > 1e-4
    assert (c_a - conf).abs().max() > 1e-4


def test_candidates_are_independent_and_padding_is_ignored():
    darf, anchors, ctx, mask, g = _darf_inputs()
    z = torch.randn(3, 4, T, 2, generator=g)
    t = torch.rand(3, 4, generator=g)
    with torch.no_grad():
        v = darf.velocity(z, t, anchors, ctx, mask)
        c = darf.confidence(anchors, ctx, mask)
        # one candidate alone gives the same as in the group (M folded into the batch)
        v2 = darf.velocity(z[:, 2:3], t[:, 2:3], anchors[:, 2:3], ctx, mask)
        c2 = darf.confidence(anchors[:, 2:3], ctx, mask)
        ctx_pad = ctx.clone()
        ctx_pad[0, 5:] = 99.0  # padded positions of row 0
        v3 = darf.velocity(z, t, anchors, ctx_pad, mask)
    torch.testing.assert_close(v2[:, 0], v[:, 2], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(c2[:, 0], c[:, 2], rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(v3, v, rtol=1e-5, atol=1e-6)


def test_untrained_velocity_is_minus_z():
    """FiLM and head start at zero and the skip at -I: v(z, t) = -z, the exact flow towards a
    zero-mean residual at t = 0, whatever t, the anchor or the context."""
    torch.manual_seed(0)
    darf = DARF(ctx_dim=24, steps=T, hidden=32, heads=4, layers=2)
    g = torch.Generator().manual_seed(3)
    z = torch.randn(3, 4, T, 2, generator=g)
    ctx, mask = darf.context(torch.randn(3, 7, 24, generator=g),
                             torch.ones(3, 7, dtype=torch.bool))
    with torch.no_grad():
        v = darf.velocity(z, torch.rand(3, 4, generator=g), torch.randn(3, 4, T, 2) * 5, ctx, mask)
    torch.testing.assert_close(v, -z, rtol=0, atol=1e-6)


def test_noisy_state_features_suit_unit_scale():
    """z_t gets its raw coordinates plus sine-cosine features with periods 0.5 .. 32 units."""
    e = sincos_embed(torch.tensor([[0.3, -1.0]]), num_feats=4, temperature=64.0, min_period=0.5)
    for c, v in enumerate((0.3, -1.0)):
        for i in range(4):
            ang = 2 * math.pi * v / (0.5 * 64.0 ** (i / 4))
            assert float(e[0, c * 8 + i]) == pytest.approx(math.sin(ang), abs=1e-5)
            assert float(e[0, c * 8 + 4 + i]) == pytest.approx(math.cos(ang), abs=1e-5)
    darf = DARF(ctx_dim=8, steps=T, hidden=16, heads=2, layers=1, num_feats=4)
    z = torch.randn(2, 3, T, 2)
    feats = darf._noisy(z)
    assert feats.shape == (2, 3, T * 2 + T * 16)
    torch.testing.assert_close(feats[..., : T * 2], z.flatten(-2))
    torch.testing.assert_close(feats[..., T * 2:], sincos_embed(z, 4, 64.0, 0.5).flatten(-2))


def test_topm_flow_normalisation_is_fitted_on_the_m_nearest_residuals() -> None:
    """With top-M supervision the scale comes from every row's residuals to its M nearest
    anchors (an independent argsort here), wider than the nearest anchor's alone."""
    import numpy as np

    from anchortools.model.flow import fit_flow_norm
    from anchortools.train.calibrate import fit_flow_normalisation

    rng = np.random.default_rng(0)
    anchors = rng.normal(size=(12, 5, 2)) * 3
    traj = rng.normal(size=(300, 5, 2)) * 3
    d = np.linalg.norm(traj[:, None] - anchors[None], axis=-1).mean(-1)
    order = np.argsort(d, axis=1)
    data = {"trajectory": traj, "anchor_id": order[:, 0]}
    coord = {"space": "coordinate"}
    near = fit_flow_normalisation(data, anchors, "residual", **coord)
    assert (near["flow_center"], near["flow_scale"]) == fit_flow_norm(
        traj - anchors[order[:, 0]])
    res = np.concatenate([traj - anchors[order[:, j]] for j in range(4)])
    got = fit_flow_normalisation(data, anchors, "residual", "topm", 4, **coord)
    want_c, want_s = fit_flow_norm(res)
    np.testing.assert_allclose(got["flow_center"], want_c, atol=1e-12)  # the same residuals
    np.testing.assert_allclose(got["flow_scale"], want_s, rtol=1e-12)
    assert np.mean(got["flow_scale"]) > np.mean(near["flow_scale"])
    principal = fit_flow_normalisation(data, anchors, "residual", "topm", 4)
    assert set(principal) == {"flow_center", "flow_scale", "flow_basis"}
    np.testing.assert_allclose(principal["flow_scale"], want_s, rtol=1e-12)


@pytest.mark.parametrize("space", ["coordinate", "principal"])
def test_flow_norm_round_trip_in_both_spaces(space: str) -> None:
    """``FlowNorm`` is the one scaling pair (the model's ``flow_target`` / ``flow_output`` go
    through it). Coordinate space: ``decode(encode(x)) == x`` and ``encode(decode(z)) == z``.
    Principal space: ``decode(encode(x))`` is ``x``'s projection onto the basis span about
    the centre, ``center + P (x - center)`` (``P = basis^T basis``), the identity on the span,
    and encode is idempotent through the round trip."""
    g = torch.Generator().manual_seed(3)
    dim = 2 * T
    center = torch.randn(T, 2, generator=g)
    scale = 0.1 + 2.0 * torch.rand(T, 2, generator=g)
    basis = None
    if space == "principal":
        q, _ = torch.linalg.qr(torch.randn(dim, dim, generator=g, dtype=torch.float64))
        basis = q[:, :3].T.reshape(3, T, 2)  # 3 orthonormal shapes of 2T coordinates
    norm = fm.FlowNorm(center, scale, basis)
    assert norm.rank == (0 if basis is None else 3)
    x = 4.0 * torch.randn(7, 4, T, 2, generator=g)
    z = norm.encode(x)
    assert z.shape == x.shape
    back = norm.decode(z)
    if basis is None:
        torch.testing.assert_close(back, x, rtol=1e-5, atol=1e-5)
        w = torch.randn(7, 4, T, 2, generator=g)
        torch.testing.assert_close(norm.encode(norm.decode(w)), w, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(z, (x - center) / scale)
        return
    b = basis.reshape(3, dim).float()
    p = b.T @ b
    want = ((x - center).flatten(-2) @ p).reshape(x.shape) + center  # the projection
    torch.testing.assert_close(back, want, rtol=1e-5, atol=1e-5)
    assert float((back - x).abs().max()) > 0.1  # x was not in the span: something was lost
    torch.testing.assert_close(norm.decode(norm.encode(back)), back, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(norm.encode(back), z, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(norm.project(norm.project(x)), norm.project(x), rtol=1e-5,
                               atol=1e-5)
