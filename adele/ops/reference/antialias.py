"""Slow float64 torch references of :mod:`adele.ops.antialias` (tests only; docs/conventions.md).

- :func:`topology_ref`: the opposite-vertex table of a triangle list, with Python dicts.
- :func:`antialias_ref`: nvdiffrast-style analytic antialiasing, the same method as the Warp op, vectorised over
  pixel pairs and differentiable w.r.t. ``color`` and ``pos`` through torch autograd.
"""

from __future__ import annotations

import torch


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
    ids = torch.floor(rast[..., 3] + 0.5).long() - 1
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
