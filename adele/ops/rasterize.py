"""Warp triangle rasterizer with an nvdiffrast.torch-compatible interface.

Conventions (see docs/conventions.md): ``pos`` is OpenGL-style homogeneous clip space (x, y, z, w), w = camera
depth; pixel (row i, column j) samples NDC ``((2j+1)/W - 1, (2i+1)/H - 1)``, so row 0 is at y_ndc = -1 (the top
of adele's images) and the output needs no flip.

``rasterize(ctx, pos, tri, resolution, ranges=None, grad_db=False, cull=0) -> (rast, rast_db)`` (``cull``: optional
back-face culling, see :func:`rasterize`)

- ``pos``: float32 ``[B, V, 4]`` (instanced mode, every minibatch item draws all of ``tri``) or ``[V, 4]`` with
  ``ranges`` (range mode). ``tri``: int32 ``[T, 3]``. ``ranges``: int32 ``[B, 2]`` (first triangle, count), any device.
- ``rast``: float32 ``[B, H, W, 4]`` = (u, v, z/w, triangle_id + 1); zeros where no triangle is visible. (u, v) are
  perspective-correct barycentric weights of the triangle's vertices 0 and 1 (vertex 2 gets 1 - u - v), clamped
  to u, v >= 0, u + v <= 1 as nvdiffrast does; z/w is the NDC depth clamped to [-1, 1]. triangle_id is the index
  into ``tri`` (global index in range mode), stored as a float (exact below 2**24 triangles).
- ``rast_db``: float32 ``[B, H, W, 4]`` = (du/dX, du/dY, dv/dX, dv/dY), derivatives of the perspective-correct
  barycentrics w.r.t. pixel coordinates X (columns) and Y (rows); always computed. Gradients flow back through it
  to ``pos`` only when ``grad_db=True``.

Algorithm (all deterministic, no float atomics in the forward pass; 4 launches):

0. ``_prep``, per vertex (and image): clip-plane outcodes and projection to pixel coordinates, shared by the ~6
   triangles around each vertex (16 bytes per vertex: x_pix, y_pix, z/w, code); on CUDA the same launch clears
   the z-buffer.
1. ``_raster_tris``, one thread per (image, triangle): trivial frustum rejection (outcodes), then, in the common
   case, the *fixed-point path*: vertices are snapped to 1/256 pixel and the three edge functions are evaluated
   exactly in integers, so triangles that share an edge cover every pixel on it exactly once (top-left tie rule,
   equivalent to sampling at centre + (d, d^2) for an infinitesimal d). A triangle whose vertex box is below
   128 px on both axes is drawn here with exact 32-bit edge functions, walking the lines of its pixel box along
   the box's shorter axis; each line's covered span comes from the three edge equations (float bounds widened
   to whole pixels, then every candidate pixel tested exactly), so the cost is ~ lines + covered pixels rather
   than the box area (meshes of long slivers have boxes ~20x their area). Everything else is appended to a
   queue: triangles with a vertex at w <= 0 or outside a +-2**21 pixel guard band, larger boxes, and (on CUDA)
   triangles whose estimated cost (lines + covered pixels) exceeds ``big_triangle_pixels``, so that one big
   triangle does not hold up the 31 other lanes of its warp.
2. ``_raster_queue``: ``queue_threads`` threads share each queued triangle. Fixed-point triangles are walked as
   (row, 64-pixel segment) spans with exact int64 edge functions. The *homogeneous path* (any vertex with w <= 0,
   or outside the guard band) tests each pixel of the box with 2D-homogeneous edge functions (Olano & Greer) in
   float64, no clipping needed: a pixel is covered when all three homogeneous barycentrics are >= 0, which also
   rejects the part of the plane behind the camera; the box comes from clipping the triangle against the
   near/far planes. Shared edges of two homogeneous-path triangles use bitwise-identical edge functions
   (computed in canonical vertex order), so they are watertight too, except where rounding makes the three
   edges of a vertex disagree; an edge shared between one fixed-point and one homogeneous triangle (only next
   to vertices at/behind the camera plane) is not guaranteed watertight.
   In both kernels pixels with z/w outside [-1, 1] are discarded (near/far clipping as in OpenGL) and covered
   pixels ``atomic_min`` a 64-bit key ``(depth << 32) | triangle_id`` into a z-buffer, where depth is z/w (a
   float64 plane through the unsnapped vertices) mapped monotonically onto uint32: the nearest surface wins,
   exact ties go to the lower triangle id, and the result depends neither on thread order nor on which path
   drew a triangle. An early depth test skips the atomic when the key is not below the value read (the buffer
   only decreases, so this is exact); with deep overdraw most fragments end there.
3. ``_resolve``, per pixel: the winning triangle's perspective-correct (u, v), z/w and their pixel derivatives
   are computed from unsnapped float32 clip coordinates with the pixel-centred formula
   a_k = cross2(q_i, q_j), q = (x - x_pix w, y - y_pix w) (no division by w, valid for any w sign).

Backward (``grad_rast[..., 0:2]`` and, with ``grad_db``, ``grad_rast_db``): each covered pixel with a nonzero
incoming gradient differentiates the pixel-centred formula exactly (no epsilon, float64) w.r.t. the clip x, y, w of
the three vertices; one thread takes a run of ``bwd_run`` pixels of a row, sums the values of consecutive pixels
of the same triangle and ``atomic_add``s the 9 sums into ``grad_pos`` (float atomics: on CUDA the summation order, hence the
last bits, can vary between runs; CPU launches are serial and deterministic). As in nvdiffrast, z/w
(``rast[..., 2]``) and the triangle id carry no gradient, and the clamping of (u, v) is ignored by the gradient.
Coverage changes (silhouette gradients) come from :func:`adele.ops.antialias.antialias`.

Empty meshes (T = 0) give an all-zero ``rast`` and zero gradients. Scratch per call: the z-buffer (8 bytes per
pixel), projected vertices (16 bytes per vertex and image) and the queue (4 bytes per (image, triangle) pair, so it
cannot overflow; untouched unless triangles are queued). On CPU these are kept per thread and reused across calls
(fresh multi-megabyte allocations cost page faults); on CUDA they come from torch's caching allocator.

Kernels: :mod:`adele.ops._rasterize_forward` (steps 0-3) and :mod:`adele.ops._rasterize_backward`. Launches go
through :class:`adele.ops._launch.Kernel` (a Warp launch recorded once, replayed with raw array descriptors on
torch's current stream): the host cost per launch is a fraction of ``wp.launch`` with ``wp.from_torch`` views,
which matters for small workloads. The tuning constants (``big_triangle_pixels``, ``queue_groups``,
``queue_threads``, ``span_min``, ``early_z``, ``prep_clears``, ``bwd_run``) are per device type, in
:data:`adele.ops.tuning.RASTERIZE`; ``benchmarks/bench_raster.py --set`` overrides them.
"""

