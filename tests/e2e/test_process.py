"""adele-process: photos -> COLMAP (pycolmap) -> a colmap scene + scene.yaml that adele-train accepts.

The end-to-end test renders 40 JPEG views of the demo solid (with fine albedo detail: its smooth albedo
gives too few SIFT keypoints), throws the poses away, and checks registration, camera centres after a
similarity alignment, masks, and ``adele-train --prepare-only``. Input validation, frame selection and
scene.yaml run without pycolmap."""

import importlib.util
import json
import math
import os

import numpy as np
import pytest
import torch

from adele.config import DataConfig, load_config
from adele.data import load_scene
from adele.data.imageio import read_image, write_image
from adele.process import cli as pcli
from adele.process import video as pvideo
from adele.train import cli as tcli

HAVE_PYCOLMAP = importlib.util.find_spec("pycolmap") is not None
HAVE_FFMPEG = importlib.util.find_spec("imageio_ffmpeg") is not None


def umeyama(X: np.ndarray, Y: np.ndarray):
    """Similarity (s, R, t) minimising sum |s R x + t - y|^2 over point pairs X, Y [N,3] (Umeyama 1991)."""
    mx, my = X.mean(0), Y.mean(0)
    Xc, Yc = X - mx, Y - my
    U, S, Vt = np.linalg.svd(Yc.T @ Xc / len(X))
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U @ Vt))
    R = U @ D @ Vt
    s = np.trace(np.diag(S) @ D) / Xc.var(0).sum()
    return s, R, my - s * R @ mx


def test_umeyama_recovers_a_similarity():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(20, 3))
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    R = q * np.sign(np.linalg.det(q))
    Y = 2.5 * X @ R.T + [1.0, -2.0, 0.5]
    s, R2, t = umeyama(X, Y)
    assert abs(s - 2.5) < 1e-9 and np.abs(R2 - R).max() < 1e-9 and np.abs(t - [1.0, -2.0, 0.5]).max() < 1e-9


@pytest.fixture(scope="module")
def demo_photos(tmp_path_factory):
    """40 JPEG photos (512x512) of the demo solid with albedo detail, alpha masks, and the true centres. The
    renders are cached like the demo scene's (adele.data.synthetic.ensure_scene: $ADELE_CACHE)."""
    from adele.data.synthetic import SyntheticParams, ensure_scene

    root = tmp_path_factory.mktemp("photos")
    syn = ensure_scene(SyntheticParams(views=40, test_views=0, width=512, height=512, gt_points=100, supersample=2,
                                       detail=1.0))
    frames = json.load(open(os.path.join(syn, "transforms_train.json")))["frames"]
    os.makedirs(root / "jpg")
    os.makedirs(root / "masks")
    centres = {}
    for i, fr in enumerate(frames):
        rgba = read_image(os.path.join(syn, fr["file_path"] + ".png"))
        rgb = rgba[..., :3] * rgba[..., 3:] + (1 - rgba[..., 3:])
        write_image(str(root / "jpg" / f"img_{i:03d}.jpg"), rgb)
        write_image(str(root / "masks" / f"img_{i:03d}.png"), rgba[..., 3])
        centres[f"img_{i:03d}"] = np.asarray(fr["transform_matrix"])[:3, 3]
    return root, centres


