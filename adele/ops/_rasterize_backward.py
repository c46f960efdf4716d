"""Backward kernels of :func:`adele.ops.rasterize.rasterize`: ``_raster_bwd`` (gradients of ``rast[..., 0:2]``
w.r.t. the clip x, y, w of the vertices) and ``_raster_bwd_db`` (with the gradients of ``rast_db`` too); the
method is described in :mod:`adele.ops.rasterize`.
"""

from __future__ import annotations

from ._rasterize_forward import _pixel_ndc, _vec4d
from ._wp import wp

wp.set_module_options({"enable_backward": False, "default_grid_stride": False})  # lean launches: fewer registers


@wp.func
def _bwd_pixel(
    p0: wp.vec4d, p1: wp.vec4d, p2: wp.vec4d, gu: wp.float64, gv: wp.float64, gd: wp.vec4d, use_db: int,
    x: int, y: int, W: int, H: int,
):
    # gradient of (u, v) [and rast_db] at pixel (x, y) w.r.t. the clip (x, y, w) of the three vertices, float64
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
    gx0 = zero
    gy0 = zero
    gw0 = zero
    gx1 = zero
    gy1 = zero
    gw1 = zero
    gx2 = zero
    gy2 = zero
    gw2 = zero
    if sa == zero:
        return wp.vec3d(), wp.vec3d(), wp.vec3d()
    inv = wp.float64(1.0) / sa
    u = a0 * inv
    v = a1 * inv
    gs = zero  # explicit gradient w.r.t. sa (from the 1/sa factor of the derivatives)
    if use_db != 0:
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
        t1 = gd[0] * kx
        t2 = gd[1] * ky
        t3 = gd[2] * kx
        t4 = gd[3] * ky
        ldb = t1 * (d0x - u * sx) + t2 * (d0y - u * sy) + t3 * (d1x - v * sx) + t4 * (d1y - v * sy)
        gs = -ldb * inv
        gsx = -(t1 * u + t3 * v)
        gsy = -(t2 * u + t4 * v)
        gu = gu - (t1 * sx + t2 * sy)
        gv = gv - (t3 * sx + t4 * sy)
        g0x = t1 + gsx
        g1x = t3 + gsx
        g2x = gsx
        g0y = t2 + gsy
        g1y = t4 + gsy
        g2y = gsy
        # d0x = w2 y1 - w1 y2, d1x = w0 y2 - w2 y0, d2x = w1 y0 - w0 y1
        gy1 += g0x * p2[3] - g2x * p0[3]
        gy2 += g1x * p0[3] - g0x * p1[3]
        gy0 += g2x * p1[3] - g1x * p2[3]
        gw2 += g0x * p1[1] - g1x * p0[1]
        gw1 += g2x * p0[1] - g0x * p2[1]
        gw0 += g1x * p2[1] - g2x * p1[1]
        # d0y = w1 x2 - w2 x1, d1y = w2 x0 - w0 x2, d2y = w0 x1 - w1 x0
        gx2 += g0y * p1[3] - g1y * p0[3]
        gx0 += g1y * p2[3] - g2y * p1[3]
        gx1 += g2y * p0[3] - g0y * p2[3]
        gw1 += g0y * p2[0] - g2y * p0[0]
        gw2 += g1y * p0[0] - g0y * p1[0]
        gw0 += g2y * p1[0] - g1y * p2[0]
    # gradient w.r.t. a_k: u = a0 / sa, v = a1 / sa
    guv = gu * u + gv * v
    G0 = (gu - guv) * inv + gs
    G1 = (gv - guv) * inv + gs
    G2 = (-guv) * inv + gs
    # a0 = q1x q2y - q1y q2x, a1 = q2x q0y - q2y q0x, a2 = q0x q1y - q0y q1x
    gq0x = G2 * q1y - G1 * q2y
    gq0y = G1 * q2x - G2 * q1x
    gq1x = G0 * q2y - G2 * q0y
    gq1y = G2 * q0x - G0 * q2x
    gq2x = G1 * q0y - G0 * q1y
    gq2y = G0 * q1x - G1 * q0x
    gx0 += gq0x
    gy0 += gq0y
    gw0 += -fx * gq0x - fy * gq0y
    gx1 += gq1x
    gy1 += gq1y
    gw1 += -fx * gq1x - fy * gq1y
    gx2 += gq2x
    gy2 += gq2y
    gw2 += -fx * gq2x - fy * gq2y
    return wp.vec3d(gx0, gy0, gw0), wp.vec3d(gx1, gy1, gw1), wp.vec3d(gx2, gy2, gw2)


