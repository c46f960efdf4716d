"""Diagnostic: where a real (unsynchronised) training step leaves the GPU idle, and which host reads cause it.

``adele-profile``'s stage table synchronises at every stage boundary, so it shows device time per stage but
not the time the GPU waits for the host in a real step. This script trains ``--train K`` real steps, then for
every ``--at`` iteration fast-forwards the schedule there, runs ``--warmup`` steps and profiles ``--steps``
steps under torch.profiler with the trainer's stage names as ``record_function`` ranges but *no*
synchronisation (``StageTimers(sync=False)``). From the chrome trace it reports per window (JSON lines):

- ``wall_ms`` / ``gpu_busy_ms`` / ``gpu_idle_ms`` per step: the union of kernel, memcpy and memset intervals
  on the device against the window's wall time;
- ``idle_by_stage``: each idle gap (device waiting for work) charged to the stage whose host code launched
  the kernel that ends it (the innermost stage range around that launch), ms per step;
- ``idle_by_op``: the same gaps by the innermost torch op (or Warp launch) around that launch;
- ``host_waits``: host calls that block on the device (stream / device / event synchronisation, device-to-host
  copies) by the op and stage around them: count and ms per step;
- ``top_kernels``: device time per step of the most expensive kernels;
- ``host_api``: every host CUDA runtime / driver call (launches, allocations, copies, syncs): count and ms per
  step; ``host_ops_per_step``: torch ops recorded on the host; ``allocator``: the caching allocator's device
  allocations, frees and retries during the window (CUDA);
- ``torch_syncs``: the Python call sites (innermost ``adele/`` frame) of the synchronising torch calls of one
  more step, from ``torch.cuda.set_sync_debug_mode`` (CUDA only; Warp's own host reads are not seen there but
  are in ``host_waits``).

Usage (GPU machine)::

    python benchmarks/diag/diag_gpu_idle.py --config configs/bench_dtu_scale.yaml --device cuda --train 150 \\
        --at 150,3100 data.path=SCENE
    python benchmarks/diag/diag_gpu_idle.py --config RUN/config.yaml --device cuda \\
        --checkpoint RUN/checkpoints/ckpt_0004000.pt data.path=SCENE      # a trained state

On the CPU there is no device timeline: only ``wall_ms`` and the host-side tables are reported.
"""

from __future__ import annotations

import collections
import json
import os
import sys
import tempfile
import time
import traceback
import warnings

import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".."))

_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
DEVICE_CATS = ("kernel", "gpu_memcpy", "gpu_memset")
# host API calls that wait for the device (runtime and driver spellings)
WAIT_CALLS = ("cudaStreamSynchronize", "cudaDeviceSynchronize", "cudaEventSynchronize", "cudaMemcpy",
              "cuStreamSynchronize", "cuCtxSynchronize", "cuEventSynchronize", "cuMemcpyDtoH_v2",
              "cuMemcpyDtoH", "cuMemcpy", "cuMemcpy_v2")


def merge_intervals(iv):
    """Union of ``[(start, end)]`` as sorted disjoint intervals."""
    out = []
    for s, e in sorted(iv):
        if out and s <= out[-1][1]:
            if e > out[-1][1]:
                out[-1][1] = e
        else:
            out.append([s, e])
    return out


def innermost(intervals, times, default: str = "(none)") -> list:
    """For each time of ``times``, the label of the innermost interval of ``intervals`` (``(start, end,
    label)``, properly nested or disjoint, as one thread's ranges are) that contains it, else ``default``.
    One sweep over both sorted lists with a stack of the open intervals."""
    iv = sorted(intervals, key=lambda t: (t[0], -t[1]))
    order = sorted(range(len(times)), key=lambda k: times[k])
    out = [default] * len(times)
    stack, i = [], 0
    for k in order:
        t = times[k]
        while i < len(iv) and iv[i][0] <= t:
            while stack and stack[-1][1] < iv[i][0]:
                stack.pop()
            stack.append(iv[i])
            i += 1
        while stack and stack[-1][1] < t:
            stack.pop()
        if stack:
            out[k] = stack[-1][2]
    return out


def _labels_by_thread(intervals_by_tid: dict, queries: list, default: str) -> list:
    """``innermost`` per thread: ``queries`` are ``(tid, time)``; a thread without intervals gives ``default``."""
    out = [default] * len(queries)
    by_tid = collections.defaultdict(list)
    for k, (tid, t) in enumerate(queries):
        by_tid[tid].append(k)
    for tid, ks in by_tid.items():
        labs = innermost(intervals_by_tid.get(tid, []), [queries[k][1] for k in ks], default)
        for k, lab in zip(ks, labs):
            out[k] = lab
    return out