@pytest.mark.slow
@pytest.mark.skipif(not HAVE_PYCOLMAP, reason="needs pycolmap (pip install 'adele[colmap]')")
def test_process_images_of_the_demo_solid(demo_photos, tmp_path, capsys):
    root, centres = demo_photos
    scene_dir = str(tmp_path / "scene")
    assert pcli.main(["images", str(root / "jpg"), "--out", scene_dir, "--masks", str(root / "masks")]) == 0
    info = json.load(open(os.path.join(scene_dir, "process.json")))
    assert info["images"] == 40 and len(info["registered"]) >= 36, info["unregistered"]  # >= 90 %
    # camera centres after a similarity alignment: within 1 % of the camera sphere's radius (1.2)
    s = load_scene(DataConfig(format="colmap", path=scene_dir, test_every=0))
    est = s.to_original(s.train.cameras.centers.double()).numpy()  # COLMAP's world frame
    true = np.stack([centres[n] for n in s.train.names])
    sc, R, t = umeyama(est, true)
    err = np.linalg.norm(est @ (sc * R).T + t - true, axis=1)
    radius = float(np.linalg.norm(true, axis=1).mean())
    with capsys.disabled():  # the figures of the acceptance line, in the test log
        print(f"\nadele-process: registered {len(info['registered'])}/40; centre error after a similarity alignment: "
              f"max {err.max():.4f}, mean {err.mean():.4f} ({100 * err.max() / radius:.2f} % / "
              f"{100 * err.mean() / radius:.2f} % of the camera radius {radius:.2f})")
    assert err.max() < 0.01 * radius
    # one undistorted PINHOLE camera; the built-in reader (no pycolmap) reads COLMAP 4's files the same
    from adele.data import colmap as C

    assert info["camera_undistorted"]["model"] == "PINHOLE"
    cams, ims = C._read_builtin(os.path.join(scene_dir, "sparse"))
    cams2, ims2 = C.read_model(os.path.join(scene_dir, "sparse"))
    assert {k: (m, w, h, list(p)) for k, (m, w, h, p) in cams.items()} == \
        {k: (m, w, h, list(p)) for k, (m, w, h, p) in cams2.items()}
    ims, ims2 = sorted(ims, key=lambda x: x[0]), sorted(ims2, key=lambda x: x[0])
    assert [(n, c) for n, c, _ in ims] == [(n, c) for n, c, _ in ims2]
    assert max(np.abs(a[2] - b[2]).max() for a, b in zip(ims, ims2)) < 1e-12  # quaternion vs matrix rounding
    # masks, resampled with the photos: they cover the non-white pixels of the undistorted photos
    assert s.train.masks is not None and s.train.masks.shape == s.train.images.shape[:3]
    name = info["registered"][0]
    img = read_image(os.path.join(scene_dir, "images", name))[..., :3]
    m = read_image(os.path.join(scene_dir, "masks", name + ".png"))[..., 0]
    white = (img > 0.96).all(-1)
    assert ((m > 0.5) == white).mean() < 0.02  # object pixels are the non-white ones
    # scene.yaml: base dtu, the colmap data section; adele-train --prepare-only accepts it
    cfg = load_config(os.path.join(scene_dir, "scene.yaml"))
    assert cfg.data.format == "colmap" and cfg.data.path == scene_dir and cfg.data.use_masks
    assert cfg.eval.visibility_filter == load_config("dtu").eval.visibility_filter
    run = str(tmp_path / "run")
    assert tcli.main(["--config", os.path.join(scene_dir, "scene.yaml"), "--out", run, "--prepare-only"]) == 0
    assert "masks: yes" in capsys.readouterr().out
    assert not [f for f in os.listdir(tmp_path) if f.startswith(".")]  # no staging folder left behind


# ------------------------------------------------------------------------------------------ input errors


def _photos(d, n=4, size=(24, 16), ext=".png"):
    os.makedirs(d, exist_ok=True)
    for i in range(n):
        write_image(os.path.join(d, f"p{i}{ext}"), np.full((size[1], size[0], 3), 0.5, np.float32))
    return d


