"""Adaptive Delaunay tetrahedral grid with optimisable vertex positions (ADELE paper §3.1-3.2, App. A).

Coordinate conventions: docs/conventions.md (world space after scene normalisation; ROI = ball of radius
0.6 or a cube; SDF negative inside; tets [a, b, c, d] positively oriented, det[b-a, c-a, d-a] > 0).

Layout of the vertex array ``points`` (float32 [N,3], an ``nn.Parameter`` optimised by the trainer,
paper: AdamW, lr 1e-4):

* rows ``[0, n_cage)`` are the fixed outer **cage**: a layer of points just outside the ROI (radius
  ``radius * (1 + cage_margin)`` with a few % random radial spread, or the faces and corners of an
  enlarged cube) in general position. It is the convex hull of the triangulation, is never
  optimised (a gradient hook zeroes its rows, :meth:`TetGrid.clamp_` restores its positions after each
  optimiser step, undoing e.g. AdamW weight decay), never pruned, and its SDF is forced positive by
  the trainer with :meth:`TetGrid.force_cage_positive`, so the marching-tets mesh is always closed
  inside the ROI. ``is_cage`` (bool [N]) marks these rows.
* rows ``[n_cage, N)`` are free points, initialised uniformly in the ROI, clamped to it by
  :meth:`TetGrid.clamp_`. Densified points are appended at the end; pruning keeps row order.

Connectivity ``tets`` (int32 [M,4], positively oriented) is rebuilt by Delaunay triangulation
(:mod:`adele.delaunay`, scipy or tetgen) every ``rebuild_every`` iterations
(:meth:`TetGrid.maybe_rebuild`) and right after every densify/prune; optionally in the background
(a worker thread or process triangulates a snapshot while training goes on; the result is swapped in
only if all its tets are still positively oriented for the moved points, else a synchronous rebuild
runs). ``tets_version`` increases with every new connectivity (cache marching-tets topology on it).
Installed tets are in canonical form (:func:`adele.model.tetmesh.canonical_tets`: ids ascending within a
tet up to orientation, tets sorted), so the same Delaunay tets give the same tensor whichever back end or
path found them.

With ``repair=True`` and ``backend="warp"`` a rebuild of an unchanged vertex set (one that only follows
optimiser moves; not the first one after construction, densify, prune or a checkpoint load of a dirty
grid) restores the Delaunay property of the previous tets for the moved points with
:func:`adele.delaunay.repair_triangulation` (local repair on the Warp device, certified there)
instead of a full triangulation; on any failure, or when a repaired tet is flat / non-positive for the
current positions, the full path runs (logged; ``last_rebuild_path`` says "repair" or "full"). Repairs
chain on the Warp device: the last :class:`~adele.delaunay.Triangulation`'s ``warp_result`` (a repair's,
or a full warp build's) is the next repair's input (its face adjacency reused), and on a CUDA grid whose
device is the Warp device the points go in and the tets come back as device tensors (no host copies).
Scheduled rebuilds then run synchronously even with ``background`` set: the repair is cheap (H100, 1M
points: 0.32 s), and running Warp kernels (and their first-use compile) from a worker thread alongside
the training's own Warp / CUDA launches is not validated here. Rebuilds that cannot repair (the grid
just densified / pruned) still use the background worker as before.

Refinement: the grid stores the per-vertex statistics of :mod:`adele.strategy` -- ``grad_ema`` (EMA of
|dL/dv_i|), ``vertex_active`` (seen since the last prune) and ``prune_pending`` (marked by a deferred
prune) -- so that they follow every insert/remove, checkpoint and rank-0 broadcast; which points to add
or remove, and when, is the strategy's (:mod:`adele.strategy.refine`, :class:`adele.strategy.GridStrategy`).
Every insert/remove (:meth:`TetGrid.apply_update`) is described by a :class:`~adele.model.tetmesh.GridUpdate` whose ``index``
maps new rows to old rows (-1 = new point); :func:`~adele.model.tetmesh.remap_optimizer_state` (or passing ``optimizer=`` /
:meth:`attach_optimizer`) moves the optimiser state (AdamW ``exp_avg``/``exp_avg_sq``, any per-row
tensor) along with the points; new points start with zero moments, ``step`` is kept.

Typical training-loop use (the trainer: :class:`adele.train.trainer.Trainer`)::

    grid = TetGrid(n_init=250_000, device="cuda")
    opt = torch.optim.AdamW(grid.param_groups(lr=1e-4) + other_groups, betas=(0.9, 0.99))
    grid.attach_optimizer(opt)
    for it in range(iters):
        sdf = grid.force_cage_positive(field(grid.points))
        mesh = marching_tets(grid.points, grid.tets, sdf)        # adele.ops.marching_tets
        ...rasterize, loss.backward()...
        opt.step(); opt.zero_grad(); grid.clamp_()
        ...densify / prune (adele.strategy.refine)...
        grid.maybe_rebuild(it)

All log lines (rebuild timings, jitter/repair events; the strategy's densify/prune counts too) go to logger
``adele.tetgrid``.
"""

