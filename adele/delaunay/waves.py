"""Gift-wrapping waves: the default full build (:func:`_full_waves`), and the refill of a repair's cavity
(:func:`_regrow`).

* **Waves.** The stars of one seed point per 4x4x4-cell block (:mod:`.star`) give a set of Delaunay
  tets; their unmatched faces are the open faces of gift-wrapping waves: each open face gets the tet of
  its apex (the exact search of :mod:`.search`), new tets are de-duplicated (sorted 64-bit tet hashes
  with an exact tie check), their faces pair with the open faces and with each other (sorted face
  keys), the unpaired ones open the next wave. Each tet is found ~1.5 times instead of 4 (2.5x faster
  than stars on the CPU path); tens of waves. The build falls back to stars on an inconsistency
  (:func:`adele.delaunay.warp.triangulate_dl`).

The host functions take ``dl``, the :class:`~adele.delaunay.warp.WarpDelaunay` of the points (:mod:`.warp`
imports this file, not the reverse).
"""

from __future__ import annotations

from adele.ops._wp import wp

from ._common import _M_APEX, _M_CHECK, _M_HOST, _M_WAVES, _OPTIONS, WarpDelaunayError, _compact_indices, _concat
from .certify import _face_key, _face_of, _face_parity
from .search import _Grid, _find_apex
from .star import _sort4

wp.set_module_options(_OPTIONS)  # the Warp module of this file's wp.func helpers: the kernels' options


SPATIAL_SORT = True  # sort each wave's open faces by grid cell (coherent GPU searches; negligible on the CPU)


# ------------------------------------------------------------------------------------------------
# wave kernels


@wp.func
def _tet_hash(t: wp.vec4i) -> wp.uint64:
    s = _sort4(t)
    h = wp.uint64(1469598103934665603)
    for k in range(4):
        h = (h ^ wp.uint64(s[k])) * wp.uint64(1099511628211)
        h = h ^ (h >> wp.uint64(29))
    return h


@wp.kernel(module=_M_HOST)
def _k_gather_i32(src: wp.array(dtype=wp.int32), idx: wp.array(dtype=wp.int32), out: wp.array(dtype=wp.int32)):
    i = wp.tid()
    out[i] = src[idx[i]]


@wp.kernel(module=_M_APEX)
def _k_wave_apex(faces: wp.array(dtype=wp.vec3i), Q: wp.array(dtype=wp.vec3d), cstart: wp.array(dtype=wp.int32),
                 cpts: wp.array(dtype=wp.int32), blo: wp.array(dtype=wp.vec3d), bhi: wp.array(dtype=wp.vec3d),
                 bcnt: wp.array(dtype=wp.int32), grid: _Grid, apex: wp.array(dtype=wp.int32),
                 keys: wp.array(dtype=wp.uint64), vals: wp.array(dtype=wp.int32)):
    i = wp.tid()
    f = faces[i]
    x = _find_apex(f[0], f[1], f[2], grid, Q, cstart, cpts, blo, bhi, bcnt)
    apex[i] = x
    if x >= 0:
        keys[i] = _tet_hash(wp.vec4i(f[0], f[1], f[2], x))
    else:
        keys[i] = wp.uint64(0xFFFFFFFFFFFFFFFF)
    vals[i] = i


@wp.kernel(module=_M_WAVES)
def _k_wave_unique(keys: wp.array(dtype=wp.uint64), vals: wp.array(dtype=wp.int32), faces: wp.array(dtype=wp.vec3i),
                   apex: wp.array(dtype=wp.int32), first: wp.array(dtype=wp.int32)):
    """first[i] = 1 for the first sorted entry of each distinct new tet (tets found from several faces)."""
    i = wp.tid()
    v = vals[i]
    r = int(0)
    if apex[v] >= 0:
        f = faces[v]
        me = _sort4(wp.vec4i(f[0], f[1], f[2], apex[v]))
        r = int(1)
        j = i - 1
        go = int(1)
        while go == 1 and j >= 0:
            if keys[j] != keys[i]:
                go = 0
            else:
                w = vals[j]
                g = faces[w]
                o = _sort4(wp.vec4i(g[0], g[1], g[2], apex[w]))
                if o[0] == me[0] and o[1] == me[1] and o[2] == me[2] and o[3] == me[3]:
                    r = 0
                j = j - 1
    first[i] = r


@wp.kernel(module=_M_WAVES)
def _k_wave_tets(keys_idx: wp.array(dtype=wp.int32), vals: wp.array(dtype=wp.int32), faces: wp.array(dtype=wp.vec3i),
                 apex: wp.array(dtype=wp.int32), out: wp.array(dtype=wp.vec4i)):
    i = wp.tid()
    v = vals[keys_idx[i]]
    f = faces[v]
    out[i] = wp.vec4i(f[0], f[1], f[2], apex[v])


