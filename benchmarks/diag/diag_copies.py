"""Diagnostic: which call sites of a training step write the most memory through copy-like torch ops.

torch.profiler's op table says how much device time the concatenations and copies of a step take, but not
where they come from (its ``with_stack`` grouping crashed here on an undecodable event name). This script
runs warm-up steps of a config, then one step under a ``TorchDispatchMode`` that tallies, per (op, call
site), the calls and the bytes of the output of ``cat`` / ``stack`` / ``copy_`` / ``clone`` / ``_to_copy`` /
``contiguous``-style copies and large elementwise results. The call site is the innermost ``adele/`` frame of
the Python stack. Ops of the backward pass are attributed to the line that called ``.backward()`` (CPU, where
the autograd engine runs in the calling thread) or listed as ``(backward)`` (CUDA, its device thread); with
``--anomaly`` they are attributed to the forward line whose autograd node they run for (anomaly mode records
each node's forward stack).

Usage::

    python benchmarks/diag/diag_copies.py --config configs/demo.yaml --device cpu --at 300 [--anomaly]
    python benchmarks/diag/diag_copies.py --config configs/bench_dtu_scale.yaml --device cuda --at 3100 data.path=SCENE

Prints one JSON line per (op, site), most bytes first (``--top``), then a summary line.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import json
import os
import re
import sys
import traceback

import torch
from torch.utils._python_dispatch import TorchDispatchMode

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".."))

COPY_OPS = {"cat", "stack", "copy_", "clone", "_to_copy", "index_select", "index", "index_put", "index_add",
            "slice_backward", "expand_copy", "mul", "add", "sub", "div", "where", "sum"}


_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
_FRAME = re.compile(r'File "([^"]+)", line (\d+), in (\S+)')


def _backward_site() -> str:
    """With anomaly mode on, the forward call site of the autograd node running now (its recorded stack)."""
    node = torch._C._current_autograd_node()
    tb = node.metadata.get("traceback_") if node is not None else None
    if isinstance(tb, (list, tuple)):
        tb = "".join(tb)
    if tb:
        for path, line, fn in reversed(_FRAME.findall(tb)):
            if os.sep + "adele" + os.sep in path:
                return f"(backward of) {os.path.relpath(path, _ROOT)}:{line} {fn} [{node.name()}]"
    return "(backward)" if node is None else f"(backward) [{node.name()}]"


def _site() -> str:
    if torch._C._current_autograd_node() is not None:  # inside the backward pass (any thread)
        site = _backward_site()
        if site.startswith("(backward of)"):
            return site
    for frame in reversed(traceback.extract_stack()):
        if os.sep + "adele" + os.sep in frame.filename and "diag_copies" not in frame.filename:
            return f"{os.path.relpath(frame.filename, _ROOT)}:{frame.lineno} {frame.name}"
    return _backward_site()


class Tally(TorchDispatchMode):
    def __init__(self, min_bytes: int):
        super().__init__()
        self.min_bytes = min_bytes
        self.bytes = collections.Counter()
        self.calls = collections.Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        name = func.overloadpacket.__name__
        if name in COPY_OPS and isinstance(out, torch.Tensor):
            nb = out.numel() * out.element_size()
            if nb >= self.min_bytes:
                key = (name, _site())
                self.bytes[key] += nb
                self.calls[key] += 1
        return out


def main(argv=None) -> int:
    from adele.config import load_config
    from adele.data import load_scene
    from adele.device import device_name, resolve_device
    from adele.train.trainer import Trainer

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="configs/demo.yaml")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--at", type=int, default=None, help="schedule iteration to fast-forward to")
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--top", type=int, default=25)
    ap.add_argument("--min-mb", type=float, default=1.0, help="ignore outputs smaller than this")
    ap.add_argument("--work-dir", default=None)
    ap.add_argument("--anomaly", action="store_true",
                    help="run the tallied step in autograd anomaly mode, so backward ops are attributed to the "
                         "forward line that created their autograd node (slower; CPU and CUDA)")
    ap.add_argument("overrides", nargs="*")
    a = ap.parse_args(argv)
    cfg = load_config(a.config, a.overrides)
    scene = load_scene(cfg.data, a.work_dir)
    dev = resolve_device(a.device)
    tr = Trainer(cfg, scene, dev)
    if a.at:
        tr.iteration = int(a.at)
    for _ in range(a.warmup):
        tr.step()
    it = tr.iteration
    mode = Tally(int(a.min_mb * 2**20))
    with contextlib.ExitStack() as stack:
        if a.anomaly:
            stack.enter_context(torch.autograd.detect_anomaly(check_nan=False))
        stack.enter_context(mode)
        tr.step()
    total = sum(mode.bytes.values())
    for (op, site), nb in mode.bytes.most_common(a.top):
        print(json.dumps({"bench": "diag_copies", "op": op, "site": site, "calls": mode.calls[(op, site)],
                          "mb": round(nb / 2**20, 1), "share": round(nb / max(total, 1), 4)}))
    print(json.dumps({"bench": "diag_copies", "device": device_name(dev), "config": a.config, "iteration": it,
                      "ops_counted": sorted(COPY_OPS), "total_mb": round(total / 2**20, 1)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