@pytest.mark.parametrize("setup, words", [
    (lambda t: [], ["photo folder not found"]),
    (lambda t: _photos(t + "/in", n=2), ["2 photos found", "at least 3"]),
    (lambda t: [_photos(t + "/in"), _photos(t + "/in", n=1, ext=".exr")], ["p0.exr", ".exr photos are not supported"]),
    (lambda t: [_photos(t + "/in"), _photos(t + "/in", n=1, size=(30, 16), ext=".jpg")],
     ["p0.jpg is 30x16", "p0.png is 24x16", "one size"]),
    (lambda t: [_photos(t + "/in"), os.makedirs(t + "/m")], ["mask file not found for image p0.png"]),
    (lambda t: [_photos(t + "/in"), _photos(t + "/m", size=(12, 8))], ["mask", "p0.png is 12x8"]),
    (lambda t: [_photos(t + "/in"), _photos(t + "/out", n=1)], ["already exists", "--force"]),
])
def test_bad_input_fails_before_writing(tmp_path, capsys, setup, words):
    t = str(tmp_path)
    setup(t)
    argv = ["images", t + "/in", "--out", t + "/out"] + (["--masks", t + "/m"] if os.path.isdir(t + "/m") else [])
    before = sorted(os.listdir(t))
    assert pcli.main(argv) == 2
    err = capsys.readouterr().err
    for w in words:
        assert w in err, (w, err)
    assert sorted(os.listdir(t)) == before


def test_force_and_base_are_checked(tmp_path, capsys):
    t = str(tmp_path)
    _photos(t + "/in")
    _photos(t + "/notascene", n=1)
    assert pcli.main(["images", t + "/in", "--out", t + "/notascene", "--force"]) == 2
    assert "not an adele-process scene" in capsys.readouterr().err
    assert pcli.main(["images", t + "/in", "--out", t + "/o", "--base", "no_such_config"]) == 2
    assert "no_such_config" in capsys.readouterr().err
    assert pcli.main(["video", t + "/nope.mp4", "--out", t + "/o"]) == 2
    assert "video file not found" in capsys.readouterr().err
    assert not os.path.exists(t + "/o")


def test_missing_pycolmap_is_a_clean_error(tmp_path, capsys, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "pycolmap", None)  # import pycolmap -> ImportError
    t = str(tmp_path)
    _photos(t + "/in")
    assert pcli.main(["images", t + "/in", "--out", t + "/o"]) == 2
    assert "pip install 'adele[colmap]'" in capsys.readouterr().err
    assert sorted(os.listdir(t)) == ["in"]


def test_scene_yaml_inherits_the_base(tmp_path):
    p = tmp_path / "scene.yaml"
    p.write_text(pcli.scene_yaml("dtu24_cpu", "s", str(tmp_path), True, 2.5, "test"))
    cfg = load_config(str(p))
    base = load_config("dtu24_cpu")
    assert (cfg.data.format, cfg.data.path, cfg.data.downscale, cfg.data.test_every) == ("colmap", str(tmp_path), 2.5, 8)
    assert cfg.train.iterations == base.train.iterations and cfg.name == "s"
    assert pcli.downscale_for((4000, 3000), 1600) == 2.5 and pcli.downscale_for((1600, 900), 1600) is None
    assert pcli.downscale_for((1601, 900), 1600) == 1.01 and pcli.downscale_for((4000, 3000), 0) is None


# ------------------------------------------------------------------------------------------ video frames


def test_select_frames():
    assert pvideo.select_frames(100, 30.0, count=5) == [0, 25, 50, 74, 99]
    assert pvideo.select_frames(3, 30.0, count=10) == [0, 1, 2]
    assert pvideo.select_frames(91, 30.0, fps=2) == [0, 15, 30, 45, 60, 75, 90]
    assert pvideo.select_frames(10, 25.0, fps=50) == list(range(10))  # never more than every frame
    with pytest.raises(ValueError):
        pvideo.select_frames(10, 25.0)


def test_no_decoder_is_a_clear_error(monkeypatch, tmp_path, capsys):
    import sys

    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)
    monkeypatch.setitem(sys.modules, "cv2", None)
    with pytest.raises(pvideo.VideoError, match=r"pip install 'adele\[video\]'"):
        pvideo.decoder()
    (tmp_path / "v.mp4").write_bytes(b"not a video")
    assert pcli.main(["video", str(tmp_path / "v.mp4"), "--out", str(tmp_path / "o")]) == 2
    assert "adele[video]" in capsys.readouterr().err and not os.path.exists(tmp_path / "o")


