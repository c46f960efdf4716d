"""Depth-offset sampling (paper §3.4 and App. A "Depth Offset Sampling") as Warp kernels wrapped in
a torch autograd Function.

Conventions (docs/conventions.md): a pixel's ray is ``X = o + t d`` with ``d`` the unit direction and
``t`` the distance along it; ``t0`` is the ray parameter of the rasterized surface point (e.g. the
interpolated camera depth divided by ``d_cam . e_z``); ``n`` is the unit outward surface normal (SDF
negative inside), so for a front-facing surface seen from outside ``n . d < 0``.

Model. Locally planar SDF along the ray ``f(t) = (n . d)(t - t0)``, opacity
``Psi(t) = 1 / (1 + exp(sigma f(t)))``, inverse ``Psi^-1(alpha) = t0 + log((1 - alpha)/alpha) /
((n . d) sigma)``.

Indexing (resolves the paper's n vs n+1 intervals). ``N = n_samples`` counts colour evaluations:
``[0, 1]`` is cut into N intervals by ``T_0 = 0 <= T_1 <= ... <= T_{N-1} <= T_N = 1`` where the
N - 1 inner cuts are stratified, ``T_i = (i - 1 + u_i) / (N - 1)``, ``u_i ~ U[0, 1)`` (i.e.
``T_i ~ U((i-1)/(N-1), i/(N-1))``; the paper's scheme with ``n = N - 1`` cut points). Sample ``i``
(``0 <= i < N``) sits at the interval midpoint ``alpha_i = (T_i + T_{i+1}) / 2``:
``t_i = Psi^-1(alpha_i)``, ``x_i = o + t_i d``, weight ``w_i = T_{i+1} - T_i`` (weights sum to 1).
``N = 1`` gives ``alpha = 1/2``, ``t = t0`` (the surface point) with weight 1.

Guards. ``n . d`` is replaced by ``sign(n . d) * nd_eps`` when ``|n . d| < nd_eps`` (default
``ND_EPS = 1e-2``; ``n . d == 0`` counts as front-facing, ``-nd_eps``), so grazing rays give offsets of
at most ``log((1-a)/a) / (nd_eps sigma)`` and no inf/NaN; inside the clamp the gradient to ``n`` and
``d`` through ``n . d`` is zero. ``alpha`` is clamped to ``[alpha_eps, 1 - alpha_eps]`` (default
``1e-6``) so a cut at exactly 0 or 1 stays finite (its weight is 0 anyway). ``sigma`` must be > 0 (not
checked, to avoid a host sync; parametrise it e.g. as ``exp(log_sigma)``).

Gradients flow to ``t0``, ``normal``, ``origin``, ``direction`` and ``sigma`` (those that require
grad) through ``x`` and ``t``; ``weights`` depend on the random numbers only and are
non-differentiable. Backward is a hand-written per-pixel adjoint kernel (tests compare it with
Warp's ``wp.Tape`` adjoint of the forward kernel and with the float64 reference); ``sigma``'s
gradient is reduced from per-pixel partials with ``torch.sum`` (no float atomics: deterministic).
Forward and backward are deterministic given ``u`` (or the torch ``generator``'s state).
"""

from __future__ import annotations

from typing import Any

import torch
from torch.autograd.function import once_differentiable

from ._launch import Kernel
from ._wp import check, wp
from .reference.offset_sampling import ALPHA_EPS, ND_EPS

__all__ = ["ALPHA_EPS", "ND_EPS", "offset_sample"]


@wp.func
def _cut(u: Any, p: int, i: int, n: int):
    # T_i for 0 <= i <= n (see module docstring); u is [P, n-1]
    one = u.dtype(1.0)
    r = u.dtype(0.0)
    if i >= n:
        r = one
    elif i > 0:
        r = (u.dtype(i - 1) + u[p, i - 1]) / u.dtype(n - 1)
    return r


@wp.func
def _logit_mid(a: Any, b: Any, aeps: Any):
    # log((1 - alpha) / alpha) at the clamped midpoint alpha = (a + b) / 2
    one = type(a)(1.0)
    alpha = wp.clamp(type(a)(0.5) * (a + b), aeps, one - aeps)
    return wp.log((one - alpha) / alpha)


@wp.func
def _clamp_nd(nd: Any, eps: Any):
    r = nd
    if wp.abs(nd) < eps:
        if nd > type(nd)(0.0):
            r = eps
        else:
            r = -eps
    return r


