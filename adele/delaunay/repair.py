"""Repair of a triangulation after its points moved (:func:`adele.delaunay.warp.repair` runs the parts).

* **Checks.** Every tet of the previous triangulation is checked (exact orientation), every interior
  face (exact insphere of the opposite apex) and every hull edge (convexity) (:mod:`.certify`); failing
  tets form a cavity.
* **Cavity regrowth** (default, :func:`_repair_cavity`): kept tets with a hull face must have no point
  beyond it and kept tets on the cavity an empty circumsphere (exact sphere search), else they join the
  cavity; then every kept tet is Delaunay (a point inside a kept sphere could be reached across locally
  Delaunay kept faces until a cavity or hull face, contradicting the checks), and the cavity is refilled
  by the waves (:func:`adele.delaunay.waves._regrow`) from its open faces (one exact apex search per
  new tet). Points the refill left out are inserted by a second cavity over their conflict regions
  (``_k_conflict``).
* **Star closure** (:func:`_star_closure`; second path, also for points the old tets left out): the
  vertices of failing elements form a set S whose stars are recomputed; kept tets (no vertex in S) and
  new star tets are merged once the stars agree on every vertex outside S (else those vertices join S,
  repeat).

The result is certified (:mod:`.certify`); otherwise a full rebuild runs (logged).

The host functions take ``dl``, the :class:`~adele.delaunay.warp.WarpDelaunay` of the points (:mod:`.warp`
imports this file, not the reverse).
"""

from __future__ import annotations

import time

import numpy as np

from adele.ops._wp import wp

from ._common import _M_APEX, _M_CHECK, _M_HOST, _M_WAVES, _OPTIONS, _compact_indices, _concat
from .certify import _face_of
from .predicates import _insphere
from .search import _Grid, _find_apex, _sphere_has_point
from .star import _sort4
from .waves import _regrow, _tet_hash
from ..numfmt import decimals

wp.set_module_options(_OPTIONS)  # the Warp module of this file's wp.func helpers: the kernels' options


# ------------------------------------------------------------------------------------------------
# repair: closure between recomputed stars and the kept tets


@wp.kernel(module=_M_HOST)
def _k_old_flags(tets: wp.array(dtype=wp.vec4i), inS: wp.array(dtype=wp.int32), touch: wp.array(dtype=wp.int32),
                 ext: wp.array(dtype=wp.int32), keep: wp.array(dtype=wp.int32)):
    """touch = tet has a vertex in S; ext = touch and a vertex outside S; keep = not touch."""
    i = wp.tid()
    t = tets[i]
    ns = int(0)
    for k in range(4):
        ns = ns + inS[t[k]]
    tch = int(0)
    ex = int(0)
    if ns > 0:
        tch = 1
        if ns < 4:
            ex = 1
    touch[i] = tch
    ext[i] = ex
    keep[i] = 1 - tch


@wp.kernel(module=_M_HOST)
def _k_not(a: wp.array(dtype=wp.int32), out: wp.array(dtype=wp.int32)):
    i = wp.tid()
    out[i] = 1 - a[i]


@wp.kernel(module=_M_HOST)
def _k_range(tets: wp.array(dtype=wp.vec4i), n: int, bad: wp.array(dtype=wp.int32)):
    i = wp.tid()
    t = tets[i]
    for k in range(4):
        if t[k] < 0 or t[k] >= n:
            wp.atomic_add(bad, 0, 1)


@wp.kernel(module=_M_HOST)
def _k_new_flags(tets: wp.array(dtype=wp.vec4i), prod: wp.array(dtype=wp.int32), inS: wp.array(dtype=wp.int32),
                 canon: wp.array(dtype=wp.int32), ext: wp.array(dtype=wp.int32)):
    """canon = the producing point is the smallest vertex of the tet in S; ext = canon and a vertex outside S."""
    i = wp.tid()
    t = tets[i]
    ns = int(0)
    mn = int(2147483647)
    for k in range(4):
        if inS[t[k]] == 1:
            ns = ns + 1
            mn = wp.min(mn, t[k])
    c = int(0)
    if mn == prod[i]:
        c = 1
    ex = int(0)
    if c == 1 and ns < 4:
        ex = 1
    canon[i] = c
    ext[i] = ex


