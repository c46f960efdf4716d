"""Warm, synchronised timing shared by the benchmarks.

Imports neither adele nor Warp at module level, so pure-torch benchmarks (``bench_shading_mlp.py``, which runs
on a GPU machine before Warp is installed) can use it too; :func:`sync` imports Warp when called.
"""
from __future__ import annotations

import statistics
import time

import torch


def sync_torch(device: torch.device) -> None:
    """Wait for torch's queued work on ``device`` (no-op on the CPU)."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def sync(device: torch.device) -> None:
    """Wait for torch's and Warp's queued work on ``device`` (Warp's CPU device for a CPU one)."""
    from adele.ops._wp import wp

    sync_torch(device)
    wp.synchronize_device("cpu" if device.type == "cpu" else f"cuda:{device.index or 0}")


def timeit(fn, device: torch.device, repeats: int, warmup: int = 1, sync_fn=sync) -> tuple[float, float]:
    """(median, min) ms of ``repeats`` calls of ``fn`` after ``warmup`` untimed ones (allocator, caches,
    kernel compilation); ``sync_fn(device)`` runs right before and after each timed call."""
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeats):
        sync_fn(device)
        t0 = time.perf_counter()
        fn()
        sync_fn(device)
        ts.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(ts), min(ts)
