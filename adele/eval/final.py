"""The final evaluation of a trained model (:func:`evaluate`; the end of :func:`adele.train.loop.train`):
the extracted mesh (tet grid, or a dense lattice with ``eval.dense_extraction``) with baked albedo
(``mesh.ply``), test PSNR / SSIM (neural-shaded mesh and diffuse vertex albedo), Chamfer / F-score against
the scene's GT points (visibility filtering, ROI crop), against a GT mesh, the mesh-quality report and,
with ``meta['eval_masks']``, background / foreground PSNR.

It takes a :class:`adele.model.bundle.ModelBundle` (fields + grid + config + ROI) and the scene, never a
trainer, so evaluation, export and the viewers load a checkpoint without the training code.
"""

from __future__ import annotations

import logging
import math
import os
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Optional

import numpy as np
import torch

from adele.eval.albedo import bake_albedo
from adele.eval.cli import image_metrics
from adele.eval.crop import roi_chamfer
from adele.eval.dense import extract_dense
from adele.eval.export import write_mesh
from adele.eval.gt_mesh import find_gt_mesh, gt_mesh_metrics
from adele.eval.mesh_quality import cull_unseen, mesh_report, triangle_view_counts, visibility_filter
from adele.eval.metrics import mesh_chamfer, psnr
from adele.model.bundle import ModelBundle
from adele.render.mesh import vertex_normals
from adele.train.previews import PANEL_LABELS, preview_grid_u8, write_png
from adele.numfmt import decimals

log = logging.getLogger("adele.train")


def evaluate(model: ModelBundle, scene, out_dir: Optional[str] = None, write_outputs: bool = True) -> dict:
    """Final extraction + evaluation: mesh.ply with baked albedo, test PSNR/SSIM (neural-shaded mesh and
    diffuse vertex albedo), Chamfer/F-score vs the scene's GT points, mesh-quality report.

    The host-only parts (writing mesh.ply, the mesh report, encoding the final preview PNGs) run on
    worker threads while the device renders the test views and the Chamfer distance is computed;
    ``eval_parts_s`` has each part's own seconds and ``wait``, the time spent waiting for the workers
    at the end."""
    cfg = model.cfg
    parts, t_last = {}, time.perf_counter()

    def mark(name):  # seconds per evaluation part (device synchronised), metrics["eval_parts_s"]
        nonlocal t_last
        if model.dev.type == "cuda":
            torch.cuda.synchronize(model.dev)
        now = time.perf_counter()
        parts[name] = decimals(now - t_last, 3)
        t_last = now

    def timed(name, fn, *args):  # a worker part: its own duration
        t0 = time.perf_counter()
        out = fn(*args)
        parts[name] = decimals(time.perf_counter() - t0, 3)
        return out

    if cfg.eval.dense_extraction > 0:  # a dense lattice instead of the tet grid (adele.eval.dense)
        mesh = extract_dense(model.fields.sdf_chunked, int(cfg.eval.dense_extraction), model.roi, device=model.dev)
    else:
        mesh = model.extract_mesh(grad=False)
    verts, faces = mesh.verts.detach(), mesh.faces
    res = {"num_points": int(model.grid.num_points), "num_faces": int(mesh.num_faces),
           "num_vertices": int(mesh.num_verts), "iteration": int(model.iteration), "eval_parts_s": parts}
    if cfg.eval.dense_extraction > 0:
        res["extraction"] = {"lattice": int(cfg.eval.dense_extraction), "points": int(cfg.eval.dense_extraction) ** 3}
    mark("extract")
    if mesh.num_faces == 0:
        log.error("final mesh is empty (the SDF has one sign at every grid vertex)")
        res.update(chamfer=math.inf, accuracy=math.inf, completeness=math.inf, f_score=0.0,
                   psnr=float("nan"), ssim=float("nan"), watertight=False)
        return res
    with torch.no_grad():
        vn = vertex_normals(verts, faces)
        albedo = bake_albedo(verts, vn, model.fields.shade, n_dirs=cfg.eval.albedo_directions).clamp(0, 1)
    mark("albedo")
    gv, gf = verts.cpu().numpy(), faces.cpu().numpy()
    with ThreadPoolExecutor(max_workers=2, thread_name_prefix="adele-eval") as pool:
        jobs = []
        if write_outputs and out_dir:
            jobs.append(pool.submit(timed, "write_mesh", write_mesh, os.path.join(out_dir, "mesh.ply"), gv, gf,
                                    albedo.cpu().numpy()))
        rep_job = pool.submit(timed, "mesh_report", mesh_report, verts, faces)  # on the mesh's device
        # image metrics on the test views (falls back to training views when there are none)
        views = scene.test if len(scene.test) else scene.train
        res["image_split"] = "test" if len(scene.test) else "train"
        im = image_metrics(model, views, verts, faces, albedo, native=True, scale=cfg.eval.render_scale,
                           supersample=cfg.eval.supersample, return_renders=True)
        renders = im.pop("_renders")
        res.update(im)
        mark("image_metrics")
        if write_outputs and out_dir:
            gt = views.images if cfg.eval.render_scale == 1.0 else None
            if gt is not None:
                k = min(4, len(gt))
                for name, key in (("final_test.png", "native"), ("final_test_albedo.png", "albedo")):
                    labels = PANEL_LABELS if key == "native" else ("GT", "albedo") + PANEL_LABELS[2:]
                    img = preview_grid_u8(gt[:k], {kk: v[:k] for kk, v in renders[key].items()}, labels=labels).cpu()
                    jobs.append(pool.submit(write_png, os.path.join(out_dir, "previews", name), img, 1))
                mark("previews")
        res.update(_chamfer_metrics(model, scene, cfg, gv, gf))
        if scene.gt_points is not None:
            mark("chamfer")
        gt_mesh = find_gt_mesh(cfg)
        if gt_mesh is not None:  # world-frame geometry against a GT mesh (adele.eval.gt_mesh)
            res["gt_mesh"] = gt_mesh_metrics(gv, gf, scene.normalization.numpy(), gt_mesh,
                                             n_samples=cfg.eval.chamfer_samples, threshold=cfg.eval.gt_mesh_fscore)
            if scene.gt_points is None:  # the run's headline geometry figures
                res.update({k: res["gt_mesh"][k] for k in ("chamfer", "accuracy", "completeness", "precision",
                                                            "recall", "f_score")})
                res["fscore_threshold"] = cfg.eval.gt_mesh_fscore
            mark("gt_mesh")
        t_wait = time.perf_counter()
        rep = rep_job.result()
        for j in jobs:
            j.result()
        parts["wait"] = decimals(time.perf_counter() - t_wait, 3)
    res.update(watertight=rep["watertight"], manifold=rep["vertex_manifold"],
               num_components=rep["num_components"], mesh_quality=rep)
    em = (scene.meta.get("eval_masks") or {}).get(res["image_split"])
    if em is not None and cfg.eval.render_scale == 1.0:
        res.update(background_metrics(renders["native"]["rgb"].cpu(), views.images, em))
    return res


