"""The one dataset type every loader returns (:class:`Scene`), and scene normalisation.

Conventions (docs/conventions.md): OpenCV cameras, ``c2w`` camera-to-world, ``K`` in pixels of the
stored images, pixel centres at +0.5, image row 0 at the top, SDF negative inside.

Normalisation (paper, App. A): the world is translated so the centre is the least-squares
intersection of all optical axes and scaled uniformly so the nearest camera is at distance 1; the
region of interest (tet grid, hash grid) is the ball of radius 0.6. When the dataset gives a
``scale_mat`` (NeuS/IDR format: it maps the object's bounding unit sphere to world coordinates) its
centre is used instead of the optical-axis intersection, and the scale is again chosen so the nearest
camera is at distance 1 (the object's unit sphere then has radius ``1 / d_min`` where ``d_min`` is
the nearest camera distance in unit-sphere coordinates, about 0.36 for DTU). The total similarity is
stored in :attr:`Scene.normalization` (``x_normalised = normalization @ x_original``, float64) so
meshes can be mapped back to dataset world coordinates for evaluation.
"""

from __future__ import annotations

import contextlib
import logging
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from .. import envvars
from ..cameras import Cameras
from .errors import DatasetError, MissingFileError
from .imageio import image_info, read_image
from ..numfmt import nearest_int

ROI_RADIUS = 0.6


@dataclass
class Views:
    """One split of a scene.

    images: [N,H,W,3] float32 in [0,1] on the CPU, composited on :attr:`Scene.background` when the
    source has alpha (or when masks are applied, see docs/datasets.md).
    masks: [N,H,W] float32 in [0,1] (object = 1), or None when the dataset has none.
    cameras: :class:`adele.cameras.Cameras`, OpenCV c2w in *normalised* world coordinates, K in
    pixels of ``images`` (docs/conventions.md).
    names: one name per view (file stem), for logs and output file names.
    """

    images: torch.Tensor
    masks: Optional[torch.Tensor]
    cameras: Cameras
    names: list

    def __len__(self) -> int:
        return int(self.images.shape[0])

    @property
    def height(self) -> int:
        return int(self.cameras.height)

    @property
    def width(self) -> int:
        return int(self.cameras.width)

    def subset(self, idx: Sequence[int]) -> "Views":
        """Views restricted to the given indices (in that order)."""
        idx = [int(i) for i in idx]
        return Views(
            self.images[idx],
            None if self.masks is None else self.masks[idx],
            self.cameras[idx],
            [self.names[i] for i in idx],
        )


def empty_views(width: int, height: int, near: float = 0.05, far: float = 10.0, with_masks: bool = False) -> Views:
    """A split with zero views (allowed for ``test`` only, when the config asks for no test views)."""
    return Views(
        torch.zeros(0, height, width, 3),
        torch.zeros(0, height, width) if with_masks else None,
        Cameras(torch.zeros(0, 4, 4), torch.zeros(0, 3, 3), width, height, near, far),
        [],
    )


@dataclass
class Scene:
    """A posed multi-view scene in normalised coordinates (see the module docstring).

    background: [3] float32 colour the RGBA images were composited on (``random`` background mode:
    white, with ``meta['background_mode'] == 'random'``; recomposite with
    ``img + (b - background) * (1 - mask)``, exact because compositing is linear).
    normalization: [4,4] float64 similarity, ``x_normalised = normalization @ x_original``.
    roi_radius: radius of the region of interest (ball at the origin), 0.6.
    gt_points / gt_normals: [P,3] float32 ground-truth surface samples in normalised coordinates
    (synthetic scenes), else None.
    meta: free-form (source paths, ``scale_mat`` for NeuS data, background mode, ...).
    """

    name: str
    train: Views
    test: Views
    background: torch.Tensor
    normalization: torch.Tensor
    roi_radius: float = ROI_RADIUS
    gt_points: Optional[torch.Tensor] = None
    gt_normals: Optional[torch.Tensor] = None
    meta: dict = field(default_factory=dict)

    @property
    def near(self) -> float:
        return float(self.train.cameras.near)

    @property
    def far(self) -> float:
        return float(self.train.cameras.far)

    def to_original(self, X: torch.Tensor) -> torch.Tensor:
        """Map normalised points [...,3] back to the dataset's original world coordinates (float64)."""
        inv = torch.linalg.inv(self.normalization)
        X = X.to(torch.float64)
        return X @ inv[:3, :3].T + inv[:3, 3]

    def summary(self) -> dict:
        """JSON-serialisable description (counts, sizes, normalisation) for logs and run directories."""

        def split(v: Views):
            return {
                "views": len(v),
                "width": v.width,
                "height": v.height,
                "masks": v.masks is not None,
                "names": list(v.names[:3]) + (["..."] if len(v.names) > 3 else []),
            }

        cams = self.train.cameras.centers.double().norm(dim=-1)
        return {
            "name": self.name,
            "train": split(self.train),
            "test": split(self.test),
            "background": [float(x) for x in self.background],
            "background_mode": self.meta.get("background_mode", "white"),
            "roi_radius": float(self.roi_radius),
            "camera_distance_min": float(cams.min()) if len(cams) else None,
            "camera_distance_max": float(cams.max()) if len(cams) else None,
            "near": self.near,
            "far": self.far,
            "normalization": self.normalization.tolist(),
            "gt_points": None if self.gt_points is None else int(self.gt_points.shape[0]),
            "source": self.meta.get("source"),
        }


