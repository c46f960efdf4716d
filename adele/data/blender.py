"""Blender / NeRF-synthetic format: ``transforms_{train,val,test}.json`` + (RGBA) images.

Each JSON has ``camera_angle_x`` (horizontal field of view, radians) and ``frames`` with
``file_path`` (relative to the JSON, extension optional: ``.png`` is tried) and ``transform_matrix``
(camera-to-world, **OpenGL** camera: +y up, looking along -z). Optional instant-ngp style keys
``fl_x``, ``fl_y``, ``cx``, ``cy``, ``w``, ``h``, ``camera_angle_y`` are honoured.

Conversion (docs/conventions.md): ``c2w_cv = c2w_gl @ diag(1, -1, -1, 1)``; ``fx = W / (2 tan(angle_x / 2))``,
principal point at the image centre (W/2, H/2) in pixel-edge coordinates (pixel centres at +0.5).
RGBA images (straight alpha) are composited on the background colour; alpha becomes the mask.
The test split is ``transforms_test.json``, else ``transforms_val.json``.
"""

from __future__ import annotations

import json
import math
import os
from typing import Optional

import numpy as np

from ..cameras import GL_TO_CV
from .errors import DatasetError, MissingFileError
from .scene import (
    ROI_RADIUS,
    RawSplit,
    Scene,
    background_color,
    check_rigid,
    empty_views,
    finish_scene,
    load_split,
    normalization_transform,
    orthonormalize,
    probe_split,
    scaled_size,
    select_views,
)
from .imageio import is_image_file
from .paths import inside_root

_GL_TO_CV = GL_TO_CV.double().numpy()


def read_transforms_json(path: str) -> dict:
    """A transforms JSON (Blender / instant-ngp / nerfstudio): an object with a ``frames`` list; errors name ``path``."""
    if not os.path.isfile(path):
        raise MissingFileError(f"camera file not found: {path}")
    try:
        with open(path) as f:
            d = json.load(f)
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path}: invalid JSON: {e}") from None
    if not isinstance(d, dict) or "frames" not in d:
        raise DatasetError(f"{path}: expected an object with a 'frames' list")
    if not isinstance(d["frames"], list):
        raise DatasetError(f"{path}: 'frames' must be a list")
    return d


def _resolve_image(root: str, file_path: str, json_path: str, what: str, allow_outside: bool = False) -> str:
    if not isinstance(file_path, str) or not file_path:
        raise DatasetError(f"{what}: file_path must be a non-empty string, got {file_path!r}")
    p = inside_root(root, file_path, what, allow_outside)
    if os.path.isfile(p):
        return p
    if not is_image_file(p):
        for ext in (".png", ".jpg", ".jpeg", ".exr"):
            if os.path.isfile(p + ext):
                return p + ext
        p = p + ".png"
    raise MissingFileError(f"image file not found: {p} (listed in {json_path})")


def json_number(src: dict, key: str, what: str) -> Optional[float]:
    """``src[key]`` as a finite float (None when absent); :class:`DatasetError` naming ``what`` and the key."""
    v = src.get(key)
    if v is None:
        return None
    try:
        v = float(v)
    except (TypeError, ValueError):
        raise DatasetError(f"{what}: '{key}' must be a number, got {v!r}") from None
    if not math.isfinite(v):
        raise DatasetError(f"{what}: '{key}' is NaN or inf")
    return v


def _intrinsics_fn(d: dict, json_path: str):
    """K as a function of the stored image size (W, H), from the JSON's camera keys."""
    ax, ay, flx, fly, cx, cy = (json_number(d, k, json_path) for k in ("camera_angle_x", "camera_angle_y", "fl_x", "fl_y", "cx", "cy"))
    if ax is None and flx is None:
        raise DatasetError(f"{json_path}: needs 'camera_angle_x' (or 'fl_x') for the focal length")
    if ax is not None and not (0 < ax < math.pi):
        raise DatasetError(f"{json_path}: camera_angle_x must be in (0, pi), got {ax}")

    def K_of(W: int, H: int) -> np.ndarray:
        fx = flx if flx is not None else 0.5 * W / math.tan(0.5 * ax)
        if fly is not None:
            fy = fly
        elif ay is not None:
            fy = 0.5 * H / math.tan(0.5 * ay)
        else:
            fy = fx
        return np.array([[fx, 0, W / 2 if cx is None else cx], [0, fy, H / 2 if cy is None else cy], [0, 0, 1]])

    return K_of


def _size(d: dict, key: str, json_path: str) -> Optional[int]:
    v = d.get(key)
    if v is None:
        return None
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise DatasetError(f"{json_path}: '{key}' must be an image size in pixels, got {v!r}") from None
    if not math.isfinite(f) or f != int(f) or f < 1:
        raise DatasetError(f"{json_path}: '{key}' must be a positive whole number of pixels, got {v!r}")
    return int(f)


