"""Hash grid: tcnn formulas, torch vs Warp back ends, float64 gradcheck incl. double backward."""

import math

import numpy as np
import pytest
import torch

from adele.model.hashgrid import HashGrid, _corner_indices, _HashGridTorchFn
from adele.ops import tuning
from adele.ops.reference.hashgrid import encode_reference, grid_levels, per_level_scale_from_resolutions

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
BACKENDS = ["torch", "warp"]
SMALL = dict(n_levels=3, log2_hashmap_size=6, base_resolution=3, per_level_scale=2.0)  # hand case
MEDIUM = dict(n_levels=6, log2_hashmap_size=12, base_resolution=4, max_resolution=64)


# ---------------------------------------------------------------------------------------------
# independent scalar implementation of the tcnn rules (python ints, numpy float32 positions)
# ---------------------------------------------------------------------------------------------

def _scalar_corners(u_row, lv):
    """[(table row, weight)] for the 8 corners of one point at one level."""
    s = np.float32(lv.scale)
    pos = [np.float32(np.float32(c) * s) + np.float32(0.5) for c in u_row]  # float32 mul, then add
    cell = [int(math.floor(float(p))) for p in pos]
    frac = [float(p) - math.floor(float(p)) for p in pos]
    res, size = lv.resolution, lv.size
    out = []
    for corner in range(8):
        b = [(corner >> d) & 1 for d in range(3)]
        c = [cell[d] + b[d] for d in range(3)]
        w = 1.0
        for d in range(3):
            w *= frac[d] if b[d] else 1.0 - frac[d]
        if res ** 3 <= size:
            idx = (c[0] + c[1] * res + c[2] * res * res) % size
        else:
            h = (c[0] * 1) % 2 ** 32
            h ^= (c[1] * 2654435761) % 2 ** 32
            h ^= (c[2] * 805459861) % 2 ** 32
            idx = h % size
        out.append((lv.offset + idx, w))
    return out


def _scalar_features(u, levels, table):
    u = u.detach().cpu().float().numpy()
    t = table.detach().cpu().double().numpy()
    rows = []
    for ur in u:
        feats = []
        for lv in levels:
            acc = np.zeros(t.shape[1])
            for idx, w in _scalar_corners(ur, lv):
                acc += w * t[idx]
            feats.append(acc)
        rows.append(np.concatenate(feats))
    return torch.tensor(np.stack(rows))


def _away_from_cell_faces(u, levels, margin=0.02):
    """Mask of points whose fractional cell coordinate is in [margin, 1-margin] on every level."""
    keep = torch.ones(u.shape[0], dtype=torch.bool)
    for lv in levels:
        pos = u.double() * lv.scale + 0.5
        f = pos - torch.floor(pos)
        keep &= ((f > margin) & (f < 1 - margin)).all(-1)
    return keep


def _points(n, gen, lo=-0.6, hi=0.6):
    return torch.rand(n, 3, generator=gen) * (hi - lo) + lo


# ---------------------------------------------------------------------------------------------
# formulas
# ---------------------------------------------------------------------------------------------

def test_level_table_paper_config():
    b = math.exp(math.log(2048 / 32) / 15)
    assert per_level_scale_from_resolutions(32, 2048, 16) == pytest.approx(b, rel=1e-15)
    lv = grid_levels(16, 19, 32, None, 2048)
    # hand computed: scale_l = 32 b^l - 1 -> 31, 41.22, 54.72, 72.52, 96.01; res = ceil(scale) + 1
    assert [x.resolution for x in lv[:5]] == [32, 43, 56, 74, 98]
    assert lv[0].scale == 31.0
    # 32^3, 43^3 = 79507 -> multiple of 8, 56^3, 74^3 = 405224 <= 2^19; 98^3 > 2^19 -> hashed
    assert [x.size for x in lv[:5]] == [32768, 79512, 175616, 405224, 524288]
    assert [x.dense for x in lv] == [True] * 4 + [False] * 12
    assert all(x.size == 2 ** 19 for x in lv[4:])
    assert [x.offset for x in lv[:6]] == [0, 32768, 112280, 287896, 693120, 1217408]
    assert lv[-1].offset + lv[-1].size == 6984576
    for x in lv:
        assert x.scale == pytest.approx(32 * b ** x.level - 1, rel=2e-6)
        assert x.resolution == math.ceil(x.scale) + 1
    g = HashGrid()
    assert tuple(g.table.shape) == (6984576, 2) and g.output_dim == 32


def test_level_table_small_hand_case():
    lv = grid_levels(**SMALL)
    assert [x.scale for x in lv] == [2.0, 5.0, 11.0]  # 3 * 2^l - 1
    assert [x.resolution for x in lv] == [3, 6, 12]
    assert [x.size for x in lv] == [32, 64, 64]  # 27 -> 32 (multiple of 8); 216, 1728 > 64 -> T
    assert [x.dense for x in lv] == [True, False, False]
    assert [x.offset for x in lv] == [0, 32, 96]


