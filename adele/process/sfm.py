"""Structure from motion with COLMAP through pycolmap (the ``[colmap]`` extra), for ``adele-process``.

:func:`reconstruct`: SIFT features (one shared camera, ``camera_model``), matching (exhaustive, or
sequential for video frames), incremental mapping; the model with the most registered images is kept.
:func:`undistort`: COLMAP's image undistorter -> ``images/`` and ``sparse/`` with one PINHOLE camera,
what :mod:`adele.data.colmap` loads as it is; :func:`undistort_masks` applies the same resampling to mask
images (``pycolmap.undistort_image`` with the same options).

Feature options (``features``): ``affine`` (default) estimates affine-covariant SIFT frames with
domain-size pooling and matches with guided matching -- on 40 views (512 px, albedo detail 0.6) of the demo
solid on a sphere (~30 degrees between neighbours) it registered all 40 views where ``plain`` (COLMAP's
defaults) registered 10.

Sequential matching pairs each image with the next ``sequential_overlap`` ones (and quadratically farther
ones), without COLMAP's loop detection (it needs a vocabulary tree file): a video that comes back to its
start is not closed, and its ends drift (a 24-frame orbit of the demo solid: camera centres within 1.7 % of
the orbit radius, 0.8 % with exhaustive matching; tests/e2e/test_process.py).
"""

from __future__ import annotations

import os
import shutil
import time
from dataclasses import dataclass, field
from typing import Callable, Optional

import numpy as np
from adele.numfmt import decimals

CAMERA_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV")
MATCHERS = ("auto", "exhaustive", "sequential")
FEATURES = ("affine", "plain")
EXHAUSTIVE_MAX = 200  # matcher=auto: exhaustive matching up to this many images, else sequential


class SfmError(RuntimeError):
    """COLMAP could not reconstruct the images (or pycolmap is missing)."""


def require_pycolmap():
    """The pycolmap module; :class:`SfmError` with the install command when it is missing or too old."""
    try:
        import pycolmap
    except ImportError:
        raise SfmError("adele-process needs pycolmap: pip install 'adele[colmap]'") from None
    if not hasattr(pycolmap, "FeatureExtractionOptions"):
        raise SfmError(f"adele-process needs pycolmap >= 4.0 (found {getattr(pycolmap, '__version__', '?')}): "
                       "pip install -U 'adele[colmap]'")
    return pycolmap


@dataclass
class SfmOptions:
    camera_model: str = "SIMPLE_RADIAL"  # one camera shared by all images (CAMERA_MODELS)
    matcher: str = "auto"  # MATCHERS; auto = exhaustive up to EXHAUSTIVE_MAX images, else sequential
    features: str = "affine"  # FEATURES (module docstring)
    max_image_size: int = 3200  # SIFT runs on images downscaled to at most this side (COLMAP's default)
    sequential_overlap: int = 10  # sequential matching: each image with this many following ones
    verbose: bool = False  # COLMAP's own log on stderr
    log: Callable[[str], None] = field(default=print)


@dataclass
class SfmResult:
    """The kept reconstruction (``model_dir``: its distorted COLMAP model) and figures for ``process.json``."""

    model_dir: str
    registered: list  # image names, sorted
    unregistered: list
    num_models: int
    num_points3D: int
    mean_reprojection_error: float
    camera: dict  # model, width, height, params of the shared camera
    matcher: str
    times_s: dict


def _stage(opts: SfmOptions, name: str, times: dict):
    class _T:
        def __enter__(self):
            opts.log(f"adele-process: {name} ...")
            self.t = time.perf_counter()

        def __exit__(self, *exc):
            times[name] = decimals(time.perf_counter() - self.t, 2)
            if exc[0] is None:
                opts.log(f"adele-process: {name}: {times[name]:.1f} s")

    return _T()


