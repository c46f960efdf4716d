"""Large-scene pipeline (paper §4.5, App. B): base-SDF distillation, residual SDF, environment model
(spherical mapping, 2-D hash grid), UniSDF appearance (reflection, blending), per-image embeddings, TSDF
fusion, the synthetic unbounded scene and a tiny end-to-end training run with every option on."""

import math
import os

import numpy as np
import pytest
import torch

from adele.model.appearance import AppearanceEmbeddings, UniSDFAppearance, reflect
from adele.model.background import EnvironmentMap, HashGrid2D, sphere_uv, uv_to_direction
from adele.model.base_sdf import (
    grid_points,
    mesh_to_sdf_grid,
    point_triangle_distance,
    unsigned_distance,
    winding_number,
)


def _box_sdf(p, half):
    q = np.abs(p) - np.asarray(half)
    return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(1), 0)


def _icosphere(r=0.4, sub=2):
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=sub, radius=r)
    return np.asarray(m.vertices), np.asarray(m.faces)


# ------------------------------------------------------------------------------------------- base SDF


def test_point_triangle_distance_cases():
    a, b, c = np.array([0.0, 0, 0]), np.array([1.0, 0, 0]), np.array([0.0, 1, 0])
    p = np.array([[0.2, 0.2, 0.5], [-1.0, -1.0, 0.0], [0.5, -2.0, 0.0], [1.0, 1.0, 0.0], [2.0, 0.0, 1.0]])
    want = [0.5, math.sqrt(2), 2.0, math.sqrt(0.5), math.sqrt(2)]
    d = point_triangle_distance(p, a, b, c)
    assert np.allclose(d, want, atol=1e-12)
    # degenerate (collinear) triangle: distance to the segment
    d = point_triangle_distance(np.array([[0.5, 1.0, 0.0]]), a, b, np.array([2.0, 0, 0]))
    assert np.allclose(d, [1.0])


def test_unsigned_distance_is_exact_vs_brute_force():
    v, f = _icosphere(0.3, 2)
    rng = np.random.default_rng(0)
    v = v + rng.normal(scale=0.02, size=v.shape)  # irregular triangles
    p = rng.uniform(-1.0, 1.0, size=(400, 3))
    tri = v[f]
    brute = point_triangle_distance(p[:, None], tri[None, :, 0], tri[None, :, 1], tri[None, :, 2]).min(1)
    for sub in (None, 0.05):
        assert np.abs(unsigned_distance(p, v, f, subdivide_to=sub, k0=4) - brute).max() < 1e-12


@pytest.mark.parametrize("sign", ["winding", "parity"])
def test_sdf_distillation_box_is_exact(sign):
    import trimesh

    half = (0.31, 0.22, 0.17)
    m = trimesh.creation.box(extents=[2 * h for h in half])
    aabb = [[-0.5] * 3, [0.5] * 3]
    R = 17
    g = mesh_to_sdf_grid(m.vertices, m.faces, aabb, R, sign=sign)
    assert g.shape == (R, R, R) and g.dtype == torch.float32
    want = _box_sdf(grid_points(aabb, R), half).reshape(R, R, R)
    assert np.abs(g.numpy() - want).max() < 1e-6


def test_sdf_distillation_sphere_within_tessellation_error():
    r = 0.4
    v, f = _icosphere(r, 3)
    # the polyhedron lies between the inscribed radius (closest face plane) and r
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    r_in = np.abs((n / np.linalg.norm(n, axis=1, keepdims=True) * v[f[:, 0]]).sum(1)).min()
    tol = r - r_in
    aabb = [[-0.6, -0.55, -0.5], [0.6, 0.65, 0.7]]  # not centred: grid nodes off the symmetry planes
    g = mesh_to_sdf_grid(v, f, aabb, 21).numpy().reshape(-1)
    p = grid_points(aabb, 21)
    err = np.abs(g - (np.linalg.norm(p, axis=1) - r))
    assert tol < 5e-3 and err.max() <= tol + 1e-6
    assert np.all(np.sign(g[np.abs(np.linalg.norm(p, axis=1) - r) > tol]) ==
                  np.sign(np.linalg.norm(p, axis=1) - r)[np.abs(np.linalg.norm(p, axis=1) - r) > tol])