@wp.kernel(module=_M_HOST)
def _k_gather_tets(src: wp.array(dtype=wp.vec4i), idx: wp.array(dtype=wp.int32), out: wp.array(dtype=wp.vec4i), start: int):
    i = wp.tid()
    out[start + i] = src[idx[i]]


@wp.kernel(module=_M_HOST)
def _k_closure_keys(oldt: wp.array(dtype=wp.vec4i), old_idx: wp.array(dtype=wp.int32), nwt: wp.array(dtype=wp.vec4i),
                    new_idx: wp.array(dtype=wp.int32), n_old: int, keys: wp.array(dtype=wp.uint64),
                    vals: wp.array(dtype=wp.int32)):
    i = wp.tid()
    if i < n_old:
        keys[i] = _tet_hash(oldt[old_idx[i]])
        vals[i] = i
    else:
        keys[i] = _tet_hash(nwt[new_idx[i - n_old]])
        vals[i] = i


@wp.kernel(module=_M_CHECK)
def _k_closure_match(keys: wp.array(dtype=wp.uint64), vals: wp.array(dtype=wp.int32), n: int, n_old: int,
                     oldt: wp.array(dtype=wp.vec4i), old_idx: wp.array(dtype=wp.int32), nwt: wp.array(dtype=wp.vec4i),
                     new_idx: wp.array(dtype=wp.int32), inS: wp.array(dtype=wp.int32), mark: wp.array(dtype=wp.int32),
                     nmark: wp.array(dtype=wp.int32)):
    """Each entry must pair with exactly one entry of the other set holding the same tet; vertices
    outside S of unpaired entries join S (mark = 1)."""
    i = wp.tid()
    k = keys[i]
    s = i
    sgo = int(1)
    while sgo == 1:
        sgo = 0
        if s > 0:
            if keys[s - 1] == k:
                s = s - 1
                sgo = 1
    e = i + 1
    ego = int(1)
    while ego == 1:
        ego = 0
        if e < n:
            if keys[e] == k:
                e = e + 1
                ego = 1
    me = vals[i]
    tm = wp.vec4i()
    if me < n_old:
        tm = oldt[old_idx[me]]
    else:
        tm = nwt[new_idx[me - n_old]]
    sm = _sort4(tm)
    ok = int(0)
    if e - s == 2:
        o = vals[s]
        if o == me:
            o = vals[s + 1]
        o_old = int(0)
        if o < n_old:
            o_old = 1
        me_old = int(0)
        if me < n_old:
            me_old = 1
        if o_old != me_old:
            to = wp.vec4i()
            if o < n_old:
                to = oldt[old_idx[o]]
            else:
                to = nwt[new_idx[o - n_old]]
            so = _sort4(to)
            if so[0] == sm[0] and so[1] == sm[1] and so[2] == sm[2] and so[3] == sm[3]:
                ok = 1
    if ok == 0:
        for m in range(4):
            if inS[tm[m]] == 0:
                mark[tm[m]] = 1
        wp.atomic_add(nmark, 0, 1)


# ------------------------------------------------------------------------------------------------
# repair by cavity regrowth


@wp.kernel(module=_M_APEX)
def _k_hull_verify(tets: wp.array(dtype=wp.vec4i), nb: wp.array(dtype=wp.int32), Q: wp.array(dtype=wp.vec3d),
                   cstart: wp.array(dtype=wp.int32), cpts: wp.array(dtype=wp.int32), blo: wp.array(dtype=wp.vec3d),
                   bhi: wp.array(dtype=wp.vec3d), bcnt: wp.array(dtype=wp.int32), grid: _Grid,
                   tbad: wp.array(dtype=wp.int32), ngrow: wp.array(dtype=wp.int32)):
    """A kept tet with a hull face must have no point strictly beyond that face, else it joins the cavity."""
    t = wp.tid()
    if tbad[t] == 0:
        out = int(0)
        for f in range(4):
            if out == 0 and nb[t * 4 + f] < 0:
                h = _face_of(tets[t], f)
                if _find_apex(h[0], h[1], h[2], grid, Q, cstart, cpts, blo, bhi, bcnt) >= 0:
                    out = 1
        if out == 1:
            tbad[t] = 1
            wp.atomic_add(ngrow, 0, 1)


