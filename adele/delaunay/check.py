"""Float64 numpy checker of a tetrahedralisation, and exact integer reference predicates.

Conventions: docs/conventions.md (tets [a, b, c, d] positively oriented, det[b-a, c-a, d-a] > 0).

:func:`check_triangulation` validates tets int [M,4] over points float [N,3] (used by the Warp back
end's validation mode, its tests and the benchmark):

* indices in range, four distinct corners per tet, no tet listed twice;
* orientation: det[b-a, c-a, d-a] > 0 for every tet (float64);
* face matching: every face is shared by at most two tets, with opposite orientations, and the faces
  used once (the boundary) form a closed surface (every boundary edge in exactly two boundary faces);
* volume: the tet volumes sum to ``scipy.spatial.ConvexHull(points).volume`` (relative tolerance);
* empty circumspheres on a random sample of tets (cKDTree ball query, radius shrunk by ``sphere_rtol``
  so that co-spherical points on the sphere do not count);
* points referenced by no tet (reported; an error unless ``allow_unused``);
* optionally the scipy (Qhull) tetrahedralisation of the same points: tet count and identical tet set
  (equal only for points in general position; co-spherical input has several valid answers).

The ``*_exact`` functions evaluate orientation / insphere signs with Python integers on integer
coordinates (the snapped points of :mod:`adele.delaunay.warp`), with the same symbolic
perturbation as the kernels; they are slow references for the tests.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["CheckReport", "check_triangulation", "orient_exact", "insphere_det_exact", "insphere_sos_exact",
           "circumspheres"]


@dataclass
class CheckReport:
    ok: bool
    errors: list = field(default_factory=list)
    stats: dict = field(default_factory=dict)

    def summary(self) -> str:
        s = ", ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in self.stats.items())
        return ("OK" if self.ok else "FAILED: " + "; ".join(self.errors)) + f" ({s})"


def circumspheres(points: np.ndarray, tets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Circumcentres float64 [M,3] and radii [M] of tets int [M,4] (non-degenerate tets)."""
    p = np.asarray(points, dtype=np.float64)
    t = np.asarray(tets, dtype=np.int64)
    a = p[t[:, 0]]
    m = np.stack([p[t[:, k]] - a for k in (1, 2, 3)], 1)  # [M,3,3]
    rhs = 0.5 * (m**2).sum(-1)
    c = np.linalg.solve(m, rhs[..., None])[..., 0]
    return a + c, np.linalg.norm(c, axis=1)


def _signed_volumes6(p: np.ndarray, t: np.ndarray) -> np.ndarray:
    q = p[t]
    b, c, d = q[:, 1] - q[:, 0], q[:, 2] - q[:, 0], q[:, 3] - q[:, 0]
    return np.einsum("ij,ij->i", np.cross(b, c), d)


