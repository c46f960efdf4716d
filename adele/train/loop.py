"""The training loop around :meth:`adele.train.trainer.Trainer.step` (paper App. A): iterations, resume,
per-iteration logging (``adele_progress`` lines in ``<run>/train.log``, the run logger of
:mod:`adele.train.loggers`), previews, test PSNR, checkpoints, the first Ctrl-C (SIGINT: finish the step,
write a checkpoint, stop), the time limit and the final evaluation (:func:`adele.eval.final.evaluate` of
the trained :class:`~adele.model.bundle.ModelBundle`).

Run directory (see :func:`train`): ``config.yaml``, ``checkpoints/``, ``previews/``, ``mesh.ply``,
``metrics.json``, ``train.log``, ``history.json``, ``curves.png``.
"""

from __future__ import annotations

import json
import logging
import math
import os
import signal
import time
from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch
from tqdm import tqdm

from adele.config import Config, save_config
from adele.data.scene import downscale_images
from adele.device import device_name, peak_memory
from adele.eval.final import evaluate
from adele.eval.metrics import mean_psnr, psnr
from adele.render.mesh import EmptyMeshError  # noqa: F401 -- adele-train catches it from here
from adele.train import checkpoint as ckpt
from adele.train.loggers import open_logger, training_scalars
from adele.train.previews import PANEL_LABELS, BackgroundWriter, plot_curves, preview_grid_u8, write_png
from adele.train.timers import StageTimers
from adele.train.trainer import NonFiniteLossError, Trainer, TrainingError
from adele.view.live import LiveViewer

log = logging.getLogger("adele.train")
# per-iteration statistics: written to <run>/train.log only (the console shows them in the tqdm bar)
plog = logging.getLogger("adele_progress")
plog.propagate = False


@dataclass
class TrainResult:
    status: str  # completed | interrupted | diverged
    iteration: int
    run_dir: str
    metrics: Optional[dict] = None


def _setup_logging(run_dir: Optional[str]):
    logger = logging.getLogger("adele")
    logger.setLevel(logging.INFO)
    handlers = []
    if run_dir:
        fh = logging.FileHandler(os.path.join(run_dir, "train.log"))
        fh.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        logger.addHandler(fh)
        handlers.append(fh)
        plog.setLevel(logging.INFO)
        plog.addHandler(fh)
    if not any(isinstance(h, logging.StreamHandler) and not isinstance(h, logging.FileHandler)
               for h in logger.handlers):
        sh = _TqdmHandler()
        sh.setFormatter(logging.Formatter("%(levelname)s %(message)s"))
        logger.addHandler(sh)
        handlers.append(sh)
    return handlers


class _TqdmHandler(logging.StreamHandler):
    """Log to stdout without breaking the tqdm bar."""

    def emit(self, record):
        try:
            tqdm.write(self.format(record))
        except Exception:  # noqa: BLE001
            super().emit(record)


class _SigintGuard:
    """First Ctrl-C: finish the current step, save a checkpoint, stop. Second: abort immediately."""

    def __init__(self):
        self.requested = False
        self._old = None

    def __enter__(self):
        try:
            self._old = signal.signal(signal.SIGINT, self._handler)
        except ValueError:  # not the main thread
            self._old = None
        return self

    def _handler(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        log.warning("interrupt: finishing this step and writing a checkpoint (Ctrl-C again to abort)")

    def __exit__(self, *exc):
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)
        return False


