"""Multi-resolution hash grid encoding with tiny-cuda-nn (tcnn) semantics, two back ends.

Coordinates: world points (docs/conventions.md; after scene normalisation the region of interest is
the ball of radius 0.6, or a cube for large scenes) are mapped to the unit cube by the grid's axis
aligned box ``aabb = [[lo_x, lo_y, lo_z], [hi_x, hi_y, hi_z]]`` (default ``[-bound, bound]^3`` with
``bound = 0.6``, the paper's ROI radius): ``u = clamp((x - lo) / (hi - lo), 0, 1)``. Points outside
the box are clamped onto its surface (their gradient w.r.t. x is zero).

The level layout and hashing follow tcnn exactly (``include/tiny-cuda-nn/encodings/grid.h``); they are
written down, with a slow float64 reference encoding, in :mod:`adele.ops.reference.hashgrid`. With the
paper's configuration (L=16, F=2, T=2^19, base 32, max 2048) levels 0-3 (res 32, 43, 56, 74) are dense and
levels 4-15 hashed; the table has 6,984,576 rows (55.9 MB float32), initialised ``U(-1e-4, 1e-4)``.

Back ends (``backend=`` constructor argument or :meth:`HashGrid.set_backend`), identical numerics:

- ``"torch"``: vectorised over levels and corners in a corner-major layout ([8, L, P] index and
  weight tensors, so broadcasts run over leading dims); a custom autograd Function with a
  hand-written first-order backward (fast path) which, when called with ``create_graph=True``
  (analytic normals inside an eikonal loss), recomputes the encoding with differentiable torch ops
  so any order of derivative is exact. It saves indices, weights and (when x needs a gradient) the
  gathered corner values for the backward: about ``8 L (8 + 4 F)`` bytes per point (2 KB with the
  paper config). Works on CPU and CUDA, float32 and float64 (gradcheck).
- ``"warp"``: :mod:`adele.ops.hashgrid_warp` kernels (float32 only), with an exact hand-written
  double backward as well. :meth:`HashGrid.forward` on float32 points fuses the normalisation into
  the kernels (bit-identical to :meth:`HashGrid.normalize`, including its gradient), so a fwd+bwd is
  3 Warp launches and no torch elementwise ops. It saves ``x``, the table and, when ``x`` needs a
  gradient, ``d features / d u`` (``24 L`` bytes per point for F = 2: 384 B with the paper config).
  On CPU, Warp runs on one core and is still several times faster than the torch back end
  (benchmarks/bench_hashgrid.py).
"""

from __future__ import annotations

import torch
from torch import nn

from ..ops.reference.hashgrid import PRIMES, GridLevel, grid_levels, per_level_scale_from_resolutions

__all__ = ["HashGrid"]

BACKENDS = ("torch", "warp")


# ----------------------------------------------------------------------------------------------
# torch back end
# ----------------------------------------------------------------------------------------------


class _TorchLevels:
    """Level tables as small tensors on one device (built per call from the module's buffers)."""

    def __init__(self, levels: list[GridLevel], scale: torch.Tensor, log2_T: int):
        self.L = len(levels)
        self.n_entries = levels[-1].offset + levels[-1].size
        self.n_dense = sum(1 for lv in levels if lv.dense)
        if any(lv.dense for lv in levels[self.n_dense:]):
            raise ValueError("dense levels must precede hashed ones (per_level_scale >= 1)")
        self.T = 1 << log2_T
        max_c = levels[-1].resolution + 1
        safe32 = max_c * self.T < 2 ** 31 and all(lv.resolution ** 3 + lv.resolution ** 2 + 2 * lv.resolution < 2 ** 31
                                                   for lv in levels if lv.dense)
        self.idtype = torch.int32 if safe32 else torch.int64
        dev = scale.device
        self.scale = scale  # [L] float32 (exact tcnn values)
        nd = self.n_dense
        self.res_d = torch.tensor([lv.resolution for lv in levels[:nd]], dtype=self.idtype, device=dev)
        self.size_d = torch.tensor([lv.size for lv in levels[:nd]], dtype=self.idtype, device=dev)
        self.off = torch.tensor([lv.offset for lv in levels], dtype=self.idtype, device=dev)
        # Only the low log2_T bits of each product survive `% T` (T divides 2^32), so reduced primes
        # give the same index as tcnn's uint32 products without overflowing int32.
        self.p1 = PRIMES[1] & (self.T - 1)
        self.p2 = PRIMES[2] & (self.T - 1)


