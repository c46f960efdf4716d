"""Evaluation metrics against values known in closed form (PSNR, SSIM, Chamfer, F-score, DTU steps,
mesh-quality report, albedo bake)."""

import math

import numpy as np
import pytest
import torch

from adele.eval import metrics
from adele.eval.albedo import bake_albedo, hemisphere_directions
from adele.eval.dtu import dtu_evaluate_points, lattice_sample_mesh, radius_downsample
from adele.eval.mesh_quality import cull_unseen, mesh_report, visibility_filter


def test_psnr_known_values():
    a = np.zeros((8, 8, 3))
    assert metrics.psnr(a, a) == math.inf
    b = a + 0.1  # mse = 0.01 -> 20 dB
    assert metrics.psnr(a, b) == pytest.approx(20.0, abs=1e-9)
    assert metrics.psnr(a * 255, b * 255, max_val=255.0) == pytest.approx(20.0, abs=1e-9)
    mask = np.zeros((8, 8))
    mask[:4] = 1
    c = a.copy()
    c[4:] = 1.0  # errors only outside the mask
    assert metrics.psnr(a, c, mask=mask) == math.inf
    with pytest.raises(ValueError):
        metrics.psnr(a, a[:4])


def test_ssim_identical_and_constant_images():
    rng = np.random.default_rng(0)
    img = rng.random((32, 40, 3))
    assert metrics.ssim(img, img) == pytest.approx(1.0, abs=1e-12)
    # two constant images: variances vanish, SSIM = luminance term (2 m0 m1 + c1) / (m0^2 + m1^2 + c1)
    m0, m1 = 0.3, 0.7
    c1 = 0.01**2
    want = (2 * m0 * m1 + c1) / (m0**2 + m1**2 + c1)
    got = metrics.ssim(np.full((20, 20, 3), m0), np.full((20, 20, 3), m1))
    assert got == pytest.approx(want, rel=1e-9)
    # noise lowers SSIM monotonically
    s1 = metrics.ssim(img, np.clip(img + 0.05 * rng.standard_normal(img.shape), 0, 1))
    s2 = metrics.ssim(img, np.clip(img + 0.2 * rng.standard_normal(img.shape), 0, 1))
    assert 1.0 > s1 > s2
    # contrast-inverted image: structure term negative
    assert metrics.ssim(img, 1 - img) < 0


def _sphere_mesh(subdiv=4, radius=0.5):
    import trimesh

    s = trimesh.creation.icosphere(subdiv, radius=radius)
    return np.asarray(s.vertices), np.asarray(s.faces)


def test_chamfer_of_mesh_to_itself_and_to_a_shifted_copy():
    v, f = _sphere_mesh()
    gt = metrics.sample_mesh(v, f, 50_000, seed=1)
    self_c = metrics.mesh_chamfer(v, f, gt, n_samples=50_000, seed=2)  # independent samples
    # sample spacing sqrt(pi / 50k) ~ 8e-3 -> mean nearest-neighbour distance ~ 4e-3
    assert self_c["chamfer"] < 6e-3 and self_c["f_score"] > 0.9
    # concentric spheres of radius 0.5 and 0.52: every distance is 0.02 (up to tessellation)
    v2 = v * (0.52 / 0.5)
    c = metrics.mesh_chamfer(v2, f, gt, n_samples=50_000, seed=3, threshold=0.01)
    assert c["accuracy"] == pytest.approx(0.02, abs=1.5e-3)
    assert c["completeness"] == pytest.approx(0.02, abs=1.5e-3)
    assert c["f_score"] == 0.0
    assert metrics.mesh_chamfer(v, np.zeros((0, 3), int), gt)["chamfer"] == math.inf


def test_chamfer_point_sets_exact():
    pred = np.array([[0.0, 0, 0], [1, 0, 0]])
    gt = np.array([[0.0, 0, 0.005], [3, 0, 0]])
    c = metrics.chamfer(pred, gt, threshold=0.01)
    assert c["accuracy"] == pytest.approx((0.005 + math.sqrt(1 + 0.005**2)) / 2)
    assert c["completeness"] == pytest.approx((0.005 + 2.0) / 2)
    assert c["precision"] == 0.5 and c["recall"] == 0.5 and c["f_score"] == pytest.approx(0.5)


