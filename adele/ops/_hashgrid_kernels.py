"""The Warp kernels of the hash grid encoding (:mod:`adele.ops.hashgrid_warp`, which describes their design).

:func:`_kernels` generates, once per variant (features per level ``F``, levels per thread, vector rows, x-pair
merging, register cap, warp-aggregated scatter, level-pair stores: :data:`adele.ops.tuning.HASHGRID`), the
forward, backward, double-backward and chain-rule kernels of one Warp module, named after the variant
(``adele_hashgrid_warp_f2_l4_v1_p1_r0_a_w``, ...); the row access functions are native CUDA snippets where
the rows are aligned, Warp code elsewhere.
"""

import functools

from ._launch import Kernel
from ._wp import wp


SUPPORTED_F = (1, 2, 4, 8)


_PRIME1 = wp.constant(wp.uint32(2654435761))
_PRIME2 = wp.constant(wp.uint32(805459861))
_INT32_MAX = 2 ** 31 - 1

_VEC8I = wp.types.vector(length=8, dtype=wp.int32)  # the 8 corner rows of a cell
_VEC8F = wp.types.vector(length=8, dtype=wp.float32)  # their trilinear weights
_F2 = "struct alignas(8) hg_f2 { float x, y; };"
_F4 = "struct alignas(16) hg_f4 { float x, y, z, w; };"


