"""Tests for adele.ops.rasterize (conventions: docs/conventions.md) against the float64 brute-force
reference in adele.ops.reference.rasterize."""

from __future__ import annotations

import math

import pytest
import torch
from tests.conftest import DEVICES, requires_cuda

import importlib

R = importlib.import_module("adele.ops.rasterize")  # the module (the package exports the function)
from adele.ops import tuning
from adele.ops.reference.rasterize import barycentrics_ref, rasterize_ref
from adele.ops.rasterize import rasterize

NEAR, FAR = 0.1, 10.0


def to_clip(X, fx=1.6, fy=1.9):
    """Camera-space points [...,3] (depth = z > 0 in front) -> OpenGL-style clip coordinates [...,4]."""
    a = (FAR + NEAR) / (FAR - NEAR)
    b = -2 * FAR * NEAR / (FAR - NEAR)
    z = X[..., 2]
    return torch.stack([X[..., 0] * fx, X[..., 1] * fy, a * z + b, z], -1)


def random_scene(B, T, V, seed, size=1.0):
    g = torch.Generator().manual_seed(seed)
    X = (torch.rand(B, V, 3, generator=g) * 2 - 1) * torch.tensor([0.9, 0.9, 0.0])
    X[..., 2] = 1.0 + 2.5 * torch.rand(B, V, generator=g)
    X[..., :2] *= X[..., 2:3]
    c = torch.randint(0, V, (T,), generator=g)
    off = (torch.randn(T, 2, 3, generator=g) * 0.25 * size).clamp(-0.6, 0.6)
    # triangles: a random vertex plus two new vertices near it (moderately sized, overlapping)
    verts = [X]
    t0 = c
    X1 = X[:, c] + off[None, :, 0] * X[:, c, 2:3]
    X2 = X[:, c] + off[None, :, 1] * X[:, c, 2:3]
    X1[..., 2] = X[:, c, 2] * (1 + 0.3 * off[None, :, 0, 2])
    X2[..., 2] = X[:, c, 2] * (1 + 0.3 * off[None, :, 1, 2])
    verts = torch.cat([X, X1, X2], 1)
    tri = torch.stack([t0, V + torch.arange(T), V + T + torch.arange(T)], 1)
    return to_clip(verts).contiguous(), tri.to(torch.int32)


def icosphere_scene(B, subdiv=2, seed=0):
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=subdiv)
    g = torch.Generator().manual_seed(seed)
    v = torch.tensor(m.vertices, dtype=torch.float32)
    v = v * (1 + 0.05 * torch.randn(v.shape[0], 1, generator=g))
    f = torch.tensor(m.faces, dtype=torch.int32)
    pos = []
    for b in range(B):
        ang = 0.7 * b
        Rm = torch.tensor([[math.cos(ang), 0, math.sin(ang)], [0, 1, 0], [-math.sin(ang), 0, math.cos(ang)]])
        X = v @ Rm.T + torch.tensor([0.15 * b, -0.1, 3.0])
        pos.append(to_clip(X))
    return torch.stack(pos).contiguous(), f


def compare(rast, ref, amb, uv_tol=1e-5):
    ids = rast[..., 3].double()
    rids = ref[..., 3]
    m = ~amb
    assert m.float().mean() > 0.85, "test scene too ambiguous to be meaningful"
    agree = (ids == rids)[m].double().mean().item()
    assert agree >= 0.999, f"visibility agreement {agree}"
    same = m & (ids == rids) & (rids > 0)
    assert same.sum() > 100
    for c in range(3):
        err = (rast[..., c].double() - ref[..., c])[same].abs().max().item()
        assert err <= uv_tol, f"channel {c} max error {err}"


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("path", [pytest.param("fixed", marks=pytest.mark.slow), "homogeneous", "big"])
def test_visibility_and_barycentrics_vs_reference(device, path, monkeypatch):
    if path == "homogeneous":
        monkeypatch.setattr(R, "_FORCE_HOMOGENEOUS", True)
    if path == "big":
        _queue_everything(monkeypatch, device, 16)
    for pos, tri, res in [
        (*random_scene(2, 40, 30, seed=1), (48, 64)),
        (*icosphere_scene(2), (40, 36)),
    ]:
        rast, db = rasterize(None, pos.to(device), tri.to(device), res)
        assert rast.shape == (2, *res, 4) and db.shape == (2, *res, 4)
        key = (pos.sum().item(), tri.shape[0], res)
        if key not in _REF_CACHE:
            _REF_CACHE[key] = rasterize_ref(pos, tri, res)
        compare(rast.cpu(), *_REF_CACHE[key])


