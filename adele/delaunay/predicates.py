"""Exact arithmetic and exact geometric predicates of the Warp Delaunay (``wp.func`` helpers).

* **Exact arithmetic on snapped points.** Points are snapped to an integer lattice over their bounding
  box: ``q = rint((p - lo) * s)`` with one scale ``s = (2^50 - 1) / max extent`` for all three axes
  (so spheres stay spheres and a rectilinear lattice stays exactly co-spherical / coplanar;
  :class:`adele.delaunay.warp.WarpDelaunay` snaps them). The triangulation is the *exact* Delaunay
  tetrahedralisation of the snapped points (resolution 8.9e-16 x the largest extent, the float64
  resolution at the far end of the box; it can differ from the one of the unsnapped input only for
  configurations co-spherical to within that). Orientation and insphere tests are float64 determinants
  with a static error bound (``|det| > c * permanent``, c ~ 100x the rounding bound; differences of
  snapped coordinates are exact in float64) and an exact fallback in 288-bit integer arithmetic
  (12 balanced limbs of 24 bits in int64, see ``_bmul``).
* **Symbolic perturbation.** Co-spherical sets are resolved by perturbing the lifted coordinate
  ``|q_i|^2`` by ``eps^(i+1)`` (a point with a smaller index is lifted more): the insphere test never
  returns 0 (a 0 determinant is decided by the first non-zero cofactor, an orientation of 4 of the 5
  points, in index order). This is a regular triangulation with infinitesimal weights, unique and a
  refinement of the Delaunay subdivision, so every thread makes the same decisions and no flat tet is
  emitted for exactly co-spherical input (orientation is not perturbed: coplanar points never form a tet).

The float64 constants below are shared with the searches (:mod:`.search`). ``_k_pred`` is a test hook
(:meth:`adele.delaunay.warp.WarpDelaunay.predicate`). Python-integer references of these predicates:
:mod:`adele.delaunay.check`.
"""

from __future__ import annotations

from adele.ops._wp import wp

from ._common import _M_CHECK, _OPTIONS

wp.set_module_options(_OPTIONS)  # the Warp module of this file's wp.func helpers: the kernels' options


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
# test hook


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