def train(cfg: Config, scene, device="cpu", run_dir: Optional[str] = None, resume: Optional[str] = None,
          progress: bool = True, timers: Optional[StageTimers] = None, max_steps: Optional[int] = None,
          evaluate_at_end: bool = True, dist=None, max_time_s: Optional[float] = None,
          started_at: Optional[float] = None) -> TrainResult:
    """Train ADELE on ``scene`` and write the run directory (module docstring).

    Args:
        cfg: resolved configuration.
        scene: :class:`adele.data.scene.Scene` (normalised coordinates).
        device: "cpu" | "cuda" | "cuda:N" | Device.
        run_dir: output directory (created; the caller -- adele-train -- decides about overwriting).
        resume: a checkpoint file or a checkpoints directory to continue from (bit-identical in
            deterministic mode); True = the latest checkpoint in ``run_dir``; None/False starts fresh.
        progress: show a tqdm bar.
        max_steps: stop after this many steps in this call (tests, profiling); the schedule is unchanged.
        evaluate_at_end: extract the mesh and write metrics after the last iteration.
        dist: :class:`adele.train.distributed.DistContext` under torchrun (None = one process); ranks other
            than 0 are called with ``run_dir=None`` (rank 0 alone writes outputs).
        max_time_s: stop like a Ctrl-C (checkpoint, status "interrupted", continue with ``resume``) once
            this call has trained for this many seconds, e.g. to split a long run over time-limited jobs.
            Single process only (ranks could stop at different iterations).
        started_at: ``time.perf_counter()`` when the caller began this run (``adele-train``: before it loaded
            the scene), so ``setup_time_s`` and ``wall_time_s`` include that work; default: now.
    Returns a :class:`TrainResult`; NaN/inf losses raise :class:`NonFiniteLossError` after logging
    the last good checkpoint; an empty mesh with no volumetric branch raises :class:`EmptyMeshError`.
    """
    t_start = time.perf_counter() if started_at is None else float(started_at)
    if max_time_s is not None and dist is not None and getattr(dist, "enabled", False):
        raise ValueError("train: max_time_s is for single-process runs (ranks could stop at different iterations)")
    if run_dir:
        for sub in ("checkpoints", "previews"):
            os.makedirs(os.path.join(run_dir, sub), exist_ok=True)
        save_config(cfg, os.path.join(run_dir, "config.yaml"))
    handlers = _setup_logging(run_dir)
    try:
        return _train(cfg, scene, device, run_dir, resume, progress, timers, max_steps, evaluate_at_end, t_start,
                      dist, max_time_s)
    finally:
        lg = logging.getLogger("adele")
        for h in handlers:
            lg.removeHandler(h)
            plog.removeHandler(h)
            h.close()


