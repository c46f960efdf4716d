"""Passes of several micro-batches (``train.pass_pixels``): how many micro-batches a pass takes, and that a
pass computes the same loss and gradient as its micro-batches one by one (CPU)."""

import pytest
import torch

from adele.config import load_config
from adele.train.schedule import Schedule

from .test_trainer import TINY, scene  # noqa: F401 - the module-scoped scene fixture


@pytest.mark.parametrize("accum,batch,pixels,budget,merge,expected", [
    (4, 4, 400 * 300, 2_000_000, True, 4),   # DTU 400x300: the 16 images of a step in one pass
    (4, 4, 800 * 600, 2_000_000, True, 1),   # DTU 800x600: a micro-batch at a time
    (4, 4, 200 * 200, 2_000_000, True, 4),
    (4, 4, 400 * 600, 2_000_000, True, 2),   # 2 x 4 x 240k = 1.92M fits, 4 x would not
    (3, 2, 1000, 10**9, True, 3),
    (6, 1, 1000, 4000, True, 3),             # the largest divisor of 6 that fits: 3 (4 fits the budget, not 6)
    (4, 4, 1000, 0, True, 1),                # 0 = one at a time
    (4, 4, 1000, 10**9, False, 1),           # merging not allowed (distributed, per-image embeddings)
    (1, 4, 1000, 10**9, True, 1),
    (4, 4, 10**7, 2_000_000, True, 1),       # one micro-batch over the budget still runs
])
def test_micro_batches_per_pass(accum, batch, pixels, budget, merge, expected):
    cfg = load_config(None, [f"train.grad_accum={accum}", f"train.batch_images={batch}", f"train.pass_pixels={budget}"])
    assert Schedule(cfg).micro_batches_per_pass(pixels, merge=merge) == expected


def _rays(n, seed):
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(n, 3, generator=g)
    d = d / d.norm(dim=-1, keepdim=True)
    o = -1.5 * d + 0.1 * torch.randn(n, 3, generator=g)
    return {"rays_o": o.contiguous(), "rays_d": d.contiguous(), "rgb": torch.rand(n, 3, generator=g),
            "mask": (torch.rand(n, generator=g) > 0.5).float()}, torch.rand(n, generator=g)


def test_volumetric_pass_is_the_mean_of_its_micro_batches():
    """volumetric_step over two micro-batches of rays at once (groups=2) gives the mean of their losses, the
    eikonal term averaged per micro-batch, and the same parameter gradient; the ray batch takes one update per
    micro-batch."""
    from adele.render.neus import DynamicRayBatch, OccupancyGrid
    from adele.render.volumetric import volumetric_step

    class Quadric(torch.nn.Module):  # f = a |x|^2 - r: |grad f| = 2 a |x| varies over the samples
        def __init__(self):
            super().__init__()
            self.a = torch.nn.Parameter(torch.tensor(1.3))
            self.r = torch.nn.Parameter(torch.tensor(0.12))
            self.c = torch.nn.Parameter(torch.tensor([0.2, 0.5, 0.7]))

        def forward(self, x):
            return self.a * (x * x).sum(-1) - self.r, x

    net = Quadric()

    def color_fn(feat, d, nrm):
        return torch.sigmoid(net.c + nrm)

    inv_s = torch.nn.Parameter(torch.tensor(0.3))
    occ = OccupancyGrid(roi_radius=0.6, resolution=16, step_size=0.02)
    b1, j1 = _rays(24, 1)
    b2, j2 = _rays(24, 2)
    params = list(net.parameters()) + [inv_s]

    def run(batch, jit, groups, rb):
        for p in params:
            p.grad = None
        losses, out = volumetric_step(net, color_fn, inv_s, occ, batch, 0, ray_batch=rb, jitter=jit, near=0.1,
                                      far=4.0, update_grid=False, groups=groups)
        losses["loss"].backward()
        return losses, out, [p.grad.clone() for p in params]

    l1, o1, g1 = run(b1, j1, 1, None)
    l2, o2, g2 = run(b2, j2, 1, None)
    assert o1["num_samples"] > 0 and o2["num_samples"] > 0
    assert o1["num_samples"] != o2["num_samples"]  # unequal sample counts: a pooled eikonal mean would differ
    both = {k: torch.cat([b1[k], b2[k]]) for k in b1}
    rb = DynamicRayBatch(start_rays=24, target_samples=4096, max_rays=256, min_rays=8)
    lp, op, gp = run(both, torch.cat([j1, j2]), 2, rb)
    for k in ("loss", "photo", "mask", "eikonal", "psnr"):
        mean = 0.5 * (float(l1[k].detach()) + float(l2[k].detach()))
        assert float(lp[k].detach()) == pytest.approx(mean, rel=1e-5, abs=1e-7), k
    for a, b, c in zip(g1, g2, gp):
        torch.testing.assert_close(c, 0.5 * (a + b), rtol=1e-4, atol=1e-6)
    ref = DynamicRayBatch(start_rays=24, target_samples=4096, max_rays=256, min_rays=8)
    for _ in range(2):
        ref.update(op["num_samples"] / 2, 24)
    assert rb.num_rays == ref.num_rays


