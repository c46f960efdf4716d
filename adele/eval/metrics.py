"""Image and geometry metrics: PSNR, mipnerf-style SSIM, Chamfer accuracy/completeness and F-score.

Images are float arrays/tensors [H,W,C] (or [B,H,W,C]) with values in [0, max_val] (row 0 = top,
docs/conventions.md). Point sets are [P,3] in any consistent unit (normalised scene units for the
synthetic scene, millimetres for DTU). Everything here runs on CPU (numpy / scipy / torch) and is
deterministic given a ``seed``; the image metrics also run on the GPU for CUDA tensors.

:func:`batch_psnr` is the training log's PSNR (both branches' steps): a device tensor, no host read.
"""

from __future__ import annotations

import math
from typing import Optional

import numpy as np
import torch


def _as_tensor(x, device="cpu") -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x.detach().to(device, torch.float64)
    return torch.as_tensor(np.asarray(x), dtype=torch.float64, device=device)


def _pair(a, b):
    """Both images as float64 tensors on one device: a CUDA one if either is a CUDA tensor (the image
    metrics of a paper-scale evaluation then run on the GPU), else the CPU."""
    dev = next((t.device for t in (a, b) if isinstance(t, torch.Tensor) and t.device.type == "cuda"), "cpu")
    return _as_tensor(a, dev), _as_tensor(b, dev)


def mse(a, b, mask=None) -> float:
    """Mean squared error of two images [..., C]; ``mask`` [...] (bool/float) restricts the mean. The
    metrics here compute in float64, on the GPU when an input is a CUDA tensor (:func:`_pair`)."""
    a, b = _pair(a, b)
    if a.shape != b.shape:
        raise ValueError(f"mse: image shapes differ: {tuple(a.shape)} vs {tuple(b.shape)}")
    d = (a - b) ** 2
    if mask is None:
        return float(d.mean())
    m = _as_tensor(mask, d.device)
    while m.dim() < d.dim():
        m = m.unsqueeze(-1)
    m = m.expand_as(d)
    return float((d * m).sum() / m.sum().clamp_min(1e-12))


def psnr(a, b, max_val: float = 1.0, mask=None) -> float:
    """Peak signal-to-noise ratio in dB of images [...,C] in [0, max_val]. Identical images -> ``inf``."""
    m = mse(a, b, mask)
    if m <= 0.0:
        return math.inf
    return float(10.0 * math.log10(max_val**2 / m))


def mean_psnr(values) -> float:
    """Mean of per-image PSNRs (inf entries -- identical images -- are kept; all-inf -> inf)."""
    values = list(values)
    if not values:
        return float("nan")
    return float(np.mean(values))


def _gauss_filter(size: int, sigma: float) -> torch.Tensor:
    hw = size // 2
    shift = (2 * hw - size + 1) / 2
    x = (torch.arange(size, dtype=torch.float64) - hw + shift) / sigma
    f = torch.exp(-0.5 * x * x)
    return f / f.sum()


def ssim(a, b, max_val: float = 1.0, filter_size: int = 11, filter_sigma: float = 1.5,
         k1: float = 0.01, k2: float = 0.03) -> float:
    """Structural similarity as in mip-NeRF (Gaussian window ``filter_size`` taps, sigma 1.5, valid
    convolution, per-channel, averaged over the map). ``a``, ``b`` [H,W,C] or [H,W]; identical -> 1."""
    a, b = _pair(a, b)
    if a.shape != b.shape:
        raise ValueError(f"ssim: image shapes differ: {tuple(a.shape)} vs {tuple(b.shape)}")
    if a.dim() == 2:
        a, b = a[..., None], b[..., None]
    if a.dim() != 3:
        raise ValueError(f"ssim: expected [H,W,C] images, got shape {tuple(a.shape)}")
    H, W, C = a.shape
    if H < filter_size or W < filter_size:
        raise ValueError(f"ssim: image {H}x{W} smaller than the {filter_size}-tap window")
    f = _gauss_filter(filter_size, filter_sigma).to(a.device)
    fy = f.view(1, 1, -1, 1).repeat(C, 1, 1, 1)
    fx = f.view(1, 1, 1, -1).repeat(C, 1, 1, 1)

    def filt(z):  # z [H,W,C] -> [C,H',W'] valid separable Gaussian blur
        z = z.permute(2, 0, 1)[None]
        z = torch.nn.functional.conv2d(z, fy, groups=C)
        z = torch.nn.functional.conv2d(z, fx, groups=C)
        return z[0]

    mu0, mu1 = filt(a), filt(b)
    mu00, mu11, mu01 = mu0 * mu0, mu1 * mu1, mu0 * mu1
    s00 = (filt(a * a) - mu00).clamp_min(0.0)
    s11 = (filt(b * b) - mu11).clamp_min(0.0)
    s01 = filt(a * b) - mu01
    s01 = torch.sign(s01) * torch.minimum(torch.sqrt(s00 * s11), s01.abs())
    c1, c2 = (k1 * max_val) ** 2, (k2 * max_val) ** 2
    num = (2 * mu01 + c1) * (2 * s01 + c2)
    den = (mu00 + mu11 + c1) * (s00 + s11 + c2)
    return float((num / den).mean())


# ------------------------------------------------------------------------------------------ geometry