def _chamfer_metrics(model: ModelBundle, scene, cfg, gv: np.ndarray, gf: np.ndarray) -> dict:
    """Chamfer / F-score of the mesh (numpy [V,3], [F,3]) against the scene's GT points, after the
    configured visibility filtering and crop; None entries without GT points."""
    res = {}
    if scene.gt_points is None:
        return dict(chamfer=None, accuracy=None, completeness=None, f_score=None)
    if cfg.eval.visibility_filter or cfg.eval.cull_unseen:
        if cfg.eval.visibility_filter:  # App. C: seen in <= 1 training view at 2x -> dropped
            cnt = triangle_view_counts(gv, gf, scene.train.cameras, scale=2.0, device=model.dev)
            gv, gf = visibility_filter(gv, gf, cnt, min_views=2)
        if cfg.eval.cull_unseen:
            cnt = triangle_view_counts(gv, gf, scene.train.cameras, scale=1.0, device=model.dev)
            gv, gf = cull_unseen(gv, gf, cnt)
        res["filtered_num_faces"] = int(len(gf))
    if cfg.eval.chamfer_crop == "roi":
        c = roi_chamfer(gv, gf, scene.gt_points.numpy(), model.roi, cfg.eval.crop_margin,
                        n_samples=cfg.eval.chamfer_samples, threshold=cfg.eval.fscore_threshold)
        res["chamfer_crop"] = {"roi": model.roi.aabb, "margin": cfg.eval.crop_margin,
                               "pred_points": c.pop("pred_points"), "gt_points": c.pop("gt_points")}
    elif cfg.eval.chamfer_crop == "none":
        c = mesh_chamfer(gv, gf, scene.gt_points.numpy(),
                           n_samples=cfg.eval.chamfer_samples, threshold=cfg.eval.fscore_threshold)
    else:
        raise ValueError(f"eval.chamfer_crop: expected none or roi, got {cfg.eval.chamfer_crop!r}")
    res.update({k: c[k] for k in ("chamfer", "accuracy", "completeness", "precision", "recall", "f_score")})
    res["fscore_threshold"] = cfg.eval.fscore_threshold
    return res


def background_metrics(rgb: torch.Tensor, gt: torch.Tensor, fg_mask: torch.Tensor) -> dict:
    """PSNR over the background pixels (``fg_mask < 0.5``: rays that leave the ROI without hitting the
    explicit geometry, explained by the environment model) and over the foreground pixels, pooled over
    all views (rgb / gt [N,H,W,3], fg_mask [N,H,W] coverage in [0,1])."""
    bgm = (fg_mask < 0.5).to(torch.float64)
    return {"psnr_background": psnr(rgb, gt, mask=bgm), "psnr_foreground": psnr(rgb, gt, mask=1.0 - bgm),
            "background_fraction": float(bgm.mean())}
