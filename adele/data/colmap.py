"""COLMAP sparse model (``sparse/0`` or ``sparse/``: cameras/images ``.bin`` or ``.txt``) + ``images/``.

Reader: pycolmap when it is installed (optional extra, ``pip install -e .[colmap]``), otherwise a
built-in reader of COLMAP's documented text and binary formats (cameras + images; points3D is not
needed). COLMAP's pixel convention (centre of the top-left pixel at (0.5, 0.5)) and camera frame (+x
right, +y down, +z forward) are those of docs/conventions.md, so ``c2w = inverse(cam_from_world)``
with no axis flip.

Camera models: ``SIMPLE_PINHOLE`` and ``PINHOLE`` are used as they are. ``SIMPLE_RADIAL``, ``RADIAL``,
``OPENCV`` and ``FULL_OPENCV`` with all distortion coefficients zero are pinhole cameras; with real
distortion the loader refuses them unless ``data.undistort=true``, which resamples every image (and
mask) to the pinhole camera with the same ``fx, fy, cx, cy`` and size: output pixel centre
``(u, v) -> x_n = ((u - cx) / fx, (v - cy) / fy) -> distort(x_n) -> (u_d, v_d)``, bilinear sample of
the input there (border pixels that map outside the input repeat the edge; ``meta['undistort']``
records the share of such pixels). Other models (fisheye, FOV, thin prism) are refused: run
``colmap image_undistorter`` first.

Masks: optional ``masks/`` (or ``mask/``) folder with one file per image, named like the image (any
image extension, or ``<image name>.png``); used for training when ``data.use_masks``.
Evaluation extras (never used for training): ``gt_points.npy`` / ``gt_normals.npy`` (float [P,3],
dataset coordinates) become ``Scene.gt_points`` / ``gt_normals`` in normalised coordinates;
``fg_masks/<image>`` (coverage of the explicit geometry, e.g. written by
:mod:`adele.data.synthetic_unbounded`) become ``meta['eval_masks'] = {'train': [N,H,W], 'test': [M,H,W]}``
(float32, background = 0), for background-pixel metrics.
Train/test split: ``data.test_every`` on the images sorted by name. Normalisation: optical axes.
"""

from __future__ import annotations

import os
import struct
from typing import Optional

import numpy as np
import torch

from .imageio import IMAGE_EXTENSIONS
from .neus import split_indices
from .paths import inside_root
from .errors import DatasetError, MissingFileError
from .scene import (
    ROI_RADIUS,
    RawSplit,
    Scene,
    background_color,
    check_rigid,
    downscale_images,
    finish_scene,
    load_train_test,
    normalization_transform,
    select_views,
)

_PINHOLE = {"SIMPLE_PINHOLE": 3, "PINHOLE": 4}
_DISTORTED = {  # model -> number of focal/centre params before the distortion coefficients
    "SIMPLE_RADIAL": 3,
    "RADIAL": 3,
    "OPENCV": 4,
    "FULL_OPENCV": 4,
}
# COLMAP model ids (src/colmap/sensor/models.h) -> (name, number of parameters)
_MODELS = {0: ("SIMPLE_PINHOLE", 3), 1: ("PINHOLE", 4), 2: ("SIMPLE_RADIAL", 4), 3: ("RADIAL", 5), 4: ("OPENCV", 8),
           5: ("OPENCV_FISHEYE", 8), 6: ("FULL_OPENCV", 12), 7: ("FOV", 5), 8: ("SIMPLE_RADIAL_FISHEYE", 4),
           9: ("RADIAL_FISHEYE", 5), 10: ("THIN_PRISM_FISHEYE", 12), 11: ("RAD_TAN_THIN_PRISM_FISHEYE", 16)}
_NUM_PARAMS = {name: n for name, n in _MODELS.values()}
_NO_PYCOLMAP = "read by adele's built-in COLMAP reader because pycolmap is not installed"