_REF_CACHE = {}


def _queue_everything(monkeypatch, device, cost):
    """Send every triangle whose estimated cost exceeds ``cost`` pixels to the shared-thread queue kernel, with
    several threads per triangle and several groups (so the lane / group striding is exercised on CPU too)."""
    t = tuning.RASTERIZE[torch.device(device).type]
    monkeypatch.setitem(t, "big_triangle_pixels", cost)
    monkeypatch.setitem(t, "prep_clears", not t["prep_clears"])  # the other z-buffer clear too
    monkeypatch.setitem(t, "early_z", 1 - t["early_z"])  # and the other depth-test variant
    monkeypatch.setitem(t, "queue_threads", 3)
    monkeypatch.setitem(t, "queue_groups", 2)


def test_range_mode_matches_instanced():
    pos, tri = random_scene(1, 30, 20, seed=2)
    pos = pos[0].contiguous()
    ranges = torch.tensor([[0, 12], [12, 18], [5, 0]], dtype=torch.int32)
    rast, _ = rasterize(None, pos, tri, (32, 40), ranges=ranges)
    for b, (s, c) in enumerate(ranges.tolist()):
        r1, _ = rasterize(None, pos[None].contiguous(), tri[s : s + c].contiguous(), (32, 40))
        exp = r1[0].clone()
        exp[..., 3] = torch.where(exp[..., 3] > 0, exp[..., 3] + s, exp[..., 3])  # ids are global in range mode
        assert torch.equal(rast[b], exp)
    ref, amb = rasterize_ref(pos, tri, (32, 40), ranges=ranges)
    assert ((rast[..., 3].double() == ref[..., 3]) | amb).all()


