"""Preview images and training curves.

- :func:`preview_grid` -> float32 [rows*H, 5*W, 3] image: GT | render | normals | depth | mask per row
  (row 0 = image top, docs/conventions.md); normals are world-space unit vectors mapped n*0.5+0.5,
  depth is normalised per row (near = bright), mask is grey. :func:`preview_grid_u8`: the same as
  uint8 on the render's device (torch ops: the GPU builds it), optionally under a strip of
  :data:`LABEL_HEIGHT` rows naming the panels (:func:`label_strip`; the trainer's previews have it).
- :func:`write_png` writes an [H,W,3] float image in [0,1] or a uint8 image as 8-bit PNG
  (adele.data.imageio / OpenImageIO, else Pillow); :class:`BackgroundWriter` runs such writes on a
  worker thread.
- :func:`plot_curves` writes ``curves.png`` (loss, train and test PSNR, point and triangle counts over
  iterations) with matplotlib.
"""

from __future__ import annotations

import logging
import os
import time
from concurrent.futures import ThreadPoolExecutor

from functools import lru_cache
from typing import Optional, Sequence

import numpy as np
import torch

PANEL_LABELS = ("GT", "render", "normals", "depth", "mask")  # the panels of a preview row, left to right
LABEL_HEIGHT = 16  # rows of the label strip above a labelled preview grid


def _np(x):
    if isinstance(x, torch.Tensor):
        return x.detach().to("cpu", torch.float32).numpy()
    return np.asarray(x, dtype=np.float32)


