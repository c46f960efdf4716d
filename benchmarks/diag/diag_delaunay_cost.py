"""Work per apex search of the Warp Delaunay back end, by point distribution (diagnostic; JSON lines).

A gift-wrapping wave (``adele/delaunay/waves.py``) runs one exact apex search per open face; on a
GPU a wave lasts about as long as its slowest searches. This replays the search of :func:`_find_apex`
with counters -- grid cells scanned, points tested, insphere tests, best-sphere updates -- for the
outward faces of every tet of a finished triangulation (the searches a wave makes to find each
neighbour), and prints their mean, quantiles and maximum, so distributions can be compared by their
tails (the seventh-round H100 run: builds 3x and repairs 10x slower per wave once the grid's points
crowded into a band around the surface; the CPU's total time hardly changed).

Usage: python benchmarks/diag/diag_delaunay_cost.py [--points 100000] [--dist cube,shell]
       [--checkpoint ckpt.pt] [--points-file benchmarks/data/demo_grid_it1000.npy] [--adaptive] [--occupancy 6]
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".."))

from adele.delaunay import predicates as dp  # noqa: E402
from adele.delaunay import search as ds  # noqa: E402
from adele.delaunay import warp as dw  # noqa: E402
from adele.ops._wp import wp  # noqa: E402
from benchmarks.bench_delaunay import load_points, make_points, upsample_points  # noqa: E402

_KF = ds.KF


@wp.func
def _cost_cell(st: ds._Ap, cnt: wp.vec4i, cid: int, ia: int, ib: int, ic: int, a: wp.vec3d, b: wp.vec3d,
               c: wp.vec3d, nh: wp.vec3d, g: wp.vec3d, Q: wp.array(dtype=wp.vec3d),
               cstart: wp.array(dtype=wp.int32), cpts: wp.array(dtype=wp.int32)):
    """ds._ap_cell with counters: cnt = (cells, points, insphere tests, best updates)."""
    r = st
    k = cnt
    k[0] = k[0] + 1
    for t in range(cstart[cid], cstart[cid + 1]):
        j = cpts[t]
        k[1] = k[1] + 1
        if j == ia or j == ib or j == ic or j == r.best:
            continue
        x = Q[j]
        if r.pref == 1:
            dd = x - r.cen
            if wp.dot(dd, dd) > r.r2:
                continue
        if dp._orient(a, b, c, x) <= 0:
            continue
        better = int(1)
        if r.best >= 0:
            k[2] = k[2] + 1
            better = int(dp._insphere(ia, ib, ic, r.best, j, Q) > 0)
        if better == 1:
            k[3] = k[3] + 1
            r.best = j
            r = ds._ap_sphere(r, a, b, c, x, nh, g)
    return r, k


@wp.kernel
def _k_apex_cost(faces: wp.array(dtype=wp.vec3i), Q: wp.array(dtype=wp.vec3d), cstart: wp.array(dtype=wp.int32),
                 cpts: wp.array(dtype=wp.int32), blo: wp.array(dtype=wp.vec3d), bhi: wp.array(dtype=wp.vec3d),
                 bcnt: wp.array(dtype=wp.int32), grid: ds._Grid, out: wp.array(dtype=wp.vec4i),
                 rings: wp.array(dtype=wp.int32), best: wp.array(dtype=wp.int32)):
    """ds._find_apex with counters (same traversal; rings[i] = fine rings + block rings visited,
    best[i] = the apex found, which tests compare with ds._find_apex's so the copy cannot drift)."""
    i = wp.tid()
    f = faces[i]
    ia = f[0]
    ib = f[1]
    ic = f[2]
    a = Q[ia]
    b = Q[ib]
    c = Q[ic]
    v = b - a
    w = c - a
    n = wp.cross(v, w)
    nl = wp.length(n)
    nh = n / nl
    hlim = wp.dot(n, a) - wp.float64(3.0e-4) * (wp.length(v) * wp.length(w) + nl)
    g = (a + b + c) / wp.float64(3.0)
    r = ds._Ap()
    r.best = -1
    r.pref = 0
    r.rho = wp.float64(1.0e300)
    cnt = wp.vec4i(0, 0, 0, 0)
    nring = int(0)
    h = grid.hc
    cx = wp.clamp(int(wp.floor(g[0] / h)), 0, grid.gx - 1)
    cy = wp.clamp(int(wp.floor(g[1] / h)), 0, grid.gy - 1)
    cz = wp.clamp(int(wp.floor(g[2] / h)), 0, grid.gz - 1)
    done = int(0)
    k = int(0)
    while k <= _KF and done == 0:
        if k > 0:
            if ds._cover(g, cx, cy, cz, k - 1, h, grid.gx, grid.gy, grid.gz) >= r.rho:
                done = 1
        if done == 0:
            nring = nring + 1
            for dz in range(-k, k + 1):
                z = cz + dz
                if z >= 0 and z < grid.gz:
                    for dy in range(-k, k + 1):
                        y = cy + dy
                        if y >= 0 and y < grid.gy:
                            step = int(1)
                            if k > 0 and wp.abs(dz) != k and wp.abs(dy) != k:
                                step = 2 * k
                            dx = -k
                            while dx <= k:
                                x = cx + dx
                                if x >= 0 and x < grid.gx:
                                    lo = wp.vec3d(wp.float64(x) * h, wp.float64(y) * h, wp.float64(z) * h)
                                    if ds._box_ok(1, n, hlim, r.pref, r.cen, r.rad, lo, lo + wp.vec3d(h, h, h)) == 1:
                                        r, cnt = _cost_cell(r, cnt, (z * grid.gy + y) * grid.gx + x, ia, ib, ic, a, b,
                                                            c, nh, g, Q, cstart, cpts)
                                dx = dx + step
        k = k + 1
    if done == 0:
        if ds._cover(g, cx, cy, cz, _KF, h, grid.gx, grid.gy, grid.gz) >= r.rho:
            done = 1
    bs = grid.bs
    hb = grid.hb
    bxi = cx / bs
    byi = cy / bs
    bzi = cz / bs
    kmax = wp.max(wp.max(wp.max(bxi, grid.bx - 1 - bxi), wp.max(byi, grid.by - 1 - byi)),
                  wp.max(bzi, grid.bz - 1 - bzi))
    kk = int(0)
    while kk <= kmax and done == 0:
        if kk > 0:
            if ds._cover(g, bxi, byi, bzi, kk - 1, hb, grid.bx, grid.by, grid.bz) >= r.rho:
                done = 1
        if done == 0:
            nring = nring + 1
            for dz in range(-kk, kk + 1):
                bz = bzi + dz
                if bz >= 0 and bz < grid.bz:
                    for dy in range(-kk, kk + 1):
                        by = byi + dy
                        if by >= 0 and by < grid.by:
                            step = int(1)
                            if kk > 0 and wp.abs(dz) != kk and wp.abs(dy) != kk:
                                step = 2 * kk
                            dx = -kk
                            while dx <= kk:
                                bx = bxi + dx
                                if bx >= 0 and bx < grid.bx:
                                    bid = (bz * grid.by + by) * grid.bx + bx
                                    if bcnt[bid] > 0:
                                        if ds._box_ok(1, n, hlim, r.pref, r.cen, r.rad, blo[bid], bhi[bid]) == 1:
                                            for z in range(bz * bs, wp.min(bz * bs + bs, grid.gz)):
                                                for y in range(by * bs, wp.min(by * bs + bs, grid.gy)):
                                                    for x in range(bx * bs, wp.min(bx * bs + bs, grid.gx)):
                                                        inner = (wp.abs(x - cx) <= _KF and wp.abs(y - cy) <= _KF
                                                                 and wp.abs(z - cz) <= _KF)
                                                        if not inner:
                                                            lo = wp.vec3d(wp.float64(x) * h, wp.float64(y) * h,
                                                                          wp.float64(z) * h)
                                                            if ds._box_ok(1, n, hlim, r.pref, r.cen, r.rad, lo,
                                                                          lo + wp.vec3d(h, h, h)) == 1:
                                                                r, cnt = _cost_cell(r, cnt, (z * grid.gy + y) * grid.gx
                                                                                    + x, ia, ib, ic, a, b, c, nh, g,
                                                                                    Q, cstart, cpts)
                                dx = dx + step
        kk = kk + 1
    out[i] = cnt
    rings[i] = nring
    best[i] = r.best


def outward_faces(tets: np.ndarray) -> np.ndarray:
    """[4M,3] faces of positive tets, wound so the tet's fourth vertex is on the negative side (the
    search finds the neighbour across the face, or none on the hull)."""
    t = np.asarray(tets, np.int32)
    # for a positive tet (a,b,c,d): face (a,b,c) has d on its positive side, so (a,c,b) faces outward
    return np.concatenate([t[:, [0, 2, 1]], t[:, [0, 1, 3]], t[:, [1, 2, 3]], t[:, [0, 3, 2]]])


def apex_cost(dl, faces: np.ndarray):
    """Counters [F,4] (cells, points, insphere tests, best updates), rings [F] and apex [F] of the apex
    searches of ``faces`` [F,3] on the :class:`WarpDelaunay` ``dl``."""
    dev = dl.device
    fw = wp.array(np.ascontiguousarray(faces, np.int32), dtype=wp.vec3i, device=dev)
    out = wp.zeros(len(faces), dtype=wp.vec4i, device=dev)
    rings = wp.zeros(len(faces), dtype=wp.int32, device=dev)
    best = wp.zeros(len(faces), dtype=wp.int32, device=dev)
    wp.launch(_k_apex_cost, dim=len(faces), inputs=[fw, dl.Q, dl.cstart, dl.cpts, dl.blo, dl.bhi, dl.bcnt, dl.grid,
                                                    out, rings, best], device=dev)
    return out.numpy(), rings.numpy(), best.numpy()


def stats(name: str, pts: np.ndarray, device: str, occupancy: float, adaptive: bool) -> dict:
    res = dw.triangulate_warp(pts, device=device, occupancy=occupancy, adaptive=adaptive)
    dl = dw.WarpDelaunay(pts, device=device, occupancy=occupancy, adaptive=adaptive)
    c, rg, _ = apex_cost(dl, outward_faces(res.tets))
    rec = {"diag": "delaunay_cost", "dist": name, "n_points": int(len(pts)), "tets": int(len(res.tets)),
           "grid_dims": list(dl.dims), "adaptive": adaptive, "build_ms": round(res.seconds * 1e3, 1),
           "waves": res.info.get("waves")}
    per_cell = np.diff(dl.cstart.numpy()).astype(np.float64)  # points per grid cell
    rec["cell_occupancy_point_weighted"] = round(float((per_cell ** 2).sum() / max(len(pts), 1)), 2)
    for j, key in enumerate(("cells", "points", "insphere", "updates")):
        v = c[:, j].astype(np.float64)
        rec[key] = {"mean": round(float(v.mean()), 1), "p50": float(np.percentile(v, 50)),
                    "p99": float(np.percentile(v, 99)), "p999": float(np.percentile(v, 99.9)), "max": float(v.max()),
                    "total": float(v.sum())}
    rec["rings"] = {"mean": round(float(rg.mean()), 2), "max": int(rg.max())}
    return rec


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--points", type=int, default=100000)
    ap.add_argument("--dist", default="cube,shell", help="comma-separated: cube, ball, shell")
    ap.add_argument("--checkpoint", action="append", default=[], help="an adele checkpoint: its grid points")
    ap.add_argument("--points-file", action="append", default=[],
                    help=".npy / checkpoint points upsampled to --points (bench_delaunay.upsample_points)")
    ap.add_argument("--occupancy", type=float, default=6.0)
    ap.add_argument("--adaptive", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    dev = "cuda:0" if args.device == "cuda" else args.device
    cases = [(d, make_points(args.points, d, args.seed)) for d in args.dist.split(",") if d]
    cases += [(os.path.basename(p), load_points(p)) for p in args.checkpoint]
    cases += [(f"{os.path.basename(p)}@{args.points}", upsample_points(load_points(p), args.points, args.seed))
              for p in args.points_file]
    for name, pts in cases:
        print(json.dumps(stats(name, pts, dev, args.occupancy, args.adaptive)), flush=True)


if __name__ == "__main__":
    main()