def plane_mesh(n, res, jitter=0.0, tilt=0.0, seed=0, on_centres=True):
    """Screen-covering tessellated plane: (n+1)^2 grid vertices, quads split along alternating diagonals,
    random windings. With ``on_centres`` the grid vertices lie exactly on pixel centres."""
    H, W = res
    g = torch.Generator().manual_seed(seed)
    step = 4
    js = torch.arange(n + 1) * step - step  # pixel columns / rows of the grid lines
    if on_centres:
        xs = (2 * js.double() + 1) / W - 1
        ys = (2 * js.double() + 1) / H - 1
    else:
        xs = torch.linspace(-1.15, 1.15, n + 1, dtype=torch.float64)
        ys = torch.linspace(-1.15, 1.15, n + 1, dtype=torch.float64)
    Y, X = torch.meshgrid(ys, xs, indexing="ij")
    X, Y = X.clone(), Y.clone()
    if jitter:
        inner = (slice(1, -1), slice(1, -1))
        X[inner] += jitter * (torch.rand(n - 1, n - 1, generator=g, dtype=torch.float64) - 0.5) * (2 * step / W)
        Y[inner] += jitter * (torch.rand(n - 1, n - 1, generator=g, dtype=torch.float64) - 0.5) * (2 * step / H)
    w = 2.0 + tilt * (X + 0.5 * Y)
    pos = torch.stack([X * w, Y * w, 0.3 * w, w], -1).reshape(-1, 4).float()
    idx = torch.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    tris = []
    for i in range(n):
        for j in range(n):
            a, b, c, d = idx[i, j], idx[i, j + 1], idx[i + 1, j], idx[i + 1, j + 1]
            if (i + j) % 2:
                tris += [[a, b, d], [a, d, c]]
            else:
                tris += [[a, b, c], [b, d, c]]
    tri = torch.tensor(tris, dtype=torch.int32)
    flip = torch.rand(tri.shape[0], generator=g) < 0.5
    tri[flip] = tri[flip][:, [0, 2, 1]]
    return pos.contiguous(), tri


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize(
    "cfg",
    [
        dict(on_centres=True),  # vertices and diagonal edges exactly through pixel centres: tie rule
        dict(on_centres=True, path="big"),
        dict(on_centres=False, jitter=0.8, tilt=0.6),  # perspective, irregular
        dict(on_centres=False, jitter=0.8, tilt=0.6, path="homogeneous"),
        dict(on_centres=True, path="homogeneous"),
    ],
)
def test_plane_covers_every_pixel_exactly_once(device, cfg, monkeypatch):
    cfg = dict(cfg)
    path = cfg.pop("path", "fixed")
    if path == "homogeneous":
        monkeypatch.setattr(R, "_FORCE_HOMOGENEOUS", True)
    if path == "big":
        _queue_everything(monkeypatch, device, 1)
    res = (32, 32)
    pos, tri = plane_mesh(10, res, **cfg)
    T = tri.shape[0]
    ranges = torch.stack([torch.arange(T), torch.ones(T, dtype=torch.long)], 1).to(torch.int32)
    rast, _ = rasterize(None, pos.to(device), tri.to(device), res, ranges=ranges)  # one image per triangle
    cover = (rast[..., 3] > 0).sum(0)
    assert cover.min().item() == 1 and cover.max().item() == 1, f"coverage counts {cover.unique().tolist()}"
    # each image shows its own triangle only
    ids = rast[..., 3].cpu()
    assert ((ids == 0) | (ids == torch.arange(1, T + 1).view(T, 1, 1).float())).all()
    # and all triangles together give every pixel one id
    full, _ = rasterize(None, pos[None].to(device), tri.to(device), res)
    assert (full[..., 3] > 0).all()


def sliver_scene(res, n_big=5, n_sliver=80, seed=11):
    """Big overlapping triangles (boxes beyond the per-triangle kernel's 128-pixel limit) and long thin slivers
    in every orientation (walked along rows or columns), at varying depths; one image."""
    H, W = res
    g = torch.Generator().manual_seed(seed)
    big = (torch.rand(n_big, 3, 2, generator=g) * 2.6 - 1.3).double()
    c = (torch.rand(n_sliver, 1, 2, generator=g) * 2 - 1).double()
    ang = torch.rand(n_sliver, generator=g).double() * math.pi
    length = (5 + 55 * torch.rand(n_sliver, generator=g).double()) * 2 / max(H, W)
    d = torch.stack([ang.cos(), ang.sin()], -1)[:, None] * length[:, None, None]
    n = torch.stack([-ang.sin(), ang.cos()], -1)[:, None] * (0.4 * 2 / max(H, W))
    sl = torch.cat([c - d, c + d + n, c + d - n], 1)
    xy = torch.cat([big, sl]).reshape(-1, 2)
    w = 1.0 + 2.0 * torch.rand(xy.shape[0], generator=g).double()
    z = (torch.rand(xy.shape[0], generator=g).double() * 1.6 - 0.8) * w
    pos = torch.stack([xy[:, 0] * w, xy[:, 1] * w, z, w], -1).float()[None].contiguous()
    tri = torch.arange(xy.shape[0], dtype=torch.int32).view(-1, 3)
    return pos, tri


@pytest.mark.parametrize("device", DEVICES)
def test_large_and_sliver_triangles_vs_reference(device, monkeypatch):
    res = (150, 170)
    pos, tri = sliver_scene(res)
    rast, _ = rasterize(None, pos.to(device), tri.to(device), res)
    ref, amb = rasterize_ref(pos, tri, res)
    compare(rast.cpu(), ref, amb)
    ids = rast[..., 3].cpu()
    assert (ids > 5).sum() > 300 and (ids.unique() > 5).sum() > 40  # the slivers are drawn
    # every triangle through the queue kernel: the same image
    _queue_everything(monkeypatch, device, 1)
    rast2, db2 = rasterize(None, pos.to(device), tri.to(device), res)
    assert torch.equal(rast2, rast)