def reconstruct(image_dir: str, names: list, work_dir: str, opts: SfmOptions) -> SfmResult:
    """COLMAP SfM of the images ``names`` (files in ``image_dir``) in ``work_dir`` (database + models).
    Raises :class:`SfmError` when no model registers at least 3 images."""
    pycolmap = require_pycolmap()
    pycolmap.logging.minloglevel = 0 if opts.verbose else 2
    os.makedirs(work_dir, exist_ok=True)
    db = os.path.join(work_dir, "database.db")
    times: dict = {}
    affine = opts.features == "affine"
    with _stage(opts, f"feature extraction ({len(names)} images, {opts.features} SIFT)", times):
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = opts.camera_model
        ex = pycolmap.FeatureExtractionOptions()
        ex.max_image_size = int(opts.max_image_size)
        ex.sift.estimate_affine_shape = affine
        ex.sift.domain_size_pooling = affine
        pycolmap.extract_features(db, image_dir, image_names=list(names), camera_mode=pycolmap.CameraMode.SINGLE,
                                  reader_options=reader, extraction_options=ex)
    matcher = opts.matcher
    if matcher == "auto":
        matcher = "exhaustive" if len(names) <= EXHAUSTIVE_MAX else "sequential"
    with _stage(opts, f"{matcher} matching", times):
        mo = pycolmap.FeatureMatchingOptions()
        mo.guided_matching = affine
        if matcher == "exhaustive":
            pycolmap.match_exhaustive(db, matching_options=mo)
        else:
            po = pycolmap.SequentialPairingOptions()
            po.overlap = int(opts.sequential_overlap)
            pycolmap.match_sequential(db, matching_options=mo, pairing_options=po)
    models_dir = os.path.join(work_dir, "models")
    os.makedirs(models_dir, exist_ok=True)
    with _stage(opts, "incremental mapping", times):
        bar, recs = _MappingBar(len(names)), {}
        try:
            mapping = pycolmap.IncrementalPipelineOptions()
            mapping.random_seed = 0  # fixed RANSAC draws (multi-threaded matching and BA still vary the model slightly)
            recs = pycolmap.incremental_mapping(db, image_dir, models_dir, mapping, next_image_callback=bar.step)
        finally:
            bar.close(max((r.num_reg_images() for r in recs.values()), default=0))
    recs = {k: r for k, r in recs.items() if r.num_reg_images() >= 3}
    if not recs:
        raise SfmError(f"COLMAP registered no model of 3 or more of the {len(names)} images in {image_dir}: the "
                       "photos need more overlap (neighbours ~10-30 degrees apart) and texture; rerun with --verbose "
                       "to see COLMAP's log")
    rec = max(recs.values(), key=lambda r: r.num_reg_images())
    model_dir = os.path.join(work_dir, "sparse", "0")
    os.makedirs(model_dir, exist_ok=True)
    rec.write(model_dir)
    reg = sorted(im.name for im in rec.images.values() if _registered(im))
    cam = next(iter(rec.cameras.values()))
    return SfmResult(
        model_dir=model_dir,
        registered=reg,
        unregistered=sorted(set(names) - set(reg)),
        num_models=len(recs),
        num_points3D=int(rec.num_points3D()),
        mean_reprojection_error=float(rec.compute_mean_reprojection_error()),
        camera={"model": cam.model_name, "width": int(cam.width), "height": int(cam.height),
                "params": [float(p) for p in np.asarray(cam.params)]},
        matcher=matcher,
        times_s=times,
    )


def _registered(im) -> bool:
    has_pose = getattr(im, "has_pose", None)
    return bool(has_pose() if callable(has_pose) else True)


class _MappingBar:
    """tqdm bar of registered images, advanced from COLMAP's next-image callback."""

    def __init__(self, total: int):
        from tqdm import tqdm

        self.bar = tqdm(total=total, desc="registered", unit="image")

    def step(self):
        if self.bar.n < self.bar.total:
            self.bar.update(1)

    def close(self, registered: Optional[int] = None):
        """``registered``: the final count (the callback does not fire for the initial pair's second image)."""
        if registered is not None:
            self.bar.n = registered
            self.bar.refresh()
        self.bar.close()


def undistort(model_dir: str, image_dir: str, out_dir: str) -> None:
    """COLMAP's undistorter: ``out_dir/images/`` (registered images resampled to the PINHOLE camera) and
    ``out_dir/sparse/`` (the model with that camera); its stereo scripts are removed."""
    pycolmap = require_pycolmap()
    pycolmap.undistort_images(out_dir, model_dir, image_dir, output_type="COLMAP")
    for f in os.listdir(out_dir):
        p = os.path.join(out_dir, f)
        if f.endswith(".sh"):
            os.remove(p)
        elif f == "stereo":
            shutil.rmtree(p)


def read_mask(path: str) -> np.ndarray:
    """A mask file -> uint8 [H,W] (mean of its colour channels, as :mod:`adele.data.colmap` reads masks)."""
    from ..data.imageio import read_image

    m = read_image(path)[:, :, :3].mean(axis=2)
    return np.rint(np.clip(m, 0, 1) * 255).astype(np.uint8)


def undistort_masks(model_dir: str, masks: dict, out_dir: str, progress: bool = True) -> None:
    """Resample the mask of every registered image (``masks``: image name -> mask file) exactly as
    :func:`undistort` resamples the images; written to ``out_dir/<image name>.png``."""
    from ..data.imageio import write_image

    pycolmap = require_pycolmap()
    rec = pycolmap.Reconstruction(model_dir)
    os.makedirs(out_dir, exist_ok=True)
    opt = pycolmap.UndistortCameraOptions()
    ims = sorted((im for im in rec.images.values() if _registered(im)), key=lambda im: im.name)
    if progress:
        from tqdm import tqdm

        ims = tqdm(ims, desc="masks", unit="mask")
    for im in ims:
        bmp = pycolmap.Bitmap.from_array(read_mask(masks[im.name]))
        out, _ = pycolmap.undistort_image(opt, bmp, rec.cameras[im.camera_id])
        arr = np.asarray(out.to_array())
        write_image(os.path.join(out_dir, im.name + ".png"), arr.reshape(arr.shape[0], arr.shape[1], -1)[:, :, :1])
