"""Region-of-interest crop for the geometric metrics (large / unbounded scenes, paper App. B).

``eval.chamfer_crop=roi`` evaluates Chamfer / F-score only inside the run's ROI box shrunk by
``eval.crop_margin`` on every side: the marching-tets surface closes at the ROI boundary and geometry
outside the ROI is not modelled, so neither the mesh samples nor the GT points outside it count.
Used by both :func:`adele.eval.final.evaluate` and ``adele-eval`` (:mod:`adele.eval.cli`).

Coordinates: normalised world space (docs/conventions.md); the ROI is any object with an ``aabb``
property ``[[lo_x, lo_y, lo_z], [hi_x, hi_y, hi_z]]`` (:class:`adele.model.roi.ROI`; a ball ROI is
cropped to its bounding cube).
"""

from __future__ import annotations

import math

import numpy as np

from . import metrics as M


def roi_box(roi, margin: float) -> tuple:
    """``(lo, hi)`` float64 [3] arrays: the ROI's axis-aligned box shrunk by ``margin`` per side."""
    return np.asarray(roi.aabb[0], dtype=np.float64) + margin, np.asarray(roi.aabb[1], dtype=np.float64) - margin


def inside_roi(points, roi, margin: float) -> np.ndarray:
    """Boolean mask [P] of the points [P,3] inside the ROI box shrunk by ``margin`` (boundary inclusive)."""
    lo, hi = roi_box(roi, margin)
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    return np.all((p >= lo) & (p <= hi), axis=1)


def roi_chamfer(verts, faces, gt_points, roi, margin: float, n_samples: int = 200_000,
                threshold: float = 0.01, seed: int = 0, transform=None) -> dict:
    """Chamfer metrics (:func:`adele.eval.metrics.chamfer`) restricted to the ROI box shrunk by ``margin``
    on every side: ``n_samples`` area-uniform mesh samples (``verts`` [K,3], ``faces`` [F,3]) and the GT
    points [Q,3] are both cropped to it (all in normalised world space). ``transform`` (optional float64
    [4,4], e.g. normalised -> dataset world) maps both cropped point sets before the distances, so the
    metrics (and ``threshold``) are in that frame's units. An empty mesh or an empty crop gives inf
    distances and zero F-score. Adds ``pred_points`` / ``gt_points``, the numbers of points inside."""
    gt = np.asarray(gt_points, dtype=np.float64).reshape(-1, 3)
    gt = gt[inside_roi(gt, roi, margin)]
    if len(faces) == 0:
        pred = np.zeros((0, 3))
    else:
        pred = M.sample_mesh(verts, faces, n_samples, seed=seed)
        pred = pred[inside_roi(pred, roi, margin)]
    if len(pred) == 0 or len(gt) == 0:
        out = {"chamfer": math.inf, "accuracy": math.inf, "completeness": math.inf, "precision": 0.0,
               "recall": 0.0, "f_score": 0.0, "threshold": float(threshold)}
    else:
        if transform is not None:
            t = np.asarray(transform, dtype=np.float64)
            pred = pred @ t[:3, :3].T + t[:3, 3]
            gt = gt @ t[:3, :3].T + t[:3, 3]
        out = M.chamfer(pred, gt, threshold=threshold)
    out.update(pred_points=int(len(pred)), gt_points=int(len(gt)))
    return out