def test_sign_robust_to_holes_and_inward_winding():
    r = 0.4
    v, f = _icosphere(r, 3)
    c = v[f].mean(1)
    holed = f[~((c[:, 0] > 0.3) & (np.abs(c[:, 1]) < 0.12) & (np.abs(c[:, 2]) < 0.12))]  # a window at +x
    assert len(holed) < len(f)
    aabb = [[-0.6] * 3, [0.6] * 3]
    R = 15
    p = grid_points(aabb, R)
    rad = np.linalg.norm(p, axis=1)
    far_from_hole = np.linalg.norm(p - np.array([r, 0, 0]), axis=1) > 0.25
    ok = far_from_hole & (np.abs(rad - r) > 0.03)
    for faces, sign in ((holed, "winding"), (holed, "parity"), (f[:, ::-1], "winding")):
        g = mesh_to_sdf_grid(v, faces, aabb, R, sign=sign).numpy().reshape(-1)
        assert np.all((g[ok] < 0) == (rad[ok] < r)), (sign, int(((g[ok] < 0) != (rad[ok] < r)).sum()))
    w = winding_number(np.array([[0.0, 0, 0], [0.9, 0, 0]]), v, f)
    assert abs(float(w[0]) - 1) < 1e-4 and abs(float(w[1])) < 1e-4


@pytest.mark.slow
def test_residual_sdf_starts_at_the_base_grid_and_trains_the_residual():
    from adele.model.fields import ResidualSDF, sample_grid_trilinear

    v, f = _icosphere(0.35, 3)
    aabb = torch.tensor([[-0.6, -0.6, -0.6], [0.6, 0.6, 0.6]])
    g = mesh_to_sdf_grid(v, f, aabb, 24)
    net = ResidualSDF(g, aabb=aabb, lambda_res=0.1,
                      encoding=dict(n_levels=4, log2_hashmap_size=12, base_resolution=8, max_resolution=32))
    x = torch.rand(200, 3) * 1.0 - 0.5
    s, feat = net(x)
    assert torch.allclose(s, sample_grid_trilinear(g, aabb, x), atol=1e-6)  # residual output starts at 0
    # trilinear error of a 24^3 grid (cell 0.052) against the analytic SDF
    assert (s - (x.norm(dim=-1) - 0.35)).abs().max() < 0.02
    s.sum().backward()
    assert net.residual.encoding.table.grad is not None and net.base_grid.grad is None


# -------------------------------------------------------------------------------- environment model


def test_sphere_uv_mapping():
    d = torch.tensor([[0.0, 0, 1], [0, 0, -1], [1, 0, 0], [0, 1, 0], [-1, 0, 0.0001], [0, -1, 0]])
    uv = sphere_uv(d)
    assert torch.allclose(uv[0, 1], torch.tensor(0.0), atol=1e-3) and torch.allclose(uv[1, 1], torch.tensor(1.0), atol=1e-3)
    assert torch.allclose(uv[2], torch.tensor([0.5, 0.5]), atol=1e-6)
    assert torch.allclose(uv[3], torch.tensor([0.75, 0.5]), atol=1e-6)
    assert torch.allclose(uv[5], torch.tensor([0.25, 0.5]), atol=1e-6)
    assert min(float(uv[4, 0]), 1 - float(uv[4, 0])) < 1e-6  # the seam at -x
    g = torch.Generator().manual_seed(0)
    r = torch.randn(1000, 3, generator=g, dtype=torch.float64)
    r = r / r.norm(dim=-1, keepdim=True)
    for up in ((0.0, 0.0, 1.0), (0.0, 1.0, 0.0), (0.3, -0.2, 0.9)):
        uv = sphere_uv(r, up)
        assert bool(((uv >= 0) & (uv <= 1)).all())
        assert torch.allclose(uv_to_direction(uv, up), r, atol=1e-6)
        u = torch.tensor(up, dtype=torch.float64)
        assert torch.allclose(uv[:, 1], torch.acos((r @ (u / u.norm())).clamp(-1, 1)) / math.pi, atol=1e-6)


