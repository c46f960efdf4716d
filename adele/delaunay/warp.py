"""Delaunay tetrahedralisation in NVIDIA Warp (CUDA, or serially on the CPU with the same code) with
exact predicates, and incremental repair after the points moved.

Conventions: docs/conventions.md (tets [a, b, c, d] positively oriented, det[b-a, c-a, d-a] > 0).
No torch autograd here: a triangulation is not differentiable.

Algorithm
---------
* **Exact arithmetic on snapped points.** Points are snapped to an integer lattice over their bounding
  box: ``q = rint((p - lo) * s)`` with one scale ``s = (2^50 - 1) / max extent`` for all three axes
  (so spheres stay spheres and a rectilinear lattice stays exactly co-spherical / coplanar). The
  triangulation is the *exact* Delaunay tetrahedralisation of the snapped points (resolution
  8.9e-16 x the largest extent, the float64 resolution at the far end of the box; it can differ from
  the one of the unsnapped input only for configurations co-spherical to within that). Orientation and
  insphere tests are float64 determinants with a static error bound (``|det| > c * permanent``,
  c ~ 100x the rounding bound; differences of snapped coordinates are exact in float64) and an exact
  fallback in 288-bit integer arithmetic (12 balanced limbs of 24 bits in int64, see ``_bmul``).
* **Symbolic perturbation.** Co-spherical sets are resolved by perturbing the lifted coordinate
  ``|q_i|^2`` by ``eps^(i+1)`` (a point with a smaller index is lifted more): the insphere test never
  returns 0 (a 0 determinant is decided by the first non-zero cofactor, an orientation of 4 of the 5
  points, in index order). This is a regular triangulation with infinitesimal weights, unique and a
  refinement of the Delaunay subdivision, so every thread makes the same decisions and no flat tet is
  emitted for exactly co-spherical input (orientation is not perturbed: coplanar points never form a tet).
* **Stars.** One thread per point ``p`` computes the star of ``p`` (all Delaunay tets incident to it)
  independently: nearest neighbour ``q`` (its diametral ball is empty, so ``pq`` is a Delaunay edge);
  the sphere pencil through ``p, q`` grown along ``u = (p - q) x w`` (``w`` a pseudo-random vector
  in {-1, 0, 1}^3; exact ties are ordered by the same symbolic perturbation) hits a first point ``r``,
  a Delaunay triangle; gift-wrapping across the faces of the star around ``p`` (an open-edge list of the link,
  at most ``LINK_CAP`` entries) finds each next tet as the apex of maximal empty circumsphere on the
  positive side of the face. Each tet is written once, by one of its 4 vertices chosen by a hash of the
  tet. One kernel, deterministic output order (by owner point, then growth order).
* **Waves** (default full build): the stars of one seed point per 4x4x4-cell block give a set of
  Delaunay tets; their unmatched faces are the open faces of gift-wrapping waves: each open face gets
  the tet of its apex (same exact search), new tets are de-duplicated (sorted 64-bit tet hashes with an
  exact tie check), their faces pair with the open faces and with each other (sorted face keys), the
  unpaired ones open the next wave. Each tet is found ~1.5 times instead of 4 (2.5x faster than stars
  on the CPU path); tens of waves. Falls back to stars on an inconsistency.
* **Apex search.** Points are bucketed in a uniform grid (about ``occupancy`` points per cell, sorted by
  cell with ``wp.utils.radix_sort_pairs``); a search visits cells in Chebyshev rings around the face
  centroid, pruning cells on the negative side of the face plane and outside the current best
  sphere (with rigorous float margins), and stops when the covered cube contains the part of the best
  sphere on the positive side. After ``KF`` rings it continues over rings of 4x4x4-cell blocks with
  tight point bounds (so hull faces, with no apex, are proven empty cheaply).
* **Repair** (:func:`repair`): after the points moved, every tet of the previous triangulation is
  checked (exact orientation), every interior face (exact insphere of the opposite apex) and every hull
  edge (convexity); failing tets form a cavity. *Cavity regrowth* (default): kept tets with a hull face
  must have no point beyond it and kept tets on the cavity an empty circumsphere (exact sphere search),
  else they join the cavity; then every kept tet is Delaunay (a point inside a kept sphere could be
  reached across locally Delaunay kept faces until a cavity or hull face, contradicting the checks), and
  the cavity is refilled by the waves above from its open faces (one exact apex search per new tet).
  *Star closure* (second path, also for points the old tets left out): the vertices of failing elements
  form a set S whose stars are recomputed; kept tets (no vertex in S) and new star tets are merged once
  the stars agree on every vertex outside S (else those vertices join S, repeat). The result is
  certified (every face matched by two oppositely oriented tets or on the hull, all faces locally
  Delaunay, all tets positive, all hull edges convex, all points used: by the Delaunay lemma this is
  the Delaunay tetrahedralisation); otherwise a full rebuild runs (logged).
* **Output**: int32 tets positive for the snapped points; deterministic (sorted keys, scans, no
  float atomics). Every decision that shapes the result is exact, so CPU and CUDA give the same tets
  (``test_cpu_cuda_agree``; in a repair, float-only conditioning limits can change which tets are
  regrown, hence their order, not the set).

Limits: at most ``MAX_POINTS`` = 2^21 - 1 points (face keys pack 3 x 21 bits); a star whose link needs
more than ``LINK_CAP_BIG`` open edges fails the build (reported; :mod:`adele.delaunay` then falls
back to scipy). Exact duplicates after snapping are reported as ``missing`` (the front end jitters them).
Cold compile: ~5-15 s on the CPU (LLVM), ~20 s for sm_90 (NVRTC) when the kernels were one Warp module; they
are now spread over the modules of :data:`WARP_MODULES`, compiled side by side by the kernel preload; cached
afterwards.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from adele.kernels._wp import wp

logger = logging.getLogger("adele.tetgrid")

__all__ = ["WarpDelaunay", "WarpResult", "WarpDelaunayError", "triangulate_warp", "triangulate_dl", "repair",
           "warp_device_default", "MAX_POINTS", "QBITS"]

_OPTIONS = {"enable_backward": False, "max_unroll": 1}
wp.set_module_options(_OPTIONS)

# The kernels are spread over five Warp modules (the rest stays in this file's module) so that a cold
# compile runs in parallel (adele.train.kernel_preload): one module took ~20 s for sm_90 and 8-12 s on
# the development VM's CPU, split 3.5 s (the rest) / 4.1 s (star) / 2.2 s (apex) / 2.3 s (check) /
# 1.0 s (waves) there. Functions are compiled into each module that calls them; the kernels are the same.
_M_STAR = "adele_delaunay_star"  # the gift-wrapping star kernel
_M_APEX = "adele_delaunay_apex"  # apex searches: single faces, waves, hull proofs, conflict regions
_M_CHECK = "adele_delaunay_check"  # exact predicate checks of a triangulation and the face matchings
_M_WAVES = "adele_delaunay_waves"  # the wave bookkeeping (keys, de-duplication, open faces)
#: every Warp module holding this file's kernels (compile them all before the first build)
WARP_MODULES = (__name__, _M_STAR, _M_APEX, _M_CHECK, _M_WAVES)
for _m in WARP_MODULES[1:]:
    wp.set_module_options(_OPTIONS, module=_m)

QBITS = 50
MAX_POINTS = (1 << 21) - 1
LINK_CAP = 128  # open edges of a star's link (first pass)
LINK_CAP_BIG = 16384  # retry of the stars that overflowed
SPATIAL_SORT = True  # sort each wave's open faces by grid cell (coherent GPU searches; negligible on the CPU)
SCRATCH_EDGES = 1 << 25  # open-edge scratch entries per launch (batches the first pass)
KF = 2  # fine rings before the block rings
BLOCK = 4  # cells per block edge


def _adaptive_default() -> bool:
    """``ADELE_DELAUNAY_ADAPTIVE`` = 1 / 0: the default of ``adaptive`` (:class:`WarpDelaunay`) for every
    caller, the tet grid's rebuilds included (unset: off); anything else is refused."""
    import os

    v = os.environ.get("ADELE_DELAUNAY_ADAPTIVE", "0").strip().lower()
    if v not in ("0", "1", "true", "false", ""):
        raise ValueError(f"ADELE_DELAUNAY_ADAPTIVE must be 0 or 1, got {v!r}")
    return v in ("1", "true")

# status bits of a star
ST_NN = 1
ST_PENCIL = 2
ST_FIRST = 4
ST_OVERFLOW = 8
ST_ITER = 16

_NLIMB = 12
_big = wp.types.vector(length=_NLIMB, dtype=wp.int64)

_HUGE = 1.0e300
# float64 constants (an inline wp.float64(1.0 - 1e-9) would be evaluated in float32)
_F_1P12 = wp.constant(wp.float64(1.0 + 1.0e-12))
_F_1M12 = wp.constant(wp.float64(1.0 - 1.0e-12))
_F_1P9 = wp.constant(wp.float64(1.0 + 1.0e-9))
_F_1M9 = wp.constant(wp.float64(1.0 - 1.0e-9))
_F_1P6 = wp.constant(wp.float64(1.000001))
_F_E13 = wp.constant(wp.float64(1.0e-13))
_F_E14 = wp.constant(wp.float64(1.0e-14))
_F_E4 = wp.constant(wp.float64(1.0e-4))
_F_E6 = wp.constant(wp.float64(1.0e-6))
_F_E9 = wp.constant(wp.float64(1.0e-9))
_F_3E4 = wp.constant(wp.float64(3.0e-4))
_F_4E15 = wp.constant(wp.float64(4.0e-15))
_F_HUGE = wp.constant(wp.float64(_HUGE))


# ------------------------------------------------------------------------------------------------
# exact integer arithmetic: balanced base-2^24 limbs in int64, value = sum limb_i 2^(24 i), |value| < 2^287
# (insphere of 50-bit coordinates needs 5 * 51 + 7 = 262 bits, the pencil comparison 215)


@wp.func
def _bnorm(a: _big) -> _big:
    r = a
    for i in range(_NLIMB - 1):
        c = (r[i] + wp.int64(8388608)) >> wp.int64(24)
        r[i] = r[i] - c * wp.int64(16777216)
        r[i + 1] = r[i + 1] + c
    return r


@wp.func
def _bfrom(x: wp.int64) -> _big:
    r = _big()
    r[0] = x
    return _bnorm(r)


@wp.func(inline=False)
def _bmul(a: _big, b: _big) -> _big:
    x = _bnorm(a)
    y = _bnorm(b)
    r = _big()
    for k in range(_NLIMB):
        s = wp.int64(0)
        for i in range(k + 1):
            s = s + x[i] * y[k - i]
        r[k] = s
    return _bnorm(r)


@wp.func
def _bmii(x: wp.int64, y: wp.int64) -> _big:
    """Exact product of two int64 with |x|, |y| < 2^62."""
    x1 = (x + wp.int64(8388608)) >> wp.int64(24)
    x0 = x - x1 * wp.int64(16777216)
    x2 = (x1 + wp.int64(8388608)) >> wp.int64(24)
    x1 = x1 - x2 * wp.int64(16777216)
    y1 = (y + wp.int64(8388608)) >> wp.int64(24)
    y0 = y - y1 * wp.int64(16777216)
    y2 = (y1 + wp.int64(8388608)) >> wp.int64(24)
    y1 = y1 - y2 * wp.int64(16777216)
    r = _big()
    r[0] = x0 * y0
    r[1] = x0 * y1 + x1 * y0
    r[2] = x0 * y2 + x1 * y1 + x2 * y0
    r[3] = x1 * y2 + x2 * y1
    r[4] = x2 * y2
    return _bnorm(r)


@wp.func
def _bsign(a: _big) -> int:
    r = _bnorm(a)
    s = int(0)
    for i in range(_NLIMB):
        if s == 0:
            v = r[_NLIMB - 1 - i]
            if v > wp.int64(0):
                s = 1
            elif v < wp.int64(0):
                s = -1
    return s


@wp.func
def _iv(a: wp.vec3d) -> wp.vec3l:
    return wp.vec3l(wp.int64(a[0]), wp.int64(a[1]), wp.int64(a[2]))


# ------------------------------------------------------------------------------------------------
# predicates on snapped coordinates (float64 holding integers < 2^50)


@wp.func(inline=False)
def _orient_exact(a: wp.vec3d, b: wp.vec3d, c: wp.vec3d, d: wp.vec3d) -> int:
    ia = _iv(a)
    u = _iv(b) - ia
    v = _iv(c) - ia
    w = _iv(d) - ia
    m1 = _bmii(v[1], w[2]) - _bmii(v[2], w[1])
    m2 = _bmii(v[0], w[2]) - _bmii(v[2], w[0])
    m3 = _bmii(v[0], w[1]) - _bmii(v[1], w[0])
    det = _bmul(_bfrom(u[0]), m1) - _bmul(_bfrom(u[1]), m2) + _bmul(_bfrom(u[2]), m3)
    return _bsign(det)


@wp.func
def _orient(a: wp.vec3d, b: wp.vec3d, c: wp.vec3d, d: wp.vec3d) -> int:
    """Sign of det[b-a, c-a, d-a] (exact)."""
    u = b - a
    v = c - a
    w = d - a
    m1 = v[1] * w[2] - v[2] * w[1]
    m2 = v[0] * w[2] - v[2] * w[0]
    m3 = v[0] * w[1] - v[1] * w[0]
    det = u[0] * m1 - u[1] * m2 + u[2] * m3
    p1 = wp.abs(v[1] * w[2]) + wp.abs(v[2] * w[1])
    p2 = wp.abs(v[0] * w[2]) + wp.abs(v[2] * w[0])
    p3 = wp.abs(v[0] * w[1]) + wp.abs(v[1] * w[0])
    perm = wp.abs(u[0]) * p1 + wp.abs(u[1]) * p2 + wp.abs(u[2]) * p3
    err = perm * _F_E14
    if det > err:
        return 1
    if det < -err:
        return -1
    return _orient_exact(a, b, c, d)


@wp.func(inline=False)
def _insph_exact(a: wp.vec3d, b: wp.vec3d, c: wp.vec3d, d: wp.vec3d, e: wp.vec3d) -> int:
    ie = _iv(e)
    A = _iv(a) - ie
    B = _iv(b) - ie
    C = _iv(c) - ie
    D = _iv(d) - ie
    mab = _bmii(A[0], B[1]) - _bmii(A[1], B[0])
    mac = _bmii(A[0], C[1]) - _bmii(A[1], C[0])
    mad = _bmii(A[0], D[1]) - _bmii(A[1], D[0])
    mbc = _bmii(B[0], C[1]) - _bmii(B[1], C[0])
    mbd = _bmii(B[0], D[1]) - _bmii(B[1], D[0])
    mcd = _bmii(C[0], D[1]) - _bmii(C[1], D[0])
    dbcd = _bmul(_bfrom(B[2]), mcd) - _bmul(_bfrom(C[2]), mbd) + _bmul(_bfrom(D[2]), mbc)
    dacd = _bmul(_bfrom(A[2]), mcd) - _bmul(_bfrom(C[2]), mad) + _bmul(_bfrom(D[2]), mac)
    dabd = _bmul(_bfrom(A[2]), mbd) - _bmul(_bfrom(B[2]), mad) + _bmul(_bfrom(D[2]), mab)
    dabc = _bmul(_bfrom(A[2]), mbc) - _bmul(_bfrom(B[2]), mac) + _bmul(_bfrom(C[2]), mab)
    la = _bmii(A[0], A[0]) + _bmii(A[1], A[1]) + _bmii(A[2], A[2])
    lb = _bmii(B[0], B[0]) + _bmii(B[1], B[1]) + _bmii(B[2], B[2])
    lc = _bmii(C[0], C[0]) + _bmii(C[1], C[1]) + _bmii(C[2], C[2])
    ld = _bmii(D[0], D[0]) + _bmii(D[1], D[1]) + _bmii(D[2], D[2])
    det = _bmul(lb, dacd) - _bmul(la, dbcd) - _bmul(lc, dabd) + _bmul(ld, dabc)
    return _bsign(det)


@wp.func
def _insph_det(a: wp.vec3d, b: wp.vec3d, c: wp.vec3d, d: wp.vec3d, e: wp.vec3d) -> int:
    """Sign of det4 with rows (v - e, |v - e|^2), v = a, b, c, d (exact, unperturbed).

    For det[b-a, c-a, d-a] > 0 it is negative when e lies inside the circumsphere of abcd."""
    A = a - e
    B = b - e
    C = c - e
    D = d - e
    mab = A[0] * B[1] - A[1] * B[0]
    mac = A[0] * C[1] - A[1] * C[0]
    mad = A[0] * D[1] - A[1] * D[0]
    mbc = B[0] * C[1] - B[1] * C[0]
    mbd = B[0] * D[1] - B[1] * D[0]
    mcd = C[0] * D[1] - C[1] * D[0]
    pab = wp.abs(A[0] * B[1]) + wp.abs(A[1] * B[0])
    pac = wp.abs(A[0] * C[1]) + wp.abs(A[1] * C[0])
    pad = wp.abs(A[0] * D[1]) + wp.abs(A[1] * D[0])
    pbc = wp.abs(B[0] * C[1]) + wp.abs(B[1] * C[0])
    pbd = wp.abs(B[0] * D[1]) + wp.abs(B[1] * D[0])
    pcd = wp.abs(C[0] * D[1]) + wp.abs(C[1] * D[0])
    dbcd = B[2] * mcd - C[2] * mbd + D[2] * mbc
    dacd = A[2] * mcd - C[2] * mad + D[2] * mac
    dabd = A[2] * mbd - B[2] * mad + D[2] * mab
    dabc = A[2] * mbc - B[2] * mac + C[2] * mab
    qbcd = wp.abs(B[2]) * pcd + wp.abs(C[2]) * pbd + wp.abs(D[2]) * pbc
    qacd = wp.abs(A[2]) * pcd + wp.abs(C[2]) * pad + wp.abs(D[2]) * pac
    qabd = wp.abs(A[2]) * pbd + wp.abs(B[2]) * pad + wp.abs(D[2]) * pab
    qabc = wp.abs(A[2]) * pbc + wp.abs(B[2]) * pac + wp.abs(C[2]) * pab
    la = wp.dot(A, A)
    lb = wp.dot(B, B)
    lc = wp.dot(C, C)
    ld = wp.dot(D, D)
    det = (lb * dacd - la * dbcd) + (ld * dabc - lc * dabd)
    perm = (lb * qacd + la * qbcd) + (ld * qabc + lc * qabd)
    err = perm * _F_E13
    if det > err:
        return 1
    if det < -err:
        return -1
    return _insph_exact(a, b, c, d, e)


