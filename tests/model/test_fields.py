"""SDF / colour networks, residual SDF, learnable scalars."""

import math

import pytest
import torch
import torch.nn.functional as Fnn

from adele.model.fields import (
    ColorNetwork,
    NeuSVariance,
    OffsetSigma,
    ResidualSDF,
    SDFNetwork,
    WNLinear,
    sample_grid_trilinear,
    sphere_directions,
)

SMALL_ENC = dict(n_levels=6, log2_hashmap_size=12, base_resolution=4, max_resolution=64)


def _ball(n, radius, seed, center=(0.0, 0.0, 0.0)):
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(n, 3, generator=g)
    d = d / d.norm(dim=-1, keepdim=True)
    return d * radius * torch.rand(n, 1, generator=g) ** (1 / 3) + torch.tensor(center)


def _perturb(net, seed, scale=0.05):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in net.parameters():
            p.add_(scale * torch.randn(p.shape, generator=g, dtype=p.dtype))


# ---------------------------------------------------------------------------------------------
# sphere init
# ---------------------------------------------------------------------------------------------

def test_sphere_init_paper_config():
    torch.manual_seed(0)
    net = SDFNetwork()  # paper hash grid (16 levels, 2^19, 32..2048), 64 x 1 MLP
    x = torch.cat([_ball(4096, 0.6, 0), torch.zeros(1, 3)])
    with torch.no_grad():
        sdf, feat = net(x)
    err = (sdf - (x.norm(dim=-1) - 0.5)).abs()
    assert err.max() < 1e-2, err.max()
    on = _ball(2048, 1.0, 1)
    on = on / on.norm(dim=-1, keepdim=True) * 0.5  # the initial surface
    with torch.no_grad():
        assert net.sdf(on).abs().max() < 5e-3
    assert feat.shape == (4097, 15) and torch.isfinite(feat).all()
    assert len(net.layers) == 2 and net.layers[0].in_features == 35 and net.layers[1].out_features == 16


def test_sphere_init_is_not_random_init_quality():
    # a plain IDR-style random init of the same 64-unit MLP would be off by up to ~0.18
    net = SDFNetwork(encoding=SMALL_ENC)
    x = _ball(2048, 0.6, 2)
    w = net.layers[0].effective_weight()[:, :3]
    assert torch.allclose(w.norm(dim=1), torch.full((64,), 2.0), atol=1e-5)
    assert (net.layers[0].effective_weight()[:, 3:] == 0).all()  # hash features do not perturb it
    d = sphere_directions(64)
    u = _ball(20000, 1.0, 3).double()
    u = u / u.norm(dim=-1, keepdim=True)
    f = torch.relu(u @ d.T).sum(-1)
    assert (f / f.mean() - 1).abs().max() < 6e-3  # well-spread directions
    with torch.no_grad():
        assert (net.sdf(x) - (x.norm(dim=-1) - 0.5)).abs().max() < 1e-2


@pytest.mark.parametrize("n_hidden_layers", [1, 2])
def test_sphere_radius_and_box_configurable(n_hidden_layers):
    c = (0.1, -0.05, 0.2)
    aabb = [[c[0] - 0.5, c[1] - 0.5, c[2] - 0.5], [c[0] + 0.5, c[1] + 0.5, c[2] + 0.5]]
    net = SDFNetwork(aabb=aabb, sphere_radius=0.3, encoding=SMALL_ENC, n_hidden_layers=n_hidden_layers)
    x = _ball(2048, 0.5, 4, c)
    with torch.no_grad():
        err = (net.sdf(x) - ((x - torch.tensor(c)).norm(dim=-1) - 0.3)).abs()
    assert err.max() < 1e-2


def test_sphere_init_backends_agree():
    net = SDFNetwork(encoding=SMALL_ENC)
    _perturb(net, 0, 0.01)
    x = _ball(1000, 0.6, 5)
    with torch.no_grad():
        a = net(x)
        b = net.set_backend("warp")(x)
    assert (a[0] - b[0]).abs().max() < 1e-6 and (a[1] - b[1]).abs().max() < 1e-6


