"""The star of a point: every Delaunay tet incident to it, one thread per point (``_k_star``).

* **Stars.** One thread per point ``p`` computes the star of ``p`` (all Delaunay tets incident to it)
  independently: nearest neighbour ``q`` (its diametral ball is empty, so ``pq`` is a Delaunay edge);
  the sphere pencil through ``p, q`` grown along ``u = (p - q) x w`` (``w`` a pseudo-random vector
  in {-1, 0, 1}^3; exact ties are ordered by the same symbolic perturbation) hits a first point ``r``,
  a Delaunay triangle; gift-wrapping across the faces of the star around ``p`` (an open-edge list of the
  link, at most ``LINK_CAP`` entries, :mod:`.warp`) finds each next tet as the apex of maximal empty
  circumsphere on the positive side of the face. Each tet is written once, by one of its 4 vertices
  chosen by a hash of the tet. One kernel, deterministic output order (by owner point, then growth order).

The searches are in :mod:`.search`; :meth:`adele.delaunay.warp.WarpDelaunay.stars` launches the kernel,
retries the stars that overflowed and compacts their tets (``_k_compact``, ``_k_count_bad``,
``_k_set_prod``). Stars seed the waves (:mod:`.waves`), and a star closure recomputes some in a repair.
"""

from __future__ import annotations

from adele.ops._wp import wp

from ._common import _M_HOST, _M_STAR, _OPTIONS
from .predicates import _F_E4, _F_HUGE
from .search import _Grid, _Srch, _find_apex, _search

wp.set_module_options(_OPTIONS)  # the Warp module of this file's wp.func helpers: the kernels' options


# status bits of a star
ST_NN = 1
ST_PENCIL = 2
ST_FIRST = 4
ST_OVERFLOW = 8
ST_ITER = 16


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
# compaction of the stars' tets


@wp.kernel(module=_M_HOST)
def _k_compact(counts: wp.array(dtype=wp.int32), offs: wp.array(dtype=wp.int32), cap: int,
               slots: wp.array(dtype=wp.vec4i), out: wp.array(dtype=wp.vec4i)):
    i = wp.tid()
    c = counts[i]
    if c <= cap:
        o = offs[i]
        for k in range(c):
            out[o + k] = slots[i * cap + k]


@wp.kernel(module=_M_HOST)
def _k_count_bad(status: wp.array(dtype=wp.int32), counts: wp.array(dtype=wp.int32), cap: int,
                 nbad: wp.array(dtype=wp.int32)):
    i = wp.tid()
    if status[i] != 0:
        wp.atomic_add(nbad, 0, 1)
    if counts[i] > cap:
        wp.atomic_add(nbad, 1, 1)


@wp.kernel(module=_M_HOST)
def _k_set_prod(targets: wp.array(dtype=wp.int32), counts: wp.array(dtype=wp.int32), offs: wp.array(dtype=wp.int32),
                prod: wp.array(dtype=wp.int32)):
    i = wp.tid()
    o = offs[i]
    p = targets[i]
    for k in range(counts[i]):
        prod[o + k] = p
