"""``adele-train``: train ADELE on one scene.

    adele-train --config demo --device cpu [--out DIR] [--resume | --resume-from N | --force]
                [--trust-legacy-checkpoint] [--prepare-only] [section.key=value ...]
    adele-train --list-configs | --show-config [--config CONFIG] [section.key=value ...]

``--config`` takes a YAML file or the name of a packaged config (:func:`adele.config.resolve_config_path`).

Order of work (nothing is written before everything is validated):
1. config file + ``section.key=value`` overrides (:func:`adele.config.load_config`; unknown keys fail
   with the closest valid key suggested, values outside their rule in :mod:`adele.config_rules` name
   the key);
2. device (:func:`adele.device.resolve_device`; ``cuda`` without a GPU fails);
3. run directory state (:func:`adele.train.rundir.check_run_dir`): an existing non-empty directory is
   refused unless ``--resume`` (continue it) or ``--force`` (replace it: only a directory adele made,
   signed by its ``run.json``, that holds nothing but what adele writes is ever deleted, see
   :mod:`adele.train.rundir`); with ``--resume`` the checkpoint is chosen and read
   (:func:`adele.train.resume.plan_resume`: ``--resume-from N`` or the newest readable one; a file that
   pickles Python objects is refused, an older adele's only with ``--trust-legacy-checkpoint``);
4. the scene is loaded and validated (:func:`adele.data.load_scene`) and the files the config names
   besides the dataset (``model.base_mesh``, ``model.base_depth``) are checked, while the Warp kernels the
   run will launch compile on a background thread (:mod:`adele.train.kernel_preload`; ``adele-train``
   waits for them before it calls the trainer);
5. the trainer module is imported; with ``--resume`` the checkpoint is loaded into a CPU trainer of the
   config (:func:`adele.train.resume.check_fits`), so a checkpoint that does not fit fails here;
6. only then the run directory is written: ``config.yaml`` (resolved config; with ``--resume`` the
   previous one is kept as ``config.prev.yaml``), ``scene_summary.json``, ``run.json`` (the signature
   ``"format": "adele-run/1"``, command line, device, versions) and, for the synthetic demo, a copy of the
   generated scene in ``scene/`` (images, cameras, GT points). A fresh run directory is assembled in
   a temporary sibling and renamed into place. With ``--resume`` the checkpoints directory is tidied
   first (:func:`adele.train.resume.apply_plan`: stale temp files removed, newer checkpoints than the
   chosen one renamed aside, a trusted legacy checkpoint rewritten in the safe format).
7. ``adele.train.loop.train(cfg, scene, device, run_dir, resume=path or None, started_at=t)`` runs
   (``resume`` is the chosen checkpoint file with ``--resume``, None for a fresh run or a run without a
   checkpoint yet; ``t`` is ``time.perf_counter()`` at step 2, so the run's wall time includes loading
   the scene); skipped with ``--prepare-only`` or while that module does not exist.

Exit status: 0 on success, 2 on bad input (config, device, data, run directory), 1 on a failure
during training.
"""

from __future__ import annotations

import argparse
import datetime
import importlib
import importlib.util
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from typing import Optional

from .. import __version__
from ..config import ConfigError, load_config, save_config
from ..device import DeviceError, resolve_device
from . import rundir
from .rundir import RunDirError, check_run_dir

TRAINER_MODULE = "adele.train.loop"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="adele-train",
        description="Train ADELE (adaptive Delaunay tet grid + hash-grid SDF) on a posed multi-view scene.",
        epilog="Overrides: section.key=value with sections data, model, grid, render, train, eval "
        "(e.g. train.iterations=200 data.downscale=2). See README.md and configs/.",
    )
    p.add_argument("--config", "-c", help="YAML config file, or the name of a packaged config (demo, dtu, ...: "
                   "--list-configs); with --resume defaults to DIR/config.yaml")
    p.add_argument("--list-configs", action="store_true", help="list the packaged configs and exit")
    p.add_argument("--show-config", action="store_true",
                   help="print the resolved config (file + overrides; paper defaults without --config) with each "
                   "field's help, and exit")
    p.add_argument("--device", "-d", default="cpu", help="cpu | cuda | cuda:N (default: cpu)")
    p.add_argument("--out", "-o", help="run directory (default: runs/<name>_<YYYYmmdd-HHMMSS>)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--resume", action="store_true",
                   help="continue the run in --out (its newest readable checkpoint)")
    p.add_argument("--resume-from", type=int, default=None, metavar="N",
                   help="continue the run in --out from its checkpoint of iteration N (implies --resume; newer "
                   "checkpoints are renamed ckpt_*.pt.superseded-<time>)")
    g.add_argument("--force", action="store_true",
                   help="delete the run directory --out and start over (only a directory adele made that holds "
                   "nothing but adele's files)")
    p.add_argument("--trust-legacy-checkpoint", action="store_true",
                   help="with --resume: accept a checkpoint of an older adele (pickled numpy arrays; only if you "
                   "wrote it yourself) and rewrite it in the safe format")
    p.add_argument("--nproc", type=int, default=1,
                   help="data-parallel processes on this machine (re-runs itself under torchrun; README)")
    p.add_argument("--max-minutes", type=float, default=None,
                   help="train at most this many minutes in this call, then write a checkpoint and exit "
                   "(continue with --resume); for time-limited jobs")
    p.add_argument("--prepare-only", action="store_true", help="validate, load the scene, write the run directory; do not train")
    p.add_argument("overrides", nargs="*", metavar="section.key=value", help="config overrides")
    return p


