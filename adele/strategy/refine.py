"""How the tet grid is refined (ADELE paper §3.2, App. A): densification, pruning and the deferred prune.

The grid (:class:`adele.model.tetgrid.TetGrid`) provides the mechanics -- inserting and removing rows of
its vertex array with everything per vertex following them (:meth:`TetGrid.apply_update`), Delaunay
rebuilds -- and stores the per-vertex statistics used here, so that they follow every insert/remove, the
checkpoint and the rank-0 broadcast: ``grad_ema`` (EMA of |dL/dv_i|), ``vertex_active`` (seen since the
last prune) and ``prune_pending`` (marked by a deferred prune). This module decides which points to add
and which to remove:

- :func:`accumulate_grad_stats` (after each backward): ``grad_ema = d * grad_ema + (1 - d) * |dL/dv|``.
- :func:`densify`: tets sampled without replacement with probability proportional to the mean EMA of
  their 4 corners, one new point per sampled tet at Dirichlet(1,1,1,1) barycentric coordinates.
- :func:`mark_visible` (each rendered batch): the corners of tets that produced a visible face are active.
- :func:`prune`: passive vertices are removed except the 1-ring (tet-graph) neighbours of active vertices;
  the cage is never pruned. ``defer=True`` only marks them, and the next :func:`densify` removes them in
  the same update as its insertions (one Delaunay rebuild for both).

The log lines ``tetgrid densify #k: ...`` / ``tetgrid prune #k: ...`` (logger ``adele.tetgrid``) are read
by ``benchmarks/run_timeline.py``.
"""

from __future__ import annotations

import logging
import math
import time

import torch

from adele.model.tetgrid import TetGrid
from adele.model.tetmesh import GridUpdate, one_ring_mask
from adele.numfmt import nearest_int

logger = logging.getLogger("adele.tetgrid")