from __future__ import annotations

import torch

from . import tuning
from ._launch import Kernel, workspace
from ._rasterize_backward import _raster_bwd, _raster_bwd_db
from ._rasterize_forward import _prep, _raster_queue, _raster_tris, _resolve
from ._wp import check

__all__ = ["rasterize", "RasterizeContext", "RasterizeCudaContext", "RasterizeGLContext"]

SUBPIXEL = 256  # 8 sub-pixel bits for the fixed-point path
GUARD_PIXELS = float(2**21)  # projected |coordinate| limit of the fixed-point path (keeps int64 exact)
EMPTY_KEY = 0xFFFFFFFFFFFFFFFF
MAX_TRIANGLES = 2**24 - 2  # ids are stored as float32 (tri_id + 1 must be exact)

_FORCE_HOMOGENEOUS = False  # testing hook: send every triangle through the homogeneous (float64) path


class RasterizeContext:
    """Stand-in for nvdiffrast's ``RasterizeCudaContext`` / ``RasterizeGLContext``: accepted and ignored."""

    def __init__(self, device=None, **kwargs):
        self.device = device


RasterizeCudaContext = RasterizeContext
RasterizeGLContext = RasterizeContext


# --------------------------------------------------------------------------------------------------------------
# Wrappers


_DUMMY_RANGES: dict = {}


