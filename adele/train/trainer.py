"""The ADELE training loop (paper §3.3-3.5, App. A) -- plain PyTorch, no framework.

One optimiser step (:meth:`Trainer.step`) reads top-down::

    lambda_mesh, lambda_vol = schedule.weights(it);  N ~ U{1..3}
    sdf   = grid.force_cage_positive(SDF(grid.points))          # SDF at tet vertices, cage > 0
    mesh  = marching_tets(grid.points, topology, sdf)            # watertight mesh, differentiable
    for each of grad_accum micro-batches of batch_images views:
        pos   = cameras.world_to_clip(mesh.verts)                # clip coords for all views
        rast  = rasterize(pos, faces)                            # + interpolate position / normal
        x_i   = offset_sample(t0, n, o, d, sigma, N)             # depth-offset samples
        rgb   = sum_i w_i colour(x_i, d, n); antialias(rgb, coverage)
        loss  = lambda_mesh (10 L1 + 1 mask MSE [+ fairness]) + lambda_vol NeuS(rays)
        loss.backward()        # per micro-batch; mesh-vertex grads accumulate on a detached leaf
    mesh.verts.backward(accumulated grad)   # one backward through MT + SDF at the grid vertices
    AdamW step (grid points lr 1e-4, everything else 1e-2); grid EMA stats; clamp
    densify / prune / Delaunay rebuild per schedule

The marching-tets mesh is shared by the micro-batches of one step (the parameters do not change
between them, so this equals per-micro-batch extraction) and its graph is backpropagated once.

Large / unbounded scenes (paper §4.5, App. B; ``configs/large_scene.yaml``, every option off by default):
``grid.roi_from_cameras`` makes the ROI a cube around the mean camera position (tet grid, hash grid,
occupancy grid, base SDF); ``model.residual_sdf`` with ``model.base_mesh`` / ``model.base_depth``
initialises the SDF as a distilled base grid s0 plus 0.1 x a residual hash-grid SDF
(:meth:`Trainer.init_base_sdf`); ``model.background_model=env`` explains pixels whose ray misses the
mesh (and the volumetric remainder) by an environment map of the view direction;
``model.appearance=unisdf`` and ``model.embedding_dim`` switch the colour model to UniSDF's blend with
per-image codes (novel views: their mean). ``evaluate`` then also reports ``eval.chamfer_crop=roi``
Chamfer and background / foreground PSNR when the scene has ``meta['eval_masks']``.

Every stage runs inside a named :class:`adele.train.timers.StageTimers` context; ``adele-profile``
enables them (with device syncs), normal training leaves them off (no syncs added).

Run directory (see :func:`train`): ``config.yaml``, ``checkpoints/``, ``previews/``, ``mesh.ply``,
``metrics.json``, ``train.log``, ``history.json``, ``curves.png``.

Conventions: docs/conventions.md (normalised world space, OpenCV cameras, SDF negative inside).
"""

from __future__ import annotations

import json
import logging
import math
import os
import random
import signal
import time
from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch
from torch import nn

from adele.config import Config, save_config, to_dict
from adele.data.paths import near_data
from adele.train import checkpoint as ckpt
from adele.train.losses import fairness, mask_mse, photo_l1
from adele.train.render import (EmptyMeshError, rasterize_views, render_mesh, shade_views, vertex_normals,
                                visible_faces)
from adele.train.schedule import Schedule
from adele.train.distributed import SINGLE, average_gradients, broadcast_object, or_reduce_, shard, shard_rays
from adele.train.loggers import open_logger, training_scalars
from adele.train.timers import StageTimers
from adele.eval.crop import roi_chamfer

log = logging.getLogger("adele.train")
# per-iteration statistics: written to <run>/train.log only (the console shows them in the tqdm bar)
plog = logging.getLogger("adele_progress")
plog.propagate = False


class TrainingError(RuntimeError):
    """Training cannot continue (the message says why and where the last good checkpoint is)."""


class NonFiniteLossError(TrainingError):
    """The loss (or a gradient) became NaN/inf; no optimiser step was taken with it."""


# ---------------------------------------------------------------------------------------- model


@dataclass(frozen=True)
class ROI:
    """Region of interest in normalised world space: a ball (``kind="sphere"``, radius ``half``) or an
    axis-aligned cube (``kind="cube"``, half side ``half``) around ``center``."""

    kind: str
    center: tuple
    half: float

    @property
    def aabb(self) -> list:
        return [[c - self.half for c in self.center], [c + self.half for c in self.center]]


def scene_roi(cfg: Config, cameras=None) -> ROI:
    """The ROI of a run: ``grid.roi`` / ``grid.radius`` around the origin, or, with
    ``grid.roi_from_cameras`` (paper App. B), the cube of side ``roi_scale`` x the median distance of
    the cameras to their mean position, centred there."""
    g = cfg.grid
    if not g.roi_from_cameras:
        return ROI(g.roi, (0.0, 0.0, 0.0), float(g.radius))
    if cameras is None or len(cameras) == 0:
        raise ValueError("grid.roi_from_cameras needs the training cameras")
    c = cameras.centers.double()
    center = c.mean(0)
    d = float((c - center).norm(dim=-1).median())
    if not d > 0:  # one camera (e.g. the stub scene of adele-export; the checkpoint's ROI is restored)
        log.warning("grid.roi_from_cameras: the cameras do not span a ROI; using a cube of half side "
                    "grid.radius = %g", g.radius)
        return ROI("cube", tuple(float(x) for x in center), float(g.radius))
    return ROI("cube", tuple(float(x) for x in center), 0.5 * float(g.roi_scale) * d)


def _choice(value, options, key):
    from adele.config import ConfigError

    if value not in options:
        raise ConfigError(f"{key}: expected one of {', '.join(options)}, got {value!r}")


