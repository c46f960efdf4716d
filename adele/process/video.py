"""Frames of a video for structure from motion (``adele-process video``).

Decoder: imageio-ffmpeg (the ``[video]`` extra: ``pip install 'adele[video]'``, which bundles an ffmpeg
binary), else OpenCV (``cv2``) when installed; without either, :class:`VideoError` says what to install.
Frames are chosen by :func:`select_frames` -- ``fps`` frames per second of video time, or ``count`` frames
spread evenly over the video -- and written as ``frame_00000.jpg``, ... (index = position in the video).
"""

from __future__ import annotations

import os
from typing import Optional

import numpy as np
from adele.numfmt import nearest_int


class VideoError(ValueError):
    """The video cannot be read (no decoder installed, unreadable file, no frames)."""


def decoder() -> str:
    """``"imageio-ffmpeg"`` or ``"opencv"``: the first video decoder that is installed."""
    try:
        import imageio_ffmpeg  # noqa: F401

        return "imageio-ffmpeg"
    except ImportError:
        pass
    try:
        import cv2  # noqa: F401

        return "opencv"
    except ImportError:
        pass
    raise VideoError("adele-process video needs a video decoder: pip install 'adele[video]' (imageio-ffmpeg), "
                     "or install OpenCV (opencv-python)")


def select_frames(n_frames: int, video_fps: float, fps: Optional[float] = None, count: Optional[int] = None) -> list:
    """Sorted frame indices in ``range(n_frames)``: every ``video_fps / fps``-th frame (``fps``), or ``count``
    frames evenly spaced from the first to the last (``count``; all when the video has fewer)."""
    if n_frames <= 0:
        return []
    if (fps is None) == (count is None):
        raise ValueError("select_frames: give exactly one of fps and count")
    if count is not None:
        if count <= 0:
            raise ValueError(f"count must be > 0, got {count}")
        return sorted({nearest_int(x) for x in np.linspace(0, n_frames - 1, min(count, n_frames))})
    if not fps > 0 or not video_fps > 0:
        raise ValueError(f"fps must be > 0 (video: {video_fps} fps), got {fps}")
    step = video_fps / fps
    return sorted({nearest_int(k * step) for k in range(int(np.floor((n_frames - 1) / step)) + 1)})


def _frames_ffmpeg(path: str):
    """(frame count, fps, (width, height)) and a generator of RGB uint8 frames [H,W,3], via imageio-ffmpeg."""
    import imageio_ffmpeg

    try:
        n, _ = imageio_ffmpeg.count_frames_and_secs(path)
        gen = imageio_ffmpeg.read_frames(path)
        meta = next(gen)
    except (OSError, RuntimeError, StopIteration) as e:
        raise VideoError(f"cannot read video {path}: {e}") from None
    w, h = meta["size"]

    def frames():
        for buf in gen:
            yield np.frombuffer(buf, np.uint8).reshape(h, w, 3)

    return int(n), float(meta.get("fps") or 0.0), (int(w), int(h)), frames()


def _frames_opencv(path: str):
    import cv2

    cap = cv2.VideoCapture(path)
    if not cap.isOpened():
        raise VideoError(f"cannot read video {path} (OpenCV)")
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    fps = float(cap.get(cv2.CAP_PROP_FPS))
    size = (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)))
    reader = [cap]  # the generator owns the capture: dropping it closes the file (OpenCV's destructor)
    del cap

    def frames():
        try:
            while True:
                ok, bgr = reader[0].read()
                if not ok:
                    return
                yield bgr[:, :, ::-1]
        finally:
            reader.clear()

    return n, fps, size, frames()


def extract_frames(path: str, out_dir: str, fps: Optional[float] = None, count: Optional[int] = None,
                   progress: bool = True) -> list:
    """Write the frames :func:`select_frames` picks from the video ``path`` into ``out_dir`` (created) as
    ``frame_<index>.jpg``; returns their file names. Raises :class:`VideoError` naming the file."""
    from ..data.imageio import write_image

    if not os.path.isfile(path):
        raise VideoError(f"video file not found: {path}")
    kind = decoder()
    n, vfps, _, frames = (_frames_ffmpeg if kind == "imageio-ffmpeg" else _frames_opencv)(path)
    if n <= 0:
        raise VideoError(f"video {path} has no frames")
    keep = set(select_frames(n, vfps, fps, count))
    os.makedirs(out_dir, exist_ok=True)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(keep), desc="frames", unit="frame")
    names = []
    for i, rgb in enumerate(frames):
        if i in keep:
            name = f"frame_{i:05d}.jpg"
            write_image(os.path.join(out_dir, name), np.ascontiguousarray(rgb))
            names.append(name)
            if bar is not None:
                bar.update(1)
        if len(names) == len(keep):
            break
    if bar is not None:
        bar.close()
    if not names:
        raise VideoError(f"no frame of {path} could be decoded")
    return names