@wp.func
def _sos_term(k: int, a: wp.vec3d, b: wp.vec3d, c: wp.vec3d, d: wp.vec3d, e: wp.vec3d) -> int:
    """(-1)^(k+1) * orient(the 4 rows other than row k), k = 1..5 for rows (a, b, c, d, e)."""
    if k == 1:
        return _orient(b, c, d, e)
    if k == 2:
        return -_orient(a, c, d, e)
    if k == 3:
        return _orient(a, b, d, e)
    if k == 4:
        return -_orient(a, b, c, e)
    return _orient(a, b, c, d)


@wp.func
def _insphere(ia: int, ib: int, ic: int, id: int, ie: int, Q: wp.array(dtype=wp.vec3d)) -> int:
    """+1 if point ie is inside the circumsphere of the positively oriented tet (ia, ib, ic, id),
    -1 if outside; never 0 (symbolic perturbation of the lifted coordinates, smaller index lifted more)."""
    a = Q[ia]
    b = Q[ib]
    c = Q[ic]
    d = Q[id]
    e = Q[ie]
    s = _insph_det(a, b, c, d, e)
    if s != 0:
        return -s
    return _insphere_sos(ia, ib, ic, id, ie, a, b, c, d, e)


@wp.func(inline=False)
def _insphere_sos(ia: int, ib: int, ic: int, id: int, ie: int, a: wp.vec3d, b: wp.vec3d, c: wp.vec3d, d: wp.vec3d,
                  e: wp.vec3d) -> int:
    """Sign for an exactly co-spherical (a, b, c, d, e): first non-zero cofactor in point index order."""
    res = int(0)
    used = int(0)
    for it in range(5):
        if res == 0:
            # next row in ascending point index
            k = int(0)
            kv = int(2147483647)
            if (used & 1) == 0 and ia < kv:
                k = 1
                kv = ia
            if (used & 2) == 0 and ib < kv:
                k = 2
                kv = ib
            if (used & 4) == 0 and ic < kv:
                k = 3
                kv = ic
            if (used & 8) == 0 and id < kv:
                k = 4
                kv = id
            if (used & 16) == 0 and ie < kv:
                k = 5
                kv = ie
            used = used | (1 << (k - 1))
            t = _sos_term(k, a, b, c, d, e)
            if t != 0:
                res = -t
    return res


@wp.func(inline=False)
def _dist_cmp_exact(p: wp.vec3d, x: wp.vec3d, y: wp.vec3d) -> int:
    """sign(|x - p|^2 - |y - p|^2), exact."""
    ip = _iv(p)
    X = _iv(x) - ip
    Y = _iv(y) - ip
    s = (_bmii(X[0], X[0]) + _bmii(X[1], X[1]) + _bmii(X[2], X[2])) - (
        _bmii(Y[0], Y[0]) + _bmii(Y[1], Y[1]) + _bmii(Y[2], Y[2]))
    return _bsign(s)


@wp.func(inline=False)
def _dot_sign_exact(u: wp.vec3d, K: wp.vec3d) -> int:
    s = _bmii(wp.int64(u[0]), wp.int64(K[0])) + _bmii(wp.int64(u[1]), wp.int64(K[1])) + _bmii(
        wp.int64(u[2]), wp.int64(K[2]))
    return _bsign(s)


@wp.func(inline=False)
def _pencil_cmp_exact(u: wp.vec3d, m2: wp.vec3d, P: wp.vec3d, x: wp.vec3d, y: wp.vec3d) -> int:
    """sign(s_x - s_y) with s_k = (|K|^2 - |P|^2) / (u.K), K = 2k - m2 (both u.K > 0)."""
    im = _iv(m2)
    iP = _iv(P)
    KX = wp.vec3l(wp.int64(2) * wp.int64(x[0]), wp.int64(2) * wp.int64(x[1]), wp.int64(2) * wp.int64(x[2])) - im
    KY = wp.vec3l(wp.int64(2) * wp.int64(y[0]), wp.int64(2) * wp.int64(y[1]), wp.int64(2) * wp.int64(y[2])) - im
    lP = _bmii(iP[0], iP[0]) + _bmii(iP[1], iP[1]) + _bmii(iP[2], iP[2])
    nx = _bmii(KX[0], KX[0]) + _bmii(KX[1], KX[1]) + _bmii(KX[2], KX[2]) - lP
    ny = _bmii(KY[0], KY[0]) + _bmii(KY[1], KY[1]) + _bmii(KY[2], KY[2]) - lP
    iu = _iv(u)
    dx = _bmii(iu[0], KX[0]) + _bmii(iu[1], KX[1]) + _bmii(iu[2], KX[2])
    dy = _bmii(iu[0], KY[0]) + _bmii(iu[1], KY[1]) + _bmii(iu[2], KY[2])
    return _bsign(_bmul(nx, dy) - _bmul(ny, dx))


@wp.func
def _bdot3(a: wp.vec3l, b: wp.vec3l) -> _big:
    return _bmii(a[0], b[0]) + _bmii(a[1], b[1]) + _bmii(a[2], b[2])


@wp.func(inline=False)
def _pencil_sos(u: wp.vec3d, m2: wp.vec3d, ip: int, iq: int, ik: int, ij: int, Q: wp.array(dtype=wp.vec3d)) -> int:
    """Tie of the pencil hits s_k == s_j (k = ik, j = ij): sign of s_k - s_j under the lifted
    perturbation (power |c - x_i|^2 + eps_i, eps larger for smaller index). Negative: k is hit first.

    s_k - s_j = sum_i C_i eps_i (times a positive factor) with
    C_p = (q-p).(q-j) D_k - (q-p).(q-k) D_j, C_q = (q-p).(p-k) D_j - (q-p).(p-j) D_k,
    C_k = |q-p|^2 D_j, C_j = -|q-p|^2 D_k, D = u.(2x - m2) > 0."""
    p = _iv(Q[ip])
    q = _iv(Q[iq])
    k = _iv(Q[ik])
    j = _iv(Q[ij])
    iu = _iv(u)
    im = _iv(m2)
    qp = q - p
    Dk = _bdot3(iu, k + k - im)
    Dj = _bdot3(iu, j + j - im)
    P2 = _bdot3(qp, qp)
    res = int(0)
    used = int(0)
    for it in range(4):
        if res == 0:
            w = int(0)
            wv = int(2147483647)
            if (used & 1) == 0 and ip < wv:
                w = 1
                wv = ip
            if (used & 2) == 0 and iq < wv:
                w = 2
                wv = iq
            if (used & 4) == 0 and ik < wv:
                w = 3
                wv = ik
            if (used & 8) == 0 and ij < wv:
                w = 4
                wv = ij
            used = used | (1 << (w - 1))
            c = _big()
            if w == 1:
                c = _bmul(_bdot3(qp, q - j), Dk) - _bmul(_bdot3(qp, q - k), Dj)
            elif w == 2:
                c = _bmul(_bdot3(qp, p - k), Dj) - _bmul(_bdot3(qp, p - j), Dk)
            elif w == 3:
                c = _bmul(P2, Dj)
            else:
                c = -_bmul(P2, Dk)
            res = _bsign(c)
    return res


# ------------------------------------------------------------------------------------------------
# spatial grid and searches


@wp.struct
class _Grid:
    gx: int
    gy: int
    gz: int
    hc: wp.float64
    bx: int
    by: int
    bz: int
    bs: int
    hb: wp.float64


@wp.struct
class _Srch:
    mode: int  # 1 nearest neighbour of ia, 2 pencil through ia, ib (apex searches: _find_apex)
    ia: int
    ib: int
    ic: int
    a: wp.vec3d
    b: wp.vec3d
    c: wp.vec3d
    g: wp.vec3d  # search centre
    n: wp.vec3d  # half-space normal: candidates have dot(n, x) > hoff
    hoff: wp.float64
    hmarg: wp.float64
    use_half: int
    best: int
    cen: wp.vec3d  # sphere that contains every better candidate (when use_sph)
    rad: wp.float64
    use_sph: int
    rho: wp.float64  # stop once the covered cube contains the ball (g, rho)
    bd2: wp.float64  # nn: best squared distance
    u: wp.vec3d  # pencil direction (integer valued)
    m2: wp.vec3d  # pencil: p + q
    P2: wp.float64  # pencil: |p - q|^2
    bs: wp.float64  # pencil: best s


@wp.func
def _nn_set(st: _Srch, j: int, d2: wp.float64) -> _Srch:
    r = st
    r.best = j
    r.bd2 = d2
    r.cen = r.a
    r.rad = wp.sqrt(d2) * _F_1P6 + wp.float64(1.0)
    r.use_sph = 1
    r.rho = r.rad
    return r


@wp.func
def _visit_nn(st: _Srch, j: int, Q: wp.array(dtype=wp.vec3d)) -> _Srch:
    if j == st.ia or j == st.best:
        return st
    x = Q[j]
    d = x - st.a
    d2 = wp.dot(d, d)
    if st.best < 0:
        return _nn_set(st, j, d2)
    if d2 < st.bd2 * _F_1M12:
        return _nn_set(st, j, d2)
    if d2 <= st.bd2 * _F_1P12:
        c = _dist_cmp_exact(st.a, x, Q[st.best])
        if c < 0 or (c == 0 and j < st.best):
            return _nn_set(st, j, wp.min(d2, st.bd2))
    return st


@wp.func
def _pencil_set(st: _Srch, j: int, s: wp.float64) -> _Srch:
    r = st
    r.best = j
    r.bs = s
    # centre m + s' u with s' = s / 4, radius^2 = |P|^2 / 4 + s'^2 |u|^2
    sp = s * wp.float64(0.25)
    cen = r.m2 * wp.float64(0.5) + sp * r.u
    R = wp.sqrt(r.P2 * wp.float64(0.25) + sp * sp * wp.dot(r.u, r.u))
    r.cen = cen
    r.rad = R * _F_1P6 + wp.float64(1.0)
    r.use_sph = 1
    r.rho = (wp.length(cen - r.g) + r.rad) * _F_1P6 + wp.float64(1.0)
    return r


@wp.func
def _visit_pencil(st: _Srch, j: int, Q: wp.array(dtype=wp.vec3d)) -> _Srch:
    if j == st.ia or j == st.ib or j == st.best:
        return st
    x = Q[j]
    K = wp.float64(2.0) * x - st.m2
    den = wp.dot(st.u, K)
    dperm = wp.abs(st.u[0] * K[0]) + wp.abs(st.u[1] * K[1]) + wp.abs(st.u[2] * K[2])
    if den <= dperm * _F_E14:
        if den < -dperm * _F_E14:
            return st
        if _dot_sign_exact(st.u, K) <= 0:
            return st
        den = wp.max(den, dperm * _F_E14)
    s = (wp.dot(K, K) - st.P2) / den
    if st.best < 0:
        return _pencil_set(st, j, s)
    if s < st.bs * _F_1M9:
        return _pencil_set(st, j, s)
    if s <= st.bs * _F_1P9 or den <= dperm * _F_E9:
        c = _pencil_cmp_exact(st.u, st.m2, st.a - st.b, x, Q[st.best])
        if c == 0:
            c = _pencil_sos(st.u, st.m2, st.ia, st.ib, j, st.best, Q)
        if c < 0:
            return _pencil_set(st, j, s)
    return st


@wp.func
def _visit(st: _Srch, j: int, Q: wp.array(dtype=wp.vec3d)) -> _Srch:
    if st.mode == 1:
        return _visit_nn(st, j, Q)
    return _visit_pencil(st, j, Q)


@wp.func
def _box_ok(use_half: int, n: wp.vec3d, hlim: wp.float64, use_sph: int, cen: wp.vec3d, rad: wp.float64,
            lo: wp.vec3d, hi: wp.vec3d) -> int:
    """0 when the box [lo, hi] certainly holds no candidate: entirely on the negative side of the
    half-space (dot(n, x) <= hlim) or entirely outside the sphere (cen, rad)."""
    if use_half == 1:
        m = wp.max(n[0] * lo[0], n[0] * hi[0]) + wp.max(n[1] * lo[1], n[1] * hi[1]) + wp.max(n[2] * lo[2], n[2] * hi[2])
        if m <= hlim:
            return 0
    if use_sph == 1:
        t0 = wp.max(wp.max(lo[0] - cen[0], cen[0] - hi[0]), wp.float64(0.0))
        t1 = wp.max(wp.max(lo[1] - cen[1], cen[1] - hi[1]), wp.float64(0.0))
        t2 = wp.max(wp.max(lo[2] - cen[2], cen[2] - hi[2]), wp.float64(0.0))
        if t0 * t0 + t1 * t1 + t2 * t2 > rad * rad:
            return 0
    return 1


@wp.func
def _cover(g: wp.vec3d, cx: int, cy: int, cz: int, k: int, h: wp.float64, nx: int, ny: int, nz: int) -> wp.float64:
    """Radius of the ball around g inside the cube of cells [c-k, c+k] (sides at the grid edge are open)."""
    cov = _F_HUGE
    if cx - k > 0:
        cov = wp.min(cov, g[0] - wp.float64(cx - k) * h)
    if cx + k < nx - 1:
        cov = wp.min(cov, wp.float64(cx + k + 1) * h - g[0])
    if cy - k > 0:
        cov = wp.min(cov, g[1] - wp.float64(cy - k) * h)
    if cy + k < ny - 1:
        cov = wp.min(cov, wp.float64(cy + k + 1) * h - g[1])
    if cz - k > 0:
        cov = wp.min(cov, g[2] - wp.float64(cz - k) * h)
    if cz + k < nz - 1:
        cov = wp.min(cov, wp.float64(cz + k + 1) * h - g[2])
    return cov


@wp.func
def _scan_cell(st: _Srch, x: int, y: int, z: int, grid: _Grid, Q: wp.array(dtype=wp.vec3d),
               cstart: wp.array(dtype=wp.int32), cpts: wp.array(dtype=wp.int32)) -> _Srch:
    h = grid.hc
    lo = wp.vec3d(wp.float64(x) * h, wp.float64(y) * h, wp.float64(z) * h)
    hi = lo + wp.vec3d(h, h, h)
    if _box_ok(st.use_half, st.n, st.hoff - st.hmarg, st.use_sph, st.cen, st.rad, lo, hi) == 0:
        return st
    r = st
    cid = (z * grid.gy + y) * grid.gx + x
    for t in range(cstart[cid], cstart[cid + 1]):
        r = _visit(r, cpts[t], Q)
    return r


@wp.func(inline=False)
def _search(st: _Srch, grid: _Grid, Q: wp.array(dtype=wp.vec3d), cstart: wp.array(dtype=wp.int32),
            cpts: wp.array(dtype=wp.int32), blo: wp.array(dtype=wp.vec3d), bhi: wp.array(dtype=wp.vec3d),
            bcnt: wp.array(dtype=wp.int32)) -> _Srch:
    r = st
    g = r.g
    h = grid.hc
    cx = wp.clamp(int(wp.floor(g[0] / h)), 0, grid.gx - 1)
    cy = wp.clamp(int(wp.floor(g[1] / h)), 0, grid.gy - 1)
    cz = wp.clamp(int(wp.floor(g[2] / h)), 0, grid.gz - 1)
    done = int(0)
    k = int(0)
    while k <= KF and done == 0:
        if k > 0:
            if _cover(g, cx, cy, cz, k - 1, h, grid.gx, grid.gy, grid.gz) >= r.rho:
                done = 1
        if done == 0:
            for dz in range(-k, k + 1):
                z = cz + dz
                if z >= 0 and z < grid.gz:
                    for dy in range(-k, k + 1):
                        y = cy + dy
                        if y >= 0 and y < grid.gy:
                            step = int(1)
                            if k > 0 and wp.abs(dz) != k and wp.abs(dy) != k:
                                step = 2 * k
                            dx = -k
                            while dx <= k:
                                x = cx + dx
                                if x >= 0 and x < grid.gx:
                                    lo = wp.vec3d(wp.float64(x) * h, wp.float64(y) * h, wp.float64(z) * h)
                                    if _box_ok(r.use_half, r.n, r.hoff - r.hmarg, r.use_sph, r.cen, r.rad, lo,
                                               lo + wp.vec3d(h, h, h)) == 1:
                                        r = _scan_cell(r, x, y, z, grid, Q, cstart, cpts)
                                dx = dx + step
        k = k + 1
    if done == 0:
        if _cover(g, cx, cy, cz, KF, h, grid.gx, grid.gy, grid.gz) >= r.rho:
            done = 1
    if done == 1:
        return r
    # block rings
    bs = grid.bs
    hb = grid.hb
    bxi = cx / bs
    byi = cy / bs
    bzi = cz / bs
    kmax = wp.max(wp.max(wp.max(bxi, grid.bx - 1 - bxi), wp.max(byi, grid.by - 1 - byi)),
                  wp.max(bzi, grid.bz - 1 - bzi))
    kk = int(0)
    while kk <= kmax and done == 0:
        if kk > 0:
            if _cover(g, bxi, byi, bzi, kk - 1, hb, grid.bx, grid.by, grid.bz) >= r.rho:
                done = 1
        if done == 0:
            for dz in range(-kk, kk + 1):
                bz = bzi + dz
                if bz >= 0 and bz < grid.bz:
                    for dy in range(-kk, kk + 1):
                        by = byi + dy
                        if by >= 0 and by < grid.by:
                            step = int(1)
                            if kk > 0 and wp.abs(dz) != kk and wp.abs(dy) != kk:
                                step = 2 * kk
                            dx = -kk
                            while dx <= kk:
                                bx = bxi + dx
                                if bx >= 0 and bx < grid.bx:
                                    bid = (bz * grid.by + by) * grid.bx + bx
                                    if bcnt[bid] > 0:
                                        if _box_ok(r.use_half, r.n, r.hoff - r.hmarg, r.use_sph, r.cen, r.rad,
                                                   blo[bid], bhi[bid]) == 1:
                                            for z in range(bz * bs, wp.min(bz * bs + bs, grid.gz)):
                                                for y in range(by * bs, wp.min(by * bs + bs, grid.gy)):
                                                    for x in range(bx * bs, wp.min(bx * bs + bs, grid.gx)):
                                                        inner = (wp.abs(x - cx) <= KF and wp.abs(y - cy) <= KF
                                                                 and wp.abs(z - cz) <= KF)
                                                        if not inner:
                                                            r = _scan_cell(r, x, y, z, grid, Q, cstart, cpts)
                                dx = dx + step
        kk = kk + 1
    return r


