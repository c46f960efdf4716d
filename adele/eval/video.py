"""``adele-render``: an orbit video of a trained run, rendered with the Warp rasterizer.

    adele-render RUN_DIR [--orbit 120] [--out orbit.mp4] [--albedo] [--size WxH] [--fps 30]
                 [--crf 10] [--pix-fmt yuv444p|yuv420p] [--radius R] [--elevation DEG]
                 [--iteration N | --checkpoint PATH] [--device cpu]

Frames are the checkpoint's mesh (marching tets of its SDF, as ``adele-export``) drawn by the trainer's
renderer: neural shading with the surface sample (the ``psnr`` protocol of ``adele-eval``), or with
``--albedo`` the diffuse vertex albedo baked from the colour network (the ``psnr_albedo`` protocol).
The cameras circle the object (:mod:`adele.eval.orbit`: radius, elevation and up axis from the training
cameras; ``--radius`` / ``--elevation`` override them), with the training images' size and vertical
field of view unless ``--size WxH``.

The video is H.264 written by imageio-ffmpeg (the ``[video]`` extra). The defaults (``--crf 10``,
``--pix-fmt yuv444p``: no chroma subsampling) keep each frame within a few 8-bit levels of the direct
render; ``--pix-fmt yuv420p`` plays in more players (browsers, phones) at the cost of blurred colour
edges and needs an even width and height.
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Iterator, Optional

import numpy as np
import torch

VIDEO_EXTENSIONS = (".mp4", ".mkv", ".mov")
PIX_FMTS = ("yuv444p", "yuv420p")


def parse_size(text: str) -> tuple:
    """``"WxH"`` -> (W, H), both positive ints; ValueError naming the bad value otherwise."""
    parts = text.lower().split("x")
    try:
        w, h = (int(p) for p in parts)
    except ValueError:
        raise ValueError(f"--size: expected WxH (e.g. 640x480), got {text!r}") from None
    if w < 1 or h < 1:
        raise ValueError(f"--size: width and height must be positive, got {text!r}")
    return w, h


def to_uint8(rgb: torch.Tensor) -> np.ndarray:
    """[H,W,3] float in [0,1] -> [H,W,3] uint8 (rounded), on the host."""
    return (rgb.detach().clamp(0, 1) * 255.0 + 0.5).to(torch.uint8).cpu().numpy()


def orbit_frames(tr, cams, mesh=None, colors: Optional[torch.Tensor] = None) -> Iterator[np.ndarray]:
    """uint8 frames [H,W,3], one per camera of ``cams``: ``tr.render_views`` of ``mesh`` (default: the
    trainer's current mesh) neural-shaded, or with per-vertex ``colors`` [K,3] when given."""
    if mesh is None:
        mesh = tr.extract_mesh(grad=False)
    for k in range(len(cams)):
        out = tr.render_views(cams[k], mesh=mesh, n_samples=1, colors=colors)
        yield to_uint8(out["rgb"][0])


def write_video(path: str, frames, size: tuple, fps: float = 30.0, crf: int = 10, pix_fmt: str = "yuv444p") -> int:
    """Encode uint8 RGB ``frames`` ([H,W,3] each, ``size`` = (W, H)) as H.264 to ``path``; returns the
    number of frames. Raises ImportError without imageio-ffmpeg."""
    import imageio_ffmpeg

    w = imageio_ffmpeg.write_frames(path, size, fps=fps, codec="libx264", pix_fmt_in="rgb24", pix_fmt_out=pix_fmt,
                                    quality=None, macro_block_size=1, output_params=["-crf", str(int(crf))])
    w.send(None)  # start ffmpeg
    n = 0
    try:
        for f in frames:
            w.send(np.ascontiguousarray(f))
            n += 1
    finally:
        w.close()
    return n


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="adele-render", description="Render an orbit video of an adele run.")
    p.add_argument("run_dir", help="run directory (with config.yaml and checkpoints/)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--iteration", "-i", type=int, default=None, help="checkpoint iteration (default: latest)")
    g.add_argument("--checkpoint", default=None, help="explicit checkpoint file")
    p.add_argument("--orbit", type=int, default=120, metavar="N", help="number of frames on the orbit (default 120)")
    p.add_argument("--out", "-o", default=None, help="output video (.mp4/.mkv/.mov; default RUN_DIR/orbit.mp4)")
    p.add_argument("--albedo", action="store_true", help="diffuse vertex albedo instead of the trained shading")
    p.add_argument("--size", default=None, metavar="WxH", help="frame size (default: the training images')")
    p.add_argument("--fps", type=float, default=30.0)
    p.add_argument("--crf", type=int, default=10, help="x264 constant rate factor, 0 (lossless) to 51 (default 10)")
    p.add_argument("--pix-fmt", default="yuv444p", choices=PIX_FMTS, help="chroma format (default yuv444p)")
    p.add_argument("--radius", type=float, default=None, help="orbit radius (default: mean training camera distance)")
    p.add_argument("--elevation", type=float, default=None, metavar="DEG",
                   help="orbit elevation in degrees (default: mean of the training cameras)")
    p.add_argument("--device", default="cpu")
    a = p.parse_args(argv)

    def fail(msg: str) -> int:
        print(f"adele-render: error: {msg}", file=sys.stderr)
        return 2

    out = a.out or os.path.join(a.run_dir, "orbit.mp4")
    if os.path.splitext(out)[1].lower() not in VIDEO_EXTENSIONS:
        return fail(f"--out {out}: expected a {'/'.join(VIDEO_EXTENSIONS)} file")
    if a.orbit < 1:
        return fail(f"--orbit must be >= 1, got {a.orbit}")
    if not 0 <= a.crf <= 51:
        return fail(f"--crf must be in 0..51, got {a.crf}")
    if a.fps <= 0:
        return fail(f"--fps must be > 0, got {a.fps}")
    if a.radius is not None and a.radius <= 0:
        return fail(f"--radius must be > 0, got {a.radius}")
    try:
        size = parse_size(a.size) if a.size else None
    except ValueError as e:
        return fail(str(e))
    try:
        import imageio_ffmpeg  # noqa: F401
    except ImportError:
        return fail("writing video needs imageio-ffmpeg: pip install 'adele[video]'")

    from adele.eval.export import load_run

    try:
        cfg, scene, tr, ck = load_run(a.run_dir, a.checkpoint, a.iteration, a.device)
    except (FileNotFoundError, RuntimeError, ValueError) as e:
        return fail(str(e))
    from adele.eval.orbit import orbit_cameras

    cams = orbit_cameras(scene.train.cameras, a.orbit, *(size or (None, None)), radius=a.radius,
                         elevation_deg=a.elevation)
    if a.pix_fmt == "yuv420p" and (cams.width % 2 or cams.height % 2):
        return fail(f"--pix-fmt yuv420p needs an even width and height, got {cams.width}x{cams.height}")
    with torch.no_grad():
        mesh = tr.extract_mesh(grad=False)
        if mesh.num_faces == 0:
            print(f"adele-render: error: {ck}: the checkpoint's SDF gives an empty mesh", file=sys.stderr)
            return 1
        colors = None
        if a.albedo:
            from adele.eval.albedo import bake_albedo
            from adele.render.mesh import vertex_normals

            v = mesh.verts.detach()
            colors = bake_albedo(v, vertex_normals(v, mesh.faces), tr.fields.shade,
                                 n_dirs=cfg.eval.albedo_directions).clamp(0, 1)
        from tqdm import tqdm

        frames = tqdm(orbit_frames(tr, cams, mesh, colors), total=len(cams), desc="adele-render", unit="frame")
        os.makedirs(os.path.dirname(os.path.abspath(out)) or ".", exist_ok=True)
        tmp = f"{out}.tmp{os.path.splitext(out)[1]}"
        try:
            n = write_video(tmp, frames, (cams.width, cams.height), fps=a.fps, crf=a.crf, pix_fmt=a.pix_fmt)
            os.replace(tmp, out)
        finally:
            if os.path.exists(tmp):
                os.remove(tmp)
    print(f"adele-render: {ck} (iteration {tr.iteration}) -> {out}: {n} frames {cams.width}x{cams.height}, "
          f"{'albedo' if a.albedo else 'trained shading'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
