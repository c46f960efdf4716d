"""Real spherical harmonics: scipy reference, orthonormality (Monte Carlo), explicit values."""

import math

import numpy as np
import pytest
import torch

from adele.model.sh import SHEncoding, sh_dim, sh_encode


def _unit(n, seed, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(n, 3, generator=g, dtype=dtype)
    return d / d.norm(dim=-1, keepdim=True)


def _scipy_real_sh(d, n_bands):
    from scipy.special import sph_harm_y  # complex SH with Condon-Shortley phase

    x, y, z = d.numpy().T
    theta = np.arccos(np.clip(z, -1.0, 1.0))  # polar angle from +z
    phi = np.arctan2(y, x)  # azimuth from +x towards +y
    cols = []
    for l in range(n_bands):
        for m in range(-l, l + 1):
            c = sph_harm_y(l, abs(m), theta, phi)
            if m == 0:
                cols.append(c.real)
            elif m > 0:
                cols.append(math.sqrt(2.0) * c.real)
            else:
                cols.append(math.sqrt(2.0) * c.imag)
    return torch.tensor(np.stack(cols, -1))


@pytest.mark.parametrize("degree", [1, 2, 3, 4, 5])
def test_matches_scipy_reference(degree):
    d = _unit(2000, 0)
    y = sh_encode(d, degree)
    assert y.shape == (2000, sh_dim(degree))
    ref = _scipy_real_sh(d, degree)
    assert torch.allclose(y, ref, atol=1e-12), (y - ref).abs().max()


def test_orthonormal_monte_carlo():
    n = 400_000
    d = _unit(n, 1)
    y = sh_encode(d, 5)
    gram = y.T @ y * (4.0 * math.pi / n)
    err = (gram - torch.eye(25, dtype=torch.float64)).abs().max().item()
    assert err < 0.03, err  # Monte-Carlo error ~ 6e-3 here
    # a wrong constant (e.g. 10 %) or a missing cross term would show far above that
    assert (gram.diagonal() - 1).abs().max() < 0.03


def test_orthonormal_quasi_monte_carlo():
    n = 40_000  # Fibonacci lattice: much smaller integration error
    i = torch.arange(n, dtype=torch.float64) + 0.5
    z = 1 - 2 * i / n
    phi = i * math.pi * (3 - math.sqrt(5))
    r = torch.sqrt(1 - z * z)
    d = torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], -1)
    y = sh_encode(d, 5)
    gram = y.T @ y * (4.0 * math.pi / n)
    assert (gram - torch.eye(25, dtype=torch.float64)).abs().max() < 1e-3


def test_explicit_values():
    ez = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)
    y = sh_encode(ez, 5)[0]
    for l in range(5):
        for m in range(-l, l + 1):
            want = math.sqrt((2 * l + 1) / (4 * math.pi)) if m == 0 else 0.0  # at the pole only m = 0
            assert y[l * l + l + m].item() == pytest.approx(want, abs=1e-12)
    ex = torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64)
    y = sh_encode(ex, 3)[0]
    assert y[0].item() == pytest.approx(0.5 / math.sqrt(math.pi))
    assert y[3].item() == pytest.approx(-math.sqrt(3 / (4 * math.pi)))  # Y_{1,1} = -sqrt(3/4pi) x (CS phase)
    assert y[8].item() == pytest.approx(math.sqrt(15 / math.pi) / 4)  # Y_{2,2} ~ x^2 - y^2


def test_normalisation_shapes_and_gradients():
    d = _unit(7, 2).reshape(7, 1, 3).expand(7, 2, 3)
    y = sh_encode(3.5 * d, 4)
    assert y.shape == (7, 2, 16)
    assert torch.allclose(y, sh_encode(d, 4), atol=1e-12)
    raw = sh_encode(3.5 * d, 4, normalize=False)
    assert not torch.allclose(raw, y)
    x = _unit(5, 3).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda v: sh_encode(v, 5), (x,))
    enc = SHEncoding(4)
    assert enc.output_dim == 16 and torch.equal(enc(d), sh_encode(d, 4))
    for bad in (0, 6):
        with pytest.raises(ValueError):
            sh_encode(d, bad)
    with pytest.raises(ValueError):
        sh_encode(torch.zeros(3, 2), 4)


# ---------------------------------------------------------------------------------------------
# Warp kernel (adele.ops.sh_encode) against the torch reference
# ---------------------------------------------------------------------------------------------

_DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


