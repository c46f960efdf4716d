"""Tests for adele.ops.antialias (conventions: docs/conventions.md): topology, forward / gradients vs the
float64 reference, and the geometric properties of nvdiffrast's analytic antialiasing."""

from __future__ import annotations

import collections
import math

import pytest
import torch
from tests.conftest import DEVICES, requires_cuda

from adele.ops.antialias import TopologyHash, antialias, antialias_construct_topology_hash
from adele.ops.interpolate import interpolate
from adele.ops.reference.antialias import antialias_ref, topology_ref
from adele.ops.rasterize import rasterize

NEAR, FAR = 0.1, 10.0


def to_clip(X, f=1.7):
    a = (FAR + NEAR) / (FAR - NEAR)
    b = -2 * FAR * NEAR / (FAR - NEAR)
    z = X[..., 2]
    return torch.stack([X[..., 0] * f, X[..., 1] * f, a * z + b, z], -1)


def icosphere(subdiv=2, noise=0.0, seed=0):
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=subdiv)
    v = torch.tensor(m.vertices, dtype=torch.float32)
    if noise:
        g = torch.Generator().manual_seed(seed)
        v = v * (1 + noise * torch.randn(v.shape[0], 1, generator=g))
    return v, torch.tensor(m.faces, dtype=torch.int32)


def sphere_views(v, B, dist=3.2):
    out = []
    for b in range(B):
        ang = 0.9 * b
        Rm = torch.tensor([[math.cos(ang), 0, math.sin(ang)], [0, 1, 0], [-math.sin(ang), 0, math.cos(ang)]])
        out.append(to_clip(v @ Rm.T + torch.tensor([0.1 * b, -0.05, dist])))
    return torch.stack(out).contiguous()


def flat_colors(rast, fg, bg):
    m = rast[..., 3:4] > 0
    fg = torch.as_tensor(fg, dtype=torch.float32, device=rast.device)
    bg = torch.as_tensor(bg, dtype=torch.float32, device=rast.device)
    return torch.where(m, fg, bg).contiguous()


# --------------------------------------------------------------------------------------------------------------
# topology


def _special_mesh():
    # open grid (boundary edges) + a fin making one edge non-manifold + a degenerate and a duplicated triangle
    tri = [[0, 1, 4], [0, 4, 3], [1, 2, 5], [1, 5, 4], [3, 4, 7], [3, 7, 6], [4, 5, 8], [4, 8, 7]]
    tri += [[4, 1, 9], [2, 2, 5], [6, 7, 3]]
    return torch.tensor(tri, dtype=torch.int32)


@pytest.mark.parametrize("device", DEVICES)
def test_topology_vs_reference(device):
    _, f = icosphere(2)
    topo = antialias_construct_topology_hash(f.to(device))
    assert isinstance(topo, TopologyHash) and topo.opp.dtype == torch.int32 and topo.num_triangles == f.shape[0]
    ref = topology_ref(f)
    assert (ref >= 0).all()  # closed manifold
    assert torch.equal(topo.opp.cpu().long(), ref)
    t = _special_mesh()
    ref = topology_ref(t)
    assert (ref < 0).any() and (ref >= 0).any()
    assert torch.equal(antialias_construct_topology_hash(t.to(device)).opp.cpu().long(), ref)


def _edge_adjacency(tri):
    """(edges [E,2] with a < b, edge_opp [E,2]): the representation a marching-tets extractor provides."""
    d = collections.defaultdict(list)
    for a, b, c in tri.tolist():
        if len({a, b, c}) < 3:
            continue
        for i, j, o in ((b, c, a), (c, a, b), (a, b, c)):
            d[(min(i, j), max(i, j))].append(o)
    keys = sorted(d)
    edges = torch.tensor(keys, dtype=torch.int32)
    opp = torch.tensor([(d[k] + [-1, -1])[:2] for k in keys], dtype=torch.int32)
    return edges, opp