@pytest.mark.parametrize("offset", [0.0, 0.5])
def test_nn_distance_matches_brute_force(offset):
    """Exact nearest-neighbour distances from points near and far (offset) from a sampled surface, the
    case the tree settings are chosen for (see nn_distance)."""
    rng = np.random.default_rng(0)
    a = rng.normal(size=(3000, 3))
    surf = a / np.linalg.norm(a, axis=1, keepdims=True) * 0.3  # samples of a sphere
    q = rng.uniform(-0.3 - offset, 0.3 + offset, size=(700, 3))
    ref = np.sqrt(((q[:, None, :] - surf[None]) ** 2).sum(-1)).min(1)
    for workers in (1, -1):
        np.testing.assert_allclose(metrics.nn_distance(q, surf, workers=workers), ref, rtol=0, atol=1e-12)
    assert np.isinf(metrics.nn_distance(q, np.zeros((0, 3)))).all()


def test_sample_mesh_is_area_uniform():
    # two triangles, the second with 3x the area of the first
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [10, 0, 0], [13, 0, 0], [10, 1, 0]], float)
    f = np.array([[0, 1, 2], [3, 4, 5]])
    p = metrics.sample_mesh(v, f, 40_000, seed=0)
    share = (p[:, 0] > 5).mean()
    assert share == pytest.approx(0.75, abs=0.01)
    assert np.all(p[p[:, 0] < 5].sum(1) <= 1 + 1e-9)  # inside the unit triangle


def test_dtu_steps_on_synthetic_stand_in():
    # a 40 mm plane patch "scanned" perfectly, a ground plane z = -1 (stl above it), full obs mask
    g = np.linspace(0, 40, 81)
    X, Y = np.meshgrid(g, g)
    stl = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], 1)
    verts = np.array([[0, 0, 0], [40, 0, 0], [40, 40, 0], [0, 40, 0]], float)
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    pcd = lattice_sample_mesh(verts, faces, 0.5)
    assert len(pcd) > 0.9 * (40 * 40) / 0.5**2  # about one point per density^2 of area
    down = radius_downsample(pcd, 0.5)
    from scipy.spatial import cKDTree

    d, _ = cKDTree(down).query(down, k=2)
    assert d[:, 1].min() >= 0.5 - 1e-9  # no two kept points closer than the radius
    bb = np.array([[-5.0, -5, -5], [45, 45, 5]])
    res = 1.0
    obs = np.ones((51, 51, 11), bool)
    plane = np.array([0, 0, 1.0, 1.0])  # z + 1 > 0
    out = dtu_evaluate_points(pcd, obs, bb, res, plane, stl, density=0.5)
    assert out["accuracy"] < 0.45 and out["completeness"] < 0.45  # sampling spacing 0.5 mm
    # lift the mesh by 2 mm: both distances become 2 mm
    out2 = dtu_evaluate_points(pcd + [0, 0, 2.0], obs, bb, res, plane, stl, density=0.5)
    assert out2["accuracy"] == pytest.approx(2.0, abs=0.05)
    assert out2["completeness"] == pytest.approx(2.0, abs=0.05)
    # masking out half the volume removes those data points from accuracy only
    obs_half = obs.copy()
    obs_half[25:] = False
    out3 = dtu_evaluate_points(pcd, obs_half, bb, res, plane, stl, density=0.5)
    assert out3["num_data_in_obs"] < 0.6 * out["num_data_in_obs"]
    # outliers beyond 20 mm are ignored in the means
    far = np.concatenate([pcd, [[20.0, 20.0, 30.0]]])
    bb_big = np.array([[-5.0, -5, -5], [45, 45, 40]])
    obs_big = np.ones((51, 51, 46), bool)
    out4 = dtu_evaluate_points(far, obs_big, bb_big, res, plane, stl, density=0.5)
    assert out4["accuracy"] < 0.45


