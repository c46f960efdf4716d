"""Mesh extraction on a dense regular lattice (``eval.dense_extraction = n``).

For runs whose tet grid says nothing about the field's resolution -- the NeuS-only ablation
(``render.mesh=false``) trains on the static initial grid -- the SDF is sampled on an ``n^3`` lattice of
points spanning the ROI's bounding cube, each lattice cube is split into the 6 tets of the Kuhn
(Freudenthal) subdivision along its main diagonal (the tets of neighbouring cubes share faces, so the
lattice is a conforming tet grid), and :func:`adele.ops.marching_tets.marching_tets` extracts the zero
level set, as for the trained grid. Lattice points outside the ROI (the ball of ``radius`` for a sphere
ROI) get their SDF clamped to be positive, so the mesh stays closed inside the ROI like the trained grid's
(whose cage is forced positive). With ``n`` lattice points per side the mesh resolves features down to
about ``2 * radius / (n - 1)``; choose ``n^3`` at least the number of points of the grid being compared
(ADELE's final grid) for a fair comparison.
"""

from __future__ import annotations

import itertools

import torch

#: the 6 Kuhn tets of the unit cube, as corner ids ``(dx | dy << 1 | dz << 2)``: one per axis order of the path
#: from corner 0 to corner 7, each positively oriented (checked in :func:`kuhn_tets`)
_CUBE_CORNERS = torch.tensor([[(c >> 0) & 1, (c >> 1) & 1, (c >> 2) & 1] for c in range(8)], dtype=torch.float64)


def kuhn_tets() -> torch.Tensor:
    """[6,4] int64 corner ids of the Kuhn subdivision of a cube, positively oriented
    (``det[v1 - v0, v2 - v0, v3 - v0] > 0``, docs/conventions.md)."""
    out = []
    for perm in itertools.permutations(range(3)):
        ids, c = [0], 0
        for axis in perm:
            c |= 1 << axis
            ids.append(c)
        p = _CUBE_CORNERS[ids]
        if torch.linalg.det(torch.stack([p[1] - p[0], p[2] - p[0], p[3] - p[0]])) < 0:
            ids[1], ids[2] = ids[2], ids[1]
        out.append(ids)
    return torch.tensor(out, dtype=torch.int64)


def lattice(n: int, center, half: float, device="cpu") -> tuple[torch.Tensor, torch.Tensor]:
    """(points [n^3,3] float32, tets [6 (n-1)^3, 4] int32) of the Kuhn tet lattice on the cube of half side
    ``half`` around ``center``; point ``(i, j, k)`` (x fastest) has id ``i + n j + n^2 k``."""
    if n < 2:
        raise ValueError(f"dense lattice: n must be >= 2, got {n}")
    if n ** 3 >= 2 ** 31:
        raise ValueError(f"dense lattice: n = {n} gives more than 2^31 points")
    ax = torch.linspace(-half, half, n, dtype=torch.float64)
    z, y, x = torch.meshgrid(ax, ax, ax, indexing="ij")
    pts = (torch.stack([x, y, z], -1).reshape(-1, 3) + torch.tensor(center, dtype=torch.float64)).float()
    c = torch.arange(n - 1)
    ck, cj, ci = torch.meshgrid(c, c, c, indexing="ij")
    base = (ci + n * cj + n * n * ck).reshape(-1)  # [C] id of each cube's corner 0
    corner = _CUBE_CORNERS.long()
    offs = corner[:, 0] + n * corner[:, 1] + n * n * corner[:, 2]  # [8] id offsets of the cube corners
    tets = (base[:, None, None] + offs[kuhn_tets()][None]).reshape(-1, 4)
    return pts.to(device), tets.to(torch.int32).to(device)


@torch.no_grad()
def extract_dense(sdf_fn, n: int, roi, device="cpu", chunk: int = 1 << 18):
    """Marching tets of ``sdf_fn`` (points [P,3] -> SDF [P]) on the ``n^3`` lattice over ``roi``
    (:class:`adele.model.roi.ROI`: ``kind`` sphere / cube, ``center``, ``half``). Returns the
    :class:`~adele.ops.marching_tets.MTMesh` (vertices in the same normalised frame as the grid's)."""
    from adele.ops.marching_tets import TetTopology, marching_tets

    pts, tets = lattice(n, roi.center, roi.half, device=device)
    sdf = torch.cat([sdf_fn(pts[s:s + chunk]).reshape(-1).float() for s in range(0, pts.shape[0], chunk)])
    if roi.kind == "sphere":  # outside the ball the field is unconstrained: keep the surface inside the ROI
        c = torch.tensor(roi.center, dtype=pts.dtype, device=pts.device)
        outside = (pts - c).norm(dim=-1) > roi.half
        sdf = torch.where(outside, sdf.clamp_min(1e-3), sdf)
    topo = TetTopology.build(tets, pts.shape[0])
    return marching_tets(pts, topo, sdf.contiguous())
