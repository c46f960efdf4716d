"""Data-parallel training with torch.distributed (gloo, 2 CPU processes): one step with 2 ranks x 2 views
equals one step with 1 rank x 4 views, and after densify / prune / rebuild every rank holds the same grid."""

import os
import socket

import pytest
import torch
import torch.multiprocessing as mp

from adele.config import load_config

pytestmark = pytest.mark.slow  # two gloo processes train each time: 10-30 s on 2 cores

TINY = [
    "data.synthetic_views=8", "data.synthetic_test_views=2", "data.synthetic_width=24",
    "data.synthetic_height=24", "data.synthetic_gt_points=5000",
    "model.n_levels=4", "model.log2_hashmap_size=12", "model.base_resolution=8", "model.max_resolution=64",
    "model.backend=torch",
    "grid.n_init=1500", "grid.cage_points=200", "grid.rebuild_every=2", "grid.densify=true",
    "grid.densify_start=1", "grid.densify_every=2", "grid.densify_until=100", "grid.densify_fraction=0.2",
    "grid.max_points=4000", "grid.prune=true", "grid.prune_start=2", "grid.prune_every=2",
    "render.volumetric=false", "render.offset_sampling=false",
    "train.grad_accum=1", "train.lr_warmup=0", "train.checkpoint_every=0",
    "train.preview_every=0", "train.log_every=0",
]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _params(tr):
    return torch.cat([p.detach().reshape(-1).double() for grp in tr.optimizer.param_groups for p in grp["params"]])


def _worker(rank, world, port, scene_dir, steps, out_dir):
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(world),
                      LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    from adele.data import load_scene
    from adele.train.distributed import init_from_env, shutdown
    from adele.train.trainer import Trainer

    ctx, dev = init_from_env("cpu")
    cfg = load_config(None, TINY + [f"train.batch_images={4 // world * world}"])
    scene = load_scene(cfg.data, scene_dir)
    tr = Trainer(cfg, scene, dev, dist=ctx)
    for _ in range(steps):
        tr.step()
    torch.save({"params": _params(tr), "points": tr.grid.points.detach().clone(), "tets": tr.grid.tets.clone(),
                "n_densify": tr.grid.n_densify, "n_prune": tr.grid.n_prune},
               os.path.join(out_dir, f"w{world}_r{rank}_s{steps}.pt"))
    shutdown(ctx)


def _run(world, steps, scene_dir, out_dir):
    mp.start_processes(_worker, args=(world, _free_port(), scene_dir, steps, out_dir), nprocs=world,
                       join=True, start_method="spawn")
    return [torch.load(os.path.join(out_dir, f"w{world}_r{r}_s{steps}.pt")) for r in range(world)]


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    from adele.data import load_scene

    d = str(tmp_path_factory.mktemp("scene"))
    load_scene(load_config(None, TINY).data, d)  # generate once (cached for the workers)
    return d


def test_two_ranks_equal_one_rank_one_step(scene_dir, tmp_path):
    one = _run(1, 1, scene_dir, str(tmp_path))[0]
    two = _run(2, 1, scene_dir, str(tmp_path))
    assert torch.equal(two[0]["params"], two[1]["params"])
    assert one["params"].shape == two[0]["params"].shape
    diff = (one["params"] - two[0]["params"]).abs().max().item()
    assert diff <= 1e-5, diff
    # the step changed the parameters (the comparison is not between two untouched models)
    assert (one["params"] - _run(1, 0, scene_dir, str(tmp_path))[0]["params"]).abs().max() > 1e-4


def test_grid_events_leave_ranks_identical(scene_dir, tmp_path):
    two = _run(2, 4, scene_dir, str(tmp_path))
    assert two[0]["n_densify"] >= 1 and two[0]["n_prune"] >= 1
    assert two[0]["n_densify"] == two[1]["n_densify"] and two[0]["n_prune"] == two[1]["n_prune"]
    assert torch.equal(two[0]["points"], two[1]["points"])
    assert torch.equal(two[0]["tets"], two[1]["tets"])
    assert torch.equal(two[0]["params"], two[1]["params"])
