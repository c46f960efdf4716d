"""Where the time of a Warp hash-grid fwd+bwd goes at small and large batches (diagnostic, JSON lines).

``bench_hashgrid.py`` on an H100 measured 2.1-4.0 ms for a fwd+bwd of only 2^16 points (against
3.9-4.6 ms for 2^20), so a fixed cost of about 2 ms hides in the step. This script separates, per point
count (paper config: 16 levels, F = 2, T = 2^19, resolutions 32..2048, uniform random points):

- ``wall``: the benchmark's step (``table.grad = None; x.grad = None; grid(x).backward(g)``), synchronised;
- ``pipelined`` (``--configs`` rows): ms per step of ``repeat`` steps issued back to back with one
  synchronisation (the host's launch work overlaps the device's, as in a training loop);
- ``device_span``: CUDA events recorded on torch's stream before and after that step (the device timeline
  from the first to the last op, idle gaps included) and ``kernel_sum``: the device time of the step's
  kernels from torch.profiler (no gaps; also for the ``table_only`` and ``fwd`` variants);
- ``host``: process CPU time of the step (all threads: the autograd engine runs CUDA backward nodes on
  its own device thread; on CUDA it includes the synchronisation's spin-wait, so it is near the wall time);
- variants of the step: ``accumulate`` (the table gradient is kept and added to, no new zeroed
  buffer), ``table_only`` (``x`` needs no gradient), ``autograd_grad`` (``torch.autograd.grad`` instead of
  ``.backward()``), ``fwd`` (no-grad forward) and ``raw`` (the forward and backward launch functions called
  directly, no autograd).

With ``--configs "lpt=1;regather=1;..."`` it instead times only the benchmark's step for each Warp kernel
variant (:data:`adele.ops.hashgrid_warp.CONFIG` keys, applied on top of the default; an empty entry
is the default), so variants can be compared by device time (``kernel_sum``) as well as wall time.

Usage: python benchmarks/diag/diag_hashgrid_overhead.py --device cuda [--repeat 30] [--table]
       python benchmarks/diag/diag_hashgrid_overhead.py --device cuda --sizes 1048576 --configs ";lpt=1;lpt=8"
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

from adele.device import device_name, init_warp, resolve_device  # noqa: E402
from adele.ops import hashgrid_warp as hw  # noqa: E402
from adele.ops import tuning  # noqa: E402
from adele.model.hashgrid import HashGrid  # noqa: E402
from benchmarks.bench_hashgrid import _apply_config, _parse_config, _pipelined, make_points, morton_codes  # noqa: E402
from benchmarks.diag.profile_kernels import _sync  # noqa: E402


def _measure(fn, dev, repeat, warmup=3):
    """(wall ms median, wall min, host CPU ms median, device span ms median or None)."""
    for _ in range(warmup):
        fn()
    _sync(dev)
    wall, host, span = [], [], []
    for _ in range(repeat):
        _sync(dev)
        if dev.type == "cuda":
            e0, e1 = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            e0.record()
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        if dev.type == "cuda":
            e1.record()
        _sync(dev)
        wall.append((time.perf_counter() - t0) * 1e3)
        host.append((time.process_time() - c0) * 1e3)
        if dev.type == "cuda":
            span.append(e0.elapsed_time(e1))
    return (round(statistics.median(wall), 4), round(min(wall), 4), round(statistics.median(host), 4),
            round(statistics.median(span), 4) if span else None)


def _kernel_sum(fn, dev, steps=10):
    """Mean over ``steps`` of the summed device time (ms) of the step's kernels and memsets, and the
    per-kernel totals of all steps (name -> ms), from torch.profiler."""
    from torch.profiler import ProfilerActivity, profile

    if dev.type != "cuda":
        return None, {}
    for _ in range(3):
        fn()
    _sync(dev)
    with profile(activities=[ProfilerActivity.CPU, ProfilerActivity.CUDA]) as prof:
        for _ in range(steps):
            fn()
            _sync(dev)
    per_kernel: dict = {}
    total = 0.0
    for ev in prof.key_averages():
        self_dt = getattr(ev, "self_device_time_total", None)
        if self_dt is None:
            self_dt = getattr(ev, "self_cuda_time_total", 0.0)
        # leaf device events (kernels, memsets) have self == total device time and no CPU time
        if self_dt > 0 and getattr(ev, "cpu_time_total", 0.0) == 0:
            per_kernel[ev.key[:60]] = round(self_dt / 1e3, 3)
            total += self_dt / 1e3
    return round(total / steps, 4), per_kernel


def _config_rows(args, step, tdev, name, P):
    """One JSON line per kernel variant of ``args.configs``: wall, device span and kernel sum of ``step``."""
    dev_type = "cuda" if tdev.type == "cuda" else "cpu"
    for text in args.configs.split(";"):
        old = _apply_config(_parse_config(text), dev_type)
        try:
            w, wmin, _, sp = _measure(step, tdev, args.repeat)
            pipe = _pipelined(step, lambda: _sync(tdev), args.repeat)
            ks, per = _kernel_sum(step, tdev)
        finally:
            tuning.HASHGRID[dev_type].update(old)
        print(json.dumps({"bench": "diag_hashgrid_config", "device": name, "points": P,
                          "points_kind": args.points_kind, "log2_T": args.log2_table, "config": text or "default",
                          "wall_ms": w, "wall_min_ms": wmin, "pipelined_ms": pipe, "device_span_ms": sp, "kernel_sum_ms": ks,
                          "kernels_ms_10_steps": per}), flush=True)


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--repeat", type=int, default=30)
    ap.add_argument("--sizes", default="1024,65536,1048576")
    ap.add_argument("--table", action="store_true", help="also print torch.profiler's table for each size")
    ap.add_argument("--configs", default=None,
                    help="';'-separated Warp kernel variants, each as bench_hashgrid.py --config (k=v,k=v): step only")
    ap.add_argument("--points-kind", default="random", choices=["random", "sorted", "coherent"],
                    help="uniform random points, the same in Morton order, or bench_hashgrid.py's offset-sample-like ones")
    ap.add_argument("--sort-cost", action="store_true",
                    help="also time putting the points in Morton order on the device (codes, argsort, gather)")
    ap.add_argument("--log2-table", type=int, default=19,
                    help="log2 of the table size T (19: the paper's; a small T keeps every level in L2)")
    args = ap.parse_args(argv)
    init_warp()
    dev = resolve_device(args.device)
    tdev = dev.torch
    name = device_name(dev)
    grid = HashGrid(16, 2, args.log2_table, 32, 2048, backend="warp").to(tdev)
    gen = torch.Generator().manual_seed(0)
    for P in (int(s) for s in args.sizes.split(",")):
        x0 = make_points(P, args.points_kind, gen).to(tdev)
        g = torch.randn(P, grid.output_dim, generator=gen).to(tdev)
        x = x0.clone().requires_grad_(True)

        def step():
            grid.table.grad = None
            x.grad = None
            grid(x).backward(g)

        def accumulate():
            x.grad = None
            grid(x).backward(g)

        def table_only():
            grid.table.grad = None
            grid(x0).backward(g)

        def autograd_grad():
            torch.autograd.grad(grid(x), [x, grid.table], g)

        def fwd():
            with torch.no_grad():
                grid(x0)

        levels, box = grid._warp_levels(), grid._warp_box()

        def raw():
            out, dydu = hw._launch_fwd(x0, box, grid.table.detach(), levels, need_dydu=True)
            hw._launch_bwd(x0, box, grid.table.detach(), g, levels, dydu, True, True)

        if args.sort_cost:
            def order():
                return x0[torch.argsort(morton_codes(x0))]

            w, wmin, _, sp = _measure(order, tdev, args.repeat)
            ks, per = _kernel_sum(order, tdev)
            print(json.dumps({"bench": "diag_hashgrid_sort", "device": name, "points": P, "wall_ms": w,
                              "wall_min_ms": wmin, "device_span_ms": sp, "kernel_sum_ms": ks}), flush=True)
        if args.configs is not None:
            _config_rows(args, step, tdev, name, P)
            continue
        variants = dict(step=step, accumulate=accumulate, table_only=table_only, autograd_grad=autograd_grad,
                        fwd=fwd, raw=raw)
        for vname, fn in variants.items():
            w, wmin, h, sp = _measure(fn, tdev, args.repeat)
            row = {"bench": "diag_hashgrid_overhead", "device": name, "points": P, "variant": vname,
                   "wall_ms": w, "wall_min_ms": wmin, "host_cpu_ms": h, "device_span_ms": sp}
            if vname in ("step", "table_only", "fwd"):
                ks, per = _kernel_sum(fn, tdev)
                row["kernel_sum_ms"] = ks
                row["kernels_ms_10_steps"] = per
            print(json.dumps(row), flush=True)
        if args.table and tdev.type == "cuda":
            from torch.profiler import ProfilerActivity, profile

            with profile(activities=[ProfilerActivity.CPU, ProfilerActivity.CUDA]) as prof:
                for _ in range(10):
                    step()
                    _sync(tdev)
            print(f"## torch.profiler, 10 steps of {P} points", flush=True)
            print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=22), flush=True)


if __name__ == "__main__":
    main()
