"""Forward kernels of :func:`adele.ops.rasterize.rasterize` (the algorithm and the launches are there):
``_prep``, ``_raster_tris``, ``_raster_queue`` and ``_resolve``, steps 0-3 of that module's docstring."""

from __future__ import annotations

from ._wp import wp

wp.set_module_options({"enable_backward": False, "default_grid_stride": False})  # lean launches: fewer registers


@wp.struct
class _Setup:
    kind: wp.int32  # 0 = nothing to draw, 1 = fixed-point path, 2 = homogeneous path
    bx0: wp.int32  # inclusive pixel bounding box, clamped to the viewport
    bx1: wp.int32
    by0: wp.int32
    by1: wp.int32
    # fixed point: oriented, tie-biased edge functions e_k(X, Y) = ea_k X + eb_k Y + ec_k (X, Y in 1/256 px);
    # covered iff all e_k >= 0 (the -1 tie bias is folded into ec)
    ea: wp.vec3l
    eb: wp.vec3l
    ec: wp.vec3l
    # fixed point: depth plane z/w = zpl[0] x + zpl[1] y + zpl[2] over pixel indices (x, y), from the unsnapped
    # float64 vertices
    zpl: wp.vec3d
    # homogeneous: oriented edge functions h_k . (x_ndc, y_ndc, 1), covered iff all > 0 or == 0 with tie_k
    h0: wp.vec3d
    h1: wp.vec3d
    h2: wp.vec3d
    tie: wp.vec3i
    inv_det: wp.float64
    # homogeneous: vertex clip z; depth = sum_k e_k zv_k * inv_det
    zv: wp.vec3d


@wp.func
def _snap(x: float) -> int:
    # pixel coordinate -> 1/256 pixel fixed point (the only place snapping happens: every path agrees)
    return int(wp.floor(x * 256.0 + 0.5))


@wp.func
def _tri_range(ranges: wp.array(dtype=wp.vec2i), inst_T: int, b: int) -> wp.vec2i:
    # (first triangle, count) of image b: all inst_T triangles in instanced mode (inst_T >= 0), else ranges[b]
    r = wp.vec2i(0, inst_T)
    if inst_T < 0:
        r = ranges[b]
    return r


@wp.kernel
def _prep(
    pos: wp.array(dtype=wp.vec4),
    nv: int,
    H: int,
    W: int,
    force_h: int,
    vproj: wp.array(dtype=wp.vec4),
    zbuf: wp.array(dtype=wp.uint64),
    qcount: wp.array(dtype=wp.int32),
):
    # threads [0, nv): per vertex (and image) projection, clip outcodes and fixed-point eligibility, shared by the
    # ~6 triangles around each vertex: vproj = (x_pix, y_pix, z/w, code) with pixel coordinate (x/w + 1) W / 2,
    # code bits 0-5 = outside clip plane x<=w, -x<=w, y.., z.. and bit 6 = not fixed-point eligible (w <= 0, not
    # finite, or outside the +-2**21 pixel guard band). Threads [nv, nv + len(zbuf)): clear the z-buffer.
    i = wp.tid()
    if i == 0:
        qcount[0] = 0
    if i >= nv:
        zbuf[i - nv] = wp.uint64(0xFFFFFFFFFFFFFFFF)
        return
    p = pos[i]
    c = int(0)
    if p[0] > p[3]:
        c = c | 1
    if -p[0] > p[3]:
        c = c | 2
    if p[1] > p[3]:
        c = c | 4
    if -p[1] > p[3]:
        c = c | 8
    if p[2] > p[3]:
        c = c | 16
    if -p[2] > p[3]:
        c = c | 32
    hw = float(W) * 0.5
    hh = float(H) * 0.5
    x = float(0.0)
    y = float(0.0)
    z = float(0.0)
    ok = p[3] > 0.0 and force_h == 0
    if ok:
        iw = 1.0 / p[3]
        x = p[0] * iw * hw + hw
        y = p[1] * iw * hh + hh
        z = p[2] * iw
        ok = wp.isfinite(x) and wp.isfinite(y) and wp.isfinite(z) and wp.abs(x) < 2097152.0 and wp.abs(y) < 2097152.0
    if not ok:
        c = c | 64
        x = 0.0
        y = 0.0
        z = 0.0
    vproj[i] = wp.vec4(x, y, z, float(c))


