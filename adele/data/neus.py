"""NeuS / IDR format (DTU, BlendedMVS): ``cameras_sphere.npz`` + ``image/`` (or ``images/``) + ``mask/``.

``cameras_sphere.npz`` holds, per view i, ``world_mat_i`` (the 3x4 / 4x4 projection
``P = K [R | t]`` from world to pixels) and ``scale_mat_i`` (maps the object's bounding unit sphere
to world coordinates; identical for all views). Images are the sorted image files of ``image/`` or
``images/`` (non-image files are ignored); view i uses ``world_mat_i``. Masks are the image files of
``mask/`` (or ``masks/``), matched to the images by the integer in their file name when every name is
numeric (DTU: ``image/000000.png`` <-> ``mask/000.png``), else by sorted order.

``P`` is decomposed without OpenCV: the left 3x3 block is RQ-factorised (:func:`decompose_projection`)
into an upper-triangular K with positive diagonal and a rotation R (the overall sign of P is fixed
so that det R = +1), and the camera centre is C = -M^-1 p4. The intrinsics are used as the pixel
convention of docs/conventions.md (pixel centres at +0.5); the half-pixel question of the original
calibration is not corrected (at DTU's 1600x1200 it is < 0.04 % of the image).

Normalisation: see :mod:`adele.data.scene` (scale_mat centre, nearest camera at distance 1);
``data.normalize=false`` keeps the plain NeuS unit-sphere frame (``x = scale_mat^-1 x_world``).
``meta['scale_mat']`` is the dataset's scale_mat and :attr:`Scene.normalization` maps DTU world
coordinates to normalised ones, so ``inv(normalization)`` takes a mesh back to DTU world space.
"""

from __future__ import annotations

import os
import re
from typing import Optional

import numpy as np

from .imageio import is_image_file
from .errors import DatasetError, MissingFileError
from .scene import (
    ROI_RADIUS,
    RawSplit,
    Scene,
    background_color,
    finish_scene,
    load_train_test,
    normalization_transform,
    select_views,
    similarity_scale,
)

CAMERA_FILE = "cameras_sphere.npz"


