"""Dataset loaders: real data (skipped when absent), normalisation, camera decomposition, bad input."""

import json
import math
import os

import numpy as np
import pytest
import torch

from adele.cameras import GL_TO_CV, invert_rigid, look_at, project, transform_points
from adele.config import DataConfig
from adele.data import DatasetError, MissingFileError, load_scene
from adele.data.imageio import image_info, read_image, write_image
from adele.data.neus import decompose_projection, rq3
from adele.data.scene import normalization_transform, optical_axes_center, transform_c2w

# ---------------------------------------------------------------------------------------------
# image I/O


def test_png_round_trip_straight_alpha_8_and_16_bit(tmp_path):
    g = np.random.default_rng(0)
    rgba = g.random((5, 7, 4)).astype(np.float32)
    rgba[0, 0] = [0.8, 0.4, 0.2, 0.1]  # low alpha: premultiplication would visibly change rgb
    for bits, tol in ((8, 0.5 / 255 + 1e-6), (16, 0.5 / 65535 + 1e-6)):
        p = str(tmp_path / f"x{bits}.png")
        write_image(p, rgba, bits=bits)
        back = read_image(p)
        assert back.shape == (5, 7, 4) and back.dtype == np.float32
        assert np.abs(back - rgba).max() <= tol
        assert image_info(p) == (7, 5, 4)
    grey = g.random((4, 3)).astype(np.float32)
    write_image(str(tmp_path / "g.png"), grey)
    assert read_image(str(tmp_path / "g.png")).shape == (4, 3, 1)


def test_image_errors_name_the_file(tmp_path):
    with pytest.raises(MissingFileError, match="nope.png"):
        read_image(str(tmp_path / "nope.png"))
    bad = tmp_path / "corrupt.png"
    bad.write_bytes(b"not a png at all")
    with pytest.raises(DatasetError, match="corrupt.png"):
        read_image(str(bad))


# ---------------------------------------------------------------------------------------------
# real data (skips when /work/shared/data or ../shared/data is absent)


@pytest.fixture(scope="module")
def lego(lego_dir):
    return load_scene(DataConfig(format="blender", path=lego_dir))


def test_lego_blender(lego, lego_dir):
    s = lego
    assert len(s.train) == 100 and len(s.test) == 20 and s.meta["test_split"] == "val"
    assert s.train.images.shape == (100, 200, 200, 3) and s.train.images.dtype == torch.float32
    assert s.train.masks.shape == (100, 200, 200) and s.test.masks is not None
    assert s.train.cameras.width == 200 and s.train.cameras.height == 200
    assert 0 <= float(s.train.images.min()) and float(s.train.images.max()) <= 1
    # composited on white where alpha is 0
    bgpix = s.train.masks == 0
    assert bgpix.any() and torch.all(s.train.images[bgpix] == 1.0)
    # normalised: nearest camera at 1, all cameras look at the centre (NeRF-synthetic orbits)
    c = s.train.cameras.c2w.double()
    dist = c[:, :3, 3].norm(dim=-1)
    assert abs(float(torch.cat([dist, s.test.cameras.c2w[:, :3, 3].double().norm(dim=-1)]).min()) - 1) < 1e-6
    cos = (c[:, :3, 2] * -c[:, :3, 3]).sum(-1) / dist
    assert float(cos.min()) > 0.999
    assert torch.allclose(c[:, :3, :3].det(), torch.ones(100, dtype=torch.float64), atol=1e-5)
    # cameras equal the JSON's after GL->CV and the recorded normalisation
    d = json.load(open(os.path.join(lego_dir, "transforms_train.json")))
    M = torch.tensor(d["frames"][7]["transform_matrix"], dtype=torch.float64) @ GL_TO_CV.double()
    T = s.normalization
    assert torch.allclose(c[7, :3, 3], T[:3, :3] @ M[:3, 3] + T[:3, 3], atol=1e-5)
    assert torch.allclose(c[7, :3, :3], M[:3, :3], atol=1e-5)
    fx = 0.5 * 200 / math.tan(0.5 * d["camera_angle_x"])
    assert torch.allclose(s.train.cameras.K[0].double(), torch.tensor([[fx, 0, 100], [0, fx, 100], [0, 0, 1]],
                                                                      dtype=torch.float64), atol=1e-3)
    # the scene centre projects onto the object in every view
    uv = project(s.train.cameras.K.double(), transform_points(invert_rigid(c), torch.zeros(100, 1, 3, dtype=torch.float64)))
    ij = uv[:, 0].floor().long()
    assert float(s.train.masks[torch.arange(100), ij[:, 1], ij[:, 0]].mean()) > 0.9


