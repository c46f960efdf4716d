"""Pure-torch float64 reference of depth-offset sampling (paper App. A "Depth Offset Sampling").

Reference for :func:`adele.ops.offset_sampling.offset_sample`; see that docstring for the full
definition (indexing, epsilons). Conventions: docs/conventions.md (rays ``X = o + t d``, ``t`` the
distance along the unit direction, SDF negative inside, outward unit normals).
"""

from __future__ import annotations

import torch

#: ``|n.d|`` is clamped to at least this (sign kept; ``n.d == 0`` -> ``-ND_EPS``, front-facing).
ND_EPS = 1e-2
#: interval midpoints ``alpha`` are clamped to ``[ALPHA_EPS, 1 - ALPHA_EPS]`` before the logit.
ALPHA_EPS = 1e-6


def stratified_cuts(u: torch.Tensor, n_samples: int) -> torch.Tensor:
    """[P, N+1] cut points ``T_0 = 0 <= T_1 <= ... <= T_N = 1``; ``T_i = (i - 1 + u_i) / (N - 1)``
    for ``i = 1..N-1`` from ``u`` [P, N-1] uniform in [0, 1]."""
    p = u.shape[0]
    n = n_samples
    zero = u.new_zeros(p, 1)
    one = u.new_ones(p, 1)
    if n == 1:
        return torch.cat([zero, one], 1)
    i = torch.arange(n - 1, dtype=u.dtype, device=u.device)
    return torch.cat([zero, (i[None] + u) / (n - 1), one], 1)


def offset_sample_ref(t0, normal, origin, direction, sigma, n_samples: int, u, nd_eps: float = ND_EPS,
                      alpha_eps: float = ALPHA_EPS):
    """Reference depth-offset sampling; returns ``(x [P,N,3], t [P,N], weights [P,N])``.

    ``t0`` [P], ``normal``/``origin``/``direction`` [P,3], ``sigma`` scalar tensor, ``u`` [P, N-1].
    Differentiable through torch autograd (``weights`` depend on ``u`` only).
    """
    cuts = stratified_cuts(u, n_samples)  # [P, N+1]
    w = cuts[:, 1:] - cuts[:, :-1]
    alpha = (0.5 * (cuts[:, 1:] + cuts[:, :-1])).clamp(alpha_eps, 1.0 - alpha_eps)
    logit = torch.log((1.0 - alpha) / alpha)
    nd = (normal * direction).sum(-1)
    eps = torch.full_like(nd, nd_eps)
    nd_c = torch.where(nd.abs() < nd_eps, torch.where(nd > 0, eps, -eps), nd)
    t = t0[:, None] + logit / (nd_c[:, None] * sigma.reshape(()))
    x = origin[:, None, :] + t[..., None] * direction[:, None, :]
    return x, t, w
