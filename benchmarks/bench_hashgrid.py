"""Benchmark the hash grid encoding: forward and forward+backward for both back ends.

Prints one JSON line per (backend, size): config, device name, warm timings in ms (median and min
over ``--repeat`` runs, synchronised), throughput and peak memory. On CPU also the median process
CPU time (all threads; ``*_cpu_time_ms``), which tells contention on a shared machine apart. Warp's
CPU launches use one core; the torch back end uses ``--threads`` (default: torch's choice).

- fwd: ``features = grid(x)`` under ``torch.no_grad()``.
- fwd_bwd: forward + ``features.backward(g)`` with gradients for the table and for x, each step
  synchronised (``fwd_bwd_ms``: latency, the host's launch work included), and ``fwd_bwd_pipelined_ms``:
  ``--repeat`` steps issued back to back with one synchronisation at the end (throughput, the host's
  work overlapping the device's as in a training loop; median of 3 such runs).
- (``--double``) eikonal-style double backward: ``grad = autograd.grad(sum(feat @ w), x,
  create_graph=True)`` then ``((|grad|-1)^2).mean().backward()``.

Peak memory: CUDA ``torch.cuda.max_memory_allocated`` minus the memory held before the run; CPU:
measured in a fresh subprocess per configuration (so earlier runs' cached allocations do not hide
it): peak resident set size during one call minus the RSS before it (Linux VmHWM, reset through
``/proc/self/clear_refs``), after a tiny warm-up call (kernel load). It includes the table gradient
(56 MB for the paper config).

``--count`` prints, per configuration, one JSON line with what one fwd+bwd step issues: Warp launches
(by kernel name) and torch operator calls (every aten op that reaches the dispatcher, incl. the
autograd backward; ``torch_compute_ops`` leaves out views/metadata ops such as view/reshape/permute/
detach, ``torch_alloc_ops`` counts empty/zeros allocations).

Warp kernel variants (:data:`adele.ops.hashgrid_warp.CONFIG`: levels per thread ``lpt``, vector
row accesses ``vec``, paired reductions ``pair``, register cap ``maxreg``, ``block_dim``): ``--config
lpt=2,pair=0`` selects one for the whole run on the benchmarked device type (the ``ADELE_HASHGRID_*``
environment variables do the same); ``--sweep`` times the Warp back end for a list of variants, one factor at a time from the
default, one JSON line each (``hashgrid_sweep``), with a check against the default variant
(features bit-identical, gradients within 1e-5 of the largest entry: ``agrees``; float32 table-gradient sums
in another order differ by more than 1e-6 on coherent points -- 2^18 of them: 1.4e-5 of the largest entry
from the float64 sums, 2e-6 between the CPU's two back ends -- so the H100 sweep of the sixth round, run
with a 1e-6 bound, reported ``false`` for every coherent variant that changes the summation order).

``--points-kind coherent`` times points shaped like the trainer's offset samples instead of uniform
random ones: the visible hemisphere of a sphere of radius 0.35 sampled on a square pixel grid
(row-major, inside its silhouette), 3 samples per pixel 1e-3 apart along the view axis, pixel-major.
Neighbouring samples then share hash-grid cells, which is where the table-gradient atomics contend
(``agg`` in the kernel config aggregates them per warp).

Usage::

    python benchmarks/bench_hashgrid.py --device cpu --size small
    python benchmarks/bench_hashgrid.py --device cuda --size large --backend both
    python benchmarks/bench_hashgrid.py --device cuda --size large --backend warp --sweep --no-mem
    python benchmarks/bench_hashgrid.py --device cuda --size large --backend warp --points-kind coherent --sweep \
        --variants ";agg=0;regather=1;agg=0,regather=1" --no-mem
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import torch  # noqa: E402

from adele.device import device_name, resolve_device  # noqa: E402
from adele.model.hashgrid import HashGrid  # noqa: E402

SIZES = {"small": [1 << 16], "large": [1 << 20], "both": [1 << 16, 1 << 20]}

SWEEP = [dict(), dict(lpt=1), dict(lpt=2), dict(lpt=8), dict(lpt=16), dict(vec=0), dict(pair=0), dict(pair=3),
         dict(block_dim=128), dict(block_dim=512), dict(lpt=2, pair=3), dict(lpt=8, block_dim=128),
         dict(regather=1), dict(regather=1, lpt=2), dict(regather=1, lpt=8), dict(agg=0), dict(agg=0, regather=1)]


def morton_codes(x: torch.Tensor, lo: float = -0.6, hi: float = 0.6, bits: int = 10) -> torch.Tensor:
    """int64 [P] Morton (Z-order) codes of points ``x`` [P,3] in the box [lo, hi]^3 on a 2^bits grid
    per axis (bits <= 10: 30-bit codes; x in bit 0, y in bit 1, z in bit 2 of each triple)."""
    q = ((x - lo) / (hi - lo) * (1 << bits)).long().clamp_(0, (1 << bits) - 1)

    def spread(v):  # bit k of v -> bit 3k
        v = (v | (v << 16)) & 0x030000FF
        v = (v | (v << 8)) & 0x0300F00F
        v = (v | (v << 4)) & 0x030C30C3
        return (v | (v << 2)) & 0x09249249

    return spread(q[:, 0]) | (spread(q[:, 1]) << 1) | (spread(q[:, 2]) << 2)


def make_points(P: int, kind: str, gen: torch.Generator) -> torch.Tensor:
    """float32 [P,3] benchmark points in the [-0.6, 0.6]^3 box: ``random`` (uniform), ``sorted`` (the
    same uniform points in Morton order: neighbours in a warp share coarse cells) or ``coherent``
    (offset-sample-like, see the module doc)."""
    if kind in ("random", "sorted"):
        x = (torch.rand(P, 3, generator=gen) * 2 - 1) * 0.6
        return x if kind == "random" else x[torch.argsort(morton_codes(x))].contiguous()
    if kind != "coherent":
        raise SystemExit(f"--points-kind: expected random, sorted or coherent, got {kind!r}")
    n_pix, r = -(-P // 3), 0.35
    side = int((n_pix * 4 / 3.14159) ** 0.5) + 2
    while True:
        t = (torch.arange(side, dtype=torch.float64) + 0.5) / side * 2 * r - r
        yy, xx = torch.meshgrid(t, t, indexing="ij")  # row-major pixels
        inside = xx ** 2 + yy ** 2 < r * r
        if int(inside.sum()) >= n_pix:
            break
        side += 1
    xy = torch.stack([xx[inside], yy[inside]], 1)[:n_pix]
    z = -(r * r - (xy ** 2).sum(1)).clamp_min(0).sqrt()
    surf = torch.cat([xy, z[:, None]], 1)
    off = torch.tensor([-1e-3, 0.0, 1e-3], dtype=torch.float64)
    pts = surf[:, None, :] + off[None, :, None] * torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    return pts.reshape(-1, 3)[:P].float().contiguous()


def _parse_config(text):
    out = {}
    for item in filter(None, (t.strip() for t in (text or "").split(","))):
        k, _, v = item.partition("=")
        out[k.strip()] = int(v)
    return out


def _apply_config(cfg, dev_type):
    """Set the Warp kernel variant of device type ``dev_type`` ("cpu" / "cuda"); returns the
    previous values (for restoring)."""
    from adele.ops import tuning

    conf = tuning.HASHGRID[dev_type]
    old = dict(conf)
    for k, v in cfg.items():
        if k not in conf:
            raise SystemExit(f"--config: unknown key {k!r} (one of {sorted(conf)})")
        conf[k] = bool(v) if k == "vec" else int(v)
    return old


def _warp_config(dev_type):
    from adele.ops import tuning

    return {k: (int(v) if isinstance(v, bool) else v) for k, v in tuning.HASHGRID[dev_type].items()}


def _sync(dev):
    if dev.is_cuda:
        torch.cuda.synchronize(dev.torch)
    from adele.ops._wp import wp

    if dev.is_cuda:
        wp.synchronize_device(dev.warp)


def _rss_kb(field="VmRSS"):
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith(field + ":"):
                    return int(line.split()[1])
    except OSError:
        pass
    return None


def _reset_peak_cpu():
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def _time(fn, dev, repeat, warmup):
    for _ in range(warmup):
        fn()
    _sync(dev)
    ts, cs = [], []
    for _ in range(repeat):
        _sync(dev)
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        _sync(dev)
        ts.append((time.perf_counter() - t0) * 1e3)
        cs.append((time.process_time() - c0) * 1e3)
    return statistics.median(ts), min(ts), statistics.median(cs)


def _pipelined(fn, sync, repeat, warmup=3):
    """Median over 3 runs of the ms per step of ``repeat`` calls of ``fn`` issued back to back, with one
    ``sync()`` at the end (the host queues the next step while the device runs the last one, as in training)."""
    for _ in range(warmup):
        fn()
    runs = []
    for _ in range(3):
        sync()
        t0 = time.perf_counter()
        for _ in range(repeat):
            fn()
        sync()
        runs.append((time.perf_counter() - t0) * 1e3 / repeat)
    return round(statistics.median(runs), 4)


def _peak_mem_mb(fn, dev):
    """Peak extra memory (MB) of one call of fn."""
    _sync(dev)
    if dev.is_cuda:
        torch.cuda.empty_cache()
        base = torch.cuda.memory_allocated(dev.torch)
        torch.cuda.reset_peak_memory_stats(dev.torch)
        fn()
        _sync(dev)
        return (torch.cuda.max_memory_allocated(dev.torch) - base) / 2**20
    base = _rss_kb()
    if base is None or not _reset_peak_cpu():
        return None
    fn()
    peak = _rss_kb("VmHWM")
    return max(peak - base, 0) / 1024.0


_VIEW_OPS = {"view", "_unsafe_view", "reshape", "permute", "t", "transpose", "detach", "alias", "as_strided",
             "expand", "unsqueeze", "squeeze", "select", "slice", "split", "unbind", "lift_fresh", "_to_copy_noop",
             "is_same_size", "view_as_real", "view_as_complex", "contiguous", "_reshape_alias", "unfold"}


def _count_step(fn):
    """(warp launches by kernel name, all aten ops, compute ops, allocation ops) of one call of fn."""
    from torch.utils._python_dispatch import TorchDispatchMode

    from adele.ops._wp import wp

    launches = {}
    ops = []

    class _Count(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            ops.append(func.overloadpacket.__name__)
            return func(*args, **(kwargs or {}))

    real_launch = wp.launch

    def counting_launch(kernel, *a, **k):
        name = getattr(kernel, "key", str(kernel)).split(".")[-1]
        launches[name] = launches.get(name, 0) + 1
        return real_launch(kernel, *a, **k)

    wp.launch = counting_launch
    try:
        with _Count():
            fn()
    finally:
        wp.launch = real_launch
    compute = [o for o in ops if o not in _VIEW_OPS]
    alloc = [o for o in ops if o in ("empty", "zeros", "zeros_like", "empty_like", "new_zeros", "new_empty",
                                     "empty_strided", "full", "ones")]
    return launches, ops, compute, alloc


def _config_args(args):
    return ["--levels", str(args.levels), "--features", str(args.features),
            "--log2-hashmap-size", str(args.log2_hashmap_size), "--base-resolution", str(args.base_resolution),
            "--max-resolution", str(args.max_resolution)] + (["--threads", str(args.threads)] if args.threads else []) \
        + (["--config", args.config] if args.config else [])


def _mem_subprocess(args, backend, P, kind):
    import subprocess

    cmd = [sys.executable, os.path.abspath(__file__), "--device", "cpu", "--backend", backend, "--points", str(P),
           "--_mem-probe", kind] + _config_args(args)
    r = subprocess.run(cmd, capture_output=True, text=True)
    for line in r.stdout.splitlines()[::-1]:
        if line.startswith("{"):
            return json.loads(line).get("peak_mem_mb")
    print(f"memory probe failed: {r.stderr[-2000:]}", file=sys.stderr)
    return None


def _mem_probe(args):
    """Child process: one warm-up call on 64 points, then peak RSS growth of one call."""
    import gc

    _apply_config(_parse_config(args.config), "cpu")
    if args.threads:
        torch.set_num_threads(args.threads)
    grid = HashGrid(args.levels, args.features, args.log2_hashmap_size, args.base_resolution,
                    args.max_resolution, backend=args.backend)
    gen = torch.Generator().manual_seed(0)
    P = args.points
    w = torch.randn(grid.output_dim, generator=gen)

    def call(n):
        x = ((torch.rand(n, 3, generator=gen) * 2 - 1) * 0.6).requires_grad_(True)
        grid.table.grad = None
        if args.mem_probe == "double_bwd":
            (gr,) = torch.autograd.grad((grid(x) @ w).sum(), x, create_graph=True)
            ((gr.norm(dim=-1) - 1) ** 2).mean().backward()
        else:
            grid(x).backward(torch.ones(n, grid.output_dim))

    call(64)
    grid.table.grad = None
    gc.collect()
    base = _rss_kb()
    ok = _reset_peak_cpu()
    call(P)
    peak = _rss_kb("VmHWM")
    mem = (peak - base) / 1024.0 if (ok and base is not None and peak is not None) else None
    print(json.dumps({"peak_mem_mb": mem}))


def _steps(grid, x0, g):
    """The timed steps on points ``x0`` [P,3] with upstream gradient ``g`` [P, L*F]: returns the leaf ``x``
    (a requires-grad copy of ``x0``), ``fwd`` (no-grad forward of ``x0``) and ``fwd_bwd`` (forward +
    backward to the table and ``x``)."""
    x = x0.clone().requires_grad_(True)

    def fwd():
        with torch.no_grad():
            grid(x0)

    def fwd_bwd():
        grid.table.grad = None
        x.grad = None
        grid(x).backward(g)

    return x, fwd, fwd_bwd


def _sweep(args, grid, dev, name, sizes, dev_type):
    """Warp back end, one JSON line per kernel variant in SWEEP (applied on top of the current CONFIG)."""
    grid.set_backend("warp")
    gen = torch.Generator(device="cpu").manual_seed(1)
    for P in sizes:
        x0 = make_points(P, args.points_kind, gen).to(dev.torch)
        g = torch.randn(P, grid.output_dim, generator=gen).to(dev.torch)
        x, fwd, fwd_bwd = _steps(grid, x0, g)

        def outputs():
            fwd_bwd()
            with torch.no_grad():
                return grid(x0), grid.table.grad.clone(), x.grad.clone()

        ref = None
        for var in ([_parse_config(v) for v in args.variants.split(";")] if args.variants else SWEEP):
            old = _apply_config(var, dev_type)
            try:
                got = outputs()
                if ref is None:
                    ref = got
                agrees = bool(torch.equal(got[0], ref[0])) and all(
                    float((a - b).abs().max()) <= 1e-5 * max(1.0, float(b.abs().max())) for a, b in zip(got[1:], ref[1:]))
                f_med, f_min, _ = _time(fwd, dev, args.repeat, args.warmup)
                b_med, b_min, _ = _time(fwd_bwd, dev, args.repeat, args.warmup)
                print(json.dumps({"bench": "hashgrid_sweep", "device": dev.name, "device_name": name, "points": P,
                                  "points_kind": args.points_kind,
                                  "variant": var, "warp_config": _warp_config(dev_type), "fwd_ms": round(f_med, 3),
                                  "fwd_ms_min": round(f_min, 3), "fwd_bwd_ms": round(b_med, 3),
                                  "fwd_bwd_ms_min": round(b_min, 3), "agrees": agrees}), flush=True)
            finally:
                _apply_config(old, dev_type)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu", help="cpu | cuda | cuda:N")
    ap.add_argument("--backend", default="both", choices=["torch", "warp", "both"])
    ap.add_argument("--size", default="both", choices=sorted(SIZES), help="small = 2^16 points, large = 2^20")
    ap.add_argument("--points", type=int, default=None, help="explicit point count (overrides --size)")
    ap.add_argument("--levels", type=int, default=16)
    ap.add_argument("--features", type=int, default=2)
    ap.add_argument("--log2-hashmap-size", type=int, default=19)
    ap.add_argument("--base-resolution", type=int, default=32)
    ap.add_argument("--max-resolution", type=int, default=2048)
    ap.add_argument("--points-kind", default="random", choices=["random", "sorted", "coherent"],
                    help="uniform random points or offset-sample-like coherent ones (module doc)")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    ap.add_argument("--double", action="store_true", help="also time the eikonal-style double backward")
    ap.add_argument("--no-mem", action="store_true", help="skip the peak-memory measurement")
    ap.add_argument("--count", action="store_true", help="also print Warp launches / torch ops of one fwd+bwd step")
    ap.add_argument("--config", default="", help="Warp kernel variant, e.g. lpt=2,vec=1,pair=0,block_dim=128")
    ap.add_argument("--sweep", action="store_true", help="time the Warp back end for a list of kernel variants")
    ap.add_argument("--variants", default="", help="with --sweep: this list instead of the built-in one, e.g. "
                    "'agg=0;regather=1' (';' between variants; an empty item is the default variant)")
    ap.add_argument("--_mem-probe", dest="mem_probe", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.mem_probe:
        return _mem_probe(args)

    if args.threads:
        torch.set_num_threads(args.threads)
    dev = resolve_device(args.device)
    dev_type = "cuda" if dev.is_cuda else "cpu"
    _apply_config(_parse_config(args.config), dev_type)
    name = device_name(dev)
    sizes = [args.points] if args.points else SIZES[args.size]
    backends = ["torch", "warp"] if args.backend == "both" else [args.backend]
    grid = HashGrid(args.levels, args.features, args.log2_hashmap_size, args.base_resolution,
                    args.max_resolution).to(dev.torch)
    gen = torch.Generator(device="cpu").manual_seed(0)
    results = {}
    for P in sizes:
        x0 = make_points(P, args.points_kind, gen).to(dev.torch)
        g = torch.randn(P, grid.output_dim, generator=gen).to(dev.torch)
        w = torch.randn(grid.output_dim, generator=gen).to(dev.torch)
        for be in backends:
            grid.set_backend(be)
            x, fwd, fwd_bwd = _steps(grid, x0, g)

            def dbl():
                grid.table.grad = None
                x.grad = None
                s = grid(x) @ w
                (gr,) = torch.autograd.grad(s.sum(), x, create_graph=True)
                ((gr.norm(dim=-1) - 1) ** 2).mean().backward()

            row = {"bench": "hashgrid", "device": dev.name, "device_name": name, "backend": be, "points": P,
                   "points_kind": args.points_kind,
                   "levels": args.levels, "features": args.features, "log2_T": args.log2_hashmap_size,
                   "base_res": args.base_resolution, "max_res": args.max_resolution,
                   "torch_threads": torch.get_num_threads()}
            if be == "warp":
                row["warp_config"] = _warp_config(dev_type)
            med, mn, cpu = _time(fwd, dev, args.repeat, args.warmup)
            row.update(fwd_ms=round(med, 3), fwd_ms_min=round(mn, 3))
            if not dev.is_cuda:
                row["fwd_cpu_time_ms"] = round(cpu, 1)
            med, mn, cpu = _time(fwd_bwd, dev, args.repeat, args.warmup)
            row.update(fwd_bwd_ms=round(med, 3), fwd_bwd_ms_min=round(mn, 3),
                       fwd_bwd_mpts_per_s=round(P / med / 1e3, 3),
                       fwd_bwd_pipelined_ms=round(_pipelined(fwd_bwd, lambda: _sync(dev), args.repeat, args.warmup), 3))
            if not dev.is_cuda:
                row["fwd_bwd_cpu_time_ms"] = round(cpu, 1)
            if args.double:
                med, mn, cpu = _time(dbl, dev, args.repeat, args.warmup)
                row.update(double_bwd_ms=round(med, 3), double_bwd_ms_min=round(mn, 3))
            if not args.no_mem:
                for kind, fn in (("fwd_bwd", fwd_bwd), ("double_bwd", dbl)):
                    if kind == "double_bwd" and not args.double:
                        continue
                    mem = _peak_mem_mb(fn, dev) if dev.is_cuda else _mem_subprocess(args, be, P, kind)
                    row[f"{kind}_peak_mem_mb"] = None if mem is None else round(mem, 1)
            results[(be, P)] = row
            print(json.dumps(row), flush=True)
            if args.count:
                for kind, fn in (("fwd", fwd), ("fwd_bwd", fwd_bwd)) + ((("double_bwd", dbl),) if args.double else ()):
                    launches, ops, compute, alloc = _count_step(fn)
                    print(json.dumps({"bench": "hashgrid_counts", "device": dev.name, "backend": be, "points": P,
                                      "step": kind, "warp_launches": sum(launches.values()),
                                      "warp_kernels": launches, "torch_ops": len(ops),
                                      "torch_compute_ops": len(compute), "torch_alloc_ops": len(alloc),
                                      "compute_op_names": sorted(set(compute))}), flush=True)
    if args.sweep:
        _sweep(args, grid, dev, name, sizes, dev_type)
    for P in sizes:
        if ("torch", P) in results and ("warp", P) in results:
            t, wv = results[("torch", P)], results[("warp", P)]
            print(json.dumps({"bench": "hashgrid_speedup", "device": dev.name, "device_name": name, "points": P,
                              "warp_over_torch_fwd_bwd": round(t["fwd_bwd_ms"] / wv["fwd_bwd_ms"], 2),
                              "warp_fwd_bwd_ms": wv["fwd_bwd_ms"]}), flush=True)


if __name__ == "__main__":
    main()