class AdeleFields(nn.Module):
    """SDF network (one hash grid for SDF + appearance features), colour network, NeuS inverse
    variance s and the learnable depth-offset sharpness sigma (:mod:`adele.model.fields`).

    Large-scene options (paper App. B, all off by default): ``model.residual_sdf`` (SDF = static base
    grid s0 + 0.1 x residual hash-grid SDF, :class:`~adele.model.fields.ResidualSDF`),
    ``model.appearance=unisdf`` (:class:`~adele.model.appearance.UniSDFAppearance`),
    ``model.embedding_dim`` > 0 (per-image :class:`~adele.model.appearance.AppearanceEmbeddings`,
    ``num_images`` of them) and ``model.background_model=env``
    (:class:`~adele.model.background.EnvironmentMap`). ``roi`` (:class:`ROI`) gives the box of the hash
    grid (default: the ball of radius ``model.bound``)."""

    def __init__(self, cfg: Config, roi: Optional[ROI] = None, num_images: int = 1):
        super().__init__()
        from adele.model import fields as F

        m = cfg.model
        _choice(m.appearance, ("default", "unisdf"), "model.appearance")
        _choice(m.background_model, ("constant", "env"), "model.background_model")
        _choice(m.embedding_novel, ("mean", "zero"), "model.embedding_novel")
        enc = dict(n_levels=m.n_levels, n_features_per_level=m.n_features_per_level,
                   log2_hashmap_size=m.log2_hashmap_size, base_resolution=m.base_resolution,
                   max_resolution=m.max_resolution, warp_regather=m.hashgrid_regather)
        box = dict(bound=m.bound) if roi is None or not cfg.grid.roi_from_cameras else dict(aabb=roi.aabb)
        net = dict(encoding=enc, backend=m.backend, hidden_dim=m.sdf_hidden, n_hidden_layers=m.sdf_layers,
                   feature_dim=m.geo_feat_dim, include_xyz=m.include_xyz, gradient_mode=m.normals, fd_eps=m.fd_eps)
        if m.residual_sdf:
            self.sdf_net = F.ResidualSDF(lambda_res=m.lambda_res, base_resolution_grid=m.base_grid_resolution,
                                         **box, **net)
        else:
            self.sdf_net = F.SDFNetwork(sphere_radius=m.sphere_radius, **box, **net)
        self.embed_dim = int(m.embedding_dim)
        self.embeddings = None
        if self.embed_dim > 0:
            from adele.model.appearance import AppearanceEmbeddings

            self.embeddings = AppearanceEmbeddings(max(int(num_images), 1), self.embed_dim, mode=m.embedding_novel,
                                                   seed=cfg.train.seed)
        self.unisdf = m.appearance == "unisdf"
        if self.unisdf:
            from adele.model.appearance import UniSDFAppearance

            self.color_net = UniSDFAppearance(feature_dim=m.geo_feat_dim, embedding_dim=self.embed_dim,
                                              hidden_dim=m.app_hidden, n_hidden_layers=m.app_layers,
                                              blend_hidden=m.blend_hidden, blend_layers=m.blend_layers,
                                              sh_degree=m.sh_degree)
        else:
            self.color_net = F.ColorNetwork(feature_dim=m.geo_feat_dim + self.embed_dim, hidden_dim=m.color_hidden,
                                            n_hidden_layers=m.color_layers, view_degree=m.view_sh_degree,
                                            normal_degree=m.sh_degree)
        self.env = None
        if m.background_model == "env":
            from adele.model.background import EnvironmentMap

            self.env = EnvironmentMap(m.env_levels, m.env_features, m.env_log2_hashmap_size, m.env_base_resolution,
                                      m.env_max_resolution, m.env_hidden, up=m.env_up)
        if m.shade_precision not in ("float32", "bfloat16"):
            raise ValueError(f"model.shade_precision must be float32 or bfloat16, got {m.shade_precision!r}")
        self.shade_bf16 = m.shade_precision == "bfloat16"
        self.variance = F.NeuSVariance(m.inv_variance_init)
        self.offset_sigma = F.OffsetSigma(m.offset_sigma_init)

    def sdf(self, x: torch.Tensor) -> torch.Tensor:
        """SDF [P] at world points x [P,3]."""
        return self.sdf_net(x)[0].reshape(-1)

    def sdf_grad_feat(self, x: torch.Tensor, create_graph: bool):
        """NeuS field interface: (sdf [P], grad [P,3], feat [P,F]) (model.normals: analytic | fd). With
        the UniSDF appearance ``feat`` also carries the ROI-normalised position (its last 3 columns)."""
        s, f, g = self.sdf_net.forward_with_gradient(x, create_graph=create_graph)
        if self.unisdf:
            f = torch.cat([f, self._p(x).to(f.dtype)], -1)
        return s, g, f

    def _p(self, x):
        """ROI-normalised position (the hash grid's box mapped to [-1, 1]^3; the box is a checkpointed buffer)."""
        net = self.sdf_net
        aabb = (net.aabb if hasattr(net, "aabb") else net.encoding.aabb).to(x.dtype)
        return (x - (aabb[0] + aabb[1]) / 2) / ((aabb[1] - aabb[0]).max() / 2)

    def _embedding(self, n: int, embedding):
        if self.embeddings is None:
            return None
        if embedding is None:
            embedding = self.embeddings.novel(1)
        return embedding.expand(n, self.embed_dim) if embedding.shape[0] == 1 else embedding

    def color(self, feat, view_dir, normal, embedding=None):
        """Colour from the SDF network's features (NeuS branch: ``feat`` of :meth:`sdf_grad_feat`).
        ``embedding``: [P,E] or [1,E] per-image code (None: the novel-view code)."""
        e = self._embedding(feat.shape[0], embedding)
        if self.unisdf:
            return self.color_net(feat[..., -3:], feat[..., :-3], view_dir, normal, e)
        if e is not None:
            feat = torch.cat([feat, e.to(feat.dtype)], -1)
        return self.color_net(feat, view_dir, normal)

    def shade(self, x: torch.Tensor, view_dir: torch.Tensor, normal: torch.Tensor, embedding=None) -> torch.Tensor:
        """Colour [P,3] of points x seen along unit ``view_dir`` with unit ``normal`` (Eq. 1 / UniSDF);
        ``embedding`` as :meth:`color`."""
        _, feat = self.sdf_net(x)
        e = self._embedding(x.shape[0], embedding)
        if self.unisdf:
            return self.color_net(self._p(x), feat, view_dir, normal, e)
        if e is not None:
            feat = torch.cat([feat, e.to(feat.dtype)], -1)
        return self.color_net(feat, view_dir, normal)

    def shade_pixels(self, x: torch.Tensor, view_dir: torch.Tensor, normal: torch.Tensor, embedding=None) -> torch.Tensor:
        """:meth:`shade` for ``x [P,N,3]``, N samples per pixel sharing the pixel's unit ``view_dir [P,3]``,
        ``normal [P,3]`` and ``embedding`` ([P,E], [1,E] or None) -> rgb [P,N,3]. The direction encodings
        run once per pixel (``ColorNetwork.forward_grouped``); the UniSDF appearance expands instead.
        ``model.shade_precision=bfloat16`` runs it under ``torch.autocast`` (bf16 matmuls / activations);
        the result is float32 either way."""
        P, N = x.shape[0], x.shape[1]
        with torch.autocast(x.device.type, dtype=torch.bfloat16, enabled=self.shade_bf16):
            e = self._embedding(P, embedding)
            if self.unisdf:
                ex = (lambda t: t[:, None].expand(P, N, t.shape[-1]).reshape(P * N, t.shape[-1]))
                rgb = self.shade(x.reshape(-1, 3), ex(view_dir), ex(normal), None if e is None else ex(e))
            else:
                _, feat = self.sdf_net(x.reshape(-1, 3))
                rgb = self.color_net.forward_grouped(feat.reshape(P, N, feat.shape[-1]), view_dir, normal, e)
        return rgb.float().reshape(P, N, 3)

    def background(self, dirs: torch.Tensor) -> torch.Tensor:
        """Environment colour [M,3] for unit ray directions [M,3] (needs ``model.background_model=env``)."""
        return self.env(dirs)

    def sigma(self) -> torch.Tensor:
        return self.offset_sigma()

    @torch.no_grad()
    def sdf_chunked(self, x: torch.Tensor, chunk: int = 1 << 17) -> torch.Tensor:
        if x.shape[0] == 0:
            return x[:, 0]
        return torch.cat([self.sdf(x[s:s + chunk]) for s in range(0, x.shape[0], chunk)], 0)


