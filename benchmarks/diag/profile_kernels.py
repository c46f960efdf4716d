"""Per-kernel GPU (or CPU) time of the kernel benchmarks' warm steps, from torch.profiler.

Runs one of the kernel benchmark workloads (the same ones as bench_raster / bench_marching_tets /
bench_hashgrid) a few times under ``torch.profiler`` and prints the operator/kernel table sorted by
device time, so the hot spots of a fwd+bwd step can be read without Nsight. Warp kernels launched on
torch's stream show up under their Warp names (``<kernel>_cuda_kernel_forward`` / ``_backward``).

Usage::

    python benchmarks/diag/profile_kernels.py raster --device cuda --subdiv 8 --views 4 --height 1200 --width 1600
    python benchmarks/diag/profile_kernels.py mt --device cuda --points 1000000
    python benchmarks/diag/profile_kernels.py hashgrid --device cuda --points 1048576

Prints the table (text) and one JSON line with the wall-clock median of the profiled steps and the
number of device kernels and host<->device copies per step.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".."))

import torch  # noqa: E402
from torch.profiler import ProfilerActivity, profile  # noqa: E402


def _sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def build_raster(args, device):
    from benchmarks import bench_raster as br
    from adele.ops import antialias_construct_topology_hash

    verts, tri, mvp, col, R = br.make_workload(args.subdiv, args.views, args.height, args.width, device)
    topo = antialias_construct_topology_hash(tri)
    cfg = dict(triangles=int(tri.shape[0]), views=args.views, height=args.height, width=args.width)
    return (lambda: br.step(verts, tri, mvp, col, R, args.height, args.width, topo)), cfg


def build_mt(args, device):
    from benchmarks import bench_marching_tets as bm
    from adele.ops.marching_tets import TetTopology, marching_tets

    p, tets_np, _ = bm.make_grid(args.points, 0, args.backend)
    verts = torch.from_numpy(p).float().to(device)
    tets = torch.from_numpy(tets_np).to(device)
    sdf0 = verts.norm(dim=1) - 0.4 + 0.01 * torch.sin(20.0 * verts[:, 0])
    v_leaf = verts.clone().requires_grad_()
    s_leaf = sdf0.clone().requires_grad_()
    topo = TetTopology.build(tets, verts.shape[0])

    def step():
        m = marching_tets(v_leaf, topo, s_leaf, validate=False)
        m.verts.sum().backward()

    return step, dict(points=int(verts.shape[0]), tets=int(tets.shape[0]))


def build_hashgrid(args, device):
    from adele.model.hashgrid import HashGrid

    grid = HashGrid(16, 2, 19, 32, 2048).to(device)
    grid.set_backend(args.backend)
    gen = torch.Generator().manual_seed(0)
    x = ((torch.rand(args.points, 3, generator=gen) * 2 - 1) * 0.6).to(device).requires_grad_(True)
    g = torch.randn(args.points, grid.output_dim, generator=gen).to(device)

    def step():
        grid.table.grad = None
        x.grad = None
        grid(x).backward(g)

    return step, dict(points=args.points, backend=args.backend)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("workload", choices=["raster", "mt", "hashgrid"])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--subdiv", type=int, default=8)
    ap.add_argument("--views", type=int, default=4)
    ap.add_argument("--height", type=int, default=1200)
    ap.add_argument("--width", type=int, default=1600)
    ap.add_argument("--points", type=int, default=None)
    ap.add_argument("--backend", default=None, help="mt: scipy|tetgen triangulation; hashgrid: torch|warp")
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--rows", type=int, default=30)
    ap.add_argument("--trace", default=None, help="write a chrome trace here")
    args = ap.parse_args()
    device = torch.device(args.device)
    from adele.device import init_warp

    init_warp()
    if args.workload == "raster":
        fn, cfg = build_raster(args, device)
    elif args.workload == "mt":
        args.points = args.points or 1_000_000
        args.backend = args.backend or "tetgen"
        fn, cfg = build_mt(args, device)
    else:
        args.points = args.points or (1 << 20)
        args.backend = args.backend or "warp"
        fn, cfg = build_hashgrid(args, device)
    for _ in range(3):
        fn()
    _sync(device)
    acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.type == "cuda" else [])
    times = []
    with profile(activities=acts) as prof:
        for _ in range(args.steps):
            t0 = time.perf_counter()
            fn()
            _sync(device)
            times.append((time.perf_counter() - t0) * 1e3)
    key = "self_cuda_time_total" if device.type == "cuda" else "self_cpu_time_total"
    print(prof.key_averages().table(sort_by=key, row_limit=args.rows), flush=True)
    kernels = copies = 0
    for ev in prof.events():
        dt = getattr(ev, "device_type", None)
        if device.type == "cuda" and dt is not None and "CUDA" in str(dt):
            kernels += 1
        if "memcpy" in ev.name.lower() or "Memcpy" in ev.name:
            copies += 1
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"
    print(json.dumps({"bench": "profile_kernels", "workload": args.workload, "config": cfg, "device": name,
                      "ms_median": round(statistics.median(times), 3),
                      "device_events_per_step": round(kernels / args.steps, 1),
                      "memcpy_events_per_step": round(copies / args.steps, 1)}), flush=True)
    if args.trace:
        prof.export_chrome_trace(args.trace)


if __name__ == "__main__":
    main()