def _row_ops(F: int, vec: bool, pair: int, agg: bool = False):
    """Row access functions ``(ld, st, red, ld_pair, red_pair)`` on ``a: array(vecF)``: ``ld(a,
    i)``, ``st(a, i, v)``, ``red(a, i, v)`` (atomic add) and the x-pair forms ``ld_pair(a, i0, i1)
    -> (a[i0], a[i1])``, ``red_pair(a, i0, v0, i1, v1)``.

    With ``vec`` (F = 2, 4, 8) CUDA moves a row with 8/16-byte accesses (rows are 8/16-byte
    aligned: the wrapper checks the base pointers) and adds with ``red.global.add.v2/v4.f32`` on
    sm_90+ (Warp's element-wise atomics on CPU and older GPUs); F = 1 uses Warp's own operations.
    The pair forms merge rows ``{2k, 2k+1}`` into one 16-byte access for F = 2 (``pair`` bit 1:
    reductions, bit 2: loads). With ``agg`` also ``red_cell(a, rows, w, go)`` (the 8 corner reductions
    of one cell, warp-aggregated: :func:`_red_cell_snippet`), else None."""
    vecF = wp.types.vector(length=F, dtype=wp.float32)
    if not vec or F == 1:
        @wp.func
        def ld(a: wp.array(dtype=vecF), i: int):
            return a[i]

        @wp.func
        def st(a: wp.array(dtype=vecF), i: int, v: vecF):
            a[i] = v

        @wp.func
        def red(a: wp.array(dtype=vecF), i: int, v: vecF):
            wp.atomic_add(a, i, v)
    else:
        T = f"wp::vec_t<{F}, wp::float32>"
        if F == 2:
            ld_cuda = f"""{_F2}
    const hg_f2 t = *reinterpret_cast<const hg_f2*>(wp::address(a, i));
    r.c[0] = t.x; r.c[1] = t.y;"""
            st_cuda = f"""
    {_F2}
    hg_f2 t; t.x = v.c[0]; t.y = v.c[1];
    *reinterpret_cast<hg_f2*>(wp::address(a, i)) = t;"""
        else:
            ld_cuda = f"""{_F4}
    const hg_f4* s = reinterpret_cast<const hg_f4*>(wp::address(a, i));
    for (int k = 0; k < {F // 4}; ++k) {{
        const hg_f4 t = s[k];
        r.c[4 * k] = t.x; r.c[4 * k + 1] = t.y; r.c[4 * k + 2] = t.z; r.c[4 * k + 3] = t.w;
    }}"""
            st_cuda = f"""
    {_F4}
    hg_f4* s = reinterpret_cast<hg_f4*>(wp::address(a, i));
    for (int k = 0; k < {F // 4}; ++k) {{
        hg_f4 t; t.x = v.c[4 * k]; t.y = v.c[4 * k + 1]; t.z = v.c[4 * k + 2]; t.w = v.c[4 * k + 3];
        s[k] = t;
    }}"""
        # (plain C++: the same code runs on CPU, so the CPU tests cover it)
        ld_snip = f"""
    {T} r;{ld_cuda}
    return r;
"""
        st_snip = st_cuda
        red_snip = _red_row_code(F, "i", "v.c")

        @wp.func_native(ld_snip)
        def ld(a: wp.array(dtype=vecF), i: int) -> vecF: ...

        @wp.func_native(st_snip)
        def st(a: wp.array(dtype=vecF), i: int, v: vecF): ...

        @wp.func_native(red_snip)
        def red(a: wp.array(dtype=vecF), i: int, v: vecF): ...

    if vec and F == 2 and pair & 2:
        # rows {2k, 2k+1} (i0 ^ i1 == 1): one 16-byte load of the block, halves swapped when i0 is
        # odd; otherwise two 8-byte loads. CUDA: predicated PTX (no branch, so the 8 gathers of a
        # level still issue together); CPU: the same selection in C++.
        ld2_snip = f"""
    const bool m = (i0 ^ i1) == 1;
    const bool sw = (i0 & 1) != 0;
    float r0, r1, r2, r3;
#if defined(__CUDA_ARCH__)
    const float* pk = reinterpret_cast<const float*>(wp::address(a, i0 & ~1));
    const float* p0 = reinterpret_cast<const float*>(wp::address(a, i0));
    const float* p1 = reinterpret_cast<const float*>(wp::address(a, i1));
    asm("{{ .reg .pred q; .reg .u64 gk, g0, g1; setp.ne.u32 q, %4, 0;"
        " cvta.to.global.u64 gk, %5; cvta.to.global.u64 g0, %6; cvta.to.global.u64 g1, %7;"
        " @q ld.global.v4.f32 {{%0, %1, %2, %3}}, [gk];"
        " @!q ld.global.v2.f32 {{%0, %1}}, [g0];"
        " @!q ld.global.v2.f32 {{%2, %3}}, [g1]; }}"
        : "=f"(r0), "=f"(r1), "=f"(r2), "=f"(r3)
        : "r"((unsigned)m), "l"(pk), "l"(p0), "l"(p1));
#else
    {_F4}
    {_F2}
    if (m) {{
        const hg_f4 t = *reinterpret_cast<const hg_f4*>(wp::address(a, i0 & ~1));
        r0 = t.x; r1 = t.y; r2 = t.z; r3 = t.w;
    }} else {{
        const hg_f2 t0 = *reinterpret_cast<const hg_f2*>(wp::address(a, i0));
        const hg_f2 t1 = *reinterpret_cast<const hg_f2*>(wp::address(a, i1));
        r0 = t0.x; r1 = t0.y; r2 = t1.x; r3 = t1.y;
    }}
#endif
    const bool s = m && sw;
    wp::vec_t<4, wp::float32> r;
    r.c[0] = s ? r2 : r0; r.c[1] = s ? r3 : r1; r.c[2] = s ? r0 : r2; r.c[3] = s ? r1 : r3;
    return r;
"""

        @wp.func_native(ld2_snip)
        def ld2_v4(a: wp.array(dtype=vecF), i0: int, i1: int) -> wp.vec4: ...

        @wp.func
        def ld_pair(a: wp.array(dtype=vecF), i0: int, i1: int):
            r = ld2_v4(a, i0, i1)
            return vecF(r[0], r[1]), vecF(r[2], r[3])
    else:
        @wp.func
        def ld_pair(a: wp.array(dtype=vecF), i0: int, i1: int):
            return ld(a, i0), ld(a, i1)

    if vec and F == 2 and pair & 1:
        # rows {2k, 2k+1}: one 16-byte reduction of the pair (_red_pair_code)
        @wp.func_native(_red_pair_code("i0", "i1", "v0.c", "v1.c"))
        def red_pair(a: wp.array(dtype=vecF), i0: int, v0: vecF, i1: int, v1: vecF): ...
    else:
        @wp.func
        def red_pair(a: wp.array(dtype=vecF), i0: int, v0: vecF, i1: int, v1: vecF):
            red(a, i0, v0)
            red(a, i1, v1)

    red_cell = None
    if agg:
        @wp.func_native(_red_cell_snippet(F, pair))
        def red_cell(a: wp.array(dtype=vecF), rows: _VEC8I, w: _VEC8F, go: vecF): ...

    return ld, st, red, ld_pair, red_pair, red_cell


