"""Tests of adele.ops.offset_sampling (Warp) against the float64 torch reference, finite
differences and the model's defining properties (paper App. A; docs/conventions.md)."""

from __future__ import annotations

import math

import pytest
import torch

from adele.ops import offset_sampling as osm
from adele.ops._wp import to_wp, wp
from adele.ops.offset_sampling import ALPHA_EPS, ND_EPS, offset_sample
from adele.ops.reference.offset_sampling import offset_sample_ref

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def pixels(p=64, dtype=torch.float64, device="cpu", seed=0, front=True):
    """Random rays hitting surfaces: unit d, unit n roughly facing the camera, t0 in [1, 3]."""
    g = torch.Generator().manual_seed(seed)
    d = torch.nn.functional.normalize(torch.randn(p, 3, generator=g, dtype=torch.float64), dim=1)
    n = torch.nn.functional.normalize(-d + 0.8 * torch.randn(p, 3, generator=g, dtype=torch.float64), dim=1)
    if front:
        n = torch.where(((n * d).sum(1, keepdim=True) > 0), -n, n)
    o = torch.randn(p, 3, generator=g, dtype=torch.float64)
    t0 = 1 + 2 * torch.rand(p, generator=g, dtype=torch.float64)
    return [a.to(device, dtype) for a in (t0, n, o, d)]


def leaves(*ts):
    return [t.clone().requires_grad_() for t in ts]


@pytest.mark.parametrize("n_samples", [1, 2, 3, 5])
def test_weights_sum_to_one_and_stratified(n_samples):
    t0, n, o, d = pixels()
    x, t, w = offset_sample(t0, n, o, d, torch.tensor(5.0, dtype=torch.float64), n_samples,
                            generator=torch.Generator().manual_seed(1))
    assert x.shape == (64, n_samples, 3) and t.shape == w.shape == (64, n_samples)
    assert (w >= 0).all()
    assert torch.allclose(w.sum(1), torch.ones(64, dtype=torch.float64), atol=1e-12)
    cuts = torch.cumsum(w, 1)[:, :-1]  # T_1 .. T_{N-1}
    for i in range(1, n_samples):
        lo, hi = (i - 1) / (n_samples - 1), i / (n_samples - 1)
        assert ((cuts[:, i - 1] >= lo - 1e-12) & (cuts[:, i - 1] <= hi + 1e-12)).all()
        # and they really are spread over the stratum (not a constant)
        assert cuts[:, i - 1].std() > 0.2 * (hi - lo)


def test_n1_is_surface_point_weight_one():
    t0, n, o, d = leaves(*pixels(dtype=torch.float32))
    sigma = torch.tensor(7.0, requires_grad=True)
    x, t, w = offset_sample(t0, n, o, d, sigma, 1)
    assert torch.equal(t[:, 0], t0.detach())
    assert torch.allclose(x[:, 0], (o + t0[:, None] * d).detach(), atol=1e-6)
    assert torch.equal(w, torch.ones_like(w))
    gs, gt0 = torch.autograd.grad(x.sum() + t.sum(), (sigma, t0))
    assert gs.item() == 0.0
    assert torch.allclose(gt0, 1 + d.detach().sum(1))


@pytest.mark.parametrize("n_samples", [2, 3, 4])
def test_on_ray_and_inverse_cdf(n_samples):
    t0, n, o, d = pixels()
    sigma = torch.tensor(4.0, dtype=torch.float64)
    x, t, w = offset_sample(t0, n, o, d, sigma, n_samples, generator=torch.Generator().manual_seed(2))
    rel = x - o[:, None]
    assert torch.linalg.cross(rel, d[:, None].expand_as(rel), dim=-1).norm(dim=-1).max() < 1e-12
    assert torch.allclose(x, o[:, None] + t[..., None] * d[:, None], atol=1e-12)
    # Psi(t_i) = interval midpoint alpha_i, with f(t) = (n.d)(t - t0), Psi = 1 / (1 + exp(sigma f))
    nd = (n * d).sum(1, keepdim=True)
    assert (nd.abs() >= ND_EPS).all()  # no clamping in this set
    psi = torch.sigmoid(-sigma * nd * (t - t0[:, None]))
    cuts = torch.cat([torch.zeros(64, 1, dtype=torch.float64), torch.cumsum(w, 1)], 1)
    alpha = 0.5 * (cuts[:, 1:] + cuts[:, :-1])
    assert torch.allclose(psi, alpha, atol=1e-10)
    # front-facing (n.d < 0): samples ordered along the ray, straddling the surface
    assert (t[:, 1:] > t[:, :-1]).all()
    assert (t[:, 0] < t0).all() and (t[:, -1] > t0).all()


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("n_samples", [1, 2, 3, 5])
def test_matches_reference(device, dtype, n_samples):
    t0, n, o, d = pixels(p=200, dtype=dtype, device=device, front=False)
    n[:3] = 0.0  # n.d == 0 and near-grazing pixels exercise the clamp
    n[3] = torch.nn.functional.normalize(torch.linalg.cross(d[3], d[4]), dim=0) + 0.003 * d[3]
    ins = leaves(t0, n, o, d, torch.tensor(3.0, dtype=dtype, device=device))
    ref_ins = leaves(*ins)
    g = torch.Generator(device).manual_seed(5)
    u = torch.rand(200, n_samples - 1, dtype=dtype, device=device, generator=g)
    x, t, w = offset_sample(*ins, n_samples, u=u)
    xr, tr, wr = offset_sample_ref(*ref_ins, n_samples, u)
    tol = dict(atol=1e-12, rtol=1e-12) if dtype == torch.float64 else dict(atol=2e-5, rtol=2e-5)
    assert torch.allclose(x, xr, **tol) and torch.allclose(t, tr, **tol) and torch.allclose(w, wr, **tol)
    gx = torch.randn(x.shape, dtype=dtype, device=device, generator=g)
    gt = torch.randn(t.shape, dtype=dtype, device=device, generator=g)
    a = torch.autograd.grad((x * gx).sum() + (t * gt).sum(), ins)
    b = torch.autograd.grad((xr * gx).sum() + (tr * gt).sum(), ref_ins)
    for ga, gb in zip(a, b):
        scale = gb.abs().max().clamp(min=1.0)
        gtol = 1e-11 if dtype == torch.float64 else 1e-4
        assert (ga - gb).abs().max() <= gtol * scale


