"""The ADELE trainer (paper §3.3-3.5, App. A) -- plain PyTorch, no framework: construction and one step.

One optimiser step (:meth:`Trainer.step`) reads top-down::

    lambda_mesh, lambda_vol = schedule.weights(it);  N ~ U{1..3}
    sdf   = grid.force_cage_positive(SDF(grid.points))          # SDF at tet vertices, cage > 0
    mesh  = marching_tets(grid.points, topology, sdf)            # watertight mesh, differentiable
    for each pass of m of the grad_accum micro-batches (m * batch_images views, train.pass_pixels):
        rast  = rasterize(cameras.world_to_clip(mesh.verts), faces)   # adele.render.mesh
        rgb   = sum_i w_i colour(x_i, d, n) over N depth-offset samples; antialias(rgb, coverage)
        loss  = lambda_mesh (10 L1 + 1 mask MSE [+ fairness]) + lambda_vol NeuS(m x rays)   # adele.render.volumetric
        (m / grad_accum * loss).backward()   # mesh-vertex grads accumulate on a detached leaf
    mesh.verts.backward(accumulated grad)   # one backward through MT + SDF at the grid vertices
    AdamW step (grid points lr 1e-4, everything else 1e-2); clamp      # adele.train.optim
    densify / prune / Delaunay rebuild per schedule                     # adele.strategy.GridStrategy

The marching-tets mesh is shared by the micro-batches of one step (the parameters do not change
between them, so this equals per-micro-batch extraction) and its graph is backpropagated once. A pass of
m micro-batches computes their mean loss in one go: every loss term is a mean over equally many pixels
or rays per micro-batch (the NeuS eikonal term is averaged per micro-batch), so m / grad_accum times it is
what the m micro-batches would add one by one; fewer, larger launches leave the host less to do, which is
what bounds a step on images of 400x300 (H100: GPU busy 66 of 197 ms of a profiled hybrid step).

The model itself -- fields, grid, config, ROI -- is :attr:`Trainer.model` (:class:`adele.model.bundle.ModelBundle`);
the loop around the steps (logging, checkpoints, previews, SIGINT, the final evaluation) is
:func:`adele.train.loop.train`.

Large / unbounded scenes (paper §4.5, App. B; ``configs/large_scene.yaml``, every option off by default):
``grid.roi_from_cameras`` makes the ROI a cube around the mean camera position (tet grid, hash grid,
occupancy grid, base SDF; :func:`adele.model.roi.scene_roi`); ``model.residual_sdf`` with ``model.base_mesh``
/ ``model.base_depth`` initialises the SDF as a distilled base grid s0 plus 0.1 x a residual hash-grid SDF
(:func:`adele.model.assembly.distill_base_sdf`); ``model.background_model=env`` explains pixels whose ray
misses the mesh (and the volumetric remainder) by an environment map of the view direction;
``model.appearance=unisdf`` and ``model.embedding_dim`` switch the colour model to UniSDF's blend with
per-image codes (novel views: their mean).

Every stage runs inside a named :class:`adele.train.timers.StageTimers` context; ``adele-profile``
enables them (with device syncs), normal training leaves them off (no syncs added).

Conventions: docs/conventions.md (normalised world space, OpenCV cameras, SDF negative inside).
"""

from __future__ import annotations

import logging
import math
import os
import time
from dataclasses import dataclass, field
from typing import Optional

import numpy as np
import torch

from adele.config import Config, to_dict
from adele.device import peak_memory, resolve_device
from adele.model.assembly import BaseSDFError, distill_base_sdf
from adele.model.bundle import ModelBundle, apply_run_settings, build_fields
from adele.model.bundle import build_grid as build_tet_grid
from adele.model.roi import ROI, cover_roi_clip_planes, scene_roi
from adele.render.mesh import EmptyMeshError, rasterize_views, shade_views, vertex_normals
from adele.render.neus import DynamicRayBatch, OccupancyGrid, default_step_size
from adele.render.volumetric import RaySampler, VolumetricBranch
from adele.strategy import GridStrategy
from adele.train import checkpoint as ckpt
from adele.train.distributed import SINGLE, average_gradients, broadcast_object, or_reduce_, shard, shard_rays
from adele.eval.metrics import batch_psnr
from adele.train.losses import mesh_losses
from adele.train.optim import build_optimizer, clip_vertex_grads, grads_finite, lr_factor, optimized_params, set_lr
from adele.train.schedule import Schedule
from adele.train.timers import StageTimers

