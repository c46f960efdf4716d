"""Tests of adele.ops.marching_tets (Warp) against geometry and the torch reference (CPU; CUDA
cases run when a GPU is present). Conventions: docs/conventions.md."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch
from scipy.spatial import Delaunay

from adele.ops._wp import to_wp, wp
import importlib

mtmod = importlib.import_module("adele.ops.marching_tets")  # the module (the package exports the function)
from adele.ops.marching_tets import (
    MTMesh,
    TetTopology,
    check_tet_orientation,
    marching_tets,
    mesh_edge_adjacency,
    orient_tets,
    tets_of_faces,
)
from adele.ops.reference.marching_tets import NUM_TRIS, TET_EDGES, marching_tets_ref, tet_orientation_det

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


# ---------------------------------------------------------------------------------------------
# grids and SDFs
# ---------------------------------------------------------------------------------------------


def regular_grid(n: int, lo=-1.0, hi=1.0):
    """(n+1)^3 lattice points, each cube split into 6 tets along its main diagonal (Kuhn)."""
    ax = np.linspace(lo, hi, n + 1)
    pts = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3)
    idx = np.arange((n + 1) ** 3).reshape(n + 1, n + 1, n + 1)
    tets = []
    base = idx[:-1, :-1, :-1].reshape(-1)
    step = np.array([(n + 1) ** 2, n + 1, 1])
    for perm in itertools.permutations(range(3)):
        c0 = base
        c1 = c0 + step[perm[0]]
        c2 = c1 + step[perm[1]]
        c3 = c2 + step[perm[2]]
        tets.append(np.stack([c0, c1, c2, c3], 1))
    v = torch.from_numpy(pts)
    t = torch.from_numpy(np.concatenate(tets).astype(np.int32))
    return v, orient_tets(v, t)


def delaunay_grid(n_pts: int, seed=0, radius=0.6):
    """Points uniform in a ball + the 8 cube corners (the benchmark's grid), positively oriented."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n_pts, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    p = d * radius * rng.uniform(size=(n_pts, 1)) ** (1 / 3)
    p = np.concatenate([p, np.array(list(itertools.product([-1.0, 1.0], repeat=3)))])
    v = torch.from_numpy(p)
    t = torch.from_numpy(Delaunay(p).simplices.astype(np.int32))
    return v, orient_tets(v, t)


def sphere_sdf(v, r=0.45, c=(0.013, -0.021, 0.017)):
    return (v - v.new_tensor(c)).norm(dim=-1) - r


def torus_sdf(v, R=0.5, r=0.22):
    q = torch.stack([torch.sqrt(v[:, 0] ** 2 + v[:, 1] ** 2) - R, v[:, 2]], -1)
    return q.norm(dim=-1) - r


# ---------------------------------------------------------------------------------------------
# mesh checks
# ---------------------------------------------------------------------------------------------


def assert_closed_manifold(faces: torch.Tensor, num_verts: int):
    f = faces.long()
    assert f.numel() > 0
    assert (f[:, 0] != f[:, 1]).all() and (f[:, 1] != f[:, 2]).all() and (f[:, 0] != f[:, 2]).all()
    directed = torch.cat([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    dkey = directed[:, 0] * num_verts + directed[:, 1]
    assert torch.unique(dkey).numel() == dkey.numel(), "a directed edge occurs twice (inconsistent winding)"
    rkey = directed[:, 1] * num_verts + directed[:, 0]
    assert torch.isin(rkey, dkey).all(), "a directed edge lacks its reverse (hole)"
    ukey = torch.minimum(directed[:, 0], directed[:, 1]) * num_verts + torch.maximum(directed[:, 0], directed[:, 1])
    _, counts = torch.unique(ukey, return_counts=True)
    assert (counts == 2).all()
    assert torch.unique(f).numel() == num_verts, "unreferenced mesh vertices"


def canon(faces: torch.Tensor):
    """Set of faces rotated so the smallest id comes first (keeps winding)."""
    f = faces.long()
    r = torch.argmin(f, 1, keepdim=True)
    idx = (r + torch.arange(3)[None]) % 3
    return set(map(tuple, torch.gather(f, 1, idx).tolist()))


def euler(faces: torch.Tensor, num_verts: int) -> int:
    f = faces.long()
    e = torch.cat([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]).sort(1).values
    n_e = torch.unique(e[:, 0] * num_verts + e[:, 1]).numel()
    return num_verts - n_e + f.shape[0]


def signed_volume(verts, faces):
    v = verts.double()[faces.long()]
    return (v[:, 0] * torch.linalg.cross(v[:, 1], v[:, 2])).sum().item() / 6.0


def face_normals(verts, faces):
    v = verts.double()[faces.long()]
    return torch.linalg.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])


def linear_sdf_grad_in_tets(vertices, tets, sdf, tet_ids):
    """Gradient of the piecewise-linear interpolant of sdf inside the given tets (float64)."""
    t = tets.long()[tet_ids.long()]
    v = vertices.double()[t]
    s = sdf.double()[t]
    a = torch.stack([v[:, 1] - v[:, 0], v[:, 2] - v[:, 0], v[:, 3] - v[:, 0]], 1)  # rows
    rhs = torch.stack([s[:, 1] - s[:, 0], s[:, 2] - s[:, 0], s[:, 3] - s[:, 0]], 1)
    return torch.linalg.solve(a, rhs)


def assert_outward(mesh: MTMesh, vertices, tets, sdf):
    n = face_normals(mesh.verts.detach(), mesh.faces)
    g = linear_sdf_grad_in_tets(vertices, tets, sdf, mesh.face_tet)
    area2 = n.norm(dim=1)
    ok = area2 > 1e-12 * area2.max()
    assert ok.float().mean() > 0.99
    cos = (n * g).sum(1)[ok] / (area2[ok] * g[ok].norm(dim=1))
    assert (cos > 0).all(), f"{int((cos <= 0).sum())} faces wound inward"


def topology(t, n, chunk_major=None):
    """TetTopology whose workspace uses the given layout (None: the device's default; True: the
    GPU layout -- chunk-major copies + per-element emit -- also on CPU)."""
    topo = TetTopology.build(t, n)
    if chunk_major is not None:
        topo._ws = mtmod._Workspace(topo, chunk_major=chunk_major)
    return topo


@pytest.fixture(scope="module")
def reg40():
    v, t = regular_grid(40)
    return v, t, TetTopology.build(t, v.shape[0])


@pytest.fixture(scope="module")
def del6k():
    v, t = delaunay_grid(6000)
    return v, t, TetTopology.build(t, v.shape[0])


# ---------------------------------------------------------------------------------------------
# topology / geometry
# ---------------------------------------------------------------------------------------------


def test_topology_build():
    v, t = regular_grid(2)
    topo = TetTopology.build(t, v.shape[0])
    e = topo.edges.long()
    assert (e[:, 0] < e[:, 1]).all()
    key = e[:, 0] * v.shape[0] + e[:, 1]
    assert (key[1:] > key[:-1]).all()  # sorted, unique
    # every tet's local edge slot maps to the right grid edge
    for slot, (i, j) in enumerate(TET_EDGES):
        ge = e[topo.tet_edges[:, slot].long()]
        a, b = t[:, i].long(), t[:, j].long()
        assert torch.equal(ge[:, 0], torch.minimum(a, b)) and torch.equal(ge[:, 1], torch.maximum(a, b))
    # Euler characteristic of a cube's tet decomposition: V - E + F - T = 1
    tri = torch.cat([t[:, [0, 1, 2]], t[:, [0, 1, 3]], t[:, [0, 2, 3]], t[:, [1, 2, 3]]]).long().sort(1).values
    n_f = torch.unique(tri, dim=0).shape[0]
    assert v.shape[0] - topo.num_edges + n_f - topo.num_tets == 1
    with pytest.raises(ValueError):
        TetTopology.build(t, num_vertices=5)


@pytest.mark.parametrize("grid", ["reg40", "del6k"])
def test_sphere_closed_outward_volume(grid, request):
    v, t, topo = request.getfixturevalue(grid)
    r = 0.45
    sdf = sphere_sdf(v, r)
    m = marching_tets(v.float(), topo, sdf.float(), validate=True)
    assert_closed_manifold(m.faces, m.num_verts)
    assert euler(m.faces, m.num_verts) == 2
    assert_outward(m, v, t, sdf)
    vol = signed_volume(m.verts, m.faces)
    exact = 4.0 / 3.0 * math.pi * r**3
    tol = 0.02 if grid == "reg40" else 0.05  # the 6k-point Delaunay grid is coarse (h ~ 0.06)
    assert abs(vol - exact) / exact < tol, (vol, exact)


def test_torus_closed_euler0(reg40):
    v, t, topo = reg40
    sdf = torus_sdf(v)
    m = marching_tets(v.float(), topo, sdf.float(), validate=True)
    assert_closed_manifold(m.faces, m.num_verts)
    assert euler(m.faces, m.num_verts) == 0
    assert_outward(m, v, t, sdf)
    vol = signed_volume(m.verts, m.faces)
    exact = 2 * math.pi**2 * 0.5 * 0.22**2
    assert abs(vol - exact) / exact < 0.03


def test_torus_delaunay(del6k):
    v, t, topo = del6k
    sdf = torus_sdf(v, R=0.35, r=0.15)
    m = marching_tets(v.float(), topo, sdf.float())
    assert_closed_manifold(m.faces, m.num_verts)
    assert euler(m.faces, m.num_verts) == 0
    assert_outward(m, v, t, sdf)


def test_fine_volume_2pct():
    v, t = delaunay_grid(30000, seed=3)
    r = 0.4
    sdf = sphere_sdf(v, r, c=(0, 0, 0))
    m = marching_tets(v.float(), t, sdf.float())
    exact = 4.0 / 3.0 * math.pi * r**3
    assert abs(signed_volume(m.verts, m.faces) - exact) / exact < 0.02


def test_all_16_cases_single_tet():
    g = torch.Generator().manual_seed(0)
    for trial in range(3):
        corners = torch.rand(4, 3, generator=g, dtype=torch.float64)
        tet = torch.tensor([[0, 1, 2, 3]], dtype=torch.int32)
        if tet_orientation_det(corners, tet)[0] < 0:
            tet = tet[:, [0, 1, 3, 2]]
        topo = TetTopology.build(tet, 4)
        for code in range(16):
            inside = torch.tensor([(code >> k) & 1 for k in range(4)], dtype=torch.bool)
            mag = 0.1 + torch.rand(4, generator=g, dtype=torch.float64)
            s = torch.where(inside, -mag, mag)
            sdf = s  # indexed by global vertex id (= corner id)
            m = marching_tets(corners, topo, sdf, validate=True)
            n_in = int(inside.sum())
            assert m.num_faces == NUM_TRIS[code] == (0 if n_in in (0, 4) else 1 if n_in in (1, 3) else 2)
            assert m.num_verts == (0 if n_in in (0, 4) else 3 if n_in in (1, 3) else 4)
            if m.num_faces == 0:
                continue
            ve = m.vert_edge.long()
            assert ((sdf[ve[:, 0]] < 0) != (sdf[ve[:, 1]] < 0)).all()
            assert torch.unique(m.faces).numel() == m.num_verts
            # positions: on the edge, on the zero set of the linear interpolant
            grad = linear_sdf_grad_in_tets(corners, tet, sdf, torch.zeros(1, dtype=torch.long))[0]
            lin = sdf[0] + (m.verts - corners[0]) @ grad
            assert lin.abs().max() < 1e-12
            n = face_normals(m.verts, m.faces)
            assert ((n @ grad) > 0).all(), f"case {code} wound inward"
            assert (m.face_tet == 0).all()


def test_sign_flip_flips_winding(del6k):
    v, t, topo = del6k
    sdf = sphere_sdf(v).float()
    a = marching_tets(v.float(), topo, sdf)
    b = marching_tets(v.float(), topo, -sdf)
    assert torch.equal(a.vert_edge, b.vert_edge)
    assert torch.allclose(a.verts, b.verts, atol=1e-6)
    assert torch.equal(a.face_tet, b.face_tet)
    # same triangles (same quad diagonals), opposite winding
    assert canon(a.faces) == canon(b.faces[:, [0, 2, 1]])
    assert canon(a.faces) != canon(b.faces)
    assert signed_volume(b.verts, b.faces) == pytest.approx(-signed_volume(a.verts, a.faces))


def test_negative_orientation_is_caught():
    v, t = regular_grid(4)
    check_tet_orientation(v, t)  # correct set passes
    bad = t.clone()
    bad[::7] = bad[::7][:, [1, 0, 2, 3]]
    with pytest.raises(ValueError, match="negatively oriented"):
        check_tet_orientation(v, bad)
    with pytest.raises(ValueError, match="negatively oriented"):
        marching_tets(v, bad, sphere_sdf(v, 0.6), validate=True)
    # and why it matters: faces from negative tets wind inward
    m = marching_tets(v, bad, sphere_sdf(v, 0.6), validate=False)
    wrong = torch.isin(m.face_tet.long(), torch.arange(0, t.shape[0], 7))
    n = face_normals(m.verts, m.faces)
    g = linear_sdf_grad_in_tets(v, bad, sphere_sdf(v, 0.6), m.face_tet)
    assert wrong.any() and ((n * g).sum(1)[wrong] < 0).all()
    assert torch.equal(orient_tets(v, bad)[::7], t[::7][:, [1, 0, 3, 2]])


def test_linear_sdf_vertices_exactly_on_plane():
    v, t = delaunay_grid(800, seed=5)
    nrm = torch.tensor([0.3, -0.5, 0.81], dtype=torch.float64)
    sdf = v @ nrm - 0.05
    m = marching_tets(v, t, sdf)
    assert m.num_faces > 0
    assert (m.verts @ nrm - 0.05).abs().max() < 1e-14
    mf = marching_tets(v.float(), t, sdf.float())
    assert (mf.verts.double() @ nrm - 0.05).abs().max() < 2e-6


# ---------------------------------------------------------------------------------------------
# exact zeros, small values
# ---------------------------------------------------------------------------------------------


def test_exact_zeros_no_holes_no_nan(reg40):
    v, t, topo = reg40
    # quantised sphere SDF: many grid vertices get exactly 0 (and -0.0)
    sdf = torch.round((v.norm(dim=1) - 0.5) * 10) / 10
    sdf[sdf == 0] = torch.where(torch.arange(int((sdf == 0).sum())) % 2 == 0, 0.0, -0.0).double()
    assert (sdf == 0).sum() > 100
    vf, sf = v.float().requires_grad_(), sdf.float().requires_grad_()
    m = marching_tets(vf, topo, sf)
    assert torch.isfinite(m.verts).all()
    assert_closed_manifold(m.faces, m.num_verts)
    assert euler(m.faces, m.num_verts) == 2
    gv, gs = torch.autograd.grad(m.verts.square().sum(), (vf, sf))
    assert torch.isfinite(gv).all() and torch.isfinite(gs).all()
    # zero counts as outside: no mesh vertex lies strictly inside an edge with a zero endpoint
    # on the inside side; vertices at zero endpoints coincide with the grid vertex
    ve = m.vert_edge.long()
    za = sf[ve[:, 0]] == 0
    assert torch.allclose(m.verts[za], vf[ve[za, 0]])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_gradient_finite_near_zero(dtype):
    corners = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=dtype)
    tet = torch.tensor([[0, 1, 2, 3]], dtype=torch.int32)
    for vals in ([-1e-30, 1e-30, 0.5, 0.5], [-1e-30, 0.0, 1e-3, 1.0], [-0.3, 1e-38, 2.0, 0.0], [0.0, -0.0, -1e-20, 1.0]):
        vf = corners.clone().requires_grad_()
        s = torch.tensor(vals, dtype=dtype, requires_grad=True)
        m = marching_tets(vf, tet, s)
        assert m.num_faces >= 1
        gv, gs = torch.autograd.grad(m.verts.sum(), (vf, s))
        assert torch.isfinite(m.verts).all() and torch.isfinite(gv).all() and torch.isfinite(gs).all()
        assert gs.abs().max() <= 10.0 / mtmod.DENOM_EPS