def test_hash_function_hand_values():
    # corner (1, 2, 3) of a hashed level with T = 2^19, computed by hand:
    # 2 * 2654435761 = 5308871522 -> mod 2^32 = 1013904226 ; 3 * 805459861 = 2416379583
    # 1 ^ 1013904226 ^ 2416379583 = 2892625372 -> mod 2^19 = 2892625372 - 5517 * 524288 = 128476
    assert (1 ^ 1013904226 ^ 2416379583) == 2892625372
    lv = grid_levels(16, 19, 32, None, 2048)[4]
    pts = _scalar_corners([0.0, 0.0, 0.0], lv)  # sanity: corner 0 of cell (0,0,0) is row offset + 0
    assert pts[0][0] == lv.offset
    g = HashGrid()
    tl = g._torch_levels()
    # find u whose level-4 cell is (1, 2, 3): pos = u * s + 0.5 in [c, c+1) -> u = (c + 0.25) / s
    s = lv.scale
    u = torch.tensor([[(1 + 0.25) / s, (2 + 0.25) / s, (3 + 0.25) / s]], dtype=torch.float32)
    idx, _ = _corner_indices(u, tl)
    assert int(idx[0, 4, 0]) == lv.offset + 128476  # idx [corner, level, point]


def test_corner_indices_match_scalar_rules():
    gen = torch.Generator().manual_seed(1)
    for cfg in (SMALL, dict()):
        g = HashGrid(**cfg)
        u = torch.cat([torch.rand(64, 3, generator=gen), torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [1.0, 0.0, 0.5]])])
        idx, _ = _corner_indices(u, g._torch_levels())
        for p in range(u.shape[0]):
            for li, lv in enumerate(g.levels):
                want = [r for r, _ in _scalar_corners(u[p].numpy(), lv)]
                # _corner_indices: idx[corner, level, point], corner id = bx + 2 by + 4 bz
                got = idx[:, li, p].tolist()
                assert got == want, (cfg, p, li)


@pytest.mark.parametrize("backend", BACKENDS)
def test_features_match_scalar_rules(backend):
    gen = torch.Generator().manual_seed(2)
    for cfg in (SMALL, dict()):
        g = HashGrid(**cfg, backend=backend)
        with torch.no_grad():  # distinct, exactly representable row values: a wrong index shows
            n = g.n_entries
            g.table[:, 0] = torch.arange(n, dtype=torch.float32)
            g.table[:, 1] = -0.5 * torch.arange(n, dtype=torch.float32) + 7.0
        u = torch.cat([torch.rand(40, 3, generator=gen), torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])])
        got = g.encode_normalized(u).double()
        want = _scalar_features(u, g.levels, g.table)
        assert torch.allclose(got, want, rtol=2e-6, atol=1e-3), (got - want).abs().max()


def test_init_range_and_normalisation():
    g = HashGrid(**MEDIUM)
    t = g.table.detach()
    assert t.abs().max() <= 1e-4
    assert abs(t.mean().item()) < 3e-6 and t.std().item() == pytest.approx(1e-4 / math.sqrt(3), rel=0.05)
    x = torch.tensor([[-0.6, 0.0, 0.6], [0.0, 0.3, -0.3], [2.0, -5.0, 0.1]])
    u = g.normalize(x)
    assert torch.allclose(u, torch.tensor([[0.0, 0.5, 1.0], [0.5, 0.75, 0.25], [1.0, 0.0, 0.5 + 0.1 / 1.2]]), atol=1e-6)
    g2 = HashGrid(**MEDIUM, aabb=[[0.0, 0.0, 0.0], [2.0, 1.0, 4.0]])
    assert torch.allclose(g2.normalize(torch.tensor([[1.0, 0.5, 1.0]])), torch.tensor([[0.5, 0.5, 0.25]]))


# ---------------------------------------------------------------------------------------------
# torch back end vs reference; gradcheck
# ---------------------------------------------------------------------------------------------

def test_torch_backend_matches_reference_float64():
    gen = torch.Generator().manual_seed(3)
    g = HashGrid(**MEDIUM).double()
    with torch.no_grad():
        g.table.uniform_(-1, 1, generator=gen)
    u = torch.cat([torch.rand(300, 3, generator=gen, dtype=torch.float64),
                   torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]], dtype=torch.float64)]).requires_grad_(True)
    go = torch.randn(u.shape[0], g.output_dim, generator=gen, dtype=torch.float64)
    out = g.encode_normalized(u)
    ref = encode_reference(u, g.table, g.levels)
    assert torch.allclose(out, ref, atol=1e-12)
    gu, gt = torch.autograd.grad(out, (u, g.table), go)
    ru, rt = torch.autograd.grad(ref, (u, g.table), go)
    assert torch.allclose(gu, ru, atol=1e-9) and torch.allclose(gt, rt, atol=1e-12)


def test_torch_gradcheck_and_double_backward_float64():
    gen = torch.Generator().manual_seed(4)
    g = HashGrid(**SMALL).double()
    with torch.no_grad():
        g.table.uniform_(-1, 1, generator=gen)
    u = torch.rand(64, 3, generator=gen, dtype=torch.float64)
    u = u[_away_from_cell_faces(u, g.levels, 0.05)][:5].clone().requires_grad_(True)
    assert u.shape[0] == 5
    table = g.table.detach().clone().requires_grad_(True)
    lv = g._torch_levels()

    def f(uu, tt):
        return _HashGridTorchFn.apply(uu, tt, lv)

    assert torch.autograd.gradcheck(f, (u, table), eps=1e-6, atol=1e-6)
    assert torch.autograd.gradgradcheck(f, (u, table), eps=1e-6, atol=1e-6)

    # through world coordinates (normalisation) as the SDF network uses it
    x = (u.detach() * 1.2 - 0.6).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda xx: g(xx), (x,), eps=1e-6, atol=1e-6)


