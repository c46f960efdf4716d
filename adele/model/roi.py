"""The region of interest (ROI) of a run: where the tet grid, the hash grid, the occupancy grid and the
base SDF live (normalised world space, docs/conventions.md).

By default the ball of radius ``grid.radius`` (0.6) around the origin (``grid.roi=sphere``) or the cube
of that half side; with ``grid.roi_from_cameras`` (large scenes, paper App. B) a cube around the mean
camera position sized by the cameras' spread (:func:`scene_roi`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import torch

from adele.config import Config

log = logging.getLogger("adele.model")


@dataclass(frozen=True)
class ROI:
    """Region of interest in normalised world space: a ball (``kind="sphere"``, radius ``half``) or an
    axis-aligned cube (``kind="cube"``, half side ``half``) around ``center`` (3 floats)."""

    kind: str
    center: tuple
    half: float

    @property
    def aabb(self) -> list:
        """``[[lo_x, lo_y, lo_z], [hi_x, hi_y, hi_z]]``: the bounding box (of the ball, for a sphere)."""
        return [[c - self.half for c in self.center], [c + self.half for c in self.center]]

    def state_dict(self) -> dict:
        """Plain data, as checkpoints store it: ``{"kind", "center" (list), "half"}``."""
        return {"kind": self.kind, "center": list(self.center), "half": self.half}

    @classmethod
    def from_state_dict(cls, d: dict) -> "ROI":
        return cls(d["kind"], tuple(d["center"]), float(d["half"]))

    def differs(self, other: "ROI", tol: float = 1e-6) -> bool:
        """True when the half size or a centre coordinate differs by more than ``tol``."""
        return (abs(self.half - other.half) > tol
                or max(abs(a - b) for a, b in zip(self.center, other.center)) > tol)


def scene_roi(cfg: Config, cameras=None) -> ROI:
    """The ROI of a run: ``grid.roi`` / ``grid.radius`` around the origin, or, with
    ``grid.roi_from_cameras`` (paper App. B), the cube of side ``roi_scale`` x the median distance of
    the cameras (:class:`adele.cameras.Cameras`) to their mean position, centred there."""
    g = cfg.grid
    if not g.roi_from_cameras:
        return ROI(g.roi, (0.0, 0.0, 0.0), float(g.radius))
    if cameras is None or len(cameras) == 0:
        raise ValueError("grid.roi_from_cameras needs the training cameras")
    c = cameras.centers.double()
    center = c.mean(0)
    d = float((c - center).norm(dim=-1).median())
    if not d > 0:  # one camera (e.g. the stub scene of adele-export; the checkpoint's ROI is restored)
        log.warning("grid.roi_from_cameras: the cameras do not span a ROI; using a cube of half side "
                    "grid.radius = %g", g.radius)
        return ROI("cube", tuple(float(x) for x in center), float(g.radius))
    return ROI("cube", tuple(float(x) for x in center), 0.5 * float(g.roi_scale) * d)


def cover_roi_clip_planes(scene, roi: ROI) -> None:
    """Raise the far plane of both splits' cameras of ``scene`` (in place) so it covers the whole ROI cube
    from every camera (the loaders size near/far for the ball of radius 0.6 around the origin)."""
    corners = torch.tensor([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=torch.float64)
    corners = corners * roi.half + torch.tensor(roi.center, dtype=torch.float64)
    for views in (scene.train, scene.test):
        if len(views) == 0:
            continue
        c = views.cameras.centers.double()
        need = float(torch.cdist(c, corners).max()) * 1.05
        if need > views.cameras.far:
            views.cameras.far = need
