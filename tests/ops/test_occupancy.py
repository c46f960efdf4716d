"""Occupancy grid kernels and the ray-marching sampler (adele.ops.occupancy) vs the float64 numpy
reference (adele.ops.reference.occupancy), invariants, and the OccupancyGrid update on an analytic sphere."""

import math

import numpy as np
import pytest
import torch

from adele.ops.occupancy import (
    ROI_BALL,
    ROI_CUBE,
    GridSpec,
    cells_to_points,
    ema_update,
    march_rays,
    pack_bits,
    query_occupancy,
    roi_intervals,
    unpack_bits,
)
from adele.ops.reference.occupancy import cell_index_ref, march_ref, pack_bits_ref, roi_interval_ref
from adele.render.neus import OccupancyGrid

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def random_rays(n, gen, inside_frac=0.2, dist=1.6):
    """Unit rays: most from a shell at distance ``dist`` aimed near the origin, some starting inside the ROI."""
    o = torch.randn(n, 3, generator=gen)
    o = o / o.norm(dim=-1, keepdim=True) * dist
    target = (torch.rand(n, 3, generator=gen) - 0.5) * 1.2
    m = torch.rand(n, generator=gen) < inside_frac
    o[m] = (torch.rand(int(m.sum()), 3, generator=gen) - 0.5) * 0.6
    d = target - o
    d[m] = torch.randn(int(m.sum()), 3, generator=gen)
    d = d / d.norm(dim=-1, keepdim=True)
    return o.contiguous(), d.contiguous()


def sphere_surface_cells(spec, radius):
    """Bool [res^3]: cells that the sphere |x| = radius passes through (min dist <= r <= max dist)."""
    res, c = spec.res, spec.cell
    idx = np.arange(res)
    lo = np.asarray(spec.lo)[:, None] + idx[None] * c  # [3,res]
    hi = lo + c
    I, J, K = np.meshgrid(idx, idx, idx, indexing="ij")
    los = np.stack([lo[0][I], lo[1][J], lo[2][K]], -1)
    his = np.stack([hi[0][I], hi[1][J], hi[2][K]], -1)
    near = np.clip(0.0, los, his)
    far = np.where(np.abs(los) > np.abs(his), los, his)
    dmin = np.linalg.norm(near, axis=-1)
    dmax = np.linalg.norm(far, axis=-1)
    return ((dmin <= radius) & (dmax >= radius)).reshape(-1), dmin.reshape(-1)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("roi_kind", [ROI_BALL, ROI_CUBE])
def test_roi_intervals_match_reference(device, roi_kind):
    gen = torch.Generator().manual_seed(1)
    o, d = random_rays(300, gen)
    spec = GridSpec.around_roi(0.6, 8, roi_kind)
    iv = roi_intervals(o.to(device), d.to(device), spec, near=0.05).cpu().numpy()
    for r in range(o.shape[0]):
        ta, tb = roi_interval_ref(o[r].numpy(), d[r].numpy(), spec, near=0.05)
        if tb > ta + 1e-5:
            assert iv[r, 1] > iv[r, 0]
            np.testing.assert_allclose(iv[r], [ta, tb], atol=2e-5)
        elif tb < ta - 1e-5:
            assert not iv[r, 1] > iv[r, 0]


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("roi_kind", [ROI_BALL, ROI_CUBE])
def test_march_matches_reference(device, roi_kind):
    gen = torch.Generator().manual_seed(2)
    spec = GridSpec.around_roi(0.6, 8, roi_kind)
    occ = torch.rand(spec.num_cells, generator=gen) < 0.5
    bits = torch.from_numpy(pack_bits_ref(occ.numpy(), spec))
    o, d = random_rays(400, gen)
    jit = torch.rand(400, generator=gen)
    step = 0.0137
    smp = march_rays(o.to(device), d.to(device), spec, bits.to(device), step, near=0.0, max_samples=40, jitter=jit.to(device))
    ri_ref, t_ref, _, cnt_ref = march_ref(o.numpy(), d.numpy(), spec, occ.numpy(), step, max_samples=40, jitter=jit.numpy())
    cnt = smp.ray_count.cpu().numpy()
    start = smp.ray_start.cpu().numpy()
    t = smp.t.cpu().numpy()
    assert smp.num_samples == int(cnt.sum()) and (cnt_ref > 0).sum() > 100
    np.testing.assert_array_equal(start, np.concatenate([[0], np.cumsum(cnt)[:-1]]))
    # identical except possibly rays where a float32 midpoint lands within rounding of a cell boundary
    same = cnt == cnt_ref
    assert same.mean() > 0.99, f"{(~same).sum()} rays differ"
    start_ref = np.concatenate([[0], np.cumsum(cnt_ref)[:-1]])
    for r in np.nonzero(same & (cnt > 0))[0]:
        np.testing.assert_allclose(t[start[r] : start[r] + cnt[r]], t_ref[start_ref[r] : start_ref[r] + cnt[r]], atol=2e-5)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("roi_kind", [ROI_BALL, ROI_CUBE])
