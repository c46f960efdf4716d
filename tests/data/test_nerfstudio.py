"""nerfstudio ``transforms.json`` loader: the same cameras as the NeuS loader for a transforms.json written
from a NeuS scene (a small one made here, and DTU scan 24 when the shared data is there), undistortion as
the COLMAP loader's, splits, RGBA alpha, and errors that name the file."""

import json
import math
import os

import numpy as np
import pytest
import torch

from adele.cameras import GL_TO_CV, look_at
from adele.config import DataConfig
from adele.data import DatasetError, MissingFileError, load_scene
from adele.data.imageio import write_image
from adele.data.neus import _list_images, _match_masks, read_cameras
from adele.data.scene import transform_c2w
from adele.data.synthetic_unbounded import write_colmap_text

GL = GL_TO_CV.double().numpy()
W, H = 20, 16


def write_neus_scene(root: str, n: int = 9) -> str:
    """A NeuS-format scene (cameras_sphere.npz with per-view intrinsics and a scale_mat, image/, mask/)."""
    os.makedirs(os.path.join(root, "image"))
    os.makedirs(os.path.join(root, "mask"))
    S = np.diag([4.0, 4.0, 4.0, 1.0])
    S[:3, 3] = [3.0, -2.0, 1.0]
    mats, rng = {}, np.random.default_rng(1)
    for i in range(n):
        a = 2 * math.pi * i / n
        eye = S[:3, 3] + 4 * 3 * np.array([math.cos(a), math.sin(a), 0.4 + 0.1 * (i % 3)])
        c2w = look_at(tuple(eye), tuple(S[:3, 3] + rng.normal(0, 0.3, 3)), up=(0, 0, 1), dtype=torch.float64).numpy()
        K = np.array([[30.0 + i, 0, W / 2 + 0.3 * i], [0, 29.0 + i, H / 2 - 0.2 * i], [0, 0, 1]])
        P = np.eye(4)
        P[:3, :4] = K @ np.linalg.inv(c2w)[:3, :4]
        mats[f"world_mat_{i}"] = P * (1.0 + i)  # a projection is defined up to scale
        mats[f"scale_mat_{i}"] = S
        img = rng.uniform(0, 1, (H, W, 3)).astype(np.float32)
        write_image(os.path.join(root, "image", f"{i:06d}.png"), img)
        m = np.zeros((H, W), np.float32)
        m[3 + i % 4:12, 4:15] = 1
        write_image(os.path.join(root, "mask", f"{i:03d}.png"), m)
    np.savez(os.path.join(root, "cameras_sphere.npz"), **mats)
    return root


def write_transforms_from_neus(neus_root: str, out_dir: str) -> str:
    """transforms.json in ``out_dir`` with the NeuS scene's cameras (world frame, OpenGL c2w, per-frame
    intrinsics; the skew of a decomposed projection cannot be written and is dropped) and its files."""
    files = _list_images(os.path.join(neus_root, "image"))
    K, c2w, _ = read_cameras(neus_root, len(files), files)
    masks = _match_masks(files, os.path.join(neus_root, "mask"))
    frames = []
    for i, f in enumerate(files):
        frames.append({
            "file_path": os.path.relpath(os.path.join(neus_root, "image", f), out_dir),
            "mask_path": os.path.relpath(masks[i], out_dir),
            "transform_matrix": (c2w[i] @ GL).tolist(),
            "fl_x": K[i, 0, 0], "fl_y": K[i, 1, 1], "cx": K[i, 0, 2], "cy": K[i, 1, 2],
        })
    os.makedirs(out_dir, exist_ok=True)
    path = os.path.join(out_dir, "transforms.json")
    with open(path, "w") as fh:
        json.dump({"camera_model": "OPENCV", "frames": frames[::-1]}, fh)  # any order: frames are sorted
    return path


def assert_same_cameras(neus, ns, k_rtol=1e-6):
    """ns's cameras equal neus's after mapping neus's normalised frame into ns's (both similarities are
    known exactly, float64); images, masks and names equal too."""
    A = ns.normalization.numpy() @ np.linalg.inv(neus.normalization.numpy())
    for split in ("train", "test"):
        a, b = getattr(neus, split), getattr(ns, split)
        assert a.names == b.names and len(a) == len(b)
        if not len(a):
            continue
        want = transform_c2w(A, a.cameras.c2w.double().numpy())
        err = np.abs(b.cameras.c2w.double().numpy() - want).max()
        assert err < 1e-6, (split, err)
        Ka, Kb = a.cameras.K.double(), b.cameras.K.double()
        assert torch.allclose(Kb, Ka, rtol=0, atol=k_rtol * float(Ka[:, 0, 0].max())), (Kb - Ka).abs().max()
        assert torch.equal(a.images, b.images) and torch.equal(a.masks, b.masks)
    return A


