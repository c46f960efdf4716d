"""Compile the Warp kernels a run will launch before it launches them, in parallel, off the main thread.

Warp compiles a module (one Python file of kernels, or one hash-grid variant) the first time one of its
kernels is launched on a device, and keeps the binary in the kernel cache (``WARP_CACHE_PATH``, see
:func:`adele.device.init_warp`). On a machine whose cache is empty that happens one module at a time in
the middle of the first training steps: on a 2-core CPU here the modules of ``configs/demo.yaml`` take
~30 s in a row, and on an H100 the Warp Delaunay module alone took ~18 s inside the first grid build.

:class:`KernelPreload` starts ``wp.force_load`` for the modules :func:`kernel_modules` names, with
several worker threads, while ``adele-train`` loads the scene; ``adele-train`` calls
:meth:`KernelPreload.wait` before it calls the trainer, so no kernel is launched while a module is still
compiling, and prints :meth:`KernelPreload.summary`. With a warm
cache it costs well under a second (each module's hash is checked, nothing is compiled). The same thread
then imports ``torch._dynamo``, which the trainer's first ``torch.optim`` constructor would otherwise
import in the trainer build (1.3-1.7 s on the 2-core CPU).

Set ``ADELE_KERNEL_PRELOAD=0`` to turn it off (the modules then compile on first launch, as before).

Ahead of time, on a machine without a GPU: ``adele-kernels --config CONFIG --arch 90`` (:func:`compile_ahead`)
compiles the CUDA kernels of a config for one GPU architecture into the kernel cache (warp-lang bundles
the NVRTC compiler), e.g. on a cluster's login node before the GPU job, whose preload then only loads them.
"""
from __future__ import annotations

import logging
import os
import sys
import threading
import time

from .. import envvars

log = logging.getLogger("adele.train")

#: kernel files (Warp modules) every run with the mesh branch launches (rasterize's forward and backward,
#: antialias, interpolate, marching tets, offset sampling, SH encoding, the SDF MLP's softplus derivative)
_CORE = ("_rasterize_forward", "_rasterize_backward", "antialias", "interpolate", "_marching_tets_kernels",
         "offset_sampling", "sh_encode", "softplus_grad")


def kernel_modules(cfg, device) -> list[str]:
    """Names of the Warp modules a run of ``cfg`` on ``device`` (:class:`adele.device.Device`, torch.device
    or str) launches.

    The core mesh-branch kernels, the occupancy grid when the volumetric branch is on, the Warp
    Delaunay's modules (:data:`adele.delaunay.warp.WARP_MODULES`) when ``grid.backend`` resolves to
    ``warp`` for this device (:func:`adele.delaunay.resolve_backend`), and the hash-grid variant of ``model.backend: warp`` for this device type
    (:func:`adele.ops.hashgrid_warp.warp_module_name`)."""
    dev_type = str(getattr(device, "name", device)).split(":")[0]  # no CUDA needed: names only
    names = []
    from ..delaunay import resolve_backend

    if resolve_backend(cfg.grid.backend, dev_type) == "warp":  # first: the longest compiles start first when modules outnumber threads
        from ..delaunay.warp import WARP_MODULES

        names.extend(WARP_MODULES)  # the file's own module first: importing it defines the others
    names += [f"adele.ops.{m}" for m in _CORE]
    if cfg.render.volumetric and int(cfg.train.joint_iterations) > 0:
        names.append("adele.ops.occupancy")
    if cfg.model.backend == "warp":
        from ..ops.hashgrid_warp import warp_module_name

        names.append(warp_module_name(int(cfg.model.n_features_per_level), dev_type))
    return names




def default_workers() -> int:
    """Modules compiled at a time by default (the preload and ``adele-kernels``): min(8, CPU count)."""
    return min(8, os.cpu_count() or 1)


