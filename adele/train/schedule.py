"""Training schedule (ADELE App. A): hybrid loss weights, offset-sample counts, and when the loop logs,
previews and checkpoints. The grid events' schedule is the strategy's (:mod:`adele.strategy.schedule`),
the learning rate's the optimiser's (:func:`adele.train.optim.lr_factor`).

All iteration numbers come from the config (``train.*``, ``render.*``); iterations are 0-based and an
event "at iteration i" runs after the optimiser step of iteration i.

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

    # ----------------------------------------------------------------------------- micro-batches per pass
    def micro_batches_per_pass(self, image_pixels: int, merge: bool = True) -> int:
        """How many of a step's ``train.grad_accum`` micro-batches are rendered together: the largest divisor
        ``m`` of grad_accum with ``m * batch_images * image_pixels <= train.pass_pixels`` (at least 1; 1 when
        ``pass_pixels`` is 0 or ``merge`` is False)."""
        t = self.cfg.train
        accum, per = max(int(t.grad_accum), 1), max(int(t.batch_images), 1) * max(int(image_pixels), 1)
        if not merge or int(t.pass_pixels) <= 0:
            return 1
        return max([m for m in range(1, accum + 1) if accum % m == 0 and m * per <= int(t.pass_pixels)], default=1)

    # ----------------------------------------------------------------------------- run events
    def checkpoint(self, it: int) -> bool:
        e = self.cfg.train.checkpoint_every
        return e > 0 and it > 0 and it % e == 0

    def preview(self, it: int) -> bool:
        e = self.cfg.train.preview_every
        return e > 0 and it % e == 0

    def log(self, it: int) -> bool:
        e = self.cfg.train.log_every
        return e > 0 and it % e == 0
