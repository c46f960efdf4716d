"""The Warp kernels of :func:`adele.ops.marching_tets.marching_tets` (one Warp module, all defined before the
first launch): ``_pack_inside`` (the packed inside bits), ``_classify`` (per chunk of :data:`CHUNK_TETS` tets:
case codes and output counts), ``_emit_chunks`` / ``_emit_elems`` (mesh vertices and faces at the scanned
offsets, one thread per chunk or per tet slot and edge) and ``_verts_backward``; :data:`_K` holds their
concrete overloads per torch dtype. The algorithm is described in :mod:`adele.ops.marching_tets`.
"""

from __future__ import annotations

from typing import Any

import torch

from ._wp import wp


#: Tets per chunk (one classify / emit thread each). The chunk's 8 case codes fit one 32-bit word.
CHUNK_TETS = 8


@wp.func
def _interp_t(sa: Any, sb: Any):
    # Zero-safe interpolation parameter from a toward b. d != 0 on a crossing edge; the d == 0
    # branch is only reachable if denormals are flushed to zero.
    d = sa - sb
    t = type(sa)(0.5)
    if d != type(sa)(0.0):
        t = wp.clamp(sa / d, type(sa)(0.0), type(sa)(1.0))
    return t


@wp.func
def _edge_point(vertices: wp.array(dtype=Any), sdf: wp.array(dtype=Any), a: int, b: int):
    t = _interp_t(sdf[a], sdf[b])
    va = vertices[a]
    return va + t * (vertices[b] - va)


@wp.func
def _mesh_vertex_id(e: int, ce: int, scan: wp.array(dtype=wp.int64), emask: wp.array(dtype=wp.int64)):
    # Mesh vertex of crossing grid edge e = crossing edges up to and including its chunk (high word
    # of the inclusive scan) - crossing edges of the chunk from e on (popcount of the mask >> j).
    # Masks use at most 62 bits, so the arithmetic shift never meets a sign bit.
    c = e / ce
    j = e - c * ce
    return int(scan[c] >> wp.int64(32)) - wp.bit_count(emask[c] >> wp.int64(j))


@wp.kernel(enable_backward=False)
def _pack_inside(sdf: wp.array(dtype=Any), n: int, nw: int, bits: wp.array(dtype=wp.uint32)):
    # bits[w] bit i = [sdf[v] < 0] for vertex v = i nw + w (nw a power of two >= ceil(N / 32)):
    # consecutive threads read consecutive sdf values. 4 bytes per 32 vertices, so the classify
    # gathers hit a table that stays in cache (128 KiB for 1M vertices) instead of the sdf array.
    w = wp.tid()
    zero = type(sdf[0])(0.0)
    word = wp.uint32(0)
    for i0 in range(2):
        for i1 in range(16):  # unrolled
            v = (i0 * 16 + i1) * nw + w
            x = sdf[wp.min(v, n - 1)] < zero
            if x and v < n:
                word = word | (wp.uint32(1) << wp.uint32(i0 * 16 + i1))
    bits[w] = word


@wp.func
def _inside(bits: wp.array(dtype=wp.uint32), v: int, wmask: int, lg: int):
    return int((bits[v & wmask] >> wp.uint32(v >> lg)) & wp.uint32(1))


@wp.kernel(enable_backward=False)
def _classify(
    tets_p: wp.array(dtype=wp.vec4i),
    edges_p: wp.array(dtype=wp.vec2i),
    num_tris: wp.array(dtype=wp.int32),
    n_tets: int,
    n_edges: int,
    ce: int,
    st_i: int,
    st_c: int,
    se_j: int,
    se_c: int,
    bits: wp.array(dtype=wp.uint32),
    wmask: int,
    lg: int,
    cnt: wp.array(dtype=wp.int64),
    codes: wp.array(dtype=wp.int64),
    emask: wp.array(dtype=wp.int64),
):
    # Chunk c (one thread): tets m = 8c + i, i < 8, and edges e = ce c + j, j < ce, stored at
    # tets_p[i st_i + c st_c] / edges_p[j se_j + c se_c]: the plain arrays (st = (1, 8), se = (1, ce))
    # or chunk-major copies (st = se = (C, 1): consecutive threads read consecutive elements, i.e.
    # coalesced on a GPU). Loads use clamped (always valid) indices and masked results, so the
    # unrolled loops issue independent loads. Inside bits come from _pack_inside. Writes
    #   cnt[c]   = (#crossing edges << 32) | #triangles   (scanned once, read back once)
    #   codes[c] = the 8 case codes, 4 bits each;  emask[c] = crossing flag of each edge, 1 bit each
    c = wp.tid()
    last_t = tets_p.shape[0] - 1
    last_e = edges_p.shape[0] - 1
    word = wp.int64(0)
    tris = int(0)
    for i in range(CHUNK_TETS):  # constant trip count: unrolled
        t = tets_p[wp.min(i * st_i + c * st_c, last_t)]
        code = (
            _inside(bits, t[0], wmask, lg)
            | (_inside(bits, t[1], wmask, lg) << 1)
            | (_inside(bits, t[2], wmask, lg) << 2)
            | (_inside(bits, t[3], wmask, lg) << 3)
        )
        code = wp.where(c * CHUNK_TETS + i < n_tets, code, 0)
        tris += num_tris[code]
        word = word | (wp.int64(code) << wp.int64(4 * i))
    mask = wp.int64(0)
    ncross = int(0)
    pa = int(-1)
    ia = int(0)
    for j0 in range(0, ce, 2):  # ce is even
        for jj in range(2):  # unrolled
            j = j0 + jj
            ab = edges_p[wp.min(j * se_j + c * se_c, last_e)]
            if ab[0] != pa:  # edges are sorted by a: a chunk has few distinct a
                pa = ab[0]
                ia = _inside(bits, pa, wmask, lg)
            x = ia != _inside(bits, ab[1], wmask, lg)
            if x and c * ce + j < n_edges:
                mask = mask | (wp.int64(1) << wp.int64(j))
                ncross += 1
    cnt[c] = (wp.int64(ncross) << wp.int64(32)) | wp.int64(tris)
    codes[c] = word
    emask[c] = mask


