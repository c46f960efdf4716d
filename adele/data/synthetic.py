"""Embedded demo scene: an analytic CSG solid, sphere traced, written in Blender format.

Geometry (z up, inside the ball of radius 0.5 at the origin, generator coordinates): a box
(sharp edges and corners) with a **spherical dent** in its top face (concavity) and a **thin fin**
(a 0.05-thick plate) attached to one side (thin part; its junction with the box is a concave edge).
The SDF is exact per primitive and combined with min (union) / max(a, -b) (subtraction), a lower
bound of the true distance, so sphere tracing is conservative. SDF < 0 inside (docs/conventions.md).

Appearance (view independent): a procedural albedo made of smooth colour bands and a soft 3D
checker (periods >= 0.5 scene units), times fixed hemispherical lighting
``0.35 + 0.65 * (0.5 + 0.5 n . L)`` from a fixed direction L. Normals are the autograd gradient of
the analytic SDF (exact away from edges).

Rendering (independent from adele's mesh rasterizer: no shared code): vectorised torch sphere
tracing of pixel-centre rays, then adaptive ``s x s`` supersampling (default 3 x 3, box filter) of
the pixels at silhouettes and creases; alpha = covered fraction, colour = average over covered
sub-samples (straight alpha).
Cameras: Fibonacci points on a sphere of radius ``camera_distance`` (upper and lower hemisphere),
rotated about z by a seed-dependent angle, looking at the origin with +z as image up.
Test views use a second Fibonacci set with a different rotation (novel viewpoints).

Ground truth surface points (for Chamfer): each primitive's surface is sampled uniformly by area
(i.i.d.; the primitives' surfaces are treated as one disjoint measure), and a sample is kept iff the
CSG SDF is zero there (|f| < 1e-9, i.e. the sample lies on the CSG boundary). Kept samples are
therefore i.i.d. uniform by area over the final surface; a random subset of the requested size is
saved (``gt_points.npy``, ``gt_normals.npy``: float32 [P,3], generator coordinates, outward normals).

Everything is deterministic given the parameters (seeded torch generators, no threading-dependent
reductions). Output directory layout::

    transforms_train.json  transforms_test.json  train/r_<i>.png  test/r_<i>.png
    gt_points.npy  gt_normals.npy  scene.json (parameters + generator version)
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import math
import os
import shutil
import tempfile
from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch

from .. import envvars
from ..cameras import GL_TO_CV, look_at
from .errors import DatasetError
from .scene import ROI_RADIUS, Scene

GENERATOR_VERSION = 2  # bump whenever the rendered output changes (cache key)

# primitives (generator coordinates)
BOX_CENTER = (0.0, 0.0, -0.05)
BOX_HALF = (0.30, 0.22, 0.17)
FIN_CENTER = (0.36, 0.0, -0.05)
FIN_HALF = (0.09, 0.025, 0.12)
DENT_CENTER = (-0.05, 0.0, 0.16)
DENT_RADIUS = 0.13
BOUND_RADIUS = 0.5  # every surface point lies inside this ball
LIGHT_DIR = (0.4, -0.3, 0.866)


@dataclass
class SyntheticParams:
    """Generator parameters (all of them enter the cache key)."""

    views: int = 24
    test_views: int = 4
    width: int = 96
    height: int = 96
    seed: int = 0
    gt_points: int = 200_000
    supersample: int = 3
    camera_distance: float = 1.2
    fov_deg: float = 50.0
    # fine albedo detail (:func:`albedo_detail`, relative amplitude; 0 = the demo's smooth albedo): photos for
    # structure from motion, which finds ~35 SIFT keypoints per view of the smooth albedo, too few to start
    detail: float = 0.0

    def key(self) -> str:
        d = dataclasses.asdict(self)
        if not d["detail"]:  # the smooth scene keeps the cache key it had before the field existed
            del d["detail"]
        d["version"] = GENERATOR_VERSION
        return hashlib.sha1(json.dumps(d, sort_keys=True).encode()).hexdigest()[:12]


# ------------------------------------------------------------------------------------------
# analytic geometry


def _t(v, like):
    return torch.tensor(v, dtype=like.dtype, device=like.device)


def sdf_box(x: torch.Tensor, center, half) -> torch.Tensor:
    """Exact SDF of an axis-aligned box: x [...,3] -> [...]."""
    q = (x - _t(center, x)).abs() - _t(half, x)
    outside = q.clamp(min=0).norm(dim=-1)
    inside = torch.maximum(torch.maximum(q[..., 0], q[..., 1]), q[..., 2]).clamp(max=0)
    return outside + inside


def sdf_sphere(x: torch.Tensor, center, radius: float) -> torch.Tensor:
    return (x - _t(center, x)).norm(dim=-1) - radius


def sdf(x: torch.Tensor) -> torch.Tensor:
    """Demo solid SDF (negative inside): (box U fin) minus dent sphere. x [...,3] -> [...]."""
    body = torch.minimum(sdf_box(x, BOX_CENTER, BOX_HALF), sdf_box(x, FIN_CENTER, FIN_HALF))
    return torch.maximum(body, -sdf_sphere(x, DENT_CENTER, DENT_RADIUS))


def sdf_normals(x: torch.Tensor) -> torch.Tensor:
    """Unit outward normals grad(sdf)/|grad(sdf)| at x [...,3] (autograd of the analytic SDF)."""
    with torch.enable_grad():
        xg = x.detach().requires_grad_(True)
        (g,) = torch.autograd.grad(sdf(xg).sum(), xg)
    return g / g.norm(dim=-1, keepdim=True).clamp(min=1e-12)


def albedo(x: torch.Tensor) -> torch.Tensor:
    """Procedural view-independent albedo at points x [...,3] -> [...,3] in [0.05, 0.95]."""
    two_pi = 2 * math.pi
    f = _t([[1.1, 0.4, 0.7], [-0.5, 1.2, 0.3], [0.3, -0.6, 1.3]], x)  # cycles per unit, one row per channel
    phase = _t([0.3, 1.7, 4.1], x)
    bands = 0.5 + 0.28 * torch.sin(two_pi * (x @ f.T) + phase)
    s = torch.sin(two_pi * 2.0 * x)  # period 0.5
    checker = torch.tanh(3.0 * s[..., 0] * s[..., 1] * s[..., 2])
    c = bands + 0.14 * checker[..., None] * _t([1.0, -0.6, 0.8], x)
    return c.clamp(0.05, 0.95)


def _lattice_hash(i: torch.Tensor) -> torch.Tensor:
    """Integer lattice points [...,3] (int64) -> pseudo-random values [...] in [-1, 1] (deterministic)."""
    n = (i[..., 0] * 73856093) ^ (i[..., 1] * 19349663) ^ (i[..., 2] * 83492791)
    n = n & 0xFFFFFFFF
    n = ((n ^ (n >> 15)) * 0x2C1B3C6D) & 0xFFFFFFFF
    n = ((n ^ (n >> 12)) * 0x297A2D39) & 0xFFFFFFFF
    n = n ^ (n >> 15)
    return (n & 0xFFFF).to(torch.float64) / 32767.5 - 1.0


def value_noise(x: torch.Tensor, cell: float) -> torch.Tensor:
    """3D value noise at points x [...,3]: hashed lattice values (spacing ``cell``) blended with smoothstep
    weights -> [...] in [-1, 1], continuous in x."""
    g = x.to(torch.float64) / cell
    i0 = torch.floor(g)
    f = g - i0
    w = f * f * (3 - 2 * f)
    i0 = i0.to(torch.int64)
    out = torch.zeros(x.shape[:-1], dtype=torch.float64, device=x.device)
    for c in range(8):
        o = torch.tensor([(c >> 2) & 1, (c >> 1) & 1, c & 1], dtype=torch.int64, device=x.device)
        wc = torch.where(o.bool(), w, 1 - w).prod(-1)
        out = out + wc * _lattice_hash(i0 + o)
    return out.to(x.dtype)


def albedo_detail(x: torch.Tensor) -> torch.Tensor:
    """Fine texture [...] in [-1, 1] at points x [...,3]: value noise of cell sizes 0.02, 0.04 and 0.08 scene
    units (a few pixels at the demo's camera distance and a few hundred pixels of image side)."""
    v = 0.5 * value_noise(x, 0.02) + 0.3 * value_noise(x + 7.3, 0.04) + 0.2 * value_noise(x - 3.1, 0.08)
    return torch.tanh(4.0 * v)


def shade(x: torch.Tensor, n: torch.Tensor, detail: float = 0.0) -> torch.Tensor:
    """Colour at surface points x with normals n (both [...,3]): albedo (times ``1 + detail *``
    :func:`albedo_detail` when ``detail`` > 0) * fixed hemispherical light."""
    L = _t(LIGHT_DIR, x)
    L = L / L.norm()
    light = 0.35 + 0.65 * (0.5 + 0.5 * (n * L).sum(-1, keepdim=True))
    a = albedo(x)
    if detail:
        a = (a * (1 + detail * albedo_detail(x))[..., None]).clamp(0.02, 0.98)
    return (a * light).clamp(0, 1)


# ------------------------------------------------------------------------------------------
# sphere tracing


def _march_remaining(oa, da, ta, touta, h: float = 2e-3, chunk: int = 2048):
    """Finish rays the sphere tracer could not resolve (grazing a face: convergence is geometric with
    ratio 1 - sin(angle)): dense fixed-step sign test from ``ta`` to ``touta`` (step ``h``), then
    bisection of the first sign change. Returns (hit [R] bool, t [R])."""
    hit = torch.zeros(ta.shape[0], dtype=torch.bool)
    t_out = ta.clone()
    for s0 in range(0, ta.shape[0], chunk):
        sl = slice(s0, s0 + chunk)
        o, d, t0, t1 = oa[sl], da[sl], ta[sl], touta[sl]
        k = int(torch.ceil((t1 - t0).max() / h).clamp(min=1))
        ts = t0[:, None] + h * torch.arange(1, k + 1, dtype=t0.dtype)[None]  # [r,k]
        f = sdf(o[:, None] + ts[..., None] * d[:, None])
        neg = (f <= 0) & (ts <= t1[:, None] + h)
        any_neg = neg.any(1)
        first = torch.argmax(neg.to(torch.int8), dim=1)
        hi = ts.gather(1, first[:, None])[:, 0]
        lo = (hi - h).clamp(min=0)
        lo = torch.maximum(lo, t0)
        for _ in range(24):
            mid = 0.5 * (lo + hi)
            fm = sdf(o + mid[:, None] * d)
            inside = fm <= 0
            hi = torch.where(inside, mid, hi)
            lo = torch.where(inside, lo, mid)
        hit[sl] = any_neg
        t_out[sl] = torch.where(any_neg, hi, t0)
    return hit, t_out


def sphere_trace(o: torch.Tensor, d: torch.Tensor, max_steps: int = 128, eps: float = 2e-5):
    """Trace rays (o, d unit) [R,3] against :func:`sdf`. Returns (hit [R] bool, x [R,3] hit points).

    Rays start where they enter the bounding ball (radius 0.5 + margin) and stop when |f| < eps
    (hit) or they leave the ball (miss). Only active rays are evaluated (compacted every step).
    Rays still marching after ``max_steps`` (grazing a face or an edge) are finished by a dense
    fixed-step sign test + bisection (:func:`_march_remaining`)."""
    R = o.shape[0]
    rb = BOUND_RADIUS + 0.02
    b = (o * d).sum(-1)
    c = (o * o).sum(-1) - rb * rb
    disc = b * b - c
    sq = disc.clamp(min=0).sqrt()
    t = (-b - sq).clamp(min=0)
    hit = torch.zeros(R, dtype=torch.bool)
    idx = torch.nonzero(disc > 0).squeeze(1)
    oa, da, ta, touta = o[idx], d[idx], t[idx], (-b + sq)[idx]
    for _ in range(max_steps):
        if idx.numel() == 0:
            break
        f = sdf(torch.addcmul(oa, ta[:, None], da))
        ta = ta + f
        done = f.abs() < eps
        alive = (~done) & (ta < touta)
        fin = ~alive
        if bool(fin.any()):
            t[idx[fin]] = ta[fin]
            hit[idx[done]] = True
            idx, oa, da, ta, touta = idx[alive], oa[alive], da[alive], ta[alive], touta[alive]
    if idx.numel():
        h2, t2 = _march_remaining(oa, da, ta, touta)
        t[idx] = t2
        hit[idx] = h2
    x = o + t[:, None] * d
    return hit, x


def fibonacci_cameras(n: int, distance: float, angle: float) -> torch.Tensor:
    """[n,4,4] float64 OpenCV c2w on a Fibonacci sphere (rotated by ``angle`` about z), looking at 0."""
    golden = math.pi * (3 - math.sqrt(5))
    out = []
    for i in range(n):
        z = 1 - (2 * i + 1) / n
        r = math.sqrt(max(0.0, 1 - z * z))
        phi = golden * i + angle
        eye = (distance * r * math.cos(phi), distance * r * math.sin(phi), distance * z)
        out.append(look_at(eye, (0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0), dtype=torch.float64))
    return torch.stack(out) if out else torch.zeros(0, 4, 4, dtype=torch.float64)


def intrinsics(p: SyntheticParams) -> torch.Tensor:
    """[3,3] float64 K: field of view ``fov_deg`` across the *smaller* image side (so the object fits
    in both directions), square pixels, principal point at the image centre."""
    f = 0.5 * min(p.width, p.height) / math.tan(math.radians(p.fov_deg) / 2)
    return torch.tensor([[f, 0, p.width / 2], [0, f, p.height / 2], [0, 0, 1]], dtype=torch.float64)


def _trace_shade(c2w: torch.Tensor, Kinv: torch.Tensor, uv: torch.Tensor, detail: float = 0.0):
    """Trace and shade rays through pixel coordinates uv [R,2] (float64) -> (hit [R], rgb [R,3] float32)."""
    uv1 = torch.cat([uv, torch.ones_like(uv[:, :1])], -1)
    d = uv1 @ Kinv.T @ c2w[:3, :3].T
    d = d / d.norm(dim=-1, keepdim=True)
    o = c2w[:3, 3].expand_as(d)
    hit, x = sphere_trace(o.float().contiguous(), d.float().contiguous())
    rgb = torch.zeros_like(x)
    n = torch.zeros_like(x)
    if hit.any():
        xh = x[hit]
        n[hit] = sdf_normals(xh)
        rgb[hit] = shade(xh, n[hit], detail)
    return hit, rgb, n


def render_view(c2w: torch.Tensor, K: torch.Tensor, width: int, height: int, ss: int = 3,
                detail: float = 0.0) -> torch.Tensor:
    """Render one view -> straight-alpha RGBA [H,W,4] float32 (row 0 = top, docs/conventions.md).

    Adaptive supersampling: every pixel centre (j + 0.5, i + 0.5) is traced first; pixels whose 3x3
    neighbourhood disagrees on coverage or whose neighbours' normals differ (silhouettes, creases)
    are re-rendered with an ss x ss grid of sub-pixel rays through
    (u, v) = (j + (a + 0.5)/ss, i + (b + 0.5)/ss) and box filtered (alpha = covered fraction, colour =
    mean colour of the covered sub-samples). Rays are generated in float64 and traced/shaded in
    float32 (hit tolerance 2e-5 scene units). ``detail``: see :func:`shade`."""
    c2w = c2w.to(torch.float64)
    Kinv = torch.linalg.inv(K.to(torch.float64))
    from ..cameras import pixel_centers

    uv = pixel_centers(height, width, dtype=torch.float64).reshape(-1, 2)
    hit, rgb, n = _trace_shade(c2w, Kinv, uv, detail)
    alpha = hit.float().reshape(height, width)
    color = rgb.reshape(height, width, 3)
    if ss > 1:
        # pixels needing supersampling: coverage or normal discontinuity within the 3x3 neighbourhood
        a = alpha[None, None]
        amax = torch.nn.functional.max_pool2d(a, 3, 1, 1)[0, 0]
        amin = -torch.nn.functional.max_pool2d(-a, 3, 1, 1)[0, 0]
        nn = n.reshape(height, width, 3).permute(2, 0, 1)[None]
        nmax = torch.nn.functional.max_pool2d(nn, 3, 1, 1)[0]
        nmin = -torch.nn.functional.max_pool2d(-nn, 3, 1, 1)[0]
        crease = (nmax - nmin).abs().amax(0) > 0.05
        need = (amax != amin) | (crease & (alpha > 0))
        idx = torch.nonzero(need.reshape(-1)).squeeze(1)
        if idx.numel():
            offs = (torch.arange(ss, dtype=torch.float64) + 0.5) / ss
            ob, oa = torch.meshgrid(offs, offs, indexing="ij")
            sub = torch.stack([oa.reshape(-1), ob.reshape(-1)], -1)  # [ss*ss, 2] (u, v) offsets
            corner = uv[idx] - 0.5
            suv = (corner[:, None, :] + sub[None]).reshape(-1, 2)
            h2, rgb2, _ = _trace_shade(c2w, Kinv, suv, detail)
            h2 = h2.float().reshape(-1, ss * ss)
            rgb2 = rgb2.reshape(-1, ss * ss, 3)
            cover = h2.sum(1)
            alpha.view(-1)[idx] = cover / (ss * ss)
            col = (rgb2 * h2[..., None]).sum(1) / cover.clamp(min=1)[:, None]
            color.view(-1, 3)[idx] = col
    return torch.cat([color, alpha[..., None]], -1).float()


# ------------------------------------------------------------------------------------------
# ground-truth surface samples


def _sample_box_surface(n: int, center, half, g: torch.Generator) -> torch.Tensor:
    h = torch.tensor(half, dtype=torch.float64)
    areas = torch.stack([h[1] * h[2], h[1] * h[2], h[0] * h[2], h[0] * h[2], h[0] * h[1], h[0] * h[1]])
    face = torch.multinomial(areas / areas.sum(), n, replacement=True, generator=g)
    p = (torch.rand(n, 3, generator=g, dtype=torch.float64) * 2 - 1) * h
    axis = face // 2
    sign = (face % 2).to(torch.float64) * 2 - 1
    p[torch.arange(n), axis] = sign * h[axis]
    return p + torch.tensor(center, dtype=torch.float64)


def _sample_sphere_surface(n: int, center, radius: float, g: torch.Generator) -> torch.Tensor:
    v = torch.randn(n, 3, generator=g, dtype=torch.float64)
    v = v / v.norm(dim=-1, keepdim=True)
    return v * radius + torch.tensor(center, dtype=torch.float64)


def _box_area(half) -> float:
    a, b, c = half
    return 8 * (a * b + b * c + a * c)


def sample_surface(n: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """``n`` i.i.d. area-uniform points on the demo surface + outward normals, float64 [n,3] each."""
    g = torch.Generator().manual_seed(int(seed) + 12345)
    prims = [
        ("box", BOX_CENTER, BOX_HALF, _box_area(BOX_HALF)),
        ("box", FIN_CENTER, FIN_HALF, _box_area(FIN_HALF)),
        ("sphere", DENT_CENTER, DENT_RADIUS, 4 * math.pi * DENT_RADIUS**2),
    ]
    areas = torch.tensor([p[3] for p in prims], dtype=torch.float64)
    kept = []
    total = 0
    m = 2 * n + 1000
    while total < n:
        which = torch.multinomial(areas / areas.sum(), m, replacement=True, generator=g)
        pts = []
        for k, (kind, c, s, _) in enumerate(prims):
            cnt = int((which == k).sum())
            f = _sample_box_surface if kind == "box" else _sample_sphere_surface
            pts.append(f(cnt, c, s, g))
        pts = torch.cat(pts)
        pts = pts[sdf(pts).abs() < 1e-9]
        kept.append(pts)
        total += pts.shape[0]
    pts = torch.cat(kept)
    pts = pts[torch.randperm(pts.shape[0], generator=g)[:n]]
    return pts, sdf_normals(pts)


# ------------------------------------------------------------------------------------------
# dataset writer / loader


@contextlib.contextmanager
def staged_directory(out_dir: str, prefix: str):
    """Yield a temporary sibling directory of ``out_dir`` (normal permissions) to write a dataset into;
    it is renamed to ``out_dir`` on success and deleted on any error, so a crash never leaves a
    half-written scene behind. Torch runs single-threaded meanwhile (the generators issue many small
    ops, which one thread does faster than a pool oversubscribed by other processes)."""
    parent = os.path.dirname(os.path.abspath(out_dir))
    os.makedirs(parent, exist_ok=True)
    tmp = tempfile.mkdtemp(prefix=prefix, dir=parent)
    umask = os.umask(0o022)
    os.umask(umask)
    os.chmod(tmp, 0o777 & ~umask)  # mkdtemp makes it private
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield tmp
        os.rename(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        torch.set_num_threads(threads)


def generate(out_dir: str, params: Optional[SyntheticParams] = None) -> str:
    """Render the demo scene into ``out_dir`` in Blender format (see module docstring). Returns out_dir.

    Writes into a temporary sibling directory and renames it into place, so a crash never leaves
    a half-written scene behind. ``out_dir`` must not exist."""
    from .imageio import write_image

    p = params or SyntheticParams()
    if p.views < 1:
        raise DatasetError(f"data.synthetic_views must be >= 1, got {p.views}")
    if p.test_views < 0 or p.width < 8 or p.height < 8 or p.supersample < 1 or p.gt_points < 1:
        raise DatasetError(f"invalid synthetic scene parameters: {p}")
    if os.path.exists(out_dir):
        raise DatasetError(f"synthetic scene directory already exists: {out_dir}")
    with staged_directory(out_dir, ".synthetic-") as tmp:
        K = intrinsics(p)
        fov_x = 2 * math.atan(0.5 * p.width / float(K[0, 0]))
        g = torch.Generator().manual_seed(int(p.seed))
        angle_train = float(torch.rand(1, generator=g, dtype=torch.float64)) * 2 * math.pi
        angle_test = angle_train + math.pi / max(p.views, 1) + 0.5  # offset: novel test viewpoints
        splits = {"train": fibonacci_cameras(p.views, p.camera_distance, angle_train)}
        if p.test_views > 0:
            splits["test"] = fibonacci_cameras(p.test_views, p.camera_distance, angle_test)
        for split, c2ws in splits.items():
            os.makedirs(os.path.join(tmp, split))
            frames = []
            for i, c2w in enumerate(c2ws):
                rgba = render_view(c2w, K, p.width, p.height, p.supersample, p.detail)
                write_image(os.path.join(tmp, split, f"r_{i}.png"), rgba.numpy())
                c2w_gl = c2w @ GL_TO_CV.double()
                frames.append({"file_path": f"./{split}/r_{i}", "transform_matrix": c2w_gl.tolist()})
            with open(os.path.join(tmp, f"transforms_{split}.json"), "w") as f:
                json.dump({"camera_angle_x": fov_x, "frames": frames}, f, indent=1)
        pts, nrm = sample_surface(p.gt_points, p.seed)
        np.save(os.path.join(tmp, "gt_points.npy"), pts.float().numpy())
        np.save(os.path.join(tmp, "gt_normals.npy"), nrm.float().numpy())
        with open(os.path.join(tmp, "scene.json"), "w") as f:
            json.dump({"generator": "adele.data.synthetic", "version": GENERATOR_VERSION,
                       "params": dataclasses.asdict(p), "key": p.key()}, f, indent=1)
    return out_dir


def params_from_config(data_cfg) -> SyntheticParams:
    return SyntheticParams(
        views=int(data_cfg.synthetic_views),
        test_views=int(data_cfg.synthetic_test_views),
        width=int(data_cfg.synthetic_width),
        height=int(data_cfg.synthetic_height),
        seed=int(data_cfg.synthetic_seed),
        gt_points=int(data_cfg.synthetic_gt_points),
    )


def cache_root() -> str:
    """Where generated demo scenes are cached: ``$ADELE_CACHE/synthetic`` or ``~/.cache/adele/synthetic``."""
    base = envvars.get("ADELE_CACHE") or os.path.join(os.path.expanduser("~"), ".cache", "adele")
    return os.path.join(base, "synthetic")


def _is_generated(d: str, key: Optional[str] = None) -> bool:
    try:
        with open(os.path.join(d, "scene.json")) as f:
            info = json.load(f)
    except (OSError, json.JSONDecodeError):
        return False
    return info.get("generator") == "adele.data.synthetic" and (key is None or info.get("key") == key)


def ensure_scene(params: SyntheticParams, out_dir: Optional[str] = None) -> str:
    """Directory holding the generated scene for ``params``: ``out_dir`` or the cache, generated on demand.

    An existing ``out_dir`` generated with other parameters is replaced; any other existing
    directory is refused (never deleted)."""
    d = out_dir or os.path.join(cache_root(), params.key())
    if _is_generated(d, params.key()):
        return d
    if os.path.exists(d):
        if not _is_generated(d):
            raise DatasetError(f"{d} exists and is not a generated synthetic scene; refusing to overwrite it")
        shutil.rmtree(d)
    try:
        generate(d, params)
    except DatasetError:
        if _is_generated(d, params.key()):  # another process won the race
            return d
        raise
    return d


def load_synthetic(data_cfg, work_dir: Optional[str] = None, roi_radius: float = ROI_RADIUS) -> Scene:
    """Generate (or reuse) the demo scene and load it through the Blender loader.

    Scene directory: ``data.path`` if set, else ``<work_dir>/scene`` if ``work_dir`` is given, else
    the cache (:func:`cache_root`). GT points/normals are mapped into normalised coordinates."""
    from .blender import load_blender

    params = params_from_config(data_cfg)
    if data_cfg.path:
        out = data_cfg.path
    elif work_dir:
        out = os.path.join(work_dir, "scene")
    else:
        out = None
    d = ensure_scene(params, out)
    cfg = dataclasses.replace(data_cfg, format="blender", path=d)
    if params.test_views == 0:
        cfg.max_test_views = 0
    scene = load_blender(cfg, roi_radius=roi_radius, name="synthetic")
    T = scene.normalization
    pts = torch.from_numpy(np.load(os.path.join(d, "gt_points.npy"))).double()
    nrm = torch.from_numpy(np.load(os.path.join(d, "gt_normals.npy"))).double()
    s = torch.linalg.det(T[:3, :3]).abs() ** (1 / 3)
    scene.gt_points = (pts @ T[:3, :3].T + T[:3, 3]).float()
    n = nrm @ (T[:3, :3] / s).T
    scene.gt_normals = (n / n.norm(dim=-1, keepdim=True)).float()
    scene.meta.update({"format": "synthetic", "scene_dir": os.path.abspath(d), "synthetic": dataclasses.asdict(params)})
    return scene
