"""Face adjacency and the on-device certification of a triangulation, and checks of the unsnapped input.

A triangulation is certified (:meth:`adele.delaunay.warp.WarpDelaunay.certify`) when every face is
matched by two oppositely oriented tets or lies on the hull (``_k_face_match``), every tet is positive,
every interior face locally Delaunay and every hull edge convex (``_k_check``), and every point is used
(``_k_used``, ``_k_unused_mark``): by the Delaunay lemma it is then the Delaunay tetrahedralisation.
The same checks find the failing tets a repair starts from (:mod:`.repair`).

``_k_real_orient`` and ``_k_near_dups`` check the *input* (unsnapped) positions, as the front end does
(:mod:`adele.delaunay.frontend`): non-positive / flat tets and near-duplicate points.
"""

from __future__ import annotations

from adele.ops._wp import wp

from ._common import _M_CHECK, _M_HOST, _M_WAVES, _OPTIONS
from .predicates import _insphere, _orient
from .search import _Grid

wp.set_module_options(_OPTIONS)  # the Warp module of this file's wp.func helpers: the kernels' options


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


@wp.kernel(module=_M_HOST)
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


@wp.kernel(module=_M_HOST)
def _k_used(tets: wp.array(dtype=wp.vec4i), used: wp.array(dtype=wp.int32)):
    i = wp.tid()
    t = tets[i]
    for k in range(4):
        used[t[k]] = 1


@wp.kernel(module=_M_HOST)
def _k_unused_mark(used: wp.array(dtype=wp.int32), dup: wp.array(dtype=wp.int32), mark: wp.array(dtype=wp.int32),
                   nun: wp.array(dtype=wp.int32)):
    i = wp.tid()
    if used[i] == 0 and dup[i] == 0:
        mark[i] = 1
        wp.atomic_add(nun, 0, 1)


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
