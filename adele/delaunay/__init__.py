"""Delaunay tetrahedralisation of the tet grid's points (paper §3.2): one front end, three back ends.

* :mod:`.frontend`: :func:`triangulate` and :func:`repair_triangulation` (input checks, near-duplicate
  and flat-tet repair, positive orientation, for every back end), :func:`resolve_backend`, and the
  scipy (Qhull) and tetgen back ends. numpy/scipy only: importing this package stays cheap (no Warp).
* :mod:`.warp`: the ``warp`` back end, exact-predicate Delaunay and incremental repair in NVIDIA Warp,
  imported on first use.
* :mod:`.check`: an independent float64 checker of a triangulation (tests, ``ADELE_DELAUNAY_VALIDATE``).
"""

from .frontend import (
    BACKENDS,
    Triangulation,
    TriangulationError,
    available_backends,
    orient_tets,
    repair_triangulation,
    resolve_backend,
    tet_signed_volumes6,
    tetgen_status,
    triangulate,
)

__all__ = [
    "triangulate", "repair_triangulation", "resolve_backend", "Triangulation", "TriangulationError", "BACKENDS",
    "available_backends", "tetgen_status", "tet_signed_volumes6", "orient_tets",
]