@wp.func
def _bwd_pixel_uv(
    p0: wp.vec4d, p1: wp.vec4d, p2: wp.vec4d, gu: wp.float64, gv: wp.float64, x: int, y: int, W: int, H: int
):
    # _bwd_pixel without rast_db gradients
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
    gx0 = zero
    gy0 = zero
    gw0 = zero
    gx1 = zero
    gy1 = zero
    gw1 = zero
    gx2 = zero
    gy2 = zero
    gw2 = zero
    if sa == zero:
        return wp.vec3d(), wp.vec3d(), wp.vec3d()
    inv = wp.float64(1.0) / sa
    u = a0 * inv
    v = a1 * inv
    gs = zero
    # gradient w.r.t. a_k: u = a0 / sa, v = a1 / sa
    guv = gu * u + gv * v
    G0 = (gu - guv) * inv + gs
    G1 = (gv - guv) * inv + gs
    G2 = (-guv) * inv + gs
    # a0 = q1x q2y - q1y q2x, a1 = q2x q0y - q2y q0x, a2 = q0x q1y - q0y q1x
    gq0x = G2 * q1y - G1 * q2y
    gq0y = G1 * q2x - G2 * q1x
    gq1x = G0 * q2y - G2 * q0y
    gq1y = G2 * q0x - G0 * q2x
    gq2x = G1 * q0y - G0 * q1y
    gq2y = G0 * q1x - G1 * q0x
    gx0 += gq0x
    gy0 += gq0y
    gw0 += -fx * gq0x - fy * gq0y
    gx1 += gq1x
    gy1 += gq1y
    gw1 += -fx * gq1x - fy * gq1y
    gx2 += gq2x
    gy2 += gq2y
    gw2 += -fx * gq2x - fy * gq2y
    return wp.vec3d(gx0, gy0, gw0), wp.vec3d(gx1, gy1, gw1), wp.vec3d(gx2, gy2, gw2)


@wp.func
def _flush_pos(grad_pos: wp.array(dtype=float), o: int, g: wp.vec3):
    # z carries no gradient: 3 scalar atomics per vertex (grad_pos is the flat float view of [.., 4])
    wp.atomic_add(grad_pos, o, g[0])
    wp.atomic_add(grad_pos, o + 1, g[1])
    wp.atomic_add(grad_pos, o + 3, g[2])


def _make_raster_bwd(with_db: bool):
    """The backward kernel, without (``_raster_bwd``) or with (``_raster_bwd_db``) gradients of rast_db."""

    def _raster_bwd(
        rast: wp.array(dtype=wp.vec4),
        grad_rast: wp.array(dtype=wp.vec4),
        grad_db: wp.array(dtype=wp.vec4),
        pos: wp.array(dtype=wp.vec4),
        tri: wp.array(dtype=wp.vec3i),
        vstride: int,
        H: int,
        W: int,
        run: int,
        grad_pos: wp.array(dtype=float),
    ):
        # one thread per run of `run` pixels of a row: the gradients of consecutive pixels of the same triangle are
        # summed before the atomics (big triangles otherwise send every pixel's 9 atomics to the same 3 vertices)
        b, y, xr = wp.tid()
        x0 = xr * run
        x1 = wp.min(x0 + run, W)
        vb = b * vstride
        cur = int(-1)
        a0 = wp.vec3()
        a1 = wp.vec3()
        a2 = wp.vec3()
        for x in range(x0, x1):
            pix = (b * H + y) * W + x
            idf = rast[pix][3]
            if idf > 0.0:
                g = grad_rast[pix]
                gf = wp.vec4()
                if wp.static(with_db):
                    gf = grad_db[pix]
                if g[0] != 0.0 or g[1] != 0.0 or gf[0] != 0.0 or gf[1] != 0.0 or gf[2] != 0.0 or gf[3] != 0.0:
                    ti = int(idf) - 1
                    t = tri[ti]
                    if ti != cur:
                        if cur >= 0:
                            tc = tri[cur]
                            _flush_pos(grad_pos, 4 * (vb + tc[0]), a0)
                            _flush_pos(grad_pos, 4 * (vb + tc[1]), a1)
                            _flush_pos(grad_pos, 4 * (vb + tc[2]), a2)
                        cur = ti
                        a0 = wp.vec3()
                        a1 = wp.vec3()
                        a2 = wp.vec3()
                    p0 = _vec4d(pos[vb + t[0]])
                    p1 = _vec4d(pos[vb + t[1]])
                    p2 = _vec4d(pos[vb + t[2]])
                    d0 = wp.vec3d()
                    d1 = wp.vec3d()
                    d2 = wp.vec3d()
                    if wp.static(with_db):
                        d0, d1, d2 = _bwd_pixel(p0, p1, p2, wp.float64(g[0]), wp.float64(g[1]), _vec4d(gf), 1, x, y, W, H)
                    else:
                        d0, d1, d2 = _bwd_pixel_uv(p0, p1, p2, wp.float64(g[0]), wp.float64(g[1]), x, y, W, H)
                    a0 = a0 + wp.vec3(float(d0[0]), float(d0[1]), float(d0[2]))
                    a1 = a1 + wp.vec3(float(d1[0]), float(d1[1]), float(d1[2]))
                    a2 = a2 + wp.vec3(float(d2[0]), float(d2[1]), float(d2[2]))
        if cur >= 0:
            tc = tri[cur]
            _flush_pos(grad_pos, 4 * (vb + tc[0]), a0)
            _flush_pos(grad_pos, 4 * (vb + tc[1]), a1)
            _flush_pos(grad_pos, 4 * (vb + tc[2]), a2)

    return wp.kernel(_raster_bwd, name="_raster_bwd_db" if with_db else "_raster_bwd")


_raster_bwd = _make_raster_bwd(False)
_raster_bwd_db = _make_raster_bwd(True)