@pytest.mark.parametrize("device", DEVICES)
def test_topology_from_edges(device):
    for f in (icosphere(1)[1], _special_mesh()):
        edges, eopp = _edge_adjacency(f)
        topo = TopologyHash.from_edges(f.to(device), edges.to(device), eopp.to(device))
        ref = topology_ref(f)
        mask = torch.tensor([[len({a, b, c}) == 3 for _ in range(3)] for a, b, c in f.tolist()])
        got = topo.opp.cpu().long()
        # an edge list cannot tell a duplicated triangle's two faces apart (both opposite vertices coincide):
        # such edges count as silhouettes; everything else matches the reference
        dup = ref == f.long()
        manifold = (ref >= 0) & ~dup
        assert torch.equal(got[manifold], ref[manifold])
        assert (got[~mask] == -1).all() and (got[dup] == -1).all()
    try:
        from adele.ops.marching_tets import mesh_edge_adjacency
    except ImportError:
        return
    f = icosphere(2)[1]
    adj = mesh_edge_adjacency(f.to(device), int(f.max()) + 1)
    assert torch.equal(TopologyHash.from_edges(f.to(device), adj.edges, adj.opp).opp.cpu().long(), topology_ref(f))


# --------------------------------------------------------------------------------------------------------------
# against the float64 reference


def _scenes():
    v, f = icosphere(2, noise=0.06, seed=1)
    pos = sphere_views(v, 2)
    yield pos, f, (40, 44)
    # two interpenetrating spheres of different sizes (mesh-over-mesh silhouettes, intersections)
    v2, f2 = icosphere(1, noise=0.03, seed=2)
    V = torch.cat([v * 0.9 + torch.tensor([-0.3, 0.0, 0.0]), v2 * 0.5 + torch.tensor([0.5, 0.2, -0.6])])
    F = torch.cat([f, f2 + v.shape[0]])
    yield sphere_views(V, 1, dist=3.0), F, (36, 36)


@pytest.mark.parametrize("device", DEVICES)
def test_forward_and_gradients_vs_reference(device):
    for pos, tri, res in _scenes():
        B, V = pos.shape[:2]
        rast, _ = rasterize(None, pos.to(device), tri.to(device), res)
        g = torch.Generator().manual_seed(4)
        vcol = torch.rand(V, 3, generator=g)
        col, _ = interpolate(vcol.to(device), rast, tri.to(device))
        col = torch.where(rast[..., 3:4] > 0, col, torch.tensor([0.2, 0.5, 0.9], device=device)).contiguous()
        topo = antialias_construct_topology_hash(tri.to(device))
        c = col.detach().clone().requires_grad_(True)
        p = pos.detach().clone().to(device).requires_grad_(True)
        out = antialias(c, rast, p, tri.to(device), topo, pos_gradient_boost=1.5)
        Wt = torch.randn(out.shape, generator=g)
        (out * Wt.to(device)).sum().backward()
        c64 = col.detach().cpu().double().requires_grad_(True)
        p64 = pos.detach().double().requires_grad_(True)
        out64 = antialias_ref(c64, rast.cpu(), p64, tri, topo.opp.cpu(), pos_gradient_boost=1.5)
        (out64 * Wt.double()).sum().backward()
        assert ((out - col).abs().sum(-1) > 1e-4).sum() > 20  # antialiasing actually happened
        assert torch.allclose(out.detach().cpu().double(), out64, atol=2e-5)
        assert torch.allclose(c.grad.cpu().double(), c64.grad, atol=2e-5)
        rel = (p.grad.cpu().double() - p64.grad).norm() / p64.grad.norm()
        assert rel < 1e-3, rel
        assert (p.grad[..., 2] == 0).all()


@pytest.mark.parametrize("device", DEVICES)
def test_pos_gradient_boost(device):
    v, f = icosphere(1)
    pos = sphere_views(v, 1).to(device)
    f = f.to(device)
    rast, _ = rasterize(None, pos, f, (24, 24))
    col = flat_colors(rast, [1.0], [0.0])
    grads = []
    for boost in (1.0, 3.0):
        p = pos.detach().clone().requires_grad_(True)
        c = col.detach().clone().requires_grad_(True)
        antialias(c, rast, p, f, pos_gradient_boost=boost).sum().backward()
        grads.append((p.grad, c.grad))
    assert grads[0][0].abs().sum() > 0
    assert torch.allclose(grads[1][0], 3.0 * grads[0][0], rtol=1e-5, atol=1e-7)
    assert torch.equal(grads[1][1], grads[0][1])