def read_split(root: str, json_name: str, allow_outside: bool = False) -> RawSplit:
    """Parse one ``transforms_*.json`` into a :class:`RawSplit` (no pixels decoded). OpenCV c2w.
    Image paths must stay inside ``root`` unless ``allow_outside`` (``data.allow_outside_paths``)."""
    json_path = os.path.join(root, json_name)
    d = read_transforms_json(json_path)
    paths, c2ws, names = [], [], []
    for i, fr in enumerate(d["frames"]):
        if not isinstance(fr, dict) or "file_path" not in fr or "transform_matrix" not in fr:
            raise DatasetError(f"{json_path}: frame {i} needs 'file_path' and 'transform_matrix'")
        try:
            M = np.asarray(fr["transform_matrix"], dtype=np.float64)
        except (TypeError, ValueError):
            raise DatasetError(f"{json_path}: frame {i} ({fr['file_path']}): transform_matrix is not numeric") from None
        what = f"{json_path} (frame {i}, {fr['file_path']})"
        check_rigid(M, what)
        paths.append(_resolve_image(root, fr["file_path"], json_path, what, allow_outside))
        c2ws.append(M @ _GL_TO_CV)
        names.append(os.path.splitext(os.path.basename(fr["file_path"]))[0])
    w, h = _size(d, "w", json_path), _size(d, "h", json_path)
    expected = (w, h) if w is not None and h is not None else None
    c2w = np.stack(c2ws) if c2ws else np.zeros((0, 4, 4))
    return RawSplit(paths, None, c2w, None, names, json_path, expected, _intrinsics_fn(d, json_path))


def _subset(raw: RawSplit, idx) -> RawSplit:
    return RawSplit(
        [raw.image_paths[i] for i in idx],
        None,
        raw.c2w[idx],
        None,
        [raw.names[i] for i in idx],
        raw.source,
        raw.expected_size,
        raw.K_from_size,
    )


def load_blender(data_cfg, path: Optional[str] = None, roi_radius: float = ROI_RADIUS, name: Optional[str] = None) -> Scene:
    """Load a Blender-format scene directory -> :class:`Scene` (normalised, see :mod:`adele.data.scene`).

    ``data_cfg``: :class:`adele.config.DataConfig` (background, downscale, use_masks, max_*_views,
    normalize). ``path`` overrides ``data_cfg.path``."""
    root = path or data_cfg.path
    if root is None:
        raise DatasetError("data.path: the Blender dataset directory is not set")
    if not os.path.isdir(root):
        raise MissingFileError(f"data.path: dataset directory not found: {root}")
    bg = background_color(data_cfg.background)
    outside = bool(getattr(data_cfg, "allow_outside_paths", False))
    train_raw = read_split(root, "transforms_train.json", outside)
    if len(train_raw.image_paths) == 0:
        raise DatasetError(f"empty split: train has no frames in {train_raw.source}")
    test_name = None
    for cand in ("transforms_test.json", "transforms_val.json"):
        if os.path.isfile(os.path.join(root, cand)):
            test_name = cand
            break
    want_test = data_cfg.max_test_views is None or data_cfg.max_test_views > 0
    test_raw = read_split(root, test_name, outside) if test_name else None
    if want_test and test_raw is None:
        raise MissingFileError(
            f"camera file not found: {os.path.join(root, 'transforms_test.json')} (nor transforms_val.json); "
            "set data.max_test_views=0 to train without a test split"
        )
    if want_test and len(test_raw.image_paths) == 0:
        raise DatasetError(f"empty split: test has no frames in {test_raw.source}; set data.max_test_views=0 to allow it")

    all_c2w = train_raw.c2w if test_raw is None else np.concatenate([train_raw.c2w, test_raw.c2w])
    T = normalization_transform(orthonormalize(all_c2w)) if data_cfg.normalize else np.eye(4)

    tr_idx = select_views(len(train_raw.image_paths), data_cfg.max_train_views)
    if not tr_idx:
        raise DatasetError(f"data.max_train_views={data_cfg.max_train_views} leaves no training views")
    args = dict(
        T=T, background=bg, downscale=data_cfg.downscale, use_masks=data_cfg.use_masks, mask_images=False, roi_radius=roi_radius
    )
    train_raw = _subset(train_raw, tr_idx)
    if want_test:
        test_raw = _subset(test_raw, select_views(len(test_raw.image_paths), data_cfg.max_test_views))
    # validate every file of both splits before decoding any pixel
    W, H, _ = probe_split(train_raw, data_cfg.use_masks, "train")
    scaled_size(W, H, data_cfg.downscale)
    if want_test:
        probe_split(test_raw, data_cfg.use_masks, "test")
    train = load_split(train_raw, split="train", **args)
    if want_test:
        test = load_split(test_raw, split="test", **args)
    else:
        test = empty_views(train.width, train.height, with_masks=train.masks is not None)
    meta = {
        "format": "blender",
        "source": os.path.abspath(root),
        "test_split": None if not want_test else os.path.splitext(test_name)[0].replace("transforms_", ""),
        "background_mode": str(data_cfg.background).lower(),
        "normalization_mode": "optical_axes" if data_cfg.normalize else "none",
    }
    return finish_scene(name or os.path.basename(os.path.normpath(root)), train, test, bg, T, roi_radius, meta)
