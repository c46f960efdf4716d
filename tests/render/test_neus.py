"""NeuS volumetric branch (adele.render.neus): sphere rendering vs analytic silhouette/depth, alpha and
compositing vs the float64 reference and finite differences, eikonal, dynamic ray batch, field forms,
and a tiny volumetric-only training run."""

import math

import numpy as np
import pytest
import torch
import torch.nn as nn

from adele.cameras import look_at, pixel_centers, pixel_rays
from adele.render.neus import (
    DynamicRayBatch,
    OccupancyGrid,
    VarianceNetwork,
    composite_weights,
    cos_anneal_ratio,
    eikonal_loss,
    neus_alpha,
    neus_losses,
    render_rays,
    render_rays_chunked,
    segment_exclusive_cumsum,
    segment_sum,
)
from adele.render.volumetric import train_volumetric
from adele.ops.reference.neus import neus_alpha_ref, composite_ref

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
RADIUS = 0.4


def sphere_field(radius=RADIUS):
    """Analytic SDF |x| - r; 'feature' = x (so colours can depend on position)."""
    return lambda x: (x.norm(dim=-1) - radius, x)


def normal_color(feat, d, n):
    return 0.5 * n + 0.5


def camera_rays(H=40, W=40, eye=(0.3, 0.4, -1.5), device="cpu"):
    K = torch.tensor([[1.1 * W, 0.0, W / 2], [0.0, 1.1 * W, H / 2], [0.0, 0.0, 1.0]])
    o, d = pixel_rays(look_at(eye, (0.0, 0.0, 0.0)), K, pixel_centers(H, W).reshape(-1, 2))
    return o.contiguous().to(device), d.contiguous().to(device)


def analytic_hit(o, d, radius=RADIUS):
    b = (o * d).sum(-1)
    disc = b * b - ((o * o).sum(-1) - radius**2)
    return disc > 0, -b - disc.clamp_min(0).sqrt()


def random_packed(R, gen, max_per_ray=9):
    cnt = torch.randint(0, max_per_ray + 1, (R,), generator=gen, dtype=torch.int32)
    cnt[0] = 0  # an empty ray
    start = (torch.cumsum(cnt, 0) - cnt).int()
    ri = torch.repeat_interleave(torch.arange(R, dtype=torch.int32), cnt.long())
    return ri, start, cnt


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("early_stop_eps", [0.0, 1e-4])
def test_sphere_silhouette_and_depth(device, early_stop_eps):
    o, d = camera_rays(device=device)
    grid = OccupancyGrid(roi_radius=0.6, resolution=48).to(device)
    inv_s = torch.tensor(3000.0, device=device)
    grid.update(sphere_field(), inv_s, 0)
    assert grid.occupied_fraction() < 0.3
    with torch.no_grad():
        out = render_rays(o, d, sphere_field(), normal_color, inv_s, grid, bg_color=(1.0, 1.0, 1.0),
                          early_stop_eps=early_stop_eps)
    hit, t_hit = analytic_hit(o, d)
    assert 0.15 < hit.float().mean() < 0.85
    pred = out["opacity"] > 0.5
    iou = (pred & hit).sum().item() / (pred | hit).sum().item()
    assert iou > 0.98
    m = hit & pred
    depth = out["depth_t"][m] / out["opacity"][m]
    assert (depth - t_hit[m]).abs().max().item() < 0.01 * RADIUS
    # normal of the first surface = analytic outward normal, background where the ray misses
    x_hit = o[m] + t_hit[m, None] * d[m]
    n = out["normal"][m] / out["opacity"][m, None]
    assert (n * x_hit / RADIUS).sum(-1).min().item() > 0.98
    miss = ~hit & (out["opacity"] < 1e-4)
    assert miss.sum() > 100
    torch.testing.assert_close(out["rgb"][miss], torch.ones_like(out["rgb"][miss]), atol=1e-4, rtol=0)
    assert eikonal_loss(out["eikonal_grad"]).item() < 1e-8
    assert out["num_samples"] == out["eikonal_grad"].shape[0] > 0