@pytest.mark.parametrize("device", DEVICES)
def test_depth_test_and_ties(device):
    # two identical triangles (tie -> lower id) and one in front of half the screen
    X = torch.tensor(
        [[-2.0, -2.0, 2.0], [3.0, -2.0, 2.0], [-2.0, 3.0, 2.0], [0.0, -2.0, 1.5], [3.0, -2.0, 1.5], [0.0, 3.0, 1.5]]
    )
    pos = to_clip(X, 1.0, 1.0)[None].contiguous().to(device)
    tri = torch.tensor([[0, 1, 2], [0, 1, 2], [3, 4, 5]], dtype=torch.int32, device=device)
    rast, _ = rasterize(None, pos, tri, (16, 16))
    ids = rast[0, ..., 3].cpu()
    ref, amb = rasterize_ref(pos.cpu(), tri.cpu(), (16, 16), tie_z=0.0)
    assert torch.equal(ids.double()[~amb[0]], ref[0, ..., 3][~amb[0]])
    assert set(ids.unique().tolist()) <= {0.0, 1.0, 3.0} and (ids == 1).any() and (ids == 3).any()


@pytest.mark.parametrize("device", DEVICES)
def test_near_far_and_behind_camera_clipping(device):
    # triangles crossing the near plane, the camera plane (w <= 0) and the far plane
    X = torch.tensor(
        [
            [-0.5, -0.3, 1.5], [0.5, -0.3, 1.5], [0.0, 0.5, -1.0],  # one vertex behind the camera
            [-0.1, 0.05, 0.05], [1.6, 0.6, 3.0], [0.1, -0.4, 0.5],  # crosses the near plane
            [-3.0, 1.5, 5.0], [12.0, 8.0, 20.0], [0.0, -5.0, 8.0],  # crosses the far plane
            [-0.3, -0.3, -1.0], [0.3, -0.3, -1.0], [0.0, 0.3, -1.0],  # entirely behind the camera
        ]
    )  # camera space (fmt: skip)
    pos = to_clip(X)
    tri = torch.arange(12, dtype=torch.int32).view(4, 3)
    for b in range(4):
        p = pos[None].contiguous().to(device)
        t = tri[b : b + 1].to(device)
        rast, db = rasterize(None, p, t, (40, 40))
        assert torch.isfinite(rast).all() and torch.isfinite(db).all()
        ref, amb = rasterize_ref(p.cpu(), t.cpu(), (40, 40))
        m = ~amb
        assert torch.equal((rast[..., 3].cpu() > 0)[m], (ref[..., 3] > 0)[m]), f"triangle {b}"
        same = m & (ref[..., 3] > 0)
        if b == 3:
            assert (rast[..., 3] == 0).all()
        else:
            assert same.sum() > 20
            assert ((rast[..., :2].cpu().double() - ref[..., :2])[same].abs().max() < 1e-5)
        z = rast[..., 2][rast[..., 3] > 0]
        assert ((z >= -1) & (z <= 1)).all()


def _loss_weights(shape, seed):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(shape, generator=g), torch.randn(shape[:-1] + (4,), generator=g)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("grad_db", [False, True])
def test_gradients_vs_float64_reference(device, grad_db):
    pos, tri = icosphere_scene(2)
    res = (24, 28)
    pos_d = pos.detach().clone().to(device).requires_grad_(True)
    rast, db = rasterize(None, pos_d, tri.to(device), res, grad_db=grad_db)
    Wr, Wdb = _loss_weights(rast.shape, 3)
    Wr[..., 2:] = 0  # z/w and id carry no gradient
    loss = (rast * Wr.to(device)).sum() + ((db * Wdb.to(device)).sum() if grad_db else 0)
    (g,) = torch.autograd.grad(loss, pos_d)
    ids = rast[..., 3].round().long().cpu() - 1
    p64 = pos.detach().double().requires_grad_(True)
    uvz, db_ref = barycentrics_ref(p64, tri, ids, res)
    # forward agreement of the pixel derivatives (analytic vs autograd w.r.t. the pixel position)
    assert torch.allclose(db.cpu().double(), db_ref.detach(), atol=1e-4, rtol=1e-4)
    loss_ref = (uvz[..., :2] * Wr[..., :2].double()).sum() + ((db_ref * Wdb.double()).sum() if grad_db else 0)
    (g_ref,) = torch.autograd.grad(loss_ref, p64)
    g = g.cpu().double()
    rel = (g - g_ref).norm() / g_ref.norm()
    assert rel < 1e-4, rel
    assert (g[..., 2] == 0).all()


