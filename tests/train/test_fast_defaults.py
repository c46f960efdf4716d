"""The default path is the fast path (issue 32): every shipped config takes it, and it trains the same.

- ``grid.backend: auto`` resolves to the Warp Delaunay (with repair) on CUDA and to scipy on the CPU, for
  every file in ``configs/``; the hash grid defaults to the Warp kernels; prune-with-densify is on.
- Both Delaunay back ends give the same tets on a trained grid (``benchmarks/data/demo_grid_it1000.npy``).
- On CUDA, a DTU-like run (densify, prune, rebuilds) never calls scipy while training.
"""

from __future__ import annotations

import glob
import os

import numpy as np
import pytest
import torch

from tests.conftest import DEVICES, REPO_ROOT, requires_cuda

from adele.config import load_config
from adele.delaunay import frontend as dl
from adele.model.tetgrid import TetGrid

CONFIGS = sorted(glob.glob(os.path.join(REPO_ROOT, "configs", "*.yaml")))


def test_there_are_shipped_configs():
    assert len(CONFIGS) >= 10


@pytest.mark.parametrize("path", CONFIGS, ids=[os.path.basename(p) for p in CONFIGS])
def test_every_shipped_config_takes_the_fast_path(path):
    cfg = load_config(path)
    assert cfg.grid.backend == "auto", "shipped configs leave the Delaunay back end to the device"
    assert dl.resolve_backend(cfg.grid.backend, "cuda") == "warp"
    assert dl.resolve_backend(cfg.grid.backend, "cuda:1") == "warp"
    assert dl.resolve_backend(cfg.grid.backend, torch.device("cpu")) == "scipy"
    assert cfg.grid.repair and cfg.grid.prune_with_densify
    assert cfg.model.backend == "warp"
    assert not cfg.train.tf32  # numerics-changing switches stay off until an A/B on real data (docs/performance.md)


def test_tetgrid_resolves_auto_for_its_device():
    g = TetGrid(600, cage_points=64, backend="auto", device="cpu", build=False)
    assert g.backend == "scipy"
    assert TetGrid(600, cage_points=64, backend="tetgen", device="cpu", build=False).backend == "tetgen"
    with pytest.raises(dl.TriangulationError, match="unknown triangulation back end"):
        TetGrid(600, cage_points=64, backend="qhull", device="cpu", build=False)


def test_backend_is_not_restored_from_a_checkpoint():
    """The back end is how, not what: a CUDA run's grid (warp) loaded for export on a CPU keeps scipy."""
    a = TetGrid(600, cage_points=64, backend="auto", device="cpu")
    st = a.state_dict()
    st["_extra_state"] = dict(st["_extra_state"], backend="warp")
    b = TetGrid(600, cage_points=64, backend="auto", device="cpu", build=False)
    b.load_state_dict(st)
    assert b.backend == "scipy" and torch.equal(b.tets, a.tets)


def _tet_set(tets) -> set:
    return {tuple(sorted(t)) for t in np.asarray(tets).tolist()}


@pytest.mark.slow
@pytest.mark.parametrize("device", DEVICES)
def test_scipy_and_warp_give_the_same_tets_on_a_trained_grid(device, monkeypatch):
    """The demo's trained grid (23,252 points crowded around the surface after densify / prune)."""
    p = np.load(os.path.join(REPO_ROOT, "benchmarks", "data", "demo_grid_it1000.npy"))
    monkeypatch.setenv("ADELE_WARP_DELAUNAY_DEVICE", "cuda:0" if device == "cuda" else "cpu")
    a = dl.triangulate(p, "scipy")
    b = dl.triangulate(p, "warp")
    assert b.backend == "warp" and a.backend == "scipy"
    assert len(a.tets) == len(b.tets) > 100_000
    assert _tet_set(a.tets) == _tet_set(b.tets)


@requires_cuda
def test_dtu_like_training_never_calls_scipy_on_cuda(tmp_path, monkeypatch):
    """configs/dtu.yaml's grid and schedule shape, scaled down: densify, prune and rebuilds all run on the
    Warp Delaunay (full builds and repairs); scipy's Qhull is never called."""
    from adele.data import load_scene
    from adele.train.trainer import Trainer

    calls = []

    def no_scipy(*a, **k):
        calls.append(1)
        raise AssertionError("scipy Delaunay called during CUDA training")

    monkeypatch.setattr(dl, "_run_scipy", no_scipy)
    cfg = load_config(os.path.join(REPO_ROOT, "configs", "dtu.yaml"), [
        "data.format=synthetic", "data.path=null", "data.synthetic_views=8", "data.synthetic_test_views=2",
        "data.synthetic_width=64", "data.synthetic_height=48", "data.synthetic_gt_points=20000",
        "model.n_levels=8", "model.log2_hashmap_size=15", "grid.n_init=20000", "grid.cage_points=500",
        "grid.rebuild_every=5", "grid.densify_start=10", "grid.densify_every=10", "grid.densify_until=21",
        "grid.prune_start=10", "grid.prune_every=10", "grid.max_points=40000", "train.iterations=30",
        "train.joint_iterations=20", "train.anneal_start=5", "train.anneal_end=20", "train.batch_images=2",
        "train.grad_accum=2", "render.occ_resolution=32", "render.target_samples=8192", "render.rays_max=1024"])
    scene = load_scene(cfg.data, str(tmp_path))
    tr = Trainer(cfg, scene, "cuda")
    assert tr.grid.backend == "warp" and tr.grid.repair and tr.cull_backfaces
    paths = set()
    for _ in range(cfg.train.iterations):
        tr.step()
        paths.add(tr.grid.last_rebuild_path)
    assert not calls
    assert {"repair", "full"} <= paths
    assert tr.grid.n_densify >= 2 and tr.grid.n_prune >= 1
