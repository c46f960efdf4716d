"""CUDA only: the training step's device-side replacements of host syncs really do not synchronise.

Each op runs under ``torch.cuda.set_sync_debug_mode("error")``, which raises on any call that waits for the
device (``.item()``, ``nonzero``, blocking copies, ...), and its result is compared with the synchronising
form it replaced. The Warp-free helpers are tested without importing Warp, so the file also runs on a GPU
machine before Warp is installed.
"""
import contextlib

import pytest
import torch

from adele.strategy import refine

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")


@contextlib.contextmanager
def no_sync():
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        yield
    finally:
        torch.cuda.set_sync_debug_mode(0)


def test_cuda_covered_pixel_ids_and_pending_count():
    from adele.device import PendingInt
    from adele.render.mesh import covered_pixel_ids

    gen = torch.Generator(device="cuda").manual_seed(0)
    cover = torch.rand(4, 120, 160, device="cuda", generator=gen) < 0.2
    want = cover.reshape(-1).nonzero().squeeze(1)
    with no_sync():
        pc = PendingInt(cover.sum())
    n = pc.value()  # an event wait, outside the check
    with no_sync():
        got = covered_pixel_ids(cover, n)
    assert n == want.numel() and torch.equal(got, want)


def test_cuda_visible_faces_cameras_and_view_ids():
    from adele.cameras import Cameras, look_at
    from adele.render.mesh import pixel_ray_dirs, visible_faces

    ids = torch.randint(0, 500, (4, 30, 40), device="cuda").float()
    c2w = torch.stack([look_at((0, -1.2, 0.2), (0, 0, 0), up=(0, 0, 1)), look_at((1.2, 0, 0), (0, 0, 0), up=(0, 0, 1))])
    K = torch.tensor([[30.0, 0, 16], [0, 30.0, 12], [0, 0, 1]]).expand(2, 3, 3).contiguous()
    cams = Cameras(c2w, K, 32, 24).to("cuda")
    pre = cams.precompute()
    with no_sync():
        vis = visible_faces(ids, 499)
        sub = pre[torch.as_tensor([1, 0]).pin_memory().to("cuda", non_blocking=True)]
        dirs = pixel_ray_dirs(sub)
        proj = sub.full_proj()
    ref = torch.zeros(500, dtype=torch.bool, device="cuda")
    ref[ids.reshape(-1).long()] = True
    assert torch.equal(vis, ref[1:])
    assert torch.allclose(dirs, pixel_ray_dirs(cams[[1, 0]]), atol=1e-6)
    assert torch.allclose(proj, cams[[1, 0]].full_proj(), atol=1e-6)


def test_cuda_vertex_clip_and_visibility_marks():
    pytest.importorskip("warp")
    from adele.train.optim import clip_vertex_grads

    g = torch.randn(1000, 3, device="cuda")
    g[::7] = 0
    n = g.norm(dim=1)
    ref = g * (3.0 * n[n > 0].median() / n.clamp_min(1e-30)).clamp(max=1.0)[:, None]
    with no_sync():
        got = clip_vertex_grads(g, 3.0)
    assert torch.equal(got, ref)

    from adele.model.tetgrid import TetGrid

    grid = TetGrid(n_init=2000, cage_points=100, seed=0, device="cuda")
    face_tet = torch.randint(0, grid.num_tets, (3000,), device="cuda", dtype=torch.int32)
    mask = torch.rand(3000, device="cuda") < 0.3
    with no_sync():
        refine.mark_visible(grid, face_tet, mask=mask)
    want = torch.zeros(grid.num_points, dtype=torch.bool, device="cuda")
    want[grid.tets[face_tet[mask].long()].long().reshape(-1)] = True
    assert torch.equal(grid.vertex_active, want)


def test_cuda_march_start_does_not_sync_and_finishes_like_march_rays():
    pytest.importorskip("warp")
    from adele.ops.occupancy import GridSpec, march_rays, march_rays_start

    spec = GridSpec.around_roi(0.6, 32)
    gen = torch.Generator(device="cuda").manual_seed(1)
    o = torch.tensor([0.0, -1.5, 0.1], device="cuda").expand(512, 3).contiguous()
    d = torch.nn.functional.normalize(torch.randn(512, 3, device="cuda", generator=gen) * 0.2
                                      + torch.tensor([0.0, 1.0, 0.0], device="cuda"), dim=-1)
    jit = torch.rand(512, device="cuda", generator=gen)
    with no_sync():
        st = march_rays_start(o, d, spec, None, 0.01, 0.0, 10.0, 512, jit)
    got, want = st.finish(), march_rays(o, d, spec, None, 0.01, 0.0, 10.0, 512, jit)
    assert got.num_samples == want.num_samples > 0
    for k in ("ray_idx", "t", "dt", "ray_start", "ray_count"):
        assert torch.equal(getattr(got, k), getattr(want, k)), k
