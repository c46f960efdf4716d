"""The one launch path of the ops: Warp kernels launched from torch tensors, and per-thread scratch.

- :class:`Kernel` wraps a ``@wp.kernel``: ``K(dim, args, device)`` launches it on ``device``, on torch's
  current CUDA stream, by replaying a ``wp.Launch`` recorded once per thread, device and block size whose
  parameters are set from raw array descriptors of the tensors (no ``wp.array`` objects, no argument
  packing, no stream scope). ``wp.launch`` with ``wp.from_torch`` views costs ~10x more host time per
  launch, which bounds small workloads and a training step of many small launches.
- :func:`workspace`: a scratch tensor for one call's temporaries, kept per thread on the CPU.
- :func:`array_desc` / :data:`ARRAY_T`: the ctypes descriptor of a Warp array over a tensor; a
  :class:`Kernel` takes ready descriptors too (tables bound once, e.g. the hash grid's levels).
- :func:`torch_stream` / :func:`launch_ctx`: torch's current stream as a Warp stream, for Warp's own
  utilities (``wp.utils.array_scan``).
- :func:`cpu_launch_threads` / :func:`run_parallel`: split CPU work over threads. Warp runs a CPU launch
  serially on the calling thread but drops the GIL inside the kernel, so launches over disjoint parts of a
  problem, issued from several threads, run on several cores.

Conventions: see docs/conventions.md.
"""

from __future__ import annotations

import contextlib
import threading
from concurrent.futures import ThreadPoolExecutor

import torch

from .. import envvars
from ._wp import wp

__all__ = ["Kernel", "workspace", "ARRAY_T", "array_desc", "null_array_desc", "torch_stream", "launch_ctx",
           "cpu_launch_threads", "run_parallel"]

#: ctypes type of a Warp array kernel argument -- what ``wp.from_torch(t, return_ctype=True)`` returns and
#: what a recorded ``wp.Launch`` takes in ``set_param_at_index_from_ctype``; taken from that public call
#: rather than Warp's private ``warp._src.types`` (whose layout can move between Warp versions)
ARRAY_T = type(wp.from_torch(torch.zeros(1), return_ctype=True))
_new_array_t = ARRAY_T.__new__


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


def null_array_desc():
    """Descriptor of a null (None) array argument."""
    return ARRAY_T(0, 0, 1, (0,), (0,))


_NULL = null_array_desc()


def _param_desc(t: torch.Tensor, ndim: int, size: int, length: int, name: str):
    """Descriptor of tensor ``t`` for an array parameter of ``ndim`` dimensions whose elements take ``size``
    bytes (``length`` scalars for a vector type, else 0).

    1-D: a contiguous tensor of any shape is its bytes as ``size``-byte elements (e.g. a float32
    ``[B, H, W, 4]`` tensor for ``wp.array(dtype=wp.vec4)``); otherwise a 1-D tensor of such elements or a
    2-D ``[N, length]`` one with contiguous rows, with its row stride. n-D: a tensor of ``ndim`` dimensions,
    or of ``ndim + 1`` whose last (contiguous) dimension is the vector, with its strides (any, stride 0
    included)."""
    d = _new_array_t(ARRAY_T)
    d.data = t.data_ptr()
    es = t.element_size()
    if ndim == 1:
        d.ndim = 1
        if t.is_contiguous():
            d.shape[0] = t.numel() * es // size
            d.strides[0] = size
            return d
        if (t.dim() == 1 and es == size) or (t.dim() == 2 and t.stride(1) == 1 and t.shape[1] * es == size):
            d.shape[0] = t.shape[0]
            d.strides[0] = t.stride(0) * es
            return d
        raise ValueError(f"{name}: a 1-D array argument must be contiguous or have contiguous rows, "
                         f"got shape {list(t.shape)}, strides {t.stride()}")
    nd = t.dim()
    if nd == ndim + 1 and length and t.shape[-1] == length and t.stride(-1) == 1:
        nd = ndim
    elif nd != ndim:
        raise ValueError(f"{name}: expected a {ndim}-D array argument, got shape {list(t.shape)}")
    d.ndim = ndim
    shape, strides = t.shape, t.stride()
    for i in range(ndim):
        d.shape[i] = shape[i]
        d.strides[i] = strides[i] * es
    return d


_UNSET = object()