@pytest.mark.parametrize("device", _DEVICES)
@pytest.mark.parametrize("degree", [1, 2, 3, 4, 5])
@pytest.mark.parametrize("normalize", [True, False])
def test_warp_kernel_matches_reference(device, degree, normalize):
    """Values and d/d(direction) of the Warp kernel against the float64 torch reference (and, in
    float32, bit for bit without normalisation: same operations in the same order)."""
    from adele.ops.sh_encode import sh_encode_warp
    from adele.ops.reference.sh_encode import sh_encode_ref

    g = torch.Generator().manual_seed(degree)
    d = (torch.randn(3000, 3, generator=g) * 2).to(device)
    d[0] = 0.0  # below eps: finite values and gradients
    d[1] = torch.tensor([1e-14, 0.0, 0.0])
    a = d.clone().requires_grad_()
    y = sh_encode_warp(a, degree, normalize)
    go = torch.randn(y.shape, generator=g).to(device)
    (y * go).sum().backward()
    b = d.double().requires_grad_()
    ref = sh_encode_ref(b, degree, normalize)
    assert y.shape == ref.shape == (3000, degree * degree) and y.dtype == torch.float32
    # float32 rounding grows with the polynomial's magnitude |d|^(degree-1) when not normalised
    scale = 1.0 if normalize else (1.0 + d.double().norm(dim=-1, keepdim=True)) ** (degree - 1)
    err = ((y.double() - ref).abs() / scale).max()
    assert err < 2e-6, err
    assert torch.isfinite(a.grad).all()
    if degree > 1:
        (ref * go.double()).sum().backward()
        rel = (a.grad.double() - b.grad).abs() / (b.grad.abs() + scale)
        assert rel.max() < 1e-4, rel.max()
        if not normalize:
            c = d.clone().requires_grad_()
            r32 = sh_encode_ref(c, degree, normalize)
            (r32 * go).sum().backward()
            assert torch.equal(y, r32) and torch.equal(a.grad, c.grad)
    else:
        assert (a.grad == 0).all()


def test_warp_kernel_finite_differences_and_determinism():
    from adele.ops.sh_encode import sh_encode_warp

    g = torch.Generator().manual_seed(7)
    d = torch.randn(64, 3, generator=g)
    go = torch.randn(64, 25, generator=g)
    a = d.clone().requires_grad_()
    (sh_encode_warp(a, 5) * go).sum().backward()
    h = 1e-2  # float32 central differences: O(h^2) truncation, ~1e-5 rounding
    fd = torch.zeros_like(d)
    for k in range(3):
        e = torch.zeros_like(d)
        e[:, k] = h
        fd[:, k] = ((sh_encode_warp(d + e, 5) - sh_encode_warp(d - e, 5)) * go).sum(-1) / (2 * h)
    assert torch.allclose(a.grad, fd, rtol=2e-2, atol=2e-2), (a.grad - fd).abs().max()
    a2 = d.clone().requires_grad_()
    (sh_encode_warp(a2, 5) * go).sum().backward()
    assert torch.equal(a.grad, a2.grad)
    # a strided output gradient (the SH columns of a concatenation) is read in place, same result
    a3 = d.clone().requires_grad_()
    big = torch.cat([torch.zeros(64, 2), sh_encode_warp(a3, 5), torch.zeros(64, 3)], -1)
    (big[:, 2:27] * go).sum().backward()
    assert torch.equal(a.grad, a3.grad)


def test_warp_kernel_shapes_errors_and_dispatch(monkeypatch):
    from adele.ops.sh_encode import sh_encode_warp
    from adele.ops.reference.sh_encode import sh_encode_ref

    monkeypatch.delenv("ADELE_SH_BACKEND", raising=False)

    d = _unit(6, 4, torch.float32).reshape(2, 3, 3)
    y = sh_encode_warp(d.transpose(0, 1), 4)  # non-contiguous input
    assert y.shape == (3, 2, 16)
    assert torch.equal(y, sh_encode(d.transpose(0, 1), 4))  # auto: Warp for float32
    assert sh_encode(d, 4).grad_fn is None  # (no grad needed: plain tensors either way)
    x = d.clone().requires_grad_()
    assert type(sh_encode(x, 4).grad_fn).__name__ == "_SHEncodeFnBackward"
    monkeypatch.setenv("ADELE_SH_BACKEND", "torch")
    assert type(sh_encode(x, 4).grad_fn).__name__ == "StackBackward0"
    assert torch.equal(sh_encode(d, 4), sh_encode_ref(d, 4))
    monkeypatch.setenv("ADELE_SH_BACKEND", "wrap")  # a misspelt override is refused, not ignored
    with pytest.raises(ValueError, match="ADELE_SH_BACKEND"):
        sh_encode(d, 4)
    monkeypatch.delenv("ADELE_SH_BACKEND")
    assert sh_encode_warp(torch.zeros(0, 3), 4).shape == (0, 16)
    for bad in (0, 6):
        with pytest.raises(ValueError, match="degree"):
            sh_encode_warp(d, bad)
    with pytest.raises(ValueError, match=r"\[\.\.\., 3\]"):
        sh_encode_warp(torch.zeros(4, 2), 4)
    with pytest.raises(TypeError, match="float32"):
        sh_encode_warp(d.double(), 4)
    with pytest.raises(ValueError, match="backend"):
        sh_encode(d, 4, backend="cuda")
    x = d.clone().requires_grad_()
    gx, = torch.autograd.grad(sh_encode_warp(x, 4).sum(), x, create_graph=True)
    with pytest.raises(RuntimeError):  # once differentiable
        gx.sum().backward()
    # the torch back end stays twice differentiable in float32
    gx, = torch.autograd.grad(sh_encode(x, 4, backend="torch").sum(), x, create_graph=True)
    gx.sum().backward()