def test_lego_downscale_and_black_background(lego, lego_dir):
    cfg = DataConfig(format="blender", path=lego_dir, downscale=2, background="black", max_train_views=5,
                     max_test_views=2)
    s = load_scene(cfg)
    assert len(s.train) == 5 and len(s.test) == 2 and s.train.images.shape[1:] == (100, 100, 3)
    assert torch.allclose(s.train.cameras.K[:, :2], lego.train.cameras.K[:1, :2] * 0.5)
    # same object pixels: box mean of the full-resolution mask
    full = lego.train.subset([lego.train.names.index(n) for n in s.train.names])
    box = full.masks.reshape(5, 100, 2, 100, 2).mean(dim=(2, 4))
    assert torch.allclose(s.train.masks, box, atol=1e-6)
    assert torch.all(s.train.images[s.train.masks == 0] == 0.0)  # black background
    # recompositing rule of Scene docs: white image = black image + (1 - mask) * white
    white = full.images.reshape(5, 100, 2, 100, 2, 3).mean(dim=(2, 4))
    assert torch.allclose(s.train.images + (1 - s.train.masks[..., None]), white, atol=2e-6)


def test_dtu_neus(dtu_dir):
    s = load_scene(DataConfig(format="neus", path=dtu_dir, test_every=0))
    assert len(s.train) == 49 and len(s.test) == 0
    assert s.train.images.shape == (49, 300, 400, 3) and s.train.masks.shape == (49, 300, 400)
    m = s.train.masks
    assert 0 <= float(m.min()) and float(m.max()) == 1 and float(m.mean()) > 0.05
    assert float(((m > 0) & (m < 1)).float().mean()) < 0.02  # binary up to box-filtered edges
    assert torch.all(s.train.images[s.train.masks == 0] == 1.0)  # composited on white via masks
    dist = s.train.cameras.centers.double().norm(dim=-1)
    assert abs(float(dist.min()) - 1) < 1e-6
    assert 0.2 < s.meta["object_radius"] < s.roi_radius  # the unit sphere fits in the ROI
    # normalised camera + recorded transform reproduce the dataset's world_mat projection
    cams = np.load(os.path.join(dtu_dir, "cameras_sphere.npz"))
    P = cams["world_mat_5"][:3].astype(np.float64)
    S = np.asarray(s.meta["scale_mat"])
    Xw = (S[:3, :3] @ (np.random.default_rng(0).standard_normal((20, 3)) * 0.3).T).T + S[:3, 3]
    ph = (P @ np.c_[Xw, np.ones(20)].T).T
    uv_ref = ph[:, :2] / ph[:, 2:]
    T = s.normalization.numpy()
    Xn = Xw @ T[:3, :3].T + T[:3, 3]
    c2w = s.train.cameras.c2w[5].double()
    uv = project(s.train.cameras.K[5].double(), transform_points(invert_rigid(c2w), torch.from_numpy(Xn)))
    assert np.abs(uv.numpy() - uv_ref).max() < 0.05  # float32 storage of the cameras
    assert torch.allclose(s.to_original(torch.from_numpy(Xn)), torch.from_numpy(Xw), atol=1e-6)
    # default split: every 8th view held out
    s8 = load_scene(DataConfig(format="neus", path=dtu_dir, max_train_views=4))
    assert len(s8.train) == 4 and len(s8.test) == 7 and s8.test.names[:2] == ["000000", "000008"]


# ---------------------------------------------------------------------------------------------
# maths


def test_rq_and_projection_decomposition():
    g = np.random.default_rng(1)
    for trial in range(20):
        A = g.standard_normal((3, 3))
        U, Q = rq3(A)
        assert np.allclose(U @ Q, A) and np.allclose(np.tril(U, -1), 0) and np.all(np.diag(U) > 0)
        assert np.allclose(Q @ Q.T, np.eye(3))
        K = np.array([[g.uniform(100, 900), g.uniform(-1, 1), g.uniform(100, 300)],
                      [0, g.uniform(100, 900), g.uniform(100, 300)], [0, 0, 1]])
        q, _ = np.linalg.qr(g.standard_normal((3, 3)))
        R = q * np.sign(np.linalg.det(q))
        C = g.standard_normal(3) * 3
        P = g.uniform(0.1, 10) * (1 if trial % 2 else -1) * K @ np.c_[R, -R @ C]
        K2, c2w = decompose_projection(P)
        assert np.allclose(K2, K, atol=1e-8) and np.allclose(c2w[:3, :3], R.T, atol=1e-10)
        assert np.allclose(c2w[:3, 3], C, atol=1e-9)


