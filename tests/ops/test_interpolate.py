"""Tests for adele.ops.interpolate (conventions: docs/conventions.md) against the float64 reference and
finite differences."""

from __future__ import annotations

import pytest
import torch
from tests.conftest import DEVICES, requires_cuda

from adele.ops import tuning
from adele.ops.interpolate import interpolate
from adele.ops.reference.interpolate import interpolate_ref
from adele.ops.reference.rasterize import barycentrics_ref
from adele.ops.rasterize import rasterize


def scene(B=2, V=30, T=40, seed=0, res=(20, 24), min_cover=0.5):
    g = torch.Generator().manual_seed(seed)
    w = 1.0 + 2.0 * torch.rand(B, V, generator=g)
    xy = (torch.rand(B, V, 2, generator=g) * 2.2 - 1.1) * w[..., None]
    pos = torch.cat([xy, (0.5 * w)[..., None], w[..., None]], -1).contiguous()
    tri = torch.randint(0, V, (T, 3), generator=g, dtype=torch.int32)
    rast, db = rasterize(None, pos, tri, res)
    assert (rast[..., 3] > 0).float().mean() > min_cover
    return pos, tri, rast, db


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("attr_kind", ["shared", "batched", "broadcast"])
def test_forward_vs_reference(device, attr_kind):
    pos, tri, rast, db = scene()
    B, V = pos.shape[:2]
    g = torch.Generator().manual_seed(1)
    attr = {"shared": torch.randn(V, 5, generator=g), "batched": torch.randn(B, V, 5, generator=g),
            "broadcast": torch.randn(1, V, 5, generator=g)}[attr_kind]  # fmt: skip
    out, out_da = interpolate(attr.to(device), rast.to(device), tri.to(device), db.to(device), diff_attrs=[0, 3])
    ref, ref_da = interpolate_ref(attr, rast, tri, db, diff_attrs=[0, 3])
    assert out.shape == (B, 20, 24, 5) and out_da.shape == (B, 20, 24, 4)
    assert torch.allclose(out.cpu().double(), ref, atol=1e-5)
    assert torch.allclose(out_da.cpu().double(), ref_da, atol=1e-5)
    assert (out.cpu()[rast[..., 3] == 0] == 0).all()
    out2, da2 = interpolate(attr.to(device), rast.to(device), tri.to(device))
    assert torch.equal(out2, out) and da2.shape == (B, 20, 24, 0)
    _, da_all = interpolate(attr.to(device), rast.to(device), tri.to(device), db.to(device), diff_attrs="all")
    assert torch.allclose(da_all[..., [0, 1, 6, 7]], out_da)


@pytest.mark.parametrize("device", DEVICES)
def test_gradients_vs_reference(device):
    pos, tri, rast, db = scene(seed=2)
    V = pos.shape[1]
    g = torch.Generator().manual_seed(3)
    attr = torch.randn(2, V, 4, generator=g)
    Wo = torch.randn(2, 20, 24, 4, generator=g)
    Wd = torch.randn(2, 20, 24, 4, generator=g)
    a = attr.detach().clone().to(device).requires_grad_(True)
    r = rast.detach().clone().to(device).requires_grad_(True)
    d = db.detach().clone().to(device).requires_grad_(True)
    out, da = interpolate(a, r, tri.to(device), d, diff_attrs=[1, 2])
    ((out * Wo.to(device)).sum() + (da * Wd.to(device)).sum()).backward()
    a64 = attr.detach().double().requires_grad_(True)
    r64 = rast.detach().double().requires_grad_(True)
    d64 = db.detach().double().requires_grad_(True)
    o64, da64 = interpolate_ref(a64, r64, tri, d64, diff_attrs=[1, 2])
    ((o64 * Wo.double()).sum() + (da64 * Wd.double()).sum()).backward()
    assert torch.allclose(a.grad.cpu().double(), a64.grad, atol=1e-4, rtol=1e-4)
    assert torch.allclose(r.grad.cpu().double()[..., :2], r64.grad[..., :2], atol=1e-4, rtol=1e-4)
    assert (r.grad[..., 2:] == 0).all()
    assert torch.allclose(d.grad.cpu().double(), d64.grad, atol=1e-4, rtol=1e-4)


