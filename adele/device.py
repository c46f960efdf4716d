"""One place that maps a user device string (``cpu``, ``cuda``, ``cuda:N``) to torch and Warp.

Warp is initialised exactly once (:func:`init_warp`). The kernel cache lives where the environment
variable ``WARP_CACHE_PATH`` points, else in ``~/.cache/adele/warp`` so compiled kernels persist
between runs (a cold compile costs ~1.6 s per kernel module on CPU).
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass

import torch

_WARP_READY = False


class DeviceError(RuntimeError):
    """A requested device is malformed or not present on this machine."""


@dataclass(frozen=True)
class Device:
    """A resolved compute device: ``torch`` is a :class:`torch.device`, ``warp`` the Warp alias."""

    name: str
    torch: torch.device
    warp: str

    @property
    def is_cuda(self) -> bool:
        return self.torch.type == "cuda"


def default_cache_dir() -> str:
    return os.environ.get("WARP_CACHE_PATH") or os.path.join(os.path.expanduser("~"), ".cache", "adele", "warp")


def init_warp(quiet: bool = True):
    """Import and initialise Warp once, with a persistent kernel cache. Returns the ``warp`` module."""
    global _WARP_READY
    import warp as wp

    if not _WARP_READY:
        cache = default_cache_dir()
        os.makedirs(cache, exist_ok=True)
        wp.config.kernel_cache_dir = cache
        if quiet:
            wp.config.log_level = wp.LOG_WARNING  # no start-up banner
        wp.init()
        _WARP_READY = True
    return wp


def resolve_device(spec: str | torch.device | Device | None = "cpu") -> Device:
    """Resolve ``cpu`` / ``cuda`` / ``cuda:N`` (or a torch device) into a :class:`Device`.

    Raises :class:`DeviceError` naming the request when CUDA is asked for and absent, or when the
    index is out of range, or the string is not understood.
    """
    if isinstance(spec, Device):
        return spec
    if spec is None:
        spec = "cpu"
    s = str(spec).strip().lower()
    if s == "cpu":
        return Device("cpu", torch.device("cpu"), "cpu")
    m = re.fullmatch(r"cuda(?::(\d+))?", s)
    if not m:
        raise DeviceError(f"unknown device {spec!r}: expected 'cpu', 'cuda' or 'cuda:N'")
    if not torch.cuda.is_available():
        raise DeviceError(
            f"device {spec!r} was requested but torch sees no CUDA GPU on this machine "
            "(CPU-only torch build or no driver); use --device cpu"
        )
    idx = int(m.group(1)) if m.group(1) is not None else torch.cuda.current_device()
    n = torch.cuda.device_count()
    if idx >= n:
        raise DeviceError(f"device {spec!r} was requested but only {n} CUDA device(s) are present")
    wp = init_warp()
    if not wp.is_cuda_available():
        raise DeviceError(f"device {spec!r}: torch sees CUDA but Warp does not (driver too old for warp-lang?)")
    return Device(f"cuda:{idx}", torch.device("cuda", idx), f"cuda:{idx}")


def cpu_name() -> str:
    """The CPU model from /proc/cpuinfo (Linux), else ``platform.processor()`` or 'cpu'."""
    import platform

    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "cpu"


def device_name(dev: Device) -> str:
    """Human-readable hardware name (GPU model or 'cpu'), for benchmark output and metrics."""
    if dev.is_cuda:
        return torch.cuda.get_device_name(dev.torch)
    import platform

    return platform.processor() or platform.machine() or "cpu"


def peak_memory(dev: torch.device) -> dict:
    """High-water marks in MiB: ``torch_cuda_peak_mb`` (torch's CUDA allocator, since the last
    ``torch.cuda.reset_peak_memory_stats``) and ``warp_mempool_peak_mb`` (Warp's CUDA mempool) on a CUDA
    device, and ``process_peak_rss_mb`` (the process's peak resident set, Linux) everywhere."""
    dev = torch.device(dev)
    out = {}
    if dev.type == "cuda":
        out["torch_cuda_peak_mb"] = torch.cuda.max_memory_allocated(dev) / 2**20
        try:
            wp = init_warp()
            d = f"cuda:{dev.index or 0}"
            if wp.is_mempool_enabled(d):
                out["warp_mempool_peak_mb"] = wp.get_mempool_used_mem_high(d) / 2**20
        except Exception:  # noqa: BLE001 - Warp missing or too old: torch's figure alone
            pass
    try:
        import resource

        out["process_peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    except Exception:  # noqa: BLE001 - not on Linux
        pass
    return out


class PendingInt:
    """A device integer (0-dim tensor) to read on the host later without draining the queue: on CUDA it is
    copied to pinned memory without blocking, with an event recorded behind the copy on the current stream;
    :meth:`value` waits for that event only, not for the work queued after it (on the CPU the value is
    already there). Used where a variable-size output needs its size while the device still has other
    queued work to do: the mesh renderer's covered-pixel count, the ray marcher's sample total."""

    def __init__(self, t: torch.Tensor):
        if t.is_cuda:
            self._host = torch.empty((), dtype=t.dtype, pin_memory=True)
            self._host.copy_(t, non_blocking=True)
            self._event = torch.cuda.Event()
            self._event.record()
        else:
            self._host, self._event = t, None

    def value(self) -> int:
        if self._event is not None:
            self._event.synchronize()
        return int(self._host)

