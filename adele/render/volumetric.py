"""The volumetric branch of the hybrid training step (paper §3.3, App. A), on top of the NeuS renderer
(:mod:`adele.render.neus`).

- :class:`RaySampler`: random training pixels -> world rays, colours and masks (pixel centres,
  docs/conventions.md), with the random-background recomposition of ``data.background=random``.
- :class:`VolumetricBranch`: one pass of the NeuS branch (``groups`` micro-batches of rays at once):
  :meth:`~VolumetricBranch.start` draws the rays and their jitter and queues their ray march up to its host
  read; :meth:`~VolumetricBranch.loss` renders them and returns the volumetric losses (the mean of the
  micro-batches' losses) and the render (rgb, opacity, depth, normal, samples).
  With per-image appearance embeddings the rays are drawn from the micro-batch's views and rendered view
  by view instead.
- :func:`volumetric_step`: one NeuS step without the optimizer (grid update, render, losses, ray-batch
  update) and :func:`train_volumetric`, the standalone volumetric-only training loop (the paper's "w/o
  mesh-based rendering" ablation).
"""

from __future__ import annotations

from typing import Callable, Optional

import torch
import torch.nn as nn

from adele.render.neus import (
    MAX_SAMPLES_DEFAULT,
    DynamicRayBatch,
    OccupancyGrid,
    cos_anneal_ratio,
    neus_losses,
    render_rays,
)


class RaySampler:
    """Random training pixels of ``images`` [N,H,W,3] (``masks`` [N,H,W] or None) seen by the cameras
    ``cams`` (N views, on the images' device): world rays through the pixel centres.

    ``random_bg``: every ray gets a fresh random background colour ``b`` [3] and its GT colour is
    recomposited as ``rgb + (b - background) (1 - mask)`` (``data.background=random``; needs masks).
    All draws use ``generator`` (torch), in a fixed order: views, rows, columns, background colours."""

    def __init__(self, images: torch.Tensor, masks: Optional[torch.Tensor], cams, background: torch.Tensor,
                 random_bg: bool, generator: torch.Generator):
        self.images, self.masks, self.cams = images, masks, cams
        self.Kinv = cams.K_inv()  # [N,3,3]
        self.background, self.random_bg, self.gen = background, bool(random_bg), generator

    def sample(self, n: int, views=None) -> dict:
        """``n`` random training pixels (of all views, or only of the training views ``views``): ``rays_o``,
        ``rays_d`` (unit) float32 [n,3], ``rgb`` [n,3], ``mask`` [n] (with masks), ``bg_color`` [n,3] (with
        ``random_bg``) and, with ``views``, the view id of every ray (``view``, int64 [n])."""
        N, H, W = self.images.shape[:3]
        g, dev = self.gen, self.images.device
        if views is None:
            v = torch.randint(0, N, (n,), device=dev, generator=g)
        else:
            vt = torch.as_tensor(views, dtype=torch.long, device=dev)
            v = vt[torch.randint(0, len(vt), (n,), device=dev, generator=g)]
        i = torch.randint(0, H, (n,), device=dev, generator=g)
        j = torch.randint(0, W, (n,), device=dev, generator=g)
        uv1 = torch.stack([j.float() + 0.5, i.float() + 0.5, torch.ones_like(i, dtype=torch.float32)], -1)
        d_cam = torch.einsum("nij,nj->ni", self.Kinv[v], uv1)
        d = torch.einsum("nij,nj->ni", self.cams.c2w[v, :3, :3], d_cam)
        d = d / d.norm(dim=-1, keepdim=True)
        o = self.cams.c2w[v, :3, 3]
        out = {"rays_o": o.contiguous(), "rays_d": d.contiguous(), "rgb": self.images[v, i, j]}
        if self.masks is not None:
            out["mask"] = self.masks[v, i, j]
        if self.random_bg:
            b = torch.rand(n, 3, device=dev, generator=g)
            out["rgb"] = out["rgb"] + (b - self.background) * (1.0 - out["mask"][:, None])
            out["bg_color"] = b
        if views is not None:
            out["view"] = v
        return out