def test_zero_and_default_init():
    net = SDFNetwork(encoding=SMALL_ENC, init="zero")
    x = _ball(100, 0.6, 6)
    s, f = net(x)
    assert (s == 0).all() and f.abs().max() > 0
    s.sum().backward()
    assert net.layers[-1].weight_g.grad[0] != 0  # the residual can start learning
    with pytest.raises(ValueError):
        SDFNetwork(encoding=SMALL_ENC, init="sphere", include_xyz=False)
    with pytest.raises(ValueError):
        SDFNetwork(encoding=SMALL_ENC, gradient_mode="numeric")


def test_forward_shapes():
    net = SDFNetwork(encoding=SMALL_ENC, feature_dim=13)
    x = torch.rand(2, 7, 3) - 0.5
    s, f = net(x)
    assert s.shape == (2, 7) and f.shape == (2, 7, 13)
    assert net.gradient(x).shape == (2, 7, 3)
    assert net.gradient(x, mode="fd").shape == (2, 7, 3)
    with pytest.raises(ValueError):
        net(torch.zeros(4, 2))


# ---------------------------------------------------------------------------------------------
# normals
# ---------------------------------------------------------------------------------------------

def test_normals_of_initial_sphere():
    net = SDFNetwork(encoding=SMALL_ENC)
    x = _ball(1000, 0.6, 7)
    x = x[x.norm(dim=-1) > 0.1]
    n_true = x / x.norm(dim=-1, keepdim=True)
    ga = net.gradient(x)
    gf = net.gradient(x, mode="fd")
    assert not ga.requires_grad and not gf.requires_grad
    # 64 ridge units make a finely faceted sphere: |grad| = 1 within 1 %, directions within ~6 deg
    assert (ga.norm(dim=-1) - 1).abs().max() < 1e-2
    assert (ga - n_true).norm(dim=-1).max() < 0.15 and (ga - n_true).norm(dim=-1).mean() < 0.06
    assert (ga - gf).norm(dim=-1).max() < 2e-3


def test_fd_matches_analytic_float64_random_field():
    torch.manual_seed(1)
    net = SDFNetwork(encoding=SMALL_ENC, fd_eps=1e-6).double()
    _perturb(net, 1, 0.05)
    with torch.no_grad():
        net.encoding.table.uniform_(-0.2, 0.2)
    x = _ball(600, 0.55, 8).double()
    # keep points whose FD stencil stays inside one cell of every level (the field is piecewise smooth)
    u = net.encoding.normalize(x)
    keep = torch.ones(x.shape[0], dtype=torch.bool)
    for lv in net.encoding.levels:
        f = u * lv.scale + 0.5
        f = f - torch.floor(f)
        keep &= ((f > 1e-3) & (f < 1 - 1e-3)).all(-1)
    x = x[keep]
    assert x.shape[0] > 100
    ga = net.gradient(x, mode="analytic")
    gf = net.gradient(x, mode="fd")
    assert ga.abs().max() > 0.1
    assert (ga - gf).abs().max() < 1e-5 * ga.abs().max()


@pytest.mark.parametrize("mode", ["analytic", "fd"])
def test_eikonal_double_backward_backends_agree(mode):
    net = SDFNetwork(encoding=SMALL_ENC, gradient_mode=mode)
    _perturb(net, 2, 0.02)
    with torch.no_grad():
        net.encoding.table.uniform_(-0.05, 0.05)
    x = _ball(512, 0.6, 9)
    grads = {}
    for be in ("torch", "warp"):
        net.set_backend(be)
        net.zero_grad()
        sdf, feat, g = net.forward_with_gradient(x, create_graph=True)
        assert g.requires_grad and sdf.requires_grad
        loss = ((g.norm(dim=-1) - 1) ** 2).mean() + sdf.abs().mean() + 0.1 * feat.square().mean()
        loss.backward()
        grads[be] = {n: p.grad.clone() for n, p in net.named_parameters()}
    assert grads["torch"]["encoding.table"].abs().max() > 0
    for n in grads["torch"]:
        a, b = grads["torch"][n], grads["warp"][n]
        assert (a - b).abs().max() <= 2e-4 * max(a.abs().max().item(), 1e-3), n


