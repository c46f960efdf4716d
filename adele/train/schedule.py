"""Training schedule (ADELE App. A): hybrid loss weights, offset-sample counts and grid events.

All iteration numbers come from the config (``train.*``, ``grid.*``, ``render.*``); iterations are
0-based and an event "at iteration i" runs after the optimiser step of iteration i.

Hybrid weights: lambda_mesh = 0.5 and lambda_vol = 0.5 until ``anneal_start``, then linear to 1.0 / 0.0
at ``anneal_end``; from ``joint_iterations`` on only the mesh branch trains. Ablations:
``render.volumetric = False`` -> (1, 0) always (mesh only, "no hybrid"); ``render.mesh = False`` ->
(0, 1) always (volumetric only, a mesh is extracted by marching tets at the end).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def _lerp(a: float, b: float, t: float) -> float:
    return a + (b - a) * min(max(t, 0.0), 1.0)


@dataclass
class Schedule:
    cfg: object  # adele.config.Config

    # ----------------------------------------------------------------------------- loss weights
    def weights(self, it: int):
        """(lambda_mesh, lambda_vol) at iteration ``it``."""
        r, t = self.cfg.render, self.cfg.train
        if not r.mesh:
            return 0.0, 1.0
        if not r.volumetric:
            return 1.0, 0.0
        if it >= t.joint_iterations:
            return float(t.lambda_mesh_end), 0.0
        span = max(t.anneal_end - t.anneal_start, 1)
        a = (it - t.anneal_start) / span
        lm = _lerp(t.lambda_mesh_start, t.lambda_mesh_end, a)
        lv = _lerp(t.lambda_vol_start, t.lambda_vol_end, a)
        return float(lm), float(lv)

    def volumetric_active(self, it: int) -> bool:
        return self.weights(it)[1] > 0

    def mesh_active(self, it: int) -> bool:
        return self.weights(it)[0] > 0

    # ----------------------------------------------------------------------------- learning rate
    def lr_factor(self, it: int) -> float:
        """Multiplier of every base learning rate at iteration ``it``: linear warm-up from
        ``train.lr_warmup_start`` to 1 over ``train.lr_warmup`` iterations, then exponential decay
        reaching ``train.lr_final_factor`` at the last iteration (instant-nsr-pl's schedule)."""
        t = self.cfg.train
        w = int(t.lr_warmup)
        if w > 0 and it < w:
            return float(t.lr_warmup_start + (1.0 - t.lr_warmup_start) * it / w)
        if t.lr_final_factor != 1.0 and t.iterations > w:
            a = min(max((it - w) / float(t.iterations - w), 0.0), 1.0)
            return float(t.lr_final_factor ** a)
        return 1.0

    # ----------------------------------------------------------------------------- offset samples
    def offset_samples(self, rng: np.random.Generator) -> int:
        """N ~ U{min..max} per batch (paper: 1..3); 1 when offset sampling is ablated."""
        r = self.cfg.render
        if not r.offset_sampling:
            return 1
        lo, hi = int(r.offset_samples_min), int(r.offset_samples_max)
        if hi <= lo:
            return max(lo, 1)
        return int(rng.integers(lo, hi + 1))

    # ----------------------------------------------------------------------------- grid events
    def _every(self, it: int, start: int, every: int, until: int | None = None) -> bool:
        if every <= 0 or it < start:
            return False
        if until is not None and it >= until:
            return False
        return (it - start) % every == 0

    @staticmethod
    def _first_event(start: int, every: int, k: int) -> int:
        """The first iteration >= ``k`` of the series ``start, start + every, ...`` (``every`` > 0; no end)."""
        return start if k <= start else start + -(-(k - start) // every) * every

    def densify(self, it: int) -> bool:
        g = self.cfg.grid
        if not g.densify or not self.cfg.render.mesh:
            return False
        return self._every(it, g.densify_start, g.densify_every, g.densify_until)

    def prune(self, it: int) -> bool:
        g = self.cfg.grid
        if not g.prune or not self.cfg.render.mesh:
            return False
        return self._every(it, g.prune_start, g.prune_every, g.prune_until)

    def prune_ahead(self, it: int) -> bool:
        """Whether a prune runs at iteration ``it`` or later in the schedule, i.e. whether the visibility
        marked during iteration ``it`` (``TetGrid.mark_visible``) will still be used."""
        g = self.cfg.grid
        if not g.prune or not self.cfg.render.mesh or g.prune_every <= 0:
            return False
        nxt = self._first_event(int(g.prune_start), int(g.prune_every), it)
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
        d = self._first_event(int(g.densify_start), int(g.densify_every), it + 1)
        end = int(self.cfg.train.iterations)
        if g.densify_until is not None:
            end = min(end, int(g.densify_until))
        if g.prune and g.prune_every > 0:
            p_next = self._first_event(int(g.prune_start), int(g.prune_every), it + 1)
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

    def checkpoint(self, it: int) -> bool:
        e = self.cfg.train.checkpoint_every
        return e > 0 and it > 0 and it % e == 0

    def preview(self, it: int) -> bool:
        e = self.cfg.train.preview_every
        return e > 0 and it % e == 0

    def log(self, it: int) -> bool:
        e = self.cfg.train.log_every
        return e > 0 and it % e == 0
