"""Appearance model for large scenes (paper App. B "Appearance Model"): UniSDF-style blend of a
camera-view and a reflected-view radiance MLP, and NeRF-W-style per-image appearance embeddings.

For a sample at world point ``x`` (docs/conventions.md) with unit ray direction ``d`` (camera -> point),
unit outward normal ``n``, appearance feature ``xi`` (the SDF network's ``geo_feat``, from the shared hash
grid) and optional per-image embedding ``e``:

- ``omega_r = d - 2 (d . n) n`` (:func:`reflect`, the mirror direction of ``d`` about the surface),
- ``c_cam = f_cam(p, SH(d), SH(n), xi, e)`` and ``c_ref = f_ref(p, SH(omega_r), SH(n), xi, e)``: MLPs with
  2 x 64 ReLU hidden layers and sigmoid-with-linear-tails RGB outputs (:func:`adele.model.fields.rgb_activation`),
- ``w = sigmoid(f_w(p, SH(n), xi))``: 1 x 64 hidden layer (the blend weight is a material property, so
  the per-image embedding, which models exposure / white balance, is not an input of ``f_w``),
- ``c = w c_ref + (1 - w) c_cam``, evaluated per sample (before volume integration / offset-sample
  blending, as the paper does, unlike UniSDF).

``p`` is the point in ROI-normalised coordinates (``(x - centre) / half_extent``, in [-1, 1] inside the
ROI), ``SH`` the real spherical harmonics encoding with 4 bands (16 coefficients, :mod:`adele.model.sh`).

Per-image embeddings (:class:`AppearanceEmbeddings`): one learnable vector per training image
(initialised N(0, 0.01^2)); novel views use the mean of the training embeddings (or zeros), optionally
with the embeddings frozen (:meth:`AppearanceEmbeddings.freeze`).
"""

from __future__ import annotations

import torch
from torch import nn

from .fields import rgb_activation
from .sh import sh_encode

__all__ = ["reflect", "UniSDFAppearance", "AppearanceEmbeddings"]


