"""COLMAP sparse model (``sparse/0`` or ``sparse/``: cameras/images.bin or .txt) + ``images/``, via pycolmap.

pycolmap is an optional extra (``pip install -e .[colmap]``); without it :func:`load_colmap` raises a
clear :class:`DatasetError`. Only undistorted pinhole models are accepted (``SIMPLE_PINHOLE``,
``PINHOLE``; radial/OpenCV models only when every distortion coefficient is zero): run
``colmap image_undistorter`` first. COLMAP's pixel convention (centre of the top-left pixel at
(0.5, 0.5)) and camera frame (+x right, +y down, +z forward) are those of docs/conventions.md, so
``c2w = inverse(cam_from_world)`` with no axis flip. Masks: optional ``masks/`` (or ``mask/``) folder
with one file per image, named like the image (any image extension, or ``<image name>.png``).
Train/test split: ``data.test_every`` on the images sorted by name. Normalisation: optical axes.
"""

from __future__ import annotations

import os
from typing import Optional

import numpy as np

from .imageio import IMAGE_EXTENSIONS
from .scene import (
    ROI_RADIUS,
    DatasetError,
    MissingFileError,
    RawSplit,
    Scene,
    background_color,
    check_rigid,
    finish_scene,
    load_train_test,
    normalization_transform,
    select_views,
)
from .neus import split_indices

_PINHOLE = {"SIMPLE_PINHOLE": 3, "PINHOLE": 4}
_DISTORTED = {  # model -> number of focal/centre params before the distortion coefficients
    "SIMPLE_RADIAL": 3,
    "RADIAL": 3,
    "OPENCV": 4,
    "FULL_OPENCV": 4,
}


def _import_pycolmap():
    try:
        import pycolmap
    except ImportError:
        raise DatasetError(
            "data.format=colmap needs pycolmap, which is not installed: pip install pycolmap "
            "(or pip install -e .[colmap])"
        ) from None
    return pycolmap


def _model_dir(root: str) -> str:
    for cand in (os.path.join(root, "sparse", "0"), os.path.join(root, "sparse"), root):
        if any(os.path.isfile(os.path.join(cand, f"cameras.{e}")) for e in ("bin", "txt")):
            return cand
    raise MissingFileError(f"camera file not found: {os.path.join(root, 'sparse', '0', 'cameras.bin')} (or .txt)")


def _intrinsics(cam, what: str) -> np.ndarray:
    model = getattr(cam.model, "name", None) or str(getattr(cam, "model_name", cam.model))
    model = model.split(".")[-1]
    p = np.asarray(cam.params, dtype=np.float64)
    if not np.all(np.isfinite(p)):
        raise DatasetError(f"{what}: camera parameters contain NaN or inf: {p}")
    if model in _DISTORTED:
        k = _DISTORTED[model]
        if np.any(np.abs(p[k:]) > 1e-9):
            raise DatasetError(f"{what}: distorted camera model {model}; undistort first (colmap image_undistorter)")
        p = p[:k]
        model = "SIMPLE_PINHOLE" if k == 3 else "PINHOLE"
    if model == "SIMPLE_PINHOLE":
        f, cx, cy = p
        fx = fy = f
    elif model == "PINHOLE":
        fx, fy, cx, cy = p
    else:
        raise DatasetError(f"{what}: unsupported camera model {model} (expected PINHOLE or SIMPLE_PINHOLE)")
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)


def _c2w(image, what: str) -> np.ndarray:
    cfw = getattr(image, "cam_from_world", None)
    if cfw is not None:
        if callable(cfw):  # pycolmap >= 3.12: a method
            cfw = cfw()
        m = np.asarray(cfw.matrix(), dtype=np.float64)
    else:  # pycolmap < 0.5
        m = np.concatenate([np.asarray(image.rotmat()), np.asarray(image.tvec).reshape(3, 1)], 1)
    w2c = np.eye(4)
    w2c[:3, :4] = m
    if not np.all(np.isfinite(w2c)):
        raise DatasetError(f"{what}: camera pose contains NaN or inf values:\n{w2c}")
    c2w = np.eye(4)
    R = w2c[:3, :3]
    c2w[:3, :3] = R.T
    c2w[:3, 3] = -R.T @ w2c[:3, 3]
    check_rigid(c2w, what)
    return c2w


