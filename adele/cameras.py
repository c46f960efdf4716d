"""Camera model and transforms, implementing docs/conventions.md (OpenCV camera, OpenGL clip space).

Shapes: ``c2w`` [4,4] or [N,4,4]; ``K`` [3,3] or [N,3,3]; points [..., 3]. All functions are pure
torch and work on any device/dtype; batch dimensions broadcast.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import torch
from adele.numfmt import nearest_int

GL_TO_CV = torch.diag(torch.tensor([1.0, -1.0, -1.0, 1.0]))


def invert_rigid(c2w: torch.Tensor) -> torch.Tensor:
    """Invert rigid [...,4,4] transforms (rotation + translation) exactly, without a general inverse."""
    R = c2w[..., :3, :3]
    t = c2w[..., :3, 3:]
    out = torch.zeros_like(c2w)
    out[..., :3, :3] = R.transpose(-1, -2)
    out[..., :3, 3:] = -R.transpose(-1, -2) @ t
    out[..., 3, 3] = 1
    return out


def transform_points(M: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
    """Apply [...,4,4] affine ``M`` to points [...,P,3] -> [...,P,3]."""
    return X @ M[..., :3, :3].transpose(-1, -2) + M[..., None, :3, 3]


def project(K: torch.Tensor, X_cam: torch.Tensor) -> torch.Tensor:
    """Camera-space points [...,P,3] -> continuous pixel coordinates (u, v) [...,P,2] (conventions.md)."""
    p = X_cam @ K.transpose(-1, -2)
    return p[..., :2] / p[..., 2:3]


def unproject(K: torch.Tensor, uv: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
    """Pixel coordinates [...,P,2] and camera depth z [...,P] -> camera-space points [...,P,3]."""
    ones = torch.ones_like(uv[..., :1])
    rays = torch.cat([uv, ones], -1) @ torch.linalg.inv(K).transpose(-1, -2)
    return rays * depth[..., None]


def projection_matrix(K: torch.Tensor, width: int, height: int, near: float, far: float) -> torch.Tensor:
    """OpenGL-style [...,4,4] P with clip = P @ [X_cam, 1], w_clip = z_cam, x_ndc = 2u/W - 1, y_ndc = 2v/H - 1."""
    fx, fy, cx, cy, s = K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2], K[..., 0, 1]
    P = torch.zeros(K.shape[:-2] + (4, 4), dtype=K.dtype, device=K.device)
    P[..., 0, 0] = 2 * fx / width
    P[..., 0, 1] = 2 * s / width
    P[..., 0, 2] = 2 * cx / width - 1
    P[..., 1, 1] = 2 * fy / height
    P[..., 1, 2] = 2 * cy / height - 1
    P[..., 2, 2] = (far + near) / (far - near)
    P[..., 2, 3] = -2 * far * near / (far - near)
    P[..., 3, 2] = 1
    return P


def ndc_to_pixel(ndc_xy: torch.Tensor, width: int, height: int) -> torch.Tensor:
    """NDC (x, y) [...,2] -> pixel coordinates (u, v) [...,2]."""
    return torch.stack([(ndc_xy[..., 0] + 1) * 0.5 * width, (ndc_xy[..., 1] + 1) * 0.5 * height], -1)


def pixel_centers(height: int, width: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """(u, v) of every pixel centre, [H,W,2], row 0 at the top."""
    v, u = torch.meshgrid(
        torch.arange(height, device=device, dtype=dtype) + 0.5,
        torch.arange(width, device=device, dtype=dtype) + 0.5,
        indexing="ij",
    )
    return torch.stack([u, v], -1)


def pixel_rays(c2w: torch.Tensor, K: torch.Tensor, uv: torch.Tensor):
    """World rays through pixel coordinates ``uv`` [...,P,2] of one camera ([4,4], [3,3]).

    Returns ``(o, d)`` each [...,P,3]: origin = camera centre, d = unit direction (conventions.md)."""
    ones = torch.ones_like(uv[..., :1])
    d_cam = torch.cat([uv, ones], -1) @ torch.linalg.inv(K).transpose(-1, -2)
    d = d_cam @ c2w[..., :3, :3].transpose(-1, -2)
    d = d / d.norm(dim=-1, keepdim=True)
    o = c2w[..., :3, 3].unsqueeze(-2).expand_as(d)
    return o, d


def look_at(eye, target, up=(0.0, 1.0, 0.0), dtype=torch.float32) -> torch.Tensor:
    """OpenCV c2w [4,4] for a camera at ``eye`` looking at ``target``; ``up`` is world up (image up)."""
    eye = torch.as_tensor(eye, dtype=dtype)
    target = torch.as_tensor(target, dtype=dtype)
    up = torch.as_tensor(up, dtype=dtype)
    z = target - eye
    z = z / z.norm()
    x = torch.linalg.cross(z, up)
    if x.norm() < 1e-8:  # looking along up: pick any perpendicular
        x = torch.linalg.cross(z, torch.tensor([1.0, 0.0, 0.0], dtype=dtype))
    x = x / x.norm()
    y = torch.linalg.cross(z, x)  # +y is image-down
    M = torch.eye(4, dtype=dtype)
    M[:3, 0], M[:3, 1], M[:3, 2], M[:3, 3] = x, y, z, eye
    return M


@dataclass
class Cameras:
    """A set of N pinhole cameras sharing one image size.

    c2w: [N,4,4] float32 OpenCV camera-to-world; K: [N,3,3] float32 intrinsics in pixels;
    width, height: image size in pixels; near/far: clip planes in world units (after normalisation).
    """

    c2w: torch.Tensor
    K: torch.Tensor
    width: int
    height: int
    near: float = 0.05
    far: float = 10.0
    # {"proj": [N,4,4] full_proj(), "Kinv": [N,3,3]} once :meth:`precompute` ran; subsets keep their rows
    _derived: Optional[dict] = field(default=None, repr=False, compare=False)

    def __len__(self) -> int:
        return self.c2w.shape[0]

    def __getitem__(self, idx) -> "Cameras":
        if isinstance(idx, int):
            idx = [idx]
        der = None if self._derived is None else {k: v[idx] for k, v in self._derived.items()}
        return Cameras(self.c2w[idx], self.K[idx], self.width, self.height, self.near, self.far, der)

    def to(self, device) -> "Cameras":
        return Cameras(self.c2w.to(device), self.K.to(device), self.width, self.height, self.near, self.far)

    def precompute(self) -> "Cameras":
        """These cameras with their world -> clip matrices and inverse intrinsics computed once; subsets
        (``cams[idx]``) gather their rows instead of recomputing them (the trainer's per-micro-batch cameras:
        ~100 small torch ops fewer per micro-batch). The cameras must not be modified in place afterwards."""
        der = {"proj": self.full_proj(), "Kinv": self.K_inv()}
        der["pix2dir"] = self.c2w[:, :3, :3] @ der["Kinv"]  # pixel_to_direction(), reusing the inverse
        return Cameras(self.c2w, self.K, self.width, self.height, self.near, self.far, der)

    def pixel_to_direction(self) -> torch.Tensor:
        """[N,3,3] ``R @ K^-1``: maps homogeneous pixel coordinates ``(u, v, 1)`` to (unnormalised) world ray
        directions (docs/conventions.md)."""
        if self._derived is not None:
            return self._derived["pix2dir"]
        return self.c2w[:, :3, :3] @ self.K_inv()

    def K_inv(self) -> torch.Tensor:
        """[N,3,3] inverse intrinsics (no host sync: ``inv_ex``, whose error flag is not read)."""
        return self._derived["Kinv"] if self._derived is not None else torch.linalg.inv_ex(self.K).inverse

    @property
    def centers(self) -> torch.Tensor:
        return self.c2w[:, :3, 3]

    def w2c(self) -> torch.Tensor:
        return invert_rigid(self.c2w)

    def full_proj(self) -> torch.Tensor:
        """[N,4,4] world -> clip matrices (P @ w2c)."""
        if self._derived is not None:
            return self._derived["proj"]
        return projection_matrix(self.K, self.width, self.height, self.near, self.far) @ self.w2c()

    def world_to_clip(self, X: torch.Tensor) -> torch.Tensor:
        """World points [V,3] -> clip coordinates [N,V,4] for every camera (rasterizer input)."""
        Xh = torch.cat([X, torch.ones_like(X[:, :1])], -1)
        return torch.einsum("nij,vj->nvi", self.full_proj().to(X.dtype), Xh).contiguous()

    def scaled(self, factor: float) -> "Cameras":
        """Cameras for images resized by ``factor`` (e.g. 0.5 for half size), intrinsics scaled consistently."""
        K = self.K.clone()
        K[:, :2, :] *= factor  # u' = factor * u for pixel-edge-anchored coordinates
        W, H = nearest_int(self.width * factor), nearest_int(self.height * factor)
        return Cameras(self.c2w.clone(), K, W, H, self.near, self.far)