def reflect(d: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
    """Reflection ``omega_r = d - 2 (d . n) n`` of directions ``d`` [..., 3] about unit normals ``n``
    [..., 3] (both world space; ``n`` is normalised here). ``|omega_r| = |d|``."""
    n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return d - 2.0 * (d * n).sum(-1, keepdim=True) * n


def _mlp(in_dim: int, hidden: int, layers: int, out_dim: int) -> nn.Sequential:
    mods, d = [], in_dim
    for _ in range(layers):
        mods += [nn.Linear(d, hidden), nn.ReLU(inplace=False)]
        d = hidden
    mods.append(nn.Linear(d, out_dim))
    return nn.Sequential(*mods)


class UniSDFAppearance(nn.Module):
    """``c = w f_ref + (1 - w) f_cam`` (module docstring).

    Args:
        feature_dim: size of ``xi`` (the SDF network's geo_feat).
        embedding_dim: size of the per-image embedding ``e`` (0 = none).
        hidden_dim, n_hidden_layers: f_cam / f_ref size (paper 64 x 2); ``blend_hidden`` /
            ``blend_layers`` for f_w (paper 64 x 1).
        sh_degree: SH bands for directions and normals (4 -> 16 coefficients).

    ``forward(p [P,3], feat [P,Fg], view_dir [P,3], normal [P,3], embedding [P,E] or None,
    return_parts=False) -> rgb [P,3]`` (with ``return_parts``: ``(rgb, c_cam, c_ref, w)``).
    """

    def __init__(self, feature_dim: int = 15, embedding_dim: int = 0, hidden_dim: int = 64, n_hidden_layers: int = 2,
                 blend_hidden: int = 64, blend_layers: int = 1, sh_degree: int = 4):
        super().__init__()
        self.feature_dim, self.embedding_dim, self.sh_degree = int(feature_dim), int(embedding_dim), int(sh_degree)
        nsh = self.sh_degree ** 2
        rad_in = 3 + nsh + nsh + self.feature_dim + self.embedding_dim
        self.f_cam = _mlp(rad_in, hidden_dim, n_hidden_layers, 3)
        self.f_ref = _mlp(rad_in, hidden_dim, n_hidden_layers, 3)
        self.f_w = _mlp(3 + nsh + self.feature_dim, blend_hidden, blend_layers, 1)

    def forward(self, p, feat, view_dir, normal, embedding=None, return_parts: bool = False):
        if feat.shape[-1] != self.feature_dim:
            raise ValueError(f"feat: expected [..., {self.feature_dim}], got {list(feat.shape)}")
        dt = self.f_w[0].weight.dtype
        n = normal / normal.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        d = view_dir / view_dir.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        wr = reflect(d, n)
        sh_n, sh_d, sh_r = (sh_encode(v, self.sh_degree).to(dt) for v in (n, d, wr))
        base = [p.to(dt)]
        tail = [feat.to(dt)]
        if self.embedding_dim:
            if embedding is None:
                raise ValueError("UniSDFAppearance: an embedding [P, E] is required (embedding_dim > 0)")
            if embedding.shape[-1] != self.embedding_dim:
                raise ValueError(f"embedding: expected [..., {self.embedding_dim}], got {list(embedding.shape)}")
            emb = [embedding.to(dt)]
        else:
            emb = []
        c_cam = rgb_activation(self.f_cam(torch.cat(base + [sh_d, sh_n] + tail + emb, -1)))
        c_ref = rgb_activation(self.f_ref(torch.cat(base + [sh_r, sh_n] + tail + emb, -1)))
        w = torch.sigmoid(self.f_w(torch.cat(base + [sh_n] + tail, -1)))
        rgb = w * c_ref + (1.0 - w) * c_cam
        return (rgb, c_cam, c_ref, w) if return_parts else rgb


class AppearanceEmbeddings(nn.Module):
    """NeRF-W-style per-image appearance codes: parameter ``weight`` [num_images, dim].

    ``forward(ids [B] long) -> [B, dim]`` for training images; ``novel(n=1) -> [n, dim]`` for images not
    in the training set: the mean of the training codes (``mode="mean"``) or zeros (``"zero"``).
    :meth:`freeze` stops their optimisation (``requires_grad=False``).
    Loading a state dict with a different number of images resizes the table (a checkpoint evaluated
    with another scene description, e.g. ``adele-export`` without the dataset)."""

    def __init__(self, num_images: int, dim: int, mode: str = "mean", init_std: float = 0.01, seed: int = 0):
        super().__init__()
        if num_images < 1 or dim < 1:
            raise ValueError(f"need num_images >= 1 and dim >= 1, got {num_images}, {dim}")
        if mode not in ("mean", "zero"):
            raise ValueError(f"mode must be 'mean' or 'zero', got {mode!r}")
        g = torch.Generator().manual_seed(int(seed) + 777)
        self.weight = nn.Parameter(torch.randn(num_images, dim, generator=g) * init_std)
        self.mode = mode

    @property
    def num_images(self) -> int:
        return int(self.weight.shape[0])

    @property
    def dim(self) -> int:
        return int(self.weight.shape[1])

    def forward(self, ids) -> torch.Tensor:
        ids = torch.as_tensor(ids, dtype=torch.long, device=self.weight.device).reshape(-1)
        if ids.numel() and (int(ids.min()) < 0 or int(ids.max()) >= self.num_images):
            raise IndexError(f"image ids must lie in [0, {self.num_images}), got {ids.tolist()}")
        return torch.index_select(self.weight, 0, ids)

    def novel(self, n: int = 1) -> torch.Tensor:
        if self.mode == "zero":
            return self.weight.new_zeros(n, self.dim)
        return self.weight.mean(0, keepdim=True).expand(n, self.dim)

    def freeze(self) -> "AppearanceEmbeddings":
        self.weight.requires_grad_(False)
        return self

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        key = prefix + "weight"
        if key in state_dict and state_dict[key].shape != self.weight.shape:
            self.weight = nn.Parameter(torch.empty_like(state_dict[key], device=self.weight.device),
                                       requires_grad=self.weight.requires_grad)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