def triangle_areas(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Areas [F] of triangles ``faces`` [F,3] (int) over ``verts`` [V,3]."""
    v = np.asarray(verts, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if len(f) == 0:
        return np.zeros(0)
    e1 = v[f[:, 1]] - v[f[:, 0]]
    e2 = v[f[:, 2]] - v[f[:, 0]]
    return 0.5 * np.linalg.norm(np.cross(e1, e2), axis=1)


def sample_mesh(verts, faces, n: int, seed: int = 0, return_faces: bool = False):
    """``n`` points [n,3] (float64) sampled uniformly by area on a triangle mesh.

    Deterministic for a given ``seed``. An empty or zero-area mesh raises ``ValueError``."""
    v = np.asarray(verts, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    area = triangle_areas(v, f)
    total = area.sum()
    if len(f) == 0 or not np.isfinite(total) or total <= 0:
        raise ValueError("sample_mesh: the mesh has no faces (or zero total area); nothing to sample")
    rng = np.random.default_rng(seed)
    fi = rng.choice(len(f), size=n, p=area / total)
    r1 = np.sqrt(rng.random(n))
    r2 = rng.random(n)
    a, b, c = v[f[fi, 0]], v[f[fi, 1]], v[f[fi, 2]]
    p = (1 - r1)[:, None] * a + (r1 * (1 - r2))[:, None] * b + (r1 * r2)[:, None] * c
    return (p, fi) if return_faces else p


def sample_mesh_density(verts, faces, density: float, seed: int = 0) -> np.ndarray:
    """Points on the mesh with about one sample per ``density``^2 area units (DTU: 0.2 mm), at least
    the vertices themselves. Returns [P,3] float64."""
    v = np.asarray(verts, dtype=np.float64)
    area = triangle_areas(v, faces).sum()
    n = int(math.ceil(area / (density * density)))
    pts = [v]
    if n > 0:
        pts.append(sample_mesh(v, faces, n, seed=seed))
    return np.concatenate(pts, 0)


def nn_distance(src, dst, workers: int = -1) -> np.ndarray:
    """Distance [len(src)] from every point of ``src`` [P,3] to its nearest neighbour in ``dst`` [Q,3]
    (exact; ``workers`` query threads, -1 = all cores).

    The tree splits at the midpoint of each cell's bounding box (``balanced_tree=False``) without
    shrinking cells to their points (``compact_nodes=False``). With scipy's defaults, querying points
    far from a surface-like ``dst`` (the GT points against the samples of a poor early mesh: 200k of each,
    a 30-iteration demo run) took 45 s on one core here; with these settings 0.6 s per 20k instead of 5 s,
    and the same time (~0.04 s per 20k) when the sets are close."""
    from scipy.spatial import cKDTree

    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if len(dst) == 0:
        return np.full(len(src), np.inf)
    d, _ = cKDTree(dst, balanced_tree=False, compact_nodes=False).query(src, k=1, workers=workers)
    return d


def chamfer(pred_points, gt_points, threshold: float = 0.01, max_dist: Optional[float] = None) -> dict:
    """Chamfer metrics between point sets [P,3] and [Q,3].

    accuracy = mean distance pred -> gt, completeness = mean distance gt -> pred,
    chamfer = (accuracy + completeness) / 2; precision / recall = share of pred / gt points within
    ``threshold``; f_score = 2 P R / (P + R). ``max_dist`` (DTU: 20 mm) clips distances before the means
    (outlier cut-off, the DTU protocol discards larger distances from the mean instead, see
    :mod:`adele.eval.dtu`)."""
    d_acc = nn_distance(pred_points, gt_points)
    d_comp = nn_distance(gt_points, pred_points)
    if max_dist is not None:
        d_acc = np.minimum(d_acc, max_dist)
        d_comp = np.minimum(d_comp, max_dist)
    acc = float(d_acc.mean()) if len(d_acc) else math.inf
    comp = float(d_comp.mean()) if len(d_comp) else math.inf
    prec = float((d_acc < threshold).mean()) if len(d_acc) else 0.0
    rec = float((d_comp < threshold).mean()) if len(d_comp) else 0.0
    f = 2 * prec * rec / (prec + rec) if prec + rec > 0 else 0.0
    return {
        "chamfer": 0.5 * (acc + comp),
        "accuracy": acc,
        "completeness": comp,
        "precision": prec,
        "recall": rec,
        "f_score": float(f),
        "threshold": float(threshold),
    }


def mesh_chamfer(verts, faces, gt_points, n_samples: int = 200_000, threshold: float = 0.01,
                 seed: int = 0) -> dict:
    """:func:`chamfer` of ``n_samples`` area-uniform samples of a mesh against GT points [Q,3].
    An empty mesh gives inf distances and zero F-score (not an exception), so a failed run still
    writes a metrics file."""
    if len(faces) == 0:
        return {"chamfer": math.inf, "accuracy": math.inf, "completeness": math.inf, "precision": 0.0,
                "recall": 0.0, "f_score": 0.0, "threshold": float(threshold)}
    pts = sample_mesh(verts, faces, n_samples, seed=seed)
    return chamfer(pts, gt_points, threshold=threshold)


@torch.no_grad()
def batch_psnr(rgb: torch.Tensor, gt: torch.Tensor, groups: int = 1) -> torch.Tensor:
    """PSNR (dB) of ``rgb`` against ``gt`` over all their pixels, a detached 0-d device tensor (no host read).
    ``groups > 1``: the leading dimension holds that many equal groups (the micro-batches of a pass), and the
    result is the mean of their PSNRs, as if each had been rendered alone."""
    se = (rgb - gt) ** 2
    mse = se.reshape(int(groups), -1).mean(1) if groups > 1 else se.mean()
    return (-10 * torch.log10(mse.clamp_min(1e-12))).mean()
