"""The viewer's source for a finished (or running) run directory: one mesh snapshot per checkpoint.

A checkpoint's snapshot is made when it is first shown -- the checkpoint is loaded into one trainer,
its mesh extracted and its albedo baked (:func:`adele.view.snapshot.take_snapshot`) -- and kept in a
least-recently-used cache, as are the renders of the test views (neural shading, the ``psnr`` protocol,
scaled down to at most :data:`PANEL_MAX_SIDE` pixels). Calls are serialised by a lock (one trainer).
"""

from __future__ import annotations

import os
import threading
from collections import OrderedDict

import numpy as np
import torch

from adele.eval.video import to_uint8
from adele.view.snapshot import MeshSnapshot, take_snapshot

PANEL_MAX_SIDE = 512  # test view panel: longer side of GT and render, in pixels


def panel_views(views, max_side: int = PANEL_MAX_SIDE):
    """The test-view panel's cameras and images: (``views.cameras`` scaled down so that the longer image
    side is at most ``max_side``, unchanged if smaller; the images area-averaged to that size as uint8
    [H,W,3] arrays, one per view)."""
    from adele.data.scene import downscale_images

    cams = views.cameras
    side = max(cams.width, cams.height)
    if side > max_side:
        cams = cams.scaled(max_side / side)
    gt = views.images
    if (cams.height, cams.width) != tuple(gt.shape[1:3]):
        gt = downscale_images(gt, (cams.height, cams.width))
    return cams, [to_uint8(g) for g in gt]


class RunSource:
    """Snapshots and test-view renders of the checkpoints of ``run_dir`` (``adele.eval.export.load_run``:
    FileNotFoundError / ValueError name a run directory without config.yaml or checkpoints)."""

    def __init__(self, run_dir: str, device="cpu", cache_size: int = 8):
        from adele.eval.export import load_run
        from adele.train import checkpoint as ckpt

        self.cfg, self.scene, self.tr, path = load_run(run_dir, device=device)
        self.checkpoints = dict(ckpt.list_checkpoints(os.path.join(run_dir, "checkpoints")))
        self._loaded = path
        self._lock = threading.Lock()
        self._meshes: OrderedDict = OrderedDict()
        self._renders: OrderedDict = OrderedDict()
        self.cache_size = int(cache_size)
        views = self.scene.test if len(self.scene.test) else self.scene.train
        self.split = "test" if len(self.scene.test) else "train"
        self.view_cams, self._gt = panel_views(views)
        self.view_names = [f"{self.split} {i}: {n}" for i, n in enumerate(views.names)]
        self.n_dirs = int(self.cfg.eval.albedo_directions)

    def iterations(self) -> list:
        return sorted(self.checkpoints)

    def gt(self, k: int) -> np.ndarray:
        return self._gt[k]

    def _load(self, iteration: int) -> None:
        from adele.train import checkpoint as ckpt

        path = self.checkpoints[iteration]
        if path != self._loaded:
            self.tr.load_state_dict(ckpt.load_checkpoint(path, map_location=self.tr.dev))
            self._loaded = path

    def _cached(self, cache: OrderedDict, key, make):
        if key in cache:
            cache.move_to_end(key)
            return cache[key]
        val = make()
        cache[key] = val
        while len(cache) > self.cache_size:
            cache.popitem(last=False)
        return val

    def mesh(self, iteration: int) -> MeshSnapshot:
        with self._lock:
            def make():
                self._load(iteration)
                return take_snapshot(self.tr, self.n_dirs)

            return self._cached(self._meshes, iteration, make)

    def render(self, iteration: int, k: int) -> np.ndarray:
        from adele.ops.marching_tets import MTMesh

        snap = self.mesh(iteration)
        with self._lock:
            def make():
                self._load(iteration)
                dev = self.tr.dev
                if snap.num_faces == 0:
                    return None
                mesh = MTMesh(torch.from_numpy(snap.verts).to(dev), torch.from_numpy(snap.faces).to(dev),
                              torch.zeros(0, dtype=torch.int32), torch.zeros(0, 2, dtype=torch.int32))
                return to_uint8(self.tr.render_views(self.view_cams[k], mesh=mesh, n_samples=1)["rgb"][0])

            return self._cached(self._renders, (iteration, k), make)