def _model_dir(root: str) -> str:
    for cand in (os.path.join(root, "sparse", "0"), os.path.join(root, "sparse"), root):
        if any(os.path.isfile(os.path.join(cand, f"cameras.{e}")) for e in ("bin", "txt")):
            return cand
    raise MissingFileError(f"camera file not found: {os.path.join(root, 'sparse', '0', 'cameras.bin')} (or .txt)")


# ----------------------------------------------------------------------------------------------
# readers -> cameras {id: (model, width, height, params)}, images [(name, camera_id, w2c [4,4])]


def qvec_to_rotmat(q) -> np.ndarray:
    """Unit quaternion (w, x, y, z) -> rotation matrix [3,3] (COLMAP's convention)."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def _w2c(q, t) -> np.ndarray:
    M = np.eye(4)
    M[:3, :3] = qvec_to_rotmat(q)
    M[:3, 3] = np.asarray(t, dtype=np.float64)
    return M


def read_cameras_text(path: str) -> dict:
    out = {}
    with open(path) as f:
        for ln, line in enumerate(f, 1):
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            el = line.split()
            try:
                cid, model, w, h = int(el[0]), el[1], int(el[2]), int(el[3])
                params = np.array([float(x) for x in el[4:]], dtype=np.float64)
            except (IndexError, ValueError):
                raise DatasetError(f"{path}:{ln}: malformed camera line ({_NO_PYCOLMAP}): {line!r}") from None
            if model in _NUM_PARAMS and len(params) != _NUM_PARAMS[model]:
                raise DatasetError(f"{path}:{ln}: camera model {model} needs {_NUM_PARAMS[model]} parameters, "
                                   f"got {len(params)}")
            out[cid] = (model, w, h, params)
    return out


def read_images_text(path: str) -> list:
    out = []
    with open(path) as f:
        ln = 0
        while True:
            line = f.readline()
            ln += 1
            if not line:
                break
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            el = line.split()
            try:
                q = [float(x) for x in el[1:5]]
                t = [float(x) for x in el[5:8]]
                cid = int(el[8])
                name = " ".join(el[9:])
            except (IndexError, ValueError):
                raise DatasetError(f"{path}:{ln}: malformed image line ({_NO_PYCOLMAP}): {line!r}") from None
            if not name:
                raise DatasetError(f"{path}:{ln}: image line without a name: {line!r}")
            out.append((name, cid, _w2c(q, t)))
            f.readline()  # the POINTS2D line (may be empty)
            ln += 1
    return out


def _read(f, fmt: str):
    n = struct.calcsize("<" + fmt)
    b = f.read(n)
    if len(b) != n:
        raise EOFError
    return struct.unpack("<" + fmt, b)


def read_cameras_binary(path: str) -> dict:
    out = {}
    try:
        with open(path, "rb") as f:
            (n,) = _read(f, "Q")
            for _ in range(n):
                cid, mid, w, h = _read(f, "iiQQ")
                if mid not in _MODELS:
                    raise DatasetError(f"{path}: unknown camera model id {mid}")
                name, k = _MODELS[mid]
                out[cid] = (name, int(w), int(h), np.array(_read(f, "d" * k), dtype=np.float64))
    except EOFError:
        raise DatasetError(f"{path}: truncated COLMAP cameras file ({_NO_PYCOLMAP})") from None
    return out


def read_images_binary(path: str) -> list:
    out = []
    try:
        with open(path, "rb") as f:
            (n,) = _read(f, "Q")
            for _ in range(n):
                iid, qw, qx, qy, qz, tx, ty, tz, cid = _read(f, "idddddddi")
                name = b""
                while True:
                    ch = f.read(1)
                    if ch in (b"\x00", b""):
                        break
                    name += ch
                (npts,) = _read(f, "Q")
                f.seek(24 * npts, os.SEEK_CUR)  # (x, y, point3D_id) per observation
                out.append((name.decode("utf-8"), cid, _w2c((qw, qx, qy, qz), (tx, ty, tz))))
    except EOFError:
        raise DatasetError(f"{path}: truncated COLMAP images file ({_NO_PYCOLMAP})") from None
    return out


def _read_builtin(model_dir: str):
    def pick(stem):
        for ext in ("bin", "txt"):
            p = os.path.join(model_dir, f"{stem}.{ext}")
            if os.path.isfile(p):
                return p, ext
        raise MissingFileError(f"{os.path.join(model_dir, stem + '.bin')} (or .txt) not found ({_NO_PYCOLMAP})")

    pc, ec = pick("cameras")
    pi, ei = pick("images")
    cams = read_cameras_binary(pc) if ec == "bin" else read_cameras_text(pc)
    imgs = read_images_binary(pi) if ei == "bin" else read_images_text(pi)
    return cams, imgs


def _read_pycolmap(pycolmap, model_dir: str):
    try:
        rec = pycolmap.Reconstruction(model_dir)
    except Exception as e:
        raise DatasetError(f"{model_dir}: cannot read COLMAP model: {e}") from None
    cams = {}
    for cid, cam in rec.cameras.items():
        model = getattr(cam.model, "name", None) or str(getattr(cam, "model_name", cam.model))
        cams[cid] = (model.split(".")[-1], int(cam.width), int(cam.height), np.asarray(cam.params, dtype=np.float64))
    imgs = []
    for im in rec.images.values():
        cfw = getattr(im, "cam_from_world", None)
        if cfw is not None:
            if callable(cfw):  # pycolmap >= 3.12: a method
                cfw = cfw()
            m = np.asarray(cfw.matrix(), dtype=np.float64)
        else:  # pycolmap < 0.5
            m = np.concatenate([np.asarray(im.rotmat()), np.asarray(im.tvec).reshape(3, 1)], 1)
        w2c = np.eye(4)
        w2c[:3, :4] = m
        imgs.append((im.name, im.camera_id, w2c))
    return cams, imgs


def read_model(model_dir: str):
    """(cameras {id: (model, width, height, params)}, images [(name, camera_id, w2c [4,4])]) of a COLMAP
    model directory, via pycolmap when installed, else the built-in reader."""
    try:
        import pycolmap
    except ImportError:
        return _read_builtin(model_dir)
    return _read_pycolmap(pycolmap, model_dir)


# ----------------------------------------------------------------------------------------------
# intrinsics, distortion, poses


def _intrinsics(model: str, params, what: str, undistort: bool = False):
    """(K [3,3], distortion (model, coefficients) or None) of a COLMAP camera."""
    p = np.asarray(params, dtype=np.float64)
    if not np.all(np.isfinite(p)):
        raise DatasetError(f"{what}: camera parameters contain NaN or inf: {p}")
    dist = None
    if model in _DISTORTED:
        k = _DISTORTED[model]
        if np.any(np.abs(p[k:]) > 1e-9):
            if not undistort:
                raise DatasetError(f"{what}: distorted camera model {model}; set data.undistort=true to resample the "
                                   "images to a pinhole camera, or undistort first (colmap image_undistorter)")
            dist = (model, p[k:].copy())
        p = p[:k]
        model = "SIMPLE_PINHOLE" if k == 3 else "PINHOLE"
    if model == "SIMPLE_PINHOLE":
        f, cx, cy = p
        fx = fy = f
    elif model == "PINHOLE":
        fx, fy, cx, cy = p
    else:
        raise DatasetError(f"{what}: unsupported camera model {model} (supported: PINHOLE, SIMPLE_PINHOLE, and "
                           "SIMPLE_RADIAL / RADIAL / OPENCV / FULL_OPENCV with data.undistort=true); run colmap "
                           "image_undistorter first")
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64), dist


def distort_normalized(x: torch.Tensor, y: torch.Tensor, model: str, k):
    """COLMAP's distortion of normalised image coordinates (x, y) for ``model`` with coefficients ``k``."""
    k = [float(v) for v in k]
    r2 = x * x + y * y
    if model == "SIMPLE_RADIAL":
        rad = 1 + k[0] * r2
        return x * rad, y * rad
    if model == "RADIAL":
        rad = 1 + k[0] * r2 + k[1] * r2 * r2
        return x * rad, y * rad
    if model in ("OPENCV", "FULL_OPENCV"):
        k1, k2, p1, p2 = k[:4]
        if model == "FULL_OPENCV":
            k3, k4, k5, k6 = k[4:8]
            rad = (1 + k1 * r2 + k2 * r2 ** 2 + k3 * r2 ** 3) / (1 + k4 * r2 + k5 * r2 ** 2 + k6 * r2 ** 3)
        else:
            rad = 1 + k1 * r2 + k2 * r2 * r2
        xd = x * rad + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * rad + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return xd, yd
    raise DatasetError(f"distortion model {model} is not supported")


