"""Assembly of a run's networks from its config: :class:`AdeleFields` (SDF + colour networks, NeuS
variance, offset-sampling sigma and the large-scene options) and the distillation of the base SDF of
``model.residual_sdf`` (:func:`distill_base_sdf`, paper App. B).

Conventions: docs/conventions.md (normalised world space, SDF negative inside, unit directions).
"""

from __future__ import annotations

import logging
import time
from typing import Optional

import numpy as np
import torch
from torch import nn

from adele.config import Config, ConfigError
from adele.data.paths import near_data
from adele.data.tsdf import load_depth_maps, tsdf_fusion
from adele.model import fields as F
from adele.model.appearance import AppearanceEmbeddings, UniSDFAppearance
from adele.model.background import EnvironmentMap
from adele.model.base_sdf import load_mesh, mesh_to_sdf_grid
from adele.model.roi import ROI

log = logging.getLogger("adele.model")


class BaseSDFError(RuntimeError):
    """The base SDF of ``model.residual_sdf`` cannot be built from its source (the message names it)."""


def _choice(value, options, key):
    if value not in options:
        raise ConfigError(f"{key}: expected one of {', '.join(options)}, got {value!r}")


class AdeleFields(nn.Module):
    """SDF network (one hash grid for SDF + appearance features), colour network, NeuS inverse
    variance s and the learnable depth-offset sharpness sigma (:mod:`adele.model.fields`).

    Large-scene options (paper App. B, all off by default): ``model.residual_sdf`` (SDF = static base
    grid s0 + 0.1 x residual hash-grid SDF, :class:`~adele.model.fields.ResidualSDF`),
    ``model.appearance=unisdf`` (:class:`~adele.model.appearance.UniSDFAppearance`),
    ``model.embedding_dim`` > 0 (per-image :class:`~adele.model.appearance.AppearanceEmbeddings`,
    ``num_images`` of them) and ``model.background_model=env``
    (:class:`~adele.model.background.EnvironmentMap`). ``roi`` (:class:`ROI`) gives the box of the hash
    grid (default: the ball of radius ``model.bound``)."""

    def __init__(self, cfg: Config, roi: Optional[ROI] = None, num_images: int = 1):
        super().__init__()
        m = cfg.model
        _choice(m.appearance, ("default", "unisdf"), "model.appearance")
        _choice(m.background_model, ("constant", "env"), "model.background_model")
        _choice(m.embedding_novel, ("mean", "zero"), "model.embedding_novel")
        enc = dict(n_levels=m.n_levels, n_features_per_level=m.n_features_per_level,
                   log2_hashmap_size=m.log2_hashmap_size, base_resolution=m.base_resolution,
                   max_resolution=m.max_resolution, warp_regather=m.hashgrid_regather)
        box = dict(bound=m.bound) if roi is None or not cfg.grid.roi_from_cameras else dict(aabb=roi.aabb)
        net = dict(encoding=enc, backend=m.backend, hidden_dim=m.sdf_hidden, n_hidden_layers=m.sdf_layers,
                   feature_dim=m.geo_feat_dim, include_xyz=m.include_xyz, gradient_mode=m.normals, fd_eps=m.fd_eps)
        if m.residual_sdf:
            self.sdf_net = F.ResidualSDF(lambda_res=m.lambda_res, base_resolution_grid=m.base_grid_resolution,
                                         **box, **net)
        else:
            self.sdf_net = F.SDFNetwork(sphere_radius=m.sphere_radius, **box, **net)
        self.embed_dim = int(m.embedding_dim)
        self.embeddings = None
        if self.embed_dim > 0:
            self.embeddings = AppearanceEmbeddings(max(int(num_images), 1), self.embed_dim, mode=m.embedding_novel,
                                                   seed=cfg.train.seed)
        self.unisdf = m.appearance == "unisdf"
        if self.unisdf:
            self.color_net = UniSDFAppearance(feature_dim=m.geo_feat_dim, embedding_dim=self.embed_dim,
                                              hidden_dim=m.app_hidden, n_hidden_layers=m.app_layers,
                                              blend_hidden=m.blend_hidden, blend_layers=m.blend_layers,
                                              sh_degree=m.sh_degree)
        else:
            self.color_net = F.ColorNetwork(feature_dim=m.geo_feat_dim + self.embed_dim, hidden_dim=m.color_hidden,
                                            n_hidden_layers=m.color_layers, view_degree=m.view_sh_degree,
                                            normal_degree=m.sh_degree)
        self.env = None
        if m.background_model == "env":
            self.env = EnvironmentMap(m.env_levels, m.env_features, m.env_log2_hashmap_size, m.env_base_resolution,
                                      m.env_max_resolution, m.env_hidden, up=m.env_up)
        if m.shade_precision not in ("float32", "bfloat16"):
            raise ValueError(f"model.shade_precision must be float32 or bfloat16, got {m.shade_precision!r}")
        self.shade_bf16 = m.shade_precision == "bfloat16"
        self.variance = F.NeuSVariance(m.inv_variance_init)
        self.offset_sigma = F.OffsetSigma(m.offset_sigma_init)

    def sdf(self, x: torch.Tensor) -> torch.Tensor:
        """SDF [P] at world points x [P,3]."""
        return self.sdf_net(x)[0].reshape(-1)

    def sdf_grad_feat(self, x: torch.Tensor, create_graph: bool):
        """NeuS field interface: (sdf [P], grad [P,3], feat [P,F]) (model.normals: analytic | fd). With
        the UniSDF appearance ``feat`` also carries the ROI-normalised position (its last 3 columns)."""
        s, f, g = self.sdf_net.forward_with_gradient(x, create_graph=create_graph)
        if self.unisdf:
            f = torch.cat([f, self._p(x).to(f.dtype)], -1)
        return s, g, f

    def _p(self, x):
        """ROI-normalised position (the hash grid's box mapped to [-1, 1]^3; the box is a checkpointed buffer)."""
        net = self.sdf_net
        aabb = (net.aabb if hasattr(net, "aabb") else net.encoding.aabb).to(x.dtype)
        return (x - (aabb[0] + aabb[1]) / 2) / ((aabb[1] - aabb[0]).max() / 2)

    def _embedding(self, n: int, embedding):
        if self.embeddings is None:
            return None
        if embedding is None:
            embedding = self.embeddings.novel(1)
        return embedding.expand(n, self.embed_dim) if embedding.shape[0] == 1 else embedding

    def color(self, feat, view_dir, normal, embedding=None):
        """Colour from the SDF network's features (NeuS branch: ``feat`` of :meth:`sdf_grad_feat`).
        ``embedding``: [P,E] or [1,E] per-image code (None: the novel-view code)."""
        e = self._embedding(feat.shape[0], embedding)
        if self.unisdf:
            return self.color_net(feat[..., -3:], feat[..., :-3], view_dir, normal, e)
        if e is not None:
            feat = torch.cat([feat, e.to(feat.dtype)], -1)
        return self.color_net(feat, view_dir, normal)

    def shade(self, x: torch.Tensor, view_dir: torch.Tensor, normal: torch.Tensor, embedding=None) -> torch.Tensor:
        """Colour [P,3] of points x seen along unit ``view_dir`` with unit ``normal`` (Eq. 1 / UniSDF);
        ``embedding`` as :meth:`color`."""
        _, feat = self.sdf_net(x)
        e = self._embedding(x.shape[0], embedding)
        if self.unisdf:
            return self.color_net(self._p(x), feat, view_dir, normal, e)
        if e is not None:
            feat = torch.cat([feat, e.to(feat.dtype)], -1)
        return self.color_net(feat, view_dir, normal)

    def shade_pixels(self, x: torch.Tensor, view_dir: torch.Tensor, normal: torch.Tensor, embedding=None) -> torch.Tensor:
        """:meth:`shade` for ``x [P,N,3]``, N samples per pixel sharing the pixel's unit ``view_dir [P,3]``,
        ``normal [P,3]`` and ``embedding`` ([P,E], [1,E] or None) -> rgb [P,N,3]. The direction encodings
        run once per pixel (``ColorNetwork.forward_grouped``); the UniSDF appearance expands instead.
        ``model.shade_precision=bfloat16`` runs it under ``torch.autocast`` (bf16 matmuls / activations);
        the result is float32 either way."""
        P, N = x.shape[0], x.shape[1]
        with torch.autocast(x.device.type, dtype=torch.bfloat16, enabled=self.shade_bf16):
            e = self._embedding(P, embedding)
            if self.unisdf:
                ex = (lambda t: t[:, None].expand(P, N, t.shape[-1]).reshape(P * N, t.shape[-1]))
                rgb = self.shade(x.reshape(-1, 3), ex(view_dir), ex(normal), None if e is None else ex(e))
            else:
                _, feat = self.sdf_net(x.reshape(-1, 3))
                rgb = self.color_net.forward_grouped(feat.reshape(P, N, feat.shape[-1]), view_dir, normal, e)
        return rgb.float().reshape(P, N, 3)

    def background(self, dirs: torch.Tensor) -> torch.Tensor:
        """Environment colour [M,3] for unit ray directions [M,3] (needs ``model.background_model=env``)."""
        return self.env(dirs)

    def sigma(self) -> torch.Tensor:
        """The offset-sampling sharpness sigma (0-d tensor, learnable)."""
        return self.offset_sigma()

    @torch.no_grad()
    def sdf_chunked(self, x: torch.Tensor, chunk: int = 1 << 17) -> torch.Tensor:
        """:meth:`sdf` [P] of x [P,3] without gradients, ``chunk`` points per call."""
        if x.shape[0] == 0:
            return x[:, 0]
        return torch.cat([self.sdf(x[s:s + chunk]) for s in range(0, x.shape[0], chunk)], 0)