def write_png(path: str, img, compression: int | None = None) -> None:
    """Write ``img`` [H,W,3] or [H,W] to ``path`` as an 8-bit PNG, atomically: float in [0,1]
    (numpy or torch), or uint8 as it is (e.g. :func:`preview_grid_u8`). ``compression``: zlib level
    0-9 (None: the writer's default)."""
    if isinstance(img, torch.Tensor):
        img = img.detach().cpu().numpy() if img.dtype == torch.uint8 else _np(img)
    if isinstance(img, np.ndarray) and img.dtype == np.uint8:
        a8 = img
    else:
        a8 = (np.clip(_np(img), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    if a8.ndim == 2:
        a8 = a8[..., None].repeat(3, -1)
    a8 = np.ascontiguousarray(a8)
    try:
        import OpenImageIO  # noqa: F401
    except ImportError:  # Pillow below (e.g. a GPU machine with only the training dependencies)
        pass
    else:
        from adele.data import imageio as aio

        aio.write_image(path, a8, png_compression=compression)
        return
    from PIL import Image

    os.makedirs(os.path.dirname(os.path.abspath(path)) or ".", exist_ok=True)
    tmp = path + ".tmp.png"
    Image.fromarray(a8).save(tmp, format="PNG", compress_level=6 if compression is None else int(compression))
    os.replace(tmp, path)


def _grid(gt, render: dict, max_rows: int) -> torch.Tensor:
    """float32 [rows*H, 5*W, 3] in [0,1] on the render's device (see :func:`preview_grid`)."""
    ref = next((v for v in render.values() if isinstance(v, torch.Tensor)), None)
    dev = ref.device if ref is not None else torch.device("cpu")
    gt = torch.as_tensor(gt).to(dev, torch.float32)
    B, H, W, _ = gt.shape
    k = min(B, max_rows)
    gt = gt[:k]

    def panel(key, shape):
        v = render.get(key)
        return None if v is None else torch.as_tensor(v)[:k].to(dev, torch.float32).reshape(shape)

    zeros = torch.zeros(k, H, W, 3, device=dev)
    rgb = panel("rgb", (k, H, W, 3))
    rgb = zeros if rgb is None else rgb
    mask = panel("mask", (k, H, W))
    mask = torch.ones(k, H, W, device=dev) if mask is None else mask
    m = mask > 0.5
    nrm = panel("normal", (k, H, W, 3))
    nrm = zeros if nrm is None else (nrm * 0.5 + 0.5) * m[..., None]
    depth = panel("depth", (k, H, W))
    if depth is None:
        dep = zeros
    else:  # per row: near = bright, over the covered pixels
        inf = torch.tensor(float("inf"), device=dev)
        lo = torch.where(m, depth, inf).amin((1, 2), keepdim=True)
        hi = torch.where(m, depth, -inf).amax((1, 2), keepdim=True)
        v = 1.0 - (depth - lo) / (hi - lo).clamp_min(1e-8)
        v = torch.where(m, (0.15 + 0.85 * v).clamp(0, 1), torch.zeros((), device=dev))
        dep = v[..., None].expand(k, H, W, 3)
    msk = mask[..., None].expand(k, H, W, 3)
    return torch.cat([gt, rgb, nrm, dep, msk], 2).reshape(k * H, 5 * W, 3).clamp(0, 1)


def preview_grid(gt, render: dict, max_rows: int = 4) -> np.ndarray:
    """Stack rows of GT | render | normals | depth | mask: float32 numpy [rows*H, 5*W, 3] in [0,1].

    ``gt`` [B,H,W,3]; ``render`` with ``rgb`` [B,H,W,3], optional ``normal`` [B,H,W,3], ``depth`` [B,H,W],
    ``mask`` [B,H,W] (missing panels are black, a missing mask is all ones)."""
    return _grid(gt, render, max_rows).cpu().numpy()


def preview_grid_u8(gt, render: dict, max_rows: int = 4, labels: Optional[Sequence[str]] = None) -> torch.Tensor:
    """:func:`preview_grid` quantised to uint8 (the nearest integer to ``255 x``) on the render's device (a GPU does the
    per-pixel work; the host gets a quarter of the float bytes), for :func:`write_png`. ``labels`` (e.g.
    :data:`PANEL_LABELS`): one name per panel, drawn in a :func:`label_strip` above the grid
    ([LABEL_HEIGHT + rows*H, 5*W, 3])."""
    g = (_grid(gt, render, max_rows) * 255.0 + 0.5).to(torch.uint8)
    if labels is None:
        return g
    strip = torch.tensor(label_strip(g.shape[1] // len(labels), tuple(labels)), device=g.device)
    return torch.cat([strip, g], 0)


@lru_cache(maxsize=16)
def label_strip(panel_width: int, labels: tuple = PANEL_LABELS, height: int = LABEL_HEIGHT) -> np.ndarray:
    """uint8 [height, len(labels) * panel_width, 3]: dark grey with each label in white, centred over its
    panel and clipped to it (Pillow's default font)."""
    from PIL import Image, ImageDraw, ImageFont

    try:
        font = ImageFont.load_default(size=height - 4)
    except TypeError:  # Pillow < 10.1: the fixed bitmap font
        font = ImageFont.load_default()
    strip = np.full((height, len(labels) * panel_width, 3), 48, np.uint8)
    for i, text in enumerate(labels):
        cell = Image.new("RGB", (panel_width, height), (48, 48, 48))
        d = ImageDraw.Draw(cell)
        x0, y0, x1, y1 = d.textbbox((0, 0), text, font=font)
        d.text(((panel_width - (x1 - x0)) / 2 - x0, (height - (y1 - y0)) / 2 - y0), text, fill=(255, 255, 255),
               font=font)
        strip[:, i * panel_width:(i + 1) * panel_width] = np.asarray(cell)
    strip.setflags(write=False)  # shared by the cache
    return strip


class BackgroundWriter:
    """Runs file writes (PNG encoding, mostly) on one worker thread, in submission order, so the
    training loop does not wait for them. A failed write is logged, never raised into the caller.
    :meth:`wait` blocks until everything submitted is written and returns the seconds it waited."""

    def __init__(self):
        self._ex = ThreadPoolExecutor(max_workers=1, thread_name_prefix="adele-writer")
        self._futures = []

    def submit(self, fn, *args, **kwargs) -> None:
        self._futures = [f for f in self._futures if not f.done()]
        self._futures.append(self._ex.submit(self._run, fn, args, kwargs))

    @staticmethod
    def _run(fn, args, kwargs):
        try:
            fn(*args, **kwargs)
        except Exception as e:  # noqa: BLE001 -- a preview must never kill training
            logging.getLogger("adele.train").warning("background write failed: %s: %s", type(e).__name__, e)

    def wait(self) -> float:
        t0 = time.perf_counter()
        for f in self._futures:
            f.result()
        self._futures = []
        return time.perf_counter() - t0

    def close(self) -> float:
        waited = self.wait()
        self._ex.shutdown(wait=True)
        return waited


def plot_curves(history: dict, path: str) -> bool:
    """Plot ``history`` lists (keys ``it``, ``loss``, ``psnr``, ``points``, ``faces``; ``test_it`` /
    ``test_psnr``: test-view PSNR, drawn on the PSNR panel) to ``path``. Returns False without writing when
    the history is empty."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    it = history.get("it", [])
    if not it:
        return False
    panels = [("loss", "loss", True), ("psnr", "PSNR (dB)", False), ("points", "grid points", False),
              ("faces", "triangles", False)]
    fig, axes = plt.subplots(1, 4, figsize=(16, 3.4))
    for ax, (k, label, logy) in zip(axes, panels):
        y = history.get(k, [])
        n = min(len(it), len(y))
        if n:
            ax.plot(it[:n], y[:n], lw=1.2, label="train")
        if k == "psnr" and history.get("test_psnr"):
            tx, ty = history.get("test_it", []), history["test_psnr"]
            m = min(len(tx), len(ty))
            ax.plot(tx[:m], ty[:m], "o-", ms=4, lw=1.2, label="test")
            ax.legend(loc="lower right", fontsize=8)
        ax.set_xlabel("iteration")
        ax.set_title(label)
        if logy and n and min(y[:n]) > 0:
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    tmp = path + ".tmp.png"
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    os.replace(tmp, path)
    return True
