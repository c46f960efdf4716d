"""NeuS volume rendering, the volumetric branch of ADELE (paper §3.3 "Volumetric Rendering", App. A
"Volumetric Rendering Details"): occupancy grid, constant-step ray marching (Warp,
:mod:`adele.ops.occupancy`), NeuS alpha compositing with cosine annealing, eikonal loss and the dynamic
ray batch. :mod:`adele.render.volumetric` drives it in training (one step, the trainer's branch, a
volumetric-only training loop).

Conventions (docs/conventions.md): world space; rays ``X = o + t d`` with unit ``d``; the SDF is
negative inside; normals are ``grad f / |grad f|`` (outward). The ROI is the ball of radius 0.6 at the
origin (or the cube ``[-r, r]^3``). ``t``/``depth_t`` is the distance along the ray, *not* camera depth;
camera depth is ``depth_t * (d_cam . e_z)`` (pass ``ray_z`` to get it as ``depth``).

Field interface (no dependency on a particular network), ``field`` is one of
  (a) a callable / nn.Module ``field(x [S,3]) -> (sdf [S] or [S,1], feat [S,F])`` (e.g.
      ``adele.model.fields.SDFNetwork``); the gradient is taken by autograd w.r.t. ``x`` (analytic,
      one forward; double backward when training);
  (b) a tuple ``(sdf_fn, grad_fn)`` with ``sdf_fn(x) -> (sdf, feat)`` and
      ``grad_fn(x, create_graph) -> grad [S,3]`` (e.g. ``(net, net.gradient)`` for finite differences);
  (c) an object with ``sdf_grad_feat(x, create_graph) -> (sdf, grad, feat)``.
``color_fn(feat [S,F], view_dir [S,3], normal [S,3]) -> rgb [S,3]`` (normal is unit length).
``inv_s`` is the NeuS inverse standard deviation s = exp(10 * variance): a tensor (0-d or [1]), a float,
or a module/callable returning it (e.g. :class:`VarianceNetwork`).

Typical hybrid-trainer use::

    grid = OccupancyGrid(roi_radius=0.6, resolution=128)
    var = VarianceNetwork(0.3)
    batch = DynamicRayBatch()
    for it in range(...):
        grid.update(net, var, it)                     # no-op unless it % 16 == 0
        rays_o, rays_d, rgb, mask = sample_rays(batch.num_rays)
        out = render_rays(rays_o, rays_d, net, color_net, var, grid, bg_color=bg,
                          cos_anneal_ratio=cos_anneal_ratio(it, anneal_end), jitter=True)
        losses = neus_losses(out, rgb, mask)          # losses["loss"] = 10 L1 + 1 mask + 0.1 eik
        (lambda_vol * losses["loss"]).backward()
        batch.update(out["num_samples"])

or :func:`adele.render.volumetric.volumetric_step` (all of the above in one call) /
:func:`adele.render.volumetric.train_volumetric` (standalone volumetric-only mode, the paper's "w/o
mesh-based rendering" ablation; mesh extraction by marching tets afterwards is the caller's).

Notes
- Occupancy grid: one 128^3 level over the ROI's bounding cube (nerfacc/instant-nsr-pl semantics: EMA
  0.95, threshold min(mean, 0.01), warm-up over all cells, then 1/4 random + 1/4 occupied cells per
  update). The paper's "multiresolution" grid matters for unbounded scenes (nerfacc cascades); samples
  here never leave the ROI, so one level is used.
- Speed options (off by default = instant-nsr-pl behaviour): ``render_rays(early_stop_eps=1e-4)``
  drops samples behind an (estimated) opaque surface after a cheap SDF-only prepass;
  ``OccupancyGrid(cull_interior=True)`` also empties cells deep inside the object. With s ~ 500 they cut
  samples per ray ~7x (bench_neus.py); while s is small (~20, early training) they change little.
- Determinism: sampler, grid update (float atomic max only) and compositing (float64 cumsum,
  segment_reduce, explicit backward) use no order-dependent float atomics; the field's own backward
  (e.g. hash-grid scatter) is outside this module.
"""

from __future__ import annotations

import math
from typing import Callable

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..ops.occupancy import (
    MAX_SAMPLES_DEFAULT,
    ROI_BALL,
    ROI_CUBE,
    GridSpec,
    PackedSamples,
    cells_to_points,
    ema_update,
    march_rays,
    march_rays_start,
    pack_bits,
    query_occupancy,
    unpack_bits,
)
from ..eval.metrics import batch_psnr