@wp.func
def _bbox_add(bb: wp.vec4d, q: wp.vec3d) -> wp.vec4d:
    # bb = (xmin, xmax, ymin, ymax) in NDC; q = (x, y, w) with w >= 0; tiny w -> unbounded
    r = bb
    if q[2] <= wp.float64(1e-30):
        r = wp.vec4d(wp.float64(-1e30), wp.float64(1e30), wp.float64(-1e30), wp.float64(1e30))
    else:
        x = q[0] / q[2]
        y = q[1] / q[2]
        r = wp.vec4d(wp.min(bb[0], x), wp.max(bb[1], x), wp.min(bb[2], y), wp.max(bb[3], y))
    return r


@wp.func
def _clip_edge(bb: wp.vec4d, a: wp.vec4d, b: wp.vec4d) -> wp.vec4d:
    # add the points where edge a-b crosses the near (z + w = 0) / far (w - z = 0) plane inside the other one
    r = bb
    na = a[2] + a[3]
    nb = b[2] + b[3]
    fa = a[3] - a[2]
    fb = b[3] - b[2]
    zero = wp.float64(0.0)
    if (na < zero) != (nb < zero):
        t = na / (na - nb)
        q = a + t * (b - a)
        if q[3] - q[2] >= wp.float64(-1e-12) * wp.abs(q[3]):
            r = _bbox_add(r, wp.vec3d(q[0], q[1], q[3]))
    if (fa < zero) != (fb < zero):
        t = fa / (fa - fb)
        q = a + t * (b - a)
        if q[2] + q[3] >= wp.float64(-1e-12) * wp.abs(q[3]):
            r = _bbox_add(r, wp.vec3d(q[0], q[1], q[3]))
    return r


@wp.func
def _clip_vert(bb: wp.vec4d, a: wp.vec4d) -> wp.vec4d:
    r = bb
    if a[2] + a[3] >= wp.float64(0.0) and a[3] - a[2] >= wp.float64(0.0):
        r = _bbox_add(r, wp.vec3d(a[0], a[1], a[3]))
    return r


@wp.func
def _canon_cross(va: wp.vec3d, vb: wp.vec3d, ia: int, ib: int) -> wp.vec3d:
    # va x vb, computed in canonical (lower vertex index first) order so that the triangle on the other side of
    # the edge obtains the exact negation
    r = wp.vec3d()
    if ia < ib:
        r = wp.cross(va, vb)
    else:
        r = -wp.cross(vb, va)
    return r


@wp.func
def _tie(h: wp.vec3d) -> int:
    r = 0
    if h[0] > wp.float64(0.0) or (h[0] == wp.float64(0.0) and h[1] > wp.float64(0.0)):
        r = 1
    return r


@wp.func
def _depth_plane(v0: wp.vec4, v1: wp.vec4, v2: wp.vec4) -> wp.vec3d:
    # plane z/w = a x + b y + c over pixel indices (x, y) (pixel j's centre is at coordinate j + 0.5) through
    # the unsnapped projected vertices (x_pix, y_pix, z/w, .); float32 inputs, float64 solve (one division)
    h = wp.float64(0.5)
    X0 = wp.float64(v0[0]) - h
    Y0 = wp.float64(v0[1]) - h
    Z0 = wp.float64(v0[2])
    dX1 = wp.float64(v1[0]) - h - X0
    dY1 = wp.float64(v1[1]) - h - Y0
    dZ1 = wp.float64(v1[2]) - Z0
    dX2 = wp.float64(v2[0]) - h - X0
    dY2 = wp.float64(v2[1]) - h - Y0
    dZ2 = wp.float64(v2[2]) - Z0
    den = dX1 * dY2 - dX2 * dY1
    a = wp.float64(0.0)
    b = wp.float64(0.0)
    c = (Z0 + (Z0 + dZ1) + (Z0 + dZ2)) / wp.float64(3.0)
    if den != wp.float64(0.0):
        iden = wp.float64(1.0) / den
        a = (dZ1 * dY2 - dZ2 * dY1) * iden
        b = (dX1 * dZ2 - dX2 * dZ1) * iden
        c = Z0 - a * X0 - b * Y0
    return wp.vec3d(a, b, c)


