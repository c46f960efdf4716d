"""Benchmark: Warp marching tets (adele.ops.marching_tets) vs the vectorised torch reference.

Workload (as /work/shared/anchors/marching_tets_h100.md): ``points`` uniform in the ball of radius
0.6 plus the 8 corners of [-1,1]^3, scipy Delaunay; SDF = |x| - 0.4 + 0.01 sin(20 x_0) (``x_0`` the
x coordinate, our reading of "sin(20 x)"); one step = extraction + backward of ``verts.sum()`` to the
grid positions and the SDF (both leaf tensors). The Warp path reuses a :class:`TetTopology` built
once (timed separately, ``topology_ms``); the reference recomputes unique edges every call, as DMTet.
Median (and min) of ``--repeats`` warm steps, synchronised. Prints JSON lines.

The triangulation is cached as ``/tmp/adele_bench_mt_<points>_<seed>.npz`` (1M points take ~1 min
in scipy). Usage::

    python benchmarks/bench_marching_tets.py --device cpu --size large   # 250k points on CPU
    python benchmarks/bench_marching_tets.py --device cuda --size large  # 1M points on CUDA
    python benchmarks/bench_marching_tets.py --points 100000
    python benchmarks/bench_marching_tets.py --device cuda --points 1000000 --backend tetgen --breakdown

``--breakdown`` adds one JSON line per implementation with the forward and the backward of a step
timed separately: on CUDA with ``torch.cuda.Event`` pairs recorded around each (device timeline,
host gaps included, e.g. the forward's wait for its output sizes), and on every device the host time
of each call (``perf_counter``; the forward includes its host sync, the backward is enqueue time).
``--overhead`` adds the fixed per-call cost (a one-tet grid, see :func:`overhead`). ``topology_ms``
is the one-off :class:`TetTopology` build plus its workspace (done once per triangulation).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from adele.ops.marching_tets import TetTopology, marching_tets, orient_tets  # noqa: E402
from adele.ops.reference.marching_tets import marching_tets_ref  # noqa: E402
from benchmarks._timing import sync, timeit  # noqa: E402


def make_grid(points: int, seed: int = 0, backend: str = "scipy"):
    path = f"/tmp/adele_bench_mt_{points}_{seed}_{backend}.npz"
    if os.path.exists(path):
        d = np.load(path)
        return d["pts"], d["tets"], 0.0
    from scipy.spatial import Delaunay

    rng = np.random.default_rng(seed)
    d = rng.normal(size=(points, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    p = d * 0.6 * rng.uniform(size=(points, 1)) ** (1.0 / 3.0)
    corners = np.array([[x, y, z] for x in (-1.0, 1.0) for y in (-1.0, 1.0) for z in (-1.0, 1.0)])
    p = np.concatenate([p, corners]).astype(np.float64)
    t0 = time.perf_counter()
    if backend == "scipy":
        tets = Delaunay(p).simplices.astype(np.int32)
    else:  # same points, tetgen (optional extra): faster on big grids, identical Delaunay tets in general position
        from adele.delaunay import triangulate

        tets = triangulate(p, backend=backend).tets.astype(np.int32)
    dt = time.perf_counter() - t0
    tets = orient_tets(torch.from_numpy(p), torch.from_numpy(tets)).numpy()
    np.savez(path, pts=p, tets=tets)
    return p, tets, dt


def breakdown(fwd, loss_of, device, repeats, warmup=2):
    """Median ms of forward / backward of one step, separately (see module docstring)."""
    cuda = device.type == "cuda"
    rows = []
    for i in range(warmup + repeats):
        sync(device)
        if cuda:
            ev = [torch.cuda.Event(enable_timing=True) for _ in range(3)]
            ev[0].record()
        t0 = time.perf_counter()
        out = fwd()
        t1 = time.perf_counter()
        if cuda:
            ev[1].record()
        loss = loss_of(out)
        t2 = time.perf_counter()
        loss.backward()
        t3 = time.perf_counter()
        if cuda:
            ev[2].record()
        sync(device)
        t4 = time.perf_counter()
        if i >= warmup:
            r = dict(fwd_host_ms=(t1 - t0) * 1e3, bwd_host_ms=(t3 - t2) * 1e3, step_wall_ms=(t4 - t0) * 1e3)
            if cuda:
                r.update(fwd_event_ms=ev[0].elapsed_time(ev[1]), bwd_event_ms=ev[1].elapsed_time(ev[2]))
            rows.append(r)
    return {k: round(statistics.median(r[k] for r in rows), 4) for k in rows[0]}


def overhead(device, repeats):
    """Fixed per-call costs on ``device`` (ms, median of synchronised calls): marching tets on a
    single tet (no work: host side + launch latency + the forward's host read), a trivial custom
    autograd Function and a bare ``.item()`` for comparison."""

    class Trivial(torch.autograd.Function):
        @staticmethod
        def forward(ctx, x):
            return x * 2

        @staticmethod
        def backward(ctx, g):
            return g * 2

    v = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], device=device).requires_grad_()
    s = torch.tensor([-0.5, 0.5, 0.6, 0.7], device=device).requires_grad_()
    topo = TetTopology.build(torch.tensor([[0, 1, 2, 3]], dtype=torch.int32, device=device), 4)
    x = torch.ones(3, device=device, requires_grad=True)
    ready = torch.ones(1, device=device)
    cases = dict(
        mt_fwd=lambda: marching_tets(v, topo, s, validate=False),
        mt_fwd_bwd=lambda: marching_tets(v, topo, s, validate=False).verts.sum().backward(),
        autograd_fn_fwd_bwd=lambda: Trivial.apply(x).sum().backward(),
        item=lambda: ready.item(),
    )
    out = {}
    for name, fn in cases.items():
        out[name + "_ms"] = round(timeit(fn, device, repeats, warmup=5)[0], 4)
    return out


def device_name(device):
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return f"cpu ({platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch threads {torch.get_num_threads()})"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--size", choices=["small", "large"], default="small")
    ap.add_argument("--points", type=int, default=None, help="overrides --size")
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--backend", default="scipy", help="triangulation of the grid: scipy (anchor) | tetgen | auto")
    ap.add_argument("--no-ref", action="store_true", help="skip the torch reference")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    ap.add_argument("--breakdown", action="store_true", help="also time forward and backward separately")
    ap.add_argument("--overhead", action="store_true", help="also time the fixed per-call cost (one-tet grid)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    if args.points is None:
        args.points = 50_000 if args.size == "small" else (1_000_000 if device.type == "cuda" else 250_000)

    p, tets_np, delaunay_s = make_grid(args.points, args.seed, args.backend)
    verts = torch.from_numpy(p).float().to(device)
    tets = torch.from_numpy(tets_np).to(device)
    sdf0 = verts.norm(dim=1) - 0.4 + 0.01 * torch.sin(20.0 * verts[:, 0])
    v_leaf = verts.clone().requires_grad_()
    s_leaf = sdf0.clone().requires_grad_()

    sync(device)
    t0 = time.perf_counter()
    topo = TetTopology.build(tets, verts.shape[0])
    topo._workspace()  # the per-topology scratch / layout, otherwise built by the first call
    sync(device)
    topo_ms = (time.perf_counter() - t0) * 1e3

    out = {}

    def warp_fwd():
        out["m"] = marching_tets(v_leaf, topo, s_leaf, validate=False)

    def warp_step():
        m = marching_tets(v_leaf, topo, s_leaf, validate=False)
        m.verts.sum().backward()
        out["m"] = m

    def ref_fwd():
        out["r"] = marching_tets_ref(v_leaf, tets, s_leaf)

    def ref_step():
        r = marching_tets_ref(v_leaf, tets, s_leaf)
        r[0].sum().backward()
        out["r"] = r

    base = dict(
        bench="marching_tets",
        device=device_name(device),
        points=int(verts.shape[0]),
        tets=int(tets.shape[0]),
        edges=int(topo.num_edges),
        delaunay_s=round(delaunay_s, 2) if delaunay_s else "cached",
        delaunay_backend=args.backend,
    )
    w_fwd, w_fwd_min = timeit(warp_fwd, device, args.repeats, warmup=2)
    w_step, w_step_min = timeit(warp_step, device, args.repeats, warmup=2)
    m = out["m"]
    rec = dict(base, impl="warp", faces=m.num_faces, mesh_verts=m.num_verts, topology_ms=round(topo_ms, 2),
               fwd_ms=round(w_fwd, 3), fwd_bwd_ms=round(w_step, 3),
               fwd_min_ms=round(w_fwd_min, 3), fwd_bwd_min_ms=round(w_step_min, 3),
               mtets_per_s=round(tets.shape[0] / w_step / 1e3, 1))
    print(json.dumps(rec), flush=True)
    if args.breakdown:
        bd = breakdown(lambda: marching_tets(v_leaf, topo, s_leaf, validate=False), lambda m: m.verts.sum(),
                       device, args.repeats)
        print(json.dumps(dict(bench="marching_tets_breakdown", impl="warp", device=base["device"],
                              points=base["points"], **bd)), flush=True)
    if args.overhead:
        print(json.dumps(dict(bench="marching_tets_overhead", device=base["device"], **overhead(device, 200))),
              flush=True)
    if not args.no_ref:
        r_fwd, r_fwd_min = timeit(ref_fwd, device, args.repeats, warmup=2)
        r_step, r_step_min = timeit(ref_step, device, args.repeats, warmup=2)
        r = out["r"]
        assert r[1].shape[0] == m.num_faces, "reference and warp disagree on the face count"
        print(json.dumps(dict(base, impl="torch_ref", faces=int(r[1].shape[0]), fwd_ms=round(r_fwd, 3),
                              fwd_bwd_ms=round(r_step, 3), fwd_min_ms=round(r_fwd_min, 3),
                              fwd_bwd_min_ms=round(r_step_min, 3), mtets_per_s=round(tets.shape[0] / r_step / 1e3, 1))),
              flush=True)
        if args.breakdown:
            bd = breakdown(lambda: marching_tets_ref(v_leaf, tets, s_leaf), lambda r: r[0].sum(), device,
                           args.repeats)
            print(json.dumps(dict(bench="marching_tets_breakdown", impl="torch_ref", device=base["device"],
                                  points=base["points"], **bd)), flush=True)
        print(json.dumps(dict(bench="marching_tets", impl="ratio", device=base["device"], points=base["points"],
                              speedup_fwd_bwd=round(r_step / w_step, 2), speedup_fwd=round(r_fwd / w_fwd, 2),
                              speedup_fwd_bwd_min=round(r_step_min / w_step_min, 2))),
              flush=True)


if __name__ == "__main__":
    main()
