"""Base SDF for large scenes (paper App. B "Initial SDF"): distil a coarse input mesh into a static grid
of exact signed distances ``s0`` (default 64^3), sampled trilinearly by
:class:`adele.model.fields.ResidualSDF` as ``s(x) = s0(x) + lambda_res * s_res(x)``.

Coordinates: world space (docs/conventions.md), SDF negative inside. The grid is node-aligned over an
axis-aligned box ``aabb = [lo, hi]`` ([2,3]): ``grid[i, j, k]`` is the value at
``lo + (i, j, k) * (hi - lo) / (R - 1)`` (i along x), the layout of
:func:`adele.model.fields.sample_grid_trilinear`.

Distance (exact, unsigned): the mesh is treated as a triangle soup. Triangles longer than a few grid
cells are split 1 -> 4 at their edge midpoints (the same surface, so distances do not change) to bound
the triangle "radius" ``r`` (centroid to farthest corner). For every query point the ``k`` nearest
triangle centroids (scipy cKDTree) give exact point-triangle distances and an upper bound ``d_ub``;
a triangle outside that set lies at least ``dist_k - r_max`` away (``dist_k`` = distance to the k-th
centroid), so the minimum is exact as soon as ``dist_k >= d_ub + r_max``. Points that fail the test are
retried with 4x more neighbours, and the last few are brute-forced, so every value is exact (float64).

Sign (robust to non-watertight input):
- ``"winding"`` (default): generalised winding number ``w(x) = sum_f Omega_f(x) / (4 pi)``
  (van Oosterom-Strackee solid angles, brute force in torch, chunked; runs on any device); inside iff
  ``|w| > 0.5``. Holes and small self-intersections change w only locally. On the grid it is
  evaluated exactly near the surface and interpolated coarse-to-fine far from it
  (:func:`grid_winding_inside`).
- ``"parity"``: ray parity along the three grid axes (one ray per grid line, crossings counted with a
  2-D point-in-triangle test), majority vote of the three directions; only for grid queries.

Face winding does not matter for either: a closed component wound inward gives w ~ -1 inside it, so
``|w| > 0.5`` is used (nested shells of opposite orientation -- a cavity -- still cancel to 0).
"""

from __future__ import annotations

import logging
import math
import time

import numpy as np
import torch

__all__ = [
    "point_triangle_distance",
    "unsigned_distance",
    "winding_number",
    "grid_points",
    "parity_inside_grid",
    "mesh_to_sdf_grid",
    "load_mesh",
]

log = logging.getLogger("adele.base_sdf")


# ----------------------------------------------------------------------------------------------
# exact point-triangle distance (torch float64, component-wise, vectorised)


def _dot(u, v):
    return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]


def _sub(u, v):
    return (u[0] - v[0], u[1] - v[1], u[2] - v[2])


def _cross(u, v):
    return (u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0])


def _seg_dist2(p, a, b):
    ab, ap = _sub(b, a), _sub(p, a)
    den = _dot(ab, ab)
    t = torch.where(den > 0, _dot(ap, ab) / torch.where(den > 0, den, torch.ones_like(den)), torch.zeros_like(den))
    t = t.clamp(0.0, 1.0)
    d = (ap[0] - t * ab[0], ap[1] - t * ab[1], ap[2] - t * ab[2])
    return _dot(d, d)


def _pt_tri_dist2(p, a, b, c):
    """Squared distance; every argument a 3-tuple of equally shaped float64 tensors."""
    d2 = torch.minimum(torch.minimum(_seg_dist2(p, a, b), _seg_dist2(p, b, c)), _seg_dist2(p, c, a))
    ab, ac, ap = _sub(b, a), _sub(c, a), _sub(p, a)
    n = _cross(ab, ac)
    nn = _dot(n, n)
    ok = nn > 1e-30
    nn_s = torch.where(ok, nn, torch.ones_like(nn))
    h = _dot(ap, n)  # signed height * |n|
    k = h / nn_s
    q = (p[0] - k * n[0], p[1] - k * n[1], p[2] - k * n[2])  # projection onto the plane
    # q inside iff the three sub-triangle normals agree with n
    s0 = _dot(_cross(ab, _sub(q, a)), n)
    s1 = _dot(_cross(_sub(c, b), _sub(q, b)), n)
    s2 = _dot(_cross(_sub(a, c), _sub(q, c)), n)
    inside = ok & (s0 >= 0) & (s1 >= 0) & (s2 >= 0)
    return torch.where(inside, torch.minimum(d2, h * h / nn_s), d2)


