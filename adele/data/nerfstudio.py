"""nerfstudio format: one ``transforms.json`` (what ``ns-process-data`` writes) + the images it lists.

``data.path`` is the folder holding ``transforms.json`` (or the JSON file itself). Keys:

- intrinsics ``fl_x``, ``fl_y`` (default ``fl_x``), ``cx``, ``cy`` (default ``w / 2``, ``h / 2``), ``w``, ``h``
  (default: the image size; checked against every image) and distortion ``k1``, ``k2``, ``k3``, ``k4``,
  ``p1``, ``p2`` (default 0), at the top level or per frame (a frame's own keys win);
- ``camera_model``: ``OPENCV`` (the default; nerfstudio's radial polynomial ``1 + k1 r^2 + k2 r^4 + k3 r^6
  + k4 r^8`` plus tangential ``p1``, ``p2``), ``PINHOLE`` / ``SIMPLE_PINHOLE`` (all coefficients must be 0);
  fisheye and equirectangular models are refused;
- ``frames[i]``: ``file_path`` (relative to the JSON), ``transform_matrix`` (camera-to-world, 4x4 or 3x4,
  **OpenGL** camera as in Blender: +y up, looking along -z; converted with ``c2w_cv = c2w_gl @ diag(1, -1,
  -1, 1)``, docs/conventions.md), optional ``mask_path`` (read as the object mask, 1 = object, as the other
  formats' masks; every frame or none) -- pixel centres at +0.5, as in nerfstudio;
- ``applied_transform`` (the rotation ``ns-process-data`` applied to COLMAP's world) is not applied again:
  the JSON's frame is the world frame, and :attr:`Scene.normalization` maps it to normalised coordinates;
  the matrix is kept in ``meta['applied_transform']``;
- ``train_filenames`` / ``test_filenames`` (or ``val_filenames``), when given, are the split; otherwise
  ``data.test_every`` holds out every k-th frame of the frames sorted by ``file_path`` (as nerfstudio
  sorts them).

Distortion, as in the ``colmap`` loader (:mod:`adele.data.colmap`): nonzero coefficients are refused
unless ``data.undistort=true``, which resamples images and masks to the pinhole camera with the same
``fx, fy, cx, cy``; ``k1, k2, p1, p2`` is COLMAP's ``OPENCV`` model, a nonzero ``k3`` (``k4 = 0``) its
``FULL_OPENCV`` model with ``k3`` in the numerator and no denominator; ``k4 != 0`` has no COLMAP
equivalent and is refused. RGBA images are composited on the background, their alpha the mask when no
``mask_path`` is given; with mask files the RGB images are composited through them (as NeuS / COLMAP).
Normalisation: optical axes (:mod:`adele.data.scene`).
"""

from __future__ import annotations

import os
from typing import Optional

import numpy as np

from ..cameras import GL_TO_CV
from .blender import json_number, read_transforms_json
from .colmap import undistort_splits
from .neus import split_indices
from .errors import DatasetError, MissingFileError
from .scene import (
    ROI_RADIUS,
    RawSplit,
    Scene,
    background_color,
    check_rigid,
    finish_scene,
    load_train_test,
    normalization_transform,
    orthonormalize,
    select_views,
)

JSON_NAME = "transforms.json"
_GL_TO_CV = GL_TO_CV.double().numpy()
_INTRINSIC_KEYS = ("fl_x", "fl_y", "cx", "cy", "w", "h", "k1", "k2", "k3", "k4", "p1", "p2")
_PINHOLE_MODELS = ("PINHOLE", "SIMPLE_PINHOLE")


def _json_path(path: str) -> str:
    if os.path.isdir(path):
        p = os.path.join(path, JSON_NAME)
        if not os.path.isfile(p):
            raise MissingFileError(f"camera file not found: {p}")
        return p
    if os.path.isfile(path) and path.endswith(".json"):
        return path
    raise MissingFileError(f"data.path: dataset directory not found: {path}")