def test_hashgrid2d_levels_interpolation_and_gradient():
    g = HashGrid2D(n_levels=12, n_features_per_level=2, log2_hashmap_size=19, base_resolution=16, max_resolution=338)
    assert g.output_dim == 24 and bool(g._dense.all())  # paper settings: every level dense
    # tcnn: scale_l = 16 b^l - 1 in float32 (b from 16..338), res_l = ceil(scale_l) + 1
    assert int(g._res[0]) == 16 and abs(float(g._scale[-1]) - 337) < 1e-3
    assert int(g._res[-1]) == math.ceil(float(g._scale[-1])) + 1
    small = HashGrid2D(n_levels=3, n_features_per_level=2, log2_hashmap_size=8, base_resolution=4, max_resolution=64)
    assert bool(small._dense[0]) and not bool(small._dense[-1])
    # at a grid vertex the feature is that vertex's table row (level 0: pos = u * s + 0.5 integer)
    s0 = float(small._scale[0])
    ij = torch.tensor([[2, 3]])
    uv = ((ij.double() - 0.5) / s0)
    row = int(small._index(ij[:, :1].T, ij[:, 1:].T)[0, 0])
    assert torch.allclose(small(uv.float())[0, :2], small.table[row], atol=1e-5)
    # bilinear: linear along an axis between two vertices
    uv2 = ((torch.tensor([[2.25, 3.0]]) - 0.5) / s0).float()
    r1 = int(small._index(torch.tensor([[3]]), torch.tensor([[3]]))[0, 0])
    want = 0.75 * small.table[row] + 0.25 * small.table[r1]
    assert torch.allclose(small(uv2)[0, :2], want, atol=1e-5)
    small = small.double()
    x = torch.rand(20, 2, dtype=torch.float64)
    # gradcheck perturbs the table in place; the grid reads it from the module
    assert torch.autograd.gradcheck(lambda t: small(x), (small.table,))


@pytest.mark.slow
def test_environment_map_fits_a_two_colour_sky():
    torch.manual_seed(0)
    env = EnvironmentMap(n_levels=6, log2_hashmap_size=14, base_resolution=8, max_resolution=64, hidden_dim=32)
    d = torch.randn(4096, 3)
    d = d / d.norm(dim=-1, keepdim=True)
    target = torch.where(d[:, 2:] > 0, torch.tensor([0.2, 0.4, 0.9]), torch.tensor([0.5, 0.4, 0.3]))
    out = env(d)
    assert out.shape == (4096, 3) and bool(((out > 0) & (out < 1)).all())
    opt = torch.optim.Adam(env.parameters(), lr=0.02)
    first = None
    for _ in range(150):
        loss = (env(d) - target).abs().mean()
        first = first if first is not None else float(loss.detach())
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(loss.detach()) < 0.3 * first and float(loss.detach()) < 0.05


# ---------------------------------------------------------------------------------------- appearance


def test_reflection_direction():
    d = torch.tensor([[1.0, -1.0, 0.0]]) / math.sqrt(2)
    assert torch.allclose(reflect(d, torch.tensor([[0.0, 2.0, 0.0]])), torch.tensor([[1.0, 1.0, 0.0]]) / math.sqrt(2))
    g = torch.Generator().manual_seed(1)
    d = torch.randn(100, 3, generator=g, dtype=torch.float64)
    n = torch.randn(100, 3, generator=g, dtype=torch.float64)
    nu = n / n.norm(dim=-1, keepdim=True)
    w = reflect(d, n)
    assert torch.allclose(w.norm(dim=-1), d.norm(dim=-1))
    assert torch.allclose((w * nu).sum(-1), -(d * nu).sum(-1))
    assert torch.allclose(torch.linalg.cross(w - d, nu), torch.zeros_like(d), atol=1e-12)  # w - d parallel to n
    assert torch.allclose(reflect(w, n), d)