# --------------------------------------------------------------------------------------------------------------
# geometric properties


def _single_triangle():
    X = torch.tensor([[-0.55, -0.4, 2.0], [0.6, -0.5, 2.6], [0.05, 0.62, 2.3]])
    X[:, :2] *= X[:, 2:3] / 1.7
    return to_clip(X)[None].contiguous(), torch.tensor([[0, 1, 2]], dtype=torch.int32)


def _pixel_area(pos, H, W):
    """Exact area in pixels of the projected (on-screen) triangle, float64."""
    p = pos[0].double()
    x = (p[:, 0] / p[:, 3] + 1) * W / 2
    y = (p[:, 1] / p[:, 3] + 1) * H / 2
    return 0.5 * ((x[1] - x[0]) * (y[2] - y[0]) - (x[2] - x[0]) * (y[1] - y[0])).abs()


@pytest.mark.parametrize("device", DEVICES)
def test_area_derivative_of_single_triangle(device):
    """d(sum of image)/d(vertex clip x, y, w) = (c_fg - c_bg) d(covered area)/d(...) within 10%."""
    H = W = 48
    pos, tri = _single_triangle()
    c_fg, c_bg = 0.9, 0.25
    rast, _ = rasterize(None, pos.to(device), tri.to(device), (H, W))
    col = flat_colors(rast, [c_fg], [c_bg])
    p = pos.detach().clone().to(device).requires_grad_(True)
    antialias(col, rast, p, tri.to(device)).sum().backward()
    g = p.grad.cpu().double()[0]
    eps = 1e-4
    for i in range(3):
        for c in (0, 1, 3):
            d = torch.zeros_like(pos, dtype=torch.float64)
            d[0, i, c] = eps
            fd = (_pixel_area(pos.double() + d, H, W) - _pixel_area(pos.double() - d, H, W)) / (2 * eps)
            exp = (c_fg - c_bg) * fd
            assert abs(g[i, c] - exp) <= 0.1 * abs(exp), (i, c, g[i, c].item(), exp.item())


@pytest.mark.parametrize("device", DEVICES)
def test_sign_at_every_silhouette_pixel(device):
    """Growing the triangle (scaling about its centroid) moves every silhouette pixel towards c_fg."""
    H = W = 32
    pos, tri = _single_triangle()
    pos, tri = pos.to(device), tri.to(device)
    c_fg, c_bg = 0.2, 0.7  # foreground darker: growing must decrease the silhouette pixels
    rast, _ = rasterize(None, pos, tri, (H, W))
    col = flat_colors(rast, [c_fg], [c_bg])
    cen = pos[0, :, :2].mean(0)
    dpos = torch.zeros_like(pos)
    dpos[0, :, :2] = pos[0, :, :2] - cen  # d pos / d scale (clip x, y; w fixed)
    p = pos.detach().clone().requires_grad_(True)
    out = antialias(col, rast, p, tri)
    blended = (out - col).abs()[0, ..., 0] > 0
    cov = rast[0, ..., 3] > 0
    near = cov.clone()
    near[1:] |= cov[:-1]
    near[:-1] |= cov[1:]
    near[:, 1:] |= cov[:, :-1]
    near[:, :-1] |= cov[:, 1:]
    near &= ~(cov & torch.roll(cov, 1, 0) & torch.roll(cov, -1, 0) & torch.roll(cov, 1, 1) & torch.roll(cov, -1, 1))
    assert blended.sum() > 20 and (blended & ~near).sum() == 0
    n_checked = 0
    for y, x in near.nonzero().tolist():
        go = torch.zeros_like(out)
        go[0, y, x, 0] = 1.0
        (gp,) = torch.autograd.grad(out, p, go, retain_graph=True)
        deriv = (gp * dpos).sum().item()
        if blended[y, x]:
            assert deriv != 0.0, (y, x)
        assert deriv == 0.0 or math.copysign(1, deriv) == math.copysign(1, c_fg - c_bg), (y, x, deriv)
        n_checked += deriv != 0.0
    assert n_checked >= blended.sum().item()