def test_gradient_wrt_learnable_points():
    # tet-vertex style use: x is a leaf being optimised, normals with create_graph
    net = SDFNetwork(encoding=SMALL_ENC)
    x = _ball(64, 0.6, 10).requires_grad_(True)
    sdf, _, g = net.forward_with_gradient(x, create_graph=True)
    (sdf.sum() + g.sum()).backward()
    assert x.grad is not None and torch.isfinite(x.grad).all()
    with torch.no_grad():  # no graph requested: detached outputs, no error
        s, f, g2 = net.forward_with_gradient(x)
    assert not s.requires_grad and not g2.requires_grad


# ---------------------------------------------------------------------------------------------
# weight norm / state dict
# ---------------------------------------------------------------------------------------------

def test_weight_norm_layer():
    torch.manual_seed(2)
    lin = WNLinear(5, 4)
    x = torch.randn(3, 5)
    w = lin.effective_weight()
    assert torch.allclose(w.norm(dim=1), lin.weight_g)
    y = lin(x)
    with torch.no_grad():
        lin.weight_v.mul_(7.0)  # direction unchanged -> same layer
    assert torch.allclose(lin(x), y, atol=1e-6)
    plain = WNLinear(5, 4, weight_norm=False)
    assert set(dict(plain.named_parameters())) == {"weight", "bias"}


def test_state_dict_round_trip_keeps_init_and_weight_norm():
    a = SDFNetwork(encoding=SMALL_ENC)
    x = _ball(300, 0.6, 11)
    with torch.no_grad():
        s_init = a.sdf(x)
    sd = a.state_dict()
    assert "layers.0.weight_g" in sd and "layers.0.weight_v" in sd and "encoding.table" in sd
    b = SDFNetwork(encoding=SMALL_ENC, init="default")
    b.load_state_dict(sd)
    with torch.no_grad():
        assert torch.equal(b.sdf(x), s_init)
        assert (b.sdf(x) - (x.norm(dim=-1) - 0.5)).abs().max() < 1e-2
    _perturb(a, 3)
    b.load_state_dict(a.state_dict())
    with torch.no_grad():
        assert torch.equal(a(x)[1], b(x)[1])
    ca, cb = ColorNetwork(weight_norm=True), ColorNetwork(weight_norm=True)
    cb.load_state_dict(ca.state_dict())
    f, v, n = torch.randn(10, 15), torch.randn(10, 3), torch.randn(10, 3)
    assert torch.equal(ca(f, v, n), cb(f, v, n))


# ---------------------------------------------------------------------------------------------
# colour network
# ---------------------------------------------------------------------------------------------

def test_color_network():
    torch.manual_seed(3)
    net = ColorNetwork(feature_dim=15)
    assert net.layers[0].in_features == 15 + 16 + 16 and len(net.layers) == 3
    f = torch.randn(200, 15, requires_grad=True)
    v = torch.randn(200, 3, requires_grad=True)
    n = torch.randn(200, 3, requires_grad=True)
    rgb = net(f, v, n)
    assert rgb.shape == (200, 3) and (rgb >= 0).all() and (rgb <= 1).all()
    rgb.sum().backward()
    assert all(t.grad.abs().max() > 0 for t in (f, v, n))
    with torch.no_grad():
        assert torch.allclose(net(f, 2 * v, 5 * n), rgb, atol=1e-6)  # directions are normalised
        assert not torch.allclose(net(f, v, -n), rgb)
        assert net(f.reshape(20, 10, 15), v.reshape(20, 10, 3), n.reshape(20, 10, 3)).shape == (20, 10, 3)
    raw = ColorNetwork(view_encoding="raw")
    assert raw.layers[0].in_features == 15 + 3 + 16
    with pytest.raises(ValueError):
        net(torch.randn(4, 14), torch.randn(4, 3), torch.randn(4, 3))


