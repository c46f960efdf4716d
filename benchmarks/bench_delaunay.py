"""Benchmark: Warp Delaunay tetrahedralisation (adele.delaunay.warp), full build and repair
after a small move, with scipy (Qhull) on the same points for reference. JSON lines on stdout.

Per point count (``--points``, comma-separated):

* ``op=full``: :func:`triangulate_warp` of uniform points in the unit cube (``--dist cube``) or the
  TetGrid layout (``--dist ball``: uniform in the ball of radius 0.6 plus a 2% random cage shell), warm
  (after a small warm-up build that compiles the kernels), ``--repeat`` times; ``ms`` is the median wall
  time incl. the host-to-device copy of the points and (``download``) the copy of the tets back;
  ``device_ms`` excludes both transfers (input already on the device via ``WarpDelaunay``, tets left there).
  ``stage_ms`` splits setup (snap + grid) / waves or stars / verify (on-device certification) / download.
  ``--method`` waves | stars | auto (waves, stars on failure).
* ``op=repair``: every point moved by ``--move`` x mean spacing (Gaussian per coordinate), or with
  ``--adam-lr LR`` by ``LR x sign(N(0,1))`` per coordinate (an Adam step, positions in the ball layout's
  units); :func:`repair` from the previous result kept on the device (its adjacency reused), timed the
  same way (``--repair-method`` cavity | stars | auto); ``info`` has the cavity size (removed/new tets,
  waves) or ``recomputed`` the stars recomputed; ``changed_tets`` (old vs new tet sets); ``same_as_scipy``
  when scipy ran.
* ``op=scipy``: ``scipy.spatial.Delaunay`` on the same points (skipped above ``--scipy-max`` points).

``--validate`` runs the float64 checker (adele.delaunay.check) on the results (slow at 1M).

Usage::

    python benchmarks/bench_delaunay.py --device cpu --points 20000,50000
    python benchmarks/bench_delaunay.py --device cuda --points 1000000 --scipy-max 0
    python benchmarks/bench_delaunay.py --device cuda --size large     # 250k and 1M, move 0.01 and Adam 1e-4
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from adele.device import cpu_name  # noqa: E402


def device_name(device: str) -> str:
    if device.startswith("cuda"):
        from adele.ops._wp import wp

        return wp.get_device(device).name
    return cpu_name()


def make_points(n: int, dist: str, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    if dist == "cube":
        return rng.random((n, 3))
    if dist == "densified":  # repeated densification near a surface: nested bands, each half as wide
        n_uni = n // 4
        parts = [rng.random((n_uni, 3)) - 0.5]
        widths = [0.2, 0.1, 0.05, 0.025, 0.0125]
        for k, w in enumerate(widths):
            m = (n - n_uni) // len(widths) + (1 if k < (n - n_uni) % len(widths) else 0)
            d = rng.normal(size=(m, 3))
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            parts.append(d * (0.35 + w * (2 * rng.random(m) - 1))[:, None])
        return np.concatenate(parts)
    if dist == "shell":  # a trained grid: most points in a band of width 0.02 around the surface
        n_band = int(0.8 * n)
        d = rng.normal(size=(n_band, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        band = d * (0.35 + 0.02 * rng.random(n_band))[:, None]
        return np.concatenate([band, rng.random((n - n_band, 3)) - 0.5])
    n_cage = max(8, n // 50)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    inner = d[n_cage:] * 0.6 * rng.random(n - n_cage)[:, None] ** (1 / 3)
    cage = d[:n_cage] * 0.6 * (1.05 + 0.03 * rng.random(n_cage))[:, None]
    return np.concatenate([cage, inner]).astype(np.float32).astype(np.float64)


def upsample_points(base: np.ndarray, n: int, seed: int) -> np.ndarray:
    """``n`` points like ``base`` [M,3] refined about n/M times: base points first, then jittered copies
    (Gaussian, 0.3 x each point's nearest-neighbour distance), so the density keeps its structure."""
    from scipy.spatial import cKDTree

    base = np.asarray(base, np.float64)
    if n <= len(base):
        return base[:n].copy()
    rng = np.random.default_rng(seed)
    nn = cKDTree(base).query(base, k=2)[0][:, 1]
    idx = rng.integers(0, len(base), n - len(base))
    extra = base[idx] + rng.normal(size=(len(idx), 3)) * (0.3 * nn[idx])[:, None]
    return np.concatenate([base, extra])


def load_points(path: str) -> np.ndarray:
    """[N,3] points from a .npy file or an adele checkpoint (its grid points)."""
    if path.endswith(".npy"):
        return np.load(path).astype(np.float64)
    from adele.train.checkpoint import read_checkpoint

    return read_checkpoint(path)["grid"]["points"].double().numpy()


def mean_spacing(p: np.ndarray) -> float:
    from scipy.spatial import ConvexHull

    return (ConvexHull(p).volume / len(p)) ** (1.0 / 3.0)


def tet_keys(t) -> tuple[np.ndarray, np.ndarray]:
    """Each tet [M,4] as two int64 keys of its sorted vertex ids (vertex ids < 2^31), for set comparisons
    (``np.unique(..., axis=0)`` and ``np.intersect1d`` on row views took 18 s and 113 s for 6.5M tets on
    the 2-core VM; this is one sort and a lexsort)."""
    a = np.sort(np.asarray(t, dtype=np.int64), axis=1)
    return (a[:, 0] << 32) | a[:, 1], (a[:, 2] << 32) | a[:, 3]


def common_tets(ka, kb) -> int:
    """How many tets two sets of distinct tets (:func:`tet_keys` of each) share: after sorting both together,
    equal neighbours can only be one tet of each set."""
    hi = np.concatenate([ka[0], kb[0]])
    lo = np.concatenate([ka[1], kb[1]])
    o = np.lexsort((lo, hi))
    hi, lo = hi[o], lo[o]
    return int(((hi[1:] == hi[:-1]) & (lo[1:] == lo[:-1])).sum())


def same_tets(a, b) -> bool:
    ka, kb = tet_keys(a), tet_keys(b)
    return len(ka[0]) == len(kb[0]) == common_tets(ka, kb)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu", help="cpu | cuda | cuda:N")
    ap.add_argument("--points", default=None, help="comma-separated point counts")
    ap.add_argument("--size", choices=["small", "large"], default="small",
                    help="default point counts: small = 20k,50k; large = 250k,1M")
    ap.add_argument("--dist", choices=["cube", "ball", "shell", "densified"], default="cube",
                    help="shell: 80%% of the points in a thin band around a sphere; densified: 75%% in nested "
                         "bands of half-width 0.2 .. 0.0125 (like a grid after repeated densification)")
    ap.add_argument("--points-file", default=None,
                    help=".npy or adele checkpoint: its points, upsampled to each --points size (--dist ignored)")
    ap.add_argument("--move", type=float, default=0.01, help="repair: Gaussian move in mean spacings (0: skip)")
    ap.add_argument("--adam-lr", type=float, default=0.0, help="repair: also an Adam-like step lr*sign(N(0,1))")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--occupancy", type=float, default=6.0, help="points per grid cell")
    ap.add_argument("--adaptive", action="store_true", help="size the grid cells by the occupancy points see (default: ADELE_DELAUNAY_ADAPTIVE)")
    ap.add_argument("--method", choices=["auto", "waves", "stars"], default="auto", help="full build method")
    ap.add_argument("--repair-method", choices=["auto", "cavity", "stars"], default="auto")
    ap.add_argument("--no-verify", action="store_true", help="skip the on-device certification")
    ap.add_argument("--scipy-max", type=int, default=300000, help="run scipy only up to this many points")
    ap.add_argument("--validate", action="store_true", help="float64 checker on the results")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    from adele.delaunay import warp as dw
    from adele.ops._wp import wp

    dev = "cuda:0" if args.device == "cuda" else args.device
    sizes = ([int(float(s)) for s in args.points.split(",")] if args.points else
             ([20000, 50000] if args.size == "small" else [250000, 1000000]))
    if args.size == "large" and not args.adam_lr:
        args.adam_lr = 1e-4
    verify = not args.no_verify
    name = device_name(dev)
    base = {"bench": "delaunay", "device": args.device, "device_name": name, "dist": args.dist,
            "occupancy": args.occupancy, "adaptive": bool(args.adaptive or dw._adaptive_default()), "verify": verify,
            "method": args.method, "repair_method": args.repair_method}
    gridkw = {"occupancy": args.occupancy, "adaptive": True if args.adaptive else None}  # None: the environment's

    base_pts = load_points(args.points_file) if args.points_file else None
    if base_pts is not None:
        base["dist"] = "file:" + os.path.basename(args.points_file)

    def make(n, seed):
        return upsample_points(base_pts, n, seed) if base_pts is not None else make_points(n, args.dist, seed)

    def emit(rec):
        print(json.dumps({**base, **rec}), flush=True)

    # warm-up: compiles / loads the kernels
    dw.triangulate_warp(make(2000, 99), device=dev, **gridkw)

    def timed(fn):
        wp.synchronize_device(dev)
        t0 = time.perf_counter()
        out = fn()
        wp.synchronize_device(dev)
        return out, (time.perf_counter() - t0) * 1e3

    for n in sizes:
        p = make(n, args.seed)
        h = mean_spacing(p)
        times, dtimes, res = [], [], None
        for _ in range(args.repeat):
            res, ms = timed(lambda: dw.triangulate_warp(p, device=dev, verify=verify, **gridkw,
                                                        method=args.method))
            times.append(ms)
        p_dev = wp.array(p, dtype=wp.vec3d, device=dev)
        for _ in range(args.repeat):
            _, ms = timed(lambda: dw.triangulate_warp(p_dev, device=dev, verify=verify, **gridkw,
                                                      download=False, method=args.method))
            dtimes.append(ms)
        rec = {"op": "full", "points": n, "tets": int(len(res.tets)), "ms": statistics.median(times),
               "ms_min": min(times), "device_ms": statistics.median(dtimes), "certified": res.certified,
               "info": {k: v for k, v in res.info.items() if k in ("seeds", "waves", "apex_searches", "waves_failed",
                                                                      "grid_dims", "grid_passes")},
               "stage_ms": {k: round(v * 1e3, 2) for k, v in res.stage_seconds.items()},
               "mpoints_per_s": n / statistics.median(times) / 1e3}
        sc = None
        if n <= args.scipy_max:
            from scipy.spatial import Delaunay

            t0 = time.perf_counter()
            sc = Delaunay(p).simplices
            sms = (time.perf_counter() - t0) * 1e3
            rec["same_as_scipy"] = same_tets(sc, res.tets)
            emit({"op": "scipy", "points": n, "tets": int(len(sc)), "ms": sms, "device_name": cpu_name()})
        if args.validate:
            from adele.delaunay.check import check_triangulation

            rec["check"] = check_triangulation(p, res.tets).summary()
        emit(rec)
        moves = []
        if args.move > 0:
            moves.append(("gauss", args.move))
        if args.adam_lr > 0:
            moves.append(("adam", args.adam_lr))
        rng = np.random.default_rng(args.seed + 1)
        prev_dev = dw.triangulate_warp(p_dev, device=dev, verify=True, **gridkw, download=False)
        old_keys = tet_keys(res.tets)
        for kind, amount in moves:
            if kind == "gauss":
                p2 = p + amount * h * rng.normal(size=p.shape)
                move_h = amount
            else:
                p2 = p + amount * np.sign(rng.normal(size=p.shape))
                move_h = amount * np.sqrt(3.0) / h
            p2_dev = wp.array(p2, dtype=wp.vec3d, device=dev)
            times, dtimes = [], []
            for _ in range(args.repeat):
                r, ms = timed(lambda: dw.repair(p2, res.tets, device=dev, verify=verify, **gridkw,
                                                method=args.repair_method))
                times.append(ms)
            for _ in range(args.repeat):
                rd, ms = timed(lambda: dw.repair(p2_dev, prev_dev, device=dev, verify=verify, **gridkw,
                                                 download=False, method=args.repair_method))
                dtimes.append(ms)
            new_keys = tet_keys(r.tets)
            changed = len(old_keys[0]) + len(new_keys[0]) - 2 * common_tets(old_keys, new_keys)
            rec = {"op": "repair", "move": kind, "amount": amount, "move_spacings": move_h, "points": n,
                   "tets": int(len(r.tets)), "ms": statistics.median(times), "ms_min": min(times),
                   "device_ms": statistics.median(dtimes), "repaired": r.repaired, "fallback": r.fallback,
                   "certified": r.certified, "recomputed": r.n_recomputed, "passes": r.passes,
                   "info": {k: v for k, v in r.info.items() if k in ("method", "removed_tets", "new_tets", "waves",
                                                                     "verified_tets", "apex_searches")},
                   "changed_tets": int(changed), "stage_ms": {k: round(v * 1e3, 2) for k, v in r.stage_seconds.items()}}
            if n <= args.scipy_max:
                from scipy.spatial import Delaunay

                rec["same_as_scipy"] = same_tets(Delaunay(p2).simplices, r.tets)
            if args.validate:
                from adele.delaunay.check import check_triangulation

                rec["check"] = check_triangulation(p2, r.tets).summary()
            emit(rec)


if __name__ == "__main__":
    main()