@wp.kernel
def _offset_fwd(
    t0: wp.array(dtype=Any),
    normal: wp.array(dtype=Any),
    origin: wp.array(dtype=Any),
    direction: wp.array(dtype=Any),
    sigma: wp.array(dtype=Any),
    u: wp.array2d(dtype=Any),
    n: int,
    nd_eps: Any,
    alpha_eps: Any,
    x: wp.array2d(dtype=Any),
    t: wp.array2d(dtype=Any),
    w: wp.array2d(dtype=Any),
):
    p = wp.tid()
    d = direction[p]
    o = origin[p]
    ndc = _clamp_nd(wp.dot(normal[p], d), nd_eps)
    inv = type(nd_eps)(1.0) / (ndc * sigma[0])
    tp = t0[p]
    for i in range(n):
        a = _cut(u, p, i, n)
        b = _cut(u, p, i + 1, n)
        ti = tp + _logit_mid(a, b, alpha_eps) * inv
        t[p, i] = ti
        x[p, i] = o + ti * d
        w[p, i] = b - a


@wp.kernel(enable_backward=False)
def _offset_bwd(
    t0: wp.array(dtype=Any),
    normal: wp.array(dtype=Any),
    direction: wp.array(dtype=Any),
    sigma: wp.array(dtype=Any),
    u: wp.array2d(dtype=Any),
    n: int,
    nd_eps: Any,
    alpha_eps: Any,
    gx: wp.array2d(dtype=Any),
    gt: wp.array2d(dtype=Any),
    g_t0: wp.array(dtype=Any),
    g_normal: wp.array(dtype=Any),
    g_origin: wp.array(dtype=Any),
    g_direction: wp.array(dtype=Any),
    g_sigma: wp.array(dtype=Any),
):
    p = wp.tid()
    d = direction[p]
    nrm = normal[p]
    nd = wp.dot(nrm, d)
    ndc = _clamp_nd(nd, nd_eps)
    s = sigma[0]
    inv = type(nd_eps)(1.0) / (ndc * s)
    tp = t0[p]
    zero = type(nd_eps)(0.0)
    sum_g = zero  # sum_i G_i,   G_i = dL/dt_i (direct + through x_i)
    sum_gl = zero  # sum_i G_i * logit_i
    go = type(d)()
    gd = type(d)()
    for i in range(n):
        a = _cut(u, p, i, n)
        b = _cut(u, p, i + 1, n)
        li = _logit_mid(a, b, alpha_eps)
        ti = tp + li * inv
        gxi = gx[p, i]
        gi = gt[p, i] + wp.dot(gxi, d)
        sum_g += gi
        sum_gl += gi * li
        go += gxi
        gd += ti * gxi
    # t_i = t0 + l_i / (ndc s):  dt/ds = -l/(ndc s^2),  dt/dnd = -l/(nd^2 s) (0 when clamped)
    g_nd = zero
    if ndc == nd:
        g_nd = -sum_gl * inv / nd
    g_t0[p] = sum_g
    g_origin[p] = go
    g_direction[p] = gd + g_nd * nrm
    g_normal[p] = g_nd * d
    g_sigma[p] = -sum_gl * inv / s


_F = {torch.float32: (wp.float32, wp.vec3f), torch.float64: (wp.float64, wp.vec3d)}
# concrete overloads per torch dtype, launched through adele.ops._launch
_K: dict = {}
for _dt, (_s, _v) in _F.items():
    _a, _a2, _av, _av2 = wp.array(dtype=_s), wp.array2d(dtype=_s), wp.array(dtype=_v), wp.array2d(dtype=_v)
    _K[_dt] = dict(
        fwd=Kernel(wp.overload(
            _offset_fwd,
            dict(t0=_a, normal=_av, origin=_av, direction=_av, sigma=_a, u=_a2, nd_eps=_s, alpha_eps=_s,
                 x=_av2, t=_a2, w=_a2),
        )),
        bwd=Kernel(wp.overload(
            _offset_bwd,
            dict(t0=_a, normal=_av, direction=_av, sigma=_a, u=_a2, nd_eps=_s, alpha_eps=_s, gx=_av2, gt=_a2,
                 g_t0=_a, g_normal=_av, g_origin=_av, g_direction=_av, g_sigma=_a),
        )),
    )


def _u_arg(u: torch.Tensor, p: int, n: int) -> torch.Tensor:
    # [P, N-1] randoms as a Warp-viewable 2D tensor; N == 1 needs none (a [1,1] dummy is passed)
    if n == 1:
        return u.new_zeros(1, 1)
    return u[:, : n - 1].contiguous()