def sample_weighted(weights: torch.Tensor, k: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """k distinct indices drawn without replacement with probability proportional to ``weights`` [M].

    Efraimidis-Spirakis: smallest k of E_j / w_j, E_j ~ Exp(1) (for k = 1 exactly P(j) = w_j / sum w).
    Zero-weight entries are taken only when fewer than k entries have weight (uniformly then).
    Runs on the CPU with ``generator`` (a CPU torch.Generator); returns sorted int64 [k] on the CPU.
    """
    w = weights.detach().to("cpu", torch.float64).reshape(-1)
    m = w.shape[0]
    if not 0 <= k <= m:
        raise ValueError(f"cannot draw {k} distinct indices from {m}")
    if torch.any(w < 0) or not torch.all(torch.isfinite(w)):
        raise ValueError("weights must be finite and >= 0")
    e = torch.empty(m, dtype=torch.float64).exponential_(generator=generator)
    pos = w > 0
    key = torch.where(pos, e / w.clamp_min(1e-300), math.inf)
    if int(pos.sum()) < k:  # zero-weight entries rank after every positive one, in random order
        key = torch.where(pos, key, 1e300 * (1.0 + e))
    if k == m:
        return torch.arange(m)
    sel = torch.topk(key, k, largest=False, sorted=False).indices
    return torch.sort(sel).values


# ------------------------------------------------------------------------------------- statistics


@torch.no_grad()
def accumulate_grad_stats(grid: TetGrid, grad: torch.Tensor | None = None) -> None:
    """Update ``grid.grad_ema`` [N] from ``grid.points.grad`` (or ``grad`` [N,3]); call after backward."""
    g = grid.points.grad if grad is None else grad
    if g is None:
        return
    mag = g.detach().norm(dim=1).to(grid.grad_ema.dtype)
    mag[: grid.n_cage] = 0
    grid.grad_ema.mul_(grid.grad_ema_decay).add_(mag, alpha=1.0 - grid.grad_ema_decay)
    grid.n_grad_accum += 1


@torch.no_grad()
def mark_visible(grid: TetGrid, face_tet_ids: torch.Tensor, mask: torch.Tensor | None = None) -> None:
    """Mark the 4 corners of the given tets (int tensor, any shape; negative or out-of-range ids ignored)
    active in ``grid.vertex_active``; with ``mask`` (bool, same number of elements) only the tets where it
    is True.

    Pass ``mesh.face_tet`` with ``mask=`` the faces rasterized in a training view
    (:func:`adele.render.mesh.visible_faces`), or ``mesh.face_tet[visible_face_ids]``; ids refer to the
    *current* ``tets``, so call it in the same iteration, before a rebuild. No host sync: the selection is a
    0/1 weight of an integer scatter (deterministic), not a compaction.
    """
    ids = face_tet_ids.reshape(-1).to(grid.device).long()
    if ids.numel() == 0 or grid.num_tets == 0:
        return
    keep = (ids >= 0) & (ids < grid.num_tets)
    if mask is not None:
        if mask.numel() != ids.numel():
            raise ValueError(f"mark_visible: mask has {mask.numel()} elements, face_tet_ids {ids.numel()}")
        keep &= mask.reshape(-1).to(grid.device, torch.bool)
    corners = grid.tets[torch.where(keep, ids, 0)].long().reshape(-1)  # [4n]
    hits = torch.zeros(grid.num_points, dtype=torch.int32, device=grid.device)
    hits.scatter_add_(0, corners, keep.to(torch.int32).repeat_interleave(4))
    grid.vertex_active |= hits > 0


def prune_mask(grid: TetGrid) -> torch.Tensor:
    """bool [N] of the vertices :func:`prune` would keep: active + their 1-ring + cage."""
    keep = one_ring_mask(grid.tets, grid.vertex_active)
    keep[: grid.n_cage] = True
    return keep


def pending_prune_count(grid: TetGrid) -> int:
    """Vertices a deferred prune will remove at the next :func:`densify` (0: none pending; a host read)."""
    return int(grid.prune_pending.sum()) if grid.prune_pending.numel() else 0


def _refresh_pending(grid: TetGrid) -> int:
    """Keep the pending vertices that became active, or neighbours of active ones, since the deferred prune
    marked them (the activity marks collected since then); returns how many stay pending."""
    if bool(grid.vertex_active.any()):
        grid.prune_pending &= ~one_ring_mask(grid.tets, grid.vertex_active)
    return pending_prune_count(grid)


# ------------------------------------------------------------------------------------- densify


@torch.no_grad()
def densify(grid: TetGrid, fraction: float = 0.5, max_points: int = 1_000_000, generator: torch.Generator | None = None,
            optimizer=None, rebuild: bool = True, min_barycentric: float = 1e-3) -> GridUpdate:
    """Insert one point into each of K sampled tets of ``grid``, K = min(nearest_int(fraction * M), max_points - N).

    Tets are sampled without replacement with probability proportional to the mean ``grad_ema`` of their
    corners (Efraimidis-Spirakis keys; zero-weight tets only fill up when fewer than K tets have weight,
    uniformly then). Each new point is ``sum_k b_k v_k`` with b ~ Dirichlet(1,1,1,1) (normalised Exp(1)
    draws, floored at ``min_barycentric`` and renormalised so points are strictly inside their tet),
    clamped into the ROI, with zero EMA, zero activity and zero optimiser moments. A pending deferred prune
    is applied in the same update. ``generator``: a CPU torch.Generator (default: the grid's own, seeded and
    checkpointed). Returns a :class:`GridUpdate`; with ``rebuild`` the grid is re-triangulated right away.
    """
    t0 = time.perf_counter()
    grid.ensure_tets("densify")
    g = generator if generator is not None else grid.generator
    n = grid.num_points
    tets = grid.tets.long()
    pending = pending_prune_count(grid)
    if pending:
        pending = _refresh_pending(grid)
    if pending:
        # a deferred prune (prune(defer=True)) is applied in this same update: the kept vertices are those not
        # pending, and the new points go into tets of kept vertices only (the pruned grid's tets around the
        # active region are these same tets: removing a vertex only re-triangulates its own star, which has no
        # active vertex, see prune()), so one rebuild follows instead of two
        kept = ~grid.prune_pending
        eligible = torch.nonzero(kept[tets].all(1)).squeeze(1)
        n_base = n - pending
    else:
        kept, eligible, n_base = None, None, n
    m = grid.num_tets if eligible is None else int(eligible.shape[0])
    k = max(0, min(nearest_int(fraction * m), int(max_points) - n_base))
    if k <= 0:
        logger.info("tetgrid densify: nothing to insert (N=%d, max_points=%d, fraction=%.3f)", n_base, max_points,
                    fraction)
        if pending:  # the removal of the deferred prune alone
            return _remove(grid, torch.nonzero(kept).squeeze(1), optimizer, t0, rebuild, "deferred")
        return GridUpdate(torch.arange(n, device=grid.device), "none", n, n)
    if eligible is not None:
        tets = tets[eligible]
    w = grid.grad_ema[tets].mean(1)
    sel = sample_weighted(w, k, g)
    n_pos = int((w > 0).sum())
    b = torch.empty((k, 4), dtype=torch.float64).exponential_(generator=g)
    b = b / b.sum(1, keepdim=True)
    b = b.clamp_min(min_barycentric)
    b = b / b.sum(1, keepdim=True)
    sel_d = sel.to(grid.device)
    corners = grid.points.detach()[tets[sel_d]].to(torch.float64)  # [k,4,3]
    newp = (b.to(grid.device)[:, :, None] * corners).sum(1).to(grid.points.dtype)
    base = torch.arange(n, device=grid.device) if kept is None else torch.nonzero(kept).squeeze(1)
    index = torch.cat([base, torch.full((k,), -1, dtype=torch.int64, device=grid.device)])
    grid.apply_update(torch.cat([grid.points.detach()[base], newp], 0), index, optimizer)
    grid.project_rows_(torch.arange(n_base, n_base + k, device=grid.device))
    if pending:
        grid.n_prune += 1
    grid.n_densify += 1
    parent = sel_d if eligible is None else eligible[sel_d]  # ids in the tets of before this update
    upd = GridUpdate(index, "densify", n, n_base + k, parent_tet=parent,
                     barycentric=b.to(torch.float32).to(grid.device))
    dt = time.perf_counter() - t0
    # (the "densify #k: ... in S s" form that benchmarks/run_timeline.py reads)
    removed = f", -{pending} of deferred prune #{grid.n_prune}" if pending else ""
    logger.info("tetgrid densify #%d: +%d points%s (%d -> %d; %d of %d tets%s had weight) in %.3f s",
                grid.n_densify, k, removed, n, n_base + k, n_pos, m, " of kept vertices" if pending else "", dt)
    if rebuild:
        grid.rebuild()
    return upd


# ------------------------------------------------------------------------------------- prune


@torch.no_grad()
def prune(grid: TetGrid, optimizer=None, rebuild: bool = True, reset: bool = True, defer: bool = False) -> GridUpdate:
    """Remove the passive vertices of ``grid`` except the 1-ring neighbours of active ones; never the cage.

    Skipped (logged) when no vertex was marked active since the last prune. ``reset`` clears the activity
    marks afterwards. Returns a :class:`GridUpdate`; with ``rebuild`` the grid is re-triangulated right away.

    ``defer``: only mark the vertices (``prune_pending``); the next :func:`densify` removes them in the same
    update as its insertions (one Delaunay rebuild for both; a prune without ``defer`` removes them too).
    Rendering does not see them meanwhile: a removed vertex has no active neighbour, so it is in no tet with
    an active corner, and removing points from a Delaunay tetrahedralisation only re-triangulates their
    stars (empty spheres stay empty), so the tets of the active vertices are the same with or without them.
    """
    t0 = time.perf_counter()
    grid.ensure_tets("prune")
    n = grid.num_points
    n_active = int(grid.vertex_active.sum())
    if n_active == 0:
        logger.warning("tetgrid prune: no vertex marked active since the last prune (mark_visible never "
                       "called?); skipping")
        if not defer and pending_prune_count(grid):  # no new marks: the pending vertices alone
            return _remove(grid, torch.nonzero(~grid.prune_pending).squeeze(1), optimizer, t0, rebuild, "deferred")
        return GridUpdate(torch.arange(n, device=grid.device), "none", n, n)
    if pending_prune_count(grid):
        _refresh_pending(grid)  # vertices marked by an earlier deferred prune that are active again stay
    keep = prune_mask(grid) & ~grid.prune_pending
    if defer:
        grid.prune_pending |= ~keep
        if reset:
            grid.vertex_active.zero_()
        logger.info("tetgrid prune (deferred): %d of %d vertices marked for removal at the next densify "
                    "(%d active)", pending_prune_count(grid), n, n_active)
        return GridUpdate(torch.arange(n, device=grid.device), "none", n, n)
    index = torch.nonzero(keep).squeeze(1)
    if int(index.shape[0]) == n:
        logger.info("tetgrid prune: all %d vertices active or 1-ring neighbours; nothing removed", n)
        if reset:
            grid.vertex_active.zero_()
        return GridUpdate(torch.arange(n, device=grid.device), "none", n, n)
    return _remove(grid, index, optimizer, t0, rebuild, f"{n_active} active", reset=reset)


def _remove(grid: TetGrid, index: torch.Tensor, optimizer, t0: float, rebuild: bool, why: str,
            reset: bool = False) -> GridUpdate:
    """Keep only the vertices ``index`` (sorted ids): the removal of a prune, immediate or deferred; one
    ``prune #k: removed ...`` log line (``why``: its parenthesis, e.g. how many vertices were active)."""
    n, n_after = grid.num_points, int(index.shape[0])
    grid.apply_update(grid.points.detach()[index].clone(), index, optimizer)
    if reset:
        grid.vertex_active.zero_()
    grid.n_prune += 1
    logger.info("tetgrid prune #%d: removed %d of %d vertices (%s, %d kept) in %.3f s",
                grid.n_prune, n - n_after, n, why, n_after, time.perf_counter() - t0)
    if rebuild:
        grid.rebuild()
    return GridUpdate(index, "prune", n, n_after)