def test_early_stop_prunes_only_occluded_samples():
    o, d = camera_rays(24, 24)
    grid = OccupancyGrid(roi_radius=0.6, resolution=32)
    grid.update(sphere_field(), 800.0, 0)
    full = render_rays(o, d, sphere_field(), normal_color, 800.0, grid, create_graph=False)
    es = render_rays(o, d, sphere_field(), normal_color, 800.0, grid, create_graph=False, early_stop_eps=1e-3)
    assert es["num_samples"] < 0.5 * full["num_samples"]
    for k in ("rgb", "opacity", "depth_t", "normal"):
        torch.testing.assert_close(es[k], full[k], atol=3e-3, rtol=0)
    s = es["samples"]
    assert int(s.ray_count.sum()) == s.num_samples
    assert torch.equal(s.ray_start, (torch.cumsum(s.ray_count, 0) - s.ray_count).int())
    assert torch.equal(s.ray_idx.long(), torch.repeat_interleave(torch.arange(576), s.ray_count.long()))


def test_eikonal_detects_non_sdf():
    o, d = camera_rays(16, 16)
    scaled = lambda x: (2.0 * (x.norm(dim=-1) - RADIUS), x)  # noqa: E731  |grad| = 2
    out = render_rays(o, d, scaled, normal_color, 100.0, None, create_graph=False)
    assert abs(eikonal_loss(out["eikonal_grad"]).item() - 1.0) < 1e-5


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("ratio", [0.0, 0.37, 1.0])
def test_alpha_and_weights_match_float64_reference(device, ratio):
    gen = torch.Generator().manual_seed(0)
    ri, start, cnt = random_packed(60, gen)
    S = int(cnt.sum())
    sdf = (torch.rand(S, generator=gen) - 0.5) * 0.2
    grad = torch.randn(S, 3, generator=gen)
    dirs = torch.nn.functional.normalize(torch.randn(S, 3, generator=gen), dim=-1)
    dt = torch.full((S,), 0.01) * (1 + torch.rand(S, generator=gen))
    vals = torch.rand(S, 4, generator=gen)
    inv_s = 60.0
    dv = lambda t: t.to(device)  # noqa: E731
    a = neus_alpha(dv(sdf), dv(grad), dv(dirs), dv(dt), torch.tensor(inv_s, device=device), ratio)
    a_ref = neus_alpha_ref(sdf.double().numpy(), grad.double().numpy(), dirs.double().numpy(), dt.double().numpy(), inv_s, ratio)
    np.testing.assert_allclose(a.cpu().numpy(), a_ref, atol=2e-6)
    assert a_ref.min() < 0.05 and a_ref.max() > 0.5  # a non-trivial range was exercised
    w = composite_weights(a, dv(ri), dv(start))
    sums = segment_sum(w[:, None] * dv(vals), dv(start), dv(cnt))
    w_ref, sums_ref, op_ref = composite_ref(a.double().cpu().numpy(), cnt.numpy(), vals.double().numpy())
    np.testing.assert_allclose(w.cpu().numpy(), w_ref, atol=1e-6)
    np.testing.assert_allclose(sums.cpu().numpy(), sums_ref, atol=1e-5)
    np.testing.assert_allclose(segment_sum(w, dv(start), dv(cnt)).cpu().numpy(), op_ref, atol=1e-6)
    assert sums[0].abs().max() == 0  # empty ray


def test_compositing_gradcheck():
    """Finite-difference check (float64) of alpha -> weights -> per-ray sums w.r.t. sdf, gradient,
    inverse variance and per-sample colours."""
    gen = torch.Generator().manual_seed(1)
    ri, start, cnt = random_packed(7, gen, 5)
    S = int(cnt.sum())
    dd = torch.float64
    sdf = ((torch.rand(S, generator=gen) - 0.5) * 0.1).to(dd).requires_grad_()
    grad = (torch.randn(S, 3, generator=gen)).to(dd).requires_grad_()
    dirs = torch.nn.functional.normalize(torch.randn(S, 3, generator=gen), dim=-1).to(dd)
    dt = torch.full((S,), 0.02, dtype=dd)
    inv_s = torch.tensor(40.0, dtype=dd, requires_grad=True)
    col = torch.rand(S, 3, generator=gen).to(dd).requires_grad_()

    def f(sdf, grad, inv_s, col):
        a = neus_alpha(sdf, grad, dirs, dt, inv_s, 0.6)
        w = composite_weights(a, ri, start)
        return segment_sum(torch.cat([w[:, None], w[:, None] * col], 1), start, cnt)

    assert torch.autograd.gradcheck(f, (sdf, grad, inv_s, col), eps=1e-6, atol=1e-6)
    # the hand-written backward of the per-ray exclusive cumsum, first and second order
    x = torch.randn(S, dtype=dd, generator=gen).requires_grad_()
    g = lambda x: segment_exclusive_cumsum(x, ri, start, cnt)  # noqa: E731
    assert torch.autograd.gradcheck(g, (x,)) and torch.autograd.gradgradcheck(g, (x,))
    ref = torch.cat([torch.cumsum(x[s0 : s0 + n], 0) - x[s0 : s0 + n] for s0, n in zip(start.tolist(), cnt.tolist())])
    torch.testing.assert_close(g(x), ref)