def test_gradient_one_side_to_zero_matches_limit():
    # s_a -> 0 with s_b fixed: dt/ds_a -> -1/s_b (finite), as the analytic limit
    corners = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=torch.float64)
    tet = torch.tensor([[0, 1, 2, 3]], dtype=torch.int32)
    s = torch.tensor([-1e-300, 0.5, 0.7, 0.9], dtype=torch.float64, requires_grad=True)
    m = marching_tets(corners, tet, s)
    k = (m.vert_edge.long() == torch.tensor([0, 1])).all(1).nonzero().item()
    (gs,) = torch.autograd.grad(m.verts[k, 0], s)  # x of vertex on edge 0-1 = t
    assert gs[0].item() == pytest.approx(-1 / 0.5)
    assert gs[1].item() == pytest.approx(0.0, abs=1e-250)


# ---------------------------------------------------------------------------------------------
# reference agreement, gradients
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("chunk_major", [False, True])
def test_matches_reference(del6k, device, dtype, chunk_major):
    v, t, _ = del6k
    v = v.to(device, dtype)
    t = t.to(device)
    topo = topology(t, v.shape[0], chunk_major)
    vv = v.clone().requires_grad_()
    s = (sphere_sdf(v) + 0.02 * torch.sin(9 * v[:, 0])).detach().requires_grad_()
    m = marching_tets(vv, topo, s)
    rv, rf, rft, rve = marching_tets_ref(vv, t, s)
    assert torch.equal(m.faces.long(), rf) and torch.equal(m.face_tet.long(), rft)
    assert torch.equal(m.vert_edge.long(), rve)
    tol = 1e-6 if dtype == torch.float32 else 1e-14
    assert torch.allclose(m.verts, rv, atol=tol, rtol=0)
    g = torch.randn(m.verts.shape, dtype=dtype, device=device, generator=torch.Generator(device).manual_seed(1))
    a = torch.autograd.grad(m.verts, (vv, s), g)
    b = torch.autograd.grad(rv, (vv, s), g)
    for x, y in zip(a, b):
        assert torch.allclose(x, y, atol=1e-4 if dtype == torch.float32 else 1e-10, rtol=1e-4)