@wp.func
def _setup(
    v0: wp.vec4,
    v1: wp.vec4,
    v2: wp.vec4,
    pos: wp.array(dtype=wp.vec4),
    vb: int,
    i0: int,
    i1: int,
    i2: int,
    W: int,
    H: int,
) -> _Setup:
    # full setup of one triangle for the queue kernel (any size, either path)
    s = _Setup()
    s.kind = 0
    o0 = int(v0[3])
    o1 = int(v1[3])
    o2 = int(v2[3])
    if (o0 & o1 & o2 & 63) != 0:
        return s  # whole triangle outside one clip plane (valid for any sign of w)
    fixed = ((o0 | o1 | o2) & 64) == 0
    if fixed:
        X0 = wp.int64(_snap(v0[0]))
        X1 = wp.int64(_snap(v1[0]))
        X2 = wp.int64(_snap(v2[0]))
        Y0 = wp.int64(_snap(v0[1]))
        Y1 = wp.int64(_snap(v1[1]))
        Y2 = wp.int64(_snap(v2[1]))
        zero = wp.int64(0)
        # pixel bounding box first (most small triangles contain no pixel centre): centre j is at 256 j + 128
        sub = wp.int64(256)
        half = wp.int64(128)
        bx0 = (wp.min(X0, wp.min(X1, X2)) - half + wp.int64(255)) // sub
        bx1 = (wp.max(X0, wp.max(X1, X2)) - half) // sub
        by0 = (wp.min(Y0, wp.min(Y1, Y2)) - half + wp.int64(255)) // sub
        by1 = (wp.max(Y0, wp.max(Y1, Y2)) - half) // sub
        s.bx0 = wp.int32(wp.max(bx0, zero))
        s.bx1 = wp.int32(wp.min(bx1, wp.int64(W - 1)))
        s.by0 = wp.int32(wp.max(by0, zero))
        s.by1 = wp.int32(wp.min(by1, wp.int64(H - 1)))
        if s.bx0 > s.bx1 or s.by0 > s.by1:
            return s
        # edge k joins vertices k+1 -> k+2; E_k(P) = A_k X + B_k Y + C_k, E_k(V_k) = 2 * signed area
        A0 = Y1 - Y2
        B0 = X2 - X1
        C0 = -(A0 * X1 + B0 * Y1)
        A1 = Y2 - Y0
        B1 = X0 - X2
        C1 = -(A1 * X2 + B1 * Y2)
        A2 = Y0 - Y1
        B2 = X1 - X0
        C2 = -(A2 * X0 + B2 * Y0)
        area = A0 * X0 + B0 * Y0 + C0
        if area == zero:
            return s
        if area < zero:
            A0 = -A0
            B0 = -B0
            C0 = -C0
            A1 = -A1
            B1 = -B1
            C1 = -C1
            A2 = -A2
            B2 = -B2
            C2 = -C2
        one = wp.int64(1)
        k0 = one
        k1 = one
        k2 = one
        if A0 > zero or (A0 == zero and B0 > zero):
            k0 = zero
        if A1 > zero or (A1 == zero and B1 > zero):
            k1 = zero
        if A2 > zero or (A2 == zero and B2 > zero):
            k2 = zero
        s.ea = wp.vec3l(A0, A1, A2)
        s.eb = wp.vec3l(B0, B1, B2)
        s.ec = wp.vec3l(C0 - k0, C1 - k1, C2 - k2)
        s.zpl = _depth_plane(v0, v1, v2)
        s.kind = 1
        return s


    # homogeneous path (needs the clip coordinates)
    p0 = pos[vb + i0]
    p1 = pos[vb + i1]
    p2 = pos[vb + i2]
    h0 = wp.vec3d(wp.float64(p0[0]), wp.float64(p0[1]), wp.float64(p0[3]))
    h1 = wp.vec3d(wp.float64(p1[0]), wp.float64(p1[1]), wp.float64(p1[3]))
    h2 = wp.vec3d(wp.float64(p2[0]), wp.float64(p2[1]), wp.float64(p2[3]))
    c0 = _canon_cross(h1, h2, i1, i2)
    c1 = _canon_cross(h2, h0, i2, i0)
    c2 = _canon_cross(h0, h1, i0, i1)
    det = wp.dot(h0, c0)
    if det == wp.float64(0.0) or not wp.isfinite(det):
        return s
    if det < wp.float64(0.0):
        c0 = -c0
        c1 = -c1
        c2 = -c2
    s.h0 = c0
    s.h1 = c1
    s.h2 = c2
    s.tie = wp.vec3i(_tie(c0), _tie(c1), _tie(c2))
    s.inv_det = wp.float64(1.0) / wp.abs(det)
    s.zv = wp.vec3d(wp.float64(p0[2]), wp.float64(p1[2]), wp.float64(p2[2]))
    # bounding box of the part between the near and far planes
    big = wp.float64(1e30)
    bb = wp.vec4d(big, -big, big, -big)
    d0 = wp.vec4d(wp.float64(p0[0]), wp.float64(p0[1]), wp.float64(p0[2]), wp.float64(p0[3]))
    d1 = wp.vec4d(wp.float64(p1[0]), wp.float64(p1[1]), wp.float64(p1[2]), wp.float64(p1[3]))
    d2 = wp.vec4d(wp.float64(p2[0]), wp.float64(p2[1]), wp.float64(p2[2]), wp.float64(p2[3]))
    bb = _clip_vert(bb, d0)
    bb = _clip_vert(bb, d1)
    bb = _clip_vert(bb, d2)
    bb = _clip_edge(bb, d0, d1)
    bb = _clip_edge(bb, d1, d2)
    bb = _clip_edge(bb, d2, d0)
    if bb[0] > bb[1] or bb[2] > bb[3]:
        return s
    # NDC -> pixel index range, one pixel of margin (the per-pixel test is exact)
    fw = wp.float64(W)
    fh = wp.float64(H)
    lo = wp.float64(-4.0)
    hi = wp.float64(4.0) + wp.max(fw, fh)
    hx = wp.float64(0.5)
    xa = wp.clamp((bb[0] + wp.float64(1.0)) * hx * fw - hx, lo, hi)
    xb = wp.clamp((bb[1] + wp.float64(1.0)) * hx * fw - hx, lo, hi)
    ya = wp.clamp((bb[2] + wp.float64(1.0)) * hx * fh - hx, lo, hi)
    yb = wp.clamp((bb[3] + wp.float64(1.0)) * hx * fh - hx, lo, hi)
    s.bx0 = wp.max(int(wp.floor(xa)) - 1, 0)
    s.bx1 = wp.min(int(wp.floor(xb)) + 1, W - 1)
    s.by0 = wp.max(int(wp.floor(ya)) - 1, 0)
    s.by1 = wp.min(int(wp.floor(yb)) + 1, H - 1)
    if s.bx0 > s.bx1 or s.by0 > s.by1:
        return s
    s.kind = 2
    return s


