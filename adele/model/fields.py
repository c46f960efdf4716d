"""Neural fields of ADELE (paper Sec. 3.1, Eq. 1, App. A): SDF/feature network, colour network,
residual SDF for large scenes and the learnable scalars (NeuS inverse variance, offset sigma).

All points are world-space float [P, 3] (or [..., 3]) following docs/conventions.md: the SDF is
negative inside, positive outside, outward normal = grad SDF / |grad SDF|; after scene normalisation
the region of interest (ROI) is the ball of radius ``bound = 0.6`` (or a cube ``aabb`` for large
scenes).

Architecture (paper App. A, following instant-nsr-pl):

- :class:`SDFNetwork`: one multi-resolution hash grid (16 levels, 2 features, T = 2^19, resolution
  32..2048) encodes x; the "feature MLP" (``n_hidden_layers = 1`` x 64, softplus(beta=100),
  weight normalisation on every layer) maps ``[p, hash(x)]`` with ``p = (x - centre) / half_extent``
  (the xyz input, in [-1,1] inside the ROI) to ``(sdf, geo_feat)``. ``geo_feat`` (15 dims by default)
  is the appearance feature used by the colour network. One grid serves SDF and appearance.
- :class:`ColorNetwork`: MLP 2 x 64 (ReLU) on ``[geo_feat, SH_4(view_dir), SH_4(normal)]`` ->
  RGB by :func:`rgb_activation`, a sigmoid continued linearly beyond |h| = 3 (SH_4 = 16 real spherical
  harmonics, :mod:`adele.model.sh`).

Sphere initialisation (``init="sphere"``): the SDF starts as ``|x - centre| - sphere_radius``
(paper: radius 0.5). IDR-style random geometric init with only 64 hidden units is a poor sphere
(|sdf - (|x| - 0.5)| up to ~0.18 in the ROI: each random unit adds an angular ripple), so the xyz
columns of the first layer use 64 *fixed, well-spread* unit directions ``d_i`` (scaled by
``geo_init_scale``; see :data:`SPHERE_DIRECTIONS`), the hash-feature columns start at zero (so the
U(-1e-4, 1e-4) table entries do not perturb the sphere; Adam moves these weights from the first
step) and the SDF output row is a constant ``a`` with bias ``-radius``: since
``sum_i relu(d_i . p) ~= mean_sum * |p|`` for well-spread directions, ``a * sum_i softplus(k d_i . p)
~= |x| - r``. Measured error in the ball of radius 0.6 (defaults): < 3.2e-3 for |x| > 0.05; the
softplus smoothing of the cone tip adds ``64 ln2 / beta * a`` at the centre (8.3e-3). A larger
``geo_init_scale`` shrinks that bump (~1/scale) but makes the first Adam steps (lr 1e-2) move the
SDF more, because the output weights ``a`` are ~1/scale (toy fit: mean |error| after step 1 ~0.08 /
0.13 / 0.21 for scale 0.3 / 1 / 3, all recovering within ~40 steps).
The initial surface is finely faceted (64 ridge units): ``|grad sdf| = 1`` within 1 %, normal
directions within ~6 degrees of ``x / |x|`` (mean ~2.5 degrees).
Extra hidden layers (``n_hidden_layers > 1``) start as identities (softplus(h) ~ h for h >= 0).
``init="zero"`` gives an SDF of exactly 0 (residual field), ``init="default"`` torch's default.

Normals: :meth:`SDFNetwork.gradient` returns d sdf / d x, ``mode="analytic"`` (autograd; with
``create_graph=True`` it is differentiable again, e.g. for the eikonal loss, on both hash-grid back
ends) or ``mode="fd"`` (central differences with step ``fd_eps`` world units, 6 extra SDF
evaluations).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as Fnn
from torch import nn

from ..ops.softplus_grad import softplus_grad
from .hashgrid import HashGrid
from .sh import sh_encode

__all__ = [
    "WNLinear",
    "softplus_linear",
    "SDFNetwork",
    "ColorNetwork",
    "ResidualSDF",
    "sample_grid_trilinear",
    "LearnableScalar",
    "NeuSVariance",
    "OffsetSigma",
    "SPHERE_DIRECTIONS",
    "sphere_directions",
]

GRADIENT_MODES = ("analytic", "fd")

# 64 unit directions (rounded to 1e-5, re-normalised at use) chosen so that sum_i relu(d_i . u) is
# nearly constant over the unit sphere: max relative deviation 5.6e-3 (Fibonacci lattice: 1.6e-2).
# Produced by `_optimise_directions(64)` below (Adam on the L8 norm of the deviation, started from
# the Fibonacci lattice).
SPHERE_DIRECTIONS = (
    (0.13585, 0.13629, 0.98131), (-0.17874, -0.11816, 0.97678), (0.44794, -0.22412, 0.86552),
    (-0.24040, 0.39925, 0.88477), (-0.06809, -0.41914, 0.90537), (0.42637, 0.37105, 0.82495),
    (-0.70282, 0.04638, 0.70986), (0.48557, -0.51444, 0.70681), (-0.04759, 0.65668, 0.75266),
    (-0.49404, -0.48066, 0.72449), (0.74001, 0.03329, 0.67177), (-0.62624, 0.35819, 0.69247),
    (-0.04622, -0.80714, 0.58854), (0.44475, 0.66218, 0.60309), (-0.89044, -0.24017, 0.38657),
    (0.79603, -0.37863, 0.47220), (-0.25097, 0.80512, 0.53740), (-0.34943, -0.82314, 0.44759),
    (0.79304, 0.41223, 0.44850), (-0.85602, 0.31511, 0.40980), (0.33061, -0.86268, 0.38272),
    (0.24551, 0.89542, 0.37141), (-0.75450, -0.52195, 0.39786), (0.96939, -0.08266, 0.23120),
    (-0.65602, 0.73538, 0.16987), (0.15618, -0.97697, 0.14537), (0.70855, 0.69192, 0.13854),
    (-0.99077, 0.04478, 0.12796), (0.71713, -0.66171, 0.21878), (0.06054, 0.99392, 0.09199),
    (-0.62631, -0.76854, 0.13068), (0.97805, 0.20810, 0.01016), (-0.81682, 0.57615, 0.02925),
    (0.31591, -0.93897, -0.13616), (0.35223, 0.92474, -0.14421), (-0.89712, -0.41151, -0.16073),
    (0.93715, -0.32950, -0.11476), (-0.48567, 0.86671, -0.11373), (-0.40065, -0.90644, -0.13361),
    (0.85370, 0.50498, -0.12728), (-0.91424, 0.31251, -0.25788), (0.48520, -0.78326, -0.38870),
    (0.07810, 0.95065, -0.30029), (-0.59626, -0.70204, -0.38938), (0.90254, -0.01617, -0.43031),
    (-0.57998, 0.66823, -0.46593), (0.06765, -0.92170, -0.38195), (0.55654, 0.66015, -0.50444),
    (-0.89509, -0.12377, -0.42836), (0.69575, -0.53815, -0.47574), (-0.21339, 0.75480, -0.62028),
    (-0.20203, -0.73900, -0.64270), (0.69670, 0.23713, -0.67704), (-0.69074, 0.22659, -0.68669),
    (0.40857, -0.57238, -0.71095), (0.20812, 0.60688, -0.76706), (-0.63934, -0.33712, -0.69108),
    (0.48333, -0.11907, -0.86730), (-0.21089, 0.52688, -0.82336), (-0.15048, -0.45025, -0.88013),
    (0.41840, 0.23676, -0.87686), (-0.43946, -0.05500, -0.89658), (0.15046, -0.18647, -0.97087),
    (-0.13510, 0.19242, -0.97197),
)


def fibonacci_sphere(n: int, dtype=torch.float64) -> torch.Tensor:
    """n roughly uniform unit vectors [n,3] (Fibonacci lattice)."""
    i = torch.arange(n, dtype=dtype) + 0.5
    z = 1.0 - 2.0 * i / n
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    r = torch.sqrt((1.0 - z * z).clamp_min(0.0))
    return torch.stack((r * torch.cos(phi), r * torch.sin(phi), z), -1)


def _optimise_directions(n: int, iters: int = 2000, n_eval: int = 16384, seed_dirs=None) -> torch.Tensor:
    """Regenerate well-spread directions (slow: seconds); kept for reproducibility of the table."""
    U = fibonacci_sphere(n_eval)
    D = (fibonacci_sphere(n) if seed_dirs is None else seed_dirs.clone().double()).requires_grad_(True)
    opt = torch.optim.Adam([D], lr=3e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, iters)
    for _ in range(iters):
        Dn = D / D.norm(dim=-1, keepdim=True)
        f = torch.relu(U @ Dn.T).sum(-1)
        loss = ((f / f.mean() - 1.0).abs() ** 8).mean() ** 0.125
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    return (D / D.norm(dim=-1, keepdim=True)).detach()


def sphere_directions(n: int) -> torch.Tensor:
    """[n,3] float64 unit directions for the sphere init (the optimised table for n = 64)."""
    if n == 64:
        d = torch.tensor(SPHERE_DIRECTIONS, dtype=torch.float64)
    else:
        d = fibonacci_sphere(n)
    return d / d.norm(dim=-1, keepdim=True)


def _mean_relu_sum(d: torch.Tensor) -> float:
    """Average over the unit sphere of sum_i relu(d_i . u) (quasi-Monte-Carlo, Fibonacci points)."""
    u = fibonacci_sphere(20000)
    return float(torch.relu(u @ d.T).sum(-1).mean())


# ----------------------------------------------------------------------------------------------
# layers
# ----------------------------------------------------------------------------------------------


class WNLinear(nn.Module):
    """Linear layer with weight normalisation (Salimans & Kingma): ``W = g * v / ||v||`` per output
    row. Parameters ``weight_g`` [out], ``weight_v`` [out, in], ``bias`` [out]; with
    ``weight_norm=False`` a plain ``weight`` [out, in]. Any-order differentiable."""

    def __init__(self, in_features: int, out_features: int, bias: bool = True, weight_norm: bool = True):
        super().__init__()
        self.in_features, self.out_features = int(in_features), int(out_features)
        self.weight_norm = bool(weight_norm)
        w = torch.empty(out_features, in_features)
        nn.init.kaiming_uniform_(w, a=math.sqrt(5))
        if self.weight_norm:
            self.weight_v = nn.Parameter(w)
            self.weight_g = nn.Parameter(w.norm(dim=1))
        else:
            self.weight = nn.Parameter(w)
        if bias:
            bound = 1.0 / math.sqrt(in_features) if in_features > 0 else 0.0
            self.bias = nn.Parameter(torch.empty(out_features).uniform_(-bound, bound))
        else:
            self.register_parameter("bias", None)
        self.shared_weight = None  # set by SharedWeights: the effective weight as a leaf shared by many calls

    def effective_weight(self) -> torch.Tensor:
        if self.shared_weight is not None:
            return self.shared_weight
        return self.compute_effective_weight()

    def compute_effective_weight(self) -> torch.Tensor:
        if self.weight_norm:
            return self.weight_g.unsqueeze(1) * self.weight_v / self.weight_v.norm(dim=1, keepdim=True).clamp_min(1e-12)
        return self.weight

    @torch.no_grad()
    def set_weight(self, w: torch.Tensor, g: torch.Tensor | None = None):
        """Set the effective weight (and optionally the row norms ``g``, keeping direction ``w``)."""
        w = w.to(self.weight_v.dtype if self.weight_norm else self.weight.dtype)
        if self.weight_norm:
            self.weight_v.copy_(w)
            self.weight_g.copy_(w.norm(dim=1) if g is None else g)
        else:
            self.weight.copy_(w if g is None else w / w.norm(dim=1, keepdim=True) * g.unsqueeze(1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return Fnn.linear(x, self.effective_weight(), self.bias)

    def extra_repr(self) -> str:
        return f"in={self.in_features}, out={self.out_features}, weight_norm={self.weight_norm}"


class _SoftplusLinear(torch.autograd.Function):
    """``linear(softplus(h, beta), weight, bias)`` that saves the pre-activation ``h`` only and
    recomputes ``softplus(h)`` in the backward (for the weight gradient): one [..., H] activation
    less per point than the two torch ops, which keep both ``h`` (softplus backward) and
    ``softplus(h)`` (linear backward). The backward is written in differentiable torch ops, so
    ``create_graph=True`` (eikonal loss on analytic normals) differentiates it once more."""

    @staticmethod
    def forward(ctx, h, weight, bias, beta):
        ctx.save_for_backward(h, weight)
        ctx.beta = beta
        return Fnn.linear(Fnn.softplus(h, beta=beta), weight, bias)

    @staticmethod
    def backward(ctx, gy):
        h, weight = ctx.saved_tensors
        need_h, need_w, need_b = ctx.needs_input_grad[:3]
        gh = gw = gb = None
        g2 = gy.reshape(-1, gy.shape[-1])
        if need_h:
            # torch's softplus derivative (threshold 20, as Fnn.softplus's default); on CUDA one Warp kernel
            # with a one-kernel double backward (adele.ops.softplus_grad)
            gh = softplus_grad(gy @ weight, h, ctx.beta, 20.0)
        if need_w:
            gw = g2.t() @ Fnn.softplus(h, beta=ctx.beta).reshape(-1, h.shape[-1])
        if need_b:
            gb = g2.sum(0)
        return gh, gw, gb, None


class _SplitFirst(torch.autograd.Function):
    """``(h[..., 0], h[..., 1:])`` whose backward writes the input gradient once (one ``cat``; zeros
    for an output that got no gradient) instead of torch's two full-size zero-filled slice
    gradients, two copies and their sum. Differentiable again (``create_graph=True``)."""

    @staticmethod
    def forward(ctx, h):
        ctx.set_materialize_grads(False)
        ctx.shape = h.shape
        return h[..., 0], h[..., 1:]

    @staticmethod
    def backward(ctx, g0, g1):
        if g0 is None and g1 is None:
            return None
        if g0 is None:
            g0 = g1.new_zeros(ctx.shape[:-1])
        if g1 is None:
            g1 = g0.new_zeros(ctx.shape[:-1] + (ctx.shape[-1] - 1,))
        return torch.cat([g0.unsqueeze(-1), g1], -1)


def split_first(h: torch.Tensor):
    """``(h[..., 0], h[..., 1:])`` (views) with a one-pass backward (:class:`_SplitFirst`)."""
    return _SplitFirst.apply(h)


def softplus_linear(h: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, beta: float,
                    recompute: bool | None = None) -> torch.Tensor:
    """``Fnn.linear(Fnn.softplus(h, beta=beta), weight, bias)`` for ``h [..., in]``, ``weight [out, in]``.

    ``recompute`` (default: on for CUDA tensors): :class:`_SoftplusLinear`, the same forward with one
    activation less saved, at the cost of a second softplus in the backward pass -- a cheap
    memory-bound pass on a GPU, where the saved activations set the peak memory, but ~10% of a CPU
    training step (the demo on a 2-core CPU: 214 -> 235 ms), whose transcendental functions are slow.
    Otherwise, and under ``torch.autocast`` (which picks the ops' dtypes), the two plain torch ops."""
    if recompute is None:
        recompute = h.is_cuda
    if not recompute or torch.is_autocast_enabled(h.device.type):
        return Fnn.linear(Fnn.softplus(h, beta=beta), weight, bias)
    return _SoftplusLinear.apply(h, weight, bias, beta)


# ----------------------------------------------------------------------------------------------
# SDF networks
# ----------------------------------------------------------------------------------------------


class _SDFField(nn.Module):
    """Shared normal computation for SDF fields: subclasses implement ``forward(x) -> (sdf, feat)``."""

    gradient_mode: str = "analytic"
    fd_eps: float = 1e-3

    def sdf(self, x: torch.Tensor) -> torch.Tensor:
        return self.forward(x)[0]

    def forward_with_gradient(self, x: torch.Tensor, create_graph: bool = False, mode: str | None = None):
        """(sdf [...], geo_feat [..., Fg], grad [..., 3]) in one pass.

        ``sdf``/``geo_feat`` keep their graph whenever grad mode is on (so they can be used in a
        loss). ``grad`` = d sdf / d x: with ``create_graph=True`` it is differentiable w.r.t. the
        parameters (and x), else detached. ``mode`` overrides ``self.gradient_mode``."""
        mode = mode or self.gradient_mode
        if mode not in GRADIENT_MODES:
            raise ValueError(f"gradient mode must be one of {GRADIENT_MODES}, got {mode!r}")
        if x.shape[-1] != 3:
            raise ValueError(f"x: expected [..., 3] points, got {list(x.shape)}")
        if mode == "analytic":
            keep = torch.is_grad_enabled()
            with torch.enable_grad():
                xg = x if x.requires_grad else x.detach().requires_grad_(True)
                sdf, feat = self.forward(xg)
                (grad,) = torch.autograd.grad(sdf, xg, torch.ones_like(sdf), create_graph=create_graph,
                                              retain_graph=create_graph or keep)
            if not keep:
                sdf, feat = sdf.detach(), feat.detach()
            return sdf, feat, grad if create_graph else grad.detach()
        sdf, feat = self.forward(x)
        grad = self._fd_gradient(x)
        return sdf, feat, grad if create_graph else grad.detach()

    def _fd_gradient(self, x: torch.Tensor) -> torch.Tensor:
        lead = x.shape[:-1]
        xf = x.reshape(-1, 3)
        eps = float(self.fd_eps)
        offs = torch.eye(3, dtype=xf.dtype, device=xf.device) * eps  # [3,3]
        pts = torch.cat([(xf.unsqueeze(0) + offs.unsqueeze(1)), (xf.unsqueeze(0) - offs.unsqueeze(1))], 0)  # [6,P,3]
        s = self.sdf(pts.reshape(-1, 3)).reshape(2, 3, -1)
        grad = ((s[0] - s[1]) / (2.0 * eps)).transpose(0, 1)  # [P,3]
        return grad.reshape(*lead, 3)

    def gradient(self, x: torch.Tensor, create_graph: bool = False, mode: str | None = None) -> torch.Tensor:
        """d sdf / d x [..., 3] (un-normalised normals; outward = grad / |grad|)."""
        mode = mode or self.gradient_mode
        if mode == "fd":
            if x.shape[-1] != 3:
                raise ValueError(f"x: expected [..., 3] points, got {list(x.shape)}")
            g = self._fd_gradient(x)
            return g if create_graph else g.detach()
        return self.forward_with_gradient(x, create_graph=create_graph, mode=mode)[2]


class SDFNetwork(_SDFField):
    """Hash grid + feature MLP -> (SDF, geometry/appearance feature). See module docstring.

    Args:
        bound / aabb: ROI box for the hash grid (``[-bound, bound]^3`` or ``aabb`` [2,3]).
        encoding: dict of :class:`~adele.model.hashgrid.HashGrid` options (n_levels,
            n_features_per_level, log2_hashmap_size, base_resolution, max_resolution, ...).
        backend: hash grid back end, ``"torch"`` or ``"warp"``.
        hidden_dim, n_hidden_layers: feature MLP size (paper 64 x 1).
        feature_dim: size of ``geo_feat`` (MLP output is ``1 + feature_dim``).
        include_xyz: feed ``p = (x - centre) / half_extent`` besides the hash features (required by
            the sphere init).
        weight_norm: weight normalisation on all layers (paper: yes).
        softplus_beta: hidden activation softplus(beta) (NeuS/IDR: 100).
        init: ``"sphere"`` | ``"zero"`` | ``"default"``.
        sphere_radius: radius of the initial sphere, world units (paper 0.5).
        geo_init_scale: norm of the xyz weights of the first layer in the sphere init.
        gradient_mode: default for :meth:`gradient`: ``"analytic"`` or ``"fd"``; ``fd_eps``: FD step.

    ``forward(x [..., 3]) -> (sdf [...], geo_feat [..., feature_dim])`` in the table's dtype.
    """

    def __init__(self, bound: float = 0.6, aabb=None, encoding: dict | None = None, backend: str = "torch",
                 hidden_dim: int = 64, n_hidden_layers: int = 1, feature_dim: int = 15, include_xyz: bool = True,
                 weight_norm: bool = True, softplus_beta: float = 100.0, init: str = "sphere",
                 sphere_radius: float = 0.5, geo_init_scale: float = 2.0, gradient_mode: str = "analytic",
                 fd_eps: float = 1e-3):
        super().__init__()
        enc = dict(encoding or {})
        enc.setdefault("bound", bound)
        if aabb is not None:
            enc["aabb"] = aabb
        enc.setdefault("backend", backend)
        self.encoding = HashGrid(**enc)
        if gradient_mode not in GRADIENT_MODES:
            raise ValueError(f"gradient_mode must be one of {GRADIENT_MODES}, got {gradient_mode!r}")
        if init not in ("sphere", "zero", "default"):
            raise ValueError(f"init must be 'sphere', 'zero' or 'default', got {init!r}")
        if init == "sphere" and not include_xyz:
            raise ValueError("init='sphere' needs include_xyz=True")
        if n_hidden_layers < 1:
            raise ValueError("n_hidden_layers must be >= 1")
        self.gradient_mode = gradient_mode
        self.fd_eps = float(fd_eps)
        self.include_xyz = bool(include_xyz)
        self.feature_dim = int(feature_dim)
        self.hidden_dim = int(hidden_dim)
        self.softplus_beta = float(softplus_beta)
        self.sphere_radius = float(sphere_radius)
        self.init_mode = init
        aabb_t = self.encoding.aabb
        # isotropic normalisation of the xyz input: p = (x - centre) / half_extent
        self.register_buffer("xyz_center", ((aabb_t[0] + aabb_t[1]) / 2).clone())
        self.register_buffer("xyz_scale", ((aabb_t[1] - aabb_t[0]).max() / 2).reshape(()).clone())
        in_dim = self.encoding.output_dim + (3 if include_xyz else 0)
        dims = [in_dim] + [hidden_dim] * n_hidden_layers + [1 + feature_dim]
        self.layers = nn.ModuleList([WNLinear(dims[i], dims[i + 1], weight_norm=weight_norm) for i in range(len(dims) - 1)])
        self._init_weights(init, geo_init_scale)

    @property
    def backend(self) -> str:
        return self.encoding.backend

    def set_backend(self, backend: str):
        self.encoding.set_backend(backend)
        return self

    @torch.no_grad()
    def _init_weights(self, init: str, kappa: float):
        if init == "default":
            return
        last = self.layers[-1]
        H = self.hidden_dim
        if init == "zero":
            # sdf row: g = 0 -> effective weight 0, bias 0 => sdf == 0 exactly; features random
            w = last.effective_weight().clone()
            g = w.norm(dim=1)
            g[0] = 0.0
            last.set_weight(w, g)
            last.bias[0] = 0.0
            return
        # sphere init
        first = self.layers[0]
        d = sphere_directions(H)  # [H,3] float64
        w0 = torch.zeros(H, first.in_features, dtype=torch.float64)
        w0[:, :3] = kappa * d  # xyz columns; hash columns zero
        first.set_weight(w0.float())
        first.bias.zero_()
        for layer in self.layers[1:-1]:
            layer.set_weight(torch.eye(H))
            layer.bias.zero_()
        a = float(self.xyz_scale) / (kappa * _mean_relu_sum(d))
        w = last.effective_weight().clone()
        w[0] = a
        # appearance features: small random rows (std 1/sqrt(H)), zero bias
        w[1:] = torch.randn(self.feature_dim, H) / math.sqrt(H)
        last.set_weight(w)
        last.bias.zero_()
        last.bias[0] = -self.sphere_radius

    def mlp_input(self, x: torch.Tensor) -> torch.Tensor:
        """The first layer's input ``[p, hash(x)]`` with ``p = (x - centre) / scale`` (the column order of
        ``layers[0].weight``); :meth:`first_layer` computes ``layers[0](mlp_input(x))`` without building it."""
        h = self.encoding(x)
        if self.include_xyz:
            p = (x - self.xyz_center.to(x.dtype)) / self.xyz_scale.to(x.dtype)
            h = torch.cat([p.to(h.dtype), h], -1)
        return h

    def first_layer(self, x: torch.Tensor) -> torch.Tensor:
        """``layers[0](mlp_input(x))`` (pre-activation [..., hidden]). With ``include_xyz`` the encoding
        writes ``[hash(x), p, 0...]`` in one buffer (:meth:`HashGrid.encode_with_xyz`: no concatenation,
        and the Warp hash grid reads its gradient in place) and the weight's columns are permuted to
        match (a [hidden, in] copy per call, or once per :class:`SharedWeights`); equal to the
        concatenation up to float rounding."""
        first = self.layers[0]
        if not self.include_xyz:
            return first(self.encoding(x))
        z = self.encoding.encode_with_xyz(x, self.xyz_center, self.xyz_scale)
        Wz = self.shared_first if self.shared_first is not None else self.permuted_first_weight(first.effective_weight())
        return Fnn.linear(z, Wz.to(z.dtype), first.bias)

    shared_first = None  # the permuted first-layer weight while a SharedWeights is open

    def permuted_first_weight(self, W: torch.Tensor) -> torch.Tensor:
        """The first layer's weight [hidden, 3 + L*F] with its columns in the encoder's ``[hash(x), p, 0...]``
        order [hidden, L*F + 3 + tail]."""
        tail = self.encoding.xyz_tail() - 3  # zero columns after [hash(x), p] (encode_with_xyz's width)
        return torch.cat([W[:, 3:], W[:, :3], W.new_zeros(W.shape[0], tail)], 1)

    def share_weights(self) -> "SharedWeights":
        """Compute the effective (weight-normalised, permuted) weights once, as leaves that every call uses
        until :meth:`SharedWeights.finish` propagates their accumulated gradients to the parameters in
        one backward pass (a training step: instead of a weight-norm graph per call)."""
        return SharedWeights(self)

    def forward(self, x: torch.Tensor):
        """x [..., 3] world points -> (sdf [...], geo_feat [..., feature_dim])."""
        if x.shape[-1] != 3:
            raise ValueError(f"x: expected [..., 3] points, got {list(x.shape)}")
        h = self.first_layer(x)  # pre-activation
        for layer in self.layers[1:]:
            h = softplus_linear(h, layer.effective_weight(), layer.bias, self.softplus_beta)
        return split_first(h)


class SharedWeights:
    """The effective weights of an :class:`SDFNetwork` computed once and used, as leaf tensors, by every call
    until :meth:`finish` (or :meth:`discard`). A training step evaluates the network many times (grid
    vertices, each micro-batch's samples, the NeuS samples with their gradients); each call would otherwise
    rebuild ``g * v / |v|`` and the first layer's column permutation, and its backward pass would go
    through them again (~40 small ops per call). :meth:`finish` propagates the gradients that the leaves
    accumulated to ``weight_g`` / ``weight_v`` in one backward pass: the same gradients up to float
    summation order. Use as ``with net.share_weights() as sw: ...; sw.finish()``: leaving the block without
    :meth:`finish` (an exception) discards."""

    def __init__(self, net: "SDFNetwork"):
        self.net = net
        self.pairs = []  # (computed, leaf)
        for layer in net.layers:
            full = layer.compute_effective_weight()
            leaf = full.detach().requires_grad_(full.requires_grad)
            layer.shared_weight = leaf
            self.pairs.append((full, leaf))
        if net.include_xyz:
            full = net.permuted_first_weight(self.pairs[0][0])
            leaf = full.detach().requires_grad_(full.requires_grad)
            net.shared_first = leaf
            self.pairs.append((full, leaf))

    def _clear(self):
        for layer in self.net.layers:
            layer.shared_weight = None
        self.net.shared_first = None

    def finish(self) -> None:
        """Stop sharing and add the leaves' gradients into the parameters' ``.grad``."""
        self._clear()
        outs = [(full, leaf.grad) for full, leaf in self.pairs if leaf.grad is not None and full.requires_grad]
        self.pairs = []
        if outs:
            torch.autograd.backward([o for o, _ in outs], [g for _, g in outs])

    def discard(self) -> None:
        """Stop sharing without touching the parameters' gradients (a failed step)."""
        self._clear()
        self.pairs = []

    def __enter__(self) -> "SharedWeights":
        return self

    def __exit__(self, *exc) -> None:
        if self.pairs:  # not finished
            self.discard()


def sample_grid_trilinear(grid: torch.Tensor, aabb: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Trilinear sample of a node-aligned scalar grid.

    ``grid[i, j, k]`` (float [Rx, Ry, Rz]) is the value at world point
    ``lo + (i, j, k) * (hi - lo) / (R - 1)`` (i along x, j along y, k along z; aabb = [lo, hi] [2,3]).
    x [..., 3] world points (docs/conventions.md), clamped to the box. Returns [...], differentiable
    w.r.t. x (any order, zero outside the box) and w.r.t. ``grid``.
    """
    if grid.dim() != 3:
        raise ValueError(f"grid: expected [Rx,Ry,Rz], got {list(grid.shape)}")
    lead = x.shape[:-1]
    xf = x.reshape(-1, 3)
    R = torch.tensor(grid.shape, device=x.device, dtype=x.dtype)
    lo, hi = aabb[0].to(x.dtype), aabb[1].to(x.dtype)
    t = ((xf - lo) / (hi - lo)).clamp(0.0, 1.0) * (R - 1)
    i0 = torch.floor(t).detach().clamp(max=R - 2).clamp(min=0)
    f = t - i0
    i0 = i0.long()
    Ry, Rz = grid.shape[1], grid.shape[2]
    flat = grid.reshape(-1).to(x.dtype)
    out = 0.0
    for c in range(8):
        b = [(c >> d) & 1 for d in range(3)]
        w = 1.0
        for d in range(3):
            w = w * (f[:, d] if b[d] else 1.0 - f[:, d])
        idx = ((i0[:, 0] + b[0]) * Ry + (i0[:, 1] + b[1])) * Rz + (i0[:, 2] + b[2])
        out = out + w * flat[idx]
    return out.reshape(lead)


class ResidualSDF(_SDFField):
    """Large-scene SDF ``s(x) = s0(x) + lambda_res * s_res(x)`` (paper App., lambda_res = 0.1).

    ``s0`` is a static node-aligned grid (buffer ``base_grid`` [R,R,R], default 64^3 zeros until
    :meth:`set_base_grid`; layout as :func:`sample_grid_trilinear`) over ``aabb``/``bound``, sampled
    trilinearly; ``s_res`` and the features come from an :class:`SDFNetwork` with ``init="zero"``
    (randomly initialised hash grid, SDF output exactly 0 at start) sharing the same box.
    ``forward(x) -> (sdf, geo_feat)``; :meth:`gradient` as :class:`SDFNetwork`.
    """

    def __init__(self, base_grid: torch.Tensor | None = None, bound: float = 0.6, aabb=None,
                 lambda_res: float = 0.1, base_resolution_grid: int = 64, **sdf_kwargs):
        super().__init__()
        sdf_kwargs.setdefault("init", "zero")
        self.residual = SDFNetwork(bound=bound, aabb=aabb, **sdf_kwargs)
        self.lambda_res = float(lambda_res)
        self.gradient_mode = self.residual.gradient_mode
        self.fd_eps = self.residual.fd_eps
        if base_grid is None:
            base_grid = torch.zeros(base_resolution_grid, base_resolution_grid, base_resolution_grid)
        self.register_buffer("base_grid", torch.empty(0))
        self.set_base_grid(base_grid)

    @property
    def aabb(self) -> torch.Tensor:
        return self.residual.encoding.aabb

    @property
    def feature_dim(self) -> int:
        return self.residual.feature_dim

    def set_backend(self, backend: str):
        self.residual.set_backend(backend)
        return self

    def share_weights(self) -> "SharedWeights":
        """:meth:`SDFNetwork.share_weights` of the residual network."""
        return self.residual.share_weights()

    @torch.no_grad()
    def set_base_grid(self, grid: torch.Tensor):
        """Replace s0 (float [Rx,Ry,Rz], each R >= 2, values at the box's grid nodes)."""
        if grid.dim() != 3 or min(grid.shape) < 2:
            raise ValueError(f"base grid: expected [Rx,Ry,Rz] with R >= 2, got {list(grid.shape)}")
        self.base_grid = grid.detach().to(device=self.aabb.device, dtype=self.residual.encoding.table.dtype).clone()

    def base(self, x: torch.Tensor) -> torch.Tensor:
        return sample_grid_trilinear(self.base_grid, self.aabb, x)

    def forward(self, x: torch.Tensor):
        s_res, feat = self.residual(x)
        return self.base(x).to(s_res.dtype) + self.lambda_res * s_res, feat

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        key = prefix + "base_grid"
        if key in state_dict:  # allow a different grid resolution than the constructed one
            self.base_grid = torch.empty_like(state_dict[key], device=self.base_grid.device)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)


# ----------------------------------------------------------------------------------------------
# colour network
# ----------------------------------------------------------------------------------------------


#: |h| beyond which :func:`rgb_activation` continues the sigmoid linearly (slope sigmoid'(3) = 0.045)
RGB_TAIL = 3.0


def rgb_activation(h: torch.Tensor, tail: float = RGB_TAIL) -> torch.Tensor:
    """Colour output of the colour networks: ``sigmoid(h)`` for ``|h| <= tail``, continued linearly beyond
    (value and slope match at ``+-tail``), so ``d rgb / d h >= sigmoid'(tail)`` everywhere.

    Why not a plain sigmoid: its derivative vanishes as ``e^-|h|`` and, in float32, is exactly 0 once
    ``sigmoid(h)`` is exactly 1 in float32 (``h > ~17``). Early in training the colour head cannot tell the object from
    the background (the initial sphere covers most of every view of a small object), so with a constant
    background colour the L1 loss pushes all its outputs towards that colour at full strength (the L1
    gradient does not fade near the target); Adam's momentum then carries the pre-activation far past it
    (to ``h ~ 40`` on a Blender scene on white), where no gradient is left to bring it back and every render
    stays white while the geometry converges (issue 33). With the linear tails the way back has the same
    gradient as the way out. 0 and 1 are reached at ``h = -+4.05``; values slightly outside [0, 1] are
    possible during training (the loss pulls them back) and images for people are clamped."""
    core = h.clamp(-tail, tail)
    s = 1.0 / (1.0 + math.exp(-tail))
    return torch.sigmoid(core) + (s * (1.0 - s)) * (h - core)


class ColorNetwork(nn.Module):
    """Eq. 1: ``c = MLP_col(Phi_app(x), enc(d), SH(n))`` -> RGB (:func:`rgb_activation`: a sigmoid with linear tails, ~[0, 1]).

    Args:
        feature_dim: size of the appearance feature (``SDFNetwork.feature_dim``).
        hidden_dim, n_hidden_layers: MLP size (paper 64 x 2), ReLU.
        view_encoding: ``"sh"`` (real SH with ``view_degree`` bands, 16 coefficients by default) or
            ``"raw"`` (the 3 direction components).
        normal_degree: SH bands for the normal (paper: 4 -> 16 coefficients).
        weight_norm: weight normalisation (off by default).

    ``forward(feat [P, Fg], view_dir [P, 3], normal [P, 3]) -> rgb [P, 3]``; ``view_dir`` is the ray
    direction (camera -> point, world space, docs/conventions.md) and ``normal`` the outward normal
    or SDF gradient; both are normalised here. Leading dims ``[...]`` are allowed.
    """

    def __init__(self, feature_dim: int = 15, hidden_dim: int = 64, n_hidden_layers: int = 2,
                 view_encoding: str = "sh", view_degree: int = 4, normal_degree: int = 4, weight_norm: bool = False):
        super().__init__()
        if view_encoding not in ("sh", "raw"):
            raise ValueError(f"view_encoding must be 'sh' or 'raw', got {view_encoding!r}")
        self.feature_dim = int(feature_dim)
        self.view_encoding = view_encoding
        self.view_degree = int(view_degree)
        self.normal_degree = int(normal_degree)
        vdim = view_degree ** 2 if view_encoding == "sh" else 3
        in_dim = feature_dim + vdim + normal_degree ** 2
        dims = [in_dim] + [hidden_dim] * n_hidden_layers + [3]
        self.layers = nn.ModuleList([WNLinear(dims[i], dims[i + 1], weight_norm=weight_norm) for i in range(len(dims) - 1)])

    def forward(self, feat: torch.Tensor, view_dir: torch.Tensor, normal: torch.Tensor) -> torch.Tensor:
        if feat.shape[-1] != self.feature_dim:
            raise ValueError(f"feat: expected [..., {self.feature_dim}], got {list(feat.shape)}")
        if view_dir.shape[-1] != 3 or normal.shape[-1] != 3:
            raise ValueError(f"view_dir/normal: expected [..., 3], got {list(view_dir.shape)} / {list(normal.shape)}")
        v, n = self._encode_directions(view_dir, normal)
        dt = self.layers[0].bias.dtype
        return self._after_first(self.layers[0](torch.cat([feat.to(dt), v.to(dt), n.to(dt)], -1)))

    def _encode_directions(self, view_dir: torch.Tensor, normal: torch.Tensor):
        """(view-direction encoding, SH encoding of the normal)."""
        if self.view_encoding == "sh":
            v = sh_encode(view_dir, self.view_degree)
        else:
            v = view_dir / view_dir.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        return v, sh_encode(normal, self.normal_degree)

    def _after_first(self, h: torch.Tensor) -> torch.Tensor:
        """The layers after the first one, from the first layer's pre-activation ``h`` -> rgb."""
        if len(self.layers) == 1:
            return rgb_activation(h)
        h = torch.relu(h)
        for layer in self.layers[1:-1]:
            h = torch.relu(layer(h))
        return rgb_activation(self.layers[-1](h))

    def forward_grouped(self, feat: torch.Tensor, view_dir: torch.Tensor, normal: torch.Tensor,
                        pixel_feat: torch.Tensor | None = None) -> torch.Tensor:
        """:meth:`forward` for N samples per pixel that share the pixel's view direction and normal
        (depth-offset sampling): ``feat [P, N, F1]`` per sample, ``view_dir [P, 3]``, ``normal [P, 3]`` and
        optional ``pixel_feat [P, F2]`` per pixel (the appended per-image embedding), with
        ``F1 + F2 = feature_dim``; returns rgb ``[P, N, 3]``, equal to :meth:`forward` on the expanded
        inputs ``cat(feat, pixel_feat)``, ``view_dir``, ``normal`` up to float rounding.

        The first layer is split by input columns, ``W x = W_s feat + W_p [pixel_feat, enc(d), SH(n)]``,
        so the SH encodings and the per-pixel part of the product are computed once per pixel instead
        of once per sample, and the [P*N, in_dim] input is never materialised. The layers run once per
        sample slot ``n`` (``N`` GEMM chains on [P, ...] instead of one on [P*N, ...]) so that the per-pixel
        term is the GEMM's accumulator instead of a broadcast add over [P, N, hidden]."""
        if feat.dim() != 3 or view_dir.shape != (feat.shape[0], 3) or normal.shape != (feat.shape[0], 3):
            raise ValueError(f"forward_grouped: expected feat [P,N,F], view_dir/normal [P,3], got "
                             f"{list(feat.shape)}, {list(view_dir.shape)}, {list(normal.shape)}")
        F2 = 0 if pixel_feat is None else pixel_feat.shape[-1]
        if pixel_feat is not None and pixel_feat.shape[0] != feat.shape[0]:
            raise ValueError(f"forward_grouped: pixel_feat must be [P={feat.shape[0]}, F2], got {list(pixel_feat.shape)}")
        F1 = feat.shape[-1]
        if F1 + F2 != self.feature_dim:
            raise ValueError(f"forward_grouped: feat ({F1}) + pixel_feat ({F2}) columns must sum to "
                             f"feature_dim {self.feature_dim}")
        v, n = self._encode_directions(view_dir, normal)
        first = self.layers[0]
        dt = first.bias.dtype
        per_pixel = [v.to(dt), n.to(dt)] if pixel_feat is None else [pixel_feat.to(dt), v.to(dt), n.to(dt)]
        W = first.effective_weight()
        c = Fnn.linear(torch.cat(per_pixel, -1), W[:, F1:], first.bias)  # [P, H]: once per pixel
        wf = W[:, :F1].t()
        # one GEMM per sample slot n with the per-pixel term as its accumulator (addmm, beta = 1): the
        # broadcast add of c over [P, N, H] is never written; unbind (not indexing) so that the
        # backward stacks the N slices' gradients in one pass
        rgb = [self._after_first(torch.addmm(c, f, wf)) for f in feat.to(dt).unbind(1)]
        if not rgb:  # N = 0 samples per pixel
            return c.new_zeros(feat.shape[0], 0, 3)
        return rgb[0][:, None] if len(rgb) == 1 else torch.stack(rgb, 1)


# ----------------------------------------------------------------------------------------------
# learnable scalars
# ----------------------------------------------------------------------------------------------


class LearnableScalar(nn.Module):
    """A positive scalar ``value = exp(log_scale * raw)`` with one parameter ``raw`` (own module so
    the trainer can put it in its own optimiser group / learning rate).

    ``forward()`` returns the 0-dim value tensor; ``init_value`` is the value at initialisation."""

    param_name = "raw"

    def __init__(self, init_value: float, log_scale: float = 1.0):
        super().__init__()
        if init_value <= 0:
            raise ValueError(f"init_value must be > 0, got {init_value}")
        self.log_scale = float(log_scale)
        self.register_parameter(self.param_name, nn.Parameter(torch.tensor(math.log(init_value) / self.log_scale)))

    @property
    def raw_param(self) -> nn.Parameter:
        return getattr(self, self.param_name)

    def forward(self) -> torch.Tensor:
        return torch.exp(self.raw_param * self.log_scale)

    @property
    def value(self) -> float:
        return float(self.forward().detach())

    def extra_repr(self) -> str:
        return f"{self.param_name}={float(self.raw_param.detach()):.6g}, value={self.value:.6g}"


class NeuSVariance(LearnableScalar):
    """NeuS ``SingleVarianceNetwork``: parameter ``variance`` (init 0.3), inverse standard deviation
    ``s = exp(10 * variance)`` (init exp(3) ~ 20.1) used in the logistic CDF ``Phi_s(sdf)``.
    ``forward()`` returns s (0-dim); ``inv_s(n)`` returns it broadcast to [n, 1] as NeuS does."""

    param_name = "variance"

    def __init__(self, init_variance: float = 0.3):
        super().__init__(math.exp(10.0 * init_variance), log_scale=10.0)

    def inv_s(self, n: int | None = None) -> torch.Tensor:
        s = self.forward()
        return s if n is None else s.expand(n, 1)


class OffsetSigma(LearnableScalar):
    """Steepness ``sigma`` of the depth-offset opacity ``Psi(t) = 1 / (1 + exp(sigma f(t)))`` (paper
    Sec. 3.4, 1/length units), parameterised as ``sigma = exp(log_sigma)`` so it stays positive and
    Adam steps are relative. Default init sigma = 100: the outermost of 5 offset samples
    (alpha ~ 0.1) then lies ``log(9) / sigma ~ 0.022`` world units from the surface along a head-on
    ray, about one and a half spacings of the initial 250k-point tet grid in the radius-0.6 ROI."""

    param_name = "log_sigma"

    def __init__(self, init_sigma: float = 100.0):
        super().__init__(init_sigma, log_scale=1.0)
