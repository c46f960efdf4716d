"""Where the fixed host cost of a marching-tets fwd+bwd goes (diagnostic, prints text + one JSON line).

On a one-tet grid (no device work): median ms of the forward alone, of ``.backward()`` alone (after a
synchronised forward), and a cProfile of N fwd+bwd calls (top functions by own time), so a host cost
on CUDA that the CPU run does not show can be located.

Usage: python benchmarks/diag/diag_mt_overhead.py --device cuda [--calls 300] [--profile]
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import os
import pstats
import statistics
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".."))

import torch  # noqa: E402

from adele.device import init_warp  # noqa: E402
import importlib  # noqa: E402

mtmod = importlib.import_module("adele.ops.marching_tets")
from adele.ops.marching_tets import TetTopology, marching_tets  # noqa: E402

_INNER = []  # Python-level duration of _MarchingTetsFn.backward (whatever thread autograd runs it on)


def _wrap_backward():
    fn = mtmod._MarchingTetsFn
    orig = fn.backward

    def timed_backward(ctx, *g):
        t0 = time.perf_counter()
        out = orig(ctx, *g)
        _INNER.append((time.perf_counter() - t0) * 1e3)
        return out

    fn.backward = staticmethod(timed_backward)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--calls", type=int, default=300)
    ap.add_argument("--profile", action="store_true",
                    help="also print torch.profiler's op table (self CPU time per op, all threads, incl. the "
                         "autograd device thread that cProfile does not see) of --calls fwd+bwd")
    args = ap.parse_args()
    init_warp()
    dev = torch.device(args.device)

    def sync():
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)

    v = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], device=dev).requires_grad_()
    s = torch.tensor([-0.5, 0.5, 0.6, 0.7], device=dev).requires_grad_()
    topo = TetTopology.build(torch.tensor([[0, 1, 2, 3]], dtype=torch.int32, device=dev), 4)
    for _ in range(10):
        marching_tets(v, topo, s, validate=False).verts.sum().backward()
    sync()
    fwd, bwd, bwd_nograd_acc = [], [], []
    for _ in range(args.calls):
        t0 = time.perf_counter()
        m = marching_tets(v, topo, s, validate=False)
        sync()
        t1 = time.perf_counter()
        loss = m.verts.sum()
        sync()
        t2 = time.perf_counter()
        loss.backward()
        sync()
        t3 = time.perf_counter()
        fwd.append((t1 - t0) * 1e3)
        bwd.append((t3 - t2) * 1e3)
    # backward through torch.autograd.grad (no leaf accumulation)
    for _ in range(args.calls):
        m = marching_tets(v, topo, s, validate=False)
        loss = m.verts.sum()
        sync()
        t2 = time.perf_counter()
        torch.autograd.grad(loss, [v, s])
        sync()
        bwd_nograd_acc.append((time.perf_counter() - t2) * 1e3)
    _wrap_backward()
    _INNER.clear()
    wrapped = []
    for _ in range(args.calls):
        m = marching_tets(v, topo, s, validate=False)
        loss = m.verts.sum()
        sync()
        t2 = time.perf_counter()
        loss.backward()
        sync()
        wrapped.append((time.perf_counter() - t2) * 1e3)
    inner = statistics.median(_INNER) if _INNER else None
    pr = cProfile.Profile()
    pr.enable()
    for _ in range(args.calls):
        marching_tets(v, topo, s, validate=False).verts.sum().backward()
    sync()
    pr.disable()
    buf = io.StringIO()
    pstats.Stats(pr, stream=buf).sort_stats("tottime").print_stats(18)
    print(buf.getvalue())
    if args.profile:
        from torch.profiler import ProfilerActivity, profile

        acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if dev.type == "cuda" else [])
        with profile(activities=acts) as prof:
            for _ in range(args.calls):
                marching_tets(v, topo, s, validate=False).verts.sum().backward()
            sync()
        print(f"torch.profiler, {args.calls} fwd+bwd calls (totals):")
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=25))
    print(json.dumps({"bench": "diag_mt_overhead", "device": args.device,
                      "fwd_ms": round(statistics.median(fwd), 4), "backward_ms": round(statistics.median(bwd), 4),
                      "autograd_grad_ms": round(statistics.median(bwd_nograd_acc), 4),
                      "backward_wrapped_ms": round(statistics.median(wrapped), 4),
                      "backward_python_inner_ms": None if inner is None else round(inner, 4),
                      "inner_calls": len(_INNER)}), flush=True)


if __name__ == "__main__":
    main()
