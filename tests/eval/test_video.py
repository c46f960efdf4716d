"""Orbit cameras and ``adele-render`` (orbit video through imageio-ffmpeg)."""

import math
import os

import numpy as np
import pytest
import torch

from adele.cameras import Cameras, look_at


def ring_cameras(n=8, radius=2.0, elevation_deg=30.0, up=(0.0, 0.0, 1.0), size=(40, 30)):
    """n cameras on a circle around the origin looking at it, world up ``up`` (z or y)."""
    up_t = torch.tensor(up)
    e1 = torch.tensor([1.0, 0, 0])
    e2 = torch.linalg.cross(up_t, e1)
    el = math.radians(elevation_deg)
    c2w = []
    for k in range(n):
        phi = 2 * math.pi * k / n + 0.3
        eye = radius * (math.cos(el) * (math.cos(phi) * e1 + math.sin(phi) * e2) + math.sin(el) * up_t)
        c2w.append(look_at(eye.tolist(), (0, 0, 0), up=up))
    W, H = size
    K = torch.tensor([[50.0, 0, W / 2], [0, 50.0, H / 2], [0, 0, 1]])
    return Cameras(torch.stack(c2w), K.expand(n, 3, 3).clone(), W, H)


@pytest.mark.parametrize("up", [(0.0, 0.0, 1.0), (0.0, 1.0, 0.0)])
def test_orbit_recovers_radius_elevation_and_up(up):
    from adele.eval.orbit import orbit_cameras, orbit_params, scene_up

    cams = ring_cameras(up=up)
    assert torch.allclose(scene_up(cams), torch.tensor(up), atol=1e-5)
    p = orbit_params(cams)
    assert p["radius"] == pytest.approx(2.0, abs=1e-5)
    assert math.degrees(p["elevation"]) == pytest.approx(30.0, abs=1e-4)
    orb = orbit_cameras(cams, 12, 64, 48)
    assert len(orb) == 12 and (orb.width, orb.height) == (64, 48)
    c = orb.centers
    assert torch.allclose(c.norm(dim=-1), torch.full((12,), 2.0), atol=1e-5)
    # frame 0 is at the first training camera's azimuth (same elevation here, so the same place)
    assert torch.allclose(c[0], cams.centers[0], atol=1e-5)
    # every camera looks at the origin with image-up along the world up
    fwd = orb.c2w[:, :3, 2]
    assert torch.allclose(fwd, -c / c.norm(dim=-1, keepdim=True), atol=1e-5)
    assert (-(orb.c2w[:, :3, 1]) @ torch.tensor(up) > 0).all()
    # vertical field of view kept: fy scales with the height, principal point centred
    assert orb.K[0, 1, 1].item() == pytest.approx(50.0 * 48 / 30, rel=1e-6)
    assert orb.K[0, 0, 2].item() == 32.0 and orb.K[0, 1, 2].item() == 24.0
    # consecutive frames 30 degrees apart in azimuth
    cosang = (c[0] @ c[1]) / 4.0
    expect = math.cos(math.radians(30)) ** 2 * math.cos(math.radians(30)) + math.sin(math.radians(30)) ** 2
    assert cosang.item() == pytest.approx(expect, abs=1e-5)
    with pytest.raises(ValueError):
        orbit_cameras(cams, 0)


def test_parse_size():
    from adele.eval.video import parse_size

    assert parse_size("640x480") == (640, 480)
    for bad in ("640", "0x10", "axb", "1x2x3"):
        with pytest.raises(ValueError, match="--size"):
            parse_size(bad)


def test_adele_render_rejects_bad_input_and_writes_nothing(tmp_path, monkeypatch, capsys):
    from adele.eval.video import main

    out = str(tmp_path / "o.mp4")
    assert main([str(tmp_path), "--out", out]) == 2  # not a run directory
    assert "config.yaml" in capsys.readouterr().err
    assert main([str(tmp_path), "--out", str(tmp_path / "o.gif")]) == 2
    assert main([str(tmp_path), "--out", out, "--size", "12"]) == 2
    assert "--size" in capsys.readouterr().err
    assert main([str(tmp_path), "--out", out, "--orbit", "0"]) == 2
    monkeypatch.setitem(__import__("sys").modules, "imageio_ffmpeg", None)  # extra not installed
    assert main([str(tmp_path), "--out", out]) == 2
    assert "adele[video]" in capsys.readouterr().err
    assert os.listdir(tmp_path) == []


@pytest.mark.slow
def test_orbit_video_has_all_frames_and_matches_a_direct_render(finished_run, capsys):
    """120 frames; frame 0 decodes to within PSNR 40 dB of the renderer's own image of that camera."""
    imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg")
    from adele.eval.export import load_run
    from adele.eval.metrics import psnr
    from adele.eval.orbit import orbit_cameras
    from adele.eval.video import main, to_uint8

    out = os.path.join(finished_run, "orbit.mp4")
    assert main([finished_run, "--orbit", "120", "--out", out]) == 0
    assert "120 frames" in capsys.readouterr().out
    gen = imageio_ffmpeg.read_frames(out)
    meta = next(gen)
    W, H = meta["size"]
    frames = [np.frombuffer(f, np.uint8).reshape(H, W, 3) for f in gen]
    assert len(frames) == 120
    cfg, scene, tr, _ = load_run(finished_run)
    assert (W, H) == (scene.train.width, scene.train.height)
    cams = orbit_cameras(scene.train.cameras, 120)
    direct = tr.render_views(cams[0], n_samples=1)["rgb"][0]
    ref = torch.from_numpy(to_uint8(direct)).float() / 255
    p = psnr(torch.from_numpy(frames[0].copy()).float() / 255, ref)
    assert p > 40.0, p
    far = psnr(torch.from_numpy(frames[60].copy()).float() / 255, ref)  # the other side of the orbit
    assert far < p - 5