# ---------------------------------------------------------------------------------------------
# torch vs Warp
# ---------------------------------------------------------------------------------------------

@pytest.mark.parametrize("device", DEVICES)
def test_backends_agree(device):
    gen = torch.Generator().manual_seed(5)
    g = HashGrid().to(device)
    with torch.no_grad():
        g.table.copy_((torch.rand(g.table.shape, generator=gen) * 2 - 1).to(device))
    x0 = torch.cat([_points(4096, gen, -0.65, 0.65), torch.tensor([[0.6, 0.6, 0.6], [-0.6, -0.6, -0.6]])]).to(device)
    go = torch.randn(x0.shape[0], g.output_dim, generator=gen).to(device)
    res = {}
    for be in BACKENDS:
        x = x0.clone().requires_grad_(True)
        g.table.grad = None
        out = g(x, backend=be)
        out.backward(go)
        res[be] = (out.detach(), g.table.grad.clone(), x.grad.clone())
    (ot, tt, xt), (ow, tw, xw) = res["torch"], res["warp"]
    assert (ot - ow).abs().max() <= 1e-6
    assert (tt - tw).abs().max() <= 1e-5 * max(1.0, tt.abs().max().item())
    assert (xt - xw).abs().max() <= 1e-5 * max(1.0, xt.abs().max().item())
    assert xt.abs().max() > 1.0  # the comparison is not vacuous


@pytest.mark.parametrize("device", DEVICES)
def test_warp_double_backward_matches_float64_reference(device):
    gen = torch.Generator().manual_seed(6)
    g = HashGrid(**MEDIUM).to(device)
    with torch.no_grad():
        g.table.copy_((torch.rand(g.table.shape, generator=gen) * 2 - 1).to(device))
    x0 = _points(400, gen, -0.55, 0.55).to(device)
    w0 = torch.randn(g.output_dim, generator=gen).to(device)

    def run(backend, dtype):
        x = x0.to(dtype).clone().requires_grad_(True)
        w = w0.to(dtype).clone().requires_grad_(True)
        table = g.table.detach().to(dtype).clone().requires_grad_(True)
        u = g.normalize(x)
        if backend == "ref":
            f = encode_reference(u, table, g.levels)
        else:
            from adele.ops.hashgrid_warp import WarpLevels, hashgrid_encode_warp

            lv = WarpLevels(g._lv_scale, g._lv_res, g._lv_size, g._lv_off, g._lv_dense, g.n_entries)
            f = hashgrid_encode_warp(u.contiguous(), table, lv)
        s = torch.tanh(f @ w)  # grad_output of the grid depends on the parameters
        (gr,) = torch.autograd.grad(s.sum(), x, create_graph=True)
        loss = ((gr.norm(dim=-1) - 1) ** 2).mean() + 1e-3 * (gr * torch.sin(3 * x)).sum()
        return [gr.detach()] + [t.double() for t in torch.autograd.grad(loss, (table, w, x))]

    got = run("warp", torch.float32)
    want = run("ref", torch.float64)
    for name, a, b in zip(["grad", "d_table", "d_w", "d_x"], got, want):
        err = (a.double() - b).abs().max() / b.abs().max()
        assert err < 1e-4, (name, err.item())  # float32 vs float64 rounding (formula errors are O(1))


@pytest.mark.parametrize("backend", BACKENDS)
def test_outside_points_are_clamped(backend):
    g = HashGrid(**MEDIUM, backend=backend)
    with torch.no_grad():
        g.table.uniform_(-1, 1)
    x = torch.tensor([[0.9, 0.1, -0.2], [-3.0, 0.7, 0.65], [0.1, 0.2, 0.3]], requires_grad=True)
    xc = torch.max(torch.min(x.detach(), torch.tensor(0.6)), torch.tensor(-0.6))
    out = g(x)
    assert torch.allclose(out, g(xc), atol=1e-7)
    out.sum().backward()
    assert x.grad[0, 0] == 0 and (x.grad[1] == 0).all() and (x.grad[2] != 0).all()


@pytest.mark.parametrize("backend", BACKENDS)
def test_empty_and_batched_shapes(backend):
    g = HashGrid(**MEDIUM, backend=backend)
    x = torch.zeros(0, 3, requires_grad=True)
    out = g(x)
    assert out.shape == (0, g.output_dim)
    out.sum().backward()
    xb = torch.rand(2, 5, 3) - 0.5
    assert g(xb).shape == (2, 5, g.output_dim)
    assert torch.equal(g(xb).reshape(10, -1), g(xb.reshape(10, 3)))