@wp.func
def _key(z: wp.float64, ti: int) -> wp.uint64:
    # monotone map of z/w in [-1, 1] onto [0, 2**32), packed above the triangle id
    q = wp.uint64(wp.int64((z + wp.float64(1.0)) * wp.float64(2147483647.5)))
    return (q << wp.uint64(32)) | wp.uint64(ti)


@wp.func
def _depth_ok(z: wp.float64) -> bool:
    return z >= wp.float64(-1.0) and z <= wp.float64(1.0)


@wp.func
def _zkey(zpl: wp.vec3d, x: int, y: int, ti: int) -> wp.uint64:
    # packed depth key of the depth plane at pixel (x, y); EMPTY_KEY when z/w is outside [-1, 1]. Every path
    # evaluates the plane with this one expression, so a triangle's keys do not depend on the path.
    z = (zpl[1] * wp.float64(y) + zpl[2]) + zpl[0] * wp.float64(x)
    k = wp.uint64(0xFFFFFFFFFFFFFFFF)
    if _depth_ok(z):
        k = _key(z, ti)
    return k


@wp.func
def _zwrite(zbuf: wp.array(dtype=wp.uint64), pix: int, key: wp.uint64):
    # early depth test: the z-buffer only decreases, so any value read (even a stale one) bounds the current one
    # from above and skipping the atomic when key >= it is exact
    if key < zbuf[pix]:
        wp.atomic_min(zbuf, pix, key)


@wp.func
def _span(e: int, s: int, f: float, lo: int, hi: int):
    # restrict the pixel offsets [lo, hi] of a line to those that can satisfy e + s d >= 0 (s = 256 * the edge's
    # coefficient along the line, f = -1 / s, or 0 when s == 0). Branch-free: the float32 bound -e / s is
    # widened to whole pixels (|rounding| << 1 pixel where it matters), the caller tests every candidate exactly.
    q = float(e) * f
    lo2 = wp.where(s > 0, wp.max(lo, int(wp.floor(q))), lo)
    hi2 = wp.where(s < 0, wp.min(hi, int(wp.ceil(q))), hi)
    hi2 = wp.where(s == 0 and e < 0, -1, hi2)
    return lo2, hi2


