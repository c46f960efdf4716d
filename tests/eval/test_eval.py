"""adele-eval / adele-export on a tiny trained run, visibility filtering with the real rasterizer, and the
DTU protocol reading stand-in ground-truth files."""

import json
import os

import numpy as np
import pytest
import torch

from tests.train.test_trainer import tiny_cfg


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    from adele.data import load_scene
    from adele.train.loop import train

    root = tmp_path_factory.mktemp("evalrun")
    cfg = tiny_cfg("train.iterations=12", "train.joint_iterations=6", "train.anneal_start=0",
                   "train.anneal_end=6", "train.checkpoint_every=6")
    # the run keeps its scene inside the run directory, as adele-train does
    scene = load_scene(cfg.data, str(root / "run"))
    res = train(cfg, scene, "cpu", str(root / "run"), progress=False)
    assert res.status == "completed"
    return str(root / "run"), scene


def test_export_ply_and_obj_from_any_checkpoint(run):
    import trimesh

    from adele.eval.export import main

    run_dir, _ = run
    out = os.path.join(run_dir, "exp6.obj")
    assert main([run_dir, "--iteration", "6", "--out", out, "--no-albedo"]) == 0
    m6 = trimesh.load(out, process=False, force="mesh")
    out12 = os.path.join(run_dir, "exp12.ply")
    assert main([run_dir, "--out", out12]) == 0
    m12 = trimesh.load(out12, process=False)
    ref = trimesh.load(os.path.join(run_dir, "mesh.ply"), process=False)
    # the latest checkpoint reproduces the training run's final mesh exactly
    assert np.array_equal(np.asarray(m12.faces), np.asarray(ref.faces))
    assert np.allclose(m12.vertices, ref.vertices, atol=1e-6)
    assert len(m6.faces) > 0 and len(m6.faces) != len(m12.faces)
    assert main([run_dir, "--iteration", "7"]) == 2  # no such checkpoint


def test_drop_small_components_keeps_the_rest_watertight():
    """Two closed spheres (80 and 20 faces): min_faces=50 drops the small one only; the result is the
    big sphere, still watertight; min_faces <= 1 is a no-op."""
    import trimesh

    from adele.eval.mesh_quality import drop_small_components, mesh_report

    big = trimesh.creation.icosphere(subdivisions=1)  # 80 faces
    small = trimesh.creation.icosahedron()  # 20 faces
    v = np.concatenate([big.vertices, small.vertices * 0.1 + 3.0])
    f = np.concatenate([big.faces, small.faces + len(big.vertices)])
    assert mesh_report(v, f)["num_components"] == 2
    v2, f2, n = drop_small_components(v, f, 50)
    assert n == 1 and len(f2) == 80 and len(v2) == len(big.vertices)
    rep = mesh_report(v2, f2)
    assert rep["watertight"] and rep["num_components"] == 1
    assert np.allclose(np.sort(v2, 0), np.sort(big.vertices, 0))
    v3, f3, n3 = drop_small_components(v, f, 1)
    assert n3 == 0 and len(f3) == 100
    assert drop_small_components(v, f, 10_000)[1].shape == (0, 3)


def test_export_min_component_faces(run, capsys):
    from adele.eval.export import main

    run_dir, _ = run
    out = os.path.join(run_dir, "exp_comp.ply")
    assert main([run_dir, "--out", out, "--no-albedo", "--min-component-faces", "2"]) == 0
    assert "faces" in capsys.readouterr().out
    assert main([run_dir, "--out", out, "--no-albedo", "--min-component-faces", "100000000"]) == 1
    assert "removes every component" in capsys.readouterr().err
    assert main([run_dir, "--min-component-faces", "-1"]) == 2


def test_eval_cli_reports_all_metrics(run):
    from adele.eval.cli import main

    run_dir, _ = run
    out = os.path.join(run_dir, "eval_test.json")
    assert main([run_dir, "--visibility-filter", "--cull-unseen", "--out", out]) == 0
    r = json.load(open(out))
    for k in ("psnr", "ssim", "psnr_albedo", "ssim_albedo", "chamfer", "accuracy", "completeness", "f_score",
              "mesh_quality", "visibility_filter", "cull_unseen"):
        assert k in r, k
    assert r["mesh_quality"]["watertight"]
    assert 0 < r["visibility_filter"]["faces_kept"] <= r["visibility_filter"]["faces_before"]
    metrics = json.load(open(os.path.join(run_dir, "metrics.json")))
    assert r["psnr"] == pytest.approx(metrics["psnr"], abs=1e-4)  # same checkpoint, same renderer
    # evaluating the exported mesh file against itself as GT gives ~0 Chamfer
    mesh = os.path.join(run_dir, "mesh.ply")
    out2 = os.path.join(run_dir, "eval_self.json")
    assert main([run_dir, "--mesh", mesh, "--gt", mesh, "--no-images", "--out", out2]) == 0
    assert json.load(open(out2))["chamfer"] < 5e-3