def test_embedding_shapes_mean_freeze_and_resize():
    e = AppearanceEmbeddings(5, 8)
    assert e(torch.tensor([0, 3])).shape == (2, 8) and e([4]).shape == (1, 8)
    assert torch.allclose(e.novel(3), e.weight.mean(0, keepdim=True).expand(3, 8))
    assert torch.equal(AppearanceEmbeddings(5, 8, mode="zero").novel(2), torch.zeros(2, 8))
    with pytest.raises(IndexError):
        e([5])
    e(torch.tensor([1])).sum().backward()
    assert e.weight.grad[1].abs().sum() > 0 and e.weight.grad[0].abs().sum() == 0
    e.freeze()
    assert not e.weight.requires_grad
    other = AppearanceEmbeddings(2, 8)
    other.load_state_dict(e.state_dict())
    assert other.num_images == 5 and torch.equal(other.weight, e.weight)


def test_unisdf_appearance_blend():
    torch.manual_seed(0)
    app = UniSDFAppearance(feature_dim=7, embedding_dim=4)
    P = 50
    p, feat, d, n, emb = torch.rand(P, 3), torch.randn(P, 7), torch.randn(P, 3), torch.randn(P, 3), torch.randn(P, 4)
    rgb, c_cam, c_ref, w = app(p, feat, d, n, emb, return_parts=True)
    assert rgb.shape == (P, 3) and w.shape == (P, 1)
    assert torch.allclose(rgb, w * c_ref + (1 - w) * c_cam)
    assert bool(((w > 0) & (w < 1)).all()) and bool(((rgb > 0) & (rgb < 1)).all())
    # w does not depend on the view direction
    _, _, _, w2 = app(p, feat, torch.randn(P, 3), n, emb, return_parts=True)
    assert torch.allclose(w, w2)
    # f_ref's direction input is omega_r: with f_ref = f_cam, c_ref(d) = c_cam(omega_r(d))
    app.f_ref.load_state_dict(app.f_cam.state_dict())
    _, _, c_ref, _ = app(p, feat, d, n, emb, return_parts=True)
    _, c_cam_r, _, _ = app(p, feat, reflect(d, n), n, emb, return_parts=True)
    assert torch.allclose(c_ref, c_cam_r, atol=1e-6) and not torch.allclose(c_ref, c_cam)
    assert not torch.allclose(app(p, feat, d, n, emb + 1.0), rgb)  # the embedding changes the colour
    with pytest.raises(ValueError, match="embedding"):
        app(p, feat, d, n, None)


# --------------------------------------------------------------------------------------------- TSDF


def _sphere_depths(n_views=10, r=0.4, W=48, H=40):
    from adele.cameras import Cameras, look_at, pixel_centers

    c2w = []
    for i in range(n_views):
        a, e = 2 * math.pi * i / n_views, 0.5 * ((i % 3) - 1)
        c2w.append(look_at((1.5 * math.cos(a) * math.cos(e), 1.5 * math.sin(a) * math.cos(e), 1.5 * math.sin(e)),
                           (0, 0, 0), up=(0, 0, 1)))
    c2w = torch.stack(c2w)
    K = torch.tensor([[45.0, 0, W / 2], [0, 45.0, H / 2], [0, 0, 1]]).expand(n_views, 3, 3).contiguous()
    cams = Cameras(c2w, K, W, H)
    uv = pixel_centers(H, W).reshape(-1, 2)
    D = []
    for i in range(n_views):
        dc = torch.cat([uv, torch.ones(uv.shape[0], 1)], -1) @ torch.linalg.inv(K[i]).T
        dw = dc @ c2w[i, :3, :3].T
        dn = dw / dw.norm(dim=-1, keepdim=True)
        o = c2w[i, :3, 3]
        b = (o * dn).sum(-1)
        disc = b * b - ((o * o).sum() - r * r)
        t = -b - disc.clamp_min(0).sqrt()
        z = t * dc[:, 2] / dc.norm(dim=-1)
        D.append(torch.where(disc > 0, z, torch.zeros_like(z)).reshape(H, W))
    return torch.stack(D), cams


