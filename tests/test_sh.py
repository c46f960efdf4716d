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
