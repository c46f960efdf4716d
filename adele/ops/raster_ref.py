"""Slow, obviously-correct float64 torch references for the rasterization stack (tests only).

Mirrors :mod:`adele.ops.rasterize`, :mod:`adele.ops.interpolate` and :mod:`adele.ops.antialias`;
conventions in docs/conventions.md (pixel (i, j) samples NDC ((2j+1)/W - 1, (2i+1)/H - 1), row 0 at y_ndc = -1,
clip space (x, y, z, w) with w = camera depth).

- :func:`rasterize_ref`: brute force over every (pixel, triangle) pair with exact float64 homogeneous
  barycentrics, z/w in [-1, 1] clipping, nearest depth wins, ties to the lower id. Also returns a mask of
  *ambiguous* pixels (a pixel centre within ``tie_px`` pixels of a candidate triangle's edge, or two covering
  triangles within ``tie_z`` in depth), where a float32 / fixed-point rasterizer may legitimately differ.
- :func:`barycentrics_ref`: differentiable (u, v, z/w) and (du/dX, du/dY, dv/dX, dv/dY) of given per-pixel
  triangles, the latter obtained by autograd w.r.t. the pixel position (an independent check of the analytic
  formulas).
- :func:`interpolate_ref`, :func:`antialias_ref`, :func:`topology_ref`.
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


def interpolate_ref(attr, rast, tri, rast_db=None, diff_attrs=None):
    """float64 interpolation: out [B,H,W,C], out_da [B,H,W,2*len(diff_attrs)] (or None)."""
    A = attr.double()
    B, H, Wd = rast.shape[:3]
    ids = rast[..., 3].round().long() - 1
    valid = ids >= 0
    t = tri.long()[ids.clamp_min(0)]  # [B,H,W,3]
    if A.dim() == 2:
        a = A[t]  # [B,H,W,3,C]
    else:
        Ab = A.expand(B, -1, -1) if A.shape[0] == 1 else A
        a = torch.stack([Ab[b][t[b]] for b in range(B)])
    u = rast[..., 0:1].double()
    v = rast[..., 1:2].double()
    out = u * a[..., 0, :] + v * a[..., 1, :] + (1 - u - v) * a[..., 2, :]
    out = torch.where(valid[..., None], out, torch.zeros_like(out))
    out_da = None
    if diff_attrs is not None:
        idx = list(range(a.shape[-1])) if diff_attrs == "all" else list(diff_attrs)
        db = rast_db.double()
        d0 = a[..., 0, idx] - a[..., 2, idx]
        d1 = a[..., 1, idx] - a[..., 2, idx]
        dX = d0 * db[..., 0:1] + d1 * db[..., 2:3]
        dY = d0 * db[..., 1:2] + d1 * db[..., 3:4]
        out_da = torch.stack([dX, dY], -1).reshape(B, H, Wd, 2 * len(idx))
        out_da = torch.where(valid[..., None], out_da, torch.zeros_like(out_da))
    return out, out_da


def topology_ref(tri):
    """opp [T,3] int64: vertex opposite edge k (tri[t,k+1] - tri[t,k+2]) in the unique other triangle sharing that
    edge, -1 for boundary / non-manifold edges and degenerate triangles."""
    tl = tri.detach().cpu().long().tolist()
    edges = {}
    for t, (a, b, c) in enumerate(tl):
        if a == b or b == c or c == a:
            continue
        for k, (i, j, o) in enumerate(((b, c, a), (c, a, b), (a, b, c))):
            edges.setdefault((min(i, j), max(i, j)), []).append((t, o))
    opp = torch.full((len(tl), 3), -1, dtype=torch.long)
    for t, (a, b, c) in enumerate(tl):
        if a == b or b == c or c == a:
            continue
        for k, (i, j) in enumerate(((b, c), (c, a), (a, b))):
            lst = edges[(min(i, j), max(i, j))]
            others = [o for (tt, o) in lst if tt != t]
            if len(lst) == 2 and len(others) == 1:
                opp[t, k] = others[0]
    return opp


def antialias_ref(color, rast, pos, tri, opp, pos_gradient_boost=1.0):
    """float64 nvdiffrast-style analytic antialiasing (same method as :mod:`adele.ops.antialias`, vectorised
    over pixel pairs): differentiable w.r.t. ``color`` and ``pos`` through torch autograd."""
    C = color.double()
    B, H, W, _ = C.shape
    P = pos.double()
    if pos_gradient_boost != 1.0:
        P = P.detach() + (P - P.detach()) * pos_gradient_boost
    if P.dim() == 2:
        P = P[None].expand(B, -1, -1)
    ids = rast[..., 3].round().long() - 1
    zz = rast[..., 2].double()
    tri = tri.long()
    opp = opp.long()
    out = C.clone()
    contrib = []
    for d in (0, 1):
        if d == 0:
            sl0 = (slice(None), slice(None), slice(0, W - 1))
            sl1 = (slice(None), slice(None), slice(1, W))
        else:
            sl0 = (slice(None), slice(0, H - 1), slice(None))
            sl1 = (slice(None), slice(1, H), slice(None))
        bb, yy, xx = torch.meshgrid(torch.arange(B), torch.arange(H), torch.arange(W), indexing="ij")
        b0, y0, x0 = bb[sl0].reshape(-1), yy[sl0].reshape(-1), xx[sl0].reshape(-1)
        t0, t1 = ids[sl0].reshape(-1), ids[sl1].reshape(-1)
        z0, z1 = zz[sl0].reshape(-1), zz[sl1].reshape(-1)
        m = t0 != t1
        b0, y0, x0, t0, t1, z0, z1 = (q[m] for q in (b0, y0, x0, t0, t1, z0, z1))
        use1 = (t0 < 0) | ((t1 >= 0) & ~(z0 < z1))
        tsel = torch.where(use1, t1, t0)
        ds = torch.where(use1, -1.0, 1.0).double()
        cx = x0 + torch.where(use1 & (d == 0), 1, 0)
        cy = y0 + torch.where(use1 & (d == 1), 1, 0)
        vi = tri[tsel]  # [n,3]
        pv = P[b0[:, None], vi]  # [n,3,4]
        ok = (pv[..., 3] > 0).all(-1)
        ov = opp[tsel]
        po = P[b0[:, None], ov.clamp_min(0)]
        # silhouette: homogeneous orientation of (a, b, opposite) agrees with (a, b, own vertex)
        sil = []
        for k in range(3):
            i, j = (k + 1) % 3, (k + 2) % 3
            Mo = torch.stack([pv[:, i, [0, 1, 3]], pv[:, j, [0, 1, 3]], po[:, k, [0, 1, 3]]], -1)
            Ms = torch.stack([pv[:, i, [0, 1, 3]], pv[:, j, [0, 1, 3]], pv[:, k, [0, 1, 3]]], -1)
            do, dsn = torch.linalg.det(Mo.detach()), torch.linalg.det(Ms.detach())
            sil.append((ov[:, k] < 0) | ((do >= 0) == (dsn >= 0)))
        sil = torch.stack(sil, -1)
        # pixel coordinates relative to the chosen pixel centre
        sx = pv[..., 0] / pv[..., 3] * (W / 2) - (cx.double()[:, None] + 0.5 - W / 2)
        sy = pv[..., 1] / pv[..., 3] * (H / 2) - (cy.double()[:, None] + 0.5 - H / 2)
        if d == 1:
            sx, sy = sy, sx
        best = torch.full((len(tsel),), -float("inf"), dtype=torch.float64)
        bk = torch.full((len(tsel),), -1, dtype=torch.long)
        tk = []
        for k in range(3):
            i, j = (k + 1) % 3, (k + 2) % 3
            cr = (sy[:, i] < 0) != (sy[:, j] < 0)
            D = torch.where(cr, sy[:, j] - sy[:, i], torch.ones_like(sy[:, i]))
            xc = (sx[:, i] * sy[:, j] - sx[:, j] * sy[:, i]) / D
            tval = ds * xc
            tk.append(tval)
            upd = cr & (tval.detach() > best)
            best = torch.where(upd, tval.detach(), best)
            bk = torch.where(upd, torch.full_like(bk, k), bk)
        tk = torch.stack(tk, -1)
        has = bk >= 0
        bkc = bk.clamp_min(0)
        i_, j_ = (bkc + 1) % 3, (bkc + 2) % 3
        ar = torch.arange(len(tsel))
        edx = (sx[ar, j_] - sx[ar, i_]).detach()
        edy = (sy[ar, j_] - sy[ar, i_]).detach()
        dc = tk[ar, bkc]
        good = ok & has & sil[ar, bkc] & (edy.abs() >= edx.abs()) & (dc.detach() > -0.0625) & (dc.detach() < 1.0625)
        alpha = ds * (0.5 - dc.clamp(0.0, 1.0))
        alpha = torch.where(good, alpha, torch.zeros_like(alpha))
        p0 = (b0, y0, x0)
        p1 = (b0, y0 + d, x0 + (1 - d))
        dcol = C[p1] - C[p0]
        recv0 = alpha > 0
        rb = b0
        ry = torch.where(recv0, y0, y0 + d)
        rx = torch.where(recv0, x0, x0 + (1 - d))
        contrib.append(((rb, ry, rx), alpha[:, None] * dcol))
    for idx, val in contrib:
        out = out.index_put(idx, val, accumulate=True)
    return out