def test_validation_errors():
    g = HashGrid(**MEDIUM)
    with pytest.raises(ValueError, match="backend"):
        g.set_backend("cuda")
    with pytest.raises(ValueError, match=r"\[\.\.\., 3\]"):
        g(torch.zeros(4, 2))
    with pytest.raises(ValueError, match="aabb"):
        HashGrid(**MEDIUM, aabb=[[0, 0, 0], [1, -1, 1]])
    with pytest.raises(TypeError, match="float32"):
        g.double()(torch.zeros(3, 3, dtype=torch.float64), backend="warp")
    from adele.ops.hashgrid_warp import WarpLevels, hashgrid_encode_warp

    g = HashGrid(**MEDIUM)
    lv = WarpLevels(g._lv_scale, g._lv_res, g._lv_size, g._lv_off, g._lv_dense, g.n_entries)
    with pytest.raises(ValueError, match="x"):
        hashgrid_encode_warp(torch.zeros(4, 2), g.table, lv)
    with pytest.raises(ValueError, match="rows"):
        hashgrid_encode_warp(torch.zeros(4, 3), g.table[:-8], lv)


def test_state_dict_round_trip():
    a = HashGrid(**MEDIUM, aabb=[[-1.0, -0.5, -0.25], [1.0, 0.5, 0.25]])
    b = HashGrid(**MEDIUM)
    sd = a.state_dict()
    assert set(sd) == {"table", "aabb"}
    b.load_state_dict(sd)
    x = torch.rand(50, 3) - 0.5
    assert torch.equal(a(x), b(x))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("backend", BACKENDS)
def test_cpu_cuda_agree(backend):
    gen = torch.Generator().manual_seed(7)
    g = HashGrid(backend=backend)
    with torch.no_grad():
        g.table.uniform_(-1, 1, generator=gen)
    x = _points(2048, gen)
    go = torch.randn(2048, g.output_dim, generator=gen)
    outs = []
    for dev in ("cpu", "cuda"):
        gd = g.to(dev)
        xd = x.detach().to(dev).requires_grad_(True)  # a fresh leaf per device
        gd.table.grad = None
        o = gd(xd)
        o.backward(go.to(dev))
        # clone: on the CPU pass .cpu() is no copy, and g.to("cuda") would move the grad it aliases
        outs.append((o.detach().cpu().clone(), gd.table.grad.cpu().clone(), xd.grad.cpu().clone()))
    (o0, t0, x0), (o1, t1, x1) = outs
    assert (o0 - o1).abs().max() <= 1e-6
    assert (t0 - t1).abs().max() <= 1e-5 * max(1.0, t0.abs().max().item())
    assert (x0 - x1).abs().max() <= 1e-5 * max(1.0, x0.abs().max().item())


def test_double_backward_with_frozen_table():
    # e.g. a frozen grid: grad_output / x get second-order gradients, the table none
    gen = torch.Generator().manual_seed(8)
    g = HashGrid(**MEDIUM)
    with torch.no_grad():
        g.table.uniform_(-1, 1, generator=gen)
    g.table.requires_grad_(False)
    x0 = _points(300, gen, -0.55, 0.55)
    w0 = torch.randn(g.output_dim, generator=gen)
    res = {}
    for be in BACKENDS:
        x = x0.clone().requires_grad_(True)
        w = w0.clone().requires_grad_(True)
        (gr,) = torch.autograd.grad(torch.tanh(g(x, backend=be) @ w).sum(), x, create_graph=True)
        res[be] = torch.autograd.grad(((gr.norm(dim=-1) - 1) ** 2).mean(), (w, x))
    for a, b in zip(res["torch"], res["warp"]):
        assert (a - b).abs().max() <= 1e-4 * b.abs().max()


# ---------------------------------------------------------------------------------------------
# Warp kernel variants (levels per thread, vector row accesses, paired reductions) and layouts
# ---------------------------------------------------------------------------------------------

# (lpt 1 without vector rows shares its kernels with the unaligned-table test on CPU)
_SLOW = pytest.mark.slow  # the variants that take over ~5 s on a 2-core CPU
WARP_VARIANTS = [pytest.param(dict(lpt=4, vec=True, pair=1), marks=_SLOW), dict(lpt=1, vec=False, pair=0),
                 dict(lpt=1, vec=True, pair=3),
                 pytest.param(dict(lpt=7, vec=True, pair=1), marks=_SLOW), dict(lpt=4, vec=True, pair=1, regather=True),
                 dict(lpt=1, vec=False, pair=0, regather=True),
                 pytest.param(dict(lpt=4, vec=True, pair=1, agg=True), marks=_SLOW),
                 dict(lpt=1, vec=True, pair=0, agg=False), dict(lpt=2, vec=True, pair=0, agg=True),
                 pytest.param(dict(lpt=4, vec=True, pair=1, agg=True, rowpair=True), marks=_SLOW),
                 pytest.param(dict(lpt=3, vec=True, pair=1, rowpair=True), marks=_SLOW),
                 pytest.param(dict(lpt=2, vec=True, pair=0, rowpair=True), marks=_SLOW),
                 dict(lpt=4, vec=True, pair=1, rowpair=False)]


