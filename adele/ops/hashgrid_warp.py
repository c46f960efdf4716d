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

- one thread per (level group, point), ``lpt`` consecutive levels per group (:data:`adele.ops.tuning.HASHGRID`,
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
  one aligned 16-byte block, added with one ``red.global.add.v4.f32`` (``tuning.HASHGRID[dev]["pair"]``
  bit 1; bit 2 also gathers such pairs with one 16-byte load in the forward, predicated, off by
  default);
- coherent points (offset samples: a pixel's samples adjacent and nearly coincident) make a warp's lanes
  scatter into the same rows; ``tuning.HASHGRID["cuda"]["agg"]`` (default on) sums the contributions of lanes with
  the same 8 corner rows by warp shuffles first and lets one lane scatter them (:func:`adele.ops._hashgrid_kernels._red_cell_snippet`;
  H100, 2^20 offset-sample-like points, fwd+bwd 3.44 -> 1.95 ms; uniform random points unchanged);
- F = 2, ``lpt >= 2``: the forward stores a point's features two levels at a time (one 16-byte store
  where aligned, :func:`adele.ops._hashgrid_kernels._level_pair_store`; ``tuning.HASHGRID[dev]["rowpair"]``, default on for CUDA): a warp's
  lanes are points a feature row apart, so every lane's store is its own partial L2 sector write;
- static kernel variants: the forward computes and stores ``dy_dx`` only when ``x`` needs a
  gradient, the backward skips the table or ``x`` part when not needed; no grid-stride loop;
- launches replay cached ``wp.Launch`` objects whose arguments are replaced by descriptors made
  from the tensors (:class:`adele.ops._launch.Kernel`): no ``wp.array`` and no generic ``wp.launch`` per call.

The kernels are generated in :mod:`adele.ops._hashgrid_kernels`; this module holds the host side (level
tables, variant choice, launches, the autograd functions).

Where the time goes (H100, 2^20 uniform random points, 16 levels x 2 features, T = 2^19; Nsight
Compute): the forward (0.84 ms) runs at 96% and the backward (1.31 ms) at 94% of the
L2 cache's peak throughput. The forward's L2 traffic is the table gathers (~5 sectors per point and
level: the four x-pairs, three in four of them within one 32-byte sector), the backward's the reductions
(~6 per point and level: one per x-pair in one 16-byte block, two otherwise). A 2^14 table, with
every level resident in L2, is only 4% faster, and L1/L2 cache-policy hints changed nothing, so
these kernels are bound by the number of L2 operations, which the row layout and float32 fix.
Visiting the points in Z order cuts the coarse levels' operations (kernels 2.19 -> 1.84 ms for
pre-sorted points) but sorting inside the op cost more than it saved (a net loss measured on an H200).

``tuning.HASHGRID[dev]["vec"] = False`` falls back to Warp's element-wise row code. The native row snippets
are plain C++ except the sm_90 reductions (element-wise atomics on CPU and older GPUs), so the CPU
tests run the same index / pairing logic as CUDA.

Autograd:

- forward: no atomics (deterministic). When ``x`` needs a gradient the forward also writes
  ``d features / d u`` ([L, 3, P, F] float32, 24 bytes per point and level for F = 2; tcnn's
  ``dy_dx``), saved for the backward; without it nothing extra is computed or stored. With
  ``tuning.HASHGRID[dev]["regather"]`` it is not stored either: the backward gathers the corner rows again
  and recomputes it with the same operations (same bits, less memory, more table reads).
- backward (one kernel + one small reduction kernel): d/d table with float atomics (summation
  order, and therefore the last bits of the table gradient, may vary run to run on CUDA); d/dx =
  per-point contraction of ``grad_output`` with the saved (or recomputed) ``dy/du`` within each level group, then
  the groups summed in fixed order and the normalisation chain rule applied (deterministic).
- CPU: a Warp CPU launch runs serially on one core, so every launch here can be split by levels over
  :func:`adele.ops._launch.cpu_launch_threads` threads (``ADELE_CPU_LAUNCH_THREADS``, default 1: opt-in,
  see there) (:func:`_level_chunks`: contiguous ranges of
  about equally many levels; problems under :data:`adele.ops.tuning.HASHGRID_CPU_SPLIT_MIN` point-levels stay in one launch).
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
(``fuse_fp=False``) so that ``u * scale + 0.5`` is rounded exactly like the torch back end and both pick
the same cell. Index arithmetic is int32: ``P * L * 3 < 2^31`` is required (about 44M points for 16
levels; larger batches raise).
"""

import functools

import torch

from . import tuning
from ._hashgrid_kernels import _INT32_MAX, SUPPORTED_F, _Kernels, _kernels
from ._launch import Kernel, array_desc, cpu_launch_threads, run_parallel
from ._wp import check

__all__ = ["hashgrid_encode_warp", "WarpLevels", "SUPPORTED_F", "xyz_tail", "warp_module_name"]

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
    """Kernels of the current :data:`adele.ops.tuning.HASHGRID` of the tensors' device (vector row accesses only when
    every row is aligned). ``tensors[0]`` must not be None."""
    return _variant_of(F, tensors[0].device.type, _aligned(*tensors))


def warp_module_name(F: int, device_type: str) -> str:
    """Name of the Warp module that :func:`hashgrid_encode_warp` launches for ``F`` features per level
    on a ``device_type`` ("cpu" | "cuda") tensor with aligned rows (what torch allocates), under the
    current :data:`adele.ops.tuning.HASHGRID`. Defines the kernels (codegen is lazy; nothing is compiled), so the module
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
    grid on a 2-core CPU)."""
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
            ``tuning.HASHGRID[device]["regather"]``.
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
