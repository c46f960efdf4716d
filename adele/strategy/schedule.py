"""When the grid events run (ADELE App. A): densification, pruning and the scheduled Delaunay rebuild.

All iteration numbers come from the config (``grid.*``); iterations are 0-based and an event "at
iteration i" runs after the optimiser step of iteration i. Every event is off when the mesh branch is
(``render.mesh=false``: nothing renders the grid).
"""

from __future__ import annotations

from dataclasses import dataclass


def is_scheduled(iteration: int, start: int, every: int, until: int | None = None) -> bool:
    """True at iterations start, start+every, ... (< until if given); every <= 0 means never."""
    if every <= 0 or iteration < start or (until is not None and iteration >= until):
        return False
    return (iteration - start) % every == 0


def first_event(start: int, every: int, k: int) -> int:
    """The first iteration >= ``k`` of the series ``start, start + every, ...`` (``every`` > 0; no end)."""
    return start if k <= start else start + -(-(k - start) // every) * every


@dataclass
class GridSchedule:
    cfg: object  # adele.config.Config

    def densify(self, it: int) -> bool:
        """A densification runs after iteration ``it`` (``grid.densify_start / _every / _until``)."""
        g = self.cfg.grid
        if not g.densify or not self.cfg.render.mesh:
            return False
        return is_scheduled(it, g.densify_start, g.densify_every, g.densify_until)

    def prune(self, it: int) -> bool:
        """A prune runs after iteration ``it`` (``grid.prune_start / _every / _until``)."""
        g = self.cfg.grid
        if not g.prune or not self.cfg.render.mesh:
            return False
        return is_scheduled(it, g.prune_start, g.prune_every, g.prune_until)

    def prune_ahead(self, it: int) -> bool:
        """Whether a prune runs at iteration ``it`` or later in the schedule, i.e. whether the visibility
        marked during iteration ``it`` (:func:`adele.strategy.refine.mark_visible`) will still be used."""
        g = self.cfg.grid
        if not g.prune or not self.cfg.render.mesh or g.prune_every <= 0:
            return False
        nxt = first_event(int(g.prune_start), int(g.prune_every), it)
        end = int(self.cfg.train.iterations)
        if g.prune_until is not None:
            end = min(end, int(g.prune_until))
        return nxt < end

    def densify_before_next_prune(self, it: int) -> bool:
        """Whether a densification runs after iteration ``it`` and before the next prune (and the end of
        training): the condition under which ``grid.prune_with_densify`` defers the prune of ``it`` to it."""
        g = self.cfg.grid
        if not g.densify or not self.cfg.render.mesh or g.densify_every <= 0:
            return False
        d = first_event(int(g.densify_start), int(g.densify_every), it + 1)
        end = int(self.cfg.train.iterations)
        if g.densify_until is not None:
            end = min(end, int(g.densify_until))
        if g.prune and g.prune_every > 0:
            p_next = first_event(int(g.prune_start), int(g.prune_every), it + 1)
            if g.prune_until is None or p_next < int(g.prune_until):
                end = min(end, p_next)
        return d < end

    def rebuild(self, it: int) -> bool:
        """Delaunay re-triangulation of the moved grid points (not needed in the same iteration as a
        densify/prune, which rebuild anyway)."""
        g = self.cfg.grid
        if g.rebuild_every <= 0 or it == 0 or not self.cfg.render.mesh:
            return False
        return (it % g.rebuild_every) == 0 and not self.densify(it) and not self.prune(it)
