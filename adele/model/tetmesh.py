"""Tet-mesh helpers of the tet grid (:mod:`adele.model.tetgrid`) and its refinement (:mod:`adele.strategy`):
signed tet volumes, the canonical form of a triangulation, the vertex 1-ring, vertex adjacency, and the
bookkeeping of an insert/remove of grid vertices (:class:`GridUpdate`, :func:`remap_optimizer_state`).

Conventions: docs/conventions.md (tets [a, b, c, d] positively oriented, det[b-a, c-a, d-a] > 0).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

_TET_EDGES = ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))


# --------------------------------------------------------------------------------------------------
# free helpers


def tet_signed_volumes6(points: torch.Tensor, tets: torch.Tensor, chunk: int = 1 << 20) -> torch.Tensor:
    """float64 [M] 6 x signed volume det[b-a, c-a, d-a] (docs/conventions.md) of tets [M,4] over points [N,3]."""
    p = points.detach().to(torch.float64)
    t = tets.long() if tets.device == p.device else tets.to(p.device).long()
    out = torch.empty(t.shape[0], dtype=torch.float64, device=p.device)
    for s in range(0, t.shape[0], chunk):
        q = p[t[s : s + chunk]]  # [m,4,3]
        e = q[:, 1:] - q[:, :1]
        out[s : s + chunk] = (e[:, 0] * torch.linalg.cross(e[:, 1], e[:, 2])).sum(1)
    return out


def canonical_tets(tets: torch.Tensor) -> torch.Tensor:
    """The canonical form of a triangulation: every tet [M,4] (int32 or int64, any device) written with its
    vertex ids ascending, the last two swapped where that permutation is odd (so each tet keeps its
    orientation), and the tets sorted lexicographically by those ids. Returns a new tensor of the same
    dtype and device.

    A Delaunay triangulation of points in general position is unique as a set of tets, but every back end
    lists it in its own order (scipy's Qhull, the Warp build, the Warp repair of the previous tets), and
    everything downstream -- the marching-tets faces and their order, the densification's draws over the
    tets, float sums in that order -- follows the order. In canonical form the same set is the same tensor,
    so back ends that agree on the set give the same training run.
    """
    if tets.ndim != 2 or tets.shape[1] != 4:
        raise ValueError(f"canonical_tets: expected tets of shape [M,4], got {tuple(tets.shape)}")
    if tets.shape[0] == 0:
        return tets.clone()
    # a 4-input sorting network (5 compare-exchanges, elementwise: no segmented sort); the parity of the
    # permutation is the parity of the number of exchanges that swapped
    c = [tets[:, k].long() for k in range(4)]
    odd = torch.zeros(tets.shape[0], dtype=torch.bool, device=tets.device)
    for i, j in ((0, 1), (2, 3), (0, 2), (1, 3), (1, 2)):
        swap = c[i] > c[j]
        odd ^= swap
        c[i], c[j] = torch.minimum(c[i], c[j]), torch.maximum(c[i], c[j])
    s = torch.stack([c[0], c[1], torch.where(odd, c[3], c[2]), torch.where(odd, c[2], c[3])], 1)
    # lexicographic order of (s0, s1, s2, s3): two stable sorts on packed pairs (ids < 2^31); no host sync
    base = 1 << 31
    order = torch.argsort(s[:, 2] * base + s[:, 3], stable=True)
    order = order[torch.argsort(s[order, 0] * base + s[order, 1], stable=True)]
    return s[order].to(tets.dtype)


def one_ring_mask(tets: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``mask`` (bool [N]) plus every vertex sharing a tet with a masked vertex (1-ring in the tet graph).

    tets: int [M,4]. Returns bool [N]. (In a tet every vertex pair is an edge, so this is the edge 1-ring.)
    """
    t = tets.long()
    hit = mask[t].any(1)
    out = mask.clone()
    out[t[hit].reshape(-1)] = True
    return out


def vertex_adjacency(tets: torch.Tensor, num_vertices: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Vertex 1-ring graph of a tet mesh in CSR form (vectorised).

    Returns (indptr int64 [N+1], indices int64 [2E]): the neighbours of vertex i are
    ``indices[indptr[i]:indptr[i+1]]`` (sorted, unique).
    """
    t = tets.long()
    e = torch.cat([t[:, [i, j]] for i, j in _TET_EDGES], 0)
    e = torch.cat([e, e.flip(1)], 0)
    key = torch.unique(e[:, 0] * num_vertices + e[:, 1])
    src, dst = key // num_vertices, key % num_vertices
    counts = torch.bincount(src, minlength=num_vertices)
    indptr = torch.zeros(num_vertices + 1, dtype=torch.int64, device=t.device)
    indptr[1:] = torch.cumsum(counts, 0)
    return indptr, dst


@dataclass
class GridUpdate:
    """What an insert/remove did to the vertex array.

    index: int64 [N_after] old row of every new row, -1 for inserted points (zero optimiser moments).
    kind: "densify" | "prune" | "none".
    n_before, n_after: vertex counts.
    parent_tet: densify only, int64 [K] tet (of the connectivity before the insert) each new point
        was sampled in; the new points are rows ``n_before + arange(K)``.
    barycentric: densify only, float32 [K,4] barycentric coordinates used (before ROI clamping).
    """

    index: torch.Tensor
    kind: str
    n_before: int
    n_after: int
    parent_tet: torch.Tensor | None = None
    barycentric: torch.Tensor | None = None

    @property
    def n_inserted(self) -> int:
        return int((self.index < 0).sum())

    @property
    def n_removed(self) -> int:
        return self.n_before - (self.n_after - self.n_inserted)


def remap_optimizer_state(optimizer: torch.optim.Optimizer, old_param: torch.Tensor, new_param: torch.Tensor,
                          index: torch.Tensor) -> None:
    """Replace ``old_param`` by ``new_param`` in ``optimizer`` and re-index its per-row state.

    index: int64 [N_new]; row i of the new parameter continues old row ``index[i]``, or starts fresh
    (zero moments) where ``index[i] < 0``. Every state tensor shaped like ``old_param`` (AdamW exp_avg,
    exp_avg_sq, max_exp_avg_sq; SGD momentum_buffer) is gathered; other entries (``step``) are kept.
    """
    n_old = old_param.shape[0]
    found = False
    for group in optimizer.param_groups:
        for k, p in enumerate(group["params"]):
            if p is old_param:
                group["params"][k] = new_param
                found = True
    if not found:
        raise ValueError("remap_optimizer_state: old_param is not in the optimizer's param groups")
    state = optimizer.state.pop(old_param, None)
    if not state:
        return
    index = index.to(old_param.device).long()
    keep = index >= 0
    src = index[keep]
    new_state = {}
    for key, v in state.items():
        if torch.is_tensor(v) and v.dim() >= 1 and v.shape[0] == n_old and v.shape[1:] == old_param.shape[1:]:
            nv = torch.zeros((index.shape[0],) + tuple(v.shape[1:]), dtype=v.dtype, device=v.device)
            nv[keep] = v[src]
            new_state[key] = nv
        else:
            new_state[key] = v
    optimizer.state[new_param] = new_state