@wp.func
def _tet_faces(
    m: int,
    code: int,
    n: int,
    f: int,
    ce: int,
    tet_edges: wp.array2d(dtype=wp.int32),
    tri_table: wp.array2d(dtype=wp.int32),
    scan: wp.array(dtype=wp.int64),
    emask: wp.array(dtype=wp.int64),
    faces: wp.array(dtype=wp.vec3i),
    face_tet: wp.array(dtype=wp.int32),
):
    for j in range(n):
        f0 = _mesh_vertex_id(tet_edges[m, tri_table[code, 3 * j + 0]], ce, scan, emask)
        f1 = _mesh_vertex_id(tet_edges[m, tri_table[code, 3 * j + 1]], ce, scan, emask)
        f2 = _mesh_vertex_id(tet_edges[m, tri_table[code, 3 * j + 2]], ce, scan, emask)
        faces[f + j] = wp.vec3i(f0, f1, f2)
        face_tet[f + j] = m
    return f + n


@wp.func
def _low_word(x: wp.int64):
    return int(x - ((x >> wp.int64(32)) << wp.int64(32)))


@wp.kernel(enable_backward=False)
def _emit_chunks(
    edges: wp.array(dtype=wp.vec2i),
    tet_edges: wp.array2d(dtype=wp.int32),
    tri_table: wp.array2d(dtype=wp.int32),
    num_tris: wp.array(dtype=wp.int32),
    cnt: wp.array(dtype=wp.int64),
    scan: wp.array(dtype=wp.int64),
    codes: wp.array(dtype=wp.int64),
    emask: wp.array(dtype=wp.int64),
    ce: int,
    n_tets: int,
    vertices: wp.array(dtype=Any),
    sdf: wp.array(dtype=Any),
    verts: wp.array(dtype=Any),
    vert_edge: wp.array(dtype=wp.vec2i),
    faces: wp.array(dtype=wp.vec3i),
    face_tet: wp.array(dtype=wp.int32),
):
    # CPU emit, one thread per chunk: the chunk's crossing edges' mesh vertices and its tets' faces,
    # in edge / tet order from the chunk's exclusive-scan offsets (inclusive scan - own count).
    c = wp.tid()
    own = cnt[c]
    if own == wp.int64(0):
        return
    ex = scan[c] - own
    hi = own >> wp.int64(32)
    if hi != wp.int64(0):
        k = int(ex >> wp.int64(32))
        mask = emask[c]
        e0 = c * ce
        for j in range(ce):
            if ((mask >> wp.int64(j)) & wp.int64(1)) != wp.int64(0):
                ab = edges[e0 + j]
                verts[k] = _edge_point(vertices, sdf, ab[0], ab[1])
                vert_edge[k] = ab
                k += 1
    if own - (hi << wp.int64(32)) != wp.int64(0):
        f = _low_word(ex)
        word = codes[c]
        for i in range(CHUNK_TETS):
            code = int((word >> wp.int64(4 * i)) & wp.int64(15))
            n = num_tris[code]
            if n != 0:
                f = _tet_faces(c * CHUNK_TETS + i, code, n, f, ce, tet_edges, tri_table, scan, emask, faces, face_tet)


