"""Pure-torch reference of the real spherical-harmonics encoding (convention: :mod:`adele.model.sh`).

:func:`sh_encode_ref` writes the Cartesian polynomials out as torch ops (any dtype, differentiable any
number of times); the Warp kernel in :mod:`adele.ops.sh_encode` computes the same expressions in the
same order and is tested against this in float64. The constants ``C_l^m`` are the normalisations of
the Cartesian polynomials (orthonormal basis, Condon-Shortley phase kept, tcnn's signs).
"""

from __future__ import annotations

import torch

__all__ = ["sh_encode_ref", "MAX_DEGREE"]

MAX_DEGREE = 5

# constants: C_l^m = normalisation of the Cartesian polynomial (see docstring for the convention)
_C00 = 0.28209479177387814  # 1 / (2 sqrt(pi))
_C1 = 0.4886025119029199  # sqrt(3 / (4 pi))
_C2_2 = 1.0925484305920792  # sqrt(15 / pi) / 2        (xy, yz, xz)
_C2_0 = 0.31539156525252005  # sqrt(5 / pi) / 4         (3 z^2 - 1)
_C2_2b = 0.5462742152960396  # sqrt(15 / pi) / 4        (x^2 - y^2)
_C3_3 = 0.5900435899266435  # sqrt(35 / (2 pi)) / 4
_C3_2 = 2.890611442640554  # sqrt(105 / pi) / 2
_C3_1 = 0.4570457994644658  # sqrt(21 / (2 pi)) / 4
_C3_0 = 0.3731763325901154  # sqrt(7 / pi) / 4
_C3_2b = 1.445305721320277  # sqrt(105 / pi) / 4
_C4_4 = 2.5033429417967046  # 3 sqrt(35 / pi) / 4        xy (x^2 - y^2)
_C4_3 = 1.7701307697799304  # 3 sqrt(35 / (2 pi)) / 4
_C4_2 = 0.9461746957575601  # 3 sqrt(5 / pi) / 4         xy (7 z^2 - 1)
_C4_1 = 0.6690465435572892  # 3 sqrt(5 / (2 pi)) / 4
_C4_0 = 0.10578554691520431  # 3 / (16 sqrt(pi))
_C4_2b = 0.47308734787878004  # 3 sqrt(5 / pi) / 8        (x^2 - y^2)(7 z^2 - 1)
_C4_4b = 0.6258357354491761  # 3 sqrt(35 / pi) / 16      x^4 - 6 x^2 y^2 + y^4


def sh_encode_ref(d: torch.Tensor, degree: int = 4, normalize: bool = True, eps: float = 1e-12) -> torch.Tensor:
    """Real SH basis of directions.

    Args:
        d: float [..., 3] directions (world space).
        degree: number of bands, 1..5; output has ``degree**2`` channels.
        normalize: divide ``d`` by its norm (clamped below by ``eps``) first.

    Returns:
        [..., degree**2] tensor of d's dtype; differentiable.
    """
    if d.shape[-1] != 3:
        raise ValueError(f"sh_encode: expected [..., 3] directions, got {list(d.shape)}")
    if not 1 <= degree <= MAX_DEGREE:
        raise ValueError(f"sh_encode: degree must be in 1..{MAX_DEGREE}, got {degree}")
    if normalize:
        d = d / d.norm(dim=-1, keepdim=True).clamp_min(eps)
    x, y, z = d.unbind(-1)
    out = [torch.full_like(x, _C00)]
    if degree > 1:
        out += [-_C1 * y, _C1 * z, -_C1 * x]
    if degree > 2:
        xx, yy, zz = x * x, y * y, z * z
        xy, yz, xz = x * y, y * z, x * z
        out += [
            _C2_2 * xy,
            -_C2_2 * yz,
            _C2_0 * (3.0 * zz - 1.0),
            -_C2_2 * xz,
            _C2_2b * (xx - yy),
        ]
    if degree > 3:
        out += [
            -_C3_3 * y * (3.0 * xx - yy),
            _C3_2 * xy * z,
            -_C3_1 * y * (5.0 * zz - 1.0),
            _C3_0 * z * (5.0 * zz - 3.0),
            -_C3_1 * x * (5.0 * zz - 1.0),
            _C3_2b * z * (xx - yy),
            -_C3_3 * x * (xx - 3.0 * yy),
        ]
    if degree > 4:
        out += [
            _C4_4 * xy * (xx - yy),
            -_C4_3 * yz * (3.0 * xx - yy),
            _C4_2 * xy * (7.0 * zz - 1.0),
            -_C4_1 * yz * (7.0 * zz - 3.0),
            _C4_0 * (35.0 * zz * zz - 30.0 * zz + 3.0),
            -_C4_1 * xz * (7.0 * zz - 3.0),
            _C4_2b * (xx - yy) * (7.0 * zz - 1.0),
            -_C4_3 * xz * (xx - 3.0 * yy),
            _C4_4b * (xx * xx - 6.0 * xx * yy + yy * yy),
        ]
    return torch.stack(out, -1)


