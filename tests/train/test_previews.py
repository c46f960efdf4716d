"""Preview images (adele.train.previews): the torch-built grid against a plain numpy reference, its
uint8 form, PNG writes (float and uint8, compression levels), the background writer, area
downscaling, and the trainer's size-capped training previews."""

import logging

import numpy as np
import pytest
import torch

from adele.data.imageio import read_image
from adele.train import previews as P


def grid_ref(gt, render, max_rows=4):
    """Reference: per row GT | rgb | normal*0.5+0.5 (masked) | depth (per-row min-max over the mask, near
    bright, 0.15..1) | mask, in numpy float64."""
    gt = np.asarray(gt, np.float64)
    B, H, W, _ = gt.shape
    rows = []
    for b in range(min(B, max_rows)):
        rgb = np.asarray(render["rgb"][b], np.float64) if "rgb" in render else np.zeros((H, W, 3))
        mask = np.asarray(render["mask"][b], np.float64) if "mask" in render else np.ones((H, W))
        m = mask > 0.5
        nrm = (np.asarray(render["normal"][b], np.float64) * 0.5 + 0.5) * m[..., None] if "normal" in render \
            else np.zeros((H, W, 3))
        dep = np.zeros((H, W, 3))
        if "depth" in render and m.any():
            d = np.asarray(render["depth"][b], np.float64)
            lo, hi = d[m].min(), d[m].max()
            v = np.clip(0.15 + 0.85 * (1.0 - (d - lo) / max(hi - lo, 1e-8)), 0, 1) * m
            dep = np.repeat(v[..., None], 3, -1)
        rows.append(np.concatenate([gt[b], rgb, nrm, dep, np.repeat(mask[..., None], 3, -1)], 1))
    return np.clip(np.concatenate(rows, 0), 0, 1)


def make_render(B=3, H=10, W=14, seed=0):
    g = torch.Generator().manual_seed(seed)
    gt = torch.rand(B, H, W, 3, generator=g)
    r = {"rgb": torch.rand(B, H, W, 3, generator=g) * 1.2 - 0.1,  # out of range: clipped
         "mask": (torch.rand(B, H, W, generator=g) > 0.4).float(),
         "depth": torch.rand(B, H, W, generator=g) * 3 + 0.5,
         "normal": torch.nn.functional.normalize(torch.randn(B, H, W, 3, generator=g), dim=-1)}
    r["mask"][1] = 0.0  # a row with nothing covered: black normal and depth panels
    return gt, r


def test_grid_matches_reference_and_u8_rounds_it():
    gt, r = make_render()
    a = P.preview_grid(gt, r)
    ref = grid_ref(gt.numpy(), {k: v.numpy() for k, v in r.items()})
    assert a.shape == (30, 70, 3) and a.dtype == np.float32
    np.testing.assert_allclose(a, ref, atol=2e-6)
    assert a[10:20, 28:42].max() == 0.0 and a[10:20, 42:56].max() == 0.0  # empty row's normal / depth
    u = P.preview_grid_u8(gt, r)
    assert u.dtype == torch.uint8
    np.testing.assert_array_equal(u.numpy(), np.floor(a * 255.0 + 0.5).astype(np.uint8))
    # missing panels: black, a missing mask is all ones; max_rows keeps the first rows
    b = P.preview_grid(gt, {"rgb": r["rgb"]}, max_rows=2)
    np.testing.assert_allclose(b, grid_ref(gt.numpy(), {"rgb": r["rgb"].numpy()}, max_rows=2), atol=2e-6)
    assert b.shape == (20, 70, 3) and (b[:, 56:] == 1.0).all()


def test_write_png_float_and_uint8_round_trip(tmp_path):
    gt, r = make_render()
    a = P.preview_grid(gt, r)
    u = P.preview_grid_u8(gt, r)
    P.write_png(str(tmp_path / "f.png"), a)
    P.write_png(str(tmp_path / "u.png"), u, compression=1)
    P.write_png(str(tmp_path / "g.png"), a[..., 0])  # grey -> RGB
    fu = read_image(str(tmp_path / "u.png"))
    np.testing.assert_array_equal(np.round(fu * 255).astype(np.uint8), u.numpy())
    np.testing.assert_array_equal(read_image(str(tmp_path / "f.png")), fu)
    assert read_image(str(tmp_path / "g.png")).shape == (30, 70, 3)
    with pytest.raises(ValueError, match="png_compression"):
        P.write_png(str(tmp_path / "x.png"), u, compression=12)


def test_background_writer_writes_in_order_and_logs_failures(tmp_path, caplog):
    w = P.BackgroundWriter()
    out = []
    for i in range(5):
        w.submit(out.append, i)

    def boom():
        raise OSError("disk full")

    w.submit(boom)
    w.submit(P.write_png, str(tmp_path / "a.png"), np.zeros((4, 5, 3), np.uint8))
    with caplog.at_level(logging.WARNING, logger="adele.train"):
        assert w.close() >= 0.0
    assert out == [0, 1, 2, 3, 4] and (tmp_path / "a.png").exists()
    assert any("disk full" in r.getMessage() for r in caplog.records)


def test_downscale_images_area_average():
    """The training previews scale their GT images with the data loader's area filter."""
    from adele.data.scene import downscale_images

    x = torch.rand(2, 8, 12, 3)
    y = downscale_images(x, (4, 6))
    ref = x.reshape(2, 4, 2, 6, 2, 3).mean((2, 4))
    torch.testing.assert_close(y, ref)
    assert torch.equal(downscale_images(x, (8, 12)), x)


