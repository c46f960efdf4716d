"""COLMAP loader without pycolmap: text and binary models written here, camera round trip, split,
evaluation extras, undistortion of OPENCV / SIMPLE_RADIAL / RADIAL cameras, refusal of other models."""

import math
import os
import struct

import numpy as np
import pytest
import torch

from adele.config import DataConfig
from adele.data import DatasetError, load_scene
from adele.data.colmap import distort_normalized, qvec_to_rotmat, read_model, undistort_images
from adele.data.imageio import write_image
from adele.data.synthetic_unbounded import (
    UnboundedParams,
    cameras,
    distort,
    intrinsics,
    rotmat_to_qvec,
    undistort_points,
    write_colmap_text,
)

W, H = 24, 18


def _dataset(root, n=6, model="PINHOLE", params=None, binary=False, extras=True, images=None):
    """A small COLMAP dataset of the unbounded scene's cameras with flat-colour images."""
    p = UnboundedParams(views=n, width=W, height=H)
    c2w, K = cameras(p), intrinsics(p)
    names = [f"im_{i:02d}.png" for i in range(n)][::-1]  # unsorted on disk: the loader sorts by name
    c2w_by_name = dict(zip(names, c2w))
    os.makedirs(os.path.join(root, "images"), exist_ok=True)
    for i, name in enumerate(names):
        img = images[i] if images is not None else np.full((H, W, 3), 0.1 + 0.1 * i, np.float32)
        write_image(os.path.join(root, "images", name), img)
    md = os.path.join(root, "sparse", "0")
    if params is None:
        params = [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]
    if binary:
        _write_binary(md, c2w, names, model, params)
    else:
        write_colmap_text(md, c2w, K, W, H, names)
        if model != "PINHOLE":  # rewrite the camera line with the requested model
            with open(os.path.join(md, "cameras.txt"), "w") as f:
                f.write(f"1 {model} {W} {H} {' '.join(repr(float(x)) for x in params)}\n")
    if extras:
        np.save(os.path.join(root, "gt_points.npy"), np.array([[0.0, 0, -0.05], [0.1, 0.2, 0.3]], np.float32))
        os.makedirs(os.path.join(root, "fg_masks"), exist_ok=True)
        for name in names:
            m = np.zeros((H, W), np.float32)
            m[: H // 2] = 1.0
            write_image(os.path.join(root, "fg_masks", name), m)
    return c2w_by_name, K


_MODEL_IDS = {"SIMPLE_PINHOLE": 0, "PINHOLE": 1, "SIMPLE_RADIAL": 2, "RADIAL": 3, "OPENCV": 4, "OPENCV_FISHEYE": 5}


def _write_binary(md, c2w, names, model, params):
    os.makedirs(md, exist_ok=True)
    with open(os.path.join(md, "cameras.bin"), "wb") as f:
        f.write(struct.pack("<Q", 1))
        f.write(struct.pack("<iiQQ", 1, _MODEL_IDS[model], W, H))
        f.write(struct.pack("<" + "d" * len(params), *params))
    with open(os.path.join(md, "images.bin"), "wb") as f:
        f.write(struct.pack("<Q", len(names)))
        for i, (M, name) in enumerate(zip(c2w, names)):
            w2c = np.linalg.inv(M)
            q, t = rotmat_to_qvec(w2c[:3, :3]), w2c[:3, 3]
            f.write(struct.pack("<i", i + 1) + struct.pack("<7d", *q, *t) + struct.pack("<i", 1))
            f.write(name.encode() + b"\x00")
            f.write(struct.pack("<Q", 2) + struct.pack("<ddq", 1.0, 2.0, -1) * 2)  # two observations
    with open(os.path.join(md, "points3D.bin"), "wb") as f:  # (not read by adele; pycolmap wants it)
        f.write(struct.pack("<Q", 0))


def test_quaternion_round_trip():
    g = np.random.default_rng(0)
    for _ in range(20):
        A = np.linalg.qr(g.normal(size=(3, 3)))[0]
        R = A * np.sign(np.linalg.det(A))
        q = rotmat_to_qvec(R)
        assert q[0] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
        assert np.abs(qvec_to_rotmat(q) - R).max() < 1e-12


@pytest.mark.parametrize("binary", [False, True])
def test_colmap_dataset_loads_cameras_split_and_extras(tmp_path, binary):
    root = str(tmp_path / "c")
    c2w_by_name, K = _dataset(root, binary=binary)
    cams, imgs = read_model(os.path.join(root, "sparse", "0"))
    assert cams[1][0] == "PINHOLE" and len(imgs) == 6
    s = load_scene(DataConfig(format="colmap", path=root, test_every=3, use_masks=False))
    assert s.train.names == ["im_01", "im_02", "im_04", "im_05"] and s.test.names == ["im_00", "im_03"]
    assert s.train.images.shape == (4, H, W, 3) and s.train.masks is None
    assert torch.allclose(s.train.cameras.K[0].double(), torch.from_numpy(K), atol=1e-5)
    # cameras: back in dataset coordinates they are the written ones
    inv = torch.linalg.inv(s.normalization)
    for views in (s.train, s.test):
        for name, c in zip(views.names, views.cameras.c2w.double()):
            want = torch.from_numpy(c2w_by_name[name + ".png"])
            assert torch.allclose(inv[:3, :3] @ c[:3, 3] + inv[:3, 3], want[:3, 3], atol=1e-5)
            assert torch.allclose(c[:3, :3], want[:3, :3], atol=1e-5)
    # image i on disk is the name's flat colour
    assert abs(float(s.test.images[0].mean()) - (0.1 + 0.1 * 5)) < 1 / 255  # im_00 was written last
    # evaluation extras
    assert torch.allclose(s.to_original(s.gt_points.double()), torch.tensor([[0.0, 0, -0.05], [0.1, 0.2, 0.3]],
                                                                             dtype=torch.float64), atol=1e-5)
    em = s.meta["eval_masks"]
    assert em["train"].shape == (4, H, W) and float(em["test"][:, : H // 2].min()) == 1.0
    assert float(em["test"][:, H // 2:].max()) == 0.0


def _smooth(xn):
    """A smooth colour pattern of normalised image coordinates [...,2] -> [...,3]."""
    x, y = xn[..., 0], xn[..., 1]
    return torch.stack([0.5 + 0.4 * torch.sin(4 * x) * torch.cos(3 * y), 0.5 + 0.3 * torch.cos(5 * x + y),
                        0.5 + 0.4 * torch.sin(3 * y - 2 * x)], -1)


def test_distorted_cameras_refused_or_undistorted(tmp_path):
    from adele.cameras import pixel_centers

    w, h = 64, 48
    p = UnboundedParams(views=2, width=w, height=h)
    K, c2w = intrinsics(p), cameras(p)
    k = (-0.25, 0.05, 0.002, -0.001)
    uv = pixel_centers(h, w, dtype=torch.float64)
    xn = torch.stack([(uv[..., 0] - K[0, 2]) / K[0, 0], (uv[..., 1] - K[1, 2]) / K[1, 1]], -1)
    pin = _smooth(xn)  # what a pinhole camera sees at every pixel centre
    dis = _smooth(undistort_points(xn, k))  # the same scene through the distorted camera
    root = str(tmp_path / "d")
    for i in range(2):
        write_image(os.path.join(root, "images", f"a{i}.png"), dis.numpy())
    write_colmap_text(os.path.join(root, "sparse", "0"), c2w, K, w, h, ["a0.png", "a1.png"], distortion=k)
    cfg = DataConfig(format="colmap", path=root, test_every=2, use_masks=False)
    with pytest.raises(DatasetError, match="distorted camera model OPENCV.*data.undistort=true"):
        load_scene(cfg)
    s = load_scene(DataConfig(**{**cfg.__dict__, "undistort": True}))
    # barrel distortion (k1 < 0): every output pixel samples inside the input image
    assert s.meta["undistort"]["models"] == ["OPENCV"] and s.meta["undistort"]["outside_share"] == 0.0
    assert torch.allclose(s.train.cameras.K[0].double(), torch.from_numpy(K), atol=1e-4)
    interior = (slice(6, -6), slice(6, -6))
    for img in (s.train.images[0], s.test.images[0]):
        e_und = (img.double() - pin)[interior].abs().mean()
        e_raw = (dis - pin)[interior].abs().mean()
        assert e_und < 0.003 and e_und < 0.2 * e_raw, (float(e_und), float(e_raw))


def test_distortion_models_and_inverse():
    g = torch.Generator().manual_seed(0)
    x, y = (torch.rand(200, generator=g, dtype=torch.float64) - 0.5 for _ in range(2))
    xd, yd = distort_normalized(x, y, "SIMPLE_RADIAL", [0.1])
    r2 = x * x + y * y
    assert torch.allclose(xd, x * (1 + 0.1 * r2)) and torch.allclose(yd, y * (1 + 0.1 * r2))
    xd, yd = distort_normalized(x, y, "RADIAL", [0.1, -0.05])
    assert torch.allclose(xd, x * (1 + 0.1 * r2 - 0.05 * r2 * r2))
    k = (-0.1, 0.02, 0.001, 0.002)
    xd, yd = distort_normalized(x, y, "OPENCV", k)
    assert torch.allclose(torch.stack([xd, yd], -1), distort(torch.stack([x, y], -1), k))
    fx, fy = distort_normalized(x, y, "FULL_OPENCV", list(k) + [0, 0, 0, 0])
    assert torch.allclose(fx, xd) and torch.allclose(fy, yd)
    back = undistort_points(torch.stack([xd, yd], -1), k)
    assert torch.allclose(back, torch.stack([x, y], -1), atol=1e-9)
    # zero distortion leaves images unchanged
    img = torch.rand(1, 6, 8, 3, generator=g)
    out, share = undistort_images(img, torch.tensor([[[5.0, 0, 4], [0, 5.0, 3], [0, 0, 1]]]), [("OPENCV", [0, 0, 0, 0])])
    assert torch.allclose(out, img, atol=1e-6) and share == 0.0


@pytest.mark.parametrize("model,params,undistort", [
    ("SIMPLE_RADIAL", [20.0, 12.0, 9.0, 0.0], False),  # zero distortion: a pinhole camera
    ("RADIAL", [20.0, 12.0, 9.0, 0.05, 0.0], True),
])
def test_radial_models(tmp_path, model, params, undistort):
    root = str(tmp_path / "r")
    _dataset(root, model=model, params=params, binary=True, extras=False)
    s = load_scene(DataConfig(format="colmap", path=root, test_every=0, undistort=undistort, use_masks=False))
    assert torch.allclose(s.train.cameras.K[0], torch.tensor([[20.0, 0, 12], [0, 20.0, 9], [0, 0, 1]]))
    assert ("undistort" in s.meta) == undistort


def test_unsupported_model_and_missing_images_file(tmp_path):
    root = str(tmp_path / "u")
    _dataset(root, model="OPENCV_FISHEYE", params=[20.0, 20.0, 12, 9, 0.1, 0, 0, 0], binary=True, extras=False)
    with pytest.raises(DatasetError, match="unsupported camera model OPENCV_FISHEYE"):
        load_scene(DataConfig(format="colmap", path=root, undistort=True))
    os.remove(os.path.join(root, "sparse", "0", "images.bin"))
    with pytest.raises(DatasetError, match="images"):  # (pycolmap words it differently)
        load_scene(DataConfig(format="colmap", path=root))


def test_pycolmap_reads_the_written_text_model(tmp_path):
    pycolmap = pytest.importorskip("pycolmap")
    root = str(tmp_path / "p")
    _dataset(root)
    rec = pycolmap.Reconstruction(os.path.join(root, "sparse", "0"))
    from adele.data.colmap import _read_builtin

    ours = {n: w2c for n, _, w2c in _read_builtin(os.path.join(root, "sparse", "0"))[1]}
    assert len(rec.images) == 6
    for im in rec.images.values():
        cfw = im.cam_from_world() if callable(im.cam_from_world) else im.cam_from_world
        assert np.allclose(np.asarray(cfw.matrix()), ours[im.name][:3], atol=1e-9)
    assert math.isclose(rec.cameras[1].params[0], intrinsics(UnboundedParams(width=W, height=H))[0, 0])
