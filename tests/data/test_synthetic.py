"""Embedded demo scene: analytic geometry, sphere tracer, GT surface samples, Blender output, caching."""

import filecmp
import math
import os

import numpy as np
import pytest
import torch

from adele.cameras import invert_rigid, project, transform_points
from adele.config import DataConfig
from adele.data import DatasetError, load_scene
from adele.data import synthetic as S
from adele.data.imageio import read_image


def test_gt_points_project_inside_rendered_masks(demo_scene):
    s = demo_scene
    pts = s.gt_points.double()
    for views in (s.train, s.test):
        cams = views.cameras
        Xc = transform_points(invert_rigid(cams.c2w.double()), pts[None].expand(len(cams), -1, -1))
        assert (Xc[..., 2] > 0).all()
        uv = project(cams.K.double()[:, None], Xc[:, :, None])[:, :, 0]  # [N,P,2]
        assert (uv >= 0).all() and (uv[..., 0] <= cams.width).all() and (uv[..., 1] <= cams.height).all()
        j = uv[..., 0].floor().long().clamp(max=cams.width - 1)
        i = uv[..., 1].floor().long().clamp(max=cams.height - 1)
        n = torch.arange(len(cams))[:, None].expand_as(i)
        inside = views.masks[n, i, j] > 0
        assert float(inside.float().mean()) > 0.99
        # and the mask is not trivially everywhere: background pixels exist in every view
        assert bool((views.masks.reshape(len(cams), -1) == 0).any(dim=1).all())


def test_gt_points_on_surface_and_uniform_by_area(demo_scene):
    s = demo_scene
    X = s.to_original(s.gt_points.double())  # generator coordinates
    assert float(S.sdf(X).abs().max()) < 1e-5  # float32 storage
    assert float(X.norm(dim=-1).max()) < S.BOUND_RADIUS
    assert float(s.gt_points.norm(dim=-1).max()) < s.roi_radius
    n = s.gt_normals.double()
    assert torch.allclose(n.norm(dim=-1), torch.ones(len(n), dtype=torch.float64), atol=1e-5)
    agree = (n * S.sdf_normals(X)).sum(-1) > 0.99  # equal except on edges (measure zero)
    assert float(agree.float().mean()) > 0.999
    # area fractions from the analytic geometry
    bx, by, bz = S.BOX_HALF
    fx, fy, fz = S.FIN_HALF
    fin_out = (S.FIN_CENTER[0] + fx) - (S.BOX_CENTER[0] + bx)  # fin length outside the box
    r = S.DENT_RADIUS
    top = S.BOX_CENTER[2] + bz
    h = top - (S.DENT_CENTER[2] - r)
    cap = 2 * math.pi * r * h
    opening = math.pi * (r * r - (S.DENT_CENTER[2] - top) ** 2)
    fin_side = 2 * fin_out * 2 * fz
    fin_area = fin_side + 2 * fin_out * 2 * fy + (2 * fy) * (2 * fz)
    total = 8 * (bx * by + by * bz + bx * bz) - (2 * fy) * (2 * fz) - opening + cap + fin_area
    P = len(X)
    on_cap = ((X - torch.tensor(S.DENT_CENTER, dtype=torch.float64)).norm(dim=-1) - r).abs() < 1e-5
    on_fin_side = ((X[:, 1].abs() - fy).abs() < 1e-5) & (X[:, 0] > S.BOX_CENTER[0] + bx + 1e-6)
    for mask, area in ((on_cap, cap), (on_fin_side, fin_side)):
        p = area / total
        sigma = math.sqrt(P * p * (1 - p))
        assert abs(float(mask.sum()) - P * p) < 4 * sigma, (float(mask.sum()), P * p)