def undistort_images(images: torch.Tensor, K: torch.Tensor, dist) -> tuple[torch.Tensor, float]:
    """Resample images [N,H,W,C] (or [N,H,W]) taken with the distorted cameras ``(K [N,3,3], dist[i] =
    (model, coefficients) or None)`` to the pinhole cameras with the same ``K`` (module docstring).
    Returns (images, share of output pixels that sampled outside the input)."""
    squeeze = images.dim() == 3
    x = images[..., None] if squeeze else images
    N, H, W, C = x.shape
    out = x.clone()
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64) + 0.5, torch.arange(W, dtype=torch.float64) + 0.5,
                          indexing="ij")
    outside, total = 0, 0
    for i in range(N):
        if dist[i] is None:
            continue
        Ki = K[i].double()
        xn, yn = (u - Ki[0, 2]) / Ki[0, 0], (v - Ki[1, 2]) / Ki[1, 1]
        xd, yd = distort_normalized(xn, yn, *dist[i])
        ud, vd = xd * Ki[0, 0] + Ki[0, 2], yd * Ki[1, 1] + Ki[1, 2]
        grid = torch.stack([2 * ud / W - 1, 2 * vd / H - 1], -1)[None].float()  # align_corners=False: pixel edges
        src = x[i].permute(2, 0, 1)[None].float()
        out[i] = torch.nn.functional.grid_sample(src, grid, mode="bilinear", padding_mode="border",
                                                 align_corners=False)[0].permute(1, 2, 0).to(x.dtype)
        outside += int(((ud < 0) | (ud > W) | (vd < 0) | (vd > H)).sum())
        total += H * W
    return (out[..., 0] if squeeze else out), (outside / total if total else 0.0)


