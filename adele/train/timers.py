"""Named stage timers used by the trainer's step and by ``adele-profile``.

``timers = StageTimers(enabled=False)`` costs one attribute check per stage and never synchronises.
With ``enabled=True`` every stage boundary synchronises the device (``torch.cuda.synchronize`` +
``wp.synchronize_device`` on CUDA; nothing on CPU) so the wall times are attributable, and each stage is
also a ``torch.profiler.record_function`` range so a chrome trace shows the same names. ``sync=False``
keeps the ranges without the synchronisation (``benchmarks/diag/diag_gpu_idle.py``: where a real step leaves
the GPU idle).

Nested stages are allowed; a stage's time includes its children (``profile`` reports both).
"""

from __future__ import annotations

import contextlib
import time
from collections import defaultdict

import torch


class StageTimers:
    def __init__(self, enabled: bool = False, device: torch.device | str = "cpu", sync: bool = True):
        self.enabled = enabled
        self.device = torch.device(device)
        # sync=False: label-only mode -- every stage is still a record_function range (so a torch.profiler
        # trace of real, unsynchronised steps shows the stage names) and its host time is summed, but no
        # boundary waits for the device, so the times are host enqueue times, not device times
        self.sync = bool(sync)
        self.totals = defaultdict(float)  # seconds
        self.counts = defaultdict(int)
        self._stack = []

    def _sync(self):
        if self.sync and self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            try:
                from adele.ops._wp import wp

                wp.synchronize_device(f"cuda:{self.device.index or 0}")
            except Exception:  # noqa: BLE001
                pass

    @contextlib.contextmanager
    def _timed(self, name: str):
        self._sync()
        t0 = time.perf_counter()
        self._stack.append(name)
        try:
            with torch.profiler.record_function(name):
                yield
        finally:
            self._sync()
            self._stack.pop()
            self.totals[name] += time.perf_counter() - t0
            self.counts[name] += 1

    def __call__(self, name: str):
        """Context manager timing stage ``name`` (a no-op when disabled)."""
        if not self.enabled:
            return contextlib.nullcontext()
        return self._timed(name)

    def reset(self):
        self.totals.clear()
        self.counts.clear()

    def summary(self, steps: int):
        """{stage: (mean ms per step, count)} over ``steps`` steps."""
        steps = max(steps, 1)
        return {k: (1000.0 * v / steps, self.counts[k]) for k, v in self.totals.items()}