def _cover_roi_clip_planes(scene, roi: ROI) -> None:
    """Raise the far plane of both splits' cameras (in place) so it covers the whole ROI cube from every
    camera (the loaders size near/far for the ball of radius 0.6 around the origin)."""
    corners = torch.tensor([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=torch.float64)
    corners = corners * roi.half + torch.tensor(roi.center, dtype=torch.float64)
    for views in (scene.train, scene.test):
        if len(views) == 0:
            continue
        c = views.cameras.centers.double()
        need = float(torch.cdist(c, corners).max()) * 1.05
        if need > views.cameras.far:
            views.cameras.far = need


def clip_vertex_grads(g: torch.Tensor, factor: float) -> torch.Tensor:
    """Scale rows of the mesh-vertex gradient [K,3] whose norm exceeds ``factor`` x the median of the
    nonzero row norms down to that bound (a guard against isolated spikes from near-degenerate
    marching-tets triangles; typical steps have max/median ~1e2, q99/median ~30)."""
    if g.shape[0] == 0:
        return g
    n = g.norm(dim=1)
    # the median of the nonzero norms without compacting them (a host sync): sorted ascending, the c
    # nonzero norms are the last c entries, and torch.median's lower middle of those is entry K - c + (c-1)//2.
    # NaN rows count as zero here (as n > 0 is False for them); a NaN gradient stops the step later anyway
    n0 = torch.nan_to_num(n, nan=0.0)
    c = (n0 > 0).sum()
    k = n0.numel() - c + torch.div(c - 1, 2, rounding_mode="floor")
    med = torch.sort(n0).values.gather(0, k.clamp(0, max(n0.numel() - 1, 0)).reshape(1)).reshape(())
    thr = factor * med
    # no nonzero row (c = 0): thr = 0, and every row is zero, so g comes back unchanged
    return g * (thr / n.clamp_min(1e-30)).clamp(max=1.0)[:, None]


def build_optimizer(cfg: Config, fields: AdeleFields, grid, fused: Optional[bool] = None) -> torch.optim.Optimizer:
    """AdamW, betas (0.9, 0.99): grid positions lr ``grid.lr`` (1e-4, no decay), networks lr
    ``train.lr`` (1e-2) with ``train.weight_decay``, the two scalars without decay; the environment
    model (``train.lr_background``) and the per-image embeddings (``train.lr_embedding``, no decay) in
    groups of their own when present. ``fused``: torch's fused AdamW kernels (None: on CUDA)."""
    t = cfg.train
    net_params = list(fields.sdf_net.parameters()) + list(fields.color_net.parameters())
    groups = [
        {"params": [grid.points], "lr": cfg.grid.lr, "weight_decay": 0.0, "name": "tet_points"},
        {"params": net_params, "lr": t.lr, "weight_decay": t.weight_decay, "name": "networks"},
        {"params": list(fields.variance.parameters()), "lr": t.lr_inv_variance or t.lr, "weight_decay": 0.0,
         "name": "inv_variance"},
        {"params": list(fields.offset_sigma.parameters()), "lr": t.lr_offset_sigma or t.lr, "weight_decay": 0.0,
         "name": "offset_sigma"},
    ]
    if fields.env is not None:  # large scenes (paper App. B: lr 0.05)
        groups.append({"params": list(fields.env.parameters()), "lr": t.lr_background or t.lr,
                       "weight_decay": t.weight_decay, "name": "background"})
    if fields.embeddings is not None:
        groups.append({"params": list(fields.embeddings.parameters()), "lr": t.lr_embedding or t.lr,
                       "weight_decay": 0.0, "name": "embeddings"})
    for grp in groups:
        grp["base_lr"] = grp["lr"]
    # on CUDA one fused kernel per parameter group instead of torch's foreach ops (~10 passes over every
    # parameter and its moments per step; the hash table alone is 16.8M floats at the paper's size)
    if fused is None:
        fused = all(p.is_cuda for grp in groups for p in grp["params"])
    return torch.optim.AdamW(groups, betas=tuple(t.betas), eps=1e-15, fused=True if fused else None)


class ViewSampler:
    """Epoch-wise random permutation of the training views (numpy Generator; checkpointable)."""

    def __init__(self, n: int, rng: np.random.Generator):
        self.n, self.rng = n, rng
        self.perm = np.zeros(0, np.int64)
        self.pos = 0

    def next(self, k: int) -> list:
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


# -------------------------------------------------------------------------------------- trainer


@dataclass
class TrainResult:
    status: str  # completed | interrupted | diverged
    iteration: int
    run_dir: str
    metrics: Optional[dict] = None


class Trainer:
    """Holds model, grid, optimiser and the training state; :meth:`step` runs one iteration."""

    def __init__(self, cfg: Config, scene, device, run_dir: Optional[str] = None, timers: Optional[StageTimers] = None,
                 build_grid: bool = True, dist=None):
        from adele.device import resolve_device
        from adele.model.neus import DynamicRayBatch, OccupancyGrid, default_step_size
        from adele.model.tetgrid import TetGrid

        self.cfg = cfg
        self.scene = scene
        self.device = resolve_device(device)
        dev = self.device.torch
        self.dev = dev
        self.run_dir = run_dir
        self.timers = timers or StageTimers(False, dev)
        self.dist = dist or SINGLE  # torch.distributed context (adele.train.distributed); SINGLE = one process
        self.schedule = Schedule(cfg)
        t = cfg.train
        torch.manual_seed(t.seed)
        np.random.seed(t.seed % (2**32))
        random.seed(t.seed)  # checkpointed with the others: two fresh runs of one config hold the same state
        self.np_rng = np.random.default_rng(t.seed)
        self.gen = torch.Generator(device=dev).manual_seed(t.seed + 1)
        if t.deterministic:
            torch.use_deterministic_algorithms(True, warn_only=True)
        if self.device.is_cuda:  # process-wide flag, so set it either way (no leak between trainers)
            torch.backends.cuda.matmul.allow_tf32 = bool(t.tf32)

        tr = scene.train
        # seconds of each part of the build, logged at the end (the H100 run's log shows 6-8 s between the
        # first triangulation and the first step that nothing else accounts for)
        clock, parts = [time.perf_counter()], []

        def lap(name):
            clock.append(time.perf_counter())
            parts.append(f"{name} {clock[-1] - clock[-2]:.2f} s")

        self.roi = scene_roi(cfg, tr.cameras)
        self.fields = AdeleFields(cfg, self.roi, num_images=len(tr)).to(dev)
        lap("fields")
        # build_grid=False skips the initial triangulation (a checkpoint is loaded next)
        roi_kw = {}
        if cfg.grid.roi_from_cameras:
            roi_kw = dict(roi="cube", radius=self.roi.half, half_extent=self.roi.half, center=self.roi.center)
            log.info("ROI: cube of half side %.4f around (%.4f, %.4f, %.4f)", self.roi.half, *self.roi.center)
        self.grid = TetGrid.from_config(cfg.grid, device=dev, build=build_grid, **roi_kw)
        lap("grid")
        self.topology = None
        self._topo_version = -1
        self.optimizer = build_optimizer(cfg, self.fields, self.grid)
        self.grid.attach_optimizer(self.optimizer)
        lap("optimizer")
        r = cfg.render
        roi_r = self.roi.half if cfg.grid.roi_from_cameras else cfg.grid.radius
        step = r.step_size if r.step_size is not None else default_step_size(roi_r)
        self.occ = OccupancyGrid(roi_radius=roi_r, resolution=r.occ_resolution,
                                 roi="ball" if self.roi.kind == "sphere" else "cube", center=self.roi.center,
                                 update_every=r.occ_update_every, occ_thre=r.occ_threshold, step_size=step).to(dev)
        self.ray_batch = DynamicRayBatch(start_rays=r.rays_init, target_samples=r.target_samples,
                                         max_rays=r.rays_max, min_rays=r.rays_min)
        if cfg.grid.roi_from_cameras:
            _cover_roi_clip_planes(scene, self.roi)
        if build_grid and cfg.model.residual_sdf:
            self.init_base_sdf()
        lap("occupancy grid and base SDF")
        # data on the device
        self.images = tr.images.to(dev)
        self.masks = tr.masks.to(dev) if (tr.masks is not None and cfg.data.use_masks) else None
        self.cams = tr.cameras.to(dev).precompute()  # micro-batch subsets gather their clip matrices
        # training renders skip back faces when every training camera is outside the grid's hull: a closed
        # marching-tets mesh seen from free space shows none, so the images are the same (up to exact depth
        # ties at silhouettes) for about half the rasterizer's triangle work
        self.cull_backfaces = bool(self.grid.outside_hull(tr.cameras.centers).all())
        self.Kinv = self.cams.K_inv()
        self.background = scene.background.to(dev, torch.float32)
        lap("images to the device")
        log.info("trainer build %.2f s: %s", clock[-1] - clock[0], ", ".join(parts))
        # data.background=random (with masks): every training image / ray gets a fresh random background
        # colour, GT recomposited as img + (b - background) (1 - mask) (instant-nsr-pl's NeRF-synthetic
        # setting; keeps the colour network from saturating towards a constant background colour)
        self.random_bg = (scene.meta.get("background_mode") == "random" and self.masks is not None
                          and self.fields.env is None)
        self.views = ViewSampler(len(tr), self.np_rng)
        self.iteration = 0
        self.history = {k: [] for k in ("it", "loss", "psnr", "points", "faces", "lambda_mesh", "lambda_vol",
                                        "sigma", "inv_s", "time_s")}
        self.wall_time_s = 0.0  # training-loop seconds, summed over the processes of a resumed run
        self.setup_time_s = 0.0  # seconds before the loop (trainer build, first triangulation), summed likewise
        self._empty_warned = -10**9
        self.last = {}
        # memory high-water marks of the earlier processes of a resumed run (one dict per part)
        self.memory_parts: list = []
        self._part_start = 0

    def memory_report(self) -> list:
        """Peak memory of every part of the run (the earlier processes of a resumed run, then this one so
        far): dicts with ``from_iteration``, ``to_iteration`` and :func:`adele.device.peak_memory`'s keys."""
        from adele.device import peak_memory

        now = dict(from_iteration=self._part_start, to_iteration=self.iteration, **peak_memory(self.dev))
        return [dict(p) for p in self.memory_parts] + [now]

    # ---------------------------------------------------------------------------- helpers
    def tet_topology(self):
        from adele.ops.marching_tets import TetTopology

        if self.topology is None or self._topo_version != self.grid.tets_version or self.grid.needs_rebuild:
            if self.grid.needs_rebuild or self.grid.num_tets == 0:
                self.grid.rebuild(self.iteration)
            self.topology = TetTopology.build(self.grid.tets, self.grid.num_points)
            self._topo_version = self.grid.tets_version
        return self.topology

    def extract_mesh(self, grad: bool = True):
        """SDF at the grid vertices (cage forced positive) -> marching tets. Returns MTMesh."""
        from adele.ops.marching_tets import marching_tets

        T = self.timers
        topo = self.tet_topology()
        with T("sdf_grid"):
            if grad:
                sdf = self.fields.sdf(self.grid.points)
            else:
                sdf = self.fields.sdf_chunked(self.grid.points.detach())
            sdf = self.grid.force_cage_positive(sdf)
        with T("marching_tets"):
            pts = self.grid.points if grad else self.grid.points.detach()
            return marching_tets(pts, topo, sdf.contiguous())

    def init_base_sdf(self) -> None:
        """Distil the base SDF s0 of ``model.residual_sdf`` (paper App. B) from ``model.base_mesh``, or from
        a TSDF fusion of the depth maps in ``model.base_depth``, into the residual SDF's static grid."""
        from adele.model.base_sdf import load_mesh, mesh_to_sdf_grid

        m, scene = self.cfg.model, self.scene
        T = scene.normalization.double()
        t0 = time.perf_counter()
        if m.base_mesh:
            path = near_data(m.base_mesh, self.cfg.data.path)
            v, f = load_mesh(path)
            if m.base_mesh_space == "original":
                v = v @ T[:3, :3].numpy().T + T[:3, 3].numpy()
            elif m.base_mesh_space != "normalized":
                from adele.config import ConfigError

                raise ConfigError(f"model.base_mesh_space: expected original or normalized, got {m.base_mesh_space!r}")
            src = path
        elif m.base_depth:
            from adele.data.tsdf import load_depth_maps, tsdf_fusion

            path = near_data(m.base_depth, self.cfg.data.path)
            depth, conf = load_depth_maps(path, scene.train.names)
            scale = float(torch.linalg.det(T[:3, :3]).abs() ** (1.0 / 3.0))  # dataset units -> normalised
            lo, hi = np.asarray(self.roi.aabb)
            pad = 2 * m.tsdf_voxel
            vol = tsdf_fusion(depth * scale, scene.train.cameras, aabb=np.stack([lo - pad, hi + pad]),
                              voxel_size=m.tsdf_voxel, trunc=m.tsdf_trunc, confidence=conf,
                              keep_fraction=m.tsdf_keep_fraction)
            v, f = vol.mesh()
            src = f"TSDF fusion of {path} ({len(f)} faces)"
        else:
            log.warning("model.residual_sdf without model.base_mesh or model.base_depth: the base SDF s0 is 0")
            return
        if len(f) == 0:
            raise TrainingError(f"base SDF: {src} has no triangles inside the ROI")
        grid = mesh_to_sdf_grid(v, f, self.fields.sdf_net.aabb.cpu(), m.base_grid_resolution, sign=m.base_sign,
                                device=self.dev)
        self.fields.sdf_net.set_base_grid(grid.to(self.dev))
        if not bool((grid < 0).any()) or not bool((grid > 0).any()):
            log.warning("base SDF from %s has one sign everywhere in the ROI (no surface inside it)", src)
        log.info("base SDF: %d^3 grid from %s in %.1f s", m.base_grid_resolution, src, time.perf_counter() - t0)

    def sample_rays(self, n: int, views=None):
        """``n`` random training pixels (all views, or only the training views ``views``): rays, colours,
        masks (pixel centres); with ``views`` also the view id of every ray (``"view"``)."""
        N, H, W = self.images.shape[:3]
        g = self.gen
        if views is None:
            v = torch.randint(0, N, (n,), device=self.dev, generator=g)
        else:
            vt = torch.as_tensor(views, dtype=torch.long, device=self.dev)
            v = vt[torch.randint(0, len(vt), (n,), device=self.dev, generator=g)]
        i = torch.randint(0, H, (n,), device=self.dev, generator=g)
        j = torch.randint(0, W, (n,), device=self.dev, generator=g)
        uv1 = torch.stack([j.float() + 0.5, i.float() + 0.5, torch.ones_like(i, dtype=torch.float32)], -1)
        d_cam = torch.einsum("nij,nj->ni", self.Kinv[v], uv1)
        d = torch.einsum("nij,nj->ni", self.cams.c2w[v, :3, :3], d_cam)
        d = d / d.norm(dim=-1, keepdim=True)
        o = self.cams.c2w[v, :3, 3]
        out = {"rays_o": o.contiguous(), "rays_d": d.contiguous(), "rgb": self.images[v, i, j]}
        if self.masks is not None:
            out["mask"] = self.masks[v, i, j]
        if self.random_bg:
            b = torch.rand(n, 3, device=self.dev, generator=g)
            out["rgb"] = out["rgb"] + (b - self.background) * (1.0 - out["mask"][:, None])
            out["bg_color"] = b
        if views is not None:
            out["view"] = v
        return out

    def volumetric_start(self) -> Optional[dict]:
        """The start of the next micro-batch's NeuS branch: its rays and jitter drawn and its ray march queued
        up to the march's host read (:meth:`OccupancyGrid.sample_start`), for :meth:`volumetric_loss`
        (``started=``). The step queues mesh-branch work before that read, so it does not drain the device
        queue. None with per-image embeddings (their rays are rendered view by view)."""
        if self.fields.embeddings is not None:
            return None
        r = self.cfg.render
        batch = shard_rays(self.sample_rays(self.ray_batch.num_rays), self.dist)
        jit = torch.rand(batch["rays_o"].shape[0], device=batch["rays_o"].device, generator=self.gen)
        start = self.occ.sample_start(batch["rays_o"], batch["rays_d"], None, self.cams.near, self.cams.far,
                                      r.max_samples_per_ray, jit)
        return {"batch": batch, "jitter": jit, "samples": start}

    def volumetric_loss(self, it: int, views=None, started: Optional[dict] = None):
        """NeuS branch of one micro-batch -> (losses, out) (:func:`adele.model.neus.volumetric_step`).

        Rays are drawn from all training views; with per-image appearance embeddings they are drawn
        from this micro-batch's ``views`` instead and rendered view by view (the colour function of a
        NeuS render takes no per-ray input, so each view's render binds its own embedding). The
        background is the environment model when there is one. ``started``: this micro-batch's
        :meth:`volumetric_start` (its rays, jitter and queued march; the same random draws in the same
        order as without it)."""
        from adele.model.neus import cos_anneal_ratio, neus_losses, render_rays, volumetric_step

        t, r = self.cfg.train, self.cfg.render
        bg = self.fields.background if self.fields.env is not None else self.background
        common = dict(near=self.cams.near, far=self.cams.far, max_samples=r.max_samples_per_ray)
        if self.fields.embeddings is None:
            if started is None:
                started = self.volumetric_start()
            return volumetric_step(
                self.fields, self.fields.color, self.fields.variance, self.occ, started["batch"], it,
                ray_batch=self.ray_batch, cos_anneal_end=r.cos_anneal_end, bg_color=bg,
                lambda_photo=t.lambda_photo, lambda_mask=t.lambda_mask, lambda_eik=t.lambda_eik,
                update_grid=False, generator=self.gen, jitter=started["jitter"], samples=started["samples"],
                **common)
        if views is None:
            views = shard(self.views.next(int(t.batch_images)), self.dist)
        n = max(self.ray_batch.num_rays // max(self.dist.world_size, 1), 1)
        batch = self.sample_rays(n, views=views)
        jit = torch.rand(n, device=self.dev, generator=self.gen)
        ratio = cos_anneal_ratio(it, r.cos_anneal_end)
        order, parts = [], []
        for v in sorted(set(int(x) for x in views)):
            sel = torch.nonzero(batch["view"] == v).squeeze(1)
            if sel.numel() == 0:
                continue
            e = self.fields.embeddings([v])

            def color_fn(feat, d, nrm, e=e):
                return self.fields.color(feat, d, nrm, e)

            parts.append(render_rays(batch["rays_o"][sel], batch["rays_d"][sel], self.fields, color_fn,
                                     self.fields.variance, self.occ, bg_color=batch.get("bg_color", bg),
                                     cos_anneal_ratio=ratio, jitter=jit[sel], **common))
            order.append(sel)
        sel = torch.cat(order)
        out = {k: torch.cat([p[k] for p in parts], 0) for k in ("rgb", "opacity", "depth_t", "normal", "eikonal_grad")}
        out["num_samples"] = sum(int(p["num_samples"]) for p in parts)
        mask = batch["mask"][sel] if "mask" in batch else None
        losses = neus_losses(out, batch["rgb"][sel], mask, t.lambda_photo, t.lambda_mask, t.lambda_eik)
        self.ray_batch.update(out["num_samples"], n)
        return losses, out

    def _device_index(self, idx: list) -> torch.Tensor:
        """The view ids ``idx`` as a long tensor on the training device, copied without a host sync (CUDA:
        from pinned memory, non-blocking; indexing a CUDA tensor with a Python list instead copies the list
        and waits for the device once per indexed tensor)."""
        t = torch.as_tensor(idx, dtype=torch.long)
        if self.dev.type == "cuda":
            return t.pin_memory().to(self.dev, non_blocking=True)
        return t.to(self.dev)

    # ---------------------------------------------------------------------------- one step
    def step(self) -> dict:
        """One optimiser step at ``self.iteration`` (then increments it). Returns float stats."""
        cfg, T, it = self.cfg, self.timers, self.iteration
        t, r = cfg.train, cfg.render
        lam_mesh, lam_vol = self.schedule.weights(it)
        n_off = self.schedule.offset_samples(self.np_rng)
        stats = {"lambda_mesh": lam_mesh, "lambda_vol": lam_vol, "n_offset": n_off}
        accum = max(int(t.grad_accum), 1)

        # the SDF network's weight-normalised weights are built once for all of this step's evaluations (grid
        # vertices, micro-batches, NeuS samples) and their gradients propagated once, before the optimiser
        with self.fields.sdf_net.share_weights() as shared:  # discarded if the step fails before finish()
            # -- SDF at the tet vertices -> marching tets (shared by the micro-batches)
            mesh, verts_leaf = None, None
            if lam_mesh > 0:
                mesh = self.extract_mesh(grad=True)
                if mesh.num_faces == 0:
                    if lam_vol <= 0:
                        raise EmptyMeshError(
                            f"iteration {it}: marching tets produced an empty mesh (the SDF has the same sign at "
                            "every grid vertex) and the volumetric branch is off, so nothing can recover it. Turn "
                            "on render.volumetric, check the scene normalisation, or raise model.sphere_radius.")
                    if it - self._empty_warned >= 100:
                        log.warning("iteration %d: empty mesh; training the volumetric branch only until the "
                                    "surface reappears", it)
                        self._empty_warned = it
                    mesh = None
                else:
                    verts_leaf = mesh.verts.detach().requires_grad_(True)
                    # positions + vertex normals, shared by the micro-batches: a leaf whose gradient they
                    # accumulate, propagated to verts_leaf once after them (instead of a vertex-normal graph per
                    # micro-batch: ~60 small ops each, over all faces)
                    with T("interpolate"):
                        attr_full = torch.cat([verts_leaf, vertex_normals(verts_leaf, mesh.faces)], -1).contiguous()
                        attr_leaf = attr_full.detach().requires_grad_(True)
            stats["faces"] = mesh.num_faces if mesh is not None else 0

            if lam_vol > 0:
                with T("occupancy"):
                    self.occ.update(self.fields.sdf_net, self.fields.variance, it, generator=self.gen)

            # loss and PSNR stay on the device until one host read after the micro-batches (a host read per
            # micro-batch would stall the GPU queue each time)
            loss_sum, psnr_acc, n_psnr, vol_psnr = None, None, 0, None
            terms = {}  # loss terms (detached device scalars summed over the micro-batches): stats["loss_<term>"]
            seen = None  # faces rasterized in any micro-batch (for the next prune)

            def add_term(name, v):
                terms[name] = v.detach() if name not in terms else terms[name] + v.detach()

            def rasterize_next():  # views, their device ids and the rasterization of the next micro-batch
                with T("data"):
                    ids = shard(self.views.next(int(t.batch_images)), self.dist)  # this rank's views
                    ids_t = self._device_index(ids)  # (indexing with the list would sync once per tensor)
                rp = rasterize_views(verts_leaf, mesh.faces, self.cams[ids_t], timers=T,
                                     cull_backfaces=self.cull_backfaces, vertex_attr=attr_leaf)
                return ids, ids_t, rp

            # micro-batch k + 1 is rasterized before micro-batch k is shaded: the covered-pixel count of k that
            # shade_views reads then waits for k's rasterization only, while the device works on k + 1's (the
            # torch RNG draws keep their order: rasterization draws none)
            pending = rasterize_next() if mesh is not None else None
            for k in range(accum):
                loss = None
                # the NeuS rays of this micro-batch and their march are queued before the mesh shading, so that the
                # march's host read (in volumetric_loss) finds the device busy with that shading instead of draining
                # its queue (H100, DTU 800x600 hybrid step: 199 -> 177 ms; the same computation, with the torch RNG
                # drawing these rays and jitter before the offset samples)
                vol_started = None
                if lam_vol > 0 and mesh is not None:
                    with T("volumetric"):
                        vol_started = self.volumetric_start()
                if mesh is not None:
                    idx, idx_t, rp = pending
                    pending = rasterize_next() if k + 1 < accum else None
                    with T("data"):
                        gt = self.images[idx_t]
                        gtm = self.masks[idx_t] if self.masks is not None else None
                    bg = self.fields.background if self.fields.env is not None else self.background
                    if self.random_bg:
                        bg = torch.rand(len(idx), 3, device=self.dev, generator=self.gen)
                        gt = gt + (bg[:, None, None, :] - self.background) * (1.0 - gtm[..., None])
                    app = self.fields.embeddings(idx) if self.fields.embeddings is not None else None
                    out = shade_views(rp, self.fields.shade_pixels, background=bg, n_samples=n_off,
                                      sigma=self.fields.sigma(), antialias=r.antialias, generator=self.gen, timers=T,
                                      appearance=app, shade_pixels=True, shade_checkpoint=r.shade_checkpoint,
                                      shade_budget=r.shade_budget, depth_normal=False)
                    del rp
                    with T("losses"):
                        l_photo = photo_l1(out["rgb"], gt)
                        l_mesh = t.lambda_photo * l_photo
                        add_term("mesh_photo", l_photo)
                        if gtm is not None and t.lambda_mask > 0:
                            l_mask = mask_mse(out["mask"], gtm)
                            l_mesh = l_mesh + t.lambda_mask * l_mask
                            add_term("mesh_mask", l_mask)
                        if t.lambda_fairness > 0:
                            l_fair = fairness(verts_leaf, mesh.faces)
                            l_mesh = l_mesh + t.lambda_fairness * l_fair
                            add_term("mesh_fairness", l_fair)
                        loss = lam_mesh * l_mesh
                        with torch.no_grad():
                            mse = ((out["rgb"] - gt) ** 2).mean()
                            p = -10 * torch.log10(mse.clamp_min(1e-12))
                            psnr_acc = p if psnr_acc is None else psnr_acc + p
                            n_psnr += 1
                        if r.mesh and self.schedule.prune_ahead(it):  # visibility for the next prune
                            vis = visible_faces(out["rast"][..., 3], mesh.num_faces)
                            seen = vis if seen is None else seen | vis
                if lam_vol > 0:
                    with T("volumetric"):
                        vl, vout = self.volumetric_loss(it, idx if mesh is not None else None, started=vol_started)
                        stats["vol_samples"] = int(vout["num_samples"])
                        vol_psnr = vl["psnr"].float()  # a detached device scalar, read with the step's one host read
                        if mesh is None:
                            p = vol_psnr
                            psnr_acc = p if psnr_acc is None else psnr_acc + p
                            n_psnr += 1
                        for name in ("photo", "mask", "eikonal"):
                            if torch.is_tensor(vl.get(name)):
                                add_term(f"vol_{name}", vl[name])
                        lv = lam_vol * vl["loss"]
                        loss = lv if loss is None else loss + lv
                if loss is None:
                    continue
                loss_sum = loss.detach() if loss_sum is None else loss_sum + loss.detach()
                with T("backward"):
                    (loss / accum).backward()  # a non-finite loss is caught below, before the optimiser step
            if seen is not None:
                with T("losses"):
                    self.grid.mark_visible(mesh.face_tet, mask=seen)
            if mesh is not None and attr_leaf.grad is not None:
                with T("backward"):
                    attr_full.backward(attr_leaf.grad)  # into verts_leaf.grad (positions and normals)
            if mesh is not None and verts_leaf.grad is not None:
                with T("backward"):
                    g = verts_leaf.grad
                    if t.vertex_grad_clip > 0:
                        g = clip_vertex_grads(g, t.vertex_grad_clip)
                    mesh.verts.backward(g)
            with T("backward"):
                shared.finish()

        with T("optimizer"):
            f = self.schedule.lr_factor(it)
            for grp in self.optimizer.param_groups:
                grp["lr"] = grp["base_lr"] * f
            average_gradients([p for grp in self.optimizer.param_groups for p in grp["params"]], self.dist)
            # one host read: loss, PSNR (and the volumetric branch's) and whether the loss and every gradient
            # are finite
            z = torch.zeros((), device=self.dev)
            lt = z if loss_sum is None else loss_sum.float()
            pt = z if psnr_acc is None else psnr_acc.float()
            vt = z if vol_psnr is None else vol_psnr.reshape(())
            lval, pval, gfin, vpsnr, *tvals = torch.stack(
                [lt, pt, self._grads_finite_t().float(), vt] + [v.float().reshape(()) for v in terms.values()]).tolist()
            stats.update({f"loss_{k}": v / accum for k, v in zip(terms, tvals)})  # per micro-batch, unweighted
            if vol_psnr is not None:
                stats["vol_psnr"] = vpsnr  # the last micro-batch's
            lval /= accum
            if not math.isfinite(lval):
                self.optimizer.zero_grad(set_to_none=True)
                raise NonFiniteLossError(f"iteration {it}: loss is {lval}")
            if not gfin:
                self.optimizer.zero_grad(set_to_none=True)
                raise NonFiniteLossError(f"iteration {it}: a gradient is NaN/inf (loss {lval:.4g})")
            self.grid.accumulate_grad_stats()
            self.optimizer.step()
            self.optimizer.zero_grad(set_to_none=True)
            self.grid.clamp_()

        # -- grid events (after the step of iteration it)
        g = cfg.grid
        with T("densify_prune"):
            changed = False
            if self.schedule.prune(it) or (g.prune_with_densify and self.schedule.densify(it)):
                # a vertex seen by any rank is active (at a densify: for the pending vertices of a deferred
                # prune that became active again since, TetGrid._refresh_pending)
                or_reduce_(self.grid.vertex_active, self.dist)
            if self.dist.is_main:  # grid events run on rank 0; the result is broadcast below
                # the Delaunay rebuild after an insert/remove is left to maybe_rebuild (one per iteration)
                if self.schedule.densify(it):
                    self.grid.densify(g.densify_fraction, max_points=g.max_points, rebuild=False)
                    changed = True
                if self.schedule.prune(it):
                    defer = bool(g.prune_with_densify) and self.schedule.densify_before_next_prune(it)
                    self.grid.prune(rebuild=False, defer=defer)
                    changed = True
        with T("rebuild"):
            if (r.mesh or self.grid.needs_rebuild) and self.dist.is_main:
                changed = self.grid.maybe_rebuild(it) is not None or changed
            if self.dist.enabled:
                self._broadcast_grid(changed)
        self.iteration = it + 1
        sig, inv_s = torch.stack([self.fields.sigma().detach().float().reshape(()),
                                  self.fields.variance().detach().float().reshape(())]).tolist()
        stats.update(loss=lval, psnr=pval / n_psnr if n_psnr else float("nan"),
                     points=self.grid.num_points, sigma=sig, inv_s=inv_s)
        self.last = stats
        return stats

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
        self.topology = None

    def _grads_finite_t(self) -> torch.Tensor:
        """bool tensor (on the device, no host read): every gradient is finite."""
        gs = [p.grad for grp in self.optimizer.param_groups for p in grp["params"] if p.grad is not None]
        if not gs:
            return torch.ones((), dtype=torch.bool, device=self.dev)
        norms = torch._foreach_norm(gs)
        return torch.isfinite(torch.stack(norms)).all()

    # ---------------------------------------------------------------------------- state
    def state_dict(self) -> dict:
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
            "roi": {"kind": self.roi.kind, "center": list(self.roi.center), "half": self.roi.half},
        }

    def load_state_dict(self, st: dict) -> None:
        self.fields.load_state_dict(st["fields"])
        self.grid.load_state_dict(st["grid"])
        self.optimizer = build_optimizer(self.cfg, self.fields, self.grid)
        self.optimizer.load_state_dict(st["optimizer"])
        self.grid.attach_optimizer(self.optimizer)
        roi = st.get("roi")
        if roi is not None and (abs(roi["half"] - self.roi.half) > 1e-6 or
                                max(abs(a - b) for a, b in zip(roi["center"], self.roi.center)) > 1e-6):
            # the scene given now implies another ROI (e.g. a stub scene for export): keep the checkpoint's
            log.warning("checkpoint ROI %s differs from the scene's %s; using the checkpoint's", roi, self.roi)
            self.roi = ROI(roi["kind"], tuple(roi["center"]), float(roi["half"]))
            from adele.model.neus import OccupancyGrid

            o = self.occ
            self.occ = OccupancyGrid(roi_radius=self.roi.half, resolution=o.resolution,
                                     roi="ball" if self.roi.kind == "sphere" else "cube", center=self.roi.center,
                                     update_every=o.update_every, occ_thre=o.occ_thre,
                                     step_size=o.step_size).to(self.dev)
        self.occ.load_state_dict(st["occ"])
        self.ray_batch.load_state_dict(st["ray_batch"])
        self.views.load_state_dict(st["views"])
        ckpt.restore_rng(st["rng"], self.np_rng, None)
        self.gen.set_state(st["torch_gen"].to("cpu", torch.uint8))  # map_location may have moved it
        self.history = st["history"]
        self.wall_time_s = float(st.get("wall_time_s", 0.0))
        self.setup_time_s = float(st.get("setup_time_s", 0.0))
        self._empty_warned = st.get("empty_warned", -10**9)
        self.iteration = int(st["iteration"])
        self.memory_parts = [dict(p) for p in st.get("memory_parts", [])]
        self._part_start = self.iteration
        self.topology = None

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

    # ---------------------------------------------------------------------------- rendering
    @torch.no_grad()
    def render_views(self, cams, mesh=None, n_samples: int = 1, colors: Optional[torch.Tensor] = None) -> dict:
        """Render cameras one at a time with the current mesh (no grad). With ``colors`` [K,3] the
        mesh is drawn with those vertex colours (no network), else neural-shaded; colours are clamped to
        [0, 1]. Backgrounds: the
        environment model when there is one; appearance embeddings: the novel-view code (the
        cameras are treated as views not in the training set)."""
        if mesh is None:
            mesh = self.extract_mesh(grad=False)
        bg = self.fields.background if self.fields.env is not None else self.background
        app = self.fields.embeddings.novel(1) if self.fields.embeddings is not None else None
        outs = []
        for b in range(len(cams)):
            cb = cams[b].to(self.dev)
            if colors is not None:
                o = render_vertex_colors(mesh.verts, mesh.faces, cb, colors, bg,
                                         antialias=self.cfg.render.antialias)
            else:
                o = render_mesh(mesh.verts, mesh.faces, cb, self.fields.shade_pixels, background=bg,
                                n_samples=n_samples, sigma=self.fields.sigma(), antialias=self.cfg.render.antialias,
                                generator=None, shade_chunk=1 << 16, appearance=app, shade_pixels=True)
            o["rgb"] = o["rgb"].clamp(0.0, 1.0)  # the colour head's linear tails may leave [0, 1] slightly
            outs.append({k: o[k] for k in ("rgb", "mask", "depth", "normal")})
        return {k: torch.cat([o[k] for o in outs], 0) for k in outs[0]}


@torch.no_grad()
def render_vertex_colors(verts, faces, cams, colors, background, antialias: bool = True) -> dict:
    """Rasterize a mesh with per-vertex colours [K,3] (the extracted-mesh / diffuse-albedo protocol);
    ``background`` [3] or a callable of the pixel ray directions (as :func:`render_mesh`)."""
    from adele.ops.antialias import antialias as aa_op
    from adele.ops.interpolate import interpolate
    from adele.ops.rasterize import rasterize

    faces = faces.to(torch.int32).contiguous()
    pos = cams.world_to_clip(verts)
    rast, _ = rasterize(None, pos, faces, (cams.height, cams.width))
    vn = vertex_normals(verts, faces)
    attr = torch.cat([colors.to(verts.dtype), vn, verts], -1).contiguous()
    feat, _ = interpolate(attr, rast, faces)
    cover = (rast[..., 3:4] > 0).to(verts.dtype)
    if callable(background) and not isinstance(background, torch.Tensor):
        from adele.train.render import pixel_ray_dirs

        d = pixel_ray_dirs(cams)
        bg = background(d.reshape(-1, 3)).to(verts.dtype).reshape(d.shape)
    else:
        bg = background.to(verts.dtype).reshape(1, 1, 1, 3)
    img = torch.cat([feat[..., 0:3] * cover + bg * (1 - cover), cover], -1).contiguous()
    if antialias:
        img = aa_op(img, rast, pos, faces)
    o = cams.c2w[:, None, None, :3, 3]
    fwd = cams.c2w[:, None, None, :3, 2]
    depth = ((feat[..., 6:9] - o) * fwd).sum(-1) * cover[..., 0]
    n = feat[..., 3:6]
    n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return {"rgb": img[..., 0:3], "mask": img[..., 3], "depth": depth, "normal": n * cover}


# ------------------------------------------------------------------------------------- outputs


def write_mesh(path: str, verts, faces, colors=None) -> None:
    """Write a PLY/OBJ (by extension) atomically; ``colors`` [K,3] float in [0,1] -> uint8 vertex colours."""
    import trimesh

    v = verts.detach().cpu().numpy() if isinstance(verts, torch.Tensor) else np.asarray(verts)
    f = faces.detach().cpu().numpy() if isinstance(faces, torch.Tensor) else np.asarray(faces)
    kw = {}
    if colors is not None:
        c = colors.detach().cpu().numpy() if isinstance(colors, torch.Tensor) else np.asarray(colors)
        c8 = (np.clip(c, 0, 1) * 255 + 0.5).astype(np.uint8)
        kw["vertex_colors"] = np.concatenate([c8, np.full((len(c8), 1), 255, np.uint8)], 1)
    m = trimesh.Trimesh(vertices=v.astype(np.float64), faces=f.astype(np.int64), process=False, **kw)
    ext = os.path.splitext(path)[1].lower().lstrip(".") or "ply"
    tmp = f"{path}.tmp.{ext}"
    m.export(tmp, file_type=ext)
    os.replace(tmp, path)


def evaluate(trainer: Trainer, out_dir: Optional[str] = None, write_outputs: bool = True) -> dict:
    """Final extraction + evaluation: mesh.ply with baked albedo, test PSNR/SSIM (neural-shaded mesh and
    diffuse vertex albedo), Chamfer/F-score vs the scene's GT points, mesh-quality report.

    The host-only parts (writing mesh.ply, the mesh report, encoding the final preview PNGs) run on
    worker threads while the device renders the test views and the Chamfer distance is computed;
    ``eval_parts_s`` has each part's own seconds and ``wait``, the time spent waiting for the workers
    at the end."""
    from concurrent.futures import ThreadPoolExecutor

    from adele.eval.albedo import bake_albedo
    from adele.eval.gt_mesh import find_gt_mesh, gt_mesh_metrics
    from adele.eval.mesh_quality import mesh_report

    cfg, scene = trainer.cfg, trainer.scene
    parts, t_last = {}, time.perf_counter()

    def mark(name):  # seconds per evaluation part (device synchronised), metrics["eval_parts_s"]
        nonlocal t_last
        if trainer.dev.type == "cuda":
            torch.cuda.synchronize(trainer.dev)
        now = time.perf_counter()
        parts[name] = round(now - t_last, 3)
        t_last = now

    def timed(name, fn, *args):  # a worker part: its own duration
        t0 = time.perf_counter()
        out = fn(*args)
        parts[name] = round(time.perf_counter() - t0, 3)
        return out

    if cfg.eval.dense_extraction > 0:  # a dense lattice instead of the tet grid (adele.eval.dense)
        from adele.eval.dense import extract_dense

        mesh = extract_dense(trainer.fields.sdf_chunked, int(cfg.eval.dense_extraction), trainer.roi, device=trainer.dev)
    else:
        mesh = trainer.extract_mesh(grad=False)
    verts, faces = mesh.verts.detach(), mesh.faces
    res = {"num_points": int(trainer.grid.num_points), "num_faces": int(mesh.num_faces),
           "num_vertices": int(mesh.num_verts), "iteration": int(trainer.iteration), "eval_parts_s": parts}
    if cfg.eval.dense_extraction > 0:
        res["extraction"] = {"lattice": int(cfg.eval.dense_extraction), "points": int(cfg.eval.dense_extraction) ** 3}
    mark("extract")
    if mesh.num_faces == 0:
        log.error("final mesh is empty (the SDF has one sign at every grid vertex)")
        res.update(chamfer=math.inf, accuracy=math.inf, completeness=math.inf, f_score=0.0,
                   psnr=float("nan"), ssim=float("nan"), watertight=False)
        return res
    with torch.no_grad():
        vn = vertex_normals(verts, faces)
        albedo = bake_albedo(verts, vn, trainer.fields.shade, n_dirs=cfg.eval.albedo_directions).clamp(0, 1)
    mark("albedo")
    gv, gf = verts.cpu().numpy(), faces.cpu().numpy()
    with ThreadPoolExecutor(max_workers=2, thread_name_prefix="adele-eval") as pool:
        jobs = []
        if write_outputs and out_dir:
            jobs.append(pool.submit(timed, "write_mesh", write_mesh, os.path.join(out_dir, "mesh.ply"), gv, gf,
                                    albedo.cpu().numpy()))
        rep_job = pool.submit(timed, "mesh_report", mesh_report, gv, gf)
        # image metrics on the test views (falls back to training views when there are none)
        from adele.eval.cli import image_metrics

        views = scene.test if len(scene.test) else scene.train
        res["image_split"] = "test" if len(scene.test) else "train"
        im = image_metrics(trainer, views, verts, faces, albedo, native=True, scale=cfg.eval.render_scale,
                           supersample=cfg.eval.supersample, return_renders=True)
        renders = im.pop("_renders")
        res.update(im)
        mark("image_metrics")
        if write_outputs and out_dir:
            from adele.train.previews import PANEL_LABELS, preview_grid_u8, write_png

            gt = views.images if cfg.eval.render_scale == 1.0 else None
            if gt is not None:
                k = min(4, len(gt))
                for name, key in (("final_test.png", "native"), ("final_test_albedo.png", "albedo")):
                    labels = PANEL_LABELS if key == "native" else ("GT", "albedo") + PANEL_LABELS[2:]
                    img = preview_grid_u8(gt[:k], {kk: v[:k] for kk, v in renders[key].items()}, labels=labels).cpu()
                    jobs.append(pool.submit(write_png, os.path.join(out_dir, "previews", name), img, 1))
                mark("previews")
        res.update(_chamfer_metrics(trainer, scene, cfg, gv, gf))
        if scene.gt_points is not None:
            mark("chamfer")
        gt_mesh = find_gt_mesh(cfg)
        if gt_mesh is not None:  # world-frame geometry against a GT mesh (adele.eval.gt_mesh)
            res["gt_mesh"] = gt_mesh_metrics(gv, gf, scene.normalization.numpy(), gt_mesh,
                                             n_samples=cfg.eval.chamfer_samples, threshold=cfg.eval.gt_mesh_fscore)
            if scene.gt_points is None:  # the run's headline geometry figures
                res.update({k: res["gt_mesh"][k] for k in ("chamfer", "accuracy", "completeness", "precision",
                                                            "recall", "f_score")})
                res["fscore_threshold"] = cfg.eval.gt_mesh_fscore
            mark("gt_mesh")
        t_wait = time.perf_counter()
        rep = rep_job.result()
        for j in jobs:
            j.result()
        parts["wait"] = round(time.perf_counter() - t_wait, 3)
    res.update(watertight=rep["watertight"], manifold=rep["vertex_manifold"],
               num_components=rep["num_components"], mesh_quality=rep)
    em = (scene.meta.get("eval_masks") or {}).get(res["image_split"])
    if em is not None and cfg.eval.render_scale == 1.0:
        res.update(background_metrics(renders["native"]["rgb"].cpu(), views.images, em))
    return res


def _chamfer_metrics(trainer: Trainer, scene, cfg, gv: np.ndarray, gf: np.ndarray) -> dict:
    """Chamfer / F-score of the mesh (numpy [V,3], [F,3]) against the scene's GT points, after the
    configured visibility filtering and crop; None entries without GT points."""
    from adele.eval import metrics as M

    res = {}
    if scene.gt_points is None:
        return dict(chamfer=None, accuracy=None, completeness=None, f_score=None)
    if cfg.eval.visibility_filter or cfg.eval.cull_unseen:
        from adele.eval.mesh_quality import cull_unseen, triangle_view_counts, visibility_filter

        if cfg.eval.visibility_filter:  # App. C: seen in <= 1 training view at 2x -> dropped
            cnt = triangle_view_counts(gv, gf, scene.train.cameras, scale=2.0, device=trainer.dev)
            gv, gf = visibility_filter(gv, gf, cnt, min_views=2)
        if cfg.eval.cull_unseen:
            cnt = triangle_view_counts(gv, gf, scene.train.cameras, scale=1.0, device=trainer.dev)
            gv, gf = cull_unseen(gv, gf, cnt)
        res["filtered_num_faces"] = int(len(gf))
    if cfg.eval.chamfer_crop == "roi":
        c = roi_chamfer(gv, gf, scene.gt_points.numpy(), trainer.roi, cfg.eval.crop_margin,
                        n_samples=cfg.eval.chamfer_samples, threshold=cfg.eval.fscore_threshold)
        res["chamfer_crop"] = {"roi": trainer.roi.aabb, "margin": cfg.eval.crop_margin,
                               "pred_points": c.pop("pred_points"), "gt_points": c.pop("gt_points")}
    elif cfg.eval.chamfer_crop == "none":
        c = M.mesh_chamfer(gv, gf, scene.gt_points.numpy(),
                           n_samples=cfg.eval.chamfer_samples, threshold=cfg.eval.fscore_threshold)
    else:
        raise ValueError(f"eval.chamfer_crop: expected none or roi, got {cfg.eval.chamfer_crop!r}")
    res.update({k: c[k] for k in ("chamfer", "accuracy", "completeness", "precision", "recall", "f_score")})
    res["fscore_threshold"] = cfg.eval.fscore_threshold
    return res


def background_metrics(rgb: torch.Tensor, gt: torch.Tensor, fg_mask: torch.Tensor) -> dict:
    """PSNR over the background pixels (``fg_mask < 0.5``: rays that leave the ROI without hitting the
    explicit geometry, explained by the environment model) and over the foreground pixels, pooled over
    all views (rgb / gt [N,H,W,3], fg_mask [N,H,W] coverage in [0,1])."""
    from adele.eval.metrics import psnr

    bgm = (fg_mask < 0.5).to(torch.float64)
    return {"psnr_background": psnr(rgb, gt, mask=bgm), "psnr_foreground": psnr(rgb, gt, mask=1.0 - bgm),
            "background_fraction": float(bgm.mean())}


# ------------------------------------------------------------------------------------------ train


def _setup_logging(run_dir: Optional[str]):
    logger = logging.getLogger("adele")
    logger.setLevel(logging.INFO)
    handlers = []
    if run_dir:
        fh = logging.FileHandler(os.path.join(run_dir, "train.log"))
        fh.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        logger.addHandler(fh)
        handlers.append(fh)
        plog.setLevel(logging.INFO)
        plog.addHandler(fh)
    if not any(isinstance(h, logging.StreamHandler) and not isinstance(h, logging.FileHandler)
               for h in logger.handlers):
        sh = _TqdmHandler()
        sh.setFormatter(logging.Formatter("%(levelname)s %(message)s"))
        logger.addHandler(sh)
        handlers.append(sh)
    return handlers


class _TqdmHandler(logging.StreamHandler):
    """Log to stdout without breaking the tqdm bar."""

    def emit(self, record):
        try:
            from tqdm import tqdm

            tqdm.write(self.format(record))
        except Exception:  # noqa: BLE001
            super().emit(record)


class _SigintGuard:
    """First Ctrl-C: finish the current step, save a checkpoint, stop. Second: abort immediately."""

    def __init__(self):
        self.requested = False
        self._old = None

    def __enter__(self):
        try:
            self._old = signal.signal(signal.SIGINT, self._handler)
        except ValueError:  # not the main thread
            self._old = None
        return self

    def _handler(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        log.warning("interrupt: finishing this step and writing a checkpoint (Ctrl-C again to abort)")

    def __exit__(self, *exc):
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)
        return False


def train(cfg: Config, scene, device="cpu", run_dir: Optional[str] = None, resume: Optional[str] = None,
          progress: bool = True, timers: Optional[StageTimers] = None, max_steps: Optional[int] = None,
          evaluate_at_end: bool = True, dist=None, max_time_s: Optional[float] = None,
          started_at: Optional[float] = None) -> TrainResult:
    """Train ADELE on ``scene`` and write the run directory (module docstring).

    Args:
        cfg: resolved configuration.
        scene: :class:`adele.data.scene.Scene` (normalised coordinates).
        device: "cpu" | "cuda" | "cuda:N" | Device.
        run_dir: output directory (created; the caller -- adele-train -- decides about overwriting).
        resume: a checkpoint file or a checkpoints directory to continue from (bit-identical in
            deterministic mode); True = the latest checkpoint in ``run_dir``; None/False starts fresh.
        progress: show a tqdm bar.
        max_steps: stop after this many steps in this call (tests, profiling); the schedule is unchanged.
        evaluate_at_end: extract the mesh and write metrics after the last iteration.
        dist: :class:`adele.train.distributed.DistContext` under torchrun (None = one process); ranks other
            than 0 are called with ``run_dir=None`` (rank 0 alone writes outputs).
        max_time_s: stop like a Ctrl-C (checkpoint, status "interrupted", continue with ``resume``) once
            this call has trained for this many seconds, e.g. to split a long run over time-limited jobs.
            Single process only (ranks could stop at different iterations).
        started_at: ``time.perf_counter()`` when the caller began this run (``adele-train``: before it loaded
            the scene), so ``setup_time_s`` and ``wall_time_s`` include that work; default: now.
    Returns a :class:`TrainResult`; NaN/inf losses raise :class:`NonFiniteLossError` after logging
    the last good checkpoint; an empty mesh with no volumetric branch raises :class:`EmptyMeshError`.
    """
    t_start = time.perf_counter() if started_at is None else float(started_at)
    if max_time_s is not None and dist is not None and getattr(dist, "enabled", False):
        raise ValueError("train: max_time_s is for single-process runs (ranks could stop at different iterations)")
    if run_dir:
        for sub in ("checkpoints", "previews"):
            os.makedirs(os.path.join(run_dir, sub), exist_ok=True)
        save_config(cfg, os.path.join(run_dir, "config.yaml"))
    handlers = _setup_logging(run_dir)
    try:
        return _train(cfg, scene, device, run_dir, resume, progress, timers, max_steps, evaluate_at_end, t_start,
                      dist, max_time_s)
    finally:
        lg = logging.getLogger("adele")
        for h in handlers:
            lg.removeHandler(h)
            plog.removeHandler(h)
            h.close()


def _train(cfg, scene, device, run_dir, resume, progress, timers, max_steps, evaluate_at_end, t_start, dist=None,
           max_time_s=None):
    from adele.device import device_name, peak_memory
    from adele.train.previews import BackgroundWriter

    if resume is True:  # adele-train --resume: the run directory's latest checkpoint
        if not run_dir:
            raise TrainingError("resume=True needs a run directory")
        resume = os.path.join(run_dir, "checkpoints")
    tr = Trainer(cfg, scene, device, run_dir, timers=timers, build_grid=not resume, dist=dist)
    if resume:
        path = resume
        if os.path.isdir(resume):  # the newest readable checkpoint (adele.train.checkpoint.find_checkpoint)
            d = resume if ckpt.list_checkpoints(resume) else os.path.join(resume, "checkpoints")
            if not ckpt.list_checkpoints(d):
                raise TrainingError(f"--resume: no checkpoint found in {resume}")
            found = ckpt.find_checkpoint(d, map_location=tr.dev)
            for p, why in found.skipped:
                log.warning("%s; resuming from an earlier checkpoint", why)
            path, st = found.path, found.state
        else:
            st = ckpt.load_checkpoint(path, map_location=tr.dev)
        tr.load_state_dict(st)
        log.info("resumed from %s at iteration %d", path, tr.iteration)
    else:
        log.info("scene %s: %d train / %d test views %dx%d, device %s", scene.name, len(scene.train),
                 len(scene.test), scene.train.width, scene.train.height, tr.device.name)
    total = int(cfg.train.iterations)
    end = total if max_steps is None else min(total, tr.iteration + int(max_steps))
    preview_views = scene.test if len(scene.test) else scene.train
    pv_idx = list(range(min(4, len(preview_views))))
    pv_cams = preview_views.cameras[pv_idx] if pv_idx else None

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=total, initial=tr.iteration, dynamic_ncols=True, desc="adele", unit="it")
    status = "completed"
    writer = BackgroundWriter() if run_dir else None  # previews and checkpoints, off the training thread
    rlog = open_logger(cfg, run_dir, tr.iteration)  # train.logger (adele.train.loggers); a no-op without run_dir
    last_log = (tr.iteration, tr.wall_time_s)  # (iteration, training seconds) of the previous log, for step_ms
    wall0 = tr.wall_time_s
    t0 = time.perf_counter()
    setup0 = tr.setup_time_s  # earlier processes' setup; this one's is added so a checkpoint carries the sum
    tr.setup_time_s = setup0 + (t0 - t_start)
    last_ckpt = ckpt.latest_checkpoint(os.path.join(run_dir, "checkpoints")) if run_dir else None
    viewer = None  # train.viewer: the web viewer (adele.view.live), rank 0 only
    if cfg.train.viewer and tr.dist.is_main:
        from adele.view.live import LiveViewer

        viewer = LiveViewer(tr, scene)
    try:
        with _SigintGuard() as guard:
            while tr.iteration < end:
                it = tr.iteration
                try:
                    st = tr.step()
                except NonFiniteLossError as e:
                    msg = (f"{e}; training stopped. Last good checkpoint: {last_ckpt or 'none'} "
                           "(no mesh written from the diverged state)")
                    log.error(msg)
                    raise NonFiniteLossError(msg) from None
                tr.wall_time_s = wall0 + time.perf_counter() - t0
                done = it  # the iteration just completed
                if tr.schedule.log(done) or tr.iteration == end:
                    h = tr.history
                    h["it"].append(done)
                    h["loss"].append(st["loss"])
                    h["psnr"].append(st["psnr"])
                    h["points"].append(st["points"])
                    h["faces"].append(st["faces"])
                    h["lambda_mesh"].append(st["lambda_mesh"])
                    h["lambda_vol"].append(st["lambda_vol"])
                    h["sigma"].append(st["sigma"])
                    h["inv_s"].append(st["inv_s"])
                    h["time_s"].append(tr.wall_time_s)
                    mem = ""
                    if tr.dev.type == "cuda":
                        mem = f" gpu_peak {torch.cuda.max_memory_allocated(tr.dev) / 2**30:.2f}GiB"  # since process start
                    plog.info("it %d loss %.5f psnr %.2f points %d faces %d lambda_mesh %.3f lambda_vol %.3f "
                              "sigma %.1f inv_s %.1f time %.1fs%s", done, st["loss"], st["psnr"], st["points"],
                              st["faces"], st["lambda_mesh"], st["lambda_vol"], st["sigma"], st["inv_s"],
                              tr.wall_time_s, mem)
                    step_ms = 1e3 * (tr.wall_time_s - last_log[1]) / max(tr.iteration - last_log[0], 1)
                    rlog.log_scalars(done, training_scalars(st, step_ms, peak_memory(tr.dev)))
                    last_log = (tr.iteration, tr.wall_time_s)
                if bar is not None:
                    bar.update(1)
                    if done % 5 == 0 or tr.iteration == end:
                        bar.set_postfix(loss=f"{st['loss']:.3f}", psnr=f"{st['psnr']:.2f}", pts=st["points"],
                                        tris=st["faces"], refresh=False)
                side = []
                if run_dir and pv_cams is not None and tr.schedule.preview(done) and tr.iteration < end:
                    t_side = time.perf_counter()
                    _write_preview(tr, pv_cams, preview_views.images[pv_idx],
                                   os.path.join(run_dir, "previews", f"iter_{done:07d}.png"), writer,
                                   lambda img, s=done: rlog.log_image(s, "previews/iter", img))
                    side.append(f"preview {time.perf_counter() - t_side:.2f} s")
                ev = int(cfg.train.eval_every)
                if run_dir and ev > 0 and tr.iteration % ev == 0 and tr.iteration < end and len(scene.test):
                    t_side = time.perf_counter()
                    _log_test_psnr(tr, scene.test, done, rlog)
                    side.append(f"test PSNR {time.perf_counter() - t_side:.2f} s")
                if run_dir and tr.schedule.checkpoint(tr.iteration):
                    t_side = time.perf_counter()
                    last_ckpt = tr.save(writer=writer)
                    side.append(f"checkpoint {time.perf_counter() - t_side:.2f} s")
                if side:  # the training thread's share (PNG encoding and file writes run on the writer thread)
                    log.info("after iteration %d: %s on the training thread", done, ", ".join(side))
                if viewer is not None:
                    viewer.after_step(tr, end)
                if guard.requested:
                    status = "interrupted"
                    break
                if max_time_s is not None and time.perf_counter() - t0 >= max_time_s and tr.iteration < end:
                    log.warning("time limit of %.1f min reached at iteration %d: writing a checkpoint",
                                max_time_s / 60.0, tr.iteration)
                    status = "interrupted"
                    break
    except BaseException:
        _close_writer(writer)  # what was submitted is still written
        rlog.close()
        raise
    finally:
        if bar is not None:
            bar.close()
        if viewer is not None:
            viewer.close()
    will_eval = evaluate_at_end and tr.iteration >= total and status != "interrupted"
    save_last = bool(run_dir) and (status == "interrupted" or tr.iteration == end)
    metrics = None
    try:
        # the last checkpoint and curves.png are written on the writer thread; after a completed run they
        # overlap the evaluation (the fourteenth H100 run spent 3.3 s on them between training and evaluation)
        if save_last:
            last_ckpt = tr.save(writer=writer)
        if run_dir:
            with open(os.path.join(run_dir, "history.json"), "w") as f:
                json.dump(tr.history, f)
        if will_eval:
            t_eval = time.perf_counter()
            metrics = evaluate(tr, run_dir, write_outputs=run_dir is not None)
            if run_dir and math.isfinite(metrics.get("psnr", math.nan)) and metrics.get("image_split") == "test":
                tr.history.setdefault("test_it", []).append(tr.iteration - 1)  # the final test PSNR on the curve
                tr.history.setdefault("test_psnr", []).append(float(metrics["psnr"]))
                with open(os.path.join(run_dir, "history.json"), "w") as f:
                    json.dump(tr.history, f)
    except BaseException:
        rlog.close()
        raise
    finally:
        if run_dir:  # plotted after the evaluation, whose test PSNR it shows
            writer.submit(_write_curves, dict(tr.history), os.path.join(run_dir, "curves.png"))
        _close_writer(writer)  # the checkpoint and curves are on disk from here on
    if save_last:
        log.info("checkpoint %s", last_ckpt)
    if status == "interrupted":
        rlog.close()
        log.warning("stopped at iteration %d; resume with --resume", tr.iteration)
        return TrainResult("interrupted", tr.iteration, run_dir)
    if will_eval:
        metrics["train_time_s"] = tr.wall_time_s
        metrics["eval_time_s"] = time.perf_counter() - t_eval
        log.info("evaluation %.1f s: %s", metrics["eval_time_s"],
                 ", ".join(f"{k} {v:.1f} s" for k, v in metrics.get("eval_parts_s", {}).items()))
        # this process's setup + training + eval, plus earlier processes' training and setup
        metrics["wall_time_s"] = wall0 + setup0 + (time.perf_counter() - t_start)
        metrics["setup_time_s"] = tr.setup_time_s
        metrics["device"] = device_name(tr.device)
        metrics["device_spec"] = tr.device.name
        metrics["sigma"] = float(tr.fields.sigma().detach())
        parts = tr.memory_report()  # one entry per process of a resumed run
        metrics["peak_memory"] = {k: max(p[k] for p in parts if k in p) for k in peak_memory(tr.dev)}
        metrics["peak_memory_parts"] = parts
        metrics["config_name"] = cfg.name
        if run_dir:
            with open(os.path.join(run_dir, "metrics.json.tmp"), "w") as f:
                json.dump(metrics, f, indent=2, default=_json_default)
            os.replace(os.path.join(run_dir, "metrics.json.tmp"), os.path.join(run_dir, "metrics.json"))
            rlog.log_final(tr.iteration - 1, metrics, run_dir)
        log.info("done: chamfer %s, PSNR %.2f dB (supersampled %.2f, albedo %.2f), SSIM %.4f, %d faces, "
                 "watertight %s, %.1f s",
                 _fmt(metrics.get("chamfer")), metrics.get("psnr", float("nan")),
                 metrics.get("psnr_ss", float("nan")), metrics.get("psnr_albedo", float("nan")),
                 metrics.get("ssim", float("nan")),
                 metrics["num_faces"], metrics.get("watertight"), metrics["wall_time_s"])
    rlog.close()
    return TrainResult(status, tr.iteration, run_dir, metrics)