@contextlib.contextmanager
def torch_threads(n: int = 1):
    """Temporarily set torch's intra-op thread count (many small CPU ops run far faster on one
    thread than on a pool oversubscribed by other processes)."""
    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


# --------------------------------------------------------------------------------------------
# validation helpers


def check_finite_matrix(M: np.ndarray, what: str) -> None:
    """Raise :class:`DatasetError` naming ``what`` if ``M`` has NaN/inf entries."""
    M = np.asarray(M)
    if not np.all(np.isfinite(M)):
        raise DatasetError(f"{what}: camera matrix contains NaN or inf values:\n{M}")


def check_rigid(c2w: np.ndarray, what: str, tol: float = 1e-2) -> None:
    """Raise if the [4,4] ``c2w`` is not finite, not rotation + translation, or lacks a [0,0,0,1] row."""
    c2w = np.asarray(c2w, dtype=np.float64)
    if c2w.shape != (4, 4):
        raise DatasetError(f"{what}: expected a 4x4 camera matrix, got shape {c2w.shape}")
    check_finite_matrix(c2w, what)
    R = c2w[:3, :3]
    err = np.abs(R.T @ R - np.eye(3)).max()
    if err > tol or np.linalg.det(R) < 0:
        raise DatasetError(f"{what}: camera rotation is not orthonormal/right-handed (|R^T R - I| = {err:.3g})")
    if np.abs(c2w[3] - np.array([0, 0, 0, 1])).max() > 1e-6:
        raise DatasetError(f"{what}: last row of the camera matrix must be [0, 0, 0, 1], got {c2w[3]}")


def orthonormalize(c2w: np.ndarray) -> np.ndarray:
    """Project the rotation part of [...,4,4] ``c2w`` to the nearest rotation (SVD), float64."""
    c2w = np.array(c2w, dtype=np.float64)
    U, _, Vt = np.linalg.svd(c2w[..., :3, :3])
    c2w[..., :3, :3] = U @ Vt
    return c2w


def check_intrinsics(K: np.ndarray, width: int, height: int, what: str) -> None:
    """Raise if ``K`` is not finite/positive or its principal point lies outside the image.

    A principal point outside the image almost always means the intrinsics belong to a different
    image resolution than the files on disk."""
    K = np.asarray(K, dtype=np.float64)
    check_finite_matrix(K, what)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if not (fx > 0 and fy > 0):
        raise DatasetError(f"{what}: focal lengths must be positive, got fx={fx:.4g}, fy={fy:.4g}")
    if not (0 < cx < width and 0 < cy < height):
        raise DatasetError(
            f"{what}: principal point ({cx:.1f}, {cy:.1f}) lies outside the {width}x{height} image: "
            "the intrinsics do not match the image size (wrong resolution or downscale?)"
        )


def select_views(n: int, k: Optional[int]) -> list:
    """``k`` indices spread evenly over ``range(n)`` (all when ``k`` is None or >= n)."""
    if k is None or k >= n:
        return list(range(n))
    if k <= 0:
        return []
    return sorted(set(nearest_int(x) for x in np.linspace(0, n - 1, k)))


# --------------------------------------------------------------------------------------------
# normalisation


