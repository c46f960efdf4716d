"""Benchmark: Delaunay triangulation back ends and TetGrid densify / prune (adele.model.tetgrid).

Two parts, each printing JSON lines (config, device name, ms, throughput):

* ``triangulate``: :func:`adele.delaunay.triangulate` (front end incl. validation, near-duplicate
  check, orientation fix) on ``--sizes`` points uniform in the ball of radius 0.6 (float32) plus a
  2k-point cage, for every back end in ``--backends``. Each (size, back end) runs in a fresh
  subprocess (``--no-isolate`` to disable) after a small warm-up triangulation, so ``peak_rss_mb`` is
  that run's peak resident memory. ``backend_ms`` is the time inside scipy/tetgen alone.
* ``densify_prune``: a TetGrid of ``--grid-points`` free points (built with ``--grid-backend``), random
  gradient EMA, an AdamW state (one step), then ``densify(0.5, max_points=...)`` (sampling + insertion
  + optimiser remap, without re-triangulation), the re-triangulation, ``mark_visible`` of the tets
  crossing a sphere SDF, ``prune()`` (again without re-triangulation) and its re-triangulation, then
  :func:`adele.model.tetmesh.canonical_tets` of the grid's tets (what each rebuild adds on its device).
  The triangulation runs on the CPU; with ``--device cuda`` the grid tensors live on the GPU
  (timings synchronised).

* ``--repair`` (only this part then): two identical TetGrids of ``--grid-points`` free points with
  ``backend="warp"``, one with ``repair=True``; every repetition moves the free points of both by the same
  Adam-like step (``--repair-lr`` x sign(N(0,1)) per coordinate, ``--repair-steps`` steps, then
  ``clamp_``) and times ``rebuild()`` of each: the incremental repair (chained on the previous result) vs
  the full warp triangulation. ``same_tets`` compares the two tet sets (order-free 64-bit hash);
  ``path`` is the repair grid's ``last_rebuild_path``. The Warp device is ``ADELE_WARP_DELAUNAY_DEVICE``
  (default cuda:0 when present, else the serial Warp CPU path); with ``--device cuda`` the grid lives on
  the GPU and the repair keeps points and tets there.

``ms`` is wall time, ``cpu_ms`` the process CPU time (more stable on a shared machine; torch may use
several threads for densify/prune, so there cpu_ms can exceed ms).

Usage::

    python benchmarks/bench_tetgrid.py --part triangulate --sizes 50000,250000
    python benchmarks/bench_tetgrid.py --part triangulate --sizes 1000000 --backends tetgen
    python benchmarks/bench_tetgrid.py --part densify_prune --grid-points 1000000 --device cpu
    python benchmarks/bench_tetgrid.py --size small   # 50k triangulation + 50k densify/prune
    python benchmarks/bench_tetgrid.py --size large   # 50k/250k/1M triangulation + 1M densify/prune
    python benchmarks/bench_tetgrid.py --repair --grid-points 20000 --device cpu
    python benchmarks/bench_tetgrid.py --repair --grid-points 1000000 --device cuda
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import resource
import subprocess
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from adele.device import cpu_name  # noqa: E402


def device_name(device: str) -> str:
    import torch

    if device.startswith("cuda"):
        return torch.cuda.get_device_name(torch.device(device))
    return cpu_name()


def ball(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return d * 0.6 * rng.random(n)[:, None] ** (1 / 3)


def run_triangulate_one(n: int, backend: str, seed: int) -> dict:
    from adele.delaunay import triangulate
    from adele.model.tetgrid import _fibonacci_sphere

    triangulate(ball(2000, seed + 1).astype(np.float32), backend)  # warm-up (imports, probe)
    cage = _fibonacci_sphere(2000) * 0.66 * (1 + 0.05 * np.random.default_rng(seed).random(2000))[:, None]
    pts = np.concatenate([cage, ball(n, seed)]).astype(np.float32)
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0, c0 = time.perf_counter(), time.process_time()
    tri = triangulate(pts, backend)
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return {
        "bench": "triangulate", "backend": backend, "points": int(len(pts)), "tets": int(len(tri.tets)),
        "ms": dt * 1e3, "cpu_ms": cpu * 1e3, "backend_ms": tri.backend_seconds * 1e3,
        "stage_ms": {k: round(v * 1e3, 1) for k, v in tri.stage_seconds.items()},
        "points_per_s": len(pts) / dt, "unused": int(len(tri.unused)), "jittered": int(len(tri.jittered)),
        "peak_rss_mb": rss1 / 1024.0, "rss_growth_mb": (rss1 - rss0) / 1024.0,
        "device": cpu_name(), "threads": "1 (back ends are single threaded)",
    }


def part_triangulate(args) -> None:
    from adele.delaunay import available_backends, tetgen_status

    backends = args.backends.split(",") if args.backends else available_backends()
    for b in backends:
        if b == "tetgen" and not tetgen_status()["usable"]:
            print(json.dumps({"bench": "triangulate", "backend": "tetgen", "skipped": tetgen_status()["reason"]}))
            backends = [x for x in backends if x != "tetgen"]
    for n in [int(s) for s in args.sizes.split(",") if s]:
        for b in backends:
            if args.isolate:
                cmd = [sys.executable, os.path.abspath(__file__), "--_one", f"{n},{b},{args.seed}"]
                out = subprocess.run(cmd, capture_output=True, text=True)
                lines = [ln for ln in out.stdout.splitlines() if ln.startswith("{")]
                if out.returncode != 0 or not lines:
                    print(json.dumps({"bench": "triangulate", "backend": b, "points": n, "error":
                                      out.stderr.strip()[-500:], "rc": out.returncode}), flush=True)
                    continue
                print(lines[-1], flush=True)
            else:
                print(json.dumps(run_triangulate_one(n, b, args.seed)), flush=True)


def part_densify_prune(args) -> None:
    import torch

    from adele.model.tetgrid import TetGrid
    from adele.strategy import refine

    dev = torch.device(args.device)

    def sync():
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)

    n = args.grid_points
    t0 = time.perf_counter()
    g = TetGrid(n, backend=args.grid_backend, device=dev, seed=args.seed)
    sync()
    build = time.perf_counter() - t0
    base = {"bench": "densify_prune", "device": device_name(args.device), "grid_backend": args.grid_backend,
            "free_points": n, "n_cage": g.n_cage}
    print(json.dumps({**base, "stage": "init+triangulate", "points": g.num_points, "tets": g.num_tets,
                      "ms": build * 1e3}), flush=True)
    opt = torch.optim.AdamW(g.param_groups(lr=1e-4), betas=(0.9, 0.99))
    g.attach_optimizer(opt)
    gen = torch.Generator(device=dev).manual_seed(0)
    g.points.grad = torch.randn(g.points.shape, generator=gen, device=dev)
    refine.accumulate_grad_stats(g)
    opt.step()
    opt.zero_grad()

    n0, m0 = g.num_points, g.num_tets
    max_points = args.max_points or int(n0 * 1.5)
    sync()
    t0 = time.perf_counter()
    c0 = time.process_time()
    upd = refine.densify(g, 0.5, max_points=max_points, rebuild=False)
    sync()
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    print(json.dumps({**base, "stage": "densify", "points_before": n0, "tets_before": m0, "inserted": upd.n_inserted,
                      "ms": dt * 1e3, "cpu_ms": cpu * 1e3, "inserted_per_s": upd.n_inserted / dt}), flush=True)
    t0 = time.perf_counter()
    g.rebuild()
    sync()
    dt = time.perf_counter() - t0
    print(json.dumps({**base, "stage": "rebuild_after_densify", "points": g.num_points, "tets": g.num_tets,
                      "ms": dt * 1e3}), flush=True)

    # visibility: tets crossing the sphere |x| = 0.4 (what marching tets would emit faces for)
    t0 = time.perf_counter()
    sdf = g.points.detach().norm(dim=1) - 0.4
    inside = (sdf < 0)[g.tets.long()]
    crossing = torch.nonzero(inside.any(1) & ~inside.all(1)).squeeze(1)
    refine.mark_visible(g, crossing)
    sync()
    dt_mark = time.perf_counter() - t0
    n1 = g.num_points
    t0, c0 = time.perf_counter(), time.process_time()
    upd = refine.prune(g, rebuild=False)
    sync()
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    print(json.dumps({**base, "stage": "prune", "points_before": n1, "visible_tets": int(crossing.numel()),
                      "removed": upd.n_removed, "ms": dt * 1e3, "cpu_ms": cpu * 1e3,
                      "mark_visible_ms": dt_mark * 1e3}), flush=True)
    t0 = time.perf_counter()
    g.rebuild()
    sync()
    dt = time.perf_counter() - t0
    print(json.dumps({**base, "stage": "rebuild_after_prune", "points": g.num_points, "tets": g.num_tets,
                      "ms": dt * 1e3}), flush=True)

    # what every rebuild adds on the grid's device: the tets into canonical form (best of 3, after a warm-up)
    from adele.model.tetmesh import canonical_tets

    tets = g.tets.flip(0).contiguous()  # another order of the same tets
    canonical_tets(tets)
    times = []
    for _ in range(3):
        sync()
        t0 = time.perf_counter()
        out = canonical_tets(tets)
        sync()
        times.append(time.perf_counter() - t0)
    assert torch.equal(out, g.tets)
    print(json.dumps({**base, "stage": "canonical_tets", "tets": g.num_tets, "ms": min(times) * 1e3}), flush=True)


def _tet_hash(tets):
    """Order-free 64-bit fingerprint of a tet set (int [M,4] torch): sorted rows mixed, then sorted."""
    import torch

    t = torch.sort(tets.long(), 1).values
    h = torch.zeros(len(t), dtype=torch.int64, device=t.device)
    for k, m in enumerate((0x9E3779B97F4A7C15, 0xC2B2AE3D27D4EB4F, 0x165667B19E3779F9, 0x27D4EB2F165667C5)):
        h = (h ^ t[:, k]) * (m - (1 << 64) if m >= 1 << 63 else m)  # wraps (two's complement)
        h = h ^ (h >> 29)
    return torch.sort(h).values


def part_repair(args) -> None:
    import torch

    from adele.delaunay import frontend as dlm
    from adele.model.tetgrid import TetGrid

    dev = torch.device(args.device)

    def sync():
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
        try:
            from adele.ops._wp import wp

            wp.synchronize()
        except Exception:  # pragma: no cover
            pass

    n = args.grid_points
    wdev = dlm._warp_device()
    t0 = time.perf_counter()
    grids = {"repair": TetGrid(n, backend="warp", repair=True, device=dev, seed=args.seed),
             "full": TetGrid(n, backend="warp", repair=False, device=dev, seed=args.seed)}
    sync()
    base = {"bench": "tetgrid_repair", "device": device_name(args.device), "warp_device": wdev, "free_points": n,
            "points": grids["repair"].num_points, "n_cage": grids["repair"].n_cage, "repair_lr": args.repair_lr,
            "repair_steps": args.repair_steps}
    print(json.dumps({**base, "stage": "init(2 grids)", "tets": grids["repair"].num_tets,
                      "ms": (time.perf_counter() - t0) * 1e3}), flush=True)
    gen = torch.Generator(device="cpu").manual_seed(args.seed + 1)
    for rep in range(args.warmup + args.repeats):
        step = torch.zeros(grids["repair"].num_free, 3)
        for _ in range(args.repair_steps):
            step += args.repair_lr * torch.sign(torch.randn(step.shape, generator=gen))
        rec = {**base, "rep": rep - args.warmup if rep >= args.warmup else "warmup"}
        for name, g in grids.items():
            with torch.no_grad():
                g.points[g.n_cage:] += step.to(dev)
            g.clamp_()
            sync()
            t0, c0 = time.perf_counter(), time.process_time()
            tri = g.rebuild()
            sync()
            rec[f"{name}_ms"] = (time.perf_counter() - t0) * 1e3
            rec[f"{name}_cpu_ms"] = (time.process_time() - c0) * 1e3
            rec[f"{name}_path"] = g.last_rebuild_path
            rec[f"{name}_tets"] = g.num_tets
            if name == "repair":
                rec["repaired"] = bool(tri.repaired)
                rec["repair_stage_ms"] = {k: round(v * 1e3, 2) for k, v in tri.stage_seconds.items()
                                          if isinstance(v, float)}
        rec["same_tets"] = bool(torch.equal(_tet_hash(grids["repair"].tets), _tet_hash(grids["full"].tets)))
        rec["speedup"] = rec["full_ms"] / rec["repair_ms"]
        print(json.dumps(rec), flush=True)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--part", choices=["triangulate", "densify_prune", "all"], default="all")
    ap.add_argument("--size", choices=["small", "large"], default=None,
                    help="small: 50k triangulation + 50k densify/prune; large: 50k/250k/1M + 1M")
    ap.add_argument("--sizes", default="50000,250000", help="comma separated point counts for 'triangulate'")
    ap.add_argument("--backends", default=None, help="comma separated (default: all usable)")
    ap.add_argument("--grid-points", type=int, default=250_000, help="free points of the densify/prune grid")
    ap.add_argument("--grid-backend", default="auto", help="back end used to build the densify/prune grid")
    ap.add_argument("--max-points", type=int, default=None, help="densify cap (default 1.5 x grid points)")
    ap.add_argument("--device", default="cpu", help="cpu | cuda | cuda:N (grid tensors for densify/prune)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-isolate", dest="isolate", action="store_false",
                    help="run triangulations in this process (no per-run peak memory)")
    ap.add_argument("--repair", action="store_true",
                    help="only the TetGrid rebuild benchmark: warp repair vs full warp triangulation after a move")
    ap.add_argument("--repair-lr", type=float, default=1e-4, help="--repair: Adam-like step size per coordinate")
    ap.add_argument("--repair-steps", type=int, default=10, help="--repair: steps between two rebuilds")
    ap.add_argument("--repeats", type=int, default=3, help="--repair: timed repetitions")
    ap.add_argument("--warmup", type=int, default=1, help="--repair: untimed repetitions first")
    ap.add_argument("--verbose", action="store_true", help="show adele.tetgrid log lines")
    ap.add_argument("--_one", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, stream=sys.stderr)
    if args._one:
        n, b, seed = args._one.split(",")
        print(json.dumps(run_triangulate_one(int(n), b, int(seed))), flush=True)
        return
    if args.size == "small":
        args.sizes, args.grid_points = "50000", 50_000
    elif args.size == "large":
        args.sizes, args.grid_points = "50000,250000,1000000", 1_000_000
    if args.repair:
        part_repair(args)
        return
    if args.part in ("triangulate", "all"):
        part_triangulate(args)
    if args.part in ("densify_prune", "all"):
        part_densify_prune(args)


if __name__ == "__main__":
    main()
