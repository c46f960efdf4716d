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

Per step (all on the input tensors' device, on torch's current stream), over chunks ``c`` of
:data:`CHUNK_TETS` = 8 consecutive tets ``[8c, 8c+8)`` and ``ce`` consecutive edges ``[ce c, ce c+ce)``
(``ce`` the smallest even number >= E / C, at most 48 since ``E <= 6 M``):

1. pack + classify (2 Warp launches): the inside bits ``sdf < 0`` of all grid vertices are packed
   32 to a word (a 128 KiB table for 1M vertices, so the classify gathers stay in cache); then one
   thread per chunk (coalesced reads of chunk-major copies of the tets and edges on CUDA) writes the
   8 case codes (4 bits each), a crossing bit per edge, and
   ``cnt[c] = (#crossing edges << 32) | #triangles`` (triangle counts from the 16-case table);
2. one inclusive ``torch.cumsum`` of ``cnt`` scans both counts at once; its last element holds both
   totals, read with one ``.item()`` -- the only host sync of the op (forward and backward);
3. emit (1 Warp launch; on CUDA one thread per tet and one per edge, on CPU one per chunk, see
   :class:`_Workspace`): a crossing edge writes its mesh vertex
   at the high word of its chunk's exclusive offset ``scan[c] - cnt[c]`` plus the crossing bits below
   it; a tet writes its faces at the low word plus the triangles of the chunk's earlier tets; a
   face's mesh vertex ids come the same way from each edge's chunk. No atomic counters, so the
   output (order included) is deterministic: mesh vertices are the crossing edges in lexicographic
   ``(a, b)`` order, faces are ordered by tet then table slot, exactly as
   :func:`adele.ops.reference.marching_tets.marching_tets_ref`.

The chunk-major copies (CUDA), the bit table and the per-chunk buffers (4 x C int64) live in the
topology's workspace (built on the first call, reused); the launches are recorded once per topology
and dtype
(:class:`warp.Launch`) and replayed with the call's tensors, so a warm forward costs three launches,
one cumsum, one 8-byte read and the four output allocations (nothing is zero-filled). The backward
is one launch over the K mesh vertices plus the zero-filled gradient buffers of the inputs that
need one.

Mesh vertex on crossing edge ``(a, b)`` (``a < b``): ``v = v_a + t (v_b - v_a)``, ``t = s_a / (s_a -
s_b)``, which is the paper's ``(|s_b| v_a + |s_a| v_b) / (|s_a| + |s_b|)`` in signed form; the
denominator is never zero on a crossing edge (one value < 0, the other >= 0). Backward: hand-written
adjoint kernel (compared in the tests against Warp's ``wp.Tape`` adjoint of the same vertex formula);
``dt/ds_a = -s_b / (s_a - s_b)^2``, ``dt/ds_b = s_a / (s_a - s_b)^2`` with the squared denominator
clamped to ``>= DENOM_EPS**2`` so the sdf gradient stays finite (bounded by ``1 / DENOM_EPS``) even
when both values vanish; for one value -> 0 the exact gradient is already finite. The backward
scatters into the grid vertices with float ``wp.atomic_add`` (bitwise deterministic on CPU, where
Warp launches run serially; summation order may vary on CUDA). The forward uses no float atomics.

Dtypes: ``vertices`` / ``sdf`` float32 (training) or float64 (tests, gradcheck); index outputs int32.
"""

from __future__ import annotations

import itertools
import threading
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import torch
from torch.autograd.function import once_differentiable

from .. import envvars
from ._launch import Kernel, array_desc
from ._marching_tets_kernels import CHUNK_TETS, _classify, _interp_verts, _K  # noqa: F401 (_interp_verts: tests)
from ._wp import check
from .reference.marching_tets import NUM_TRIS, TET_EDGES, TRI_TABLE, tet_orientation_det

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

_uid = itertools.count(1)

# the launches of the op (adele.ops._launch), per torch dtype
_L = {dt: {name: Kernel(k[name]) for name in ("pack_inside", "emit_chunks", "emit_elems", "verts_backward")}
      for dt, k in _K.items()}
_L_CLASSIFY = Kernel(_classify)


# ----------------------------------------------------------------------------------------------
# Topology
# ----------------------------------------------------------------------------------------------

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
    _ws: Any = field(default=None, repr=False)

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

    def __getstate__(self):
        # pickling / deepcopy leave the workspace (locks, recorded launches) behind; it is rebuilt
        # on the next call
        state = self.__dict__.copy()
        state["_ws"] = None
        return state

    def _workspace(self) -> "_Workspace":
        """Per-topology scratch buffers and recorded Warp launches (created on first use, reused)."""
        if self._ws is None:
            self._ws = _Workspace(self)
        return self._ws


class _Workspace:
    """Scratch of one :class:`TetTopology` (built on first use, reused every call).

    Chunk c (C = ceil(M / CHUNK_TETS) chunks) owns tets [8c, 8c+8) and edges [ce c, ce c + ce) with
    ``ce`` the smallest even number >= E / C (<= 48, as E <= 6 M). Holds the packed inside bits
    ``bits`` [nw] (vertex v at word ``v & (nw - 1)``, bit ``v >> log2(nw)``, nw a power of two),
    four per-chunk int64 buffers ``cnt``, ``scan``, ``codes``, ``emask`` [C], the case tables, and the
    launch descriptors of these and of the topology's arrays (:meth:`bound`, made once: only the per-call
    tensors are described at each call).

    ``chunk_major`` (default: on for CUDA) selects the GPU layout: chunk-major copies of the tets and
    edges (``tets_t`` [8 C] vec4i, ``edges_t`` [ce C] vec2i, element (i, c) at i C + c, zero padded;
    about the size of ``tets`` + ``edges`` again) so that the classify threads read coalesced, and the
    per-element emit kernel (one thread per tet and per edge). Without it (CPU, where launches run
    serially and per-thread overhead dominates) classify reads the topology's arrays and emit runs
    one thread per chunk. Both layouts give identical results (tested on CPU).

    Calls on one topology are serialised by ``lock``; on CUDA they must also share a stream (the
    scratch is reused in stream order)."""

    def __init__(self, topo: TetTopology, chunk_major: bool | None = None):
        dev, m, e = topo.device, topo.num_tets, topo.num_edges
        self.device = dev
        self.chunk_major = dev.type == "cuda" if chunk_major is None else bool(chunk_major)
        c = self.n_chunks = max(1, (m + CHUNK_TETS - 1) // CHUNK_TETS)
        ce = max(1, (e + c - 1) // c)
        self.ce = ce + (ce & 1)
        if self.ce > 62:  # cannot happen for the edges of the tets (E <= 6 M gives ce <= 48)
            raise ValueError(f"TetTopology: {e} edges for {m} tets exceed the chunk layout")
        if self.chunk_major:
            i32 = dict(dtype=torch.int32, device=dev)
            tt = torch.zeros(c * CHUNK_TETS, 4, **i32)
            tt[:m] = topo.tets
            self.tets_t = tt.view(c, CHUNK_TETS, 4).transpose(0, 1).contiguous().view(-1, 4)
            et = torch.zeros(c * self.ce, 2, **i32)
            et[:e] = topo.edges
            self.edges_t = et.view(c, self.ce, 2).transpose(0, 1).contiguous().view(-1, 2)
            del tt, et
            self.strides = (c, 1, c, 1)
        else:
            self.tets_t, self.edges_t = topo.tets, topo.edges
            self.strides = (1, CHUNK_TETS, 1, self.ce)
        nw = 1
        while 32 * nw < topo.num_vertices:
            nw *= 2
        self.nw, self.lg = nw, nw.bit_length() - 1
        self.bits = torch.zeros(nw, dtype=torch.int32, device=dev)  # viewed as uint32
        i64 = dict(dtype=torch.int64, device=dev)
        self.cnt, self.scan = torch.zeros(c, **i64), torch.zeros(c, **i64)
        self.codes, self.emask = torch.zeros(c, **i64), torch.zeros(c, **i64)
        self.tri = torch.tensor(TRI_TABLE, dtype=torch.int32, device=dev)
        self.num = torch.tensor(NUM_TRIS, dtype=torch.int32, device=dev)
        self._bound = None
        self.lock = threading.Lock()

    def bound(self, t: TetTopology) -> dict:
        """Descriptors (:func:`adele.ops._launch.array_desc`) of the fixed launch arguments of topology ``t``
        (the owner of this workspace, passed in so that no reference cycle delays freeing; it keeps the
        arrays alive)."""
        if self._bound is None:
            d = array_desc
            self._bound = dict(tets_p=d(self.tets_t, 4), edges_p=d(self.edges_t, 2), edges=d(t.edges, 2),
                               tet_edges=d(t.tet_edges), tri=d(self.tri), num=d(self.num), bits=d(self.bits),
                               cnt=d(self.cnt), scan=d(self.scan), codes=d(self.codes), emask=d(self.emask))
        return self._bound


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


def _empty_outputs(vertices: torch.Tensor):
    dev = vertices.device
    i32 = dict(dtype=torch.int32, device=dev)
    return (
        torch.zeros(0, 3, dtype=vertices.dtype, device=dev),
        torch.zeros(0, 3, **i32),
        torch.zeros(0, **i32),
        torch.zeros(0, 2, **i32),
    )


def _mt_forward(vertices: torch.Tensor, sdf: torch.Tensor, topo: TetTopology):
    """Three Warp launches, one torch cumsum, one host read (the output sizes)."""
    if topo.num_edges == 0 or topo.num_tets == 0:
        return _empty_outputs(vertices)
    dev = vertices.device
    ws = topo._workspace()
    a = ws.bound(topo)
    k = _L[vertices.dtype]
    with ws.lock:
        k["pack_inside"](ws.nw, [sdf, topo.num_vertices, ws.nw, a["bits"]], dev)
        _L_CLASSIFY(ws.n_chunks, [a["tets_p"], a["edges_p"], a["num"], topo.num_tets, topo.num_edges, ws.ce,
                                  *ws.strides, a["bits"], ws.nw - 1, ws.lg, a["cnt"], a["codes"], a["emask"]], dev)
        torch.cumsum(ws.cnt, 0, out=ws.scan)
        total = ws.scan[-1].item()  # the one host sync: (#mesh vertices << 32) | #faces
        k_n, f_n = total >> 32, total & 0xFFFFFFFF
        verts = torch.empty(k_n, 3, dtype=vertices.dtype, device=dev)
        vert_edge = torch.empty(k_n, 2, dtype=torch.int32, device=dev)
        faces = torch.empty(f_n, 3, dtype=torch.int32, device=dev)
        face_tet = torch.empty(f_n, dtype=torch.int32, device=dev)
        if k_n or f_n:
            fixed = [a["edges"], a["tet_edges"], a["tri"], a["num"], a["cnt"], a["scan"], a["codes"], a["emask"],
                     ws.ce]
            out = [vertices, sdf, verts, vert_edge, faces, face_tet]
            if ws.chunk_major:  # one thread per tet slot and one per edge
                n_slots = ws.n_chunks * CHUNK_TETS
                k["emit_elems"](n_slots + topo.num_edges, [*fixed, n_slots, *out], dev)
            else:  # one thread per chunk
                k["emit_chunks"](ws.n_chunks, [*fixed, topo.num_tets, *out], dev)
    return verts, faces, face_tet, vert_edge


class _MarchingTetsFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, vertices, sdf, topo):
        verts, faces, face_tet, vert_edge = _mt_forward(vertices, sdf, topo)
        ctx.save_for_backward(vertices, sdf, vert_edge)
        ctx.mark_non_differentiable(faces, face_tet, vert_edge)
        ctx.set_materialize_grads(False)  # no zero tensors for the three integer outputs' "gradients"
        return verts, faces, face_tet, vert_edge

    @staticmethod
    @once_differentiable
    def backward(ctx, g_verts, *_):
        # One Warp launch over the K mesh vertices, float atomics into the grid (see module docstring);
        # no host sync. g_verts is used with its strides (verts.sum() gives a stride-0 expand).
        vertices, sdf, vert_edge = ctx.saved_tensors
        want_v, want_s = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        n = vertices.shape[0]
        if want_v and want_s:  # one zeroed buffer (one allocation, one fill) split into both gradients
            buf = torch.zeros(4 * n, dtype=vertices.dtype, device=vertices.device)
            gv, gs = buf[: 3 * n].view(n, 3), buf[3 * n:]
        else:
            gv = torch.zeros_like(vertices) if want_v else None
            gs = torch.zeros_like(sdf) if want_s else None
        k_n = vert_edge.shape[0]
        if g_verts is None or k_n == 0 or not (want_v or want_s):
            return gv, gs, None
        _L[vertices.dtype]["verts_backward"](
            k_n, [vert_edge, vertices, sdf, g_verts, DENOM_EPS**2, int(want_v), int(want_s), gv, gs], vertices.device)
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
            all tets and a host sync). Default: the switch ``ADELE_DEBUG`` (:mod:`adele.envvars`, off).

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
    if envvars.get("ADELE_DEBUG") if validate is None else validate:
        check_tet_orientation(vertices, topo.tets)
    verts, faces, face_tet, vert_edge = _MarchingTetsFn.apply(vertices, sdf, topo)
    return MTMesh(verts=verts, faces=faces, face_tet=face_tet, vert_edge=vert_edge, topology=topo)