def optical_axes_center(c2w: np.ndarray) -> np.ndarray:
    """Least-squares intersection of the optical axes (camera +z axes) of [N,4,4] OpenCV ``c2w``.

    Minimises sum_i |(I - d_i d_i^T)(x - o_i)|^2 -> float64 [3]. Raises when the axes are (nearly)
    parallel (forward-facing captures), where the intersection is undefined."""
    c2w = np.asarray(c2w, dtype=np.float64)
    o = c2w[:, :3, 3]
    d = c2w[:, :3, 2]
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    P = np.eye(3)[None] - d[:, :, None] * d[:, None, :]
    A = P.sum(0)
    b = (P @ o[:, :, None]).sum(0)[:, 0]
    if np.linalg.cond(A) > 1e8:
        raise DatasetError(
            "optical axes are (nearly) parallel: their intersection is undefined; set data.normalize=false"
        )
    return np.linalg.solve(A, b)


def similarity(scale: float, center: np.ndarray) -> np.ndarray:
    """[4,4] float64 T with T @ x = scale * (x - center)."""
    T = np.eye(4)
    T[:3, :3] *= scale
    T[:3, 3] = -scale * np.asarray(center, dtype=np.float64)
    return T


def similarity_scale(T: np.ndarray, what: str = "transform") -> float:
    """Uniform scale of a similarity [4,4]; raises if ``T`` is not a similarity (rotation * scale + t)."""
    A = np.asarray(T, dtype=np.float64)[:3, :3]
    s = np.cbrt(np.linalg.det(A))
    if not np.isfinite(s) or s <= 0 or np.abs(A.T @ A / s**2 - np.eye(3)).max() > 1e-4:
        raise DatasetError(f"{what}: expected a similarity transform (uniform scale + rotation), got\n{A}")
    return float(s)


def transform_c2w(T: np.ndarray, c2w: np.ndarray) -> np.ndarray:
    """Apply similarity ``T`` ([4,4]) to cameras [N,4,4]: centres move with T, axes rotate (stay unit)."""
    T = np.asarray(T, dtype=np.float64)
    s = similarity_scale(T)
    R_T = T[:3, :3] / s
    out = np.array(c2w, dtype=np.float64)
    out[:, :3, :3] = R_T[None] @ out[:, :3, :3]
    out[:, :3, 3] = out[:, :3, 3] @ T[:3, :3].T + T[:3, 3]
    return out


def normalization_transform(c2w_all: np.ndarray, scale_mat: Optional[np.ndarray] = None) -> np.ndarray:
    """The normalising similarity (module docstring) for cameras [N,4,4] in original coordinates.

    Without ``scale_mat``: centre = optical-axis intersection, scale = 1 / nearest camera distance.
    With ``scale_mat`` (unit sphere -> world): centre = the sphere's centre, scale so the nearest
    camera is at distance 1. Returns float64 [4,4], ``x_normalised = T @ x_original``."""
    c2w_all = np.asarray(c2w_all, dtype=np.float64)
    if scale_mat is not None:
        to_unit = np.linalg.inv(np.asarray(scale_mat, dtype=np.float64))
        similarity_scale(to_unit, "scale_mat")
        centres = c2w_all[:, :3, 3] @ to_unit[:3, :3].T + to_unit[:3, 3]
        d = np.linalg.norm(centres, axis=1).min()
        return similarity(1.0 / d, np.zeros(3)) @ to_unit
    c = optical_axes_center(c2w_all)
    d = np.linalg.norm(c2w_all[:, :3, 3] - c, axis=1).min()
    if d < 1e-9:
        raise DatasetError("a camera lies at the optical-axis intersection: cannot normalise the scene")
    return similarity(1.0 / d, c)


def near_far(c2w: np.ndarray, roi_radius: float) -> tuple[float, float]:
    """Clip planes covering the ROI ball from every camera: (near, far) in normalised units."""
    d = np.linalg.norm(np.asarray(c2w)[:, :3, 3], axis=1)
    near = max(0.01, 0.5 * float(d.min() - roi_radius))
    far = float(d.max() + roi_radius) * 1.5
    return near, far


# --------------------------------------------------------------------------------------------
# image helpers