def test_tsdf_fusion_of_sphere_depths_and_confidence_filter():
    from adele.data.tsdf import tsdf_fusion

    D, cams = _sphere_depths()
    vol = tsdf_fusion(D, cams, voxel_size=0.03)
    v, f = vol.mesh()
    err = np.abs(np.linalg.norm(v, axis=1) - 0.4)
    assert len(f) > 500 and err.mean() < 0.01 and err.max() < 0.03
    # half of the pixels get strong noise and low confidence: keeping the confident half removes it
    g = torch.Generator().manual_seed(0)
    conf = torch.rand(D.shape, generator=g)
    noisy = torch.where(conf < 0.5, D * (1 + 0.2 * torch.randn(D.shape, generator=g)), D)
    v1, _ = tsdf_fusion(noisy, cams, voxel_size=0.03, confidence=conf, keep_fraction=0.5).mesh()
    v2, _ = tsdf_fusion(noisy, cams, voxel_size=0.03, confidence=conf, keep_fraction=1.0).mesh()
    e1 = np.abs(np.linalg.norm(v1, axis=1) - 0.4).mean()
    e2 = np.abs(np.linalg.norm(v2, axis=1) - 0.4).mean()
    assert e1 < 0.012 and e1 < 0.5 * e2


def test_grid_to_mesh_closed_sphere():
    import trimesh

    from adele.data.tsdf import grid_to_mesh

    aabb = np.array([[-0.5] * 3, [0.5] * 3])
    R = 25
    p = grid_points(aabb, R)
    v, f = grid_to_mesh((np.linalg.norm(p, axis=1) - 0.3).reshape(R, R, R), aabb)
    m = trimesh.Trimesh(v, f, process=True)
    # closed, and wound outward (trimesh's signed volume is positive)
    assert m.is_watertight and abs(m.volume - 4 / 3 * math.pi * 0.3 ** 3) < 0.02 * 4 / 3 * math.pi * 0.3 ** 3


# ----------------------------------------------------------------------------------- mesh renderer


def test_render_mesh_with_environment_background_and_embeddings():
    from adele.cameras import Cameras, look_at
    from adele.render.mesh import pixel_ray_dirs, render_mesh

    v, f = _icosphere(0.3, 2)
    verts, faces = torch.tensor(v, dtype=torch.float32), torch.tensor(f, dtype=torch.int32)
    c2w = torch.stack([look_at((0, -1.2, 0.2), (0, 0, 0), up=(0, 0, 1)), look_at((1.2, 0, 0), (0, 0, 0), up=(0, 0, 1))])
    cams = Cameras(c2w, torch.tensor([[30.0, 0, 16], [0, 30.0, 12], [0, 0, 1]]).expand(2, 3, 3).contiguous(), 32, 24)
    env = EnvironmentMap(n_levels=4, log2_hashmap_size=12, base_resolution=8, max_resolution=32, hidden_dim=16)
    emb = torch.tensor([[0.0], [1.0]], requires_grad=True)
    seen = []

    def shade(x, d, n, e):
        seen.append(e.detach())
        return torch.sigmoid(x + e)

    out = render_mesh(verts, faces, cams, shade, background=env, antialias=False, appearance=emb)
    empty = out["rast"][..., 3] == 0
    want = env(pixel_ray_dirs(cams)[empty]).detach()
    assert torch.allclose(out["rgb"][empty], want, atol=1e-6)
    assert set(torch.cat(seen).reshape(-1).tolist()) == {0.0, 1.0}
    out["rgb"].sum().backward()
    assert env.encoding.table.grad.abs().sum() > 0 and emb.grad.abs().sum() > 0


