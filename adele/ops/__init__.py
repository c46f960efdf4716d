"""Warp kernels and their torch autograd wrappers (nothing else lives here).

One module per op; the contract every op follows and how to add one: docs/development.md. Each op has a
float64 reference in :mod:`adele.ops.reference` (``reference/<op>.py``) that the tests compare against.
Launches go through :mod:`adele.ops._launch`, per-device tuning lives in :mod:`adele.ops.tuning`.
Conventions: docs/conventions.md.
"""

from .antialias import TopologyHash, antialias, antialias_construct_topology_hash
from .interpolate import interpolate
from .marching_tets import (
    EdgeAdjacency,
    MTMesh,
    TetTopology,
    check_tet_orientation,
    marching_tets,
    mesh_edge_adjacency,
    orient_tets,
    tets_of_faces,
)
from .offset_sampling import offset_sample
from .rasterize import RasterizeContext, RasterizeCudaContext, RasterizeGLContext, rasterize
from .sh_encode import sh_encode_warp
from .softplus_grad import softplus_grad

__all__ = [
    "rasterize", "interpolate", "antialias", "antialias_construct_topology_hash", "TopologyHash",
    "RasterizeContext", "RasterizeCudaContext", "RasterizeGLContext",
    "marching_tets", "TetTopology", "MTMesh", "EdgeAdjacency", "mesh_edge_adjacency",
    "check_tet_orientation", "orient_tets", "tets_of_faces", "offset_sample", "sh_encode_warp", "softplus_grad",
]