@wp.struct
class _Ap:
    """State of an apex search: best point so far and a sphere (cen, rad) that contains every better
    candidate (valid when ``pref``; ``r2`` = rad^2); stop once the ball (g, rho) is covered."""

    best: int
    pref: int
    cen: wp.vec3d
    rad: wp.float64
    r2: wp.float64
    rho: wp.float64


@wp.func(inline=False)
def _ap_sphere(st: _Ap, a: wp.vec3d, b: wp.vec3d, c: wp.vec3d, x: wp.vec3d, nh: wp.vec3d, g: wp.vec3d) -> _Ap:
    """Circumsphere of (a, b, c, x) with a rigorous bound e on the error of its centre; without a
    usable bound (nearly flat tet) no pruning: the whole positive side is searched."""
    r = st
    u = b - a
    v = c - a
    w = x - a
    cvw = wp.cross(v, w)
    det = wp.dot(u, cvw)
    l2 = wp.max(wp.max(wp.dot(u, u), wp.dot(v, v)), wp.dot(w, w))
    l2 = wp.max(l2, wp.max(wp.max(wp.length_sq(v - u), wp.length_sq(w - u)), wp.length_sq(w - v)))
    lmax = wp.sqrt(l2)
    ok = int(0)
    if det > wp.float64(0.0):
        num = wp.dot(u, u) * cvw + wp.dot(v, v) * wp.cross(w, u) + wp.dot(w, w) * wp.cross(u, v)
        cen = a + num / (wp.float64(2.0) * det)
        R = wp.max(wp.max(wp.length(a - cen), wp.length(b - cen)), wp.max(wp.length(c - cen), wp.length(x - cen)))
        kappa = l2 * lmax / det
        amax = wp.max(wp.max(wp.abs(cen[0]), wp.abs(cen[1])), wp.abs(cen[2]))
        e = _F_4E15 * kappa * (lmax + R) + _F_E14 * (amax + R) + _F_E6
        if e < _F_E4 * (lmax + R):
            ok = 1
            r.cen = cen
            r.rad = R + wp.float64(2.0) * e
            r.r2 = r.rad * r.rad
            r.pref = 1
            rho = wp.length(cen - g) + r.rad
            t = wp.dot(nh, cen - a)
            if t < -wp.float64(2.0) * e:  # centre on the negative side: only a cap is on the positive side
                c0 = cen - t * nh
                r0 = wp.max(wp.max(wp.length(a - c0), wp.length(b - c0)), wp.length(c - c0))
                rho = wp.min(rho, wp.length(c0 - g) + r0 + wp.float64(4.0) * e)
            r.rho = rho * _F_1P6 + wp.float64(1.0)
    if ok == 0:
        r.pref = 0
        r.rho = _F_HUGE
    return r


@wp.func
def _ap_cell(st: _Ap, cid: int, ia: int, ib: int, ic: int, a: wp.vec3d, b: wp.vec3d, c: wp.vec3d, nh: wp.vec3d,
             g: wp.vec3d, Q: wp.array(dtype=wp.vec3d), cstart: wp.array(dtype=wp.int32),
             cpts: wp.array(dtype=wp.int32)) -> _Ap:
    r = st
    for t in range(cstart[cid], cstart[cid + 1]):
        j = cpts[t]
        if j == ia or j == ib or j == ic or j == r.best:
            continue
        x = Q[j]
        if r.pref == 1:  # certainly outside the current sphere
            dd = x - r.cen
            if wp.dot(dd, dd) > r.r2:
                continue
        if _orient(a, b, c, x) <= 0:
            continue
        better = int(1)
        if r.best >= 0:
            better = int(_insphere(ia, ib, ic, r.best, j, Q) > 0)
        if better == 1:
            r.best = j
            r = _ap_sphere(r, a, b, c, x, nh, g)
    return r


@wp.func(inline=False)
def _find_apex(ia: int, ib: int, ic: int, grid: _Grid, Q: wp.array(dtype=wp.vec3d), cstart: wp.array(dtype=wp.int32),
               cpts: wp.array(dtype=wp.int32), blo: wp.array(dtype=wp.vec3d), bhi: wp.array(dtype=wp.vec3d),
               bcnt: wp.array(dtype=wp.int32)) -> int:
    """Point on the positive side of face (ia, ib, ic) whose circumsphere with the face is empty, or -1.

    Cells in Chebyshev rings around the face centroid g (then rings of blocks), skipping boxes on the
    negative side of the face plane or outside the current sphere; stops once the covered cube holds
    the ball (g, rho) that contains the positive-side part of the current sphere."""
    a = Q[ia]
    b = Q[ib]
    c = Q[ic]
    v = b - a
    w = c - a
    n = wp.cross(v, w)
    nl = wp.length(n)
    nh = n / nl
    hlim = wp.dot(n, a) - _F_3E4 * (wp.length(v) * wp.length(w) + nl)
    g = (a + b + c) / wp.float64(3.0)
    r = _Ap()
    r.best = -1
    r.pref = 0
    r.rho = _F_HUGE
    h = grid.hc
    cx = wp.clamp(int(wp.floor(g[0] / h)), 0, grid.gx - 1)
    cy = wp.clamp(int(wp.floor(g[1] / h)), 0, grid.gy - 1)
    cz = wp.clamp(int(wp.floor(g[2] / h)), 0, grid.gz - 1)
    done = int(0)
    k = int(0)
    while k <= KF and done == 0:
        if k > 0:
            if _cover(g, cx, cy, cz, k - 1, h, grid.gx, grid.gy, grid.gz) >= r.rho:
                done = 1
        if done == 0:
            for dz in range(-k, k + 1):
                z = cz + dz
                if z >= 0 and z < grid.gz:
                    for dy in range(-k, k + 1):
                        y = cy + dy
                        if y >= 0 and y < grid.gy:
                            step = int(1)
                            if k > 0 and wp.abs(dz) != k and wp.abs(dy) != k:
                                step = 2 * k
                            dx = -k
                            while dx <= k:
                                x = cx + dx
                                if x >= 0 and x < grid.gx:
                                    lo = wp.vec3d(wp.float64(x) * h, wp.float64(y) * h, wp.float64(z) * h)
                                    if _box_ok(1, n, hlim, r.pref, r.cen, r.rad, lo, lo + wp.vec3d(h, h, h)) == 1:
                                        r = _ap_cell(r, (z * grid.gy + y) * grid.gx + x, ia, ib, ic, a, b, c, nh, g,
                                                     Q, cstart, cpts)
                                dx = dx + step
        k = k + 1
    if done == 0:
        if _cover(g, cx, cy, cz, KF, h, grid.gx, grid.gy, grid.gz) >= r.rho:
            done = 1
    if done == 1:
        return r.best
    bs = grid.bs
    hb = grid.hb
    bxi = cx / bs
    byi = cy / bs
    bzi = cz / bs
    kmax = wp.max(wp.max(wp.max(bxi, grid.bx - 1 - bxi), wp.max(byi, grid.by - 1 - byi)),
                  wp.max(bzi, grid.bz - 1 - bzi))
    kk = int(0)
    while kk <= kmax and done == 0:
        if kk > 0:
            if _cover(g, bxi, byi, bzi, kk - 1, hb, grid.bx, grid.by, grid.bz) >= r.rho:
                done = 1
        if done == 0:
            for dz in range(-kk, kk + 1):
                bz = bzi + dz
                if bz >= 0 and bz < grid.bz:
                    for dy in range(-kk, kk + 1):
                        by = byi + dy
                        if by >= 0 and by < grid.by:
                            step = int(1)
                            if kk > 0 and wp.abs(dz) != kk and wp.abs(dy) != kk:
                                step = 2 * kk
                            dx = -kk
                            while dx <= kk:
                                bx = bxi + dx
                                if bx >= 0 and bx < grid.bx:
                                    bid = (bz * grid.by + by) * grid.bx + bx
                                    if bcnt[bid] > 0:
                                        if _box_ok(1, n, hlim, r.pref, r.cen, r.rad, blo[bid], bhi[bid]) == 1:
                                            for z in range(bz * bs, wp.min(bz * bs + bs, grid.gz)):
                                                for y in range(by * bs, wp.min(by * bs + bs, grid.gy)):
                                                    for x in range(bx * bs, wp.min(bx * bs + bs, grid.gx)):
                                                        inner = (wp.abs(x - cx) <= KF and wp.abs(y - cy) <= KF
                                                                 and wp.abs(z - cz) <= KF)
                                                        if not inner:
                                                            lo = wp.vec3d(wp.float64(x) * h, wp.float64(y) * h,
                                                                          wp.float64(z) * h)
                                                            if _box_ok(1, n, hlim, r.pref, r.cen, r.rad, lo,
                                                                       lo + wp.vec3d(h, h, h)) == 1:
                                                                r = _ap_cell(r, (z * grid.gy + y) * grid.gx + x, ia,
                                                                             ib, ic, a, b, c, nh, g, Q, cstart, cpts)
                                dx = dx + step
        kk = kk + 1
    return r.best


@wp.func
def _hash32(x: wp.uint32) -> wp.uint32:
    h = x
    h = h ^ (h >> wp.uint32(16))
    h = h * wp.uint32(0x7FEB352D)
    h = h ^ (h >> wp.uint32(15))
    h = h * wp.uint32(0x046CA68B)
    h = h ^ (h >> wp.uint32(16))
    return h


@wp.func
def _sort4(t: wp.vec4i) -> wp.vec4i:
    a = wp.min(t[0], t[1])
    b = wp.max(t[0], t[1])
    c = wp.min(t[2], t[3])
    d = wp.max(t[2], t[3])
    a2 = wp.min(a, c)
    c2 = wp.max(a, c)
    b2 = wp.min(b, d)
    d2 = wp.max(b, d)
    return wp.vec4i(a2, wp.min(b2, c2), wp.max(b2, c2), d2)


@wp.func
def _owner(t: wp.vec4i) -> int:
    s = _sort4(t)
    h = _hash32(wp.uint32(s[0]) * wp.uint32(0x1E3779B9) ^ wp.uint32(s[1]) * wp.uint32(0x05EBCA77)
                ^ wp.uint32(s[2]) * wp.uint32(0x42B2AE3D) ^ wp.uint32(s[3]) * wp.uint32(0x27D4EB2F))
    return s[int(h >> wp.uint32(30))]


@wp.func
def _emit(t: wp.vec4i, p: int, i: int, cnt: int, emit_all: int, cap: int, slots: wp.array(dtype=wp.vec4i),
          direct: int, off: int, out: wp.array(dtype=wp.vec4i)) -> int:
    if emit_all == 1 or _owner(t) == p:
        if direct == 1:
            out[off + cnt] = t
        elif cnt < cap:
            slots[i * cap + cnt] = t
        return cnt + 1
    return cnt


@wp.kernel(module=_M_STAR)
def _k_star(Q: wp.array(dtype=wp.vec3d), cstart: wp.array(dtype=wp.int32), cpts: wp.array(dtype=wp.int32),
            blo: wp.array(dtype=wp.vec3d), bhi: wp.array(dtype=wp.vec3d), bcnt: wp.array(dtype=wp.int32),
            grid: _Grid, rows: wp.array(dtype=wp.int32), targets: wp.array(dtype=wp.int32), emit_all: int, cap: int,
            slots: wp.array(dtype=wp.vec4i), counts: wp.array(dtype=wp.int32), status: wp.array(dtype=wp.int32),
            direct: int, offs: wp.array(dtype=wp.int32), out: wp.array(dtype=wp.vec4i),
            edges: wp.array(dtype=wp.vec2i), ecap: int):
    """Star of point targets[row], row = rows[tid]: its tets go to slots[row*cap + k] (k < cap; all of
    them counted in counts[row]) or, with ``direct``, to out[offs[row] + k]. ``edges`` holds ``ecap``
    open link edges per launched thread."""
    tid = wp.tid()
    i = rows[tid]
    p = targets[i]
    P = Q[p]
    code = int(0)
    cnt = int(0)
    off = int(0)
    if direct == 1:
        off = offs[i]
    eb = tid * ecap
    # 1. nearest neighbour: a Delaunay edge
    s = _Srch()
    s.mode = 1
    s.ia = p
    s.a = P
    s.g = P
    s.best = -1
    s.rho = _F_HUGE
    s = _search(s, grid, Q, cstart, cpts, blo, bhi, bcnt)
    q = s.best
    if q < 0:
        code = code | ST_NN
    # 2. pencil of spheres through p, q: a Delaunay triangle (p, q, r)
    r = int(-1)
    if code == 0:
        attempt = int(0)
        while r < 0 and attempt < 8:
            hh = _hash32(wp.uint32(p) * wp.uint32(8) + wp.uint32(attempt) + wp.uint32(0x5bd1e995))
            wv = wp.vec3d(wp.float64(int(hh % wp.uint32(3)) - 1), wp.float64(int((hh / wp.uint32(3)) % wp.uint32(3)) - 1),
                          wp.float64(int((hh / wp.uint32(9)) % wp.uint32(3)) - 1))
            if attempt == 7:
                wv = wp.vec3d(wp.float64(1.0), wp.float64(0.0), wp.float64(0.0))
                if wp.abs(P[1] - Q[q][1]) < wp.abs(P[0] - Q[q][0]):
                    wv = wp.vec3d(wp.float64(0.0), wp.float64(1.0), wp.float64(0.0))
            Pv = P - Q[q]
            u0 = wp.cross(Pv, wv)
            if wp.dot(u0, u0) > wp.float64(0.0):
                for side in range(2):
                    if r < 0:
                        ps = _Srch()
                        ps.mode = 2
                        ps.ia = p
                        ps.ib = q
                        ps.a = P
                        ps.b = Q[q]
                        ps.u = u0 * wp.float64(1 - 2 * side)
                        ps.m2 = P + Q[q]
                        ps.P2 = wp.dot(Pv, Pv)
                        ps.n = ps.u
                        ps.hoff = wp.dot(ps.u, ps.m2) * wp.float64(0.5)
                        ps.hmarg = _F_E4 * wp.length(ps.u) * wp.float64(4.0)
                        ps.use_half = 1
                        ps.g = ps.m2 * wp.float64(0.5)
                        ps.best = -1
                        ps.rho = _F_HUGE
                        ps = _search(ps, grid, Q, cstart, cpts, blo, bhi, bcnt)
                        if ps.best >= 0:
                            r = ps.best
            attempt = attempt + 1
        if r < 0:
            code = code | ST_PENCIL
    # 3. first tet of the star
    la = int(-1)
    lb = int(-1)
    lc = int(-1)
    if code == 0:
        x = _find_apex(p, q, r, grid, Q, cstart, cpts, blo, bhi, bcnt)
        if x >= 0:
            la = q
            lb = r
            lc = x
        else:
            x = _find_apex(p, r, q, grid, Q, cstart, cpts, blo, bhi, bcnt)
            if x >= 0:
                la = r
                lb = q
                lc = x
            else:
                code = code | ST_FIRST
    # 4. gift-wrap the link of p (triangles (a, b, c) <-> tets (p, a, b, c)); open directed link edges
    #    (u, v) whose other triangle is not known yet live in edges[eb : eb + ne]
    if code == 0:
        cnt = _emit(wp.vec4i(p, la, lb, lc), p, i, cnt, emit_all, cap, slots, direct, off, out)
        edges[eb + 0] = wp.vec2i(la, lb)
        edges[eb + 1] = wp.vec2i(lb, lc)
        edges[eb + 2] = wp.vec2i(lc, la)
        ne = int(3)
        it = int(0)
        while ne > 0 and code == 0:
            ne = ne - 1
            ed = edges[eb + ne]
            eu_ = ed[0]
            ev_ = ed[1]
            x = _find_apex(p, ev_, eu_, grid, Q, cstart, cpts, blo, bhi, bcnt)
            if x >= 0:
                cnt = _emit(wp.vec4i(p, ev_, eu_, x), p, i, cnt, emit_all, cap, slots, direct, off, out)
                # new link triangle (v, u, x): edges (u, x) and (x, v)
                for e in range(2):
                    a0 = eu_
                    a1 = x
                    if e == 1:
                        a0 = x
                        a1 = ev_
                    found = int(-1)
                    for m in range(ne):
                        em = edges[eb + m]
                        if em[0] == a1 and em[1] == a0:
                            found = m
                    if found >= 0:
                        ne = ne - 1
                        edges[eb + found] = edges[eb + ne]
                    elif ne >= ecap:
                        code = code | ST_OVERFLOW
                    else:
                        edges[eb + ne] = wp.vec2i(a0, a1)
                        ne = ne + 1
            it = it + 1
            if it > 4 * ecap + 64:
                code = code | ST_ITER
    counts[i] = cnt
    status[i] = code


# ------------------------------------------------------------------------------------------------
# grid construction kernels


