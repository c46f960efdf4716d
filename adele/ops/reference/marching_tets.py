"""Pure-torch reference marching tetrahedra (DMTet / nvdiffrec style, vectorised).

This is the slow-but-obviously-correct reference of :func:`adele.ops.marching_tets.marching_tets`
and the baseline it is benchmarked against. Everything is plain torch, differentiable through torch
autograd; call it with float64 tensors for a reference and with float32 for a fair speed baseline.
Unique edges are recomputed every call (as DMTet does).

Conventions (docs/conventions.md): the SDF is negative inside; a grid vertex is *inside* iff
``sdf < 0`` (so ``sdf == 0``, including ``-0.0``, counts as outside / positive); tetrahedra
``[a, b, c, d]`` are positively oriented when ``det[b - a, c - a, d - a] > 0``; for positively
oriented tets every face is wound so that ``cross(v1 - v0, v2 - v0)`` points toward ``sdf > 0``
(outward).

Output ordering (identical to the Warp kernel, so the two can be compared element-wise):

- mesh vertices are the crossing grid edges ``(a, b)``, ``a < b``, in lexicographic order;
- faces are ordered by source tet index, then by the triangle's slot in :data:`TRI_TABLE`.

Case table. Local tet edges are :data:`TET_EDGES` ``= (0,1),(0,2),(0,3),(1,2),(1,3),(2,3)``. The
case code of a tet is ``sum_k 2**k * [s_k < 0]``. :func:`_build_tables` derives the 16-case table
from geometry instead of hard-coding it: 1 inside (or 1 outside) vertex -> one triangle on its three
edges; 2 inside -> the quad on the four crossing edges split along one diagonal; each triangle is
wound by checking its normal against (outside centroid - inside centroid) on the unit tet. Because
every such triangle's plane separates the inside from the outside corners for any crossing positions
in (0, 1), the winding is invariant under orientation-preserving affine maps, i.e. valid for every
positively oriented tet.
"""

from __future__ import annotations


import torch

#: Local vertex pairs of the six tet edges (edge slot -> (i, j), i < j).
TET_EDGES = ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))


def _build_tables():
    edge_slot = {e: k for k, e in enumerate(TET_EDGES)}
    corners = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=torch.float64)
    mid = lambda e: 0.5 * (corners[e[0]] + corners[e[1]])  # noqa: E731
    table, counts = [], []
    for code in range(16):
        inside = [k for k in range(4) if (code >> k) & 1]
        outside = [k for k in range(4) if not (code >> k) & 1]
        if len(inside) in (0, 4):
            tris = []
        elif len(inside) in (1, 3):
            lone = inside[0] if len(inside) == 1 else outside[0]
            others = [k for k in range(4) if k != lone]
            tris = [[tuple(sorted((lone, o))) for o in others]]
        else:
            p, q = inside
            r, s = outside
            cyc = [(p, r), (p, s), (q, s), (q, r)]
            cyc = [tuple(sorted(e)) for e in cyc]
            tris = [[cyc[0], cyc[1], cyc[2]], [cyc[0], cyc[2], cyc[3]]]
        row = []
        if tris:
            out_dir = corners[outside].mean(0) - corners[inside].mean(0)
            for tri in tris:
                v0, v1, v2 = (mid(e) for e in tri)
                if torch.dot(torch.linalg.cross(v1 - v0, v2 - v0), out_dir) < 0:
                    tri = [tri[0], tri[2], tri[1]]
                row += [edge_slot[e] for e in tri]
        counts.append(len(tris))
        table.append(row + [-1] * (6 - len(row)))
    return table, counts


_TABLE, _COUNTS = _build_tables()
#: [16, 6] local edge slots of up to two triangles per case code (-1 padded).
TRI_TABLE = tuple(tuple(r) for r in _TABLE)
#: [16] number of triangles per case code.
NUM_TRIS = tuple(_COUNTS)


def tet_orientation_det(vertices: torch.Tensor, tets: torch.Tensor) -> torch.Tensor:
    """float64 [M] ``det[b - a, c - a, d - a]`` of each tet (``vertices`` [N,3], ``tets`` [M,4])."""
    v = vertices.detach().to(torch.float64)
    t = tets.long()
    a, b, c, d = (v[t[:, k]] for k in range(4))
    return torch.linalg.det(torch.stack([b - a, c - a, d - a], dim=-1))


def marching_tets_ref(vertices: torch.Tensor, tets: torch.Tensor, sdf: torch.Tensor):
    """Reference marching tets.

    Args:
        vertices: [N,3] float grid vertex positions (any float dtype; float64 for a reference).
        tets: [M,4] integer tet vertex ids, positively oriented (see module docstring).
        sdf: [N] float SDF at the grid vertices, same dtype as ``vertices``.

    Returns:
        ``(verts [K,3], faces [F,3] int64, face_tet [F] int64, vert_edge [K,2] int64)``; ``verts`` is
        differentiable w.r.t. ``vertices`` and ``sdf`` through torch autograd. Vertex on crossing
        edge (a, b): ``v = v_a + t (v_b - v_a)`` with ``t = s_a / (s_a - s_b)``, which equals the
        paper's ``(|s_b| v_a + |s_a| v_b) / (|s_a| + |s_b|)`` and never divides by zero on a
        crossing edge (one of s_a, s_b is < 0, the other >= 0).
    """
    dev = vertices.device
    tets = tets.long()
    n = vertices.shape[0]
    tri_table = torch.tensor(TRI_TABLE, dtype=torch.long, device=dev)
    num_tris = torch.tensor(NUM_TRIS, dtype=torch.long, device=dev)
    tet_edges = torch.tensor(TET_EDGES, dtype=torch.long, device=dev)

    inside = sdf < 0
    code = (inside[tets].long() * (2 ** torch.arange(4, device=dev))).sum(1)
    ntri = num_tris[code]
    valid = torch.nonzero(ntri > 0).squeeze(1)
    vt = tets[valid]
    vcode = code[valid]

    # unique edges of the valid tets (all crossing edges belong to some valid tet)
    pairs = vt[:, tet_edges]  # [Mv, 6, 2]
    pairs, _ = torch.sort(pairs, dim=-1)
    keys = pairs[..., 0] * n + pairs[..., 1]
    ukeys, inv = torch.unique(keys.reshape(-1), sorted=True, return_inverse=True)
    ua, ub = ukeys // n, ukeys % n
    crossing = inside[ua] != inside[ub]
    vid_of_unique = torch.cumsum(crossing.long(), 0) - 1
    ea, eb = ua[crossing], ub[crossing]

    sa, sb = sdf[ea], sdf[eb]
    t = (sa / (sa - sb)).unsqueeze(1)
    va, vb = vertices[ea], vertices[eb]
    verts = va + t * (vb - va)

    local = tri_table[vcode]  # [Mv, 6]
    edge_vid = vid_of_unique[inv].reshape(-1, 6)  # [Mv, 6] mesh vertex per local edge (or garbage)
    fv = torch.gather(edge_vid, 1, local.clamp(min=0)).reshape(-1, 2, 3)
    keep = torch.arange(2, device=dev)[None, :] < ntri[valid][:, None]  # [Mv, 2]
    faces = fv[keep]
    face_tet = valid[:, None].expand(-1, 2)[keep]
    vert_edge = torch.stack([ea, eb], 1)
    return verts, faces, face_tet, vert_edge