def _dummy_ranges(dev: torch.device) -> torch.Tensor:
    """A [1, 2] int32 placeholder for the ``ranges`` kernel argument in instanced mode (allocated once)."""
    t = _DUMMY_RANGES.get(dev)
    if t is None:
        t = _DUMMY_RANGES[dev] = torch.zeros((1, 2), dtype=torch.int32, device=dev)
    return t


def _parse_inputs(pos, tri, resolution, ranges):
    pos = check("pos", pos, dtype=torch.float32, ndim=(2, 3))
    if pos.shape[-1] != 4:
        raise ValueError(f"pos: expected shape [B,V,4] or [V,4], got {list(pos.shape)}")
    tri = check("tri", tri, dtype=torch.int32, shape=(None, 3), device=pos.device)
    if len(resolution) != 2:
        raise ValueError(f"resolution: expected (height, width), got {resolution!r}")
    H, W = int(resolution[0]), int(resolution[1])
    if H <= 0 or W <= 0:
        raise ValueError(f"resolution: expected positive (height, width), got {resolution!r}")
    T = tri.shape[0]
    if T > MAX_TRIANGLES:
        raise ValueError(f"tri: at most {MAX_TRIANGLES} triangles are supported (ids are stored as float32), got {T}")
    if pos.dim() == 3:
        B, V = pos.shape[0], pos.shape[1]
        rng = None  # instanced: every image draws triangles [0, T)
        vstride = V
        tmax = T
    else:
        if ranges is None:
            raise ValueError("ranges: required in range mode (pos of shape [V,4]); pass an int32 [B,2] tensor")
        ranges = check("ranges", ranges, dtype=torch.int32, shape=(None, 2), contiguous=False)
        r = ranges.detach().to("cpu")
        B, V = r.shape[0], pos.shape[0]
        start, count = r[:, 0], r[:, 1]
        if B == 0:
            raise ValueError("ranges: expected at least one range")
        if (start < 0).any() or (count < 0).any() or ((start + count) > T).any():
            raise ValueError(f"ranges: every (start, count) must satisfy 0 <= start, 0 <= count, start+count <= {T}")
        rng = r.contiguous().to(pos.device)
        vstride = 0
        tmax = int(count.max())
    if B * tmax >= 2**31:
        raise ValueError(f"rasterize: {B} images x {tmax} triangles exceed 2**31 (image, triangle) pairs")
    return pos, tri, H, W, B, V, T, rng, vstride, tmax


_K_PREP = Kernel(_prep)
_K_TRIS = Kernel(_raster_tris)
_K_QUEUE = Kernel(_raster_queue)
_K_RESOLVE = Kernel(_resolve)
_K_BWD = Kernel(_raster_bwd)
_K_BWD_DB = Kernel(_raster_bwd_db)


def _rasterize_fwd(pos, tri, H, W, B, V, T, rng, vstride, tmax, cull=0):
    dev = pos.device
    rast = torch.empty((B, H, W, 4), dtype=torch.float32, device=dev)
    rast_db = torch.empty((B, H, W, 4), dtype=torch.float32, device=dev)
    if T == 0 or tmax == 0 or V == 0:
        rast.zero_()
        rast_db.zero_()
        return rast, rast_db
    kind = dev.type
    npix = B * H * W
    nv = pos.numel() // 4
    zbuf = workspace("zbuf", (npix,), torch.int64, dev)
    vproj = workspace("vproj", (nv, 4), torch.float32, dev)
    queue = workspace("queue", (B * tmax,), torch.int32, dev)
    qcount = workspace("qcount", (1,), torch.int32, dev)
    ranges = rng if rng is not None else _dummy_ranges(dev)
    inst_T = T if rng is None else -1
    tune = tuning.RASTERIZE[kind]
    clear = tune["prep_clears"]
    if not clear:
        zbuf.fill_(-1)  # EMPTY_KEY (all bits set)
    _K_PREP(nv + (npix if clear else 0), [pos, nv, H, W, int(_FORCE_HOMOGENEOUS), vproj, zbuf, qcount], dev)
    big = tune["big_triangle_pixels"]
    _K_TRIS(
        (B, tmax),
        [pos, int(cull), vproj, tri, ranges, inst_T, vstride, V, H, W, tmax, int(big) if big else 0, tune["span_min"], tune["early_z"],
         zbuf, queue, qcount],
        dev,
    )
    groups, threads = tune["queue_groups"], tune["queue_threads"]
    _K_QUEUE(
        groups * threads,
        [pos, vproj, tri, ranges, inst_T, vstride, H, W, tmax, zbuf, queue, qcount, groups, threads],
        dev,
    )
    _K_RESOLVE((B, H, W), [zbuf, pos, tri, vstride, H, W, rast, rast_db], dev)
    return rast, rast_db


