"""Warp fast path of the multi-resolution hash grid encoding (tiny-cuda-nn semantics).

The numerics (level scales, dense/hash indexing, uint32 spatial hash, trilinear weights) are
identical to the pure-torch back end in :mod:`adele.model.hashgrid`, which documents them; the
kernels here only receive the per-level tables that module computes. World coordinates follow
docs/conventions.md; the kernels map them to the unit cube themselves (fused normalisation, bit
identical to :meth:`adele.model.hashgrid.HashGrid.normalize`): with ``box = [lo, hi - lo]``
(float32 [2,3]), ``v = (x - lo) / (hi - lo)`` (IEEE float32 subtract and divide), ``u = clamp(v, 0,
1)``, and the chain rule ``d/dx = [0 <= v <= 1] * (d/du) / (hi - lo)`` (torch's clamp and div
backward). Passing already normalised points with ``box = [0, 1]`` is the identity.

Public entry point: :func:`hashgrid_encode_warp` ``(x [P,3] float32, table [N,F] float32, levels,
box=None) -> features [P, L*F] float32`` (level ``l``, channel ``f`` at column ``l*F + f``, as tcnn).
With ``xyz=(centre, scale)`` it returns ``[features, (x - centre) / scale, zeros]`` ([P, L*F +
xyz_tail(F)], the SDF network's input) from one buffer. The kernels address feature rows as ``p * row +
l`` (``row`` in F-vectors), so the forward can write into a wider matrix and the backward reads an output
gradient that is a column slice of a wider one (e.g. of that concatenated input) without a copy.

GPU design (2^20 points, 16 levels: the table gathers of the forward and the table atomics of the
backward dominate -- the previous kernels spent 1.6 ms and 3.4 ms of 6.2 ms there on an H100 --
so the kernels minimise and localise those):

- one thread per (level group, point), ``lpt`` consecutive levels per group (:data:`CONFIG`,
  default 4 on CUDA, 1 on CPU), the *group as the slow index* of a 1-D launch: the threads
  resident at any time work on the same few levels, so the rows they gather / scatter (4 MB per
  hashed level for F = 2 float32) stay in L2, and the 32 threads of a warp handle 32 consecutive
  points (coalesced ``x`` loads, ``dy_dx`` stores / loads);
- a table row is moved with one 8-byte (F = 2) or 16-byte (F = 4, 8) access; on sm_90+ the
  gradient scatter uses vector reductions (``red.global.add.v2.f32`` / ``.v4.f32``: one L2 atomic
  per row instead of F);
- per level, the 8 corner rows are computed branch-free, then the 8 gathers are issued together
  (no branch or store between them: 8 loads in flight per thread), then the arithmetic;
- F = 2: the two x-neighbour corners of a cell are scattered as a pair. The hash's x prime
  is 1 and dense rows are x-major, so about half of the pairs are the two rows ``{2k, 2k+1}`` of
  one aligned 16-byte block, added with one ``red.global.add.v4.f32`` (``CONFIG[dev]["pair"]``
  bit 1; bit 2 also gathers such pairs with one 16-byte load in the forward, predicated, off by
  default);
- coherent points (offset samples: a pixel's samples adjacent and nearly coincident) make a warp's lanes
  scatter into the same rows; ``CONFIG["cuda"]["agg"]`` (default on) sums the contributions of lanes with
  the same 8 corner rows by warp shuffles first and lets one lane scatter them (:func:`_red_cell_snippet`;
  H100, 2^20 offset-sample-like points, fwd+bwd 3.44 -> 1.95 ms; uniform random points unchanged);
- F = 2, ``lpt >= 2``: the forward stores a point's features two levels at a time (one 16-byte store
  where aligned, :func:`_level_pair_store`; ``CONFIG[dev]["rowpair"]``, default on for CUDA): a warp's
  lanes are points a feature row apart, so every lane's store is its own partial L2 sector write;
- static kernel variants: the forward computes and stores ``dy_dx`` only when ``x`` needs a
  gradient, the backward skips the table or ``x`` part when not needed; no grid-stride loop;
- CUDA launches replay cached ``wp.Launch`` objects whose arguments are replaced by descriptors made
  from the tensors (:func:`_launch_cuda`): no ``wp.array`` and no generic ``wp.launch`` per call.

Where the time goes (H100, 2^20 uniform random points, 16 levels x 2 features, T = 2^19; Nsight
Compute, twenty-first round): the forward (0.84 ms) runs at 96% and the backward (1.31 ms) at 94% of the
L2 cache's peak throughput. The forward's L2 traffic is the table gathers (~5 sectors per point and
level: the four x-pairs, three in four of them within one 32-byte sector), the backward's the reductions
(~6 per point and level: one per x-pair in one 16-byte block, two otherwise). A 2^14 table, with
every level resident in L2, is only 4% faster, and L1/L2 cache-policy hints changed nothing, so
these kernels are bound by the number of L2 operations, which the row layout and float32 fix.
Visiting the points in Z order cuts the coarse levels' operations (kernels 2.19 -> 1.84 ms for
pre-sorted points) but sorting inside the op cost more than it saved (a net loss measured on an H200).

``CONFIG[dev]["vec"] = False`` falls back to Warp's element-wise row code. The native row snippets
are plain C++ except the sm_90 reductions (element-wise atomics on CPU and older GPUs), so the CPU
tests run the same index / pairing logic as CUDA.

Autograd:

- forward: no atomics (deterministic). When ``x`` needs a gradient the forward also writes
  ``d features / d u`` ([L, 3, P, F] float32, 24 bytes per point and level for F = 2; tcnn's
  ``dy_dx``), saved for the backward; without it nothing extra is computed or stored. With
  ``CONFIG[dev]["regather"]`` it is not stored either: the backward gathers the corner rows again
  and recomputes it with the same operations (same bits, less memory, more table reads).
- backward (one kernel + one small reduction kernel): d/d table with float atomics (summation
  order, and therefore the last bits of the table gradient, may vary run to run on CUDA); d/dx =
  per-point contraction of ``grad_output`` with the saved (or recomputed) ``dy/du`` within each level group, then
  the groups summed in fixed order and the normalisation chain rule applied (deterministic).
- CPU: a Warp CPU launch runs serially on one core, so every launch here can be split by levels over
  :func:`adele.ops._wp.cpu_launch_threads` threads (``ADELE_CPU_LAUNCH_THREADS``, default 1: opt-in,
  see there) (:func:`_level_chunks`: contiguous ranges of
  about equally many levels; problems under ``_CPU_SPLIT_MIN`` point-levels stay in one launch).
  Each level owns its feature columns, its ``dy_dx`` block and its table rows, so the parts write
  disjoint memory (the table "atomics" are plain adds on CPU) and every value is summed in the same
  order as in one launch: the results are bit-identical for any thread count.
- double backward (``create_graph=True``, e.g. eikonal loss on analytic normals): the backward is
  itself an autograd Function whose backward is a hand-written kernel giving the exact second-order
  terms w.r.t. ``grad_output``, ``table`` (atomics again) and ``x`` (the mixed second derivatives of
  the trilinear weights; the normalisation is affine with a piecewise-constant mask, so it only
  scales). Third-order derivatives are not supported (raises).

Trilinear weights are formed as ``w_x * (w_y * w_z)``, bit-identical to the torch back end's
``(w_z * w_y) * w_x``. Kernels are compiled per variant (F in {1, 2, 4, 8}, ``lpt``, ``vec``,
``pair``, ``maxreg``, CPU/CUDA; one Warp module each, built on first use) with FMA contraction disabled
(``fuse_fp=False``) so that ``u * scale + 0.5`` rounds exactly like the torch back end and both pick
the same cell. Index arithmetic is int32: ``P * L * 3 < 2^31`` is required (about 44M points for 16
levels; larger batches raise).
"""

