"""adele.train.kernel_preload: which Warp modules a config needs, and a preload that cannot fail a run."""

import logging

import pytest

from adele.config import load_config
from adele.train import kernel_preload as kp


def cfg_of(*overrides):
    return load_config("configs/demo.yaml", list(overrides))


def test_kernel_modules_follow_the_config():
    base = kp.kernel_modules(cfg_of(), "cpu")
    assert "adele.kernels.marching_tets" in base and "adele.kernels.rasterize" in base
    assert "adele.kernels.occupancy" in base  # demo: volumetric branch on
    assert "adele.kernels.delaunay_warp" not in base  # demo: scipy Delaunay
    from adele.kernels import hashgrid_warp as hw

    assert hw.warp_module_name(2, "cpu") in base  # the CPU variant (levels per thread etc. of CONFIG["cpu"])
    assert "adele.kernels.occupancy" not in kp.kernel_modules(cfg_of("render.volumetric=false"), "cpu")
    assert "adele.kernels.delaunay_warp" in kp.kernel_modules(cfg_of("grid.backend=warp"), "cpu")
    assert not any(n.startswith("adele_hashgrid") for n in kp.kernel_modules(cfg_of("model.backend=torch"), "cpu"))
    cuda = kp.kernel_modules(cfg_of(), "cuda")  # names only: nothing is compiled
    assert hw.warp_module_name(2, "cuda") in cuda and hw.warp_module_name(2, "cpu") not in cuda


def test_preload_compiles_the_modules():
    import warp as wp

    names = ["adele.kernels.softplus_grad", "adele.kernels.sh_encode"]
    p = kp.KernelPreload(names, "cpu", max_workers=2).start()
    sec, waited = p.wait()
    assert p.error is None and sec >= 0.0 and waited >= 0.0
    assert all(any(wp.get_module(n).execs) for n in names)
    assert p.summary().startswith("2 Warp modules ready on cpu")


def test_a_failed_preload_is_a_warning(caplog):
    p = kp.KernelPreload(["adele.kernels.no_such_module"], "cpu").start()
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