def undistort_splits(splits, dists) -> dict:
    """:func:`undistort_images` on the images and masks of every ``(views, indices)`` pair of ``splits``
    (in place; ``dists[indices[j]]`` is view j's distortion) -> the ``meta['undistort']`` record."""
    share = 0.0
    for views, ids in splits:
        if not ids:
            continue
        dl = [dists[i] for i in ids]
        views.images, s = undistort_images(views.images, views.cameras.K, dl)
        if views.masks is not None:
            views.masks, _ = undistort_images(views.masks, views.cameras.K, dl)
        share = max(share, s)
    return {"models": sorted({d[0] for d in dists if d is not None}), "outside_share": share}


def _c2w(w2c: np.ndarray, what: str) -> np.ndarray:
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


def _load_masks(paths, H: int, W: int) -> torch.Tensor:
    from .imageio import read_image

    ms = []
    for p in paths:
        m = torch.from_numpy(np.ascontiguousarray(read_image(p)[:, :, :3].mean(axis=2))).float()
        ms.append(m)
    m = torch.stack(ms)
    if m.shape[1:] != (H, W):
        m = downscale_images(m, (H, W))
    return m.clamp(0, 1)


# ----------------------------------------------------------------------------------------------
# loader


def load_colmap(data_cfg, path: Optional[str] = None, roi_radius: float = ROI_RADIUS, name: Optional[str] = None) -> Scene:
    """Load a COLMAP scene directory (``images/`` + ``sparse/0``) -> :class:`Scene` (module docstring)."""
    root = path or data_cfg.path
    if root is None:
        raise DatasetError("data.path: the COLMAP dataset directory is not set")
    if not os.path.isdir(root):
        raise MissingFileError(f"data.path: dataset directory not found: {root}")
    model_dir = _model_dir(root)
    cams, images = read_model(model_dir)
    img_dir = os.path.join(root, "images")
    if not os.path.isdir(img_dir):
        raise MissingFileError(f"image folder not found: {img_dir}")
    images = sorted(images, key=lambda im: im[0])
    if not images:
        raise DatasetError(f"empty split: no registered images in {model_dir}")
    undistort = bool(getattr(data_cfg, "undistort", False))
    # every image must share one size (Cameras hold one size)
    Ks, dists, c2ws, paths, names, sizes = [], [], [], [], [], set()
    for im_name, cid, w2c in images:
        what = f"{model_dir} (image {im_name})"
        if cid not in cams:
            raise DatasetError(f"{what}: camera id {cid} is not in the cameras file")
        model, w, h, params = cams[cid]
        K, dist = _intrinsics(model, params, what, undistort)
        Ks.append(K)
        dists.append(dist)
        c2ws.append(_c2w(w2c, what))
        paths.append(inside_root(img_dir, im_name, what, getattr(data_cfg, "allow_outside_paths", False)))
        names.append(os.path.splitext(os.path.basename(im_name))[0])
        sizes.add((int(w), int(h)))
    if len(sizes) != 1:
        raise DatasetError(f"{model_dir}: images have different sizes {sorted(sizes)}; one size per scene is supported")
    K, c2w = np.stack(Ks), np.stack(c2ws)
    mask_dir = None
    if data_cfg.use_masks:
        for cand in ("masks", "mask"):
            if os.path.isdir(os.path.join(root, cand)):
                mask_dir = os.path.join(root, cand)
                break
    im_names = [im[0] for im in images]
    mask_paths = [_mask_for(mask_dir, n) for n in im_names] if mask_dir else None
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
    split_ids = {"train": tr, "test": te if te else []}
    if any(d is not None for d in dists):
        meta["undistort"] = undistort_splits(((train, tr), (test, te)), dists)
    fg_dir = os.path.join(root, "fg_masks")
    if os.path.isdir(fg_dir):
        em = {}
        for split, views in (("train", train), ("test", test)):
            ids = split_ids[split]
            if not ids:
                em[split] = None
                continue
            m = _load_masks([_mask_for(fg_dir, im_names[i]) for i in ids], views.height, views.width)
            if any(dists[i] is not None for i in ids):
                m, _ = undistort_images(m, views.cameras.K, [dists[i] for i in ids])
            em[split] = m
        meta["eval_masks"] = em
    scene = finish_scene(name or os.path.basename(os.path.normpath(root)), train, test, bg, T, roi_radius, meta)
    gt = os.path.join(root, "gt_points.npy")
    if os.path.isfile(gt):
        Tt = torch.as_tensor(T, dtype=torch.float64)
        pts = torch.from_numpy(np.load(gt)).double().reshape(-1, 3)
        scene.gt_points = (pts @ Tt[:3, :3].T + Tt[:3, 3]).float()
        gn = os.path.join(root, "gt_normals.npy")
        if os.path.isfile(gn):
            nrm = torch.from_numpy(np.load(gn)).double().reshape(-1, 3) @ Tt[:3, :3].T
            scene.gt_normals = (nrm / nrm.norm(dim=-1, keepdim=True).clamp_min(1e-12)).float()
    return scene