def test_backward_run_length_changes_only_the_summation_order(monkeypatch):
    # the backward sums the gradients of consecutive pixels of one triangle before its atomics (bwd_run pixels per
    # thread): the run length only changes the summation order
    pos, tri = icosphere_scene(2)
    res = (24, 28)
    Wr, Wdb = _loss_weights((2, *res, 4), 5)

    def run():
        p = pos.clone().requires_grad_(True)
        r, db = rasterize(None, p, tri, res, grad_db=True)
        r2, _ = rasterize(None, p, tri, res)
        ((r[..., :2] * Wr[..., :2]).sum() + (db * Wdb).sum() + (r2[..., :2] * Wdb[..., :2]).sum()).backward()
        return r, db, p.grad

    r0, db0, g0 = run()
    for n in (1, 7):
        monkeypatch.setitem(tuning.RASTERIZE["cpu"], "bwd_run", n)
        r, db, g = run()
        assert torch.equal(r, r0) and torch.equal(db, db0)
        assert torch.allclose(g, g0, rtol=1e-5, atol=1e-5 * g0.abs().max().item())


def test_gradient_finite_differences():
    # one large triangle; pixels well inside keep their triangle under the perturbation
    X = torch.tensor([[-0.8, -0.7, 1.5], [0.9, -0.5, 2.5], [-0.1, 0.9, 2.0]])
    X[:, :2] *= X[:, 2:3]
    pos0 = to_clip(X, 1.0, 1.0)[None].contiguous()
    tri = torch.tensor([[0, 1, 2]], dtype=torch.int32)
    res = (16, 16)
    rast0, _ = rasterize(None, pos0, tri, res)
    inside = (rast0[..., 0] > 0.05) & (rast0[..., 1] > 0.05) & (rast0[..., 0] + rast0[..., 1] < 0.95)
    Wr = torch.randn(rast0.shape) * inside[..., None]
    Wr[..., 2:] = 0

    def f(p):
        r, _ = rasterize(None, p, tri, res)
        return (r.double() * Wr.double()).sum()

    p = pos0.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(f(p).float(), p)
    eps = 1e-3
    fd = torch.zeros_like(pos0)
    for i in range(3):
        for c in (0, 1, 3):
            d = torch.zeros_like(pos0)
            d[0, i, c] = eps
            fd[0, i, c] = (f(pos0 + d) - f(pos0 - d)) / (2 * eps)
    assert torch.allclose(g, fd, rtol=1e-2, atol=1e-2 * fd.abs().max().item())


@pytest.mark.parametrize("device", DEVICES)
def test_determinism(device, monkeypatch):
    pos, tri = random_scene(2, 60, 40, seed=5)
    pos, tri = pos.to(device), tri.to(device)
    a = rasterize(None, pos, tri, (40, 48))
    b = rasterize(None, pos, tri, (40, 48))
    _queue_everything(monkeypatch, device, 8)
    c = rasterize(None, pos, tri, (40, 48))
    for x, y, z in zip(a, b, c):
        assert torch.equal(x, y) and torch.equal(x, z)