def _corner_indices(u: torch.Tensor, lv: _TorchLevels):
    """(idx [8, L, P] int32/int64 table rows, frac [3, L, P] in u.dtype); no autograd.

    Corner-major layout (the small corner/axis dims lead, so broadcasts are cheap): corner
    c = bx + 2 by + 4 bz (tcnn order) is ``idx[c]`` (i.e. ``idx.view(2, 2, 2, L, P)[bz, by, bx]``)."""
    P, L = u.shape[0], lv.L
    pos = u.t().unsqueeze(1) * lv.scale.to(u.dtype).view(1, L, 1) + 0.5  # [3, L, P]
    fl = torch.floor(pos)
    frac = pos - fl
    g = fl.to(lv.idtype)
    idx = torch.empty((2, 2, 2, L, P), dtype=lv.idtype, device=u.device)
    nd = lv.n_dense
    if nd > 0:
        r = lv.res_d.view(nd, 1)
        x0 = g[0, :nd]
        y0 = g[1, :nd] * r
        z0 = g[2, :nd] * (r * r)
        xs = torch.stack((x0, x0 + 1))
        ys = torch.stack((y0, y0 + r))
        zs = torch.stack((z0, z0 + r * r))
        lin = zs[:, None, None] + ys[None, :, None] + xs[None, None, :]  # [2,2,2,nd,P]
        lin = torch.remainder(lin, lv.size_d.view(1, 1, 1, nd, 1))
        torch.add(lin, lv.off[:nd].view(1, 1, 1, nd, 1), out=idx[:, :, :, :nd])
    if nd < L:
        x0 = g[0, nd:]
        y0 = g[1, nd:] * lv.p1
        z0 = g[2, nd:] * lv.p2
        xs = torch.stack((x0, x0 + 1))
        ys = torch.stack((y0, y0 + lv.p1))
        zs = torch.stack((z0, z0 + lv.p2))
        # (x ^ y ^ z) & (T-1) == ((z ^ y) & (T-1)) ^ x because x < T
        zy = torch.bitwise_and(torch.bitwise_xor(zs[:, None], ys[None, :]), lv.T - 1)  # [2,2,nh,P]
        h = torch.bitwise_xor(zy[:, :, None], xs[None, None, :])
        torch.add(h, lv.off[nd:].view(1, 1, 1, L - nd, 1), out=idx[:, :, :, nd:])
    return idx.view(8, L, P), frac


def _axis_weights(frac: torch.Tensor):
    """frac [3,L,P] -> [3, 2, L, P]: per axis (1 - f, f)."""
    return torch.stack((1.0 - frac, frac), 1)


def _trilinear_weights(frac: torch.Tensor) -> torch.Tensor:
    """frac [3,L,P] -> corner weights [8, L, P] (corner order of :func:`_corner_indices`)."""
    w = _axis_weights(frac)
    wzy = w[2][:, None] * w[1][None, :]  # [2(z), 2(y), L, P]
    return (wzy[:, :, None] * w[0][None, None, :]).view(8, *frac.shape[1:])


_COMPLEX = {torch.float32: torch.complex64, torch.float64: torch.complex128}


