"""Warp attribute interpolation over a rasterized image (nvdiffrast.torch.interpolate-compatible).

Conventions: docs/conventions.md; ``rast`` comes from :func:`adele.ops.rasterize.rasterize`
((u, v, z/w, triangle_id + 1) per pixel, u / v weighting the triangle's vertices 0 / 1, vertex 2 getting
1 - u - v).

``interpolate(attr, rast, tri, rast_db=None, diff_attrs=None) -> (out, out_da)``

- ``attr``: float32 ``[V, C]`` (shared by all images; the only form in range mode), or ``[B, V, C]`` / ``[1, V, C]``
  (per image / broadcast) in instanced mode. ``tri``: int32 ``[T, 3]``. ``rast``: float32 ``[B, H, W, 4]``.
- ``out``: float32 ``[B, H, W, C]`` = u a_0 + v a_1 + (1 - u - v) a_2, zero where ``rast`` is empty.
- ``out_da``: float32 ``[B, H, W, 2 * len(diff_attrs)]`` with (dA/dX, dA/dY) per listed attribute (X = pixel column,
  Y = pixel row), computed from ``rast_db``; an empty ``[B, H, W, 0]`` tensor when ``diff_attrs`` is None.
  ``diff_attrs`` is ``"all"`` or a sequence of attribute indices.

Gradients go to ``attr``, to ``rast[..., 0:2]`` (u, v) and, when ``diff_attrs`` is used, to ``rast_db``; hence
through :func:`rasterize` to the clip positions. The attribute gradient is scattered with float ``atomic_add``
(serial and deterministic on CPU; on CUDA the summation order of the last bits may vary); each backward thread
takes a run of ``bwd_run`` (:data:`adele.ops.tuning.INTERPOLATE`) pixels of a row and first sums the contributions of consecutive pixels of the same
triangle, so large triangles do not send every pixel's atomics to the same three vertices. The forward pass
is a gather (deterministic). Launches go through :class:`adele.ops._launch.Kernel` (recorded Warp
launches on torch's current stream).
"""

from __future__ import annotations

import torch

from . import tuning
from ._launch import Kernel
from ._wp import check, wp

wp.set_module_options({"enable_backward": False, "default_grid_stride": False})  # lean launches: fewer registers

__all__ = ["interpolate"]


