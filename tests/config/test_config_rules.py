"""The value rules of adele.config_rules: one per config field, of the field's type, defaults and shipped
configs valid, bad values and relations rejected at load naming the key."""

import dataclasses
import glob
import os
import typing

import pytest

from adele import config as C
from adele.config_rules import CROSS_RULES, RULES, check_field

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
_KINDS = {int: "int", float: "float", bool: "bool", str: "str", tuple: "vector"}


def _fields():
    """{"section.key": (type, optional)} of every dataclass field of adele.config.Config ("name" top level)."""
    out = {}
    top = typing.get_type_hints(C.Config)
    for f in dataclasses.fields(C.Config):
        typ = top[f.name]
        if f.name in C.SECTIONS:
            hints = typing.get_type_hints(typ)
            for g in dataclasses.fields(typ):
                out[f"{f.name}.{g.name}"] = hints[g.name]
        else:
            out[f.name] = typ
    res = {}
    for key, typ in out.items():
        optional = typing.get_origin(typ) is typing.Union and type(None) in typing.get_args(typ)
        if optional:
            typ = [a for a in typing.get_args(typ) if a is not type(None)][0]
        res[key] = (typing.get_origin(typ) or typ, optional)
    return res


def test_every_config_field_has_a_rule_of_its_type():
    fields = _fields()
    missing = sorted(set(fields) - set(RULES))
    assert not missing, f"config fields without a rule in adele/config_rules.py: {missing}"
    stale = sorted(set(RULES) - set(fields))
    assert not stale, f"rules for fields adele/config.py does not have: {stale}"
    for key, (typ, optional) in fields.items():
        rule = RULES[key]
        assert rule.kind == _KINDS[typ], (key, rule.kind, typ)
        assert rule.optional == optional, (key, "Optional field" if optional else "field that cannot be None")


def test_defaults_and_shipped_configs_satisfy_the_rules():
    cfg = C.Config()
    for key in RULES:
        sec, _, k = key.partition(".")
        value = getattr(getattr(cfg, sec), k) if k else getattr(cfg, sec)
        assert check_field(key, value) is None, (key, value, check_field(key, value))
    get = lambda key: getattr(getattr(cfg, key.split(".")[0]), key.split(".")[1])  # noqa: E731
    assert all(rule(get) is None for rule in CROSS_RULES)
    shipped = sorted(glob.glob(os.path.join(REPO, "configs", "*.yaml")))
    assert len(shipped) >= 10
    for path in shipped:
        C.load_config(path)  # raises ConfigError naming the key otherwise


@pytest.mark.parametrize("override, words", [
    ("train.iterations=-1", ["train.iterations", ">= 1", "-1"]),
    ("train.lr=0", ["train.lr", "> 0"]),
    ("train.lr=.nan", ["train.lr"]),
    ("grid.grad_ema_decay=1", ["grid.grad_ema_decay", "[0.0, 1.0)"]),
    ("train.betas=[0.9, 1.5]", ["train.betas", "element 1"]),
    ("train.betas=[0.9]", ["train.betas", "2 numbers"]),
    ("model.env_up=[0, 0, 0]", ["model.env_up", "all zero"]),
    ("model.normals=numeric", ["model.normals", "analytic, fd"]),
    ("data.max_train_views=0", ["data.max_train_views"]),
    ("render.step_size=-1", ["render.step_size"]),
    ("name=../up", ["name", "run name"]),
    ("train.iterations=1e999", ["train.iterations", "integer"]),
])
def test_bad_values_name_the_key(override, words):
    with pytest.raises(C.ConfigError) as e:
        C.load_config(None, [override])
    for w in words:
        assert w in str(e.value), (w, str(e.value))


def test_optional_fields_keep_none_and_the_file_is_named(tmp_path):
    cfg = C.load_config(None, ["render.step_size=none", "train.lr_background=null", "grid.prune_until=~"])
    assert cfg.render.step_size is None and cfg.train.lr_background is None and cfg.grid.prune_until is None
    assert check_field("train.iterations", None) == "must be set (None is not allowed)"
    bad = tmp_path / "bad.yaml"
    bad.write_text("train:\n  grad_accum: 0\n")
    with pytest.raises(C.ConfigError, match=r"bad\.yaml: train\.grad_accum: must be >= 1, got 0"):
        C.load_config(str(bad))


@pytest.mark.parametrize("overrides, words", [
    (["render.offset_samples_min=4", "render.offset_samples_max=2"],
     ["render.offset_samples_min (4)", "render.offset_samples_max (2)"]),
    (["render.rays_min=512", "render.rays_max=256"], ["render.rays_min", "render.rays_max"]),
    (["train.anneal_start=500", "train.anneal_end=100"], ["train.anneal_start (500)", "train.anneal_end (100)"]),
    (["render.near=2", "render.far=1"], ["render.near", "render.far"]),
    (["model.base_resolution=64", "model.max_resolution=32"], ["model.base_resolution", "model.max_resolution"]),
    (["render.mesh=false", "render.volumetric=false"], ["render.mesh", "render.volumetric"]),
    (["model.backend=warp", "model.n_features_per_level=3"], ["model.n_features_per_level (3)", "warp"]),
])
def test_relations_between_fields(overrides, words):
    with pytest.raises(C.ConfigError) as e:
        C.load_config(None, overrides)
    for w in words:
        assert w in str(e.value), (w, str(e.value))


def test_binary_and_malformed_files_are_config_errors(tmp_path):
    binary = tmp_path / "bin.yaml"
    binary.write_bytes(bytes(range(256)) * 4)
    with pytest.raises(C.ConfigError, match="bin.yaml"):
        C.load_config(str(binary))
    base = tmp_path / "base.yaml"
    base.write_text("base: [1, 2]\n")
    with pytest.raises(C.ConfigError, match="base"):
        C.load_config(str(base))