def test_gradcheck_float64():
    t0, n, o, d = pixels(p=12)
    n[0] = torch.nn.functional.normalize(torch.linalg.cross(d[0], d[1]), dim=0) - 0.002 * d[0]  # clamped pixel
    ins = leaves(t0, n, o, d, torch.tensor(2.5, dtype=torch.float64))
    u = torch.rand(12, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    fn = lambda *a: offset_sample(*a, 3, u=u)[:2]  # noqa: E731
    assert torch.autograd.gradcheck(fn, ins, eps=1e-6, atol=1e-6, rtol=1e-5)
    # inside the clamp n.d does not move the samples
    (gn,) = torch.autograd.grad(fn(*ins)[1].sum(), ins[1])
    assert gn[0].abs().max() == 0 and gn[1:].abs().max() > 0


def test_concentrates_as_sigma_grows():
    t0, n, o, d = pixels(p=500)
    g = torch.Generator().manual_seed(9)
    u = torch.rand(500, 2, dtype=torch.float64, generator=g)
    spreads, off1 = [], None
    for s in (1.0, 10.0, 100.0, 1000.0):
        x, t, w = offset_sample(t0, n, o, d, torch.tensor(s, dtype=torch.float64), 3, u=u)
        off = (t - t0[:, None]).abs()
        off1 = off if off1 is None else off1
        spreads.append(off.max().item())
        assert torch.allclose(off * s, off1, rtol=1e-9)  # offsets scale exactly like 1 / sigma
        dist = (x - (o + t0[:, None] * d)[:, None]).norm(dim=-1)  # distance to the surface point
        assert dist.max() <= spreads[0] / s * (1 + 1e-9)
    assert all(b < a for a, b in zip(spreads, spreads[1:]))
    assert spreads[-1] < 1e-3 * spreads[0] * (1 + 1e-9)


def test_grazing_rays_finite():
    t0, n, o, d = pixels(p=6)
    n[0] = 0.0  # n.d == 0 exactly
    n[1] = torch.nn.functional.normalize(torch.linalg.cross(d[1], d[2]), dim=0)  # ~1e-17
    n[2] = n[1] + 1e-9 * d[1]
    ins = leaves(t0, n, o, d, torch.tensor(2.0, dtype=torch.float64))
    u = torch.tensor([[1e-12, 0.999999999]] * 6, dtype=torch.float64)  # extreme cuts
    x, t, w = offset_sample(*ins, 3, u=u)
    assert torch.isfinite(x).all() and torch.isfinite(t).all()
    bound = math.log((1 - ALPHA_EPS) / ALPHA_EPS) / (ND_EPS * 2.0)
    assert (t - ins[0][:, None]).abs().max() <= bound * (1 + 1e-9)
    # n.d == 0 is treated as front-facing: first sample in front of the surface
    assert t[0, 0] < t0[0]
    grads = torch.autograd.grad(x.sum() + t.sum(), ins)
    assert all(torch.isfinite(g_).all() for g_ in grads)
    f32 = offset_sample(*[a.detach().float() for a in ins], 3, u=u.float())
    assert all(torch.isfinite(a).all() for a in f32)


def test_deterministic_and_u_forms():
    t0, n, o, d = pixels(dtype=torch.float32)
    s = torch.tensor(3.0)
    a = offset_sample(t0, n, o, d, s, 3, generator=torch.Generator().manual_seed(4))
    b = offset_sample(t0, n, o, d, s, 3, generator=torch.Generator().manual_seed(4))
    c = offset_sample(t0, n, o, d, s, 3, generator=torch.Generator().manual_seed(5))
    assert all(torch.equal(p, q) for p, q in zip(a, b))
    assert not torch.equal(a[1], c[1])
    u = torch.rand(64, 3)
    p = offset_sample(t0, n, o, d, s, 3, u=u)  # [P, N]: last column ignored
    q = offset_sample(t0, n, o, d, s, 3, u=u[:, :2].clone())
    assert all(torch.equal(x, y) for x, y in zip(p, q))
    r = offset_sample(t0, n, o, d, s.reshape(1), 3, u=u[:, :2].clone())  # sigma of shape [1]
    assert torch.equal(r[1], q[1])


def test_partial_grads_and_weights_nondiff():
    t0, n, o, d = pixels(dtype=torch.float32)
    sigma = torch.tensor(3.0, requires_grad=True)
    t0l = t0.clone().requires_grad_()
    x, t, w = offset_sample(t0l, n, o, d, sigma, 3, generator=torch.Generator().manual_seed(0))
    assert not w.requires_grad
    gs, gt0 = torch.autograd.grad(x.sum(), (sigma, t0l))  # t unused -> None grad path
    assert torch.allclose(gt0, 3 * d.sum(1), atol=1e-5)  # 3 samples, each dx/dt0 = d
    assert gs.shape == sigma.shape and torch.isfinite(gs)


def test_validation_errors():
    t0, n, o, d = pixels(p=8, dtype=torch.float32)
    s = torch.tensor(1.0)
    with pytest.raises(ValueError):
        offset_sample(t0, n[:7], o, d, s, 2)
    with pytest.raises(TypeError):
        offset_sample(t0, n.double(), o, d, s, 2)
    with pytest.raises(ValueError):
        offset_sample(t0, n, o, d, s, 0)
    with pytest.raises(ValueError):
        offset_sample(t0, n, o, d, torch.ones(2), 2)
    with pytest.raises(ValueError):
        offset_sample(t0, n, o, d, s, 3, u=torch.rand(8, 5))
    with pytest.raises(TypeError):
        offset_sample(t0, n, o, d, s.double(), 2)
    x, t, w = offset_sample(t0[:0], n[:0], o[:0], d[:0], s, 3)
    assert x.shape == (0, 3, 3)


def test_explicit_adjoint_matches_warp_tape():
    """Hand-written backward kernel vs Warp's autodiff adjoint of the forward kernel."""
    p, nsm = 40, 4
    t0, n, o, d = pixels(p=p, front=False)
    n[0] = 0.0
    sigma = torch.tensor([2.0], dtype=torch.float64)
    u = torch.rand(p, nsm - 1, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    g = torch.Generator().manual_seed(4)
    gx = torch.randn(p, nsm, 3, dtype=torch.float64, generator=g)
    gt = torch.randn(p, nsm, dtype=torch.float64, generator=g)
    ins = leaves(t0, n, o, d, sigma)
    x, t, _ = offset_sample(*ins, nsm, u=u)
    ours = torch.autograd.grad((x * gx).sum() + (t * gt).sum(), ins)

    v3 = wp.vec3d
    w_in = [to_wp(t0, requires_grad=True), to_wp(n, dtype=v3, requires_grad=True), to_wp(o, dtype=v3, requires_grad=True),
            to_wp(d, dtype=v3, requires_grad=True), to_wp(sigma, requires_grad=True)]
    wx = wp.zeros((p, nsm), dtype=v3, device="cpu", requires_grad=True)
    wt = wp.zeros((p, nsm), dtype=wp.float64, device="cpu", requires_grad=True)
    ww = wp.zeros((p, nsm), dtype=wp.float64, device="cpu")
    tape = wp.Tape()
    with tape:
        wp.launch(osm._offset_fwd, dim=p,
                  inputs=[*w_in, to_wp(u), nsm, wp.float64(ND_EPS), wp.float64(ALPHA_EPS), wx, wt, ww], device="cpu")
    assert torch.allclose(wp.to_torch(wt), t.detach(), atol=0, rtol=0)
    tape.backward(grads={wx: wp.from_torch(gx, dtype=v3), wt: wp.from_torch(gt)})
    for w_a, mine in zip(w_in, ours):
        assert torch.allclose(wp.to_torch(w_a.grad).reshape(mine.shape), mine, atol=1e-10, rtol=1e-10)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cpu_cuda_agree():
    t0, n, o, d = pixels(p=300, dtype=torch.float32)
    u = torch.rand(300, 2)
    s = torch.tensor(3.0)
    a = offset_sample(t0, n, o, d, s, 3, u=u)
    ins = leaves(*(v.cuda() for v in (t0, n, o, d, s)))
    b = offset_sample(*ins, 3, u=u.cuda())
    for p, q in zip(a, b):
        assert torch.allclose(p, q.detach().cpu(), atol=1e-5, rtol=1e-5)
    cins = leaves(t0, n, o, d, s)
    ga = torch.autograd.grad(offset_sample(*cins, 3, u=u)[0].sum(), cins)
    gb = torch.autograd.grad(b[0].sum(), ins)
    for p, q in zip(ga, gb):
        assert torch.allclose(p, q.cpu(), atol=1e-4, rtol=1e-4)