def test_transforms_from_a_neus_scene_loads_to_the_same_cameras(tmp_path):
    neus_root = write_neus_scene(str(tmp_path / "neus"))
    write_transforms_from_neus(neus_root, str(tmp_path / "ns"))
    for test_every in (0, 4):
        neus = load_scene(DataConfig(format="neus", path=neus_root, test_every=test_every))
        ns = load_scene(DataConfig(format="nerfstudio", path=str(tmp_path / "ns"), test_every=test_every))
        A = assert_same_cameras(neus, ns)
        assert len(ns.test) == (3 if test_every else 0) and ns.meta["format"] == "nerfstudio"
    # the two normalisations differ (scale_mat centre vs optical axes), so the check above is not trivial
    assert np.abs(A - np.eye(4)).max() > 1e-3
    # without normalisation the cameras are the JSON's, in its world frame
    raw = load_scene(DataConfig(format="nerfstudio", path=str(tmp_path / "ns" / "transforms.json"), normalize=False,
                                test_every=0))
    files = _list_images(os.path.join(neus_root, "image"))
    _, c2w, _ = read_cameras(neus_root, len(files), files)
    assert np.abs(raw.train.cameras.c2w.double().numpy() - c2w).max() < 1e-5 * np.abs(c2w).max()


def test_dtu_transforms_load_to_the_neus_cameras(dtu_dir, tmp_path):
    write_transforms_from_neus(dtu_dir, str(tmp_path / "ns"))
    cfg = dict(test_every=8, downscale=4.0)
    neus = load_scene(DataConfig(format="neus", path=dtu_dir, **cfg))
    ns = load_scene(DataConfig(format="nerfstudio", path=str(tmp_path / "ns"), **cfg))
    assert len(ns.train) == 42 and len(ns.test) == 7
    assert_same_cameras(neus, ns)  # DTU's skew (<= 1.5e-4 px, not in transforms.json) is 2e-7 of fx


def _write_json(root, d):
    os.makedirs(root, exist_ok=True)
    with open(os.path.join(root, "transforms.json"), "w") as f:
        json.dump(d, f)
    return root


def _small(root, n=4, rgba=False, **top):
    """n images in root/images/ and a transforms.json with cameras on a circle (shared intrinsics)."""
    os.makedirs(os.path.join(root, "images"), exist_ok=True)
    frames = []
    for i in range(n):
        a = 2 * math.pi * i / n
        c2w = look_at((3 * math.cos(a), 3 * math.sin(a), 1.0), (0, 0, 0), up=(0, 0, 1), dtype=torch.float64).numpy()
        img = np.full((H, W, 4 if rgba else 3), 0.25 + 0.1 * i, np.float32)
        if rgba:
            img[..., 3] = 0.0
            img[4:10, 5:12, 3] = 1.0
        write_image(os.path.join(root, "images", f"f_{i:03d}.png"), img)
        frames.append({"file_path": f"images/f_{i:03d}.png", "transform_matrix": (c2w @ GL).tolist()})
    return _write_json(root, {"fl_x": 25.0, "fl_y": 24.0, "cx": 10.5, "cy": 7.5, "w": W, "h": H, "frames": frames,
                              **top})


def test_rgba_alpha_is_the_mask_and_explicit_splits(tmp_path):
    root = _small(str(tmp_path / "s"), n=5, rgba=True, applied_transform=[[1, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0]])
    s = load_scene(DataConfig(format="nerfstudio", path=root, test_every=0))
    assert len(s.train) == 5 and s.train.masks is not None
    assert float(s.train.masks[0, 5, 6]) == 1.0 and float(s.train.masks[0, 0, 0]) == 0.0
    assert torch.all(s.train.images[0, 0, 0] == 1.0)  # composited on white outside the alpha
    K = s.train.cameras.K[0]
    assert (float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])) == (25.0, 24.0, 10.5, 7.5)
    assert s.meta["applied_transform"][2] == [0, -1, 0, 0]  # recorded, not applied
    d = json.load(open(os.path.join(root, "transforms.json")))
    d["train_filenames"] = ["images/f_000.png", "images/f_002.png", "./images/f_004.png"]
    d["val_filenames"] = ["images/f_001.png"]
    _write_json(root, d)
    s = load_scene(DataConfig(format="nerfstudio", path=root))
    assert s.train.names == ["f_000", "f_002", "f_004"] and s.test.names == ["f_001"]
    d["test_filenames"] = ["images/nope.png"]
    _write_json(root, d)
    with pytest.raises(DatasetError, match=r"transforms.json: test_filenames lists 'images/nope.png'"):
        load_scene(DataConfig(format="nerfstudio", path=root))