def _red_row_code(F: int, i: str, v: str) -> str:
    """C++ adding the F floats ``v[0..F-1]`` to row ``i`` of ``a`` (sm_90+: vector reductions, else
    Warp's element-wise atomics), for :func:`_red_cell_snippet`."""
    if F == 2:
        sm90 = (f'asm volatile("{{ .reg .u64 g; cvta.to.global.u64 g, %0; red.global.add.v2.f32 [g], {{%1, %2}}; }}"'
                f' :: "l"(reinterpret_cast<float*>(wp::address(a, {i}))), "f"({v}[0]), "f"({v}[1]));')
    else:
        sm90 = (f'for (int k = 0; k < {F}; k += 4) asm volatile("{{ .reg .u64 g; cvta.to.global.u64 g, %0; '
                f'red.global.add.v4.f32 [g], {{%1, %2, %3, %4}}; }}" :: "l"(reinterpret_cast<float*>(wp::address(a, {i})) + k), '
                f'"f"({v}[k]), "f"({v}[k + 1]), "f"({v}[k + 2]), "f"({v}[k + 3]));')
    return f"""{{
#if defined(__CUDA_ARCH__) && (__CUDA_ARCH__ >= 900)
        {sm90}
#else
        wp::vec_t<{F}, wp::float32> t;
        for (int f = 0; f < {F}; ++f) t.c[f] = {v}[f];
        wp::atomic_add(a, {i}, t);
#endif
        }}"""


def _red_pair_code(i0: str, i1: str, v0: str, v1: str) -> str:
    """C++ adding the F = 2 rows ``v0``, ``v1`` (indexable as ``v[0]``, ``v[1]``) to rows ``i0``, ``i1`` of
    ``a``: when they are the two rows ``{2k, 2k+1}`` of one 16-byte block (``i0 ^ i1 == 1``), one
    ``red.global.add.v4.f32`` of the pair, swapped when ``i0`` is odd (sm_90+; else the same swapped halves
    added element-wise to the same rows, so the CPU tests cover the pairing logic); otherwise two
    :func:`_red_row_code` rows. Shared by ``red_pair`` and :func:`_red_cell_snippet`."""
    return f"""
    if (({i0} ^ {i1}) == 1) {{
        const bool sw = ({i0} & 1) != 0;
        // (value selects, not pointers, so that local arrays of values stay in registers)
        const float a0 = sw ? {v1}[0] : {v0}[0], a1 = sw ? {v1}[1] : {v0}[1];
        const float b0 = sw ? {v0}[0] : {v1}[0], b1 = sw ? {v0}[1] : {v1}[1];
        const int k = {i0} & ~1;
#if defined(__CUDA_ARCH__) && (__CUDA_ARCH__ >= 900)
        asm volatile("{{ .reg .u64 g; cvta.to.global.u64 g, %0; red.global.add.v4.f32 [g], {{%1, %2, %3, %4}}; }}"
                     :: "l"(reinterpret_cast<float*>(wp::address(a, k))), "f"(a0), "f"(a1), "f"(b0), "f"(b1));
#else
        wp::vec_t<2, wp::float32> lo, hi;
        lo.c[0] = a0; lo.c[1] = a1; hi.c[0] = b0; hi.c[1] = b1;
        wp::atomic_add(a, k, lo);
        wp::atomic_add(a, k + 1, hi);
#endif
    }} else {{
        {_red_row_code(2, i0, v0)}
        {_red_row_code(2, i1, v1)}
    }}"""


