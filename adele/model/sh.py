"""Real spherical harmonics, written out in Cartesian form (used to encode normals/view directions).

``sh_encode(d, degree)`` returns the ``degree**2`` real SH basis functions ``Y_{l,m}(d)`` for bands
``l = 0 .. degree-1`` (tiny-cuda-nn's "SphericalHarmonics" convention: *degree* counts bands, so
the paper's "4th-degree SH" encoding has 16 coefficients), ordered ``index = l*l + l + m`` with
``m = -l .. l``. ``degree`` may be 1..5 (up to l = 4, 25 coefficients).

Convention (same signs as tcnn's encoding, i.e. the Condon-Shortley phase kept):
``Y_{l,0} = Y_l^0``, ``Y_{l,m} = sqrt(2) Re Y_l^m`` for m > 0 and ``sqrt(2) Im Y_l^{|m|}`` for m < 0,
where ``Y_l^m`` is the complex orthonormal SH with the Condon-Shortley phase (scipy's
``sph_harm_y``), polar angle measured from +z and azimuth from +x towards +y. The basis is
orthonormal on the unit sphere: ``integral Y_i Y_j dOmega = delta_ij``.

Directions are world-space vectors (docs/conventions.md); they are normalised here (``normalize=True``)
because callers pass un-normalised SDF gradients as normals.
"""

from __future__ import annotations

import torch

from ..ops.sh_encode import sh_encode_warp
from ..ops.tuning import choose_backend
from ..ops.reference.sh_encode import MAX_DEGREE, sh_encode_ref

__all__ = ["sh_encode", "sh_dim", "SHEncoding"]


def sh_dim(degree: int) -> int:
    return degree * degree


def sh_encode(d: torch.Tensor, degree: int = 4, normalize: bool = True, eps: float = 1e-12,
              backend: str = "auto") -> torch.Tensor:
    """Real SH basis of directions.

    Args:
        d: float [..., 3] directions (world space).
        degree: number of bands, 1..5; output has ``degree**2`` channels.
        normalize: divide ``d`` by its norm (clamped below by ``eps``) first.
        backend: ``"warp"`` (:func:`adele.ops.sh_encode.sh_encode_warp`: one kernel forward and
            backward, float32 only, differentiable once), ``"torch"`` (the torch ops of
            :func:`adele.ops.reference.sh_encode.sh_encode_ref`: any dtype, any order of derivatives) or
            ``"auto"``: Warp for float32, torch otherwise (the environment variable ``ADELE_SH_BACKEND=torch``
            or ``warp`` overrides ``"auto"``, for A/B timings). The two agree to float rounding (bit for bit
            without ``normalize``). The Warp path is ~2x faster on a 2-core CPU (1M directions, degree
            4, fwd+bwd: 73 vs 153 ms) and keeps 12 instead of 140 bytes per direction for the backward.

    Returns:
        [..., degree**2] tensor of d's dtype; differentiable.
    """
    if choose_backend(backend, "ADELE_SH_BACKEND", d.dtype == torch.float32, "sh_encode") == "warp":
        return sh_encode_warp(d, degree, normalize, eps)
    return sh_encode_ref(d, degree, normalize, eps)


class SHEncoding(torch.nn.Module):
    """Module wrapper of :func:`sh_encode` (no parameters); ``output_dim = degree**2``."""

    def __init__(self, degree: int = 4, normalize: bool = True):
        super().__init__()
        if not 1 <= degree <= MAX_DEGREE:
            raise ValueError(f"SHEncoding: degree must be in 1..{MAX_DEGREE}, got {degree}")
        self.degree = int(degree)
        self.normalize = bool(normalize)

    @property
    def output_dim(self) -> int:
        return sh_dim(self.degree)

    def forward(self, d: torch.Tensor) -> torch.Tensor:
        return sh_encode(d, self.degree, self.normalize)

    def extra_repr(self) -> str:
        return f"degree={self.degree}, dim={self.output_dim}"