def _gather_rows(table: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """table[idx] -> [M, F] without autograd; on CPU, F = 2 rows are moved as single complex elements."""
    if table.shape[1] == 2 and table.dtype in _COMPLEX and table.device.type == "cpu":
        return torch.view_as_real(table.view(_COMPLEX[table.dtype]).view(-1).index_select(0, idx.reshape(-1)))
    return table.index_select(0, idx.reshape(-1))


def _scatter_add_rows(table: torch.Tensor, idx: torch.Tensor, src: torch.Tensor) -> torch.Tensor:
    """zeros_like(table) with ``src[i]`` added to row ``idx[i]`` (table [N,F], src [M,F]).

    On CPU, rows of F = 1 / 2 are accumulated as 1-D real / complex elements (``index_add_`` on
    rows of a 2-D tensor is several times slower there); CUDA uses row ``index_add_`` (atomics)."""
    out = torch.zeros_like(table)
    F = table.shape[1]
    if table.device.type == "cpu" and F == 1:
        out.view(-1).index_add_(0, idx, src.reshape(-1))
    elif table.device.type == "cpu" and F == 2 and table.dtype in _COMPLEX:
        cdt = _COMPLEX[table.dtype]
        out.view(cdt).view(-1).index_add_(0, idx, src.contiguous().view(cdt).view(-1))
    else:
        out.index_add_(0, idx.long() if idx.device.type == "cuda" else idx, src)
    return out


def _encode_autograd(u: torch.Tensor, table: torch.Tensor, lv: _TorchLevels) -> torch.Tensor:
    """Differentiable (any order) vectorised encoding: [P, L*F]."""
    P, L, F = u.shape[0], lv.L, table.shape[1]
    with torch.no_grad():
        idx, _ = _corner_indices(u, lv)
    pos = u.t().unsqueeze(1) * lv.scale.to(u.dtype).view(1, L, 1) + 0.5
    frac = pos - torch.floor(pos).detach()
    w = _trilinear_weights(frac)
    if F == 2 and table.dtype in _COMPLEX and table.device.type == "cpu":
        # differentiable complex view: its index_select backward is a fast 1-D index_add on CPU
        vals = torch.view_as_real(torch.view_as_complex(table).index_select(0, idx.reshape(-1)))
    else:
        vals = table.index_select(0, idx.reshape(-1))
    vals = vals.view(8, L, P, F)
    return (w.unsqueeze(-1) * vals).sum(0).permute(1, 0, 2).reshape(P, L * F)


class _HashGridTorchFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, u, table, lv):
        P, L, F = u.shape[0], lv.L, table.shape[1]
        idx, frac = _corner_indices(u, lv)
        w = _trilinear_weights(frac)
        vals = _gather_rows(table, idx).view(8, L, P, F)
        out = (w.unsqueeze(-1) * vals).sum(0)  # [L, P, F]
        # keep weights and the gathered corner values (for d/du; saves a second random gather)
        ctx.save_for_backward(u, table, idx, frac, w, vals if ctx.needs_input_grad[0] else None)
        ctx.lv = lv
        return out.permute(1, 0, 2).reshape(P, L * F)

    @staticmethod
    def backward(ctx, grad_out):
        u, table, idx, frac, w, vals = ctx.saved_tensors
        lv = ctx.lv
        need_u, need_table = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        if torch.is_grad_enabled():
            # create_graph=True: recompute with differentiable ops so higher derivatives are exact
            inputs = [t for t, n in ((u, need_u), (table, need_table)) if n]
            with torch.enable_grad():
                out = _encode_autograd(u, table, lv)
                grads = list(torch.autograd.grad(out, inputs, grad_out, create_graph=True, allow_unused=True))
            gu = grads.pop(0) if need_u else None
            gt = grads.pop(0) if need_table else None
            return gu, gt, None
        P, L, F = u.shape[0], lv.L, table.shape[1]
        go = grad_out.to(table.dtype).reshape(P, L, F).permute(1, 0, 2).contiguous()  # [L, P, F]
        grad_u = grad_table = None
        if need_table:
            src = w.unsqueeze(-1) * go.unsqueeze(0)  # [8, L, P, F]
            grad_table = _scatter_add_rows(table, idx.view(-1), src.view(-1, F))
        if need_u:
            if vals is None:
                vals = _gather_rows(table, idx).view(8, L, P, F)
            if F == 2 and table.dtype in _COMPLEX:  # dot over the 2 features as Re(v * conj(g))
                gv = (torch.view_as_complex(vals) * torch.view_as_complex(go).conj()).real
            else:
                gv = (vals * go.unsqueeze(0)).sum(-1)
            gv = gv.reshape(2, 2, 2, L, P)  # [bz, by, bx, L, P]
            wa = _axis_weights(frac)
            wx, wy, wz = wa[0], wa[1], wa[2]
            dfx = ((gv[:, :, 1] - gv[:, :, 0]) * (wz[:, None] * wy[None, :])).sum((0, 1))
            dfy = ((gv[:, 1] - gv[:, 0]) * (wz[:, None] * wx[None, :])).sum((0, 1))
            dfz = ((gv[1] - gv[0]) * (wy[:, None] * wx[None, :])).sum((0, 1))
            dfrac = torch.stack((dfx, dfy, dfz))  # [3, L, P]
            grad_u = (dfrac * lv.scale.to(dfrac.dtype).view(1, L, 1)).sum(1).t().to(u.dtype)
        return grad_u, grad_table, None


# ----------------------------------------------------------------------------------------------
# module
# ----------------------------------------------------------------------------------------------