def _train(cfg, scene, device, run_dir, resume, progress, timers, max_steps, evaluate_at_end, t_start, dist=None,
           max_time_s=None):
    if resume is True:  # adele-train --resume: the run directory's latest checkpoint
        if not run_dir:
            raise TrainingError("resume=True needs a run directory")
        resume = os.path.join(run_dir, "checkpoints")
    tr = Trainer(cfg, scene, device, run_dir, timers=timers, build_grid=not resume, dist=dist)
    if resume:
        path = resume
        if os.path.isdir(resume):  # the newest readable checkpoint (adele.train.checkpoint.find_checkpoint)
            d = resume if ckpt.list_checkpoints(resume) else os.path.join(resume, "checkpoints")
            if not ckpt.list_checkpoints(d):
                raise TrainingError(f"--resume: no checkpoint found in {resume}")
            found = ckpt.find_checkpoint(d, map_location=tr.dev)
            for p, why in found.skipped:
                log.warning("%s; resuming from an earlier checkpoint", why)
            path, st = found.path, found.state
        else:
            st = ckpt.load_checkpoint(path, map_location=tr.dev)
        tr.load_state_dict(st)
        log.info("resumed from %s at iteration %d", path, tr.iteration)
    else:
        log.info("scene %s: %d train / %d test views %dx%d, device %s", scene.name, len(scene.train),
                 len(scene.test), scene.train.width, scene.train.height, tr.device.name)
    total = int(cfg.train.iterations)
    end = total if max_steps is None else min(total, tr.iteration + int(max_steps))
    preview_views = scene.test if len(scene.test) else scene.train
    pv_idx = list(range(min(4, len(preview_views))))
    pv_cams = preview_views.cameras[pv_idx] if pv_idx else None

    bar = None
    if progress:
        bar = tqdm(total=total, initial=tr.iteration, dynamic_ncols=True, desc="adele", unit="it")
    status = "completed"
    writer = BackgroundWriter() if run_dir else None  # previews and checkpoints, off the training thread
    rlog = open_logger(cfg, run_dir, tr.iteration)  # train.logger (adele.train.loggers); a no-op without run_dir
    last_log = (tr.iteration, tr.wall_time_s)  # (iteration, training seconds) of the previous log, for step_ms
    wall0 = tr.wall_time_s
    t0 = time.perf_counter()
    setup0 = tr.setup_time_s  # earlier processes' setup; this one's is added so a checkpoint carries the sum
    tr.setup_time_s = setup0 + (t0 - t_start)
    last_ckpt = ckpt.latest_checkpoint(os.path.join(run_dir, "checkpoints")) if run_dir else None
    viewer = None  # train.viewer: the web viewer (adele.view.live), rank 0 only
    if cfg.train.viewer and tr.dist.is_main:
        viewer = LiveViewer(tr, scene)
    try:
        with _SigintGuard() as guard:
            while tr.iteration < end:
                it = tr.iteration
                try:
                    st = tr.step()
                except NonFiniteLossError as e:
                    msg = (f"{e}; training stopped. Last good checkpoint: {last_ckpt or 'none'} "
                           "(no mesh written from the diverged state)")
                    log.error(msg)
                    raise NonFiniteLossError(msg) from None
                tr.wall_time_s = wall0 + time.perf_counter() - t0
                done = it  # the iteration just completed
                if tr.schedule.log(done) or tr.iteration == end:
                    h = tr.history
                    h["it"].append(done)
                    h["loss"].append(st["loss"])
                    h["psnr"].append(st["psnr"])
                    h["points"].append(st["points"])
                    h["faces"].append(st["faces"])
                    h["lambda_mesh"].append(st["lambda_mesh"])
                    h["lambda_vol"].append(st["lambda_vol"])
                    h["sigma"].append(st["sigma"])
                    h["inv_s"].append(st["inv_s"])
                    h["time_s"].append(tr.wall_time_s)
                    mem = ""
                    if tr.dev.type == "cuda":
                        mem = f" gpu_peak {torch.cuda.max_memory_allocated(tr.dev) / 2**30:.2f}GiB"  # since process start
                    plog.info("it %d loss %.5f psnr %.2f points %d faces %d lambda_mesh %.3f lambda_vol %.3f "
                              "sigma %.1f inv_s %.1f time %.1fs%s", done, st["loss"], st["psnr"], st["points"],
                              st["faces"], st["lambda_mesh"], st["lambda_vol"], st["sigma"], st["inv_s"],
                              tr.wall_time_s, mem)
                    step_ms = 1e3 * (tr.wall_time_s - last_log[1]) / max(tr.iteration - last_log[0], 1)
                    rlog.log_scalars(done, training_scalars(st, step_ms, peak_memory(tr.dev)))
                    last_log = (tr.iteration, tr.wall_time_s)
                if bar is not None:
                    bar.update(1)
                    if done % 5 == 0 or tr.iteration == end:
                        bar.set_postfix(loss=f"{st['loss']:.3f}", psnr=f"{st['psnr']:.2f}", pts=st["points"],
                                        tris=st["faces"], refresh=False)
                side = []
                if run_dir and pv_cams is not None and tr.schedule.preview(done) and tr.iteration < end:
                    t_side = time.perf_counter()
                    _write_preview(tr, pv_cams, preview_views.images[pv_idx],
                                   os.path.join(run_dir, "previews", f"iter_{done:07d}.png"), writer,
                                   lambda img, s=done: rlog.log_image(s, "previews/iter", img))
                    side.append(f"preview {time.perf_counter() - t_side:.2f} s")
                ev = int(cfg.train.eval_every)
                if run_dir and ev > 0 and tr.iteration % ev == 0 and tr.iteration < end and len(scene.test):
                    t_side = time.perf_counter()
                    _log_test_psnr(tr, scene.test, done, rlog)
                    side.append(f"test PSNR {time.perf_counter() - t_side:.2f} s")
                if run_dir and tr.schedule.checkpoint(tr.iteration):
                    t_side = time.perf_counter()
                    last_ckpt = tr.save(writer=writer)
                    side.append(f"checkpoint {time.perf_counter() - t_side:.2f} s")
                if side:  # the training thread's share (PNG encoding and file writes run on the writer thread)
                    log.info("after iteration %d: %s on the training thread", done, ", ".join(side))
                if viewer is not None:
                    viewer.after_step(tr, end)
                if guard.requested:
                    status = "interrupted"
                    break
                if max_time_s is not None and time.perf_counter() - t0 >= max_time_s and tr.iteration < end:
                    log.warning("time limit of %.1f min reached at iteration %d: writing a checkpoint",
                                max_time_s / 60.0, tr.iteration)
                    status = "interrupted"
                    break
    except BaseException:
        _close_writer(writer)  # what was submitted is still written
        rlog.close()
        raise
    finally:
        if bar is not None:
            bar.close()
        if viewer is not None:
            viewer.close()
    will_eval = evaluate_at_end and tr.iteration >= total and status != "interrupted"
    save_last = bool(run_dir) and (status == "interrupted" or tr.iteration == end)
    metrics = None
    try:
        # the last checkpoint and curves.png are written on the writer thread; after a completed run they
        # overlap the evaluation (the fourteenth H100 run spent 3.3 s on them between training and evaluation)
        if save_last:
            last_ckpt = tr.save(writer=writer)
        if run_dir:
            with open(os.path.join(run_dir, "history.json"), "w") as f:
                json.dump(tr.history, f)
        if will_eval:
            t_eval = time.perf_counter()
            metrics = evaluate(tr.model, scene, run_dir, write_outputs=run_dir is not None)
            if run_dir and math.isfinite(metrics.get("psnr", math.nan)) and metrics.get("image_split") == "test":
                tr.history.setdefault("test_it", []).append(tr.iteration - 1)  # the final test PSNR on the curve
                tr.history.setdefault("test_psnr", []).append(float(metrics["psnr"]))
                with open(os.path.join(run_dir, "history.json"), "w") as f:
                    json.dump(tr.history, f)
    except BaseException:
        rlog.close()
        raise
    finally:
        if run_dir:  # plotted after the evaluation, whose test PSNR it shows
            writer.submit(_write_curves, dict(tr.history), os.path.join(run_dir, "curves.png"))
        _close_writer(writer)  # the checkpoint and curves are on disk from here on
    if save_last:
        log.info("checkpoint %s", last_ckpt)
    if status == "interrupted":
        rlog.close()
        log.warning("stopped at iteration %d; resume with --resume", tr.iteration)
        return TrainResult("interrupted", tr.iteration, run_dir)
    if will_eval:
        metrics["train_time_s"] = tr.wall_time_s
        metrics["eval_time_s"] = time.perf_counter() - t_eval
        log.info("evaluation %.1f s: %s", metrics["eval_time_s"],
                 ", ".join(f"{k} {v:.1f} s" for k, v in metrics.get("eval_parts_s", {}).items()))
        # this process's setup + training + eval, plus earlier processes' training and setup
        metrics["wall_time_s"] = wall0 + setup0 + (time.perf_counter() - t_start)
        metrics["setup_time_s"] = tr.setup_time_s
        metrics["device"] = device_name(tr.device)
        metrics["device_spec"] = tr.device.name
        metrics["sigma"] = float(tr.fields.sigma().detach())
        parts = tr.memory_report()  # one entry per process of a resumed run
        metrics["peak_memory"] = {k: max(p[k] for p in parts if k in p) for k in peak_memory(tr.dev)}
        metrics["peak_memory_parts"] = parts
        metrics["config_name"] = cfg.name
        if run_dir:
            with open(os.path.join(run_dir, "metrics.json.tmp"), "w") as f:
                json.dump(metrics, f, indent=2, default=_json_default)
            os.replace(os.path.join(run_dir, "metrics.json.tmp"), os.path.join(run_dir, "metrics.json"))
            rlog.log_final(tr.iteration - 1, metrics, run_dir)
        log.info("done: chamfer %s, PSNR %.2f dB (supersampled %.2f, albedo %.2f), SSIM %.4f, %d faces, "
                 "watertight %s, %.1f s",
                 _fmt(metrics.get("chamfer")), metrics.get("psnr", float("nan")),
                 metrics.get("psnr_ss", float("nan")), metrics.get("psnr_albedo", float("nan")),
                 metrics.get("ssim", float("nan")),
                 metrics["num_faces"], metrics.get("watertight"), metrics["wall_time_s"])
    rlog.close()
    return TrainResult(status, tr.iteration, run_dir, metrics)