@pytest.mark.parametrize("device", DEVICES)
def test_no_nan_for_degenerate_huge_and_behind_camera(device):
    pos = torch.tensor(
        [
            [0.1, 0.1, 0.5, 1.0], [0.1, 0.1, 0.5, 1.0], [0.4, 0.3, 0.5, 1.0],  # repeated vertex (zero area)
            [0.0, 0.0, 0.5, 1.0], [0.2, 0.2, 0.5, 1.0], [0.4, 0.4, 0.5, 1.0],  # collinear
            [-1e7, -1e7, 0.0, 1.0], [1e7, -1e7, 0.0, 1.0], [0.0, 1e7, 0.0, 1.0],  # huge
            [-1.0, -1.0, 0.0, 0.0], [1.0, -1.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0],  # all w = 0
            [-1.0, -1.0, -2.0, -1.0], [1.0, -1.0, -2.0, -1.0], [0.0, 1.0, -2.0, -1.0],  # behind the camera
            [-0.5, -0.5, 0.0, 1.0], [0.5, -0.5, 0.0, 1.0], [0.0, 0.5, 0.0, -1e-8],  # w crosses zero
            [-0.5, -0.5, 0.0, 1.0], [0.5, -0.5, 0.0, 1.0], [0.0, 0.5, 0.0, 1e-30],  # w tiny positive
        ]
    )  # fmt: skip
    tri = torch.arange(pos.shape[0], dtype=torch.int32).view(-1, 3)
    pos_d = pos[None].to(device).contiguous().requires_grad_(True)
    rast, db = rasterize(None, pos_d, tri.to(device), (24, 24), grad_db=True)
    assert torch.isfinite(rast).all() and torch.isfinite(db).all()
    assert (rast[..., 3] > 0).any()
    ((rast[..., :2] * 1.3).sum() + db.sum()).backward()
    assert torch.isfinite(pos_d.grad).all()


@pytest.mark.parametrize("device", DEVICES)
def test_empty_mesh(device):
    pos = torch.randn(2, 5, 4, device=device, requires_grad=True)
    tri = torch.zeros(0, 3, dtype=torch.int32, device=device)
    rast, db = rasterize(None, pos, tri, (8, 10))
    assert rast.shape == (2, 8, 10, 4) and (rast == 0).all() and (db == 0).all()
    rast.sum().backward()
    assert pos.grad is not None and (pos.grad == 0).all()


def test_validation_errors():
    pos = torch.randn(1, 5, 4)
    tri = torch.zeros(1, 3, dtype=torch.int32)
    r1, _ = rasterize(R.RasterizeCudaContext(device="cpu"), pos, tri, (8, 8))  # nvdiffrast-style context: ignored
    assert torch.equal(r1, rasterize(None, pos, tri, (8, 8))[0])
    with pytest.raises(TypeError, match="pos"):
        rasterize(None, pos.double(), tri, (8, 8))
    with pytest.raises(ValueError, match="pos"):
        rasterize(None, torch.randn(1, 5, 3), tri, (8, 8))
    with pytest.raises(TypeError, match="tri"):
        rasterize(None, pos, tri.long(), (8, 8))
    with pytest.raises(ValueError, match="ranges"):
        rasterize(None, pos[0], tri, (8, 8))
    with pytest.raises(ValueError, match="ranges"):
        rasterize(None, pos[0], tri, (8, 8), ranges=torch.tensor([[0, 2]], dtype=torch.int32))
    with pytest.raises(ValueError, match="resolution"):
        rasterize(None, pos, tri, (8,))
    with pytest.raises(ValueError, match="contiguous"):
        rasterize(None, torch.randn(1, 4, 5).transpose(1, 2), tri, (8, 8))


