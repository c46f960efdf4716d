"""Image file I/O through OpenImageIO, with errors that name the file.

Arrays are numpy float32 [H, W, C] in [0, 1] with **row 0 at the top** of the picture
(docs/conventions.md). Integer files are scaled by their maximum code value (255 for 8-bit,
65535 for 16-bit); float files (EXR, float TIFF) are returned as stored. Alpha is read as stored
(straight / non-premultiplied for PNG, as the PNG format defines).
"""

from __future__ import annotations

import os

import numpy as np

from .errors import DatasetError, MissingFileError

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".exr", ".tif", ".tiff", ".bmp", ".hdr", ".webp")


def _open(path: str):
    """Open ``path`` for reading with straight (unassociated) alpha, as stored in PNG."""
    oiio = _oiio()
    config = oiio.ImageSpec()
    config.attribute("oiio:UnassociatedAlpha", 1)  # OIIO would premultiply PNG alpha by default
    inp = oiio.ImageInput.open(path, config)
    if inp is None:
        raise DatasetError(f"cannot open image {path}: {oiio.geterror()}")
    return inp


def _oiio():
    try:
        import OpenImageIO as oiio
    except ImportError as e:  # pragma: no cover - a hard dependency
        raise DatasetError("OpenImageIO is not installed: pip install openimageio") from e
    return oiio


def is_image_file(path: str) -> bool:
    """True for file names with a known image extension (case-insensitive)."""
    return os.path.splitext(path)[1].lower() in IMAGE_EXTENSIONS


def image_info(path: str) -> tuple[int, int, int]:
    """(width, height, channels) from the file header only (no pixel decoding)."""
    if not os.path.isfile(path):
        raise MissingFileError(f"image file not found: {path}")
    inp = _open(path)
    try:
        spec = inp.spec()
        return int(spec.width), int(spec.height), int(spec.nchannels)
    finally:
        inp.close()


def read_image(path: str) -> np.ndarray:
    """Read an image file -> float32 [H, W, C] in [0, 1] (C = 1, 3 or 4 as stored)."""
    if not os.path.isfile(path):
        raise MissingFileError(f"image file not found: {path}")
    oiio = _oiio()
    inp = _open(path)
    try:
        spec = inp.spec()
        is_float = spec.format.basetype in (oiio.FLOAT, oiio.HALF, oiio.DOUBLE)
        if is_float:
            data = inp.read_image(oiio.FLOAT)
        else:
            # read in the native integer type and scale ourselves: exact for 8 and 16 bit
            data = inp.read_image(oiio.UINT16 if spec.format.size() > 1 else oiio.UINT8)
        if data is None:
            raise DatasetError(f"cannot decode image {path}: {inp.geterror()}")
    finally:
        inp.close()
    arr = np.asarray(data)
    if arr.ndim == 2:
        arr = arr[:, :, None]
    if arr.dtype == np.uint8:
        arr = arr.astype(np.float32) / 255.0
    elif arr.dtype == np.uint16:
        arr = arr.astype(np.float32) / 65535.0
    else:
        arr = arr.astype(np.float32)
    if arr.shape[0] != spec.height or arr.shape[1] != spec.width:
        raise DatasetError(f"image {path}: decoded shape {arr.shape} does not match header {spec.width}x{spec.height}")
    return np.ascontiguousarray(arr)


def write_image(path: str, img, bits: int = 8, png_compression: int | None = None) -> None:
    """Write float [H, W, C] (C = 1, 3, 4; values clipped to [0, 1]) as an integer image file; a
    uint8 array with ``bits=8`` is written as it is.

    ``bits`` 8 or 16 (16-bit needs a format that supports it, e.g. PNG/TIFF). RGBA is written with
    straight (non-premultiplied) alpha, as PNG defines. ``png_compression`` 0-9: zlib level of a PNG
    (None: OpenImageIO's default, 6; 1 writes large images ~30% faster, ~20% bigger). The file is
    written atomically (temp + rename).
    """
    oiio = _oiio()
    raw8 = bits == 8 and isinstance(img, np.ndarray) and img.dtype == np.uint8
    arr = img if raw8 else np.asarray(img, dtype=np.float32)
    if arr.ndim == 2:
        arr = arr[:, :, None]
    if arr.ndim != 3 or arr.shape[2] not in (1, 2, 3, 4):
        raise ValueError(f"write_image {path}: expected [H,W,C] with C in 1..4, got shape {arr.shape}")
    if raw8:
        q = arr
        fmt = oiio.UINT8
    elif bits == 8:
        q = np.rint(np.clip(arr, 0, 1) * 255.0).astype(np.uint8)
        fmt = oiio.UINT8
    elif bits == 16:
        q = np.rint(np.clip(arr, 0, 1) * 65535.0).astype(np.uint16)
        fmt = oiio.UINT16
    else:
        raise ValueError(f"write_image {path}: bits must be 8 or 16, got {bits}")
    h, w, c = q.shape
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    root, ext = os.path.splitext(path)
    tmp = f"{root}.tmp{os.getpid()}{ext}"
    out = oiio.ImageOutput.create(tmp)
    if out is None:
        raise DatasetError(f"cannot create image writer for {path}: {oiio.geterror()}")
    spec = oiio.ImageSpec(w, h, c, fmt)
    if png_compression is not None:
        if not 0 <= int(png_compression) <= 9:
            raise ValueError(f"write_image {path}: png_compression must be 0..9, got {png_compression}")
        spec.attribute("png:compressionLevel", int(png_compression))
    if c == 4:
        spec.alpha_channel = 3
        # tell OIIO the pixels are straight alpha, so the PNG writer does not un-premultiply them
        spec.attribute("oiio:UnassociatedAlpha", 1)
    try:
        if not out.open(tmp, spec):
            raise DatasetError(f"cannot open {path} for writing: {out.geterror()}")
        if not out.write_image(np.ascontiguousarray(q)):
            raise DatasetError(f"cannot write image {path}: {out.geterror()}")
    finally:
        out.close()
    os.replace(tmp, path)
