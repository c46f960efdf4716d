"""``train.viewer=true``: the web viewer served while training runs.

Every ``train.viewer_every`` iterations (and after the last one) :meth:`LiveViewer.after_step`, called by
the training loop on its own thread, takes a snapshot of the current mesh (extraction, a coarse albedo
bake with :data:`LIVE_ALBEDO_DIRECTIONS` hemisphere directions instead of ``eval.albedo_directions``) and
renders the test view chosen in the viewer's panel -- the parts that read the networks and the grid,
which the next step changes. The GLB encoding and the upload to the browsers run on the viewer's worker
thread (:mod:`adele.view.server`), so the training thread does not wait for them.

The snapshots are kept in memory for the viewer's slider (the newest :data:`MAX_SNAPSHOTS`; older ones
are thinned to every other one). The seconds spent on the training thread are summed in
:attr:`LiveViewer.hook_s` and logged when training ends.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict

import numpy as np
import torch

from adele.eval.video import to_uint8
from adele.view.run_source import panel_views
from adele.view.snapshot import MeshSnapshot, take_snapshot

log = logging.getLogger("adele.view")

LIVE_ALBEDO_DIRECTIONS = 4
MAX_SNAPSHOTS = 64


class LiveSource:
    """The viewer's source for a training run: snapshots added by :class:`LiveViewer` (thread-safe)."""

    def __init__(self, views, max_snapshots: int = MAX_SNAPSHOTS):
        self.view_cams, self._gt = panel_views(views)
        self.view_names = [f"view {i}: {n}" for i, n in enumerate(views.names)]
        self.max_snapshots = int(max_snapshots)
        self._lock = threading.Lock()
        self._meshes: OrderedDict = OrderedDict()
        self._renders: dict = {}

    def add(self, snap: MeshSnapshot, renders: dict) -> None:
        """Add ``snap`` and its test-view renders ``{k: uint8 [H,W,3]}``; over the limit, every other older
        snapshot is dropped (the slider keeps covering the whole run, more coarsely)."""
        with self._lock:
            self._meshes[snap.iteration] = snap
            for k, img in renders.items():
                self._renders[(snap.iteration, k)] = img
            if len(self._meshes) > self.max_snapshots:
                its = list(self._meshes)[:-1]
                for it in its[1::2]:
                    del self._meshes[it]
                self._renders = {key: v for key, v in self._renders.items() if key[0] in self._meshes}

    def iterations(self) -> list:
        with self._lock:
            return list(self._meshes)

    def mesh(self, iteration: int):
        with self._lock:
            return self._meshes.get(iteration)

    def gt(self, k: int) -> np.ndarray:
        return self._gt[k]

    def render(self, iteration: int, k: int):
        with self._lock:
            return self._renders.get((iteration, k))


class LiveViewer:
    """The training loop's viewer hook: serves ``scene``'s training cameras and trainer ``tr``'s meshes on
    ``cfg.train.viewer_host``:``viewer_port`` and prints the URL."""

    def __init__(self, tr, scene, port=None, host=None):
        from adele.view.server import MeshViewer

        t = tr.cfg.train
        self.every = int(t.viewer_every)
        if self.every < 1:
            raise ValueError(f"train.viewer_every must be >= 1, got {t.viewer_every}")
        views = scene.test if len(scene.test) else scene.train
        self.source = LiveSource(views)
        self.viewer = MeshViewer(self.source, scene.train.cameras, scene.train.images,
                                 host=t.viewer_host if host is None else host,
                                 port=t.viewer_port if port is None else port, title=f"adele: {tr.cfg.name} (training)")
        self.hook_s = 0.0
        self.updates = 0
        self._t0 = time.perf_counter()
        print(f"adele: viewer at {self.viewer.url} (mesh every {self.every} iterations)", flush=True)
        log.info("viewer at %s", self.viewer.url)

    def after_step(self, tr, end: int) -> None:
        """Called after each step: a snapshot when ``tr.iteration`` is a multiple of ``viewer_every`` or
        ``end`` (the last iteration of this call)."""
        if tr.iteration % self.every and tr.iteration != end:
            return
        t0 = time.perf_counter()
        try:
            self.update(tr)
        except Exception as e:  # noqa: BLE001 -- the viewer must never stop training
            log.warning("viewer update failed: %s: %s", type(e).__name__, e)
        self.hook_s += time.perf_counter() - t0

    @torch.no_grad()
    def update(self, tr) -> None:
        """Snapshot of ``tr`` (and the render of the selected test view) to the viewer."""
        mesh = tr.extract_mesh(grad=False)
        snap = take_snapshot(tr, LIVE_ALBEDO_DIRECTIONS, mesh)
        renders = {}
        k = self.viewer.selected_view()
        if k is not None and snap.num_faces:
            renders[k] = to_uint8(tr.render_views(self.source.view_cams[k], mesh=mesh, n_samples=1)["rgb"][0])
        self.source.add(snap, renders)
        self.updates += 1
        self.viewer.refresh()

    def close(self) -> None:
        wall = time.perf_counter() - self._t0
        self.viewer.close()
        log.info("viewer: %d mesh updates, %.2f s on the training thread (%.1f%% of the %.1f s it served), "
                 "%.2f CPU s on its own thread", self.updates, self.hook_s, 100.0 * self.hook_s / max(wall, 1e-9),
                 wall, self.viewer.worker_cpu_s)
