"""Warp fast path of the multi-resolution hash grid encoding (tiny-cuda-nn semantics).

The numerics (level scales, dense/hash indexing, uint32 spatial hash, trilinear weights) are
identical to the pure-torch back end in :mod:`adele.model.hashgrid`, which documents them; the
kernels here only receive the per-level tables that module computes. Input points are the
*normalised* coordinates ``u`` in [0,1]^3 (world -> unit cube mapping and clamping happen in torch,
see :class:`adele.model.hashgrid.HashGrid`); world coordinates follow docs/conventions.md.

Public entry point: :func:`hashgrid_encode_warp` ``(u [P,3] float32, table [N,F] float32, levels)
-> features [P, L*F] float32`` (feature of level ``l``, channel ``f`` at column ``l*F + f``, as tcnn).

Autograd:

- forward: one thread per (level, point), no atomics (deterministic). When ``u`` needs a gradient
  the forward also writes ``d features / d u`` ([L, 3, P, F] float32, 24 bytes per point and level
  for F = 2; tcnn's ``dy_dx``), saved for the backward.
- backward: d/d table with ``wp.atomic_add`` (float atomics: summation order, and therefore the last
  bits of the table gradient, may vary run to run on CUDA); d/du = per-point contraction of
  ``grad_output`` with the saved ``dy/du`` over the levels in fixed order (deterministic). (Without
  the saved Jacobian, e.g. inside the double backward, d/du is computed per (level, point) into a
  [L, P, 3] buffer summed by torch.)
- double backward (``create_graph=True``, e.g. eikonal loss on analytic normals): the backward is
  itself an autograd Function whose backward is a hand-written kernel giving the exact second-order
  terms w.r.t. ``grad_output``, ``table`` (atomics again) and ``u`` (the mixed second derivatives of
  the trilinear weights). Third-order derivatives are not supported (raises).

Kernels are compiled per feature width F in {1, 2, 4, 8} (one Warp module per F, built on first
use) with FMA contraction disabled (``fuse_fp=False``) so that ``u * scale + 0.5`` rounds exactly like
the torch back end and both pick the same cell.
"""



import functools

import torch

from ._wp import check, launch_ctx, to_wp, wp, wp_device

__all__ = ["hashgrid_encode_warp", "SUPPORTED_F"]

SUPPORTED_F = (1, 2, 4, 8)

_PRIME1 = wp.constant(wp.uint32(2654435761))
_PRIME2 = wp.constant(wp.uint32(805459861))