def test_march_invariants(device, roi_kind):
    gen = torch.Generator().manual_seed(3)
    spec = GridSpec.around_roi(0.6, 16, roi_kind)
    occ = torch.rand(spec.num_cells, generator=gen) < 0.7
    bits = pack_bits(occ.float().to(device), 0.5, spec)
    o, d = random_rays(500, gen)
    o, d = o.to(device), d.to(device)
    cap = 25
    smp = march_rays(o, d, spec, bits, 0.004, max_samples=cap, jitter=torch.rand(500, generator=gen).to(device))
    cnt = smp.ray_count.cpu()
    assert int(cnt.max()) == cap  # the cap binds for this step size ...
    assert (cnt <= cap).all()  # ... and is never exceeded
    ri = smp.ray_idx.long()
    assert (ri[1:] >= ri[:-1]).all()
    assert torch.equal(torch.bincount(ri, minlength=500).cpu().int(), cnt)
    same = ri[1:] == ri[:-1]
    assert (smp.t[1:][same] > smp.t[:-1][same]).all()
    assert torch.all(smp.dt == 0.004)
    # whole interval inside the ROI
    for sgn in (-0.5, 0.5):
        x = (o[ri] + (smp.t + sgn * smp.dt)[:, None] * d[ri]).double()
        if roi_kind == ROI_BALL:
            assert (x.norm(dim=-1) <= 0.6 + 1e-5).all()
        else:
            assert (x.abs() <= 0.6 + 1e-5).all()
    # every sample's midpoint is in an occupied cell
    xm = (o[ri] + smp.t[:, None] * d[ri]).contiguous()
    assert query_occupancy(xm, bits, spec).all()
    # deterministic
    smp2 = march_rays(o, d, spec, bits, 0.004, max_samples=cap, jitter=None)
    smp3 = march_rays(o, d, spec, bits, 0.004, max_samples=cap, jitter=None)
    assert torch.equal(smp2.t, smp3.t) and torch.equal(smp2.ray_idx, smp3.ray_idx)