import functools

import torch

from . import tuning
from ._launch import Kernel, array_desc, cpu_launch_threads, run_parallel
from ._wp import check, wp

__all__ = ["hashgrid_encode_warp", "WarpLevels", "SUPPORTED_F", "xyz_tail", "warp_module_name"]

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
    each run's contributions are summed by a segmented suffix sum (5 shuffle rounds; lane i adds lane
    i + k's partial sum while that is inside its run) and only the run's first lane issues the 8 row
    reductions (x pairs merged as :func:`_row_ops`' ``red_pair`` with ``pair`` bit 1). A warp without a
    repeated cell skips the sums (one uniform branch). Equal rows, not equal cells, define a run, so a
    hash collision cannot mis-add. The products ``w[c] * go[f]`` round as the element-wise path's; only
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
    L2 sector write: pairing levels halves them (``CONFIG["rowpair"]``; H100, 2^20 random points: the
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


class WarpLevels:
    """Per-level tables for the kernels: int32/float32 tensors [L] on one device.

    Built by :class:`adele.model.hashgrid.HashGrid` (``scale`` float32, ``res``/``size``/``offset``/
    ``dense`` int32); ``n_entries`` is the table row count. The launch descriptors of the tables are made
    once per level range (:meth:`descs`)."""

    __slots__ = ("scale", "res", "size", "offset", "dense", "n_entries", "_descs", "checked")

    def __init__(self, scale, res, size, offset, dense, n_entries: int):
        self.scale, self.res, self.size, self.offset, self.dense = scale, res, size, offset, dense
        self.n_entries = int(n_entries)
        self._descs = {}
        self.checked = None  # the device on which _check_inputs last validated the five tables

    @property
    def n_levels(self) -> int:
        return int(self.scale.shape[0])

    def descs(self, l0: int = 0, l1: int | None = None) -> list:
        """Array descriptors (:func:`adele.ops._launch.array_desc`) of the five tables' levels ``l0 .. l1 - 1``
        (default all), as launch arguments; they point into the tables, which this object keeps alive."""
        key = (l0, self.n_levels if l1 is None else l1)
        d = self._descs.get(key)
        if d is None:
            d = self._descs[key] = [array_desc(t[key[0]:key[1]])
                                    for t in (self.scale, self.res, self.size, self.offset, self.dense)]
        return d


def _check_inputs(x: torch.Tensor, table: torch.Tensor, levels: WarpLevels, box: torch.Tensor):
    check("x", x, dtype=torch.float32, shape=(None, 3))
    check("table", table, dtype=torch.float32, ndim=2, device=x.device)
    check("box", box, dtype=torch.float32, shape=(2, 3), device=x.device)
    if table.shape[0] != levels.n_entries:
        raise ValueError(f"table: expected {levels.n_entries} rows, got {table.shape[0]}")
    F = table.shape[1]
    if F not in SUPPORTED_F:
        raise ValueError(f"table: n_features_per_level must be one of {SUPPORTED_F}, got {F}")
    if levels.checked != x.device:  # the tables never change after construction: checked once per device
        for name in ("scale", "res", "size", "offset", "dense"):
            t = getattr(levels, name)
            check(f"levels.{name}", t, dtype=torch.float32 if name == "scale" else torch.int32,
                  shape=(levels.n_levels,), device=x.device)
        levels.checked = x.device
    if x.shape[0] * levels.n_levels * 3 > _INT32_MAX:
        raise ValueError(f"x: at most {_INT32_MAX // (3 * levels.n_levels)} points per call with "
                         f"{levels.n_levels} levels (int32 indexing), got {x.shape[0]}; split the batch")
    return F


def _aligned(*tensors) -> bool:
    return all(t is None or t.data_ptr() % 16 == 0 for t in tensors)


def _config(t: torch.Tensor) -> dict:
    return tuning.HASHGRID["cuda" if t.device.type == "cuda" else "cpu"]


def _variant_of(F: int, device_type: str, aligned: bool) -> _Kernels:
    c = tuning.HASHGRID["cuda" if device_type == "cuda" else "cpu"]
    vec = bool(c["vec"]) and F > 1 and aligned
    return _kernels(F, int(c["lpt"]), vec, int(c["pair"]) if vec and F == 2 else 0, int(c["maxreg"]),
                    bool(c.get("agg")) and vec, bool(c.get("rowpair")))


def _variant(F: int, *tensors) -> _Kernels:
    """Kernels of the current :data:`CONFIG` of the tensors' device (vector row accesses only when
    every row is aligned). ``tensors[0]`` must not be None."""
    return _variant_of(F, tensors[0].device.type, _aligned(*tensors))


def warp_module_name(F: int, device_type: str) -> str:
    """Name of the Warp module that :func:`hashgrid_encode_warp` launches for ``F`` features per level
    on a ``device_type`` ("cpu" | "cuda") tensor with aligned rows (what torch allocates), under the
    current :data:`CONFIG`. Defines the kernels (codegen is lazy; nothing is compiled), so the module
    can be compiled ahead of the first launch (:mod:`adele.train.kernel_preload`)."""
    return _variant_of(F, device_type, True).key


def _rows(t: torch.Tensor, F: int):
    """``(flat, row)``: a [P, L*F] float32 tensor as one contiguous [M, F] span of its storage plus its
    row stride ``row`` in F-vectors, so kernels index row ``p``, level ``l`` at ``p * row + l`` -- a column
    slice of a wider matrix (e.g. the hash features inside the SDF input) is read in place. Tensors whose
    rows are not F-aligned with unit column stride are copied first (then ``row = L``)."""
    P, W = t.shape
    if P and not (t.stride(1) == 1 and t.stride(0) >= W and t.stride(0) % F == 0):
        t = t.contiguous()
    if P <= 1 or t.is_contiguous():
        return t.reshape(-1, F), W // F
    span = (P - 1) * t.stride(0) + W
    return torch.as_strided(t, (span // F, F), (F, 1)), t.stride(0) // F


def _rows_aligned(grad_out: torch.Tensor, F: int, L: int):
    """:func:`_rows` of an output gradient, copied when its base is not aligned to one F-row load (the
    kernels load a gradient row with one 4F-byte access, at most 16 bytes; 16-byte alignment of the
    other arrays is checked by :func:`_variant`)."""
    go, row = _rows(grad_out, F)
    if go.data_ptr() % min(16, 4 * F):
        go, row = grad_out.clone(memory_format=torch.contiguous_format).view(-1, F), L
    return go, row


def _level_chunks(levels: WarpLevels, lpt: int, P: int, device: torch.device) -> list:
    """``[(l0, l1), ...]``: the level ranges of the launches that make one logical launch over ``P``
    points -- one range on CUDA; on the CPU up to :func:`cpu_launch_threads` contiguous ranges of whole
    ``lpt``-level groups, as equal as the group count allows (a CPU level costs about the same whether
    dense or hashed: 1.9-2.4 ms per 30k random points for every level of the paper's 16-level, 2^19
    grid on the development VM)."""
    L = levels.n_levels
    groups = -(-L // lpt)
    n = 1 if device.type == "cuda" else min(cpu_launch_threads(), groups, (P * L) // tuning.HASHGRID_CPU_SPLIT_MIN)
    if n <= 1:
        return [(0, L)]
    cuts = [groups * k // n for k in range(n + 1)]
    return [(a * lpt, min(b * lpt, L)) for a, b in zip(cuts, cuts[1:])]


def _launch_levels(x: torch.Tensor, kernel: Kernel, key: str, chunks: list, dim_of, inputs_of) -> None:
    """Launch ``kernel`` once per level range of ``chunks`` (``dim_of(l0, l1)`` threads, arguments
    ``inputs_of(l0, l1)``) on ``x``'s device with the block size of :data:`adele.ops.tuning.HASHGRID`: on
    CUDA one launch on torch's stream, on the CPU the parts concurrently (:func:`run_parallel`)."""
    dev, bd = x.device, _config(x)["block_dim"]
    if dev.type == "cuda":
        for a, b in chunks:
            kernel(dim_of(a, b), inputs_of(a, b), dev, bd)
        return
    # key per kernel: its first launch (module load, launch recording) runs alone
    run_parallel([functools.partial(kernel, dim_of(a, b), inputs_of(a, b), dev, bd) for a, b in chunks],
                 key=(key, kernel.key))


def _launch_fwd(x, box, table, levels, need_dydu: bool, width: int | None = None):
    """(features [P, L, F], dydu [L, 3, P, F] or None). With ``width`` (a multiple of F, >= L*F) the
    features are written into the first L*F columns of a new [P, width] tensor (returned as is; the
    other columns are left uninitialised for the caller)."""
    F = table.shape[1]
    P, L = x.shape[0], levels.n_levels
    if width is None:
        out, row = torch.empty((P, L, F), dtype=torch.float32, device=x.device), L
    else:
        out, row = torch.empty((P, width), dtype=torch.float32, device=x.device), width // F
    dydu = torch.empty((L, 3, P, F), dtype=torch.float32, device=x.device) if need_dydu else None
    if P > 0:
        K = _variant(F, table, out, dydu)
        fixed = [x, box, table]
        out_f = out.view(-1, F)  # row p, level l at p * row + l: a level range is a suffix view
        dy_f = None if dydu is None else dydu.view(-1, F)  # [L, 3, P] rows: level l from l * 3P
        _launch_levels(
            x, K.fwd[bool(need_dydu)], K.key, _level_chunks(levels, K.lpt, P, x.device),
            lambda l0, l1: -(-(l1 - l0) // K.lpt) * P,
            lambda l0, l1: [*fixed, *levels.descs(l0, l1), l1 - l0, P, row, out_f[l0:],
                            None if dy_f is None else dy_f[l0 * 3 * P:]])
    return out, dydu


def _launch_bwd(x, box, table, grad_out, levels, dydu, need_x: bool, need_table: bool):
    """(grad_x [P,3] or None, grad_table [N,F] or None) from the forward's ``dydu`` (None: d/dx is
    recomputed from the table rows, the ``regather`` variant). ``grad_out`` [P, L*F] may be a column
    slice of a wider matrix (:func:`_rows`)."""
    F = table.shape[1]
    P, L = x.shape[0], levels.n_levels
    dev = x.device
    grad_table = torch.zeros_like(table) if need_table else None
    grad_x = torch.empty((P, 3), dtype=torch.float32, device=dev) if need_x else None
    if P == 0 or not (need_x or need_table):
        return grad_x, grad_table
    go, go_row = _rows_aligned(grad_out, F, L)
    K = _variant(F, table, dydu, grad_table)
    G = -(-L // K.lpt)
    parts = torch.empty((G * P, 3), dtype=torch.float32, device=dev) if need_x else None  # [G, P, 3]
    fixed = [x, box, table]
    dy_f = None if dydu is None else dydu.view(-1, F)
    _launch_levels(
        x, K.bwd[(bool(need_table), bool(need_x), bool(need_x and dydu is None))], K.key,
        _level_chunks(levels, K.lpt, P, dev),
        lambda l0, l1: -(-(l1 - l0) // K.lpt) * P,
        lambda l0, l1: [*fixed, go[l0:], *levels.descs(l0, l1), l1 - l0, P, go_row,
                        None if dy_f is None else dy_f[l0 * 3 * P:], grad_table,  # level ranges: disjoint rows
                        None if parts is None else parts[(l0 // K.lpt) * P:]])
    if need_x:
        _launch_levels(x, K.reduce, K.key, [(0, L)], lambda l0, l1: P,
                       lambda l0, l1: [x, box, parts, G, P, grad_x])
    return grad_x, grad_table


def xyz_tail(F: int) -> int:
    """Columns after the L*F features in :func:`hashgrid_encode_warp`'s ``xyz`` layout: 3 for
    ``(x - centre) / scale`` then zero padding so that rows stay F-aligned (4 for F <= 4, 8 for F = 8)."""
    return 4 if 4 % F == 0 else F


def _backward_xyz(x, box, table, grad_out, levels, dydu, need_x: bool, need_table: bool, lf, scale):
    """:func:`_launch_bwd` of ``grad_out`` [P, L*F], or with ``lf`` (the ``xyz`` layout) of its first ``lf``
    columns (read in place with their row stride, no copy) plus ``grad_out[:, lf:lf+3] / scale``, the
    derivative of the ``(x - centre) / scale`` columns, in ``grad_x``."""
    g_h = grad_out if lf is None else grad_out[:, :lf]
    grad_x, grad_table = _launch_bwd(x, box, table, g_h, levels, dydu, need_x, need_table)
    if lf is not None and grad_x is not None:
        grad_x = grad_x + grad_out[:, lf:lf + 3] / scale
    return grad_x, grad_table


class _HashGridWarpFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, table, levels, box, regather, xyz):
        F = _check_inputs(x, table, levels, box)
        if regather is None:
            regather = _config(x)["regather"]
        LF = levels.n_levels * F
        width = None if xyz is None else LF + xyz_tail(F)
        out, dydu = _launch_fwd(x, box, table, levels, need_dydu=ctx.needs_input_grad[0] and not regather,
                                width=width)
        if xyz is not None:
            # the same float32 operations as the torch path's (x - centre) / scale (docstring)
            out[:, LF:LF + 3] = (x - xyz[0]) / xyz[1]
            out[:, LF + 3:] = 0.0
        ctx.save_for_backward(x, table, box, dydu, *(() if xyz is None else (xyz[1],)))
        ctx.levels, ctx.lf = levels, LF
        return out.view(x.shape[0], LF) if xyz is None else out

    @staticmethod
    def backward(ctx, grad_out):
        x, table, box, dydu, *scale = ctx.saved_tensors
        need_x, need_table = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        grad_out = grad_out.float()
        lf, sc = (ctx.lf, scale[0]) if scale else (None, None)
        if torch.is_grad_enabled():
            # create_graph=True: make the backward itself differentiable (analytic-normal eikonal)
            grad_x, grad_table = _HashGridWarpBwdFn.apply(grad_out, x, table, ctx.levels, box, dydu,
                                                          need_x, need_table, lf, sc)
            return grad_x, grad_table, None, None, None, None
        grad_x, grad_table = _backward_xyz(x, box, table, grad_out, ctx.levels, dydu, need_x, need_table, lf, sc)
        return grad_x, grad_table, None, None, None, None


class _HashGridWarpBwdFn(torch.autograd.Function):
    """(grad_out, x, table) -> (grad_x, grad_table); differentiable once more (see module doc).

    With ``lf`` / ``scale`` (the ``xyz`` layout of :func:`hashgrid_encode_warp`): ``grad_out`` is the
    whole [P, W] gradient, its first ``lf`` columns are the features', columns ``lf:lf+3`` add
    ``/ scale`` to ``grad_x``; the backward returns the [P, W] gradient w.r.t. it in one buffer (no
    differentiable column slicing, whose backward would zero-fill and copy [P, W] tensors)."""

    @staticmethod
    def forward(ctx, grad_out, x, table, levels, box, dydu, need_x, need_table, lf, scale):
        grad_x, grad_table = _backward_xyz(x, box, table, grad_out, levels, dydu, need_x, need_table, lf, scale)
        ctx.save_for_backward(grad_out, x, table, box, *(() if lf is None else (scale,)))
        ctx.levels, ctx.lf = levels, lf
        ctx.need_table = need_table
        return grad_x, grad_table

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, gg_x, gg_table):
        grad_out, x, table, box, *scale = ctx.saved_tensors
        levels, lf = ctx.levels, ctx.lf
        F = table.shape[1]
        P, L = x.shape[0], levels.n_levels
        dev = x.device
        need_go, need_x, need_table = ctx.needs_input_grad[0], ctx.needs_input_grad[1], ctx.needs_input_grad[2]
        none = (None,) * 10
        has_gg_x = gg_x is not None
        has_gg_table = ctx.need_table and gg_table is not None and gg_table.numel() > 0
        if not has_gg_x and not has_gg_table:
            return none
        gg_x_c = gg_x.contiguous().float() if has_gg_x else None
        gg_t_c = gg_table.contiguous().float() if has_gg_table else None
        if gg_t_c is not None and not _aligned(gg_t_c):
            gg_t_c = gg_t_c.clone()
        width = L * F if lf is None else grad_out.shape[1]
        d_go = torch.empty((P, width), dtype=torch.float32, device=dev) if need_go else None
        d_table = torch.zeros_like(table) if need_table else None
        d_x = torch.empty((P, 3), dtype=torch.float32, device=dev) if need_x else None
        d_u_lv = torch.empty((L * P, 3), dtype=torch.float32, device=dev) if need_x else None
        if P > 0:
            go, go_row = _rows_aligned(grad_out if lf is None else grad_out[:, :lf], F, L)
            K = _variant(F, table, gg_t_c, d_go, d_table)
            fixed = [x, box, table]
            gg = [gg_x_c, gg_t_c, int(has_gg_x), int(has_gg_table)]
            d_go_f = None if d_go is None else d_go.view(-1, F)
            d_table_w = d_table
            # one thread per (level, point), level slow: level ranges write disjoint d_go columns,
            # d_table rows and d_u_lv blocks
            _launch_levels(
                x, K.bwd2, K.key, _level_chunks(levels, 1, P, dev), lambda l0, l1: (l1 - l0) * P,
                lambda l0, l1: [*fixed, go[l0:], *gg, *levels.descs(l0, l1), l1 - l0, P,
                                go_row, width // F, int(need_go), int(need_table), int(need_x),
                                None if d_go_f is None else d_go_f[l0:], d_table_w,
                                None if d_u_lv is None else d_u_lv[l0 * P:]])
            if need_x:
                _launch_levels(x, K.reduce, K.key, [(0, L)], lambda l0, l1: P,
                               lambda l0, l1: [x, box, d_u_lv, L, P,
                                               d_x])
        elif need_go:
            d_go.zero_()
        if need_go and lf is not None:  # d/d grad_out of the "+ grad_out[:, lf:lf+3] / scale" term
            if has_gg_x:
                d_go[:, lf:lf + 3] = gg_x_c / scale[0]
            else:
                d_go[:, lf:lf + 3] = 0.0
            d_go[:, lf + 3:] = 0.0
        return d_go, d_x, d_table, None, None, None, None, None, None, None


_UNIT_BOX = {}


def unit_box(device) -> torch.Tensor:
    """float32 [2,3] ``[lo, hi - lo] = [0, 1]`` on ``device`` (identity normalisation), cached."""
    key = str(torch.device(device))
    b = _UNIT_BOX.get(key)
    if b is None:
        b = torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]], dtype=torch.float32, device=device)
        _UNIT_BOX[key] = b
    return b


def hashgrid_encode_warp(x: torch.Tensor, table: torch.Tensor, levels: WarpLevels,
                         box: torch.Tensor | None = None, regather: bool | None = None,
                         xyz: tuple | None = None) -> torch.Tensor:
    """Hash-grid features of points.

    Args:
        x: float32 [P, 3] contiguous points, any device. Without ``box`` they are normalised
            coordinates ``u`` in [0,1]^3 (clamped in-kernel, so values outside get the clamped
            feature and a zero gradient); with ``box`` world points (docs/conventions.md).
        table: float32 [N, F] parameter table (levels concatenated, tcnn layout), same device.
        levels: :class:`WarpLevels` built by :class:`adele.model.hashgrid.HashGrid` on that device.
        box: optional float32 [2, 3] ``[lo, hi - lo]`` of the grid's box (``hi - lo`` computed in
            float32, as :meth:`HashGrid.normalize` does): ``u = clamp((x - lo) / (hi - lo), 0, 1)``
            is fused into the kernels (and its chain rule into the backward).
        regather: when ``x`` needs a gradient, recompute ``dy/du`` in the backward instead of
            storing it ([L,3,P,F] float32) -- same results, less memory, slower backward. None:
            ``CONFIG[device]["regather"]``.
        xyz: optional ``(centre [3], scale [])`` float32 tensors (no gradient): the output gets
            :func:`xyz_tail` more columns, ``(x - centre) / scale`` then zeros, i.e. exactly
            ``cat([features, (x - centre) / scale, zeros], -1)`` written in one buffer (the SDF
            network's input without a concatenation, and its gradient read in place).

    Returns:
        float32 [P, L*F] (with ``xyz``: [P, L*F + xyz_tail(F)]); differentiable w.r.t. ``x`` and
        ``table``, twice (see module doc).
    """
    if box is None:
        box = unit_box(x.device)
    if xyz is not None:
        centre, scale = xyz
        check("xyz centre", centre, dtype=torch.float32, shape=(3,), device=x.device)
        check("xyz scale", scale, dtype=torch.float32, shape=(), device=x.device)
    return _HashGridWarpFn.apply(x, table, levels, box, regather, xyz)