def check_triangulation(points, tets, *, sample: int = 1000, seed: int = 0, volume_rtol: float = 1e-9,
                        sphere_rtol: float = 1e-9, allow_unused: bool = False, compare_scipy: bool = False,
                        expect_same_as_scipy: bool = False) -> CheckReport:
    """Validate tets int [M,4] of points float [N,3] (see the module docstring). Returns a CheckReport
    whose ``ok`` is False with a list of ``errors`` on any failed check and ``stats`` with the figures
    (tets, nonpositive, bad_faces, open_edges, volume_rel_err, sphere_violations, unused, scipy_tets,
    same_count, same_set). ``expect_same_as_scipy`` turns a differing tet set into an error."""
    p = np.asarray(points, dtype=np.float64)
    t = np.asarray(tets)
    errors: list[str] = []
    stats: dict = {}
    if p.ndim != 2 or p.shape[1] != 3:
        return CheckReport(False, [f"points must be [N,3], got {p.shape}"], stats)
    if t.ndim != 2 or t.shape[1] != 4 or len(t) == 0:
        return CheckReport(False, [f"tets must be a non-empty [M,4] array, got {t.shape}"], stats)
    n, m = len(p), len(t)
    stats["tets"] = m
    if t.min() < 0 or t.max() >= n:
        return CheckReport(False, [f"tet indices out of range [0, {n})"], stats)
    t = t.astype(np.int64)
    st = np.sort(t, 1)
    if not (np.diff(st, axis=1) > 0).all():
        errors.append(f"{int((np.diff(st, axis=1) == 0).any(1).sum())} tets with a repeated corner")
    n_dup = m - len(np.unique(st, axis=0))
    if n_dup:
        errors.append(f"{n_dup} tets listed twice")
    det = _signed_volumes6(p, t)
    nonpos = int((det <= 0).sum())
    stats["nonpositive"] = nonpos
    stats["min_det"] = float(det.min())
    if nonpos:
        errors.append(f"{nonpos} tets not positively oriented")
    # faces: outward faces opposite each corner, (b,c,d), (a,d,c), (a,b,d), (a,c,b)
    f = np.concatenate([t[:, [1, 2, 3]], t[:, [0, 3, 2]], t[:, [0, 1, 3]], t[:, [0, 2, 1]]])
    fs = np.sort(f, 1)
    # parity of the oriented face w.r.t. its sorted order (0 even, 1 odd)
    par = ((f[:, 0] > f[:, 1]).astype(int) + (f[:, 0] > f[:, 2]) + (f[:, 1] > f[:, 2])) % 2
    key = (fs[:, 0] * n + fs[:, 1]) * n + fs[:, 2] if n < 2**20 else None
    if key is not None:
        uk, inv, cnt = np.unique(key, return_inverse=True, return_counts=True)
    else:
        _, inv, cnt = np.unique(fs, axis=0, return_inverse=True, return_counts=True)
        inv = inv.ravel()
    over = int((cnt > 2).sum())
    psum = np.bincount(inv, weights=par, minlength=len(cnt))
    same_side = int(((cnt == 2) & (psum != 1)).sum())
    stats["bad_faces"] = over + same_side
    if over:
        errors.append(f"{over} faces shared by more than two tets")
    if same_side:
        errors.append(f"{same_side} faces shared by two tets on the same side")
    bmask = cnt[inv] == 1
    bf = fs[bmask]
    stats["hull_faces"] = int(len(bf))
    if len(bf):
        e = np.concatenate([bf[:, [0, 1]], bf[:, [0, 2]], bf[:, [1, 2]]])
        _, ec = np.unique(e[:, 0] * n + e[:, 1], return_counts=True)
        open_edges = int((ec != 2).sum())
    else:
        open_edges = 0
        errors.append("no boundary faces")
    stats["open_edges"] = open_edges
    if open_edges:
        errors.append(f"{open_edges} boundary edges not shared by exactly two boundary faces")
    # volume vs convex hull
    from scipy.spatial import ConvexHull

    hull = ConvexHull(p).volume
    vol = float(np.abs(det).sum() / 6.0)
    rel = abs(vol - hull) / hull
    stats["volume_rel_err"] = rel
    if rel > volume_rtol:
        errors.append(f"tet volumes sum to {vol:.12g}, convex hull volume {hull:.12g} (rel err {rel:.2e})")
    # empty circumspheres on a sample
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(seed)
    pos = np.flatnonzero(det > 0)
    ss = pos if len(pos) <= sample else rng.choice(pos, sample, replace=False)
    viol = 0
    if len(ss):
        c, r = circumspheres(p, t[ss])
        tree = cKDTree(p)
        hits = tree.query_ball_point(c, r * (1.0 - sphere_rtol))
        for h, tt in zip(hits, t[ss]):
            if set(h) - set(tt.tolist()):
                viol += 1
    stats["sphere_checked"] = int(len(ss))
    stats["sphere_violations"] = viol
    if viol:
        errors.append(f"{viol} of {len(ss)} sampled tets have a point inside their circumsphere")
    used = np.zeros(n, bool)
    used[t.ravel()] = True
    stats["unused"] = int((~used).sum())
    if stats["unused"] and not allow_unused:
        errors.append(f"{stats['unused']} points used by no tet")
    if compare_scipy or expect_same_as_scipy:
        from scipy.spatial import Delaunay

        d = np.asarray(Delaunay(p).simplices)
        stats["scipy_tets"] = int(len(d))
        stats["same_count"] = bool(len(d) == m)
        sa = np.unique(np.sort(d, 1), axis=0)
        stats["same_set"] = bool(sa.shape == np.unique(st, axis=0).shape and (sa == np.unique(st, axis=0)).all())
        if expect_same_as_scipy and not stats["same_set"]:
            errors.append(f"tet set differs from scipy's ({m} vs {len(d)} tets)")
    return CheckReport(not errors, errors, stats)


# ------------------------------------------------------------------------------------------------
# exact references on integer coordinates


def _ip(q, i):
    return [int(v) for v in q[i]]


def _det3(u, v, w):
    return u[0] * (v[1] * w[2] - v[2] * w[1]) - u[1] * (v[0] * w[2] - v[2] * w[0]) + u[2] * (v[0] * w[1] - v[1] * w[0])


def orient_exact(q, a: int, b: int, c: int, d: int) -> int:
    """sign det[b-a, c-a, d-a] for integer-valued coordinates q [N,3] (Python integers, exact)."""
    A, B, C, D = _ip(q, a), _ip(q, b), _ip(q, c), _ip(q, d)
    x = _det3([B[k] - A[k] for k in range(3)], [C[k] - A[k] for k in range(3)], [D[k] - A[k] for k in range(3)])
    return (x > 0) - (x < 0)


def insphere_det_exact(q, a: int, b: int, c: int, d: int, e: int) -> int:
    """sign of det4 with rows (v - e, |v - e|^2), v = a, b, c, d (negative: e inside when abcd is positive)."""
    E = _ip(q, e)
    rows = []
    for v in (a, b, c, d):
        V = [x - E[k] for k, x in enumerate(_ip(q, v))]
        rows.append(V + [sum(x * x for x in V)])
    tot = 0
    for r in range(4):
        others = [rows[k][:3] for k in range(4) if k != r]
        tot += (-1) ** (r + 3) * rows[r][3] * _det3(*others)
    return (tot > 0) - (tot < 0)


def insphere_sos_exact(q, a: int, b: int, c: int, d: int, e: int) -> int:
    """+1 if e is inside the circumsphere of the positive tet abcd, -1 outside, with the lifted coordinate
    of point i perturbed by eps^(i+1) (the 5x5 determinant's zero is decided by the cofactor of the point
    with the smallest index whose complementary orientation is non-zero)."""
    s = insphere_det_exact(q, a, b, c, d, e)
    if s:
        return -s
    idx = [a, b, c, d, e]
    for k in sorted(range(5), key=lambda k: idx[k]):
        o = orient_exact(q, *[idx[j] for j in range(5) if j != k])
        if o:
            return -((-1) ** k) * o
    return 0