log = logging.getLogger("adele.train")


class TrainingError(RuntimeError):
    """Training cannot continue (the message says why and where the last good checkpoint is)."""


class NonFiniteLossError(TrainingError):
    """The loss (or a gradient) became NaN/inf; no optimiser step was taken with it."""


class ViewSampler:
    """Epoch-wise random permutation of the training views (numpy Generator; checkpointable)."""

    def __init__(self, n: int, rng: np.random.Generator):
        self.n, self.rng = n, rng
        self.perm = np.zeros(0, np.int64)
        self.pos = 0

    def next(self, k: int) -> list:
        """The next ``k`` view ids (a new permutation whenever one is used up)."""
        out = []
        while len(out) < k:
            if self.pos >= len(self.perm):
                self.perm = self.rng.permutation(self.n)
                self.pos = 0
            take = min(k - len(out), len(self.perm) - self.pos)
            out += [int(i) for i in self.perm[self.pos:self.pos + take]]
            self.pos += take
        return out

    def state_dict(self):
        return {"perm": self.perm.copy(), "pos": self.pos}

    def load_state_dict(self, d):
        self.perm, self.pos = np.asarray(d["perm"], np.int64), int(d["pos"])


@dataclass
class StepMesh:
    """The marching-tets mesh of one step, shared by its micro-batches, with the two detached leaves of the
    hand-stitched backward: ``verts_leaf`` [K,3] (mesh-vertex positions) and ``attr_leaf`` [K,6] (positions
    and vertex normals, the rasterizer's vertex attributes). The micro-batches accumulate gradients on
    ``attr_leaf``; :meth:`Trainer._backward_mesh` propagates them through ``attr_full`` into ``verts_leaf``
    and then, once, through marching tets and the SDF at the grid vertices."""

    mesh: object  # adele.ops.marching_tets.MTMesh
    verts_leaf: torch.Tensor
    attr_full: torch.Tensor
    attr_leaf: torch.Tensor


@dataclass
class StepSums:
    """What the micro-batches of one step add up, as detached device scalars until the step's one host
    read: the loss, the PSNR (and how many micro-batches gave one), the last volumetric PSNR and every
    unweighted loss term (``stats["loss_<term>"]``)."""

    loss: Optional[torch.Tensor] = None
    psnr: Optional[torch.Tensor] = None
    n_psnr: int = 0
    vol_psnr: Optional[torch.Tensor] = None
    terms: dict = field(default_factory=dict)

    def add_loss(self, v: torch.Tensor, weight: int = 1) -> None:
        v = v.detach() * weight if weight != 1 else v.detach()
        self.loss = v if self.loss is None else self.loss + v

    def add_psnr(self, p: torch.Tensor) -> None:
        self.psnr = p if self.psnr is None else self.psnr + p
        self.n_psnr += 1

    def add_terms(self, terms: dict, prefix: str = "", weight: int = 1) -> None:
        """Add the unweighted terms of a pass of ``weight`` micro-batches (their mean): ``weight`` times."""
        for name, v in terms.items():
            k = prefix + name
            v = v.detach() * weight if weight != 1 else v.detach()
            self.terms[k] = v if k not in self.terms else self.terms[k] + v


