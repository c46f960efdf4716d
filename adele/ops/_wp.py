"""Torch <-> Warp glue shared by every kernel wrapper in :mod:`adele.ops`.

- :func:`wp_module` returns the initialised ``warp`` module (one ``wp.init``).
- :func:`check` validates a tensor argument and raises ``ValueError``/``TypeError`` naming it.
- :func:`to_wp` views a contiguous torch tensor as a Warp array without a copy.
- :func:`torch_stream` is the (cached) Warp stream wrapping torch's current CUDA stream of a device.
- :func:`launch_ctx` is a context manager that makes Warp launch on torch's current CUDA stream
  (no-op on CPU), so kernels order correctly with torch work.
- :func:`cpu_launch_threads` / :func:`run_parallel` split CPU work over threads: Warp runs a CPU launch
  serially on the calling thread but releases the GIL inside the kernel, so launches over disjoint parts
  of a problem, issued from several threads, run on several cores.

Conventions: see docs/conventions.md.
"""

from __future__ import annotations

import contextlib
import threading
from concurrent.futures import ThreadPoolExecutor

import torch

from ..device import env_thread_count, init_warp

wp = init_warp()

#: ctypes type of a Warp array kernel argument -- what ``wp.from_torch(t, return_ctype=True)`` returns and
#: what a recorded ``wp.Launch`` takes in ``set_param_at_index_from_ctype``; taken from that public call
#: rather than Warp's private ``warp._src.types`` (whose layout can move between Warp versions)
ARRAY_T = type(wp.from_torch(torch.zeros(1), return_ctype=True))


def array_desc(t: torch.Tensor, inner: int = 0):
    """Warp array descriptor of tensor ``t`` without a ``wp.array`` (fast path for cached launches).

    ``inner=0``: an array with ``t``'s shape and strides (any strides); ``inner=k``: a 1-D array of
    length-k vectors over ``t`` [N,k] whose rows are contiguous. Holds no reference to ``t``: only
    for arguments of a launch issued while ``t`` is alive (stream order does the rest on CUDA)."""
    a = _new_array_t(ARRAY_T)  # ctypes zero-fills: grad = 0, flags = 0
    a.data = t.data_ptr()
    es = t.element_size()
    if inner:
        a.ndim = 1
        a.shape[0] = t.shape[0]
        a.strides[0] = t.stride(0) * es
    else:
        nd = a.ndim = t.dim()
        shape, strides, sh, st = t.shape, t.stride(), a.shape, a.strides
        for i in range(nd):
            sh[i] = shape[i]
            st[i] = strides[i] * es
    return a


_new_array_t = ARRAY_T.__new__


def null_array_desc():
    """Descriptor of a null (None) array argument."""
    return ARRAY_T(0, 0, 1, (0,), (0,))


def wp_module():
    return wp


def wp_device(t: torch.Tensor) -> str:
    return "cpu" if t.device.type == "cpu" else f"cuda:{t.device.index or 0}"


def check(name: str, t, dtype=None, ndim=None, shape=None, device=None, contiguous=True) -> torch.Tensor:
    """Validate tensor ``name``. ``shape`` may contain ``None`` wildcards. Returns ``t``."""
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(t).__name__}")
    if dtype is not None:
        dtypes = dtype if isinstance(dtype, (tuple, list)) else (dtype,)
        if t.dtype not in dtypes:
            raise TypeError(f"{name}: expected dtype {' or '.join(str(d) for d in dtypes)}, got {t.dtype}")
    if ndim is not None:
        ndims = ndim if isinstance(ndim, (tuple, list)) else (ndim,)
        if t.dim() not in ndims:
            raise ValueError(f"{name}: expected {' or '.join(map(str, ndims))} dimensions, got shape {tuple(t.shape)}")
    if shape is not None:
        if t.dim() != len(shape) or any(s is not None and s != d for s, d in zip(shape, t.shape)):
            want = "[" + ",".join("*" if s is None else str(s) for s in shape) + "]"
            raise ValueError(f"{name}: expected shape {want}, got {list(t.shape)}")
    if device is not None and t.device != torch.device(device):
        raise ValueError(f"{name}: expected a tensor on {device}, got one on {t.device}")
    if contiguous and not t.is_contiguous():
        raise ValueError(f"{name}: tensor must be contiguous (call .contiguous())")
    return t


