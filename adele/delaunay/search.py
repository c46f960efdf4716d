"""The point grid and the exact searches of the Warp Delaunay: nearest neighbour, sphere pencil, apex.

* **Apex search.** Points are bucketed in a uniform grid (about ``occupancy`` points per cell, sorted by
  cell with ``wp.utils.radix_sort_pairs``; the grid construction kernels are at the end of this file,
  :class:`adele.delaunay.warp.WarpDelaunay` launches them); a search visits cells in Chebyshev rings
  around the face centroid, pruning cells on the negative side of the face plane and outside the
  current best sphere (with rigorous float margins), and stops when the covered cube contains the part
  of the best sphere on the positive side. After ``KF`` rings it continues over rings of 4x4x4-cell
  blocks with tight point bounds (so hull faces, with no apex, are proven empty cheaply).
* The same traversal finds a point's nearest neighbour and the first point hit by a sphere pencil
  (the first tet of a star, :mod:`.star`); ``_sphere_has_point`` asks whether a tet's circumsphere holds
  a point (the cavity repair, :mod:`.repair`).
"""

from __future__ import annotations

from adele.ops._wp import wp

from ._common import _M_APEX, _M_HOST, _OPTIONS
from .predicates import (
    _F_1M12, _F_1M9, _F_1P12, _F_1P6, _F_1P9, _F_3E4, _F_4E15, _F_E14, _F_E4, _F_E6, _F_E9, _F_HUGE, _dist_cmp_exact,
    _dot_sign_exact, _insphere, _orient, _pencil_cmp_exact, _pencil_sos,
)

wp.set_module_options(_OPTIONS)  # the Warp module of this file's wp.func helpers: the kernels' options


KF = 2  # fine rings before the block rings
BLOCK = 4  # cells per block edge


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


# ------------------------------------------------------------------------------------------------
# grid construction kernels


@wp.kernel(module=_M_HOST)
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


@wp.kernel(module=_M_HOST)
def _k_cell_keys(Q: wp.array(dtype=wp.vec3d), grid: _Grid, keys: wp.array(dtype=wp.int32), vals: wp.array(dtype=wp.int32)):
    i = wp.tid()
    keys[i] = _cell_id(Q[i], grid)
    vals[i] = i


@wp.kernel(module=_M_HOST)
def _k_cell_load(Q: wp.array(dtype=wp.vec3d), grid: _Grid, counts: wp.array(dtype=wp.int32),
                 sq: wp.array(dtype=wp.int64)):
    """counts[cell] += 1 per point; sq[0] += the point's rank in its cell (integer atomics: the total,
    sum over cells of c (c - 1) / 2, is order-independent)."""
    i = wp.tid()
    r = wp.atomic_add(counts, _cell_id(Q[i], grid), 1)
    wp.atomic_add(sq, 0, wp.int64(r))


@wp.kernel(module=_M_HOST)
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


@wp.kernel(module=_M_HOST)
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


@wp.kernel(module=_M_HOST)
def _k_dup_keys(dup: wp.array(dtype=wp.int32), sentinel: int, keys: wp.array(dtype=wp.int32), vals: wp.array(dtype=wp.int32)):
    t = wp.tid()
    if dup[vals[t]] == 1:
        keys[t] = sentinel


@wp.kernel(module=_M_HOST)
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


# ------------------------------------------------------------------------------------------------
# apex search of given faces (test hook); empty-sphere test of a tet (cavity repair)


@wp.kernel(module=_M_APEX)
def _k_apex(Q: wp.array(dtype=wp.vec3d), cstart: wp.array(dtype=wp.int32), cpts: wp.array(dtype=wp.int32),
            blo: wp.array(dtype=wp.vec3d), bhi: wp.array(dtype=wp.vec3d), bcnt: wp.array(dtype=wp.int32), grid: _Grid,
            faces: wp.array(dtype=wp.vec3i), out: wp.array(dtype=wp.int32)):
    """Test hook: apex of maximal empty circumsphere on the positive side of each face (or -1)."""
    i = wp.tid()
    f = faces[i]
    out[i] = _find_apex(f[0], f[1], f[2], grid, Q, cstart, cpts, blo, bhi, bcnt)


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