def _fmt(x):
    return "n/a" if x is None else f"{x:.5f}"


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, torch.Tensor):
        return o.tolist()
    return str(o)


def _close_writer(writer) -> None:
    """Waits for a :class:`~adele.train.previews.BackgroundWriter`'s queued writes and stops it (None: nothing)."""
    if writer is None:
        return
    waited = writer.close()
    if waited > 1.0:
        log.info("waited %.1f s for background writes (previews, checkpoints, curves)", waited)


def _write_curves(history: dict, path: str) -> None:
    if plot_curves(history, path) is False:
        log.info("curves.png skipped (no iteration logged)")


def _write_preview(tr: Trainer, cams, gt, path: str, writer=None, also=None) -> None:
    """Render ``cams`` with the current mesh -- scaled down to ``train.preview_max_side`` pixels on the
    longer side, ``gt`` [B,H,W,3] area-averaged to match -- and write the labelled preview grid to ``path``:
    the grid is built and quantised on the device, the PNG encoded on ``writer``'s thread when given, where
    ``also(image)`` (e.g. the run logger) gets the uint8 grid too."""
    try:
        mesh = tr.extract_mesh(grad=False)
        if mesh.num_faces == 0:
            return
        cap = int(tr.cfg.train.preview_max_side)
        side = max(cams.width, cams.height)
        if cap > 0 and side > cap:
            cams = cams.scaled(cap / side)
            gt = downscale_images(gt, (cams.height, cams.width))
        out = tr.render_views(cams, mesh=mesh, n_samples=1)
        img = preview_grid_u8(gt, out, labels=PANEL_LABELS).cpu()
        if writer is None:
            write_png(path, img, compression=1)
            if also is not None:
                also(img)
        else:
            writer.submit(write_png, path, img, compression=1)
            if also is not None:
                writer.submit(also, img)
    except Exception as e:  # noqa: BLE001 -- a preview must never kill training
        log.warning("preview failed: %s: %s", type(e).__name__, e)


def _log_test_psnr(tr: Trainer, views, it: int, rlog) -> None:
    """Mean PSNR of the current mesh's renders (one offset sample, as the previews) of the test ``views``, four
    at a time: appended to the history (``test_it`` / ``test_psnr``, the test curve of curves.png) and logged
    as ``test/psnr``."""
    try:
        mesh = tr.extract_mesh(grad=False)
        if mesh.num_faces == 0:
            return
        per_view = []
        with torch.no_grad():
            for i in range(0, len(views), 4):
                idx = list(range(i, min(i + 4, len(views))))
                rgb = tr.render_views(views.cameras[idx], mesh=mesh, n_samples=1)["rgb"].float().cpu().clamp(0, 1)
                per_view += [psnr(rgb[j], views.images[i + j]) for j in range(len(idx))]
        value = mean_psnr(per_view)
    except Exception as e:  # noqa: BLE001 -- a test metric must never kill training
        log.warning("test PSNR failed: %s: %s", type(e).__name__, e)
        return
    tr.history.setdefault("test_it", []).append(it)
    tr.history.setdefault("test_psnr", []).append(value)
    rlog.log_scalars(it, {"test/psnr": value})
    log.info("iteration %d: test PSNR %.2f dB (%d views)", it, value, len(views))