class VolumetricBranch:
    """The NeuS branch of one training micro-batch (module docstring).

    Args:
        fields: :class:`adele.model.assembly.AdeleFields` (SDF, colour, variance, optional environment
            model and per-image embeddings).
        occ: the :class:`~adele.render.neus.OccupancyGrid` (updated by the caller, once per step).
        ray_batch: the :class:`~adele.render.neus.DynamicRayBatch` (its size adapts after every render).
        rays: the :class:`RaySampler` of the training images.
        cfg: the run's config (``render.*``: march and annealing; ``train.lambda_*``: loss weights).
        background: the scene's constant background colour [3] (unless ``fields`` has an environment model).
        generator: torch generator of the jitter (the one ``rays`` draws with).
        split: ``batch -> this process's share of its rays`` (distributed training); None: all of them.
        world_size: number of processes sharing the rays (the per-view path draws ``1/world_size`` of them).
    """

    def __init__(self, fields, occ: OccupancyGrid, ray_batch: DynamicRayBatch, rays: RaySampler, cfg, *,
                 background: torch.Tensor, generator: torch.Generator, split: Optional[Callable] = None,
                 world_size: int = 1):
        self.fields, self.occ, self.ray_batch, self.rays = fields, occ, ray_batch, rays
        self.cfg, self.background, self.gen = cfg, background, generator
        self.split = split or (lambda batch: batch)
        self.world_size = max(int(world_size), 1)

    def _march_args(self) -> dict:
        cams = self.rays.cams
        return dict(near=cams.near, far=cams.far, max_samples=self.cfg.render.max_samples_per_ray)

    def start(self, groups: int = 1) -> Optional[dict]:
        """The start of the next pass of ``groups`` micro-batches: their ``groups x`` the ray batch's rays and
        jitter drawn and their ray march queued up to the march's host read
        (:meth:`OccupancyGrid.sample_start`), for :meth:`loss` (``started=``), so that the caller can queue
        other device work before that read. None with per-image embeddings (their rays are rendered view by
        view)."""
        if self.fields.embeddings is not None:
            return None
        if groups > 1 and self.world_size > 1:
            raise ValueError("VolumetricBranch: passes of several micro-batches need a single process")
        batch = self.split(self.rays.sample(self.ray_batch.num_rays * int(groups)))
        jit = torch.rand(batch["rays_o"].shape[0], device=batch["rays_o"].device, generator=self.gen)
        m = self._march_args()
        start = self.occ.sample_start(batch["rays_o"], batch["rays_d"], None, m["near"], m["far"], m["max_samples"],
                                      jit)
        return {"batch": batch, "jitter": jit, "samples": start, "groups": int(groups)}

    def loss(self, it: int, views=None, started: Optional[dict] = None, groups: int = 1) -> tuple[dict, dict]:
        """The NeuS branch of one pass of ``groups`` micro-batches at iteration ``it`` -> ``(losses, out)`` (:func:`volumetric_step`:
        ``losses["loss"]`` the weighted total, ``photo`` / ``mask`` / ``eikonal`` / ``psnr``; ``out`` the
        render, ``num_samples`` among it).

        Rays are drawn from all training views; with per-image appearance embeddings they are drawn from
        this micro-batch's ``views`` instead and rendered view by view (the colour function of a NeuS render
        takes no per-ray input, so each view's render binds its own embedding). The background is the
        environment model when there is one. ``started``: this micro-batch's :meth:`start` (its rays,
        jitter and queued march; the same random draws in the same order as without it; its own ``groups``
        count is used)."""
        t, r = self.cfg.train, self.cfg.render
        f = self.fields
        bg = f.background if f.env is not None else self.background
        common = self._march_args()
        if f.embeddings is None:
            if started is None:
                started = self.start(groups)
            return volumetric_step(
                f, f.color, f.variance, self.occ, started["batch"], it, ray_batch=self.ray_batch,
                cos_anneal_end=r.cos_anneal_end, bg_color=bg, lambda_photo=t.lambda_photo, lambda_mask=t.lambda_mask,
                lambda_eik=t.lambda_eik, update_grid=False, generator=self.gen, jitter=started["jitter"],
                samples=started["samples"], groups=started["groups"], **common)
        if views is None:
            raise ValueError("VolumetricBranch.loss: per-image embeddings need the micro-batch's views")
        if groups != 1:
            raise ValueError("VolumetricBranch.loss: per-image embeddings render one micro-batch at a time")
        n = max(self.ray_batch.num_rays // self.world_size, 1)
        batch = self.rays.sample(n, views=views)
        jit = torch.rand(n, device=batch["rays_o"].device, generator=self.gen)
        ratio = cos_anneal_ratio(it, r.cos_anneal_end)
        order, parts = [], []
        for v in sorted(set(int(x) for x in views)):
            sel = torch.nonzero(batch["view"] == v).squeeze(1)
            if sel.numel() == 0:
                continue
            e = f.embeddings([v])

            def color_fn(feat, d, nrm, e=e):
                return f.color(feat, d, nrm, e)

            parts.append(render_rays(batch["rays_o"][sel], batch["rays_d"][sel], f, color_fn, f.variance, self.occ,
                                     bg_color=batch.get("bg_color", bg), cos_anneal_ratio=ratio, jitter=jit[sel],
                                     **common))
            order.append(sel)
        sel = torch.cat(order)
        out = {k: torch.cat([p[k] for p in parts], 0) for k in ("rgb", "opacity", "depth_t", "normal", "eikonal_grad")}
        out["num_samples"] = sum(int(p["num_samples"]) for p in parts)
        mask = batch["mask"][sel] if "mask" in batch else None
        losses = neus_losses(out, batch["rgb"][sel], mask, t.lambda_photo, t.lambda_mask, t.lambda_eik)
        self.ray_batch.update(out["num_samples"], n)
        return losses, out


def volumetric_step(field, color_fn, inv_s, occ_grid: OccupancyGrid, batch: dict, iteration: int, *,
                    ray_batch: DynamicRayBatch | None = None, step_size: float | None = None,
                    cos_anneal_end: int = 0, bg_color=None, lambda_photo: float = 10.0, lambda_mask: float = 1.0,
                    lambda_eik: float = 0.1, early_stop_eps: float = 0.0, jitter: bool = True, near: float = 0.0,
                    far: float = 1e10, max_samples: int = MAX_SAMPLES_DEFAULT, update_grid: bool = True,
                    generator: torch.Generator | None = None, samples=None, groups: int = 1) -> tuple[dict, dict]:
    """One NeuS branch step without the optimizer: grid update (every ``occ_grid.update_every``, once per
    iteration; ``update_grid=False`` skips it), jittered render of ``batch`` (dict: rays_o, rays_d float32
    [R,3]; rgb [R,3]; optional mask [R], bg_color), losses (mask term only when ``batch`` has "mask"),
    and the dynamic-batch update. Returns ``(losses, out)``; the caller backpropagates
    ``lambda_vol * losses["loss"]``. Grid updates evaluate the field under no_grad; ``generator`` drives
    the grid's cell sampling and the ray jitter. ``jitter``: True (drawn here), False, or the float32 [R]
    offsets themselves; ``samples``: the march of ``batch``'s rays already started with those offsets
    (:func:`render_rays`; then ``update_grid`` must be False). ``groups``: ``batch`` holds that many
    micro-batches of rays one after another (equally many each): the losses are the mean of their losses
    (the eikonal term averaged over each one's samples) and the ray batch is updated once per micro-batch."""
    if update_grid:
        occ_grid.update(field, inv_s, iteration, step_size, generator=generator)
    bg = batch.get("bg_color", bg_color)
    R = batch["rays_o"].shape[0]
    if isinstance(jitter, torch.Tensor):
        jit = jitter
    else:
        jit = torch.rand(R, device=batch["rays_o"].device, generator=generator) if jitter else None
    out = render_rays(batch["rays_o"], batch["rays_d"], field, color_fn, inv_s, occ_grid, step_size=step_size,
                      bg_color=bg, cos_anneal_ratio=cos_anneal_ratio(iteration, cos_anneal_end), jitter=jit,
                      early_stop_eps=early_stop_eps, near=near, far=far, max_samples=max_samples, samples=samples)
    groups = max(int(groups), 1)
    eik_w = group_sample_weights(out["samples"], R, groups) if groups > 1 and out["num_samples"] > 0 else None
    losses = neus_losses(out, batch["rgb"], batch.get("mask"), lambda_photo, lambda_mask, lambda_eik,
                         eikonal_weights=eik_w, groups=groups)
    if ray_batch is not None:
        for _ in range(groups):  # as if the micro-batches had come one by one, each with the mean sample count
            ray_batch.update(out["num_samples"] / groups, R // groups)
    return losses, out


def group_sample_weights(samples, num_rays: int, groups: int) -> torch.Tensor:
    """Per-sample weights [S] that turn a weighted sum over the samples of ``num_rays`` rays (``groups``
    consecutive groups of ``num_rays // groups`` rays) into the mean over the groups of each group's sample
    mean: ``1 / (groups * samples in the sample's group)`` (a group without samples adds 0, as the eikonal
    term of an empty micro-batch does). ``samples``: :class:`adele.ops.occupancy.PackedSamples` (``ray_idx``
    [S], ``ray_count`` [R])."""
    if num_rays % groups:
        raise ValueError(f"group_sample_weights: {num_rays} rays do not split into {groups} equal groups")
    per = num_rays // groups
    counts = samples.ray_count.long().reshape(groups, per).sum(1)  # [groups]
    w = 1.0 / (groups * counts.clamp_min(1).double())
    return w.float()[samples.ray_idx.long() // per]


def _params(*mods):
    ps = []
    for m in mods:
        if isinstance(m, nn.Module):
            ps += [p for p in m.parameters() if p.requires_grad]
        elif isinstance(m, torch.Tensor) and m.requires_grad:
            ps.append(m)
        elif isinstance(m, (tuple, list)):
            ps += _params(*m)
        else:
            owner = getattr(m, "__self__", None)  # bound method of a module
            if isinstance(owner, nn.Module):
                ps += [p for p in owner.parameters() if p.requires_grad]
    seen, out = set(), []
    for p in ps:
        if id(p) not in seen:
            seen.add(id(p))
            out.append(p)
    return out


def train_volumetric(field, color_fn, inv_s, get_batch: Callable, iterations: int, *, occ_grid: OccupancyGrid | None = None,
                     optimizer: torch.optim.Optimizer | None = None, lr: float = 1e-2, ray_batch: DynamicRayBatch | None = None,
                     step_size: float | None = None, cos_anneal_end: int = 0, bg_color=None, lambda_photo: float = 10.0,
                     lambda_mask: float = 1.0, lambda_eik: float = 0.1, early_stop_eps: float = 0.0, start_iteration: int = 0,
                     callback: Callable | None = None, **step_kwargs) -> list[dict]:
    """Standalone volumetric-only NeuS training (the paper's "w/o mesh-based rendering" ablation).

    ``get_batch(num_rays, iteration) -> dict(rays_o, rays_d, rgb[, mask, bg_color])`` supplies random
    training rays (float32, world space, docs/conventions.md). The optimizer defaults to AdamW(betas
    0.9, 0.99, lr) over the parameters of ``field``, ``color_fn`` and ``inv_s`` (modules / tensors /
    bound methods of modules). ``callback(iteration, losses, out)`` runs after each step; returning True
    stops early. ``step_kwargs`` go to :func:`volumetric_step` (near, far, max_samples, jitter,
    generator). Returns the per-iteration history (loss, photo, mask, eikonal, psnr, num_rays,
    num_samples). Afterwards the caller extracts the mesh from the trained SDF (paper: marching tets on
    the adaptive Delaunay grid, done by the trainer).
    """
    if occ_grid is None:
        occ_grid = OccupancyGrid(step_size=step_size)
    if ray_batch is None:
        ray_batch = DynamicRayBatch()
    if optimizer is None:
        params = _params(field, color_fn, inv_s)
        if not params:
            raise ValueError("train_volumetric: no trainable parameters found in field / color_fn / inv_s")
        optimizer = torch.optim.AdamW(params, lr=lr, betas=(0.9, 0.99))
    hist = []
    for it in range(start_iteration, start_iteration + iterations):
        n = ray_batch.num_rays
        batch = get_batch(n, it)
        optimizer.zero_grad(set_to_none=True)
        losses, out = volumetric_step(field, color_fn, inv_s, occ_grid, batch, it, ray_batch=ray_batch,
                                      step_size=step_size, cos_anneal_end=cos_anneal_end, bg_color=bg_color,
                                      lambda_photo=lambda_photo, lambda_mask=lambda_mask, lambda_eik=lambda_eik,
                                      early_stop_eps=early_stop_eps, **step_kwargs)
        if losses["loss"].requires_grad:
            losses["loss"].backward()
            optimizer.step()
        rec = {k: (float(v.detach()) if isinstance(v, torch.Tensor) else float(v)) for k, v in losses.items()}
        rec.update(iteration=it, num_rays=n, num_samples=out["num_samples"])
        hist.append(rec)
        if callback is not None and callback(it, losses, out):
            break
    return hist