def test_march_default_cap_and_near_far():
    spec = GridSpec.around_roi(0.6, 4, ROI_CUBE)
    o = torch.tensor([[-2.0, 0.1, 0.2], [-2.0, 0.1, 0.2]])
    d = torch.tensor([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    smp = march_rays(o, d, spec, None, 1e-4)  # 12000 candidate steps, default cap 1280
    assert smp.ray_count.tolist() == [1280, 1280]
    smp = march_rays(o, d, spec, None, 0.01, near=1.7, far=2.3)
    assert smp.ray_count.tolist() == [60, 60]
    assert float(smp.t.min()) >= 1.7 and float(smp.t.max()) <= 2.3


@pytest.mark.parametrize("device", DEVICES)
def test_pack_unpack_query(device):
    gen = torch.Generator().manual_seed(4)
    spec = GridSpec.around_roi(0.6, 7)  # 343 cells: last word partially used
    occs = torch.rand(spec.num_cells, generator=gen)
    bits = pack_bits(occs.to(device), 0.3, spec)
    np.testing.assert_array_equal(bits.cpu().numpy(), pack_bits_ref((occs > 0.3).numpy(), spec))
    assert torch.equal(unpack_bits(bits, spec).cpu().reshape(-1), occs > 0.3)
    x = (torch.rand(2000, 3, generator=gen) - 0.5) * 1.5  # some points outside the grid
    q = query_occupancy(x.to(device), bits, spec).cpu().numpy()
    c = cell_index_ref(x.numpy(), spec)
    want = np.where(c >= 0, (occs > 0.3).numpy()[np.maximum(c, 0)], False)
    assert (q == want).mean() > 0.999 and (c < 0).any()


@pytest.mark.parametrize("device", DEVICES)
def test_ema_update_and_cells_to_points(device):
    gen = torch.Generator().manual_seed(5)
    spec = GridSpec.around_roi(0.6, 6)
    occs = torch.rand(spec.num_cells, generator=gen)
    cells = torch.randint(0, spec.num_cells, (150,), generator=gen, dtype=torch.int32)  # with duplicates
    vals = torch.rand(150, generator=gen)
    got = occs.clone().to(device)
    ema_update(got, cells.to(device), vals.to(device), 0.9)
    want = occs.clone()
    for c in torch.unique(cells).tolist():
        want[c] = max(occs[c].item() * 0.9, vals[cells == c].max().item())
    torch.testing.assert_close(got.cpu(), want, rtol=1e-6, atol=1e-7)
    u = torch.rand(150, 3, generator=gen)
    x = cells_to_points(cells.to(device), u.to(device), spec).cpu()
    np.testing.assert_array_equal(cell_index_ref(x.double().numpy() , spec)[(u > 1e-3).all(1) & (u < 1 - 1e-3).all(1)],
                                  cells.numpy()[(u > 1e-3).all(1) & (u < 1 - 1e-3).all(1)])


def test_bad_inputs():
    spec = GridSpec.around_roi(0.6, 4)
    o = torch.zeros(3, 3)
    d = torch.ones(3, 3)
    with pytest.raises(TypeError, match="rays_o"):
        march_rays(o.double(), d, spec, None, 0.01)
    with pytest.raises(ValueError, match="rays_d"):
        march_rays(o, d[:2], spec, None, 0.01)
    with pytest.raises(ValueError, match="step"):
        march_rays(o, d, spec, None, 0.0)
    with pytest.raises(ValueError, match="bits"):
        march_rays(o, d, spec, torch.zeros(99, dtype=torch.int32), 0.01)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("inv_s", [20.0, 2000.0])
def test_grid_update_sphere(device, inv_s):
    """Cells far outside the sphere become empty (large s); a cell the surface passes through is never
    culled, through warm-up and later partial updates."""
    radius = 0.37
    sdf_fn = lambda x: x.norm(dim=-1) - radius  # noqa: E731
    grid = OccupancyGrid(roi_radius=0.6, resolution=32, warmup_steps=32).to(device)
    surf, dmin = sphere_surface_cells(grid.spec, radius)
    gen = torch.Generator(device=device).manual_seed(6)
    for it in range(0, 112, 16):
        assert grid.update(sdf_fn, torch.tensor(inv_s), it, generator=gen)
        occ = grid.binary().reshape(-1).cpu().numpy()
        assert occ[surf].all(), f"iteration {it}: {np.sum(~occ[surf])} surface cells culled"
    assert not grid.update(sdf_fn, torch.tensor(inv_s), 113)  # not an update iteration
    assert not grid.update(sdf_fn, torch.tensor(inv_s), 96)  # already updated at this iteration
    if inv_s > 1000:
        far = dmin > radius + 0.08
        assert not occ[far].any()
        assert occ.mean() < 0.35
    # interior cells stay occupied (instant-nsr-pl alpha -> 1 inside)
    assert occ[(dmin + math.sqrt(3) * grid.spec.cell) < radius - 0.05].all()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cpu_cuda_agreement():
    gen = torch.Generator().manual_seed(7)
    spec = GridSpec.around_roi(0.6, 16)
    occ = torch.rand(spec.num_cells, generator=gen)
    bits = pack_bits(occ, 0.4, spec)
    assert torch.equal(bits, pack_bits(occ.cuda(), 0.4, spec).cpu())
    o, d = random_rays(1000, gen)
    a = march_rays(o, d, spec, bits, 0.005)
    b = march_rays(o.cuda(), d.cuda(), spec, bits.cuda(), 0.005)
    same = a.ray_count == b.ray_count.cpu()
    assert same.float().mean() > 0.995
    if bool(same.all()):
        torch.testing.assert_close(a.t, b.t.cpu(), atol=2e-5, rtol=0)


def test_grid_cull_interior():
    radius = 0.37
    sdf_fn = lambda x: x.norm(dim=-1) - radius  # noqa: E731
    grid = OccupancyGrid(roi_radius=0.6, resolution=32, cull_interior=True)
    surf, dmin = sphere_surface_cells(grid.spec, radius)
    grid.update(sdf_fn, torch.tensor(2000.0), 0)
    occ = grid.binary().reshape(-1).numpy()
    assert occ[surf].all()
    assert not occ[(dmin + math.sqrt(3) * grid.spec.cell) < radius - 0.08].any()