def test_batch_psnr_of_a_pass_is_the_mean_of_its_micro_batches():
    from adele.eval.metrics import batch_psnr

    g = torch.Generator().manual_seed(0)
    rgb, gt = torch.rand(4, 5, 6, 3, generator=g), torch.rand(4, 5, 6, 3, generator=g)
    parts = [batch_psnr(rgb[k:k + 2], gt[k:k + 2]) for k in (0, 2)]
    assert float(batch_psnr(rgb, gt, groups=2)) == pytest.approx(float(sum(parts) / 2), rel=1e-6)
    assert float(batch_psnr(rgb, gt, groups=2)) != pytest.approx(float(batch_psnr(rgb, gt)), rel=1e-6)


def test_trainer_pass_matches_micro_batches_one_by_one(scene):  # noqa: F811
    """A step with both micro-batches in one pass has the loss and gradients of the same step one micro-batch
    at a time (mesh branch without random draws: no offset jitter, no volumetric rays)."""
    from adele.train.trainer import Trainer

    extra = ["train.grad_accum=2", "train.batch_images=2", "render.volumetric=false", "render.offset_sampling=false"]
    grads, losses = [], []
    for budget in (0, 10**9):
        cfg = load_config(None, TINY + extra + [f"train.pass_pixels={budget}"])
        tr = Trainer(cfg, scene, "cpu")
        assert tr.pass_size == (1 if budget == 0 else 2)
        seen = {}
        step = tr.optimizer.step

        def capture(*a, **k):
            seen.update({(gi, i): p.grad.clone() for gi, g in enumerate(tr.optimizer.param_groups)
                         for i, p in enumerate(g["params"]) if p.grad is not None})
            return step(*a, **k)

        tr.optimizer.step = capture
        st = tr.step()
        losses.append((st["loss"], st["psnr"]))
        grads.append(seen)
    assert losses[0] == pytest.approx(losses[1], rel=1e-5)  # the loss and the logged PSNR
    assert grads[0].keys() == grads[1].keys() and grads[0]
    for k in grads[0]:
        torch.testing.assert_close(grads[1][k], grads[0][k], rtol=1e-3, atol=1e-6)


@pytest.mark.parametrize("extra", [
    ["render.mesh=false"],                              # volumetric only: the pass's rays, no mesh
    ["model.embedding_dim=4"],                          # per-image embeddings: one micro-batch at a time
    [],                                                 # both branches
])
def test_trainer_steps_with_passes(scene, extra):  # noqa: F811
    """Steps with two micro-batches per step run in every branch combination; passes merge only where allowed."""
    from adele.train.trainer import Trainer

    cfg = load_config(None, TINY + ["train.grad_accum=2"] + extra)
    tr = Trainer(cfg, scene, "cpu")
    assert tr.pass_size == (1 if "model.embedding_dim=4" in extra else 2)
    for _ in range(2):
        st = tr.step()
        assert st["loss"] == st["loss"] and st["loss"] > 0  # finite
    if cfg.render.volumetric:
        assert st["vol_samples"] > 0


@pytest.mark.parametrize("config,pixels,expected", [
    ("dtu.yaml", 400 * 300, 4),             # the 400x300 copy: one pass per step
    ("dtu.yaml", 800 * 600, 1),
    ("dtu.yaml", 1600 * 1200, 1),           # full-size DTU
    ("memory_saving.yaml", 400 * 300, 1),   # the memory-saving variant keeps one micro-batch at a time
    ("nerf_synthetic.yaml", 200 * 200, 4),
])
def test_shipped_configs_pass_sizes(config, pixels, expected):
    import os

    from adele.config import CONFIG_DIR

    cfg = load_config(os.path.join(CONFIG_DIR, config))
    assert Schedule(cfg).micro_batches_per_pass(pixels) == expected
