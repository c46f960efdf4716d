"""docs/conventions.md, checked: a point is round-tripped through every transform in adele.cameras."""

import math

import pytest
import torch

from adele.cameras import (
    GL_TO_CV,
    Cameras,
    invert_rigid,
    look_at,
    ndc_to_pixel,
    pixel_centers,
    pixel_rays,
    project,
    projection_matrix,
    transform_points,
    unproject,
)

D = torch.float64


def random_rotation(g):
    q, r = torch.linalg.qr(torch.randn(3, 3, generator=g, dtype=D))
    q = q * torch.sign(torch.diagonal(r))
    if torch.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def random_camera(g, W=64, H=48, skew=0.0):
    c2w = torch.eye(4, dtype=D)
    c2w[:3, :3] = random_rotation(g)
    c2w[:3, 3] = torch.randn(3, generator=g, dtype=D) * 2
    fx, fy = 50 + 20 * torch.rand(2, generator=g, dtype=D)
    K = torch.tensor([[fx, skew, W / 2 + 3.0], [0, fy, H / 2 - 2.0], [0, 0, 1]], dtype=D)
    return c2w, K


def points_in_front(g, c2w, n=50):
    Xc = torch.randn(n, 3, generator=g, dtype=D) * 0.3
    Xc[:, 2] = 1 + torch.rand(n, generator=g, dtype=D) * 3  # z > 0: in front
    return transform_points(c2w, Xc), Xc


@pytest.mark.parametrize("skew", [0.0, 1.5])
def test_world_cam_pixel_ray_round_trip(skew):
    g = torch.Generator().manual_seed(1)
    W, H = 64, 48
    c2w, K = random_camera(g, W, H, skew)
    X, Xc_true = points_in_front(g, c2w)
    w2c = invert_rigid(c2w)
    assert torch.allclose(w2c, torch.linalg.inv(c2w), atol=1e-12)
    Xc = transform_points(w2c, X)
    assert torch.allclose(Xc, Xc_true, atol=1e-12)
    assert (Xc[:, 2] > 0).all()  # +z forward
    uv = project(K, Xc)
    # projection formula of conventions.md
    u = K[0, 0] * Xc[:, 0] / Xc[:, 2] + K[0, 1] * Xc[:, 1] / Xc[:, 2] + K[0, 2]
    v = K[1, 1] * Xc[:, 1] / Xc[:, 2] + K[1, 2]
    assert torch.allclose(uv, torch.stack([u, v], -1), atol=1e-10)
    # back: pixel + depth -> camera -> world
    X_back = transform_points(c2w, unproject(K, uv, Xc[:, 2]))
    assert torch.allclose(X_back, X, atol=1e-10)
    # pixel -> ray: the point lies on the ray, t = distance, depth = t * (d_cam . e_z)
    o, d = pixel_rays(c2w, K, uv)
    assert torch.allclose(d.norm(dim=-1), torch.ones(len(d), dtype=D), atol=1e-12)
    assert torch.allclose(o, c2w[:3, 3].expand_as(o))
    t = (X - o).norm(dim=-1)
    assert torch.allclose(o + t[:, None] * d, X, atol=1e-9)
    d_cam = d @ c2w[:3, :3]
    assert torch.allclose(t * d_cam[:, 2], Xc[:, 2], atol=1e-9)


def test_clip_space_matches_pixels_and_depth():
    g = torch.Generator().manual_seed(2)
    W, H, near, far = 64, 48, 0.5, 8.0
    c2w, K = random_camera(g, W, H, skew=0.7)
    X, Xc = points_in_front(g, c2w)
    cams = Cameras(c2w[None].float(), K[None].float(), W, H, near, far)
    cams64 = Cameras(c2w[None], K[None], W, H, near, far)
    clip = cams64.world_to_clip(X)[0]  # [V,4]
    P = projection_matrix(K, W, H, near, far)
    assert torch.allclose(cams64.full_proj()[0], P @ invert_rigid(c2w), atol=1e-12)
    # w_clip = camera depth
    assert torch.allclose(clip[:, 3], Xc[:, 2], atol=1e-10)
    ndc = clip[:, :3] / clip[:, 3:]
    # x_ndc = 2u/W - 1, y_ndc = 2v/H - 1 and back to the same pixel as project()
    uv = project(K, Xc)
    assert torch.allclose(ndc[:, 0], 2 * uv[:, 0] / W - 1, atol=1e-10)
    assert torch.allclose(ndc[:, 1], 2 * uv[:, 1] / H - 1, atol=1e-10)
    assert torch.allclose(ndc_to_pixel(ndc[:, :2], W, H), uv, atol=1e-10)
    # OpenGL depth mapping
    z = Xc[:, 2]
    z_ndc = (far + near) / (far - near) - 2 * far * near / ((far - near) * z)
    assert torch.allclose(ndc[:, 2], z_ndc, atol=1e-10)
    for depth, expect in ((near, -1.0), (far, 1.0)):
        pc = P @ torch.tensor([0.1, -0.2, depth, 1.0], dtype=D)
        assert math.isclose(float(pc[2] / pc[3]), expect, abs_tol=1e-12)
    # float32 path agrees
    assert torch.allclose(cams.world_to_clip(X.float())[0].double(), clip, rtol=1e-4, atol=1e-4)