def _warp_step(g, x0, go, w):
    """(features, table grad, x grad, double-backward x grad) of the Warp back end."""
    x = x0.clone().requires_grad_(True)
    g.table.grad = None
    out = g(x, backend="warp")
    out.backward(go)
    res = [out.detach().clone(), g.table.grad.clone(), x.grad.clone()]
    x = x0.clone().requires_grad_(True)
    (gr,) = torch.autograd.grad(torch.tanh(g(x, backend="warp") @ w).sum(), x, create_graph=True)
    res.append(torch.autograd.grad(((gr.norm(dim=-1) - 1) ** 2).mean(), x)[0])
    return res


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("variant", WARP_VARIANTS,
                         ids=lambda v: "lpt{lpt}_vec{vec:d}_pair{pair}".format(**v) + ("_regather" if v.get("regather") else "")
                         + ("" if "agg" not in v else f"_agg{v['agg']:d}")
                         + ("" if "rowpair" not in v else f"_rowpair{v['rowpair']:d}"))
def test_warp_variants_agree(device, variant, monkeypatch):
    # every kernel variant computes the same features bit for bit (only the level grouping / access
    # width changes) and the same gradients up to summation order as the device's default variant
    # (CUDA: lpt 4 with paired reductions, CPU: lpt 1 without); 6 levels: lpt 4 leaves a partial
    # group, lpt 7 a single one
    from adele.ops import hashgrid_warp as hw

    gen = torch.Generator().manual_seed(9)
    g = HashGrid(**MEDIUM).to(device)
    with torch.no_grad():
        g.table.copy_((torch.rand(g.table.shape, generator=gen) * 2 - 1).to(device))
    x0 = torch.cat([_points(700, gen, -0.62, 0.62), torch.tensor([[0.6, -0.6, 0.6]])]).to(device)
    go = torch.randn(x0.shape[0], g.output_dim, generator=gen).to(device)
    w = torch.randn(g.output_dim, generator=gen).to(device)
    ref = _warp_step(g, x0, go, w)  # default CONFIG
    for k, v in variant.items():
        monkeypatch.setitem(tuning.HASHGRID[device], k, v)
    got = _warp_step(g, x0, go, w)
    assert torch.equal(got[0], ref[0])
    for a, b in zip(got[1:], ref[1:]):
        assert (a - b).abs().max() <= 1e-6 * max(1.0, b.abs().max().item())
    assert ref[2].abs().max() > 1.0 and ref[3].abs().max() > 0  # not vacuous


@pytest.mark.parametrize("variant", [dict(lpt=1), pytest.param(dict(lpt=4), marks=_SLOW), dict(lpt=1, regather=True),
                                     pytest.param(dict(lpt=2, vec=False), marks=_SLOW)],
                         ids=lambda v: "_".join(f"{k}{int(x)}" for k, x in v.items()))
def test_cpu_level_split_is_bit_identical(variant, monkeypatch):
    # CPU launches split by level range over threads (forward, backward, double backward) give the
    # same bits as one launch, for any thread count: each level writes its own columns and table rows
    from adele.ops import _launch
    from adele.ops import hashgrid_warp as hw

    for k, v in variant.items():
        monkeypatch.setitem(tuning.HASHGRID["cpu"], k, v)
    monkeypatch.setattr(tuning, "HASHGRID_CPU_SPLIT_MIN", 1)
    gen = torch.Generator().manual_seed(21)
    g = HashGrid(**MEDIUM)
    with torch.no_grad():
        g.table.copy_(torch.rand(g.table.shape, generator=gen) * 2 - 1)
    x0 = _points(900, gen, -0.62, 0.62)
    go = torch.randn(x0.shape[0], g.output_dim, generator=gen)
    w = torch.randn(g.output_dim, generator=gen)
    calls = []
    real = _launch.run_parallel

    def spy(tasks, key=None):
        calls.append((len(tasks), key in _launch._WARM))
        return real(tasks, key)

    monkeypatch.setattr(hw, "run_parallel", spy)
    monkeypatch.setenv("ADELE_CPU_LAUNCH_THREADS", "1")
    ref = _warp_step(g, x0, go, w)
    assert all(n == 1 for n, _ in calls)
    for threads in ("2", "3", "16"):
        calls.clear()
        monkeypatch.setenv("ADELE_CPU_LAUNCH_THREADS", threads)
        got = _warp_step(g, x0, go, w)
        for a, b in zip(got, ref):
            assert torch.equal(a, b)
        # forward / backward: up to one part per lpt-level group; double backward: per level
        assert max(n for n, _ in calls) == min(int(threads), 6)
    assert any(n > 1 and warm for n, warm in calls)  # concurrent launches, not the serial warm-up
    assert ref[2].abs().max() > 1.0 and ref[3].abs().max() > 0  # not vacuous