@pytest.mark.parametrize("layers,extra,view_encoding", [(2, 0, "sh"), (2, 5, "sh"), (0, 0, "raw"), (1, 3, "sh")])
def test_color_network_grouped_matches_expanded(layers, extra, view_encoding):
    """forward_grouped (direction encodings once per pixel, split first layer) equals forward on the
    inputs expanded to every sample: values and the gradients of every input and parameter (float64)."""
    torch.manual_seed(5)
    net = ColorNetwork(feature_dim=15 + extra, n_hidden_layers=layers, view_encoding=view_encoding,
                       weight_norm=True).double()
    P, N = 37, 3
    f = torch.randn(P, N, 15, dtype=torch.float64, requires_grad=True)
    e = torch.randn(P, extra, dtype=torch.float64, requires_grad=True) if extra else None
    v = torch.randn(P, 3, dtype=torch.float64, requires_grad=True)
    n = torch.randn(P, 3, dtype=torch.float64, requires_grad=True)
    go = torch.randn(P, N, 3, dtype=torch.float64)
    got = net.forward_grouped(f, v, n, e)
    assert got.shape == (P, N, 3)
    ins = [f, v, n] + ([e] if extra else [])
    g1 = torch.autograd.grad((got * go).sum(), ins + list(net.parameters()))
    ex = (lambda t: t[:, None].expand(P, N, t.shape[-1]))
    fe = torch.cat([f, ex(e)], -1) if extra else f
    ref = net(fe, ex(v), ex(n))
    g2 = torch.autograd.grad((ref * go).sum(), ins + list(net.parameters()))
    assert torch.allclose(got, ref, atol=1e-12, rtol=0)
    for a, b in zip(g1, g2):
        assert torch.allclose(a, b, atol=1e-10, rtol=1e-10)
    with pytest.raises(ValueError, match="feature_dim"):
        net.forward_grouped(f[..., :14], v, n, e)
    with pytest.raises(ValueError, match="expected feat"):
        net.forward_grouped(f.reshape(P * N, 15), v, n, e)
    # one and zero samples per pixel
    one = net.forward_grouped(f[:, :1], v, n, e)
    assert torch.allclose(one, got[:, :1], atol=1e-12, rtol=0)
    assert net.forward_grouped(f[:, :0], v, n, e).shape == (P, 0, 3)


def test_sdf_features_feed_color_network():
    sdf_net = SDFNetwork(encoding=SMALL_ENC)
    col = ColorNetwork(feature_dim=sdf_net.feature_dim)
    x = _ball(128, 0.5, 12)
    s, feat, g = sdf_net.forward_with_gradient(x, create_graph=True)
    rgb = col(feat, torch.randn(128, 3), g)
    rgb.mean().backward()
    assert sdf_net.layers[-1].weight_v.grad.abs().max() > 0


# ---------------------------------------------------------------------------------------------
# residual SDF
# ---------------------------------------------------------------------------------------------

def _linear_grid(R, aabb, a, b):
    lo, hi = torch.tensor(aabb[0]), torch.tensor(aabb[1])
    t = torch.linspace(0, 1, R)
    X, Y, Z = torch.meshgrid(t, t, t, indexing="ij")
    p = lo + torch.stack([X, Y, Z], -1) * (hi - lo)
    return p @ torch.tensor(a) + b


def test_trilinear_sampler():
    aabb = torch.tensor([[-1.0, -0.5, 0.0], [1.0, 0.5, 2.0]])
    g = torch.Generator().manual_seed(4)
    grid = torch.randn(5, 4, 6, generator=g, dtype=torch.float64)
    # node values are reproduced at the nodes
    i, j, k = 2, 1, 5
    node = aabb[0] + torch.tensor([i / 4, j / 3, k / 5]) * (aabb[1] - aabb[0])
    assert sample_grid_trilinear(grid, aabb, node.double()[None]).item() == pytest.approx(grid[i, j, k].item())
    # linear functions are reproduced exactly, with exact gradients
    lin = _linear_grid(7, aabb.tolist(), (0.3, -1.2, 0.7), 0.25).double()
    x = (torch.rand(50, 3, generator=g, dtype=torch.float64) * (aabb[1] - aabb[0]) + aabb[0]).requires_grad_(True)
    s = sample_grid_trilinear(lin, aabb, x)
    assert torch.allclose(s, x @ torch.tensor([0.3, -1.2, 0.7], dtype=torch.float64) + 0.25, atol=1e-12)
    (gx,) = torch.autograd.grad(s.sum(), x)
    assert torch.allclose(gx, torch.tensor([0.3, -1.2, 0.7], dtype=torch.float64).expand(50, 3), atol=1e-12)
    # any-order differentiable
    xs = x[:4].detach().clone().requires_grad_(True)
    gr = grid.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda a, b: sample_grid_trilinear(b, aabb, a), (xs, gr))
    assert torch.autograd.gradgradcheck(lambda a, b: sample_grid_trilinear(b, aabb, a), (xs, gr))