def test_sphere_tracer_hits_analytic_surfaces():
    o = torch.tensor([[0.0, 0.0, 1.0], [0.2, 0.1, 1.0], [0.0, 0.0, 1.0], [0.40, 0.0, 1.0], [0.0, 0.0, 1.0]])
    d = torch.tensor([[0.0, 0.0, -1.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    hit, x = S.sphere_trace(o, d)
    assert hit.tolist() == [True, True, False, True, False]
    # into the dent: sphere bottom at x=y=0 is z = 0.16 - sqrt(0.13^2 - 0.05^2)
    assert abs(float(x[0, 2]) - (S.DENT_CENTER[2] - math.sqrt(S.DENT_RADIUS**2 - 0.05**2))) < 1e-4
    assert abs(float(x[1, 2]) - (S.BOX_CENTER[2] + S.BOX_HALF[2])) < 1e-4  # flat top face
    assert abs(float(x[3, 2]) - (S.FIN_CENTER[2] + S.FIN_HALF[2])) < 1e-4  # top of the thin fin
    # normals: up on the top face, towards the dent centre inside the dent
    nrm = S.sdf_normals(x[[0, 1]].double())
    assert torch.allclose(nrm[1], torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), atol=1e-6)
    to_centre = torch.tensor(S.DENT_CENTER, dtype=torch.float64) - x[0].double()
    assert float((nrm[0] * to_centre / to_centre.norm()).sum()) > 0.999


def test_rendered_images_and_blender_layout(demo_scene_dir, demo_scene):
    for f in ("transforms_train.json", "transforms_test.json", "gt_points.npy", "gt_normals.npy", "scene.json"):
        assert os.path.isfile(os.path.join(demo_scene_dir, f))
    img = read_image(os.path.join(demo_scene_dir, "train", "r_0.png"))
    assert img.shape == (40, 48, 4)
    a = demo_scene.train.masks
    assert bool(((a > 0) & (a < 1)).any())  # anti-aliased silhouettes
    assert float(a.mean()) > 0.05
    # object pixels are textured (not flat), background is the white compositing colour
    obj = demo_scene.train.images[a == 1]
    assert float(obj.std(dim=0).min()) > 0.03
    assert torch.all(demo_scene.train.images[a == 0] == 1.0)
    # train and test viewpoints differ
    ct, cs = demo_scene.train.cameras.centers, demo_scene.test.cameras.centers
    assert float(torch.cdist(cs, ct).min()) > 1e-3


def test_deterministic_from_seed(tmp_path):
    p = S.SyntheticParams(views=2, test_views=1, width=16, height=16, gt_points=500, seed=5)
    a = S.generate(str(tmp_path / "a"), p)
    b = S.generate(str(tmp_path / "b"), p)
    files = ["transforms_train.json", "transforms_test.json", "gt_points.npy", "train/r_0.png", "train/r_1.png",
             "test/r_0.png"]
    for f in files:
        assert filecmp.cmp(os.path.join(a, f), os.path.join(b, f), shallow=False), f
    c = S.generate(str(tmp_path / "c"), S.SyntheticParams(views=2, test_views=1, width=16, height=16, gt_points=500,
                                                           seed=6))
    assert not filecmp.cmp(os.path.join(a, "gt_points.npy"), os.path.join(c, "gt_points.npy"), shallow=False)
    assert not filecmp.cmp(os.path.join(a, "transforms_train.json"), os.path.join(c, "transforms_train.json"),
                           shallow=False)
    with pytest.raises(DatasetError, match="already exists"):
        S.generate(a, p)


def test_load_scene_generates_into_work_dir_and_reuses(tmp_path):
    cfg = DataConfig(format="synthetic", synthetic_views=2, synthetic_test_views=0, synthetic_width=16,
                     synthetic_height=12, synthetic_gt_points=300)
    s = load_scene(cfg, work_dir=str(tmp_path))
    d = os.path.join(str(tmp_path), "scene")
    assert s.meta["scene_dir"] == os.path.abspath(d) and len(s.train) == 2 and len(s.test) == 0
    assert s.gt_points.shape == (300, 3) and s.train.images.shape == (2, 12, 16, 3)
    stamp = os.path.getmtime(os.path.join(d, "scene.json"))
    load_scene(cfg, work_dir=str(tmp_path))
    assert os.path.getmtime(os.path.join(d, "scene.json")) == stamp  # reused, not regenerated
    cfg.synthetic_gt_points = 400
    assert load_scene(cfg, work_dir=str(tmp_path)).gt_points.shape == (400, 3)  # parameters changed
    other = tmp_path / "mine"
    other.mkdir()
    (other / "precious.txt").write_text("keep")
    cfg.path = str(other)
    with pytest.raises(DatasetError, match="not a generated synthetic scene"):
        load_scene(cfg)
    assert (other / "precious.txt").read_text() == "keep"
    np.testing.assert_allclose(s.train.cameras.centers.norm(dim=-1).numpy(), 1.0, atol=1e-6)


def test_albedo_detail_is_opt_in():
    """detail=0 (the demo) keeps the smooth albedo and the cache key; detail > 0 adds fine texture in
    [-1, 1] that is continuous and changes within a few hundredths of a unit (SfM photos, adele-process)."""
    assert S.SyntheticParams().key() == S.SyntheticParams(detail=0.0).key() != S.SyntheticParams(detail=0.5).key()
    g = torch.Generator().manual_seed(0)
    x = torch.rand(4000, 3, generator=g, dtype=torch.float64) - 0.5
    n = torch.nn.functional.normalize(torch.rand(4000, 3, generator=g, dtype=torch.float64) - 0.5, dim=-1)
    assert torch.equal(S.shade(x, n), S.shade(x, n, 0.0))
    d = S.albedo_detail(x)
    assert float(d.min()) >= -1 and float(d.max()) <= 1 and float(d.std()) > 0.3
    assert float((S.albedo_detail(x + 1e-6) - d).abs().max()) < 1e-3  # continuous
    assert float((S.albedo_detail(x + 0.03) - d).abs().mean()) > 0.3  # fine: decorrelated over 0.03 units
    assert torch.equal(S.albedo_detail(x), d)  # deterministic
    assert not torch.equal(S.shade(x, n, 0.6), S.shade(x, n))