@wp.kernel(module=_M_WAVES)
def _k_wave_face_keys(faces: wp.array(dtype=wp.vec3i), n_open: int, nwt: wp.array(dtype=wp.vec4i),
                      keys: wp.array(dtype=wp.uint64), vals: wp.array(dtype=wp.int32)):
    i = wp.tid()
    if i < n_open:
        keys[i] = _face_key(faces[i])
    else:
        j = i - n_open
        keys[i] = _face_key(_face_of(nwt[j / 4], j % 4))
    vals[i] = i


@wp.func
def _wave_face(v: int, n_open: int, faces: wp.array(dtype=wp.vec3i), nwt: wp.array(dtype=wp.vec4i)) -> wp.vec3i:
    if v < n_open:
        return faces[v]
    j = v - n_open
    return _face_of(nwt[j / 4], j % 4)


@wp.kernel(module=_M_CHECK)
def _k_wave_match(keys: wp.array(dtype=wp.uint64), vals: wp.array(dtype=wp.int32), n: int, n_open: int,
                  faces: wp.array(dtype=wp.vec3i), apex: wp.array(dtype=wp.int32), nwt: wp.array(dtype=wp.vec4i),
                  newopen: wp.array(dtype=wp.int32), err: wp.array(dtype=wp.int32)):
    """Open faces and faces of the wave's new tets, sorted by face: an open face pairs with the face of
    its new tet (or is a hull face: no apex); two new tets pair on a shared face; a new face alone
    stays open for the next wave. Anything else counts in err[0]."""
    i = wp.tid()
    k = keys[i]
    prev_same = int(0)
    if i > 0:
        if keys[i - 1] == k:
            prev_same = 1
    next_same = int(0)
    if i + 1 < n:
        if keys[i + 1] == k:
            next_same = 1
    v = vals[i]
    if prev_same == 0 and next_same == 0:
        if v < n_open:
            if apex[v] >= 0:
                wp.atomic_add(err, 0, 1)
        else:
            newopen[v - n_open] = 1
    elif prev_same == 0 and next_same == 1:
        w = vals[i + 1]
        third = int(0)
        if i + 2 < n:
            if keys[i + 2] == k:
                third = 1
        if third == 1 or (v < n_open and w < n_open):
            wp.atomic_add(err, 0, 1)
        elif _face_parity(_wave_face(v, n_open, faces, nwt)) == _face_parity(_wave_face(w, n_open, faces, nwt)):
            wp.atomic_add(err, 0, 1)


@wp.kernel(module=_M_WAVES)
def _k_open_from_new(slots: wp.array(dtype=wp.int32), nwt: wp.array(dtype=wp.vec4i), out: wp.array(dtype=wp.vec3i)):
    i = wp.tid()
    s = slots[i]
    out[i] = _face_of(nwt[s / 4], s % 4)


@wp.kernel(module=_M_WAVES)
def _k_block_seed(bcnt: wp.array(dtype=wp.int32), cstart: wp.array(dtype=wp.int32), cpts: wp.array(dtype=wp.int32),
                  grid: _Grid, stride: int, flags: wp.array(dtype=wp.int32), seed: wp.array(dtype=wp.int32)):
    """One seed point (the first one) per non-empty block whose block coordinates are multiples of stride."""
    b = wp.tid()
    bx = b % grid.bx
    by = (b / grid.bx) % grid.by
    bz = b / (grid.bx * grid.by)
    r = int(-1)
    if bcnt[b] > 0 and bx % stride == 0 and by % stride == 0 and bz % stride == 0:
        bs = grid.bs
        for z in range(bz * bs, wp.min(bz * bs + bs, grid.gz)):
            for y in range(by * bs, wp.min(by * bs + bs, grid.gy)):
                for x in range(bx * bs, wp.min(bx * bs + bs, grid.gx)):
                    cid = (z * grid.gy + y) * grid.gx + x
                    if r < 0 and cstart[cid + 1] > cstart[cid]:
                        r = cpts[cstart[cid]]
    seed[b] = r
    flags[b] = int(r >= 0)


@wp.kernel(module=_M_WAVES)
def _k_face_cells(faces: wp.array(dtype=wp.vec3i), Q: wp.array(dtype=wp.vec3d), grid: _Grid,
                  keys: wp.array(dtype=wp.int32), vals: wp.array(dtype=wp.int32)):
    i = wp.tid()
    f = faces[i]
    g = (Q[f[0]] + Q[f[1]] + Q[f[2]]) / wp.float64(3.0)
    h = grid.hc
    cx = wp.clamp(int(wp.floor(g[0] / h)), 0, grid.gx - 1)
    cy = wp.clamp(int(wp.floor(g[1] / h)), 0, grid.gy - 1)
    cz = wp.clamp(int(wp.floor(g[2] / h)), 0, grid.gz - 1)
    keys[i] = (cz * grid.gy + cy) * grid.gx + cx
    vals[i] = i


