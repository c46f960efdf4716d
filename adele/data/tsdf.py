"""TSDF fusion of per-view depth maps into a coarse mesh (paper App. B "Initialization": the paper
fuses VGGT depth predictions, keeping the 50 % most confident pixels, with a voxel size of 0.02; any
depth source works here, e.g. MVS depth maps), and zero-level-set extraction of regular grids.

Conventions (docs/conventions.md): OpenCV cameras, ``depth`` = camera-space z (> 0 in front), pixel
centres at +0.5, SDF negative inside / behind the observed surface.

Fusion (Curless & Levoy): every voxel centre ``X`` is projected into each view; with the depth ``D`` of
the pixel it falls into (nearest pixel) and its own camera depth ``z``, the signed distance along the
viewing ray is ``sdf = D - z`` (positive in free space in front of the surface). Observations with
``sdf >= -trunc`` update the running average of ``clamp(sdf / trunc, -1, 1)`` with weight 1; voxels
farther behind the surface are left unchanged (unobserved). Pixels with depth <= 0 or non-finite are
invalid; with a confidence map only the ``keep_fraction`` most confident valid pixels of each view are
used (per-view quantile).

Mesh extraction (:func:`grid_to_mesh`): marching tetrahedra (:func:`adele.ops.marching_tets`) on a
Kuhn (6 tets per cube) decomposition of the grid; cells with an unobserved corner are skipped, so the
surface ends where the observations end (the result is generally open).
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch

from ..cameras import Cameras

__all__ = ["TSDFVolume", "tsdf_fusion", "grid_tets", "grid_to_mesh", "load_depth_maps"]

log = logging.getLogger("adele.tsdf")

# Kuhn / Freudenthal decomposition of the unit cube into 6 tets along the main diagonal (corner bits
# x = 1, y = 2, z = 4); all six share the diagonal 0 -> 7 and are consistent across neighbouring cubes.
_KUHN = ((0, 1, 3, 7), (0, 1, 5, 7), (0, 2, 3, 7), (0, 2, 6, 7), (0, 4, 5, 7), (0, 4, 6, 7))


@dataclass
class TSDFVolume:
    """values [X,Y,Z] float32 in [-1, 1] (TSDF / trunc, positive in front of surfaces); weights
    [X,Y,Z] float32 (0 = unobserved); aabb [2,3] float64 (node-aligned: node (i,j,k) at
    ``lo + (i,j,k) * voxel``); voxel, trunc: world units."""

    values: torch.Tensor
    weights: torch.Tensor
    aabb: np.ndarray
    voxel: float
    trunc: float

    def mesh(self, min_weight: float = 1.0):
        """(verts [V,3] float64, faces [F,3] int64) of the zero level set (observed cells only)."""
        return grid_to_mesh(self.values, self.aabb, valid=self.weights >= min_weight)


def tsdf_fusion(depths, cameras: Cameras, aabb=None, voxel_size: float = 0.02, trunc: Optional[float] = None,
                confidence=None, keep_fraction: float = 0.5, max_voxels: int = 64_000_000) -> TSDFVolume:
    """Fuse depth maps into a TSDF volume (module docstring).

    Args:
        depths: [N,h,w] float depth maps (camera z, world units); 0 / NaN = invalid. They may be at a
            different resolution than ``cameras`` (intrinsics are rescaled to h x w).
        cameras: N cameras (OpenCV c2w, K for ``cameras.width x cameras.height``).
        aabb: [2,3] volume box; default: the bounding box of the back-projected valid pixels.
        voxel_size: voxel edge (paper 0.02 in normalised scene units).
        trunc: truncation distance (default 3 voxels).
        confidence: optional [N,h,w] confidences (larger = better).
        keep_fraction: share of the most confident valid pixels kept per view (paper 0.5).
    """
    D = torch.as_tensor(np.asarray(depths) if not isinstance(depths, torch.Tensor) else depths).double().cpu()
    if D.dim() != 3 or D.shape[0] != len(cameras):
        raise ValueError(f"depths: expected [N,h,w] with N = {len(cameras)} cameras, got {list(D.shape)}")
    N, h, w = D.shape
    valid = torch.isfinite(D) & (D > 0)
    if confidence is not None:
        C = torch.as_tensor(np.asarray(confidence) if not isinstance(confidence, torch.Tensor) else confidence).double().cpu()
        if C.shape != D.shape:
            raise ValueError(f"confidence: expected shape {list(D.shape)}, got {list(C.shape)}")
        if not 0 < keep_fraction <= 1:
            raise ValueError(f"keep_fraction must lie in (0, 1], got {keep_fraction}")
        for i in range(N):
            c = C[i][valid[i]]
            if c.numel():
                thr = torch.quantile(c, 1.0 - keep_fraction) if keep_fraction < 1 else c.min()
                valid[i] &= C[i] >= thr
    D = torch.where(valid, D, torch.zeros_like(D))
    c2w = cameras.c2w.double().cpu()
    K = cameras.K.double().cpu().clone()
    K[:, 0] *= w / cameras.width  # intrinsics for the depth-map resolution (pixel-edge anchored)
    K[:, 1] *= h / cameras.height
    if aabb is None:
        pts = []
        vv, uu = torch.meshgrid(torch.arange(h, dtype=torch.float64) + 0.5, torch.arange(w, dtype=torch.float64) + 0.5,
                                indexing="ij")
        for i in range(N):
            m = valid[i]
            if not m.any():
                continue
            z = D[i][m]
            xc = torch.stack([(uu[m] - K[i, 0, 2]) / K[i, 0, 0] * z, (vv[m] - K[i, 1, 2]) / K[i, 1, 1] * z, z], -1)
            pts.append(xc @ c2w[i, :3, :3].T + c2w[i, :3, 3])
        if not pts:
            raise ValueError("tsdf_fusion: no valid depth pixel in any view")
        P = torch.cat(pts)
        aabb = np.stack([P.min(0).values.numpy(), P.max(0).values.numpy()])
    aabb = np.asarray(aabb, dtype=np.float64).reshape(2, 3)
    trunc = float(trunc) if trunc is not None else 3.0 * voxel_size
    lo = aabb[0] - trunc
    dims = np.maximum(np.ceil((aabb[1] + trunc - lo) / voxel_size).astype(np.int64) + 1, 2)
    if int(np.prod(dims)) > max_voxels:
        raise ValueError(f"tsdf_fusion: {tuple(dims)} voxels exceed max_voxels={max_voxels}; raise voxel_size")
    box = np.stack([lo, lo + (dims - 1) * voxel_size])
    ax = [torch.from_numpy(lo[d] + np.arange(dims[d]) * voxel_size) for d in range(3)]
    X = torch.stack(torch.meshgrid(*ax, indexing="ij"), -1).reshape(-1, 3)  # [M,3]
    tsdf = torch.zeros(X.shape[0], dtype=torch.float64)
    wsum = torch.zeros(X.shape[0], dtype=torch.float64)
    for i in range(N):
        R, t = c2w[i, :3, :3], c2w[i, :3, 3]
        Xc = (X - t) @ R  # world -> camera (R^T (X - t))
        z = Xc[:, 2]
        front = z > 1e-6
        u = K[i, 0, 0] * Xc[:, 0] / z.clamp_min(1e-6) + K[i, 0, 1] * Xc[:, 1] / z.clamp_min(1e-6) + K[i, 0, 2]
        v = K[i, 1, 1] * Xc[:, 1] / z.clamp_min(1e-6) + K[i, 1, 2]
        col, row = torch.floor(u).long(), torch.floor(v).long()
        inside = front & (col >= 0) & (col < w) & (row >= 0) & (row < h)
        idx = torch.nonzero(inside).squeeze(1)
        d = D[i][row[idx], col[idx]]
        ok = d > 0
        idx, d = idx[ok], d[ok]
        sdf = d - z[idx]
        upd = sdf >= -trunc
        idx, sdf = idx[upd], sdf[upd]
        val = (sdf / trunc).clamp(-1.0, 1.0)
        tsdf[idx] = (tsdf[idx] * wsum[idx] + val) / (wsum[idx] + 1.0)
        wsum[idx] += 1.0
    shape = tuple(int(x) for x in dims)
    log.info("TSDF fusion: %d views into %s voxels of %.4g, %.1f%% observed", N, shape, voxel_size,
             100.0 * float((wsum > 0).double().mean()))
    return TSDFVolume(tsdf.reshape(shape).float(), wsum.reshape(shape).float(), box, float(voxel_size), trunc)


def grid_tets(shape) -> torch.Tensor:
    """Kuhn decomposition of a node grid of ``shape`` (X, Y, Z) into tets: int64 [6 (X-1)(Y-1)(Z-1), 4]
    node ids (flattening of ``[i, j, k]`` with k fastest); orientation not normalised."""
    X, Y, Z = (int(s) for s in shape)
    i, j, k = torch.meshgrid(torch.arange(X - 1), torch.arange(Y - 1), torch.arange(Z - 1), indexing="ij")
    base = (i * Y + j) * Z + k  # [X-1,Y-1,Z-1]
    corner = torch.tensor([((c & 1) * Y + ((c >> 1) & 1)) * Z + ((c >> 2) & 1) for c in range(8)])
    ids = base.reshape(-1, 1) + corner[None]  # [C,8]
    kuhn = torch.tensor(_KUHN)
    return ids[:, kuhn].reshape(-1, 4)


def grid_to_mesh(values, aabb, valid=None):
    """Zero level set of a node-aligned scalar grid (negative inside) by marching tets.

    values: [X,Y,Z] float (node (i,j,k) at ``lo + (i,j,k) (hi - lo) / (shape - 1)``); aabb: [2,3];
    valid: optional bool [X,Y,Z], tets with an invalid corner are skipped. Returns (verts [V,3]
    float64, faces [F,3] int64), faces wound outward (towards positive values)."""
    from ..ops.marching_tets import marching_tets, orient_tets

    vals = torch.as_tensor(np.asarray(values) if not isinstance(values, torch.Tensor) else values).double().cpu()
    if vals.dim() != 3 or min(vals.shape) < 2:
        raise ValueError(f"values: expected [X,Y,Z] with every size >= 2, got {list(vals.shape)}")
    aabb = np.asarray(aabb, dtype=np.float64).reshape(2, 3)
    shape = vals.shape
    ax = [torch.linspace(float(aabb[0, d]), float(aabb[1, d]), shape[d], dtype=torch.float64) for d in range(3)]
    P = torch.stack(torch.meshgrid(*ax, indexing="ij"), -1).reshape(-1, 3)
    tets = grid_tets(shape)
    s = vals.reshape(-1)
    # only tets that can produce a face (mixed signs), and only fully observed ones
    st = s[tets]
    keep = (st < 0).any(1) & (st >= 0).any(1)
    if valid is not None:
        valid_v = torch.as_tensor(np.asarray(valid) if not isinstance(valid, torch.Tensor) else valid).reshape(-1).bool()
        keep &= valid_v[tets].all(1)
    tets = tets[keep]
    if tets.shape[0] == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    used, inv = torch.unique(tets.reshape(-1), return_inverse=True)
    tets = inv.reshape(-1, 4)
    Pu = P[used].contiguous()
    tets = orient_tets(Pu, tets).to(torch.int32).contiguous()
    m = marching_tets(Pu, tets, s[used].contiguous())
    return m.verts.detach().numpy(), m.faces.long().numpy()


def load_depth_maps(directory: str, names):
    """Depth maps ``<directory>/<name>.npy`` (float [h,w], camera z in the dataset's units; 0 = invalid)
    and optional confidences ``<name>_conf.npy`` for the views ``names``. Returns (depth [N,h,w]
    float32, confidence [N,h,w] or None). Missing files raise FileNotFoundError naming the path."""
    ds, cs = [], []
    for n in names:
        p = os.path.join(directory, f"{n}.npy")
        if not os.path.isfile(p):
            raise FileNotFoundError(f"depth map not found: {p}")
        ds.append(np.load(p).astype(np.float32))
        pc = os.path.join(directory, f"{n}_conf.npy")
        cs.append(np.load(pc).astype(np.float32) if os.path.isfile(pc) else None)
    shapes = {d.shape for d in ds}
    if len(shapes) != 1:
        raise ValueError(f"depth maps in {directory} have different sizes {sorted(shapes)}")
    conf = None
    if all(c is not None for c in cs):
        conf = np.stack(cs)
        if conf.shape != (len(ds),) + ds[0].shape:
            raise ValueError(f"confidence maps in {directory} do not match the depth maps' size")
    return np.stack(ds), conf