@wp.kernel
def _k_quantize(p: wp.array(dtype=wp.vec3d), lo: wp.vec3d, scale: wp.float64, qmax: wp.float64,
                Q: wp.array(dtype=wp.vec3d)):
    i = wp.tid()
    d = p[i] - lo
    x = wp.vec3d(d[0] * scale, d[1] * scale, d[2] * scale)
    Q[i] = wp.vec3d(wp.clamp(wp.rint(x[0]), wp.float64(0.0), qmax), wp.clamp(wp.rint(x[1]), wp.float64(0.0), qmax),
                    wp.clamp(wp.rint(x[2]), wp.float64(0.0), qmax))


@wp.func
def _cell_id(x: wp.vec3d, grid: _Grid) -> int:
    """Linear index of the grid cell holding x (clamped to the grid)."""
    h = grid.hc
    cx = wp.clamp(int(wp.floor(x[0] / h)), 0, grid.gx - 1)
    cy = wp.clamp(int(wp.floor(x[1] / h)), 0, grid.gy - 1)
    cz = wp.clamp(int(wp.floor(x[2] / h)), 0, grid.gz - 1)
    return (cz * grid.gy + cy) * grid.gx + cx


@wp.kernel
def _k_cell_keys(Q: wp.array(dtype=wp.vec3d), grid: _Grid, keys: wp.array(dtype=wp.int32), vals: wp.array(dtype=wp.int32)):
    i = wp.tid()
    keys[i] = _cell_id(Q[i], grid)
    vals[i] = i


@wp.kernel
def _k_cell_load(Q: wp.array(dtype=wp.vec3d), grid: _Grid, counts: wp.array(dtype=wp.int32),
                 sq: wp.array(dtype=wp.int64)):
    """counts[cell] += 1 per point; sq[0] += the point's rank in its cell (integer atomics: the total,
    sum over cells of c (c - 1) / 2, is order-independent)."""
    i = wp.tid()
    r = wp.atomic_add(counts, _cell_id(Q[i], grid), 1)
    wp.atomic_add(sq, 0, wp.int64(r))


@wp.kernel
def _k_cell_start(keys: wp.array(dtype=wp.int32), n: int, cstart: wp.array(dtype=wp.int32)):
    c = wp.tid()
    lo = int(0)
    hi = n
    while lo < hi:
        mid = (lo + hi) / 2
        if keys[mid] < c:
            lo = mid + 1
        else:
            hi = mid
    cstart[c] = lo


@wp.kernel
def _k_dups(Q: wp.array(dtype=wp.vec3d), keys: wp.array(dtype=wp.int32), vals: wp.array(dtype=wp.int32),
            cstart: wp.array(dtype=wp.int32), dup: wp.array(dtype=wp.int32), ndup: wp.array(dtype=wp.int32)):
    t = wp.tid()
    j = vals[t]
    c = keys[t]
    x = Q[j]
    d = int(0)
    for s in range(cstart[c], cstart[c + 1]):
        k = vals[s]
        if k < j:
            y = Q[k]
            if y[0] == x[0] and y[1] == x[1] and y[2] == x[2]:
                d = 1
    dup[j] = d
    if d == 1:
        wp.atomic_add(ndup, 0, 1)


@wp.kernel
def _k_dup_keys(dup: wp.array(dtype=wp.int32), sentinel: int, keys: wp.array(dtype=wp.int32), vals: wp.array(dtype=wp.int32)):
    t = wp.tid()
    if dup[vals[t]] == 1:
        keys[t] = sentinel


@wp.kernel
def _k_blocks(Q: wp.array(dtype=wp.vec3d), cstart: wp.array(dtype=wp.int32), cpts: wp.array(dtype=wp.int32), grid: _Grid,
              blo: wp.array(dtype=wp.vec3d), bhi: wp.array(dtype=wp.vec3d), bcnt: wp.array(dtype=wp.int32)):
    b = wp.tid()
    bx = b % grid.bx
    by = (b / grid.bx) % grid.by
    bz = b / (grid.bx * grid.by)
    bs = grid.bs
    lo = wp.vec3d(_F_HUGE, _F_HUGE, _F_HUGE)
    hi = -lo
    n = int(0)
    for z in range(bz * bs, wp.min(bz * bs + bs, grid.gz)):
        for y in range(by * bs, wp.min(by * bs + bs, grid.gy)):
            for x in range(bx * bs, wp.min(bx * bs + bs, grid.gx)):
                cid = (z * grid.gy + y) * grid.gx + x
                for t in range(cstart[cid], cstart[cid + 1]):
                    q = Q[cpts[t]]
                    lo = wp.min(lo, q)
                    hi = wp.max(hi, q)
                    n = n + 1
    blo[b] = lo
    bhi[b] = hi
    bcnt[b] = n


@wp.kernel
def _k_compact(counts: wp.array(dtype=wp.int32), offs: wp.array(dtype=wp.int32), cap: int,
               slots: wp.array(dtype=wp.vec4i), out: wp.array(dtype=wp.vec4i)):
    i = wp.tid()
    c = counts[i]
    if c <= cap:
        o = offs[i]
        for k in range(c):
            out[o + k] = slots[i * cap + k]


@wp.kernel
def _k_count_bad(status: wp.array(dtype=wp.int32), counts: wp.array(dtype=wp.int32), cap: int,
                 nbad: wp.array(dtype=wp.int32)):
    i = wp.tid()
    if status[i] != 0:
        wp.atomic_add(nbad, 0, 1)
    if counts[i] > cap:
        wp.atomic_add(nbad, 1, 1)


# ------------------------------------------------------------------------------------------------
# face adjacency, certification checks (used by repair and verify)


@wp.func
def _face_of(t: wp.vec4i, f: int) -> wp.vec3i:
    """Outward-oriented face opposite corner f of a positive tet (a, b, c, d)."""
    if f == 0:
        return wp.vec3i(t[1], t[2], t[3])
    if f == 1:
        return wp.vec3i(t[0], t[3], t[2])
    if f == 2:
        return wp.vec3i(t[0], t[1], t[3])
    return wp.vec3i(t[0], t[2], t[1])


@wp.func
def _face_key(f: wp.vec3i) -> wp.uint64:
    a = wp.min(wp.min(f[0], f[1]), f[2])
    c = wp.max(wp.max(f[0], f[1]), f[2])
    b = f[0] + f[1] + f[2] - a - c
    return (wp.uint64(a) << wp.uint64(42)) | (wp.uint64(b) << wp.uint64(21)) | wp.uint64(c)


@wp.func
def _face_parity(f: wp.vec3i) -> int:
    """0 if (f0, f1, f2) is an even permutation of its sorted order, 1 if odd."""
    p = int(0)
    if f[0] > f[1]:
        p = 1 - p
    if f[0] > f[2]:
        p = 1 - p
    if f[1] > f[2]:
        p = 1 - p
    return p


@wp.kernel
def _k_face_keys(tets: wp.array(dtype=wp.vec4i), keys: wp.array(dtype=wp.uint64), vals: wp.array(dtype=wp.int32)):
    i = wp.tid()
    t = tets[i / 4]
    keys[i] = _face_key(_face_of(t, i % 4))
    vals[i] = i


@wp.kernel(module=_M_CHECK)
def _k_face_match(keys: wp.array(dtype=wp.uint64), vals: wp.array(dtype=wp.int32), n: int,
                  tets: wp.array(dtype=wp.vec4i), nb: wp.array(dtype=wp.int32), err: wp.array(dtype=wp.int32)):
    """nb[tet*4 + f] = the other (tet*4 + f') sharing the face, or -1 on the hull; err[0] counts bad faces."""
    i = wp.tid()
    k = keys[i]
    prev_same = int(0)
    if i > 0:
        if keys[i - 1] == k:
            prev_same = 1
    next_same = int(0)
    if i + 1 < n:
        if keys[i + 1] == k:
            next_same = 1
    me = vals[i]
    if prev_same == 0 and next_same == 0:
        nb[me] = -1
    elif next_same == 1 and prev_same == 0:
        other = vals[i + 1]
        third = int(0)
        if i + 2 < n:
            if keys[i + 2] == k:
                third = 1
        pa = _face_parity(_face_of(tets[me / 4], me % 4))
        pb = _face_parity(_face_of(tets[other / 4], other % 4))
        if third == 1 or pa == pb or me / 4 == other / 4:
            wp.atomic_add(err, 0, 1)
        nb[me] = other
        nb[other] = me


@wp.kernel(module=_M_CHECK)
def _k_check(tets: wp.array(dtype=wp.vec4i), nb: wp.array(dtype=wp.int32), Q: wp.array(dtype=wp.vec3d),
             mark: wp.array(dtype=wp.int32), tbad: wp.array(dtype=wp.int32), nviol: wp.array(dtype=wp.int32)):
    """Per tet: exact orientation; per face shared with a higher slot: insphere of the opposite apex;
    per hull face edge: convexity with the adjacent hull face (walked around the edge). Vertices of
    failing elements get mark = 1, the tets involved tbad = 1; nviol[0] counts the failures."""
    ti = wp.tid()
    t = tets[ti]
    a = Q[t[0]]
    b = Q[t[1]]
    c = Q[t[2]]
    d = Q[t[3]]
    bad = int(0)
    if _orient(a, b, c, d) <= 0:
        bad = 1
        tbad[ti] = 1
        for k in range(4):
            mark[t[k]] = 1
    for f in range(4):
        me = ti * 4 + f
        o = nb[me]
        if o > me and bad == 0:
            apex = tets[o / 4][o % 4]
            if _insphere(t[0], t[1], t[2], t[3], apex, Q) > 0:
                bad = 1
                tbad[ti] = 1
                tbad[o / 4] = 1
                for k in range(4):
                    mark[t[k]] = 1
                mark[apex] = 1
        if o < 0:
            # hull face (outward) h = face opposite corner f; its 3 edges
            h = _face_of(t, f)
            for e in range(3):
                u = h[e]
                v = h[(e + 1) % 3]
                # walk around edge (u, v) from this tet until the other hull face
                ct = ti
                cf = f  # face of ct we came from (hull at the start)
                steps = int(0)
                found = int(-1)
                while found < 0 and steps < 64:
                    tt = tets[ct]
                    # the other face of ct containing u and v: opposite the corner that is neither u, v,
                    # nor the corner opposite cf
                    nf = int(-1)
                    for k in range(4):
                        if k != cf and tt[k] != u and tt[k] != v:
                            nf = k
                    if nf < 0:
                        steps = 64
                    else:
                        o2 = nb[ct * 4 + nf]
                        if o2 < 0:
                            found = ct * 4 + nf
                        else:
                            ct = o2 / 4
                            cf = o2 % 4
                    steps = steps + 1
                if found < 0:
                    bad = 1
                    tbad[ti] = 1
                    for k in range(4):
                        mark[t[k]] = 1
                else:
                    h2 = _face_of(tets[found / 4], found % 4)
                    w = int(0)
                    for k in range(3):
                        if h2[k] != u and h2[k] != v:
                            w = h2[k]
                    if _orient(Q[h[0]], Q[h[1]], Q[h[2]], Q[w]) > 0:
                        bad = 1
                        tbad[ti] = 1
                        tbad[found / 4] = 1
                        mark[h[0]] = 1
                        mark[h[1]] = 1
                        mark[h[2]] = 1
                        mark[w] = 1
    if bad == 1:
        wp.atomic_add(nviol, 0, 1)


@wp.kernel
def _k_used(tets: wp.array(dtype=wp.vec4i), used: wp.array(dtype=wp.int32)):
    i = wp.tid()
    t = tets[i]
    for k in range(4):
        used[t[k]] = 1


@wp.kernel
def _k_unused_mark(used: wp.array(dtype=wp.int32), dup: wp.array(dtype=wp.int32), mark: wp.array(dtype=wp.int32),
                   nun: wp.array(dtype=wp.int32)):
    i = wp.tid()
    if used[i] == 0 and dup[i] == 0:
        mark[i] = 1
        wp.atomic_add(nun, 0, 1)


# ------------------------------------------------------------------------------------------------
# repair: closure between recomputed stars and the kept tets


@wp.func
def _tet_hash(t: wp.vec4i) -> wp.uint64:
    s = _sort4(t)
    h = wp.uint64(1469598103934665603)
    for k in range(4):
        h = (h ^ wp.uint64(s[k])) * wp.uint64(1099511628211)
        h = h ^ (h >> wp.uint64(29))
    return h


@wp.kernel
def _k_old_flags(tets: wp.array(dtype=wp.vec4i), inS: wp.array(dtype=wp.int32), touch: wp.array(dtype=wp.int32),
                 ext: wp.array(dtype=wp.int32), keep: wp.array(dtype=wp.int32)):
    """touch = tet has a vertex in S; ext = touch and a vertex outside S; keep = not touch."""
    i = wp.tid()
    t = tets[i]
    ns = int(0)
    for k in range(4):
        ns = ns + inS[t[k]]
    tch = int(0)
    ex = int(0)
    if ns > 0:
        tch = 1
        if ns < 4:
            ex = 1
    touch[i] = tch
    ext[i] = ex
    keep[i] = 1 - tch


@wp.kernel
def _k_gather_i32(src: wp.array(dtype=wp.int32), idx: wp.array(dtype=wp.int32), out: wp.array(dtype=wp.int32)):
    i = wp.tid()
    out[i] = src[idx[i]]


@wp.kernel
def _k_not(a: wp.array(dtype=wp.int32), out: wp.array(dtype=wp.int32)):
    i = wp.tid()
    out[i] = 1 - a[i]


@wp.kernel
def _k_range(tets: wp.array(dtype=wp.vec4i), n: int, bad: wp.array(dtype=wp.int32)):
    i = wp.tid()
    t = tets[i]
    for k in range(4):
        if t[k] < 0 or t[k] >= n:
            wp.atomic_add(bad, 0, 1)


@wp.kernel
def _k_new_flags(tets: wp.array(dtype=wp.vec4i), prod: wp.array(dtype=wp.int32), inS: wp.array(dtype=wp.int32),
                 canon: wp.array(dtype=wp.int32), ext: wp.array(dtype=wp.int32)):
    """canon = the producing point is the smallest vertex of the tet in S; ext = canon and a vertex outside S."""
    i = wp.tid()
    t = tets[i]
    ns = int(0)
    mn = int(2147483647)
    for k in range(4):
        if inS[t[k]] == 1:
            ns = ns + 1
            mn = wp.min(mn, t[k])
    c = int(0)
    if mn == prod[i]:
        c = 1
    ex = int(0)
    if c == 1 and ns < 4:
        ex = 1
    canon[i] = c
    ext[i] = ex


@wp.kernel
def _k_scatter(flags: wp.array(dtype=wp.int32), offs: wp.array(dtype=wp.int32), out: wp.array(dtype=wp.int32)):
    i = wp.tid()
    if flags[i] == 1:
        out[offs[i]] = i


@wp.kernel
def _k_gather_tets(src: wp.array(dtype=wp.vec4i), idx: wp.array(dtype=wp.int32), out: wp.array(dtype=wp.vec4i), start: int):
    i = wp.tid()
    out[start + i] = src[idx[i]]


@wp.kernel
def _k_closure_keys(oldt: wp.array(dtype=wp.vec4i), old_idx: wp.array(dtype=wp.int32), nwt: wp.array(dtype=wp.vec4i),
                    new_idx: wp.array(dtype=wp.int32), n_old: int, keys: wp.array(dtype=wp.uint64),
                    vals: wp.array(dtype=wp.int32)):
    i = wp.tid()
    if i < n_old:
        keys[i] = _tet_hash(oldt[old_idx[i]])
        vals[i] = i
    else:
        keys[i] = _tet_hash(nwt[new_idx[i - n_old]])
        vals[i] = i


@wp.kernel(module=_M_CHECK)
def _k_closure_match(keys: wp.array(dtype=wp.uint64), vals: wp.array(dtype=wp.int32), n: int, n_old: int,
                     oldt: wp.array(dtype=wp.vec4i), old_idx: wp.array(dtype=wp.int32), nwt: wp.array(dtype=wp.vec4i),
                     new_idx: wp.array(dtype=wp.int32), inS: wp.array(dtype=wp.int32), mark: wp.array(dtype=wp.int32),
                     nmark: wp.array(dtype=wp.int32)):
    """Each entry must pair with exactly one entry of the other set holding the same tet; vertices
    outside S of unpaired entries join S (mark = 1)."""
    i = wp.tid()
    k = keys[i]
    s = i
    sgo = int(1)
    while sgo == 1:
        sgo = 0
        if s > 0:
            if keys[s - 1] == k:
                s = s - 1
                sgo = 1
    e = i + 1
    ego = int(1)
    while ego == 1:
        ego = 0
        if e < n:
            if keys[e] == k:
                e = e + 1
                ego = 1
    me = vals[i]
    tm = wp.vec4i()
    if me < n_old:
        tm = oldt[old_idx[me]]
    else:
        tm = nwt[new_idx[me - n_old]]
    sm = _sort4(tm)
    ok = int(0)
    if e - s == 2:
        o = vals[s]
        if o == me:
            o = vals[s + 1]
        o_old = int(0)
        if o < n_old:
            o_old = 1
        me_old = int(0)
        if me < n_old:
            me_old = 1
        if o_old != me_old:
            to = wp.vec4i()
            if o < n_old:
                to = oldt[old_idx[o]]
            else:
                to = nwt[new_idx[o - n_old]]
            so = _sort4(to)
            if so[0] == sm[0] and so[1] == sm[1] and so[2] == sm[2] and so[3] == sm[3]:
                ok = 1
    if ok == 0:
        for m in range(4):
            if inS[tm[m]] == 0:
                mark[tm[m]] = 1
        wp.atomic_add(nmark, 0, 1)


@wp.kernel
def _k_set_prod(targets: wp.array(dtype=wp.int32), counts: wp.array(dtype=wp.int32), offs: wp.array(dtype=wp.int32),
                prod: wp.array(dtype=wp.int32)):
    i = wp.tid()
    o = offs[i]
    p = targets[i]
    for k in range(counts[i]):
        prod[o + k] = p


