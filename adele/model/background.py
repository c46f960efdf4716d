"""Environment (background) model for large scenes (paper App. B "Initial SDF", last paragraph).

Explicit geometry lives only inside the region of interest (ROI); everything a ray sees after leaving it
is an environment map: the unit view direction ``d`` (world space, docs/conventions.md: camera ->
scene) is mapped to ``[0,1]^2`` by spherical coordinates (:func:`sphere_uv`), encoded by a 2-D
multi-resolution hash grid (:class:`HashGrid2D`: paper 12 levels, resolution 16..338, 2 features per
level) and decoded by a one-hidden-layer MLP (64 units) to RGB in [0, 1] (:class:`EnvironmentMap`).

The mesh branch uses it for pixels whose ray does not hit the mesh; the volumetric branch composites it
behind the last sample (``rgb + (1 - opacity) * env(d)``).

Spherical mapping (:func:`sphere_uv`), with ``up`` the polar axis (default world +z) and two fixed
orthonormal axes ``e1, e2`` completing it (``e1, e2, up`` right-handed):
``u = (atan2(d.e2, d.e1) / (2 pi) + 0.5)`` (azimuth; seam at u = 0 / 1 in the ``-e1`` direction),
``v = acos(d.up) / pi`` (v = 0 looking straight up, 1 straight down). The hash grid is not periodic in
u, so the colour may jump slightly across the seam (as in the paper's formulation).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from ..ops.reference.hashgrid import PRIMES, per_level_scale_from_resolutions
from .fields import rgb_activation

__all__ = ["sphere_uv", "uv_to_direction", "HashGrid2D", "EnvironmentMap"]


def _frame(up, dtype, device):
    up = torch.as_tensor(up, dtype=dtype, device=device)
    up = up / up.norm()
    ref = torch.tensor([1.0, 0.0, 0.0], dtype=dtype, device=device)
    if float(torch.abs((ref * up).sum())) > 0.9:
        ref = torch.tensor([0.0, 1.0, 0.0], dtype=dtype, device=device)
    e1 = ref - (ref * up).sum() * up
    e1 = e1 / e1.norm()
    e2 = torch.linalg.cross(up, e1)
    return e1, e2, up


def sphere_uv(d: torch.Tensor, up=(0.0, 0.0, 1.0)) -> torch.Tensor:
    """Unit directions ``d`` [..., 3] -> spherical coordinates ``uv`` [..., 2] in [0,1]^2 (module
    docstring). ``d`` need not be normalised (it is, here). Differentiable except at the poles."""
    e1, e2, ez = _frame(up, d.dtype, d.device)
    dn = d / d.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    x, y, z = (dn * e1).sum(-1), (dn * e2).sum(-1), (dn * ez).sum(-1)
    u = torch.atan2(y, x) / (2.0 * math.pi) + 0.5
    v = torch.acos(z.clamp(-1.0 + 1e-7, 1.0 - 1e-7)) / math.pi
    return torch.stack([u, v], -1)


def uv_to_direction(uv: torch.Tensor, up=(0.0, 0.0, 1.0)) -> torch.Tensor:
    """Inverse of :func:`sphere_uv`: uv [..., 2] -> unit directions [..., 3]."""
    e1, e2, ez = _frame(up, uv.dtype, uv.device)
    phi = (uv[..., 0] - 0.5) * 2.0 * math.pi
    theta = uv[..., 1] * math.pi
    s = torch.sin(theta)
    return (s * torch.cos(phi))[..., None] * e1 + (s * torch.sin(phi))[..., None] * e2 + torch.cos(theta)[..., None] * ez


class HashGrid2D(nn.Module):
    """2-D multi-resolution hash encoding (tcnn's GridEncoding semantics in two dimensions), pure torch.

    Level ``l`` has scale ``s_l = base * b^l - 1`` (``b`` from ``max_resolution``, as
    :func:`adele.ops.reference.hashgrid.grid_levels`), ``res_l = ceil(s_l) + 1`` vertices per axis, table rows
    ``min(next_multiple_of_8(res_l^2), T)``; dense indexing ``c_x + c_y res_l`` when ``res_l^2 <= T``,
    else the spatial hash ``(c_x * 1 XOR c_y * 2654435761) mod T``. ``pos = u * s_l + 0.5``, bilinear
    weights. With the paper's settings (12 levels, 16..338, T = 2^19) every level is dense.

    ``forward(uv [..., 2] in [0,1]) -> [..., L*F]`` (level-major columns), differentiable w.r.t. the
    table (and uv). Parameters ``table`` [rows, F], initialised U(-1e-4, 1e-4).
    """

    def __init__(self, n_levels: int = 12, n_features_per_level: int = 2, log2_hashmap_size: int = 19,
                 base_resolution: int = 16, max_resolution: int = 338, init_range: float = 1e-4):
        super().__init__()
        self.n_levels, self.n_features_per_level = int(n_levels), int(n_features_per_level)
        self.log2_hashmap_size = int(log2_hashmap_size)
        self.base_resolution, self.max_resolution = int(base_resolution), int(max_resolution)
        b = per_level_scale_from_resolutions(base_resolution, max_resolution, n_levels)
        T = 1 << self.log2_hashmap_size
        log2_b = np.log2(np.float32(b))
        scales, res, sizes, offs, dense = [], [], [], [], []
        off = 0
        for lv in range(self.n_levels):
            s = float(np.float32(np.exp2(np.float32(lv) * log2_b) * np.float32(base_resolution) - np.float32(1.0)))
            r = int(math.ceil(s)) + 1
            size = min(((r * r + 7) // 8) * 8, T)
            scales.append(s), res.append(r), sizes.append(size), offs.append(off), dense.append(r * r <= size)
            off += size
        self.n_entries = off
        self.table = nn.Parameter(torch.empty(off, self.n_features_per_level).uniform_(-init_range, init_range))
        self.register_buffer("_scale", torch.tensor(scales, dtype=torch.float32), persistent=False)
        self.register_buffer("_res", torch.tensor(res, dtype=torch.int64), persistent=False)
        self.register_buffer("_size", torch.tensor(sizes, dtype=torch.int64), persistent=False)
        self.register_buffer("_off", torch.tensor(offs, dtype=torch.int64), persistent=False)
        self.register_buffer("_dense", torch.tensor(dense, dtype=torch.bool), persistent=False)

    @property
    def output_dim(self) -> int:
        return self.n_levels * self.n_features_per_level

    def extra_repr(self) -> str:
        return (f"levels={self.n_levels}, F={self.n_features_per_level}, log2_T={self.log2_hashmap_size}, "
                f"base={self.base_resolution}, max={self.max_resolution}, rows={self.n_entries}")

    def _index(self, cx: torch.Tensor, cy: torch.Tensor) -> torch.Tensor:
        """Row ids [L, P] of integer corner coordinates cx, cy [L, P]."""
        res, size = self._res[:, None], self._size[:, None]
        dense = (cx + cy * res) % size
        T = 1 << self.log2_hashmap_size
        hashed = ((cx * PRIMES[0]) ^ ((cy * PRIMES[1]) & 0xFFFFFFFF)) & (T - 1)
        return torch.where(self._dense[:, None], dense, hashed) + self._off[:, None]

    def forward(self, uv: torch.Tensor) -> torch.Tensor:
        if uv.shape[-1] != 2:
            raise ValueError(f"uv: expected [..., 2], got {list(uv.shape)}")
        lead = uv.shape[:-1]
        u = uv.reshape(-1, 2).to(self.table.dtype).clamp(0.0, 1.0)
        pos = u[None] * self._scale.to(u.dtype)[:, None, None] + 0.5  # [L,P,2]
        c = torch.floor(pos)
        fr = pos - c
        c = c.long()
        out = 0.0
        for corner in range(4):
            bx, by = corner & 1, (corner >> 1) & 1
            idx = self._index(c[..., 0] + bx, c[..., 1] + by)  # [L,P]
            wx = fr[..., 0] if bx else 1.0 - fr[..., 0]
            wy = fr[..., 1] if by else 1.0 - fr[..., 1]
            feat = torch.index_select(self.table, 0, idx.reshape(-1)).reshape(idx.shape + (self.n_features_per_level,))
            out = out + (wx * wy)[..., None] * feat  # [L,P,F]
        return out.permute(1, 0, 2).reshape(*lead, self.output_dim)


class EnvironmentMap(nn.Module):
    """Background colour as a function of the view direction: ``rgb = rgb_activation(MLP(hash2d(sphere_uv(d))))`` (a sigmoid with linear tails).

    Args: ``n_levels``, ``n_features_per_level``, ``log2_hashmap_size``, ``base_resolution``,
    ``max_resolution`` (paper: 12, 2, -, 16, 338), ``hidden_dim`` (64, one hidden ReLU layer),
    ``up`` (polar axis of the spherical mapping, world space).

    ``forward(d [..., 3] unit ray directions) -> rgb [..., 3]`` in [0, 1] (float32).
    """

    def __init__(self, n_levels: int = 12, n_features_per_level: int = 2, log2_hashmap_size: int = 19,
                 base_resolution: int = 16, max_resolution: int = 338, hidden_dim: int = 64, up=(0.0, 0.0, 1.0)):
        super().__init__()
        self.encoding = HashGrid2D(n_levels, n_features_per_level, log2_hashmap_size, base_resolution, max_resolution)
        self.mlp = nn.Sequential(nn.Linear(self.encoding.output_dim, hidden_dim), nn.ReLU(inplace=False),
                                 nn.Linear(hidden_dim, 3))
        self.up = tuple(float(x) for x in up)

    def forward(self, d: torch.Tensor) -> torch.Tensor:
        if d.shape[-1] != 3:
            raise ValueError(f"d: expected [..., 3] directions, got {list(d.shape)}")
        h = self.encoding(sphere_uv(d.detach().to(torch.float32), self.up))
        return rgb_activation(self.mlp(h))