def distill_base_sdf(fields: AdeleFields, cfg: Config, scene, roi: ROI, device) -> None:
    """Distil the base SDF s0 of ``model.residual_sdf`` (paper App. B) into ``fields``' static grid
    (``model.base_grid_resolution``^3 over the hash grid's box): from the mesh ``model.base_mesh`` (in the
    dataset's coordinates or normalised ones, ``model.base_mesh_space``), or from a TSDF fusion of the
    depth maps in ``model.base_depth`` over ``roi`` (``scene``'s training views and normalisation). Without
    either, s0 stays 0 (a warning). Raises :class:`BaseSDFError` when the source has no triangle in the ROI."""
    m = cfg.model
    T = scene.normalization.double()
    t0 = time.perf_counter()
    if m.base_mesh:
        path = near_data(m.base_mesh, cfg.data.path)
        v, f = load_mesh(path)
        if m.base_mesh_space == "original":
            v = v @ T[:3, :3].numpy().T + T[:3, 3].numpy()
        elif m.base_mesh_space != "normalized":
            raise ConfigError(f"model.base_mesh_space: expected original or normalized, got {m.base_mesh_space!r}")
        src = path
    elif m.base_depth:
        path = near_data(m.base_depth, cfg.data.path)
        depth, conf = load_depth_maps(path, scene.train.names)
        scale = float(torch.linalg.det(T[:3, :3]).abs() ** (1.0 / 3.0))  # dataset units -> normalised
        lo, hi = np.asarray(roi.aabb)
        pad = 2 * m.tsdf_voxel
        vol = tsdf_fusion(depth * scale, scene.train.cameras, aabb=np.stack([lo - pad, hi + pad]),
                          voxel_size=m.tsdf_voxel, trunc=m.tsdf_trunc, confidence=conf,
                          keep_fraction=m.tsdf_keep_fraction)
        v, f = vol.mesh()
        src = f"TSDF fusion of {path} ({len(f)} faces)"
    else:
        log.warning("model.residual_sdf without model.base_mesh or model.base_depth: the base SDF s0 is 0")
        return
    if len(f) == 0:
        raise BaseSDFError(f"base SDF: {src} has no triangles inside the ROI")
    grid = mesh_to_sdf_grid(v, f, fields.sdf_net.aabb.cpu(), m.base_grid_resolution, sign=m.base_sign, device=device)
    fields.sdf_net.set_base_grid(grid.to(device))
    if not bool((grid < 0).any()) or not bool((grid > 0).any()):
        log.warning("base SDF from %s has one sign everywhere in the ROI (no surface inside it)", src)
    log.info("base SDF: %d^3 grid from %s in %.1f s", m.base_grid_resolution, src, time.perf_counter() - t0)
