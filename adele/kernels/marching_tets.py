"""Differentiable marching tetrahedra in Warp (paper §3.1), wrapped as a torch autograd Function.

Conventions (docs/conventions.md): SDF negative inside, positive outside; a grid vertex is *inside*
iff ``sdf < 0``, so an exact zero (``0.0`` or ``-0.0``) is treated as outside/positive everywhere
(edge crossing test and tet case code use the same predicate, hence no holes and no NaN). Tetrahedra
``[a, b, c, d]`` must be positively oriented, ``det[b - a, c - a, d - a] > 0``
(:func:`check_tet_orientation` verifies it, :func:`orient_tets` fixes it); then every output face is
wound so that ``cross(v1 - v0, v2 - v0)`` points toward ``sdf > 0`` (outward).

Usage::

    topo = TetTopology.build(tets, num_vertices)     # once per triangulation (unique edges, tet->edge)
    mesh = marching_tets(vertices, topo, sdf)        # every step; mesh.verts differentiable
    adj = mesh.edge_adjacency()                      # for the rasterizer's antialias

Per step (all on the input tensors' device, on torch's current stream):

1. classify: per unique grid edge a crossing flag (int32), per tet its case code (uint8) and
   triangle count (0, 1 or 2) from the 16-case table;
2. ``wp.utils.array_scan`` (inclusive) of both; one tiny kernel gathers the two totals and a single
   host read gets them (the only host sync of the op);
3. emit: crossing edge ``e`` writes mesh vertex ``edge_scan[e] - 1``, tet ``m`` writes its faces at
   ``tet_scan[m] - count[m]``. No atomic counters, so the output (order included) is deterministic:
   mesh vertices are the crossing edges in lexicographic ``(a, b)`` order, faces are ordered by tet
   then table slot, exactly as :func:`adele.kernels.marching_tets_ref.marching_tets_ref`.

Mesh vertex on crossing edge ``(a, b)`` (``a < b``): ``v = v_a + t (v_b - v_a)``, ``t = s_a / (s_a -
s_b)``, which is the paper's ``(|s_b| v_a + |s_a| v_b) / (|s_a| + |s_b|)`` in signed form; the
denominator is never zero on a crossing edge (one value < 0, the other >= 0). Backward: hand-written
adjoint kernel (compared against Warp's ``wp.Tape`` adjoint of the forward kernel in the tests);
``dt/ds_a = -s_b / (s_a - s_b)^2``, ``dt/ds_b = s_a / (s_a - s_b)^2`` with the squared denominator
clamped to ``>= DENOM_EPS**2`` so the sdf gradient stays finite (bounded by ``1 / DENOM_EPS``) even
when both values vanish; for one value -> 0 the exact gradient is already finite. The backward
scatters into the grid vertices with float ``wp.atomic_add`` (bitwise deterministic on CPU, where
Warp launches run serially; summation order may vary on CUDA). The forward uses no float atomics.

Dtypes: ``vertices`` / ``sdf`` float32 (training) or float64 (tests, gradcheck); index outputs int32.
"""

from __future__ import annotations

import itertools
import os
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import torch
from torch.autograd.function import once_differentiable

from ._wp import check, launch_ctx, to_wp, wp, wp_device
from .marching_tets_ref import NUM_TRIS, TET_EDGES, TRI_TABLE, tet_orientation_det

__all__ = [
    "DENOM_EPS",
    "EdgeAdjacency",
    "MTMesh",
    "TetTopology",
    "check_tet_orientation",
    "marching_tets",
    "mesh_edge_adjacency",
    "orient_tets",
    "tets_of_faces",
]

#: Clamp of ``|s_a - s_b|`` in the sdf gradient (see module docstring).
DENOM_EPS = 1e-10

_DEBUG = os.environ.get("ADELE_DEBUG", "0") not in ("", "0", "false", "False")
_uid = itertools.count(1)

# ----------------------------------------------------------------------------------------------
# Warp kernels (one module; all defined before the first launch)
# ----------------------------------------------------------------------------------------------


