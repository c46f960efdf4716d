"""Per-vertex diffuse albedo baked from the colour network (ADELE App., "NeRF Synthetic" protocol).

For a mesh vertex x with outward unit normal n (docs/conventions.md: SDF negative inside, normals
point to sdf > 0), the network colour c(x, d, n) is averaged over viewing directions d = -w for
``n_dirs`` directions w on the hemisphere around n, weighted by cos(w, n):

    albedo(x) = sum_k cos_k c(x, -w_k, n) / sum_k cos_k

The directions are a fixed spherical Fibonacci set on the unit hemisphere (deterministic), rotated into
each vertex's tangent frame, so the bake is reproducible.
"""

from __future__ import annotations

import math
from typing import Callable, Optional

import torch


def hemisphere_directions(n: int, dtype=torch.float32, device="cpu") -> torch.Tensor:
    """[n,3] unit vectors with z > 0 (Fibonacci lattice, uniform in solid angle)."""
    k = torch.arange(n, dtype=torch.float64) + 0.5
    z = 1.0 - k / n  # uniform in z on (0, 1] -> uniform in solid angle
    phi = k * math.pi * (3.0 - math.sqrt(5.0))
    r = torch.sqrt((1 - z * z).clamp_min(0))
    d = torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], -1)
    return d.to(dtype=dtype, device=device)


def tangent_frame(n: torch.Tensor):
    """Orthonormal (t, b) [P,3] each, perpendicular to unit normals ``n`` [P,3] (branch-free, Duff et al.)."""
    sign = torch.where(n[:, 2] >= 0, torch.ones_like(n[:, 2]), -torch.ones_like(n[:, 2]))
    a = -1.0 / (sign + n[:, 2])
    b = n[:, 0] * n[:, 1] * a
    t = torch.stack([1 + sign * n[:, 0] * n[:, 0] * a, sign * b, -sign * n[:, 0]], -1)
    bt = torch.stack([b, sign + n[:, 1] * n[:, 1] * a, -n[:, 1]], -1)
    return t, bt


@torch.no_grad()
def bake_albedo(verts: torch.Tensor, normals: torch.Tensor,
                color_fn: Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor],
                n_dirs: int = 32, chunk: int = 65536,
                point_fn: Optional[Callable[[torch.Tensor], torch.Tensor]] = None) -> torch.Tensor:
    """Cosine-weighted hemisphere average of ``color_fn`` per vertex.

    Args:
        verts: [V,3] float32 world positions.
        normals: [V,3] outward normals (normalised here; zero normals get +z).
        color_fn: ``(x [P,3], view_dir [P,3] unit, camera -> point, normal [P,3]) -> rgb [P,3]``; with
            ``point_fn``, its first argument is ``point_fn``'s features [P,C] instead of x.
        n_dirs: number of hemisphere directions (paper: 32).
        point_fn: optional ``x [P,3] -> features [P,C]``, evaluated once per vertex instead of once per
            (vertex, direction) (e.g. the SDF network's features, whose colour head alone depends on the
            direction).
    Returns:
        [V,3] float32 albedo in the colour network's range.
    """
    V = verts.shape[0]
    out = torch.zeros(V, 3, dtype=torch.float32, device=verts.device)
    if V == 0:
        return out
    nrm = normals.to(torch.float32)
    ln = nrm.norm(dim=-1, keepdim=True)
    nrm = torch.where(ln > 1e-12, nrm / ln.clamp_min(1e-12), torch.tensor([0.0, 0.0, 1.0], device=verts.device))
    local = hemisphere_directions(n_dirs, device=verts.device)  # [D,3]
    w = local[:, 2] / local[:, 2].sum()  # cosine weights
    per = max(1, chunk // n_dirs)
    for s in range(0, V, per):
        x = verts[s:s + per].to(torch.float32)
        n = nrm[s:s + per]
        t, b = tangent_frame(n)
        dirs = (local[None, :, 0:1] * t[:, None] + local[None, :, 1:2] * b[:, None]
                + local[None, :, 2:3] * n[:, None])  # [P,D,3] world, around n
        P, D = dirs.shape[:2]
        if point_fn is not None:
            x = point_fn(x)
        xx = x[:, None].expand(P, D, x.shape[-1]).reshape(-1, x.shape[-1])
        nn_ = n[:, None].expand(P, D, 3).reshape(-1, 3)
        rgb = color_fn(xx.contiguous(), (-dirs).reshape(-1, 3).contiguous(), nn_.contiguous()).reshape(P, D, 3)
        out[s:s + per] = (rgb.to(torch.float32) * w[None, :, None]).sum(1)
    return out


def bake_fields_albedo(fields, verts: torch.Tensor, normals: torch.Tensor, n_dirs: int = 32) -> torch.Tensor:
    """:func:`bake_albedo` of an :class:`adele.model.assembly.AdeleFields`' colour network at ``verts`` [V,3]
    with ``normals`` [V,3] -> [V,3]; the SDF network's features are computed once per point and only the
    colour head per direction: the values of ``bake_albedo(verts, normals, fields.shade)`` (bit-identical
    on the demo run's 19665 vertices) in about two thirds of the time (9.9-11.0 s instead of 15.0-18.3 s
    there, 32 directions, the shared 2-core CPU). UniSDF's colour head takes the position too, so it is
    baked through ``fields.shade``."""
    if getattr(fields, "unisdf", False):
        return bake_albedo(verts, normals, fields.shade, n_dirs=n_dirs)
    return bake_albedo(verts, normals, lambda feat, d, n: fields.color(feat, d, n), n_dirs=n_dirs,
                       point_fn=lambda x: fields.sdf_net(x)[1])