def test_training_previews_are_capped_and_final_ones_full_size(tmp_path):
    from adele.data import load_scene
    from adele.train.loop import train
    from tests.train.test_trainer import tiny_cfg

    cfg = tiny_cfg("train.iterations=4", "render.volumetric=false", "train.preview_every=2",
                   "train.preview_max_side=16", "train.checkpoint_every=2", "eval.chamfer_samples=2000")
    scene = load_scene(cfg.data, str(tmp_path / "scene"))
    res = train(cfg, scene, "cpu", str(tmp_path / "run"), progress=False)
    assert res.status == "completed"
    it2 = read_image(str(tmp_path / "run" / "previews" / "iter_0000002.png"))
    assert it2.shape == (P.LABEL_HEIGHT + 2 * 16, 5 * 16, 3)  # label strip, 2 test views, 32x32 scaled to 16x16
    assert it2[P.LABEL_HEIGHT:, 16:32].max() > 0  # the render panel is not empty
    fin = read_image(str(tmp_path / "run" / "previews" / "final_test.png"))
    assert fin.shape == (P.LABEL_HEIGHT + 2 * 32, 5 * 32, 3)
    from adele.train import checkpoint as ckpt

    cks = ckpt.list_checkpoints(str(tmp_path / "run" / "checkpoints"))
    assert [i for i, _ in cks] == [2, 4]
    st = ckpt.load_checkpoint(cks[0][1])  # written on the background thread: loads, right iteration
    assert st["iteration"] == 2 and st["history"]["it"] == [0, 1]


def test_host_copy_is_a_snapshot():
    from collections import OrderedDict

    from adele.train.checkpoint import host_copy

    lin = torch.nn.Linear(3, 2)
    sd = lin.state_dict()
    st = {"fields": sd, "hist": {"it": [0, 1]}, "t": (torch.ones(2), 3), "a": np.arange(3), "s": "x"}
    c = host_copy(st)
    with torch.no_grad():
        lin.weight.add_(1.0)
    st["hist"]["it"].append(2)
    st["a"][0] = 7
    st["t"][0].mul_(5)
    assert isinstance(c["fields"], OrderedDict) and hasattr(c["fields"], "_metadata")
    torch.testing.assert_close(c["fields"]["weight"], lin.weight.detach() - 1.0)
    assert c["hist"]["it"] == [0, 1] and c["a"][0] == 0 and c["t"][0].tolist() == [1.0, 1.0] and c["s"] == "x"
    torch.nn.Linear(3, 2).load_state_dict(c["fields"])


def test_write_png_without_openimageio_uses_pillow(tmp_path, monkeypatch):
    import builtins

    real_import = builtins.__import__

    def no_oiio(name, *a, **k):
        if name == "OpenImageIO":
            raise ImportError("no OpenImageIO here")
        return real_import(name, *a, **k)

    u = (np.arange(4 * 6 * 3) % 256).astype(np.uint8).reshape(4, 6, 3)
    monkeypatch.setattr(builtins, "__import__", no_oiio)
    P.write_png(str(tmp_path / "p.png"), u, compression=1)
    monkeypatch.setattr(builtins, "__import__", real_import)
    np.testing.assert_array_equal(np.round(read_image(str(tmp_path / "p.png")) * 255).astype(np.uint8), u)


def test_labelled_grid_has_the_panel_names_above_it():
    gt, r = make_render(W=60)
    u = P.preview_grid_u8(gt, r)
    lab = P.preview_grid_u8(gt, r, labels=P.PANEL_LABELS)
    assert lab.shape == (P.LABEL_HEIGHT + u.shape[0], u.shape[1], 3)
    assert torch.equal(lab[P.LABEL_HEIGHT:], u)
    strip = lab[:P.LABEL_HEIGHT].numpy()
    for i in range(5):  # every panel's cell has its white text, centred: the cell's edges stay background
        cell = strip[:, 60 * i:60 * (i + 1)]
        assert (cell.max(-1) > 200).sum() > 5 and (cell[:, :2] == 48).all() and (cell[:, -2:] == 48).all()
    a, b = P.label_strip(60, ("GT",) * 5), P.label_strip(60, ("mask",) * 5)
    assert not np.array_equal(a, b)
    assert P.label_strip(30).shape == (P.LABEL_HEIGHT, 150, 3)  # a label wider than its panel is clipped to it


def test_curves_show_the_test_psnr(tmp_path, monkeypatch):
    import matplotlib.axes

    calls = []
    real = matplotlib.axes.Axes.plot
    monkeypatch.setattr(matplotlib.axes.Axes, "plot", lambda self, *a, **k: calls.append((a, k)) or real(self, *a, **k))
    h = {"it": [0, 10, 20], "loss": [3.0, 2.0, 1.0], "psnr": [10.0, 12.0, 14.0], "points": [5, 5, 6],
         "faces": [9, 8, 7], "test_it": [9, 19], "test_psnr": [11.0, 13.0]}
    assert P.plot_curves(h, str(tmp_path / "c.png")) and (tmp_path / "c.png").stat().st_size > 1000
    test = [(a, k) for a, k in calls if k.get("label") == "test"]
    assert len(test) == 1 and list(test[0][0][0]) == [9, 19] and list(test[0][0][1]) == [11.0, 13.0]
    assert P.plot_curves({"it": []}, str(tmp_path / "e.png")) is False and not (tmp_path / "e.png").exists()