def _read(json_path: str) -> dict:
    d = read_transforms_json(json_path)
    if not d["frames"]:
        raise DatasetError(f"empty split: {json_path} has no frames")
    return d


def _camera(d: dict, fr: dict, what: str, undistort: bool, size_of) -> tuple:
    """(K [3,3], (w, h), distortion (COLMAP model, coefficients) or None) of one frame."""
    v = {k: json_number(fr, k, what) if k in fr else json_number(d, k, what) for k in _INTRINSIC_KEYS}
    if v["fl_x"] is None:
        raise DatasetError(f"{what}: needs 'fl_x' (focal length in pixels), at the top level or in the frame")
    w, h = v["w"], v["h"]
    if w is None or h is None:
        w, h = size_of()
    w, h = int(w), int(h)
    fx = v["fl_x"]
    fy = fx if v["fl_y"] is None else v["fl_y"]
    cx = w / 2 if v["cx"] is None else v["cx"]
    cy = h / 2 if v["cy"] is None else v["cy"]
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)
    coef = {k: v[k] or 0.0 for k in ("k1", "k2", "k3", "k4", "p1", "p2")}
    model = str(fr.get("camera_model", d.get("camera_model", "OPENCV"))).upper()
    if model not in _PINHOLE_MODELS + ("OPENCV",):
        raise DatasetError(f"{what}: unsupported camera_model {model} (supported: OPENCV, PINHOLE, SIMPLE_PINHOLE); "
                           "undistort to a pinhole camera first")
    nonzero = ", ".join(f"{k}={x:g}" for k, x in coef.items() if x)
    if not nonzero:
        return K, (w, h), None
    if model in _PINHOLE_MODELS:
        raise DatasetError(f"{what}: camera_model {model} with nonzero distortion coefficients ({nonzero})")
    if coef["k4"]:
        raise DatasetError(f"{what}: distortion k4={coef['k4']:g} (an r^8 term) is not supported; undistort the "
                           "images first (e.g. colmap image_undistorter)")
    if not undistort:
        raise DatasetError(f"{what}: distorted camera ({nonzero}); set data.undistort=true to resample the images "
                           "to a pinhole camera")
    k1, k2, k3, p1, p2 = (coef[k] for k in ("k1", "k2", "k3", "p1", "p2"))
    if k3:  # COLMAP's FULL_OPENCV: (1 + k1 r2 + k2 r4 + k3 r6) / (1 + k4 r2 + k5 r4 + k6 r6) with k4..k6 = 0
        return K, (w, h), ("FULL_OPENCV", np.array([k1, k2, p1, p2, k3, 0.0, 0.0, 0.0]))
    return K, (w, h), ("OPENCV", np.array([k1, k2, p1, p2]))


def _resolve(root: str, rel: str, json_path: str, what: str) -> str:
    p = os.path.normpath(os.path.join(root, str(rel)))
    if not os.path.isfile(p):
        raise MissingFileError(f"{what} file not found: {p} (listed in {json_path})")
    return p


def _c2w(M, what: str) -> np.ndarray:
    try:
        M = np.asarray(M, dtype=np.float64)
    except (TypeError, ValueError):
        raise DatasetError(f"{what}: transform_matrix is not numeric") from None
    if M.shape == (3, 4):
        M = np.concatenate([M, [[0.0, 0.0, 0.0, 1.0]]])
    check_rigid(M, what)
    return M @ _GL_TO_CV


def _split(d: dict, files: list, test_every: int, json_path: str) -> tuple[list, list]:
    """(train, test) frame indices: the JSON's ``train_filenames`` / ``test_filenames`` when present,
    else ``test_every`` over the sorted frames."""
    if "train_filenames" not in d:
        return split_indices(len(files), test_every)
    norm = {os.path.normpath(f): i for i, f in enumerate(files)}

    def ids(key):
        out = []
        for f in d.get(key) or []:
            i = norm.get(os.path.normpath(str(f)))
            if i is None:
                raise DatasetError(f"{json_path}: {key} lists {f!r}, which is no frame's file_path")
            out.append(i)
        return sorted(out)

    test_key = "test_filenames" if "test_filenames" in d else "val_filenames"
    return ids("train_filenames"), ids(test_key)