@functools.lru_cache(maxsize=None)
def _kernels(F: int):
    """Build (once per F) the forward / backward / double-backward kernels in their own module."""
    if F not in SUPPORTED_F:
        raise ValueError(f"hashgrid_warp: n_features_per_level must be one of {SUPPORTED_F}, got {F}")
    mod = f"adele_hashgrid_warp_f{F}"
    wp.set_module_options({"fuse_fp": False, "enable_backward": False}, module=mod)
    vecF = wp.types.vector(length=F, dtype=wp.float32)

    @wp.func
    def grid_index(cx: int, cy: int, cz: int, res: int, size: int, dense: int):
        # tcnn grid_index: dense row-major index when res^3 <= size, else the XOR hash; then % size.
        # Dense: the index only exceeds size at the +0.5 wrap-around, so the division is rare.
        # Hashed levels have size = T, a power of two: % T == & (T - 1).
        if dense != 0:
            i = cx + cy * res + cz * res * res
            if i >= size:
                i = i % size
            return i
        h = wp.uint32(cx) ^ (wp.uint32(cy) * _PRIME1) ^ (wp.uint32(cz) * _PRIME2)
        return wp.int32(h & wp.uint32(size - 1))

    @wp.kernel(module=mod)
    def fwd(
        u: wp.array(dtype=wp.vec3),
        table: wp.array(dtype=vecF),
        lv_scale: wp.array(dtype=wp.float32),
        lv_res: wp.array(dtype=wp.int32),
        lv_size: wp.array(dtype=wp.int32),
        lv_off: wp.array(dtype=wp.int32),
        lv_dense: wp.array(dtype=wp.int32),
        need_dydu: int,
        out: wp.array2d(dtype=vecF),
        dydu: wp.array3d(dtype=vecF),
    ):
        # out[p, l] = features; with need_dydu also dydu[l, k, p] = d features / d u_k (tcnn's dy_dx)
        l, p = wp.tid()
        s = lv_scale[l]
        res = lv_res[l]
        size = lv_size[l]
        off = lv_off[l]
        dense = lv_dense[l]
        x = u[p]
        px = x[0] * s + 0.5
        py = x[1] * s + 0.5
        pz = x[2] * s + 0.5
        flx = wp.floor(px)
        fly = wp.floor(py)
        flz = wp.floor(pz)
        fx = px - flx
        fy = py - fly
        fz = pz - flz
        ix = int(flx)
        iy = int(fly)
        iz = int(flz)
        acc = vecF()
        ax = vecF()
        ay = vecF()
        az = vecF()
        for c in range(8):
            bx = c & 1
            by = (c >> 1) & 1
            bz = (c >> 2) & 1
            wx = 1.0 - fx
            sx = -1.0
            if bx == 1:
                wx = fx
                sx = 1.0
            wy = 1.0 - fy
            sy = -1.0
            if by == 1:
                wy = fy
                sy = 1.0
            wz = 1.0 - fz
            sz = -1.0
            if bz == 1:
                wz = fz
                sz = 1.0
            idx = off + grid_index(ix + bx, iy + by, iz + bz, res, size, dense)
            t = table[idx]
            acc += (wx * wy * wz) * t
            if need_dydu != 0:
                ax += (sx * wy * wz) * t
                ay += (wx * sy * wz) * t
                az += (wx * wy * sz) * t
        out[p, l] = acc
        if need_dydu != 0:
            dydu[l, 0, p] = ax * s
            dydu[l, 1, p] = ay * s
            dydu[l, 2, p] = az * s

    @wp.kernel(module=mod)
    def bwd_u_from_dydu(
        dydu: wp.array3d(dtype=vecF),
        grad_out: wp.array2d(dtype=vecF),
        n_levels: int,
        grad_u: wp.array(dtype=wp.vec3),
    ):
        # grad_u[p] = sum_l grad_out[p, l] . dydu[l, :, p] (fixed level order: deterministic)
        p = wp.tid()
        acc = wp.vec3()
        for l in range(n_levels):
            g = grad_out[p, l]
            acc += wp.vec3(wp.dot(g, dydu[l, 0, p]), wp.dot(g, dydu[l, 1, p]), wp.dot(g, dydu[l, 2, p]))
        grad_u[p] = acc

    @wp.kernel(module=mod)
    def bwd(
        u: wp.array(dtype=wp.vec3),
        table: wp.array(dtype=vecF),
        grad_out: wp.array2d(dtype=vecF),
        lv_scale: wp.array(dtype=wp.float32),
        lv_res: wp.array(dtype=wp.int32),
        lv_size: wp.array(dtype=wp.int32),
        lv_off: wp.array(dtype=wp.int32),
        lv_dense: wp.array(dtype=wp.int32),
        need_table: int,
        need_u: int,
        grad_table: wp.array(dtype=vecF),
        grad_u_lv: wp.array2d(dtype=wp.vec3),
    ):
        l, p = wp.tid()
        s = lv_scale[l]
        res = lv_res[l]
        size = lv_size[l]
        off = lv_off[l]
        dense = lv_dense[l]
        x = u[p]
        px = x[0] * s + 0.5
        py = x[1] * s + 0.5
        pz = x[2] * s + 0.5
        flx = wp.floor(px)
        fly = wp.floor(py)
        flz = wp.floor(pz)
        fx = px - flx
        fy = py - fly
        fz = pz - flz
        ix = int(flx)
        iy = int(fly)
        iz = int(flz)
        g = grad_out[p, l]
        d = wp.vec3()
        for c in range(8):
            bx = c & 1
            by = (c >> 1) & 1
            bz = (c >> 2) & 1
            wx = 1.0 - fx
            sx = -1.0
            if bx == 1:
                wx = fx
                sx = 1.0
            wy = 1.0 - fy
            sy = -1.0
            if by == 1:
                wy = fy
                sy = 1.0
            wz = 1.0 - fz
            sz = -1.0
            if bz == 1:
                wz = fz
                sz = 1.0
            idx = off + grid_index(ix + bx, iy + by, iz + bz, res, size, dense)
            if need_table != 0:
                wp.atomic_add(grad_table, idx, (wx * wy * wz) * g)
            if need_u != 0:
                gv = wp.dot(g, table[idx])
                d += gv * wp.vec3(sx * wy * wz, wx * sy * wz, wx * wy * sz)
        if need_u != 0:
            grad_u_lv[l, p] = d * s

    @wp.kernel(module=mod)
    def bwd2(
        u: wp.array(dtype=wp.vec3),
        table: wp.array(dtype=vecF),
        grad_out: wp.array2d(dtype=vecF),
        gg_u: wp.array(dtype=wp.vec3),
        gg_table: wp.array(dtype=vecF),
        has_gg_u: int,
        has_gg_table: int,
        lv_scale: wp.array(dtype=wp.float32),
        lv_res: wp.array(dtype=wp.int32),
        lv_size: wp.array(dtype=wp.int32),
        lv_off: wp.array(dtype=wp.int32),
        lv_dense: wp.array(dtype=wp.int32),
        need_go: int,
        need_table: int,
        need_u: int,
        d_go: wp.array2d(dtype=vecF),
        d_table: wp.array(dtype=vecF),
        d_u_lv: wp.array2d(dtype=wp.vec3),
    ):
        # Backward of (grad_u, grad_table) = B(grad_out, u, table) given upstream (gg_u, gg_table):
        #   d_go    = sum_c (gg_u . dw_c/du) table_c + sum_c w_c gg_table_c
        #   d_table = sum_p (gg_u . dw_c/du) grad_out        (scattered to corner c)
        #   d_u_j   = sum_c (grad_out . table_c) sum_k gg_u_k d2w_c/du_k du_j
        #           + sum_c (grad_out . gg_table_c) dw_c/du_j
        l, p = wp.tid()
        s = lv_scale[l]
        res = lv_res[l]
        size = lv_size[l]
        off = lv_off[l]
        dense = lv_dense[l]
        x = u[p]
        px = x[0] * s + 0.5
        py = x[1] * s + 0.5
        pz = x[2] * s + 0.5
        flx = wp.floor(px)
        fly = wp.floor(py)
        flz = wp.floor(pz)
        fx = px - flx
        fy = py - fly
        fz = pz - flz
        ix = int(flx)
        iy = int(fly)
        iz = int(flz)
        g = grad_out[p, l]
        v = wp.vec3()
        if has_gg_u != 0:
            v = gg_u[p] * s  # direction in fractional-cell coordinates (d frac / du = s)
        dgo = vecF()
        du = wp.vec3()
        for c in range(8):
            bx = c & 1
            by = (c >> 1) & 1
            bz = (c >> 2) & 1
            wx = 1.0 - fx
            sx = -1.0
            if bx == 1:
                wx = fx
                sx = 1.0
            wy = 1.0 - fy
            sy = -1.0
            if by == 1:
                wy = fy
                sy = 1.0
            wz = 1.0 - fz
            sz = -1.0
            if bz == 1:
                wz = fz
                sz = 1.0
            idx = off + grid_index(ix + bx, iy + by, iz + bz, res, size, dense)
            dw = wp.vec3(sx * wy * wz, wx * sy * wz, wx * wy * sz)  # d w_c / d frac
            jv = wp.dot(dw, v)
            t = table[idx]
            if need_go != 0:
                dgo += jv * t
                if has_gg_table != 0:
                    dgo += (wx * wy * wz) * gg_table[idx]
            if need_table != 0 and has_gg_u != 0:
                wp.atomic_add(d_table, idx, jv * g)
            if need_u != 0:
                gt = wp.dot(g, t)
                hxy = sx * sy * wz
                hxz = sx * wy * sz
                hyz = wx * sy * sz
                hv = wp.vec3(v[1] * hxy + v[2] * hxz, v[0] * hxy + v[2] * hyz, v[0] * hxz + v[1] * hyz)
                du += gt * hv
                if has_gg_table != 0:
                    du += wp.dot(g, gg_table[idx]) * dw
        if need_go != 0:
            d_go[p, l] = dgo
        if need_u != 0:
            d_u_lv[l, p] = du * s

    return vecF, fwd, bwd, bwd2, bwd_u_from_dydu