def test_backward_run_length(monkeypatch):
    """The attribute gradients of consecutive pixels of one triangle are summed before the atomics (bwd_run
    pixels per thread): the run length only changes the summation order."""
    pos, tri, rast, db = scene(seed=2)
    g = torch.Generator().manual_seed(4)
    attr = torch.randn(2, pos.shape[1], 3, generator=g)
    Wo, Wd = torch.randn(2, 20, 24, 3, generator=g), torch.randn(2, 20, 24, 4, generator=g)

    def run():
        a, r, d = (t.clone().requires_grad_(True) for t in (attr, rast, db))
        out, da = interpolate(a, r, tri, d, diff_attrs=[0, 2])
        ((out * Wo).sum() + (da * Wd).sum()).backward()
        return a.grad, r.grad, d.grad

    ref = run()
    for n in (1, 5, 32):
        monkeypatch.setitem(tuning.INTERPOLATE["cpu"], "bwd_run", n)
        for x, y in zip(run(), ref):
            assert torch.allclose(x, y, rtol=1e-5, atol=1e-6)


def test_finite_differences():
    """Central differences of the float32 op w.r.t. attr, rast (u, v) and rast_db: <= 1e-3 relative."""
    pos, tri, rast, db = scene(B=1, V=12, T=10, seed=4, res=(8, 10), min_cover=0.25)
    g = torch.Generator().manual_seed(5)
    attr = torch.randn(12, 3, generator=g)
    Wo = torch.randn(1, 8, 10, 3, generator=g)
    Wd = torch.randn(1, 8, 10, 2, generator=g)

    def f(a, r, d):
        o, da = interpolate(a, r, tri, d, diff_attrs=[2])
        return (o.double() * Wo.double()).sum() + (da.double() * Wd.double()).sum()

    ins = [attr.clone().requires_grad_(True), rast.clone().requires_grad_(True), db.clone().requires_grad_(True)]
    grads = torch.autograd.grad(f(*ins).float(), ins)
    eps = 1e-2
    for i, (x, gx) in enumerate(zip(ins, grads)):
        x = x.detach()
        fd = torch.zeros_like(x).view(-1)
        flat = x.view(-1)
        idx = range(flat.numel()) if i != 1 else [k for k in range(flat.numel()) if k % 4 < 2]  # u, v only
        for k in idx:
            xp, xm = flat.clone(), flat.clone()
            xp[k] += eps
            xm[k] -= eps
            args_p = [t.detach() for t in ins]
            args_m = [t.detach() for t in ins]
            args_p[i], args_m[i] = xp.view_as(x), xm.view_as(x)
            fd[k] = (f(*args_p) - f(*args_m)) / (2 * eps)
        fd = fd.view_as(x)
        sel = gx.clone().view(-1)
        if i == 1:
            sel = sel.view(-1, 4)[:, :2].reshape(-1)
            fdv = fd.view(-1, 4)[:, :2].reshape(-1)
        else:
            fdv = fd.view(-1)
        rel = (sel - fdv).norm() / fdv.norm().clamp_min(1e-12)
        assert rel <= 1e-3, (i, rel.item())


@pytest.mark.parametrize("device", DEVICES)
def test_end_to_end_position_gradients(device):
    """rasterize -> interpolate, gradients to the clip positions (incl. through rast_db) vs float64 autograd."""
    pos, tri, rast, db = scene(seed=6)
    V = pos.shape[1]
    g = torch.Generator().manual_seed(7)
    attr = torch.randn(V, 3, generator=g)
    Wo = torch.randn(2, 20, 24, 3, generator=g)
    Wd = torch.randn(2, 20, 24, 2, generator=g)
    p = pos.detach().clone().to(device).requires_grad_(True)
    r, d = rasterize(None, p, tri.to(device), (20, 24), grad_db=True)
    o, da = interpolate(attr.to(device), r, tri.to(device), d, diff_attrs=[1])
    ((o * Wo.to(device)).sum() + (da * Wd.to(device)).sum()).backward()
    p64 = pos.detach().double().requires_grad_(True)
    ids = r[..., 3].round().long().cpu() - 1
    uvz, db64 = barycentrics_ref(p64, tri, ids, (20, 24))
    r64 = torch.cat([uvz, (ids + 1).double()[..., None]], -1)
    o64, da64 = interpolate_ref(attr.double(), r64, tri, db64, diff_attrs=[1])
    ((o64 * Wo.double()).sum() + (da64 * Wd.double()).sum()).backward()
    rel = (p.grad.cpu().double() - p64.grad).norm() / p64.grad.norm()
    assert rel < 1e-4, rel


