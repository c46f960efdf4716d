"""Real spherical-harmonics encoding of directions as one Warp kernel (convention: :mod:`adele.model.sh`).

:func:`sh_encode_warp` ``(d [..., 3] float32, degree, normalize, eps) -> [..., degree**2] float32`` computes
what :func:`adele.ops.reference.sh_encode.sh_encode_ref` computes -- the same polynomials in the same operation
order, FMA contraction off -- in one pass per direction: it reads 12 bytes and writes ``4 degree**2``
bytes per direction, where the torch ops run ~40 elementwise kernels forward (and keep ~15 intermediate
[...] tensors for the backward) and ~80 backward at degree 4.

Backward: Warp's generated adjoint of the forward kernel (launched with ``adjoint=True``; the forward's
stores are not replayed), one thread per direction, so ``grad_d`` gets exactly one contribution per
element (deterministic). Once differentiable: nothing in training differentiates the SH gradient again
(the normal's own second derivative comes from the SDF graph, not from here); a second backward raises.

Normalisation (``normalize``): ``u = d / max(|d|, eps)`` with ``|d| = sqrt(x^2 + y^2 + z^2)``; below
``eps`` the gradient is ``1 / eps`` times the identity (torch's ``clamp_min`` backward), so a zero
direction gives finite values and gradients.
"""

from __future__ import annotations

import torch
from torch.autograd.function import once_differentiable

from ._launch import Kernel
from ._wp import check, wp
from .reference.sh_encode import (MAX_DEGREE, _C00, _C1, _C2_0, _C2_2, _C2_2b, _C3_0, _C3_1, _C3_2, _C3_2b, _C3_3, _C4_0, _C4_1,
                     _C4_2, _C4_2b, _C4_3, _C4_4, _C4_4b)

__all__ = ["sh_encode_warp"]

wp.set_module_options({"fuse_fp": False})

_c = {k: wp.constant(float(v)) for k, v in dict(
    c00=_C00, c1=_C1, c2_2=_C2_2, c2_0=_C2_0, c2_2b=_C2_2b, c3_3=_C3_3, c3_2=_C3_2, c3_1=_C3_1, c3_0=_C3_0,
    c3_2b=_C3_2b, c4_4=_C4_4, c4_3=_C4_3, c4_2=_C4_2, c4_1=_C4_1, c4_0=_C4_0, c4_2b=_C4_2b, c4_4b=_C4_4b).items()}
C00, C1, C2_2, C2_0, C2_2B = _c["c00"], _c["c1"], _c["c2_2"], _c["c2_0"], _c["c2_2b"]
C3_3, C3_2, C3_1, C3_0, C3_2B = _c["c3_3"], _c["c3_2"], _c["c3_1"], _c["c3_0"], _c["c3_2b"]
C4_4, C4_3, C4_2, C4_1, C4_0, C4_2B, C4_4B = (_c["c4_4"], _c["c4_3"], _c["c4_2"], _c["c4_1"], _c["c4_0"],
                                             _c["c4_2b"], _c["c4_4b"])


