"""Config system: paper defaults, YAML files, ``section.key=value`` overrides, errors naming the key."""

import dataclasses
import os

import pytest

from adele.config import Config, ConfigError, load_config, load_yaml, save_config

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
CONFIGS = ["demo", "nerf_synthetic", "dtu", "bmvs"]


def test_defaults_are_paper_appendix_a():
    c = Config()
    # App. A: hash grid 16 levels, res 32..2048; 1 hidden layer of 64; colour MLP 2x64, SH degree 4
    assert (c.model.n_levels, c.model.base_resolution, c.model.max_resolution) == (16, 32, 2048)
    assert (c.model.sdf_hidden, c.model.sdf_layers, c.model.color_hidden, c.model.color_layers) == (64, 1, 64, 2)
    assert c.model.sh_degree == 4 and c.model.sphere_radius == 0.5 and c.grid.radius == 0.6
    # 250k initial points, 3000 joint + 1500 mesh-only iterations, annealing 1000..3000
    assert c.grid.n_init == 250_000 and c.train.iterations == 4500 and c.train.joint_iterations == 3000
    assert (c.train.anneal_start, c.train.anneal_end) == (1000, 3000)
    assert (c.train.lambda_mesh_start, c.train.lambda_mesh_end, c.train.lambda_vol_start, c.train.lambda_vol_end) == (
        0.5, 1.0, 0.5, 0.0)
    # densify from 2000, 50 % every 200 iterations, up to 1M points
    assert (c.grid.densify_start, c.grid.densify_every, c.grid.densify_fraction, c.grid.max_points) == (
        2000, 200, 0.5, 1_000_000)
    # 1..3 offset samples; batches of 4 images, 4 accumulation steps; AdamW betas, lrs
    assert (c.render.offset_samples_min, c.render.offset_samples_max) == (1, 3)
    assert (c.train.batch_images, c.train.grad_accum, c.train.betas) == (4, 4, (0.9, 0.99))
    assert (c.grid.lr, c.train.lr) == (1e-4, 1e-2)
    assert (c.train.lambda_photo, c.train.lambda_mask, c.train.lambda_eik) == (10.0, 1.0, 0.1)
    # volumetric: occupancy update every 16 its, <= 1280 samples per ray, 256..8192 rays
    assert (c.render.occ_update_every, c.render.max_samples_per_ray, c.render.rays_init, c.render.rays_max) == (
        16, 1280, 256, 8192)


@pytest.mark.parametrize("name", CONFIGS)
def test_shipped_configs_load_and_round_trip(name, tmp_path):
    cfg = load_config(os.path.join(REPO, "configs", f"{name}.yaml"))
    assert cfg.name == name
    out = tmp_path / "config.yaml"
    save_config(cfg, str(out))
    again = load_yaml(str(out))
    assert dataclasses.asdict(again) == dataclasses.asdict(cfg)


def test_overrides_types():
    cfg = load_config(None, ["train.iterations=12", "data.downscale=2", "data.use_masks=false",
                             "data.max_train_views=none", "train.betas=[0.8, 0.9]", "name=x",
                             "render.step_size=0.01", "data.background=black"])
    assert cfg.train.iterations == 12 and isinstance(cfg.train.iterations, int)
    assert cfg.data.downscale == 2.0 and cfg.data.use_masks is False and cfg.data.max_train_views is None
    assert cfg.train.betas == (0.8, 0.9) and cfg.name == "x" and cfg.render.step_size == 0.01
    assert cfg.data.background == "black"
    # overrides win over the file
    demo = load_config(os.path.join(REPO, "configs", "demo.yaml"), ["grid.n_init=1234"])
    assert demo.grid.n_init == 1234 and demo.data.format == "synthetic"


@pytest.mark.parametrize(
    "override, words",
    [
        ("train.iteratons=5", ["train.iteratons", "iterations"]),
        ("trian.iterations=5", ["trian", "train"]),
        ("train.iterations=abc", ["train.iterations", "integer"]),
        ("train.iterations=1.5", ["train.iterations", "integer"]),
        ("data.use_masks=maybe", ["data.use_masks", "true/false"]),
        ("model.fd_eps=big", ["model.fd_eps", "number"]),
        ("iterations", ["section.key=value"]),
        ("a.b.c=1", ["section.key=value"]),
    ],
)
def test_bad_overrides_name_the_key(override, words):
    with pytest.raises(ConfigError) as e:
        load_config(None, [override])
    for w in words:
        assert w in str(e.value)


def test_bad_files_name_the_file(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("grid:\n  n_int: 5\n")
    with pytest.raises(ConfigError, match=r"bad\.yaml.*grid\.n_int.*n_init"):
        load_config(str(bad))
    with pytest.raises(ConfigError, match="not found"):
        load_config(str(tmp_path / "missing.yaml"))
    broken = tmp_path / "broken.yaml"
    broken.write_text("train: [1, 2\n")
    with pytest.raises(ConfigError, match="broken.yaml"):
        load_config(str(broken))
    notmap = tmp_path / "notmap.yaml"
    notmap.write_text("train: 5\n")
    with pytest.raises(ConfigError, match="train"):
        load_config(str(notmap))


def test_base_inheritance(tmp_path):
    (tmp_path / "a.yaml").write_text("train:\n  iterations: 7\n  lr: 0.5\n")
    (tmp_path / "b.yaml").write_text("base: a.yaml\ntrain:\n  lr: 0.25\n")
    cfg = load_config(str(tmp_path / "b.yaml"))
    assert cfg.train.iterations == 7 and cfg.train.lr == 0.25
    (tmp_path / "c.yaml").write_text("base: d.yaml\n")
    (tmp_path / "d.yaml").write_text("base: c.yaml\n")
    with pytest.raises(ConfigError, match="circular"):
        load_config(str(tmp_path / "c.yaml"))
