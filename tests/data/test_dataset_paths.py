"""Dataset paths stay inside the dataset folder unless data.allow_outside_paths; duplicated views warn;
the files the config names besides the dataset (model.base_mesh / base_depth) are checked up front."""

import json
import logging
import os
import shutil

import pytest
from tests.data.test_data import _edit_json, _make_blender

from adele.config import load_config
from adele.data import DatasetError, MissingFileError, check_model_files, load_scene
from adele.data.paths import inside_root


def _cfg(root, *extra):
    return load_config(None, ["data.format=blender", f"data.path={root}", *extra]).data


@pytest.mark.parametrize("file_path", ["../outside/r_0", "ABS"])
def test_blender_paths_outside_the_dataset_need_the_flag(tmp_path, file_path):
    root = _make_blender(str(tmp_path / "b"))
    os.makedirs(tmp_path / "outside")
    shutil.copy(os.path.join(root, "train", "r_0.png"), tmp_path / "outside" / "r_0.png")
    fp = str(tmp_path / "outside" / "r_0") if file_path == "ABS" else file_path
    _edit_json(os.path.join(root, "transforms_train.json"), lambda d: d["frames"][0].update(file_path=fp))
    with pytest.raises(DatasetError, match="outside the dataset folder.*data.allow_outside_paths") as e:
        load_scene(_cfg(root))
    assert "transforms_train.json" in str(e.value) and "frame 0" in str(e.value)
    s = load_scene(_cfg(root, "data.allow_outside_paths=true"))
    assert len(s.train) == 3


def test_inside_root_is_lexical():
    assert inside_root("/data/set", "./train/../train/r_0.png", "x") == "/data/set/train/r_0.png"
    with pytest.raises(DatasetError):
        inside_root("/data/set", "train/../../set2/r.png", "x")  # a sibling sharing the prefix is outside
    assert inside_root("/data/set", "/etc/x.png", "x", allow_outside=True) == "/etc/x.png"


def test_image_size_keys_must_be_pixel_counts(tmp_path):
    root = _make_blender(str(tmp_path / "b"))
    _edit_json(os.path.join(root, "transforms_train.json"), lambda d: d.update(w="abc", h=12))
    with pytest.raises(DatasetError, match=r"transforms_train\.json: 'w' must be an image size"):
        load_scene(_cfg(root))


def test_duplicated_views_warn(tmp_path, caplog):
    root = _make_blender(str(tmp_path / "b"), n_train=4)

    def dup(d):
        d["frames"][2]["transform_matrix"] = d["frames"][1]["transform_matrix"]  # same camera, other image
        d["frames"][3]["file_path"] = d["frames"][0]["file_path"]  # the same image twice
    _edit_json(os.path.join(root, "transforms_train.json"), dup)
    with caplog.at_level(logging.WARNING, logger="adele.data"):
        s = load_scene(_cfg(root))
    assert len(s.train) == 4
    msgs = [r.getMessage() for r in caplog.records if r.name == "adele.data"]
    assert len(msgs) == 1 and "transforms_train.json: 2 train view(s) repeat another view" in msgs[0]
    assert "r_1 = r_2 (identical cameras)" in msgs[0] and "r_0 = r_0 (the same image file)" in msgs[0]
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="adele.data"):
        load_scene(_cfg(_make_blender(str(tmp_path / "clean"))))
    assert not [r for r in caplog.records if r.name == "adele.data"]


def test_model_files_are_checked(tmp_path):
    (tmp_path / "empty.ply").write_bytes(b"")
    (tmp_path / "depth").mkdir()
    ok = load_config(None, ["model.residual_sdf=true", f"model.base_depth={tmp_path / 'depth'}"])
    check_model_files(ok)
    check_model_files(load_config(None, ["model.base_mesh=missing.ply"]))  # not used without residual_sdf
    for extra, cls, words in [
        (["model.base_mesh=missing.ply"], MissingFileError, "model.base_mesh: mesh file not found: missing.ply"),
        ([f"model.base_mesh={tmp_path / 'empty.ply'}"], DatasetError, "empty.ply is empty"),
        ([f"model.base_depth={tmp_path / 'nodepth'}"], MissingFileError, "model.base_depth"),
    ]:
        with pytest.raises(cls, match=words):
            check_model_files(load_config(None, ["model.residual_sdf=true", *extra]))
    # relative to data.path when not found as given
    data = tmp_path / "data"
    data.mkdir()
    json.dump({}, open(data / "coarse.ply", "w"))
    check_model_files(load_config(None, ["model.residual_sdf=true", "model.base_mesh=coarse.ply",
                                         f"data.path={data}"]))