def test_level_chunks_cover_the_levels_in_whole_groups(monkeypatch):
    from adele.ops import hashgrid_warp as hw

    g = HashGrid(n_levels=12, log2_hashmap_size=12, base_resolution=4, max_resolution=256)
    levels = g._warp_levels()
    for threads in (1, 2, 3, 5, 20):
        monkeypatch.setenv("ADELE_CPU_LAUNCH_THREADS", str(threads))
        for lpt in (1, 3, 5):
            ch = hw._level_chunks(levels, lpt, 10 ** 6, torch.device("cpu"))
            assert ch[0][0] == 0 and ch[-1][1] == 12
            assert all(a < b and a % lpt == 0 for a, b in ch)
            assert all(ch[i][1] == ch[i + 1][0] for i in range(len(ch) - 1))
            assert len(ch) == min(threads, -(-12 // lpt))
            sizes = [-(-(b - a) // lpt) for a, b in ch]  # groups per part: as equal as possible
            assert max(sizes) - min(sizes) <= 1
        assert hw._level_chunks(levels, 1, 100, torch.device("cpu")) == [(0, 12)]  # too small to split
    with pytest.raises(ValueError, match="ADELE_CPU_LAUNCH_THREADS"):
        monkeypatch.setenv("ADELE_CPU_LAUNCH_THREADS", "0")
        hw._level_chunks(levels, 1, 10 ** 6, torch.device("cpu"))


def _coherent_points(gen, n_pix=997, n_samples=3):
    """Offset-sample-like points: pixels along a curve over a surface patch (neighbours close), each
    with ``n_samples`` nearly (or exactly) coincident samples, pixel-major; an odd count leaves a
    partial last warp."""
    t = torch.linspace(0, 1, n_pix)[:, None]
    base = torch.cat([0.5 * t - 0.25, 0.1 * torch.sin(6 * t), 0.05 * t], 1)
    x = base[:, None, :] + 1e-5 * torch.randn(n_pix, n_samples, 3, generator=gen)
    x[::5, 1] = x[::5, 0]  # exact repeats
    return x.reshape(-1, 3)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("F", [1, 2, pytest.param(4, marks=_SLOW), pytest.param(8, marks=_SLOW)])
def test_warp_aggregated_scatter_coherent_points(device, F, monkeypatch):
    # CONFIG["agg"]: a warp's lanes with the same 8 corner rows sum their table-gradient contributions
    # (shuffles) before one lane scatters them (CUDA; on the CPU every lane scatters its own). Points
    # in runs of near-identical samples -- the case the aggregation is for -- give the same
    # features bit for bit and the same gradients up to summation order as the per-lane scatter, and as
    # the torch back end; the run structure is not vacuous (coarse levels share cells).
    from adele.ops import hashgrid_warp as hw

    gen = torch.Generator().manual_seed(21)
    g = HashGrid(**MEDIUM, n_features_per_level=F).to(device)
    with torch.no_grad():
        g.table.copy_((torch.rand(g.table.shape, generator=gen) * 2 - 1).to(device))
    x0 = _coherent_points(gen).to(device)
    go = torch.randn(x0.shape[0], g.output_dim, generator=gen).to(device)
    res = {}
    for be, agg in (("torch", False), ("warp", False), ("warp", True)):
        monkeypatch.setitem(tuning.HASHGRID[device], "agg", agg)
        x = x0.clone().requires_grad_(True)
        g.table.grad = None
        out = g(x, backend=be)
        out.backward(go)
        res[(be, agg)] = (out.detach(), g.table.grad.clone(), x.grad.clone())
    a, b, t = res[("warp", True)], res[("warp", False)], res[("torch", False)]
    assert torch.equal(a[0], b[0])
    assert torch.equal(a[2], b[2])  # x gradient: no atomics
    scale = b[1].abs().max().item()
    assert scale > 10.0  # many samples per coarse row
    # float32 sums of ~10^3 contributions per coarse row in another order (the CUDA per-lane scatter
    # alone differs run to run by ~1e-6 of the largest entry): 1e-5
    assert (a[1] - b[1]).abs().max() <= 1e-5 * scale
    assert (a[1] - t[1]).abs().max() <= 1e-5 * scale and (a[2] - t[2]).abs().max() <= 1e-4 * t[2].abs().max()


@pytest.mark.parametrize("device", DEVICES)
def test_warp_regather_same_bits_less_memory(device, monkeypatch):
    # CONFIG["regather"]: the forward saves no dy/du ([L,3,P,F]) and the backward recomputes it from
    # the table rows with the forward's operations -> the same x gradient bit for bit (the table
    # gradient does not use dy/du; on CUDA its atomics may sum in another order)
    from adele.ops import hashgrid_warp as hw

    gen = torch.Generator().manual_seed(12)
    g = HashGrid(**MEDIUM, backend="warp").to(device)
    with torch.no_grad():
        g.table.copy_((torch.rand(g.table.shape, generator=gen) * 2 - 1).to(device))
    x0 = _points(900, gen, -0.62, 0.62).to(device)
    go = torch.randn(x0.shape[0], g.output_dim, generator=gen).to(device)
    res, saved = {}, {}
    for mode in (False, True):
        monkeypatch.setitem(tuning.HASHGRID[device], "regather", mode)
        x = x0.clone().requires_grad_(True)
        g.table.grad = None
        nbytes = []
        with torch.autograd.graph.saved_tensors_hooks(lambda t: nbytes.append(t.numel() * t.element_size()) or t,
                                                      lambda t: t):
            out = g(x)
        out.backward(go)
        res[mode] = (out.detach(), x.grad.clone(), g.table.grad.clone())
        saved[mode] = sum(nbytes)
    assert torch.equal(res[True][0], res[False][0])
    assert torch.equal(res[True][1], res[False][1]) and res[False][1].abs().max() > 1.0
    tol = 0.0 if device == "cpu" else 1e-6 * res[False][2].abs().max().item()
    assert (res[True][2] - res[False][2]).abs().max() <= tol
    L, F = g.n_levels, g.n_features_per_level
    assert saved[False] - saved[True] == L * 3 * x0.shape[0] * F * 4  # exactly the dy/du buffer


@pytest.mark.parametrize("device", DEVICES)
def test_warp_fused_normalisation_and_unaligned_table(device):
    # world points through the fused normalisation == normalize() then the unit-cube entry point,
    # bit for bit; a table view that is not 16-byte aligned takes the element-wise kernels
    from adele.ops.hashgrid_warp import hashgrid_encode_warp

    gen = torch.Generator().manual_seed(10)
    g = HashGrid(**MEDIUM, aabb=[[-0.7, -0.5, -0.6], [0.5, 0.7, 0.6]], backend="warp").to(device)
    with torch.no_grad():
        g.table.copy_((torch.rand(g.table.shape, generator=gen) * 2 - 1).to(device))
    x = torch.cat([_points(500, gen, -0.8, 0.8), torch.tensor([[-0.7, 0.7, 0.6], [0.5, -0.5, -0.6]])]).to(device)
    x1 = x.clone().requires_grad_(True)
    x2 = x.clone().requires_grad_(True)
    f1 = g(x1)
    f2 = g.encode_normalized(g.normalize(x2))
    assert torch.equal(f1, f2)
    go = torch.randn(f1.shape, generator=gen).to(device)
    f1.backward(go)
    f2.backward(go)
    assert torch.equal(x1.grad, x2.grad)
    assert (x1.grad == 0).any() and (x1.grad != 0).any()  # some coordinates outside the box, most inside
    store = torch.empty(g.table.numel() + 2, device=device)
    shifted = store[2:].view_as(g.table)  # 8-byte offset: rows not 16-byte aligned
    shifted.copy_(g.table.detach())
    assert shifted.data_ptr() % 16 != 0
    u = g.normalize(x)
    assert torch.equal(hashgrid_encode_warp(u, shifted, g._warp_levels()), f2.detach())


@pytest.mark.parametrize("device", DEVICES)
def test_warp_partial_gradients(device):
    # x without grad (table-only backward kernel, forward without dy/du) and a frozen table
    # (x-only backward kernel) give the torch back end's gradients
    gen = torch.Generator().manual_seed(11)
    g = HashGrid(**MEDIUM).to(device)
    with torch.no_grad():
        g.table.copy_((torch.rand(g.table.shape, generator=gen) * 2 - 1).to(device))
    x0 = _points(600, gen).to(device)
    go = torch.randn(600, g.output_dim, generator=gen).to(device)
    res = {}
    for be in BACKENDS:
        g.table.requires_grad_(True)
        g.table.grad = None
        g(x0, backend=be).backward(go)
        gt = g.table.grad.clone()
        g.table.requires_grad_(False)
        x = x0.clone().requires_grad_(True)
        g(x, backend=be).backward(go)
        res[be] = (gt, x.grad.clone())
    g.table.requires_grad_(True)
    for a, b in zip(res["warp"], res["torch"]):
        assert (a - b).abs().max() <= 1e-5 * max(1.0, b.abs().max().item())
    assert res["torch"][1].abs().max() > 1.0


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("F", [2, 8])
def test_encode_with_xyz_is_the_concatenation(device, backend, F, monkeypatch):
    """encode_with_xyz == cat([features, (x - c) / s, zeros]) bit for bit, with the same first and
    second derivatives (Warp: one buffer, the feature columns of its gradient read in place)."""
    from adele.ops import hashgrid_warp as hw

    gen = torch.Generator().manual_seed(13)
    g = HashGrid(**dict(MEDIUM, n_features_per_level=F), backend=backend).to(device)
    with torch.no_grad():
        g.table.copy_((torch.rand(g.table.shape, generator=gen) * 2 - 1).to(device))
    c = torch.tensor([0.1, -0.2, 0.05]).to(device)
    s = torch.tensor(0.7).to(device)
    x0 = _points(700, gen, -0.65, 0.65).to(device)
    W = g.output_dim + g.xyz_tail()
    assert W % F == 0 and g.xyz_tail() >= 3
    w = torch.randn(W, 4, generator=gen).to(device)
    for regather in (False, True):
        monkeypatch.setitem(tuning.HASHGRID[device], "regather", regather)
        res = []
        for fused in (True, False):
            x = x0.clone().requires_grad_(True)
            g.table.grad = None
            if fused:
                z = g.encode_with_xyz(x, c, s)
            else:
                h = g(x)
                z = torch.cat([h, (x - c) / s, h.new_zeros(h.shape[0], W - g.output_dim - 3)], -1)
            y = z @ w
            gx, = torch.autograd.grad(y[:, 0].sum(), x, create_graph=True)  # eikonal-style double backward
            ((gx ** 2).sum() + (y ** 2).sum()).backward()
            res.append((z.detach(), x.grad.clone(), g.table.grad.clone(), gx.detach()))
        assert torch.equal(res[0][0], res[1][0])  # the values: bit for bit
        assert torch.equal(res[0][3], res[1][3]) or device != "cpu"  # first derivative d y0 / dx
        for a, b in zip(res[0][1:], res[1][1:]):
            # x collects several terms (both branches, first and second order): the autograd engine and
            # the fused backward add them in different orders (and on CUDA the table atomics)
            assert torch.allclose(a, b, rtol=1e-5, atol=1e-6 * b.abs().max().item()), (a - b).abs().max()
    assert (res[0][0][:, g.output_dim + 3:] == 0).all()


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.slow
def test_warp_rowpair_with_an_odd_row_stride(device, monkeypatch):
    """CONFIG["rowpair"] (two levels' feature rows per 16-byte store where aligned) gives
    the unpaired kernels' results when the row stride is odd (5 levels + the xyz tail: 7 F = 2 rows, so
    every other point's pairs are misaligned and take the 8-byte path) and the last group is partial."""
    from adele.ops import hashgrid_warp as hw

    gen = torch.Generator().manual_seed(21)
    g = HashGrid(**dict(MEDIUM, n_levels=5), backend="warp").to(device)
    with torch.no_grad():
        g.table.copy_((torch.rand(g.table.shape, generator=gen) * 2 - 1).to(device))
    c, s = torch.tensor([0.1, -0.2, 0.05]).to(device), torch.tensor(0.7).to(device)
    x0 = _points(300, gen).to(device)
    assert (g.output_dim + g.xyz_tail()) // 2 % 2 == 1
    go = torch.randn(300, g.output_dim + g.xyz_tail(), generator=gen).to(device)
    monkeypatch.setitem(tuning.HASHGRID[device], "lpt", 4)
    res = []
    for rp in (False, True):
        monkeypatch.setitem(tuning.HASHGRID[device], "rowpair", rp)
        x = x0.clone().requires_grad_(True)
        g.table.grad = None
        z = g.encode_with_xyz(x, c, s)
        z.backward(go)
        res.append((z.detach(), x.grad.clone(), g.table.grad.clone()))
    assert torch.equal(res[0][0], res[1][0])
    for a, b in zip(res[0][1:], res[1][1:]):
        assert torch.equal(a, b) if device == "cpu" else torch.allclose(a, b, rtol=1e-5, atol=1e-6 * b.abs().max().item())


@pytest.mark.parametrize("device", DEVICES)
def test_warp_backward_reads_a_column_slice_in_place(device):
    """The gradient of features used through a concatenation arrives as a column slice: the Warp
    backward reads it with its row stride (no copy) and gives the contiguous-gradient result."""
    from torch.utils._python_dispatch import TorchDispatchMode

    gen = torch.Generator().manual_seed(14)
    g = HashGrid(**MEDIUM, backend="warp").to(device)
    x0 = _points(500, gen).to(device)
    extra = torch.randn(500, 6, generator=gen).to(device)
    go = torch.randn(500, g.output_dim + 6, generator=gen).to(device)

    class Copies(TorchDispatchMode):
        def __init__(self):
            super().__init__()
            self.n = 0

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            if func.__name__.split(".")[0] in ("clone", "contiguous", "_to_copy", "copy_"):
                self.n += 1
            return func(*args, **(kwargs or {}))

    grads = []
    for sliced in (True, False):
        x = x0.clone().requires_grad_(True)
        g.table.grad = None
        f = g(x)
        if sliced:
            y = torch.cat([extra, f], -1)  # f's gradient: columns 6: of a [P, L*F + 6] matrix
            with Copies() as mode:
                y.backward(go)
            assert mode.n == 0
        else:
            f.backward(go[:, 6:].contiguous())
        grads.append((x.grad.clone(), g.table.grad.clone()))
    for a, b in zip(*grads):
        # on CUDA the table gradient is summed with float atomics in an arbitrary order (an H200 run
        # saw one entry of ~0.07 differ by 1.2e-6), so the tolerance scales with the largest entry
        assert torch.equal(a, b) if device == "cpu" else torch.allclose(
            a, b, rtol=1e-5, atol=1e-6 * b.abs().max().item()), (a - b).abs().max()


def test_warp_config_environment_is_validated(monkeypatch):
    """ADELE_HASHGRID_* switches are integers, the per-device ones win over the shared ones; a misspelt one is
    refused by name (not a bare int() error)."""
    monkeypatch.setenv("ADELE_HASHGRID_AGG", "0")
    assert tuning._hashgrid_defaults("cuda", 4, 1, 0, agg=1)["agg"] is False
    monkeypatch.setenv("ADELE_HASHGRID_CUDA_AGG", "1")
    assert tuning._hashgrid_defaults("cuda", 4, 1, 0, agg=1)["agg"] is True
    assert tuning._hashgrid_defaults("cpu", 1, 0, 0, agg=1)["agg"] is False
    monkeypatch.setenv("ADELE_HASHGRID_AGG", "off")
    with pytest.raises(ValueError, match="ADELE_HASHGRID_AGG must be an integer"):
        tuning._hashgrid_defaults("cpu", 1, 0, 0)
