"""Slow, obviously-correct float64 numpy references for :mod:`adele.ops.occupancy` (tests only).

Same grid layout and marching rules as documented in :mod:`adele.ops.occupancy`; world space as in
docs/conventions.md.
"""

from __future__ import annotations

import numpy as np

from ..occupancy import ROI_BALL, GridSpec


def roi_interval_ref(o, d, spec: GridSpec, near=0.0, far=1e10):
    """(t_a, t_b) for one ray (float64); empty when t_a >= t_b."""
    o = np.asarray(o, np.float64)
    d = np.asarray(d, np.float64)
    lo = np.asarray(spec.lo, np.float64)
    hi = np.asarray(spec.hi, np.float64)
    t0, t1 = -np.inf, np.inf
    for a in range(3):
        if abs(d[a]) < 1e-20:
            if o[a] < lo[a] or o[a] > hi[a]:
                return np.inf, -np.inf
        else:
            ta, tb = (lo[a] - o[a]) / d[a], (hi[a] - o[a]) / d[a]
            t0, t1 = max(t0, min(ta, tb)), min(t1, max(ta, tb))
    t0, t1 = max(t0, near), min(t1, far)
    if spec.roi_kind == ROI_BALL:
        oc = o - np.asarray(spec.roi_center, np.float64)
        a, b, c = d @ d, oc @ d, oc @ oc - spec.roi_radius**2
        disc = b * b - a * c
        if disc < 0:
            return np.inf, -np.inf
        s = np.sqrt(disc)
        t0, t1 = max(t0, (-b - s) / a), min(t1, (-b + s) / a)
    return t0, t1


def cell_index_ref(x, spec: GridSpec):
    """Flat cell index per point (float64 [N,3]) or -1 outside the grid box."""
    x = np.atleast_2d(np.asarray(x, np.float64))
    f = (x - np.asarray(spec.lo, np.float64)) / spec.cell
    inside = np.all((f >= 0) & (f <= spec.res), axis=1)
    ijk = np.minimum(np.floor(f).astype(np.int64), spec.res - 1)
    idx = (ijk[:, 0] * spec.res + ijk[:, 1]) * spec.res + ijk[:, 2]
    return np.where(inside, idx, -1)


def pack_bits_ref(occ_bool, spec: GridSpec):
    """int32 words of the bit-packed boolean grid (flat index order)."""
    flat = np.asarray(occ_bool, bool).reshape(-1)
    words = np.zeros(spec.num_words, np.uint64)
    for c in np.nonzero(flat)[0]:
        words[c >> 5] |= np.uint64(1) << np.uint64(c & 31)
    return words.astype(np.uint32).view(np.int32)


def march_ref(rays_o, rays_d, spec: GridSpec, occ_bool, step, near=0.0, far=1e10, max_samples=1280, jitter=None):
    """Reference sampler. Returns (ray_idx int64 [S], t float64 [S], dt float64 [S], count int64 [R])."""
    rays_o = np.asarray(rays_o, np.float64)
    rays_d = np.asarray(rays_d, np.float64)
    flat = None if occ_bool is None else np.asarray(occ_bool, bool).reshape(-1)
    ri, ts, counts = [], [], []
    for r in range(rays_o.shape[0]):
        ta, tb = roi_interval_ref(rays_o[r], rays_d[r], spec, near, far)
        if not tb > ta:
            counts.append(0)
            continue
        u = 0.0 if jitter is None else float(jitter[r])
        nmax = int(np.floor((tb - ta) / step)) + 2
        k = np.arange(nmax, dtype=np.float64)
        a = ta + (k + u) * step
        ok = a + step <= tb
        tm = a[ok] + 0.5 * step
        if flat is not None and tm.size:
            c = cell_index_ref(rays_o[r] + tm[:, None] * rays_d[r], spec)
            keep = c >= 0
            keep[keep] = flat[c[keep]]
            tm = tm[keep]
        tm = tm[:max_samples]
        ri.append(np.full(tm.size, r))
        ts.append(tm)
        counts.append(tm.size)
    ray_idx = np.concatenate(ri) if ri else np.zeros(0, np.int64)
    t = np.concatenate(ts) if ts else np.zeros(0)
    return ray_idx, t, np.full(t.size, float(step)), np.asarray(counts, np.int64)