def _fmt(x):
    return "n/a" if x is None else f"{x:.5f}"


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, torch.Tensor):
        return o.tolist()
    return str(o)


def _close_writer(writer) -> None:
    """Waits for a :class:`~adele.train.previews.BackgroundWriter`'s queued writes and stops it (None: nothing)."""
    if writer is None:
        return
    waited = writer.close()
    if waited > 1.0:
        log.info("waited %.1f s for background writes (previews, checkpoints, curves)", waited)


def _write_curves(history: dict, path: str) -> None:
    from adele.train.previews import plot_curves

    if plot_curves(history, path) is False:
        log.info("curves.png skipped (no iteration logged)")


def _write_preview(tr: Trainer, cams, gt, path: str, writer=None, also=None) -> None:
    """Render ``cams`` with the current mesh -- scaled down to ``train.preview_max_side`` pixels on the
    longer side, ``gt`` [B,H,W,3] area-averaged to match -- and write the labelled preview grid to ``path``:
    the grid is built and quantised on the device, the PNG encoded on ``writer``'s thread when given, where
    ``also(image)`` (e.g. the run logger) gets the uint8 grid too."""
    from adele.data.scene import downscale_images
    from adele.train.previews import PANEL_LABELS, preview_grid_u8, write_png

    try:
        mesh = tr.extract_mesh(grad=False)
        if mesh.num_faces == 0:
            return
        cap = int(tr.cfg.train.preview_max_side)
        side = max(cams.width, cams.height)
        if cap > 0 and side > cap:
            cams = cams.scaled(cap / side)
            gt = downscale_images(gt, (cams.height, cams.width))
        out = tr.render_views(cams, mesh=mesh, n_samples=1)
        img = preview_grid_u8(gt, out, labels=PANEL_LABELS).cpu()
        if writer is None:
            write_png(path, img, compression=1)
            if also is not None:
                also(img)
        else:
            writer.submit(write_png, path, img, compression=1)
            if also is not None:
                writer.submit(also, img)
    except Exception as e:  # noqa: BLE001 -- a preview must never kill training
        log.warning("preview failed: %s: %s", type(e).__name__, e)


