"""Training losses (ADELE §3.5, App. A, App. D).

- :func:`photo_l1`: mean absolute error of rendered vs input colours ([...,3]), optionally masked.
- :func:`mask_mse`: mean squared error of rendered coverage vs GT mask ([...]).
- :func:`fairness`: App. D triangle fairness, mean over faces of mean over the 3 interior angles of
  (theta - pi/3)^2 (the paper writes a sum over faces; the mean keeps the weight independent of the
  triangle count).

The paper's sums over cameras are implemented as means over pixels (the loss weights 10 / 1 / 0.1 are
then the paper's lambda_photo / lambda_mask / lambda_eik). The NeuS branch's losses, the eikonal term among
them, are :func:`adele.render.neus.neus_losses`.
"""

from __future__ import annotations

import math

import torch


def photo_l1(pred: torch.Tensor, gt: torch.Tensor, weight: torch.Tensor | None = None) -> torch.Tensor:
    """L1 photometric loss. ``pred``/``gt`` [...,3]; ``weight`` [...] optional per-pixel weights."""
    if pred.shape != gt.shape:
        raise ValueError(f"photo_l1: shapes differ {tuple(pred.shape)} vs {tuple(gt.shape)}")
    d = (pred - gt).abs()
    if weight is None:
        return d.mean()
    w = weight[..., None].to(d.dtype)
    return (d * w).sum() / (w.sum() * d.shape[-1]).clamp_min(1e-8)


def mask_mse(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """Mask loss ||M - M_hat||^2 averaged over pixels. ``pred``/``gt`` [...] in [0, 1]."""
    if pred.shape != gt.shape:
        raise ValueError(f"mask_mse: shapes differ {tuple(pred.shape)} vs {tuple(gt.shape)}")
    return ((pred - gt.to(pred.dtype)) ** 2).mean()


def triangle_angles(verts: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Interior angles [F,3] (radians) of triangles ``faces`` [F,3] (long) over ``verts`` [V,3];
    angle k is at corner k. Degenerate triangles get finite (clamped) values."""
    f = faces.long()
    # index_select: deterministic backward on CPU (see adele.render.mesh.face_normals)
    p = torch.index_select(verts, 0, f.reshape(-1)).reshape(f.shape[0], 3, 3)  # [F,3,3]
    out = []
    for k in range(3):
        a = p[:, (k + 1) % 3] - p[:, k]
        b = p[:, (k + 2) % 3] - p[:, k]
        cos = (a * b).sum(-1) / (a.norm(dim=-1) * b.norm(dim=-1)).clamp_min(1e-12)
        out.append(torch.acos(cos.clamp(-1 + 1e-6, 1 - 1e-6)))
    return torch.stack(out, -1)


def fairness(verts: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """App. D: mean over faces of (1/3) sum_i (theta_i - pi/3)^2 (0 for an empty mesh)."""
    if faces.numel() == 0:
        return verts.sum() * 0.0
    th = triangle_angles(verts, faces)
    return ((th - math.pi / 3) ** 2).mean()


def mesh_losses(out: dict, gt: torch.Tensor, gt_mask: torch.Tensor | None, verts: torch.Tensor,
                faces: torch.Tensor, train_cfg) -> tuple[torch.Tensor, dict]:
    """The mesh branch's loss of one micro-batch (App. A, D): ``lambda_photo`` L1 of the render ``out["rgb"]``
    [B,H,W,3] against ``gt`` + ``lambda_mask`` mask MSE of ``out["mask"]`` [B,H,W] against ``gt_mask`` (when
    given and the weight is > 0) + ``lambda_fairness`` fairness of the mesh (``verts`` [K,3], ``faces``
    [F,3]; when > 0), weights from ``train_cfg`` (:class:`adele.config.TrainConfig`). Returns the weighted
    sum and the unweighted terms ``{"mesh_photo", "mesh_mask", "mesh_fairness"}`` (those computed)."""
    t = train_cfg
    l_photo = photo_l1(out["rgb"], gt)
    l_mesh = t.lambda_photo * l_photo
    terms = {"mesh_photo": l_photo}
    if gt_mask is not None and t.lambda_mask > 0:
        l_mask = mask_mse(out["mask"], gt_mask)
        l_mesh = l_mesh + t.lambda_mask * l_mask
        terms["mesh_mask"] = l_mask
    if t.lambda_fairness > 0:
        l_fair = fairness(verts, faces)
        l_mesh = l_mesh + t.lambda_fairness * l_fair
        terms["mesh_fairness"] = l_fair
    return l_mesh, terms
