"""Packaged configs (adele/configs/*.yaml): names resolve from any directory, a path still wins, ``base:``
reaches packaged files; ``adele-train --list-configs`` / ``--show-config``."""

import dataclasses
import os

import pytest
import yaml

from adele import config as C
from adele.config import ConfigError, load_config, load_yaml
from adele.config_help import field_help, show_config
from adele.train import cli

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def asdict(cfg):
    return dataclasses.asdict(cfg)


def test_configs_ship_inside_the_package_and_the_checkout_links_them():
    cfgs = C.packaged_configs()
    assert {"demo", "dtu", "nerf_synthetic", "bmvs", "large_scene"} <= set(cfgs)
    assert all(os.path.dirname(p) == C.CONFIG_DIR for p in cfgs.values())
    assert C.CONFIG_DIR == os.path.join(REPO, "adele", "configs")
    # the checkout's configs/ is the same folder (README, Makefile and tests say configs/demo.yaml)
    assert os.path.realpath(os.path.join(REPO, "configs")) == os.path.realpath(C.CONFIG_DIR)


@pytest.mark.parametrize("name", sorted(C.packaged_configs()))
def test_every_packaged_config_loads_by_name(name):
    cfg = load_config(name)
    assert asdict(cfg) == asdict(load_config(os.path.join(C.CONFIG_DIR, f"{name}.yaml")))


def test_names_resolve_from_any_directory_and_a_path_wins(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    demo = asdict(load_config(os.path.join(C.CONFIG_DIR, "demo.yaml")))
    for name in ("demo", "demo.yaml", "configs/demo.yaml"):
        assert asdict(load_config(name)) == demo, name
    # an existing file wins over the packaged config of the same name
    (tmp_path / "demo.yaml").write_text("name: mine\ntrain:\n  iterations: 3\n")
    mine = load_config("demo.yaml")
    assert mine.name == "mine" and mine.train.iterations == 3
    assert load_config("demo").name == "demo"  # no file called "demo": the packaged one
    with pytest.raises(ConfigError, match=r"config file not found: .*nope.*packaged: .*demo"):
        load_config("nope")
    with pytest.raises(ConfigError, match="not found"):
        load_config("elsewhere/demo.yaml")  # a path into another folder is not a packaged name


def test_base_reaches_packaged_configs(tmp_path):
    (tmp_path / "scene.yaml").write_text("base: demo\ndata:\n  path: /x\ntrain:\n  iterations: 7\n")
    cfg = load_config(str(tmp_path / "scene.yaml"))
    demo = load_config("demo")
    assert cfg.train.iterations == 7 and cfg.data.path == "/x"
    assert cfg.grid.n_init == demo.grid.n_init and cfg.model.backend == demo.model.backend == "warp"
    # a packaged config's own base (ablation_no_mesh -> demo.yaml) still works
    assert load_config("ablation_no_mesh").grid.n_init == demo.grid.n_init
    # a file next to the YAML wins over the packaged name (only the exact file name: "demo" is not "demo.yaml")
    (tmp_path / "demo.yaml").write_text("grid:\n  n_init: 123\n")
    assert load_config(str(tmp_path / "scene.yaml")).grid.n_init == demo.grid.n_init
    (tmp_path / "scene2.yaml").write_text("base: demo.yaml\n")
    assert load_config(str(tmp_path / "scene2.yaml")).grid.n_init == 123
    (tmp_path / "bad.yaml").write_text("base: no_such_base\n")
    with pytest.raises(ConfigError, match=r"bad\.yaml: base: config file not found: .*no_such_base"):
        load_config(str(tmp_path / "bad.yaml"))


def test_field_help_comes_from_the_comments_in_config_py():
    h = field_help()
    for sec in C.SECTIONS:
        cls = type(getattr(C.Config(), sec))
        for f in dataclasses.fields(cls):
            assert (cls.__name__, f.name) in h, (sec, f.name)
    assert h[("ModelConfig", "backend")].inline.startswith("hash grid back end: warp")
    assert h[("ModelConfig", "hashgrid_regather")].above[0].startswith("warp back end: recompute")
    assert h[("DataConfig", "use_masks")].text == ""
    assert h[("DataConfig", "undistort")].text.startswith("COLMAP / nerfstudio: resample")
    # a field spread over several lines gets its trailing comments, and a comment above stops at code
    src = ("class X:\n    a: int = 1  # one\n\n    # about b\n    # more\n    b: tuple = (\n        1,  # first\n"
           "    )  # second\n    c: int = 0\n")
    hx = field_help(src)
    assert hx[("X", "a")] == type(hx[("X", "a")])([], "one")
    assert hx[("X", "b")].above == ["about b", "more"] and hx[("X", "b")].inline == "first second"
    assert hx[("X", "c")].text == ""


def test_show_config_reads_back_and_lists_help(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert cli.main(["--show-config", "--config", "demo", "train.iterations=5", "train.betas=[0.8,0.9]"]) == 0
    out = capsys.readouterr().out
    assert os.listdir(tmp_path) == []  # nothing written
    lines = out.splitlines()
    assert "  iterations: 5  # [default: 4500]" in lines
    assert "  betas: [0.8, 0.9]  # [default: [0.9, 0.99]]" in lines
    assert "  backend: warp  # hash grid back end: warp (Warp kernels, the fast path) | torch (pure-torch reference)" in lines
    assert "  use_masks: true" in lines
    (tmp_path / "shown.yaml").write_text(out)
    want = load_config("demo", ["train.iterations=5", "train.betas=[0.8,0.9]"])
    assert asdict(load_yaml(str(tmp_path / "shown.yaml"))) == asdict(want)
    # without --config: the paper defaults
    assert cli.main(["--show-config"]) == 0
    d = yaml.safe_load(capsys.readouterr().out)
    assert d["train"]["iterations"] == 4500 and d["name"] == "adele"
    assert show_config(C.Config()).count("[default:") == 1  # the header's legend only


def test_list_configs(capsys):
    assert cli.main(["--list-configs"]) == 0
    out = capsys.readouterr().out
    rows = {ln.split()[0]: ln for ln in out.splitlines()[1:]}
    assert set(rows) == set(C.packaged_configs())
    assert "Demo: the embedded synthetic scene" in rows["demo"]