class WarpLevels:
    """Per-level tables for the kernels: int32/float32 tensors [L] on one device.

    Built by :class:`adele.model.hashgrid.HashGrid` (``scale`` float32, ``res``/``size``/``offset``/
    ``dense`` int32); ``n_entries`` is the table row count."""

    __slots__ = ("scale", "res", "size", "offset", "dense", "n_entries")

    def __init__(self, scale, res, size, offset, dense, n_entries: int):
        self.scale, self.res, self.size, self.offset, self.dense = scale, res, size, offset, dense
        self.n_entries = int(n_entries)

    @property
    def n_levels(self) -> int:
        return int(self.scale.shape[0])

    def wp_args(self):
        return [
            to_wp(self.scale, dtype=wp.float32),
            to_wp(self.res, dtype=wp.int32),
            to_wp(self.size, dtype=wp.int32),
            to_wp(self.offset, dtype=wp.int32),
            to_wp(self.dense, dtype=wp.int32),
        ]


def _check_inputs(u: torch.Tensor, table: torch.Tensor, levels: WarpLevels):
    check("u", u, dtype=torch.float32, shape=(None, 3))
    check("table", table, dtype=torch.float32, ndim=2, device=u.device)
    if table.shape[0] != levels.n_entries:
        raise ValueError(f"table: expected {levels.n_entries} rows, got {table.shape[0]}")
    F = table.shape[1]
    if F not in SUPPORTED_F:
        raise ValueError(f"table: n_features_per_level must be one of {SUPPORTED_F}, got {F}")
    for name in ("scale", "res", "size", "offset", "dense"):
        t = getattr(levels, name)
        check(f"levels.{name}", t, dtype=torch.float32 if name == "scale" else torch.int32,
              shape=(levels.n_levels,), device=u.device)
    return F


