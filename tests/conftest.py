"""Shared pytest fixtures and helpers for adele's tests.

- ``WARP_CACHE_PATH`` defaults to ``~/.cache/adele/warp`` (set before Warp is imported) so compiled
  kernels persist between test runs.
- ``DEVICES``: ``["cpu"]`` plus ``"cuda"`` when torch sees a GPU; ``parametrize_devices`` is the
  matching ``pytest.mark.parametrize("device", DEVICES)`` and the ``devices`` fixture returns the list.
  Import them with ``from tests.conftest import DEVICES, parametrize_devices``.
- ``shared_data``: path of the shared real data (``$ADELE_SHARED_DATA``, ``/work/shared/data`` or
  ``<repo>/../shared/data``); the test is skipped when it is absent. ``lego_dir`` / ``dtu_dir`` point at
  the two scenes in it (skipping when that scene is missing).
- ``demo_scene_dir`` / ``demo_scene``: a small embedded synthetic scene generated once per session.
- ``warp_repair_calls``: the ``prev_tets`` argument of every ``adele.delaunay.warp.repair`` call
  made during the test (the repair itself still runs).
"""

from __future__ import annotations

import os

os.environ.setdefault("WARP_CACHE_PATH", os.path.join(os.path.expanduser("~"), ".cache", "adele", "warp"))

import pytest  # noqa: E402
import torch  # noqa: E402

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
parametrize_devices = pytest.mark.parametrize("device", DEVICES)
requires_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")

LEGO = "nerf_synthetic_lego_200"
DTU = "dtu_scan24_400x300"


def find_shared_data():
    """The shared data folder, or None: $ADELE_SHARED_DATA, /work/shared/data, <repo>/../shared/data."""
    cands = [os.environ.get("ADELE_SHARED_DATA"), "/work/shared/data", os.path.join(REPO_ROOT, "..", "shared", "data")]
    for c in cands:
        if c and os.path.isdir(c):
            return os.path.abspath(c)
    return None


@pytest.fixture
def devices():
    return list(DEVICES)


@pytest.fixture(scope="session")
def shared_data():
    d = find_shared_data()
    if d is None:
        pytest.skip("shared data not found (set ADELE_SHARED_DATA or provide ../shared/data)")
    return d


@pytest.fixture(scope="session")
def lego_dir(shared_data):
    d = os.path.join(shared_data, LEGO)
    if not os.path.isfile(os.path.join(d, "transforms_train.json")):
        pytest.skip(f"{LEGO} not in {shared_data}")
    return d


@pytest.fixture(scope="session")
def dtu_dir(shared_data):
    d = os.path.join(shared_data, DTU)
    if not os.path.isfile(os.path.join(d, "cameras_sphere.npz")):
        pytest.skip(f"{DTU} not in {shared_data}")
    return d


DEMO_TEST_PARAMS = dict(views=8, test_views=2, width=48, height=40, seed=3, gt_points=20000)


@pytest.fixture(scope="session")
def demo_scene_dir(tmp_path_factory):
    """A small synthetic scene (8 + 2 views, 48x40 px, 20k GT points) in Blender format."""
    from adele.data.synthetic import SyntheticParams, generate

    d = str(tmp_path_factory.mktemp("demo") / "scene")
    return generate(d, SyntheticParams(**DEMO_TEST_PARAMS))


@pytest.fixture(scope="session")
def demo_scene(demo_scene_dir):
    """The small synthetic scene loaded through :func:`adele.data.load_scene` (a :class:`Scene`)."""
    from adele.config import DataConfig
    from adele.data import load_scene

    p = DEMO_TEST_PARAMS
    cfg = DataConfig(
        format="synthetic",
        path=demo_scene_dir,
        synthetic_views=p["views"],
        synthetic_test_views=p["test_views"],
        synthetic_width=p["width"],
        synthetic_height=p["height"],
        synthetic_seed=p["seed"],
        synthetic_gt_points=p["gt_points"],
    )
    return load_scene(cfg)


@pytest.fixture
def warp_repair_calls(monkeypatch):
    from adele.delaunay import warp as dw

    seen = []
    real = dw.repair

    def spy(points, prev_tets, **k):
        seen.append(prev_tets)
        return real(points, prev_tets, **k)

    monkeypatch.setattr(dw, "repair", spy)
    return seen


@pytest.fixture(scope="session")
def finished_run(tmp_path_factory):
    """A finished 60-iteration run of the tiny test configuration (tests/train/test_trainer.py's TINY, 32x32 px)
    with checkpoints at iterations 30 and 60, ``mesh.ply`` and ``metrics.json``: one per test session,
    shared by the viewer, video and export tests. Returns the run directory."""
    from tests.train.test_trainer import tiny_cfg

    from adele.data import load_scene
    from adele.train.loop import train

    run = str(tmp_path_factory.mktemp("finished") / "run")
    cfg = tiny_cfg("train.iterations=60", "train.joint_iterations=40", "train.anneal_start=10",
                   "train.anneal_end=40", "train.checkpoint_every=30")
    scene = load_scene(cfg.data, run)  # the scene inside the run directory, as adele-train does
    assert train(cfg, scene, "cpu", run, progress=False).status == "completed"
    return run
