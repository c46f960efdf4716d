"""``adele-eval``: evaluate a trained run (or any mesh) -- images, geometry, DTU protocol, mesh quality.

    adele-eval RUN_DIR [--iteration N | --checkpoint PATH] [--mesh MESH.ply [--mesh-world]]
               [--gt GT.ply|GT.npy [--gt-world]] [--gt-mesh GT_MESH.ply] [--dtu-gt-dir DIR [--scan N]]
               [--visibility-filter] [--cull-unseen] [--no-images] [--device cpu] [--out eval.json]
               [section.key=value ...]

Trailing ``section.key=value`` items override the run's ``config.yaml`` (as for ``adele-train``; meant
for the ``eval.*`` options, e.g. ``eval.chamfer_crop=roi eval.crop_margin=0.1 eval.chamfer_samples=50000``).

Reported (JSON, also printed):

- ``psnr`` / ``ssim``: test views, native rendering (neural-shaded mesh, the trainer's mesh branch
  with the surface sample, analytic antialiasing at the image resolution); ``psnr_ss`` / ``ssim_ss``:
  the same renderer at ``eval.supersample`` x the resolution, box-filtered down (silhouette pixels then
  get their true fractional coverage, as in supersampled ground truth); ``psnr_albedo`` /
  ``ssim_albedo``: the extracted mesh drawn with its diffuse vertex albedo only (baked from the colour
  network, or the vertex colours of ``--mesh``). SSIM is mip-NeRF's (Gaussian 11 taps, sigma 1.5).
- ``chamfer`` (mean of ``accuracy`` and ``completeness``), ``f_score`` at ``eval.fscore_threshold``
  against ``--gt`` (a mesh -- sampled by area -- or a point cloud) or the scene's GT surface points
  (synthetic scene), in normalised units unless the GT is given in world units (``--gt-world``: the mesh
  is then mapped to the dataset's coordinates first). With ``eval.chamfer_crop=roi`` (large-scene
  configs) mesh samples and GT points are both cropped to the run's ROI box shrunk by ``eval.crop_margin``
  (:func:`adele.eval.crop.roi_chamfer`, the trainer's crop; the box is in normalised coordinates, world
  GT is mapped into them for the crop) and ``chamfer_crop`` records the box, margin and point counts.
- ``gt_mesh``: Chamfer / accuracy / completeness / F-score at ``eval.gt_mesh_fscore`` (0.005) against a GT
  *mesh* in the dataset's own frame (``--gt-mesh``, ``eval.gt_mesh``, or ``DATA_PATH/gt_mesh.ply``), both
  surfaces sampled by area (:mod:`adele.eval.gt_mesh`), in world units.
- ``dtu``: the official DTU protocol (:mod:`adele.eval.dtu`) in DTU world millimetres, when
  ``--dtu-gt-dir`` points at the DTU ground truth (ObsMask/, Points/stl/); ``--scan`` defaults to the
  number in the data path (``scan24`` -> 24).
- ``--visibility-filter`` (App. C: triangles seen in <= 1 training view rendered at 2x resolution are
  unobserved, vertices with only unobserved triangles are removed) and ``--cull-unseen`` (ORB-style:
  triangles seen in no training view are removed) apply before the geometric metrics.
- ``mesh_quality``: watertight, manifold, counts, angle histogram (:mod:`adele.eval.mesh_quality`).

Bad input exits with status 2 and a message naming the option and file before any work and before
``--out`` is written: a missing, empty or unreadable ``--mesh`` / ``--gt``, a ``--dtu-gt-dir`` without
the scan's files, ``--out`` in a missing directory, a run directory, config or checkpoint that cannot be
used (checkpoints are read as ``adele-export`` reads them, ``--trust-legacy-checkpoint`` included).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys

import numpy as np
import torch


class InputError(ValueError):
    """A file argument cannot be read as what it should be; the message names the option and the file."""


def _load_points(path: str, option: str = "--gt") -> np.ndarray:
    """[P,3] float64 points of a .npy array or of a mesh / point-cloud file (a mesh is sampled by area)."""
    try:
        if path.endswith(".npy"):
            pts = np.load(path, allow_pickle=False).astype(np.float64).reshape(-1, 3)
        else:
            import trimesh

            m = trimesh.load(path, process=False)
            if hasattr(m, "faces") and len(getattr(m, "faces", [])):
                from .metrics import sample_mesh

                pts = sample_mesh(m.vertices, m.faces, 200_000, seed=0)
            else:
                pts = np.asarray(m.vertices, dtype=np.float64).reshape(-1, 3)
    except Exception as e:  # noqa: BLE001 - any parser failure is a bad input file
        raise InputError(f"{option}: cannot read points from {path} ({type(e).__name__}: {e})") from None
    if len(pts) == 0 or not np.isfinite(pts).all():
        raise InputError(f"{option}: {path} holds no points or non-finite ones")
    return pts


def _load_mesh(path: str, option: str = "--mesh"):
    """(verts [K,3] float32, faces [F,3] int32, vertex colours [K,3] in [0,1] or None) of a mesh file."""
    try:
        import trimesh

        m = trimesh.load(path, process=False, force="mesh")
        verts = np.asarray(m.vertices, dtype=np.float32).reshape(-1, 3)
        faces = np.asarray(m.faces, dtype=np.int32).reshape(-1, 3)
        vc = getattr(getattr(m, "visual", None), "vertex_colors", None)
    except Exception as e:  # noqa: BLE001 - any parser failure is a bad input file
        raise InputError(f"{option}: cannot read a mesh from {path} ({type(e).__name__}: {e})") from None
    if len(faces) == 0:
        raise InputError(f"{option}: {path} has no triangles")
    if not np.isfinite(verts).all() or faces.min() < 0 or faces.max() >= len(verts):
        raise InputError(f"{option}: {path} has non-finite vertices or face indices out of range")
    col = None
    if vc is not None and len(vc) == len(verts):
        col = torch.from_numpy(np.asarray(vc)[:, :3].astype(np.float32) / 255.0)
    return torch.from_numpy(verts), torch.from_numpy(faces), col


def image_metrics(tr, views, verts, faces, colors=None, native: bool = True, scale: float = 1.0,
                  supersample: int = 1, return_renders: bool = False) -> dict:
    """PSNR/SSIM over ``views`` of the mesh (``verts`` [K,3], ``faces`` [F,3]) rendered natively
    (neural shading, trainer's mesh branch, surface sample) and, with ``colors`` [K,3], with its
    diffuse vertex albedo only. ``scale`` != 1 evaluates at that resolution (GT area-resampled);
    ``supersample`` > 1 adds ``psnr_ss`` / ``ssim_ss``: native rendering at ``supersample`` x the
    resolution, box-filtered down to it. ``return_renders`` adds the native / albedo renders
    (key ``_renders``)."""
    from adele.ops.marching_tets import MTMesh

    from .metrics import psnr, ssim

    cams = views.cameras if scale == 1.0 else views.cameras.scaled(scale)
    gt = views.images
    if scale != 1.0:
        from adele.data.scene import downscale_images

        gt = downscale_images(gt, (cams.height, cams.width))
    dev = tr.dev
    mesh = MTMesh(verts.to(dev), faces.to(dev).to(torch.int32), torch.zeros(0, dtype=torch.int32),
                  torch.zeros(0, 2, dtype=torch.int32))
    out, renders = {}, {}

    def score(img, key):  # on the render's device (metrics compute on the GPU for CUDA tensors)
        out[f"psnr{key}"] = float(np.mean([psnr(img[b], gt[b]) for b in range(len(gt))]))
        out[f"ssim{key}"] = float(np.mean([ssim(img[b], gt[b]) for b in range(len(gt))]))

    if native:
        r = tr.render_views(cams, mesh=mesh, n_samples=1)
        score(r["rgb"], "")
        out["psnr_per_view"] = [float(psnr(r["rgb"][b], gt[b])) for b in range(len(gt))]
        renders["native"] = r
        if views.masks is not None and scale == 1.0:
            a, b = r["mask"].cpu() > 0.5, views.masks > 0.5
            out["mask_iou"] = float((a & b).sum() / (a | b).sum().clamp_min(1))
        if supersample and supersample > 1:
            s = int(supersample)
            rs = tr.render_views(cams.scaled(s), mesh=mesh, n_samples=1)["rgb"]
            rs = torch.nn.functional.avg_pool2d(rs.permute(0, 3, 1, 2), s).permute(0, 2, 3, 1)
            score(rs, "_ss")
            out["supersample"] = s
    if colors is not None:
        r = tr.render_views(cams, mesh=mesh, colors=colors.to(dev))
        score(r["rgb"], "_albedo")
        renders["albedo"] = r
    out["num_views"] = len(gt)
    if return_renders:
        out["_renders"] = renders
    return out


def _scan_from_path(p) -> int | None:
    m = re.search(r"scan_?(\d+)", str(p or ""))
    return int(m.group(1)) if m else None


def main(argv=None) -> int:
    from adele.eval.export import load_run

    p = argparse.ArgumentParser(prog="adele-eval", description="Evaluate an adele run or mesh.")
    p.add_argument("run_dir")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--iteration", "-i", type=int, default=None)
    g.add_argument("--checkpoint", default=None)
    p.add_argument("--mesh", default=None, help="evaluate this mesh file instead of the checkpoint's")
    p.add_argument("--mesh-world", action="store_true", help="--mesh is in the dataset's original coordinates")
    p.add_argument("--gt", default=None, help="GT mesh / point cloud (.ply/.obj/.npy)")
    p.add_argument("--gt-world", action="store_true", help="--gt is in the dataset's original coordinates")
    p.add_argument("--gt-mesh", default=None,
                   help="GT mesh in the dataset's own frame, scored there (F-score at eval.gt_mesh_fscore); default: "
                   "eval.gt_mesh or DATA_PATH/gt_mesh.ply when present")
    p.add_argument("--dtu-gt-dir", default=None, help="DTU ground truth root (ObsMask/, Points/stl/)")
    p.add_argument("--scan", type=int, default=None)
    p.add_argument("--visibility-filter", action="store_true")
    p.add_argument("--cull-unseen", action="store_true")
    p.add_argument("--no-images", action="store_true", help="skip the image metrics")
    p.add_argument("--device", default="cpu")
    p.add_argument("--out", default=None, help="JSON output (default: RUN_DIR/eval.json)")
    p.add_argument("--trust-legacy-checkpoint", action="store_true",
                   help="accept a checkpoint of an older adele (pickled numpy arrays; only if you wrote it "
                   "yourself) and rewrite it in the safe format")
    p.add_argument("overrides", nargs="*", metavar="section.key=value",
                   help="config overrides, e.g. eval.chamfer_crop=roi eval.crop_margin=0.1")
    a = p.parse_intermixed_args(argv)  # overrides may follow options: RUN_DIR --no-images eval.x=y

    from adele.cliargs import input_dir, input_file, output_file

    from . import metrics as M
    from .albedo import bake_albedo
    from .crop import roi_chamfer
    from .dtu import gt_files
    from .mesh_quality import cull_unseen, mesh_report, triangle_view_counts, visibility_filter

    def fail(msg: str) -> int:
        print(f"adele-eval: error: {msg}", file=sys.stderr)
        return 2

    # file arguments first (cheap), then the run (config, checkpoint, scene), then the work
    checks = [input_file(a.mesh, "--mesh") if a.mesh else None, input_file(a.gt, "--gt") if a.gt else None,
              input_dir(a.dtu_gt_dir, "--dtu-gt-dir") if a.dtu_gt_dir else None,
              output_file(a.out, "--out") if a.out else None]
    if any(checks):
        return fail(next(c for c in checks if c))
    try:
        user_mesh = _load_mesh(a.mesh) if a.mesh else None
        gt_file_pts = _load_points(a.gt) if a.gt else None
    except InputError as e:
        return fail(str(e))
    try:
        cfg, scene, tr, ck = load_run(a.run_dir, a.checkpoint, a.iteration, a.device, overrides=a.overrides,
                                      trust_legacy=a.trust_legacy_checkpoint,
                                      warn=lambda m: print(f"adele-eval: warning: {m}", file=sys.stderr))
    except (FileNotFoundError, RuntimeError, ValueError) as e:  # (ConfigError is a ValueError)
        return fail(str(e))
    scan = None
    if a.dtu_gt_dir:
        scan = a.scan if a.scan is not None else _scan_from_path(cfg.data.path)
        if scan is None:
            return fail("--scan is needed (not found in data.path)")
        missing = [f for f in gt_files(a.dtu_gt_dir, scan) if not os.path.isfile(f)]
        if missing:
            return fail(f"--dtu-gt-dir: DTU ground-truth file missing for scan {scan}: {missing[0]}")
    norm = scene.normalization.to(torch.float64)
    inv = torch.linalg.inv(norm)
    res = {"run_dir": os.path.abspath(a.run_dir), "checkpoint": ck, "iteration": tr.iteration}
    colors = None
    if a.mesh:
        verts, faces, colors = user_mesh
        if a.mesh_world:
            verts = (verts.double() @ norm[:3, :3].T + norm[:3, 3]).float()
        res["mesh"] = os.path.abspath(a.mesh)
    else:
        mesh = tr.extract_mesh(grad=False)
        verts, faces = mesh.verts.detach().cpu(), mesh.faces.cpu()
        if mesh.num_faces:
            from adele.render.mesh import vertex_normals

            v_d, f_d = mesh.verts.detach(), mesh.faces
            colors = bake_albedo(v_d, vertex_normals(v_d, f_d), tr.fields.shade,
                                 n_dirs=cfg.eval.albedo_directions).clamp(0, 1).cpu()
    if faces.shape[0] == 0:
        print("adele-eval: error: the mesh is empty", file=sys.stderr)
        return 1
    res["mesh_quality"] = mesh_report(verts, faces)
    if not a.no_images:
        views = scene.test if len(scene.test) else scene.train
        res["image_split"] = "test" if len(scene.test) else "train"
        res.update(image_metrics(tr, views, verts, faces, colors, native=True, scale=cfg.eval.render_scale,
                                 supersample=cfg.eval.supersample))
    # filters for the geometric metrics
    gv, gf = verts.numpy(), faces.numpy()
    if a.visibility_filter or cfg.eval.visibility_filter:
        cnt = triangle_view_counts(gv, gf, scene.train.cameras, scale=2.0, device=tr.dev)
        gv, gf = visibility_filter(gv, gf, cnt, min_views=2)
        res["visibility_filter"] = {"faces_kept": int(len(gf)), "faces_before": int(len(faces))}
    if a.cull_unseen or cfg.eval.cull_unseen:
        cnt = triangle_view_counts(gv, gf, scene.train.cameras, scale=1.0, device=tr.dev)
        n0 = len(gf)
        gv, gf = cull_unseen(gv, gf, cnt)
        res["cull_unseen"] = {"faces_kept": int(len(gf)), "faces_before": int(n0)}
    gt_pts = None
    world = False
    if a.gt:
        gt_pts = gt_file_pts
        world = a.gt_world
    elif scene.gt_points is not None:
        gt_pts = scene.gt_points.numpy().astype(np.float64)
    if gt_pts is not None and len(gf):
        thr = cfg.eval.fscore_threshold
        if cfg.eval.chamfer_crop == "roi":
            # crop in normalised coordinates (the ROI's), distances in the GT's units
            gn = gt_pts @ norm[:3, :3].numpy().T + norm[:3, 3].numpy() if world else gt_pts
            c = roi_chamfer(gv, gf, gn, tr.roi, cfg.eval.crop_margin, n_samples=cfg.eval.chamfer_samples,
                            threshold=thr, transform=inv.numpy() if world else None)
            res["chamfer_crop"] = {"roi": tr.roi.aabb, "margin": cfg.eval.crop_margin,
                                   "pred_points": c.pop("pred_points"), "gt_points": c.pop("gt_points")}
        else:
            ev = gv
            if world:
                ev = gv @ inv[:3, :3].numpy().T + inv[:3, 3].numpy()
            c = M.mesh_chamfer(ev, gf, gt_pts, n_samples=cfg.eval.chamfer_samples, threshold=thr)
        res.update({k: c[k] for k in ("chamfer", "accuracy", "completeness", "precision", "recall", "f_score")})
        res["chamfer_units"] = "dataset world" if world else "normalised"
    from .gt_mesh import find_gt_mesh, gt_mesh_metrics

    gt_mesh = a.gt_mesh or find_gt_mesh(cfg)
    if gt_mesh:
        res["gt_mesh"] = gt_mesh_metrics(gv, gf, norm.numpy(), gt_mesh, n_samples=cfg.eval.chamfer_samples,
                                         threshold=cfg.eval.gt_mesh_fscore)
    if a.dtu_gt_dir:
        from .dtu import dtu_evaluate_mesh

        try:
            res["dtu"] = dtu_evaluate_mesh(gv, gf, scan, a.dtu_gt_dir, scale_mat=inv.numpy())
        except (OSError, ValueError, KeyError) as e:  # unreadable ground-truth files
            return fail(f"--dtu-gt-dir: cannot read the DTU ground truth of scan {scan} in {a.dtu_gt_dir}: {e}")
    out = a.out or os.path.join(a.run_dir, "eval.json")
    tmp = out + ".tmp"
    with open(tmp, "w") as f:
        json.dump(res, f, indent=2, default=lambda o: o.item() if hasattr(o, "item") else str(o))
    os.replace(tmp, out)
    short = {k: res[k] for k in ("psnr", "ssim", "psnr_ss", "psnr_albedo", "ssim_albedo", "chamfer", "accuracy",
                                 "completeness", "f_score") if k in res}
    short["watertight"] = res["mesh_quality"]["watertight"]
    short["num_faces"] = res["mesh_quality"]["num_faces"]
    if "dtu" in res:
        short["dtu_chamfer_mm"] = res["dtu"]["chamfer"]
    if "gt_mesh" in res:
        short.update({f"gt_mesh_{k}": res["gt_mesh"][k] for k in ("chamfer", "accuracy", "completeness", "f_score")})
    print(json.dumps(short, default=lambda o: None if (isinstance(o, float) and not math.isfinite(o)) else o))
    print(f"adele-eval: wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