def rq3(M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """RQ decomposition of a 3x3 matrix: M = U @ Q with U upper triangular (positive diagonal), Q orthonormal."""
    M = np.asarray(M, dtype=np.float64)
    J = np.eye(3)[::-1]  # reversal permutation
    q, r = np.linalg.qr((J @ M).T)
    U = J @ r.T @ J
    Q = J @ q.T
    sg = np.sign(np.diag(U))
    sg[sg == 0] = 1
    S = np.diag(sg)
    return U @ S, S @ Q


def decompose_projection(P: np.ndarray, what: str = "projection") -> tuple[np.ndarray, np.ndarray]:
    """Split a 3x4 (or 4x4) projection ``P ~ K [R | t]`` -> (K [3,3] with K[2,2] = 1, OpenCV c2w [4,4]).

    float64. The projective sign is chosen so R is a proper rotation (points in front of the camera
    have positive depth). Raises :class:`DatasetError` naming ``what`` for NaN/inf or singular P."""
    P = np.asarray(P, dtype=np.float64)
    if P.shape not in ((3, 4), (4, 4)):
        raise DatasetError(f"{what}: expected a 3x4 or 4x4 projection matrix, got shape {P.shape}")
    if not np.all(np.isfinite(P)):
        raise DatasetError(f"{what}: camera matrix contains NaN or inf values:\n{P}")
    P = P[:3]
    M, p4 = P[:, :3], P[:, 3]
    det = np.linalg.det(M)
    if not np.isfinite(det) or abs(det) < 1e-12 * max(1.0, np.abs(M).max() ** 3):
        raise DatasetError(f"{what}: singular projection matrix")
    if det < 0:
        M, p4 = -M, -p4
    K, R = rq3(M)
    C = -np.linalg.solve(M, p4)
    c2w = np.eye(4)
    c2w[:3, :3] = R.T
    c2w[:3, 3] = C
    return K / K[2, 2], c2w


def _image_dir(root: str, names, what: str) -> Optional[str]:
    for n in names:
        p = os.path.join(root, n)
        if os.path.isdir(p):
            return p
    return None


def _list_images(d: str) -> list:
    return sorted(f for f in os.listdir(d) if is_image_file(f) and not f.startswith("."))


def _index_of(name: str) -> Optional[int]:
    m = re.fullmatch(r"\D*?(\d+)", os.path.splitext(name)[0])
    return int(m.group(1)) if m else None


def _match_masks(images: list, mask_dir: str) -> list:
    """Mask file for every image (by numeric stem when all names are numeric, else by sorted order)."""
    masks = _list_images(mask_dir)
    img_idx = [_index_of(f) for f in images]
    mask_idx = {_index_of(f): f for f in masks}
    if all(i is not None for i in img_idx) and None not in mask_idx and len(mask_idx) == len(masks):
        out = []
        for f, i in zip(images, img_idx):
            if i not in mask_idx:
                raise MissingFileError(
                    f"mask file not found for image {f}: no file numbered {i} in {mask_dir} (e.g. {i:03d}.png)"
                )
            out.append(os.path.join(mask_dir, mask_idx[i]))
        return out
    if len(masks) < len(images):
        raise MissingFileError(
            f"mask file not found: {mask_dir} has {len(masks)} masks for {len(images)} images "
            f"(first image without a mask: {images[len(masks)]})"
        )
    return [os.path.join(mask_dir, f) for f in masks[: len(images)]]


def read_cameras(root: str, n: int, image_names: list) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(K [n,3,3], c2w [n,4,4] OpenCV in world coordinates, scale_mat [4,4]) from ``cameras_sphere.npz``."""
    path = os.path.join(root, CAMERA_FILE)
    if not os.path.isfile(path):
        raise MissingFileError(f"camera file not found: {path}")
    try:
        cams = np.load(path)
        keys = set(cams.files)
    except Exception as e:
        raise DatasetError(f"{path}: cannot read camera file: {e}") from None
    Ks, c2ws = [], []
    for i in range(n):
        key = f"world_mat_{i}"
        if key not in keys:
            raise DatasetError(f"{path}: missing key {key!r} for image {image_names[i]} ({n} images, camera file has "
                               f"{sum(k.startswith('world_mat_') and not k.startswith('world_mat_inv') for k in keys)} world_mats)")
        K, c2w = decompose_projection(cams[key], f"{path} [{key}] (image {image_names[i]})")
        Ks.append(K)
        c2ws.append(c2w)
    scale = np.eye(4)
    if "scale_mat_0" in keys:
        scale = np.asarray(cams["scale_mat_0"], dtype=np.float64)
        if not np.all(np.isfinite(scale)):
            raise DatasetError(f"{path} [scale_mat_0]: contains NaN or inf values")
        similarity_scale(scale, f"{path} [scale_mat_0]")
        for i in range(1, n):
            k = f"scale_mat_{i}"
            if k in keys and not np.allclose(cams[k], scale, rtol=1e-5, atol=1e-6):
                raise DatasetError(f"{path} [{k}]: differs from scale_mat_0 (one scale_mat per scene expected)")
    return np.stack(Ks), np.stack(c2ws), scale


def split_indices(n: int, test_every: int) -> tuple[list, list]:
    """Hold out every ``test_every``-th view (i % k == 0) for testing; 0 = all views train, no test."""
    if test_every is None or test_every <= 0:
        return list(range(n)), []
    test = [i for i in range(n) if i % test_every == 0]
    train = [i for i in range(n) if i % test_every != 0]
    return train, test


def load_neus(data_cfg, path: Optional[str] = None, roi_radius: float = ROI_RADIUS, name: Optional[str] = None) -> Scene:
    """Load a NeuS/IDR-format scene directory -> :class:`Scene`.

    With ``data.use_masks`` and a mask folder, masks are loaded and the images are composited on the
    background colour through them (object-only supervision, like RGBA data); without a mask folder
    masks are None. Train/test split: ``data.test_every``."""
    root = path or data_cfg.path
    if root is None:
        raise DatasetError("data.path: the NeuS-format dataset directory is not set")
    if not os.path.isdir(root):
        raise MissingFileError(f"data.path: dataset directory not found: {root}")
    img_dir = _image_dir(root, ("image", "images"), "images")
    if img_dir is None:
        raise MissingFileError(f"image folder not found: {os.path.join(root, 'image')} (or images/)")
    files = _list_images(img_dir)
    if not files:
        raise DatasetError(f"empty split: no image files in {img_dir}")
    n = len(files)
    K, c2w, scale_mat = read_cameras(root, n, files)
    mask_dir = _image_dir(root, ("mask", "masks"), "masks") if data_cfg.use_masks else None
    mask_paths = _match_masks(files, mask_dir) if mask_dir else None
    bg = background_color(data_cfg.background)

    if data_cfg.normalize:
        T = normalization_transform(c2w, scale_mat)
        mode = "scale_mat_nearest_camera"
    else:
        T = np.linalg.inv(scale_mat)
        mode = "scale_mat"

    tr, te = split_indices(n, data_cfg.test_every)
    tr = [tr[i] for i in select_views(len(tr), data_cfg.max_train_views)]
    te = [te[i] for i in select_views(len(te), data_cfg.max_test_views)]
    if not tr:
        raise DatasetError(f"empty split: train has no views ({n} images in {img_dir}, data.test_every={data_cfg.test_every}, "
                           f"data.max_train_views={data_cfg.max_train_views})")
    src = os.path.join(root, CAMERA_FILE)

    def raw(idx):
        return RawSplit(
            [os.path.join(img_dir, files[i]) for i in idx],
            None if mask_paths is None else [mask_paths[i] for i in idx],
            c2w[idx],
            K[idx],
            [os.path.splitext(files[i])[0] for i in idx],
            src,
        )

    rtr, rte = raw(tr), (raw(te) if te else None)
    train, test = load_train_test(rtr, rte, data_cfg, T, bg, mask_paths is not None, roi_radius)
    meta = {
        "format": "neus",
        "source": os.path.abspath(root),
        "scale_mat": scale_mat.tolist(),
        "object_radius": float(similarity_scale(T @ scale_mat)),  # the unit sphere's radius, normalised
        "background_mode": str(data_cfg.background).lower(),
        "normalization_mode": mode,
        "train_indices": tr,
        "test_indices": te,
    }
    return finish_scene(name or os.path.basename(os.path.normpath(root)), train, test, bg, T, roi_radius, meta)
