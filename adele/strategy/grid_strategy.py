"""The grid strategy: the policy of the adaptive tet grid (ADELE paper §3.2, App. A), as gsplat's
``strategy`` objects are for Gaussians -- a plain object whose hooks the trainer calls at fixed points of
a step, and which decides when and how the grid is densified, pruned and re-triangulated.

Hooks, in the order of one step (iteration ``step``)::

    strategy.on_visibility(step, face_ids, mesh)   # per mesh-branch micro-batch: what the rasterizer saw
    strategy.after_backward(step, grid, mesh)      # after the micro-batches: the visibility marks
    strategy.before_optimizer_step(step, grid)     # gradients final and finite: gradient statistics
    changed = strategy.after_step(step, grid, optimizer)   # densify / prune per schedule
    changed = strategy.rebuild(step, grid) or changed      # Delaunay rebuild per schedule

In distributed training the trainer OR-reduces ``grid.vertex_active`` over the ranks first when
:meth:`GridStrategy.reduces_visibility` says the step's events use it, runs :meth:`~GridStrategy.after_step`
and :meth:`~GridStrategy.rebuild` on rank 0 only and broadcasts the grid (:mod:`adele.train.distributed`).
The strategy keeps no state between steps: the per-vertex statistics live on the grid
(:mod:`adele.strategy.refine`), so the checkpoint and the broadcast carry them.
"""

from __future__ import annotations

from typing import Optional

import torch

from adele.config import Config
from adele.model.tetgrid import TetGrid
from adele.render.mesh import visible_faces
from adele.strategy import refine
from adele.strategy.schedule import GridSchedule


class GridStrategy:
    """Densify / prune / rebuild policy of the tet grid, from ``cfg.grid`` (module docstring).

    Thresholds: ``grid.densify_fraction`` (share of the tets that get a point per densification),
    ``grid.max_points``; ``grid.prune_with_densify`` (a prune followed by a densification before the next
    prune is deferred to it, and the visibility marks are refreshed at each densification)."""

    def __init__(self, cfg: Config):
        self.cfg = cfg
        self.schedule = GridSchedule(cfg)
        self._seen: Optional[tuple] = None  # (step, mesh id, bool [F]) faces seen in this step's micro-batches

    # ------------------------------------------------------------------------------------ hooks
    def on_visibility(self, step: int, face_ids: torch.Tensor, mesh) -> None:
        """One mesh-branch micro-batch of iteration ``step`` rasterized ``mesh`` (``MTMesh``): ``face_ids``
        is the rasterizer's per-pixel triangle id + 1 (``rast[..., 3]``, 0 = background; any shape). The
        faces it covers are collected (device-side, no host sync) while a prune is still ahead."""
        if not (self.cfg.render.mesh and self.schedule.prune_ahead(step)):
            return
        vis = visible_faces(face_ids, mesh.num_faces)
        if self._seen is not None and self._seen[:2] == (step, id(mesh)):
            vis = self._seen[2] | vis
        self._seen = (step, id(mesh), vis)

    def after_backward(self, step: int, grid: TetGrid, mesh) -> None:
        """After the micro-batches of iteration ``step``: the corners of the tets whose faces were seen are
        marked active (:func:`adele.strategy.refine.mark_visible`; before any change of the tets)."""
        seen, self._seen = self._seen, None
        if seen is not None and mesh is not None and seen[:2] == (step, id(mesh)):
            refine.mark_visible(grid, mesh.face_tet, mask=seen[2])

    def before_optimizer_step(self, step: int, grid: TetGrid) -> None:
        """The gradients of iteration ``step`` are final (averaged over ranks, checked finite): the EMA of the
        grid vertices' gradient norms that drives densification (:func:`adele.strategy.refine.accumulate_grad_stats`)."""
        refine.accumulate_grad_stats(grid)

    def reduces_visibility(self, step: int) -> bool:
        """Whether the events after iteration ``step`` read the visibility marks (a prune, or a densification
        with ``grid.prune_with_densify``, which refreshes a deferred prune): distributed training then
        OR-reduces them over the ranks first."""
        g = self.cfg.grid
        return self.schedule.prune(step) or (g.prune_with_densify and self.schedule.densify(step))

    def after_step(self, step: int, grid: TetGrid, optimizer=None) -> bool:
        """The densification and prune scheduled after iteration ``step`` (their Delaunay rebuild is left to
        :meth:`rebuild`); ``optimizer``'s state follows the points (besides the one attached to the grid).
        Returns whether the grid changed."""
        g = self.cfg.grid
        changed = False
        if self.schedule.densify(step):
            refine.densify(grid, g.densify_fraction, max_points=g.max_points, optimizer=optimizer, rebuild=False)
            changed = True
        if self.schedule.prune(step):
            defer = bool(g.prune_with_densify) and self.schedule.densify_before_next_prune(step)
            refine.prune(grid, optimizer=optimizer, rebuild=False, defer=defer)
            changed = True
        return changed

    def rebuild(self, step: int, grid: TetGrid) -> bool:
        """The Delaunay rebuild after iteration ``step``: after a densify/prune, every ``grid.rebuild_every``
        iterations, or a finished background rebuild swapped in (:meth:`TetGrid.maybe_rebuild`; none while the
        mesh branch is off, unless the vertex set changed). Returns whether the tets changed."""
        if not (self.cfg.render.mesh or grid.needs_rebuild):
            return False
        return grid.maybe_rebuild(step) is not None
