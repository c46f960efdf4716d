"""Benchmark: the final evaluation's mesh report (adele.eval.mesh_quality) of a closed mesh the size of a
trained DTU mesh. JSON lines on stdout: ``general`` (the numpy component-search path, on the host) and
``mesh_report`` of tensors on each ``--device`` (already there; a closed mesh takes the corner-cycle path),
median of ``--repeat`` warm calls after one warm-up.

The mesh is a torus of ``--faces`` triangles (a grid of quads, vertex order shuffled as a marching-tets
mesh's is): closed, consistently oriented, genus 1.

Usage::

    python benchmarks/bench_mesh_report.py --device cpu
    python benchmarks/bench_mesh_report.py --device cuda --faces 1700000
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))


def torus(n_faces: int, seed: int = 0):
    """(verts float32 [V,3], faces int32 [F,3]) of a closed torus with about ``n_faces`` triangles."""
    n = max(3, int(round((n_faces / 2) ** 0.5)))
    u = np.linspace(0, 2 * np.pi, n, endpoint=False)
    U, V = np.meshgrid(u, u, indexing="ij")
    x = np.stack([(1 + 0.3 * np.cos(V)) * np.cos(U), (1 + 0.3 * np.cos(V)) * np.sin(U), 0.3 * np.sin(V)], -1)
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    a, b = i * n + j, (i + 1) % n * n + j
    c, d = (i + 1) % n * n + (j + 1) % n, i * n + (j + 1) % n
    f = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    perm = np.random.default_rng(seed).permutation(n * n)
    inv = np.empty_like(perm)
    inv[perm] = np.arange(n * n)
    return x.reshape(-1, 3)[perm].astype(np.float32), inv[f].astype(np.int32)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", default="cpu", help="comma-separated torch devices for mesh_report")
    ap.add_argument("--faces", type=int, default=1_700_000)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)

    import torch

    from adele.device import cpu_name
    from adele.eval.mesh_quality import _general_report, mesh_report

    v, f = torus(args.faces)

    def run(name, card, fn, sync=None):
        fn()
        ts = []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            rep = fn()
            if sync:
                sync()
            ts.append(1e3 * (time.perf_counter() - t0))
        print(json.dumps({"bench": "mesh_report", "op": name, "card": card, "faces": int(len(f)),
                          "ms": round(statistics.median(ts), 1), "watertight": rep["watertight"],
                          "euler_characteristic": rep["euler_characteristic"]}), flush=True)

    run("general", cpu_name(), lambda: _general_report(v, f))
    for dev in args.device.split(","):
        tv, tf = torch.from_numpy(v).to(dev), torch.from_numpy(f).to(dev)
        card = torch.cuda.get_device_name(dev) if dev.startswith("cuda") else cpu_name()
        run("mesh_report", card, lambda: mesh_report(tv, tf),
            torch.cuda.synchronize if dev.startswith("cuda") else None)


if __name__ == "__main__":
    main()