def _split(x):
    return (x[..., 0], x[..., 1], x[..., 2])


def point_triangle_distance(p, a, b, c):
    """Exact Euclidean distance from points ``p`` to triangles ``(a, b, c)`` (float [..., 3] numpy
    arrays or torch tensors, broadcast; computed in float64). Robust to degenerate triangles: the
    minimum of the distances to the three edges and, when the projection onto the (non-degenerate)
    plane falls inside the triangle, the plane distance. Returns the type of ``p``."""
    is_np = not isinstance(p, torch.Tensor)
    t = [torch.as_tensor(np.asarray(v) if not isinstance(v, torch.Tensor) else v).to(torch.float64) for v in (p, a, b, c)]
    t = torch.broadcast_tensors(*t)
    d = torch.sqrt(_pt_tri_dist2(*[_split(v) for v in t]))
    return d.numpy() if is_np else d


def _subdivide(tri: np.ndarray, max_edge: float, max_rounds: int = 12) -> np.ndarray:
    """Split triangles [F,3,3] with an edge longer than ``max_edge`` 1 -> 4 until none is (soup)."""
    out = []
    for _ in range(max_rounds):
        e = np.stack([tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 1], tri[:, 0] - tri[:, 2]], 1)
        long = np.linalg.norm(e, axis=2).max(1) > max_edge
        out.append(tri[~long])
        tri = tri[long]
        if len(tri) == 0:
            break
        a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
        ab, bc, ca = (a + b) / 2, (b + c) / 2, (c + a) / 2
        tri = np.concatenate([np.stack(t, 1) for t in ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))], 0)
    out.append(tri)
    return np.concatenate(out, 0)