def test_normalisation_transforms():
    g = torch.Generator().manual_seed(0)
    centre = torch.tensor([0.3, -1.0, 2.0], dtype=torch.float64)
    eyes = torch.randn(12, 3, generator=g, dtype=torch.float64)
    eyes = centre + eyes / eyes.norm(dim=-1, keepdim=True) * (3 + torch.rand(12, 1, generator=g, dtype=torch.float64))
    c2w = torch.stack([look_at(e, centre, dtype=torch.float64) for e in eyes]).numpy()
    assert np.allclose(optical_axes_center(c2w), centre.numpy(), atol=1e-9)
    T = normalization_transform(c2w)
    cn = transform_c2w(T, c2w)
    d = np.linalg.norm(cn[:, :3, 3], axis=1)
    assert abs(d.min() - 1) < 1e-12 and np.allclose(cn[:, :3, :3], c2w[:, :3, :3])
    # with a scale_mat: centre = scale_mat's centre, nearest camera at 1
    S = np.diag([2.0, 2.0, 2.0, 1.0])
    S[:3, 3] = [1.0, 0.0, 0.0]
    T2 = normalization_transform(c2w, S)
    assert np.allclose(T2 @ np.array([1.0, 0, 0, 1]), [0, 0, 0, 1])
    assert abs(np.linalg.norm(transform_c2w(T2, c2w)[:, :3, 3], axis=1).min() - 1) < 1e-12
    parallel = np.stack([np.eye(4)] * 3)
    parallel[:, 0, 3] = [0, 1, 2]
    with pytest.raises(DatasetError, match="parallel"):
        optical_axes_center(parallel)


# ---------------------------------------------------------------------------------------------
# bad input: tiny on-disk datasets


def _make_blender(root, n_train=3, n_test=1, size=(16, 12)):
    os.makedirs(root, exist_ok=True)
    W, H = size
    rgba = np.zeros((H, W, 4), np.float32)
    rgba[3:9, 4:12] = [0.8, 0.3, 0.2, 1.0]
    for split, n in (("train", n_train), ("test", n_test)):
        os.makedirs(os.path.join(root, split), exist_ok=True)
        frames = []
        for i in range(n):
            write_image(os.path.join(root, split, f"r_{i}.png"), rgba)
            a = 2 * math.pi * (i + 0.5 * (split == "test")) / max(n_train, 1)
            c2w_cv = look_at((3 * math.cos(a), 3 * math.sin(a), 1.0), (0, 0, 0), up=(0, 0, 1), dtype=torch.float64)
            frames.append({"file_path": f"./{split}/r_{i}", "transform_matrix": (c2w_cv @ GL_TO_CV.double()).tolist()})
        with open(os.path.join(root, f"transforms_{split}.json"), "w") as f:
            json.dump({"camera_angle_x": 0.8, "frames": frames}, f)
    return root


def _edit_json(path, fn):
    d = json.load(open(path))
    fn(d)
    json.dump(d, open(path, "w"))


def _blender_cfg(root, **kw):
    return DataConfig(format="blender", path=str(root), **kw)


def test_blender_tiny_ok(tmp_path):
    root = _make_blender(str(tmp_path / "b"))
    s = load_scene(_blender_cfg(root))
    assert len(s.train) == 3 and len(s.test) == 1 and s.train.images.shape == (3, 12, 16, 3)
    assert s.train.masks.sum() == 3 * 6 * 8
    # an empty test split is allowed only when asked for
    os.remove(os.path.join(root, "transforms_test.json"))
    with pytest.raises(MissingFileError, match="transforms_test.json"):
        load_scene(_blender_cfg(root))
    assert len(load_scene(_blender_cfg(root, max_test_views=0)).test) == 0


def test_blender_missing_image(tmp_path):
    root = _make_blender(str(tmp_path / "b"))
    os.remove(os.path.join(root, "train", "r_1.png"))
    with pytest.raises(MissingFileError, match=r"train/r_1\.png"):
        load_scene(_blender_cfg(root))