@wp.kernel(module=_M_WAVES)
def _k_gather_faces(src: wp.array(dtype=wp.vec3i), idx: wp.array(dtype=wp.int32), out: wp.array(dtype=wp.vec3i)):
    i = wp.tid()
    out[i] = src[idx[i]]


@wp.kernel(module=_M_WAVES)
def _k_tet_keys(tets: wp.array(dtype=wp.vec4i), keys: wp.array(dtype=wp.uint64), vals: wp.array(dtype=wp.int32)):
    i = wp.tid()
    keys[i] = _tet_hash(tets[i])
    vals[i] = i


@wp.kernel(module=_M_WAVES)
def _k_tet_unique(keys: wp.array(dtype=wp.uint64), vals: wp.array(dtype=wp.int32), tets: wp.array(dtype=wp.vec4i),
                  first: wp.array(dtype=wp.int32)):
    i = wp.tid()
    me = _sort4(tets[vals[i]])
    r = int(1)
    j = i - 1
    go = int(1)
    while go == 1 and j >= 0:
        if keys[j] != keys[i]:
            go = 0
        else:
            o = _sort4(tets[vals[j]])
            if o[0] == me[0] and o[1] == me[1] and o[2] == me[2] and o[3] == me[3]:
                r = 0
            j = j - 1
    first[i] = r


@wp.kernel(module=_M_WAVES)
def _k_gather_sorted(src: wp.array(dtype=wp.vec4i), idx: wp.array(dtype=wp.int32), vals: wp.array(dtype=wp.int32),
                     out: wp.array(dtype=wp.vec4i)):
    i = wp.tid()
    out[i] = src[vals[idx[i]]]


# ------------------------------------------------------------------------------------------------
# host side


def _regrow(dl, faces, max_waves: int, spatial: bool | None = None):
    """Gift-wrap from open faces (wp.vec3i, oriented towards the unknown side; each a face of a Delaunay
    tet) wave by wave: every open face gets the tet of its apex (or is a hull face), the new tets are
    de-duplicated, their faces pair with the open faces and with each other, and the unpaired ones are
    the next wave's open faces. Returns (new tets wp.vec4i, waves, apex searches) or (None, why, 0)."""
    dev = dl.device
    if spatial is None:
        spatial = SPATIAL_SORT
    args = [dl.Q, dl.cstart, dl.cpts, dl.blo, dl.bhi, dl.bcnt, dl.grid]
    new_chunks = []
    waves = 0
    n_search = 0
    while len(faces):
        waves += 1
        if waves > max_waves:
            return None, f"regrowth did not finish in {max_waves} waves", 0
        no = len(faces)
        n_search += no
        if spatial and no > 1:  # open faces in grid-cell order of their centroids (coherent searches)
            ck = wp.empty(2 * no, dtype=wp.int32, device=dev)
            cv = wp.empty(2 * no, dtype=wp.int32, device=dev)
            wp.launch(_k_face_cells, dim=no, inputs=[faces, dl.Q, dl.grid, ck, cv], device=dev)
            wp.utils.radix_sort_pairs(ck, cv, no)
            sf = wp.empty(no, dtype=wp.vec3i, device=dev)
            wp.launch(_k_gather_faces, dim=no, inputs=[faces, cv, sf], device=dev)
            faces = sf
        apex = wp.empty(no, dtype=wp.int32, device=dev)
        keys = wp.empty(2 * no, dtype=wp.uint64, device=dev)
        vals = wp.empty(2 * no, dtype=wp.int32, device=dev)
        wp.launch(_k_wave_apex, dim=no, inputs=[faces] + args[:6] + [dl.grid, apex, keys, vals], device=dev)
        wp.utils.radix_sort_pairs(keys, vals, no)
        first = wp.empty(no, dtype=wp.int32, device=dev)
        wp.launch(_k_wave_unique, dim=no, inputs=[keys, vals, faces, apex, first], device=dev)
        fi = _compact_indices(first, dev)
        nn = len(fi)
        new = wp.empty(max(nn, 1), dtype=wp.vec4i, device=dev)
        if nn:
            wp.launch(_k_wave_tets, dim=nn, inputs=[fi, vals, faces, apex, new], device=dev)
        new = new[:nn]
        new_chunks.append(new)
        ne = no + 4 * nn
        keys = wp.empty(2 * ne, dtype=wp.uint64, device=dev)
        vals = wp.empty(2 * ne, dtype=wp.int32, device=dev)
        wp.launch(_k_wave_face_keys, dim=ne, inputs=[faces, no, new, keys, vals], device=dev)
        wp.utils.radix_sort_pairs(keys, vals, ne)
        newopen = wp.zeros(max(4 * nn, 1), dtype=wp.int32, device=dev)
        err = wp.zeros(1, dtype=wp.int32, device=dev)
        wp.launch(_k_wave_match, dim=ne, inputs=[keys, vals, ne, no, faces, apex, new, newopen, err], device=dev)
        if int(err.numpy()[0]):
            return None, f"inconsistent regrowth in wave {waves}", 0
        oi = _compact_indices(newopen[: 4 * nn], dev)
        faces = wp.empty(max(len(oi), 1), dtype=wp.vec3i, device=dev)
        if len(oi):
            wp.launch(_k_open_from_new, dim=len(oi), inputs=[oi, new, faces], device=dev)
        faces = faces[: len(oi)]
    return _concat(new_chunks, wp.vec4i, dev), waves, n_search