def warp_modules(names: list[str]) -> list:
    """The Warp modules (``wp.Module``) named by :func:`kernel_modules`, their Python files imported first
    (importing a file defines its kernels; the Delaunay file's import defines its other modules too)."""
    import importlib

    import warp as wp

    for name in names:
        if name.startswith(("adele.ops.", "adele.delaunay.")):
            importlib.import_module(name)
    return [wp.get_module(name) for name in names]


class KernelPreload:
    """Compile ``modules`` for ``device`` on a background thread (:meth:`start`, :meth:`wait`).

    ``max_workers`` threads compile modules side by side (default: ``min(8, os.cpu_count())``).
    A failure is logged and swallowed: the module then compiles (and reports its error) at its first
    launch, as without a preload."""

    def __init__(self, modules: list[str], device, max_workers: int | None = None):
        self.modules = list(modules)
        from ..device import resolve_device

        self.device = resolve_device(device).warp
        self.max_workers = max_workers if max_workers is not None else default_workers()
        self.seconds: float | None = None
        self.waited = 0.0
        self.import_seconds = 0.0  # torch._dynamo, imported after the kernels (see _run)
        self.error: BaseException | None = None
        self._thread: threading.Thread | None = None

    def start(self) -> "KernelPreload":
        from ..device import init_warp

        init_warp()  # on the calling thread: wp.init() once, before any other thread touches Warp
        self._thread = threading.Thread(target=self._run, name="adele-kernel-preload", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        import importlib

        t0 = time.perf_counter()
        try:
            import warp as wp

            wp.force_load(device=self.device, modules=warp_modules(self.modules), max_workers=self.max_workers)
        except BaseException as e:  # noqa: BLE001 -- reported by wait(); first launches compile instead
            self.error = e
        self.seconds = time.perf_counter() - t0
        t1 = time.perf_counter()
        try:
            # the trainer's first torch.optim constructor imports torch._dynamo (~800 modules: 1.3-1.7 s on
            # the 2-core CPU, all of it in the trainer build otherwise); here it overlaps the scene load
            importlib.import_module("torch._dynamo")
        except Exception:  # noqa: BLE001 -- the optimizer then imports it itself, as without this
            pass
        self.import_seconds = time.perf_counter() - t1

    def wait(self) -> tuple[float, float]:
        """Block until the preload is done. Returns (its seconds, seconds spent waiting here); a failure
        is logged as a warning (the modules then compile at their first launch)."""
        t0 = time.perf_counter()
        if self._thread is not None:
            self._thread.join()
        self.waited = time.perf_counter() - t0
        if self.error is not None:
            log.warning("kernel preload failed (%s: %s); modules compile at first launch instead",
                        type(self.error).__name__, self.error)
        return self.seconds or 0.0, self.waited

    def summary(self) -> str:
        if self.error is not None:
            return f"preload failed ({type(self.error).__name__}: {self.error}); compiled at first launch"
        return (f"{len(self.modules)} Warp modules ready on {self.device} in {self.seconds or 0.0:.1f} s "
                f"({self.max_workers} threads, while the scene loaded, then torch._dynamo imported in "
                f"{self.import_seconds:.1f} s; waited {self.waited:.1f} s)")


def preload_enabled() -> bool:
    return envvars.get("ADELE_KERNEL_PRELOAD")


def start_preload(cfg, device) -> KernelPreload | None:
    """Start compiling ``cfg``'s kernels for ``device`` (None when disabled by ``ADELE_KERNEL_PRELOAD=0``)."""
    if not preload_enabled():
        return None
    try:
        return KernelPreload(kernel_modules(cfg, device), device).start()
    except Exception as e:  # noqa: BLE001 -- never fail a run over a preload
        log.warning("kernel preload not started (%s: %s)", type(e).__name__, e)
        return None


def compile_ahead(cfg, arch: int, log=print, jobs: int | None = None) -> list[tuple[str, float]]:
    """Compile the CUDA kernels a run of ``cfg`` launches for GPU architecture ``arch`` (e.g. 90 for the
    H100 / H200, 89 for Ada, 86 for Ampere consumer cards), into the Warp kernel cache
    (``WARP_CACHE_PATH``), on any machine: warp-lang bundles NVRTC, so no GPU or driver is needed. A later
    run on a GPU of that architecture, with the same Warp version and the same adele code, finds the
    binaries there and compiles nothing (its preload then takes well under a second).

    ``jobs`` modules compile at a time on worker threads (default ``min(8, os.cpu_count())``; 1 = one
    after another): NVRTC runs outside the GIL, Warp's Python code generation does not. On the 2-core CPU
    the 15 modules of ``configs/dtu.yaml`` took 18.0 s on 2 threads against 30.9 s one after another.

    Writes CUBIN, the format Warp picks when the driver's CUDA version is older than its bundled NVRTC
    (the case on the H100 / H200 machines used here); a newer driver makes Warp prefer PTX, which
    ``WARP_CUDA_OUTPUT=ptx`` here produces instead. Returns ``[(module, seconds)]`` in the order of
    :func:`kernel_modules` (the longest first), each module's own compile time."""
    from concurrent.futures import ThreadPoolExecutor

    from ..device import init_warp

    wp = init_warp()
    use_ptx = os.environ.get("WARP_CUDA_OUTPUT", "cubin").strip().lower() == "ptx"
    names = kernel_modules(cfg, "cuda")
    mods = warp_modules(names)  # on this thread, before any compile

    def one(mod) -> float:
        t0 = time.perf_counter()
        wp.compile_aot_module(mod, arch=int(arch), use_ptx=use_ptx)
        return time.perf_counter() - t0

    jobs = max(1, int(jobs if jobs is not None else default_workers()))
    done = []
    with ThreadPoolExecutor(max_workers=jobs, thread_name_prefix="adele-kernels") as pool:
        for name, seconds in zip(names, pool.map(one, mods)):  # in order; a failure raises here
            done.append((name, seconds))
            log(f"  {name}: {seconds:.1f} s")
    return done


def main(argv=None) -> int:
    """``adele-kernels --config CONFIG --arch 90 [key=value ...]``: :func:`compile_ahead`."""
    import argparse

    from ..config import ConfigError, load_config

    ap = argparse.ArgumentParser(
        prog="adele-kernels",
        description="Compile the CUDA kernels of a config for a GPU architecture ahead of time (no GPU needed) "
                    "into the Warp kernel cache ($WARP_CACHE_PATH, default ~/.cache/adele/warp).")
    ap.add_argument("--config", required=True, help="the run's config (its modules: grid back end, hash grid, ...)")
    ap.add_argument("--arch", type=int, required=True,
                    help="compute capability without the dot: 90 (H100, H200), 89, 86, 80, ...")
    ap.add_argument("--jobs", type=int, default=None,
                    help="modules compiled at a time (default: min(8, CPU count); 1 = one after another)")
    ap.add_argument("overrides", nargs="*", help="section.key=value, as for adele-train")
    args = ap.parse_args(argv)
    if not 50 <= args.arch <= 200:
        print(f"adele-kernels: --arch: expected a compute capability such as 90, got {args.arch}", file=sys.stderr)
        return 2
    if args.jobs is not None and args.jobs < 1:
        print(f"adele-kernels: --jobs: expected a positive number of modules at a time, got {args.jobs}", file=sys.stderr)
        return 2
    try:
        cfg = load_config(args.config, list(args.overrides))
    except (ConfigError, OSError) as e:
        print(f"adele-kernels: error: {e}", file=sys.stderr)
        return 2
    from ..device import default_cache_dir

    print(f"adele-kernels: compiling for sm_{args.arch} into {default_cache_dir()}")
    t0 = time.perf_counter()
    done = compile_ahead(cfg, args.arch, jobs=args.jobs)
    print(f"adele-kernels: {len(done)} Warp modules in {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
