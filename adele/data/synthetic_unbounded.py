"""Synthetic unbounded scene for the large-scene pipeline (paper §4.5 / App. B), written as a COLMAP
text-format dataset (``data.format=colmap``) with evaluation extras.

Scene (generator coordinates, z up; SDF negative inside, docs/conventions.md):

- the demo solid of :mod:`adele.data.synthetic` (box with a spherical dent and a thin fin) and a small
  ball, standing on a **ground slab**: a disc of radius ``ground_radius`` whose top is ``GROUND_TOP``
  (the solid sinks 0.02 into it, so no internal face coincides with the top), reaching ``ground_depth``
  downwards (below the region of interest, so only its top and rim are seen);
- a **distant textured environment** (sky gradient with clouds, a mountain silhouette, distant ground
  below the horizon) that depends on the view direction only (:func:`environment`);
- view-independent shading (procedural albedo x fixed hemispherical light) times a per-image exposure
  gain ``U(1 - exposure_jitter, 1 + exposure_jitter)`` (test views: 1), the kind of variation the
  per-image appearance embeddings model.

Cameras: all around the scene at distance ``U(distance_min, distance_max)``, elevation
``U(elev_min, elev_max)`` degrees, looking at the solid's centre with +z as image up (azimuths evenly
spread with jitter). Every ``test_every``-th image (in name order) is a test view, matching the COLMAP
loader's split. Optional ``distortion`` = OPENCV ``(k1, k2, p1, p2)`` renders distorted images
(camera model OPENCV instead of PINHOLE; for the undistortion path of the loader).

Rendering: sphere tracing of the analytic SDF inside the scene box, rays that leave it get the
environment colour; ``supersample^2`` uniform sub-pixel rays per pixel, box filtered.

Output directory::

    images/<name>.png               RGB (no alpha; backgrounds are part of the images)
    sparse/0/cameras.txt images.txt points3D.txt    COLMAP text model (PINHOLE or OPENCV)
    fg_masks/<name>.png             coverage of the explicit geometry (evaluation only)
    gt_points.npy gt_normals.npy    area-uniform samples of the visible geometry (generator coords)
    base_mesh.ply                   coarse noisy mesh: GT extracted on a grid, vertex-clustering
                                    decimation, Gaussian vertex noise (the base-SDF input)
    depth/<name>.npy, <name>_conf.npy   noisy camera-z depth maps + confidences (TSDF fusion input)
    scene.json                      parameters and generator version

``python -m adele.data.synthetic_unbounded OUT_DIR [--views N --width W --height H ...]`` writes one.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch

from ..cameras import look_at, pixel_centers
from . import synthetic as demo
from .errors import DatasetError

GENERATOR_VERSION = 1

GROUND_TOP = -0.20  # the demo solid's bottom is at z = -0.22
BALL_CENTER = (-0.36, 0.30, GROUND_TOP + 0.075)
BALL_RADIUS = 0.09
TARGET = (0.0, 0.0, -0.05)  # cameras look here (the demo solid's centre)
SCENE_Z_MAX = 0.25
LIGHT_DIR = demo.LIGHT_DIR


@dataclass
class UnboundedParams:
    """Generator parameters (all recorded in scene.json)."""

    views: int = 40
    width: int = 96
    height: int = 72
    fov_deg: float = 60.0  # horizontal field of view
    seed: int = 0
    supersample: int = 2
    distance_min: float = 1.0
    distance_max: float = 1.25
    elev_min: float = 5.0
    elev_max: float = 30.0
    ground_radius: float = 0.65
    ground_depth: float = 1.0
    exposure_jitter: float = 0.1
    test_every: int = 8
    gt_points: int = 200_000
    base_grid_cell: float = 0.03  # GT extraction spacing for the base mesh
    base_cluster: float = 0.06  # vertex-clustering cell (decimation)
    base_noise: float = 0.01  # Gaussian vertex noise (std, scene units)
    depth_noise: float = 0.01  # relative depth noise of the depth maps
    write_depth: bool = True
    distortion: Optional[tuple] = None  # OPENCV (k1, k2, p1, p2) or None (PINHOLE)


# ------------------------------------------------------------------------------------------
# geometry and appearance


def _t(v, like):
    return torch.tensor(v, dtype=like.dtype, device=like.device)


def sdf_ground(x: torch.Tensor, radius: float = 0.65, depth: float = 1.0) -> torch.Tensor:
    """Exact SDF of the ground slab: the z-axis cylinder of ``radius`` from GROUND_TOP - depth to GROUND_TOP."""
    zc = GROUND_TOP - depth / 2
    dx = x[..., :2].norm(dim=-1) - radius
    dz = (x[..., 2] - zc).abs() - depth / 2
    out = torch.stack([dx.clamp(min=0), dz.clamp(min=0)], -1).norm(dim=-1)
    return out + torch.maximum(dx, dz).clamp(max=0)


def _parts(x: torch.Tensor, p: UnboundedParams) -> torch.Tensor:
    """[..., 3] SDFs of (demo solid, ball, ground)."""
    return torch.stack([demo.sdf(x), demo.sdf_sphere(x, BALL_CENTER, BALL_RADIUS),
                        sdf_ground(x, p.ground_radius, p.ground_depth)], -1)


def scene_sdf(x: torch.Tensor, p: UnboundedParams) -> torch.Tensor:
    """Union SDF of the explicit geometry (negative inside), x [..., 3] -> [...]."""
    return _parts(x, p).min(-1).values


def _normals(x, p):
    with torch.enable_grad():
        xg = x.detach().requires_grad_(True)
        (g,) = torch.autograd.grad(scene_sdf(xg, p).sum(), xg)
    return g / g.norm(dim=-1, keepdim=True).clamp(min=1e-12)


def ground_albedo(x: torch.Tensor) -> torch.Tensor:
    """Tiles (0.15 units) with soft edges and a slow colour drift, [..., 3] in [0.05, 0.95]."""
    s = torch.sin(math.pi * x[..., 0] / 0.15) * torch.sin(math.pi * x[..., 1] / 0.15)
    tile = 0.5 + 0.5 * torch.tanh(4.0 * s)
    a = _t([0.62, 0.58, 0.50], x) * tile[..., None] + _t([0.30, 0.33, 0.38], x) * (1 - tile[..., None])
    drift = 0.08 * torch.sin(2 * math.pi * (0.7 * x[..., 0] - 0.4 * x[..., 1]))[..., None] * _t([1.0, 0.5, -0.6], x)
    return (a + drift).clamp(0.05, 0.95)


def surface_color(x: torch.Tensor, n: torch.Tensor, p: UnboundedParams) -> torch.Tensor:
    """Shaded colour [...,3] of surface points x with unit normals n (view independent)."""
    which = _parts(x, p).argmin(-1)
    alb = torch.where((which == 2)[..., None], ground_albedo(x), demo.albedo(x))
    L = _t(LIGHT_DIR, x)
    L = L / L.norm()
    light = 0.35 + 0.65 * (0.5 + 0.5 * (n * L).sum(-1, keepdim=True))
    return (alb * light).clamp(0, 1)


def environment(d: torch.Tensor) -> torch.Tensor:
    """Distant environment colour [..., 3] in [0, 1] for unit directions d [..., 3] (z up): sky with
    clouds above a mountain silhouette, distant ground below the horizon."""
    dn = d / d.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    el = torch.asin(dn[..., 2].clamp(-1, 1))
    az = torch.atan2(dn[..., 1], dn[..., 0])
    t = (el / 1.2).clamp(0, 1) ** 0.7
    sky = _t([0.85, 0.88, 0.95], d) * (1 - t[..., None]) + _t([0.25, 0.45, 0.85], d) * t[..., None]
    cloud = torch.sigmoid(6.0 * (torch.sin(5 * az + 3 * torch.sin(2 * el)) * torch.sin(9 * el + 2 * az) - 0.3))
    sky = sky * (1 - 0.5 * cloud[..., None]) + 0.5 * cloud[..., None] * _t([0.97, 0.97, 0.97], d)
    horizon = 0.10 + 0.05 * torch.sin(3 * az + 0.5) + 0.03 * torch.sin(7 * az + 1.3)
    mnt = _t([0.35, 0.42, 0.38], d) + 0.08 * (torch.sin(20 * az) * torch.sin(30 * el))[..., None]
    far = _t([0.45, 0.38, 0.30], d) + 0.10 * (torch.sin(12 * az) * torch.cos(40 * el))[..., None]
    out = torch.where((el > horizon)[..., None], sky, torch.where((el > 0)[..., None], mnt, far))
    return out.clamp(0, 1)


# ------------------------------------------------------------------------------------------
# rendering


def _box(p: UnboundedParams):
    r = p.ground_radius + 0.02
    return (torch.tensor([-r, -r, GROUND_TOP - p.ground_depth - 0.02], dtype=torch.float64),
            torch.tensor([r, r, SCENE_Z_MAX], dtype=torch.float64))


def trace(o: torch.Tensor, d: torch.Tensor, p: UnboundedParams, max_steps: int = 160, eps: float = 2e-5,
          h: float = 2e-3):
    """Sphere-trace rays (o, d unit; float32 [R,3]) against :func:`scene_sdf` inside the scene box.
    Returns (hit [R] bool, x [R,3]). Rays still marching after ``max_steps`` (grazing the ground) are
    finished by a fixed-step sign search of step ``h`` and bisection."""
    lo, hi = (b.to(o.dtype) for b in _box(p))
    inv = 1.0 / torch.where(d.abs() < 1e-12, torch.full_like(d, 1e-12), d)
    t0 = ((lo - o) * inv)
    t1 = ((hi - o) * inv)
    tn = torch.minimum(t0, t1).max(-1).values.clamp(min=0)
    tf = torch.maximum(t0, t1).min(-1).values
    R = o.shape[0]
    hit = torch.zeros(R, dtype=torch.bool)
    t = tn.clone()
    idx = torch.nonzero(tf > tn).squeeze(1)
    for _ in range(max_steps):
        if idx.numel() == 0:
            break
        f = scene_sdf(o[idx] + t[idx, None] * d[idx], p)
        t[idx] = t[idx] + f
        done = f.abs() < eps
        hit[idx[done]] = True
        idx = idx[(~done) & (t[idx] < tf[idx])]
    for s in range(0, idx.numel(), 1024):  # leftovers: dense sign search + bisection
        ii = idx[s:s + 1024]
        k = int(torch.ceil((tf[ii] - t[ii]).max() / h).clamp(min=1))
        ts = t[ii, None] + h * torch.arange(1, k + 1, dtype=o.dtype)[None]
        f = scene_sdf(o[ii, None] + ts[..., None] * d[ii, None], p)
        neg = (f <= 0) & (ts <= tf[ii, None])
        anyn = neg.any(1)
        first = torch.argmax(neg.to(torch.int8), 1)
        b = ts.gather(1, first[:, None])[:, 0]
        a = torch.maximum(b - h, t[ii])
        for _ in range(24):
            m = 0.5 * (a + b)
            inside = scene_sdf(o[ii] + m[:, None] * d[ii], p) <= 0
            b, a = torch.where(inside, m, b), torch.where(inside, a, m)
        hit[ii] = anyn
        t[ii] = torch.where(anyn, b, t[ii])
    return hit, o + t[:, None] * d


def distort(xn: torch.Tensor, k) -> torch.Tensor:
    """OPENCV distortion of normalised image coordinates xn [...,2] with k = (k1, k2, p1, p2)."""
    k1, k2, p1, p2 = (float(v) for v in k)
    x, y = xn[..., 0], xn[..., 1]
    r2 = x * x + y * y
    rad = 1 + k1 * r2 + k2 * r2 * r2
    xd = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return torch.stack([xd, yd], -1)


def undistort_points(xd: torch.Tensor, k, iters: int = 20) -> torch.Tensor:
    """Inverse of :func:`distort` by fixed-point iteration (COLMAP's approach), xd [...,2]."""
    x = xd.clone()
    for _ in range(iters):
        x = x - (distort(x, k) - xd)
    return x


def intrinsics(p: UnboundedParams) -> np.ndarray:
    f = 0.5 * p.width / math.tan(math.radians(p.fov_deg) / 2)
    return np.array([[f, 0, p.width / 2], [0, f, p.height / 2], [0, 0, 1]], dtype=np.float64)


def cameras(p: UnboundedParams) -> np.ndarray:
    """[N,4,4] float64 OpenCV c2w (see module docstring)."""
    rng = np.random.default_rng(p.seed)
    out = []
    for i in range(p.views):
        az = 2 * math.pi * (i + 0.4 * rng.uniform(-1, 1)) / p.views
        el = math.radians(rng.uniform(p.elev_min, p.elev_max))
        r = rng.uniform(p.distance_min, p.distance_max)
        eye = (TARGET[0] + r * math.cos(el) * math.cos(az), TARGET[1] + r * math.cos(el) * math.sin(az),
               TARGET[2] + r * math.sin(el))
        out.append(look_at(eye, TARGET, up=(0.0, 0.0, 1.0), dtype=torch.float64).numpy())
    return np.stack(out)


def render_view(c2w: np.ndarray, K: np.ndarray, p: UnboundedParams, gain: float = 1.0):
    """One view -> (rgb [H,W,3], coverage [H,W], depth [H,W] camera z at the pixel centre, 0 = none)."""
    W, H, ss = p.width, p.height, max(int(p.supersample), 1)
    c2w_t = torch.as_tensor(c2w, dtype=torch.float64)
    Kt = torch.as_tensor(K, dtype=torch.float64)
    offs = (torch.arange(ss, dtype=torch.float64) + 0.5) / ss
    ob, oa = torch.meshgrid(offs, offs, indexing="ij")
    sub = torch.stack([oa.reshape(-1), ob.reshape(-1)], -1) - 0.5  # [ss*ss,2]
    centers = pixel_centers(H, W, dtype=torch.float64).reshape(-1, 2)
    uv = (centers[:, None] + sub[None]).reshape(-1, 2)
    uv = torch.cat([uv, centers], 0)  # sub-pixel rays, then the pixel centres (for depth)
    xn = torch.stack([(uv[:, 0] - Kt[0, 2]) / Kt[0, 0], (uv[:, 1] - Kt[1, 2]) / Kt[1, 1]], -1)
    if p.distortion is not None:
        xn = undistort_points(xn, p.distortion)
    d_cam = torch.cat([xn, torch.ones_like(xn[:, :1])], -1)
    d = d_cam @ c2w_t[:3, :3].T
    d = d / d.norm(dim=-1, keepdim=True)
    o = c2w_t[:3, 3].expand_as(d)
    hit, x = trace(o.float().contiguous(), d.float().contiguous(), p)
    rgb = environment(d.float())
    if hit.any():
        xh = x[hit]
        rgb[hit] = surface_color(xh, _normals(xh, p), p)
    rgb = (rgb * gain).clamp(0, 1)
    n_sub = H * W * ss * ss
    img = rgb[:n_sub].reshape(H * W, ss * ss, 3).mean(1).reshape(H, W, 3)
    cov = hit[:n_sub].float().reshape(H * W, ss * ss).mean(1).reshape(H, W)
    zc = ((x[n_sub:].double() - c2w_t[:3, 3]) @ c2w_t[:3, 2]).float()
    depth = torch.where(hit[n_sub:], zc, torch.zeros_like(zc)).reshape(H, W)
    return img.numpy(), cov.numpy(), depth.numpy()


# ------------------------------------------------------------------------------------------
# ground truth samples and the coarse base mesh


def sample_surface(p: UnboundedParams, n: int, seed: int = 0):
    """``n`` area-uniform samples of the visible geometry (demo solid, ball, ground top + rim) and
    their normals, float64 [n,3] each (generator coordinates)."""
    g = torch.Generator().manual_seed(int(seed) + 4242)
    R, top, depth = p.ground_radius, GROUND_TOP, p.ground_depth
    kept, total = [], 0
    a_top, a_rim = math.pi * R * R, 2 * math.pi * R * depth
    a_ball = 4 * math.pi * BALL_RADIUS ** 2
    while total < n:
        m = n + 1000
        pts_obj, _ = demo.sample_surface(m, seed=int(torch.randint(0, 2**31 - 1, (1,), generator=g)))
        a_obj = demo._box_area(demo.BOX_HALF) + demo._box_area(demo.FIN_HALF) + 4 * math.pi * demo.DENT_RADIUS ** 2
        areas = torch.tensor([a_obj, a_ball, a_top, a_rim], dtype=torch.float64)
        cnt = torch.bincount(torch.multinomial(areas / areas.sum(), m, replacement=True, generator=g), minlength=4)
        obj = pts_obj[: int(cnt[0])]
        v = torch.randn(int(cnt[1]), 3, generator=g, dtype=torch.float64)
        ball = v / v.norm(dim=-1, keepdim=True) * BALL_RADIUS + torch.tensor(BALL_CENTER, dtype=torch.float64)
        r = R * torch.sqrt(torch.rand(int(cnt[2]), generator=g, dtype=torch.float64))
        phi = 2 * math.pi * torch.rand(int(cnt[2]), generator=g, dtype=torch.float64)
        tp = torch.stack([r * torch.cos(phi), r * torch.sin(phi), torch.full_like(r, top)], -1)
        phi = 2 * math.pi * torch.rand(int(cnt[3]), generator=g, dtype=torch.float64)
        z = top - depth * torch.rand(int(cnt[3]), generator=g, dtype=torch.float64)
        rim = torch.stack([R * torch.cos(phi), R * torch.sin(phi), z], -1)
        pts = torch.cat([obj, ball, tp, rim])
        pts = pts[scene_sdf(pts, p).abs() < 1e-7]  # on the union's boundary only
        kept.append(pts)
        total += pts.shape[0]
    pts = torch.cat(kept)
    pts = pts[torch.randperm(pts.shape[0], generator=g)[:n]]
    return pts, _normals(pts, p)


def cluster_decimate(verts: np.ndarray, faces: np.ndarray, cell: float):
    """Vertex-clustering decimation: vertices in the same ``cell``-sized voxel merge into their mean;
    collapsed and duplicate faces are dropped (the result may be non-manifold / have small holes)."""
    key = np.floor(verts / cell).astype(np.int64)
    _, cid, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    cid = cid.reshape(-1)
    nv = counts.shape[0]
    newv = np.zeros((nv, 3))
    np.add.at(newv, cid, verts)
    newv /= counts[:, None]
    f = cid[faces]
    ok = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    f = f[ok]
    _, first = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
    f = f[np.sort(first)]
    used = np.unique(f)
    remap = -np.ones(nv, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return newv[used], remap[f]


def base_mesh(p: UnboundedParams, seed: int = 0):
    """Coarse noisy mesh of the geometry (generator coordinates): the union SDF extracted by marching
    tets on a ``base_grid_cell`` grid over the scene box (box faces forced outside, so it is closed),
    vertex-clustering decimation at ``base_cluster`` and Gaussian vertex noise ``base_noise``."""
    from .tsdf import grid_to_mesh

    lo, hi = _box(p)
    lo, hi = lo - 0.05, hi + 0.05
    n = [int(math.ceil(float(hi[d] - lo[d]) / p.base_grid_cell)) + 1 for d in range(3)]
    ax = [torch.linspace(float(lo[d]), float(hi[d]), n[d], dtype=torch.float64) for d in range(3)]
    X = torch.stack(torch.meshgrid(*ax, indexing="ij"), -1)
    s = scene_sdf(X, p)
    s[0], s[-1], s[:, 0], s[:, -1], s[:, :, 0], s[:, :, -1] = (p.base_grid_cell,) * 6
    v, f = grid_to_mesh(s, np.stack([lo.numpy(), hi.numpy()]))
    v, f = cluster_decimate(v, f, p.base_cluster)
    rng = np.random.default_rng(seed + 99)
    v = v + rng.normal(scale=p.base_noise, size=v.shape)
    return v, f


# ------------------------------------------------------------------------------------------
# COLMAP text writer


def rotmat_to_qvec(R: np.ndarray) -> np.ndarray:
    """Rotation matrix [3,3] -> unit quaternion (w, x, y, z) with w >= 0 (COLMAP's convention)."""
    R = np.asarray(R, dtype=np.float64)
    K = np.array([
        [R[0, 0] - R[1, 1] - R[2, 2], 0, 0, 0],
        [R[1, 0] + R[0, 1], R[1, 1] - R[0, 0] - R[2, 2], 0, 0],
        [R[2, 0] + R[0, 2], R[2, 1] + R[1, 2], R[2, 2] - R[0, 0] - R[1, 1], 0],
        [R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1], R[0, 0] + R[1, 1] + R[2, 2]],
    ]) / 3.0
    w, V = np.linalg.eigh(K)
    q = V[[3, 0, 1, 2], np.argmax(w)]
    return -q if q[0] < 0 else q


def write_colmap_text(model_dir: str, c2w: np.ndarray, K: np.ndarray, width: int, height: int, names,
                      points=None, colors=None, distortion=None) -> None:
    """Write ``cameras.txt``, ``images.txt``, ``points3D.txt`` (one camera shared by all images:
    PINHOLE, or OPENCV with ``distortion`` = (k1, k2, p1, p2)). ``c2w`` [N,4,4] OpenCV
    camera-to-world; COLMAP stores world-to-camera (cam_from_world) quaternion + translation."""
    os.makedirs(model_dir, exist_ok=True)
    fx, fy, cx, cy = (float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
    with open(os.path.join(model_dir, "cameras.txt"), "w") as f:
        f.write("# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n")
        f.write("# Number of cameras: 1\n")
        if distortion is None:
            f.write(f"1 PINHOLE {width} {height} {fx!r} {fy!r} {cx!r} {cy!r}\n")
        else:
            k = " ".join(repr(float(x)) for x in distortion)
            f.write(f"1 OPENCV {width} {height} {fx!r} {fy!r} {cx!r} {cy!r} {k}\n")
    with open(os.path.join(model_dir, "images.txt"), "w") as f:
        f.write("# Image list with two lines of data per image:\n"
                "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n#   POINTS2D[] as (X, Y, POINT3D_ID)\n")
        f.write(f"# Number of images: {len(names)}, mean observations per image: 0\n")
        for i, (M, name) in enumerate(zip(c2w, names)):
            w2c = np.linalg.inv(M)
            q = rotmat_to_qvec(w2c[:3, :3])
            t = w2c[:3, 3]
            f.write(f"{i + 1} {' '.join(repr(float(x)) for x in q)} {' '.join(repr(float(x)) for x in t)} 1 {name}\n\n")
    with open(os.path.join(model_dir, "points3D.txt"), "w") as f:
        f.write("# 3D point list with one line of data per point:\n"
                "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n")
        n = 0 if points is None else len(points)
        f.write(f"# Number of points: {n}, mean track length: 0\n")
        for j in range(n):
            c = (128, 128, 128) if colors is None else tuple(int(x) for x in colors[j])
            x = [float(v) for v in points[j]]
            f.write(f"{j + 1} {x[0]!r} {x[1]!r} {x[2]!r} {c[0]} {c[1]} {c[2]} 0.0\n")


# ------------------------------------------------------------------------------------------
# dataset writer


def generate(out_dir: str, params: Optional[UnboundedParams] = None) -> str:
    """Write the scene into ``out_dir`` (must not exist; written to a temporary sibling first). Returns it."""
    import trimesh

    from .imageio import write_image

    p = params or UnboundedParams()
    if p.views < 2 or p.width < 8 or p.height < 8 or p.supersample < 1:
        raise DatasetError(f"invalid unbounded scene parameters: {p}")
    if os.path.exists(out_dir):
        raise DatasetError(f"scene directory already exists: {out_dir}")
    with demo.staged_directory(out_dir, ".unbounded-") as tmp:
        K = intrinsics(p)
        c2w = cameras(p)
        names = [f"view_{i:03d}.png" for i in range(p.views)]
        rng = np.random.default_rng(p.seed + 1)
        gains = 1.0 + rng.uniform(-p.exposure_jitter, p.exposure_jitter, size=p.views)
        if p.test_every > 0:
            gains[::p.test_every] = 1.0
        for d in ("images", "fg_masks") + (("depth",) if p.write_depth else ()):
            os.makedirs(os.path.join(tmp, d))
        for i, name in enumerate(names):
            rgb, cov, depth = render_view(c2w[i], K, p, float(gains[i]))
            write_image(os.path.join(tmp, "images", name), rgb)
            write_image(os.path.join(tmp, "fg_masks", name), cov)
            if p.write_depth:
                stem = os.path.splitext(name)[0]
                noisy = depth * (1.0 + p.depth_noise * rng.standard_normal(depth.shape))
                conf = np.where(depth > 0, rng.uniform(0.0, 1.0, depth.shape), 0.0)
                # the least confident half is much noisier: keeping 50 % matters
                noisy = np.where(conf < 0.5, noisy * (1.0 + 5 * p.depth_noise * rng.standard_normal(depth.shape)), noisy)
                np.save(os.path.join(tmp, "depth", f"{stem}.npy"), np.where(depth > 0, noisy, 0.0).astype(np.float32))
                np.save(os.path.join(tmp, "depth", f"{stem}_conf.npy"), conf.astype(np.float32))
        pts, nrm = sample_surface(p, p.gt_points, p.seed)
        np.save(os.path.join(tmp, "gt_points.npy"), pts.float().numpy())
        np.save(os.path.join(tmp, "gt_normals.npy"), nrm.float().numpy())
        sparse = pts[:: max(1, len(pts) // 2000)]
        col = (surface_color(sparse.float(), _normals(sparse, p).float(), p).numpy() * 255)
        col = np.rint(col)
        write_colmap_text(os.path.join(tmp, "sparse", "0"), c2w, K, p.width, p.height, names,
                          sparse.numpy(), col, p.distortion)
        bv, bf = base_mesh(p, p.seed)
        trimesh.Trimesh(bv, bf, process=False).export(os.path.join(tmp, "base_mesh.ply"))
        with open(os.path.join(tmp, "scene.json"), "w") as f:
            json.dump({"generator": "adele.data.synthetic_unbounded", "version": GENERATOR_VERSION,
                       "params": dataclasses.asdict(p), "exposure_gains": gains.tolist(),
                       "base_mesh_faces": int(len(bf))}, f, indent=1)
    return out_dir


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m adele.data.synthetic_unbounded",
                                 description="Write the synthetic unbounded scene as a COLMAP text dataset.")
    ap.add_argument("out_dir")
    for f in dataclasses.fields(UnboundedParams):
        if f.name == "distortion":
            ap.add_argument("--distortion", type=float, nargs=4, default=None, metavar=("K1", "K2", "P1", "P2"))
        elif f.type in ("bool", bool):
            ap.add_argument(f"--{f.name.replace('_', '-')}", type=lambda s: s.lower() in ("1", "true", "yes"),
                            default=f.default)
        else:
            typ = int if f.type in ("int", int) else float
            ap.add_argument(f"--{f.name.replace('_', '-')}", type=typ, default=f.default)
    a = vars(ap.parse_args(argv))
    out = a.pop("out_dir")
    if a["distortion"] is not None:
        a["distortion"] = tuple(a["distortion"])
    generate(out, UnboundedParams(**a))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