@wp.kernel(module=_M_WAVES)
def _k_boundary(nb: wp.array(dtype=wp.int32), tbad: wp.array(dtype=wp.int32), verified: wp.array(dtype=wp.int32),
                need: wp.array(dtype=wp.int32)):
    """need[t] = 1 for a kept, not yet verified tet with a face on the cavity."""
    t = wp.tid()
    r = int(0)
    if tbad[t] == 0 and verified[t] == 0:
        for f in range(4):
            o = nb[t * 4 + f]
            if o >= 0:
                if tbad[o / 4] == 1:
                    r = 1
    need[t] = r


@wp.kernel(module=_M_APEX)
def _k_conflict(tets: wp.array(dtype=wp.vec4i), Q: wp.array(dtype=wp.vec3d), pts: wp.array(dtype=wp.int32), n_pts: int,
                tbad: wp.array(dtype=wp.int32)):
    """tbad[t] = 1 if one of the points ``pts`` lies in the vertex box of tet t and (exact, perturbed
    test) inside its circumsphere. This marks every tet containing such a point; the cavity grown from
    these seeds (:func:`_repair_cavity`) then covers the Bowyer-Watson conflict region of the points
    that a repaired complex left out. The box test keeps the exact test to the few tets near each point."""
    t = wp.tid()
    tt = tets[t]
    a = Q[tt[0]]
    b = Q[tt[1]]
    c = Q[tt[2]]
    d = Q[tt[3]]
    lo = wp.min(wp.min(a, b), wp.min(c, d))
    hi = wp.max(wp.max(a, b), wp.max(c, d))
    for u in range(n_pts):
        q = Q[pts[u]]
        if q[0] >= lo[0] and q[0] <= hi[0] and q[1] >= lo[1] and q[1] <= hi[1] and q[2] >= lo[2] and q[2] <= hi[2]:
            if _insphere(tt[0], tt[1], tt[2], tt[3], pts[u], Q) > 0:
                tbad[t] = 1
                return


@wp.kernel(module=_M_CHECK)
def _k_verify(tets: wp.array(dtype=wp.vec4i), idx: wp.array(dtype=wp.int32), Q: wp.array(dtype=wp.vec3d),
              cstart: wp.array(dtype=wp.int32), cpts: wp.array(dtype=wp.int32), blo: wp.array(dtype=wp.vec3d),
              bhi: wp.array(dtype=wp.vec3d), bcnt: wp.array(dtype=wp.int32), grid: _Grid,
              tbad: wp.array(dtype=wp.int32), verified: wp.array(dtype=wp.int32), ngrow: wp.array(dtype=wp.int32)):
    """A kept tet on the cavity must have an empty circumsphere, else it joins the cavity."""
    i = wp.tid()
    t = idx[i]
    verified[t] = 1
    if _sphere_has_point(tets[t], grid, Q, cstart, cpts, blo, bhi, bcnt) == 1:
        tbad[t] = 1
        wp.atomic_add(ngrow, 0, 1)


@wp.kernel(module=_M_WAVES)
def _k_open_flags(nb: wp.array(dtype=wp.int32), tbad: wp.array(dtype=wp.int32), flags: wp.array(dtype=wp.int32)):
    """Face slot 4t+f of a kept tet whose neighbour is in the cavity: an open face of the regrowth."""
    s = wp.tid()
    r = int(0)
    if tbad[s / 4] == 0:
        o = nb[s]
        if o >= 0:
            if tbad[o / 4] == 1:
                r = 1
    flags[s] = r


@wp.kernel(module=_M_WAVES)
def _k_slot_faces(tets: wp.array(dtype=wp.vec4i), slots: wp.array(dtype=wp.int32), out: wp.array(dtype=wp.vec3i)):
    i = wp.tid()
    s = slots[i]
    out[i] = _face_of(tets[s / 4], s % 4)