def _red_cell_snippet(F: int, pair: int) -> str:
    """C++ body of ``red_cell(a, rows, w, go)``: ``a[rows[c]] += w[c] * go`` for the 8 corners of one
    point's cell, with the contributions of a warp's lanes that share all 8 rows summed first.

    Offset samples come in pixel order with a pixel's N samples adjacent and nearly coincident (and
    neighbouring pixels share the coarse levels' cells), so many of a warp's 32 lanes scatter into the
    same 8 rows: one float reduction per lane to one address serialises in L2. Here (CUDA) the lanes are
    cut into runs: a lane starts a new run unless the previous lane is active and has the same 8 rows;
    each run's contributions are summed by a segmented suffix sum (5 shuffle steps; lane i adds lane
    i + k's partial sum while that is inside its run) and only the run's first lane issues the 8 row
    reductions (x pairs merged as :func:`_row_ops`' ``red_pair`` with ``pair`` bit 1). A warp without a
    repeated cell skips the sums (one uniform branch). Equal rows, not equal cells, define a run, so a
    hash collision cannot mis-add. The products ``w[c] * go[f]`` are rounded as the element-wise path's; only
    the summation order of the table gradient changes (it is not fixed with atomics anyway). On the CPU
    (and GPUs before sm_70, which lack the warp-synchronous intrinsics) every lane is its own run (same
    code for the reductions)."""
    if F == 2 and pair & 1:
        # rows {2k, 2k+1}: one 16-byte reduction of the swapped-or-not pair (as red_pair)
        scatter = """
    for (int c = 0; c < 8; c += 2) {
        const int i0 = rows.c[c], i1 = rows.c[c + 1];""" + _red_pair_code("i0", "i1", "v[c]", "v[c + 1]") + """
    }"""
    else:
        scatter = """
    for (int c = 0; c < 8; ++c) """ + _red_row_code(F, "rows.c[c]", "v[c]")
    return f"""
    float v[8][{F}];
    for (int c = 0; c < 8; ++c)
        for (int f = 0; f < {F}; ++f) v[c][f] = w.c[c] * go.c[f];
    bool head = true;
#if defined(__CUDA_ARCH__) && (__CUDA_ARCH__ >= 700)  // __activemask, *_sync shuffles
    const unsigned mask = __activemask();
    const int lane = threadIdx.x & 31;
    bool same = lane > 0 && ((mask >> (lane - 1)) & 1u);
    for (int c = 0; c < 8; ++c) same &= __shfl_up_sync(mask, rows.c[c], 1) == rows.c[c];
    head = !same;
    const unsigned heads = __ballot_sync(mask, head) | ~mask;  // inactive lanes end every run
    if (heads != 0xffffffffu) {{
        const unsigned later = lane == 31 ? 0u : heads & (0xffffffffu << (lane + 1));
        const int end = later ? __ffs(later) - 2 : 31;  // last lane of this lane's run
        for (int k = 1; k < 32; k <<= 1) {{
            const bool take = lane + k <= end;
            for (int c = 0; c < 8; ++c)
                for (int f = 0; f < {F}; ++f) {{
                    const float t = __shfl_down_sync(mask, v[c][f], k);
                    if (take) v[c][f] += t;
                }}
        }}
    }}
#endif
    if (!head) return;{scatter}
"""


def _level_pair_store(F: int):
    """``st2(a, i, v0, v1, both)`` for F = 2: stores the feature rows of two consecutive levels of one
    point (rows ``i``, ``i + 1`` of ``a``, 16 contiguous bytes; only ``v0`` unless ``both``) with one
    16-byte store when the address is 16-byte aligned, two 8-byte ones otherwise (the same code on the
    CPU). A warp's 32 lanes are 32 points a feature row apart, so each lane's store is its own partial
    L2 sector write: pairing levels halves them (``tuning.HASHGRID[dev]["rowpair"]``; H100, 2^20 random points: the
    forward 1.25 -> 0.84 ms; the same pairing of the backward's ``grad_out`` loads measured no gain)."""
    vecF = wp.types.vector(length=F, dtype=wp.float32)
    st2_snip = f"""
    {_F4}
    float* p = reinterpret_cast<float*>(wp::address(a, i));
    if (both && (reinterpret_cast<unsigned long long>(p) & 15) == 0) {{
        hg_f4 t; t.x = v0.c[0]; t.y = v0.c[1]; t.z = v1.c[0]; t.w = v1.c[1];
        *reinterpret_cast<hg_f4*>(p) = t;
    }} else {{
        p[0] = v0.c[0]; p[1] = v0.c[1];
        if (both) {{ p[2] = v1.c[0]; p[3] = v1.c[1]; }}
    }}
"""
    @wp.func_native(st2_snip)
    def st2(a: wp.array(dtype=vecF), i: int, v0: vecF, v1: vecF, both: bool): ...

    return st2


class _Kernels:
    __slots__ = ("vecF", "fwd", "bwd", "bwd2", "reduce", "lpt", "key")