@requires_cuda
def test_cpu_cuda_agreement():
    pos, tri = random_scene(2, 60, 40, seed=7)
    a, adb = rasterize(None, pos, tri, (40, 48))
    b, bdb = rasterize(None, pos.cuda(), tri.cuda(), (40, 48))
    assert torch.equal(a[..., 3], b[..., 3].cpu())
    assert torch.allclose(a, b.cpu(), atol=1e-5) and torch.allclose(adb, bdb.cpu(), atol=1e-4, rtol=1e-4)
    p1 = pos.clone().requires_grad_(True)
    p2 = pos.cuda().requires_grad_(True)
    w = torch.randn(a.shape)
    (rasterize(None, p1, tri, (40, 48))[0] * w).sum().backward()
    (rasterize(None, p2, tri.cuda(), (40, 48))[0] * w.cuda()).sum().backward()
    assert torch.allclose(p1.grad, p2.grad.cpu(), atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("queued", [False, True])
def test_cull_drops_exactly_one_orientation(device, queued, monkeypatch):
    # cull=+1 / -1 skips the triangles whose orientation det[(x, y, w)] is positive / negative, on the
    # fixed-point path, on the queue path (``queued``: every triangle sent there) and for triangles with a
    # vertex behind the camera (homogeneous orientation); cull=0 draws both; an invalid value is refused
    if queued:
        _queue_everything(monkeypatch, device, 0)
    pos, tri = random_scene(2, 60, 30, seed=4)
    X = torch.tensor([[-0.5, -0.3, 1.5], [0.5, -0.3, 1.5], [0.0, 0.5, -1.0]])  # one vertex behind the camera
    pos = torch.cat([pos, to_clip(X)[None].expand(2, 3, 4)], 1).contiguous()
    V = pos.shape[1]
    tri = torch.cat([tri, torch.tensor([[V - 3, V - 2, V - 1]], dtype=torch.int32)])
    tri = torch.cat([tri, tri[:, [0, 2, 1]]])  # every triangle in both windings
    p = pos.double()
    q = p[:, tri.long()]  # [B,T,3,4]
    det = torch.linalg.det(q[..., [0, 1, 3]])  # [B,T]
    pos_d, tri_d = pos.to(device), tri.to(device)
    full, _ = rasterize(None, pos_d, tri_d, (48, 56))
    for cull in (1, -1):
        rast, _ = rasterize(None, pos_d, tri_d, (48, 56), cull=cull)
        ids = rast[..., 3].long().cpu() - 1
        for b in range(2):
            seen = ids[b][ids[b] >= 0]
            assert seen.numel() > 50
            assert (torch.sign(det[b, seen]) != cull).all()  # nothing of the culled orientation drawn
            # the kept orientation: as drawn alone (the culled twins occupy the same pixels)
            keep = (torch.sign(det[b]) == -cull).nonzero().squeeze(1).to(torch.int32)
            alone, _ = rasterize(None, pos_d[b:b + 1], tri_d[keep.long().to(device)], (48, 56))
            got = rast[b, ..., 3].cpu()
            exp = alone[0, ..., 3].cpu()
            exp = torch.where(exp > 0, keep[(exp - 1).clamp_min(0).long()].float() + 1, exp)
            assert torch.equal(got, exp)
    assert (det > 0).any() and (det < 0).any()
    assert torch.sign(det[:, -1]).abs().min() == 1  # the behind-camera twins have an orientation too
    assert (full[..., 3] > 0).sum() > 0
    with pytest.raises(ValueError, match="cull"):
        rasterize(None, pos_d, tri_d, (48, 56), cull=2)


def test_cull_closed_sphere_seen_from_outside_is_unchanged():
    # a closed, smooth (noise-free) icosphere seen from outside: culling its back faces changes no pixel
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=4)
    v = torch.tensor(m.vertices, dtype=torch.float32) + torch.tensor([0.1, -0.1, 3.0])
    f = torch.tensor(m.faces, dtype=torch.int32)
    pos = to_clip(v)[None].contiguous()
    full, db = rasterize(None, pos, f, (96, 128))
    q = pos[0].double()[f.long()]
    back = int(torch.sign(torch.linalg.det(q[..., [0, 1, 3]]))[int(full[0, 48, 64, 3]) - 1].item()) * -1
    culled, db_c = rasterize(None, pos, f, (96, 128), cull=back)
    assert (full[..., 3] > 0).sum() > 3000
    assert torch.equal(culled, full) and torch.equal(db_c, db)