def test_gradcheck_float64():
    v, t = delaunay_grid(40, seed=2)
    s = sphere_sdf(v, 0.3)
    s = torch.where(s.abs() < 1e-2, s + 3e-2, s)  # keep topology under the FD perturbation
    topo = TetTopology.build(t, v.shape[0])
    v = v.clone().requires_grad_()
    s = s.clone().requires_grad_()
    assert marching_tets(v, topo, s).num_faces > 10
    assert torch.autograd.gradcheck(lambda a, b: marching_tets(a, topo, b).verts, (v, s), eps=1e-6)


def test_backward_only_sdf_or_only_vertices(del6k):
    v, t, topo = del6k
    v = v.clone()
    s = sphere_sdf(v).requires_grad_()
    (gs,) = torch.autograd.grad(marching_tets(v, topo, s).verts.sum(), s)
    vv = v.clone().requires_grad_()
    (gv,) = torch.autograd.grad(marching_tets(vv, topo, s.detach()).verts.sum(), vv)
    v2, s2 = v.clone().requires_grad_(), s.detach().clone().requires_grad_()
    ga, gb = torch.autograd.grad(marching_tets(v2, topo, s2).verts.sum(), (v2, s2))
    assert torch.equal(gs, gb) and torch.equal(gv, ga)
    # each mesh vertex distributes weight (1 - t, t) per coordinate: total = 3 K
    assert gv.sum().item() == pytest.approx(3 * marching_tets(v, topo, s.detach()).num_verts)