@pytest.mark.parametrize("device", DEVICES)
def test_interior_edges_of_closed_mesh_give_no_contribution(device):
    v, f = icosphere(2)
    pos = sphere_views(v, 1).to(device)
    f = f.to(device)
    H = W = 40
    rast, _ = rasterize(None, pos, f, (H, W))
    g = torch.Generator().manual_seed(0)
    palette = torch.rand(f.shape[0] + 1, 3, generator=g).to(device)
    palette[0] = torch.tensor([0.1, 0.2, 0.3])
    col = palette[rast[..., 3].long()].contiguous()  # flat per-face colours: every interior edge is a colour edge
    p = pos.detach().clone().requires_grad_(True)
    out = antialias(col, rast, p, f)
    out.sum().backward()
    cov = rast[0, ..., 3] > 0
    inner = cov.clone()
    for _ in range(2):
        e = inner.clone()
        e[1:] &= inner[:-1]
        e[:-1] &= inner[1:]
        e[:, 1:] &= inner[:, :-1]
        e[:, :-1] &= inner[:, 1:]
        inner = e
    assert inner.sum() > 200
    assert torch.equal(out[0][inner], col[0][inner])
    assert not torch.equal(out, col)  # the outline is antialiased
    # position gradients only on silhouette edges (front-facing next to back-facing in screen space)
    P = pos[0].cpu().double()
    s = P[:, :2] / P[:, 3:4]
    ft = f.cpu().long()
    area = (s[ft[:, 1], 0] - s[ft[:, 0], 0]) * (s[ft[:, 2], 1] - s[ft[:, 0], 1]) - (
        s[ft[:, 2], 0] - s[ft[:, 0], 0]
    ) * (s[ft[:, 1], 1] - s[ft[:, 0], 1])
    edges = collections.defaultdict(list)
    for t, (a, b, c) in enumerate(ft.tolist()):
        for i, j in ((a, b), (b, c), (c, a)):
            edges[(min(i, j), max(i, j))].append(t)
    sil_verts = set()
    for (i, j), ts in edges.items():
        if len(ts) == 2 and (area[ts[0]] > 0) != (area[ts[1]] > 0):
            sil_verts |= {i, j}
    nz = set((p.grad[0].abs().sum(-1) > 0).nonzero().flatten().tolist())
    assert nz and nz <= sil_verts


@pytest.mark.parametrize("device", DEVICES)
def test_mesh_over_mesh_gradients_only_to_occluder(device):
    # background quad covering the whole screen (its edges are off-screen) and a small occluding quad
    Xb = torch.tensor([[-3.0, -3.0, 3.0], [3.0, -3.0, 3.0], [3.0, 3.0, 3.0], [-3.0, 3.0, 3.0]])
    Xf = torch.tensor([[-0.35, -0.3, 1.5], [0.4, -0.25, 1.6], [0.3, 0.35, 1.5], [-0.3, 0.3, 1.4]])
    pos = to_clip(torch.cat([Xb, Xf]))[None].contiguous().to(device)
    tri = torch.tensor([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]], dtype=torch.int32, device=device)
    rast, _ = rasterize(None, pos, tri, (32, 32))
    ids = rast[..., 3:4]
    c_front = torch.tensor([0.9, 0.1, 0.4], device=device)
    col = torch.where(ids > 2, c_front, torch.tensor([0.2, 0.6, 0.3], device=device))
    col = (col + 0.05 * (ids == 2) + 0.1 * (ids == 4)).contiguous()  # the quads' diagonals are colour edges too
    p = pos.detach().clone().requires_grad_(True)
    out = antialias(col, rast, p, tri)
    (out * torch.randn(out.shape, device=device)).sum().backward()
    gb = p.grad[0, :4].abs().sum()
    gf = p.grad[0, 4:].abs().sum(-1)
    assert gb.item() == 0.0
    assert (gf > 0).all()


