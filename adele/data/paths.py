"""Paths that a dataset's camera files or the config name: confined to the dataset folder, looked up near it.

- :func:`inside_root`: a camera file lists image (and mask) paths relative to the dataset; one that
  leaves the folder (``../../x.png``, an absolute path) is refused unless ``data.allow_outside_paths`` is
  set. The check is lexical (``os.path.normpath``): links inside the dataset are the dataset's business.
- :func:`near_data`: a path the config names besides the dataset (``model.base_mesh``,
  ``model.base_depth``) as given, or relative to ``data.path`` when it does not exist as given.
- :func:`check_model_files`: those config paths exist (a file, a directory), before anything is written.
"""

from __future__ import annotations

import os
from typing import Optional

from .errors import DatasetError, MissingFileError


def inside_root(root: str, rel: str, what: str, allow_outside: bool = False) -> str:
    """``root/rel`` normalised; raises :class:`DatasetError` naming ``what`` (the camera file and entry)
    when it lies outside ``root`` and ``allow_outside`` is False."""
    p = os.path.normpath(os.path.join(root, rel))
    if allow_outside:
        return p
    base = os.path.normpath(os.path.abspath(root))
    if os.path.isabs(rel) or os.path.commonpath([base, os.path.abspath(p)]) != base:
        raise DatasetError(f"{what}: path {rel!r} points outside the dataset folder {root}; "
                           "set data.allow_outside_paths=true to allow it")
    return p


def near_data(path: str, data_path: Optional[str]) -> str:
    """``path`` as given, or relative to ``data.path`` when it does not exist as given."""
    if os.path.exists(path) or os.path.isabs(path) or not data_path:
        return path
    cand = os.path.join(data_path, path)
    return cand if os.path.exists(cand) else path


def check_model_files(cfg, scene=None) -> None:
    """With ``model.residual_sdf``: ``model.base_mesh`` is a non-empty file, or ``model.base_depth`` a
    directory holding ``<name>.npy`` for every training view of ``scene`` (when given), each looked up with
    :func:`near_data`; raises :class:`MissingFileError` naming the key."""
    m = cfg.model
    if not m.residual_sdf:
        return
    if m.base_mesh:
        p = near_data(m.base_mesh, cfg.data.path)
        if not os.path.isfile(p):
            raise MissingFileError(f"model.base_mesh: mesh file not found: {p}")
        if os.path.getsize(p) == 0:
            raise DatasetError(f"model.base_mesh: {p} is empty")
    elif m.base_depth:
        p = near_data(m.base_depth, cfg.data.path)
        if not os.path.isdir(p):
            raise MissingFileError(f"model.base_depth: depth map directory not found: {p}")
        for name in (scene.train.names if scene is not None else []):  # adele.data.tsdf.load_depth_maps
            if not os.path.isfile(os.path.join(p, f"{name}.npy")):
                raise MissingFileError(f"model.base_depth: depth map not found: {os.path.join(p, name + '.npy')}")