@wp.kernel
def _sh_fwd(d: wp.array(dtype=wp.vec3), degree: int, normalize: int, eps: float, out: wp.array2d(dtype=float)):
    # one direction per thread; out[i, l*l + l + m] (docstring of adele.model.sh)
    i = wp.tid()
    v = d[i]
    x = v[0]
    y = v[1]
    z = v[2]
    if normalize != 0:
        s = x * x + y * y + z * z
        n = eps
        if s > eps * eps:
            n = wp.sqrt(s)
        x = x / n
        y = y / n
        z = z / n
    out[i, 0] = C00
    if degree > 1:
        out[i, 1] = (-C1) * y
        out[i, 2] = C1 * z
        out[i, 3] = (-C1) * x
    if degree > 2:
        xx = x * x
        yy = y * y
        zz = z * z
        xy = x * y
        yz = y * z
        xz = x * z
        out[i, 4] = C2_2 * xy
        out[i, 5] = (-C2_2) * yz
        out[i, 6] = C2_0 * (3.0 * zz - 1.0)
        out[i, 7] = (-C2_2) * xz
        out[i, 8] = C2_2B * (xx - yy)
        if degree > 3:
            out[i, 9] = ((-C3_3) * y) * (3.0 * xx - yy)
            out[i, 10] = (C3_2 * xy) * z
            out[i, 11] = ((-C3_1) * y) * (5.0 * zz - 1.0)
            out[i, 12] = (C3_0 * z) * (5.0 * zz - 3.0)
            out[i, 13] = ((-C3_1) * x) * (5.0 * zz - 1.0)
            out[i, 14] = (C3_2B * z) * (xx - yy)
            out[i, 15] = ((-C3_3) * x) * (xx - 3.0 * yy)
        if degree > 4:
            out[i, 16] = (C4_4 * xy) * (xx - yy)
            out[i, 17] = ((-C4_3) * yz) * (3.0 * xx - yy)
            out[i, 18] = (C4_2 * xy) * (7.0 * zz - 1.0)
            out[i, 19] = ((-C4_1) * yz) * (7.0 * zz - 3.0)
            out[i, 20] = C4_0 * (((35.0 * zz) * zz - 30.0 * zz) + 3.0)
            out[i, 21] = ((-C4_1) * xz) * (7.0 * zz - 3.0)
            out[i, 22] = (C4_2B * (xx - yy)) * (7.0 * zz - 1.0)
            out[i, 23] = ((-C4_3) * xz) * (xx - 3.0 * yy)
            out[i, 24] = C4_4B * ((xx * xx - (6.0 * xx) * yy) + yy * yy)


_K_FWD = Kernel(_sh_fwd)
_K_ADJ = Kernel(_sh_fwd, adjoint=True)  # its generated adjoint: the backward


def _check(d: torch.Tensor, degree: int):
    check("d", d, dtype=torch.float32, contiguous=False)
    if d.dim() < 1 or d.shape[-1] != 3:
        raise ValueError(f"sh_encode_warp: expected [..., 3] directions, got {list(d.shape)}")
    if not 1 <= degree <= MAX_DEGREE:
        raise ValueError(f"sh_encode_warp: degree must be in 1..{MAX_DEGREE}, got {degree}")


class _SHEncodeFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, d, degree, normalize, eps):
        d2 = d.reshape(-1, 3).contiguous()
        p, k = d2.shape[0], degree * degree
        out = torch.empty(p, k, dtype=torch.float32, device=d.device)
        if p:
            _K_FWD(p, [d2, degree, int(normalize), float(eps), out], d2.device)
        ctx.save_for_backward(d2)
        ctx.meta = (degree, int(normalize), float(eps), d.shape)
        ctx.set_materialize_grads(False)
        return out.view(*d.shape[:-1], k)

    @staticmethod
    @once_differentiable
    def backward(ctx, g):
        (d2,) = ctx.saved_tensors
        degree, normalize, eps, shape = ctx.meta
        if g is None or not ctx.needs_input_grad[0]:
            return None, None, None, None
        p = d2.shape[0]
        g2 = g.reshape(p, degree * degree)  # any strides (e.g. a column slice of a concatenation's gradient): no copy
        gd = torch.zeros_like(d2)
        if p:
            # the primal `out` slot is never written by the adjoint (stores are not replayed): g2 fills it
            _K_ADJ(p, [d2, degree, normalize, eps, g2, gd, 0, 0, 0.0, g2], d2.device)
        return gd.view(shape), None, None, None


def sh_encode_warp(d: torch.Tensor, degree: int = 4, normalize: bool = True, eps: float = 1e-12) -> torch.Tensor:
    """Real SH basis of directions ``d`` [..., 3] float32 (any device) -> [..., degree**2] float32.

    Same arguments and values (up to float rounding of the normalisation) as
    :func:`adele.ops.reference.sh_encode.sh_encode_ref`; differentiable once w.r.t. ``d``."""
    _check(d, degree)
    return _SHEncodeFn.apply(d, int(degree), bool(normalize), float(eps))