def _umask() -> int:
    m = os.umask(0o022)
    os.umask(m)
    return m


def _git_commit() -> Optional[str]:
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    head = os.path.join(root, ".git", "HEAD")
    try:
        with open(head) as f:
            ref = f.read().strip()
        if ref.startswith("ref: "):
            with open(os.path.join(root, ".git", ref[5:])) as f:
                return f.read().strip()
        return ref
    except OSError:
        return None


def _git_dirty() -> Optional[bool]:
    """True when the source checkout has uncommitted changes to tracked files (None without git)."""
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    if not os.path.isdir(os.path.join(root, ".git")):
        return None
    try:
        import subprocess

        out = subprocess.run(["git", "-C", root, "status", "--porcelain", "--untracked-files=no"],
                             capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return bool(out.stdout.strip()) if out.returncode == 0 else None


def _find_trainer():
    """Import the trainer module if it exists; None if it does not exist (yet)."""
    if importlib.util.find_spec(TRAINER_MODULE) is None:
        return None
    return importlib.import_module(TRAINER_MODULE)


def _write_run_files(d: str, cfg, scene, device, argv, mode: str) -> None:
    if mode == "resume" and os.path.isfile(os.path.join(d, "config.yaml")):
        shutil.copy2(os.path.join(d, "config.yaml"), os.path.join(d, "config.prev.yaml"))
    save_config(cfg, os.path.join(d, "config.yaml"))
    with open(os.path.join(d, "scene_summary.json"), "w") as f:
        json.dump(scene.summary(), f, indent=1)
    info = {
        "format": rundir.RUN_FORMAT,
        "argv": list(argv),
        "mode": mode,
        "device": device.name,
        "adele_version": __version__,
        "git_commit": _git_commit(),
        "git_dirty": _git_dirty(),
        "python": platform.python_version(),
        "time": datetime.datetime.now().isoformat(timespec="seconds"),
    }
    try:
        import torch
        import warp

        info["torch"] = torch.__version__
        info["warp"] = warp.__version__
    except Exception:  # pragma: no cover - informational only
        pass
    with open(os.path.join(d, "run.json"), "w") as f:
        json.dump(info, f, indent=1)
    src = scene.meta.get("scene_dir")
    if scene.meta.get("format") == "synthetic" and src and not os.path.exists(os.path.join(d, "scene")):
        shutil.copytree(src, os.path.join(d, "scene"))


def print_summary(scene, device, run_dir: str, file=None) -> None:
    file = file or sys.stdout
    s = scene.summary()
    tr, te = s["train"], s["test"]
    scale = float(scene.normalization[:3, :3].det().abs() ** (1 / 3))
    print(f"adele-train: scene '{s['name']}' ({scene.meta.get('format', '?')}) from {s['source']}", file=file)
    print(
        f"  train: {tr['views']} views {tr['width']}x{tr['height']}, masks: {'yes' if tr['masks'] else 'no'};"
        f"  test: {te['views']} views",
        file=file,
    )
    print(
        f"  normalised: scale {scale:.4g}, cameras at distance {s['camera_distance_min']:.3f}..{s['camera_distance_max']:.3f},"
        f" ROI radius {s['roi_radius']}, near/far {s['near']:.3f}/{s['far']:.3f}, background {s['background_mode']}",
        file=file,
    )
    if s["gt_points"]:
        print(f"  ground-truth surface points: {s['gt_points']}", file=file)
    print(f"  device: {device.name}; run directory: {run_dir}", file=file)


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)

    def fail(msg: str) -> int:
        print(f"adele-train: error: {msg}", file=sys.stderr)
        return 2

    if args.list_configs:
        from ..config_help import list_configs

        print(list_configs(), end="")
        return 0

    if args.resume_from is not None:
        if args.force:
            return fail("--resume-from continues a run; --force replaces it: choose one")
        if args.resume_from < 0:
            return fail(f"--resume-from: expected an iteration >= 0, got {args.resume_from}")
        args.resume = True

    if args.trust_legacy_checkpoint and not args.resume:
        return fail("--trust-legacy-checkpoint is for --resume (adele-export and adele-eval take it too)")

    # 1. config
    cfg_path = args.config
    if cfg_path is None:
        if args.resume and args.out:
            cfg_path = os.path.join(args.out, "config.yaml")
        elif not args.show_config:
            return fail("--config is required (e.g. --config demo, or a YAML file; --list-configs)")
    try:
        cfg = load_config(cfg_path, args.overrides)
    except ConfigError as e:
        return fail(str(e))
    if args.show_config:
        from ..config_help import show_config

        print(show_config(cfg, " ".join([cfg_path or "paper defaults"] + list(args.overrides))), end="")
        return 0
    from .loggers import LoggerError, check_logger

    try:
        check_logger(cfg.train.logger)  # an optional package missing fails here, before anything is written
    except LoggerError as e:
        return fail(str(e))
    if cfg.train.viewer:  # the web viewer (issue 36): its problems stop the run before anything is written
        from ..view import require_viser

        try:
            require_viser()
        except ImportError as e:
            return fail(f"train.viewer=true: {e}")
        if cfg.train.viewer_every < 1:
            return fail(f"train.viewer_every must be >= 1, got {cfg.train.viewer_every}")
    if args.max_minutes is not None and (args.max_minutes <= 0 or args.nproc > 1 or "LOCAL_RANK" in os.environ):
        return fail(f"--max-minutes must be > 0 and is for single-process runs, got {args.max_minutes} "
                    f"with --nproc {args.nproc}")
    # 2. device (+ torch.distributed under torchrun / --nproc)
    if args.nproc > 1 and "LOCAL_RANK" not in os.environ:
        return _launch_torchrun(args.nproc, argv)
    from .distributed import init_from_env, shutdown

    dist_ctx, args.device = init_from_env(args.device)
    try:
        if not dist_ctx.is_main:
            return _follower(cfg, args, dist_ctx)
        return _main_setup_and_train(cfg, args, argv, dist_ctx, fail)
    finally:
        shutdown(dist_ctx)  # destroy the process group: gloo's threads otherwise abort the exit