class _RasterizeFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, pos, tri, H, W, B, V, T, rng, vstride, tmax, grad_db, cull):
        rast, rast_db = _rasterize_fwd(pos, tri, H, W, B, V, T, rng, vstride, tmax, cull)
        ctx.save_for_backward(pos, tri, rast)
        ctx.meta = (H, W, B, vstride, grad_db)
        ctx.set_materialize_grads(False)  # backward takes None for outputs without a gradient
        if not grad_db:
            ctx.mark_non_differentiable(rast_db)
        return rast, rast_db

    @staticmethod
    def backward(ctx, grad_rast, grad_db):
        pos, tri, rast = ctx.saved_tensors
        H, W, B, vstride, use_db = ctx.meta
        if not ctx.needs_input_grad[0]:
            return (None,) * 12
        grad_pos = torch.zeros_like(pos)
        use_db = bool(use_db and grad_db is not None)
        if tri.shape[0] == 0 or (grad_rast is None and not use_db):
            return (grad_pos,) + (None,) * 11
        if grad_rast is None:
            grad_rast = torch.zeros_like(rast)
        grad_rast = grad_rast.contiguous()
        gdb = grad_db.contiguous() if use_db else grad_rast
        run = tuning.RASTERIZE[pos.device.type]["bwd_run"]
        (_K_BWD_DB if use_db else _K_BWD)(
            (B, H, (W + run - 1) // run), [rast, grad_rast, gdb, pos, tri, vstride, H, W, run, grad_pos], pos.device
        )
        return (grad_pos,) + (None,) * 11


def rasterize(glctx, pos, tri, resolution, ranges=None, grad_db=False, cull=0):
    """Rasterize triangles (nvdiffrast.torch.rasterize-compatible). See the module docstring.

    Args:
        glctx: ignored (any object or None; nvdiffrast contexts are accepted for drop-in use).
        pos: float32 clip-space positions, ``[B, V, 4]`` (instanced) or ``[V, 4]`` (range mode), see
            docs/conventions.md (x_ndc = 2u/W - 1, y_ndc = 2v/H - 1, w = camera depth).
        tri: int32 ``[T, 3]`` vertex indices, same device as ``pos``. Both windings are drawn.
        resolution: ``(height, width)``.
        ranges: int32 ``[B, 2]`` (start, count) into ``tri``, range mode only.
        grad_db: propagate gradients of ``rast_db`` to ``pos``.
        cull: 0 draws both windings (nvdiffrast); +1 / -1 skips triangles whose orientation -- the sign of
            det[(x, y, w) of the clip vertices], i.e. of the signed area in NDC / pixel coordinates when every
            w > 0 -- is positive / negative. For a closed surface seen from outside, back faces never win the
            depth test, so culling them saves their work and leaves the image unchanged (up to exact depth ties
            at silhouettes). Under docs/conventions.md, faces wound outward that face the camera have
            negative orientation: outward-wound meshes cull with +1 (``render.cull_backfaces``).

    Returns:
        ``(rast, rast_db)``, both float32 ``[B, H, W, 4]`` on ``pos``'s device.
    """
    del glctx
    if cull not in (-1, 0, 1):
        raise ValueError(f"cull: expected -1, 0 or 1, got {cull!r}")
    pos, tri, H, W, B, V, T, rng, vstride, tmax = _parse_inputs(pos, tri, resolution, ranges)
    return _RasterizeFn.apply(pos, tri, H, W, B, V, T, rng, vstride, tmax, bool(grad_db), int(cull))