def _launch_fwd(u, table, levels, need_dydu: bool = False):
    """(features [P, L, F], dydu [L, 3, P, F] or None)."""
    F = table.shape[1]
    vecF, fwd, _, _, _ = _kernels(F)
    P, L = u.shape[0], levels.n_levels
    out = torch.empty((P, L, F), dtype=torch.float32, device=u.device)
    dydu = torch.empty((L, 3, P, F) if need_dydu else (1, 1, 1, F), dtype=torch.float32, device=u.device)
    if P > 0:
        with launch_ctx(u):
            wp.launch(fwd, dim=(L, P), device=wp_device(u),
                      inputs=[to_wp(u, dtype=wp.vec3), to_wp(table, dtype=vecF), *levels.wp_args(), int(need_dydu),
                              to_wp(out, dtype=vecF), to_wp(dydu, dtype=vecF)])
    return out, (dydu if need_dydu else None)


def _launch_bwd(u, table, grad_out, levels, need_u: bool, need_table: bool, dydu=None):
    """(grad_u [P,3] or None, grad_table [N,F] or None). With ``dydu`` (from the forward) grad_u is a
    streaming contraction; without it the corner values are gathered again."""
    F = table.shape[1]
    vecF, _, bwd, _, bwd_u = _kernels(F)
    P, L = u.shape[0], levels.n_levels
    dev = u.device
    u_in_bwd = need_u and dydu is None
    grad_table = torch.zeros_like(table) if need_table else torch.zeros((1, F), dtype=torch.float32, device=dev)
    grad_u_lv = torch.empty((L, P, 3) if u_in_bwd else (1, 1, 3), dtype=torch.float32, device=dev)
    grad_u = None
    if P > 0:
        go = grad_out.reshape(P, L, F)
        with launch_ctx(u):
            if u_in_bwd or need_table:
                wp.launch(bwd, dim=(L, P), device=wp_device(u),
                          inputs=[to_wp(u, dtype=wp.vec3), to_wp(table, dtype=vecF), to_wp(go, dtype=vecF),
                                  *levels.wp_args(), int(need_table), int(u_in_bwd),
                                  to_wp(grad_table, dtype=vecF), to_wp(grad_u_lv, dtype=wp.vec3)])
            if need_u and not u_in_bwd:
                grad_u = torch.empty((P, 3), dtype=torch.float32, device=dev)
                wp.launch(bwd_u, dim=P, device=wp_device(u),
                          inputs=[to_wp(dydu, dtype=vecF), to_wp(go, dtype=vecF), L, to_wp(grad_u, dtype=wp.vec3)])
    if u_in_bwd:
        grad_u = grad_u_lv.sum(0) if P > 0 else torch.zeros_like(u)
    elif need_u and grad_u is None:
        grad_u = torch.zeros_like(u)
    return grad_u, (grad_table if need_table else None)


