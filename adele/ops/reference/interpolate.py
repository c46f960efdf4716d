"""Slow float64 torch reference of :func:`adele.ops.interpolate.interpolate` (tests only; docs/conventions.md).

:func:`interpolate_ref` interpolates the attributes at the barycentrics ``rast`` holds (u, v weight the
triangle's vertices 0 and 1, vertex 2 gets 1 - u - v) and, with ``diff_attrs``, their pixel derivatives from
``rast_db``; empty pixels (``rast[..., 3] == 0``) give zeros.
"""

from __future__ import annotations

import torch


def interpolate_ref(attr, rast, tri, rast_db=None, diff_attrs=None):
    """float64 interpolation: out [B,H,W,C], out_da [B,H,W,2*len(diff_attrs)] (or None)."""
    A = attr.double()
    B, H, Wd = rast.shape[:3]
    ids = torch.floor(rast[..., 3] + 0.5).long() - 1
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
