"""Datasets: every loader returns one :class:`~adele.data.scene.Scene` (docs/datasets.md).

Formats (``data.format``): ``synthetic`` (embedded demo scene, generated on demand), ``blender``
(NeRF-synthetic ``transforms_*.json``), ``neus`` (NeuS/IDR ``cameras_sphere.npz``: DTU, BlendedMVS;
aliases ``dtu``, ``idr``, ``bmvs``), ``colmap`` (sparse model via the optional pycolmap), ``nerfstudio``
(``transforms.json`` of ``ns-process-data``).
Coordinates follow docs/conventions.md; scenes are normalised as described in
:mod:`adele.data.scene`.
"""

from __future__ import annotations

import difflib
from typing import Optional

from .paths import check_model_files
from .errors import DatasetError, MissingFileError
from .scene import ROI_RADIUS, Scene, Views

FORMATS = ("synthetic", "blender", "neus", "colmap", "nerfstudio")
_ALIASES = {"nerf_synthetic": "blender", "ns": "nerfstudio", "dtu": "neus", "idr": "neus", "bmvs": "neus", "blendedmvs": "neus"}


def load_scene(data_cfg, work_dir: Optional[str] = None, roi_radius: float = ROI_RADIUS) -> Scene:
    """Load the scene described by ``data_cfg`` (:class:`adele.config.DataConfig`).

    ``work_dir``: where a synthetic scene is generated when ``data.path`` is unset (``<work_dir>/scene``;
    None = the shared cache ``~/.cache/adele/synthetic``). Raises :class:`DatasetError` (or its
    subclass :class:`MissingFileError`) naming the offending file or config key."""
    fmt = str(data_cfg.format).lower()
    fmt = _ALIASES.get(fmt, fmt)
    if fmt == "synthetic":
        from .synthetic import load_synthetic

        return load_synthetic(data_cfg, work_dir=work_dir, roi_radius=roi_radius)
    if fmt == "blender":
        from .blender import load_blender

        return load_blender(data_cfg, roi_radius=roi_radius)
    if fmt == "neus":
        from .neus import load_neus

        return load_neus(data_cfg, roi_radius=roi_radius)
    if fmt == "colmap":
        from .colmap import load_colmap

        return load_colmap(data_cfg, roi_radius=roi_radius)
    if fmt == "nerfstudio":
        from .nerfstudio import load_nerfstudio

        return load_nerfstudio(data_cfg, roi_radius=roi_radius)
    close = difflib.get_close_matches(fmt, FORMATS + tuple(_ALIASES), n=1, cutoff=0.4)
    hint = f"; did you mean {close[0]!r}?" if close else ""
    raise DatasetError(f"data.format: unknown dataset format {data_cfg.format!r} (expected one of {', '.join(FORMATS)}){hint}")


__all__ = ["load_scene", "check_model_files", "Scene", "Views", "DatasetError", "MissingFileError", "ROI_RADIUS",
           "FORMATS"]