class HashGrid(nn.Module):
    """Multi-resolution hash encoding of 3-D world points (tcnn semantics, see module docstring).

    Args:
        n_levels, n_features_per_level, log2_hashmap_size, base_resolution, max_resolution: tcnn
            config (paper: 16, 2, 19, 32, 2048). ``per_level_scale`` overrides the value derived
            from ``max_resolution``.
        bound: half side of the default box ``[-bound, bound]^3`` (paper ROI radius 0.6).
        aabb: optional explicit box, float [2,3] ``[lo, hi]`` (overrides ``bound``).
        backend: ``"torch"`` or ``"warp"``.
        init_range: table initialised ``U(-init_range, init_range)`` (tcnn: 1e-4).
        warp_regather: Warp back end, points that need a gradient: recompute the kernel's ``dy/dx``
            in the backward instead of storing it (24 bytes per point and level less activation
            memory for F = 2, identical results, slower backward); None: the kernel module's
            per-device default (``adele.ops.hashgrid_warp.CONFIG``).

    ``forward(x)``: x float [..., 3] world points (docs/conventions.md) -> [..., L*F] in the table's
    dtype. The Warp back end needs float32 and a device Warp can use.
    """

    def __init__(self, n_levels: int = 16, n_features_per_level: int = 2, log2_hashmap_size: int = 19,
                 base_resolution: int = 32, max_resolution: int = 2048, per_level_scale: float | None = None,
                 bound: float = 0.6, aabb=None, backend: str = "torch", init_range: float = 1e-4,
                 warp_regather: bool | None = None):
        super().__init__()
        self.n_levels = int(n_levels)
        self.n_features_per_level = int(n_features_per_level)
        self.log2_hashmap_size = int(log2_hashmap_size)
        self.base_resolution = int(base_resolution)
        self.max_resolution = int(max_resolution)
        if per_level_scale is None:
            per_level_scale = per_level_scale_from_resolutions(base_resolution, max_resolution, n_levels)
        self.per_level_scale = float(per_level_scale)
        self.levels = grid_levels(n_levels, log2_hashmap_size, base_resolution, self.per_level_scale)
        self.n_entries = self.levels[-1].offset + self.levels[-1].size
        self.table = nn.Parameter(torch.empty(self.n_entries, self.n_features_per_level))
        self.init_range = float(init_range)
        self.warp_regather = None if warp_regather is None else bool(warp_regather)
        self.reset_parameters()
        if aabb is None:
            aabb = [[-bound] * 3, [bound] * 3]
        aabb = torch.as_tensor(aabb, dtype=torch.float32).reshape(2, 3)
        if not bool((aabb[1] > aabb[0]).all()):
            raise ValueError(f"aabb: need hi > lo on every axis, got {aabb.tolist()}")
        self.register_buffer("aabb", aabb.clone())
        self.register_buffer("_lv_scale", torch.tensor([lv.scale for lv in self.levels], dtype=torch.float32),
                             persistent=False)
        for name, vals in (("_lv_res", [lv.resolution for lv in self.levels]),
                           ("_lv_size", [lv.size for lv in self.levels]),
                           ("_lv_off", [lv.offset for lv in self.levels]),
                           ("_lv_dense", [int(lv.dense) for lv in self.levels])):
            self.register_buffer(name, torch.tensor(vals, dtype=torch.int32), persistent=False)
        self._torch_levels_cache = None
        self._warp_levels_cache = None
        self._warp_box_cache = None
        self.set_backend(backend)

    # -- configuration ------------------------------------------------------------------------
    def reset_parameters(self):
        with torch.no_grad():
            self.table.uniform_(-self.init_range, self.init_range)

    def set_backend(self, backend: str):
        if backend not in BACKENDS:
            raise ValueError(f"HashGrid backend must be one of {BACKENDS}, got {backend!r}")
        self.backend = backend
        return self

    @property
    def output_dim(self) -> int:
        return self.n_levels * self.n_features_per_level

    def extra_repr(self) -> str:
        return (f"levels={self.n_levels}, F={self.n_features_per_level}, log2_T={self.log2_hashmap_size}, "
                f"base={self.base_resolution}, max={self.max_resolution}, rows={self.n_entries}, backend={self.backend}")

    # -- evaluation -----------------------------------------------------------------------------
    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """World points [..., 3] -> u in [0,1]^3 (clamped), differentiable inside the box."""
        lo, hi = self.aabb[0].to(x.dtype), self.aabb[1].to(x.dtype)
        return ((x - lo) / (hi - lo)).clamp(0.0, 1.0)

    def _torch_levels(self) -> _TorchLevels:
        c = self._torch_levels_cache
        if c is None or c.scale is not self._lv_scale:
            c = _TorchLevels(self.levels, self._lv_scale, self.log2_hashmap_size)
            self._torch_levels_cache = c
        return c

    def _warp_levels(self):
        """Cached :class:`~adele.ops.hashgrid_warp.WarpLevels` of the current level buffers."""
        from ..ops.hashgrid_warp import WarpLevels

        c = self._warp_levels_cache
        if c is None or c.scale is not self._lv_scale:
            c = WarpLevels(self._lv_scale, self._lv_res, self._lv_size, self._lv_off, self._lv_dense, self.n_entries)
            self._warp_levels_cache = c
        return c

    def _warp_box(self) -> torch.Tensor:
        """float32 [2,3] ``[lo, hi - lo]`` of ``aabb`` (recomputed when the buffer changes)."""
        a = self.aabb
        key = (a.data_ptr(), a._version, a.device, a.dtype)
        if self._warp_box_cache is None or self._warp_box_cache[0] != key:
            lo, hi = a[0].float(), a[1].float()
            self._warp_box_cache = (key, torch.stack((lo, hi - lo)).contiguous())
        return self._warp_box_cache[1]

    def _check_warp(self):
        if self.table.dtype != torch.float32:
            raise TypeError("HashGrid warp back end needs a float32 table (use backend='torch' for float64)")

    def _fused_warp(self, x: torch.Tensor, backend: str | None) -> bool:
        """Whether world points ``x`` [P,3] go to the Warp kernels with the normalisation fused in (Warp
        back end, float32 points and box); then also checks their device and the table's dtype."""
        if not ((backend or self.backend) == "warp" and x.dtype == torch.float32 == self.aabb.dtype):
            return False
        if x.device != self.table.device:
            raise ValueError(f"input on {x.device} but hash table on {self.table.device}")
        self._check_warp()
        return True

    def encode_normalized(self, u: torch.Tensor, backend: str | None = None) -> torch.Tensor:
        """u [P,3] in [0,1]^3 -> features [P, L*F]."""
        backend = backend or self.backend
        if u.dim() != 2 or u.shape[-1] != 3:
            raise ValueError(f"u: expected shape [P,3], got {list(u.shape)}")
        if u.device != self.table.device:
            raise ValueError(f"input on {u.device} but hash table on {self.table.device}")
        u = u.to(self.table.dtype).contiguous()
        if backend == "warp":
            from ..ops.hashgrid_warp import hashgrid_encode_warp

            self._check_warp()
            return hashgrid_encode_warp(u, self.table, self._warp_levels(), regather=self.warp_regather)
        if backend != "torch":
            raise ValueError(f"HashGrid backend must be one of {BACKENDS}, got {backend!r}")
        return _HashGridTorchFn.apply(u, self.table, self._torch_levels())

    def xyz_tail(self) -> int:
        """Columns that :meth:`encode_with_xyz` appends to the ``output_dim`` features."""
        from ..ops.hashgrid_warp import xyz_tail

        return xyz_tail(self.n_features_per_level)

    def encode_with_xyz(self, x: torch.Tensor, centre: torch.Tensor, scale: torch.Tensor,
                        backend: str | None = None) -> torch.Tensor:
        """``cat([self(x), (x - centre) / scale, zeros], -1)``: x [..., 3] -> [..., output_dim + xyz_tail()]
        (``centre`` [3], ``scale`` [] buffers, no gradient; zero padding keeps rows F-aligned). The Warp
        back end writes it as one buffer (no concatenation; the backward reads the feature columns of
        its gradient in place); values and gradients are those of the concatenation."""
        if x.shape[-1] != 3:
            raise ValueError(f"x: expected [..., 3] points, got {list(x.shape)}")
        lead = x.shape[:-1]
        x = x.reshape(-1, 3)
        c, s = centre.to(x.dtype), scale.to(x.dtype)
        width = self.output_dim + self.xyz_tail()
        if self._fused_warp(x, backend):
            from ..ops.hashgrid_warp import hashgrid_encode_warp

            out = hashgrid_encode_warp(x.contiguous(), self.table, self._warp_levels(), self._warp_box(),
                                       regather=self.warp_regather, xyz=(c.contiguous(), s.contiguous()))
        else:
            h = self.forward(x, backend)
            p = (x - c) / s
            out = torch.cat([h, p.to(h.dtype), h.new_zeros(h.shape[0], width - self.output_dim - 3)], -1)
        return out.reshape(*lead, width)

    def forward(self, x: torch.Tensor, backend: str | None = None) -> torch.Tensor:
        if x.shape[-1] != 3:
            raise ValueError(f"x: expected [..., 3] points, got {list(x.shape)}")
        lead = x.shape[:-1]
        x = x.reshape(-1, 3)
        if self._fused_warp(x, backend):
            # normalisation fused into the kernels (same float32 operations as normalize())
            from ..ops.hashgrid_warp import hashgrid_encode_warp

            out = hashgrid_encode_warp(x.contiguous(), self.table, self._warp_levels(), self._warp_box(),
                                       regather=self.warp_regather)
        else:
            out = self.encode_normalized(self.normalize(x), backend)
        return out.reshape(*lead, self.output_dim)
