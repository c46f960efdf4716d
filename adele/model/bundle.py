"""The model bundle: everything a trained (or training) ADELE model is, without its training state.

:class:`ModelBundle` holds the networks (:class:`~adele.model.assembly.AdeleFields`), the tet grid
(:class:`~adele.model.tetgrid.TetGrid`), the config, the ROI (:class:`~adele.model.roi.ROI`), the scene
normalisation and the scene's constant background colour, on one device. It extracts the mesh (SDF at the
grid vertices, cage forced positive, marching tets) and renders views of it (the mesh branch of
:mod:`adele.render.mesh`: neural shading, or fixed vertex colours). The trainer owns one (``Trainer.model``)
and trains it; :mod:`adele.eval`, :mod:`adele.view` and the exports load one from a checkpoint
(:meth:`ModelBundle.from_checkpoint`) without a trainer.

Conventions: docs/conventions.md (normalised world space, SDF negative inside, OpenCV cameras).
"""

from __future__ import annotations

import contextlib
import logging
import random
from typing import Optional

import numpy as np
import torch

from adele.config import Config, apply_dict
from adele.model.assembly import AdeleFields
from adele.device import resolve_device
from adele.model.roi import ROI, cover_roi_clip_planes, scene_roi
from adele.model.tetgrid import TetGrid
from adele.ops.marching_tets import MTMesh, TetTopology, marching_tets
from adele.render.mesh import render_mesh, render_vertex_colors

log = logging.getLogger("adele.model")


def _null_timer(_name):
    return contextlib.nullcontext()


def apply_run_settings(cfg: Config, device) -> None:
    """The process-wide settings of a run, applied by the trainer and by a model loaded for a scene: the global
    torch, numpy and Python RNGs seeded with ``train.seed``, deterministic algorithms with
    ``train.deterministic``, and on CUDA the TF32 matmul flag of ``train.tf32`` (``device``: a
    :class:`adele.device.Device`)."""
    t = cfg.train
    torch.manual_seed(t.seed)
    np.random.seed(t.seed % (2**32))
    random.seed(t.seed)
    if t.deterministic:
        torch.use_deterministic_algorithms(True, warn_only=True)
    if device.is_cuda:
        torch.backends.cuda.matmul.allow_tf32 = bool(t.tf32)


def build_fields(cfg: Config, roi: ROI, device, num_images: int = 1) -> AdeleFields:
    """The run's :class:`AdeleFields` on ``device`` (``num_images``: per-image embeddings, if configured)."""
    return AdeleFields(cfg, roi, num_images=num_images).to(device)


def build_grid(cfg: Config, roi: ROI, device, build: bool = True) -> TetGrid:
    """The run's :class:`TetGrid` on ``device`` (``grid.*``; with ``grid.roi_from_cameras`` the cube
    ``roi``). ``build=False`` skips the initial triangulation (a checkpoint is loaded next)."""
    roi_kw = {}
    if cfg.grid.roi_from_cameras:
        roi_kw = dict(roi="cube", radius=roi.half, half_extent=roi.half, center=roi.center)
        log.info("ROI: cube of half side %.4f around (%.4f, %.4f, %.4f)", roi.half, *roi.center)
    return TetGrid.from_config(cfg.grid, device=device, build=build, **roi_kw)