def analyse_trace(events: list, steps: int, window=None, top: int = 20) -> dict:
    """Idle / wait analysis of chrome-trace events (``traceEvents`` of ``torch.profiler``'s export) over
    ``steps`` steps. ``window``: (start, end) in trace microseconds (default: the ``diag_window`` range)."""
    xs = [e for e in events if e.get("ph") == "X"]
    if window is None:
        w = [e for e in xs if e.get("name") == "diag_window"]
        if not w:
            raise ValueError("no diag_window range in the trace")
        window = (w[0]["ts"], w[0]["ts"] + w[0]["dur"])
    w0, w1 = window
    steps = max(int(steps), 1)
    dev = [e for e in xs if e.get("cat") in DEVICE_CATS and e["ts"] < w1 and e["ts"] + e["dur"] > w0]
    stage_iv = [(e["ts"], e["ts"] + e["dur"], e["name"]) for e in xs
                if e.get("cat") == "user_annotation" and e.get("name") != "diag_window"]
    op_iv = collections.defaultdict(list)  # per host thread (the backward runs on its own)
    for e in xs:
        if e.get("cat") == "cpu_op":
            op_iv[e.get("tid")].append((e["ts"], e["ts"] + e["dur"], e["name"]))
    launches = {}
    for e in xs:
        if e.get("cat") in ("cuda_runtime", "cuda_driver"):
            c = (e.get("args") or {}).get("correlation")
            if c is not None:
                launches[c] = e
    rep = {"wall_ms": (w1 - w0) / 1e3 / steps}
    waits = collections.defaultdict(lambda: [0, 0.0])
    we = [e for e in xs if e.get("cat") in ("cuda_runtime", "cuda_driver") and e.get("name") in WAIT_CALLS
          and w0 <= e["ts"] <= w1]
    w_stage = innermost(stage_iv, [e["ts"] for e in we])
    w_op = _labels_by_thread(op_iv, [(e.get("tid"), e["ts"]) for e in we], "(no op)")
    for e, st, op in zip(we, w_stage, w_op):
        k = f"{st} | {op} | {e['name']}"
        waits[k][0] += 1
        waits[k][1] += e["dur"] / 1e3
    api = collections.defaultdict(lambda: [0, 0.0])  # every host CUDA API call: count, ms
    for e in xs:
        if e.get("cat") in ("cuda_runtime", "cuda_driver") and w0 <= e["ts"] <= w1:
            api[e["name"]][0] += 1
            api[e["name"]][1] += e["dur"] / 1e3
    rep["host_api"] = {k: {"per_step": n / steps, "ms": round(ms / steps, 3)}
                       for k, (n, ms) in sorted(api.items(), key=lambda kv: -kv[1][1])[:top]}
    rep["host_ops_per_step"] = sum(len(v) for v in op_iv.values()) / steps
    rep["host_waits"] = sorted(({"where": k, "per_step": n / steps, "ms": ms / steps}
                                for k, (n, ms) in waits.items()), key=lambda d: -d["ms"])[:top]
    rep["host_wait_ms"] = sum(ms for _, ms in waits.values()) / steps
    if not dev:
        rep["gpu_busy_ms"] = None
        return rep
    busy = merge_intervals([(max(e["ts"], w0), min(e["ts"] + e["dur"], w1)) for e in dev])
    busy_us = sum(e - s for s, e in busy)
    rep["gpu_busy_ms"] = busy_us / 1e3 / steps
    rep["gpu_idle_ms"] = ((w1 - w0) - busy_us) / 1e3 / steps
    # each gap is charged to the launch of the device event that ends it
    first_at = {}
    for e in dev:
        first_at.setdefault(e["ts"], e)
    gaps, prev_end = [], w0  # (gap us, launch event or None, device start)
    for s, e in busy:
        if s - prev_end > 0:
            ev = first_at[s]  # a gap ends where a device event starts (s > w0: not clamped)
            gaps.append((s - prev_end, launches.get((ev.get("args") or {}).get("correlation")), s))
        prev_end = e
    tail = w1 - prev_end
    g_stage = innermost(stage_iv, [ln["ts"] if ln is not None else s for _, ln, s in gaps])
    g_op = _labels_by_thread(op_iv, [(ln.get("tid"), ln["ts"]) if ln is not None else (None, s) for _, ln, s in gaps],
                             "(launch outside a torch op)")
    by_stage = collections.defaultdict(float)
    by_op = collections.defaultdict(float)
    for (gap, ln, _), st, op in zip(gaps, g_stage, g_op):
        by_stage[st] += gap
        by_op[op if op != "(launch outside a torch op)" or ln is None else f"({ln['name']})"] += gap
    if tail > 0:
        by_stage["(after the last device op)"] += tail
    rep["idle_by_stage"] = {k: round(v / 1e3 / steps, 3) for k, v in sorted(by_stage.items(), key=lambda kv: -kv[1])}
    rep["idle_by_op"] = {k: round(v / 1e3 / steps, 3)
                         for k, v in sorted(by_op.items(), key=lambda kv: -kv[1])[:top]}
    kt = collections.defaultdict(float)
    for e in dev:
        kt[e["name"][:90]] += e["dur"]
    rep["top_kernels"] = {k: round(v / 1e3 / steps, 3) for k, v in sorted(kt.items(), key=lambda kv: -kv[1])[:top]}
    return rep