def _main_setup_and_train(cfg, args, argv, dist_ctx, fail_msg) -> int:
    """Rank 0 (or the only process): validate, write the run directory, train. Under torchrun every
    early exit first tells the other ranks (``share_setup_status``), so they leave instead of waiting."""
    from .distributed import share_setup_status

    told = False

    def tell(code: int) -> None:
        nonlocal told
        if not told:
            told = True
            share_setup_status(dist_ctx, code)

    def fail(msg: str) -> int:
        rc = fail_msg(msg)
        tell(rc)
        return rc

    try:
        return _setup_and_train(cfg, args, argv, dist_ctx, fail, tell)
    except BaseException:
        tell(1)
        raise


def _setup_and_train(cfg, args, argv, dist_ctx, fail, tell) -> int:
    t_setup = time.perf_counter()
    try:
        device = resolve_device(args.device)
    except DeviceError as e:
        return fail(f"--device: {e}")
    # 3. run directory
    out = args.out or os.path.join("runs", f"{cfg.name}_{time.strftime('%Y%m%d-%H%M%S')}")
    out = os.path.abspath(out)
    try:
        mode = check_run_dir(out, args.resume, args.force)
    except RunDirError as e:
        return fail(str(e))
    plan = None
    if mode == "resume":
        from .resume import ResumeError, plan_resume

        try:
            plan = plan_resume(out, args.resume_from, args.trust_legacy_checkpoint)
        except ResumeError as e:
            return fail(str(e))
        for p, why in plan.skipped:
            print(f"adele-train: warning: {why}; resuming from an earlier checkpoint", file=sys.stderr)
    # 4. scene, while the run's Warp kernels compile on a background thread (adele.train.kernel_preload)
    from ..data import DatasetError, check_model_files, load_scene

    preload = None
    if not args.prepare_only and importlib.util.find_spec(TRAINER_MODULE) is not None:
        from .kernel_preload import start_preload

        preload = start_preload(cfg, device)
    try:
        scene = load_scene(cfg.data)
        check_model_files(cfg, scene)
    except DatasetError as e:
        return fail(str(e))
    # 5. trainer (import errors surface before anything is written); does the checkpoint fit the config?
    trainer = None
    if not args.prepare_only:
        trainer = _find_trainer()
    if plan is not None:
        from .resume import ResumeError, check_fits

        try:
            check_fits(cfg, scene, plan)
        except ResumeError as e:
            return fail(str(e))
    # 6. run directory
    try:
        if mode == "resume":
            from .resume import apply_plan

            for note in apply_plan(plan):
                print(f"adele-train: {note}")
            _write_run_files(out, cfg, scene, device, argv, mode)
        else:
            parent = os.path.dirname(out)
            os.makedirs(parent, exist_ok=True)
            stage = tempfile.mkdtemp(prefix=f".{os.path.basename(out)}.tmp-", dir=parent)
            os.chmod(stage, 0o777 & ~_umask())  # mkdtemp makes it private; use normal permissions
            try:
                _write_run_files(stage, cfg, scene, device, argv, mode)
                if os.path.isdir(out):
                    if mode == "replace":
                        rundir.remove(out)  # checks again that adele owns it
                    else:
                        os.rmdir(out)  # exists but empty (checked above)
                os.rename(stage, out)
            except BaseException:
                shutil.rmtree(stage, ignore_errors=True)
                raise
    except RunDirError as e:
        return fail(str(e))
    except OSError as e:
        return fail(f"cannot write run directory {out}: {e}")
    print_summary(scene, device, out)
    # 7. train
    if args.prepare_only:
        print("adele-train: --prepare-only: run directory written, not training")
        tell(-1)  # the other ranks exit 0 (see _follower)
        return 0
    if trainer is None:
        print(
            f"adele-train: the trainer ({TRAINER_MODULE}) is not available in this build; "
            "the scene was loaded and the run directory written, nothing was trained"
        )
        tell(-1)
        return 0
    tell(0)  # the other ranks wait until the run directory (and a generated scene) exist
    if preload is not None:  # no kernel launch while a module may still be compiling
        preload.wait()
        print(f"  kernels: {preload.summary()}")
    try:
        kw = {"dist": dist_ctx} if dist_ctx.enabled else {}
        if args.max_minutes is not None:
            kw["max_time_s"] = 60.0 * args.max_minutes
        if plan is not None and plan.path is None:
            print(f"adele-train: --resume: {plan.ckpt_dir} has no checkpoint yet; training starts at iteration 0")
        result = trainer.train(cfg, scene, device, out, resume=plan.path if plan is not None else None,
                               started_at=t_setup, **kw)
    except (trainer.TrainingError, trainer.EmptyMeshError) as e:
        print(f"adele-train: training failed: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"adele-train: aborted; the last checkpoint in {os.path.join(out, 'checkpoints')} is intact "
              "(continue with --resume)", file=sys.stderr)
        return 130
    if getattr(result, "status", "completed") == "interrupted":
        print(f"adele-train: interrupted at iteration {result.iteration}; checkpoint written, continue with "
              f"--resume --out {out}", file=sys.stderr)
        return 130
    m = getattr(result, "metrics", None) or {}
    if m:
        keys = ("chamfer", "psnr", "psnr_ss", "ssim", "num_faces", "watertight", "wall_time_s")
        print("adele-train: " + ", ".join(f"{k} {m[k]:.5g}" if isinstance(m[k], float) else f"{k} {m[k]}"
                                          for k in keys if k in m and m[k] is not None))
        print(f"adele-train: outputs in {out} (mesh.ply, metrics.json, previews/, curves.png)")
    return 0