@functools.lru_cache(maxsize=None)
def _kernels(F: int, lpt: int, vec: bool, pair: int, maxreg: int, agg: bool = False, rowpair: bool = False) -> _Kernels:
    """Build (once per variant) the kernels of one Warp module."""
    if F not in SUPPORTED_F:
        raise ValueError(f"hashgrid_warp: n_features_per_level must be one of {SUPPORTED_F}, got {F}")
    if not 1 <= lpt <= 16:
        raise ValueError(f"hashgrid_warp: levels per thread must be in [1, 16], got {lpt}")
    rowpair = bool(rowpair) and F == 2 and vec and lpt >= 2
    mod = f"adele_hashgrid_warp_f{F}_l{lpt}_v{int(vec)}_p{pair}_r{maxreg}{'_a' if agg else ''}{'_w' if rowpair else ''}"
    wp.set_module_options({"fuse_fp": False, "enable_backward": False}, module=mod)
    vecF = wp.types.vector(length=F, dtype=wp.float32)
    ld, st, red, ld_pair, red_pair, red_cell = _row_ops(F, vec, pair, agg)
    st2 = _level_pair_store(F) if rowpair else None  # the forward stores features two levels at a time
    NPAIR = (lpt + 1) // 2
    vec8f = _VEC8F
    LPT = lpt
    kopt = dict(module=mod, grid_stride=False)
    hot = dict(kopt, cuda_max_registers=maxreg) if maxreg > 0 else kopt

    vec8i = _VEC8I
    matLF = wp.types.matrix(shape=(LPT, F), dtype=wp.float32)  # one grad_out row per level of a group

    @wp.func
    def corner_row(dx: wp.uint32, dy: wp.uint32, dz: wp.uint32, hx: wp.uint32, hy: wp.uint32, hz: wp.uint32,
                   size: int, dense: int):
        # tcnn grid_index, branch-free (both candidates are computed; `dense` is uniform per level):
        # dense: row-major x + y res + z res^2, then % size -- the +0.5 offset lets a corner reach
        # c = res, but the index stays < res^3 + res^2 + res < 2 size, so % size is one conditional
        # subtraction; hashed (size = T, a power of two): (x ^ y * P1 ^ z * P2) & (T - 1).
        # uint32 arithmetic: the dense candidate of a hashed level may wrap (unused, no UB).
        di = dx + dy + dz
        us = wp.uint32(size)
        di = wp.where(di >= us, di - us, di)
        hi = (hx ^ hy ^ hz) & (us - wp.uint32(1))
        return wp.int32(wp.where(dense != 0, di, hi))

    @wp.func
    def level_rows(u: wp.vec3, s: float, res: int, size: int, off: int, dense: int):
        # (rows vec8i of the 8 corners, corner c = bx + 2 by + 4 bz; frac vec3)
        # pos = u * scale + 0.5 (separate multiply and add), cell = floor(pos), frac = pos - cell
        px = u[0] * s + 0.5
        py = u[1] * s + 0.5
        pz = u[2] * s + 0.5
        flx = wp.floor(px)
        fly = wp.floor(py)
        flz = wp.floor(pz)
        ix = wp.uint32(int(flx))
        iy = wp.uint32(int(fly))
        iz = wp.uint32(int(flz))
        one = wp.uint32(1)
        r = wp.uint32(res)
        rr = r * r
        dy0 = iy * r
        dz0 = iz * rr
        dy1 = dy0 + r
        dz1 = dz0 + rr
        hy0 = iy * _PRIME1
        hz0 = iz * _PRIME2
        hy1 = (iy + one) * _PRIME1
        hz1 = (iz + one) * _PRIME2
        x1 = ix + one
        rows = vec8i(corner_row(ix, dy0, dz0, ix, hy0, hz0, size, dense),
                     corner_row(x1, dy0, dz0, x1, hy0, hz0, size, dense),
                     corner_row(ix, dy1, dz0, ix, hy1, hz0, size, dense),
                     corner_row(x1, dy1, dz0, x1, hy1, hz0, size, dense),
                     corner_row(ix, dy0, dz1, ix, hy0, hz1, size, dense),
                     corner_row(x1, dy0, dz1, x1, hy0, hz1, size, dense),
                     corner_row(ix, dy1, dz1, ix, hy1, hz1, size, dense),
                     corner_row(x1, dy1, dz1, x1, hy1, hz1, size, dense)) + vec8i(off)
        return rows, wp.vec3(px - flx, py - fly, pz - flz)

    @wp.func
    def level_dydu(t0: vecF, t1: vecF, t2: vecF, t3: vecF, t4: vecF, t5: vecF, t6: vecF, t7: vecF,
                   fx: float, fy: float, fz: float, s: float):
        # d features / d u (x, y, z) of one level from its 8 corner rows (corner c = bx + 2 by + 4 bz)
        # and the fractional cell position; s = the level's scale (d frac / d u)
        gx = 1.0 - fx
        gy = 1.0 - fy
        gz = 1.0 - fz
        l00 = gx * t0 + fx * t1  # x-interpolated values of the four (y, z) edges
        l10 = gx * t2 + fx * t3
        l01 = gx * t4 + fx * t5
        l11 = gx * t6 + fx * t7
        ax = ((gy * gz) * (t1 - t0) + (fy * gz) * (t3 - t2)) + ((gy * fz) * (t5 - t4) + (fy * fz) * (t7 - t6))
        ay = gz * (l10 - l00) + fz * (l11 - l01)
        az = gy * (l01 - l00) + fy * (l11 - l10)
        return ax * s, ay * s, az * s

    @wp.func
    def normalize(x: wp.vec3, lo: wp.vec3, ext: wp.vec3):
        # HashGrid.normalize: clamp((x - lo) / (hi - lo), 0, 1), same float32 operations as torch
        return wp.vec3(wp.clamp((x[0] - lo[0]) / ext[0], 0.0, 1.0),
                       wp.clamp((x[1] - lo[1]) / ext[1], 0.0, 1.0),
                       wp.clamp((x[2] - lo[2]) / ext[2], 0.0, 1.0))

    @wp.func
    def chain(x: wp.vec3, lo: wp.vec3, ext: wp.vec3, g: wp.vec3):
        # d/dx of normalize applied to d/du = g: torch's clamp backward (mask on the unclamped
        # value, bounds included) followed by div backward (g / ext)
        r = wp.vec3()
        for k in range(3):
            v = (x[k] - lo[k]) / ext[k]
            if v >= 0.0 and v <= 1.0:
                r[k] = g[k] / ext[k]
        return r

    def make_fwd(with_dydu: bool):
        @wp.kernel(name="hashgrid_fwd_dydu" if with_dydu else "hashgrid_fwd", **hot)
        def fwd(
            x: wp.array(dtype=wp.vec3),
            box: wp.array(dtype=wp.vec3),
            table: wp.array(dtype=vecF),
            lv_scale: wp.array(dtype=wp.float32),
            lv_res: wp.array(dtype=wp.int32),
            lv_size: wp.array(dtype=wp.int32),
            lv_off: wp.array(dtype=wp.int32),
            lv_dense: wp.array(dtype=wp.int32),
            n_levels: int,
            n_points: int,
            row: int,
            out: wp.array(dtype=vecF),
            dydu: wp.array(dtype=vecF),
        ):
            # thread i = (group g, point p), g slow. out[p * L + l] = features of level l; with_dydu
            # (static: no dy_dx arithmetic or stores otherwise) also dydu[(l * 3 + k) * P + p] =
            # d features / d u_k (tcnn's dy_dx). Per level: 8 rows, then the 8 gathers issued
            # together (no branch or store between them), then the arithmetic.
            i = wp.tid()
            g = i // n_points
            p = i - g * n_points
            u = normalize(x[p], box[0], box[1])
            accs = matLF()
            for j in range(wp.static(LPT)):
                l = g * wp.static(LPT) + j
                if l < n_levels:
                    s = lv_scale[l]
                    rows, f = level_rows(u, s, lv_res[l], lv_size[l], lv_off[l], lv_dense[l])
                    t0, t1 = ld_pair(table, rows[0], rows[1])
                    t2, t3 = ld_pair(table, rows[2], rows[3])
                    t4, t5 = ld_pair(table, rows[4], rows[5])
                    t6, t7 = ld_pair(table, rows[6], rows[7])
                    fx = f[0]
                    fy = f[1]
                    fz = f[2]
                    gx = 1.0 - fx
                    gy = 1.0 - fy
                    gz = 1.0 - fz
                    # w_c = w_x * (w_y * w_z): the torch back end's (w_z * w_y) * w_x bit for bit
                    w00 = gy * gz
                    w10 = fy * gz
                    w01 = gy * fz
                    w11 = fy * fz
                    acc = ((gx * w00) * t0 + (fx * w00) * t1) + ((gx * w10) * t2 + (fx * w10) * t3)
                    acc += ((gx * w01) * t4 + (fx * w01) * t5) + ((gx * w11) * t6 + (fx * w11) * t7)
                    if wp.static(rowpair):
                        accs[j] = acc
                    else:
                        st(out, p * row + l, acc)
                    if wp.static(with_dydu):
                        ax, ay, az = level_dydu(t0, t1, t2, t3, t4, t5, t6, t7, fx, fy, fz, s)
                        b = l * 3 * n_points + p
                        st(dydu, b, ax)
                        st(dydu, b + n_points, ay)
                        st(dydu, b + 2 * n_points, az)
            if wp.static(rowpair):
                # the group's features, two levels per store (after all gathers: nothing waits on them)
                for j2 in range(wp.static(NPAIR)):
                    l = g * wp.static(LPT) + 2 * j2
                    if l < n_levels:
                        st2(out, p * row + l, accs[2 * j2], accs[wp.static(min(2 * j2 + 1, LPT - 1))],
                            l + 1 < n_levels and 2 * j2 + 1 < wp.static(LPT))

        return fwd

    def make_bwd(need_table: bool, need_u: bool, regather: bool):
        # regather (the forward stored no dy/du): d/du is recomputed from the 8 gathered corner rows
        # with the forward's exact operations, so both forms give bit-identical grad_x
        stored_u = need_u and not regather
        regather = need_u and regather
        name = ("hashgrid_bwd" + ("_table" if need_table else "") + ("_x" if need_u else "")
                + ("_regather" if regather else ""))

        @wp.kernel(name=name, **hot)
        def bwd(
            x: wp.array(dtype=wp.vec3),
            box: wp.array(dtype=wp.vec3),
            table: wp.array(dtype=vecF),
            grad_out: wp.array(dtype=vecF),
            lv_scale: wp.array(dtype=wp.float32),
            lv_res: wp.array(dtype=wp.int32),
            lv_size: wp.array(dtype=wp.int32),
            lv_off: wp.array(dtype=wp.int32),
            lv_dense: wp.array(dtype=wp.int32),
            n_levels: int,
            n_points: int,
            row: int,
            dydu: wp.array(dtype=vecF),
            grad_table: wp.array(dtype=vecF),
            gu_part: wp.array(dtype=wp.vec3),
        ):
            # grad_table[row_c] += w_c * grad_out[p, l] (8 row reductions per point and level, x
            # pairs merged where possible); gu_part[g * P + p] = sum over the group's levels of
            # grad_out[p, l] . dydu[l, :, p], dydu
            # either loaded (stored by the forward) or recomputed from the table rows (regather). All
            # streaming loads (grad_out, dydu) of the group are issued first: the reductions are
            # volatile asm, which loads do not move across.
            i = wp.tid()
            g = i // n_points
            p = i - g * n_points
            gos = matLF()
            d = wp.vec3()
            for j in range(wp.static(LPT)):
                l = g * wp.static(LPT) + j
                if l < n_levels:
                    go = ld(grad_out, p * row + l)
                    gos[j] = go
                    if wp.static(stored_u):
                        b = l * 3 * n_points + p
                        d += wp.vec3(wp.dot(go, ld(dydu, b)), wp.dot(go, ld(dydu, b + n_points)),
                                     wp.dot(go, ld(dydu, b + 2 * n_points)))
            if wp.static(need_table or regather):
                u = normalize(x[p], box[0], box[1])
                for j in range(wp.static(LPT)):
                    l = g * wp.static(LPT) + j
                    if l < n_levels:
                        go = gos[j]
                        s = lv_scale[l]
                        rows, f = level_rows(u, s, lv_res[l], lv_size[l], lv_off[l], lv_dense[l])
                        fx = f[0]
                        fy = f[1]
                        fz = f[2]
                        gx = 1.0 - fx
                        gy = 1.0 - fy
                        gz = 1.0 - fz
                        w00 = gy * gz
                        w10 = fy * gz
                        w01 = gy * fz
                        w11 = fy * fz
                        if wp.static(regather):
                            # the forward's dy/du (same function, so the same bits)
                            t0, t1 = ld_pair(table, rows[0], rows[1])
                            t2, t3 = ld_pair(table, rows[2], rows[3])
                            t4, t5 = ld_pair(table, rows[4], rows[5])
                            t6, t7 = ld_pair(table, rows[6], rows[7])
                            ax, ay, az = level_dydu(t0, t1, t2, t3, t4, t5, t6, t7, fx, fy, fz, s)
                            d += wp.vec3(wp.dot(go, ax), wp.dot(go, ay), wp.dot(go, az))
                        if wp.static(need_table and agg):
                            red_cell(grad_table, rows, vec8f(gx * w00, fx * w00, gx * w10, fx * w10,
                                                             gx * w01, fx * w01, gx * w11, fx * w11), go)
                        if wp.static(need_table and not agg):
                            red_pair(grad_table, rows[0], (gx * w00) * go, rows[1], (fx * w00) * go)
                            red_pair(grad_table, rows[2], (gx * w10) * go, rows[3], (fx * w10) * go)
                            red_pair(grad_table, rows[4], (gx * w01) * go, rows[5], (fx * w01) * go)
                            red_pair(grad_table, rows[6], (gx * w11) * go, rows[7], (fx * w11) * go)
            if wp.static(need_u):
                gu_part[i] = d

        return bwd

    @wp.kernel(name="hashgrid_reduce_dx", **kopt)
    def reduce_chain(
        x: wp.array(dtype=wp.vec3),
        box: wp.array(dtype=wp.vec3),
        parts: wp.array(dtype=wp.vec3),
        n_parts: int,
        n_points: int,
        grad_x: wp.array(dtype=wp.vec3),
    ):
        # grad_x[p] = chain(sum_k parts[k * P + p]) (fixed order: deterministic)
        p = wp.tid()
        acc = wp.vec3()
        for k in range(n_parts):
            acc += parts[k * n_points + p]
        grad_x[p] = chain(x[p], box[0], box[1], acc)

    @wp.kernel(name="hashgrid_bwd2", **kopt)
    def bwd2(
        x: wp.array(dtype=wp.vec3),
        box: wp.array(dtype=wp.vec3),
        table: wp.array(dtype=vecF),
        grad_out: wp.array(dtype=vecF),
        gg_x: wp.array(dtype=wp.vec3),
        gg_table: wp.array(dtype=vecF),
        has_gg_x: int,
        has_gg_table: int,
        lv_scale: wp.array(dtype=wp.float32),
        lv_res: wp.array(dtype=wp.int32),
        lv_size: wp.array(dtype=wp.int32),
        lv_off: wp.array(dtype=wp.int32),
        lv_dense: wp.array(dtype=wp.int32),
        n_levels: int,
        n_points: int,
        row: int,
        dgo_row: int,
        need_go: int,
        need_table: int,
        need_x: int,
        d_go: wp.array(dtype=vecF),
        d_table: wp.array(dtype=vecF),
        d_u_lv: wp.array(dtype=wp.vec3),
    ):
        # Backward of (grad_u, grad_table) = B(grad_out, u, table) given upstream (gg_u, gg_table),
        # gg_u = chain(gg_x) (the normalisation is affine per axis with a constant mask):
        #   d_go    = sum_c (gg_u . dw_c/du) table_c + sum_c w_c gg_table_c
        #   d_table = sum_p (gg_u . dw_c/du) grad_out        (scattered to corner c)
        #   d_u_j   = sum_c (grad_out . table_c) sum_k gg_u_k d2w_c/du_k du_j
        #           + sum_c (grad_out . gg_table_c) dw_c/du_j
        # one thread per (level l, point p), l slow; d_u_lv[l * P + p] (chain applied after the sum)
        i = wp.tid()
        l = i // n_points
        p = i - l * n_points
        s = lv_scale[l]
        res = lv_res[l]
        size = lv_size[l]
        off = lv_off[l]
        dense = lv_dense[l]
        xp = x[p]
        lo = box[0]
        ext = box[1]
        rows, f = level_rows(normalize(xp, lo, ext), s, res, size, off, dense)
        fx = f[0]
        fy = f[1]
        fz = f[2]
        g = ld(grad_out, p * row + l)
        v = wp.vec3()
        if has_gg_x != 0:
            v = chain(xp, lo, ext, gg_x[p]) * s  # direction in fractional-cell coordinates
        dgo = vecF()
        du = wp.vec3()
        for c in range(8):
            bx = c & 1
            by = (c >> 1) & 1
            bz = (c >> 2) & 1
            wx = 1.0 - fx
            sx = -1.0
            if bx == 1:
                wx = fx
                sx = 1.0
            wy = 1.0 - fy
            sy = -1.0
            if by == 1:
                wy = fy
                sy = 1.0
            wz = 1.0 - fz
            sz = -1.0
            if bz == 1:
                wz = fz
                sz = 1.0
            idx = rows[c]
            dw = wp.vec3(sx * wy * wz, wx * sy * wz, wx * wy * sz)  # d w_c / d frac
            jv = wp.dot(dw, v)
            t = ld(table, idx)
            if need_go != 0:
                dgo += jv * t
                if has_gg_table != 0:
                    dgo += (wx * (wy * wz)) * ld(gg_table, idx)
            if need_table != 0 and has_gg_x != 0:
                red(d_table, idx, jv * g)
            if need_x != 0:
                gt = wp.dot(g, t)
                hxy = sx * sy * wz
                hxz = sx * wy * sz
                hyz = wx * sy * sz
                hv = wp.vec3(v[1] * hxy + v[2] * hxz, v[0] * hxy + v[2] * hyz, v[0] * hxz + v[1] * hyz)
                du += gt * hv
                if has_gg_table != 0:
                    du += wp.dot(g, ld(gg_table, idx)) * dw
        if need_go != 0:
            st(d_go, p * dgo_row + l, dgo)
        if need_x != 0:
            d_u_lv[i] = du * s

    k = _Kernels()
    k.vecF, k.lpt, k.key = vecF, lpt, mod
    k.fwd = {False: Kernel(make_fwd(False)), True: Kernel(make_fwd(True))}
    k.bwd = {(t, u, r): Kernel(make_bwd(t, u, r))
             for t, u, r in ((True, True, False), (True, False, False), (False, True, False),
                             (True, True, True), (False, True, True))}
    k.bwd2 = Kernel(bwd2)
    k.reduce = Kernel(reduce_chain)
    return k