@wp.kernel(module=_M_CHECK)
def _k_pred(Q: wp.array(dtype=wp.vec3d), idx: wp.array(dtype=wp.int32, ndim=2), mode: int, out: wp.array(dtype=wp.int32)):
    """Test hook: mode 0 orientation sign of rows idx[i, :4]; 1 symbolic insphere of idx[i, :5];
    2 unperturbed insphere determinant sign; 3 exact orientation without the float filter."""
    i = wp.tid()
    if mode == 0:
        out[i] = _orient(Q[idx[i, 0]], Q[idx[i, 1]], Q[idx[i, 2]], Q[idx[i, 3]])
    elif mode == 1:
        out[i] = _insphere(idx[i, 0], idx[i, 1], idx[i, 2], idx[i, 3], idx[i, 4], Q)
    elif mode == 2:
        out[i] = _insph_det(Q[idx[i, 0]], Q[idx[i, 1]], Q[idx[i, 2]], Q[idx[i, 3]], Q[idx[i, 4]])
    else:
        out[i] = _orient_exact(Q[idx[i, 0]], Q[idx[i, 1]], Q[idx[i, 2]], Q[idx[i, 3]])


@wp.kernel(module=_M_APEX)
def _k_apex(Q: wp.array(dtype=wp.vec3d), cstart: wp.array(dtype=wp.int32), cpts: wp.array(dtype=wp.int32),
            blo: wp.array(dtype=wp.vec3d), bhi: wp.array(dtype=wp.vec3d), bcnt: wp.array(dtype=wp.int32), grid: _Grid,
            faces: wp.array(dtype=wp.vec3i), out: wp.array(dtype=wp.int32)):
    """Test hook: apex of maximal empty circumsphere on the positive side of each face (or -1)."""
    i = wp.tid()
    f = faces[i]
    out[i] = _find_apex(f[0], f[1], f[2], grid, Q, cstart, cpts, blo, bhi, bcnt)


# ------------------------------------------------------------------------------------------------
# repair by cavity regrowth


@wp.func(inline=False)
def _sphere_has_point(t: wp.vec4i, grid: _Grid, Q: wp.array(dtype=wp.vec3d), cstart: wp.array(dtype=wp.int32),
                      cpts: wp.array(dtype=wp.int32), blo: wp.array(dtype=wp.vec3d), bhi: wp.array(dtype=wp.vec3d),
                      bcnt: wp.array(dtype=wp.int32)) -> int:
    """1 if some point lies inside the circumsphere of the positive tet t (exact, symbolic perturbation),
    or if the sphere is too ill-conditioned to bound; 0 if the sphere is empty."""
    a = Q[t[0]]
    st = _Ap()
    st = _ap_sphere(st, a, Q[t[1]], Q[t[2]], Q[t[3]], wp.vec3d(wp.float64(1.0), wp.float64(0.0), wp.float64(0.0)), a)
    if st.pref == 0:
        return 1
    h = grid.hc
    lo = st.cen - wp.vec3d(st.rad, st.rad, st.rad)
    hi = st.cen + wp.vec3d(st.rad, st.rad, st.rad)
    x0 = wp.clamp(int(wp.floor(lo[0] / h)), 0, grid.gx - 1)
    y0 = wp.clamp(int(wp.floor(lo[1] / h)), 0, grid.gy - 1)
    z0 = wp.clamp(int(wp.floor(lo[2] / h)), 0, grid.gz - 1)
    x1 = wp.clamp(int(wp.floor(hi[0] / h)), 0, grid.gx - 1)
    y1 = wp.clamp(int(wp.floor(hi[1] / h)), 0, grid.gy - 1)
    z1 = wp.clamp(int(wp.floor(hi[2] / h)), 0, grid.gz - 1)
    found = int(0)
    bs = grid.bs
    for bz in range(z0 / bs, z1 / bs + 1):
        for by in range(y0 / bs, y1 / bs + 1):
            for bx in range(x0 / bs, x1 / bs + 1):
                bid = (bz * grid.by + by) * grid.bx + bx
                if found == 0 and bcnt[bid] > 0:
                    if _box_ok(0, st.cen, st.rad, 1, st.cen, st.rad, blo[bid], bhi[bid]) == 1:
                        for z in range(wp.max(z0, bz * bs), wp.min(z1, bz * bs + bs - 1) + 1):
                            for y in range(wp.max(y0, by * bs), wp.min(y1, by * bs + bs - 1) + 1):
                                for x in range(wp.max(x0, bx * bs), wp.min(x1, bx * bs + bs - 1) + 1):
                                    clo = wp.vec3d(wp.float64(x) * h, wp.float64(y) * h, wp.float64(z) * h)
                                    if found == 0 and _box_ok(0, st.cen, st.rad, 1, st.cen, st.rad, clo,
                                                              clo + wp.vec3d(h, h, h)) == 1:
                                        cid = (z * grid.gy + y) * grid.gx + x
                                        for k in range(cstart[cid], cstart[cid + 1]):
                                            j = cpts[k]
                                            if found == 0 and j != t[0] and j != t[1] and j != t[2] and j != t[3]:
                                                dd = Q[j] - st.cen
                                                if wp.dot(dd, dd) <= st.r2:
                                                    if _insphere(t[0], t[1], t[2], t[3], j, Q) > 0:
                                                        found = 1
    return found


@wp.kernel(module=_M_APEX)
def _k_hull_verify(tets: wp.array(dtype=wp.vec4i), nb: wp.array(dtype=wp.int32), Q: wp.array(dtype=wp.vec3d),
                   cstart: wp.array(dtype=wp.int32), cpts: wp.array(dtype=wp.int32), blo: wp.array(dtype=wp.vec3d),
                   bhi: wp.array(dtype=wp.vec3d), bcnt: wp.array(dtype=wp.int32), grid: _Grid,
                   tbad: wp.array(dtype=wp.int32), ngrow: wp.array(dtype=wp.int32)):
    """A kept tet with a hull face must have no point strictly beyond that face, else it joins the cavity."""
    t = wp.tid()
    if tbad[t] == 0:
        out = int(0)
        for f in range(4):
            if out == 0 and nb[t * 4 + f] < 0:
                h = _face_of(tets[t], f)
                if _find_apex(h[0], h[1], h[2], grid, Q, cstart, cpts, blo, bhi, bcnt) >= 0:
                    out = 1
        if out == 1:
            tbad[t] = 1
            wp.atomic_add(ngrow, 0, 1)


@wp.kernel(module=_M_WAVES)
def _k_boundary(nb: wp.array(dtype=wp.int32), tbad: wp.array(dtype=wp.int32), verified: wp.array(dtype=wp.int32),
                need: wp.array(dtype=wp.int32)):
    """need[t] = 1 for a kept, not yet verified tet with a face on the cavity."""
    t = wp.tid()
    r = int(0)
    if tbad[t] == 0 and verified[t] == 0:
        for f in range(4):
            o = nb[t * 4 + f]
            if o >= 0:
                if tbad[o / 4] == 1:
                    r = 1
    need[t] = r


@wp.kernel(module=_M_APEX)
def _k_conflict(tets: wp.array(dtype=wp.vec4i), Q: wp.array(dtype=wp.vec3d), pts: wp.array(dtype=wp.int32), n_pts: int,
                tbad: wp.array(dtype=wp.int32)):
    """tbad[t] = 1 if one of the points ``pts`` lies in the vertex box of tet t and (exact, perturbed
    test) inside its circumsphere. This marks every tet containing such a point; the cavity grown from
    these seeds (:func:`_repair_cavity`) then covers the Bowyer-Watson conflict region of the points
    that a repaired complex left out. The box test keeps the exact test to the few tets near each point."""
    t = wp.tid()
    tt = tets[t]
    a = Q[tt[0]]
    b = Q[tt[1]]
    c = Q[tt[2]]
    d = Q[tt[3]]
    lo = wp.min(wp.min(a, b), wp.min(c, d))
    hi = wp.max(wp.max(a, b), wp.max(c, d))
    for u in range(n_pts):
        q = Q[pts[u]]
        if q[0] >= lo[0] and q[0] <= hi[0] and q[1] >= lo[1] and q[1] <= hi[1] and q[2] >= lo[2] and q[2] <= hi[2]:
            if _insphere(tt[0], tt[1], tt[2], tt[3], pts[u], Q) > 0:
                tbad[t] = 1
                return


@wp.kernel(module=_M_CHECK)
def _k_verify(tets: wp.array(dtype=wp.vec4i), idx: wp.array(dtype=wp.int32), Q: wp.array(dtype=wp.vec3d),
              cstart: wp.array(dtype=wp.int32), cpts: wp.array(dtype=wp.int32), blo: wp.array(dtype=wp.vec3d),
              bhi: wp.array(dtype=wp.vec3d), bcnt: wp.array(dtype=wp.int32), grid: _Grid,
              tbad: wp.array(dtype=wp.int32), verified: wp.array(dtype=wp.int32), ngrow: wp.array(dtype=wp.int32)):
    """A kept tet on the cavity must have an empty circumsphere, else it joins the cavity."""
    i = wp.tid()
    t = idx[i]
    verified[t] = 1
    if _sphere_has_point(tets[t], grid, Q, cstart, cpts, blo, bhi, bcnt) == 1:
        tbad[t] = 1
        wp.atomic_add(ngrow, 0, 1)


@wp.kernel(module=_M_WAVES)
def _k_open_flags(nb: wp.array(dtype=wp.int32), tbad: wp.array(dtype=wp.int32), flags: wp.array(dtype=wp.int32)):
    """Face slot 4t+f of a kept tet whose neighbour is in the cavity: an open face of the regrowth."""
    s = wp.tid()
    r = int(0)
    if tbad[s / 4] == 0:
        o = nb[s]
        if o >= 0:
            if tbad[o / 4] == 1:
                r = 1
    flags[s] = r


@wp.kernel(module=_M_WAVES)
def _k_slot_faces(tets: wp.array(dtype=wp.vec4i), slots: wp.array(dtype=wp.int32), out: wp.array(dtype=wp.vec3i)):
    i = wp.tid()
    s = slots[i]
    out[i] = _face_of(tets[s / 4], s % 4)


@wp.kernel(module=_M_APEX)
def _k_wave_apex(faces: wp.array(dtype=wp.vec3i), Q: wp.array(dtype=wp.vec3d), cstart: wp.array(dtype=wp.int32),
                 cpts: wp.array(dtype=wp.int32), blo: wp.array(dtype=wp.vec3d), bhi: wp.array(dtype=wp.vec3d),
                 bcnt: wp.array(dtype=wp.int32), grid: _Grid, apex: wp.array(dtype=wp.int32),
                 keys: wp.array(dtype=wp.uint64), vals: wp.array(dtype=wp.int32)):
    i = wp.tid()
    f = faces[i]
    x = _find_apex(f[0], f[1], f[2], grid, Q, cstart, cpts, blo, bhi, bcnt)
    apex[i] = x
    if x >= 0:
        keys[i] = _tet_hash(wp.vec4i(f[0], f[1], f[2], x))
    else:
        keys[i] = wp.uint64(0xFFFFFFFFFFFFFFFF)
    vals[i] = i


@wp.kernel(module=_M_WAVES)
def _k_wave_unique(keys: wp.array(dtype=wp.uint64), vals: wp.array(dtype=wp.int32), faces: wp.array(dtype=wp.vec3i),
                   apex: wp.array(dtype=wp.int32), first: wp.array(dtype=wp.int32)):
    """first[i] = 1 for the first sorted entry of each distinct new tet (tets found from several faces)."""
    i = wp.tid()
    v = vals[i]
    r = int(0)
    if apex[v] >= 0:
        f = faces[v]
        me = _sort4(wp.vec4i(f[0], f[1], f[2], apex[v]))
        r = int(1)
        j = i - 1
        go = int(1)
        while go == 1 and j >= 0:
            if keys[j] != keys[i]:
                go = 0
            else:
                w = vals[j]
                g = faces[w]
                o = _sort4(wp.vec4i(g[0], g[1], g[2], apex[w]))
                if o[0] == me[0] and o[1] == me[1] and o[2] == me[2] and o[3] == me[3]:
                    r = 0
                j = j - 1
    first[i] = r


@wp.kernel(module=_M_WAVES)
def _k_wave_tets(keys_idx: wp.array(dtype=wp.int32), vals: wp.array(dtype=wp.int32), faces: wp.array(dtype=wp.vec3i),
                 apex: wp.array(dtype=wp.int32), out: wp.array(dtype=wp.vec4i)):
    i = wp.tid()
    v = vals[keys_idx[i]]
    f = faces[v]
    out[i] = wp.vec4i(f[0], f[1], f[2], apex[v])


@wp.kernel(module=_M_WAVES)
def _k_wave_face_keys(faces: wp.array(dtype=wp.vec3i), n_open: int, nwt: wp.array(dtype=wp.vec4i),
                      keys: wp.array(dtype=wp.uint64), vals: wp.array(dtype=wp.int32)):
    i = wp.tid()
    if i < n_open:
        keys[i] = _face_key(faces[i])
    else:
        j = i - n_open
        keys[i] = _face_key(_face_of(nwt[j / 4], j % 4))
    vals[i] = i


@wp.func
def _wave_face(v: int, n_open: int, faces: wp.array(dtype=wp.vec3i), nwt: wp.array(dtype=wp.vec4i)) -> wp.vec3i:
    if v < n_open:
        return faces[v]
    j = v - n_open
    return _face_of(nwt[j / 4], j % 4)


@wp.kernel(module=_M_CHECK)
def _k_wave_match(keys: wp.array(dtype=wp.uint64), vals: wp.array(dtype=wp.int32), n: int, n_open: int,
                  faces: wp.array(dtype=wp.vec3i), apex: wp.array(dtype=wp.int32), nwt: wp.array(dtype=wp.vec4i),
                  newopen: wp.array(dtype=wp.int32), err: wp.array(dtype=wp.int32)):
    """Open faces and faces of the wave's new tets, sorted by face: an open face pairs with the face of
    its new tet (or is a hull face: no apex); two new tets pair on a shared face; a new face alone
    stays open for the next wave. Anything else counts in err[0]."""
    i = wp.tid()
    k = keys[i]
    prev_same = int(0)
    if i > 0:
        if keys[i - 1] == k:
            prev_same = 1
    next_same = int(0)
    if i + 1 < n:
        if keys[i + 1] == k:
            next_same = 1
    v = vals[i]
    if prev_same == 0 and next_same == 0:
        if v < n_open:
            if apex[v] >= 0:
                wp.atomic_add(err, 0, 1)
        else:
            newopen[v - n_open] = 1
    elif prev_same == 0 and next_same == 1:
        w = vals[i + 1]
        third = int(0)
        if i + 2 < n:
            if keys[i + 2] == k:
                third = 1
        if third == 1 or (v < n_open and w < n_open):
            wp.atomic_add(err, 0, 1)
        elif _face_parity(_wave_face(v, n_open, faces, nwt)) == _face_parity(_wave_face(w, n_open, faces, nwt)):
            wp.atomic_add(err, 0, 1)


@wp.kernel(module=_M_WAVES)
def _k_open_from_new(slots: wp.array(dtype=wp.int32), nwt: wp.array(dtype=wp.vec4i), out: wp.array(dtype=wp.vec3i)):
    i = wp.tid()
    s = slots[i]
    out[i] = _face_of(nwt[s / 4], s % 4)


@wp.kernel(module=_M_WAVES)
def _k_block_seed(bcnt: wp.array(dtype=wp.int32), cstart: wp.array(dtype=wp.int32), cpts: wp.array(dtype=wp.int32),
                  grid: _Grid, stride: int, flags: wp.array(dtype=wp.int32), seed: wp.array(dtype=wp.int32)):
    """One seed point (the first one) per non-empty block whose block coordinates are multiples of stride."""
    b = wp.tid()
    bx = b % grid.bx
    by = (b / grid.bx) % grid.by
    bz = b / (grid.bx * grid.by)
    r = int(-1)
    if bcnt[b] > 0 and bx % stride == 0 and by % stride == 0 and bz % stride == 0:
        bs = grid.bs
        for z in range(bz * bs, wp.min(bz * bs + bs, grid.gz)):
            for y in range(by * bs, wp.min(by * bs + bs, grid.gy)):
                for x in range(bx * bs, wp.min(bx * bs + bs, grid.gx)):
                    cid = (z * grid.gy + y) * grid.gx + x
                    if r < 0 and cstart[cid + 1] > cstart[cid]:
                        r = cpts[cstart[cid]]
    seed[b] = r
    flags[b] = int(r >= 0)


@wp.kernel(module=_M_WAVES)
def _k_face_cells(faces: wp.array(dtype=wp.vec3i), Q: wp.array(dtype=wp.vec3d), grid: _Grid,
                  keys: wp.array(dtype=wp.int32), vals: wp.array(dtype=wp.int32)):
    i = wp.tid()
    f = faces[i]
    g = (Q[f[0]] + Q[f[1]] + Q[f[2]]) / wp.float64(3.0)
    h = grid.hc
    cx = wp.clamp(int(wp.floor(g[0] / h)), 0, grid.gx - 1)
    cy = wp.clamp(int(wp.floor(g[1] / h)), 0, grid.gy - 1)
    cz = wp.clamp(int(wp.floor(g[2] / h)), 0, grid.gz - 1)
    keys[i] = (cz * grid.gy + cy) * grid.gx + cx
    vals[i] = i


@wp.kernel(module=_M_WAVES)
def _k_gather_faces(src: wp.array(dtype=wp.vec3i), idx: wp.array(dtype=wp.int32), out: wp.array(dtype=wp.vec3i)):
    i = wp.tid()
    out[i] = src[idx[i]]