@pytest.mark.parametrize("device", DEVICES)
def test_output_within_blended_colours_on_straight_edges(device):
    # a big triangle whose corners are all off-screen: only straight edges are visible
    X = torch.tensor([[-4.0, -3.0, 2.0], [3.5, -2.5, 2.2], [0.3, 4.0, 2.1]])
    X[:, :2] *= 0.25
    pos = to_clip(X)[None].contiguous().to(device)
    tri = torch.tensor([[0, 1, 2]], dtype=torch.int32, device=device)
    rast, _ = rasterize(None, pos, tri, (40, 40))
    assert (rast[..., 3] == 0).any() and (rast[..., 3] > 0).any()
    fg = torch.tensor([0.9, 0.2, 0.5], device=device)
    bg = torch.tensor([0.1, 0.8, 0.5], device=device)
    col = torch.where(rast[..., 3:4] > 0, fg, bg).contiguous()
    out = antialias(col, rast, pos, tri)
    lo, hi = torch.minimum(fg, bg), torch.maximum(fg, bg)
    assert (out >= lo - 1e-6).all() and (out <= hi + 1e-6).all()
    strict = ((out[..., 0] > lo[0] + 1e-3) & (out[..., 0] < hi[0] - 1e-3)).sum()
    assert strict > 20


@pytest.mark.parametrize("device", DEVICES)
def test_determinism(device):
    v, f = icosphere(2, noise=0.05)
    pos = sphere_views(v, 2).to(device)
    f = f.to(device)
    rast, _ = rasterize(None, pos, f, (32, 32))
    col, _ = interpolate(torch.rand(v.shape[0], 3, device=device), rast, f)
    res = []
    for _ in range(2):
        c = col.detach().clone().requires_grad_(True)
        o = antialias(c, rast, pos, f)
        o.backward(torch.ones_like(o))
        res.append((o, c.grad, antialias_construct_topology_hash(f).opp))
    for a, b in zip(*res):
        assert torch.equal(a, b)


@pytest.mark.parametrize("device", DEVICES)
def test_no_nan_for_degenerate_huge_and_behind_camera(device):
    pos = torch.tensor(
        [
            [-0.5, -0.5, 0.5, 1.0], [0.5, -0.5, 0.5, 1.0], [0.0, 0.5, 0.5, 1.0],  # normal
            [0.1, 0.1, 0.4, 1.0], [0.1, 0.1, 0.4, 1.0], [0.3, 0.2, 0.4, 1.0],  # zero area
            [-1e7, -1e7, 0.3, 1.0], [1e7, -1e7, 0.3, 1.0], [0.0, 1e7, 0.3, 1.0],  # huge
            [-0.8, 0.2, 0.0, 1.0], [0.8, 0.4, 0.0, 1.0], [0.0, 0.9, 0.0, -0.5],  # one vertex behind the camera
            [-1.0, -1.0, -2.0, -1.0], [1.0, -1.0, -2.0, -1.0], [0.0, 1.0, -2.0, -1.0],  # behind
        ]
    )  # fmt: skip
    tri = torch.tensor([[0, 1, 2], [3, 4, 5], [6, 7, 8], [9, 10, 11], [12, 13, 14], [0, 1, 4]], dtype=torch.int32)
    pos = pos[None].to(device).contiguous()
    tri = tri.to(device)
    rast, _ = rasterize(None, pos, tri, (24, 24))
    col = (torch.rand(1, 24, 24, 2, device=device) * (rast[..., 3:4] > 0)).contiguous()
    p = pos.detach().clone().requires_grad_(True)
    c = col.detach().clone().requires_grad_(True)
    out = antialias(c, rast, p, tri)
    out.sum().backward()
    assert torch.isfinite(out).all() and torch.isfinite(p.grad).all() and torch.isfinite(c.grad).all()


@pytest.mark.parametrize("device", DEVICES)
def test_empty_mesh(device):
    col = torch.rand(2, 6, 7, 3, device=device, requires_grad=True)
    rast = torch.zeros(2, 6, 7, 4, device=device)
    pos = torch.randn(2, 4, 4, device=device, requires_grad=True)
    tri = torch.zeros(0, 3, dtype=torch.int32, device=device)
    out = antialias(col, rast, pos, tri)
    assert torch.equal(out, col)
    w = torch.randn_like(out)
    (out * w).sum().backward()
    assert torch.equal(col.grad, w) and (pos.grad == 0).all()