@pytest.mark.skipif(not HAVE_FFMPEG, reason="needs imageio-ffmpeg (pip install 'adele[video]')")
def test_extract_frames(tmp_path):
    import imageio_ffmpeg

    w, h, n = 64, 48, 30
    path = str(tmp_path / "v.mp4")
    gen = imageio_ffmpeg.write_frames(path, (w, h), fps=10, quality=9, macro_block_size=16)
    gen.send(None)
    for i in range(n):  # frame i: grey level 8 i, so a frame's index can be read back from its pixels
        gen.send(np.full((h, w, 3), 8 * i, np.uint8).tobytes())
    gen.close()
    names = pvideo.extract_frames(path, str(tmp_path / "f"), fps=2, progress=False)
    assert names == [f"frame_{i:05d}.jpg" for i in (0, 5, 10, 15, 20, 25)]
    for nm, i in zip(names, (0, 5, 10, 15, 20, 25)):
        img = read_image(str(tmp_path / "f" / nm))
        assert img.shape == (h, w, 3) and abs(float(img.mean()) * 255 - 8 * i) < 3, (nm, float(img.mean()) * 255)
    assert len(pvideo.extract_frames(path, str(tmp_path / "g"), count=4, progress=False)) == 4


@pytest.mark.slow
@pytest.mark.skipif(not (HAVE_PYCOLMAP and HAVE_FFMPEG), reason="needs pycolmap and imageio-ffmpeg")
def test_process_video_of_an_orbit(tmp_path):
    """A 24-frame orbit video (15 degrees a frame) -> frames -> sequential matching -> a scene (plain SIFT
    suffices for neighbours 15 degrees apart)."""
    import imageio_ffmpeg

    from adele.cameras import look_at
    from adele.data import synthetic as S

    p = S.SyntheticParams(width=256, height=256)
    K = S.intrinsics(p)
    video = str(tmp_path / "orbit.mp4")
    gen = imageio_ffmpeg.write_frames(video, (256, 256), fps=12, quality=8)
    gen.send(None)
    eyes = {}
    for i in range(24):
        a = 2 * math.pi * i / 24
        eyes[f"frame_{i:05d}"] = eye = (1.2 * math.cos(a) * math.cos(0.5), 1.2 * math.sin(a) * math.cos(0.5),
                                        1.2 * math.sin(0.5))
        rgba = S.render_view(look_at(eye, (0, 0, 0), up=(0, 0, 1), dtype=torch.float64), K, 256, 256, 1, 0.6).numpy()
        rgb = rgba[..., :3] * rgba[..., 3:] + (1 - rgba[..., 3:])
        gen.send((np.clip(rgb, 0, 1) * 255 + 0.5).astype(np.uint8).tobytes())
    gen.close()
    scene_dir = str(tmp_path / "scene")
    assert pcli.main(["video", video, "--fps", "12", "--features", "plain", "--out", scene_dir]) == 0
    info = json.load(open(os.path.join(scene_dir, "process.json")))
    assert info["matcher"] == "sequential" and info["images"] == 24 and len(info["registered"]) >= 22
    assert not os.path.exists(os.path.join(scene_dir, "frames"))  # extracted frames are not kept
    s = load_scene(DataConfig(format="colmap", path=scene_dir, test_every=0))
    est = s.to_original(s.train.cameras.centers.double()).numpy()
    true = np.array([eyes[n] for n in s.train.names])
    sc, R, t = umeyama(est, true)
    # sequential matching leaves the orbit's loop open (frame 23 is never matched with frame 0; COLMAP's loop
    # detection needs a vocabulary tree): the ends drift, 1.7 % of the radius here (0.8 % with --matcher exhaustive)
    assert np.linalg.norm(est @ (sc * R).T + t - true, axis=1).max() < 0.025 * 1.2