def _launch_torchrun(nproc: int, argv) -> int:
    """``adele-train --nproc N ...`` = ``torchrun --nproc_per_node N -m adele.train.cli ...``."""
    import subprocess

    argv = list(sys.argv[1:] if argv is None else argv)
    rest, skip = [], False
    for a in argv:  # drop --nproc N / --nproc=N
        if skip:
            skip = False
            continue
        if a == "--nproc":
            skip = True
            continue
        if a.startswith("--nproc="):
            continue
        rest.append(a)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}",
           "-m", "adele.train.cli"] + rest
    print("adele-train: " + " ".join(cmd))
    return subprocess.call(cmd)


def _follower(cfg, args, ctx) -> int:
    """Ranks > 0: wait for rank 0 to validate and write the run directory, then train without writing."""
    from ..data import load_scene
    from .distributed import share_setup_status

    code = share_setup_status(ctx)
    if code != 0:  # rank 0 rejected the input (it printed why) or stopped before training
        if code > 0:
            print(f"adele-train: rank {ctx.rank}: rank 0 stopped before training (exit {code}); see its message",
                  file=sys.stderr)
        return max(code, 0)
    trainer = _find_trainer()
    scene = load_scene(cfg.data)
    resume = None
    if args.resume and args.out:  # rank 0 has set the checkpoints aside that are newer than the chosen one
        from .checkpoint import list_checkpoints

        out = os.path.abspath(args.out)
        resume = out if list_checkpoints(os.path.join(out, "checkpoints")) else None
    trainer.train(cfg, scene, resolve_device(args.device), None, resume=resume, progress=False,
                  evaluate_at_end=False, dist=ctx)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
