"""Geometry against a ground-truth *mesh* in the dataset's own (world) frame.

Scenes rendered from known meshes (``/work/shared/data/meshgt``-style Blender folders) ship
``gt_mesh.ply`` in the cameras' frame. A run's mesh lives in normalised coordinates
(``x_n = T x_world``, :attr:`adele.data.scene.Scene.normalization`, a similarity); it is mapped back with
``T^-1`` and both surfaces are sampled uniformly by area (``n_samples`` each, fixed seeds), then

- ``accuracy`` = mean distance pred -> GT, ``completeness`` = mean GT -> pred, ``chamfer`` = their mean,
- ``precision`` / ``recall`` / ``f_score`` at ``threshold`` (world units; 0.005 for objects of bounding
  radius 0.5, i.e. 1/200 of the diameter),

all in world units (:func:`adele.eval.metrics.chamfer`). Two independent 200k samplings of one mesh
differ by ~1e-3 in Chamfer at that scale, so differences below ~1e-4 are noise.
"""

from __future__ import annotations

import os
from typing import Optional

import numpy as np

from adele.data.errors import DatasetError, MissingFileError

#: file name looked up in ``data.path`` when ``eval.gt_mesh`` is not set
GT_MESH_NAME = "gt_mesh.ply"


def find_gt_mesh(cfg) -> Optional[str]:
    """The GT mesh of a run's config: ``eval.gt_mesh`` (as given, or relative to ``data.path``), else
    ``<data.path>/gt_mesh.ply`` when that file exists, else None. A configured path that does not exist
    raises :class:`MissingFileError` naming it."""
    path = getattr(cfg.eval, "gt_mesh", None)
    root = cfg.data.path
    if path:
        for cand in (path, os.path.join(root, path) if root and not os.path.isabs(path) else None):
            if cand and os.path.isfile(cand):
                return cand
        raise MissingFileError(f"eval.gt_mesh: ground-truth mesh not found: {path}")
    if root:
        cand = os.path.join(root, GT_MESH_NAME)
        if os.path.isfile(cand):
            return cand
    return None


def load_gt_mesh(path: str) -> tuple[np.ndarray, np.ndarray]:
    """(vertices [V,3] float64, faces [F,3] int64) of a mesh file; :class:`DatasetError` naming the file
    when it cannot be read or has no triangles."""
    import trimesh

    if not os.path.isfile(path):
        raise MissingFileError(f"ground-truth mesh not found: {path}")
    try:
        m = trimesh.load(path, process=False, force="mesh")
    except Exception as e:  # noqa: BLE001 - trimesh raises many types for bad files
        raise DatasetError(f"{path}: cannot read the ground-truth mesh: {e}") from None
    faces = np.asarray(getattr(m, "faces", np.zeros((0, 3))), dtype=np.int64).reshape(-1, 3)
    if len(faces) == 0:
        raise DatasetError(f"{path}: the ground-truth mesh has no triangles")
    return np.asarray(m.vertices, dtype=np.float64), faces


def to_world(verts: np.ndarray, normalization) -> np.ndarray:
    """Normalised points [V,3] -> the dataset's frame, ``T^-1 x`` (``normalization`` [4,4])."""
    T = np.asarray(normalization, dtype=np.float64)
    inv = np.linalg.inv(T)
    return np.asarray(verts, dtype=np.float64) @ inv[:3, :3].T + inv[:3, 3]


def gt_mesh_metrics(verts, faces, normalization, gt_path: str, n_samples: int = 200_000,
                    threshold: float = 0.005, seed: int = 0) -> dict:
    """Chamfer / accuracy / completeness / F-score (module docstring) of a mesh in normalised coordinates
    (``verts`` [V,3], ``faces`` [F,3]) against the GT mesh file ``gt_path`` (world frame). An empty mesh gives
    inf distances and zero F-score."""
    from .metrics import chamfer, sample_mesh

    gv, gf = load_gt_mesh(gt_path)
    out = {"gt_mesh": os.path.abspath(gt_path), "frame": "world", "samples": int(n_samples)}
    if len(faces) == 0:
        return dict(out, chamfer=float("inf"), accuracy=float("inf"), completeness=float("inf"), precision=0.0,
                    recall=0.0, f_score=0.0, threshold=float(threshold))
    pred = sample_mesh(to_world(verts, normalization), faces, n_samples, seed=seed)
    gt = sample_mesh(gv, gf, n_samples, seed=seed + 1)
    c = chamfer(pred, gt, threshold=threshold)
    out.update({k: float(c[k]) for k in ("chamfer", "accuracy", "completeness", "precision", "recall", "f_score")})
    out["threshold"] = float(threshold)
    return out