@wp.kernel(module=_M_WAVES)
def _k_tet_keys(tets: wp.array(dtype=wp.vec4i), keys: wp.array(dtype=wp.uint64), vals: wp.array(dtype=wp.int32)):
    i = wp.tid()
    keys[i] = _tet_hash(tets[i])
    vals[i] = i


@wp.kernel(module=_M_WAVES)
def _k_tet_unique(keys: wp.array(dtype=wp.uint64), vals: wp.array(dtype=wp.int32), tets: wp.array(dtype=wp.vec4i),
                  first: wp.array(dtype=wp.int32)):
    i = wp.tid()
    me = _sort4(tets[vals[i]])
    r = int(1)
    j = i - 1
    go = int(1)
    while go == 1 and j >= 0:
        if keys[j] != keys[i]:
            go = 0
        else:
            o = _sort4(tets[vals[j]])
            if o[0] == me[0] and o[1] == me[1] and o[2] == me[2] and o[3] == me[3]:
                r = 0
            j = j - 1
    first[i] = r


@wp.kernel(module=_M_WAVES)
def _k_gather_sorted(src: wp.array(dtype=wp.vec4i), idx: wp.array(dtype=wp.int32), vals: wp.array(dtype=wp.int32),
                     out: wp.array(dtype=wp.vec4i)):
    i = wp.tid()
    out[i] = src[vals[idx[i]]]


# ------------------------------------------------------------------------------------------------
# checks on the unsnapped input (front-end parity: adele.delaunay)


@wp.kernel(module=_M_CHECK)
def _k_real_orient(P: wp.array(dtype=wp.vec3d), tets: wp.array(dtype=wp.vec4i), flat_tol: wp.float64,
                   nbad: wp.array(dtype=wp.int32)):
    """det[b-a, c-a, d-a] of the input positions: nbad[0] counts det <= 0, nbad[1] flat tets
    (|det| < flat_tol * longest edge^3, the front end's criterion)."""
    i = wp.tid()
    t = tets[i]
    a = P[t[0]]
    b = P[t[1]] - a
    c = P[t[2]] - a
    d = P[t[3]] - a
    det = b[0] * (c[1] * d[2] - c[2] * d[1]) - b[1] * (c[0] * d[2] - c[2] * d[0]) + b[2] * (c[0] * d[1] - c[1] * d[0])
    if det <= wp.float64(0.0):
        wp.atomic_add(nbad, 0, 1)
    else:
        l2 = wp.max(wp.max(wp.dot(b, b), wp.dot(c, c)), wp.dot(d, d))
        l2 = wp.max(l2, wp.max(wp.max(wp.length_sq(c - b), wp.length_sq(d - b)), wp.length_sq(d - c)))
        if det < flat_tol * l2 * wp.sqrt(l2):
            wp.atomic_add(nbad, 1, 1)


@wp.kernel(module=_M_WAVES)
def _k_near_dups(P: wp.array(dtype=wp.vec3d), Q: wp.array(dtype=wp.vec3d), cstart: wp.array(dtype=wp.int32),
                 cpts: wp.array(dtype=wp.int32), grid: _Grid, tol: wp.float64, tol_q: wp.float64,
                 n: wp.array(dtype=wp.int32)):
    """Counts points within tol (input units) of a point with a smaller index (scipy query_pairs semantics)."""
    k = wp.tid()
    i = cpts[k]
    x = P[i]
    q = Q[i]
    h = grid.hc
    x0 = wp.clamp(int(wp.floor((q[0] - tol_q) / h)), 0, grid.gx - 1)
    x1 = wp.clamp(int(wp.floor((q[0] + tol_q) / h)), 0, grid.gx - 1)
    y0 = wp.clamp(int(wp.floor((q[1] - tol_q) / h)), 0, grid.gy - 1)
    y1 = wp.clamp(int(wp.floor((q[1] + tol_q) / h)), 0, grid.gy - 1)
    z0 = wp.clamp(int(wp.floor((q[2] - tol_q) / h)), 0, grid.gz - 1)
    z1 = wp.clamp(int(wp.floor((q[2] + tol_q) / h)), 0, grid.gz - 1)
    found = int(0)
    for z in range(z0, z1 + 1):
        for y in range(y0, y1 + 1):
            for xx in range(x0, x1 + 1):
                cid = (z * grid.gy + y) * grid.gx + xx
                for s in range(cstart[cid], cstart[cid + 1]):
                    j = cpts[s]
                    if j < i and found == 0:
                        if wp.length(P[j] - x) <= tol:
                            found = 1
    if found == 1:
        wp.atomic_add(n, 0, 1)


# ------------------------------------------------------------------------------------------------
# host side


def warp_device_default() -> str:
    """"cuda:0" when Warp sees a CUDA device, else "cpu"."""
    try:
        return "cuda:0" if wp.is_cuda_available() else "cpu"
    except Exception:  # pragma: no cover
        return "cpu"


def _sync(device):
    wp.synchronize_device(device)


def _exclusive_scan(counts, device):
    offs = wp.empty(len(counts), dtype=wp.int32, device=device)
    wp.utils.array_scan(counts, offs, inclusive=False)
    return offs


def _total(counts, offs) -> int:
    n = len(counts)
    if n == 0:
        return 0
    return int(offs[n - 1:n].numpy()[0]) + int(counts[n - 1:n].numpy()[0])


def _compact_indices(flags, device):
    """Indices i with flags[i] == 1 (int32, ascending)."""
    n = len(flags)
    if n == 0:
        return wp.empty(0, dtype=wp.int32, device=device)
    offs = _exclusive_scan(flags, device)
    m = _total(flags, offs)
    out = wp.empty(max(m, 1), dtype=wp.int32, device=device)
    if m:
        wp.launch(_k_scatter, dim=n, inputs=[flags, offs, out], device=device)
    return out[:m]


@dataclass
class StarResult:
    tets: "wp.array"  # vec4i [M]
    prod: "wp.array | None"  # int32 [M] producing point (emit_all) or None
    n_bad: int
    status: np.ndarray | None  # status codes of the failing targets (only when n_bad)
    failed_points: np.ndarray | None


def _points_in(points, device: str):
    """float64 [N,3] Warp array on ``device`` from numpy or torch (a float64 CUDA tensor on that device is
    viewed without a copy), with the bounding box (numpy float64 [3] lo, extent). A ``wp.array`` of vec3d /
    [N,3] float64 on a CUDA device is viewed through torch (no host round trip of the points)."""
    if isinstance(points, wp.array) and points.device.is_cuda:
        points = wp.to_torch(points)  # vec3d [N] -> float64 [N,3] view
    if hasattr(points, "detach"):  # torch tensor, without importing torch here
        t = points.detach()
        if t.ndim != 2 or t.shape[1] != 3:
            raise ValueError(f"points must have shape [N,3], got {tuple(t.shape)}")
        if t.device.type == "cuda" and device.startswith("cuda"):
            t = t.double().contiguous()
            lo = t.amin(0).cpu().numpy()
            ext = t.amax(0).cpu().numpy() - lo
            return wp.from_torch(t, dtype=wp.vec3d), lo, ext
        points = t.cpu().numpy()
    p = np.ascontiguousarray(np.asarray(points, dtype=np.float64))
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must have shape [N,3], got {p.shape}")
    lo = p.min(0) if len(p) else np.zeros(3)
    ext = (p.max(0) - lo) if len(p) else np.zeros(3)
    return wp.array(p, dtype=wp.vec3d, device=device), lo, ext


