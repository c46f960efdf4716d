"""Benchmark: depth-offset sampling (adele.ops.offset_sampling) forward + backward.

Workload: ``--views`` x H x W pixels (default large: 4 x 1600 x 1200, small: 1 x 400 x 300), N
samples per pixel (default 3), random unit rays / front-facing normals / t0 in [1, 3], learnable
sigma; one step = ``offset_sample`` + backward of ``(x * gx).sum() + (t * gt).sum()`` with fixed random
``gx``, ``gt`` to t0, normal, origin, direction and sigma. Also times the float32 torch reference on the
same input (``--no-ref`` to skip). Median (and min) of ``--repeats`` warm steps, synchronised; JSON lines.

    python benchmarks/bench_offset.py --device cpu --size small
    python benchmarks/bench_offset.py --device cuda --size large
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys

import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from adele.ops.offset_sampling import offset_sample  # noqa: E402
from adele.ops.reference.offset_sampling import offset_sample_ref  # noqa: E402
from benchmarks._timing import sync, timeit  # noqa: E402


def device_name(device):
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return f"cpu ({platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch threads {torch.get_num_threads()})"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--size", choices=["small", "large"], default="small")
    ap.add_argument("--views", type=int, default=None)
    ap.add_argument("--height", type=int, default=None)
    ap.add_argument("--width", type=int, default=None)
    ap.add_argument("--samples", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--no-ref", action="store_true")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    v, h, w = (4, 1200, 1600) if args.size == "large" else (1, 300, 400)
    v, h, w = args.views or v, args.height or h, args.width or w
    p, n = v * h * w, args.samples

    g = torch.Generator(device).manual_seed(0)
    d = torch.nn.functional.normalize(torch.randn(p, 3, device=device, generator=g), dim=1)
    nrm = torch.nn.functional.normalize(-d + 0.5 * torch.randn(p, 3, device=device, generator=g), dim=1)
    o = torch.randn(p, 3, device=device, generator=g)
    t0 = 1 + 2 * torch.rand(p, device=device, generator=g)
    u = torch.rand(p, n - 1, device=device, generator=g)
    gx = torch.randn(p, n, 3, device=device, generator=g)
    gt = torch.randn(p, n, device=device, generator=g)
    ins = [a.clone().requires_grad_() for a in (t0, nrm, o, d, torch.tensor(3.0, device=device))]

    def fwd():
        return offset_sample(*ins, n, u=u)

    def step():
        x, t, _ = offset_sample(*ins, n, u=u)
        torch.autograd.backward([x, t], [gx, gt])

    def ref_fwd():
        return offset_sample_ref(*ins, n, u)

    def ref_step():
        x, t, _ = offset_sample_ref(*ins, n, u)
        torch.autograd.backward([x, t], [gx, gt])

    base = dict(bench="offset_sampling", device=device_name(device), views=v, height=h, width=w, pixels=p,
                samples=n, label="paper size" if p == 4 * 1600 * 1200 else "scaled size")
    f_ms, f_min = timeit(fwd, device, args.repeats)
    s_ms, s_min = timeit(step, device, args.repeats)
    print(json.dumps(dict(base, impl="warp", fwd_ms=round(f_ms, 3), fwd_bwd_ms=round(s_ms, 3),
                          fwd_min_ms=round(f_min, 3), fwd_bwd_min_ms=round(s_min, 3),
                          msamples_per_s=round(p * n / s_ms / 1e3, 2))), flush=True)
    if not args.no_ref:
        rf, rf_min = timeit(ref_fwd, device, args.repeats)
        rs, rs_min = timeit(ref_step, device, args.repeats)
        print(json.dumps(dict(base, impl="torch_ref_float32", fwd_ms=round(rf, 3), fwd_bwd_ms=round(rs, 3),
                              fwd_min_ms=round(rf_min, 3), fwd_bwd_min_ms=round(rs_min, 3),
                              msamples_per_s=round(p * n / rs / 1e3, 2))), flush=True)


if __name__ == "__main__":
    main()
