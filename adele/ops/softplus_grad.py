"""The softplus derivative ``g * d softplus(h) / dh`` as one Warp kernel, with a one-kernel backward.

:func:`softplus_grad` ``(g, h, beta, threshold) -> g * sigmoid(beta h)`` (``g`` where ``beta h >
threshold``) computes what torch's ``aten.softplus_backward`` computes -- the same formula,
``g * z / (z + 1)`` with ``z = exp(beta h)`` -- and is its reference in the tests
(:mod:`adele.ops.reference.softplus_grad`). It appears in the
backward pass of the SDF network's softplus layers, and when that backward is itself differentiated
(``create_graph=True``: analytic normals, the eikonal loss) torch's double backward of
``softplus_backward`` runs ~7 elementwise kernels over the [points, hidden] activations (and a bool
to float cast); here the double backward is one kernel that reads ``gg, g, h`` once and writes both
gradients:

- ``d/dg = gg * z / (z + 1)`` (``gg`` above the threshold);
- ``d/dh = gg * g * beta * z / (z + 1)^2`` (0 above the threshold).

float32 (contiguous or not; flattened), any device; deterministic (no atomics). Once differentiable:
a third derivative raises.
"""

from __future__ import annotations

import torch
from torch.autograd.function import once_differentiable

from ._launch import Kernel
from ._wp import check, wp
from .tuning import choose_backend

__all__ = ["softplus_grad", "softplus_grad_warp"]

wp.set_module_options({"enable_backward": False, "fuse_fp": False})


@wp.kernel
def _spg_fwd(g: wp.array(dtype=float), h: wp.array(dtype=float), beta: float, thr: float,
             out: wp.array(dtype=float)):
    i = wp.tid()
    x = h[i] * beta
    r = g[i]
    if x <= thr:
        z = wp.exp(x)
        r = r * z / (z + 1.0)
    out[i] = r


@wp.kernel
def _spg_bwd(gg: wp.array(dtype=float), g: wp.array(dtype=float), h: wp.array(dtype=float), beta: float,
             thr: float, need_g: int, need_h: int, dg: wp.array(dtype=float), dh: wp.array(dtype=float)):
    i = wp.tid()
    x = h[i] * beta
    a = gg[i]
    if x <= thr:
        z = wp.exp(x)
        q = 1.0 / (z + 1.0)
        if need_g != 0:
            dg[i] = a * z * q
        if need_h != 0:
            dh[i] = a * g[i] * beta * z * q * q
    else:
        if need_g != 0:
            dg[i] = a
        if need_h != 0:
            dh[i] = 0.0


_K_FWD = Kernel(_spg_fwd)
_K_BWD = Kernel(_spg_bwd)


def _flat(t: torch.Tensor) -> torch.Tensor:
    return t.contiguous().view(-1)


class _SoftplusGradFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, g, h, beta, threshold):
        out = torch.empty(h.shape, dtype=torch.float32, device=h.device)
        gf, hf = _flat(g), _flat(h)
        if hf.numel():
            _K_FWD(hf.numel(), [gf, hf, float(beta), float(threshold), out.view(-1)], hf.device)
        ctx.save_for_backward(gf, hf)
        ctx.meta = (float(beta), float(threshold), h.shape)
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, gg):
        gf, hf = ctx.saved_tensors
        beta, thr, shape = ctx.meta
        need_g, need_h = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        if gg is None or not (need_g or need_h):
            return None, None, None, None
        dg = torch.empty_like(hf) if need_g else None
        dh = torch.empty_like(hf) if need_h else None
        if hf.numel():
            _K_BWD(hf.numel(), [_flat(gg), gf, hf, beta, thr, int(need_g), int(need_h), dg if need_g else hf,
                                dh if need_h else hf], hf.device)
        return (None if dg is None else dg.view(shape), None if dh is None else dh.view(shape), None, None)


def softplus_grad_warp(g: torch.Tensor, h: torch.Tensor, beta: float, threshold: float = 20.0) -> torch.Tensor:
    """``aten.softplus_backward(g, h, beta, threshold)`` for float32 ``g``, ``h`` of one shape and device."""
    check("h", h, dtype=torch.float32, contiguous=False)
    check("g", g, dtype=torch.float32, shape=tuple(h.shape), device=h.device, contiguous=False)
    return _SoftplusGradFn.apply(g, h, beta, threshold)


def softplus_grad(g: torch.Tensor, h: torch.Tensor, beta: float, threshold: float = 20.0,
                  backend: str = "auto") -> torch.Tensor:
    """``aten.softplus_backward(g, h, beta, threshold)`` by ``backend``: ``"warp"`` (float32 only),
    ``"torch"``, or ``"auto"``: Warp for float32 CUDA tensors, torch otherwise -- on the 2-core CPU the
    single-threaded kernel loses to torch's vectorised first derivative (2M x 64: 688 vs 213 ms) while
    winning the double backward (1136 vs 2541 ms). ``ADELE_SOFTPLUS_GRAD=warp|torch`` overrides
    ``"auto"``."""
    warp_ok = h.is_cuda and g.dtype == h.dtype == torch.float32 and g.shape == h.shape
    if choose_backend(backend, "ADELE_SOFTPLUS_GRAD", warp_ok, "softplus_grad") == "warp":
        return softplus_grad_warp(g, h, beta, threshold)
    return torch.ops.aten.softplus_backward(g, h, beta, threshold)