def test_range_mode_matches_instanced():
    v, f = icosphere(1, noise=0.05)
    pos = sphere_views(v, 2)
    # range mode: both views' vertices in one [2V,4] array, triangles offset per view
    V, T = v.shape[0], f.shape[0]
    pos_r = pos.reshape(-1, 4).contiguous()
    tri_r = torch.cat([f, f + V])
    ranges = torch.tensor([[0, T], [T, T]], dtype=torch.int32)
    rast_i, _ = rasterize(None, pos, f, (24, 28))
    rast_r, _ = rasterize(None, pos_r, tri_r, (24, 28), ranges=ranges)
    col = flat_colors(rast_i, [1.0, 0.3], [0.0, 0.6])
    pi = pos.clone().requires_grad_(True)
    pr = pos_r.clone().requires_grad_(True)
    oi = antialias(col, rast_i, pi, f)
    orr = antialias(col, rast_r, pr, tri_r)
    assert torch.equal(oi, orr)
    w = torch.randn(oi.shape)
    (oi * w).sum().backward()
    (orr * w).sum().backward()
    assert torch.allclose(pi.grad.reshape(-1, 4), pr.grad, atol=1e-6)


def test_topology_argument_forms():
    v, f = icosphere(1)
    pos = sphere_views(v, 1)
    rast, _ = rasterize(None, pos, f, (20, 20))
    col = flat_colors(rast, [1.0, 0.0], [0.0, 1.0])
    topo = antialias_construct_topology_hash(f)
    edges, eopp = _edge_adjacency(f)
    Adj = collections.namedtuple("Adj", "edges opp")
    ref = antialias(col, rast, pos, f)
    for t in (topo, topo.opp, (edges, eopp), Adj(edges, eopp), TopologyHash.from_opposite(topo.opp)):
        assert torch.equal(antialias(col, rast, pos, f, topology_hash=t), ref)


def test_validation_errors():
    v, f = icosphere(1)
    pos = sphere_views(v, 1)
    rast, _ = rasterize(None, pos, f, (20, 20))
    col = flat_colors(rast, [1.0], [0.0])
    with pytest.raises(TypeError, match="color"):
        antialias(col.double(), rast, pos, f)
    with pytest.raises(ValueError, match="rast"):
        antialias(col, rast[:, :10].contiguous(), pos, f)
    with pytest.raises(ValueError, match="pos"):
        antialias(col, rast, torch.cat([pos, pos]), f)
    with pytest.raises(ValueError, match="topology_hash"):
        antialias(col, rast, pos, f, topology_hash=torch.zeros(3, 3, dtype=torch.int32))
    with pytest.raises(TypeError, match="topology_hash"):
        antialias(col, rast, pos, f, topology_hash="nope")


@requires_cuda
def test_cpu_cuda_agreement():
    v, f = icosphere(2, noise=0.05)
    pos = sphere_views(v, 2)
    rast, _ = rasterize(None, pos, f, (32, 36))
    col, _ = interpolate(torch.rand(v.shape[0], 3), rast, f)
    outs = []
    for dev in ("cpu", "cuda"):
        p = pos.detach().clone().to(dev).requires_grad_(True)
        c = col.detach().clone().to(dev).requires_grad_(True)
        o = antialias(c, rast.to(dev), p, f.to(dev))
        (o * torch.arange(o.numel(), device=dev).view_as(o).sin()).sum().backward()
        outs.append((o.cpu(), c.grad.cpu(), p.grad.cpu(), antialias_construct_topology_hash(f.to(dev)).opp.cpu()))
    a, b = outs
    assert torch.allclose(a[0], b[0], atol=1e-6) and torch.allclose(a[1], b[1], atol=1e-6)
    assert torch.allclose(a[2], b[2], atol=1e-4, rtol=1e-4) and torch.equal(a[3], b[3])