def test_blender_missing_camera_file(tmp_path):
    root = _make_blender(str(tmp_path / "b"))
    os.remove(os.path.join(root, "transforms_train.json"))
    with pytest.raises(MissingFileError, match="transforms_train.json"):
        load_scene(_blender_cfg(root))
    with pytest.raises(MissingFileError, match="nowhere"):
        load_scene(_blender_cfg(str(tmp_path / "nowhere")))


def test_blender_size_mismatch(tmp_path):
    root = _make_blender(str(tmp_path / "b"))
    _edit_json(os.path.join(root, "transforms_train.json"), lambda d: d.update(w=32, h=24))
    with pytest.raises(DatasetError, match=r"r_0\.png is 16x12 .*declares 32x24"):
        load_scene(_blender_cfg(root))
    root2 = _make_blender(str(tmp_path / "b2"))
    _edit_json(os.path.join(root2, "transforms_train.json"), lambda d: d.update(cx=40.0))
    with pytest.raises(DatasetError, match="transforms_train.json.*principal point"):
        load_scene(_blender_cfg(root2))
    root3 = _make_blender(str(tmp_path / "b3"))
    write_image(os.path.join(root3, "train", "r_2.png"), np.zeros((10, 10, 4), np.float32))
    with pytest.raises(DatasetError, match=r"r_2\.png is 10x10"):
        load_scene(_blender_cfg(root3))


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_blender_nonfinite_camera(tmp_path, bad):
    root = _make_blender(str(tmp_path / "b"))
    path = os.path.join(root, "transforms_train.json")
    d = json.load(open(path))
    d["frames"][1]["transform_matrix"][0][3] = bad
    with open(path, "w") as f:
        f.write(json.dumps(d))  # json writes NaN / Infinity literals, which json.load accepts
    with pytest.raises(DatasetError, match=r"transforms_train.json \(frame 1.*NaN or inf"):
        load_scene(_blender_cfg(root))


def test_blender_empty_split(tmp_path):
    root = _make_blender(str(tmp_path / "b"))
    _edit_json(os.path.join(root, "transforms_train.json"), lambda d: d.update(frames=[]))
    with pytest.raises(DatasetError, match="empty split.*transforms_train.json"):
        load_scene(_blender_cfg(root))
    root2 = _make_blender(str(tmp_path / "b2"))
    _edit_json(os.path.join(root2, "transforms_test.json"), lambda d: d.update(frames=[]))
    with pytest.raises(DatasetError, match="empty split.*transforms_test.json"):
        load_scene(_blender_cfg(root2))
    with pytest.raises(DatasetError, match="max_train_views"):
        load_scene(_blender_cfg(_make_blender(str(tmp_path / "b3")), max_train_views=0))


def _make_neus(root, n=4, size=(20, 16), with_masks=True):
    W, H = size
    os.makedirs(os.path.join(root, "image"))
    if with_masks:
        os.makedirs(os.path.join(root, "mask"))
    K = np.array([[30.0, 0, W / 2], [0, 30.0, H / 2], [0, 0, 1]])
    S = np.diag([5.0, 5.0, 5.0, 1.0])
    S[:3, 3] = [10.0, -3.0, 2.0]
    mats = {}
    for i in range(n):
        a = 2 * math.pi * i / n
        eye = S[:3, 3] + 5 * 3 * np.array([math.cos(a), math.sin(a), 0.3])
        c2w = look_at(tuple(eye), tuple(S[:3, 3]), up=(0, 0, 1), dtype=torch.float64).numpy()
        w2c = np.linalg.inv(c2w)
        P = np.eye(4)
        P[:3, :4] = K @ w2c[:3, :4]
        mats[f"world_mat_{i}"] = P
        mats[f"scale_mat_{i}"] = S
        img = np.full((H, W, 3), 0.2, np.float32)
        img[4:12, 5:15] = [0.9, 0.5, 0.1]
        write_image(os.path.join(root, "image", f"{i:06d}.png"), img)
        if with_masks:
            m = np.zeros((H, W), np.float32)
            m[4:12, 5:15] = 1
            write_image(os.path.join(root, "mask", f"{i:03d}.png"), m)
    np.savez(os.path.join(root, "cameras_sphere.npz"), **mats)
    with open(os.path.join(root, "image", "notes.txt"), "w") as f:
        f.write("not an image")
    with open(os.path.join(root, "image", "Thumbs.db"), "w") as f:
        f.write("junk")
    return root


def _neus_cfg(root, **kw):
    return DataConfig(format="neus", path=str(root), **kw)