def test_pixel_centres_and_row_order():
    H, W = 5, 7
    pc = pixel_centers(H, W)
    assert pc.shape == (H, W, 2)
    i, j = 3, 5
    assert pc[i, j].tolist() == [j + 0.5, i + 0.5]
    # NDC of pixel centres: ((2j+1)/W - 1, (2i+1)/H - 1); row 0 is the top (y_ndc near -1)
    ndc = torch.stack([2 * pc[..., 0] / W - 1, 2 * pc[..., 1] / H - 1], -1)
    assert torch.allclose(ndc[i, j], torch.tensor([(2 * j + 1) / W - 1, (2 * i + 1) / H - 1]))
    assert ndc[0, 0, 1] < 0 and ndc[-1, 0, 1] > 0
    # a point above the optical axis (camera -y) lands in the top half of the image
    K = torch.tensor([[10.0, 0, W / 2], [0, 10.0, H / 2], [0, 0, 1]])
    uv = project(K, torch.tensor([[0.0, -0.1, 1.0]]))
    assert uv[0, 1] < H / 2
    # the image spans [0, W] x [0, H]: the principal ray of a centred K goes through (W/2, H/2)
    o, d = pixel_rays(torch.eye(4), K, torch.tensor([[W / 2, H / 2]]))
    assert torch.allclose(d, torch.tensor([[0.0, 0.0, 1.0]]))


def test_pixel_ray_dirs_match_pixel_rays():
    """adele.render.mesh.pixel_ray_dirs (one batched R K^-1 matmul over a cached pixel grid, the mesh
    renderer's rays) gives pixel_rays' unit directions through every pixel centre, for plain and
    precomputed camera subsets, and projecting a point along a ray lands on its pixel centre."""
    from adele.cameras import Cameras, look_at
    from adele.render.mesh import pixel_ray_dirs

    H, W = 6, 9
    c2w = torch.stack([look_at((0.2, -1.5, 0.3), (0, 0, 0), up=(0, 0, 1)), look_at((1.4, 0.2, -0.1), (0, 0, 0), up=(0, 0, 1))])
    K = torch.tensor([[[12.0, 0.3, 4.1], [0, 11.0, 3.2], [0, 0, 1]], [[9.0, 0, 4.5], [0, 9.5, 3.0], [0, 0, 1]]])
    cams = Cameras(c2w, K, W, H)
    uv = pixel_centers(H, W).reshape(-1, 2)
    for sub, order in ((cams, [0, 1]), (cams.precompute()[torch.tensor([1, 0])], [1, 0])):
        got = pixel_ray_dirs(sub)
        assert got.shape == (2, H, W, 3)
        for b, cb in enumerate(order):
            o, d = pixel_rays(c2w[cb].double(), K[cb].double(), uv.double())
            assert torch.allclose(got[b].reshape(-1, 3).double(), d, atol=1e-6)
            X = (o + 2.0 * d)[:, None, :]  # 2 units along each ray, back into the camera
            w2c = torch.linalg.inv(c2w[cb].double())
            Xc = (w2c[:3, :3] @ X[:, 0].T).T + w2c[:3, 3]
            assert torch.allclose(project(K[cb].double(), Xc), uv.double(), atol=1e-6)


def test_blender_gl_to_cv():
    g = torch.Generator().manual_seed(3)
    c2w_gl = torch.eye(4, dtype=D)
    c2w_gl[:3, :3] = random_rotation(g)
    c2w_gl[:3, 3] = torch.tensor([0.5, -1.0, 2.0], dtype=D)
    c2w_cv = c2w_gl @ GL_TO_CV.double()
    assert torch.equal(GL_TO_CV @ GL_TO_CV, torch.eye(4))  # its own inverse
    # a point in front of the GL camera (-z) with GL +y up
    X_gl_cam = torch.tensor([0.0, 0.3, -2.0, 1.0], dtype=D)
    X = c2w_gl @ X_gl_cam
    Xc = transform_points(invert_rigid(c2w_cv), X[None, :3])[0]
    assert Xc[2] > 0  # in front in OpenCV
    assert torch.allclose(Xc, torch.tensor([0.0, -0.3, 2.0], dtype=D), atol=1e-12)  # up -> -y (image up)
    K = torch.tensor([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]], dtype=D)
    assert project(K, Xc[None])[0, 1] < 50  # above centre = upper image half


def test_look_at_and_scaled_cameras():
    eye, target = (2.0, -1.0, 0.5), (0.1, 0.2, -0.3)
    c2w = look_at(eye, target, up=(0.0, 0.0, 1.0), dtype=D)
    R = c2w[:3, :3]
    assert torch.allclose(R.T @ R, torch.eye(3, dtype=D), atol=1e-12) and torch.det(R) > 0
    W, H = 40, 30
    K = torch.tensor([[30.0, 0, W / 2], [0, 30.0, H / 2], [0, 0, 1]], dtype=D)
    tgt = transform_points(invert_rigid(c2w), torch.tensor([target], dtype=D))
    assert torch.allclose(project(K, tgt)[0], torch.tensor([W / 2, H / 2], dtype=D), atol=1e-10)
    # world up maps to image up (smaller v)
    above = transform_points(invert_rigid(c2w), torch.tensor([[target[0], target[1], target[2] + 0.1]], dtype=D))
    assert project(K, above)[0, 1] < H / 2
    # intrinsics scaled with the image: pixel coordinates scale by the factor (edge-anchored)
    cams = Cameras(c2w[None], K[None], W, H)
    half = cams.scaled(0.5)
    assert (half.width, half.height) == (20, 15)
    g = torch.Generator().manual_seed(4)
    X, _ = points_in_front(g, c2w)
    Xc = transform_points(invert_rigid(c2w), X)
    assert torch.allclose(project(half.K[0], Xc), 0.5 * project(K, Xc), atol=1e-10)
    # indexing / device moves keep everything
    sub = Cameras(torch.stack([c2w, c2w]), torch.stack([K, K]), W, H)[1]
    assert len(sub) == 1 and torch.equal(sub.c2w[0], c2w)
    assert torch.equal(sub.to("cpu").centers, c2w[None, :3, 3])
