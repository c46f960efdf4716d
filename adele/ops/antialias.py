"""Warp analytic edge antialiasing with silhouette gradients (nvdiffrast.torch.antialias-compatible).

Conventions: docs/conventions.md (clip space, pixel centres at NDC ((2j+1)/W - 1, (2i+1)/H - 1), row 0 at
y_ndc = -1). The method is nvdiffrast's (Laine et al. 2020, "Modular Primitives for High-Performance
Differentiable Rendering", Sec. 3.4):

For every horizontally / vertically adjacent pixel pair whose triangle ids differ, the triangle in front (the one
of the two pixels with the smaller z/w, or the only one if the other pixel is background) is examined at the
pixel centre where it is visible. Walking from that centre towards the other pixel centre, the segment leaves
the triangle through one of its edges; if that edge is a *silhouette* edge (the triangle across it, found through
the topology, lies on the same side of the edge in screen space, i.e. the surface folds away there; or the edge
has no unique neighbour) and the edge is more vertical than horizontal for a horizontal pair (more horizontal for
a vertical pair), the crossing point at distance ``dc`` in [0, 1] (pixels, from the covered centre) determines a
blend: with ``alpha = ds (0.5 - dc)`` (ds = +1 if the front triangle is in the first pixel of the pair, -1 if in the
second), ``out[r] += alpha (color[p1] - color[p0])`` for the receiving pixel r = p0 if alpha > 0 else p1. Each
pixel starts from its own colour and gathers the contributions of its four pairs (deterministic, no atomics).

Gradients: to ``color`` (exact, gathered per pixel) and, through the crossing point, to the clip-space x, y, w
of the two vertices of each contributing edge (not when ``dc`` was clamped), multiplied by
``pos_gradient_boost``. Position gradients are accumulated with float ``atomic_add`` (serial and deterministic
on CPU, summation order may vary on CUDA). Triangles with any vertex at w <= 0 produce no antialiasing.

Topology (``TopologyHash``): ``opp`` int32 ``[T, 3]``, where ``opp[t, k]`` is the vertex opposite edge k of triangle
t — edge k joins ``tri[t, (k+1) % 3]`` and ``tri[t, (k+2) % 3]`` — in the unique other triangle sharing that edge, or
-1 when the edge has no neighbour, more than one, or the triangle is degenerate (such edges always count as
silhouettes). Build it with :func:`antialias_construct_topology_hash` (once per mesh), or from a mesh generator's
own adjacency with :meth:`TopologyHash.from_opposite` / :meth:`TopologyHash.from_edges`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ._launch import Kernel, workspace
from ._wp import check, wp

wp.set_module_options({"enable_backward": False, "default_grid_stride": False})  # lean launches: fewer registers

__all__ = ["antialias", "antialias_construct_topology_hash", "TopologyHash"]

EDGE_EPS = 1.0 / 16.0  # tolerated crossing overshoot (pixels), as nvdiffrast


# --------------------------------------------------------------------------------------------------------------
# Topology kernels: vertex -> incident triangles (CSR), then a scan of the first edge vertex's triangles.


@wp.func
def _tri_ok(t: wp.vec3i, V: int) -> bool:
    return (
        t[0] >= 0
        and t[0] < V
        and t[1] >= 0
        and t[1] < V
        and t[2] >= 0
        and t[2] < V
        and t[0] != t[1]
        and t[1] != t[2]
        and t[2] != t[0]
    )


@wp.kernel
def _topo_count(tri: wp.array(dtype=wp.vec3i), V: int, count: wp.array(dtype=wp.int32)):
    t = wp.tid()
    v = tri[t]
    if _tri_ok(v, V):
        wp.atomic_add(count, v[0], 1)
        wp.atomic_add(count, v[1], 1)
        wp.atomic_add(count, v[2], 1)


@wp.kernel
def _topo_fill(
    tri: wp.array(dtype=wp.vec3i),
    V: int,
    offsets: wp.array(dtype=wp.int32),
    cursor: wp.array(dtype=wp.int32),
    inc: wp.array(dtype=wp.vec4i),
):
    # incidence entry of corner j of triangle t: (t, j, next vertex, previous vertex)
    t = wp.tid()
    v = tri[t]
    if _tri_ok(v, V):
        s0 = wp.atomic_add(cursor, v[0], 1)
        inc[offsets[v[0]] + s0] = wp.vec4i(t, 0, v[1], v[2])
        s1 = wp.atomic_add(cursor, v[1], 1)
        inc[offsets[v[1]] + s1] = wp.vec4i(t, 1, v[2], v[0])
        s2 = wp.atomic_add(cursor, v[2], 1)
        inc[offsets[v[2]] + s2] = wp.vec4i(t, 2, v[0], v[1])


@wp.func
def _partner(inc: wp.array(dtype=wp.vec4i), start: int, end: int, t: int, x: int) -> int:
    # third vertex of the unique other triangle around this vertex that also contains x, else -1
    n = int(0)
    o = int(-1)
    for i in range(start, end):
        e = inc[i]
        if e[0] != t:
            if e[2] == x:
                n += 1
                o = e[3]
            elif e[3] == x:
                n += 1
                o = e[2]
    if n != 1:
        o = -1
    return o


@wp.kernel
def _topo_lookup(
    offsets: wp.array(dtype=wp.int32),
    count: wp.array(dtype=wp.int32),
    inc: wp.array(dtype=wp.vec4i),
    opp: wp.array2d(dtype=wp.int32),
):
    # one thread per vertex a: every triangle edge (a, x) with a < x is resolved here, scanning only a's own
    # (contiguous) incidence list; each (triangle, edge) slot is written exactly once
    a = wp.tid()
    start = offsets[a]
    end = start + count[a]
    for i in range(start, end):
        e = inc[i]
        t = e[0]
        j = e[1]
        if a < e[2]:
            # edge a -> next is opposite corner j + 2
            opp[t, (j + 2) % 3] = _partner(inc, start, end, t, e[2])
        if a < e[3]:
            # edge prev -> a is opposite corner j + 1
            opp[t, (j + 1) % 3] = _partner(inc, start, end, t, e[3])


@wp.kernel
def _edge_count(edges: wp.array(dtype=wp.vec2i), V: int, count: wp.array(dtype=wp.int32)):
    e = wp.tid()
    v = edges[e]
    a = wp.min(v[0], v[1])
    if a >= 0 and wp.max(v[0], v[1]) < V and v[0] != v[1]:
        wp.atomic_add(count, a, 1)


@wp.kernel
def _edge_fill(
    edges: wp.array(dtype=wp.vec2i),
    V: int,
    offsets: wp.array(dtype=wp.int32),
    cursor: wp.array(dtype=wp.int32),
    inc: wp.array(dtype=wp.int32),
):
    e = wp.tid()
    v = edges[e]
    a = wp.min(v[0], v[1])
    if a >= 0 and wp.max(v[0], v[1]) < V and v[0] != v[1]:
        s = wp.atomic_add(cursor, a, 1)
        inc[offsets[a] + s] = e


@wp.func
def _edge_opp(
    edges: wp.array(dtype=wp.vec2i),
    edge_opp: wp.array(dtype=wp.vec2i),
    offsets: wp.array(dtype=wp.int32),
    count: wp.array(dtype=wp.int32),
    inc: wp.array(dtype=wp.int32),
    a: int,
    b: int,
    own: int,
) -> int:
    lo = wp.min(a, b)
    hi = wp.max(a, b)
    n = int(0)
    o = int(-1)
    start = offsets[lo]
    for i in range(start, start + count[lo]):
        e = inc[i]
        if wp.max(edges[e][0], edges[e][1]) == hi:
            q = edge_opp[e]
            if q[0] == own and q[1] != own:
                n += 1
                o = q[1]
            elif q[1] == own and q[0] != own:
                n += 1
                o = q[0]
            else:
                n += 2
    if n != 1:
        o = -1
    return o


@wp.kernel
def _edge_lookup(
    tri: wp.array(dtype=wp.vec3i),
    V: int,
    edges: wp.array(dtype=wp.vec2i),
    edge_opp: wp.array(dtype=wp.vec2i),
    offsets: wp.array(dtype=wp.int32),
    count: wp.array(dtype=wp.int32),
    inc: wp.array(dtype=wp.int32),
    opp: wp.array(dtype=wp.vec3i),
):
    t = wp.tid()
    v = tri[t]
    r = wp.vec3i(-1, -1, -1)
    if _tri_ok(v, V):
        r = wp.vec3i(
            _edge_opp(edges, edge_opp, offsets, count, inc, v[1], v[2], v[0]),
            _edge_opp(edges, edge_opp, offsets, count, inc, v[2], v[0], v[1]),
            _edge_opp(edges, edge_opp, offsets, count, inc, v[0], v[1], v[2]),
        )
    opp[t] = r


# --------------------------------------------------------------------------------------------------------------
# Antialiasing kernels


@wp.func
def _det3(a: wp.vec4, b: wp.vec4, c: wp.vec4) -> float:
    # det of the 3x3 matrix with columns (x, y, w) of a, b, c (homogeneous 2D orientation)
    return a[0] * (b[1] * c[3] - b[3] * c[1]) - a[1] * (b[0] * c[3] - b[3] * c[0]) + a[3] * (b[0] * c[1] - b[1] * c[0])


@wp.func
def _sil(
    pos: wp.array(dtype=wp.vec4), vb: int, V: int, o: int, a: wp.vec4, b: wp.vec4, own_det: float
) -> bool:
    r = True
    if o >= 0 and o < V:
        d = _det3(a, b, pos[vb + o])
        r = (d >= 0.0) == (own_det >= 0.0)
    return r


@wp.func
def _crossing(xi: float, yi: float, xj: float, yj: float, ds: float):
    # signed distance (towards the other pixel) where edge i-j crosses the pair's axis; valid flag
    ok = (yi < 0.0) != (yj < 0.0)
    t = float(0.0)
    if ok:
        t = ds * (xi * yj - xj * yi) / (yj - yi)
    return ok, t


@wp.func
def _pair(
    rast: wp.array(dtype=wp.vec4),
    pos: wp.array(dtype=wp.vec4),
    tri: wp.array(dtype=wp.vec3i),
    opp: wp.array(dtype=wp.vec3i),
    vstride: int,
    V: int,
    T: int,
    H: int,
    W: int,
    b: int,
    x: int,
    y: int,
    d: int,
):
    # returns (alpha, info); info = edge index | (front triangle in second pixel) << 2, or -1 when no AA
    alpha = float(0.0)
    info = int(-1)
    pix0 = (b * H + y) * W + x
    pix1 = pix0 + 1
    if d == 1:
        pix1 = pix0 + W
    if (d == 0 and x >= W - 1) or (d == 1 and y >= H - 1):
        return alpha, info
    r0 = rast[pix0]
    r1 = rast[pix1]
    t0 = int(r0[3]) - 1
    t1 = int(r1[3]) - 1
    if t0 == t1:
        return alpha, info
    use1 = t0 < 0 or (t1 >= 0 and not (r0[2] < r1[2]))
    ti = t0
    ds = float(1.0)
    cx = x
    cy = y
    if use1:
        ti = t1
        ds = -1.0
        if d == 0:
            cx = x + 1
        else:
            cy = y + 1
    if ti < 0 or ti >= T:
        return alpha, info
    tv = tri[ti]
    if not _tri_ok(tv, V):
        return alpha, info
    vb = b * vstride
    p0 = pos[vb + tv[0]]
    p1 = pos[vb + tv[1]]
    p2 = pos[vb + tv[2]]
    if not (p0[3] > 0.0 and p1[3] > 0.0 and p2[3] > 0.0):
        return alpha, info
    hw = float(W) * 0.5
    hh = float(H) * 0.5
    fx = float(cx) + 0.5 - hw
    fy = float(cy) + 0.5 - hh
    x0 = p0[0] / p0[3] * hw - fx
    y0 = p0[1] / p0[3] * hh - fy
    x1 = p1[0] / p1[3] * hw - fx
    y1 = p1[1] / p1[3] * hh - fy
    x2 = p2[0] / p2[3] * hw - fx
    y2 = p2[1] / p2[3] * hh - fy
    if d == 1:
        tmp = x0
        x0 = y0
        y0 = tmp
        tmp = x1
        x1 = y1
        y1 = tmp
        tmp = x2
        x2 = y2
        y2 = tmp
    ok0, c0 = _crossing(x1, y1, x2, y2, ds)
    ok1, c1 = _crossing(x2, y2, x0, y0, ds)
    ok2, c2 = _crossing(x0, y0, x1, y1, ds)
    k = int(-1)
    best = float(0.0)
    if ok0:
        k = 0
        best = c0
    if ok1 and (k < 0 or c1 > best):
        k = 1
        best = c1
    if ok2 and (k < 0 or c2 > best):
        k = 2
        best = c2
    if k < 0:
        return alpha, info
    if best <= -0.0625 or best >= 1.0625:  # EDGE_EPS
        return alpha, info
    # edge orientation: more vertical than horizontal in the (possibly swapped) pair frame
    ex = float(0.0)
    ey = float(0.0)
    if k == 0:
        ex = x2 - x1
        ey = y2 - y1
    elif k == 1:
        ex = x0 - x2
        ey = y0 - y2
    else:
        ex = x1 - x0
        ey = y1 - y0
    if wp.abs(ey) < wp.abs(ex):
        return alpha, info
    ov = opp[ti]
    own = _det3(p0, p1, p2)
    sil = True
    if k == 0:
        sil = _sil(pos, vb, V, ov[0], p1, p2, own)
    elif k == 1:
        sil = _sil(pos, vb, V, ov[1], p2, p0, own)
    else:
        sil = _sil(pos, vb, V, ov[2], p0, p1, own)
    if not sil:
        return alpha, info
    dc = wp.clamp(best, 0.0, 1.0)
    alpha = ds * (0.5 - dc)
    info = k
    if use1:
        info = k + 4
    return alpha, info


@wp.kernel
def _aa_analyze(
    rast: wp.array(dtype=wp.vec4),
    pos: wp.array(dtype=wp.vec4),
    tri: wp.array(dtype=wp.vec3i),
    opp: wp.array(dtype=wp.vec3i),
    vstride: int,
    V: int,
    T: int,
    H: int,
    W: int,
    alpha: wp.array(dtype=wp.float32),
    info: wp.array(dtype=wp.int32),
):
    b, y, x = wp.tid()
    pix = (b * H + y) * W + x
    a0, i0 = _pair(rast, pos, tri, opp, vstride, V, T, H, W, b, x, y, 0)
    a1, i1 = _pair(rast, pos, tri, opp, vstride, V, T, H, W, b, x, y, 1)
    alpha[2 * pix] = a0
    alpha[2 * pix + 1] = a1
    info[2 * pix] = i0
    info[2 * pix + 1] = i1


@wp.kernel
def _aa_fwd(
    color: wp.array2d(dtype=wp.float32),
    alpha: wp.array(dtype=wp.float32),
    H: int,
    W: int,
    out: wp.array2d(dtype=wp.float32),
):
    b, y, x = wp.tid()
    pix = (b * H + y) * W + x
    C = color.shape[1]
    aR = alpha[2 * pix]
    aD = alpha[2 * pix + 1]
    aL = float(0.0)
    aU = float(0.0)
    if x > 0:
        aL = alpha[2 * (pix - 1)]
    if y > 0:
        aU = alpha[2 * (pix - W) + 1]
    if aR <= 0.0 and aD <= 0.0 and aL >= 0.0 and aU >= 0.0:
        for c in range(C):
            out[pix, c] = color[pix, c]
        return
    for c in range(C):
        v = color[pix, c]
        acc = v
        if aR > 0.0:
            acc += aR * (color[pix + 1, c] - v)
        if aD > 0.0:
            acc += aD * (color[pix + W, c] - v)
        if aL < 0.0:
            acc += aL * (v - color[pix - 1, c])
        if aU < 0.0:
            acc += aU * (v - color[pix - W, c])
        out[pix, c] = acc


@wp.func
def _edge_grad(
    pos: wp.array(dtype=wp.vec4),
    grad_pos: wp.array(dtype=wp.vec4),
    ia: int,
    ib: int,
    cx: int,
    cy: int,
    d: int,
    H: int,
    W: int,
    coef: float,
):
    # accumulate coef * d(crossing coordinate)/d(clip x, y, w) of the edge's two vertices
    pa = pos[ia]
    pb = pos[ib]
    hw = float(W) * 0.5
    hh = float(H) * 0.5
    fx = float(cx) + 0.5 - hw
    fy = float(cy) + 0.5 - hh
    # pair frame: "u" along the pair axis, "v" across it
    ua = pa[0]
    va = pa[1]
    ub = pb[0]
    vb = pb[1]
    su = hw
    sv = hh
    fu = fx
    fv = fy
    if d == 1:
        ua = pa[1]
        va = pa[0]
        ub = pb[1]
        vb = pb[0]
        su = hh
        sv = hw
        fu = fy
        fv = fx
    xa = ua / pa[3] * su - fu
    ya = va / pa[3] * sv - fv
    xb = ub / pb[3] * su - fu
    yb = vb / pb[3] * sv - fv
    D = yb - ya
    if D == 0.0:
        return
    xc = (xa * yb - xb * ya) / D
    gxa = coef * yb / D
    gxb = -coef * ya / D
    gya = coef * (xc - xb) / D
    gyb = coef * (xa - xc) / D
    # frame coordinate x = u / w * su - fu  ->  d/du = su / w, d/dw = -(x + fu) / w
    gua = gxa * su / pa[3]
    gva = gya * sv / pa[3]
    gwa = -(gxa * (xa + fu) + gya * (ya + fv)) / pa[3]
    gub = gxb * su / pb[3]
    gvb = gyb * sv / pb[3]
    gwb = -(gxb * (xb + fu) + gyb * (yb + fv)) / pb[3]
    if d == 0:
        wp.atomic_add(grad_pos, ia, wp.vec4(gua, gva, 0.0, gwa))
        wp.atomic_add(grad_pos, ib, wp.vec4(gub, gvb, 0.0, gwb))
    else:
        wp.atomic_add(grad_pos, ia, wp.vec4(gva, gua, 0.0, gwa))
        wp.atomic_add(grad_pos, ib, wp.vec4(gvb, gub, 0.0, gwb))


@wp.kernel
def _aa_bwd(
    color: wp.array2d(dtype=wp.float32),
    grad_out: wp.array2d(dtype=wp.float32),
    alpha: wp.array(dtype=wp.float32),
    info: wp.array(dtype=wp.int32),
    rast: wp.array(dtype=wp.vec4),
    pos: wp.array(dtype=wp.vec4),
    tri: wp.array(dtype=wp.vec3i),
    vstride: int,
    H: int,
    W: int,
    boost: float,
    need_color: int,
    need_pos: int,
    grad_color: wp.array2d(dtype=wp.float32),
    grad_pos: wp.array(dtype=wp.vec4),
):
    b, y, x = wp.tid()
    pix = (b * H + y) * W + x
    C = color.shape[1]
    aR = alpha[2 * pix]
    aD = alpha[2 * pix + 1]
    aL = float(0.0)
    aU = float(0.0)
    if x > 0:
        aL = alpha[2 * (pix - 1)]
    if y > 0:
        aU = alpha[2 * (pix - W) + 1]
    if need_color != 0:
        rR = pix + 1
        if aR > 0.0:
            rR = pix
        rD = pix + W
        if aD > 0.0:
            rD = pix
        rL = pix
        if aL > 0.0:
            rL = pix - 1
        rU = pix
        if aU > 0.0:
            rU = pix - W
        for c in range(C):
            g = grad_out[pix, c]
            if aR != 0.0:
                g -= aR * grad_out[rR, c]
            if aD != 0.0:
                g -= aD * grad_out[rD, c]
            if aL != 0.0:
                g += aL * grad_out[rL, c]
            if aU != 0.0:
                g += aU * grad_out[rU, c]
            grad_color[pix, c] = g
    if need_pos != 0:
        for d in range(2):
            inf = info[2 * pix + d]
            a = alpha[2 * pix + d]
            if inf >= 0 and wp.abs(a) < 0.5:
                pix1 = pix + 1
                if d == 1:
                    pix1 = pix + W
                recv = pix1
                if a > 0.0:
                    recv = pix
                dd = float(0.0)
                for c in range(C):
                    dd += grad_out[recv, c] * (color[pix1, c] - color[pix, c])
                if dd != 0.0:
                    k = inf & 3
                    use1 = inf >= 4
                    cpix = pix
                    cx = x
                    cy = y
                    if use1:
                        cpix = pix1
                        if d == 0:
                            cx = x + 1
                        else:
                            cy = y + 1
                    ti = int(rast[cpix][3]) - 1
                    tv = tri[ti]
                    vb = b * vstride
                    ia = vb + tv[1]
                    ib = vb + tv[2]
                    if k == 1:
                        ia = vb + tv[2]
                        ib = vb + tv[0]
                    elif k == 2:
                        ia = vb + tv[0]
                        ib = vb + tv[1]
                    # alpha = ds / 2 - crossing  ->  dL/dcrossing = -dL/dalpha
                    _edge_grad(pos, grad_pos, ia, ib, cx, cy, d, H, W, -dd * boost)


_K_EDGE_COUNT = Kernel(_edge_count)
_K_EDGE_FILL = Kernel(_edge_fill)
_K_EDGE_LOOKUP = Kernel(_edge_lookup)
_K_TOPO_COUNT = Kernel(_topo_count)
_K_TOPO_FILL = Kernel(_topo_fill)
_K_TOPO_LOOKUP = Kernel(_topo_lookup)
_K_ANALYZE = Kernel(_aa_analyze)
_K_FWD = Kernel(_aa_fwd)
_K_BWD = Kernel(_aa_bwd)


# --------------------------------------------------------------------------------------------------------------
# Topology objects


@dataclass
class TopologyHash:
    """Edge adjacency used by :func:`antialias` (see the module docstring for ``opp``'s meaning).

    Attributes:
        opp: int32 ``[T, 3]`` opposite-vertex table on the mesh's device.
    """

    opp: torch.Tensor

    @property
    def num_triangles(self) -> int:
        return int(self.opp.shape[0])

    @classmethod
    def from_opposite(cls, opp: torch.Tensor) -> "TopologyHash":
        """Wrap a precomputed int32 ``[T, 3]`` opposite-vertex table (-1 = no unique neighbour)."""
        check("opp", opp, dtype=torch.int32, shape=(None, 3))
        return cls(opp)

    @classmethod
    def from_edges(
        cls, tri: torch.Tensor, edges: torch.Tensor, edge_opp: torch.Tensor, num_vertices: int | None = None
    ) -> "TopologyHash":
        """Build from an edge list: ``edges`` int32 ``[E, 2]`` (vertex pairs, either order) and ``edge_opp`` int32
        ``[E, 2]``, the vertices opposite edge e in its (up to two) incident triangles, -1 where absent (e.g. what
        a marching-tets extractor knows). An edge listed twice, a triangle edge missing from the list, or an edge
        whose two opposite vertices coincide (a duplicated triangle) counts as a silhouette (-1)."""
        tri = check("tri", tri, dtype=torch.int32, shape=(None, 3))
        edges = check("edges", edges, dtype=torch.int32, shape=(None, 2), device=tri.device)
        edge_opp = check("edge_opp", edge_opp, dtype=torch.int32, shape=(edges.shape[0], 2), device=tri.device)
        T, E = tri.shape[0], edges.shape[0]
        opp = torch.full((T, 3), -1, dtype=torch.int32, device=tri.device)
        if T == 0 or E == 0:
            return cls(opp)
        V = int(max(int(tri.max()), int(edges.max()))) + 1 if num_vertices is None else int(num_vertices)
        dev = tri.device
        count = workspace("edge_count", (V,), torch.int32, dev).zero_()
        _K_EDGE_COUNT(E, [edges, V, count], dev)
        offsets = workspace("edge_offsets", (V,), torch.int32, dev)
        torch.cumsum(count, 0, dtype=torch.int32, out=offsets)
        offsets -= count
        cursor = workspace("edge_cursor", (V,), torch.int32, dev).zero_()
        inc = workspace("edge_inc", (int(E),), torch.int32, dev)
        _K_EDGE_FILL(E, [edges, V, offsets, cursor, inc], dev)
        _K_EDGE_LOOKUP(T, [tri, V, edges, edge_opp, offsets, count, inc, opp], dev)
        return cls(opp)


def antialias_construct_topology_hash(tri: torch.Tensor, num_vertices: int | None = None) -> TopologyHash:
    """Build the edge adjacency of ``tri`` (int32 ``[T, 3]``) for :func:`antialias`; reuse it while the mesh
    connectivity is unchanged. Deterministic: the opposite vertex of an edge shared by exactly two triangles.

    ``num_vertices`` (indices at or above it are ignored) saves a device synchronisation (``tri.max()``) on CUDA.
    Cost: one pass over the triangles plus one over the vertices (vertex -> incident-triangle lists)."""
    tri = check("tri", tri, dtype=torch.int32, shape=(None, 3))
    T = tri.shape[0]
    opp = torch.full((T, 3), -1, dtype=torch.int32, device=tri.device)
    if T == 0:
        return TopologyHash(opp)
    V = int(tri.max()) + 1 if num_vertices is None else int(num_vertices)
    if V <= 0:
        return TopologyHash(opp)
    dev = tri.device
    count = workspace("topo_count", (V,), torch.int32, dev).zero_()
    _K_TOPO_COUNT(T, [tri, V, count], dev)
    offsets = workspace("topo_offsets", (V,), torch.int32, dev)
    torch.cumsum(count, 0, dtype=torch.int32, out=offsets)
    offsets -= count
    cursor = workspace("topo_cursor", (V,), torch.int32, dev).zero_()
    inc = workspace("topo_inc", (3 * T, 4), torch.int32, dev)
    _K_TOPO_FILL(T, [tri, V, offsets, cursor, inc], dev)
    _K_TOPO_LOOKUP(V, [offsets, count, inc, opp], dev)
    return TopologyHash(opp)


# --------------------------------------------------------------------------------------------------------------
# Autograd wrapper


class _AntialiasFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, color, rast, pos, tri, opp, boost, vstride, V):
        B, H, W, C = color.shape
        T = tri.shape[0]
        dev = color.device
        if T == 0 or V == 0 or B * H * W == 0:
            ctx.save_for_backward(pos)
            ctx.empty = True
            return color.clone()
        ctx.empty = False
        alpha = torch.empty(B * H * W * 2, dtype=torch.float32, device=dev)
        info = torch.empty(B * H * W * 2, dtype=torch.int32, device=dev)
        out = torch.empty_like(color)
        _K_ANALYZE((B, H, W), [rast, pos, tri, opp, vstride, V, T, H, W, alpha, info], dev)
        _K_FWD((B, H, W), [color.view(B * H * W, C), alpha, H, W, out.view(B * H * W, C)], dev)
        ctx.save_for_backward(color, rast, pos, tri, alpha, info)
        ctx.meta = (boost, vstride)
        return out

    @staticmethod
    def backward(ctx, grad_out):
        need_color, _, need_pos = ctx.needs_input_grad[:3]
        if ctx.empty:
            (pos,) = ctx.saved_tensors
            return (
                grad_out if need_color else None,
                None,
                torch.zeros_like(pos) if need_pos else None,
            ) + (None,) * 5
        color, rast, pos, tri, alpha, info = ctx.saved_tensors
        boost, vstride = ctx.meta
        B, H, W, C = color.shape
        grad_out = grad_out.contiguous()
        grad_color = torch.empty_like(color) if need_color else None
        grad_pos = torch.zeros_like(pos) if need_pos else None
        if not (need_color or need_pos):
            return (None,) * 8
        gc = grad_color if grad_color is not None else color.new_empty((1, C))
        gp = grad_pos if grad_pos is not None else pos.new_empty((1, 4))
        _K_BWD(
            (B, H, W),
            [color.view(B * H * W, C), grad_out.view(B * H * W, C), alpha, info, rast, pos, tri, vstride, H, W,
             float(boost), int(need_color), int(need_pos), gc.view(-1, C), gp],
            color.device,
        )
        return grad_color, None, grad_pos, None, None, None, None, None


def _as_opposite(topology_hash, tri, V):
    if topology_hash is None:
        return antialias_construct_topology_hash(tri, V).opp
    if isinstance(topology_hash, TopologyHash):
        return topology_hash.opp
    if isinstance(topology_hash, torch.Tensor):
        return topology_hash
    if isinstance(topology_hash, tuple) and len(topology_hash) == 2 and not hasattr(topology_hash, "edges"):
        return TopologyHash.from_edges(tri, *topology_hash, num_vertices=V).opp
    if hasattr(topology_hash, "edges") and hasattr(topology_hash, "opp"):
        return TopologyHash.from_edges(tri, topology_hash.edges, topology_hash.opp, num_vertices=V).opp
    raise TypeError(
        "topology_hash: expected None, a TopologyHash, an int32 [T,3] tensor, or an edge adjacency "
        f"(edges, edge_opp); got {type(topology_hash).__name__}"
    )


def antialias(color, rast, pos, tri, topology_hash=None, pos_gradient_boost=1.0):
    """Analytic antialiasing of ``color`` along silhouette edges (nvdiffrast.torch.antialias-compatible).

    Args:
        color: float32 ``[B, H, W, C]`` image to antialias (e.g. the output of :func:`interpolate`).
        rast: float32 ``[B, H, W, 4]`` rasterizer output for ``pos`` / ``tri`` (docs/conventions.md).
        pos: float32 clip-space positions ``[B, V, 4]`` (instanced) or ``[V, 4]`` (range mode).
        tri: int32 ``[T, 3]``.
        topology_hash: a :class:`TopologyHash`; or an int32 ``[T, 3]`` opposite-vertex tensor; or an edge
            adjacency, i.e. an object with ``edges`` / ``opp`` int32 ``[E, 2]`` attributes (such as marching
            tets' ``EdgeAdjacency``) or a tuple ``(edges, edge_opp)``, converted with
            :meth:`TopologyHash.from_edges`; built from ``tri`` when None. Building or converting costs a pass
            over the mesh: convert once and pass the :class:`TopologyHash` when calling repeatedly.
        pos_gradient_boost: multiplier of the position gradients.

    Returns:
        float32 ``[B, H, W, C]`` antialiased image; differentiable w.r.t. ``color`` and ``pos``.
    """
    color = check("color", color, dtype=torch.float32, ndim=4)
    dev = color.device
    B, H, W, C = color.shape
    rast = check("rast", rast, dtype=torch.float32, shape=(B, H, W, 4), device=dev)
    pos = check("pos", pos, dtype=torch.float32, ndim=(2, 3), device=dev)
    if pos.shape[-1] != 4:
        raise ValueError(f"pos: expected shape [B,V,4] or [V,4], got {list(pos.shape)}")
    if pos.dim() == 3 and pos.shape[0] != B:
        raise ValueError(f"pos: minibatch size {pos.shape[0]} does not match color's {B}")
    tri = check("tri", tri, dtype=torch.int32, shape=(None, 3), device=dev)
    V = pos.shape[-2]
    opp = _as_opposite(topology_hash, tri, V)
    opp = check("topology_hash", opp, dtype=torch.int32, shape=(tri.shape[0], 3), device=dev)
    vstride = V if pos.dim() == 3 else 0
    return _AntialiasFn.apply(color, rast, pos, tri, opp, float(pos_gradient_boost), vstride, V)