class ModelBundle:
    """Fields + grid + config + ROI + normalisation of one model (module docstring).

    Attributes:
        cfg: the run's :class:`~adele.config.Config`.
        fields: :class:`AdeleFields` (SDF, colour, NeuS variance, offset sigma, large-scene parts).
        grid: :class:`TetGrid` (optimisable vertex positions, Delaunay tets).
        roi: :class:`ROI` of the run (normalised world space).
        normalization: [4,4] float64 ``x_normalised = normalization @ x_original`` of the scene, or None when
            no scene was given.
        background: [3] float32 constant background colour on the device (the scene's; white without one).
        iteration: optimiser steps taken (a checkpoint's ``iteration``).
        timers: stage timers of mesh extraction (``timers(name)`` context managers; None: none).
    """

    def __init__(self, cfg: Config, fields: AdeleFields, grid: TetGrid, roi: ROI,
                 normalization: Optional[torch.Tensor] = None, background: Optional[torch.Tensor] = None,
                 iteration: int = 0):
        self.cfg, self.fields, self.grid, self.roi = cfg, fields, grid, roi
        self.dev = grid.points.device
        self.normalization = normalization
        if background is None:
            background = torch.ones(3)
        self.background = background.to(self.dev, torch.float32)
        self.iteration = int(iteration)
        self.timers = None
        self._topology = None
        self._topo_version = -1

    @classmethod
    def build(cls, cfg: Config, roi: ROI, device, num_images: int = 1, build: bool = True,
              normalization: Optional[torch.Tensor] = None, background: Optional[torch.Tensor] = None) -> "ModelBundle":
        """A fresh model of ``cfg`` (initial SDF sphere, initial grid; ``build=False``: not triangulated)."""
        dev = torch.device(device.torch if hasattr(device, "torch") else device)
        return cls(cfg, build_fields(cfg, roi, dev, num_images), build_grid(cfg, roi, dev, build), roi,
                   normalization, background)

    @classmethod
    def from_checkpoint(cls, state: dict, cfg: Optional[Config] = None, device="cpu", scene=None) -> "ModelBundle":
        """The model of a checkpoint ``state`` (:func:`adele.train.checkpoint.load_checkpoint`'s dict):
        ``cfg`` (default: the checkpoint's own config), on ``device``; ``scene`` gives the normalisation
        and the background colour (None: unknown normalisation, white background). Raises RuntimeError /
        KeyError when the state does not fit the config."""
        if cfg is None:
            cfg = apply_dict(Config(), state["config"], source="checkpoint config")
        roi = ROI.from_state_dict(state["roi"])
        m = cls.build(cfg, roi, device, build=False, normalization=None if scene is None else scene.normalization,
                      background=None if scene is None else scene.background)
        m.load_state_dict(state)
        return m

    @classmethod
    def for_scene(cls, cfg: Config, scene, state: dict, device="cpu") -> "ModelBundle":
        """The model of the checkpoint ``state`` for ``scene`` (a loaded dataset, or a stub), built as the
        trainer builds it: the process-wide settings of a run (the seeds of ``train.seed``,
        ``train.deterministic``, ``train.tf32`` on CUDA), the scene's ROI (whose far planes are raised to
        cover it with ``grid.roi_from_cameras``), one embedding per training view, then the checkpoint's
        fields, grid, ROI and iteration. Raises RuntimeError / KeyError when the state does not fit."""
        dev = resolve_device(device)
        apply_run_settings(cfg, dev)
        roi = scene_roi(cfg, scene.train.cameras)
        m = cls.build(cfg, roi, dev, num_images=len(scene.train), build=False, normalization=scene.normalization,
                      background=scene.background)
        if cfg.grid.roi_from_cameras:
            cover_roi_clip_planes(scene, roi)
        m.load_state_dict(state)
        return m

    # ------------------------------------------------------------------------------------ state
    def load_state_dict(self, st: dict) -> bool:
        """Load the model part of a checkpoint (``fields``, ``grid``, ``roi``, ``iteration``). Returns True
        when the checkpoint's ROI differs from this model's (then the checkpoint's is used, with a warning;
        e.g. a scene given now implies another ROI). The grid's vertex Parameter is replaced: an optimiser
        over it must be rebuilt after this."""
        self.fields.load_state_dict(st["fields"])
        self.grid.load_state_dict(st["grid"])
        roi_changed = False
        roi = st.get("roi")
        if roi is not None and ROI.from_state_dict(roi).differs(self.roi):
            log.warning("checkpoint ROI %s differs from the scene's %s; using the checkpoint's", roi, self.roi)
            self.roi = ROI.from_state_dict(roi)
            roi_changed = True
        self.iteration = int(st["iteration"])
        self.invalidate_topology()
        return roi_changed

    # ------------------------------------------------------------------------------------ mesh
    def invalidate_topology(self) -> None:
        """Forget the cached marching-tets topology (after the grid was replaced, e.g. a rank-0 broadcast)."""
        self._topology = None

    def tet_topology(self) -> TetTopology:
        """Marching-tets topology of the current tets (rebuilt when the connectivity changed; a grid whose
        vertex set changed since its last triangulation is re-triangulated first)."""
        g = self.grid
        if self._topology is None or self._topo_version != g.tets_version or g.needs_rebuild:
            if g.needs_rebuild or g.num_tets == 0:
                g.rebuild(self.iteration)
            self._topology = TetTopology.build(g.tets, g.num_points)
            self._topo_version = g.tets_version
        return self._topology

    def extract_mesh(self, grad: bool = False) -> MTMesh:
        """SDF at the grid vertices (cage forced positive) -> marching tets: the watertight mesh (``MTMesh``:
        ``verts`` [K,3], ``faces`` [F,3] int32 wound outward, ``face_tet`` [F]). ``grad``: differentiable
        w.r.t. the SDF network and the grid points (training); else chunked, without gradients."""
        T = self.timers or _null_timer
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

    # ------------------------------------------------------------------------------------ rendering
    @torch.no_grad()
    def render_views(self, cams, mesh: Optional[MTMesh] = None, n_samples: int = 1,
                     colors: Optional[torch.Tensor] = None) -> dict:
        """Render the cameras ``cams`` one at a time with ``mesh`` (default: the current mesh), no grad. With
        ``colors`` [K,3] the mesh is drawn with those vertex colours (no network), else neural-shaded with
        ``n_samples`` depth-offset samples per pixel; colours are clamped to [0, 1]. Background: the
        environment model when there is one, else :attr:`background`; appearance embeddings: the
        novel-view code (the cameras are treated as views not in the training set). Returns ``rgb``
        [B,H,W,3], ``mask`` [B,H,W], ``depth`` [B,H,W] and ``normal`` [B,H,W,3]."""
        if mesh is None:
            mesh = self.extract_mesh(grad=False)
        f = self.fields
        bg = f.background if f.env is not None else self.background
        app = f.embeddings.novel(1) if f.embeddings is not None else None
        aa = self.cfg.render.antialias
        outs = []
        for b in range(len(cams)):
            cb = cams[b].to(self.dev)
            if colors is not None:
                o = render_vertex_colors(mesh.verts, mesh.faces, cb, colors, bg, antialias=aa)
            else:
                o = render_mesh(mesh.verts, mesh.faces, cb, f.shade_pixels, background=bg, n_samples=n_samples,
                                sigma=f.sigma(), antialias=aa, generator=None, shade_chunk=1 << 16, appearance=app,
                                shade_pixels=True)
            o["rgb"] = o["rgb"].clamp(0.0, 1.0)  # the colour head's linear tails may leave [0, 1] slightly
            outs.append({k: o[k] for k in ("rgb", "mask", "depth", "normal")})
        return {k: torch.cat([o[k] for o in outs], 0) for k in outs[0]}

    @staticmethod
    def mesh_of(verts: torch.Tensor, faces: torch.Tensor, device) -> MTMesh:
        """An ``MTMesh`` of given ``verts`` [K,3] / ``faces`` [F,3] (e.g. a mesh file) on ``device``, for
        :meth:`render_views`."""
        return MTMesh(verts.to(device), faces.to(device).to(torch.int32), torch.zeros(0, dtype=torch.int32),
                      torch.zeros(0, 2, dtype=torch.int32))