# --------------------------------------------------------------------------------- scene and trainer


def test_scene_roi_from_cameras():
    from adele.cameras import Cameras, look_at
    from adele.config import load_config
    from adele.model.roi import scene_roi

    cfg = load_config(None, ["grid.roi_from_cameras=true", "grid.roi_scale=1.5"])
    eyes = [(2 * math.cos(a), 2 * math.sin(a), 0.5) for a in np.linspace(0, 2 * math.pi, 8, endpoint=False)]
    c2w = torch.stack([look_at(e, (0, 0, 0), up=(0, 0, 1)) for e in eyes])
    roi = scene_roi(cfg, Cameras(c2w, torch.eye(3).expand(8, 3, 3), 8, 8))
    assert roi.kind == "cube" and np.allclose(roi.center, (0, 0, 0.5), atol=1e-6) and abs(roi.half - 1.5) < 1e-6
    assert scene_roi(load_config(None), None).half == 0.6


@pytest.fixture(scope="module")
def unbounded_dir(tmp_path_factory):
    from adele.data.synthetic_unbounded import UnboundedParams, generate

    p = UnboundedParams(views=10, width=32, height=24, test_every=5, gt_points=20000, supersample=1,
                        base_grid_cell=0.05, base_cluster=0.08)
    return generate(str(tmp_path_factory.mktemp("ub") / "scene"), p)


def test_synthetic_unbounded_scene(unbounded_dir):
    from adele.config import DataConfig
    from adele.data import load_scene
    from adele.data import synthetic_unbounded as su
    from adele.model.base_sdf import load_mesh

    s = load_scene(DataConfig(format="colmap", path=unbounded_dir, use_masks=False, test_every=5))
    assert len(s.train) == 8 and len(s.test) == 2 and s.train.masks is None
    em = s.meta["eval_masks"]
    assert em["train"].shape == (8, 24, 32) and em["test"].shape == (2, 24, 32)
    frac = float((em["test"] < 0.5).float().mean())
    assert 0.05 < frac < 0.95  # both geometry and environment are visible
    # GT points lie on the union surface (generator coordinates) and map with the normalisation
    p = su.UnboundedParams()
    raw = torch.from_numpy(np.load(os.path.join(unbounded_dir, "gt_points.npy"))).double()
    assert float(su.scene_sdf(raw, p).abs().max()) < 1e-5
    assert torch.allclose(s.to_original(s.gt_points.double()), raw, atol=1e-4)
    v, f = load_mesh(os.path.join(unbounded_dir, "base_mesh.ply"))
    d = su.scene_sdf(torch.from_numpy(v), p).abs()
    assert len(f) > 200 and float(d.mean()) < 0.05  # coarse and noisy, but near the GT
    # background pixels are the environment colour (times the view's exposure gain)
    import json

    gains = json.load(open(os.path.join(unbounded_dir, "scene.json")))["exposure_gains"]
    from adele.render.mesh import pixel_ray_dirs

    cams = s.test.cameras
    dirs = pixel_ray_dirs(cams).double()
    T = s.normalization
    R = T[:3, :3] / torch.linalg.det(T[:3, :3]).abs() ** (1 / 3)
    env = su.environment((dirs @ R).float())  # directions back in generator coordinates
    bg = em["test"] == 0
    assert gains[0] == 1.0 and gains[5] == 1.0  # test views are not exposure-jittered
    err = (s.test.images[bg] - env[bg]).abs().amax(-1)
    assert float((err > 2.5 / 255).float().mean()) < 0.02  # (a few pixels on the env's sharp horizon)