def _unique_tets(tets, device):
    """Distinct tets of a wp.vec4i array (first occurrence in hash order; deterministic)."""
    n = len(tets)
    keys = wp.empty(2 * n, dtype=wp.uint64, device=device)
    vals = wp.empty(2 * n, dtype=wp.int32, device=device)
    wp.launch(_k_tet_keys, dim=n, inputs=[tets, keys, vals], device=device)
    wp.utils.radix_sort_pairs(keys, vals, n)
    first = wp.empty(n, dtype=wp.int32, device=device)
    wp.launch(_k_tet_unique, dim=n, inputs=[keys, vals, tets, first], device=device)
    fi = _compact_indices(first, device)
    out = wp.empty(max(len(fi), 1), dtype=wp.vec4i, device=device)
    if len(fi):
        wp.launch(_k_gather_sorted, dim=len(fi), inputs=[tets, fi, vals, out], device=device)
    return out[: len(fi)]


def _full_waves(dl, seed_stride: int = 1, max_waves: int = 100000):
    """Full build by gift-wrapping waves from seed stars (one seed point per block, or per every
    ``seed_stride``-th block along each axis): each tet is found about once instead of once per corner.
    Returns (tets, info) or raises WarpDelaunayError."""
    dev = dl.device
    g = dl.grid
    nbk = g.bx * g.by * g.bz
    flags = wp.empty(nbk, dtype=wp.int32, device=dev)
    seed = wp.empty(nbk, dtype=wp.int32, device=dev)
    wp.launch(_k_block_seed, dim=nbk, inputs=[dl.bcnt, dl.cstart, dl.cpts, g, seed_stride, flags, seed], device=dev)
    si = _compact_indices(flags, dev)
    seeds = wp.empty(max(len(si), 1), dtype=wp.int32, device=dev)
    if len(si):
        wp.launch(_k_gather_i32, dim=len(si), inputs=[seed, si, seeds], device=dev)
    seeds = seeds[: len(si)]
    res = dl.stars(seeds, emit_all=True)
    if res.n_bad:
        raise WarpDelaunayError(f"{res.n_bad} seed star(s) failed")
    init = _unique_tets(res.tets, dev)
    ni = len(init)
    ne = 4 * ni
    keys = wp.empty(2 * ne, dtype=wp.uint64, device=dev)
    vals = wp.empty(2 * ne, dtype=wp.int32, device=dev)
    nofaces = wp.empty(1, dtype=wp.vec3i, device=dev)
    noapex = wp.empty(1, dtype=wp.int32, device=dev)
    wp.launch(_k_wave_face_keys, dim=ne, inputs=[nofaces, 0, init, keys, vals], device=dev)
    wp.utils.radix_sort_pairs(keys, vals, ne)
    newopen = wp.zeros(ne, dtype=wp.int32, device=dev)
    err = wp.zeros(1, dtype=wp.int32, device=dev)
    wp.launch(_k_wave_match, dim=ne, inputs=[keys, vals, ne, 0, nofaces, noapex, init, newopen, err], device=dev)
    if int(err.numpy()[0]):
        raise WarpDelaunayError("inconsistent seed stars")
    oi = _compact_indices(newopen, dev)
    faces = wp.empty(max(len(oi), 1), dtype=wp.vec3i, device=dev)
    if len(oi):
        wp.launch(_k_open_from_new, dim=len(oi), inputs=[oi, init, faces], device=dev)
    faces = faces[: len(oi)]
    new_t, waves, n_search = _regrow(dl, faces, max_waves)
    if new_t is None:
        raise WarpDelaunayError(f"wave growth failed: {waves}")
    return _concat([init, new_t], wp.vec4i, dev), {"method": "waves", "seeds": len(seeds), "seed_tets": ni,
                                                    "waves": waves, "apex_searches": n_search}