def load_nerfstudio(data_cfg, path: Optional[str] = None, roi_radius: float = ROI_RADIUS,
                    name: Optional[str] = None) -> Scene:
    """Load a nerfstudio ``transforms.json`` scene -> :class:`Scene` (module docstring)."""
    from .imageio import image_info

    src = path or data_cfg.path
    if src is None:
        raise DatasetError("data.path: the nerfstudio dataset directory (with transforms.json) is not set")
    json_path = _json_path(src)
    root = os.path.dirname(os.path.abspath(json_path))
    d = _read(json_path)
    frames = []
    for i, fr in enumerate(d["frames"]):
        if not isinstance(fr, dict) or "file_path" not in fr or "transform_matrix" not in fr:
            raise DatasetError(f"{json_path}: frame {i} needs 'file_path' and 'transform_matrix'")
        frames.append(fr)
    frames.sort(key=lambda fr: str(fr["file_path"]))
    with_masks = [("mask_path" in fr) for fr in frames]
    if any(with_masks) and not all(with_masks):
        missing = frames[with_masks.index(False)]["file_path"]
        raise DatasetError(f"{json_path}: some frames have a mask_path and others not (e.g. {missing})")
    undistort = bool(getattr(data_cfg, "undistort", False))
    Ks, c2ws, dists, paths, mpaths, names, sizes = [], [], [], [], [], [], set()
    for fr in frames:
        what = f"{json_path} (frame {fr['file_path']})"
        img = _resolve(root, fr["file_path"], json_path, "image")
        K, size, dist = _camera(d, fr, what, undistort, lambda p=img: image_info(p)[:2])
        Ks.append(K)
        dists.append(dist)
        c2ws.append(_c2w(fr["transform_matrix"], what))
        paths.append(img)
        if with_masks[0] and data_cfg.use_masks:
            mpaths.append(_resolve(root, fr["mask_path"], json_path, "mask"))
        names.append(os.path.splitext(os.path.basename(str(fr["file_path"])))[0])
        sizes.add(size)
    if len(sizes) != 1:
        raise DatasetError(f"{json_path}: frames have different image sizes {sorted(sizes)}; one size per scene "
                           "is supported")
    K, c2w = np.stack(Ks), np.stack(c2ws)
    T = normalization_transform(orthonormalize(c2w)) if data_cfg.normalize else np.eye(4)
    bg = background_color(data_cfg.background)
    tr, te = _split(d, [str(fr["file_path"]) for fr in frames], data_cfg.test_every, json_path)
    tr = [tr[i] for i in select_views(len(tr), data_cfg.max_train_views)]
    te = [te[i] for i in select_views(len(te), data_cfg.max_test_views)]
    if not tr:
        raise DatasetError(f"empty split: train has no views ({len(frames)} frames in {json_path})")
    expected = next(iter(sizes))

    def raw(idx):
        return RawSplit([paths[i] for i in idx], [mpaths[i] for i in idx] if mpaths else None, c2w[idx], K[idx],
                        [names[i] for i in idx], json_path, expected)

    # has_masks=True: without mask files an RGBA image's alpha is the mask (load_split)
    train, test = load_train_test(raw(tr), raw(te) if te else None, data_cfg, T, bg, True, roi_radius)
    meta = {
        "format": "nerfstudio",
        "source": os.path.abspath(json_path),
        "background_mode": str(data_cfg.background).lower(),
        "normalization_mode": "optical_axes" if data_cfg.normalize else "none",
        "train_indices": tr,
        "test_indices": te,
    }
    if d.get("applied_transform") is not None:
        meta["applied_transform"] = np.asarray(d["applied_transform"], dtype=np.float64).tolist()
    if any(x is not None for x in dists):
        meta["undistort"] = undistort_splits(((train, tr), (test, te)), dists)
    return finish_scene(name or os.path.basename(root), train, test, bg, T, roi_radius, meta)