@wp.func
def _interp_t(sa: Any, sb: Any):
    # Zero-safe interpolation parameter from a toward b. d != 0 on a crossing edge; the d == 0
    # branch is only reachable if denormals are flushed to zero.
    d = sa - sb
    t = type(sa)(0.5)
    if d != type(sa)(0.0):
        t = wp.clamp(sa / d, type(sa)(0.0), type(sa)(1.0))
    return t


@wp.kernel(enable_backward=False)
def _classify_edges(edges: wp.array(dtype=wp.vec2i), sdf: wp.array(dtype=Any), flag: wp.array(dtype=wp.int32)):
    e = wp.tid()
    ab = edges[e]
    zero = type(sdf[0])(0.0)
    ia = sdf[ab[0]] < zero
    ib = sdf[ab[1]] < zero
    flag[e] = wp.where(ia != ib, 1, 0)


@wp.kernel(enable_backward=False)
def _classify_tets(
    tets: wp.array(dtype=wp.vec4i),
    sdf: wp.array(dtype=Any),
    num_tris: wp.array(dtype=wp.int32),
    code: wp.array(dtype=wp.uint8),
    count: wp.array(dtype=wp.int32),
):
    m = wp.tid()
    t = tets[m]
    zero = type(sdf[0])(0.0)
    c = (
        wp.where(sdf[t[0]] < zero, 1, 0)
        | wp.where(sdf[t[1]] < zero, 2, 0)
        | wp.where(sdf[t[2]] < zero, 4, 0)
        | wp.where(sdf[t[3]] < zero, 8, 0)
    )
    code[m] = wp.uint8(c)
    count[m] = num_tris[c]


@wp.kernel(enable_backward=False)
def _totals(
    edge_scan: wp.array(dtype=wp.int32),
    tet_scan: wp.array(dtype=wp.int32),
    n_edges: int,
    n_tets: int,
    totals: wp.array(dtype=wp.int32),
):
    totals[0] = edge_scan[n_edges - 1]
    totals[1] = tet_scan[n_tets - 1]


@wp.kernel
def _emit_verts(
    edges: wp.array(dtype=wp.vec2i),
    flag: wp.array(dtype=wp.int32),
    edge_scan: wp.array(dtype=wp.int32),
    vertices: wp.array(dtype=Any),
    sdf: wp.array(dtype=Any),
    verts: wp.array(dtype=Any),
    vert_edge: wp.array(dtype=wp.vec2i),
):
    e = wp.tid()
    if flag[e] == 0:
        return
    k = edge_scan[e] - 1
    ab = edges[e]
    t = _interp_t(sdf[ab[0]], sdf[ab[1]])
    va = vertices[ab[0]]
    vb = vertices[ab[1]]
    verts[k] = va + t * (vb - va)
    vert_edge[k] = ab


@wp.kernel(enable_backward=False)
def _emit_faces(
    code: wp.array(dtype=wp.uint8),
    count: wp.array(dtype=wp.int32),
    tet_scan: wp.array(dtype=wp.int32),
    tet_edges: wp.array2d(dtype=wp.int32),
    edge_scan: wp.array(dtype=wp.int32),
    tri_table: wp.array2d(dtype=wp.int32),
    faces: wp.array(dtype=wp.vec3i),
    face_tet: wp.array(dtype=wp.int32),
):
    m = wp.tid()
    n = count[m]
    if n == 0:
        return
    c = int(code[m])
    base = tet_scan[m] - n
    for j in range(n):
        f0 = edge_scan[tet_edges[m, tri_table[c, 3 * j + 0]]] - 1
        f1 = edge_scan[tet_edges[m, tri_table[c, 3 * j + 1]]] - 1
        f2 = edge_scan[tet_edges[m, tri_table[c, 3 * j + 2]]] - 1
        faces[base + j] = wp.vec3i(f0, f1, f2)
        face_tet[base + j] = m