def _tiny(unbounded_dir, *extra):
    from adele.config import load_config

    ov = [f"data.path={unbounded_dir}", "data.test_every=5", "model.n_levels=4", "model.log2_hashmap_size=12",
          "model.base_resolution=8", "model.max_resolution=64", "model.env_levels=4", "model.env_log2_hashmap_size=12",
          "model.env_max_resolution=64", "model.base_grid_resolution=16", "model.embedding_dim=4",
          "grid.n_init=2500", "grid.cage_points=300", "grid.rebuild_every=10", "grid.densify=false",
          "grid.prune=false", "render.occ_resolution=16", "render.step_size=0.02", "render.rays_init=64",
          "render.rays_max=128", "render.rays_min=32", "render.target_samples=2048", "train.batch_images=2",
          "train.grad_accum=1", "train.lr_warmup=2", "train.checkpoint_every=0", "train.preview_every=0",
          "eval.chamfer_samples=20000", "eval.supersample=1", "eval.albedo_directions=4", "train.iterations=4",
          "train.joint_iterations=3"]
    return load_config(os.path.join(os.path.dirname(__file__), "..", "..", "configs", "large_scene_cpu.yaml"), ov + list(extra))


@pytest.mark.slow
def test_large_scene_training_smoke_and_checkpoint(unbounded_dir, tmp_path):
    from adele.data import load_scene
    from adele.train.loop import train
    from adele.train.trainer import Trainer

    cfg = _tiny(unbounded_dir)
    scene = load_scene(cfg.data)
    res = train(cfg, scene, "cpu", str(tmp_path / "run"), progress=False)
    m = res.metrics
    assert res.status == "completed" and m["num_faces"] > 0
    assert math.isfinite(m["chamfer"]) and m["chamfer_crop"]["gt_points"] > 1000
    assert math.isfinite(m["psnr_background"]) and 0 < m["background_fraction"] < 1
    # everything a large-scene run adds is in the checkpoint and comes back
    tr = Trainer(cfg, load_scene(cfg.data), "cpu", build_grid=False)
    from adele.train import checkpoint as ckpt

    st = ckpt.load_checkpoint(ckpt.latest_checkpoint(str(tmp_path / "run" / "checkpoints")))
    tr.load_state_dict(st)
    names = {g["name"] for g in tr.optimizer.param_groups}
    assert {"background", "embeddings"} <= names
    assert tr.fields.embeddings.num_images == 8 and float(tr.fields.sdf_net.base_grid.abs().max()) > 0
    assert torch.equal(tr.fields.sdf_net.base_grid, st["fields"]["sdf_net.base_grid"])
    # without the dataset (adele-export's one-camera stub scene) the checkpoint's ROI is used
    from adele.eval.export import load_run

    _, _, tr2, _ = load_run(str(tmp_path / "run"), load_data=False)
    assert tr2.roi == tr.roi
    x = torch.tensor(tr.roi.center, dtype=torch.float32)[None] + 0.3 * torch.rand(64, 3)
    d, n = torch.nn.functional.normalize(torch.randn(64, 3), dim=-1), torch.nn.functional.normalize(x, dim=-1)
    with torch.no_grad():
        assert torch.equal(tr2.fields.sdf(x), tr.fields.sdf(x))
        assert torch.equal(tr2.fields.shade(x, d, n), tr.fields.shade(x, d, n))


@pytest.mark.slow
def test_large_scene_base_sdf_from_tsdf_depth(unbounded_dir):
    from adele.data import load_scene
    from adele.train.trainer import Trainer

    cfg = _tiny(unbounded_dir, "model.base_mesh=null", "model.base_depth=depth", "model.tsdf_voxel=0.04")
    scene = load_scene(cfg.data)
    tr = Trainer(cfg, scene, "cpu")
    g = tr.fields.sdf_net.base_grid
    assert bool((g < 0).any()) and bool((g > 0).any())
    # the base SDF is near zero at the GT surface inside the ROI
    lo, hi = (torch.tensor(a) for a in tr.roi.aabb)
    pts = scene.gt_points[((scene.gt_points >= lo + 0.1) & (scene.gt_points <= hi - 0.1)).all(1)]
    assert pts.shape[0] > 100 and float(tr.fields.sdf_net.base(pts).abs().median()) < 0.05
    st = tr.step()
    assert math.isfinite(st["loss"])