def test_neus_tiny_ok_ignores_non_images(tmp_path):
    root = _make_neus(str(tmp_path / "n"))
    s = load_scene(_neus_cfg(root, test_every=0))
    assert len(s.train) == 4 and s.train.names == ["000000", "000001", "000002", "000003"]
    assert s.train.masks.shape == (4, 16, 20)
    # outside the mask the image is the background; inside it is the photo
    assert torch.all(s.train.images[s.train.masks == 0] == 1.0)
    assert torch.allclose(s.train.images[0, 8, 10], torch.tensor([0.9, 0.5, 0.1]), atol=1 / 255)
    assert abs(s.meta["object_radius"] - 1 / (3 * math.sqrt(1.09))) < 1e-9  # cameras 3*sqrt(1.09) radii away
    s2 = load_scene(_neus_cfg(root, test_every=0, use_masks=False))
    assert s2.train.masks is None and torch.allclose(s2.train.images[0, 0, 0], torch.tensor([0.2] * 3), atol=1 / 255)


def test_neus_missing_files(tmp_path):
    root = _make_neus(str(tmp_path / "n1"))
    os.remove(os.path.join(root, "mask", "002.png"))
    with pytest.raises(MissingFileError, match=r"000002\.png.*numbered 2.*mask"):
        load_scene(_neus_cfg(root))
    root = _make_neus(str(tmp_path / "n2"))
    os.remove(os.path.join(root, "cameras_sphere.npz"))
    with pytest.raises(MissingFileError, match="cameras_sphere.npz"):
        load_scene(_neus_cfg(root))
    root = _make_neus(str(tmp_path / "n3"))
    write_image(os.path.join(root, "image", "000004.png"), np.zeros((16, 20, 3), np.float32))
    write_image(os.path.join(root, "mask", "004.png"), np.zeros((16, 20), np.float32))
    with pytest.raises(DatasetError, match="cameras_sphere.npz.*world_mat_4.*000004.png"):
        load_scene(_neus_cfg(root))
    root = _make_neus(str(tmp_path / "n4"))
    os.rename(os.path.join(root, "image"), os.path.join(root, "pictures"))
    with pytest.raises(MissingFileError, match="image"):
        load_scene(_neus_cfg(root))


def test_neus_bad_cameras(tmp_path):
    root = _make_neus(str(tmp_path / "n1"))
    path = os.path.join(root, "cameras_sphere.npz")
    d = dict(np.load(path))
    d["world_mat_1"][0, 1] = np.nan
    np.savez(path, **d)
    with pytest.raises(DatasetError, match=r"cameras_sphere.npz \[world_mat_1\].*NaN or inf"):
        load_scene(_neus_cfg(root))
    # intrinsics for 4x larger images: principal point outside the stored image
    root = _make_neus(str(tmp_path / "n2"))
    path = os.path.join(root, "cameras_sphere.npz")
    d = dict(np.load(path))
    for i in range(4):
        d[f"world_mat_{i}"][:2] *= 4
    np.savez(path, **d)
    with pytest.raises(DatasetError, match="cameras_sphere.npz.*principal point.*20x16"):
        load_scene(_neus_cfg(root))
    # mask with a different size than its image
    root = _make_neus(str(tmp_path / "n3"))
    write_image(os.path.join(root, "mask", "001.png"), np.zeros((8, 10), np.float32))
    with pytest.raises(DatasetError, match=r"mask .*001\.png is 10x8"):
        load_scene(_neus_cfg(root))


def test_neus_empty_split(tmp_path):
    root = str(tmp_path / "n")
    os.makedirs(os.path.join(root, "image"))
    np.savez(os.path.join(root, "cameras_sphere.npz"), scale_mat_0=np.eye(4))
    with pytest.raises(DatasetError, match="empty split.*image"):
        load_scene(_neus_cfg(root))
    root = _make_neus(str(tmp_path / "n2"), n=1)
    with pytest.raises(DatasetError, match="empty split: train"):
        load_scene(_neus_cfg(root, test_every=1))


def test_unknown_format_and_colmap_without_pycolmap(tmp_path):
    with pytest.raises(DatasetError, match="data.format.*'blendr'.*blender"):
        load_scene(DataConfig(format="blendr", path=str(tmp_path)))
    os.makedirs(tmp_path / "sparse" / "0")
    (tmp_path / "sparse" / "0" / "cameras.txt").write_text("# empty\n")
    try:
        import pycolmap  # noqa: F401
    except ImportError:
        with pytest.raises(DatasetError, match="pycolmap"):
            load_scene(DataConfig(format="colmap", path=str(tmp_path)))
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(MissingFileError, match="cameras.bin"):
        load_scene(DataConfig(format="colmap", path=str(empty)))