@wp.kernel(enable_backward=False)
def _verts_backward(
    vert_edge: wp.array(dtype=wp.vec2i),
    vertices: wp.array(dtype=Any),
    sdf: wp.array(dtype=Any),
    grad_verts: wp.array(dtype=Any),
    eps2: Any,
    want_v: int,
    want_s: int,
    grad_vertices: wp.array(dtype=Any),
    grad_sdf: wp.array(dtype=Any),
):
    k = wp.tid()
    ab = vert_edge[k]
    a = ab[0]
    b = ab[1]
    sa = sdf[a]
    sb = sdf[b]
    g = grad_verts[k]
    t = _interp_t(sa, sb)
    one = type(sa)(1.0)
    if want_v != 0:
        wp.atomic_add(grad_vertices, a, (one - t) * g)
        wp.atomic_add(grad_vertices, b, t * g)
    if want_s != 0:
        d = sa - sb
        d2 = wp.max(d * d, eps2)
        gdt = wp.dot(g, vertices[b] - vertices[a])
        wp.atomic_add(grad_sdf, a, -gdt * sb / d2)
        wp.atomic_add(grad_sdf, b, gdt * sa / d2)


_F = {torch.float32: (wp.float32, wp.vec3f), torch.float64: (wp.float64, wp.vec3d)}
# concrete overloads per torch dtype (launching these skips Warp's per-launch overload inference)
_K: dict = {}
for _dt, (_s, _v) in _F.items():
    _K[_dt] = dict(
        classify_edges=wp.overload(_classify_edges, {"sdf": wp.array(dtype=_s)}),
        classify_tets=wp.overload(_classify_tets, {"sdf": wp.array(dtype=_s)}),
        emit_verts=wp.overload(
            _emit_verts, {"vertices": wp.array(dtype=_v), "sdf": wp.array(dtype=_s), "verts": wp.array(dtype=_v)}
        ),
        verts_backward=wp.overload(
            _verts_backward,
            {
                "vertices": wp.array(dtype=_v),
                "sdf": wp.array(dtype=_s),
                "grad_verts": wp.array(dtype=_v),
                "eps2": _s,
                "grad_vertices": wp.array(dtype=_v),
                "grad_sdf": wp.array(dtype=_s),
            },
        ),
    )

# ----------------------------------------------------------------------------------------------
# Topology
# ----------------------------------------------------------------------------------------------

_TABLE_CACHE: dict = {}


def _tables(device: torch.device):
    """(tri_table [16,6], num_tris [16]) int32 torch tensors and their Warp views, per device."""
    key = str(device)
    if key not in _TABLE_CACHE:
        tri = torch.tensor(TRI_TABLE, dtype=torch.int32, device=device).contiguous()
        num = torch.tensor(NUM_TRIS, dtype=torch.int32, device=device)
        _TABLE_CACHE[key] = (tri, num, to_wp(tri), to_wp(num))
    return _TABLE_CACHE[key]