@wp.func
def _homog_pixel(s: _Setup, x: int, y: int, W: int, H: int, zbuf: wp.array(dtype=wp.uint64), pix: int, ti: int):
    px = wp.float64(2 * x + 1) / wp.float64(W) - wp.float64(1.0)
    py = wp.float64(2 * y + 1) / wp.float64(H) - wp.float64(1.0)
    P = wp.vec3d(px, py, wp.float64(1.0))
    e0 = wp.dot(s.h0, P)
    e1 = wp.dot(s.h1, P)
    e2 = wp.dot(s.h2, P)
    zero = wp.float64(0.0)
    in0 = e0 > zero or (e0 == zero and s.tie[0] == 1)
    in1 = e1 > zero or (e1 == zero and s.tie[1] == 1)
    in2 = e2 > zero or (e2 == zero and s.tie[2] == 1)
    if in0 and in1 and in2:
        z = (e0 * s.zv[0] + e1 * s.zv[1] + e2 * s.zv[2]) * s.inv_det
        if _depth_ok(z):
            _zwrite(zbuf, pix, _key(z, ti))


@wp.func
def _enqueue(queue: wp.array(dtype=wp.int32), qcount: wp.array(dtype=wp.int32), item: int):
    # the queue holds one slot per (image, triangle): it cannot overflow
    slot = wp.atomic_add(qcount, 0, 1)
    queue[slot] = item


@wp.func
def _bound64(e: wp.int64, a: wp.int64, lo: int, hi: int) -> wp.vec2i:
    # restrict the offsets [lo, hi] to those that can satisfy e + 256 a d >= 0 (float64 bounds widened to whole
    # pixels; clamped before the integer conversion)
    r = wp.vec2i(lo, hi)
    if a != wp.int64(0):
        q = wp.float64(e) / (wp.float64(-256.0) * wp.float64(a))
        q = wp.clamp(q, wp.float64(-2.0), wp.float64(hi + 2))
        if a > wp.int64(0):
            r = wp.vec2i(wp.max(lo, int(wp.floor(q))), hi)
        else:
            r = wp.vec2i(lo, wp.min(hi, int(wp.ceil(q))))
    elif e < wp.int64(0):
        r = wp.vec2i(lo, -1)
    return r


@wp.func
def _fixed_span(s: _Setup, y: int, xs: int, xe: int, zbuf: wp.array(dtype=wp.uint64), row: int, ti: int):
    # fixed-point (int64) pixels xs..xe of row y: float bounds from the edge equations, then exact tests
    X = wp.int64(xs) * wp.int64(256) + wp.int64(128)
    Y = wp.int64(y) * wp.int64(256) + wp.int64(128)
    e0 = s.ea[0] * X + s.eb[0] * Y + s.ec[0]
    e1 = s.ea[1] * X + s.eb[1] * Y + s.ec[1]
    e2 = s.ea[2] * X + s.eb[2] * Y + s.ec[2]
    r = wp.vec2i(0, xe - xs)
    r = _bound64(e0, s.ea[0], r[0], r[1])
    r = _bound64(e1, s.ea[1], r[0], r[1])
    r = _bound64(e2, s.ea[2], r[0], r[1])
    sub = wp.int64(256)
    for d in range(r[0], r[1] + 1):
        dd = wp.int64(d) * sub
        if ((e0 + s.ea[0] * dd) | (e1 + s.ea[1] * dd) | (e2 + s.ea[2] * dd)) >= wp.int64(0):
            _zwrite(zbuf, row + xs + d, _zkey(s.zpl, xs + d, y, ti))


@wp.kernel
def _raster_queue(
    pos: wp.array(dtype=wp.vec4),
    vproj: wp.array(dtype=wp.vec4),
    tri: wp.array(dtype=wp.vec3i),
    ranges: wp.array(dtype=wp.vec2i),
    inst_T: int,
    vstride: int,
    H: int,
    W: int,
    tmax: int,
    zbuf: wp.array(dtype=wp.uint64),
    queue: wp.array(dtype=wp.int32),
    qcount: wp.array(dtype=wp.int32),
    groups: int,
    threads: int,
):
    # queued triangles (large, w <= 0 or outside the guard band): `threads` threads share each one, `groups`
    # groups stride over the queue, so one huge triangle does not serialise a launch. Fixed-point triangles are
    # split into (row, 64-pixel segment) items walked as spans; homogeneous ones are tested pixel by pixel.
    tid = wp.tid()
    g = tid // threads
    lane = tid - g * threads
    n = qcount[0]
    for item in range(g, n, groups):
        it = queue[item]
        b = it // tmax
        t = it - b * tmax
        ti = _tri_range(ranges, inst_T, b)[0] + t
        tv = tri[ti]
        vb = b * vstride
        s = _setup(vproj[vb + tv[0]], vproj[vb + tv[1]], vproj[vb + tv[2]], pos, vb, tv[0], tv[1], tv[2], W, H)
        if s.kind == 0:
            continue
        bw = s.bx1 - s.bx0 + 1
        bh = s.by1 - s.by0 + 1
        base = b * H * W
        if s.kind == 1:
            nseg = (bw + 63) // 64
            for k in range(lane, bh * nseg, threads):
                yy = k // nseg
                xs = s.bx0 + (k - yy * nseg) * 64
                y = s.by0 + yy
                _fixed_span(s, y, xs, wp.min(xs + 63, s.bx1), zbuf, base + y * W, ti)
        else:
            for k in range(lane, bw * bh, threads):
                yy = k // bw
                x = s.bx0 + (k - yy * bw)
                y = s.by0 + yy
                _homog_pixel(s, x, y, W, H, zbuf, base + y * W + x, ti)