def test_explicit_adjoint_matches_warp_tape(del6k):
    """The hand-written backward kernel against Warp's own adjoint of the forward's vertex formula
    (``_interp_verts`` uses the same ``wp.func`` as the fused emit kernel: checked bitwise)."""
    v, t, topo = del6k
    v = v.clone()
    s = sphere_sdf(v)
    vv, ss = v.clone().requires_grad_(), s.clone().requires_grad_()
    m = marching_tets(vv, topo, ss)
    g = torch.randn(m.verts.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    gv, gs = torch.autograd.grad(m.verts, (vv, ss), g)

    w_v = to_wp(v, dtype=wp.vec3d, requires_grad=True)
    w_s = to_wp(s, requires_grad=True)
    out = wp.zeros(m.num_verts, dtype=wp.vec3d, device="cpu", requires_grad=True)
    tape = wp.Tape()
    with tape:
        wp.launch(
            mtmod._interp_verts,
            dim=m.num_verts,
            inputs=[to_wp(m.vert_edge, dtype=wp.vec2i), w_v, w_s, out],
            device="cpu",
        )
    assert torch.equal(wp.to_torch(out), m.verts.detach())
    tape.backward(grads={out: wp.from_torch(g.contiguous(), dtype=wp.vec3d)})
    assert torch.allclose(wp.to_torch(w_v.grad), gv, atol=1e-12)
    assert torch.allclose(wp.to_torch(w_s.grad), gs, atol=1e-10, rtol=1e-10)


def test_strided_output_grads(del6k):
    """The backward reads grad_output with its strides: expanded (stride 0), transposed, contiguous."""
    v, t, topo = del6k
    vv = v.float().requires_grad_()
    s = sphere_sdf(v).float().requires_grad_()
    m = marching_tets(vv, topo, s)
    k = m.num_verts
    g = torch.randn(3, k, generator=torch.Generator().manual_seed(4)).t()  # strides (1, K)
    assert not g.is_contiguous()
    for grad in (g, torch.ones(1, 1).expand(k, 3)):
        a = torch.autograd.grad(m.verts, (vv, s), grad, retain_graph=True)
        b = torch.autograd.grad(m.verts, (vv, s), grad.contiguous(), retain_graph=True)
        assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])


