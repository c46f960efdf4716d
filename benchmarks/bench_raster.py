"""Benchmark: Warp rasterize + interpolate + antialias, forward + backward (adele.ops.rasterize & co).

Workload (exactly as /work/shared/anchors/nvdiffrast_h100.md, so the figures compare with nvdiffrast's):

- Mesh: icosphere (12-vertex icosahedron; each subdivision splits every triangle into 4 and projects the new
  midpoints onto the unit sphere), then every vertex radius multiplied by (1 + 0.05 N(0, 1)) with a seeded
  generator. Subdivision 6 -> 81,920 triangles, 8 -> 1,310,720, 9 -> 5,242,880.
- Cameras: B views, camera i at (3 cos(2 pi i / B), 0.8, 3 sin(2 pi i / B)) looking at the origin, +Y up,
  OpenGL perspective, vertical FOV 50 degrees, aspect W / H, near 0.1, far 10.
- One step: clip = MVP @ [pos, 1] for all views ([B, V, 4]); rasterize; interpolate a 6-channel attribute
  (random per-vertex colour (3) + position (3)); antialias the colour channels (3); loss = sum(image * R) with a
  fixed random R [B, H, W, 3]; backward to the vertex positions. Median of ``--repeats`` (20) warm steps with
  synchronisation, after 3 warm-up steps.

The antialias topology is built inside every step (``topology: "per_step"``, what ``antialias(...,
topology_hash=None)`` does, as nvdiffrast without a precomputed hash); a second line per configuration
reuses one built beforehand (``topology: "once"``). ``--breakdown`` adds per-stage timings (forward stages and the
whole backward; synchronised). ``--count-launches`` adds, per step, the Warp kernel launches and the torch ops that
are not views or bare allocations (an estimate of the device kernels besides Warp's) of the "once" configuration.

Usage::

    python benchmarks/bench_raster.py --device cpu                 # CPU goal: 82k tris, 1 x 256x256
    python benchmarks/bench_raster.py --device cuda --size large   # the anchor table's configurations
    python benchmarks/bench_raster.py --device cpu --subdiv 6 --views 4 --height 1024 --width 1024
    python benchmarks/bench_raster.py --device cpu --subdiv 8 --views 1 --height 512 --width 512 --breakdown
    python benchmarks/bench_raster.py --device cuda --size large --set rasterize.big_triangle_pixels.cuda=128

``--set OP.KEY[.DEVICE]=value`` (repeatable) overrides an entry of the tuning tables in adele.ops.tuning
(``rasterize``, ``interpolate``; DEVICE omitted: every device type) for the run, e.g.
``rasterize.queue_threads.cuda=32`` or ``interpolate.bwd_run=8``; the overrides are echoed in each JSON line.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import sys
import time

import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from adele.ops import tuning  # noqa: E402
from adele.ops._wp import wp  # noqa: E402
from adele.ops.antialias import antialias, antialias_construct_topology_hash  # noqa: E402
from adele.ops.interpolate import interpolate  # noqa: E402
from adele.ops.rasterize import rasterize  # noqa: E402

SMALL = [(6, 1, 256, 256)]  # (subdivisions, views, height, width)
LARGE = [(6, 4, 1024, 1024), (8, 4, 1024, 1024), (8, 4, 1200, 1600), (8, 1, 1200, 1600), (9, 4, 1200, 1600)]


def icosphere(subdiv: int):
    """Unit icosphere: float64 vertices [V,3], int64 faces [F,3] (outward counter-clockwise)."""
    t = (1.0 + math.sqrt(5.0)) / 2.0
    verts = [[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
             [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]]  # fmt: skip
    faces = [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4], [11, 10, 2],
             [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8], [3, 8, 9], [4, 9, 5],
             [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]]  # fmt: skip
    v = torch.tensor(verts, dtype=torch.float64)
    v = v / v.norm(dim=1, keepdim=True)
    f = torch.tensor(faces, dtype=torch.int64)
    for _ in range(subdiv):
        e = torch.cat([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])  # [3F,2], edge k of face i at k*F + i
        key = e.min(1).values * (v.shape[0] + 1) + e.max(1).values
        uk, inv = torch.unique(key, return_inverse=True)
        a, b = uk // (v.shape[0] + 1), uk % (v.shape[0] + 1)
        mid = v[a] + v[b]
        mid = mid / mid.norm(dim=1, keepdim=True)
        m = inv.view(3, -1) + v.shape[0]  # midpoints of edges (0-1, 1-2, 2-0)
        v = torch.cat([v, mid])
        m01, m12, m20 = m[0], m[1], m[2]
        f = torch.cat(
            [
                torch.stack([f[:, 0], m01, m20], 1),
                torch.stack([f[:, 1], m12, m01], 1),
                torch.stack([f[:, 2], m20, m12], 1),
                torch.stack([m01, m12, m20], 1),
            ]
        )
    return v, f


def look_at_gl(eye, target=(0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0)):
    eye = torch.tensor(eye, dtype=torch.float64)
    fwd = torch.tensor(target, dtype=torch.float64) - eye
    fwd = fwd / fwd.norm()
    right = torch.linalg.cross(fwd, torch.tensor(up, dtype=torch.float64))
    right = right / right.norm()
    upv = torch.linalg.cross(right, fwd)
    M = torch.eye(4, dtype=torch.float64)
    M[0, :3], M[1, :3], M[2, :3] = right, upv, -fwd
    M[:3, 3] = -M[:3, :3] @ eye
    return M


def perspective_gl(fovy_deg, aspect, near, far):
    f = 1.0 / math.tan(math.radians(fovy_deg) / 2.0)
    P = torch.zeros(4, 4, dtype=torch.float64)
    P[0, 0] = f / aspect
    P[1, 1] = f
    P[2, 2] = (far + near) / (near - far)
    P[2, 3] = 2.0 * far * near / (near - far)
    P[3, 2] = -1.0
    return P


def make_workload(subdiv, views, H, W, device, seed=0):
    g = torch.Generator().manual_seed(seed)
    v, f = icosphere(subdiv)
    v = v * (1.0 + 0.05 * torch.randn(v.shape[0], 1, generator=g, dtype=torch.float64))
    P = perspective_gl(50.0, W / H, 0.1, 10.0)
    mvp = torch.stack(
        [
            P @ look_at_gl((3 * math.cos(2 * math.pi * i / views), 0.8, 3 * math.sin(2 * math.pi * i / views)))
            for i in range(views)
        ]
    )
    col = torch.rand(v.shape[0], 3, generator=g)
    R = torch.randn(views, H, W, 3, generator=g)
    to = dict(device=device)
    return (
        v.float().to(**to),
        f.to(torch.int32).to(**to),
        mvp.float().to(**to),
        col.to(**to),
        R.to(**to),
    )


def sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    wp.synchronize_device(str(device) if device.type == "cuda" else "cpu")


def step(verts, tri, mvp, col, R, H, W, topo, timings=None):
    def mark(name):
        if timings is not None:
            sync(verts.device)
            timings.setdefault(name, []).append(time.perf_counter())

    mark("start")
    pos = verts.detach().requires_grad_(True)
    ph = torch.cat([pos, torch.ones_like(pos[:, :1])], 1)
    clip = torch.einsum("bij,vj->bvi", mvp, ph).contiguous()
    mark("mvp")
    rast, _ = rasterize(None, clip, tri, (H, W), cull=CULL)
    mark("rasterize")
    attr = torch.cat([col, pos], 1)
    out, _ = interpolate(attr, rast, tri)
    mark("interpolate")
    img = antialias(out[..., :3].contiguous(), rast, clip, tri, topology_hash=topo)
    mark("antialias")
    loss = (img * R).sum()
    loss.backward()
    mark("backward")
    return pos.grad


OVERRIDES: dict = {}
CULL = 0  # --cull-backfaces: -1 (the workload's OpenGL cameras see front faces with positive orientation)
_NO_KERNEL_OPS = {"empty", "empty_like", "empty_strided", "new_empty", "new_empty_strided", "detach", "lift_fresh"}


def count_launches(fn):
    """(Warp kernel launches, torch ops that are neither views nor bare allocations) during ``fn()``."""
    import warp._src.context as wctx
    from torch.utils._python_dispatch import TorchDispatchMode

    n = {"warp": 0, "torch": 0}
    plain, replay = wp.launch, wctx.Launch.launch

    def plain_launch(*a, **kw):
        if not kw.get("record_cmd"):
            n["warp"] += 1
        return plain(*a, **kw)

    def replay_launch(self, *a, **kw):
        n["warp"] += 1
        return replay(self, *a, **kw)

    class Ops(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            name = func._schema.name.split("::")[-1]
            view = any(r.alias_info is not None for r in func._schema.returns)
            if not view and name not in _NO_KERNEL_OPS:
                n["torch"] += 1
            return func(*args, **(kwargs or {}))

    wp.launch, wctx.Launch.launch = plain_launch, replay_launch
    try:
        with Ops():
            fn()
    finally:
        wp.launch, wctx.Launch.launch = plain, replay
    return n


def run(subdiv, views, H, W, device, repeats, breakdown, count=False):
    verts, tri, mvp, col, R = make_workload(subdiv, views, H, W, device)
    dev_name = torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor() or "cpu"
    lines = []
    for mode in ("per_step", "once"):
        topo = antialias_construct_topology_hash(tri) if mode == "once" else None
        for _ in range(3):
            step(verts, tri, mvp, col, R, H, W, topo)
        sync(device)
        times, cpu_times = [], []
        for _ in range(repeats):
            t0 = time.perf_counter()
            c0 = time.thread_time()
            step(verts, tri, mvp, col, R, H, W, topo)
            sync(device)
            times.append((time.perf_counter() - t0) * 1e3)
            cpu_times.append((time.thread_time() - c0) * 1e3)
        ms = statistics.median(times)
        line = {
            "bench": "raster",
            "config": {"subdiv": subdiv, "triangles": int(tri.shape[0]), "views": views, "height": H, "width": W,
                       "attr_channels": 6, "aa_channels": 3, "topology": mode,
                       **({"cull": CULL} if CULL else {})},
            "device": dev_name,
            "torch_threads": torch.get_num_threads(),
            "ms_median": round(ms, 3),
            "ms_min": round(min(times), 3),
            # CPU time of the calling thread (on CPU: less sensitive to other processes sharing the cores)
            "thread_cpu_ms_median": round(statistics.median(cpu_times), 3),
            "mtris_per_s": round(tri.shape[0] * views / ms / 1e3, 3),
            "mpix_per_s": round(views * H * W / ms / 1e3, 3),
        }
        if breakdown and mode == "once":
            tm = {}
            for _ in range(max(3, repeats // 2)):
                step(verts, tri, mvp, col, R, H, W, topo, timings=tm)
            names = list(tm)
            stages = {}
            for a, b in zip(names[:-1], names[1:]):
                stages[b] = round(statistics.median([(y - x) * 1e3 for x, y in zip(tm[a], tm[b])]), 3)
            line["stage_ms"] = stages
        if OVERRIDES:
            line["overrides"] = OVERRIDES
        if count and mode == "once":
            line["launches_per_step"] = count_launches(lambda: step(verts, tri, mvp, col, R, H, W, topo))
        lines.append(line)
        print(json.dumps(line), flush=True)
    return lines


def apply_overrides(items):
    """Apply ``OP.KEY[.DEVICE]=value`` overrides to the tables of adele.ops.tuning; returns them as a dict."""
    done = {}
    for item in items:
        try:
            lhs, value = tuning.override(item)
        except ValueError as e:
            raise SystemExit(f"--set {e}") from None
        done[lhs] = value
    return done


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--size", choices=["small", "large", "all"], default="small")
    ap.add_argument("--subdiv", type=int)
    ap.add_argument("--views", type=int, default=1)
    ap.add_argument("--height", type=int, default=256)
    ap.add_argument("--width", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads (Warp CPU kernels are serial)")
    ap.add_argument("--breakdown", action="store_true")
    ap.add_argument("--count-launches", action="store_true")
    ap.add_argument("--set", action="append", default=[], metavar="OP.KEY[.DEVICE]=value",
                    help="override an entry of adele.ops.tuning's tables (repeatable)")
    ap.add_argument("--cull-backfaces", action="store_true",
                    help="rasterize(..., cull=-1): skip back faces (not the anchor's workload; the noisy sphere's "
                         "few folded, visible back faces are dropped too)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    global OVERRIDES, CULL
    CULL = -1 if args.cull_backfaces else 0
    OVERRIDES = apply_overrides(args.set)
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        sys.exit("--device cuda requested but CUDA is not available")
    if args.subdiv is not None:
        configs = [(args.subdiv, args.views, args.height, args.width)]
    else:
        configs = {"small": SMALL, "large": LARGE, "all": SMALL + LARGE}[args.size]
    with torch.cuda.device(device) if device.type == "cuda" else _nullctx():
        for c in configs:
            run(*c, device, args.repeats, args.breakdown, args.count_launches)


class _nullctx:
    def __enter__(self):
        return self

    def __exit__(self, *a):
        return False


if __name__ == "__main__":
    main()
