"""Benchmark: the mesh branch's per-sample MLPs alone, in plain torch, at the paper's sample count.

Pure torch on purpose (no adele / Warp import; the timing loop is ``_timing.timeit``), so it runs on a GPU
machine before Warp is installed.
The layer shapes follow adele's defaults (``adele/config.py``; paper App. A):

* SDF feature MLP: [hash features 16 x 2 = 32, xyz 3] -> 64 -> softplus(beta 100) -> 1 + 15
  (``SDFNetwork``; the softplus output feeds the last linear layer);
* colour MLP: [geometry feature 15, SH(view) 16, SH(normal) 16] -> 64 -> ReLU -> 64 -> ReLU -> 3 -> sigmoid
  (``ColorNetwork``; run here on the full [S, 47] input, while adele's ``forward_grouped`` computes the
  per-pixel columns once per pixel, so this is an upper bound for that layer).

``--samples`` defaults to 4 x 1600 x 1200 x 21% x 3 ~ 4.84M: one micro-batch of ``bench_dtu_scale`` late in
training (4 views, the object covers ~21% of each, up to 3 offset samples per pixel). One timed op is
forward + backward (loss = sum of the outputs; gradients for the inputs and every parameter). JSON lines:
device name, TF32 on/off (CUDA matmuls only), ms (median of warm, synchronised repeats), samples/s, and
``bytes_io`` (inputs, outputs and their gradients, float32: what a fully fused kernel would still move).

    python benchmarks/bench_shading_mlp.py --device cuda
    python benchmarks/bench_shading_mlp.py --device cpu --samples 65536
"""
from __future__ import annotations

import argparse
import json
import os
import sys

import torch
import torch.nn.functional as F

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from benchmarks._timing import sync_torch, timeit  # noqa: E402  (no Warp import)


def sdf_mlp(params, x):
    w1, b1, w2, b2 = params
    return F.linear(F.softplus(F.linear(x, w1, b1), beta=100.0), w2, b2)


def color_mlp(params, x):
    w1, b1, w2, b2, w3, b3 = params
    h = torch.relu(F.linear(x, w1, b1))
    h = torch.relu(F.linear(h, w2, b2))
    return torch.sigmoid(F.linear(h, w3, b3))


def make(dims, dev, gen):
    ps = []
    for i, o in zip(dims[:-1], dims[1:]):
        ps.append((torch.randn(o, i, generator=gen) / i ** 0.5).to(dev).requires_grad_())
        ps.append(torch.zeros(o).to(dev).requires_grad_())
    return ps


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--samples", type=int, default=round(4 * 1600 * 1200 * 0.21 * 3))
    ap.add_argument("--repeat", type=int, default=10)
    ap.add_argument("--tf32", choices=["on", "off", "both"], default="both")
    args = ap.parse_args(argv)
    if args.samples < 1:
        raise SystemExit(f"--samples must be >= 1, got {args.samples}")
    dev = torch.device(args.device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda: torch sees no CUDA GPU")
    name = torch.cuda.get_device_name(dev) if dev.type == "cuda" else "cpu"
    gen = torch.Generator().manual_seed(0)
    S = args.samples
    nets = {"sdf_mlp": (sdf_mlp, [35, 64, 16]), "color_mlp": (color_mlp, [47, 64, 64, 3])}
    modes = {"on": [True], "off": [False], "both": [False, True]}[args.tf32]
    for tf32 in modes:
        torch.backends.cuda.matmul.allow_tf32 = tf32
        for key, (fn, dims) in nets.items():
            params = make(dims, dev, gen)
            x = torch.rand(S, dims[0], generator=gen).to(dev).requires_grad_()

            def fwd():
                with torch.no_grad():
                    fn(params, x)

            def fwd_bwd():
                out = fn(params, x)
                out.sum().backward()
                x.grad = None
                for p in params:
                    p.grad = None

            # one warm-up call each (allocator, cuBLAS heuristics)
            ms_f, _ = timeit(fwd, dev, args.repeat, sync_fn=sync_torch)
            ms, ms_min = timeit(fwd_bwd, dev, args.repeat, sync_fn=sync_torch)
            rec = {"bench": "shading_mlp", "net": key, "dims": dims, "device": str(dev), "device_name": name,
                   "tf32": tf32, "samples": S, "ms_fwd": round(ms_f, 3), "ms": round(ms, 3),
                   "ms_min": round(ms_min, 3), "msamples_per_s": round(S / ms / 1e3, 2),
                   "bytes_io": 2 * 4 * S * (dims[0] + dims[-1])}
            if dev.type == "cuda":
                rec["peak_mb"] = round(torch.cuda.max_memory_allocated(dev) / 2 ** 20, 1)
                torch.cuda.reset_peak_memory_stats(dev)
            print(json.dumps(rec), flush=True)
            del x, params


if __name__ == "__main__":
    main()