def to_wp(t: torch.Tensor, dtype=None, requires_grad: bool = False):
    """Zero-copy Warp view of contiguous tensor ``t`` (optionally reinterpreted as ``dtype``, e.g.
    ``wp.vec3`` for a [N,3] float32 tensor). ``requires_grad`` allocates a Warp-owned gradient."""
    a = wp.from_torch(t.detach(), dtype=dtype, requires_grad=False)
    if requires_grad:
        a.requires_grad = True  # Warp-owned zeroed grad buffer (never an alias of a torch .grad)
    return a


_STREAMS: dict = {}


def torch_stream(device: torch.device):
    """Warp stream wrapping torch's current CUDA stream on ``device``, cached per stream handle (creating
    one per launch costs host time); None on CPU."""
    if device.type != "cuda":
        return None
    ts = torch.cuda.current_stream(device)
    key = (ts.device_index, ts.cuda_stream)
    st = _STREAMS.get(key)
    if st is None:
        st = _STREAMS[key] = wp.stream_from_torch(ts)
    return st


@contextlib.contextmanager
def launch_ctx(t: torch.Tensor):
    """Run Warp launches on torch's current stream of ``t``'s device (no-op on CPU)."""
    if t.device.type == "cuda":
        with wp.ScopedStream(torch_stream(t.device)):
            yield
    else:
        yield


def cpu_launch_threads() -> int:
    """Threads for CPU Warp launches that :func:`run_parallel` may split: ``ADELE_CPU_LAUNCH_THREADS``,
    an integer >= 1 (default 1: no splitting). Opt-in because it is unproven end to end: on the 2-core
    development VM the split hash-grid forward of 2^16 points ran in 57-58 ms instead of 103-132 ms
    (minima of repeated runs), but four demo trainings with the split were as fast as four without it,
    within that VM's run-to-run spread of about 8%, with or without ``OMP_WAIT_POLICY=PASSIVE`` (torch's
    OpenMP threads spin after each op by default, taking the cores the split threads need)."""
    return env_thread_count("ADELE_CPU_LAUNCH_THREADS", 1)


_POOL: ThreadPoolExecutor | None = None
_POOL_LOCK = threading.Lock()
_WARM: set = set()


def run_parallel(tasks, key=None) -> None:
    """Run callables ``tasks`` (CPU Warp launches over disjoint outputs) concurrently: the first on the
    calling thread, the others on a shared pool; returns when all are done and re-raises the first
    error. ``key`` names the kernels involved: the first call with a new key runs the tasks one after
    the other (the first launch of a Warp module loads it, which is not done from two threads)."""
    if len(tasks) <= 1 or (key is not None and key not in _WARM):
        for t in tasks:
            t()
        if key is not None:
            _WARM.add(key)
        return
    global _POOL
    with _POOL_LOCK:
        if _POOL is None or _POOL._max_workers < len(tasks) - 1:
            if _POOL is not None:
                _POOL.shutdown(wait=False)
            _POOL = ThreadPoolExecutor(max_workers=len(tasks) - 1, thread_name_prefix="adele-cpu-launch")
        pool = _POOL
    futures = [pool.submit(t) for t in tasks[1:]]
    err = None
    try:
        tasks[0]()
    except BaseException as e:  # noqa: BLE001 -- wait for the others before raising
        err = e
    for f in futures:
        try:
            f.result()
        except BaseException as e:  # noqa: BLE001
            err = err or e
    if err is not None:
        raise err