__all__ = [
    "VarianceNetwork",
    "OccupancyGrid",
    "DynamicRayBatch",
    "PackedSamples",
    "cos_anneal_ratio",
    "default_step_size",
    "neus_alpha",
    "composite_weights",
    "segment_sum",
    "segment_exclusive_cumsum",
    "render_rays",
    "render_rays_chunked",
    "neus_losses",
    "eikonal_loss",
]


# ----------------------------------------------------------------------------------------------
# Small pieces
# ----------------------------------------------------------------------------------------------


class VarianceNetwork(nn.Module):
    """Learnable NeuS inverse standard deviation: ``forward() -> s = exp(10 * variance)`` (0-d float32
    tensor, clamped to [1e-6, 1e6]). ``init_val`` 0.3 as NeuS / instant-nsr-pl (s = e^3 ~ 20)."""

    def __init__(self, init_val: float = 0.3):
        super().__init__()
        self.variance = nn.Parameter(torch.tensor(float(init_val)))

    def forward(self) -> torch.Tensor:
        return torch.exp(self.variance * 10.0).clamp(1e-6, 1e6)

    @property
    def inv_s(self) -> torch.Tensor:
        return self.forward()


def cos_anneal_ratio(iteration: int, anneal_end: int) -> float:
    """NeuS cosine-annealing ratio ``min(1, iteration / anneal_end)`` (1 when ``anneal_end <= 0``)."""
    if anneal_end <= 0:
        return 1.0
    return float(min(1.0, max(0.0, iteration / anneal_end)))


def default_step_size(roi_radius: float = 0.6, samples_per_ray: int = 1024) -> float:
    """instant-nsr-pl's render step: ``sqrt(3) * 2 * radius / samples_per_ray`` (~0.00203 for r = 0.6)."""
    return math.sqrt(3.0) * 2.0 * roi_radius / samples_per_ray


def _inv_s_tensor(inv_s, device) -> torch.Tensor:
    if isinstance(inv_s, nn.Module) or (callable(inv_s) and not isinstance(inv_s, torch.Tensor)):
        inv_s = inv_s()
    if not isinstance(inv_s, torch.Tensor):
        inv_s = torch.tensor(float(inv_s), device=device)
    inv_s = inv_s.reshape(())
    return inv_s.clamp(1e-6, 1e6)


def _flat_sdf(sdf: torch.Tensor) -> torch.Tensor:
    return sdf.reshape(sdf.shape[0]) if sdf.dim() > 1 else sdf


class _Field:
    """Adapter over the three accepted field forms (module docstring)."""

    def __init__(self, field):
        self.field = field
        if hasattr(field, "sdf_grad_feat"):
            self.kind = "triple"
        elif isinstance(field, (tuple, list)):
            if len(field) != 2:
                raise TypeError("field: a tuple field must be (sdf_fn, grad_fn)")
            self.kind = "pair"
        elif callable(field):
            self.kind = "autograd"
        else:
            raise TypeError(f"field: expected a callable, a (sdf_fn, grad_fn) tuple or an object with sdf_grad_feat, got {type(field).__name__}")

    def sdf(self, x: torch.Tensor) -> torch.Tensor:
        """SDF only, [S] (called under no_grad by the occupancy update and the early-stop prepass)."""
        if self.kind == "triple":
            with torch.enable_grad():
                s = self.field.sdf_grad_feat(x, False)[0]
            return _flat_sdf(s).detach()
        fn = self.field[0] if self.kind == "pair" else self.field
        out = fn(x)
        s = out[0] if isinstance(out, (tuple, list)) else out
        return _flat_sdf(s)

    def full(self, x: torch.Tensor, create_graph: bool):
        """(sdf [S], grad [S,3], feat [S,F]); differentiable w.r.t. field parameters when create_graph."""
        if self.kind == "triple":
            s, g, f = self.field.sdf_grad_feat(x, create_graph)
            return _flat_sdf(s), g, f
        if self.kind == "pair":
            out = self.field[0](x)
            s, f = (out[0], out[1]) if isinstance(out, (tuple, list)) else (out, None)
            return _flat_sdf(s), self.field[1](x, create_graph), f
        with torch.enable_grad():
            xg = x.detach().requires_grad_(True)
            out = self.field(xg)
            s, f = (out[0], out[1]) if isinstance(out, (tuple, list)) else (out, None)
            s = _flat_sdf(s)
            (g,) = torch.autograd.grad(s, xg, torch.ones_like(s), create_graph=create_graph)
        return s, g, f


# ----------------------------------------------------------------------------------------------
# Occupancy grid
# ----------------------------------------------------------------------------------------------