@wp.func
def _facing(pos: wp.array(dtype=wp.vec4), vb: int, tv: wp.vec3i) -> int:
    # sign of det[(x, y, w) of the three clip vertices] in float64: the triangle's orientation as seen from the
    # eye for any sign of w (for w > 0 everywhere, the sign of its doubled signed area in NDC / pixels)
    a = pos[vb + tv[0]]
    b = pos[vb + tv[1]]
    c = pos[vb + tv[2]]
    ax = wp.float64(a[0])
    ay = wp.float64(a[1])
    aw = wp.float64(a[3])
    bx = wp.float64(b[0])
    by = wp.float64(b[1])
    bw = wp.float64(b[3])
    cx = wp.float64(c[0])
    cy = wp.float64(c[1])
    cw = wp.float64(c[3])
    d = ax * (by * cw - bw * cy) - ay * (bx * cw - bw * cx) + aw * (bx * cy - by * cx)
    r = int(0)
    if d > wp.float64(0.0):
        r = 1
    elif d < wp.float64(0.0):
        r = -1
    return r


@wp.kernel
def _raster_tris(
    pos: wp.array(dtype=wp.vec4),
    cull: int,
    vproj: wp.array(dtype=wp.vec4),
    tri: wp.array(dtype=wp.vec3i),
    ranges: wp.array(dtype=wp.vec2i),
    inst_T: int,
    vstride: int,
    V: int,
    H: int,
    W: int,
    tmax: int,
    big_cost: int,
    span_min: int,
    early_z: int,
    zbuf: wp.array(dtype=wp.uint64),
    queue: wp.array(dtype=wp.int32),
    qcount: wp.array(dtype=wp.int32),
):
    # One thread per (image, triangle): the common case inline, with exact 32-bit edge functions. Requires every
    # vertex fixed-point eligible and a vertex box of at most 32767 sub-pixel units (< 128 px) on each axis, so
    # |E| <= 2 * 32767**2 < 2**31 at every pixel centre of the box. The triangle is walked along its box's shorter
    # axis: per line (row or column) the covered span comes from the three edge equations (float32 bounds widened
    # to whole pixels, then every candidate pixel is tested exactly), so the cost is ~ lines + covered pixels, not
    # the box area. Everything else (w <= 0, outside the guard band, larger, or an estimated cost
    # lines + area above big_cost pixels) is queued for _raster_queue.
    b, t = wp.tid()
    r = _tri_range(ranges, inst_T, b)
    if t >= r[1]:
        return
    ti = r[0] + t
    tv = tri[ti]
    if tv[0] < 0 or tv[0] >= V or tv[1] < 0 or tv[1] >= V or tv[2] < 0 or tv[2] >= V:
        return
    vb = b * vstride
    p0 = vproj[vb + tv[0]]
    p1 = vproj[vb + tv[1]]
    p2 = vproj[vb + tv[2]]
    c0 = int(p0[3])
    c1 = int(p1[3])
    c2 = int(p2[3])
    if (c0 & c1 & c2 & 63) != 0:
        return  # whole triangle outside one clip plane
    if ((c0 | c1 | c2) & 64) != 0:
        if cull != 0 and _facing(pos, vb, tv) == cull:
            return  # culled (homogeneous orientation)
        _enqueue(queue, qcount, b * tmax + t)
        return
    X0 = _snap(p0[0])
    X1 = _snap(p1[0])
    X2 = _snap(p2[0])
    Y0 = _snap(p0[1])
    Y1 = _snap(p1[1])
    Y2 = _snap(p2[1])
    xmin = wp.min(X0, wp.min(X1, X2))
    xmax = wp.max(X0, wp.max(X1, X2))
    ymin = wp.min(Y0, wp.min(Y1, Y2))
    ymax = wp.max(Y0, wp.max(Y1, Y2))
    # pixel centres inside the box (centre j is at 256 j + 128; >> 8 is a floor division)
    bx0 = wp.max((xmin + 127) >> 8, 0)
    bx1 = wp.min((xmax - 128) >> 8, W - 1)
    by0 = wp.max((ymin + 127) >> 8, 0)
    by1 = wp.min((ymax - 128) >> 8, H - 1)
    if bx0 > bx1 or by0 > by1:
        return  # no pixel centre in the box (many sub-pixel triangles end here)
    if xmax - xmin > 32767 or ymax - ymin > 32767:
        if cull != 0 and _facing(pos, vb, tv) == cull:
            return  # culled (its int32 area below could overflow: the clip-space orientation instead)
        _enqueue(queue, qcount, b * tmax + t)
        return
    # edge k joins vertices i = k+1 -> j = k+2: E_k(P) = A_k (P_x - X_i) + B_k (P_y - Y_i), E_k(V_k) = 2 * area
    A0 = Y1 - Y2
    B0 = X2 - X1
    A1 = Y2 - Y0
    B1 = X0 - X2
    A2 = Y0 - Y1
    B2 = X1 - X0
    area = A0 * (X0 - X1) + B0 * (Y0 - Y1)
    if area == 0:
        return
    if cull != 0 and (area > 0) == (cull > 0):
        return  # culled: the orientation of the snapped triangle drawn below (exact)
    nx = bx1 - bx0
    ny = by1 - by0
    if big_cost > 0:
        # lines walked + covered pixels (|area| is twice the area in 1/256 px units squared)
        if wp.min(nx, ny) + 1 + wp.abs(area) / 131072 > big_cost:
            _enqueue(queue, qcount, b * tmax + t)
            return
    if area < 0:
        A0 = -A0
        B0 = -B0
        A1 = -A1
        B1 = -B1
        A2 = -A2
        B2 = -B2
    # top-left rule: an edge that is not a "left/top" edge loses exact ties (bias -1)
    k0 = 1
    k1 = 1
    k2 = 1
    if A0 > 0 or (A0 == 0 and B0 > 0):
        k0 = 0
    if A1 > 0 or (A1 == 0 and B1 > 0):
        k1 = 0
    if A2 > 0 or (A2 == 0 and B2 > 0):
        k2 = 0
    zpl = _depth_plane(p0, p1, p2)
    base = b * H * W
    # walk lines along the shorter box axis: "u" runs along a line, "v" across lines
    rows = ny <= nx
    u0 = bx0
    v0 = by0
    nu = nx
    nv = ny
    au0 = A0
    au1 = A1
    au2 = A2
    av0 = B0
    av1 = B1
    av2 = B2
    U0 = X0
    U1 = X1
    U2 = X2
    V0 = Y0
    V1 = Y1
    V2 = Y2
    ustep = 1
    vstep = W
    if not rows:
        u0 = by0
        v0 = bx0
        nu = ny
        nv = nx
        au0 = B0
        au1 = B1
        au2 = B2
        av0 = A0
        av1 = A1
        av2 = A2
        U0 = Y0
        U1 = Y1
        U2 = Y2
        V0 = X0
        V1 = X1
        V2 = X2
        ustep = W
        vstep = 1
    PU = u0 * 256 + 128
    r0 = au0 * (PU - U1) - k0
    r1 = au1 * (PU - U2) - k1
    r2 = au2 * (PU - U0) - k2
    s0 = au0 * 256
    s1 = au1 * 256
    s2 = au2 * 256
    f0 = float(0.0)
    f1 = float(0.0)
    f2 = float(0.0)
    if nu >= span_min:
        if s0 != 0:
            f0 = -1.0 / float(s0)
        if s1 != 0:
            f1 = -1.0 / float(s1)
        if s2 != 0:
            f2 = -1.0 / float(s2)
    for j in range(nv + 1):
        PV = (v0 + j) * 256 + 128
        e0 = r0 + av0 * (PV - V1)
        e1 = r1 + av1 * (PV - V2)
        e2 = r2 + av2 * (PV - V0)
        lo = int(0)
        hi = nu
        if nu >= span_min:  # short lines: test every pixel (cheaper than the bounds)
            lo, hi = _span(e0, s0, f0, lo, hi)
            lo, hi = _span(e1, s1, f1, lo, hi)
            lo, hi = _span(e2, s2, f2, lo, hi)
        line = base + (v0 + j) * vstep + u0 * ustep
        zl = zpl[1] * wp.float64(v0 + j) + zpl[2]  # the first half of _zkey's expression, for rows
        for d in range(lo, hi + 1):
            if ((e0 + s0 * d) | (e1 + s1 * d) | (e2 + s2 * d)) >= 0:
                x = u0 + d
                zr = zl
                if not rows:
                    x = v0 + j
                    zr = zpl[1] * wp.float64(u0 + d) + zpl[2]
                z = zr + zpl[0] * wp.float64(x)
                if _depth_ok(z):
                    key = _key(z, ti)
                    pix = line + d * ustep
                    if early_z == 0:
                        wp.atomic_min(zbuf, pix, key)
                    else:
                        _zwrite(zbuf, pix, key)


