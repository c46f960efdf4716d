"""The hash-grid encoding's definition: tcnn's level layout, and a slow float64 reference encoding.

Both back ends of :class:`adele.model.hashgrid.HashGrid` -- the vectorised torch one there and the Warp
kernels of :mod:`adele.ops.hashgrid` -- take their per-level tables from :func:`grid_levels` and hash with
:data:`PRIMES`; :func:`encode_reference` (Python loops over levels and corners, int64 arithmetic with an
explicit uint32 wrap-around, differentiable by autograd) is what the tests compare both against.

tcnn semantics (``include/tiny-cuda-nn/encodings/grid.h``), reproduced exactly:

- ``L`` levels, ``F`` features per level, table size ``T = 2^log2_T`` per level.
- per-level scale factor ``b = exp(ln(max_res / base_res) / (L - 1))`` (when ``per_level_scale`` is
  not given), and level ``l`` uses ``scale_l = exp2(l * log2(b)) * base_res - 1`` evaluated in float32
  as tcnn does (numpy float32 ``exp2``; tcnn's CUDA ``exp2f`` may differ by an ulp).
- grid resolution (vertices per axis) ``res_l = ceil(scale_l) + 1``.
- table rows of level l: ``size_l = min(next_multiple_of_8(res_l^3), T)``; levels are concatenated,
  ``offset_l = sum_{k<l} size_k`` (tcnn's parameter layout: row ``offset_l + index``, ``F`` columns).
- dense indexing iff ``res_l^3 <= size_l`` (equivalently ``res_l^3 <= T``), tcnn's ``stride <=
  hashmap_size`` rule: ``index = (c_x + c_y res + c_z res^2) % size_l`` (the +0.5 offset can reach
  ``c = res``, which wraps, as in tcnn); otherwise the spatial hash
  ``index = (c_x * 1 XOR c_y * 2654435761 XOR c_z * 805459861) mod 2^32 % T`` (uint32 arithmetic).
- ``pos = u * scale_l + 0.5`` (computed as a float32 multiply then add, not an FMA), cell
  ``c = floor(pos)``, fraction ``f = pos - c``; trilinear weights ``prod_d (f_d or 1 - f_d)``; the 8
  corners are visited with bit ``d`` of the corner id selecting ``c_d + 1``.
- output ``[P, L*F]`` with level-major columns (level l, feature j at column ``l*F + j``).
- parameters initialised ``U(-1e-4, 1e-4)``.

With the paper's configuration (L=16, F=2, T=2^19, base 32, max 2048) levels 0-3 (res 32, 43, 56, 74)
are dense and levels 4-15 hashed; the table has 6,984,576 rows (55.9 MB float32).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

__all__ = ["PRIMES", "GridLevel", "grid_levels", "per_level_scale_from_resolutions", "encode_reference"]

PRIMES = (1, 2654435761, 805459861)


@dataclass(frozen=True)
class GridLevel:
    """One level: float32 ``scale``, ``resolution`` (vertices per axis), table rows ``size``,
    row ``offset`` into the concatenated table and whether indexing is ``dense``."""

    level: int
    scale: float
    resolution: int
    size: int
    offset: int
    dense: bool


def per_level_scale_from_resolutions(base_resolution: int, max_resolution: int, n_levels: int) -> float:
    """``b = exp(ln(max/base) / (L-1))`` (instant-NGP / instant-nsr-pl convention)."""
    if n_levels <= 1:
        return 1.0
    return math.exp(math.log(max_resolution / base_resolution) / (n_levels - 1))


def grid_levels(n_levels: int = 16, log2_hashmap_size: int = 19, base_resolution: int = 32,
                per_level_scale: float | None = None, max_resolution: int = 2048) -> list[GridLevel]:
    """Per-level scales / resolutions / table sizes / offsets exactly as tcnn's GridEncoding (3-D)."""
    if per_level_scale is None:
        per_level_scale = per_level_scale_from_resolutions(base_resolution, max_resolution, n_levels)
    if per_level_scale < 1.0:
        raise ValueError(f"per_level_scale must be >= 1, got {per_level_scale}")
    if not 1 <= log2_hashmap_size <= 30:
        raise ValueError(f"log2_hashmap_size must be in [1, 30], got {log2_hashmap_size}")
    T = 1 << log2_hashmap_size
    log2_b = np.log2(np.float32(per_level_scale))  # tcnn: std::log2(float)
    levels, offset = [], 0
    for l in range(n_levels):
        scale = np.float32(np.exp2(np.float32(l) * log2_b) * np.float32(base_resolution) - np.float32(1.0))
        res = int(math.ceil(float(scale))) + 1
        dense_params = res ** 3
        size = min(((dense_params + 7) // 8) * 8, T)
        levels.append(GridLevel(l, float(scale), res, size, offset, dense_params <= size))
        assert levels[-1].dense or size == T  # hashed levels: size is the power of two T (kernels use & (T-1))
        offset += size
    if offset >= 2 ** 31:
        raise ValueError("hash grid too large: more than 2^31 table rows")
    return levels


def encode_reference(u: torch.Tensor, table: torch.Tensor, levels: list[GridLevel]) -> torch.Tensor:
    """Slow, obviously-correct reference (python loops over levels and corners, int64 arithmetic
    with explicit ``& 0xFFFFFFFF`` uint32 wrap-around, differentiable by autograd).

    u: [P,3] in [0,1]^3 (any float dtype); table: [N,F]; returns [P, L*F]."""
    outs = []
    M32 = 0xFFFFFFFF
    for lv in levels:
        s = torch.tensor(lv.scale, dtype=torch.float32).to(u.dtype)
        pos = u * s + 0.5
        cell = torch.floor(pos).detach()
        f = pos - cell
        c = cell.long()
        acc = 0
        for corner in range(8):
            b = [(corner >> d) & 1 for d in range(3)]
            cc = [c[:, d] + b[d] for d in range(3)]
            w = 1.0
            for d in range(3):
                w = w * (f[:, d] if b[d] else 1.0 - f[:, d])
            if lv.dense:
                index = (cc[0] + cc[1] * lv.resolution + cc[2] * lv.resolution ** 2) % lv.size
            else:
                h = (cc[0] * PRIMES[0]) & M32
                h = torch.bitwise_xor(h, (cc[1] * PRIMES[1]) & M32)
                h = torch.bitwise_xor(h, (cc[2] * PRIMES[2]) & M32)
                index = h % lv.size
            acc = acc + w.unsqueeze(-1) * table[lv.offset + index]
        outs.append(acc)
    return torch.cat(outs, -1)