def _disconnected_tets(m: int, seed: int):
    """m tets with private vertices (E = 6 M, the widest chunk layout), random signs."""
    g = torch.Generator().manual_seed(seed)
    v = torch.rand(4 * m, 3, generator=g, dtype=torch.float64)
    t = torch.arange(4 * m, dtype=torch.int32).reshape(m, 4)
    t = orient_tets(v, t)
    s = torch.rand(4 * m, generator=g, dtype=torch.float64) - 0.5
    return v, t, s


@pytest.mark.parametrize("m", [1, 7, 8, 9, 17, 40])
@pytest.mark.parametrize("chunk_major", [False, True])
def test_chunk_layout_matches_reference(m, chunk_major):
    """Chunk boundaries (M not a multiple of 8, partial last chunk, up to 48 edges per chunk)."""
    v, t, s = _disconnected_tets(m, seed=m)
    topo = topology(t, v.shape[0], chunk_major)
    ws = topo._workspace()
    assert ws.n_chunks == -(-m // mtmod.CHUNK_TETS) and ws.ce * ws.n_chunks >= topo.num_edges
    vv, ss = v.clone().requires_grad_(), s.clone().requires_grad_()
    mesh = marching_tets(vv, topo, ss, validate=True)
    rv, rf, rft, rve = marching_tets_ref(vv, t, ss)
    assert mesh.num_faces > 0
    assert torch.equal(mesh.faces.long(), rf) and torch.equal(mesh.face_tet.long(), rft)
    assert torch.equal(mesh.vert_edge.long(), rve)
    assert torch.allclose(mesh.verts, rv, atol=1e-14, rtol=0)
    a = torch.autograd.grad(mesh.verts.sum(), (vv, ss))
    b = torch.autograd.grad(rv.sum(), (vv, ss))
    for x, y in zip(a, b):
        assert torch.allclose(x, y, atol=1e-10, rtol=1e-10)


@pytest.mark.parametrize("grid", ["reg40", "del6k"])
def test_layouts_agree_bitwise(grid, request):
    """CPU layout (plain arrays, per-chunk emit) == GPU layout (chunk-major copies, per-element emit)."""
    v, t, _ = request.getfixturevalue(grid)
    s = (torus_sdf(v) if grid == "reg40" else sphere_sdf(v)).float()
    out = []
    for cm in (False, True):
        topo = topology(t, v.shape[0], cm)
        assert topo._workspace().chunk_major is cm
        vv, ss = v.float().requires_grad_(), s.clone().requires_grad_()
        m = marching_tets(vv, topo, ss)
        out.append((m, torch.autograd.grad(m.verts.square().sum(), (vv, ss))))
    (a, ga), (b, gb) = out
    for x, y in [(a.verts, b.verts), (a.faces, b.faces), (a.face_tet, b.face_tet), (a.vert_edge, b.vert_edge)]:
        assert torch.equal(x, y)
    assert torch.equal(ga[0], gb[0]) and torch.equal(ga[1], gb[1])


def test_step_launches_and_host_reads(del6k, monkeypatch):
    """Warm forward: 3 Warp launches and 1 host read (the output sizes); backward: 1 launch, no host
    read. (Counts what the GPU path does too; a regression here costs per-call latency on CUDA.)"""
    v, t, topo = del6k
    vv = v.float().requires_grad_()
    s = sphere_sdf(v).float().requires_grad_()
    marching_tets(vv, topo, s).verts.sum().backward()  # warm: records the launches
    counts = {"launch": 0, "host": 0}
    launch_cls = wp.Launch  # the recorded launches of adele.ops._launch.Kernel
    orig = launch_cls.launch

    def counting(self, *a, **k):
        counts["launch"] += 1
        return orig(self, *a, **k)

    def forbidden(*a, **k):
        raise AssertionError("wp.launch on the hot path")

    monkeypatch.setattr(launch_cls, "launch", counting)
    monkeypatch.setattr(wp, "launch", forbidden)

    for name in ("item", "tolist", "cpu", "numpy", "__int__", "__bool__", "__index__", "__float__"):
        def reader(self, *a, _f=getattr(torch.Tensor, name), **k):
            counts["host"] += 1
            return _f(self, *a, **k)

        monkeypatch.setattr(torch.Tensor, name, reader)
    m = marching_tets(vv, topo, s)
    assert counts == {"launch": 3, "host": 1}
    m.verts.sum().backward()
    assert counts == {"launch": 4, "host": 1}


def test_topology_freed_without_gc():
    """A used topology (workspace, recorded launches) is freed by refcounting alone: grid rebuilds
    must not keep old scratch buffers alive until a cyclic GC pass."""
    import gc
    import weakref

    v, t = regular_grid(3)
    topo = TetTopology.build(t, v.shape[0])
    vv = v.clone().requires_grad_()
    marching_tets(vv, topo, sphere_sdf(v, 0.5)).verts.sum().backward()
    ref, wsref = weakref.ref(topo), weakref.ref(topo._workspace())
    gc.disable()
    try:
        del topo
        assert ref() is None and wsref() is None
    finally:
        gc.enable()


def test_topology_copy_and_pickle():
    import copy
    import pickle

    v, t = regular_grid(3)
    s = sphere_sdf(v, 0.5)
    topo = TetTopology.build(t, v.shape[0])
    a = marching_tets(v, topo, s)
    for other in (copy.deepcopy(topo), pickle.loads(pickle.dumps(topo))):
        assert other._ws is None
        b = marching_tets(v, other, s)
        assert torch.equal(a.faces, b.faces) and torch.equal(a.verts, b.verts)


def test_deterministic_and_topology_cache(del6k):
    v, t, topo = del6k
    s = sphere_sdf(v).float()
    vf = v.float()
    a = marching_tets(vf, topo, s)
    b = marching_tets(vf, t, s)
    c = marching_tets(vf, t, s)
    for x, y in [(a, b), (b, c)]:
        assert torch.equal(x.verts, y.verts) and torch.equal(x.faces, y.faces)
    assert b.topology is c.topology  # built once for the same tets tensor


def test_empty_and_validation_errors():
    v, t = regular_grid(2)
    m = marching_tets(v, t, torch.ones(v.shape[0], dtype=torch.float64))
    assert m.num_verts == 0 and m.num_faces == 0 and m.faces.dtype == torch.int32
    vv = v.clone().requires_grad_()
    m = marching_tets(vv, t, -torch.ones(v.shape[0], dtype=torch.float64))
    assert m.num_faces == 0
    with pytest.raises(TypeError):
        marching_tets(v, t, torch.ones(v.shape[0], dtype=torch.float32))  # dtype mismatch
    with pytest.raises(ValueError):
        marching_tets(v, t, torch.ones(v.shape[0] + 1, dtype=torch.float64))
    with pytest.raises(ValueError):
        marching_tets(v[:-1], TetTopology.build(t, v.shape[0]), torch.ones(v.shape[0] - 1, dtype=torch.float64))
    with pytest.raises(TypeError):
        marching_tets(v.long(), t, torch.ones(v.shape[0]))
    # [N,1] sdf accepted
    s = sphere_sdf(v, 0.5)
    assert torch.equal(marching_tets(v, t, s[:, None]).faces, marching_tets(v, t, s).faces)


# ---------------------------------------------------------------------------------------------
# adjacency, face -> tet
# ---------------------------------------------------------------------------------------------


def test_mesh_edge_adjacency_small():
    # tetrahedron surface (closed) and a single triangle (boundary)
    faces = torch.tensor([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]], dtype=torch.int32)
    adj = mesh_edge_adjacency(faces, 4)
    assert adj.edges.tolist() == [[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]]
    for (a, b), (o0, o1) in zip(adj.edges.tolist(), adj.opp.tolist()):
        assert {o0, o1} == {0, 1, 2, 3} - {a, b}
    assert adj.opp[0].tolist() == [2, 3]  # edge (0,1): face 0 (opp 2) before face 1 (opp 3)
    one = mesh_edge_adjacency(torch.tensor([[0, 1, 2]]), 3)
    assert one.opp.tolist() == [[2, -1], [1, -1], [0, -1]]
    with pytest.raises(ValueError):
        mesh_edge_adjacency(torch.tensor([[0, 1, 2], [0, 1, 3], [1, 0, 4]]), 5)
    e = mesh_edge_adjacency(torch.zeros(0, 3, dtype=torch.int32), 0)
    assert e.edges.shape == (0, 2)