# ------------------------------------------------------------------------------------------------
# host side


def _repair_cavity(dl, old, nb, tbad, max_waves: int = 64):
    """Cavity regrowth: kept tets (tbad == 0) with a hull face must have nothing beyond it and kept tets
    on the cavity an empty circumsphere (else they join the cavity), so that every kept tet is Delaunay;
    the cavity is then refilled wave by wave from its open faces with the exact apex search.
    Returns (tets wp.vec4i, info) or (None, why)."""
    dev = dl.device
    m = len(old)
    verified = wp.zeros(m, dtype=wp.int32, device=dev)
    need = wp.empty(m, dtype=wp.int32, device=dev)
    n_verified = 0
    args = [dl.Q, dl.cstart, dl.cpts, dl.blo, dl.bhi, dl.bcnt, dl.grid]
    # kept hull faces: no point beyond them (with the empty spheres of the kept tets on the cavity this
    # makes every kept tet Delaunay: a point inside a kept sphere could be walked to across kept faces
    # until a cavity face or a hull face, contradicting one of the two checks)
    nhull = wp.zeros(1, dtype=wp.int32, device=dev)
    wp.launch(_k_hull_verify, dim=m, inputs=[old, nb] + args + [tbad, nhull], device=dev)
    for _ in range(64):
        wp.launch(_k_boundary, dim=m, inputs=[nb, tbad, verified, need], device=dev)
        idx = _compact_indices(need, dev)
        if len(idx) == 0:
            break
        n_verified += len(idx)
        ngrow = wp.zeros(1, dtype=wp.int32, device=dev)
        wp.launch(_k_verify, dim=len(idx), inputs=[old, idx] + args[:6] + [dl.grid, tbad, verified, ngrow], device=dev)
        if int(ngrow.numpy()[0]) == 0:
            break
    else:
        return None, "cavity verification did not settle"
    flags = wp.empty(4 * m, dtype=wp.int32, device=dev)
    wp.launch(_k_open_flags, dim=4 * m, inputs=[nb, tbad, flags], device=dev)
    slots = _compact_indices(flags, dev)
    faces = wp.empty(max(len(slots), 1), dtype=wp.vec3i, device=dev)
    if len(slots):
        wp.launch(_k_slot_faces, dim=len(slots), inputs=[old, slots, faces], device=dev)
    faces = faces[: len(slots)]
    keep = wp.empty(m, dtype=wp.int32, device=dev)
    wp.launch(_k_not, dim=m, inputs=[tbad, keep], device=dev)
    ki = _compact_indices(keep, dev)
    if len(ki) == 0 or len(faces) == 0:
        return None, "nothing to keep"
    t_refill = time.perf_counter()  # the compactions above read their counts back: the device is idle here
    new_t, waves, n_search = _regrow(dl, faces, max_waves)
    if new_t is None:
        return None, waves
    total = len(ki) + len(new_t)
    res_t = wp.empty(total, dtype=wp.vec4i, device=dev)
    wp.launch(_k_gather_tets, dim=len(ki), inputs=[old, ki, res_t, 0], device=dev)
    if len(new_t):
        wp.copy(res_t, new_t, dest_offset=len(ki), src_offset=0, count=len(new_t))
    return res_t, {"method": "cavity", "removed_tets": m - len(ki), "new_tets": len(new_t), "waves": waves,
                   "verified_tets": n_verified, "hull_removed": int(nhull.numpy()[0]), "apex_searches": n_search,
                   "refill_s": decimals(time.perf_counter() - t_refill, 4)}