class Trainer:
    """Holds the model (:attr:`model`), optimiser, grid strategy and the training state; :meth:`step` runs
    one iteration.

    Args:
        cfg: resolved configuration; scene: :class:`adele.data.scene.Scene` (normalised coordinates);
        device: "cpu" | "cuda" | "cuda:N" | Device; run_dir: where :meth:`save` writes checkpoints (None:
        nowhere); timers: stage timers (default: off); build_grid: triangulate the initial grid and distil
        the base SDF (False: a checkpoint is loaded next); dist: :class:`adele.train.distributed.DistContext`
        (None: one process).
    """

    def __init__(self, cfg: Config, scene, device, run_dir: Optional[str] = None, timers: Optional[StageTimers] = None,
                 build_grid: bool = True, dist=None):
        self.cfg = cfg
        self.scene = scene
        self.device = resolve_device(device)
        dev = self.dev = self.device.torch
        self.run_dir = run_dir
        self.timers = timers or StageTimers(False, dev)
        self.dist = dist or SINGLE  # torch.distributed context (adele.train.distributed); SINGLE = one process
        self.schedule = Schedule(cfg)
        self.strategy = GridStrategy(cfg)
        apply_run_settings(cfg, self.device)  # global seeds (checkpointed), deterministic, tf32: as a loaded model
        t = cfg.train
        self.np_rng = np.random.default_rng(t.seed)
        self.gen = torch.Generator(device=dev).manual_seed(t.seed + 1)

        tr = scene.train
        # seconds of each part of the build, logged at the end (the H100 run's log shows 6-8 s between the
        # first triangulation and the first step that nothing else accounts for)
        clock, parts = [time.perf_counter()], []

        def lap(name):
            clock.append(time.perf_counter())
            parts.append(f"{name} {clock[-1] - clock[-2]:.2f} s")

        roi = scene_roi(cfg, tr.cameras)
        fields = build_fields(cfg, roi, dev, num_images=len(tr))
        lap("fields")
        grid = build_tet_grid(cfg, roi, dev, build=build_grid)  # build_grid=False: a checkpoint is loaded next
        lap("grid")
        self.model = ModelBundle(cfg, fields, grid, roi, scene.normalization, scene.background)
        self.model.timers = self.timers
        self.optimizer = build_optimizer(cfg, fields, grid)
        grid.attach_optimizer(self.optimizer)
        lap("optimizer")
        r = cfg.render
        roi_r = roi.half if cfg.grid.roi_from_cameras else cfg.grid.radius
        occ = self._occupancy_grid(roi, roi_r, r.occ_resolution, r.occ_update_every, r.occ_threshold,
                                   r.step_size if r.step_size is not None else default_step_size(roi_r))
        ray_batch = DynamicRayBatch(start_rays=r.rays_init, target_samples=r.target_samples, max_rays=r.rays_max,
                                    min_rays=r.rays_min)
        if cfg.grid.roi_from_cameras:
            cover_roi_clip_planes(scene, roi)
        if build_grid and cfg.model.residual_sdf:
            try:
                distill_base_sdf(fields, cfg, scene, roi, dev)
            except BaseSDFError as e:
                raise TrainingError(str(e)) from None
        lap("occupancy grid and base SDF")
        # data on the device
        self.images = tr.images.to(dev)
        self.masks = tr.masks.to(dev) if (tr.masks is not None and cfg.data.use_masks) else None
        self.cams = tr.cameras.to(dev).precompute()  # micro-batch subsets gather their clip matrices
        # training renders skip back faces when every training camera is outside the grid's hull: a closed
        # marching-tets mesh seen from free space shows none, so the images are the same (up to exact depth
        # ties at silhouettes) for about half the rasterizer's triangle work
        self.cull_backfaces = bool(grid.outside_hull(tr.cameras.centers).all())
        self.background = self.model.background  # [3] on the device
        # micro-batches rendered together per pass (train.pass_pixels); one at a time for distributed training
        # (each rank's share of a micro-batch) and per-image embeddings (their rays are rendered view by view)
        self.pass_size = self.schedule.micro_batches_per_pass(
            int(self.images.shape[1] * self.images.shape[2]),
            merge=not self.dist.enabled and fields.embeddings is None)
        lap("images to the device")
        log.info("trainer build %.2f s: %s", clock[-1] - clock[0], ", ".join(parts))
        # data.background=random (with masks): every training image / ray gets a fresh random background
        # colour, GT recomposited as img + (b - background) (1 - mask) (instant-nsr-pl's NeRF-synthetic
        # setting; keeps the colour network from saturating towards a constant background colour)
        self.random_bg = (scene.meta.get("background_mode") == "random" and self.masks is not None
                          and fields.env is None)
        rays = RaySampler(self.images, self.masks, self.cams, self.background, self.random_bg, self.gen)
        self.volumetric = VolumetricBranch(fields, occ, ray_batch, rays, cfg, background=self.background,
                                           generator=self.gen, split=lambda b: shard_rays(b, self.dist),
                                           world_size=self.dist.world_size)
        self.views = ViewSampler(len(tr), self.np_rng)
        self.history = {k: [] for k in ("it", "loss", "psnr", "points", "faces", "lambda_mesh", "lambda_vol",
                                        "sigma", "inv_s", "time_s")}
        self.wall_time_s = 0.0  # training-loop seconds, summed over the processes of a resumed run
        self.setup_time_s = 0.0  # seconds before the loop (trainer build, first triangulation), summed likewise
        self._empty_warned = -10**9
        self.last = {}
        # memory high-water marks of the earlier processes of a resumed run (one dict per part)
        self.memory_parts: list = []
        self._part_start = 0

    # ------------------------------------------------------------------------------ the model's parts
    @property
    def fields(self):
        return self.model.fields

    @property
    def grid(self):
        return self.model.grid

    @property
    def roi(self) -> ROI:
        return self.model.roi

    @property
    def iteration(self) -> int:
        return self.model.iteration

    @iteration.setter
    def iteration(self, it: int) -> None:
        self.model.iteration = int(it)

    @property
    def occ(self) -> OccupancyGrid:
        return self.volumetric.occ

    @property
    def ray_batch(self) -> DynamicRayBatch:
        return self.volumetric.ray_batch

    def _occupancy_grid(self, roi: ROI, radius: float, resolution: int, update_every: int, occ_thre: float,
                        step_size: float) -> OccupancyGrid:
        return OccupancyGrid(roi_radius=radius, resolution=resolution, roi="ball" if roi.kind == "sphere" else "cube",
                             center=roi.center, update_every=update_every, occ_thre=occ_thre,
                             step_size=step_size).to(self.dev)

    def extract_mesh(self, grad: bool = True):
        """The model's marching-tets mesh (:meth:`adele.model.bundle.ModelBundle.extract_mesh`; here
        differentiable by default)."""
        return self.model.extract_mesh(grad=grad)

    def render_views(self, cams, mesh=None, n_samples: int = 1, colors: Optional[torch.Tensor] = None) -> dict:
        """:meth:`adele.model.bundle.ModelBundle.render_views` of the model being trained."""
        return self.model.render_views(cams, mesh=mesh, n_samples=n_samples, colors=colors)

    def memory_report(self) -> list:
        """Peak memory of every part of the run (the earlier processes of a resumed run, then this one so
        far): dicts with ``from_iteration``, ``to_iteration`` and :func:`adele.device.peak_memory`'s keys."""
        now = dict(from_iteration=self._part_start, to_iteration=self.iteration, **peak_memory(self.dev))
        return [dict(p) for p in self.memory_parts] + [now]

    # ---------------------------------------------------------------------------- one step
    def step(self) -> dict:
        """One optimiser step at ``self.iteration`` (then increments it). Returns float stats: ``loss``,
        ``psnr``, ``points``, ``faces``, ``lambda_mesh``, ``lambda_vol``, ``n_offset``, ``sigma``, ``inv_s``,
        ``loss_<term>`` (unweighted, per micro-batch) and, with the volumetric branch, ``vol_psnr`` /
        ``vol_samples``."""
        it, T = self.iteration, self.timers
        lam_mesh, lam_vol = self.schedule.weights(it)
        n_off = self.schedule.offset_samples(self.np_rng)
        stats = {"lambda_mesh": lam_mesh, "lambda_vol": lam_vol, "n_offset": n_off}
        accum = max(int(self.cfg.train.grad_accum), 1)
        m = self.pass_size  # micro-batches per pass, a divisor of accum
        sums = StepSums()  # loss and PSNR stay on the device until one host read after the micro-batches
        # the SDF network's weight-normalised weights are built once for all of this step's evaluations (grid
        # vertices, micro-batches, NeuS samples) and their gradients propagated once, before the optimiser
        with self.fields.sdf_net.share_weights() as shared:  # discarded if the step fails before finish()
            sm = self._step_mesh(it, lam_mesh, lam_vol)  # the SDF at the tet vertices -> marching tets
            stats["faces"] = sm.mesh.num_faces if sm is not None else 0
            if lam_vol > 0:
                with T("occupancy"):
                    self.occ.update(self.fields.sdf_net, self.fields.variance, it, generator=self.gen)
            # pass k + 1 is rasterized before pass k is shaded: the covered-pixel count of k that shade_views
            # reads then waits for k's rasterization only, while the device works on k + 1's (the torch RNG
            # draws keep their order: rasterization draws none)
            pending = self._rasterize_next(sm) if sm is not None else None
            for k in range(accum // m):
                loss, views = None, None
                # the NeuS rays of this pass and their march are queued before the mesh shading, so that the
                # march's host read finds the device busy with that shading instead of draining its queue
                # (H100, DTU 800x600 hybrid step: 199 -> 177 ms; the same computation, with the torch RNG
                # drawing these rays and jitter before the offset samples)
                vol_started = None
                if lam_vol > 0 and sm is not None:
                    with T("volumetric"):
                        vol_started = self.volumetric.start(groups=m)
                if sm is not None:
                    views, ids_t, rp = pending
                    pending = self._rasterize_next(sm) if k + 1 < accum // m else None
                    loss = lam_mesh * self._mesh_loss(it, sm, views, ids_t, rp, n_off, sums)
                    del rp
                if lam_vol > 0:
                    lv = lam_vol * self._volumetric_loss(it, views, vol_started, sums, stats, alone=sm is None)
                    loss = lv if loss is None else loss + lv
                if loss is None:
                    continue
                sums.add_loss(loss, m)  # the pass's loss is the mean of its m micro-batches' losses
                with T("backward"):
                    (loss * (m / accum)).backward()  # a non-finite loss is caught below, before the optimiser step
            with T("losses"):
                self.strategy.after_backward(it, self.grid, sm.mesh if sm is not None else None)
            self._backward_mesh(sm)
            with T("backward"):
                shared.finish()

        with T("optimizer"):
            lval, pval = self._optimizer_step(it, sums, stats, accum)
        self._update_grid(it)
        self.iteration = it + 1
        sig, inv_s = torch.stack([self.fields.sigma().detach().float().reshape(()),
                                  self.fields.variance().detach().float().reshape(())]).tolist()
        stats.update(loss=lval, psnr=pval, points=self.grid.num_points, sigma=sig, inv_s=inv_s)
        self.last = stats
        return stats

    # ---------------------------------------------------------------------------- the step's parts
    def _step_mesh(self, it: int, lam_mesh: float, lam_vol: float) -> Optional[StepMesh]:
        """The step's mesh with its backward leaves; None when the mesh branch is off, or when the mesh is
        empty and the volumetric branch can bring the surface back (else :class:`EmptyMeshError`)."""
        if lam_mesh <= 0:
            return None
        mesh = self.model.extract_mesh(grad=True)
        if mesh.num_faces == 0:
            if lam_vol <= 0:
                raise EmptyMeshError(
                    f"iteration {it}: marching tets produced an empty mesh (the SDF has the same sign at every grid "
                    "vertex) and the volumetric branch is off, so nothing can recover it. Turn on "
                    "render.volumetric, check the scene normalisation, or raise model.sphere_radius.")
            if it - self._empty_warned >= 100:
                log.warning("iteration %d: empty mesh; training the volumetric branch only until the surface "
                            "reappears", it)
                self._empty_warned = it
            return None
        verts_leaf = mesh.verts.detach().requires_grad_(True)
        # positions + vertex normals, shared by the micro-batches: a leaf whose gradient they accumulate,
        # propagated to verts_leaf once after them (instead of a vertex-normal graph per micro-batch: ~60 small
        # ops each, over all faces)
        with self.timers("interpolate"):
            attr_full = torch.cat([verts_leaf, vertex_normals(verts_leaf, mesh.faces)], -1).contiguous()
            attr_leaf = attr_full.detach().requires_grad_(True)
        return StepMesh(mesh, verts_leaf, attr_full, attr_leaf)

    def _device_index(self, idx: list) -> torch.Tensor:
        """The view ids ``idx`` as a long tensor on the training device, copied without a host sync (CUDA:
        from pinned memory, non-blocking; indexing a CUDA tensor with a Python list instead copies the list
        and waits for the device once per indexed tensor)."""
        t = torch.as_tensor(idx, dtype=torch.long)
        if self.dev.type == "cuda":
            return t.pin_memory().to(self.dev, non_blocking=True)
        return t.to(self.dev)

    def _next_views(self) -> list:
        """The views of the next pass: :attr:`pass_size` micro-batches of ``train.batch_images`` views (this
        rank's share of each), in sampling order."""
        ids = []
        for _ in range(self.pass_size):
            ids += shard(self.views.next(int(self.cfg.train.batch_images)), self.dist)
        return ids

    def _rasterize_next(self, sm: StepMesh) -> tuple:
        """The next pass's views (:meth:`_next_views`), their ids on the device and their rasterization
        (:func:`adele.render.mesh.rasterize_views`)."""
        with self.timers("data"):
            ids = self._next_views()
            ids_t = self._device_index(ids)
        rp = rasterize_views(sm.verts_leaf, sm.mesh.faces, self.cams[ids_t], timers=self.timers,
                             cull_backfaces=self.cull_backfaces, vertex_attr=sm.attr_leaf)
        return ids, ids_t, rp

    def _mesh_loss(self, it: int, sm: StepMesh, views: list, ids_t: torch.Tensor, rp, n_off: int,
                   sums: StepSums) -> torch.Tensor:
        """Shade the rasterized pass ``rp`` of ``views`` and return its mesh loss (unweighted by lambda_mesh;
        the mean of its micro-batches' losses, which have equally many pixels); the terms and PSNR go to
        ``sums``, what the rasterizer saw to the strategy."""
        T, t, r, f = self.timers, self.cfg.train, self.cfg.render, self.fields
        with T("data"):
            gt = self.images[ids_t]
            gtm = self.masks[ids_t] if self.masks is not None else None
        bg = f.background if f.env is not None else self.background
        if self.random_bg:
            bg = torch.rand(len(views), 3, device=self.dev, generator=self.gen)
            gt = gt + (bg[:, None, None, :] - self.background) * (1.0 - gtm[..., None])
        app = f.embeddings(views) if f.embeddings is not None else None
        out = shade_views(rp, f.shade_pixels, background=bg, n_samples=n_off, sigma=f.sigma(), antialias=r.antialias,
                          generator=self.gen, timers=T, appearance=app, shade_pixels=True,
                          shade_checkpoint=r.shade_checkpoint, shade_budget=r.shade_budget, depth_normal=False)
        with T("losses"):
            l_mesh, terms = mesh_losses(out, gt, gtm, sm.verts_leaf, sm.mesh.faces, t)
            sums.add_terms(terms, weight=self.pass_size)
            sums.add_psnr(batch_psnr(out["rgb"], gt, groups=self.pass_size))  # the micro-batches' mean
            self.strategy.on_visibility(it, out["rast"][..., 3], sm.mesh)  # for the next prune
        return l_mesh

    def _volumetric_loss(self, it: int, views, started, sums: StepSums, stats: dict, alone: bool) -> torch.Tensor:
        """The NeuS branch of one pass (:class:`adele.render.volumetric.VolumetricBranch`, :attr:`pass_size`
        micro-batches of rays; ``views``: the pass's, for per-image embeddings) -> its loss (unweighted by
        lambda_vol; the mean of its micro-batches' losses). ``alone``: no mesh branch this step, so the
        volumetric PSNR is the step's."""
        m = self.pass_size
        with self.timers("volumetric"):
            if views is None and self.fields.embeddings is not None:  # this pass's views
                views = self._next_views()
            vl, vout = self.volumetric.loss(it, views, started=started, groups=m)
            stats["vol_samples"] = int(vout["num_samples"]) // m  # per micro-batch
            sums.vol_psnr = vl["psnr"].float()  # a detached device scalar, read with the step's one host read
            if alone:
                sums.add_psnr(sums.vol_psnr)
            sums.add_terms({name: vl[name] for name in ("photo", "mask", "eikonal") if torch.is_tensor(vl.get(name))},
                           prefix="vol_", weight=m)
            return vl["loss"]

    def _backward_mesh(self, sm: Optional[StepMesh]) -> None:
        """The hand-stitched backward: the micro-batches' gradient on the vertex attributes into the mesh
        vertices (positions and normals), clipped (``train.vertex_grad_clip``), then once through marching
        tets and the SDF at the grid vertices."""
        if sm is None:
            return
        with self.timers("backward"):
            if sm.attr_leaf.grad is not None:
                sm.attr_full.backward(sm.attr_leaf.grad)  # into verts_leaf.grad (positions and normals)
            g = sm.verts_leaf.grad
            if g is not None:
                if self.cfg.train.vertex_grad_clip > 0:
                    g = clip_vertex_grads(g, self.cfg.train.vertex_grad_clip)
                sm.mesh.verts.backward(g)

    def _optimizer_step(self, it: int, sums: StepSums, stats: dict, accum: int) -> tuple[float, float]:
        """Learning rate, gradient averaging over ranks, the step's one host read (loss, PSNR, finite
        gradients, loss terms), then AdamW and the grid clamp. Returns (loss, PSNR) as floats; raises
        :class:`NonFiniteLossError` (no step taken) on a NaN/inf loss or gradient."""
        set_lr(self.optimizer, lr_factor(self.cfg, it))
        average_gradients(optimized_params(self.optimizer), self.dist)
        z = torch.zeros((), device=self.dev)
        lt = z if sums.loss is None else sums.loss.float()
        pt = z if sums.psnr is None else sums.psnr.float()
        vt = z if sums.vol_psnr is None else sums.vol_psnr.reshape(())
        lval, pval, gfin, vpsnr, *tvals = torch.stack(
            [lt, pt, grads_finite(self.optimizer, self.dev).float(), vt]
            + [v.float().reshape(()) for v in sums.terms.values()]).tolist()
        stats.update({f"loss_{k}": v / accum for k, v in zip(sums.terms, tvals)})  # per micro-batch, unweighted
        if sums.vol_psnr is not None:
            stats["vol_psnr"] = vpsnr  # the last pass's (the mean of its micro-batches')
        lval /= accum
        if not math.isfinite(lval):
            self.optimizer.zero_grad(set_to_none=True)
            raise NonFiniteLossError(f"iteration {it}: loss is {lval}")
        if not gfin:
            self.optimizer.zero_grad(set_to_none=True)
            raise NonFiniteLossError(f"iteration {it}: a gradient is NaN/inf (loss {lval:.4g})")
        self.strategy.before_optimizer_step(it, self.grid)
        self.optimizer.step()
        self.optimizer.zero_grad(set_to_none=True)
        self.grid.clamp_()
        return lval, (pval / sums.n_psnr if sums.n_psnr else float("nan"))

    def _update_grid(self, it: int) -> None:
        """The grid events after the step of iteration ``it`` (:class:`adele.strategy.GridStrategy`): on rank
        0 only, with the visibility marks OR-reduced over the ranks first; the changed grid is then
        broadcast."""
        T, d = self.timers, self.dist
        with T("densify_prune"):
            if self.strategy.reduces_visibility(it):
                # a vertex seen by any rank is active (at a densify: for the pending vertices of a deferred
                # prune that became active again since, adele.strategy.refine)
                or_reduce_(self.grid.vertex_active, d)
            changed = d.is_main and self.strategy.after_step(it, self.grid, self.optimizer)
        with T("rebuild"):
            if d.is_main:  # the Delaunay rebuild after an insert/remove: one per iteration
                changed = self.strategy.rebuild(it, self.grid) or changed
            if d.enabled:
                self._broadcast_grid(changed)

    def _broadcast_grid(self, changed: bool) -> None:
        """Distributed: after grid events on rank 0, give every rank the same grid and optimiser state."""
        changed = broadcast_object(changed, self.dist)
        if not changed:
            return
        st = broadcast_object({"grid": self.grid.state_dict(), "optimizer": self.optimizer.state_dict()}
                              if self.dist.is_main else None, self.dist)
        if not self.dist.is_main:
            self.grid.load_state_dict(st["grid"])
            self.optimizer = build_optimizer(self.cfg, self.fields, self.grid)
            self.optimizer.load_state_dict(st["optimizer"])
            self.grid.attach_optimizer(self.optimizer)
        self.model.invalidate_topology()

    # ---------------------------------------------------------------------------- state
    def state_dict(self) -> dict:
        """The whole training state (a checkpoint: :mod:`adele.train.checkpoint`)."""
        return {
            "config": to_dict(self.cfg),
            "iteration": self.iteration,
            "fields": self.fields.state_dict(),
            "grid": self.grid.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "occ": self.occ.state_dict(),
            "ray_batch": self.ray_batch.state_dict(),
            "views": self.views.state_dict(),
            "rng": ckpt.capture_rng(self.np_rng, None),
            "torch_gen": self.gen.get_state(),
            "history": self.history,
            "wall_time_s": self.wall_time_s,
            "setup_time_s": self.setup_time_s,
            "empty_warned": self._empty_warned,
            "memory_parts": self.memory_report(),
            "roi": self.roi.state_dict(),
        }

    def load_state_dict(self, st: dict) -> None:
        """Continue from a checkpoint's state (bit-identically in deterministic mode)."""
        roi_changed = self.model.load_state_dict(st)  # fields, grid, ROI, iteration
        self.optimizer = build_optimizer(self.cfg, self.fields, self.grid)
        self.optimizer.load_state_dict(st["optimizer"])
        self.grid.attach_optimizer(self.optimizer)
        if roi_changed:  # the checkpoint's ROI: an occupancy grid over it
            o = self.occ
            self.volumetric.occ = self._occupancy_grid(self.roi, self.roi.half, o.resolution, o.update_every,
                                                       o.occ_thre, o.step_size)
        self.occ.load_state_dict(st["occ"])
        self.ray_batch.load_state_dict(st["ray_batch"])
        self.views.load_state_dict(st["views"])
        ckpt.restore_rng(st["rng"], self.np_rng, None)
        self.gen.set_state(st["torch_gen"].to("cpu", torch.uint8))  # map_location may have moved it
        self.history = st["history"]
        self.wall_time_s = float(st.get("wall_time_s", 0.0))
        self.setup_time_s = float(st.get("setup_time_s", 0.0))
        self._empty_warned = st.get("empty_warned", -10**9)
        self.memory_parts = [dict(p) for p in st.get("memory_parts", [])]
        self._part_start = self.iteration

    def save(self, keep_last: Optional[int] = None, writer=None) -> Optional[str]:
        """Write a checkpoint of the current state to ``<run>/checkpoints``; returns its path. With a
        :class:`~adele.train.previews.BackgroundWriter`, the state is copied to host memory here and
        written on the writer's thread (``writer.wait()`` before relying on the file)."""
        if self.run_dir is None:
            return None
        if keep_last is None:
            keep_last = int(self.cfg.train.keep_checkpoints)
        d = os.path.join(self.run_dir, "checkpoints")
        if writer is None:
            return ckpt.save_checkpoint(d, self.iteration, self.state_dict(), keep_last=keep_last)
        writer.submit(ckpt.save_checkpoint, d, self.iteration, ckpt.host_copy(self.state_dict()), keep_last=keep_last)
        return ckpt.checkpoint_path(d, self.iteration)