def test_range_mode():
    g = torch.Generator().manual_seed(8)
    pos = torch.cat([torch.rand(20, 2, generator=g) * 2 - 1, torch.full((20, 1), 0.5), torch.ones(20, 1)], -1)
    tri = torch.randint(0, 20, (16, 3), generator=g, dtype=torch.int32)
    ranges = torch.tensor([[0, 8], [8, 8]], dtype=torch.int32)
    rast, db = rasterize(None, pos, tri, (12, 12), ranges=ranges)
    attr = torch.randn(20, 2, generator=g)
    out, _ = interpolate(attr, rast, tri)
    ref, _ = interpolate_ref(attr, rast, tri)
    assert torch.allclose(out.double(), ref, atol=1e-5)


@pytest.mark.parametrize("device", DEVICES)
def test_determinism_and_no_nan_for_degenerate_scenes(device):
    pos = torch.tensor(
        [
            [0.1, 0.1, 0.5, 1.0], [0.1, 0.1, 0.5, 1.0], [0.4, 0.3, 0.5, 1.0],  # zero area
            [-1e7, -1e7, 0.0, 1.0], [1e7, -1e7, 0.0, 1.0], [0.0, 1e7, 0.0, 1.0],  # huge
            [-0.5, -0.5, 0.0, 1.0], [0.5, -0.5, 0.0, 1.0], [0.0, 0.5, 0.0, -1e-8],  # w crosses zero
            [-1.0, -1.0, -2.0, -1.0], [1.0, -1.0, -2.0, -1.0], [0.0, 1.0, -2.0, -1.0],  # behind the camera
        ]
    )[None].to(device)  # fmt: skip
    tri = torch.arange(12, dtype=torch.int32, device=device).view(-1, 3)
    p = pos.detach().clone().requires_grad_(True)
    attr = torch.randn(12, 3, device=device, requires_grad=True)
    r, d = rasterize(None, p, tri, (16, 16), grad_db=True)
    outs = [interpolate(attr, r, tri, d, diff_attrs="all") for _ in range(2)]
    assert torch.equal(outs[0][0], outs[1][0]) and torch.equal(outs[0][1], outs[1][1])
    out, da = outs[0]
    assert torch.isfinite(out).all() and torch.isfinite(da).all() and (r[..., 3] > 0).any()
    (out.sum() + da.sum()).backward()
    assert torch.isfinite(p.grad).all() and torch.isfinite(attr.grad).all()


@pytest.mark.parametrize("device", DEVICES)
def test_empty_mesh(device):
    rast = torch.zeros(1, 4, 5, 4, device=device, requires_grad=True)
    attr = torch.randn(3, 2, device=device, requires_grad=True)
    tri = torch.zeros(0, 3, dtype=torch.int32, device=device)
    out, _ = interpolate(attr, rast, tri)
    assert (out == 0).all() and out.shape == (1, 4, 5, 2)
    out.sum().backward()
    assert (attr.grad == 0).all() and (rast.grad == 0).all()


def test_validation_errors():
    pos, tri, rast, db = scene()
    attr = torch.randn(30, 3)
    with pytest.raises(TypeError, match="attr"):
        interpolate(attr.double(), rast, tri)
    with pytest.raises(ValueError, match="attr"):
        interpolate(torch.randn(3, 30, 3), rast, tri)
    with pytest.raises(ValueError, match="rast"):
        interpolate(attr, rast[..., :3].contiguous(), tri)
    with pytest.raises(ValueError, match="rast_db"):
        interpolate(attr, rast, tri, diff_attrs=[0])
    with pytest.raises(ValueError, match="diff_attrs"):
        interpolate(attr, rast, tri, db, diff_attrs=[5])
    with pytest.raises(TypeError, match="tri"):
        interpolate(attr, rast, tri.long())


@requires_cuda
def test_cpu_cuda_agreement():
    pos, tri, rast, db = scene(seed=9)
    attr = torch.randn(30, 4)
    a, ada = interpolate(attr, rast, tri, db, diff_attrs="all")
    b, bda = interpolate(attr.cuda(), rast.cuda(), tri.cuda(), db.cuda(), diff_attrs="all")
    assert torch.allclose(a, b.cpu(), atol=1e-6) and torch.allclose(ada, bda.cpu(), atol=1e-6)