def test_composite_large_scale_precision():
    """Many saturated rays: the float64 per-ray log-transmittance must not drift across rays."""
    R, n = 3000, 200
    start = (torch.arange(R, dtype=torch.int32) * n).int()
    ri = torch.repeat_interleave(torch.arange(R, dtype=torch.int32), n)
    a = torch.full((R * n,), 0.3)
    w = composite_weights(a, ri, start).view(R, n)
    want = 0.3 * 0.7 ** torch.arange(n, dtype=torch.float64)
    torch.testing.assert_close(w[-1].double(), want, atol=1e-7, rtol=1e-5)


def test_field_forms_agree():
    o, d = camera_rays(12, 12)
    sdf = lambda x: (x.norm(dim=-1, keepdim=True) - RADIUS, x)  # noqa: E731  [S,1] sdf is accepted
    grad_fn = lambda x, create_graph: x / x.norm(dim=-1, keepdim=True)  # noqa: E731

    class Triple:
        def sdf_grad_feat(self, x, create_graph):
            return x.norm(dim=-1) - RADIUS, x / x.norm(dim=-1, keepdim=True), x

    outs = [render_rays(o, d, f, normal_color, 500.0, None) for f in (sdf, (sdf, grad_fn), Triple())]
    for k in ("rgb", "opacity", "depth_t", "normal"):
        torch.testing.assert_close(outs[0][k], outs[1][k], atol=1e-5, rtol=0)
        torch.testing.assert_close(outs[0][k], outs[2][k], atol=1e-5, rtol=0)
    with pytest.raises(TypeError, match="field"):
        render_rays(o, d, 3, normal_color, 500.0, None)


def test_chunked_and_camera_depth():
    o, d = camera_rays(10, 10)
    ray_z = torch.rand(100) * 0.2 + 0.8
    full = render_rays(o, d, sphere_field(), normal_color, 300.0, None, ray_z=ray_z, bg_color=torch.rand(100, 3))
    bg = full["rgb"] - full["rgb"]  # same bg for the chunked call below
    ch = render_rays_chunked(o, d, sphere_field(), normal_color, 300.0, chunk=33, ray_z=ray_z, bg_color=bg)
    for k in ("opacity", "depth_t", "normal"):
        torch.testing.assert_close(ch[k], full[k].detach(), atol=1e-6, rtol=0)
    torch.testing.assert_close(full["depth"], full["depth_t"] * ray_z)
    assert ch["num_samples"] == full["num_samples"]


def test_background_callable_and_no_samples():
    o = torch.tensor([[0.0, 2.0, -3.0]])
    d = torch.tensor([[0.0, 0.0, 1.0]])  # misses the ROI
    out = render_rays(o, d, sphere_field(), normal_color, 100.0, None, bg_color=lambda dd: dd * 0 + 0.25)
    assert out["num_samples"] == 0
    torch.testing.assert_close(out["rgb"], torch.full((1, 3), 0.25))
    losses = neus_losses(out, torch.full((1, 3), 0.25), torch.zeros(1))
    assert losses["loss"].item() == 0.0


def test_losses_weights():
    out = dict(rgb=torch.zeros(4, 3), opacity=torch.full((4,), 0.5), eikonal_grad=torch.full((5, 3), 2.0 / math.sqrt(3)))
    L = neus_losses(out, torch.full((4, 3), 0.1), torch.ones(4))
    assert abs(L["photo"].item() - 0.1) < 1e-6 and abs(L["mask"].item() - 0.25) < 1e-6
    assert abs(L["eikonal"].item() - 1.0) < 1e-5
    assert abs(L["loss"].item() - (10 * 0.1 + 0.25 + 0.1 * 1.0)) < 1e-5


