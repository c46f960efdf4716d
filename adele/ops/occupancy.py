"""Warp kernels for the volumetric (NeuS) branch: occupancy-grid storage/update helpers, ray/ROI
intersection and the constant-step ray-marching sampler with packed output.

Coordinate conventions: world space as in docs/conventions.md (rays ``X = o + t d`` with ``t`` the
distance along the *unit* direction ``d``; the region of interest (ROI) is the ball of radius 0.6 at
the origin, or an axis-aligned cube).

Occupancy grid layout (shared by every kernel here and by :mod:`adele.ops.reference.occupancy`):

- The grid covers the axis-aligned box ``[lo, lo + res * cell]`` with ``res^3`` cubic cells.
- Cell ``(i, j, k)`` (``i`` along x) has flat index ``(i * res + j) * res + k``.
- ``bits`` is an int32 tensor of ``ceil(res^3 / 32)`` words, read as uint32: cell ``c`` is occupied when
  bit ``c & 31`` of word ``c >> 5`` is set (bit-packed binary grid, 1 bit per cell).
- A point is looked up in the cell ``floor((x - lo) / cell)`` (clamped to the grid); points outside the
  box are empty.

Ray marching (:func:`march_rays`), per ray ``r``:

1. ``[t_a, t_b]`` = (ROI ∩ grid box ∩ ``[near, far]``) along the ray.
2. Lattice of intervals ``[t_a + (k + u_r) dt, t_a + (k + 1 + u_r) dt]``, ``k = 0, 1, ...`` with the
   per-ray jitter ``u_r`` in [0, 1) (0 without jitter); only intervals that lie *entirely* inside
   ``[t_a, t_b]`` are considered, so every interval (hence every sample) is inside the convex ROI.
3. An interval is kept when the cell containing its midpoint is occupied; at most ``max_samples``
   intervals are kept per ray (the first ones along the ray).
4. Output is packed ray after ray (ascending ray index, ascending ``t`` within a ray): ``ray_idx``,
   ``t`` (interval midpoint) and ``dt`` (interval length), with ``ray_start`` = exclusive prefix sum
   (``wp.utils.array_scan``) of ``ray_count``. Two passes (count, emit) run the same marching code,
   so the result is deterministic and identical on CPU and CUDA up to float rounding.

All kernels are forward-only (no adjoints): nothing here is differentiable; gradients of the NeuS branch
flow through the torch compositing in :mod:`adele.render.neus` at the sample positions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..device import PendingInt
from ._launch import Kernel, launch_ctx
from ._wp import check, to_wp, wp

wp.set_module_options({"enable_backward": False})

ROI_BALL = 0
ROI_CUBE = 1
MAX_SAMPLES_DEFAULT = 1280

_BIG = 1.0e30


# ----------------------------------------------------------------------------------------------
# Device functions
# ----------------------------------------------------------------------------------------------


@wp.func
def ray_box(o: wp.vec3, d: wp.vec3, lo: wp.vec3, hi: wp.vec3) -> wp.vec2:
    """Slab test; returns (t_enter, t_exit), empty when t_enter > t_exit."""
    t0 = float(-_BIG)
    t1 = float(_BIG)
    for a in range(3):
        if wp.abs(d[a]) < 1.0e-20:
            if o[a] < lo[a] or o[a] > hi[a]:
                t0 = float(_BIG)
                t1 = float(-_BIG)
        else:
            inv = 1.0 / d[a]
            ta = (lo[a] - o[a]) * inv
            tb = (hi[a] - o[a]) * inv
            t0 = wp.max(t0, wp.min(ta, tb))
            t1 = wp.min(t1, wp.max(ta, tb))
    return wp.vec2(t0, t1)


@wp.func
def ray_ball(o: wp.vec3, d: wp.vec3, c: wp.vec3, radius: float) -> wp.vec2:
    """Ray/sphere intersection interval (t_enter, t_exit); empty when t_enter > t_exit."""
    oc = o - c
    a = wp.dot(d, d)
    b = wp.dot(oc, d)
    cc = wp.dot(oc, oc) - radius * radius
    disc = b * b - a * cc
    res = wp.vec2(float(_BIG), float(-_BIG))
    if disc >= 0.0 and a > 0.0:
        s = wp.sqrt(disc)
        res = wp.vec2((-b - s) / a, (-b + s) / a)
    return res


@wp.func
def roi_interval(
    o: wp.vec3,
    d: wp.vec3,
    roi_kind: int,
    roi_center: wp.vec3,
    roi_radius: float,
    grid_lo: wp.vec3,
    grid_hi: wp.vec3,
    near: float,
    far: float,
) -> wp.vec2:
    """(t_a, t_b) of ROI ∩ grid box ∩ [near, far] along the ray."""
    tb = ray_box(o, d, grid_lo, grid_hi)
    t0 = wp.max(tb[0], near)
    t1 = wp.min(tb[1], far)
    if roi_kind == 0:
        ts = ray_ball(o, d, roi_center, roi_radius)
        t0 = wp.max(t0, ts[0])
        t1 = wp.min(t1, ts[1])
    return wp.vec2(t0, t1)


@wp.func
def cell_index(x: wp.vec3, lo: wp.vec3, inv_cell: float, res: int) -> int:
    """Flat cell index of point x, or -1 outside the grid box."""
    fx = (x[0] - lo[0]) * inv_cell
    fy = (x[1] - lo[1]) * inv_cell
    fz = (x[2] - lo[2]) * inv_cell
    fr = float(res)
    out = int(-1)
    if fx >= 0.0 and fy >= 0.0 and fz >= 0.0 and fx <= fr and fy <= fr and fz <= fr:
        i = wp.min(int(wp.floor(fx)), res - 1)
        j = wp.min(int(wp.floor(fy)), res - 1)
        k = wp.min(int(wp.floor(fz)), res - 1)
        out = (i * res + j) * res + k
    return out


@wp.func
def bit_is_set(bits: wp.array(dtype=wp.uint32), c: int) -> bool:
    w = bits[c >> 5]
    return ((w >> wp.uint32(c & 31)) & wp.uint32(1)) != wp.uint32(0)


# ----------------------------------------------------------------------------------------------
# Kernels
# ----------------------------------------------------------------------------------------------


@wp.kernel
def _march_kernel(
    rays_o: wp.array(dtype=wp.vec3),
    rays_d: wp.array(dtype=wp.vec3),
    jitter: wp.array(dtype=float),
    use_jitter: int,
    bits: wp.array(dtype=wp.uint32),
    use_grid: int,
    res: int,
    grid_lo: wp.vec3,
    grid_hi: wp.vec3,
    inv_cell: float,
    roi_kind: int,
    roi_center: wp.vec3,
    roi_radius: float,
    near: float,
    far: float,
    step: float,
    max_samples: int,
    emit: int,
    counts: wp.array(dtype=int),
    offsets: wp.array(dtype=int),
    out_ray: wp.array(dtype=int),
    out_t: wp.array(dtype=float),
    out_dt: wp.array(dtype=float),
):
    r = wp.tid()
    o = rays_o[r]
    d = rays_d[r]
    iv = roi_interval(o, d, roi_kind, roi_center, roi_radius, grid_lo, grid_hi, near, far)
    ta = iv[0]
    tb = iv[1]
    n = int(0)
    base = int(0)
    if emit != 0:
        base = offsets[r]
    if tb > ta:
        u = float(0.0)
        if use_jitter != 0:
            u = jitter[r]
        t0 = ta + u * step
        k = int(0)
        while n < max_samples:
            a = t0 + float(k) * step
            b = a + step
            if b > tb:
                break
            tm = a + 0.5 * step
            keep = bool(True)
            if use_grid != 0:
                c = cell_index(o + tm * d, grid_lo, inv_cell, res)
                if c < 0:
                    keep = False
                else:
                    keep = bit_is_set(bits, c)
            if keep:
                if emit != 0:
                    out_ray[base + n] = r
                    out_t[base + n] = tm
                    out_dt[base + n] = step
                n += 1
            k += 1
    if emit == 0:
        counts[r] = n


@wp.kernel
def _roi_interval_kernel(
    rays_o: wp.array(dtype=wp.vec3),
    rays_d: wp.array(dtype=wp.vec3),
    roi_kind: int,
    roi_center: wp.vec3,
    roi_radius: float,
    grid_lo: wp.vec3,
    grid_hi: wp.vec3,
    near: float,
    far: float,
    out: wp.array(dtype=wp.vec2),
):
    r = wp.tid()
    out[r] = roi_interval(rays_o[r], rays_d[r], roi_kind, roi_center, roi_radius, grid_lo, grid_hi, near, far)


@wp.kernel
def _cells_to_points_kernel(
    cells: wp.array(dtype=int),
    u: wp.array(dtype=wp.vec3),
    res: int,
    grid_lo: wp.vec3,
    cell: float,
    out: wp.array(dtype=wp.vec3),
):
    n = wp.tid()
    c = cells[n]
    k = c % res
    j = (c // res) % res
    i = c // (res * res)
    uu = u[n]
    out[n] = grid_lo + cell * wp.vec3(float(i) + uu[0], float(j) + uu[1], float(k) + uu[2])


@wp.kernel
def _mark_cells_kernel(cells: wp.array(dtype=int), flag: wp.array(dtype=wp.uint8)):
    n = wp.tid()
    flag[cells[n]] = wp.uint8(1)


@wp.kernel
def _decay_marked_kernel(flag: wp.array(dtype=wp.uint8), occs: wp.array(dtype=float), decay: float):
    c = wp.tid()
    if flag[c] != wp.uint8(0):
        occs[c] = occs[c] * decay


@wp.kernel
def _scatter_max_kernel(cells: wp.array(dtype=int), values: wp.array(dtype=float), occs: wp.array(dtype=float)):
    # float atomic max: order independent, hence deterministic
    n = wp.tid()
    wp.atomic_max(occs, cells[n], values[n])


@wp.kernel
def _binarize_kernel(occs: wp.array(dtype=float), thre: float, num_cells: int, bits: wp.array(dtype=wp.uint32)):
    w = wp.tid()
    word = wp.uint32(0)
    for b in range(32):
        c = w * 32 + b
        if c < num_cells:
            if occs[c] > thre:
                word = word | (wp.uint32(1) << wp.uint32(b))
    bits[w] = word


@wp.kernel
def _unpack_kernel(bits: wp.array(dtype=wp.uint32), out: wp.array(dtype=wp.uint8)):
    c = wp.tid()
    out[c] = wp.uint8(0)
    if bit_is_set(bits, c):
        out[c] = wp.uint8(1)


@wp.kernel
def _query_kernel(
    x: wp.array(dtype=wp.vec3),
    bits: wp.array(dtype=wp.uint32),
    res: int,
    grid_lo: wp.vec3,
    inv_cell: float,
    out: wp.array(dtype=wp.uint8),
):
    n = wp.tid()
    c = cell_index(x[n], grid_lo, inv_cell, res)
    out[n] = wp.uint8(0)
    if c >= 0:
        if bit_is_set(bits, c):
            out[n] = wp.uint8(1)


_K_MARCH = Kernel(_march_kernel)
_K_ROI = Kernel(_roi_interval_kernel)
_K_CELLS = Kernel(_cells_to_points_kernel)
_K_MARK = Kernel(_mark_cells_kernel)
_K_DECAY = Kernel(_decay_marked_kernel)
_K_SCATTER_MAX = Kernel(_scatter_max_kernel)
_K_BINARIZE = Kernel(_binarize_kernel)
_K_UNPACK = Kernel(_unpack_kernel)
_K_QUERY = Kernel(_query_kernel)


# ----------------------------------------------------------------------------------------------
# Python wrappers
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class GridSpec:
    """Geometry of an occupancy grid and its ROI (see module docstring).

    ``lo``: grid box corner (world, float tuple of 3); ``res``: cells per axis; ``cell``: cell edge length;
    ``roi_kind``: ``ROI_BALL`` (ball ``roi_center``/``roi_radius``) or ``ROI_CUBE`` (the grid box itself).
    """

    lo: tuple
    res: int
    cell: float
    roi_kind: int = ROI_BALL
    roi_center: tuple = (0.0, 0.0, 0.0)
    roi_radius: float = 0.6

    @property
    def hi(self) -> tuple:
        return tuple(float(a) + self.res * self.cell for a in self.lo)

    @property
    def num_cells(self) -> int:
        return self.res**3

    @property
    def num_words(self) -> int:
        return (self.res**3 + 31) // 32

    @staticmethod
    def around_roi(roi_radius: float = 0.6, res: int = 128, roi_kind: int = ROI_BALL, center=(0.0, 0.0, 0.0)):
        """Grid over the cube ``center ± roi_radius`` (the bounding cube of the ROI ball)."""
        lo = tuple(float(c) - roi_radius for c in center)
        return GridSpec(lo, int(res), 2.0 * roi_radius / res, int(roi_kind), tuple(float(c) for c in center), float(roi_radius))


def _vec3(v) -> "wp.vec3":
    return wp.vec3(float(v[0]), float(v[1]), float(v[2]))


def _check_rays(rays_o, rays_d):
    check("rays_o", rays_o, dtype=torch.float32, shape=(None, 3))
    check("rays_d", rays_d, dtype=torch.float32, shape=(rays_o.shape[0], 3), device=rays_o.device)


def _check_bits(bits, spec: GridSpec, device):
    check("bits", bits, dtype=torch.int32, shape=(spec.num_words,), device=device)


def roi_intervals(rays_o: torch.Tensor, rays_d: torch.Tensor, spec: GridSpec, near: float = 0.0, far: float = 1e10):
    """Per-ray (t_a, t_b) of ROI ∩ grid box ∩ [near, far]: float32 [R,2]; empty rays have t_a >= t_b.

    rays_o, rays_d: float32 [R,3] world space (docs/conventions.md), d unit length.
    """
    _check_rays(rays_o, rays_d)
    R = rays_o.shape[0]
    out = torch.empty(R, 2, dtype=torch.float32, device=rays_o.device)
    if R == 0:
        return out
    _K_ROI(R, [rays_o, rays_d, int(spec.roi_kind), _vec3(spec.roi_center), float(spec.roi_radius), _vec3(spec.lo),
               _vec3(spec.hi), float(near), float(far), out], rays_o.device)
    return out


@dataclass
class PackedSamples:
    """Packed ray samples (ray after ray, ascending t).

    ray_idx: int32 [S] ray of each sample; t: float32 [S] interval midpoint (distance along the unit ray);
    dt: float32 [S] interval length; ray_start: int32 [R] index of each ray's first sample (exclusive
    prefix sum of ray_count); ray_count: int32 [R] samples per ray (<= max_samples).
    """

    ray_idx: torch.Tensor
    t: torch.Tensor
    dt: torch.Tensor
    ray_start: torch.Tensor
    ray_count: torch.Tensor

    @property
    def num_samples(self) -> int:
        return int(self.t.shape[0])

    @property
    def num_rays(self) -> int:
        return int(self.ray_count.shape[0])


def march_rays(
    rays_o: torch.Tensor,
    rays_d: torch.Tensor,
    spec: GridSpec,
    bits: torch.Tensor | None,
    step: float,
    near: float = 0.0,
    far: float = 1e10,
    max_samples: int = MAX_SAMPLES_DEFAULT,
    jitter: torch.Tensor | None = None,
) -> PackedSamples:
    """Constant-step ray marching through the occupancy grid (see module docstring for the rules):
    ``march_rays_start(...).finish()``.

    Args:
        rays_o, rays_d: float32 [R,3] world-space origins and unit directions (docs/conventions.md).
        spec: grid/ROI geometry (:class:`GridSpec`).
        bits: int32 [ceil(res^3/32)] bit-packed occupancy, or None to treat every cell as occupied.
        step: interval length dt (> 0), same for every sample.
        near, far: clip of the ray parameter t.
        max_samples: cap on samples per ray (paper: 1280).
        jitter: optional float32 [R] per-ray offsets in [0, 1) (fraction of a step) for stratified
            training; None = no offset. The output is a deterministic function of the inputs.
    Returns:
        :class:`PackedSamples` on the rays' device.
    """
    return march_rays_start(rays_o, rays_d, spec, bits, step, near, far, max_samples, jitter).finish()


class MarchStart:
    """The first pass of :func:`march_rays` (the per-ray sample counts and their exclusive scan) queued, with
    the total queued for a host read (:class:`adele.device.PendingInt`); :meth:`finish` reads it -- waiting
    only for this pass, not for work queued after it -- and emits the samples. The rays, jitter and
    occupancy bits must not change in between (the second pass marches them again)."""

    def __init__(self, dev, R, counts, offsets, common=None, total=None):
        self.dev, self.R, self.counts, self.offsets = dev, R, counts, offsets
        self._common, self._total = common, total  # the first pass's arguments (tensors kept alive) and total

    def finish(self) -> PackedSamples:
        dev, counts, offsets = self.dev, self.counts, self.offsets
        if self.R == 0:
            e = torch.zeros(0, dtype=torch.float32, device=dev)
            return PackedSamples(torch.zeros(0, dtype=torch.int32, device=dev), e, e.clone(), offsets, counts)
        total = self._total.value()  # the one device->host read
        ray_idx = torch.empty(total, dtype=torch.int32, device=dev)
        t = torch.empty(total, dtype=torch.float32, device=dev)
        dt = torch.empty(total, dtype=torch.float32, device=dev)
        if total > 0:
            _K_MARCH(self.R, self._common + [1, counts, offsets, ray_idx, t, dt], dev)
        return PackedSamples(ray_idx, t, dt, offsets, counts)


def march_rays_start(rays_o, rays_d, spec: GridSpec, bits, step: float, near: float = 0.0, far: float = 1e10,
                     max_samples: int = MAX_SAMPLES_DEFAULT, jitter=None) -> MarchStart:
    """:func:`march_rays` up to its host read (arguments as there); no host sync."""
    _check_rays(rays_o, rays_d)
    dev = rays_o.device
    if not (step > 0.0 and math.isfinite(step)):
        raise ValueError(f"step: expected a finite positive step size, got {step}")
    if int(max_samples) < 1:
        raise ValueError(f"max_samples: expected >= 1, got {max_samples}")
    if bits is not None:
        _check_bits(bits, spec, dev)
    if jitter is not None:
        check("jitter", jitter, dtype=torch.float32, shape=(rays_o.shape[0],), device=dev)
    R = rays_o.shape[0]
    counts = torch.zeros(R, dtype=torch.int32, device=dev)
    offsets = torch.zeros(R, dtype=torch.int32, device=dev)
    dummy_i = torch.zeros(1, dtype=torch.int32, device=dev)
    dummy_f = torch.zeros(1, dtype=torch.float32, device=dev)
    if R == 0:
        return MarchStart(dev, 0, counts, offsets)
    common = [
        rays_o, rays_d, jitter if jitter is not None else dummy_f, int(jitter is not None),
        bits if bits is not None else dummy_i, int(bits is not None), int(spec.res), _vec3(spec.lo), _vec3(spec.hi),
        float(1.0 / spec.cell), int(spec.roi_kind), _vec3(spec.roi_center), float(spec.roi_radius), float(near),
        float(far), float(step), int(max_samples),
    ]
    _K_MARCH(R, common + [0, counts, offsets, dummy_i, dummy_f, dummy_f], dev)
    with launch_ctx(rays_o):
        wp.utils.array_scan(to_wp(counts), to_wp(offsets), inclusive=False)
    return MarchStart(dev, R, counts, offsets, common, PendingInt(offsets[-1] + counts[-1]))


def cells_to_points(cells: torch.Tensor, u: torch.Tensor, spec: GridSpec) -> torch.Tensor:
    """World points ``lo + cell * (ijk(c) + u)`` for flat cell indices ``cells`` (int32 [N]) and offsets
    ``u`` (float32 [N,3] in [0,1)). Returns float32 [N,3] (docs/conventions.md world space)."""
    check("cells", cells, dtype=torch.int32, ndim=1)
    check("u", u, dtype=torch.float32, shape=(cells.shape[0], 3), device=cells.device)
    out = torch.empty(cells.shape[0], 3, dtype=torch.float32, device=cells.device)
    if cells.shape[0] == 0:
        return out
    _K_CELLS(cells.shape[0], [cells, u, int(spec.res), _vec3(spec.lo), float(spec.cell), out], cells.device)
    return out


def ema_update(occs: torch.Tensor, cells: torch.Tensor, values: torch.Tensor, decay: float) -> None:
    """In place: for every distinct cell c in ``cells``: ``occs[c] = max(occs[c] * decay, max of values at c)``
    (nerfacc-style EMA; duplicate cells are reduced by max, deterministically).

    occs: float32 [num_cells]; cells: int32 [N]; values: float32 [N]."""
    check("occs", occs, dtype=torch.float32, ndim=1)
    check("cells", cells, dtype=torch.int32, ndim=1, device=occs.device)
    check("values", values, dtype=torch.float32, shape=(cells.shape[0],), device=occs.device)
    if cells.shape[0] == 0:
        return
    dev = occs.device
    flag = torch.zeros(occs.shape[0], dtype=torch.uint8, device=dev)
    _K_MARK(cells.shape[0], [cells, flag], dev)
    _K_DECAY(occs.shape[0], [flag, occs, float(decay)], dev)
    _K_SCATTER_MAX(cells.shape[0], [cells, values, occs], dev)


def pack_bits(occs: torch.Tensor, thre: float, spec: GridSpec, bits: torch.Tensor | None = None) -> torch.Tensor:
    """Bit-pack ``occs > thre`` into int32 [ceil(num_cells/32)] words (bit c&31 of word c>>5)."""
    check("occs", occs, dtype=torch.float32, shape=(spec.num_cells,))
    if bits is None:
        bits = torch.empty(spec.num_words, dtype=torch.int32, device=occs.device)
    _check_bits(bits, spec, occs.device)
    _K_BINARIZE(spec.num_words, [occs, float(thre), int(spec.num_cells), bits], occs.device)
    return bits


def unpack_bits(bits: torch.Tensor, spec: GridSpec) -> torch.Tensor:
    """Bool [res,res,res] occupancy (index [i,j,k], i along x) from the bit-packed words."""
    _check_bits(bits, spec, bits.device)
    out = torch.empty(spec.num_cells, dtype=torch.uint8, device=bits.device)
    _K_UNPACK(spec.num_cells, [bits, out], bits.device)
    return out.view(spec.res, spec.res, spec.res).bool()


def query_occupancy(x: torch.Tensor, bits: torch.Tensor, spec: GridSpec) -> torch.Tensor:
    """Bool [N]: is the cell containing world point x (float32 [N,3]) occupied (False outside the grid)."""
    check("x", x, dtype=torch.float32, shape=(None, 3))
    _check_bits(bits, spec, x.device)
    out = torch.empty(x.shape[0], dtype=torch.uint8, device=x.device)
    if x.shape[0] == 0:
        return out.bool()
    _K_QUERY(x.shape[0], [x, bits, int(spec.res), _vec3(spec.lo), float(1.0 / spec.cell), out], x.device)
    return out.bool()
