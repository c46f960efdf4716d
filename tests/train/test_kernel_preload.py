"""adele.train.kernel_preload: which Warp modules a config needs, and a preload that cannot fail a run."""

import logging

import pytest

from adele.config import load_config
from adele.train import kernel_preload as kp


def cfg_of(*overrides):
    return load_config("configs/demo.yaml", list(overrides))


def test_kernel_modules_follow_the_config():
    base = kp.kernel_modules(cfg_of(), "cpu")
    assert "adele.ops._marching_tets_kernels" in base and "adele.ops._rasterize_forward" in base
    assert "adele.ops.occupancy" in base  # demo: volumetric branch on
    assert "adele.delaunay.warp" not in base  # demo: scipy Delaunay
    from adele.ops import hashgrid_warp as hw

    assert hw.warp_module_name(2, "cpu") in base  # the CPU variant (levels per thread etc. of tuning.HASHGRID["cpu"])
    assert "adele.ops.occupancy" not in kp.kernel_modules(cfg_of("render.volumetric=false"), "cpu")
    from adele.delaunay.warp import WARP_MODULES

    dl = kp.kernel_modules(cfg_of("grid.backend=warp"), "cpu")
    assert len(WARP_MODULES) > 1 and WARP_MODULES[0] == "adele.delaunay.warp"
    assert dl[:len(WARP_MODULES)] == list(WARP_MODULES)  # the file's module first, then its parts
    assert not any(n.startswith("adele_hashgrid") for n in kp.kernel_modules(cfg_of("model.backend=torch"), "cpu"))
    cuda = kp.kernel_modules(cfg_of(), "cuda")  # names only: nothing is compiled
    assert hw.warp_module_name(2, "cuda") in cuda and hw.warp_module_name(2, "cpu") not in cuda


def test_preload_compiles_the_modules():
    import warp as wp

    names = ["adele.ops.softplus_grad", "adele.ops.sh_encode"]
    p = kp.KernelPreload(names, "cpu", max_workers=2).start()
    sec, waited = p.wait()
    assert p.error is None and sec >= 0.0 and waited >= 0.0
    assert all(any(wp.get_module(n).execs) for n in names)
    assert p.summary().startswith("2 Warp modules ready on cpu")


def test_a_failed_preload_is_a_warning(caplog):
    p = kp.KernelPreload(["adele.ops.no_such_module"], "cpu").start()
    with caplog.at_level(logging.WARNING, logger="adele.train"):
        p.wait()
    assert isinstance(p.error, ModuleNotFoundError)
    assert "kernel preload failed" in caplog.text and "compiled at first launch" in p.summary()


@pytest.mark.parametrize("value, on", [("0", False), ("off", False), ("1", True), ("", True)])
def test_preload_switch(monkeypatch, value, on):
    monkeypatch.setenv("ADELE_KERNEL_PRELOAD", value)
    p = kp.start_preload(cfg_of("model.backend=torch", "render.volumetric=false"), "cpu")
    assert (p is not None) == on
    if p is not None:
        p.wait()


def test_delaunay_modules_each_hold_kernels():
    """The Warp Delaunay's kernels are spread over several modules (parallel cold compile); every name in
    WARP_MODULES must hold kernels, or the preload would compile an empty module and the real one would
    still compile at its first launch."""
    import warp as wp

    from adele.delaunay import search, star
    from adele.delaunay import warp as dw

    counts = {n: len(wp.get_module(n).kernels) for n in dw.WARP_MODULES}
    assert all(c > 0 for c in counts.values()), counts
    assert star._k_star.module.name == "adele_delaunay_star" and search._k_quantize.module.name == dw.WARP_MODULES[0]
    assert dw.WARP_MODULES[0] == dw.__name__  # the host module: importing it defines the others


def test_every_delaunay_kernel_is_in_a_preloaded_module():
    """Every kernel of adele/delaunay/ names one of WARP_MODULES in its decorator: a bare @wp.kernel in a
    file other than warp.py would open a Warp module of its own (named after the file), which the preload
    does not compile."""
    import importlib
    import pkgutil

    import warp as wp

    import adele.delaunay as pkg
    from adele.delaunay.warp import WARP_MODULES

    kernels = {}
    for info in pkgutil.iter_modules(pkg.__path__):
        mod = importlib.import_module(f"{pkg.__name__}.{info.name}")
        kernels.update({k.key: k for k in vars(mod).values() if isinstance(k, wp.Kernel)})
    assert len(kernels) == sum(len(wp.get_module(n).kernels) for n in WARP_MODULES)
    assert {k.module.name for k in kernels.values()} == set(WARP_MODULES)


def test_compile_ahead_writes_sm90_binaries_without_a_gpu(monkeypatch, capsys):
    """adele-kernels compiles a config's CUDA modules for a given architecture on a CPU-only machine (NVRTC
    ships in warp-lang) into the kernel cache, where a GPU run of that architecture finds them."""
    import glob
    import os

    import warp as wp

    monkeypatch.setattr(kp, "kernel_modules", lambda cfg, device: ["adele.ops.softplus_grad"])
    assert kp.main(["--config", "configs/demo.yaml", "--arch", "90"]) == 0
    out = capsys.readouterr().out
    assert "compiling for sm_90" in out and "1 Warp modules" in out
    found = glob.glob(os.path.join(wp.config.kernel_cache_dir, "wp_adele.ops.softplus_grad_*", "*.sm90.cubin"))
    assert found, os.listdir(wp.config.kernel_cache_dir)
    assert kp.main(["--config", "configs/demo.yaml", "--arch", "9"]) == 2  # not a compute capability
    assert kp.main(["--config", "configs/no_such.yaml", "--arch", "90"]) == 2
    assert kp.main(["--config", "configs/demo.yaml", "--arch", "90", "--jobs", "0"]) == 2


def test_compile_ahead_on_threads_reports_every_module_in_order(monkeypatch):
    import glob
    import os

    import warp as wp

    names = ["adele.ops.sh_encode", "adele.ops.softplus_grad"]
    monkeypatch.setattr(kp, "kernel_modules", lambda cfg, device: list(names))
    from adele.config import load_config

    lines = []
    done = kp.compile_ahead(load_config("configs/demo.yaml"), 90, log=lines.append, jobs=2)
    assert [n for n, _ in done] == names and all(sec >= 0 for _, sec in done)
    assert [ln.split(":")[0].strip() for ln in lines] == names
    for n in names:
        assert glob.glob(os.path.join(wp.config.kernel_cache_dir, f"wp_{n}_*", "*.sm90.cubin")), n


@pytest.mark.slow
def test_preload_imports_what_the_optimizer_would():
    # a fresh interpreter: torch._dynamo is imported by the preload thread, so the trainer's first
    # torch.optim constructor no longer pays for it in the trainer build
    import subprocess
    import sys

    code = (
        "import sys, time, torch\n"
        "assert 'torch._dynamo' not in sys.modules\n"
        "from adele.train import kernel_preload as kp\n"
        "p = kp.KernelPreload([], 'cpu').start(); p.wait()\n"
        "assert p.error is None and 'torch._dynamo' in sys.modules, p.summary()\n"
        "t = time.perf_counter(); torch.optim.AdamW([torch.nn.Parameter(torch.zeros(2))], lr=1e-3)\n"
        "print(p.import_seconds, time.perf_counter() - t, p.summary())\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    imp, adam, summary = out.stdout.split(maxsplit=2)
    assert float(imp) > float(adam) and "torch._dynamo imported in" in summary