@pytest.mark.parametrize("backend", ["torch", "warp"])
def test_residual_sdf(backend):
    aabb = [[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]
    base = _linear_grid(64, aabb, (0.5, 0.0, -0.25), -0.1)
    res = ResidualSDF(base, aabb=aabb, encoding=SMALL_ENC, backend=backend)
    assert res.lambda_res == 0.1 and tuple(res.base_grid.shape) == (64, 64, 64)
    x = torch.rand(200, 3) * 2 - 1
    s, feat = res(x)
    s0 = x @ torch.tensor([0.5, 0.0, -0.25]) - 0.1
    assert torch.allclose(s, s0, atol=1e-5)  # residual starts at exactly 0
    g = res.gradient(x)
    assert torch.allclose(g, torch.tensor([0.5, 0.0, -0.25]).expand(200, 3), atol=1e-4)
    _perturb(res.residual, 5, 0.05)
    s, _ = res(x)
    assert torch.allclose(s, s0 + 0.1 * res.residual.sdf(x), atol=1e-5)
    assert (s - s0).abs().max() > 1e-4
    _, _, ge = res.forward_with_gradient(x, create_graph=True)
    ((ge.norm(dim=-1) - 1) ** 2).mean().backward()
    assert res.residual.encoding.table.grad is not None
    assert "base_grid" in res.state_dict()
    other = ResidualSDF(None, aabb=aabb, encoding=SMALL_ENC, base_resolution_grid=8)
    other.load_state_dict(res.state_dict())  # base grid of another resolution is taken over
    assert torch.equal(other.base_grid, res.base_grid)
    assert torch.allclose(other(x)[0], res(x)[0])


# ---------------------------------------------------------------------------------------------
# learnable scalars
# ---------------------------------------------------------------------------------------------

def test_learnable_scalars():
    var = NeuSVariance(0.3)
    assert var.variance.item() == pytest.approx(0.3)
    s = var()
    assert s.item() == pytest.approx(math.exp(3.0), rel=1e-6)
    assert var.inv_s(5).shape == (5, 1)
    s.backward()
    assert var.variance.grad.item() == pytest.approx(10 * math.exp(3.0), rel=1e-5)  # d exp(10 v)/dv
    sig = OffsetSigma()
    assert sig().item() == pytest.approx(100.0, rel=1e-6)
    assert sig.log_sigma.item() == pytest.approx(math.log(100.0), rel=1e-6)
    assert OffsetSigma(25.0).value == pytest.approx(25.0, rel=1e-6)
    # separate parameters -> separate optimiser groups / learning rates
    opt = torch.optim.Adam([{"params": var.parameters(), "lr": 1e-3}, {"params": sig.parameters(), "lr": 1e-2}])
    (var() + sig()).backward()
    opt.step()
    assert len(list(var.parameters())) == 1 and len(list(sig.parameters())) == 1
    with pytest.raises(ValueError):
        OffsetSigma(0.0)


@pytest.mark.slow
def test_softplus_linear_matches_torch_ops_and_saves_less():
    """softplus_linear == linear(softplus(h)) (forward bit for bit), with gradients and second
    derivatives checked by gradcheck / gradgradcheck in float64 (also beyond softplus's linear
    threshold beta*h > 20), and it keeps one [P, H] activation less for the backward."""
    from adele.model.fields import softplus_linear

    gen = torch.Generator().manual_seed(3)
    beta = 4.0
    h = (torch.randn(6, 5, 8, generator=gen, dtype=torch.float64) * 3).requires_grad_()  # some beta*h > 20
    assert (h * beta > 20).any() and (h * beta < -20).any()
    W = torch.randn(3, 8, generator=gen, dtype=torch.float64).requires_grad_()
    b = torch.randn(3, generator=gen, dtype=torch.float64).requires_grad_()
    f = (lambda h, W, b: softplus_linear(h, W, b, beta, recompute=True))
    assert torch.equal(f(h, W, b), Fnn.linear(Fnn.softplus(h, beta=beta), W, b))
    assert torch.autograd.gradcheck(f, (h, W, b))
    assert torch.autograd.gradgradcheck(f, (h, W, b))

    def saved_bytes(fn):
        n = []
        x = torch.randn(1000, 64, requires_grad=True)
        w = torch.randn(16, 64, requires_grad=True)
        with torch.autograd.graph.saved_tensors_hooks(lambda t: n.append(t.numel() * t.element_size()) or t,
                                                      lambda t: t):
            fn(x, w)
        return sum(n)

    plain = saved_bytes(lambda x, w: Fnn.linear(Fnn.softplus(x, beta=beta), w))
    fused = saved_bytes(lambda x, w: softplus_linear(x, w, None, beta, recompute=True))
    assert plain - fused == 1000 * 64 * 4
    assert saved_bytes(lambda x, w: softplus_linear(x, w, None, beta)) == plain  # CPU default: the plain ops


def test_split_first_matches_slicing_with_one_pass_backward():
    """split_first(h) == (h[..., 0], h[..., 1:]): same values, the same (bit-identical) first and second
    derivatives, also when only one output gets a gradient, and its backward runs one cat instead of
    torch's zero-filled slice gradients, copies and sum."""
    from torch.profiler import profile

    from adele.model.fields import split_first

    gen = torch.Generator().manual_seed(5)
    x = torch.randn(7, 3, generator=gen, dtype=torch.float64, requires_grad=True)
    W = torch.randn(3, 5, generator=gen, dtype=torch.float64)

    def losses(split):
        a, b = split(torch.tanh(x @ W))
        return [a.sum() + (b ** 2).sum(), (a ** 3).sum(), (b * 2).sum()]

    plain = lambda h: (h[..., 0], h[..., 1:])  # noqa: E731
    for i in range(3):
        g1, = torch.autograd.grad(losses(split_first)[i], x, create_graph=True)
        g2, = torch.autograd.grad(losses(plain)[i], x, create_graph=True)
        assert torch.equal(g1, g2)
        gg1, = torch.autograd.grad((g1 ** 2).sum(), x)
        gg2, = torch.autograd.grad((g2 ** 2).sum(), x)
        assert torch.equal(gg1, gg2)
    assert torch.autograd.gradcheck(lambda h: split_first(h), (torch.randn(4, 3, dtype=torch.float64, requires_grad=True),))

    h = torch.randn(1000, 17, requires_grad=True)
    for split, want in ((split_first, {"aten::cat"}), (plain, {"aten::slice_backward", "aten::select_backward"})):
        a, b = split(h * 1.0)
        loss = a.sum() + b.sum()
        with profile() as prof:
            loss.backward()
        ops = {e.key for e in prof.key_averages()}
        assert want <= ops
        assert ("aten::slice_backward" in ops) == (split is plain)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_softplus_linear_recomputes_by_default_on_cuda():
    from adele.model.fields import softplus_linear

    h = torch.randn(1000, 64, device="cuda", requires_grad=True)
    w = torch.randn(16, 64, device="cuda", requires_grad=True)
    n = []
    with torch.autograd.graph.saved_tensors_hooks(lambda t: n.append(t.numel()) or t, lambda t: t):
        y = softplus_linear(h, w, None, 100.0)
    assert sum(n) == h.numel() + w.numel()  # the pre-activation and the weight only
    ref = Fnn.linear(Fnn.softplus(h, beta=100.0), w)
    assert torch.equal(y, ref)
    go = torch.randn_like(y)
    for a, r in zip(torch.autograd.grad(y, (h, w), go), torch.autograd.grad(ref, (h, w), go)):
        assert torch.allclose(a, r, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("backend", ["torch", "warp"])
def test_sdf_first_layer_equals_concatenated_input(backend):
    """SDFNetwork.first_layer (hash features and xyz in one buffer, permuted weight columns) ==
    layers[0](mlp_input(x)) (the [xyz, hash] concatenation) up to float rounding, with the same
    gradients, including the analytic normal's double backward; the Warp path builds no per-point
    concatenation and copies no per-point gradient."""
    from torch.utils._python_dispatch import TorchDispatchMode

    from adele.model.fields import SDFNetwork

    torch.manual_seed(0)
    net = SDFNetwork(encoding=dict(n_levels=4, log2_hashmap_size=10, base_resolution=4, max_resolution=32),
                     backend=backend)
    # torch back end in float64: the two forms agree to ~1e-16, so the check is of the algebra; the Warp
    # kernels are float32, where the weight-norm gradient's projection cancels (entries ~1e-3 of a
    # 0.4 maximum differed by 6e-6 between the two summation orders)
    dt, tol = (torch.float64, 1e-12) if backend == "torch" else (torch.float32, 2e-5)
    net = net.to(dt)
    with torch.no_grad():
        net.encoding.table.uniform_(-0.1, 0.1)
    x0 = (torch.rand(400, 3) * 1.2 - 0.6).to(dt)
    outs = []
    for fused in (True, False):
        net.zero_grad()
        x = x0.clone().requires_grad_(True)
        h = net.first_layer(x) if fused else net.layers[0](net.mlp_input(x))
        sdf = h[:, 0]
        n, = torch.autograd.grad(sdf.sum(), x, create_graph=True)
        (((n.norm(dim=-1) - 1) ** 2).mean() + h.square().mean()).backward()
        outs.append([h.detach(), n.detach(), x.grad] + [p.grad.clone() for p in net.parameters() if p.grad is not None])
    assert len(outs[0]) == len(outs[1])
    for a, b in zip(*outs):
        assert torch.allclose(a, b, rtol=1e-4 if dt == torch.float32 else 1e-10,
                              atol=tol * max(1.0, b.abs().max().item())), (a - b).abs().max()

    big = []

    class Sizes(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            out = func(*args, **(kwargs or {}))
            if func.__name__.split(".")[0] in ("cat", "clone", "contiguous", "_to_copy") and \
                    isinstance(out, torch.Tensor) and out.shape and out.shape[0] == x0.shape[0]:
                big.append(func.__name__)
            return out

    x = x0.clone().requires_grad_(True)
    with Sizes():
        net.first_layer(x).square().sum().backward()
    assert (big == []) if backend == "warp" else ("cat.default" in big)


@pytest.mark.parametrize("device", ["cpu"] + (["cuda"] if torch.cuda.is_available() else []))
def test_softplus_grad_kernel_matches_torch(device, monkeypatch):
    """adele.ops.softplus_grad (Warp) == aten.softplus_backward, with the same double backward (both
    inputs, across the linear threshold), central differences of the kernel pair, and through
    softplus_linear's eikonal-style second derivative."""
    from adele.ops.reference.softplus_grad import softplus_grad_ref
    from adele.ops.softplus_grad import softplus_grad, softplus_grad_warp
    from adele.model.fields import softplus_linear

    gen = torch.Generator().manual_seed(21)
    beta = 100.0
    h = (torch.randn(300, 16, generator=gen) * 0.15).to(device)
    assert (h * beta > 20).any() and (h * beta < 20).any()
    g0 = torch.randn(300, 16, generator=gen).to(device)
    gg = torch.randn(300, 16, generator=gen).to(device)
    res = []
    for f in (softplus_grad_warp, softplus_grad_ref):
        g, hh = g0.clone().requires_grad_(), h.clone().requires_grad_()
        out = f(g, hh, beta)
        res.append((out.detach(), *torch.autograd.grad(out, (g, hh), gg)))
    for a, b in zip(*res):
        assert torch.allclose(a, b, rtol=1e-5, atol=1e-6 * b.abs().max().item()), (a - b).abs().max()
    # central differences of the forward kernel in h (away from the threshold kink), float32
    m = (h * beta - 20).abs() > 0.5
    e = 1e-4
    fd = (softplus_grad_warp(g0, h + e, beta) - softplus_grad_warp(g0, h - e, beta)) / (2 * e)
    g, hh = g0.clone().requires_grad_(), h.clone().requires_grad_()
    dh, = torch.autograd.grad(softplus_grad_warp(g, hh, beta).sum(), hh)
    assert torch.allclose(dh[m], fd[m], rtol=2e-2, atol=2e-2 * dh.abs().max().item())
    with pytest.raises(TypeError):
        softplus_grad_warp(g0.double(), h.double(), beta)
    with pytest.raises(ValueError):
        softplus_grad(g0, h, beta, backend="cuda")
    gx = g0.clone().requires_grad_()
    d1, = torch.autograd.grad(softplus_grad_warp(gx, h, beta).sum(), gx, create_graph=True)
    with pytest.raises(RuntimeError):  # once differentiable
        d1.sum().backward()
    # through softplus_linear (recompute form) with the Warp derivative forced on
    W = torch.randn(4, 16, generator=gen).to(device)
    outs = []
    for backend in ("warp", "torch"):
        monkeypatch.setenv("ADELE_SOFTPLUS_GRAD", backend)
        x = h.clone().requires_grad_()
        Wp = W.clone().requires_grad_()
        y = softplus_linear(x, Wp, None, beta, recompute=True)
        gxx, = torch.autograd.grad(y[:, 0].sum(), x, create_graph=True)
        (gxx.square().sum() + y.square().sum()).backward()
        outs.append((gxx.detach(), x.grad, Wp.grad))
    for a, b in zip(*outs):
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-5 * b.abs().max().item()), (a - b).abs().max()


@pytest.mark.parametrize("backend", ["torch", "warp"])
def test_shared_weights_give_the_same_parameter_gradients(backend):
    """SDFNetwork.share_weights: the weight-normalised (and permuted) weights built once as leaves, used by
    several calls with their own backward passes (one of them through the analytic gradient, as the eikonal
    loss does), then SharedWeights.finish: the parameters get the gradients of unshared calls (up to float
    summation order), and none before finish; discard leaves them untouched and stops sharing."""
    torch.manual_seed(0)
    net = SDFNetwork(encoding=SMALL_ENC, backend=backend, n_hidden_layers=2)
    with torch.no_grad():
        for p in net.parameters():
            p.add_(0.05 * torch.randn_like(p))
    gen = torch.Generator().manual_seed(1)
    xs = [torch.rand(300, 3, generator=gen) - 0.5 for _ in range(3)]

    def passes():
        s, f = net(xs[0])
        (s.square().sum() + f.sum()).backward()
        s, f = net(xs[1])
        (s * xs[1][:, 0]).sum().backward()
        s, _f, g = net.forward_with_gradient(xs[2], create_graph=True)
        (((g.norm(dim=-1) - 1) ** 2).mean() + s.mean()).backward()

    passes()
    ref = {k: p.grad.clone() for k, p in net.named_parameters()}
    net.zero_grad(set_to_none=True)
    sw = net.share_weights()
    passes()
    assert net.layers[0].weight_v.grad is None and net.layers[-1].weight_g.grad is None  # held by the leaves
    sw.finish()
    assert net.shared_first is None and all(l.shared_weight is None for l in net.layers)
    for k, p in net.named_parameters():
        assert torch.allclose(p.grad, ref[k], rtol=1e-4, atol=1e-6 * float(ref[k].abs().max())), k
    net.zero_grad(set_to_none=True)
    sw = net.share_weights()
    net(xs[0])[0].sum().backward()
    sw.discard()
    assert net.layers[0].weight_v.grad is None and net.layers[0].shared_weight is None
    with pytest.raises(RuntimeError, match="step failed"):  # the trainer's form: an exception discards
        with net.share_weights():
            assert net.layers[0].shared_weight is not None
            raise RuntimeError("step failed")
    assert net.shared_first is None and all(l.shared_weight is None for l in net.layers)