class _HashGridWarpFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, u, table, levels):
        F = _check_inputs(u, table, levels)
        out, dydu = _launch_fwd(u, table, levels, need_dydu=ctx.needs_input_grad[0])
        ctx.save_for_backward(u, table, dydu)
        ctx.levels = levels
        return out.view(u.shape[0], levels.n_levels * F)

    @staticmethod
    def backward(ctx, grad_out):
        u, table, dydu = ctx.saved_tensors
        need_u, need_table = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        grad_out = grad_out.contiguous().float()
        if torch.is_grad_enabled():
            # create_graph=True: make the backward itself differentiable (analytic-normal eikonal)
            grad_u, grad_table = _HashGridWarpBwdFn.apply(grad_out, u, table, ctx.levels, need_u, need_table)
        else:
            grad_u, grad_table = _launch_bwd(u, table, grad_out, ctx.levels, need_u, need_table, dydu)
        return grad_u, grad_table, None


class _HashGridWarpBwdFn(torch.autograd.Function):
    """(grad_out, u, table) -> (grad_u, grad_table); differentiable once more (see module doc)."""

    @staticmethod
    def forward(ctx, grad_out, u, table, levels, need_u, need_table):
        grad_u, grad_table = _launch_bwd(u, table, grad_out, levels, need_u, need_table)
        ctx.save_for_backward(grad_out, u, table)
        ctx.levels = levels
        ctx.need_table = need_table
        return grad_u, grad_table

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, gg_u, gg_table):
        grad_out, u, table = ctx.saved_tensors
        levels = ctx.levels
        F = table.shape[1]
        vecF, _, _, bwd2, _ = _kernels(F)
        P, L = u.shape[0], levels.n_levels
        dev = u.device
        need_go, need_u, need_table = ctx.needs_input_grad[0], ctx.needs_input_grad[1], ctx.needs_input_grad[2]
        has_gg_u = gg_u is not None
        has_gg_table = ctx.need_table and gg_table is not None and gg_table.numel() > 0
        if not has_gg_u and not has_gg_table:
            return None, None, None, None, None, None
        gg_u_c = gg_u.contiguous().float() if has_gg_u else torch.zeros((1, 3), dtype=torch.float32, device=dev)
        gg_t_c = gg_table.contiguous().float() if has_gg_table else torch.zeros((1, F), dtype=torch.float32, device=dev)
        d_go = torch.empty((P, L, F) if need_go else (1, 1, F), dtype=torch.float32, device=dev)
        d_table = torch.zeros_like(table) if need_table else torch.zeros((1, F), dtype=torch.float32, device=dev)
        d_u_lv = torch.empty((L, P, 3) if need_u else (1, 1, 3), dtype=torch.float32, device=dev)
        if P > 0:
            with launch_ctx(u):
                wp.launch(bwd2, dim=(L, P), device=wp_device(u),
                          inputs=[to_wp(u, dtype=wp.vec3), to_wp(table, dtype=vecF),
                                  to_wp(grad_out.view(P, L, F), dtype=vecF),
                                  to_wp(gg_u_c, dtype=wp.vec3), to_wp(gg_t_c, dtype=vecF),
                                  int(has_gg_u), int(has_gg_table), *levels.wp_args(),
                                  int(need_go), int(need_table), int(need_u),
                                  to_wp(d_go, dtype=vecF), to_wp(d_table, dtype=vecF), to_wp(d_u_lv, dtype=wp.vec3)])
        r_go = (d_go.view(P, L * F) if P > 0 else torch.zeros_like(grad_out)) if need_go else None
        r_u = (d_u_lv.sum(0) if P > 0 else torch.zeros_like(u)) if need_u else None
        r_t = d_table if need_table else None
        return r_go, r_u, r_t, None, None, None


def hashgrid_encode_warp(u: torch.Tensor, table: torch.Tensor, levels: WarpLevels) -> torch.Tensor:
    """Hash-grid features of normalised points.

    Args:
        u: float32 [P, 3] points in [0,1]^3 (already normalised/clamped), contiguous, any device.
        table: float32 [N, F] parameter table (levels concatenated, tcnn layout), same device.
        levels: :class:`WarpLevels` built by :class:`adele.model.hashgrid.HashGrid` on that device.

    Returns:
        float32 [P, L*F]; differentiable w.r.t. ``u`` and ``table``, twice (see module doc).
    """
    return _HashGridWarpFn.apply(u, table, levels)