def _star_closure(dl, old, mark, method: str, max_passes: int, max_star_fraction: float):
    """Star closure: recompute the stars of the marked points (``mark`` int32 [N]: the vertices of the
    failing tets / faces / hull edges of ``old`` and the points it leaves out) -- the set S; the kept old
    tets (no vertex in S) and the canonical new star tets must agree on every vertex outside S, else
    those vertices join S and their stars are recomputed too, up to ``max_passes`` times. With ``method``
    "auto", gives up once more than ``max_star_fraction`` of the stars would be recomputed.
    Returns (tets wp.vec4i, info: recomputed, passes, new_tets, kept_tets) or (None, why)."""
    dev = dl.device
    m_old = len(old)
    ins_np = np.zeros(dl.n, np.int32)
    inS = wp.zeros(dl.n, dtype=wp.int32, device=dev)
    new_chunks = []  # (tets, prod)
    mark_np = mark.numpy()
    passes = 0
    touch = wp.empty(m_old, dtype=wp.int32, device=dev)
    ext_old = wp.empty(m_old, dtype=wp.int32, device=dev)
    keep = wp.empty(m_old, dtype=wp.int32, device=dev)
    converged = False
    while passes < max_passes:
        passes += 1
        add = np.flatnonzero(mark_np).astype(np.int32)
        if len(add) == 0:
            converged = True
            break
        n_star = int(ins_np.sum()) + len(add)
        if method == "auto" and n_star > max_star_fraction * dl.n:
            return None, (f"the repair would recompute {n_star} of {dl.n} stars (more than "
                          f"{max_star_fraction:.0%}); a full rebuild is cheaper")
        ins_np[add] = 1
        inS = wp.array(ins_np, dtype=wp.int32, device=dev)
        res = dl.stars(wp.array(add, dtype=wp.int32, device=dev), emit_all=True)
        if res.n_bad:
            return None, f"{res.n_bad} star(s) failed during repair"
        new_chunks.append((res.tets, res.prod))
        # closure: canonical new tets with a vertex outside S <-> old tets touching S and outside S
        new_t = _concat([c[0] for c in new_chunks], wp.vec4i, dev)
        new_p = _concat([c[1] for c in new_chunks], wp.int32, dev)
        canon = wp.empty(max(len(new_t), 1), dtype=wp.int32, device=dev)
        ext_new = wp.empty(max(len(new_t), 1), dtype=wp.int32, device=dev)
        if len(new_t):
            wp.launch(_k_new_flags, dim=len(new_t), inputs=[new_t, new_p, inS, canon, ext_new], device=dev)
        wp.launch(_k_old_flags, dim=m_old, inputs=[old, inS, touch, ext_old, keep], device=dev)
        oi = _compact_indices(ext_old, dev)
        ni = _compact_indices(ext_new[: len(new_t)], dev)
        n_o, n_n = len(oi), len(ni)
        mark = wp.zeros(dl.n, dtype=wp.int32, device=dev)
        if n_o + n_n:
            keys = wp.empty(2 * (n_o + n_n), dtype=wp.uint64, device=dev)
            vals = wp.empty(2 * (n_o + n_n), dtype=wp.int32, device=dev)
            wp.launch(_k_closure_keys, dim=n_o + n_n, inputs=[old, oi, new_t, ni, n_o, keys, vals], device=dev)
            wp.utils.radix_sort_pairs(keys, vals, n_o + n_n)
            nmark = wp.zeros(1, dtype=wp.int32, device=dev)
            wp.launch(_k_closure_match, dim=n_o + n_n, inputs=[keys, vals, n_o + n_n, n_o, old, oi, new_t, ni, inS, mark,
                                                                nmark], device=dev)
        mark_np = mark.numpy()
        mark_np[ins_np == 1] = 0
    if not converged:
        return None, f"closure did not converge in {max_passes} passes"
    # assemble: old tets not touching S (flags of the last pass) + canonical new tets
    ki = _compact_indices(keep, dev)
    ci = _compact_indices(canon[: len(new_t)], dev)
    total = len(ki) + len(ci)
    res_t = wp.empty(max(total, 1), dtype=wp.vec4i, device=dev)
    if len(ki):
        wp.launch(_k_gather_tets, dim=len(ki), inputs=[old, ki, res_t, 0], device=dev)
    if len(ci):
        wp.launch(_k_gather_tets, dim=len(ci), inputs=[new_t, ci, res_t, len(ki)], device=dev)
    res_t = res_t[:total]
    return res_t, {"recomputed": int(ins_np.sum()), "passes": passes, "new_tets": len(ci), "kept_tets": len(ki)}