def _vertex_manifold_reference(f) -> bool:
    """Every undirected edge in at most two faces and, at every used vertex, its faces one connected set
    when two faces are joined by a shared edge through that vertex (slow, per vertex)."""
    edges = {}
    for t in f:
        for j in range(3):
            e = tuple(sorted((int(t[j]), int(t[(j + 1) % 3]))))
            edges[e] = edges.get(e, 0) + 1
    if max(edges.values()) > 2:
        return False
    for vtx in np.unique(f):
        inc = [i for i, t in enumerate(f) if vtx in t]
        seen, todo = {inc[0]}, [inc[0]]
        while todo:
            i = todo.pop()
            for k in inc:
                shared = set(map(int, f[i])) & set(map(int, f[k]))
                if k not in seen and vtx in shared and len(shared) >= 2:
                    seen.add(k)
                    todo.append(k)
        if len(seen) != len(inc):
            return False
    return True


def test_mesh_report_and_filters():
    v, f = _sphere_mesh(2)
    r = mesh_report(v, f)
    assert r["watertight"] and r["vertex_manifold"] and r["euler_characteristic"] == 2
    assert r["num_faces"] == len(f) and sum(r["angle_hist_deg"]["counts"]) == 3 * len(f)
    r2 = mesh_report(v, f[1:])
    assert not r2["watertight"] and r2["boundary_edges"] == 3
    flipped = f.copy()
    flipped[0] = flipped[0, ::-1]
    assert not mesh_report(v, flipped)["watertight"]
    # two tetrahedra glued at one vertex: edge-manifold, closed, but not vertex-manifold
    tv = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [-1, 0, 0], [0, -1, 0], [0, 0, -1]], float)
    tf = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3], [0, 4, 5], [0, 6, 4], [0, 5, 6], [4, 6, 5]])
    r3 = mesh_report(tv, tf)
    assert r3["watertight"] and not r3["vertex_manifold"]
    # the fan count against a per-vertex flood fill over the faces at the vertex that share an edge there
    rng = np.random.default_rng(3)
    for trial in range(40):
        nv = int(rng.integers(4, 12))
        ff = np.stack([rng.choice(nv, 3, replace=False) for _ in range(int(rng.integers(1, 14)))])
        if trial % 2:  # a closed mesh with extra faces glued on: edge-manifold or not, often one fan
            ff = np.concatenate([tf, ff % 7])
        assert mesh_report(tv if trial % 2 else rng.normal(size=(nv, 3)), ff)["vertex_manifold"] == \
            _vertex_manifold_reference(ff)
    # closed, oriented meshes (the fan-cycle path of mesh_report): tetrahedra and a sphere whose vertices
    # are merged at random, which pinches vertices together; a glued pair that shares an edge is not
    # edge-manifold and takes the general path, so both paths meet the reference
    tet = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    closed = 0
    for trial in range(30):
        k = int(rng.integers(2, 5))
        ff = np.concatenate([tet + 4 * i for i in range(k)])
        merge = rng.permutation(4 * k)[: int(rng.integers(1, 4))]  # these collapse onto one vertex...
        lab = np.arange(4 * k)
        lab[merge] = merge[0]
        ff = lab[ff]
        ff = ff[(ff[:, 0] != ff[:, 1]) & (ff[:, 1] != ff[:, 2]) & (ff[:, 0] != ff[:, 2])]
        r = mesh_report(rng.normal(size=(4 * k, 3)), ff)
        closed += r["watertight"]
        assert r["vertex_manifold"] == _vertex_manifold_reference(ff), (trial, ff.tolist())
    assert closed >= 10  # the cycle path ran
    rs = mesh_report(v, f)  # a sphere: one fan at every vertex on the cycle path
    assert rs["vertex_manifold"] and len(f) > 100
    # visibility filtering
    counts = np.zeros(len(f), int)
    counts[: len(f) // 2] = 3
    v_keep, f_keep = cull_unseen(v, f, counts)
    assert len(f_keep) == len(f) // 2
    v_vis, f_vis = visibility_filter(v, f, counts, min_views=2)
    assert len(f) // 2 <= len(f_vis) <= len(f)
    assert len(visibility_filter(v, f, np.ones(len(f), int))[1]) == 0


def test_albedo_bake_known_values():
    n = torch.nn.functional.normalize(torch.randn(50, 3, generator=torch.Generator().manual_seed(0)), dim=-1)
    x = torch.randn(50, 3)
    const = bake_albedo(x, n, lambda x, d, nn: torch.sigmoid(x))
    assert torch.allclose(const, torch.sigmoid(x), atol=1e-6)
    # colour = cos(view, n): cosine-weighted mean over the hemisphere of cos = E[cos^2]/E[cos] = 2/3
    cosv = bake_albedo(x, n, lambda x, d, nn: (-(d * nn).sum(-1, keepdim=True)).expand(-1, 3), n_dirs=256)
    assert torch.allclose(cosv, torch.full_like(cosv, 2 / 3), atol=2e-3)
    dirs = hemisphere_directions(32)
    assert torch.all(dirs[:, 2] > 0) and torch.allclose(dirs.norm(dim=-1), torch.ones(32))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_image_metrics_on_cuda_match_cpu():
    # a CUDA input moves the computation to the GPU (float64 there too): same PSNR / SSIM
    gen = torch.Generator().manual_seed(3)
    a = torch.rand(64, 80, 3, generator=gen)
    b = (a + 0.1 * torch.randn(64, 80, 3, generator=gen)).clamp(0, 1)
    assert metrics.psnr(a.cuda(), b) == pytest.approx(metrics.psnr(a, b), rel=1e-12)
    assert metrics.ssim(a.cuda(), b) == pytest.approx(metrics.ssim(a, b), rel=1e-9)
    m = torch.rand(64, 80, generator=gen) > 0.5
    assert metrics.psnr(a, b.cuda(), mask=m) == pytest.approx(metrics.psnr(a, b, mask=m), rel=1e-12)


def _pinched_tets(rng, k):
    tet = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    ff = np.concatenate([tet + 4 * i for i in range(k)])
    merge = rng.permutation(4 * k)[: int(rng.integers(1, 4))]
    lab = np.arange(4 * k)
    lab[merge] = merge[0]
    ff = lab[ff]
    return ff[(ff[:, 0] != ff[:, 1]) & (ff[:, 1] != ff[:, 2]) & (ff[:, 0] != ff[:, 2])]


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(
    not torch.cuda.is_available(), reason="needs CUDA"))])