def _adele_site(stack) -> str:
    for fr in reversed(stack):
        if os.sep + "adele" + os.sep in fr.filename and os.sep + "benchmarks" + os.sep not in fr.filename:
            return f"{os.path.relpath(fr.filename, _ROOT)}:{fr.lineno} {fr.name}"
    inner = " < ".join(f"{os.path.basename(fr.filename)}:{fr.lineno}" for fr in reversed(stack[-3:]))
    return f"(outside adele: {inner})"


def torch_sync_sites(step_fn) -> dict:
    """{call site: count} of the synchronising torch calls of ``step_fn()`` (CUDA sync debug mode)."""
    sites = collections.Counter()
    old = warnings.showwarning

    def show(message, category, filename, lineno, file=None, line=None):
        if "synchroniz" in str(message).lower():
            sites[_adele_site(traceback.extract_stack()[:-1])] += 1
        else:
            old(message, category, filename, lineno, file, line)

    with warnings.catch_warnings():
        warnings.simplefilter("always")
        warnings.showwarning = show
        torch.cuda.set_sync_debug_mode("warn")
        try:
            step_fn()
        finally:
            torch.cuda.set_sync_debug_mode(0)
            warnings.showwarning = old
    return dict(sites.most_common())


def main(argv=None) -> int:
    from benchmarks.diag._diag_setup import trainer_for, window_parser, windows
    from adele.device import device_name
    from adele.train.timers import StageTimers
    from torch.profiler import ProfilerActivity, profile, record_function

    a = window_parser(__doc__.split("\n\n")[0], warmup=2, top=20)
    a.add_argument("--steps", type=int, default=4, help="profiled steps per window")
    a.add_argument("--trace-dir", default=None, help="also keep each window's chrome trace here (trace_<it>.json.gz)")
    a = a.parse_args(argv)
    t0 = time.perf_counter()
    timers = StageTimers(enabled=False, sync=False)
    tr, dev = trainer_for(a, timers)
    print(json.dumps({"diag": "setup", "device": device_name(dev), "train_steps": a.train,
                      "setup_and_train_s": round(time.perf_counter() - t0, 1)}), flush=True)
    acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if dev.is_cuda else [])
    for at in windows(a):
        if at is not None:
            tr.iteration = at
        for _ in range(a.warmup):
            tr.step()
        start = tr.iteration
        if dev.is_cuda:
            torch.cuda.synchronize(dev.torch)
        timers.enabled = True
        faces = []
        mem0 = torch.cuda.memory_stats(dev.torch) if dev.is_cuda else {}
        with profile(activities=acts) as prof:
            with record_function("diag_window"):
                for _ in range(a.steps):
                    faces.append(tr.step()["faces"])
                if dev.is_cuda:
                    torch.cuda.synchronize(dev.torch)
        timers.enabled = False
        with tempfile.TemporaryDirectory() as d:
            path = os.path.join(d, "trace.json")
            prof.export_chrome_trace(path)
            with open(path) as f:
                events = json.load(f)["traceEvents"]
            if a.trace_dir:
                import gzip
                import shutil

                os.makedirs(a.trace_dir, exist_ok=True)
                with open(path, "rb") as src, gzip.open(os.path.join(a.trace_dir, f"trace_{start}.json.gz"), "wb") as dst:
                    shutil.copyfileobj(src, dst)
        rep = analyse_trace(events, a.steps, top=a.top)
        if dev.is_cuda:  # the caching allocator's device allocations / frees / retries in the window
            mem1 = torch.cuda.memory_stats(dev.torch)
            rep["allocator"] = {k: mem1.get(k, 0) - mem0.get(k, 0)
                                for k in ("num_device_alloc", "num_device_free", "num_alloc_retries", "num_sync_all_streams")}
        rep.update({"diag": "gpu_idle", "device": device_name(dev), "config": a.config, "start_iteration": start,
                    "steps": a.steps, "points": tr.grid.num_points, "faces_mean": sum(faces) / max(len(faces), 1)})
        if dev.is_cuda:
            rep["torch_syncs"] = torch_sync_sites(tr.step)
        print(json.dumps(rep), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