def neus_alpha_isotropic(sdf: torch.Tensor, inv_s: torch.Tensor, step: float) -> torch.Tensor:
    """instant-nsr-pl's occupancy value: NeuS alpha of one step with the sdf at the interval ends
    estimated as ``sdf -/+ step/2`` (i.e. cos = -1)."""
    prev_cdf = torch.sigmoid((sdf + 0.5 * step) * inv_s)
    next_cdf = torch.sigmoid((sdf - 0.5 * step) * inv_s)
    return ((prev_cdf - next_cdf + 1e-5) / (prev_cdf + 1e-5)).clamp(0.0, 1.0)


class OccupancyGrid(nn.Module):
    """Binary occupancy grid over the ROI used to skip empty space (nerfacc / instant-nsr-pl style).

    Args:
        roi_radius: ROI ball radius (or cube half-size) (paper 0.6); the grid covers ``center ± roi_radius``.
        resolution: cells per axis (paper/instant-nsr-pl: 128; use 32-64 for CPU demos).
        roi: ``"ball"`` or ``"cube"``: the region rays are marched in.
        update_every: grid update period in iterations (paper: 16).
        warmup_steps: iterations during which every cell is re-evaluated; afterwards each update
            evaluates ``num_cells // 4`` random cells plus ``num_cells // 4`` random occupied cells.
        ema_decay: ``occ = max(occ * decay, new)`` for the evaluated cells.
        occ_thre: a cell is occupied when ``occ > min(mean(occ), occ_thre)``.
        conservative: shrink |sdf| at the random cell sample by the cell diagonal before taking the NeuS
            alpha, so a cell the (1-Lipschitz) surface passes through is never culled.
        cull_interior: use the alpha of ``|sdf|``, so cells deep inside the object are empty too (a CPU
            speed option; off = instant-nsr-pl, where the interior has alpha ~1 and stays occupied,
            which matters while s is small and the interior is still semi-transparent).
        step_size: step used in the NeuS-alpha estimate (default :func:`default_step_size`).
        eval_chunk: points per SDF call during updates.

    Buffers (saved in ``state_dict``): ``occs`` float32 [res^3] (EMA occupancy values),
    ``bits`` int32 [ceil(res^3/32)] (bit-packed binary grid, layout in :mod:`adele.ops.occupancy`).
    A new grid (``occs`` = 0, every bit set) is fully occupied until its first update, so rendering
    before the first update is correct (just slow).
    """

    def __init__(
        self,
        roi_radius: float = 0.6,
        resolution: int = 128,
        roi: str = "ball",
        center=(0.0, 0.0, 0.0),
        update_every: int = 16,
        warmup_steps: int = 256,
        ema_decay: float = 0.95,
        occ_thre: float = 0.01,
        conservative: bool = True,
        cull_interior: bool = False,
        step_size: float | None = None,
        eval_chunk: int = 1 << 18,
    ):
        super().__init__()
        if roi not in ("ball", "cube"):
            raise ValueError(f"roi: expected 'ball' or 'cube', got {roi!r}")
        if resolution < 1:
            raise ValueError(f"resolution: expected >= 1, got {resolution}")
        self.spec = GridSpec.around_roi(float(roi_radius), int(resolution), ROI_BALL if roi == "ball" else ROI_CUBE, center)
        self.update_every = int(update_every)
        self.warmup_steps = int(warmup_steps)
        self.ema_decay = float(ema_decay)
        self.occ_thre = float(occ_thre)
        self.conservative = bool(conservative)
        self.cull_interior = bool(cull_interior)
        self.step_size = float(step_size) if step_size is not None else default_step_size(roi_radius)
        self.eval_chunk = int(eval_chunk)
        n = self.spec.num_cells
        self.register_buffer("occs", torch.zeros(n, dtype=torch.float32))
        self.register_buffer("bits", torch.full((self.spec.num_words,), -1, dtype=torch.int32))
        self.register_buffer("threshold", torch.tensor(0.0))
        self._last_update = None

    @property
    def resolution(self) -> int:
        return self.spec.res

    @property
    def num_cells(self) -> int:
        return self.spec.num_cells

    def occupied_fraction(self) -> float:
        return float(self.binary().float().mean())

    def binary(self) -> torch.Tensor:
        """Bool [res,res,res] occupancy, index [i,j,k] with i along x."""
        return unpack_bits(self.bits, self.spec)

    def occupied(self, x: torch.Tensor) -> torch.Tensor:
        """Bool [N]: occupancy of the cells containing world points x (float32 [N,3])."""
        return query_occupancy(x.contiguous(), self.bits, self.spec)

    @torch.no_grad()
    def update(self, field, inv_s, iteration: int, step_size: float | None = None, force: bool = False,
               generator: torch.Generator | None = None) -> bool:
        """Update the grid if ``iteration % update_every == 0`` (or ``force``) and it was not already
        updated at this iteration (repeated calls in gradient-accumulation micro-batches are no-ops).
        Returns whether it updated.

        ``field``: any field form of the module docstring, or ``sdf_fn(x) -> sdf | (sdf, feat)``;
        ``inv_s``: NeuS s (tensor/float/module). Random cell samples use ``generator`` (torch RNG).
        """
        if not force and (self.update_every <= 0 or iteration % self.update_every != 0 or iteration == self._last_update):
            return False
        self._last_update = int(iteration)
        dev = self.occs.device
        fe = _Field(field)
        n = self.spec.num_cells
        if iteration < self.warmup_steps:
            cells = torch.arange(n, device=dev, dtype=torch.int64)
        else:
            m = max(n // 4, 1)
            rand_cells = torch.randint(0, n, (m,), device=dev, generator=generator)
            occ_idx = torch.nonzero(self.occs > self.threshold).flatten()
            if occ_idx.numel() > 0:
                pick = torch.randint(0, occ_idx.numel(), (m,), device=dev, generator=generator)
                cells = torch.cat([rand_cells, occ_idx[pick]])
            else:
                cells = rand_cells
        cells = cells.to(torch.int32)
        u = torch.rand(cells.shape[0], 3, device=dev, generator=generator)
        s = _inv_s_tensor(inv_s, dev).detach().float()
        step = float(step_size) if step_size is not None else self.step_size
        margin = math.sqrt(3.0) * self.spec.cell if self.conservative else 0.0
        vals = torch.empty(cells.shape[0], dtype=torch.float32, device=dev)
        for i in range(0, cells.shape[0], self.eval_chunk):
            c = cells[i : i + self.eval_chunk]
            x = cells_to_points(c, u[i : i + self.eval_chunk].contiguous(), self.spec)
            f = fe.sdf(x).float()
            if self.cull_interior:
                f = f.abs()
            if margin > 0:
                f = torch.sign(f) * (f.abs() - margin).clamp_min(0.0)
            vals[i : i + c.shape[0]] = neus_alpha_isotropic(f, s, step)
        ema_update(self.occs, cells, vals, self.ema_decay)
        thre = min(float(self.occs.mean()), self.occ_thre)
        self.threshold.fill_(thre)
        pack_bits(self.occs, thre, self.spec, self.bits)
        return True

    def sample(self, rays_o, rays_d, step_size: float | None = None, near: float = 0.0, far: float = 1e10,
               max_samples: int = MAX_SAMPLES_DEFAULT, jitter: torch.Tensor | None = None, use_grid: bool = True) -> PackedSamples:
        """Constant-step samples of occupied cells inside the ROI (:func:`adele.ops.occupancy.march_rays`)."""
        return self.sample_start(rays_o, rays_d, step_size, near, far, max_samples, jitter, use_grid).finish()

    def sample_start(self, rays_o, rays_d, step_size: float | None = None, near: float = 0.0, far: float = 1e10,
                     max_samples: int = MAX_SAMPLES_DEFAULT, jitter: torch.Tensor | None = None,
                     use_grid: bool = True):
        """:meth:`sample` up to its host read (:func:`adele.ops.occupancy.march_rays_start`); ``.finish()``
        gives the samples. The grid must not be updated in between."""
        step = float(step_size) if step_size is not None else self.step_size
        return march_rays_start(rays_o.contiguous(), rays_d.contiguous(), self.spec, self.bits if use_grid else None,
                                step, near, far, max_samples, jitter)


# ----------------------------------------------------------------------------------------------
# Packed segment ops: deterministic forward and backward (float64 cumsum, segment_reduce, gathers; no
# scatter-add / atomics anywhere).
# ----------------------------------------------------------------------------------------------


def _excl_cumsum_f64(x: torch.Tensor, first: torch.Tensor) -> torch.Tensor:
    x = x.double()
    excl = torch.cumsum(x, 0) - x
    return excl - excl[first]


class _SegmentExclusiveCumsum(torch.autograd.Function):
    """Per-ray exclusive cumsum with an explicit backward (the per-ray *reverse* exclusive cumsum), so
    no scatter-add is needed: deterministic on CPU and CUDA, and no cross-ray cancellation."""

    @staticmethod
    def forward(ctx, x, first, ray_idx, ray_start, ray_count):
        ctx.save_for_backward(first, ray_idx, ray_start, ray_count)
        ctx.in_dtype = x.dtype
        return _excl_cumsum_f64(x, first)

    @staticmethod
    def backward(ctx, g):
        first, ray_idx, ray_start, ray_count = ctx.saved_tensors
        # d out_i / d x_j = 1 for j < i in the same ray  =>  grad_j = sum_{i > j} g_i = total - inclusive_j
        incl = _SegmentExclusiveCumsum.apply(g, first, ray_idx, ray_start, ray_count) + g.double()
        total = segment_sum(g.double(), ray_start, ray_count)[ray_idx.long()]
        return (total - incl).to(ctx.in_dtype), None, None, None, None


def segment_exclusive_cumsum(x: torch.Tensor, ray_idx: torch.Tensor, ray_start: torch.Tensor,
                             ray_count: torch.Tensor | None = None) -> torch.Tensor:
    """Per-ray exclusive prefix sum of ``x`` ([S], samples packed ray after ray): one global float64
    cumsum minus each ray's value at its first sample (|error| ~ 1e-16 * |total sum|). Differentiable
    with a hand-written, deterministic backward. Returns float64 [S]."""
    first = ray_start.long()[ray_idx.long()]
    if ray_count is None:
        ray_count = torch.bincount(ray_idx.long(), minlength=ray_start.shape[0])
    return _SegmentExclusiveCumsum.apply(x, first, ray_idx, ray_start, ray_count)


def segment_sum(v: torch.Tensor, ray_start: torch.Tensor, ray_count: torch.Tensor) -> torch.Tensor:
    """Per-ray sums of packed ``v`` ([S] or [S,C]) -> [R] or [R,C] in v's dtype (0 for empty rays).

    Uses ``torch.segment_reduce`` (a per-segment loop: deterministic, no atomics); ``ray_count`` must
    sum to S (true for :class:`PackedSamples`)."""
    if v.shape[0] == 0:
        return v.new_zeros((ray_count.shape[0],) + tuple(v.shape[1:]))
    return torch.segment_reduce(v, "sum", lengths=ray_count.to(device=v.device, dtype=torch.int64), axis=0, unsafe=True)


def neus_alpha(sdf, grad, dirs, dt, inv_s, cos_anneal_ratio: float = 1.0) -> torch.Tensor:
    """NeuS discrete opacity per sample (Wang et al. 2021, instant-nsr-pl formulation).

    Args: sdf [S], grad [S,3] (SDF gradient, unnormalised), dirs [S,3] unit ray directions, dt [S]
    interval lengths, inv_s scalar tensor s, cos_anneal_ratio r in [0,1].
    ``cos = dirs . grad``; ``iter_cos = -(relu(0.5 - 0.5 cos) (1 - r) + relu(-cos) r)``;
    interval-end SDFs ``prev = sdf - iter_cos dt/2``, ``next = sdf + iter_cos dt/2``;
    ``alpha = clip((sig(prev s) - sig(next s) + 1e-5) / (sig(prev s) + 1e-5), 0, 1)``. Returns [S].
    """
    true_cos = (dirs * grad).sum(-1)
    r = float(cos_anneal_ratio)
    iter_cos = -(F.relu(-true_cos * 0.5 + 0.5) * (1.0 - r) + F.relu(-true_cos) * r)
    half = iter_cos * dt * 0.5
    prev_cdf = torch.sigmoid((sdf - half) * inv_s)
    next_cdf = torch.sigmoid((sdf + half) * inv_s)
    return ((prev_cdf - next_cdf + 1e-5) / (prev_cdf + 1e-5)).clamp(0.0, 1.0)


def composite_weights(alpha: torch.Tensor, ray_idx: torch.Tensor, ray_start: torch.Tensor,
                      ray_count: torch.Tensor | None = None) -> torch.Tensor:
    """Volume-rendering weights ``w_i = alpha_i * prod_{j<i, same ray} (1 - alpha_j)`` for packed samples.

    Log space: per-ray exclusive cumsum (float64, :func:`segment_exclusive_cumsum`) of
    ``log(max(1 - alpha, 1e-10))``; differentiable. Returns weights [S] in alpha's dtype.
    """
    la = torch.log((1.0 - alpha).clamp_min(1e-10))
    logT = segment_exclusive_cumsum(la, ray_idx, ray_start, ray_count).to(alpha.dtype)
    return alpha * torch.exp(logT)


def _ray_slope(f: torch.Tensor, s: PackedSamples) -> torch.Tensor:
    """df/dt per sample from neighbouring samples of the same ray (0 for isolated samples)."""
    S = f.shape[0]
    slope = torch.zeros_like(f)
    if S < 2:
        return slope
    same = s.ray_idx[1:] == s.ray_idx[:-1]
    d = (f[1:] - f[:-1]) / (s.t[1:] - s.t[:-1]).clamp_min(1e-12)
    d = torch.where(same, d, torch.zeros_like(d))
    w = same.to(f.dtype)
    num = torch.zeros_like(f)
    den = torch.zeros_like(f)
    num[:-1] += d
    den[:-1] += w
    num[1:] += d
    den[1:] += w
    return torch.where(den > 0, num / den.clamp_min(1.0), slope)


def _compact(s: PackedSamples, keep: torch.Tensor) -> PackedSamples:
    """Keep the samples where ``keep`` (a per-ray prefix or any subset); order is preserved and the
    per-ray counts come from an integer prefix sum (deterministic, no atomics)."""
    csp = torch.cat([keep.new_zeros(1, dtype=torch.int64), torch.cumsum(keep.long(), 0)])
    st = s.ray_start.long()
    count = (csp[st + s.ray_count.long()] - csp[st]).to(torch.int32)
    start = (torch.cumsum(count, 0) - count).to(torch.int32)
    return PackedSamples(s.ray_idx[keep], s.t[keep], s.dt[keep], start, count)


# ----------------------------------------------------------------------------------------------
# Rendering
# ----------------------------------------------------------------------------------------------


def _background(bg_color, rays_d: torch.Tensor) -> torch.Tensor:
    R = rays_d.shape[0]
    if bg_color is None:
        return rays_d.new_zeros(R, 3)
    if callable(bg_color) and not isinstance(bg_color, torch.Tensor):
        bg = bg_color(rays_d)
    elif isinstance(bg_color, torch.Tensor):
        bg = bg_color.to(device=rays_d.device, dtype=rays_d.dtype)
    else:
        bg = torch.as_tensor(bg_color, dtype=rays_d.dtype, device=rays_d.device)
    if bg.dim() == 0:
        bg = bg.expand(3)
    return bg.expand(R, 3) if bg.dim() == 1 else bg


def render_rays(
    rays_o: torch.Tensor,
    rays_d: torch.Tensor,
    field,
    color_fn: Callable,
    inv_s,
    occ_grid: OccupancyGrid | None = None,
    step_size: float | None = None,
    bg_color=None,
    cos_anneal_ratio: float = 1.0,
    near: float = 0.0,
    far: float = 1e10,
    max_samples: int = MAX_SAMPLES_DEFAULT,
    jitter=None,
    early_stop_eps: float = 0.0,
    create_graph: bool | None = None,
    ray_z: torch.Tensor | None = None,
    spec: GridSpec | None = None,
    samples=None,
) -> dict:
    """NeuS volume rendering of rays through the occupancy grid.

    Args:
        rays_o, rays_d: float32 [R,3] world-space origins and unit directions (docs/conventions.md).
        field, color_fn, inv_s: see the module docstring.
        occ_grid: :class:`OccupancyGrid` (None: march the ROI of ``spec`` -- default ball r=0.6 -- with
            every cell occupied).
        step_size: constant interval length (default: the grid's, i.e. sqrt(3)*2*0.6/1024).
        bg_color: None (black), a float / [3] / [R,3] tensor, or ``callable(rays_d) -> [R,3]``;
            composited as ``rgb + (1 - opacity) * bg``.
        cos_anneal_ratio: NeuS cosine annealing ratio (:func:`cos_anneal_ratio`).
        near, far: ray parameter clip; max_samples: per-ray cap (paper 1280).
        jitter: None (deterministic lattice), True (torch.rand per ray, stratified training) or a float32
            [R] tensor of per-ray offsets in [0,1).
        early_stop_eps: > 0 enables a no-grad prepass (SDF only, slopes from neighbouring samples) that
            drops each ray's samples after its estimated transmittance falls below this value (a speed
            option; 0 = off, every sample in occupied cells is rendered as instant-nsr-pl does).
        create_graph: build the graph through the SDF gradient (eikonal / normals trainable). Default:
            ``torch.is_grad_enabled()``.
        ray_z: optional float32 [R] = d_cam . e_z per ray; then ``depth`` (camera z) is also returned.
        samples: the march of these rays already started by the caller (``occ_grid.sample_start(rays_o,
            rays_d, step_size, near, far, max_samples, jitter)``, same arguments): its ``finish()`` is used
            instead of marching here, so the caller can queue other work before its host read.
    Returns dict:
        rgb [R,3], opacity [R], depth_t [R] (expected t = sum w t, not normalised by opacity),
        depth [R] (only with ray_z), normal [R,3] (sum of w * unit normal, world space),
        eikonal_grad [S,3] (SDF gradient at the samples), num_samples (int), samples (PackedSamples),
        weights [S], alpha [S], sdf [S].
    """
    dev = rays_o.device
    R = rays_o.shape[0]
    if create_graph is None:
        create_graph = torch.is_grad_enabled()
    fe = _Field(field)
    if occ_grid is None and spec is None:
        spec = GridSpec.around_roi(0.6, 1)
    if step_size is None:
        step_size = occ_grid.step_size if occ_grid is not None else default_step_size(spec.roi_radius)
    if jitter is True:
        jitter = torch.rand(R, device=dev)
    elif jitter is False:
        jitter = None
    rays_o = rays_o.contiguous()
    rays_d = rays_d.contiguous()
    with torch.no_grad():
        if samples is not None:
            smp = samples.finish()
            if smp.num_rays != R:
                raise ValueError(f"render_rays: samples were marched for {smp.num_rays} rays, got {R}")
        elif occ_grid is not None:
            smp = occ_grid.sample(rays_o, rays_d, step_size, near, far, max_samples, jitter)
        else:
            smp = march_rays(rays_o.detach(), rays_d.detach(), spec, None, float(step_size), near, far, max_samples, jitter)
    s = _inv_s_tensor(inv_s, dev)
    if early_stop_eps > 0 and smp.num_samples > 0:
        with torch.no_grad():
            ri = smp.ray_idx.long()
            x0 = rays_o[ri] + smp.t[:, None] * rays_d[ri]
            f0 = fe.sdf(x0).float()
            slope = _ray_slope(f0, smp)
            r = float(cos_anneal_ratio)
            iter_cos = -(F.relu(-slope * 0.5 + 0.5) * (1.0 - r) + F.relu(-slope) * r)
            half = iter_cos * smp.dt * 0.5
            pc = torch.sigmoid((f0 - half) * s)
            nc = torch.sigmoid((f0 + half) * s)
            a0 = ((pc - nc + 1e-5) / (pc + 1e-5)).clamp(0.0, 1.0)
            logT = segment_exclusive_cumsum(torch.log((1.0 - a0.double()).clamp_min(1e-10)), smp.ray_idx, smp.ray_start,
                                            smp.ray_count)
            keep = logT > math.log(early_stop_eps)
            smp = _compact(smp, keep)
    bg = _background(bg_color, rays_d)
    S = smp.num_samples
    if S == 0:
        z = rays_o.new_zeros(R)
        out = dict(
            rgb=bg + 0.0 * rays_o.new_zeros(R, 3), opacity=z, depth_t=z.clone(), normal=rays_o.new_zeros(R, 3),
            eikonal_grad=rays_o.new_zeros(0, 3), num_samples=0, samples=smp, weights=z[:0], alpha=z[:0], sdf=z[:0],
        )
        if ray_z is not None:
            out["depth"] = z.clone()
        return out
    ri = smp.ray_idx.long()
    dirs = rays_d[ri]
    x = rays_o[ri] + smp.t[:, None] * dirs
    sdf, grad, feat = fe.full(x, create_graph)
    if not create_graph:
        grad = grad.detach()
    if not torch.is_grad_enabled():
        sdf = sdf.detach()
    alpha = neus_alpha(sdf, grad, dirs, smp.dt, s, cos_anneal_ratio)
    w = composite_weights(alpha, smp.ray_idx, smp.ray_start, smp.ray_count)
    normal = F.normalize(grad, dim=-1, eps=1e-12)
    rgb_s = color_fn(feat, dirs, normal)
    vals = torch.cat([w[:, None], (w * smp.t)[:, None], w[:, None] * rgb_s, w[:, None] * normal], 1)
    sums = segment_sum(vals, smp.ray_start, smp.ray_count)
    opacity = sums[:, 0]
    out = dict(
        rgb=sums[:, 2:5] + (1.0 - opacity)[:, None] * bg,
        opacity=opacity,
        depth_t=sums[:, 1],
        normal=sums[:, 5:8],
        eikonal_grad=grad,
        num_samples=S,
        samples=smp,
        weights=w,
        alpha=alpha,
        sdf=sdf,
    )
    if ray_z is not None:
        out["depth"] = out["depth_t"] * ray_z
    return out


@torch.no_grad()
def render_rays_chunked(rays_o, rays_d, field, color_fn, inv_s, chunk: int = 4096, **kw) -> dict:
    """Inference rendering in chunks of rays (no graph); returns rgb, opacity, depth_t, normal
    (and depth with ray_z) concatenated over chunks, plus the total num_samples."""
    keys = ("rgb", "opacity", "depth_t", "normal", "depth")
    acc = {k: [] for k in keys}
    n = 0
    ray_z = kw.pop("ray_z", None)
    bg = kw.pop("bg_color", None)
    for i in range(0, rays_o.shape[0], chunk):
        bgi = bg[i : i + chunk] if isinstance(bg, torch.Tensor) and bg.dim() == 2 else bg
        rz = ray_z[i : i + chunk] if ray_z is not None else None
        o = render_rays(rays_o[i : i + chunk], rays_d[i : i + chunk], field, color_fn, inv_s, bg_color=bgi, ray_z=rz,
                        create_graph=False, **kw)
        n += o["num_samples"]
        for k in keys:
            if k in o:
                acc[k].append(o[k])
    res = {k: torch.cat(v, 0) for k, v in acc.items() if v}
    res["num_samples"] = n
    return res


# ----------------------------------------------------------------------------------------------
# Losses and ray batch
# ----------------------------------------------------------------------------------------------


def eikonal_loss(grad: torch.Tensor, weights: torch.Tensor | None = None) -> torch.Tensor:
    """``mean((|grad f| - 1)^2)`` over samples (0 for no samples); with ``weights`` [S] the weighted sum
    instead (weights that sum to 1 per group of samples give the mean of the group means)."""
    if grad.shape[0] == 0:
        return grad.new_zeros(())
    e = (grad.norm(dim=-1) - 1.0) ** 2
    return e.mean() if weights is None else (e * weights).sum()


def neus_losses(out: dict, gt_rgb: torch.Tensor, gt_mask: torch.Tensor | None = None, lambda_photo: float = 10.0,
                lambda_mask: float = 1.0, lambda_eik: float = 0.1, eikonal_weights: torch.Tensor | None = None,
                groups: int = 1) -> dict:
    """Volumetric loss (App. A): ``loss = 10 * mean|rgb - gt| + 1 * mean((opacity - mask)^2) + 0.1 * eikonal``.

    gt_rgb float [R,3], gt_mask float/bool [R] or [R,1] or None (mask term skipped). Returns dict with
    ``loss`` (weighted total), ``photo``, ``mask``, ``eikonal`` (unweighted) and ``psnr`` (of rgb; a detached
    0-dim tensor, so that reading it is the caller's choice of host sync). ``eikonal_weights`` [S]: per-sample
    weights of the eikonal term (:func:`eikonal_loss`; a pass of several micro-batches of rays); ``groups``:
    the rays are that many equal micro-batches, and ``psnr`` is the mean of theirs."""
    photo = (out["rgb"] - gt_rgb).abs().mean()
    if gt_mask is not None:
        m = gt_mask.reshape(-1).to(out["opacity"].dtype)
        mask = ((out["opacity"] - m) ** 2).mean()
    else:
        mask = photo.new_zeros(())
    eik = eikonal_loss(out["eikonal_grad"], eikonal_weights)
    loss = lambda_photo * photo + lambda_mask * mask + lambda_eik * eik
    psnr = batch_psnr(out["rgb"], gt_rgb, groups)  # a tensor: float() here would wait for the device every pass
    return dict(loss=loss, photo=photo, mask=mask, eikonal=eik, psnr=psnr)


class DynamicRayBatch:
    """Dynamic number of rays per batch (instant-nsr-pl): after each step with ``S`` samples,
    ``n <- clamp(int(m * n + (1 - m) * n * target / S), min_rays, max_rays)``; the fixed point is
    ``n = target / (samples per ray)``. Paper: start 256, cap 8192.

    target_samples default 256 * 1024 (instant-nsr-pl: train_num_rays * num_samples_per_ray).
    """

    def __init__(self, start_rays: int = 256, target_samples: int = 256 * 1024, max_rays: int = 8192,
                 min_rays: int = 64, momentum: float = 0.9):
        if not (1 <= min_rays <= max_rays):
            raise ValueError(f"need 1 <= min_rays <= max_rays, got {min_rays}, {max_rays}")
        self.num_rays = int(min(max(start_rays, min_rays), max_rays))
        self.target_samples = int(target_samples)
        self.max_rays = int(max_rays)
        self.min_rays = int(min_rays)
        self.momentum = float(momentum)

    def update(self, num_samples: int, num_rays: int | None = None) -> int:
        """Feed the sample count of the last batch (rendered with ``num_rays``, default the current
        size); returns the next batch size."""
        n = self.num_rays if num_rays is None else int(num_rays)
        if num_samples <= 0:
            new = float(self.max_rays)
        else:
            new = n * self.target_samples / float(num_samples)
        nxt = self.momentum * self.num_rays + (1.0 - self.momentum) * new
        self.num_rays = int(min(max(int(nxt), self.min_rays), self.max_rays))
        return self.num_rays

    def state_dict(self) -> dict:
        return dict(num_rays=self.num_rays)

    def load_state_dict(self, d: dict) -> None:
        self.num_rays = int(d["num_rays"])