def test_mesh_report_closed_path_matches_general(device):
    """mesh_report of torch tensors on ``device`` (the final evaluation's call: the corner-cycle path for
    closed meshes) gives the fields and values of the numpy component-search path (_general_report): a
    sphere, a sphere with shuffled vertices, closed meshes with pinched vertices, and open or flipped
    meshes (which take the general path)."""
    from adele.eval.mesh_quality import _closed_report, _general_report

    rng = np.random.default_rng(7)
    v, f = _sphere_mesh(3)
    perm = rng.permutation(len(v))
    inv = np.empty_like(perm)
    inv[perm] = np.arange(len(perm))
    flipped = f.copy()
    flipped[0] = flipped[0, ::-1]
    cases = [(v, f), (v[perm], inv[f]), (v, f[1:]), (v, flipped)]
    cases += [(rng.normal(size=(16, 3)), _pinched_tets(rng, 4)) for _ in range(12)]
    n_closed_pinched = n_closed = 0
    for vv, ff in cases:
        tv = torch.as_tensor(vv, dtype=torch.float32, device=device)
        tf = torch.as_tensor(ff, dtype=torch.int32, device=device)
        a = _general_report(np.asarray(vv, np.float32), ff)  # the same float32 vertices
        b = mesh_report(tv, tf)
        assert (_closed_report(tv, tf) is not None) == a["watertight"]
        assert set(a) == set(b)
        for key in a:
            if key in ("min_angle_deg", "max_angle_deg", "mean_abs_dev_from_60_deg"):
                assert b[key] == pytest.approx(a[key], rel=1e-9, abs=1e-9), key
            elif key == "angle_hist_deg":
                assert b[key]["edges"] == a[key]["edges"] and sum(b[key]["counts"]) == 3 * len(ff)
                assert np.abs(np.subtract(b[key]["counts"], a[key]["counts"])).sum() <= 2, key  # arccos rounding
            else:
                assert b[key] == a[key], key
        n_closed += a["watertight"]
        n_closed_pinched += a["watertight"] and not a["vertex_manifold"]
    assert n_closed >= 4 and n_closed_pinched >= 2  # the cycle path met vertices with two fans