def test_triangle_view_counts_with_rasterizer():
    from adele.cameras import Cameras, look_at
    from adele.eval.mesh_quality import triangle_view_counts, visibility_filter

    # a big quad (z = 0.2) hides a small quad (z = -0.2) from a camera on +z; a camera on -z sees
    # the small quad and the rim of the big one around it
    v = np.array([[-1, -1, 0.2], [1, -1, 0.2], [1, 1, 0.2], [-1, 1, 0.2],
                  [-.5, -.5, -.2], [.5, -.5, -.2], [.5, .5, -.2], [-.5, .5, -.2]], np.float32)
    f = np.array([[0, 1, 2], [0, 2, 3], [4, 6, 5], [4, 7, 6]], np.int32)
    K = torch.tensor([[20.0, 0, 16], [0, 20.0, 16], [0, 0, 1]])
    c2w = torch.stack([look_at((0, 0, 3.0), (0, 0, 0)), look_at((0, 0, -3.0), (0, 0, 0))])
    cams = Cameras(c2w, K.expand(2, 3, 3).clone(), 32, 32)
    cnt = triangle_view_counts(v, f, cams, scale=1.0)
    assert cnt.tolist() == [2, 2, 1, 1]
    cnt_front = triangle_view_counts(v, f, cams[0], scale=2.0)
    assert cnt_front.tolist() == [1, 1, 0, 0]
    vv, ff = visibility_filter(v, f, cnt, min_views=2)  # App. C: seen in <= 1 view -> unobserved
    assert ff.shape == (2, 3) and len(vv) == 4 and np.allclose(vv[:, 2], 0.2)


def test_dtu_protocol_reads_ground_truth_files(tmp_path):
    import trimesh
    from scipy.io import savemat

    from adele.eval.dtu import dtu_evaluate_mesh

    scan = 24
    root = tmp_path / "dtu"
    (root / "ObsMask").mkdir(parents=True)
    (root / "Points" / "stl").mkdir(parents=True)
    # GT: a 20 mm sphere at (100, 50, 600) scanned densely; mesh: the same sphere in normalised units
    center, radius = np.array([100.0, 50.0, 600.0]), 20.0
    sph = trimesh.creation.icosphere(6, radius=radius)  # GT point spacing ~0.3 mm
    stl = sph.vertices + center
    trimesh.PointCloud(stl).export(root / "Points" / "stl" / f"stl{scan:03d}_total.ply")
    bb = np.stack([center - 30, center + 30])
    savemat(root / "ObsMask" / f"ObsMask{scan}_10.mat",
            {"ObsMask": np.ones((61, 61, 61), np.uint8), "BB": bb, "Res": np.array([[1.0]])})
    savemat(root / "ObsMask" / f"Plane{scan}.mat", {"P": np.array([[0.0], [0.0], [1.0], [-550.0]])})
    scale_mat = np.diag([50.0, 50.0, 50.0, 1.0])
    scale_mat[:3, 3] = center
    m = trimesh.creation.icosphere(4, radius=radius / 50.0)
    out = dtu_evaluate_mesh(m.vertices, m.faces, scan, str(root), scale_mat=scale_mat)
    assert out["accuracy"] < 0.25 and out["completeness"] < 0.25  # GT spacing floor
    bigger = trimesh.creation.icosphere(4, radius=(radius + 1.0) / 50.0)
    out2 = dtu_evaluate_mesh(bigger.vertices, bigger.faces, scan, str(root), scale_mat=scale_mat)
    assert out2["chamfer"] == pytest.approx(1.0, abs=0.15)
    with pytest.raises(FileNotFoundError, match="ObsMask25"):
        dtu_evaluate_mesh(m.vertices, m.faces, 25, str(root), scale_mat=scale_mat)


def _box_and_blob(center, far):
    """A 0.4-side box at ``center`` (the object, inside the ROI) plus a same-size box at ``far``
    (geometry outside the ROI), as one mesh; and 30k GT points sampled on the object box only."""
    import trimesh

    from adele.eval.metrics import sample_mesh

    obj = trimesh.creation.box(extents=(0.4, 0.4, 0.4))
    obj.apply_translation(center)
    blob = trimesh.creation.box(extents=(0.4, 0.4, 0.4))
    blob.apply_translation(far)
    both = trimesh.util.concatenate([obj, blob])
    gt = sample_mesh(obj.vertices, obj.faces, 30_000, seed=1)
    return np.asarray(both.vertices), np.asarray(both.faces), gt


