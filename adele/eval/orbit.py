"""Camera orbits around the object, derived from a scene's training cameras (docs/conventions.md).

The scene is normalised (object at the origin). The **up axis** is the mean of the training cameras'
image-up directions (``-c2w[:, :3, 1]``, OpenCV: +y is image-down), normalised; the **orbit radius** is
the cameras' mean distance from the origin and the **elevation** their mean angle above the plane
through the origin perpendicular to the up axis. Orbit cameras look at the origin with that up axis, so
frame 0 sits at the azimuth of the first training camera, and the orbit turns counter-clockwise seen
from above (positive rotation about the up axis).
"""

from __future__ import annotations

import math
from typing import Optional

import torch

from adele.cameras import Cameras, look_at


def scene_up(cams: Cameras) -> torch.Tensor:
    """[3] float32 unit world up vector: the mean image-up direction (-y camera axis) of ``cams``."""
    up = -cams.c2w[:, :3, 1].double().mean(0)
    n = up.norm()
    if n < 1e-6:  # cameras with opposing up vectors: fall back to +z
        return torch.tensor([0.0, 0.0, 1.0])
    return (up / n).float()


def orbit_params(cams: Cameras) -> dict:
    """``up`` [3], ``radius`` (mean camera distance from the origin), ``elevation`` (radians, mean angle
    of the camera centres above the plane perpendicular to ``up``) and ``azimuth0``: the unit vector [3]
    in that plane towards the first camera (where an orbit starts)."""
    up = scene_up(cams).double()
    c = cams.centers.double()
    dist = c.norm(dim=-1)
    el = torch.asin((c @ up / dist.clamp_min(1e-12)).clamp(-1, 1)).mean()
    a = c[0] - (c[0] @ up) * up
    if a.norm() < 1e-6:  # first camera straight above: any horizontal direction
        a = torch.linalg.cross(up, torch.tensor([1.0, 0, 0], dtype=up.dtype))
        if a.norm() < 1e-6:
            a = torch.linalg.cross(up, torch.tensor([0, 1.0, 0], dtype=up.dtype))
    return {"up": up.float(), "radius": float(dist.mean()), "elevation": float(el),
            "azimuth0": (a / a.norm()).float()}


def orbit_intrinsics(cams: Cameras, width: Optional[int] = None, height: Optional[int] = None) -> torch.Tensor:
    """[3,3] float32 pinhole intrinsics for ``width`` x ``height`` images (default: the training size)
    with the first training camera's vertical field of view and pixel aspect, principal point centred."""
    K0 = cams.K[0].double()
    W = int(width or cams.width)
    H = int(height or cams.height)
    fy = K0[1, 1] * H / cams.height
    fx = fy * K0[0, 0] / K0[1, 1]
    return torch.tensor([[fx, 0.0, W / 2.0], [0.0, fy, H / 2.0], [0.0, 0.0, 1.0]], dtype=torch.float32)


def orbit_cameras(cams: Cameras, n: int, width: Optional[int] = None, height: Optional[int] = None,
                  radius: Optional[float] = None, elevation_deg: Optional[float] = None) -> Cameras:
    """``n`` cameras evenly spaced in azimuth on a circle around the origin (module docstring), images of
    ``width`` x ``height`` (default: the training cameras'); ``radius`` / ``elevation_deg`` override the
    values derived from ``cams``. Returns :class:`Cameras` with c2w [n,4,4], K [n,3,3]."""
    if n < 1:
        raise ValueError(f"an orbit needs at least one frame, got {n}")
    p = orbit_params(cams)
    up = p["up"].double()
    e1 = p["azimuth0"].double()
    e2 = torch.linalg.cross(up, e1)
    r = float(radius) if radius is not None else p["radius"]
    el = math.radians(elevation_deg) if elevation_deg is not None else p["elevation"]
    c2w = []
    for k in range(n):
        phi = 2.0 * math.pi * k / n
        eye = r * (math.cos(el) * (math.cos(phi) * e1 + math.sin(phi) * e2) + math.sin(el) * up)
        c2w.append(look_at(eye.tolist(), (0.0, 0.0, 0.0), up=up.tolist()))
    K = orbit_intrinsics(cams, width, height)
    W = int(width or cams.width)
    H = int(height or cams.height)
    return Cameras(torch.stack(c2w), K.expand(n, 3, 3).clone(), W, H, cams.near, cams.far)