def _log_test_psnr(tr: Trainer, views, it: int, rlog) -> None:
    """Mean PSNR of the current mesh's renders (one offset sample, as the previews) of the test ``views``, four
    at a time: appended to the history (``test_it`` / ``test_psnr``, the test curve of curves.png) and logged
    as ``test/psnr``."""
    from adele.eval.metrics import mean_psnr, psnr

    try:
        mesh = tr.extract_mesh(grad=False)
        if mesh.num_faces == 0:
            return
        per_view = []
        with torch.no_grad():
            for i in range(0, len(views), 4):
                idx = list(range(i, min(i + 4, len(views))))
                rgb = tr.render_views(views.cameras[idx], mesh=mesh, n_samples=1)["rgb"].float().cpu().clamp(0, 1)
                per_view += [psnr(rgb[j], views.images[i + j]) for j in range(len(idx))]
        value = mean_psnr(per_view)
    except Exception as e:  # noqa: BLE001 -- a test metric must never kill training
        log.warning("test PSNR failed: %s: %s", type(e).__name__, e)
        return
    tr.history.setdefault("test_it", []).append(it)
    tr.history.setdefault("test_psnr", []).append(value)
    rlog.log_scalars(it, {"test/psnr": value})
    log.info("iteration %d: test PSNR %.2f dB (%d views)", it, value, len(views))