def test_mesh_edge_adjacency_on_mt_mesh(del6k):
    v, t, topo = del6k
    m = marching_tets(v.float(), topo, sphere_sdf(v).float())
    adj = m.edge_adjacency()
    assert adj.edges.dtype == torch.int32 and adj.opp.dtype == torch.int32
    assert (adj.opp >= 0).all()  # closed
    assert adj.edges.shape[0] == 3 * m.num_faces // 2
    # opposite vertices really complete each edge to one of the mesh's faces
    f = m.faces.long().sort(1).values
    fkey = set(map(tuple, f.tolist()))
    for k in range(2):
        tri = torch.cat([adj.edges.long(), adj.opp[:, k : k + 1].long()], 1).sort(1).values
        assert all(tuple(x) in fkey for x in tri.tolist())
    assert mesh_edge_adjacency(m.faces, m.num_verts).opp.equal(adj.opp)


def test_tets_of_faces(del6k):
    v, t, topo = del6k
    m = marching_tets(v.float(), topo, sphere_sdf(v).float())
    ids = torch.tensor([[-1, 0], [3, 3]])
    got = tets_of_faces(m, ids)
    assert got.tolist() == sorted({int(m.face_tet[0]), int(m.face_tet[3])})
    mask = tets_of_faces(m.face_tet, ids, num_tets=topo.num_tets)
    assert mask.sum() == got.numel() and mask[got].all()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cpu_cuda_agree(del6k):
    v, t, topo = del6k
    s = sphere_sdf(v).float()
    a = marching_tets(v.float(), topo, s)
    vc = v.float().cuda().requires_grad_()
    sc = s.cuda().requires_grad_()
    b = marching_tets(vc, t.cuda(), sc)
    assert torch.equal(a.faces, b.faces.cpu()) and torch.equal(a.vert_edge, b.vert_edge.cpu())
    assert torch.allclose(a.verts, b.verts.detach().cpu(), atol=1e-6)
    vv, ss = v.float().requires_grad_(), s.clone().requires_grad_()
    ga = torch.autograd.grad(marching_tets(vv, topo, ss).verts.sum(), (vv, ss))
    gb = torch.autograd.grad(b.verts.sum(), (vc, sc))
    for x, y in zip(ga, gb):
        assert torch.allclose(x, y.cpu(), atol=1e-4, rtol=1e-4)


def test_open_surface_boundary_edges():
    """A plane cuts the grid: the mesh is a disk (Euler 1) whose boundary edges get opp = -1."""
    v, t = regular_grid(6)
    sdf = v @ torch.tensor([0.2, 0.3, 0.93], dtype=torch.float64) - 0.1
    m = marching_tets(v, t, sdf, validate=True)
    assert euler(m.faces, m.num_verts) == 1
    adj = mesh_edge_adjacency(m.faces, m.num_verts)
    boundary = adj.opp[:, 1] < 0
    assert boundary.any() and (adj.opp[:, 0] >= 0).all()
    # boundary mesh edges lie on the cube's surface
    p = m.verts[adj.edges[boundary].long()]  # [B,2,3]
    on_face = ((p.abs() - 1).abs() < 1e-12).any(-1).all(-1)
    assert on_face.all()