@wp.func
def _valid(
    r: wp.vec4, tri: wp.array(dtype=wp.vec3i), attr: wp.array2d(dtype=wp.float32), astride: int, HW: int, pix: int
) -> bool:
    # covered pixel whose triangle and vertices exist (a rast from another mesh must not read out of bounds)
    ok = r[3] > 0.0
    if ok:
        ti = int(r[3]) - 1
        ok = ti < tri.shape[0]
        if ok:
            t = tri[ti]
            base = (pix // HW) * astride
            n = attr.shape[0]
            ok = (
                t[0] >= 0
                and t[1] >= 0
                and t[2] >= 0
                and base + t[0] < n
                and base + t[1] < n
                and base + t[2] < n
            )
    return ok


@wp.kernel
def _interp_fwd(
    rast: wp.array(dtype=wp.vec4),
    tri: wp.array(dtype=wp.vec3i),
    attr: wp.array2d(dtype=wp.float32),
    astride: int,
    HW: int,
    rast_db: wp.array(dtype=wp.vec4),
    da_idx: wp.array(dtype=wp.int32),
    out: wp.array2d(dtype=wp.float32),
    out_da: wp.array2d(dtype=wp.float32),
):
    pix = wp.tid()
    r = rast[pix]
    C = attr.shape[1]
    nda = da_idx.shape[0]
    ok = _valid(r, tri, attr, astride, HW, pix)
    if not ok:
        for c in range(C):
            out[pix, c] = 0.0
        for k in range(2 * nda):
            out_da[pix, k] = 0.0
        return
    ti = int(r[3]) - 1
    t = tri[ti]
    base = (pix // HW) * astride
    i0 = base + t[0]
    i1 = base + t[1]
    i2 = base + t[2]
    u = r[0]
    v = r[1]
    w = 1.0 - u - v
    for c in range(C):
        out[pix, c] = u * attr[i0, c] + v * attr[i1, c] + w * attr[i2, c]
    if nda > 0:
        db = rast_db[pix]
        for k in range(nda):
            c = da_idx[k]
            a2 = attr[i2, c]
            d0 = attr[i0, c] - a2
            d1 = attr[i1, c] - a2
            out_da[pix, 2 * k] = d0 * db[0] + d1 * db[2]
            out_da[pix, 2 * k + 1] = d0 * db[1] + d1 * db[3]


@wp.func
def _flush_attr(
    grad_attr: wp.array2d(dtype=wp.float32), t: wp.vec3i, base: int, c: int, s0: float, s1: float, s2: float
):
    wp.atomic_add(grad_attr, base + t[0], c, s0)
    wp.atomic_add(grad_attr, base + t[1], c, s1)
    wp.atomic_add(grad_attr, base + t[2], c, s2)


@wp.kernel
def _interp_bwd(
    rast: wp.array(dtype=wp.vec4),
    tri: wp.array(dtype=wp.vec3i),
    attr: wp.array2d(dtype=wp.float32),
    astride: int,
    HW: int,
    W: int,
    run: int,
    rast_db: wp.array(dtype=wp.vec4),
    da_idx: wp.array(dtype=wp.int32),
    grad_out: wp.array2d(dtype=wp.float32),
    grad_da: wp.array2d(dtype=wp.float32),
    need_attr: int,
    grad_attr: wp.array2d(dtype=wp.float32),
    grad_rast: wp.array(dtype=wp.vec4),
    grad_db: wp.array(dtype=wp.vec4),
):
    # one thread per run of `run` (<= 32) pixels of a row (launch over [B * H, ceil(W / run)])
    row, xr = wp.tid()
    x0 = xr * run
    x1 = wp.min(x0 + run, W)
    C = attr.shape[1]
    nda = da_idx.shape[0]
    # pass 1: per pixel gradients w.r.t. (u, v) and rast_db (no atomics); remembers which pixels are valid
    valid = int(0)
    for x in range(x0, x1):
        pix = row * W + x
        r = rast[pix]
        if not _valid(r, tri, attr, astride, HW, pix):
            grad_rast[pix] = wp.vec4()
            if nda > 0:
                grad_db[pix] = wp.vec4()
            continue
        valid = valid | (1 << (x - x0))
        t = tri[int(r[3]) - 1]
        base = (pix // HW) * astride
        i0 = base + t[0]
        i1 = base + t[1]
        i2 = base + t[2]
        gu = float(0.0)
        gv = float(0.0)
        for c in range(C):
            g = grad_out[pix, c]
            if g != 0.0:
                a2 = attr[i2, c]
                gu += g * (attr[i0, c] - a2)
                gv += g * (attr[i1, c] - a2)
        grad_rast[pix] = wp.vec4(gu, gv, 0.0, 0.0)
        if nda > 0:
            g0 = float(0.0)
            g1 = float(0.0)
            g2 = float(0.0)
            g3 = float(0.0)
            for k in range(nda):
                c = da_idx[k]
                gX = grad_da[pix, 2 * k]
                gY = grad_da[pix, 2 * k + 1]
                if gX != 0.0 or gY != 0.0:
                    a2 = attr[i2, c]
                    d0 = attr[i0, c] - a2
                    d1 = attr[i1, c] - a2
                    g0 += gX * d0
                    g1 += gY * d0
                    g2 += gX * d1
                    g3 += gY * d1
            grad_db[pix] = wp.vec4(g0, g1, g2, g3)
    if need_attr == 0 or valid == 0:
        return
    # pass 2: attribute gradients, one term per channel (values) and per listed derivative; the contributions of
    # consecutive pixels of the same triangle are summed before the atomics
    for j in range(C + nda):
        c = j
        if j >= C:
            c = da_idx[j - C]
        cur = int(-1)
        s0 = float(0.0)
        s1 = float(0.0)
        s2 = float(0.0)
        for x in range(x0, x1):
            if (valid & (1 << (x - x0))) == 0:
                continue
            pix = row * W + x
            r = rast[pix]
            w0 = float(0.0)
            w1 = float(0.0)
            if j < C:
                g = grad_out[pix, j]
                w0 = g * r[0]
                w1 = g * r[1]
                w2 = g * (1.0 - r[0] - r[1])
            else:
                k = j - C
                gX = grad_da[pix, 2 * k]
                gY = grad_da[pix, 2 * k + 1]
                db = rast_db[pix]
                w0 = gX * db[0] + gY * db[1]
                w1 = gX * db[2] + gY * db[3]
                w2 = -(w0 + w1)
            if w0 == 0.0 and w1 == 0.0 and w2 == 0.0:
                continue
            ti = int(r[3]) - 1
            if ti != cur:
                if cur >= 0:
                    _flush_attr(grad_attr, tri[cur], (((row * W + x0) // HW) * astride), c, s0, s1, s2)
                cur = ti
                s0 = 0.0
                s1 = 0.0
                s2 = 0.0
            s0 += w0
            s1 += w1
            s2 += w2
        if cur >= 0:
            _flush_attr(grad_attr, tri[cur], (((row * W + x0) // HW) * astride), c, s0, s1, s2)


_K_FWD = Kernel(_interp_fwd)
_K_BWD = Kernel(_interp_bwd)
_DA_IDX: dict = {}


def _da_index(idx, dev: torch.device) -> torch.Tensor:
    """int32 tensor of the ``diff_attrs`` indices on ``dev``, cached (a fresh host-to-device copy per call would
    synchronise the host with the device on CUDA)."""
    key = (tuple(idx), dev.type, dev.index)
    t = _DA_IDX.get(key)
    if t is None:
        t = _DA_IDX[key] = torch.tensor(idx, dtype=torch.int32, device=dev)
    return t


def _parse(attr, rast, tri, rast_db, diff_attrs):
    rast = check("rast", rast, dtype=torch.float32, ndim=4)
    if rast.shape[-1] != 4:
        raise ValueError(f"rast: expected shape [B,H,W,4], got {list(rast.shape)}")
    dev = rast.device
    attr = check("attr", attr, dtype=torch.float32, ndim=(2, 3), device=dev)
    tri = check("tri", tri, dtype=torch.int32, shape=(None, 3), device=dev)
    B, H, W, _ = rast.shape
    if attr.dim() == 3:
        if attr.shape[0] not in (1, B):
            raise ValueError(
                f"attr: batch size {attr.shape[0]} does not match rast's {B} (use [V,C], [1,V,C] or [B,V,C])"
            )
        astride = attr.shape[1] if (attr.shape[0] == B and B > 1) else 0
    else:
        astride = 0
    C = attr.shape[-1]
    if diff_attrs is None:
        idx = []
    elif isinstance(diff_attrs, str):
        if diff_attrs != "all":
            raise ValueError(f"diff_attrs: expected 'all' or a list of attribute indices, got {diff_attrs!r}")
        idx = list(range(C))
    else:
        idx = [int(i) for i in diff_attrs]
        if any(i < 0 or i >= C for i in idx):
            raise ValueError(f"diff_attrs: indices must lie in [0, {C}), got {idx}")
    if idx:
        if rast_db is None:
            raise ValueError("rast_db: required when diff_attrs is given (pass the rast_db returned by rasterize)")
        rast_db = check("rast_db", rast_db, dtype=torch.float32, shape=(B, H, W, 4), device=dev)
    return attr, rast, tri, rast_db, idx, astride


class _InterpolateFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, attr, rast, tri, rast_db, da_idx, astride):
        B, H, W, _ = rast.shape
        C = attr.shape[-1]
        nda = da_idx.shape[0]
        dev = rast.device
        out = torch.empty((B, H, W, C), dtype=torch.float32, device=dev)
        out_da = torch.empty((B, H, W, 2 * nda), dtype=torch.float32, device=dev)
        db = rast_db if nda > 0 else rast
        if tri.shape[0] == 0 or attr.shape[-2] == 0:
            out.zero_()
            out_da.zero_()
        elif B * H * W > 0:
            _K_FWD(
                B * H * W,
                [rast, tri, attr.reshape(-1, C), astride, H * W, db, da_idx, out.view(B * H * W, C),
                 out_da.view(B * H * W, 2 * nda)],
                dev,
            )
        ctx.save_for_backward(attr, rast, tri, db, da_idx)
        ctx.astride = astride
        ctx.set_materialize_grads(False)  # backward takes None for outputs without a gradient
        if nda == 0:
            ctx.mark_non_differentiable(out_da)
        return out, out_da

    @staticmethod
    def backward(ctx, grad_out, grad_da):
        attr, rast, tri, db, da_idx = ctx.saved_tensors
        B, H, W, _ = rast.shape
        C = attr.shape[-1]
        nda = da_idx.shape[0]
        need_attr, need_rast, _, need_db = ctx.needs_input_grad[:4]
        need_db = bool(need_db and nda > 0)
        if not (need_attr or need_rast or need_db):
            return None, None, None, None, None, None
        grad_attr = torch.zeros_like(attr) if need_attr else None  # accumulated with atomics
        if tri.shape[0] == 0 or attr.shape[-2] == 0 or B * H * W == 0:
            return (grad_attr, torch.zeros_like(rast) if need_rast else None, None,
                    torch.zeros_like(db) if need_db else None, None, None)
        # every pixel of grad_rast / grad_db is written by the kernel
        grad_rast = torch.empty_like(rast) if need_rast else None
        grad_db = torch.empty_like(db) if need_db else None
        dev = rast.device
        if grad_out is None:
            grad_out = torch.zeros((B, H, W, C), dtype=torch.float32, device=dev)
        grad_out = grad_out.contiguous()
        if nda > 0 and grad_da is None:
            grad_da = torch.zeros((B, H, W, 2 * nda), dtype=torch.float32, device=dev)
        gda = grad_da.contiguous() if nda > 0 else grad_out
        ga = grad_attr if grad_attr is not None else torch.zeros((1, C), dtype=torch.float32, device=dev)
        gr = grad_rast if grad_rast is not None else torch.empty_like(rast)
        gd = grad_db if grad_db is not None else (torch.empty_like(rast) if nda > 0 else rast.new_empty((1, 4)))
        run = tuning.INTERPOLATE[dev.type]["bwd_run"]
        _K_BWD(
            (B * H, (W + run - 1) // run),
            [rast, tri, attr.reshape(-1, C), ctx.astride, H * W, W, run, db, da_idx, grad_out.view(B * H * W, C),
             gda.view(B * H * W, gda.shape[-1]), int(grad_attr is not None), ga.view(-1, C), gr, gd],
            dev,
        )
        return grad_attr, grad_rast, None, grad_db, None, None


def interpolate(attr, rast, tri, rast_db=None, diff_attrs=None):
    """Interpolate vertex attributes (nvdiffrast.torch.interpolate-compatible). See the module docstring.

    Args:
        attr: float32 ``[V, C]``, ``[1, V, C]`` or ``[B, V, C]`` vertex attributes.
        rast: float32 ``[B, H, W, 4]`` rasterizer output (docs/conventions.md).
        tri: int32 ``[T, 3]``, the triangles given to the rasterizer.
        rast_db: float32 ``[B, H, W, 4]`` barycentric pixel derivatives (needed with ``diff_attrs``).
        diff_attrs: ``None``, ``"all"`` or a sequence of attribute indices whose pixel derivatives are output.

    Returns:
        ``(out [B, H, W, C], out_da [B, H, W, 2 * len(diff_attrs)])``, float32 on ``rast``'s device.
    """
    attr, rast, tri, rast_db, idx, astride = _parse(attr, rast, tri, rast_db, diff_attrs)
    da_idx = _da_index(idx, rast.device)
    return _InterpolateFn.apply(attr, rast, tri, rast_db, da_idx, astride)
