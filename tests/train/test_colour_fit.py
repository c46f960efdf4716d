"""Colour must fit on object scenes with a constant background (issue 33).

A small object in a Blender-format scene (the embedded synthetic solid seen from 2.4 units, so that it
covers ~10 % of every 48x48 view, like the meshgt cow) is trained for 200 CPU iterations of the demo
schedule. With a plain sigmoid at the end of the colour network, the background pixels that the initial
sphere covers drove its pre-activation past float32's saturation and the training PSNR stayed at the
level of a background-only image (13.2 dB on white, 18.7 dB on black, and likewise for the NeuS branch
alone). The test asks for 5 dB above that level.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from adele.config import load_config
from adele.data import load_scene
from adele.data.synthetic import SyntheticParams, generate
from adele.model.fields import RGB_TAIL, rgb_activation
from adele.train.trainer import Trainer


@pytest.fixture(scope="module")
def small_object_scene(tmp_path_factory):
    d = str(tmp_path_factory.mktemp("small_object") / "scene")
    generate(d, SyntheticParams(views=16, test_views=2, width=48, height=48, gt_points=1000, camera_distance=2.4,
                                fov_deg=40.0))
    return d


def _train_psnr(path: str, background: str, iterations: int, *overrides) -> tuple[float, float]:
    cfg = load_config("configs/demo.yaml", [
        "data.format=blender", f"data.path={path}", f"data.background={background}", "data.max_test_views=0",
        "grid.n_init=3000", "grid.cage_points=300", "grid.densify=false", "grid.prune=false",
        "train.iterations=300", *overrides])
    scene = load_scene(cfg.data)
    bg = scene.background.reshape(1, 1, 3)
    background_only = float(np.mean([-10 * math.log10(float(((img - bg) ** 2).mean())) for img in scene.train.images]))
    tr = Trainer(cfg, scene, "cpu")
    psnr = [tr.step()["psnr"] for _ in range(iterations)]
    return background_only, float(np.mean(psnr[-10:]))


@pytest.mark.slow
@pytest.mark.parametrize("background,overrides", [
    ("white", ()),
    ("black", ()),
    ("white", ("render.mesh=false",)),  # the NeuS branch alone
], ids=["white", "black", "white-neus-only"])
def test_colour_fits_a_small_object_on_a_constant_background(small_object_scene, background, overrides):
    background_only, reached = _train_psnr(small_object_scene, background, 200, *overrides)
    assert reached >= background_only + 5.0, (background, overrides, background_only, reached)


def test_rgb_activation_keeps_a_gradient_everywhere():
    h = torch.linspace(-60, 60, 2401, dtype=torch.float64, requires_grad=True)
    c = rgb_activation(h)
    (g,) = torch.autograd.grad(c.sum(), h)
    s = 1 / (1 + math.exp(-RGB_TAIL))
    assert float(g.min()) >= s * (1 - s) * (1 - 1e-9)
    inside = h.detach().abs() <= RGB_TAIL
    assert torch.allclose(c[inside], torch.sigmoid(h[inside]))  # a sigmoid where it has a usable slope
    assert torch.all(c[1:] > c[:-1])  # monotone, C1 at the joins (value and slope match)
    k = s * (1 - s)
    assert math.isclose(float(rgb_activation(torch.tensor(RGB_TAIL + 1.0))), s + k, rel_tol=1e-6)
    # float32: the plain sigmoid's gradient is exactly 0 at h = 20, where the old colour head sat
    h32 = torch.tensor([20.0, -20.0], requires_grad=True)
    (g32,) = torch.autograd.grad(rgb_activation(h32).sum(), h32)
    assert float(g32.min()) > 0.04
