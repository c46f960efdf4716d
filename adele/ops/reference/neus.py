"""Slow float64 references of the NeuS alpha and compositing of :mod:`adele.render.neus` (tests only).

Plain per-ray Python loops over packed samples (ray after ray); world space as in docs/conventions.md.
"""

from __future__ import annotations

import math

import numpy as np


def _sig(x):
    return 1.0 / (1.0 + math.exp(-x)) if x >= 0 else math.exp(x) / (1.0 + math.exp(x))


def neus_alpha_ref(sdf, grad, dirs, dt, inv_s, ratio):
    """NeuS alpha per sample, float64 numpy [S]."""
    out = np.zeros(len(sdf))
    for i in range(len(sdf)):
        c = float(np.dot(dirs[i], grad[i]))
        it = -(max(0.5 - 0.5 * c, 0.0) * (1.0 - ratio) + max(-c, 0.0) * ratio)
        prev = _sig((sdf[i] - it * dt[i] * 0.5) * inv_s)
        nxt = _sig((sdf[i] + it * dt[i] * 0.5) * inv_s)
        out[i] = min(max((prev - nxt + 1e-5) / (prev + 1e-5), 0.0), 1.0)
    return out


def composite_ref(alpha, ray_count, values):
    """Weights w_i = alpha_i prod_{j<i}(1 - alpha_j) per ray and per-ray sums of w * values.

    alpha [S], ray_count [R] (samples packed in ray order), values [S,C]. Returns (w [S], sums [R,C],
    opacity [R]) in float64."""
    alpha = np.asarray(alpha, np.float64)
    values = np.asarray(values, np.float64).reshape(len(alpha), -1)
    w = np.zeros(len(alpha))
    sums = np.zeros((len(ray_count), values.shape[1]))
    opac = np.zeros(len(ray_count))
    i = 0
    for r, n in enumerate(ray_count):
        T = 1.0
        for _ in range(int(n)):
            w[i] = alpha[i] * T
            T *= 1.0 - alpha[i]
            sums[r] += w[i] * values[i]
            opac[r] += w[i]
            i += 1
    return w, sums, opac