def test_cos_anneal_and_variance():
    assert cos_anneal_ratio(0, 100) == 0.0 and cos_anneal_ratio(50, 100) == 0.5 and cos_anneal_ratio(500, 100) == 1.0
    assert cos_anneal_ratio(3, 0) == 1.0
    v = VarianceNetwork(0.3)
    assert abs(v().item() - math.exp(3.0)) < 1e-3
    v().backward()
    assert abs(v.variance.grad.item() - 10 * math.exp(3.0)) < 1e-2


def test_dynamic_batch_converges_on_fixed_scene():
    grid = OccupancyGrid(roi_radius=0.6, resolution=32)
    grid.update(sphere_field(), torch.tensor(500.0), 0)
    target = 120_000
    batch = DynamicRayBatch(start_rays=256, target_samples=target, max_rays=8192, min_rays=64)
    gen = torch.Generator().manual_seed(3)
    H = W = 64
    o_all, d_all = camera_rays(H, W)
    hist = []
    for it in range(80):
        idx = torch.randint(0, H * W, (batch.num_rays,), generator=gen)
        smp = grid.sample(o_all[idx].contiguous(), d_all[idx].contiguous(), jitter=torch.rand(idx.shape[0], generator=gen))
        hist.append(smp.num_samples)
        batch.update(smp.num_samples)
    assert hist[0] < 0.5 * target  # started far from the target ...
    assert abs(np.mean(hist[-10:]) / target - 1) < 0.1  # ... and converged to it
    b2 = DynamicRayBatch(start_rays=256, target_samples=10**9, max_rays=1000)
    for _ in range(100):
        b2.update(100)
    assert b2.num_rays == 1000  # capped
    b2.load_state_dict(DynamicRayBatch(start_rays=300).state_dict())
    assert b2.num_rays == 300


class _SphereModel(nn.Module):
    def __init__(self, r0):
        super().__init__()
        self.r = nn.Parameter(torch.tensor(r0))
        self.c = nn.Parameter(torch.tensor([0.2, 0.2, 0.2]))

    def forward(self, x):
        return x.norm(dim=-1) - self.r, x

    def color(self, feat, d, n):
        return self.c.expand(feat.shape[0], 3)


@pytest.fixture
def one_thread():
    """Many small ops: torch's 2-thread pool is several times slower when other jobs share the 2 cores."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def test_train_volumetric_recovers_sphere(one_thread):
    """Volumetric-only training through the whole branch: the radius and colour of a learnable sphere
    converge to the ground truth rendered analytically (mask and white background)."""
    torch.manual_seed(0)
    gt_r, gt_c = 0.33, torch.tensor([0.9, 0.5, 0.1])
    rays = [camera_rays(24, 24, eye) for eye in [(0.0, 0.0, -1.5), (1.5, 0.2, 0.0), (0.3, -1.4, 0.4)]]
    o_all = torch.cat([r[0] for r in rays])
    d_all = torch.cat([r[1] for r in rays])
    hit, _ = analytic_hit(o_all, d_all, gt_r)
    rgb_all = torch.where(hit[:, None], gt_c, torch.ones(3))

    def get_batch(n, it):
        idx = torch.randint(0, o_all.shape[0], (n,))
        return dict(rays_o=o_all[idx], rays_d=d_all[idx], rgb=rgb_all[idx], mask=hit[idx].float())

    model = _SphereModel(0.22)
    var = VarianceNetwork(0.3)
    grid = OccupancyGrid(roi_radius=0.6, resolution=24, warmup_steps=16)
    batch = DynamicRayBatch(start_rays=128, target_samples=25_000, max_rays=1024)
    hist = train_volumetric(model, model.color, var, get_batch, 60, occ_grid=grid, ray_batch=batch,
                            bg_color=(1.0, 1.0, 1.0), cos_anneal_end=30, lr=2e-2, early_stop_eps=1e-4)
    assert abs(model.r.item() - gt_r) < 0.02  # from 0.22; Adam at lr 2e-2 jitters by ~0.01
    assert (model.c.detach() - gt_c).abs().max().item() < 0.05
    assert np.mean([h["loss"] for h in hist[-5:]]) < 0.3 * np.mean([h["loss"] for h in hist[:5]])
    assert var.variance.item() > 0.3  # sharpened