from __future__ import annotations

import logging
import math
import time
from concurrent.futures import Future

import numpy as np
import torch
from torch import nn

from adele.delaunay import frontend as _dl
from adele.delaunay import Triangulation, TriangulationError, triangulate
from adele.model.tetmesh import canonical_tets, remap_optimizer_state, tet_signed_volumes6
from adele.numfmt import nearest_int

logger = logging.getLogger("adele.tetgrid")

__all__ = ["TetGrid", "Triangulation", "TriangulationError"]

def _fibonacci_sphere(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    phi = np.arccos(1.0 - 2.0 * i / n)
    theta = math.pi * (1.0 + 5.0 ** 0.5) * i
    return np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], 1)


# --------------------------------------------------------------------------------------------------


class TetGrid(nn.Module):
    """Optimisable Delaunay tet grid (see module docstring; conventions: docs/conventions.md).

    Args:
        n_init: number of free points sampled uniformly in the ROI (paper: 250k).
        roi: "sphere" (ball of ``radius`` around ``center``) or "cube" (half side ``half_extent``,
            default ``radius``).
        radius, center, half_extent: ROI geometry (world units after normalisation).
        cage_points: number of cage points; None = from the free-point spacing h = (V_roi / n_init)^(1/3)
            as area / (cage_spacing * h)^2 (at least 128).
        cage_margin: cage distance outside the ROI, relative to radius / half_extent.
        cage_spacing: cage point spacing relative to h (when ``cage_points`` is None).
        backend: triangulation back end "auto" | "scipy" | "tetgen" | "warp" (:mod:`adele.delaunay`);
            "auto" is resolved for ``device`` here (:func:`adele.delaunay.resolve_backend`: warp on
            CUDA, scipy on the CPU).
        rebuild_every: :meth:`maybe_rebuild` re-triangulates every this many iterations (0 = never).
        background: None/False (synchronous), True/"auto" (thread for scipy, process for tetgen, whose
            extension holds the GIL), "thread" or "process".
        repair: with ``backend="warp"``, rebuild an unchanged vertex set by incremental repair of the
            previous tets (:func:`adele.delaunay.repair_triangulation`) with a full-triangulation
            fallback; scheduled rebuilds then stay synchronous (see the module docstring).
        grad_ema_decay: EMA decay of |dL/dv_i| (ema = decay * ema + (1 - decay) * |g|).
        seed: seeds the initial sampling, the cage, the densify generator and the triangulation jitter.
        device: torch device of all tensors (triangulation itself runs on the CPU).
        build: triangulate at construction.
    """

    def __init__(
        self,
        n_init: int = 250_000,
        *,
        roi: str = "sphere",
        radius: float = 0.6,
        center=(0.0, 0.0, 0.0),
        half_extent: float | None = None,
        cage_points: int | None = None,
        cage_margin: float = 0.1,
        cage_spacing: float = 2.0,
        backend: str = "scipy",
        rebuild_every: int = 100,
        background=None,
        repair: bool = False,
        grad_ema_decay: float = 0.9,
        seed: int = 0,
        device="cpu",
        build: bool = True,
    ):
        super().__init__()
        if roi not in ("sphere", "cube"):
            raise ValueError(f"roi must be 'sphere' or 'cube', got {roi!r}")
        if n_init < 1:
            raise ValueError(f"n_init must be >= 1, got {n_init}")
        if not 0.0 <= grad_ema_decay < 1.0:
            raise ValueError(f"grad_ema_decay must be in [0, 1), got {grad_ema_decay}")
        if background is True:
            background = "auto"
        if background not in (None, False, "auto", "thread", "process"):
            raise ValueError(f"background must be None, True, 'auto', 'thread' or 'process', got {background!r}")
        device = torch.device(device.torch if hasattr(device, "torch") else device)
        self.roi = roi
        self.radius = float(radius)
        self.half_extent = float(half_extent if half_extent is not None else radius)
        self.center = tuple(float(c) for c in center)
        self.cage_margin = float(cage_margin)
        self.backend = _dl.resolve_backend(backend, device)
        self.rebuild_every = int(rebuild_every)
        self.background = background or None
        self.repair = bool(repair)
        self.grad_ema_decay = float(grad_ema_decay)
        self.seed = int(seed)

        rng = np.random.default_rng(seed)
        cage = self._make_cage(rng, n_init, cage_points, cage_spacing)
        free = self._sample_roi(rng, n_init)
        pts = torch.from_numpy(np.concatenate([cage, free], 0).astype(np.float32)).to(device)
        self.n_cage = int(len(cage))
        n = pts.shape[0]
        self._set_points(pts)
        self.register_buffer("cage_positions", pts[: self.n_cage].clone())
        self.register_buffer("tets", torch.zeros((0, 4), dtype=torch.int32, device=device))
        self.register_buffer("grad_ema", torch.zeros(n, dtype=torch.float32, device=device))
        self.register_buffer("vertex_active", torch.zeros(n, dtype=torch.bool, device=device))
        # vertices a deferred prune (prune(defer=True)) removes at the next densify (True = remove)
        self.register_buffer("prune_pending", torch.zeros(n, dtype=torch.bool, device=device))
        self.generator = torch.Generator(device="cpu").manual_seed(seed)
        # counters (checkpointed through get_extra_state)
        self.tets_version = 0
        self.n_rebuilds = 0
        self.n_densify = 0
        self.n_prune = 0
        self.n_grad_accum = 0
        self.last_rebuild_iteration = -1
        self.rebuild_seconds_blocking = 0.0  # wall time the caller spent inside rebuilds (sync + swap)
        self.last_triangulation: Triangulation | None = None
        self.last_rebuild_path: str | None = None  # "repair" | "full" | "background" (last connectivity)
        self.unused_vertices = torch.zeros(0, dtype=torch.int64)
        self._dirty = True  # connectivity does not match the vertex set
        self._optimizer = None
        self._executor = None
        self._executor_kind = None
        self._bg: tuple | None = None
        self._topo = None
        if build:
            self.rebuild()

    # ------------------------------------------------------------------ construction helpers
    def _roi_volume_area(self, scale: float = 1.0) -> tuple[float, float]:
        if self.roi == "sphere":
            r = self.radius * scale
            return 4.0 / 3.0 * math.pi * r ** 3, 4.0 * math.pi * r ** 2
        a = self.half_extent * scale
        return 8.0 * a ** 3, 24.0 * a ** 2

    def _make_cage(self, rng: np.random.Generator, n_init: int, cage_points, cage_spacing: float) -> np.ndarray:
        c = np.asarray(self.center)
        if cage_points is None:
            vol, _ = self._roi_volume_area()
            _, area = self._roi_volume_area(1.0 + self.cage_margin)
            h = (vol / n_init) ** (1.0 / 3.0)
            cage_points = max(128, int(math.ceil(area / (cage_spacing * h) ** 2)))
        cage_points = int(cage_points)
        if cage_points < 32:
            raise ValueError(f"cage_points must be >= 32, got {cage_points}")
        if self.roi == "sphere":
            d = _fibonacci_sphere(cage_points)
            r = self.radius * (1.0 + self.cage_margin) * (1.0 + 0.05 * rng.random(cage_points))
            return c + d * r[:, None]
        a = self.half_extent * (1.0 + self.cage_margin)
        k = max(2, nearest_int(math.sqrt(max(cage_points - 8, 6) / 6.0)))
        u = (np.arange(k) + 0.5) / k * 2.0 - 1.0
        uu, vv = np.meshgrid(u, u, indexing="ij")
        faces = []
        for axis in range(3):
            for sign in (-1.0, 1.0):
                q = np.zeros((k * k, 3))
                o = [ax for ax in range(3) if ax != axis]
                q[:, o[0]] = (uu.ravel() + (rng.random(k * k) - 0.5) * 0.6 * 2 / k) * a
                q[:, o[1]] = (vv.ravel() + (rng.random(k * k) - 0.5) * 0.6 * 2 / k) * a
                q[:, axis] = sign * a * (1.0 + 0.03 * rng.random(k * k))
                faces.append(q)
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
        corners = corners * a * (1.0 + 0.02 + 0.03 * rng.random((8, 3)))
        return c + np.concatenate(faces + [corners], 0)

    def _sample_roi(self, rng: np.random.Generator, n: int) -> np.ndarray:
        c = np.asarray(self.center)
        if self.roi == "sphere":
            d = rng.normal(size=(n, 3))
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            r = self.radius * rng.random(n) ** (1.0 / 3.0)
            return c + d * r[:, None]
        return c + rng.uniform(-self.half_extent, self.half_extent, size=(n, 3))

    def _set_points(self, pts: torch.Tensor) -> None:
        """Install a new vertex parameter (with the gradient hook that zeroes the cage rows)."""
        p = nn.Parameter(pts.detach().contiguous(), requires_grad=True)
        n_cage = self.n_cage

        def _zero_cage(g: torch.Tensor) -> torch.Tensor:
            g = g.clone()
            g[:n_cage] = 0
            return g

        p.register_hook(_zero_cage)
        self.points = p

    @classmethod
    def from_config(cls, grid_cfg, device="cpu", **kw) -> "TetGrid":
        """Build from ``adele.config.GridConfig`` (fields n_init, roi, radius, cage_points, backend,
        rebuild_every, background_rebuild, repair, grad_ema_decay, seed)."""
        args = dict(
            n_init=grid_cfg.n_init, roi=grid_cfg.roi, radius=grid_cfg.radius,
            cage_points=getattr(grid_cfg, "cage_points", None), backend=grid_cfg.backend,
            rebuild_every=grid_cfg.rebuild_every,
            background="auto" if getattr(grid_cfg, "background_rebuild", False) else None,
            repair=bool(getattr(grid_cfg, "repair", False)),
            grad_ema_decay=grid_cfg.grad_ema_decay, seed=grid_cfg.seed, device=device,
        )
        args.update(kw)
        return cls(**args)

    def outside_hull(self, x: torch.Tensor) -> torch.Tensor:
        """bool [P]: the points ``x`` [P,3] lie outside a ball (sphere ROI) or cube (cube ROI) around the ROI
        centre that holds every cage point, hence outside the grid's convex hull and so in free space for any
        marching-tets mesh of the grid (the cage's SDF is forced positive). From there the closed mesh shows no
        back face, which lets training renders cull them (:class:`adele.train.trainer.Trainer`)."""
        c = torch.tensor(self.center, dtype=torch.float64)
        cage = self.cage_positions.detach().double().cpu() - c
        q = x.detach().double().cpu().reshape(-1, 3) - c
        if self.roi == "sphere":
            return q.norm(dim=-1) > float(cage.norm(dim=-1).max())
        return q.abs().amax(dim=-1) > float(cage.abs().max())

    # ------------------------------------------------------------------ basic properties
    @property
    def num_points(self) -> int:
        return int(self.points.shape[0])

    @property
    def num_free(self) -> int:
        return self.num_points - self.n_cage

    @property
    def num_tets(self) -> int:
        return int(self.tets.shape[0])

    @property
    def device(self) -> torch.device:
        return self.points.device

    @property
    def is_cage(self) -> torch.Tensor:
        """bool [N]: True for the fixed cage rows (the first ``n_cage``)."""
        m = torch.zeros(self.num_points, dtype=torch.bool, device=self.device)
        m[: self.n_cage] = True
        return m

    @property
    def needs_rebuild(self) -> bool:
        """True when ``tets`` does not describe the current vertex set (after densify/prune with rebuild=False)."""
        return self._dirty

    def extra_repr(self) -> str:
        return (f"roi={self.roi}, radius={self.radius}, n_points={self.num_points}, n_cage={self.n_cage}, "
                f"n_tets={self.num_tets}, backend={self.backend}")

    def topology(self):
        """:class:`adele.ops.marching_tets.TetTopology` of the current ``tets`` (built once per
        connectivity, i.e. per ``tets_version`` and vertex count; imports the Warp kernels lazily)."""
        from adele.ops.marching_tets import TetTopology

        key = (self.tets_version, self.num_points, self.num_tets)
        if self._topo is None or self._topo[0] != key:
            if self._dirty:
                raise RuntimeError("topology(): the vertex set changed since the last rebuild; call rebuild() first")
            self._topo = (key, TetTopology.build(self.tets, self.num_points))
        return self._topo[1]

    # ------------------------------------------------------------------ optimiser integration
    def param_groups(self, lr: float = 1e-4, weight_decay: float = 0.0) -> list[dict]:
        """Optimizer parameter group(s) for the vertex positions (paper: lr 1e-4; no weight decay by
        default, decaying positions towards the origin makes no sense)."""
        return [{"params": [self.points], "lr": lr, "weight_decay": weight_decay, "name": "tet_points"}]

    def attach_optimizer(self, optimizer: torch.optim.Optimizer | None) -> None:
        """Remember ``optimizer``: densify/prune then keep its state aligned automatically."""
        self._optimizer = optimizer

    def apply_update(self, new_points: torch.Tensor, index: torch.Tensor, optimizer=None) -> None:
        """Install the new vertex array and re-index every per-vertex tensor (+ optimiser state)."""
        old = self.points
        keep = index >= 0
        src = index[keep]

        def remap(buf: torch.Tensor) -> torch.Tensor:
            out = torch.zeros((index.shape[0],) + tuple(buf.shape[1:]), dtype=buf.dtype, device=buf.device)
            out[keep] = buf[src]
            return out

        self.grad_ema = remap(self.grad_ema)
        self.vertex_active = remap(self.vertex_active)
        self.prune_pending = remap(self.prune_pending)
        self._set_points(new_points)
        for opt in {id(o): o for o in (optimizer, self._optimizer) if o is not None}.values():
            remap_optimizer_state(opt, old, self.points, index)
        self._dirty = True
        self.unused_vertices = torch.zeros(0, dtype=torch.int64)

    # ------------------------------------------------------------------ SDF / position constraints
    def force_cage_positive(self, sdf: torch.Tensor, min_value: float = 1e-3) -> torch.Tensor:
        """Return ``sdf`` (float [N]) with the cage rows clamped to >= ``min_value`` (differentiable
        where not clamped; out of place). Keeps the marching-tets surface strictly inside the cage."""
        if sdf.shape[0] != self.num_points:
            raise ValueError(f"sdf has {sdf.shape[0]} rows, grid has {self.num_points} points")
        cage = self.is_cage.view(-1, *([1] * (sdf.dim() - 1)))
        return torch.where(cage, sdf.clamp_min(min_value), sdf)

    @torch.no_grad()
    def clamp_(self) -> "TetGrid":
        """Project free points into the ROI and restore the cage positions (call after optimizer.step())."""
        p = self.points.data
        c = torch.tensor(self.center, dtype=p.dtype, device=p.device)
        free = p[self.n_cage:]
        if self.roi == "sphere":
            d = free - c
            r = d.norm(dim=1, keepdim=True)
            scale = torch.where(r > self.radius, self.radius / r.clamp_min(1e-30), torch.ones_like(r))
            free.copy_(c + d * scale)
        else:
            free.copy_(torch.minimum(torch.maximum(free, c - self.half_extent), c + self.half_extent))
        p[: self.n_cage] = self.cage_positions
        return self

    def project_rows_(self, rows: torch.Tensor) -> None:
        """Clamp the given free rows into the ROI (used for freshly inserted points)."""
        p = self.points.data
        c = torch.tensor(self.center, dtype=p.dtype, device=p.device)
        q = p[rows]
        if self.roi == "sphere":
            d = q - c
            r = d.norm(dim=1, keepdim=True)
            q = c + d * torch.where(r > self.radius, self.radius / r.clamp_min(1e-30), torch.ones_like(r))
        else:
            q = torch.minimum(torch.maximum(q, c - self.half_extent), c + self.half_extent)
        p[rows] = q

    # ------------------------------------------------------------------ triangulation
    def _install_triangulation(self, tri: Triangulation, snapshot: np.ndarray | None = None,
                               tets: torch.Tensor | None = None) -> None:
        if len(tri.jittered):
            idx = torch.from_numpy(tri.jittered).to(self.device)
            with torch.no_grad():
                if snapshot is None:
                    self.points.data[idx] = torch.from_numpy(tri.points[tri.jittered]).to(self.points.dtype).to(self.device)
                else:  # background result: apply the jitter displacement to the moved points
                    delta = tri.points[tri.jittered] - snapshot[tri.jittered]
                    self.points.data[idx] += torch.from_numpy(delta).to(self.points.dtype).to(self.device)
            logger.info("tetgrid: wrote back %d jittered positions", len(tri.jittered))
        # canonical order (adele.model.tetmesh.canonical_tets): every back end and path (scipy, Warp build,
        # Warp repair) that finds the same Delaunay tets installs the same tensor, so the run does not depend
        # on which one found them; the back end's own order stays in `tri` for the next repair
        self.tets = canonical_tets(tets if tets is not None else torch.from_numpy(tri.tets).to(self.device))
        self.unused_vertices = torch.from_numpy(tri.unused)
        self.last_triangulation = tri
        self.tets_version += 1
        self.n_rebuilds += 1
        self._dirty = False

    def _snapshot(self) -> np.ndarray:
        return self.points.detach().to("cpu", torch.float32).numpy().copy()

    def can_repair(self, backend: str | None = None) -> bool:
        """True when the next rebuild would try the incremental repair: ``repair`` on, back end "warp",
        and the current ``tets`` triangulate the current vertex set (no densify/prune since)."""
        return (self.repair and (backend or self.backend) == "warp" and not self._dirty and self.num_tets > 0
                and int(self.tets.max()) < self.num_points)

    def _repair_on_device(self) -> bool:
        """True when the grid lives on the CUDA device the Warp repair runs on: points and tets then go to
        the repair and come back without host copies."""
        if self.device.type != "cuda":
            return False
        try:
            from adele.ops._wp import wp

            wdev = wp.get_device(_dl._warp_device())
        except Exception:  # warp missing / broken: the repair itself reports it (host path)
            return False
        idx = self.device.index if self.device.index is not None else torch.cuda.current_device()
        return bool(wdev.is_cuda and wdev.ordinal == idx)

    def _previous_tets(self, on_device: bool):
        """Previous tets for the repair: the last result's WarpResult when it still describes ``tets``
        (chained on the Warp device: its face adjacency is reused), else the host tets, else ``tets``."""
        lt = self.last_triangulation
        m = self.num_tets
        if lt is not None and lt.warp_result is not None and len(lt.warp_result.tets_wp) == m:
            return lt.warp_result
        if lt is not None and lt.tets is not None and lt.tets.shape == tuple(self.tets.shape):
            return lt.tets
        return self.tets if on_device else self.tets.cpu().numpy()

    def _try_repair(self) -> tuple[Triangulation | None, torch.Tensor | None, str | None]:
        """Incremental repair of the current tets for the current positions; (tri, tets on the grid's
        device, None) on success, (None, None, why) when the full path must run."""
        on_dev = self._repair_on_device()
        pts = self.points.detach() if on_dev else self._snapshot()
        try:
            kw = {"download": False} if on_dev else {}
            tri = _dl.repair_triangulation(pts, self._previous_tets(on_dev), "warp", seed=self.seed + self.n_rebuilds,
                                           **kw)
        except Exception as e:  # TriangulationError of the internal fallback, warp failures, bad input
            return None, None, f"{type(e).__name__}: {e}"
        # repair_triangulation runs triangulate() itself when the repair cannot be used
        if not tri.repaired:
            return None, None, "repair_triangulation fell back to a full triangulation"
        if tri.tets is not None:
            tets = torch.from_numpy(tri.tets).to(self.device)
        else:  # CUDA: the repaired tets stay on the device (own copy: the WarpResult is chained next time)
            from adele.ops._wp import wp

            tets = wp.to_torch(tri.warp_result.tets_wp).to(self.device, torch.int32).clone()
        # flat tets (|det| < flat_tol x edge^3) were already checked on the Warp device; this re-checks
        # the sign on the grid's device (where the points live: no host pass over millions of tets)
        det = tet_signed_volumes6(self.points.detach(), tets)
        bad = int((det <= 0).sum())
        if bad:
            return None, None, f"{bad} of {len(det)} repaired tets flat / non-positive"
        return tri, tets, None

    def rebuild(self, iteration: int | None = None, backend: str | None = None) -> Triangulation:
        """Synchronous Delaunay re-triangulation of the current points (logs the timing and the path).

        With ``repair`` (see :meth:`can_repair`) the previous tets are repaired for the moved points
        first; any failure falls back to a full triangulation. Jittered (near-duplicate) points are
        written back into ``points``. Cancels (ignores) an in-flight background rebuild. Returns the
        :class:`~adele.delaunay.Triangulation`.
        """
        t0 = time.perf_counter()
        self._drop_background("superseded by a synchronous rebuild")
        tri, tets, path, why = None, None, "full", None
        if self.can_repair(backend):
            tri, tets, why = self._try_repair()
            if tri is not None:
                path = "repair"
            else:
                logger.info("tetgrid: repair not usable (%s); full triangulation", why)
        if tri is None:
            t1 = time.perf_counter()
            tri = triangulate(self._snapshot(), backend or self.backend, seed=self.seed + self.n_rebuilds)
            if why is not None:
                logger.info("tetgrid: full triangulation after the failed repair took %.3f s", time.perf_counter() - t1)
        self._install_triangulation(tri, tets=tets)
        self.last_rebuild_path = path
        if iteration is not None:
            self.last_rebuild_iteration = int(iteration)
        dt = time.perf_counter() - t0
        self.rebuild_seconds_blocking += dt
        logger.info("tetgrid rebuild #%d (sync, %s, %s): %d points (%d cage) -> %d tets in %.3f s (%s %.3f s)",
                    self.n_rebuilds, tri.backend, path, self.num_points, self.n_cage, self.num_tets, dt,
                    "repair" if path == "repair" else "triangulate", tri.seconds)
        return tri

    def _get_executor(self, kind: str):
        if self._executor is not None and self._executor_kind == kind:
            return self._executor
        self.close()
        if kind == "thread":
            from concurrent.futures import ThreadPoolExecutor

            self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="adele-tetgrid")
        else:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor

            # spawn: never fork a process holding a CUDA context; hand the tetgen probe result over
            st = _dl.tetgen_status() if self.backend in ("tetgen", "auto") else None
            self._executor = ProcessPoolExecutor(max_workers=1, mp_context=mp.get_context("spawn"),
                                                 initializer=_dl.set_tetgen_status, initargs=(st,))
        self._executor_kind = kind
        return self._executor

    def _background_kind(self) -> str:
        kind = self.background or "auto"
        if kind == "auto":
            be = self.backend
            if be == "auto":
                be = "tetgen" if _dl.tetgen_status()["usable"] else "scipy"
            kind = "process" if be == "tetgen" else "thread"
        return kind

    def start_background_rebuild(self, iteration: int | None = None, kind: str | None = None) -> bool:
        """Triangulate a snapshot of the current positions in a worker (thread or process).

        Returns False (and does nothing) if one is already in flight. The result is installed by
        :meth:`poll_background_rebuild` (called by :meth:`maybe_rebuild`).
        """
        if self._bg is not None:
            return False
        if self._dirty:
            raise RuntimeError("start_background_rebuild: the vertex set changed since the last rebuild; "
                               "rebuild synchronously first")
        kind = kind or self._background_kind()
        snap = self._snapshot()
        ex = self._get_executor(kind)
        fut: Future = ex.submit(triangulate, snap, self.backend, seed=self.seed + self.n_rebuilds)
        self._bg = (fut, self.num_points, self.tets_version, snap, time.perf_counter(), iteration, kind)
        logger.debug("tetgrid: background rebuild started (%s, %d points)", kind, self.num_points)
        return True

    @property
    def background_in_flight(self) -> bool:
        return self._bg is not None

    def _drop_background(self, why: str) -> None:
        if self._bg is not None:
            fut = self._bg[0]
            fut.cancel()
            logger.info("tetgrid: background rebuild discarded (%s)", why)
            self._bg = None

    def poll_background_rebuild(self, wait: bool = False) -> bool:
        """Install a finished background triangulation; True when new tets were swapped in.

        The swap happens only if the vertex set is unchanged since the snapshot and every tet is still
        positively oriented for the *current* (moved) positions; otherwise a synchronous rebuild runs
        (fallback, logged) and True is returned as well.
        """
        if self._bg is None:
            return False
        fut, n_snap, ver_snap, snap, t_submit, it_snap, kind = self._bg
        if not wait and not fut.done():
            return False
        t0 = time.perf_counter()
        self._bg = None
        try:
            tri: Triangulation = fut.result()
        except Exception as e:  # worker crashed / bad input: fall back
            logger.warning("tetgrid: background rebuild failed (%s: %s); rebuilding synchronously", type(e).__name__, e)
            self.rebuild(it_snap)
            return True
        if n_snap != self.num_points or ver_snap != self.tets_version or self._dirty:
            logger.info("tetgrid: background result discarded (vertex set changed since the snapshot)")
            return False
        tets = torch.from_numpy(tri.tets).to(self.device)
        pts = self.points.detach().clone()
        if len(tri.jittered):
            idx = torch.from_numpy(tri.jittered).to(self.device)
            pts[idx] += torch.from_numpy(tri.points[tri.jittered] - snap[tri.jittered]).to(pts.dtype).to(self.device)
        det = tet_signed_volumes6(pts, tets)
        bad = int((det <= 0).sum())
        if bad:
            logger.warning("tetgrid: background tets: %d of %d inverted/flat for the moved points; "
                           "synchronous fallback rebuild", bad, len(det))
            self.rebuild(it_snap)
            return True
        self._install_triangulation(tri, snapshot=snap)
        self.last_rebuild_path = "background"
        if it_snap is not None:
            self.last_rebuild_iteration = int(it_snap)
        dt = time.perf_counter() - t0
        self.rebuild_seconds_blocking += dt
        logger.info("tetgrid rebuild #%d (background %s, %s): %d points -> %d tets; worker %.3f s, "
                    "latency %.3f s, swap %.3f s", self.n_rebuilds, kind, tri.backend, self.num_points,
                    self.num_tets, tri.seconds, time.perf_counter() - t_submit, dt)
        return True

    def maybe_rebuild(self, iteration: int) -> str | None:
        """Rebuild schedule; call once per iteration (after the optimizer step, clamp_, densify/prune).

        * a finished background rebuild is swapped in (with its orientation check / fallback);
        * if the vertex set changed without a rebuild (``needs_rebuild``) a synchronous rebuild runs;
        * every ``rebuild_every`` iterations (iteration > 0) a rebuild runs: synchronously, or in the
          background when ``background`` is set (skipped while one is still in flight) -- except when
          the incremental repair applies (:meth:`can_repair`), which always runs synchronously.
        Returns "sync", "swapped", "started" or None.
        """
        did = None
        if self._bg is not None and self.poll_background_rebuild():
            did = "swapped"
        if self._dirty:
            self.rebuild(iteration)
            return "sync"
        due = (self.rebuild_every > 0 and iteration > 0 and iteration % self.rebuild_every == 0
               and self.last_rebuild_iteration != iteration)
        if due:
            if self.background and not self.can_repair():
                if self._bg is None and self.start_background_rebuild(iteration):
                    return did or "started"
                logger.debug("tetgrid: scheduled rebuild at %d skipped (background rebuild in flight)", iteration)
            else:
                self.rebuild(iteration)
                return "sync"
        return did

    def close(self) -> None:
        """Shut the background worker down (pending results are dropped)."""
        self._bg = None
        if self._executor is not None:
            self._executor.shutdown(wait=False, cancel_futures=True)
            self._executor = None
            self._executor_kind = None

    def __del__(self):  # pragma: no cover
        try:
            self.close()
        except Exception:
            pass

    # ------------------------------------------------------------------ refinement support
    def ensure_tets(self, what: str) -> None:
        """Make ``tets`` describe the current vertex set before ``what`` (a refinement) uses them: a finished
        background rebuild is installed, a stale connectivity rebuilt (logged)."""
        if self._bg is not None:
            self.poll_background_rebuild()
        if self._dirty or self.num_tets == 0:
            logger.info("tetgrid: %s needs current connectivity; rebuilding first", what)
            self.rebuild()

    # ------------------------------------------------------------------ checkpointing
    def get_extra_state(self):
        return {
            "version": 1,
            "roi": self.roi, "radius": self.radius, "half_extent": self.half_extent, "center": self.center,
            "cage_margin": self.cage_margin, "n_cage": self.n_cage, "backend": self.backend,
            "rebuild_every": self.rebuild_every, "background": self.background,
            "grad_ema_decay": self.grad_ema_decay, "seed": self.seed,
            "tets_version": self.tets_version, "n_rebuilds": self.n_rebuilds, "n_densify": self.n_densify,
            "n_prune": self.n_prune, "n_grad_accum": self.n_grad_accum,
            "last_rebuild_iteration": self.last_rebuild_iteration, "dirty": self._dirty,
            "generator": self.generator.get_state(),
        }

    def set_extra_state(self, state) -> None:
        # (the back end is not restored: it is how, not what -- the config and device decide it, and every
        # back end gives the same tets)
        for k in ("roi", "radius", "half_extent", "cage_margin", "n_cage", "rebuild_every",
                  "background", "grad_ema_decay", "seed", "tets_version", "n_rebuilds", "n_densify",
                  "n_prune", "n_grad_accum", "last_rebuild_iteration"):
            setattr(self, k, state[k])
        self.center = tuple(state["center"])
        self._dirty = bool(state["dirty"])
        self.generator.set_state(state["generator"].to("cpu", torch.uint8))  # map_location may have moved it

    def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
        """Exact restore of points, tets, cage, EMA, activity, counters and the densify generator.

        Tensors are resized to the checkpoint's sizes first. The vertex Parameter is replaced: build
        (or re-create) the optimizer *after* loading, then load its state dict. An in-flight background
        rebuild is dropped.
        """
        self._drop_background("checkpoint load")
        dev = self.device
        extra = state_dict.get("_extra_state")
        if extra is not None:
            self.n_cage = int(extra["n_cage"])
        if "points" in state_dict:
            self._set_points(state_dict["points"].detach().to(dev, torch.float32).clone())
        if "prune_pending" not in state_dict and "vertex_active" in state_dict:  # checkpoints before deferred prunes
            state_dict = dict(state_dict)
            state_dict["prune_pending"] = torch.zeros_like(state_dict["vertex_active"])
        for name in ("cage_positions", "tets", "grad_ema", "vertex_active", "prune_pending"):
            if name in state_dict:
                setattr(self, name, torch.empty_like(state_dict[name], device=dev))
        out = super().load_state_dict(state_dict, strict=strict, assign=assign)
        self.last_triangulation = None
        self.unused_vertices = torch.zeros(0, dtype=torch.int64)
        return out