class _OffsetSampleFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, t0, normal, origin, direction, sigma, u, n, nd_eps, alpha_eps):
        p = t0.shape[0]
        dev = t0.device
        x = torch.empty(p, n, 3, dtype=t0.dtype, device=dev)
        t = torch.empty(p, n, dtype=t0.dtype, device=dev)
        w = torch.empty(p, n, dtype=t0.dtype, device=dev)
        if p:
            _K[t0.dtype]["fwd"](p, [t0, normal, origin, direction, sigma, u, n, nd_eps, alpha_eps, x, t, w], dev)
        ctx.save_for_backward(t0, normal, direction, sigma, u)
        ctx.n, ctx.nd_eps, ctx.alpha_eps = n, nd_eps, alpha_eps
        ctx.mark_non_differentiable(w)
        ctx.set_materialize_grads(False)  # backward takes None for outputs without a gradient
        return x, t, w

    @staticmethod
    @once_differentiable
    def backward(ctx, gx, gt, _gw):
        t0, normal, direction, sigma, u = ctx.saved_tensors
        n = ctx.n
        p = t0.shape[0]
        gx = torch.zeros(p, n, 3, dtype=t0.dtype, device=t0.device) if gx is None else gx.contiguous()
        gt = torch.zeros(p, n, dtype=t0.dtype, device=t0.device) if gt is None else gt.contiguous()
        g_t0 = torch.empty_like(t0)
        g_n = torch.empty_like(normal)
        g_o = torch.empty_like(normal)
        g_d = torch.empty_like(direction)
        g_s = torch.empty_like(t0)
        if p:
            _K[t0.dtype]["bwd"](p, [t0, normal, direction, sigma, u, n, ctx.nd_eps, ctx.alpha_eps, gx, gt, g_t0, g_n,
                                    g_o, g_d, g_s], t0.device)
        need = ctx.needs_input_grad
        g_sigma = g_s.sum().reshape(sigma.shape) if need[4] else None
        return (g_t0 if need[0] else None, g_n if need[1] else None, g_o if need[2] else None,
                g_d if need[3] else None, g_sigma, None, None, None, None)


def offset_sample(
    t0: torch.Tensor,
    normal: torch.Tensor,
    origin: torch.Tensor,
    direction: torch.Tensor,
    sigma: torch.Tensor,
    n_samples: int,
    u: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
    nd_eps: float = ND_EPS,
    alpha_eps: float = ALPHA_EPS,
):
    """Depth-offset samples around the rasterized surface (module docstring; docs/conventions.md).

    Args:
        t0: [P] float32/float64 ray parameter of the surface point per pixel.
        normal: [P,3] unit outward surface normal.
        origin: [P,3] ray origins (camera centre).
        direction: [P,3] unit ray directions.
        sigma: scalar tensor (shape [] or [1]), learnable sharpness, > 0.
        n_samples: N >= 1, colour evaluations per pixel.
        u: optional [P, N-1] uniforms in [0, 1) for the stratified cuts (a [P, N] tensor is accepted,
            its last column ignored); drawn with ``torch.rand(..., generator=generator)`` on the
            inputs' device when omitted.
        generator: torch generator used when ``u`` is None (determinism given its seed).
        nd_eps, alpha_eps: guards (module docstring).

    Returns:
        ``(x [P,N,3], t [P,N], weights [P,N])``: sample positions ``x = o + t d``, their ray
        parameters, and blending weights ``T_{i+1} - T_i`` (sum to 1 per pixel, non-differentiable).
    """
    check("t0", t0, dtype=(torch.float32, torch.float64), ndim=1)
    p, dt, dev = t0.shape[0], t0.dtype, t0.device
    for name, a in (("normal", normal), ("origin", origin), ("direction", direction)):
        check(name, a, dtype=dt, shape=(p, 3), device=dev)
    check("sigma", sigma, dtype=dt, device=dev)
    if sigma.numel() != 1 or sigma.dim() > 1:
        raise ValueError(f"sigma: expected a scalar tensor (shape [] or [1]), got shape {list(sigma.shape)}")
    n = int(n_samples)
    if n < 1 or n != n_samples:
        raise ValueError(f"n_samples: expected an integer >= 1, got {n_samples}")
    if u is None:
        u = torch.rand(p, n - 1, dtype=dt, device=dev, generator=generator)
    else:
        check("u", u, dtype=dt, ndim=2, device=dev, contiguous=False)
        if u.shape[0] != p or u.shape[1] not in (n - 1, n):
            raise ValueError(f"u: expected shape [{p},{n - 1}] (or [{p},{n}]), got {list(u.shape)}")
    u = _u_arg(u.detach(), p, n)
    return _OffsetSampleFn.apply(t0, normal, origin, direction, sigma.reshape(1) if sigma.dim() == 0 else sigma,
                                 u, n, float(nd_eps), float(alpha_eps))