def _tri_table(tri: torch.Tensor) -> torch.Tensor:
    """Per-triangle constants [13, F] (float64, one contiguous row per quantity): a (3), ab (3), ac (3),
    ab.ab, ac.ac, bc.bc, ab.ac (bc = c - b; ab.bc = ab.ac - ab.ab)."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    ab, ac, bc = b - a, c - a, c - b
    return torch.cat([a.T, ab.T, ac.T, torch.stack([(ab * ab).sum(-1), (ac * ac).sum(-1), (bc * bc).sum(-1),
                                                    (ab * ac).sum(-1)])], 0).contiguous()


def _pair_dist2(P: torch.Tensor, TT: torch.Tensor, pid: torch.Tensor, tid: torch.Tensor) -> torch.Tensor:
    """Squared exact distances [M] for (point, triangle) pairs: P [3, Q] point components, TT the
    :func:`_tri_table`, pid / tid [M] indices. Edge distances from dot products with the edges
    (``|p - a - t e|^2 = |ap|^2 - 2 t ap.e + t^2 e.e``), the plane distance ``(ap.n)^2 / |n|^2`` where
    the barycentric projection lies inside (``|n|^2 = ab.ab ac.ac - (ab.ac)^2``); degenerate
    triangles / edges fall back to the other terms."""
    T = TT.index_select(1, tid)
    p = P.index_select(1, pid)
    apx, apy, apz = p[0] - T[0], p[1] - T[1], p[2] - T[2]
    abx, aby, abz, acx, acy, acz = T[3], T[4], T[5], T[6], T[7], T[8]
    e_ab, e_ac, e_bc, d01 = T[9], T[10], T[11], T[12]
    ap2 = apx * apx + apy * apy + apz * apz
    d1 = apx * abx + apy * aby + apz * abz
    d2 = apx * acx + apy * acy + apz * acz

    def seg(q2, qe, ee):
        t = torch.where(ee > 0, qe / torch.where(ee > 0, ee, torch.ones_like(ee)), torch.zeros_like(ee)).clamp(0.0, 1.0)
        return q2 - 2.0 * t * qe + t * t * ee

    bp2 = ap2 - 2.0 * d1 + e_ab  # |p - b|^2
    bpbc = (d2 - d1) - (d01 - e_ab)  # (p - b).(c - b) = ap.ac - ap.ab - ab.ac + ab.ab
    d = torch.minimum(torch.minimum(seg(ap2, d1, e_ab), seg(ap2, d2, e_ac)), seg(bp2, bpbc, e_bc))
    den = e_ab * e_ac - d01 * d01  # |ab x ac|^2
    ok = den > 1e-30 * (e_ab * e_ac).clamp_min(1e-300)
    den_s = torch.where(ok, den, torch.ones_like(den))
    v = (e_ac * d1 - d01 * d2) / den_s
    w = (e_ab * d2 - d01 * d1) / den_s
    inside = ok & (v >= 0) & (w >= 0) & (v + w <= 1)
    nx, ny, nz = aby * acz - abz * acy, abz * acx - abx * acz, abx * acy - aby * acx
    h = apx * nx + apy * ny + apz * nz
    d = torch.where(inside, torch.minimum(d, h * h / den_s), d)
    return d.clamp_min(0.0)


def unsigned_distance(points, verts, faces, subdivide_to: float | None = None, k0: int = 16,
                      chunk: int = 1 << 20) -> np.ndarray:
    """Exact distance [Q] (float64) from ``points`` [Q,3] to the triangle mesh (``verts`` [V,3],
    ``faces`` [F,3]) -- see the module docstring for the exactness argument.

    ``subdivide_to``: maximum edge length after 1 -> 4 splitting (default: 2 x the median edge
    length). ``k0``: nearest centroids tried first per point; points whose bound test fails get every
    triangle whose centroid lies within ``d_ub + r_max`` (a ball query), of which only those whose
    bounding sphere (centroid, own radius) can beat ``d_ub`` are evaluated. ``chunk``: (point,
    triangle) pairs evaluated at once."""
    from scipy.spatial import cKDTree

    q = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    v = np.asarray(verts, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if len(f) == 0:
        raise ValueError("unsigned_distance: the mesh has no faces")
    tri = v[f]  # [F,3,3]
    if subdivide_to is None:
        el = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=2)
        subdivide_to = 2.0 * float(np.median(el))
    if subdivide_to > 0:
        tri = _subdivide(tri, float(subdivide_to))
    cen = tri.mean(1)
    rad = np.linalg.norm(tri - cen[:, None], axis=2).max(1)
    r_max = float(rad.max())
    tree = cKDTree(cen)
    TT = _tri_table(torch.from_numpy(np.ascontiguousarray(tri)))
    P = torch.from_numpy(np.ascontiguousarray(q.T))
    nf = len(tri)
    k = min(int(k0), nf)
    out = np.empty(len(q))
    fail = []
    step = max(1, chunk // k)
    for s in range(0, len(q), step):
        n = min(step, len(q) - s)
        dk, ik = tree.query(q[s:s + n], k=k)
        dk = dk.reshape(n, k)
        pid = torch.arange(s, s + n).repeat_interleave(k)
        d2 = _pair_dist2(P, TT, pid, torch.from_numpy(ik.reshape(-1)))
        d = torch.sqrt(d2.reshape(n, k).min(1).values).numpy()
        out[s:s + n] = d
        fail.append(s + np.nonzero(dk[:, -1] < d + r_max)[0])
    fail = np.concatenate(fail)
    if len(fail):
        # exact minimum over every triangle that can beat the bound: centroid within d_ub + r_max ...
        lists = tree.query_ball_point(q[fail], out[fail] + r_max)
        cnt = np.fromiter((len(x) for x in lists), dtype=np.int64, count=len(lists))
        tid = np.fromiter((i for x in lists for i in x), dtype=np.int64, count=int(cnt.sum()))
        pid = np.repeat(fail, cnt)
        # ... and whose own bounding sphere reaches below it
        lb = np.linalg.norm(q[pid] - cen[tid], axis=1) - rad[tid]
        keep = lb < out[pid]
        pid_t, tid_t = torch.from_numpy(pid[keep]), torch.from_numpy(tid[keep])
        best = torch.from_numpy(out ** 2)
        for s in range(0, len(pid_t), chunk):
            d2 = _pair_dist2(P, TT, pid_t[s:s + chunk], tid_t[s:s + chunk])
            best.scatter_reduce_(0, pid_t[s:s + chunk], d2, reduce="amin")
        out = torch.sqrt(best).numpy()
    return out


# ----------------------------------------------------------------------------------------------
# sign


def winding_number(points, verts, faces, chunk_pairs: int = 1 << 21, device=None,
                   dtype=torch.float32) -> torch.Tensor:
    """Generalised winding number [Q] of the mesh at ``points`` [Q,3] (float32 by default).

    ``w = sum_f Omega_f / (4 pi)``, ``tan(Omega/2) = a.(b x c) / (|a||b||c| + (a.b)|c| + (b.c)|a| +
    (c.a)|b|)`` with ``a, b, c`` the triangle corners relative to the point (van Oosterom &
    Strackee). ~1 inside a closed outward-wound mesh, ~0 outside, smooth across holes.
    Brute force over all (point, triangle) pairs in chunks of ``chunk_pairs``; ``device`` (default:
    the input's, or CPU for numpy input) runs it on a GPU if given."""
    dev = torch.device(device) if device is not None else (points.device if isinstance(points, torch.Tensor)
                                                            else torch.device("cpu"))

    def _t(x):
        return torch.as_tensor(np.ascontiguousarray(x) if not isinstance(x, torch.Tensor) else x)

    P = _t(points).to(device=dev, dtype=dtype).reshape(-1, 3)
    T = _t(verts).to(device=dev, dtype=dtype)[_t(faces).long().to(dev)]  # [F,3,3]
    out = torch.empty(P.shape[0], dtype=dtype, device=dev)
    nf = max(T.shape[0], 1)
    step = max(1, chunk_pairs // nf)
    c0, c1, c2 = [_split(T[:, i]) for i in range(3)]
    for s in range(0, P.shape[0], step):
        p = [P[s:s + step, i:i + 1] for i in range(3)]  # [n,1] each
        a, b, c = [(ci[0] - p[0], ci[1] - p[1], ci[2] - p[2]) for ci in (c0, c1, c2)]
        la, lb, lc = [torch.sqrt(_dot(u, u)) for u in (a, b, c)]
        det = _dot(a, _cross(b, c))
        den = la * lb * lc + _dot(a, b) * lc + _dot(b, c) * la + _dot(c, a) * lb
        out[s:s + step] = torch.atan2(det, den).sum(1) / (2.0 * math.pi)
    return out


def _level_axis(R: int, stride: int) -> np.ndarray:
    idx = np.arange(0, R, stride)
    return idx if idx[-1] == R - 1 else np.append(idx, R - 1)


def grid_winding_inside(verts, faces, aabb, resolution: int, dist: np.ndarray, band: float = 2.0,
                        min_nodes: int = 9, device=None) -> np.ndarray:
    """Inside/outside (bool [R^3], flattening of ``grid[i, j, k]``) of the grid nodes by winding number.

    Coarse to fine: the winding number is evaluated exactly at every node of the coarsest level (node
    indices ``0, s, 2s, ..., R-1`` per axis with stride ``s = 2^L``, at least ``min_nodes`` per axis);
    on each finer level it is evaluated exactly at the nodes closer to the mesh than ``band`` coarse
    spacings (``dist``: their exact unsigned distances [R^3]) and trilinearly interpolated from the
    coarser level elsewhere. ``w`` is smooth (harmonic) off the surface, so away from it the
    interpolation changes it by far less than the 0.5 threshold; the surface itself never passes
    through a coarse cell whose interpolated nodes are used (``band >= sqrt(3)``)."""
    from scipy.interpolate import RegularGridInterpolator

    R = int(resolution)
    aabb = np.asarray(aabb, dtype=np.float64).reshape(2, 3)
    ax = [np.linspace(aabb[0, d], aabb[1, d], R) for d in range(3)]
    cell = float((aabb[1] - aabb[0]).max() / (R - 1))
    dist = np.asarray(dist).reshape(R, R, R)
    L = 0
    while (R - 1) // (2 ** (L + 1)) + 1 >= min_nodes:
        L += 1
    w = np.full((R, R, R), np.nan)
    n_exact = 0
    for lev in range(L, -1, -1):
        stride = 2 ** lev
        I = _level_axis(R, stride)
        sub = np.ix_(I, I, I)
        wl = w[sub]
        need = np.isnan(wl)
        if lev < L:  # interpolate where the surface is farther than `band` coarse spacings
            far = need & (dist[sub] >= band * 2 * stride * cell)
            Ic = _level_axis(R, 2 * stride)
            interp = RegularGridInterpolator([ax[d][Ic] for d in range(3)], w[np.ix_(Ic, Ic, Ic)])
            ii, jj, kk = np.nonzero(far)
            if len(ii):
                wl[ii, jj, kk] = interp(np.stack([ax[0][I[ii]], ax[1][I[jj]], ax[2][I[kk]]], -1))
            need = need & ~far
        ii, jj, kk = np.nonzero(need)
        if len(ii):
            pts = np.stack([ax[0][I[ii]], ax[1][I[jj]], ax[2][I[kk]]], -1)
            wl[ii, jj, kk] = winding_number(pts, verts, faces, device=device).double().cpu().numpy()
            n_exact += len(ii)
        w[sub] = wl
    log.debug("winding number: %d exact evaluations for %d nodes", n_exact, R ** 3)
    return (np.abs(w) > 0.5).reshape(-1)


def grid_points(aabb, resolution) -> np.ndarray:
    """Node positions [Rx*Ry*Rz, 3] (float64) of the node-aligned grid over ``aabb`` ([2,3]), index
    order (i, j, k) with k fastest (the flattening of ``grid[i, j, k]``)."""
    aabb = np.asarray(aabb, dtype=np.float64).reshape(2, 3)
    R = (resolution,) * 3 if np.isscalar(resolution) else tuple(int(r) for r in resolution)
    ax = [np.linspace(aabb[0, d], aabb[1, d], R[d]) for d in range(3)]
    X, Y, Z = np.meshgrid(*ax, indexing="ij")
    return np.stack([X, Y, Z], -1).reshape(-1, 3)


def parity_inside_grid(verts, faces, aabb, resolution, jitter: float = 1.234567e-4) -> np.ndarray:
    """Inside/outside (bool [Rx,Ry,Rz]) of the grid nodes by ray parity along +x, +y and +z (one ray
    per grid line, majority vote of the three directions). Rays are shifted by ``jitter`` x the cell
    size off the grid lines so they do not pass exactly through mesh vertices or edges of meshes that
    are themselves aligned with the grid."""
    aabb = np.asarray(aabb, dtype=np.float64).reshape(2, 3)
    R = (resolution,) * 3 if np.isscalar(resolution) else tuple(int(r) for r in resolution)
    v = np.asarray(verts, dtype=np.float64)
    tri = v[np.asarray(faces, dtype=np.int64)]  # [F,3,3]
    ax = [np.linspace(aabb[0, d], aabb[1, d], R[d]) for d in range(3)]
    votes = np.zeros(R, dtype=np.int32)
    for axis in range(3):
        u_ax, w_ax = [d for d in range(3) if d != axis]
        cell_u = (aabb[1, u_ax] - aabb[0, u_ax]) / max(R[u_ax] - 1, 1)
        cell_w = (aabb[1, w_ax] - aabb[0, w_ax]) / max(R[w_ax] - 1, 1)
        gu = ax[u_ax] + jitter * cell_u
        gw = ax[w_ax] + 0.7 * jitter * cell_w
        t2 = tri[:, :, [u_ax, w_ax]]  # projected triangles [F,3,2]
        cnt = np.zeros((R[u_ax], R[w_ax], R[axis]), dtype=np.int32)
        lo, hi = t2.min(1), t2.max(1)
        for fi in range(0, len(tri), 4096):
            sl = slice(fi, fi + 4096)
            # candidate (line, triangle) pairs from the projected bounding boxes
            iu0 = np.searchsorted(gu, lo[sl, 0]); iu1 = np.searchsorted(gu, hi[sl, 0], side="right")
            iw0 = np.searchsorted(gw, lo[sl, 1]); iw1 = np.searchsorted(gw, hi[sl, 1], side="right")
            for j in range(len(iu0)):
                if iu1[j] <= iu0[j] or iw1[j] <= iw0[j]:
                    continue
                uu, ww = np.meshgrid(gu[iu0[j]:iu1[j]], gw[iw0[j]:iw1[j]], indexing="ij")
                a, b, c = t2[fi + j]
                det = (b[0] - a[0]) * (c[1] - a[1]) - (c[0] - a[0]) * (b[1] - a[1])
                if abs(det) < 1e-300:
                    continue
                l1 = ((b[1] - c[1]) * (uu - c[0]) + (c[0] - b[0]) * (ww - c[1])) / det
                l2 = ((c[1] - a[1]) * (uu - c[0]) + (a[0] - c[0]) * (ww - c[1])) / det
                l3 = 1.0 - l1 - l2
                hit = (l1 >= 0) & (l2 >= 0) & (l3 >= 0)
                if not hit.any():
                    continue
                T3 = tri[fi + j, :, axis]
                x_hit = l1 * T3[0] + l2 * T3[1] + l3 * T3[2]
                iu, iw = np.nonzero(hit)
                # the ray from node i along +axis crosses the triangle iff x_hit > x_i
                n_before = np.searchsorted(ax[axis], x_hit[iu, iw], side="left")  # nodes with x_i < x_hit
                for a_, b_, n_ in zip(iu + iu0[j], iw + iw0[j], n_before):
                    cnt[a_, b_, :n_] += 1
        inside = (cnt % 2 == 1)  # [Ru, Rw, Raxis]
        perm = [0, 0, 0]
        perm[u_ax], perm[w_ax], perm[axis] = 0, 1, 2
        votes += np.transpose(inside, perm).astype(np.int32)
    return votes >= 2


# ----------------------------------------------------------------------------------------------
# distillation


def mesh_to_sdf_grid(verts, faces, aabb, resolution: int = 64, sign: str = "winding", device=None) -> torch.Tensor:
    """Exact signed distances of the mesh at the nodes of a ``resolution``^3 grid over ``aabb``.

    Args:
        verts: [V,3] float mesh vertices (world space, the same frame as ``aabb``).
        faces: [F,3] int faces.
        aabb: [2,3] box ``[lo, hi]`` of the grid (the ROI).
        resolution: nodes per axis (paper: 64).
        sign: ``"winding"`` or ``"parity"`` (module docstring).
        device: torch device for the winding number (default CPU).
    Returns float32 [R,R,R] (negative inside), layout of :func:`adele.model.fields.sample_grid_trilinear`.
    """
    if sign not in ("winding", "parity"):
        raise ValueError(f"sign must be 'winding' or 'parity', got {sign!r}")
    v = np.asarray(verts.detach().cpu() if isinstance(verts, torch.Tensor) else verts, dtype=np.float64)
    f = np.asarray(faces.detach().cpu() if isinstance(faces, torch.Tensor) else faces, dtype=np.int64)
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise ValueError(f"faces: expected a non-empty [F,3] array, got shape {f.shape}")
    aabb = np.asarray(aabb.detach().cpu() if isinstance(aabb, torch.Tensor) else aabb, dtype=np.float64).reshape(2, 3)
    R = int(resolution)
    if R < 2:
        raise ValueError(f"resolution must be >= 2, got {R}")
    t0 = time.perf_counter()
    pts = grid_points(aabb, R)
    cell = float((aabb[1] - aabb[0]).max() / (R - 1))
    el = np.linalg.norm(v[f] - np.roll(v[f], 1, axis=1), axis=2)
    dist = unsigned_distance(pts, v, f, subdivide_to=max(2.0 * float(np.median(el)), 2.0 * cell))
    t1 = time.perf_counter()
    if sign == "winding":
        # |w| > 0.5: an inward-wound component counts as well (w ~ -1 inside it)
        inside = grid_winding_inside(v, f, aabb, R, dist, device=device)
    else:
        inside = parity_inside_grid(v, f, aabb, R).reshape(-1)
    sdf = np.where(inside, -dist, dist)
    log.info("base SDF: %d^3 grid from %d faces (%s sign) in %.1f s (distance %.1f s), %.1f%% inside",
             R, len(f), sign, time.perf_counter() - t0, t1 - t0, 100.0 * inside.mean())
    return torch.from_numpy(sdf.reshape(R, R, R).astype(np.float32))


def load_mesh(path: str) -> tuple[np.ndarray, np.ndarray]:
    """(verts [V,3] float64, faces [F,3] int64) of a mesh file (PLY/OBJ/OFF/STL/GLB via trimesh;
    a scene is concatenated). Raises FileNotFoundError / ValueError with the path in the message."""
    import os

    import trimesh

    if not os.path.isfile(path):
        raise FileNotFoundError(f"base mesh not found: {path}")
    m = trimesh.load(path, force="mesh", process=False)
    v = np.asarray(m.vertices, dtype=np.float64)
    f = np.asarray(m.faces, dtype=np.int64)
    if f.ndim != 2 or len(f) == 0:
        raise ValueError(f"base mesh {path} has no triangles")
    return v, f