class Kernel:
    """Launches Warp kernel ``kernel`` from torch tensors with little host overhead (module docstring).

    ``K(dim, args, device, block_dim=256)``: ``args`` follow the kernel signature -- for an array
    parameter a tensor (viewed as the parameter's dtype and dimensions, see :func:`_param_desc`), None (a
    null array) or a ready :data:`ARRAY_T` descriptor; for a scalar parameter a Python number, or a Warp
    value (a ``wp.vec3``, ...). ``device`` is a :class:`torch.device`; CUDA launches run on torch's current
    stream. With ``adjoint=True`` the launch runs the kernel's adjoint and ``args`` holds the forward
    arguments followed by the adjoint ones (Warp's ``inputs`` then ``adj_inputs``).

    The launch is recorded on the first call per thread, device and ``block_dim`` (that call pays one
    ``wp.launch``, which also loads the module) and replayed afterwards; only the parameters that changed
    since the previous launch are set again (torch's caching allocators often hand out the same buffers).
    A descriptor holds no reference to its tensor: the caller keeps the tensors alive until the launch is
    issued (stream order does the rest on CUDA)."""

    def __init__(self, kernel, adjoint: bool = False):
        self.kernel = kernel
        self.adjoint = bool(adjoint)
        spec = []  # per parameter: None (scalar) or (ndim, bytes per element, vector length)
        for a in kernel.adj.args:
            if wp.types.is_array(a.type):
                dt = a.type.dtype
                spec.append((a.type.ndim, wp.types.type_size_in_bytes(dt), getattr(dt, "_length_", 0)))
            else:
                spec.append(None)
        self.n = len(spec)
        self.spec = spec * 2 if self.adjoint else spec
        self._local = threading.local()

    @property
    def key(self) -> str:
        return self.kernel.key

    def _record(self, dim, args, device: torch.device, block_dim: int):
        wdev = "cpu" if device.type == "cpu" else f"cuda:{device.index or 0}"
        vals = [None if sp is not None else a for a, sp in zip(args, self.spec)]  # arrays: set below
        n = self.n
        if self.adjoint:
            cmd = wp.launch(self.kernel, dim=dim, inputs=vals[:n], adj_inputs=vals[n:], adjoint=True, device=wdev,
                            block_dim=block_dim, record_cmd=True)
        else:
            cmd = wp.launch(self.kernel, dim=dim, inputs=vals, device=wdev, block_dim=block_dim, record_cmd=True)
        return [cmd, dim, [_UNSET] * len(self.spec)]

    def __call__(self, dim, args, device: torch.device, block_dim: int = 256) -> None:
        if len(args) != len(self.spec):
            raise TypeError(f"{self.kernel.key}: expected {len(self.spec)} arguments, got {len(args)}")
        cmds = getattr(self._local, "cmds", None)
        if cmds is None:
            cmds = self._local.cmds = {}
        key = (device.type, device.index or 0, block_dim)
        entry = cmds.get(key)
        if entry is None:
            entry = cmds[key] = self._record(dim, args, device, block_dim)
        cmd, last_dim, last = entry
        if dim != last_dim:
            cmd.set_dim(dim)
            entry[1] = dim
        n = self.n
        for i, (a, sp) in enumerate(zip(args, self.spec)):
            if sp is None:  # scalar
                if isinstance(a, (int, float)):
                    if a != last[i]:
                        cmd.set_param_at_index_from_ctype(i % n, a, adjoint=i >= n)
                        last[i] = a
                else:  # a Warp value (vector, ...): packed by Warp
                    cmd.set_param_at_index(i % n, a, adjoint=i >= n)
            elif a is None or isinstance(a, ARRAY_T):
                a = _NULL if a is None else a
                if a is not last[i]:
                    cmd.set_param_at_index_from_ctype(i % n, a, adjoint=i >= n)
                    last[i] = a
            else:
                k = (a.data_ptr(), a.dtype, a.shape, a.stride())
                if k != last[i]:
                    cmd.set_param_at_index_from_ctype(i % n, _param_desc(a, *sp, self.kernel.key), adjoint=i >= n)
                    last[i] = k
        if device.type == "cuda":
            cmd.launch(torch_stream(device))
        else:
            cmd.launch()


_WS = threading.local()


def workspace(name: str, shape, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """Scratch tensor for temporaries of one call (contents undefined). On CPU the memory is kept per thread
    and reused across calls: fresh multi-megabyte allocations cost ~0.3 ms/MB in page faults. On CUDA torch's
    caching allocator already does this, so a plain ``torch.empty`` is returned."""
    n = 1
    for d in shape:
        n *= int(d)
    if device.type != "cpu" or n * torch.empty((), dtype=dtype).element_size() > (256 << 20):
        return torch.empty(shape, dtype=dtype, device=device)
    cache = getattr(_WS, "bufs", None)
    if cache is None:
        cache = _WS.bufs = {}
    buf = cache.get((name, dtype))
    if buf is None or buf.numel() < n:
        buf = torch.empty(max(n, 1), dtype=dtype)
        cache[(name, dtype)] = buf
    return buf[:n].view(shape)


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
    """Threads for CPU Warp launches that :func:`run_parallel` may split: ``ADELE_CPU_LAUNCH_THREADS``, an
    integer >= 1 (default 1: no splitting). Opt-in because it is unproven end to end: on a 2-core machine the
    split hash-grid forward of 2^16 points ran in 57-58 ms instead of 103-132 ms (minima of repeated runs),
    but four demo trainings with the split were as fast as four without it, within that machine's run-to-run
    spread of about 8%, with or without ``OMP_WAIT_POLICY=PASSIVE`` (torch's OpenMP threads spin after each
    op by default, taking the cores the split threads need)."""
    return envvars.get("ADELE_CPU_LAUNCH_THREADS")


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