def test_roi_chamfer_ignores_geometry_outside_the_roi():
    from adele.eval.crop import inside_roi, roi_chamfer
    from adele.eval.metrics import mesh_chamfer
    from adele.eval import final
    from adele.model.roi import ROI

    assert final.roi_chamfer is roi_chamfer  # the final evaluation uses this very function
    roi = ROI("cube", (0.3, -0.2, 0.1), 0.5)
    c = np.array(roi.center)
    v, f, gt = _box_and_blob(c, c + [2.0, 0.0, 0.0])
    assert inside_roi(gt, roi, 0.05).all()
    assert not inside_roi(v[8:], roi, 0.05).any()  # the blob's vertices
    full = mesh_chamfer(v, f, gt, n_samples=20_000)
    crop = roi_chamfer(v, f, gt, roi, 0.05, n_samples=20_000)
    assert full["accuracy"] > 0.5 and full["chamfer"] > 0.3  # half the mesh samples are 2 away
    assert crop["chamfer"] < 0.01 and crop["f_score"] > 0.5
    assert 0.4 * 20_000 < crop["pred_points"] < 0.6 * 20_000 and crop["gt_points"] == len(gt)
    # a margin that cuts into the object drops points on both sides
    tight = roi_chamfer(v, f, gt, ROI("cube", roi.center, 0.25), 0.1, n_samples=20_000)
    assert tight["gt_points"] < len(gt) and tight["pred_points"] < crop["pred_points"]
    # transform: the crop is in the ROI's frame, distances in the transformed one (x2 scale -> x2 Chamfer)
    t = np.diag([2.0, 2.0, 2.0, 1.0])
    t[:3, 3] = [5.0, -1.0, 0.5]
    scaled = roi_chamfer(v, f, gt, roi, 0.05, n_samples=20_000, transform=t)
    assert scaled["pred_points"] == crop["pred_points"]
    assert scaled["chamfer"] == pytest.approx(2.0 * crop["chamfer"], rel=1e-9)
    # nothing inside -> inf, not an exception
    empty = roi_chamfer(v, f, gt, ROI("cube", (9.0, 9.0, 9.0), 0.5), 0.05, n_samples=1000)
    assert empty["chamfer"] == float("inf") and empty["f_score"] == 0.0


def test_eval_cli_crops_chamfer_to_the_roi(run, tmp_path):
    import shutil

    import trimesh
    import yaml

    from adele.eval.cli import main

    run_dir, scene = run
    v, f, gt = _box_and_blob((0.0, 0.0, 0.0), (2.5, 0.0, 0.0))
    mesh = str(tmp_path / "blob.ply")
    trimesh.Trimesh(v, f, process=False).export(mesh)
    gt_path = str(tmp_path / "gt.npy")
    np.save(gt_path, gt)
    args = [run_dir, "--mesh", mesh, "--gt", gt_path, "--no-images"]

    def ev(*extra, rd=run_dir):
        out = str(tmp_path / f"eval_{len(os.listdir(tmp_path))}.json")
        assert main([rd] + args[1:] + ["--out", out] + list(extra)) == 0
        return json.load(open(out))

    full = ev()
    assert "chamfer_crop" not in full and full["chamfer"] > 0.3
    crop = ev("eval.chamfer_crop=roi", "eval.crop_margin=0.05")  # command-line override
    lo, hi = np.array(crop["chamfer_crop"]["roi"])
    assert (lo < -0.25).all() and (hi > 0.25).all() and (hi < 2.0).all()  # the run's ROI holds the box only
    assert crop["chamfer"] < 0.01 and crop["chamfer_crop"]["margin"] == 0.05
    assert crop["chamfer_crop"]["gt_points"] == len(gt)
    # the run's config.yaml says roi (as configs/large_scene*.yaml do): same figure without overrides
    rd2 = str(tmp_path / "run_roi")
    shutil.copytree(run_dir, rd2)
    cfg = yaml.safe_load(open(os.path.join(rd2, "config.yaml")))
    cfg.setdefault("eval", {}).update(chamfer_crop="roi", crop_margin=0.05)
    yaml.safe_dump(cfg, open(os.path.join(rd2, "config.yaml"), "w"))
    from_cfg = ev(rd=rd2)
    assert from_cfg["chamfer"] == pytest.approx(crop["chamfer"], rel=1e-12)
    assert from_cfg["chamfer_crop"] == crop["chamfer_crop"]
    # ... and an override still turns it off
    assert "chamfer_crop" not in ev("eval.chamfer_crop=none", rd=rd2)
    # world-unit GT: cropped in normalised coordinates, distances in world units
    inv = np.linalg.inv(scene.normalization.numpy())
    np.save(gt_path, gt @ inv[:3, :3].T + inv[:3, 3])
    world = ev("--gt-world", "eval.chamfer_crop=roi")
    scale = abs(np.linalg.det(inv[:3, :3])) ** (1 / 3)
    assert world["chamfer_units"] == "dataset world"
    assert world["chamfer"] == pytest.approx(scale * crop["chamfer"], rel=1e-6)
    # bad overrides are reported, not ignored
    assert main(args + ["eval.chamfer_crop=box"]) == 2
    assert main(args + ["eval.no_such_key=1"]) == 2