class WarpDelaunay:
    """Snapped points, their spatial grid and the star / check kernels on one device.

    Args:
        points: float [N,3] (numpy, or a torch tensor), finite, 5 <= N <= MAX_POINTS.
        device: Warp device ("cpu", "cuda", "cuda:N"); default :func:`warp_device_default`.
        occupancy: target mean points per grid cell (6 is fastest on the CPU path; a benchmark knob).
        adaptive: size the cells by the occupancy the points actually see (:meth:`_fit_grid`) instead of
            by the mean over the bounding box; the triangulation is the same either way. None: the
            environment's ``ADELE_DELAUNAY_ADAPTIVE`` (default off). On the CPU it helps a trained grid's
            points (``benchmarks/data/demo_grid_it1000.npy`` upsampled to 100k: full build 6.9 -> 5.9 s,
            38 -> 19 waves, 8x fewer points tested per apex search) and slows a thin shell (more empty
            cells scanned). On an H100 it loses: that grid upsampled to 1M built in 6.81 s with it
            (196x198x195 cells, 28 waves) against 1.26 s without (55x56x55 cells, 51 waves), 6,521,528
            tets each (``benchmarks/results/h100_s9_delaunay_adaptive_ab.jsonl``). Keep it off on CUDA.
    """

    def __init__(self, points, device: str | None = None, occupancy: float = 6.0, adaptive: bool | None = None):
        t0 = time.perf_counter()
        self.device = dev = device or warp_device_default()
        self.P, lo, ext = _points_in(points, dev)
        n = len(self.P)
        if n > MAX_POINTS:
            raise ValueError(f"warp Delaunay supports at most {MAX_POINTS} points, got {n}")
        if n < 5:
            raise ValueError(f"need at least 5 points, got {n}")
        self.n = n
        emax = float(ext.max())
        if not np.isfinite(emax) or emax <= 0:
            raise ValueError("points must be finite and not all identical")
        qmax = float(2**QBITS - 1)
        self.lo = lo
        self.scale = qmax / emax
        self.Q = wp.empty(n, dtype=wp.vec3d, device=dev)
        wp.launch(_k_quantize, dim=n, inputs=[self.P, wp.vec3d(*lo), wp.float64(self.scale), wp.float64(qmax), self.Q],
                  device=dev)
        # grid: cubic cells of edge hc (snapped units) with ~occupancy points each
        qext = np.maximum(ext * self.scale, 1.0)
        g = self._fit_grid(qext, n, float(occupancy), _adaptive_default() if adaptive is None else bool(adaptive))
        dims = [g.gx, g.gy, g.gz]
        self.grid = g
        self.dims = tuple(dims)
        ncell = dims[0] * dims[1] * dims[2]
        self.ncell = ncell
        keys = wp.empty(2 * n, dtype=wp.int32, device=dev)
        vals = wp.empty(2 * n, dtype=wp.int32, device=dev)
        wp.launch(_k_cell_keys, dim=n, inputs=[self.Q, g, keys, vals], device=dev)
        wp.utils.radix_sort_pairs(keys, vals, n)
        cstart = wp.empty(ncell + 2, dtype=wp.int32, device=dev)
        wp.launch(_k_cell_start, dim=ncell + 2, inputs=[keys, n, cstart], device=dev)
        self.dup = wp.zeros(n, dtype=wp.int32, device=dev)
        ndup = wp.zeros(1, dtype=wp.int32, device=dev)
        wp.launch(_k_dups, dim=n, inputs=[self.Q, keys, vals, cstart, self.dup, ndup], device=dev)
        self.n_dup = int(ndup.numpy()[0])
        if self.n_dup:
            wp.launch(_k_dup_keys, dim=n, inputs=[self.dup, ncell, keys, vals], device=dev)
            wp.utils.radix_sort_pairs(keys, vals, n)
            wp.launch(_k_cell_start, dim=ncell + 2, inputs=[keys, n, cstart], device=dev)
        self.cstart = cstart
        self.cpts = vals
        nb = g.bx * g.by * g.bz
        self.blo = wp.empty(nb, dtype=wp.vec3d, device=dev)
        self.bhi = wp.empty(nb, dtype=wp.vec3d, device=dev)
        self.bcnt = wp.empty(nb, dtype=wp.int32, device=dev)
        wp.launch(_k_blocks, dim=nb, inputs=[self.Q, cstart, vals, g, self.blo, self.bhi, self.bcnt], device=dev)
        self.duplicates = np.flatnonzero(self.dup.numpy()).astype(np.int64) if self.n_dup else np.zeros(0, np.int64)
        self.seconds_setup = time.perf_counter() - t0

    @staticmethod
    def _grid_dims(qext: np.ndarray, hc: float) -> list:
        """Cells per axis for cubic cells of edge ``hc`` over the snapped extent ``qext``."""
        return [int(np.floor(e / hc)) + 1 for e in qext]

    @staticmethod
    def _grid(qext: np.ndarray, hc: float) -> _Grid:
        dims = WarpDelaunay._grid_dims(qext, hc)
        g = _Grid()
        g.gx, g.gy, g.gz = dims
        g.hc = hc
        g.bs = BLOCK
        g.bx, g.by, g.bz = [(d + BLOCK - 1) // BLOCK for d in dims]
        g.hb = hc * BLOCK
        return g

    def _fit_grid(self, qext: np.ndarray, n: int, occupancy: float, adaptive: bool) -> _Grid:
        """Cell size: ``occupancy`` points per cell on average over the bounding box, at most 8 n + 64
        cells. With ``adaptive``, then up to 4 refinements while the occupancy a point sees -- the
        point-weighted mean ``sum_c count_c^2 / n``, ``occupancy + 1`` for uniform points -- exceeds 1.5x
        that: a trained grid's points crowd into a band around the surface (the CPU demo's final grid:
        22% of the cells hold every point, 105 points per cell as a point sees it), and every apex and
        nearest-neighbour search scans a point's neighbouring cells. The cell edge shrinks by
        ``sqrt(target / seen)`` per round (the band's occupancy scales with the area of a cell; a
        volume-like crowd needs more rounds). One counting kernel and one 8-byte read-back per round."""
        vol = float(np.prod(qext))
        cap = 8 * n + 64

        def ncell(hc):
            return int(np.prod(self._grid_dims(qext, hc)))

        hc = (vol * occupancy / n) ** (1.0 / 3.0)
        hc = max(hc, float(qext.max()) / 512.0, 1.0)
        while ncell(hc) > cap:
            hc *= 1.25
        self.grid_rounds = []
        if not adaptive:
            return self._grid(qext, hc)
        dev = self.device
        target = occupancy + 1.0
        counts = sq = None
        for _ in range(4):
            g = self._grid(qext, hc)
            nc = g.gx * g.gy * g.gz
            if counts is None or len(counts) < nc:
                counts = wp.zeros(nc, dtype=wp.int32, device=dev)
                sq = wp.zeros(1, dtype=wp.int64, device=dev)
            else:
                counts.zero_()
                sq.zero_()
            wp.launch(_k_cell_load, dim=n, inputs=[self.Q, g, counts, sq], device=dev)
            seen = 1.0 + 2.0 * float(sq.numpy()[0]) / n
            self.grid_rounds.append((round(hc, 3), nc, round(seen, 2)))
            if seen <= 1.5 * target:
                return g
            h2 = max(hc * (target / seen) ** 0.5, float(qext.max()) / 512.0, 1.0)
            while ncell(h2) > cap and h2 < hc:
                h2 *= 1.1
            if h2 >= hc * 0.95:  # at the cell cap
                return g
            hc = h2
        return self._grid(qext, hc)

    # -- stars ---------------------------------------------------------------------------------
    def active_targets(self):
        """Indices of the non-duplicate points in grid-cell order (neighbouring threads work on nearby
        points: coherent memory access)."""
        return self.cpts[: self.n - self.n_dup]

    def _launch_star(self, rows, targets, emit_all, cap, slots, counts, status, direct, offs, out, ecap):
        dev = self.device
        n = len(rows)
        batch = max(1, SCRATCH_EDGES // ecap)
        edges = wp.empty(min(n, batch) * ecap, dtype=wp.vec2i, device=dev)
        for s0 in range(0, n, batch):
            r = rows[s0: min(n, s0 + batch)]
            wp.launch(_k_star, dim=len(r), inputs=[self.Q, self.cstart, self.cpts, self.blo, self.bhi, self.bcnt,
                                                   self.grid, r, targets, int(emit_all), cap, slots, counts, status,
                                                   direct, offs, out, edges, ecap], device=dev)

    def stars(self, targets, emit_all: bool, cap: int | None = None) -> StarResult:
        """Star tets of ``targets`` (int32 point indices): all of them (``emit_all``, with the producing
        point in ``prod``) or each tet once, from the owner vertex chosen by a hash of the tet."""
        dev = self.device
        nt = len(targets)
        if cap is None:
            cap = 48 if emit_all else 16
        if nt == 0:
            return StarResult(wp.empty(0, dtype=wp.vec4i, device=dev), wp.empty(0, dtype=wp.int32, device=dev) if emit_all
                              else None, 0, None, None)
        slots = wp.empty(nt * cap, dtype=wp.vec4i, device=dev)
        counts = wp.empty(nt, dtype=wp.int32, device=dev)
        status = wp.empty(nt, dtype=wp.int32, device=dev)
        dummy_i = wp.empty(1, dtype=wp.int32, device=dev)
        dummy_v = wp.empty(1, dtype=wp.vec4i, device=dev)
        rows = wp.array(np.arange(nt, dtype=np.int32), device=dev)
        self._launch_star(rows, targets, emit_all, cap, slots, counts, status, 0, dummy_i, dummy_v, LINK_CAP)
        nbad = wp.zeros(2, dtype=wp.int32, device=dev)
        wp.launch(_k_count_bad, dim=nt, inputs=[status, counts, cap, nbad], device=dev)
        n_bad, n_over = (int(x) for x in nbad.numpy())
        big_rows = np.zeros(0, np.int32)
        if n_bad:  # link overflow / iteration limit: retry those stars with a large open-edge list
            st = status.numpy()
            big_rows = np.flatnonzero((st & (ST_OVERFLOW | ST_ITER)) != 0).astype(np.int32)
            if len(big_rows):
                self._launch_star(wp.array(big_rows, device=dev), targets, emit_all, cap, slots, counts, status, 0,
                                  dummy_i, dummy_v, LINK_CAP_BIG)
            nbad.zero_()
            wp.launch(_k_count_bad, dim=nt, inputs=[status, counts, cap, nbad], device=dev)
            n_bad, n_over = (int(x) for x in nbad.numpy())
            if n_bad:
                st = status.numpy()
                bad = np.flatnonzero(st)
                tnp = targets.numpy()
                return StarResult(wp.empty(0, dtype=wp.vec4i, device=dev), None, n_bad, st[bad], tnp[bad])
        offs = _exclusive_scan(counts, dev)
        m = _total(counts, offs)
        out = wp.empty(max(m, 1), dtype=wp.vec4i, device=dev)
        wp.launch(_k_compact, dim=nt, inputs=[counts, offs, cap, slots, out], device=dev)
        if n_over:  # stars with more than cap tets to write: recompute them, writing straight to out
            cnp = counts.numpy()
            over = np.flatnonzero(cnp > cap).astype(np.int32)
            isbig = np.isin(over, big_rows)
            for sel, ecap in ((over[~isbig], LINK_CAP), (over[isbig], LINK_CAP_BIG)):
                if len(sel):
                    c2 = wp.empty(nt, dtype=wp.int32, device=dev)
                    s2 = wp.empty(nt, dtype=wp.int32, device=dev)
                    self._launch_star(wp.array(sel, device=dev), targets, emit_all, 0, dummy_v, c2, s2, 1, offs, out, ecap)
        out = out[:m]
        prod = None
        if emit_all:
            prod = wp.empty(max(m, 1), dtype=wp.int32, device=dev)
            wp.launch(_k_set_prod, dim=nt, inputs=[targets, counts, offs, prod], device=dev)
            prod = prod[:m]
        return StarResult(out, prod, 0, None, None)

    # -- adjacency and certification ------------------------------------------------------------
    def adjacency(self, tets):
        """(nb int32 [4M]: for face f of tet t, nb[4t+f] = 4t'+f' of the tet sharing it or -1 on the hull;
        number of faces shared by more than two tets or by two tets on the same side)."""
        dev = self.device
        m = len(tets)
        nf = 4 * m
        keys = wp.empty(2 * nf, dtype=wp.uint64, device=dev)
        vals = wp.empty(2 * nf, dtype=wp.int32, device=dev)
        wp.launch(_k_face_keys, dim=nf, inputs=[tets, keys, vals], device=dev)
        wp.utils.radix_sort_pairs(keys, vals, nf, 0, 42 + max(1, int(self.n - 1).bit_length()))  # key < 2^(42+k)
        nb = wp.empty(nf, dtype=wp.int32, device=dev)
        err = wp.zeros(1, dtype=wp.int32, device=dev)
        wp.launch(_k_face_match, dim=nf, inputs=[keys, vals, nf, tets, nb, err], device=dev)
        return nb, int(err.numpy()[0])

    def check(self, tets, nb=None):
        """Mark the vertices of non-positive tets, non-locally-Delaunay faces, reflex hull edges and
        unused points. Returns (mark int32 [N] wp.array, n_violations, n_face_errors, n_unused, nb); the
        failing tets (tbad int32 [M]) are left in ``self.last_tbad`` and the mark in ``self.last_mark`` (also
        after :meth:`certify`, which returns only the counts)."""
        dev = self.device
        face_err = 0
        if nb is None:
            nb, face_err = self.adjacency(tets)
        self.last_mark = mark = wp.zeros(self.n, dtype=wp.int32, device=dev)
        self.last_tbad = tbad = wp.zeros(max(len(tets), 1), dtype=wp.int32, device=dev)
        nviol = wp.zeros(1, dtype=wp.int32, device=dev)
        used = wp.zeros(self.n, dtype=wp.int32, device=dev)
        if len(tets):
            wp.launch(_k_check, dim=len(tets), inputs=[tets, nb, self.Q, mark, tbad, nviol], device=dev)
            wp.launch(_k_used, dim=len(tets), inputs=[tets, used], device=dev)
        nun = wp.zeros(1, dtype=wp.int32, device=dev)
        wp.launch(_k_unused_mark, dim=self.n, inputs=[used, self.dup, mark, nun], device=dev)
        return mark, int(nviol.numpy()[0]), face_err, int(nun.numpy()[0]), nb

    def certify(self, tets, nb=None) -> tuple[bool, dict]:
        """True when ``tets`` (wp.array vec4i) is the (symbolically perturbed) Delaunay tetrahedralisation
        of the snapped points: faces matched by two oppositely oriented tets or on the hull, every tet
        positive, every interior face locally Delaunay, every hull edge convex, every point used
        (Delaunay lemma). ``info`` holds the counts and ``nb`` (the face adjacency, reusable by :func:`repair`)."""
        _, nviol, face_err, nun, nb = self.check(tets, nb)
        info = {"violations": nviol, "face_errors": face_err, "unused": nun, "nb": nb}
        return (nviol == 0 and face_err == 0 and nun == 0 and len(tets) > 0), info

    def real_orientation(self, tets, flat_tol: float) -> tuple[int, int]:
        """(tets with det <= 0, flat tets with |det| < flat_tol * longest edge^3) for the *input* positions."""
        nbad = wp.zeros(2, dtype=wp.int32, device=self.device)
        if len(tets):
            wp.launch(_k_real_orient, dim=len(tets), inputs=[self.P, tets, wp.float64(flat_tol), nbad], device=self.device)
        a, b = nbad.numpy()
        return int(a), int(b)

    def count_near_duplicates(self, tol: float) -> int:
        """Points within ``tol`` (input units) of a lower-indexed point (exact snapped duplicates excluded:
        they are counted in ``n_dup``)."""
        n = wp.zeros(1, dtype=wp.int32, device=self.device)
        na = self.n - self.n_dup
        wp.launch(_k_near_dups, dim=na, inputs=[self.P, self.Q, self.cstart, self.cpts, self.grid, wp.float64(tol),
                                                wp.float64(tol * self.scale * (1.0 + 1e-9) + 2.0), n], device=self.device)
        return int(n.numpy()[0])

    def predicate(self, idx: np.ndarray, mode: int) -> np.ndarray:
        """Test hook (see ``_k_pred``): idx int [K, 4 or 5] point indices."""
        a = wp.array(np.ascontiguousarray(idx, dtype=np.int32), dtype=wp.int32, device=self.device)
        out = wp.empty(len(idx), dtype=wp.int32, device=self.device)
        wp.launch(_k_pred, dim=len(idx), inputs=[self.Q, a, mode, out], device=self.device)
        return out.numpy()

    def apex(self, faces: np.ndarray) -> np.ndarray:
        """Test hook: apex index (or -1) on the positive side of each face int [K,3]."""
        fa = wp.array(np.ascontiguousarray(faces, dtype=np.int32), dtype=wp.vec3i, device=self.device)
        out = wp.empty(len(faces), dtype=wp.int32, device=self.device)
        wp.launch(_k_apex, dim=len(faces), inputs=[self.Q, self.cstart, self.cpts, self.blo, self.bhi, self.bcnt,
                                                    self.grid, fa, out], device=self.device)
        return out.numpy()

    def snapped(self) -> np.ndarray:
        """Snapped integer coordinates float64 [N,3] (what the predicates see)."""
        return self.Q.numpy()


class WarpDelaunayError(RuntimeError):
    """The Warp triangulation could not be completed (star failures or failed certification)."""


@dataclass
class WarpResult:
    """Result of :func:`triangulate_warp` / :func:`repair`.

    ``tets`` int32 [M,4] numpy (None with ``download=False``) and ``tets_wp`` the same on the device
    (wp.vec4i [M]; ``wp.to_torch(tets_wp)`` views it as an int32 [M,4] tensor), positively oriented for
    the snapped points (so for the input points wherever the tet is not co-spherical/flat within the
    snapping resolution); ``missing`` int64 [K] exact duplicates after snapping, left out; ``nb`` the
    face adjacency of ``tets_wp`` when it was certified (lets the next :func:`repair` skip a sort).
    """

    tets: np.ndarray | None
    tets_wp: "wp.array"
    missing: np.ndarray
    device: str
    seconds: float
    stage_seconds: dict = field(default_factory=dict)
    certified: bool | None = None
    repaired: bool = False
    n_recomputed: int = 0
    rounds: int = 0
    fallback: str | None = None
    info: dict = field(default_factory=dict)
    nb: "wp.array | None" = None


def _tets_in(tets, device):
    if isinstance(tets, wp.array):
        if tets.dtype != wp.vec4i:
            raise ValueError("tets must be a wp.array of vec4i")
        return tets if str(tets.device) == str(wp.get_device(device)) else wp.clone(tets, device=device)
    if hasattr(tets, "detach"):
        t = tets.detach()
        if t.ndim != 2 or t.shape[1] != 4:
            raise ValueError(f"tets must have shape [M,4], got {tuple(t.shape)}")
        t = t.int().contiguous()
        if t.device.type == "cuda" and str(device).startswith("cuda"):
            return wp.from_torch(t, dtype=wp.vec4i)
        tets = t.cpu().numpy()
    t = np.ascontiguousarray(np.asarray(tets, dtype=np.int32))
    if t.ndim != 2 or t.shape[1] != 4:
        raise ValueError(f"tets must have shape [M,4], got {t.shape}")
    return wp.array(t, dtype=wp.vec4i, device=device)


def _finish(dl, tets_wp, stages, t_start, download, flat_tol=None, **kw) -> WarpResult:
    if flat_tol is not None:
        info = kw.setdefault("info", {})
        info["real_nonpositive"], info["real_flat"] = dl.real_orientation(tets_wp, flat_tol)
    out = None
    if download:
        t0 = time.perf_counter()
        out = tets_wp.numpy().reshape(-1, 4).astype(np.int32, copy=False)
        stages["download"] = time.perf_counter() - t0
    info = kw.pop("info", {})
    nb = info.pop("nb", None)
    info.setdefault("grid_dims", dl.dims)
    if dl.grid_rounds:
        info.setdefault("grid_rounds", list(dl.grid_rounds))  # (cell edge, cells, occupancy seen) per round
    return WarpResult(tets=out, tets_wp=tets_wp, missing=dl.duplicates, device=dl.device,
                      seconds=time.perf_counter() - t_start, stage_seconds=stages, info=info, nb=nb, **kw)


def _full(dl: WarpDelaunay, verify: bool, stages: dict, method: str = "stars"):
    t0 = time.perf_counter()
    info = {}
    tets = None
    if method in ("waves", "auto"):
        try:
            tets, info = _full_waves(dl)
        except WarpDelaunayError as e:
            if method == "waves":
                raise
            logger.warning("warp delaunay: wave growth failed (%s); computing every star", e)
            info = {"waves_failed": str(e)}
        _sync(dl.device)
        stages["waves"] = time.perf_counter() - t0
        t0 = time.perf_counter()
    if tets is None:
        targets = dl.active_targets()
        res = dl.stars(targets, emit_all=False)
        _sync(dl.device)
        stages["stars"] = time.perf_counter() - t0
        if res.n_bad:
            codes = np.bitwise_or.reduce(res.status)
            raise WarpDelaunayError(f"{res.n_bad} star(s) failed (status bits {int(codes)}: 1 nn, 2 pencil, 4 first "
                                    f"tet, 8 link overflow, 16 iterations; first points {res.failed_points[:8].tolist()})")
        tets = res.tets
    certified = None
    if verify:
        t0 = time.perf_counter()
        certified, vinfo = dl.certify(tets)
        stages["verify"] = time.perf_counter() - t0
        if not certified:
            vinfo.pop("nb", None)
            raise WarpDelaunayError(f"warp triangulation failed certification: {vinfo}")
        info.update(vinfo)
    return tets, certified, info


def triangulate_warp(points, device: str | None = None, verify: bool = True, occupancy: float = 6.0,
                     download: bool = True, method: str = "auto", adaptive: bool | None = None) -> WarpResult:
    """Delaunay tetrahedralisation of ``points`` float [N,3] (numpy or torch) on a Warp device.

    ``method``: "waves" grows the tets from the stars of one seed point per grid block by gift-wrapping
    waves (each tet found about once); "stars" computes the star of every point (each tet found four
    times, one kernel, no host round trips); "auto" (default) runs waves, and stars if they fail.
    Returns a :class:`WarpResult`. ``verify`` certifies the result on the device
    (:meth:`WarpDelaunay.certify`). ``occupancy`` / ``adaptive``: the point grid (:class:`WarpDelaunay`).
    Raises :class:`WarpDelaunayError` on failure.
    """
    t_start = time.perf_counter()
    dl = WarpDelaunay(points, device=device, occupancy=occupancy, adaptive=adaptive)
    _sync(dl.device)
    return triangulate_dl(dl, verify=verify, download=download, method=method,
                          stages={"setup": time.perf_counter() - t_start}, t_start=t_start)


def triangulate_dl(dl: WarpDelaunay, verify: bool = True, download: bool = True, method: str = "auto",
                   flat_tol: float | None = None, stages: dict | None = None, t_start: float | None = None) -> WarpResult:
    """:func:`triangulate_warp` on an existing :class:`WarpDelaunay`. With ``flat_tol``, ``info`` also gets
    ``real_nonpositive`` / ``real_flat``: tets with det <= 0 / |det| < flat_tol * longest edge^3 for the
    input (unsnapped) positions."""
    if method not in ("auto", "stars", "waves"):
        raise ValueError(f"method must be 'auto', 'stars' or 'waves', got {method!r}")
    t_start = time.perf_counter() if t_start is None else t_start
    stages = {} if stages is None else stages
    tets, certified, info = _full(dl, verify, stages, method)
    if flat_tol is not None:
        info["real_nonpositive"], info["real_flat"] = dl.real_orientation(tets, flat_tol)
    return _finish(dl, tets, stages, t_start, download, certified=certified, info=info)


def repair(points, prev_tets, device: str | None = None, max_rounds: int = 12, verify: bool = True,
           occupancy: float = 6.0, full_fallback: bool = True, download: bool = True,
           prev_nb=None, method: str = "auto", flat_tol: float | None = None, max_star_fraction: float = 0.1,
           max_left_out: int = 4096, adaptive: bool | None = None) -> WarpResult:
    """Restore the Delaunay property of ``prev_tets`` (a triangulation of the same points before they
    moved: int [M,4] numpy / torch, a wp.vec4i array, or a previous :class:`WarpResult`, whose ``nb``
    is then reused) for the moved ``points`` float [N,3], recomputing only the stars of the vertices of
    failing tets / faces / hull edges and of points the old tets left out, then of every vertex whose
    star disagrees with the kept tets, until they all agree.

    ``method``: "cavity" removes the failing tets, grows the cavity until every kept tet on it has an
    empty circumsphere (then every kept tet is Delaunay, by the walk argument of the Delaunay lemma)
    and refills it wave by wave from its open faces (one exact apex search per new tet); "stars"
    recomputes the stars as above; "auto" (default) tries the cavity first, then the stars.

    A point that moved out of its old star into a kept tet far from the cavity is left out by the
    refill (kept tets are only checked against their neighbours); up to ``max_left_out`` such points are
    inserted by a second cavity pass over their conflict regions (seeded by the tets containing them:
    a box test of every tet against every such point, then the exact insphere test), up to 3 times. With "auto" the star recomputation
    gives up for a full rebuild once it would recompute more than ``max_star_fraction`` of the stars (a full
    build is cheaper then: on an H100 recomputing 98% of 1M stars took 10 s, a full build 1-2.6 s).

    Falls back to a full rebuild (``result.fallback`` says why, logged) when the closure does not
    converge within ``max_rounds``, the old tets are not a face-matched complex, or certification fails
    (``full_fallback=False`` raises :class:`WarpDelaunayError` instead). With ``flat_tol`` the result's
    ``info`` has ``real_nonpositive`` / ``real_flat`` as in :func:`triangulate_dl`. ``occupancy`` /
    ``adaptive``: the point grid (:class:`WarpDelaunay`).
    """
    if method not in ("auto", "cavity", "stars"):
        raise ValueError(f"method must be 'auto', 'cavity' or 'stars', got {method!r}")
    t_start = time.perf_counter()
    stages = {}
    dl = WarpDelaunay(points, device=device, occupancy=occupancy, adaptive=adaptive)
    dev = dl.device
    _sync(dev)
    stages["setup"] = time.perf_counter() - t_start

    def fallback(why: str) -> WarpResult:
        if not full_fallback:
            raise WarpDelaunayError(f"repair failed: {why}")
        logger.warning("warp delaunay repair: %s; full rebuild", why)
        t0 = time.perf_counter()
        tets, certified, info = _full(dl, verify, stages, "auto")
        stages["full"] = time.perf_counter() - t0
        return _finish(dl, tets, stages, t_start, download, flat_tol, certified=certified, repaired=False, fallback=why,
                       info=info)

    if isinstance(prev_tets, WarpResult):
        prev_nb = prev_tets.nb if prev_nb is None else prev_nb
        prev_tets = prev_tets.tets_wp
    t0 = time.perf_counter()
    try:
        old = _tets_in(prev_tets, dev)
    except ValueError as e:
        return fallback(f"previous tets unusable ({e})")
    m_old = len(old)
    if m_old == 0:
        return fallback("no previous tets")
    if dl.n_dup:
        return fallback(f"{dl.n_dup} duplicate points after snapping")
    rng = wp.zeros(2, dtype=wp.int32, device=dev)
    wp.launch(_k_range, dim=m_old, inputs=[old, dl.n, rng], device=dev)
    if int(rng.numpy()[0]):
        return fallback("previous tets index points out of range")
    if prev_nb is not None and len(prev_nb) == 4 * m_old:
        nb, face_err = prev_nb, 0
    else:
        nb, face_err = dl.adjacency(old)
    if face_err:
        return fallback(f"previous tets are not face-matched ({face_err} bad faces)")
    mark, nviol, _, nun, nb = dl.check(old, nb)
    tbad = dl.last_tbad
    _sync(dev)
    stages["check"] = time.perf_counter() - t0
    if nviol == 0 and nun == 0:
        return _finish(dl, old, stages, t_start, download, flat_tol, certified=True, repaired=True, info={"violations": 0, "nb": nb})
    why_cavity = "points unused by the previous tets" if nun else None
    if method in ("auto", "cavity") and nun == 0:
        t0 = time.perf_counter()
        res_t, cinfo = _repair_cavity(dl, old, nb, tbad)
        _sync(dev)
        stages["cavity"] = time.perf_counter() - t0
        if res_t is not None:
            info = {"violations_before": nviol, **cinfo}
            certified = None
            if verify:
                t0 = time.perf_counter()
                certified, vinfo = dl.certify(res_t)
                stages["verify"] = time.perf_counter() - t0
                info.update(vinfo)
            if certified or not verify:
                return _finish(dl, res_t, stages, t_start, download, flat_tol, certified=certified, repaired=True,
                               n_recomputed=0, rounds=cinfo["waves"], info=info)
            t0 = time.perf_counter()
            passes = 0
            while (passes < 3 and vinfo["violations"] == 0 and vinfo["face_errors"] == 0
                   and 0 < vinfo["unused"] <= max_left_out):
                # points left out by the refill: a cavity over their conflict regions inserts them
                passes += 1
                # the certification's mark: with no violations, exactly the left-out points
                left = _compact_indices(dl.last_mark, dev)
                tb2 = wp.zeros(len(res_t), dtype=wp.int32, device=dev)
                wp.launch(_k_conflict, dim=len(res_t), inputs=[res_t, dl.Q, left, len(left), tb2], device=dev)
                res2, cinfo2 = _repair_cavity(dl, res_t, vinfo["nb"], tb2)
                if res2 is None:
                    break
                res_t = res2
                certified, vinfo = dl.certify(res_t)
                info.update({"left_out_passes": passes, "left_out_inserted_tets": cinfo2["new_tets"]})
                if certified:
                    stages["left_out"] = time.perf_counter() - t0
                    info.update(vinfo)
                    return _finish(dl, res_t, stages, t_start, download, flat_tol, certified=True, repaired=True,
                                   n_recomputed=0, rounds=cinfo["waves"], info=info)
            stages["left_out"] = time.perf_counter() - t0
            why_cavity = f"cavity result failed certification ({ {k: v for k, v in vinfo.items() if k != 'nb'} })"
        else:
            why_cavity = cinfo
    if method == "cavity":
        return fallback(f"cavity repair failed: {why_cavity}")
    if why_cavity and method == "auto":
        logger.info("warp delaunay repair: cavity regrowth not used (%s); recomputing stars", why_cavity)
    t0 = time.perf_counter()
    ins_np = np.zeros(dl.n, np.int32)
    inS = wp.zeros(dl.n, dtype=wp.int32, device=dev)
    new_chunks = []  # (tets, prod)
    mark_np = mark.numpy()
    rounds = 0
    touch = wp.empty(m_old, dtype=wp.int32, device=dev)
    ext_old = wp.empty(m_old, dtype=wp.int32, device=dev)
    keep = wp.empty(m_old, dtype=wp.int32, device=dev)
    converged = False
    while rounds < max_rounds:
        rounds += 1
        add = np.flatnonzero(mark_np).astype(np.int32)
        if len(add) == 0:
            converged = True
            break
        n_star = int(ins_np.sum()) + len(add)
        if method == "auto" and n_star > max_star_fraction * dl.n:
            return fallback(f"the repair would recompute {n_star} of {dl.n} stars (more than "
                            f"{max_star_fraction:.0%}); a full rebuild is cheaper")
        ins_np[add] = 1
        inS = wp.array(ins_np, dtype=wp.int32, device=dev)
        res = dl.stars(wp.array(add, dtype=wp.int32, device=dev), emit_all=True)
        if res.n_bad:
            return fallback(f"{res.n_bad} star(s) failed during repair")
        new_chunks.append((res.tets, res.prod))
        # closure: canonical new tets with a vertex outside S <-> old tets touching S and outside S
        new_t = _concat([c[0] for c in new_chunks], wp.vec4i, dev)
        new_p = _concat([c[1] for c in new_chunks], wp.int32, dev)
        canon = wp.empty(max(len(new_t), 1), dtype=wp.int32, device=dev)
        ext_new = wp.empty(max(len(new_t), 1), dtype=wp.int32, device=dev)
        if len(new_t):
            wp.launch(_k_new_flags, dim=len(new_t), inputs=[new_t, new_p, inS, canon, ext_new], device=dev)
        wp.launch(_k_old_flags, dim=m_old, inputs=[old, inS, touch, ext_old, keep], device=dev)
        oi = _compact_indices(ext_old, dev)
        ni = _compact_indices(ext_new[: len(new_t)], dev)
        n_o, n_n = len(oi), len(ni)
        mark = wp.zeros(dl.n, dtype=wp.int32, device=dev)
        if n_o + n_n:
            keys = wp.empty(2 * (n_o + n_n), dtype=wp.uint64, device=dev)
            vals = wp.empty(2 * (n_o + n_n), dtype=wp.int32, device=dev)
            wp.launch(_k_closure_keys, dim=n_o + n_n, inputs=[old, oi, new_t, ni, n_o, keys, vals], device=dev)
            wp.utils.radix_sort_pairs(keys, vals, n_o + n_n)
            nmark = wp.zeros(1, dtype=wp.int32, device=dev)
            wp.launch(_k_closure_match, dim=n_o + n_n, inputs=[keys, vals, n_o + n_n, n_o, old, oi, new_t, ni, inS, mark,
                                                                nmark], device=dev)
        mark_np = mark.numpy()
        mark_np[ins_np == 1] = 0
    if not converged:
        return fallback(f"closure did not converge in {max_rounds} rounds")
    # assemble: old tets not touching S (flags of the last round) + canonical new tets
    ki = _compact_indices(keep, dev)
    ci = _compact_indices(canon[: len(new_t)], dev)
    total = len(ki) + len(ci)
    res_t = wp.empty(max(total, 1), dtype=wp.vec4i, device=dev)
    if len(ki):
        wp.launch(_k_gather_tets, dim=len(ki), inputs=[old, ki, res_t, 0], device=dev)
    if len(ci):
        wp.launch(_k_gather_tets, dim=len(ci), inputs=[new_t, ci, res_t, len(ki)], device=dev)
    res_t = res_t[:total]
    n_s = int(ins_np.sum())
    _sync(dev)
    stages["repair"] = time.perf_counter() - t0
    certified = None
    info = {"recomputed": n_s, "rounds": rounds, "violations_before": nviol, "unused_before": nun,
            "new_tets": len(ci), "kept_tets": len(ki)}
    if verify:
        t0 = time.perf_counter()
        certified, cinfo = dl.certify(res_t)
        stages["verify"] = time.perf_counter() - t0
        info.update(cinfo)
        if not certified:
            info.pop("nb", None)
            return fallback(f"repaired tets failed certification ({ {k: v for k, v in cinfo.items() if k != 'nb'} })")
    return _finish(dl, res_t, stages, t_start, download, flat_tol, certified=certified, repaired=True, n_recomputed=n_s,
                   rounds=rounds, info=info)


def _regrow(dl: WarpDelaunay, faces, max_waves: int, spatial: bool | None = None):
    """Gift-wrap from open faces (wp.vec3i, oriented towards the unknown side; each a face of a Delaunay
    tet) wave by wave: every open face gets the tet of its apex (or is a hull face), the new tets are
    de-duplicated, their faces pair with the open faces and with each other, and the unpaired ones are
    the next wave's open faces. Returns (new tets wp.vec4i, waves, apex searches) or (None, why, 0)."""
    dev = dl.device
    if spatial is None:
        spatial = SPATIAL_SORT
    args = [dl.Q, dl.cstart, dl.cpts, dl.blo, dl.bhi, dl.bcnt, dl.grid]
    new_chunks = []
    waves = 0
    n_search = 0
    while len(faces):
        waves += 1
        if waves > max_waves:
            return None, f"regrowth did not finish in {max_waves} waves", 0
        no = len(faces)
        n_search += no
        if spatial and no > 1:  # open faces in grid-cell order of their centroids (coherent searches)
            ck = wp.empty(2 * no, dtype=wp.int32, device=dev)
            cv = wp.empty(2 * no, dtype=wp.int32, device=dev)
            wp.launch(_k_face_cells, dim=no, inputs=[faces, dl.Q, dl.grid, ck, cv], device=dev)
            wp.utils.radix_sort_pairs(ck, cv, no)
            sf = wp.empty(no, dtype=wp.vec3i, device=dev)
            wp.launch(_k_gather_faces, dim=no, inputs=[faces, cv, sf], device=dev)
            faces = sf
        apex = wp.empty(no, dtype=wp.int32, device=dev)
        keys = wp.empty(2 * no, dtype=wp.uint64, device=dev)
        vals = wp.empty(2 * no, dtype=wp.int32, device=dev)
        wp.launch(_k_wave_apex, dim=no, inputs=[faces] + args[:6] + [dl.grid, apex, keys, vals], device=dev)
        wp.utils.radix_sort_pairs(keys, vals, no)
        first = wp.empty(no, dtype=wp.int32, device=dev)
        wp.launch(_k_wave_unique, dim=no, inputs=[keys, vals, faces, apex, first], device=dev)
        fi = _compact_indices(first, dev)
        nn = len(fi)
        new = wp.empty(max(nn, 1), dtype=wp.vec4i, device=dev)
        if nn:
            wp.launch(_k_wave_tets, dim=nn, inputs=[fi, vals, faces, apex, new], device=dev)
        new = new[:nn]
        new_chunks.append(new)
        ne = no + 4 * nn
        keys = wp.empty(2 * ne, dtype=wp.uint64, device=dev)
        vals = wp.empty(2 * ne, dtype=wp.int32, device=dev)
        wp.launch(_k_wave_face_keys, dim=ne, inputs=[faces, no, new, keys, vals], device=dev)
        wp.utils.radix_sort_pairs(keys, vals, ne)
        newopen = wp.zeros(max(4 * nn, 1), dtype=wp.int32, device=dev)
        err = wp.zeros(1, dtype=wp.int32, device=dev)
        wp.launch(_k_wave_match, dim=ne, inputs=[keys, vals, ne, no, faces, apex, new, newopen, err], device=dev)
        if int(err.numpy()[0]):
            return None, f"inconsistent regrowth in wave {waves}", 0
        oi = _compact_indices(newopen[: 4 * nn], dev)
        faces = wp.empty(max(len(oi), 1), dtype=wp.vec3i, device=dev)
        if len(oi):
            wp.launch(_k_open_from_new, dim=len(oi), inputs=[oi, new, faces], device=dev)
        faces = faces[: len(oi)]
    return _concat(new_chunks, wp.vec4i, dev), waves, n_search


def _unique_tets(tets, device):
    """Distinct tets of a wp.vec4i array (first occurrence in hash order; deterministic)."""
    n = len(tets)
    keys = wp.empty(2 * n, dtype=wp.uint64, device=device)
    vals = wp.empty(2 * n, dtype=wp.int32, device=device)
    wp.launch(_k_tet_keys, dim=n, inputs=[tets, keys, vals], device=device)
    wp.utils.radix_sort_pairs(keys, vals, n)
    first = wp.empty(n, dtype=wp.int32, device=device)
    wp.launch(_k_tet_unique, dim=n, inputs=[keys, vals, tets, first], device=device)
    fi = _compact_indices(first, device)
    out = wp.empty(max(len(fi), 1), dtype=wp.vec4i, device=device)
    if len(fi):
        wp.launch(_k_gather_sorted, dim=len(fi), inputs=[tets, fi, vals, out], device=device)
    return out[: len(fi)]


def _full_waves(dl: WarpDelaunay, seed_stride: int = 1, max_waves: int = 100000):
    """Full build by gift-wrapping waves from seed stars (one seed point per block, or per every
    ``seed_stride``-th block along each axis): each tet is found about once instead of once per corner.
    Returns (tets, info) or raises WarpDelaunayError."""
    dev = dl.device
    g = dl.grid
    nbk = g.bx * g.by * g.bz
    flags = wp.empty(nbk, dtype=wp.int32, device=dev)
    seed = wp.empty(nbk, dtype=wp.int32, device=dev)
    wp.launch(_k_block_seed, dim=nbk, inputs=[dl.bcnt, dl.cstart, dl.cpts, g, seed_stride, flags, seed], device=dev)
    si = _compact_indices(flags, dev)
    seeds = wp.empty(max(len(si), 1), dtype=wp.int32, device=dev)
    if len(si):
        wp.launch(_k_gather_i32, dim=len(si), inputs=[seed, si, seeds], device=dev)
    seeds = seeds[: len(si)]
    res = dl.stars(seeds, emit_all=True)
    if res.n_bad:
        raise WarpDelaunayError(f"{res.n_bad} seed star(s) failed")
    init = _unique_tets(res.tets, dev)
    ni = len(init)
    ne = 4 * ni
    keys = wp.empty(2 * ne, dtype=wp.uint64, device=dev)
    vals = wp.empty(2 * ne, dtype=wp.int32, device=dev)
    nofaces = wp.empty(1, dtype=wp.vec3i, device=dev)
    noapex = wp.empty(1, dtype=wp.int32, device=dev)
    wp.launch(_k_wave_face_keys, dim=ne, inputs=[nofaces, 0, init, keys, vals], device=dev)
    wp.utils.radix_sort_pairs(keys, vals, ne)
    newopen = wp.zeros(ne, dtype=wp.int32, device=dev)
    err = wp.zeros(1, dtype=wp.int32, device=dev)
    wp.launch(_k_wave_match, dim=ne, inputs=[keys, vals, ne, 0, nofaces, noapex, init, newopen, err], device=dev)
    if int(err.numpy()[0]):
        raise WarpDelaunayError("inconsistent seed stars")
    oi = _compact_indices(newopen, dev)
    faces = wp.empty(max(len(oi), 1), dtype=wp.vec3i, device=dev)
    if len(oi):
        wp.launch(_k_open_from_new, dim=len(oi), inputs=[oi, init, faces], device=dev)
    faces = faces[: len(oi)]
    new_t, waves, n_search = _regrow(dl, faces, max_waves)
    if new_t is None:
        raise WarpDelaunayError(f"wave growth failed: {waves}")
    return _concat([init, new_t], wp.vec4i, dev), {"method": "waves", "seeds": len(seeds), "seed_tets": ni,
                                                    "waves": waves, "apex_searches": n_search}


def _repair_cavity(dl: WarpDelaunay, old, nb, tbad, max_waves: int = 64):
    """Cavity regrowth: kept tets (tbad == 0) with a hull face must have nothing beyond it and kept tets
    on the cavity an empty circumsphere (else they join the cavity), so that every kept tet is Delaunay;
    the cavity is then refilled wave by wave from its open faces with the exact apex search.
    Returns (tets wp.vec4i, info) or (None, why)."""
    dev = dl.device
    m = len(old)
    verified = wp.zeros(m, dtype=wp.int32, device=dev)
    need = wp.empty(m, dtype=wp.int32, device=dev)
    n_verified = 0
    args = [dl.Q, dl.cstart, dl.cpts, dl.blo, dl.bhi, dl.bcnt, dl.grid]
    # kept hull faces: no point beyond them (with the empty spheres of the kept tets on the cavity this
    # makes every kept tet Delaunay: a point inside a kept sphere could be walked to across kept faces
    # until a cavity face or a hull face, contradicting one of the two checks)
    nhull = wp.zeros(1, dtype=wp.int32, device=dev)
    wp.launch(_k_hull_verify, dim=m, inputs=[old, nb] + args + [tbad, nhull], device=dev)
    for _ in range(64):
        wp.launch(_k_boundary, dim=m, inputs=[nb, tbad, verified, need], device=dev)
        idx = _compact_indices(need, dev)
        if len(idx) == 0:
            break
        n_verified += len(idx)
        ngrow = wp.zeros(1, dtype=wp.int32, device=dev)
        wp.launch(_k_verify, dim=len(idx), inputs=[old, idx] + args[:6] + [dl.grid, tbad, verified, ngrow], device=dev)
        if int(ngrow.numpy()[0]) == 0:
            break
    else:
        return None, "cavity verification did not settle"
    flags = wp.empty(4 * m, dtype=wp.int32, device=dev)
    wp.launch(_k_open_flags, dim=4 * m, inputs=[nb, tbad, flags], device=dev)
    slots = _compact_indices(flags, dev)
    faces = wp.empty(max(len(slots), 1), dtype=wp.vec3i, device=dev)
    if len(slots):
        wp.launch(_k_slot_faces, dim=len(slots), inputs=[old, slots, faces], device=dev)
    faces = faces[: len(slots)]
    keep = wp.empty(m, dtype=wp.int32, device=dev)
    wp.launch(_k_not, dim=m, inputs=[tbad, keep], device=dev)
    ki = _compact_indices(keep, dev)
    if len(ki) == 0 or len(faces) == 0:
        return None, "nothing to keep"
    t_refill = time.perf_counter()  # the compactions above read their counts back: the device is idle here
    new_t, waves, n_search = _regrow(dl, faces, max_waves)
    if new_t is None:
        return None, waves
    total = len(ki) + len(new_t)
    res_t = wp.empty(total, dtype=wp.vec4i, device=dev)
    wp.launch(_k_gather_tets, dim=len(ki), inputs=[old, ki, res_t, 0], device=dev)
    if len(new_t):
        wp.copy(res_t, new_t, dest_offset=len(ki), src_offset=0, count=len(new_t))
    return res_t, {"method": "cavity", "removed_tets": m - len(ki), "new_tets": len(new_t), "waves": waves,
                   "verified_tets": n_verified, "hull_removed": int(nhull.numpy()[0]), "apex_searches": n_search,
                   "refill_s": round(time.perf_counter() - t_refill, 4)}


def _concat(chunks, dtype, device):
    chunks = [c for c in chunks if c is not None and len(c)]
    if not chunks:
        return wp.empty(0, dtype=dtype, device=device)
    if len(chunks) == 1:
        return chunks[0]
    out = wp.empty(sum(len(c) for c in chunks), dtype=dtype, device=device)
    o = 0
    for c in chunks:
        wp.copy(out, c, dest_offset=o, src_offset=0, count=len(c))
        o += len(c)
    return out
