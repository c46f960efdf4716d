"""Preview images and training curves.

- :func:`preview_grid` -> float32 [rows*H, 5*W, 3] image: GT | render | normals | depth | mask per row
  (row 0 = image top, docs/conventions.md); normals are world-space unit vectors mapped n*0.5+0.5,
  depth is normalised per row (near = bright), mask is grey.
- :func:`write_png` writes an [H,W,3] float image in [0,1] as 8-bit PNG (adele.data.imageio when
  present, else OpenImageIO, else Pillow).
- :func:`plot_curves` writes ``curves.png`` (loss, PSNR, point and triangle counts over iterations)
  with matplotlib if installed; returns False (and writes nothing) without it.
"""

from __future__ import annotations

import os

import numpy as np
import torch


def _np(x):
    if isinstance(x, torch.Tensor):
        return x.detach().to("cpu", torch.float32).numpy()
    return np.asarray(x, dtype=np.float32)


def write_png(path: str, img) -> None:
    """Write ``img`` [H,W,3] or [H,W] float in [0,1] to ``path`` (8-bit PNG), atomically."""
    a = np.clip(_np(img), 0.0, 1.0)
    if a.ndim == 2:
        a = a[..., None].repeat(3, -1)
    a8 = (a * 255.0 + 0.5).astype(np.uint8)
    os.makedirs(os.path.dirname(os.path.abspath(path)) or ".", exist_ok=True)
    tmp = path + ".tmp.png"
    try:
        from adele.data import imageio as aio  # type: ignore

        if hasattr(aio, "write_image"):
            aio.write_image(tmp, a.astype(np.float32))
            os.replace(tmp, path)
            return
    except Exception:  # noqa: BLE001 -- fall through to the plain writers
        pass
    try:
        import OpenImageIO as oiio

        out = oiio.ImageOutput.create(tmp)
        if out is None:
            raise RuntimeError(oiio.geterror())
        spec = oiio.ImageSpec(a8.shape[1], a8.shape[0], a8.shape[2], oiio.UINT8)
        out.open(tmp, spec)
        out.write_image(a8)
        out.close()
    except ImportError:
        from PIL import Image

        Image.fromarray(a8).save(tmp, format="PNG")
    os.replace(tmp, path)


def _depth_vis(depth: np.ndarray, mask: np.ndarray) -> np.ndarray:
    m = mask > 0.5
    out = np.zeros(depth.shape + (3,), np.float32)
    if m.any():
        d = depth[m]
        lo, hi = float(d.min()), float(d.max())
        v = 1.0 - (depth - lo) / max(hi - lo, 1e-8)
        v = np.clip(0.15 + 0.85 * v, 0, 1) * m
        out[:] = v[..., None]
    return out


def preview_grid(gt, render: dict, max_rows: int = 4) -> np.ndarray:
    """Stack rows of GT | render | normals | depth | mask.

    ``gt`` [B,H,W,3]; ``render`` with ``rgb`` [B,H,W,3], optional ``normal`` [B,H,W,3], ``depth`` [B,H,W],
    ``mask`` [B,H,W] (missing panels are black)."""
    gt = _np(gt)
    B, H, W, _ = gt.shape
    rows = []
    zeros3 = np.zeros((H, W, 3), np.float32)
    for b in range(min(B, max_rows)):
        rgb = _np(render["rgb"][b]) if "rgb" in render else zeros3
        mask = _np(render["mask"][b]) if render.get("mask") is not None else np.ones((H, W), np.float32)
        nrm = _np(render["normal"][b]) * 0.5 + 0.5 if render.get("normal") is not None else zeros3
        nrm = nrm * (mask[..., None] > 0.5)
        dep = _depth_vis(_np(render["depth"][b]), mask) if render.get("depth") is not None else zeros3
        msk = np.repeat(mask[..., None], 3, -1)
        rows.append(np.concatenate([gt[b], rgb, nrm, dep, msk], 1))
    return np.clip(np.concatenate(rows, 0), 0, 1)


def plot_curves(history: dict, path: str) -> bool:
    """Plot ``history`` lists (keys ``it``, ``loss``, ``psnr``, ``points``, ``faces``) to ``path``.
    Returns False without writing when matplotlib is missing or the history is empty."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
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
            ax.plot(it[:n], y[:n], lw=1.2)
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
