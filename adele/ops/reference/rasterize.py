"""Slow, obviously-correct float64 torch reference of :func:`adele.ops.rasterize.rasterize` (tests only).

Conventions in docs/conventions.md (pixel (i, j) samples NDC ((2j+1)/W - 1, (2i+1)/H - 1), row 0 at y_ndc = -1,
clip space (x, y, z, w) with w = camera depth).

- :func:`rasterize_ref`: brute force over every (pixel, triangle) pair with exact float64 homogeneous
  barycentrics, z/w in [-1, 1] clipping, nearest depth wins, ties to the lower id. Also returns a mask of
  *ambiguous* pixels (a pixel centre within ``tie_px`` pixels of a candidate triangle's edge, or two covering
  triangles within ``tie_z`` in depth), where a float32 / fixed-point rasterizer may legitimately differ.
- :func:`barycentrics_ref`: differentiable (u, v, z/w) and (du/dX, du/dY, dv/dX, dv/dY) of given per-pixel
  triangles, the latter obtained by autograd w.r.t. the pixel position (an independent check of the analytic
  formulas).
"""

from __future__ import annotations

import torch


def _pixel_ndc(H, W, dtype=torch.float64, device="cpu"):
    fy = (2 * torch.arange(H, dtype=dtype, device=device) + 1) / H - 1
    fx = (2 * torch.arange(W, dtype=dtype, device=device) + 1) / W - 1
    return fy[:, None].expand(H, W), fx[None, :].expand(H, W)


def _batches(pos, tri, ranges):
    """Yield (b, pos_b [V,4] float64, tri ids (global) of this item)."""
    T = tri.shape[0]
    if pos.dim() == 3:
        for b in range(pos.shape[0]):
            yield b, pos[b].double(), torch.arange(T)
    else:
        for b, (s, c) in enumerate(ranges.cpu().tolist()):
            yield b, pos.double(), torch.arange(s, s + c)


def rasterize_ref(pos, tri, resolution, ranges=None, tie_px=1.0 / 256, tie_z=1e-6, chunk=64):
    """Returns (rast float64 [B,H,W,4] = (u, v, z/w, id+1) with nvdiffrast's clamping, ambiguous bool [B,H,W])."""
    H, W = resolution
    pos = pos.detach().cpu()
    tri = tri.detach().cpu().long()
    B = pos.shape[0] if pos.dim() == 3 else ranges.shape[0]
    fy, fx = _pixel_ndc(H, W)
    fx = fx.reshape(-1, 1)
    fy = fy.reshape(-1, 1)
    out = torch.zeros(B, H * W, 4, dtype=torch.float64)
    amb = torch.zeros(B, H * W, dtype=torch.bool)
    for b, P, ids in _batches(pos, tri, ranges):
        best_z = torch.full((H * W,), float("inf"), dtype=torch.float64)
        second_z = torch.full((H * W,), float("inf"), dtype=torch.float64)
        best = torch.full((H * W,), -1, dtype=torch.long)
        best_uv = torch.zeros(H * W, 2, dtype=torch.float64)
        near = torch.zeros(H * W, dtype=torch.bool)
        for c0 in range(0, len(ids), chunk):
            cid = ids[c0 : c0 + chunk]
            t = tri[cid]
            p = P[t]  # [n,3,4]
            x, y, z, w = p[..., 0][None], p[..., 1][None], p[..., 2][None], p[..., 3][None]  # [1,n,3]
            qx = x - fx[..., None] * w
            qy = y - fy[..., None] * w  # [P,n,3]
            a0 = qx[..., 1] * qy[..., 2] - qy[..., 1] * qx[..., 2]
            a1 = qx[..., 2] * qy[..., 0] - qy[..., 2] * qx[..., 0]
            a2 = qx[..., 0] * qy[..., 1] - qy[..., 0] * qx[..., 1]
            a = torch.stack([a0, a1, a2], -1)
            M = torch.stack([p[..., 0], p[..., 1], p[..., 3]], -2)  # [n,3(xyw),3(verts)]
            det = torch.linalg.det(M)[None]  # [1,n]
            inside = (a * det[..., None] >= 0).all(-1) & (det != 0)
            s = a.sum(-1)
            zw = (a * z).sum(-1) / (a * w).sum(-1)
            inside &= (zw >= -1) & (zw <= 1)
            # near-boundary test in pixel units (all w > 0 only)
            posw = (p[..., 3] > 0).all(-1)[None]
            sx = x / w * (W / 2)
            sy = y / w * (H / 2)  # [1,n,3] pixel coords relative to the centre (scale only matters)
            px = fx[..., None] * (W / 2)
            py = fy[..., None] * (H / 2)
            dmin = torch.full(a0.shape, float("inf"), dtype=torch.float64)
            for k in range(3):
                i, j = (k + 1) % 3, (k + 2) % 3
                ex, ey = sx[..., j] - sx[..., i], sy[..., j] - sy[..., i]
                L = torch.sqrt(ex * ex + ey * ey).clamp_min(1e-300)
                d = (ex * (py[..., 0] - sy[..., i]) - ey * (px[..., 0] - sx[..., i])) / L
                dmin = torch.minimum(dmin, d.abs())
            bmin = (a / s[..., None]).min(-1).values
            nb = torch.where(posw, dmin < tie_px, bmin.abs() < 1e-9) & (det != 0)
            near |= nb.any(-1)
            zc = torch.where(inside, zw, torch.full_like(zw, float("inf")))
            # nearest in this chunk (torch.min returns the first, i.e. lowest id, of equal minima)
            zk, k = zc.min(1)
            z2 = zc.topk(2, dim=1, largest=False).values[:, 1] if zc.shape[1] > 1 else torch.full_like(zk, float("inf"))
            better = zk < best_z  # earlier chunks (lower ids) win exact ties
            second_z = torch.where(better, torch.minimum(best_z, z2), torch.minimum(second_z, zk))
            best_z = torch.where(better, zk, best_z)
            best = torch.where(better, cid[k], best)
            ar = torch.arange(len(k))
            uv = torch.stack([a0[ar, k] / s[ar, k], a1[ar, k] / s[ar, k]], -1)
            best_uv = torch.where(better[:, None], uv, best_uv)
        hit = best >= 0
        u = best_uv[:, 0].clamp(0, 1)
        v = best_uv[:, 1].clamp(0, 1)
        suv = u + v
        u = torch.where(suv > 1, u / suv, u)
        v = torch.where(suv > 1, v / suv, v)
        out[b, :, 0] = torch.where(hit, u, 0.0)
        out[b, :, 1] = torch.where(hit, v, 0.0)
        out[b, :, 2] = torch.where(hit, best_z.clamp(-1, 1), 0.0)
        out[b, :, 3] = torch.where(hit, (best + 1).double(), 0.0)
        amb[b] = near | ((second_z - best_z).abs() < tie_z)
    return out.reshape(B, H, W, 4), amb.reshape(B, H, W)