def test_colmap_loader_with_stub_pycolmap(tmp_path, monkeypatch):
    """The COLMAP loader against a stand-in pycolmap module (the real one is an optional extra)."""
    import sys
    import types

    W, H = 20, 16
    root = tmp_path / "c"
    (root / "images").mkdir(parents=True)
    (root / "sparse" / "0").mkdir(parents=True)
    (root / "sparse" / "0" / "cameras.bin").write_bytes(b"")
    img = np.full((H, W, 3), 0.4, np.float32)
    poses = {}
    for i in range(5):
        a = 2 * math.pi * i / 5
        c2w = look_at((3 * math.cos(a), 3 * math.sin(a), 0.5), (0.2, 0.1, 0.0), up=(0, 0, 1), dtype=torch.float64)
        poses[f"im{i}.png"] = np.linalg.inv(c2w.numpy())[:3]
        write_image(str(root / "images" / f"im{i}.png"), img)

    class Rigid:
        def __init__(self, m):
            self.m = m

        def matrix(self):
            return self.m

    class Image:
        def __init__(self, name, m):
            self.name, self.camera_id, self._m = name, 1, m

        def cam_from_world(self):  # pycolmap >= 3.12 style (a method)
            return Rigid(self._m)

    class Camera:
        model = types.SimpleNamespace(name="SIMPLE_RADIAL")
        width, height = W, H
        params = [25.0, W / 2, H / 2, 0.0]

    class Reconstruction:
        def __init__(self, path):
            assert path.endswith(os.path.join("sparse", "0"))
            self.cameras = {1: Camera()}
            self.images = {k + 1: Image(n, m) for k, (n, m) in enumerate(sorted(poses.items(), reverse=True))}

    monkeypatch.setitem(sys.modules, "pycolmap", types.SimpleNamespace(Reconstruction=Reconstruction))
    s = load_scene(DataConfig(format="colmap", path=str(root), test_every=5))
    assert len(s.train) == 4 and s.test.names == ["im0"] and s.train.names == ["im1", "im2", "im3", "im4"]
    assert s.train.masks is None and s.train.images.shape == (4, H, W, 3)
    assert torch.allclose(s.train.cameras.K[0], torch.tensor([[25.0, 0, 10], [0, 25.0, 8], [0, 0, 1]]))
    # optical axes meet at the look-at target -> origin; nearest camera at 1
    c = torch.cat([s.train.cameras.c2w, s.test.cameras.c2w]).double()
    assert abs(float(c[:, :3, 3].norm(dim=-1).min()) - 1) < 1e-5
    assert torch.allclose(s.to_original(torch.zeros(1, 3)), torch.tensor([[0.2, 0.1, 0.0]], dtype=torch.float64),
                          atol=1e-6)
    Camera.params = [25.0, W / 2, H / 2, 0.1]  # real distortion: refused
    with pytest.raises(DatasetError, match="distorted camera model SIMPLE_RADIAL"):
        load_scene(DataConfig(format="colmap", path=str(root)))


def test_views_decoded_on_threads_match_one_thread(tmp_path, monkeypatch):
    """load_split decodes the views side by side (ADELE_DECODE_THREADS); every view lands in its own row,
    so the result is the same for any thread count, and a bad value of the variable is named."""
    root = _make_neus(str(tmp_path / "n"), n=6)
    for i in range(6):  # a different image per view, so a misplaced row would show
        img = np.full((16, 20, 3), 0.1 + 0.1 * i, np.float32)
        img[4:12, 5:15] = [0.9, 0.5 - 0.05 * i, 0.1]
        write_image(os.path.join(root, "image", f"{i:06d}.png"), img)
    scenes = {}
    for k in ("1", "4"):
        monkeypatch.setenv("ADELE_DECODE_THREADS", k)
        scenes[k] = load_scene(_neus_cfg(root, test_every=0))
    a, b = scenes["1"], scenes["4"]
    assert a.train.names == b.train.names
    assert torch.equal(a.train.images, b.train.images) and torch.equal(a.train.masks, b.train.masks)
    assert not torch.equal(a.train.images[0], a.train.images[5])
    for bad in ("0", "two"):
        monkeypatch.setenv("ADELE_DECODE_THREADS", bad)
        with pytest.raises(DatasetError, match="ADELE_DECODE_THREADS"):
            load_scene(_neus_cfg(root, test_every=0))