@wp.kernel(enable_backward=False)
def _emit_elems(
    edges: wp.array(dtype=wp.vec2i),
    tet_edges: wp.array2d(dtype=wp.int32),
    tri_table: wp.array2d(dtype=wp.int32),
    num_tris: wp.array(dtype=wp.int32),
    cnt: wp.array(dtype=wp.int64),
    scan: wp.array(dtype=wp.int64),
    codes: wp.array(dtype=wp.int64),
    emask: wp.array(dtype=wp.int64),
    ce: int,
    n_tet_slots: int,
    vertices: wp.array(dtype=Any),
    sdf: wp.array(dtype=Any),
    verts: wp.array(dtype=Any),
    vert_edge: wp.array(dtype=wp.vec2i),
    faces: wp.array(dtype=wp.vec3i),
    face_tet: wp.array(dtype=wp.int32),
):
    # GPU emit, threads [0, 8C): tet m writes its faces; threads [8C, 8C + E): edge e its mesh vertex.
    # Offsets: chunk's exclusive scan (inclusive scan - own count) + what precedes inside the chunk
    # (triangles of the earlier tets of the word / crossing bits below e), so the order is the
    # tet / edge order.
    tid = wp.tid()
    if tid < n_tet_slots:
        m = tid
        c = m / CHUNK_TETS
        i = m - c * CHUNK_TETS
        word = codes[c]
        code = int((word >> wp.int64(4 * i)) & wp.int64(15))
        n = num_tris[code]
        if n == 0:
            return
        f = _low_word(scan[c] - cnt[c])
        for i2 in range(CHUNK_TETS):  # unrolled
            if i2 < i:
                f += num_tris[int((word >> wp.int64(4 * i2)) & wp.int64(15))]
        _tet_faces(m, code, n, f, ce, tet_edges, tri_table, scan, emask, faces, face_tet)
    else:
        e = tid - n_tet_slots
        c = e / ce
        j = e - c * ce
        rest = emask[c] >> wp.int64(j)
        if (rest & wp.int64(1)) == wp.int64(0):
            return
        k = int(scan[c] >> wp.int64(32)) - wp.bit_count(rest)
        ab = edges[e]
        verts[k] = _edge_point(vertices, sdf, ab[0], ab[1])
        vert_edge[k] = ab


@wp.kernel
def _interp_verts(
    vert_edge: wp.array(dtype=wp.vec2i),
    vertices: wp.array(dtype=Any),
    sdf: wp.array(dtype=Any),
    verts: wp.array(dtype=Any),
):
    # The forward's vertex formula alone (same wp.func as _emit). Not used by marching_tets: the
    # tests differentiate it with wp.Tape to check the hand-written _verts_backward.
    k = wp.tid()
    ab = vert_edge[k]
    verts[k] = _edge_point(vertices, sdf, ab[0], ab[1])


@wp.kernel(enable_backward=False)
def _verts_backward(
    vert_edge: wp.array(dtype=wp.vec2i),
    vertices: wp.array(dtype=Any),
    sdf: wp.array(dtype=Any),
    grad_verts: wp.array2d(dtype=Any),
    eps2: Any,
    want_v: int,
    want_s: int,
    grad_vertices: wp.array(dtype=Any),
    grad_sdf: wp.array(dtype=Any),
):
    # grad_verts [K,3] may have any strides (e.g. the stride-0 expanded grad of verts.sum()).
    k = wp.tid()
    ab = vert_edge[k]
    a = ab[0]
    b = ab[1]
    sa = sdf[a]
    sb = sdf[b]
    g = type(vertices[a])(grad_verts[k, 0], grad_verts[k, 1], grad_verts[k, 2])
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
# concrete overloads per torch dtype (compiled together with the module)
_K: dict = {}
for _dt, (_s, _v) in _F.items():
    _K[_dt] = dict(
        pack_inside=wp.overload(_pack_inside, {"sdf": wp.array(dtype=_s)}),
        emit_chunks=wp.overload(
            _emit_chunks, {"vertices": wp.array(dtype=_v), "sdf": wp.array(dtype=_s), "verts": wp.array(dtype=_v)}
        ),
        emit_elems=wp.overload(
            _emit_elems, {"vertices": wp.array(dtype=_v), "sdf": wp.array(dtype=_s), "verts": wp.array(dtype=_v)}
        ),
        interp_verts=wp.overload(
            _interp_verts, {"vertices": wp.array(dtype=_v), "sdf": wp.array(dtype=_s), "verts": wp.array(dtype=_v)}
        ),
        verts_backward=wp.overload(
            _verts_backward,
            {
                "vertices": wp.array(dtype=_v),
                "sdf": wp.array(dtype=_s),
                "grad_verts": wp.array2d(dtype=_s),
                "eps2": _s,
                "grad_vertices": wp.array(dtype=_v),
                "grad_sdf": wp.array(dtype=_s),
            },
        ),
    )