def barycentrics_ref(pos, tri, tri_id, resolution):
    """Differentiable float64 (u, v, z/w) [B,H,W,3] and db [B,H,W,4] of the triangles ``tri_id`` [B,H,W] (>= 0; -1
    for none) at the pixel centres. ``pos`` [B,V,4] or [V,4] (then shared by all B). Unclamped."""
    H, W = resolution
    B = tri_id.shape[0]
    fy, fx = _pixel_ndc(H, W, device=pos.device)
    fx = fx[None].expand(B, H, W).clone().requires_grad_(True)
    fy = fy[None].expand(B, H, W).clone().requires_grad_(True)
    valid = tri_id >= 0
    t = tri.long()[tri_id.clamp_min(0)]  # [B,H,W,3]
    P = pos.double()
    if P.dim() == 2:
        p = P[t]
    else:
        p = torch.stack([P[b][t[b]] for b in range(B)])  # [B,H,W,3,4]
    x, y, z, w = p[..., 0], p[..., 1], p[..., 2], p[..., 3]
    qx = x - fx[..., None] * w
    qy = y - fy[..., None] * w
    a0 = qx[..., 1] * qy[..., 2] - qy[..., 1] * qx[..., 2]
    a1 = qx[..., 2] * qy[..., 0] - qy[..., 2] * qx[..., 0]
    a2 = qx[..., 0] * qy[..., 1] - qy[..., 0] * qx[..., 1]
    s = a0 + a1 + a2
    s = torch.where(valid, s, torch.ones_like(s))
    u = a0 / s
    v = a1 / s
    zw = (a0 * z[..., 0] + a1 * z[..., 1] + a2 * z[..., 2]) / (a0 * w[..., 0] + a1 * w[..., 1] + a2 * w[..., 2])
    zw = torch.where(valid, zw, torch.zeros_like(zw))
    du = torch.autograd.grad(u.sum(), (fx, fy), create_graph=True)
    dv = torch.autograd.grad(v.sum(), (fx, fy), create_graph=True)
    db = torch.stack([du[0] * (2 / W), du[1] * (2 / H), dv[0] * (2 / W), dv[1] * (2 / H)], -1)
    m = valid[..., None]
    uvz = torch.stack([u, v, zw], -1)
    return torch.where(m, uvz, torch.zeros_like(uvz)), torch.where(m, db, torch.zeros_like(db))