def _mask_for(mask_dir: str, image_name: str) -> str:
    stem = os.path.splitext(image_name)[0]
    cands = [os.path.join(mask_dir, image_name + ".png")] + [os.path.join(mask_dir, stem + e) for e in IMAGE_EXTENSIONS]
    for c in cands:
        if os.path.isfile(c):
            return c
    raise MissingFileError(f"mask file not found for image {image_name}: {os.path.join(mask_dir, stem + '.png')}")


def load_colmap(data_cfg, path: Optional[str] = None, roi_radius: float = ROI_RADIUS, name: Optional[str] = None) -> Scene:
    """Load a COLMAP scene directory (``images/`` + ``sparse/0``) -> :class:`Scene` (needs pycolmap)."""
    root = path or data_cfg.path
    if root is None:
        raise DatasetError("data.path: the COLMAP dataset directory is not set")
    if not os.path.isdir(root):
        raise MissingFileError(f"data.path: dataset directory not found: {root}")
    model_dir = _model_dir(root)
    pycolmap = _import_pycolmap()
    try:
        rec = pycolmap.Reconstruction(model_dir)
    except Exception as e:
        raise DatasetError(f"{model_dir}: cannot read COLMAP model: {e}") from None
    img_dir = os.path.join(root, "images")
    if not os.path.isdir(img_dir):
        raise MissingFileError(f"image folder not found: {img_dir}")
    images = sorted(rec.images.values(), key=lambda im: im.name)
    if not images:
        raise DatasetError(f"empty split: no registered images in {model_dir}")
    # every image must share one size (Cameras hold one size): group by camera
    Ks, c2ws, paths, names, sizes = [], [], [], [], set()
    for im in images:
        cam = rec.cameras[im.camera_id]
        what = f"{model_dir} (image {im.name})"
        Ks.append(_intrinsics(cam, what))
        c2ws.append(_c2w(im, what))
        paths.append(os.path.join(img_dir, im.name))
        names.append(os.path.splitext(os.path.basename(im.name))[0])
        sizes.add((int(cam.width), int(cam.height)))
    if len(sizes) != 1:
        raise DatasetError(f"{model_dir}: images have different sizes {sorted(sizes)}; one size per scene is supported")
    K, c2w = np.stack(Ks), np.stack(c2ws)
    mask_dir = None
    if data_cfg.use_masks:
        for cand in ("masks", "mask"):
            if os.path.isdir(os.path.join(root, cand)):
                mask_dir = os.path.join(root, cand)
                break
    mask_paths = [_mask_for(mask_dir, im.name) for im in images] if mask_dir else None
    T = normalization_transform(c2w) if data_cfg.normalize else np.eye(4)
    bg = background_color(data_cfg.background)
    n = len(images)
    tr, te = split_indices(n, data_cfg.test_every)
    tr = [tr[i] for i in select_views(len(tr), data_cfg.max_train_views)]
    te = [te[i] for i in select_views(len(te), data_cfg.max_test_views)]
    if not tr:
        raise DatasetError(f"empty split: train has no views ({n} images in {model_dir})")
    expected = next(iter(sizes))

    def raw(idx):
        return RawSplit(
            [paths[i] for i in idx],
            None if mask_paths is None else [mask_paths[i] for i in idx],
            c2w[idx],
            K[idx],
            [names[i] for i in idx],
            model_dir,
            expected,
        )

    rtr, rte = raw(tr), (raw(te) if te else None)
    train, test = load_train_test(rtr, rte, data_cfg, T, bg, mask_paths is not None, roi_radius)
    meta = {
        "format": "colmap",
        "source": os.path.abspath(root),
        "background_mode": str(data_cfg.background).lower(),
        "normalization_mode": "optical_axes" if data_cfg.normalize else "none",
    }
    return finish_scene(name or os.path.basename(os.path.normpath(root)), train, test, bg, T, roi_radius, meta)