@dataclass(eq=False)
class TetTopology:
    """Connectivity-only data of one tet grid, built once per triangulation, reused every step.

    Attributes:
        tets: [M,4] int32 tet vertex ids (positively oriented, see module docstring).
        edges: [E,2] int32 unique grid edges, ``a < b``, sorted lexicographically.
        tet_edges: [M,6] int32 edge id of each local tet edge, slots ``(0,1),(0,2),(0,3),(1,2),(1,3),(2,3)``.
        num_vertices: number of grid vertices N the ids refer to.
        uid: integer unique to this build (a cheap cache key for downstream consumers).
    """

    tets: torch.Tensor
    edges: torch.Tensor
    tet_edges: torch.Tensor
    num_vertices: int
    uid: int = field(default_factory=lambda: next(_uid))
    _ws: dict = field(default_factory=dict, repr=False)

    @classmethod
    def build(cls, tets, num_vertices: int | None = None, device=None) -> "TetTopology":
        """Build from ``tets`` ([M,4] integer torch tensor or numpy array).

        ``num_vertices`` defaults to ``tets.max() + 1``; ``device`` defaults to the tensor's device.
        Raises ``ValueError`` on a bad shape or out-of-range ids. Orientation is not checked here
        (see :func:`check_tet_orientation`).
        """
        if not isinstance(tets, torch.Tensor):
            tets = torch.as_tensor(tets)
        if device is not None:
            tets = tets.to(device)
        check("tets", tets, dtype=(torch.int32, torch.int64), shape=(None, 4), contiguous=False)
        t = tets.long()
        m = t.shape[0]
        if num_vertices is None:
            num_vertices = int(t.max()) + 1 if m else 0
        if m and (int(t.min()) < 0 or int(t.max()) >= num_vertices):
            raise ValueError(f"tets: vertex ids must lie in [0, {num_vertices}), got [{int(t.min())}, {int(t.max())}]")
        if num_vertices >= 2**31:
            raise ValueError("num_vertices must be < 2**31 (int32 ids)")
        loc = torch.tensor(TET_EDGES, dtype=torch.long, device=t.device)
        pairs = t[:, loc]  # [M,6,2]
        lo = torch.minimum(pairs[..., 0], pairs[..., 1])
        hi = torch.maximum(pairs[..., 0], pairs[..., 1])
        keys = (lo * num_vertices + hi).reshape(-1)
        ukeys, inv = torch.unique(keys, sorted=True, return_inverse=True)
        edges = torch.stack([ukeys // num_vertices, ukeys % num_vertices], 1).to(torch.int32).contiguous()
        return cls(
            tets=t.to(torch.int32).contiguous(),
            edges=edges,
            tet_edges=inv.reshape(m, 6).to(torch.int32).contiguous(),
            num_vertices=int(num_vertices),
        )

    @property
    def num_tets(self) -> int:
        return self.tets.shape[0]

    @property
    def num_edges(self) -> int:
        return self.edges.shape[0]

    @property
    def device(self) -> torch.device:
        return self.tets.device

    def _workspace(self):
        """Per-step int32 scratch buffers (reused every call) and cached Warp views of the topology."""
        if not self._ws:
            dev, e, m = self.device, self.num_edges, self.num_tets
            i32 = dict(dtype=torch.int32, device=dev)
            ws = dict(
                flag=torch.empty(e, **i32),
                edge_scan=torch.empty(e, **i32),
                code=torch.empty(m, dtype=torch.uint8, device=dev),
                count=torch.empty(m, **i32),
                tet_scan=torch.empty(m, **i32),
                totals=torch.zeros(2, **i32),
            )
            ws["w"] = {k: to_wp(v) for k, v in ws.items()}
            ws["w"]["edges"] = to_wp(self.edges, dtype=wp.vec2i)
            ws["w"]["tets"] = to_wp(self.tets, dtype=wp.vec4i)
            ws["w"]["tet_edges"] = to_wp(self.tet_edges)
            self._ws = ws
        return self._ws


_LAST_TOPO: list = [None, None, None, None]  # [tets tensor, version, num_vertices, topology]


def _topology_for(tets: torch.Tensor, num_vertices: int) -> TetTopology:
    """Single-entry cache so passing the same (unmodified) tets tensor repeatedly builds once."""
    c = _LAST_TOPO
    if c[0] is tets and c[1] == tets._version and c[2] == num_vertices:
        return c[3]
    topo = TetTopology.build(tets, num_vertices)
    c[:] = [tets, tets._version, num_vertices, topo]
    return topo


# ----------------------------------------------------------------------------------------------
# Orientation helpers
# ----------------------------------------------------------------------------------------------


def check_tet_orientation(vertices: torch.Tensor, tets) -> None:
    """Raise ``ValueError`` if any tet has ``det[b - a, c - a, d - a] < 0`` (float64 determinant).

    ``vertices`` [N,3] float, ``tets`` [M,4] int tensor or :class:`TetTopology`. Exactly degenerate
    tets (det == 0) are not an error (they produce no well-defined orientation but no holes either).
    Costs one pass over all tets and a host sync: used when ``marching_tets(validate=True)``.
    """
    t = tets.tets if isinstance(tets, TetTopology) else tets
    det = tet_orientation_det(vertices, t)
    bad = det < 0
    nbad = int(bad.sum())
    if nbad:
        idx = torch.nonzero(bad).squeeze(1)[:5].tolist()
        raise ValueError(
            f"{nbad} of {t.shape[0]} tets are negatively oriented (det[b-a,c-a,d-a] < 0), e.g. tets {idx}; "
            "marching_tets needs positively oriented tets (see docs/conventions.md, use orient_tets)"
        )


def orient_tets(vertices: torch.Tensor, tets: torch.Tensor) -> torch.Tensor:
    """Return a copy of ``tets`` [M,4] (same dtype) with vertices 2 and 3 swapped in negative tets."""
    det = tet_orientation_det(vertices, tets)
    out = tets.clone()
    neg = det < 0
    out[neg, 2], out[neg, 3] = tets[neg, 3], tets[neg, 2]
    return out


# ----------------------------------------------------------------------------------------------
# Mesh edge adjacency (for antialias)
# ----------------------------------------------------------------------------------------------


class EdgeAdjacency(NamedTuple):
    """Undirected edges of a triangle mesh with the opposite vertex of each incident face.

    edges: [E,2] int32, ``edges[:, 0] < edges[:, 1]``, sorted lexicographically.
    opp: [E,2] int32; ``opp[e, 0]`` is the vertex opposite edge ``e`` in its lowest-index incident
        face, ``opp[e, 1]`` the one in the other incident face, or ``-1`` for a boundary edge.
    """

    edges: torch.Tensor
    opp: torch.Tensor


def mesh_edge_adjacency(faces: torch.Tensor, num_verts: int, check_manifold: bool = True) -> EdgeAdjacency:
    """Edge adjacency of ``faces`` [F,3] int (see :class:`EdgeAdjacency`), on ``faces``' device.

    Deterministic (stable sort). With ``check_manifold`` an edge shared by more than two faces raises
    ``ValueError`` (one host sync); without it such edges keep only their two lowest-index faces.
    """
    check("faces", faces, dtype=(torch.int32, torch.int64), shape=(None, 3), contiguous=False)
    f = faces.long()
    dev = f.device
    if f.shape[0] == 0:
        z = torch.zeros(0, 2, dtype=torch.int32, device=dev)
        return EdgeAdjacency(z, z.clone())
    a = f[:, [0, 1, 2]].reshape(-1)
    b = f[:, [1, 2, 0]].reshape(-1)
    o = f[:, [2, 0, 1]].reshape(-1)
    keys = torch.minimum(a, b) * num_verts + torch.maximum(a, b)
    keys_s, order = torch.sort(keys, stable=True)
    o_s = o[order]
    ukeys, counts = torch.unique_consecutive(keys_s, return_counts=True)
    if check_manifold and ukeys.numel() and int(counts.max()) > 2:
        raise ValueError(f"mesh_edge_adjacency: {int((counts > 2).sum())} edges have more than two incident faces")
    start = torch.cumsum(counts, 0) - counts
    opp0 = o_s[start]
    opp1 = torch.where(counts >= 2, o_s[(start + 1).clamp(max=keys_s.numel() - 1)], torch.full_like(opp0, -1))
    edges = torch.stack([ukeys // num_verts, ukeys % num_verts], 1).to(torch.int32)
    return EdgeAdjacency(edges, torch.stack([opp0, opp1], 1).to(torch.int32))


# ----------------------------------------------------------------------------------------------
# Marching tets
# ----------------------------------------------------------------------------------------------


@dataclass(eq=False)
class MTMesh:
    """Output of :func:`marching_tets` (conventions: docs/conventions.md, faces wound outward).

    verts: [K,3] float (input dtype), differentiable w.r.t. grid ``vertices`` and ``sdf``.
    faces: [F,3] int32 mesh vertex ids.
    face_tet: [F] int32 id of the tet that produced each face (see :func:`tets_of_faces`).
    vert_edge: [K,2] int32 grid vertex ids ``(a, b)``, ``a < b``, of the edge each mesh vertex lies on.
    topology: the :class:`TetTopology` used.
    """

    verts: torch.Tensor
    faces: torch.Tensor
    face_tet: torch.Tensor
    vert_edge: torch.Tensor
    topology: TetTopology | None = None
    _adj: EdgeAdjacency | None = field(default=None, repr=False)

    @property
    def num_verts(self) -> int:
        return self.verts.shape[0]

    @property
    def num_faces(self) -> int:
        return self.faces.shape[0]

    def edge_adjacency(self) -> EdgeAdjacency:
        """Cached :func:`mesh_edge_adjacency` of this mesh (MT output is manifold, so no check)."""
        if self._adj is None:
            self._adj = mesh_edge_adjacency(self.faces, self.num_verts, check_manifold=False)
        return self._adj


def tets_of_faces(face_tet, face_ids: torch.Tensor, num_tets: int | None = None) -> torch.Tensor:
    """Tets that produced the given faces.

    ``face_tet``: :class:`MTMesh` or [F] int tensor; ``face_ids``: int tensor of 0-based face ids
    (any shape; negative entries, e.g. ``rast_id - 1`` of empty pixels, are ignored). Returns the
    sorted unique tet ids (int64), or with ``num_tets`` a bool mask [num_tets].
    """
    ft = face_tet.face_tet if isinstance(face_tet, MTMesh) else face_tet
    ids = face_ids.reshape(-1).long()
    ids = ids[ids >= 0]
    tets = ft.long()[ids]
    if num_tets is None:
        return torch.unique(tets)
    mask = torch.zeros(num_tets, dtype=torch.bool, device=ft.device)
    mask[tets] = True
    return mask


def _mt_forward(vertices: torch.Tensor, sdf: torch.Tensor, topo: TetTopology):
    dev = vertices.device
    wdev = wp_device(vertices)
    e_n, m_n = topo.num_edges, topo.num_tets
    _, vec = _F[vertices.dtype]
    kern = _K[vertices.dtype]
    i32 = dict(dtype=torch.int32, device=dev)
    if e_n == 0 or m_n == 0:
        return (
            torch.zeros(0, 3, dtype=vertices.dtype, device=dev),
            torch.zeros(0, 3, **i32),
            torch.zeros(0, **i32),
            torch.zeros(0, 2, **i32),
        )
    ws = topo._workspace()
    w = ws["w"]
    _, _, w_tri, w_num = _tables(dev)
    w_sdf = to_wp(sdf)
    with launch_ctx(vertices):
        wp.launch(kern["classify_edges"], dim=e_n, inputs=[w["edges"], w_sdf, w["flag"]], device=wdev)
        wp.launch(kern["classify_tets"], dim=m_n, inputs=[w["tets"], w_sdf, w_num, w["code"], w["count"]], device=wdev)
        wp.utils.array_scan(w["flag"], w["edge_scan"], inclusive=True)
        wp.utils.array_scan(w["count"], w["tet_scan"], inclusive=True)
        wp.launch(_totals, dim=1, inputs=[w["edge_scan"], w["tet_scan"], e_n, m_n, w["totals"]], device=wdev)
    k_n, f_n = ws["totals"].tolist()  # the one host sync
    verts = torch.empty(k_n, 3, dtype=vertices.dtype, device=dev)
    vert_edge = torch.empty(k_n, 2, **i32)
    faces = torch.empty(f_n, 3, **i32)
    face_tet = torch.empty(f_n, **i32)
    if k_n and f_n:
        with launch_ctx(vertices):
            wp.launch(
                kern["emit_verts"],
                dim=e_n,
                inputs=[w["edges"], w["flag"], w["edge_scan"], to_wp(vertices, dtype=vec), w_sdf,
                        to_wp(verts, dtype=vec), to_wp(vert_edge, dtype=wp.vec2i)],
                device=wdev,
            )
            wp.launch(
                _emit_faces,
                dim=m_n,
                inputs=[w["code"], w["count"], w["tet_scan"], w["tet_edges"], w["edge_scan"], w_tri,
                        to_wp(faces, dtype=wp.vec3i), to_wp(face_tet)],
                device=wdev,
            )
    return verts, faces, face_tet, vert_edge


class _MarchingTetsFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, vertices, sdf, topo):
        verts, faces, face_tet, vert_edge = _mt_forward(vertices, sdf, topo)
        ctx.save_for_backward(vertices, sdf, vert_edge)
        ctx.mark_non_differentiable(faces, face_tet, vert_edge)
        return verts, faces, face_tet, vert_edge

    @staticmethod
    @once_differentiable
    def backward(ctx, g_verts, *_):
        vertices, sdf, vert_edge = ctx.saved_tensors
        want_v, want_s = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        gv = torch.zeros_like(vertices) if want_v else None
        gs = torch.zeros_like(sdf) if want_s else None
        k_n = vert_edge.shape[0]
        if g_verts is None or k_n == 0 or not (want_v or want_s):
            return gv, gs, None
        scal, vec = _F[vertices.dtype]
        g_verts = g_verts.contiguous()
        # dummies keep the launch signature when one of the two gradients is not wanted
        gv_w = to_wp(gv if want_v else vertices.new_zeros(1, 3), dtype=vec)
        gs_w = to_wp(gs if want_s else sdf.new_zeros(1))
        with launch_ctx(vertices):
            wp.launch(
                _K[vertices.dtype]["verts_backward"],
                dim=k_n,
                inputs=[to_wp(vert_edge, dtype=wp.vec2i), to_wp(vertices, dtype=vec), to_wp(sdf),
                        to_wp(g_verts, dtype=vec), scal(DENOM_EPS**2), int(want_v), int(want_s), gv_w, gs_w],
                device=wp_device(vertices),
            )
        return gv, gs, None


def marching_tets(vertices: torch.Tensor, tets, sdf: torch.Tensor, validate: bool | None = None) -> MTMesh:
    """Extract the zero level set of ``sdf`` on a tet grid (paper §3.1; docs/conventions.md).

    Args:
        vertices: [N,3] float32 (or float64) grid vertex positions, world space.
        tets: a :class:`TetTopology` (build once per triangulation), or an [M,4] int tensor
            (a topology is then built and cached for that unmodified tensor object).
        sdf: [N] (or [N,1]) SDF at the grid vertices, same dtype and device as ``vertices``;
            negative inside; ``sdf == 0`` counts as outside.
        validate: check tet orientation (raises ``ValueError`` on negative tets; costs a pass over
            all tets and a host sync). Default: on iff the environment variable ``ADELE_DEBUG`` is set.

    Returns:
        :class:`MTMesh`. ``verts`` carries gradients to ``vertices`` and ``sdf``. Orientation is
        outward (``cross(v1 - v0, v2 - v0)`` toward ``sdf > 0``) for positively oriented tets.
    """
    check("vertices", vertices, dtype=(torch.float32, torch.float64), shape=(None, 3))
    if sdf.dim() == 2 and sdf.shape[1] == 1:
        sdf = sdf.reshape(-1)
    check("sdf", sdf, dtype=vertices.dtype, shape=(vertices.shape[0],), device=vertices.device)
    n = vertices.shape[0]
    if isinstance(tets, TetTopology):
        topo = tets
    else:
        check("tets", tets, dtype=(torch.int32, torch.int64), shape=(None, 4), device=vertices.device)
        topo = _topology_for(tets, n)
    if topo.device != vertices.device:
        raise ValueError(f"tets: topology is on {topo.device}, vertices on {vertices.device}")
    if topo.num_vertices != n:
        raise ValueError(f"tets: topology was built for {topo.num_vertices} vertices, got {n}")
    if _DEBUG if validate is None else validate:
        check_tet_orientation(vertices, topo.tets)
    verts, faces, face_tet, vert_edge = _MarchingTetsFn.apply(vertices, sdf, topo)
    return MTMesh(verts=verts, faces=faces, face_tet=face_tet, vert_edge=vert_edge, topology=topo)