def composite(rgba: torch.Tensor, background: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Straight-alpha RGBA [...,4] -> (rgb composited on ``background`` [3], alpha [...])."""
    a = rgba[..., 3:4]
    rgb = rgba[..., :3] * a + background.to(rgba.dtype) * (1 - a)
    return rgb, rgba[..., 3]


def downscale_images(x: torch.Tensor, out_hw: tuple[int, int]) -> torch.Tensor:
    """Area (box) filter resize of [N,H,W,C] or [N,H,W] float tensors to ``out_hw`` = (H', W').

    For integer factors this is the exact mean of each factor x factor block."""
    squeeze = x.ndim == 3
    t = x[..., None] if squeeze else x
    t = t.permute(0, 3, 1, 2)
    t = F.interpolate(t, size=out_hw, mode="area")
    t = t.permute(0, 2, 3, 1).contiguous()
    return t[..., 0] if squeeze else t


def scaled_size(width: int, height: int, downscale: float, what: str = "data.downscale") -> tuple[int, int]:
    """Image size after dividing by ``downscale`` (>= 1; 2 = half resolution), rounded to integers."""
    if not (downscale >= 1.0) or not np.isfinite(downscale):
        raise DatasetError(f"{what} must be >= 1 (2 = half resolution), got {downscale}")
    w, h = nearest_int(width / downscale), nearest_int(height / downscale)
    if w < 1 or h < 1:
        raise DatasetError(f"{what}={downscale} leaves no pixels of the {width}x{height} images")
    return w, h


def scale_intrinsics(K: np.ndarray, width: int, height: int, new_width: int, new_height: int) -> np.ndarray:
    """Intrinsics [...,3,3] for images resized from (W, H) to (W', H').

    With pixel-edge-anchored coordinates (conventions.md: pixel centre at +0.5, image spans [0, W]),
    u' = u W'/W and v' = v H'/H exactly, so rows 0 and 1 of K scale by those factors."""
    K = np.array(K, dtype=np.float64)
    K[..., 0, :] *= new_width / width
    K[..., 1, :] *= new_height / height
    return K


def background_color(mode: str) -> torch.Tensor:
    """[3] float32 compositing colour for ``data.background``: white, black, or random (-> white)."""
    mode = str(mode).lower()
    if mode in ("white", "random"):
        return torch.ones(3)
    if mode == "black":
        return torch.zeros(3)
    raise DatasetError(f"data.background: expected 'white', 'black' or 'random', got {mode!r}")


def make_views(
    images: torch.Tensor,
    masks: Optional[torch.Tensor],
    c2w: np.ndarray,
    K: np.ndarray,
    names: list,
    near: float,
    far: float,
) -> Views:
    """Assemble a :class:`Views` from float32 images [N,H,W,3], masks, float64 c2w [N,4,4] and K [N,3,3]."""
    n, h, w = images.shape[:3]
    cams = Cameras(
        torch.as_tensor(np.asarray(c2w), dtype=torch.float32).reshape(n, 4, 4).contiguous(),
        torch.as_tensor(np.asarray(K), dtype=torch.float32).reshape(n, 3, 3).contiguous(),
        int(w),
        int(h),
        float(near),
        float(far),
    )
    return Views(images.float().contiguous(), None if masks is None else masks.float().contiguous(), cams, list(names))


# --------------------------------------------------------------------------------------------
# shared split loader (used by every on-disk format)


@dataclass
class RawSplit:
    """A split as described by a dataset's camera file, before any pixel is decoded.

    image_paths / mask_paths: one file per view (mask_paths None: no mask files).
    c2w: [N,4,4] float64 OpenCV camera-to-world in the dataset's original world coordinates.
    K: [N,3,3] float64 intrinsics for the images *as stored on disk*, or None to derive them from
    the image size with ``K_from_size(width, height)`` (Blender: focal from the field of view).
    expected_size: (W, H) the camera file declares, checked against every image header.
    source: the camera file, named in error messages.
    """

    image_paths: list
    mask_paths: Optional[list]
    c2w: np.ndarray
    K: Optional[np.ndarray]
    names: list
    source: str
    expected_size: Optional[tuple] = None
    K_from_size: Optional[object] = None


def _to_rgb_alpha(img: np.ndarray, path: str):
    """[H,W,C] -> (rgb [H,W,3], alpha [H,W] or None) for C = 1 (grey), 2 (grey+A), 3, 4."""
    c = img.shape[2]
    if c == 1:
        return np.repeat(img, 3, axis=2), None
    if c == 2:
        return np.repeat(img[:, :, :1], 3, axis=2), img[:, :, 1]
    if c == 3:
        return img, None
    if c == 4:
        return img[:, :, :3], img[:, :, 3]
    raise DatasetError(f"image {path}: unsupported channel count {c} (expected 1-4)")


def probe_split(raw: RawSplit, use_masks: bool, split: str):
    """Validate a split from file headers only (no pixel decoding) -> (W, H, K [N,3,3] float64).

    Fails fast, naming the file, on: empty split, NaN/inf cameras, missing image or mask files,
    images whose size differs from each other or from the size the camera file declares, masks
    whose size differs from the images, intrinsics whose principal point is outside the image."""
    n = len(raw.image_paths)
    if n == 0:
        raise DatasetError(f"empty split: {split} has no views in {raw.source}")
    for i in range(n):
        check_finite_matrix(raw.c2w[i], f"{raw.source} ({split} view {raw.names[i]})")
    size = None
    for p in raw.image_paths:
        w, h, _ = image_info(p)
        if raw.expected_size is not None and (w, h) != tuple(raw.expected_size):
            raise DatasetError(
                f"image {p} is {w}x{h} but {raw.source} declares {raw.expected_size[0]}x{raw.expected_size[1]}"
            )
        if size is None:
            size = (w, h)
        elif (w, h) != size:
            raise DatasetError(f"image {p} is {w}x{h} but the other {split} images are {size[0]}x{size[1]}")
    W, H = size
    K = np.asarray(raw.K_from_size(W, H) if raw.K is None else raw.K, dtype=np.float64)
    if K.ndim == 2:
        K = np.repeat(K[None], n, axis=0)
    for i in range(n):
        check_intrinsics(K[i], W, H, f"{raw.source} ({split} view {raw.names[i]}, images {W}x{H})")
    if use_masks and raw.mask_paths is not None:
        for p in raw.mask_paths:
            w, h, _ = image_info(p)  # raises MissingFileError naming the mask
            if (w, h) != (W, H):
                raise DatasetError(f"mask {p} is {w}x{h} but the images are {W}x{H}")
    return W, H, K


def load_split(
    raw: RawSplit,
    T: np.ndarray,
    background: torch.Tensor,
    downscale: float,
    use_masks: bool,
    mask_images: bool,
    roi_radius: float,
    split: str,
) -> Views:
    """Decode and validate one split; returns :class:`Views` in normalised coordinates.

    :func:`probe_split` runs first, so a missing or mismatched file fails before anything is decoded
    (loaders also probe every split before decoding any). RGBA images are composited on
    ``background`` (straight alpha) and, when ``use_masks``, their alpha becomes the mask unless
    separate mask files are given. With ``mask_images`` the RGB images are also composited on
    ``background`` through the mask files (object-only supervision, NeuS format). Downscaling uses an
    area filter on the composited images and the masks, with intrinsics scaled consistently
    (:func:`scale_intrinsics`).
    """
    with torch_threads(1):
        return _load_split(raw, T, background, downscale, use_masks, mask_images, roi_radius, split)


def _decode_workers(n: int) -> int:
    """Threads decoding the images of a split: ``ADELE_DECODE_THREADS`` (default ``min(8, cpu count)``);
    OpenImageIO's decode and the torch / numpy ops below drop the GIL."""
    try:
        k = envvars.get("ADELE_DECODE_THREADS") or min(8, os.cpu_count() or 1)
    except ValueError as e:
        raise DatasetError(str(e)) from None
    return max(1, min(k, n))


def duplicate_views(raw: RawSplit) -> list:
    """[(i, j, why)] for views ``j`` that repeat an earlier view ``i`` of the split: the same image file,
    or the same camera (pose equal to 1e-9, so duplicated frames of a camera file show up)."""
    out, seen_path, seen_pose = [], {}, {}
    for j in range(len(raw.image_paths)):
        p = os.path.normcase(os.path.abspath(raw.image_paths[j]))
        key = np.around(np.asarray(raw.c2w[j], dtype=np.float64), 9).tobytes()
        if p in seen_path:
            out.append((seen_path[p], j, "the same image file"))
        elif key in seen_pose:
            out.append((seen_pose[key], j, "identical cameras"))
        seen_path.setdefault(p, j)
        seen_pose.setdefault(key, j)
    return out


def _warn_duplicates(raw: RawSplit, split: str) -> None:
    dup = duplicate_views(raw)
    if dup:
        pairs = ", ".join(f"{raw.names[i]} = {raw.names[j]} ({why})" for i, j, why in dup[:5])
        more = f" and {len(dup) - 5} more" if len(dup) > 5 else ""
        logging.getLogger("adele.data").warning(
            "%s: %d %s view(s) repeat another view: %s%s (duplicated frames?)", raw.source, len(dup), split,
            pairs, more)


def _load_split(raw, T, background, downscale, use_masks, mask_images, roi_radius, split) -> Views:
    W, H, K = probe_split(raw, use_masks, split)
    _warn_duplicates(raw, split)
    n = len(raw.image_paths)
    masks_files = raw.mask_paths if use_masks else None
    images = torch.empty(n, H, W, 3)
    masks = torch.empty(n, H, W) if use_masks else None

    def decode(i: int) -> bool:
        """Decode view ``i`` into ``images[i]`` (and ``masks[i]``); False when it has no mask source."""
        p = raw.image_paths[i]
        img = read_image(p)
        if not np.all(np.isfinite(img)):
            raise DatasetError(f"image {p} contains NaN or inf values")
        rgb, alpha = _to_rgb_alpha(img, p)
        rgb_t = torch.from_numpy(np.ascontiguousarray(rgb))
        if alpha is not None:
            a = torch.from_numpy(np.ascontiguousarray(alpha))[..., None]
            rgb_t = rgb_t * a + background * (1 - a)
        m = None
        if masks_files is not None:
            mimg = read_image(masks_files[i])
            m = torch.from_numpy(np.ascontiguousarray(mimg[:, :, :3].mean(axis=2)))
            if mask_images:
                rgb_t = rgb_t * m[..., None] + background * (1 - m[..., None])
        elif alpha is not None:
            m = torch.from_numpy(np.ascontiguousarray(alpha))
        images[i] = rgb_t.clamp(0, 1)
        if masks is not None and m is not None:
            masks[i] = m.clamp(0, 1)
        return m is not None

    # views decoded side by side, each into its own rows (the result does not depend on the thread count);
    # map() re-raises the error of the first failing view in view order
    k = _decode_workers(n)
    if k == 1:
        have = [decode(i) for i in range(n)]
    else:
        with ThreadPoolExecutor(max_workers=k, thread_name_prefix="adele-decode") as ex:
            have = list(ex.map(decode, range(n)))
    have_alpha = all(have)
    if masks is not None and not have_alpha:
        masks = None  # no mask source for (some) views: masks unavailable

    w2, h2 = scaled_size(W, H, downscale)
    if (w2, h2) != (W, H):
        images = downscale_images(images, (h2, w2))
        if masks is not None:
            masks = downscale_images(masks, (h2, w2))
        K = scale_intrinsics(K, W, H, w2, h2)
    c2w = transform_c2w(T, orthonormalize(raw.c2w))
    near, far = near_far(c2w, roi_radius)
    return make_views(images, masks, c2w, K, raw.names, near, far)


def finish_scene(
    name: str,
    train: Views,
    test: Views,
    background: torch.Tensor,
    T: np.ndarray,
    roi_radius: float,
    meta: dict,
) -> Scene:
    """Give both splits the same clip planes (covering all cameras) and assemble the :class:`Scene`."""
    c = torch.cat([train.cameras.c2w, test.cameras.c2w]).double().numpy()
    near, far = near_far(c, roi_radius)
    for v in (train, test):
        v.cameras.near, v.cameras.far = near, far
    return Scene(
        name=name,
        train=train,
        test=test,
        background=background.float(),
        normalization=torch.as_tensor(T, dtype=torch.float64),
        roi_radius=float(roi_radius),
        meta=meta,
    )


def load_train_test(rtr: RawSplit, rte, data_cfg, T, background, has_masks: bool, roi_radius: float):
    """Validate (probe sizes, downscale) and load the train split and the optional test split of a format
    whose masks are separate images (NeuS/IDR, COLMAP). Returns ``(train, test)``; ``test`` is an empty
    :class:`Views` of the train size when there is no test split."""
    W, H, _ = probe_split(rtr, data_cfg.use_masks, "train")
    scaled_size(W, H, data_cfg.downscale)
    if rte is not None:
        probe_split(rte, data_cfg.use_masks, "test")
    args = dict(T=T, background=background, downscale=data_cfg.downscale,
                use_masks=data_cfg.use_masks and has_masks, mask_images=True, roi_radius=roi_radius)
    train = load_split(rtr, split="train", **args)
    test = load_split(rte, split="test", **args) if rte is not None else empty_views(
        train.width, train.height, with_masks=train.masks is not None)
    return train, test