def test_undistort_matches_the_colmap_loader(tmp_path):
    """The same images and OPENCV cameras as a COLMAP model and as a transforms.json load to the same scene."""
    root = str(tmp_path / "both")
    _small(root, n=4)
    d = json.load(open(os.path.join(root, "transforms.json")))
    c2w = np.stack([np.asarray(f["transform_matrix"]) @ GL for f in d["frames"]])
    K = np.array([[25.0, 0, 10.5], [0, 24.0, 7.5], [0, 0, 1]])
    rng = np.random.default_rng(0)
    for i in range(4):  # textured images, so that resampling shows
        write_image(os.path.join(root, "images", f"f_{i:03d}.png"), rng.uniform(0, 1, (H, W, 3)).astype(np.float32))
    dist = (-0.2, 0.05, 0.01, -0.02)
    write_colmap_text(os.path.join(root, "sparse", "0"), c2w, K, W, H, [f"f_{i:03d}.png" for i in range(4)],
                      distortion=dist)
    d.update(k1=dist[0], k2=dist[1], p1=dist[2], p2=dist[3])
    _write_json(root, d)
    with pytest.raises(DatasetError, match=r"transforms.json \(frame images/f_000.png\): distorted camera "
                                           r"\(k1=-0.2, k2=0.05, p1=0.01, p2=-0.02\); set data.undistort=true"):
        load_scene(DataConfig(format="nerfstudio", path=root))
    cfg = dict(path=root, undistort=True, test_every=2, use_masks=False)
    col = load_scene(DataConfig(format="colmap", **cfg))
    ns = load_scene(DataConfig(format="nerfstudio", **cfg))
    assert ns.meta["undistort"]["models"] == ["OPENCV"] == col.meta["undistort"]["models"]
    for split in ("train", "test"):
        a, b = getattr(col, split), getattr(ns, split)
        assert a.names == b.names and len(a) == 2
        assert torch.allclose(a.cameras.c2w, b.cameras.c2w, atol=1e-6) and torch.equal(a.cameras.K, b.cameras.K)
        assert torch.allclose(a.images, b.images, atol=1e-6)
    # k3 is COLMAP's FULL_OPENCV numerator; k4 (r^8) has no COLMAP model
    d["k3"] = 0.01
    _write_json(root, d)
    assert load_scene(DataConfig(format="nerfstudio", **cfg)).meta["undistort"]["models"] == ["FULL_OPENCV"]
    d["k4"] = 0.001
    _write_json(root, d)
    with pytest.raises(DatasetError, match="k4=0.001"):
        load_scene(DataConfig(format="nerfstudio", **cfg))


@pytest.mark.parametrize("change, exc, words", [
    (lambda root, d: os.remove(os.path.join(root, "transforms.json")), MissingFileError,
     ["camera file not found", "transforms.json"]),
    (lambda root, d: os.remove(os.path.join(root, "images", "f_002.png")), MissingFileError,
     ["image file not found", "f_002.png", "listed in", "transforms.json"]),
    (lambda root, d: d["frames"][1].update(mask_path="m.png"), DatasetError, ["some frames have a mask_path"]),
    (lambda root, d: d["frames"][3].update(mask_path="m.png") or [f.update(mask_path="m.png") for f in d["frames"]],
     MissingFileError, ["mask file not found", "m.png"]),
    (lambda root, d: d.update(camera_model="OPENCV_FISHEYE"), DatasetError, ["unsupported camera_model OPENCV_FISHEYE"]),
    (lambda root, d: d.update(camera_model="PINHOLE", k1=0.1), DatasetError, ["PINHOLE with nonzero distortion"]),
    (lambda root, d: d.pop("fl_x"), DatasetError, ["needs 'fl_x'"]),
    (lambda root, d: d.update(fl_y="wide"), DatasetError, ["'fl_y' must be a number"]),
    (lambda root, d: d["frames"][0].update(transform_matrix=[[1, 0, 0, 0], [0, 2, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]),
     DatasetError, ["frame images/f_000.png", "not orthonormal"]),
    (lambda root, d: d.update(w=W + 2), DatasetError, ["images/f_001.png is 20x16", "transforms.json declares 22x16"]),
    (lambda root, d: d["frames"][2].update(w=W + 2), DatasetError, ["different image sizes"]),
    (lambda root, d: d.update(frames=[]), DatasetError, ["empty split", "no frames"]),
])
def test_errors_name_the_file(tmp_path, change, exc, words):
    root = _small(str(tmp_path / "e"))
    d = json.load(open(os.path.join(root, "transforms.json")))
    change(root, d)
    if os.path.isfile(os.path.join(root, "transforms.json")):
        _write_json(root, d)
    with pytest.raises(exc) as e:
        load_scene(DataConfig(format="nerfstudio", path=root))
    for w in words:
        assert w in str(e.value), (w, str(e.value))


def test_per_frame_intrinsics_win(tmp_path):
    root = _small(str(tmp_path / "p"))
    d = json.load(open(os.path.join(root, "transforms.json")))
    d["frames"][1].update(fl_x=40.0, cy=8.0)
    d["frames"][3] = {**d["frames"][3], "transform_matrix": d["frames"][3]["transform_matrix"][:3]}  # 3x4
    _write_json(root, d)
    s = load_scene(DataConfig(format="nerfstudio", path=root, test_every=0))
    K = s.train.cameras.K
    assert float(K[1, 0, 0]) == 40.0 and float(K[1, 1, 2]) == 8.0 and float(K[0, 0, 0]) == 25.0
    assert float(K[1, 1, 1]) == 24.0  # fl_y from the top level
