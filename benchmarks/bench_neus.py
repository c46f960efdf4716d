"""Benchmark: one NeuS volumetric-branch training step (adele.render.neus).

Timed step = Warp ray marching through the occupancy grid + field (SDF, analytic gradient with
create_graph, colour MLP) + NeuS alpha / compositing + losses, forward and backward. ``march_ms`` is
the sampler alone. Median of ``--repeats`` warm steps, synchronised. Prints JSON lines.

Workload: rays from a shell of radius 1.6 aimed at uniform points of [-0.6, 0.6]^3 (fixed seed); ROI
ball r = 0.6; occupancy grid 128^3 updated once (warm-up: all cells) with the given ``--inv-s``;
step sqrt(3)*2*0.6/1024; jittered samples; max 1280 per ray.

Fields (``--field``):
- ``mlp`` (default): tiny field with real network cost and no hash grid:
  ``h = softplus_100(W1 x)`` (3 -> 64), ``o = W2 h`` (64 -> 16), ``sdf = |x| - 0.5 + 0.01 o_0``,
  ``feat = o_1..15``; colour MLP (15 + 3 + 3) -> 64 -> 64 -> 3 (ReLU, sigmoid).
- ``sdfnet``: ``adele.model.fields.SDFNetwork()`` / ``ColorNetwork()`` with default arguments when
  that module exists (hash grid; falls back to ``mlp`` with a note otherwise).
- ``analytic``: ``|x| - 0.5`` with a constant colour (measures sampler + compositing only).

Usage::

    python benchmarks/bench_neus.py --device cpu --size large    # 1024 rays
    python benchmarks/bench_neus.py --device cuda --size large   # 8192 rays
    python benchmarks/bench_neus.py --device cpu --early-stop-eps 1e-4 --inv-s 200
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from adele.render.neus import OccupancyGrid, neus_losses, render_rays  # noqa: E402
from benchmarks._timing import sync, timeit  # noqa: E402


class TinySDF(nn.Module):
    def __init__(self, feat=15):
        super().__init__()
        self.l1 = nn.Linear(3, 64)
        self.l2 = nn.Linear(64, 1 + feat)

    def forward(self, x):
        o = self.l2(F.softplus(self.l1(x), beta=100))
        return x.norm(dim=-1) - 0.5 + 0.01 * o[:, 0], o[:, 1:]


class TinyColor(nn.Module):
    def __init__(self, feat=15):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(feat + 6, 64), nn.ReLU(), nn.Linear(64, 64), nn.ReLU(), nn.Linear(64, 3))

    def forward(self, feat, d, n):
        return torch.sigmoid(self.net(torch.cat([feat, d, n], -1)))


def make_field(kind, device):
    note = ""
    if kind == "sdfnet":
        try:
            from adele.model.fields import ColorNetwork, SDFNetwork  # type: ignore

            return SDFNetwork().to(device), ColorNetwork().to(device), ""
        except Exception as e:  # noqa: BLE001
            note = f"sdfnet unavailable ({type(e).__name__}: {e}); used mlp"
            kind = "mlp"
    if kind == "mlp":
        return TinySDF().to(device), TinyColor().to(device), note
    c = torch.tensor([0.5, 0.5, 0.5], device=device, requires_grad=True)
    return (lambda x: (x.norm(dim=-1) - 0.5, x)), (lambda f, d, n: c.expand(f.shape[0], 3)), note


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--size", choices=["small", "large"], default="large")
    ap.add_argument("--rays", type=int, default=None, help="override: rays per batch")
    ap.add_argument("--field", choices=["mlp", "sdfnet", "analytic"], default="mlp")
    ap.add_argument("--inv-s", type=float, default=20.0, help="NeuS s for grid update and rendering (init e^3 ~ 20)")
    ap.add_argument("--grid-res", type=int, default=128)
    ap.add_argument("--early-stop-eps", type=float, default=0.0)
    ap.add_argument("--cull-interior", action="store_true", help="OccupancyGrid(cull_interior=True)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    from adele.device import device_name, resolve_device

    dev = resolve_device(args.device)
    device = dev.torch
    R = args.rays or {("cpu", "small"): 256, ("cpu", "large"): 1024}.get((device.type, args.size), 1024 if args.size == "small" else 8192)
    g = torch.Generator().manual_seed(0)
    o = torch.randn(R, 3, generator=g)
    o = o / o.norm(dim=-1, keepdim=True) * 1.6
    d = (torch.rand(R, 3, generator=g) - 0.5) * 1.2 - o
    d = d / d.norm(dim=-1, keepdim=True)
    o, d = o.to(device).contiguous(), d.to(device).contiguous()
    gt = torch.rand(R, 3, generator=g).to(device)
    mask = (torch.rand(R, generator=g) > 0.5).float().to(device)
    sdf, color, note = make_field(args.field, device)
    inv_s = torch.tensor(args.inv_s, device=device, requires_grad=True)
    grid = OccupancyGrid(0.6, args.grid_res, cull_interior=args.cull_interior).to(device)
    sync(device)
    t0 = time.perf_counter()
    grid.update(sdf, inv_s, 0)
    sync(device)
    update_ms = (time.perf_counter() - t0) * 1e3
    jit = torch.rand(R, generator=g).to(device)

    def march():
        return grid.sample(o, d, jitter=jit)

    state = {}

    def step():
        out = render_rays(o, d, sdf, color, inv_s, grid, bg_color=(1.0, 1.0, 1.0), cos_anneal_ratio=0.5, jitter=jit,
                          early_stop_eps=args.early_stop_eps)
        L = neus_losses(out, gt, mask)
        L["loss"].backward()
        state["S"] = out["num_samples"]

    march_ms = timeit(march, device, args.repeats, warmup=2)[0]
    ms = timeit(step, device, args.repeats, warmup=2)[0]
    S = state["S"]
    rec = dict(
        bench="neus_step", device=args.device, device_name=device_name(dev), host=platform.node(), rays=R, field=args.field,
        inv_s=args.inv_s, grid_res=args.grid_res, early_stop_eps=args.early_stop_eps, cull_interior=args.cull_interior, torch_threads=torch.get_num_threads(),
        occupied_fraction=round(grid.occupied_fraction(), 4), samples=S, samples_per_ray=round(S / R, 1),
        ms=round(ms, 2), march_ms=round(march_ms, 3), grid_update_ms=round(update_ms, 1),
        samples_per_s=round(S / (ms * 1e-3)), rays_per_s=round(R / (ms * 1e-3)),
    )
    if note:
        rec["note"] = note
    print(json.dumps(rec))


if __name__ == "__main__":
    main()
