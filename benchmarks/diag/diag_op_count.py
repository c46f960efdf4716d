"""Diagnostic: how many torch ops and Warp launches one training step issues, per stage.

On a GPU the paper-scale step is partly host-bound (``diag_gpu_idle.py``: the device idles while the host
issues small ops), so the number of ops the host dispatches per step is a cost of its own. The count does not
depend on the device or the image size, so it can be taken on the CPU with a small scene and the GPU config's
structure. Counts every aten op that reaches the dispatcher (``TorchDispatchMode``; the backward pass included:
on the CPU it runs in the calling thread, inside the ``backward`` stage) and every ``wp.launch`` call (launches replayed from recorded ``wp.Launch`` objects or raw kernel handles, as
marching tets and the rasterizer do, are not seen), by the
trainer's stage (``StageTimers(sync=False)`` labels), and prints one JSON line per window.

Usage::

    python benchmarks/diag/diag_op_count.py --config configs/bench_dtu_scale.yaml --at 150,3100 \\
        data.synthetic_width=160 data.synthetic_height=120 data.synthetic_views=8 grid.n_init=20000 grid.backend=auto
"""

from __future__ import annotations

import collections
import json
import os
import sys

import torch
from torch.utils._python_dispatch import TorchDispatchMode

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".."))


class _Count(TorchDispatchMode):
    def __init__(self, timers, ops, per_op):
        super().__init__()
        self.timers, self.ops, self.per_op = timers, ops, per_op

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        st = self.timers._stack[-1] if self.timers._stack else "(none)"
        self.ops[st] += 1
        self.per_op[f"{st} | {func.__name__}"] += 1
        return func(*args, **(kwargs or {}))


def main(argv=None) -> int:
    from benchmarks.diag._diag_setup import trainer_for, window_parser, windows
    from adele.ops._wp import wp
    from adele.train.timers import StageTimers

    a = window_parser(__doc__.split("\n\n")[0], warmup=1, top=25).parse_args(argv)
    timers = StageTimers(enabled=True, sync=False)
    tr, _dev = trainer_for(a, timers)
    launches = collections.Counter()
    real_launch = wp.launch

    def counting_launch(*args, **kw):
        launches[timers._stack[-1] if timers._stack else "(none)"] += 1
        return real_launch(*args, **kw)

    for at in windows(a):
        if at is not None:
            tr.iteration = at
        for _ in range(a.warmup):
            tr.step()
        ops, per_op = collections.Counter(), collections.Counter()
        launches.clear()
        start = tr.iteration
        wp.launch = counting_launch
        try:
            with _Count(timers, ops, per_op):
                st = tr.step()
        finally:
            wp.launch = real_launch
        print(json.dumps({"diag": "op_count", "config": a.config, "iteration": start, "faces": st["faces"],
                          "n_offset": st.get("n_offset"), "torch_ops": sum(ops.values()),
                          "warp_launches": sum(launches.values()), "ops_by_stage": dict(ops.most_common()),
                          "launches_by_stage": dict(launches.most_common()),
                          "top_ops": dict(per_op.most_common(a.top))}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