@wp.func
def _pixel_ndc(x: int, y: int, W: int, H: int):
    fx = wp.float64(2 * x + 1) / wp.float64(W) - wp.float64(1.0)
    fy = wp.float64(2 * y + 1) / wp.float64(H) - wp.float64(1.0)
    return fx, fy


@wp.func
def _vec4d(p: wp.vec4) -> wp.vec4d:
    return wp.vec4d(wp.float64(p[0]), wp.float64(p[1]), wp.float64(p[2]), wp.float64(p[3]))


@wp.kernel
def _resolve(
    zbuf: wp.array(dtype=wp.uint64),
    pos: wp.array(dtype=wp.vec4),
    tri: wp.array(dtype=wp.vec3i),
    vstride: int,
    H: int,
    W: int,
    rast: wp.array(dtype=wp.vec4),
    rast_db: wp.array(dtype=wp.vec4),
):
    # float64 arithmetic (from the float32 clip coordinates): the cross products cancel badly for slivers
    b, y, x = wp.tid()
    pix = (b * H + y) * W + x
    key = zbuf[pix]
    if key == wp.uint64(0xFFFFFFFFFFFFFFFF):
        rast[pix] = wp.vec4()
        rast_db[pix] = wp.vec4()
        return
    ti = int(key & wp.uint64(0xFFFFFFFF))
    t = tri[ti]
    vb = b * vstride
    p0 = _vec4d(pos[vb + t[0]])
    p1 = _vec4d(pos[vb + t[1]])
    p2 = _vec4d(pos[vb + t[2]])
    fx, fy = _pixel_ndc(x, y, W, H)
    q0x = p0[0] - fx * p0[3]
    q0y = p0[1] - fy * p0[3]
    q1x = p1[0] - fx * p1[3]
    q1y = p1[1] - fy * p1[3]
    q2x = p2[0] - fx * p2[3]
    q2y = p2[1] - fy * p2[3]
    a0 = q1x * q2y - q1y * q2x
    a1 = q2x * q0y - q2y * q0x
    a2 = q0x * q1y - q0y * q1x
    sa = a0 + a1 + a2
    zero = wp.float64(0.0)
    one = wp.float64(1.0)
    u = zero
    v = zero
    zw = zero
    du_dx = zero
    du_dy = zero
    dv_dx = zero
    dv_dy = zero
    if sa != zero:
        inv = one / sa
        u = a0 * inv
        v = a1 * inv
        zw = (p0[2] * a0 + p1[2] * a1 + p2[2] * a2) / (p0[3] * a0 + p1[3] * a1 + p2[3] * a2)
        # derivatives of a_k w.r.t. the pixel's NDC x / y (independent of the pixel)
        d0x = p2[3] * p1[1] - p1[3] * p2[1]
        d1x = p0[3] * p2[1] - p2[3] * p0[1]
        d2x = p1[3] * p0[1] - p0[3] * p1[1]
        d0y = p1[3] * p2[0] - p2[3] * p1[0]
        d1y = p2[3] * p0[0] - p0[3] * p2[0]
        d2y = p0[3] * p1[0] - p1[3] * p0[0]
        sx = d0x + d1x + d2x
        sy = d0y + d1y + d2y
        kx = wp.float64(2.0) / wp.float64(W) * inv
        ky = wp.float64(2.0) / wp.float64(H) * inv
        du_dx = kx * (d0x - u * sx)
        du_dy = ky * (d0y - u * sy)
        dv_dx = kx * (d1x - v * sx)
        dv_dy = ky * (d1y - v * sy)
    if not wp.isfinite(zw):
        zw = zero
    u = wp.clamp(u, zero, one)
    v = wp.clamp(v, zero, one)
    suv = u + v
    if suv > one:
        u = u / suv
        v = v / suv
    zw = wp.clamp(zw, -one, one)
    rast[pix] = wp.vec4(float(u), float(v), float(zw), float(ti + 1))
    rast_db[pix] = wp.vec4(float(du_dx), float(du_dy), float(dv_dx), float(dv_dy))
