"""``adele-process``: your own photos (or a video) -> a scene folder that ``adele-train`` reads.

    adele-process images PHOTO_DIR --out SCENE [--masks MASK_DIR] [options]
    adele-process video VIDEO --out SCENE [--fps F | --frames N] [options]
    adele-train --config SCENE/scene.yaml --device cuda

COLMAP through pycolmap (``pip install 'adele[colmap]'``; video also needs ``'adele[video]'`` or OpenCV):
SIFT features with one camera shared by all images, matching (exhaustive for up to 200 images, sequential
for video frames or more images), incremental mapping, undistortion to a pinhole camera
(:mod:`adele.process.sfm`). Masks (``--masks``, images only): one file per photo, named like it
(``<photo name>.png`` or ``<photo stem>.<ext>``, 1 = object), resampled with the photos.

SCENE (the ``colmap`` format of :mod:`adele.data.colmap`)::

    images/          the registered photos, undistorted (one PINHOLE camera)
    sparse/          COLMAP model of them (cameras.bin, images.bin, points3D.bin, ...)
    masks/           <photo name>.png, undistorted likewise (with --masks)
    colmap/sparse/0  the model as estimated, before undistortion
    scene.yaml       base: a packaged config (--base), data.format: colmap, data.path: SCENE (absolute)
    process.json     command, pycolmap version, registered / unregistered photos, camera, timings

Input is validated before anything is written (exit status 2, message naming the file); the scene is
assembled in a temporary sibling of SCENE and renamed into place, so a failed run leaves nothing.
Exit status: 0 done, 1 COLMAP could not reconstruct, 2 bad input.
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import shutil
import sys
import tempfile
import time
from typing import Optional

from .. import __version__
from ..config import ConfigError, resolve_config_path
from ..data.imageio import is_image_file
from . import sfm
from ..numfmt import decimals

# image files COLMAP's reader decodes (EXR / HDR are refused: SfM wants 8-bit photos)
PHOTO_EXTENSIONS = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp")
MARKER = "process.json"  # an adele-process scene folder; --force deletes only such folders


class InputError(ValueError):
    """Bad command-line input; the message names the file or option."""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="adele-process", description="Photos or a video -> an adele scene "
                                "(COLMAP through pycolmap), trained with adele-train --config SCENE/scene.yaml.")
    sub = p.add_subparsers(dest="mode", required=True)

    def common(q):
        q.add_argument("--out", "-o", required=True, help="scene folder to write (must not exist, or --force)")
        q.add_argument("--force", action="store_true", help="replace an existing adele-process scene folder --out")
        q.add_argument("--camera-model", default="SIMPLE_RADIAL", choices=sfm.CAMERA_MODELS,
                       help="COLMAP camera model shared by all images (default SIMPLE_RADIAL)")
        q.add_argument("--matcher", default="auto", choices=sfm.MATCHERS,
                       help=f"auto: exhaustive up to {sfm.EXHAUSTIVE_MAX} images, else sequential (video: sequential)")
        q.add_argument("--features", default="affine", choices=sfm.FEATURES,
                       help="affine: affine-covariant SIFT + guided matching (wide baselines; default); plain: faster")
        q.add_argument("--max-image-size", type=int, default=3200, help="SIFT on images downscaled to this side")
        q.add_argument("--base", default="dtu", help="packaged config (or YAML file) scene.yaml inherits "
                       "(default dtu: paper settings on a GPU; dtu24_cpu for a short CPU run)")
        q.add_argument("--max-side", type=int, default=1600,
                       help="scene.yaml sets data.downscale so that training images are at most this many "
                       "pixels on the longer side (0: full size)")
        q.add_argument("--verbose", "-v", action="store_true", help="show COLMAP's log")

    q = sub.add_parser("images", help="a folder of photos")
    q.add_argument("input", metavar="PHOTO_DIR")
    q.add_argument("--masks", metavar="MASK_DIR", help="object masks, one per photo, named like it")
    common(q)
    q = sub.add_parser("video", help="a video file")
    q.add_argument("input", metavar="VIDEO")
    g = q.add_mutually_exclusive_group()
    g.add_argument("--fps", type=float, help="frames per second of video to keep")
    g.add_argument("--frames", type=int, help="number of frames to keep, evenly spaced (default 150)")
    common(q)
    return p


def list_photos(d: str) -> list:
    """Sorted photo file names in folder ``d`` (hidden files and non-images ignored); :class:`InputError`
    for an image format COLMAP does not read, or fewer than 3 photos."""
    if not os.path.isdir(d):
        raise InputError(f"photo folder not found: {d}")
    names = sorted(f for f in os.listdir(d) if not f.startswith(".") and is_image_file(f))
    bad = [f for f in names if os.path.splitext(f)[1].lower() not in PHOTO_EXTENSIONS]
    if bad:
        raise InputError(f"{os.path.join(d, bad[0])}: {os.path.splitext(bad[0])[1]} photos are not supported "
                         f"(use {', '.join(PHOTO_EXTENSIONS)})")
    if len(names) < 3:
        raise InputError(f"{d}: {len(names)} photos found; structure from motion needs at least 3 (ideally 30+)")
    return names


def check_sizes(d: str, names: list) -> tuple[int, int]:
    """The one (width, height) of all photos (from the file headers); :class:`InputError` naming the first
    photo of another size (one camera is shared by all photos)."""
    from ..data.imageio import image_info

    size = None
    for n in names:
        w, h, _ = image_info(os.path.join(d, n))
        if size is None:
            size = (w, h)
        elif (w, h) != size:
            raise InputError(f"{os.path.join(d, n)} is {w}x{h} but {os.path.join(d, names[0])} is "
                             f"{size[0]}x{size[1]}: all photos must have one size (one camera)")
    return size


def match_masks(mask_dir: str, names: list, size: tuple) -> dict:
    """{photo name: mask file} (``<name>.png`` or ``<stem>.<ext>``, as :mod:`adele.data.colmap` matches them)."""
    from ..data.colmap import _mask_for
    from ..data.imageio import image_info
    from ..data.errors import MissingFileError

    if not os.path.isdir(mask_dir):
        raise InputError(f"mask folder not found: {mask_dir}")
    out = {}
    for n in names:
        try:
            out[n] = _mask_for(mask_dir, n)
        except MissingFileError as e:
            raise InputError(str(e)) from None
        w, h, _ = image_info(out[n])
        if (w, h) != tuple(size):
            raise InputError(f"mask {out[n]} is {w}x{h} but the photos are {size[0]}x{size[1]}")
    return out


def check_out(out: str, force: bool) -> None:
    if os.path.exists(out) and not os.path.isdir(out):
        raise InputError(f"--out {out} exists and is not a folder")
    if os.path.isdir(out) and os.listdir(out):
        if not force:
            raise InputError(f"--out {out} already exists; pass --force to replace it or choose another folder")
        if not os.path.isfile(os.path.join(out, MARKER)):
            raise InputError(f"--force: {out} is not an adele-process scene (no {MARKER}); refusing to delete it")


def downscale_for(size: tuple, max_side: int) -> Optional[float]:
    """data.downscale bringing the longer side of ``size`` to at most ``max_side`` (None: not needed)."""
    side = max(size)
    if max_side <= 0 or side <= max_side:
        return None
    return math.ceil(100 * side / max_side) / 100


def scene_yaml(base: str, name: str, path: str, masks: bool, downscale: Optional[float], header: str) -> str:
    """The ``scene.yaml`` text: ``base`` + the colmap data section for the scene folder ``path``."""
    lines = [f"# {header}", f"#   adele-train --config {os.path.join(path, 'scene.yaml')} --device cuda",
             f"base: {json.dumps(base)}", f"name: {json.dumps(name)}", "data:", "  format: colmap",
             f"  path: {json.dumps(path)}  # absolute: move the folder and pass data.path=NEW", f"  use_masks: {str(masks).lower()}",
             "  test_every: 8  # every 8th photo held out for test PSNR (0: all train)"]
    if downscale:
        lines.append(f"  downscale: {downscale}  # adele-process --max-side")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)

    def fail(msg: str, code: int = 2) -> int:
        print(f"adele-process: error: {msg}", file=sys.stderr)
        return code

    t0 = time.perf_counter()
    out = os.path.abspath(args.out)
    # 1. validate everything before writing anything
    try:
        base = args.base
        resolve_config_path(base)  # a packaged name stays a name in scene.yaml; a file becomes absolute
        if os.path.isfile(base):
            base = os.path.abspath(base)
        check_out(out, args.force)
        masks = names = photo_dir = None
        if args.mode == "images":
            photo_dir = os.path.abspath(args.input)
            names = list_photos(photo_dir)
            size = check_sizes(photo_dir, names)
            if args.masks:
                masks = match_masks(os.path.abspath(args.masks), names, size)
        else:
            from .video import VideoError, decoder

            if not os.path.isfile(args.input):
                raise InputError(f"video file not found: {args.input}")
            try:
                decoder()
            except VideoError as e:
                raise InputError(str(e)) from None
            if args.fps is not None and not args.fps > 0:
                raise InputError(f"--fps must be > 0, got {args.fps}")
            if args.frames is not None and args.frames < 3:
                raise InputError(f"--frames must be >= 3, got {args.frames}")
        pycolmap = sfm.require_pycolmap()
    except sfm.SfmError as e:
        return fail(str(e))
    except (InputError, ConfigError) as e:
        return fail(str(e))

    # 2. work in a temporary sibling of --out, renamed into place at the end
    parent = os.path.dirname(out)
    os.makedirs(parent, exist_ok=True)
    stage = tempfile.mkdtemp(prefix=f".{os.path.basename(out)}.tmp-", dir=parent)
    try:
        code = _process(args, argv, pycolmap, stage, out, base, masks, names, photo_dir, t0)
        if code != 0:
            return code
        if os.path.isdir(out):  # empty, or an adele-process scene with --force (check_out)
            shutil.rmtree(out)
        os.rename(stage, out)
    except sfm.SfmError as e:
        return fail(str(e), 1)
    except KeyboardInterrupt:
        return fail("interrupted; nothing written", 130)
    finally:
        if os.path.isdir(stage):
            shutil.rmtree(stage, ignore_errors=True)
    print(f"adele-process: scene written to {out} ({time.perf_counter() - t0:.0f} s); train it with\n"
          f"  adele-train --config {os.path.join(out, 'scene.yaml')} --device cuda")
    return 0


def _process(args, argv, pycolmap, stage, out, base, masks, names, photo_dir, t0) -> int:
    """Run SfM and write the scene into ``stage`` (main's docstring); 2 when the video gives too few frames."""
    work = os.path.join(stage, "colmap")
    if args.mode == "video":
        from .video import VideoError, extract_frames

        photo_dir = os.path.join(stage, "frames")
        count = None if args.fps else (args.frames or 150)
        try:
            names = extract_frames(args.input, photo_dir, fps=args.fps, count=count)
        except VideoError as e:
            print(f"adele-process: error: {e}", file=sys.stderr)
            return 2
        if len(names) < 3:
            print(f"adele-process: error: {args.input}: only {len(names)} frames selected; need 3 or more",
                  file=sys.stderr)
            return 2
    matcher = args.matcher if args.matcher != "auto" or args.mode == "images" else "sequential"
    opts = sfm.SfmOptions(camera_model=args.camera_model, matcher=matcher, features=args.features,
                          max_image_size=args.max_image_size, verbose=args.verbose)
    res = sfm.reconstruct(photo_dir, names, work, opts)
    n, k = len(names), len(res.registered)
    print(f"adele-process: {k} of {n} images registered ({res.num_points3D} points, mean reprojection error "
          f"{res.mean_reprojection_error:.2f} px, camera {res.camera['model']} {res.camera['params']})")
    if res.unregistered:
        print(f"adele-process: not registered (left out of the scene): {', '.join(res.unregistered[:10])}"
              + (" ..." if len(res.unregistered) > 10 else ""))
    t = time.perf_counter()
    sfm.undistort(res.model_dir, photo_dir, stage)
    if masks is not None:
        sfm.undistort_masks(res.model_dir, masks, os.path.join(stage, "masks"))
    res.times_s["undistortion"] = decimals(time.perf_counter() - t, 2)
    # keep the estimated model, drop the feature database (large) and extracted video frames
    os.remove(os.path.join(work, "database.db"))
    shutil.rmtree(os.path.join(work, "models"), ignore_errors=True)
    if args.mode == "video":
        shutil.rmtree(photo_dir)
    und = pycolmap.Reconstruction(os.path.join(stage, "sparse"))
    cam = next(iter(und.cameras.values()))
    downscale = downscale_for((int(cam.width), int(cam.height)), args.max_side)
    header = f"adele-process {args.mode} {os.path.abspath(args.input)}: {k} of {n} images registered"
    with open(os.path.join(stage, "scene.yaml"), "w") as f:
        f.write(scene_yaml(base, os.path.basename(out), out, masks is not None, downscale, header))
    info = {
        "argv": argv,
        "mode": args.mode,
        "input": os.path.abspath(args.input),
        "adele_version": __version__,
        "pycolmap_version": getattr(pycolmap, "__version__", None),
        "time": datetime.datetime.now().isoformat(timespec="seconds"),
        "images": n,
        "registered": res.registered,
        "unregistered": res.unregistered,
        "models": res.num_models,
        "points3D": res.num_points3D,
        "mean_reprojection_error_px": res.mean_reprojection_error,
        "camera_estimated": res.camera,
        "camera_undistorted": {"model": cam.model_name, "width": int(cam.width), "height": int(cam.height),
                               "params": [float(p) for p in cam.params]},
        "matcher": res.matcher,
        "features": args.features,
        "masks": masks is not None,
        "times_s": {**res.times_s, "total": decimals(time.perf_counter() - t0, 2)},
    }
    with open(os.path.join(stage, MARKER), "w") as f:
        json.dump(info, f, indent=1)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
