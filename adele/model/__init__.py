"""Torch modules: hash grid, SDF / colour networks, tetrahedral grid; the ROI, the assembled fields of a
run and the model bundle (:mod:`adele.model.bundle`).

The model never launches Warp kernels directly; it calls the autograd wrappers in
:mod:`adele.ops`. Conventions: docs/conventions.md.
"""

from .fields import ColorNetwork, NeuSVariance, OffsetSigma, ResidualSDF, SDFNetwork
from .hashgrid import HashGrid
from .sh import SHEncoding, sh_encode
from .tetgrid import TetGrid
from .tetmesh import GridUpdate, remap_optimizer_state

__all__ = [
    "HashGrid", "SDFNetwork", "ColorNetwork", "ResidualSDF", "NeuSVariance", "OffsetSigma",
    "SHEncoding", "sh_encode", "TetGrid", "GridUpdate", "remap_optimizer_state",
]