def test_render_mesh_shared_vertex_attr_gives_the_same_vertex_gradient():
    """The trainer computes [verts, vertex normals] once per step as a leaf (render_mesh(vertex_attr=...)),
    accumulates its gradient over the micro-batches and propagates it once; the vertex gradient must match
    rendering each micro-batch with its own vertex-normal graph (up to float32 summation order), and the
    precomputed cameras (Cameras.precompute, subsets gather their rows) must give the same renders."""
    from adele.cameras import Cameras, look_at
    from adele.render.mesh import render_mesh, vertex_normals

    v, f = _icosphere(0.3, 2)
    faces = torch.tensor(f, dtype=torch.int32)
    base = (torch.tensor(v) * (1 + 0.05 * torch.sin(7 * torch.tensor(v)[:, :1]))).float()
    c2w = torch.stack([look_at((0, -1.2, 0.2), (0, 0, 0), up=(0, 0, 1)), look_at((1.2, 0, 0), (0, 0, 0), up=(0, 0, 1)),
                       look_at((0, 0.3, 1.2), (0, 0, 0), up=(0, 1, 0))]).float()
    K = torch.tensor([[30.0, 0, 16], [0, 30.0, 12], [0, 0, 1]], dtype=torch.float32).expand(3, 3, 3).contiguous()
    cams = Cameras(c2w, K, 32, 24)
    pre = cams.precompute()

    def shade(x, d, n):
        return torch.sigmoid(3 * x + n + 0.5 * d)

    batches = [[0, 1], [2], [1, 2]]
    bg = torch.ones(3)
    ref = base.clone().requires_grad_(True)
    for b in batches:
        render_mesh(ref, faces, cams[b], shade, background=bg)["rgb"].square().sum().backward()
    leaf = base.clone().requires_grad_(True)
    full = torch.cat([leaf, vertex_normals(leaf, faces)], -1)
    attr = full.detach().requires_grad_(True)
    for b in batches:
        out = render_mesh(leaf, faces, pre[torch.tensor(b)], shade, background=bg, vertex_attr=attr)
        want = render_mesh(base, faces, cams[b], shade, background=bg)
        assert torch.allclose(out["rgb"], want["rgb"], atol=1e-6, rtol=0)
        out["rgb"].square().sum().backward()
    full.backward(attr.grad)
    assert ref.grad.abs().max() > 0
    assert torch.allclose(leaf.grad, ref.grad, atol=1e-5 * float(ref.grad.abs().max()), rtol=1e-4)
    with pytest.raises(ValueError, match="vertex_attr must be"):
        render_mesh(leaf, faces, cams[[0]], shade, background=bg, vertex_attr=attr[:-1])


def test_covered_pixel_ids_equal_nonzero():
    """covered_pixel_ids (the sync-free replacement of nonzero in shade_views) gives nonzero's ids, in order,
    for random, empty and full coverage."""
    from adele.render.mesh import covered_pixel_ids

    gen = torch.Generator().manual_seed(5)
    for cover in (torch.rand(3, 17, 11, generator=gen) < 0.3, torch.zeros(2, 5, 4, dtype=torch.bool),
                  torch.ones(2, 5, 4, dtype=torch.bool), torch.rand(1, 1, 9, generator=gen) < 0.9):
        want = cover.reshape(-1).nonzero().squeeze(1)
        got = covered_pixel_ids(cover, int(cover.sum()))
        assert got.dtype == torch.int64 and torch.equal(got, want)
