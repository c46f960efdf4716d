"""Shared setup of the step diagnostics (``diag_gpu_idle.py``, ``diag_op_count.py``): their common arguments
and a trainer brought to the first window (a checkpoint or real training steps from iteration 0)."""
from __future__ import annotations

import argparse


def window_parser(description: str, warmup: int, top: int) -> argparse.ArgumentParser:
    """Arguments shared by the diagnostics: config, device, the training before the windows and the windows."""
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--config", default="configs/demo.yaml")
    p.add_argument("--device", default="cpu")
    p.add_argument("--train", type=int, default=0, help="real training steps from iteration 0 first")
    p.add_argument("--at", default="", help="comma-separated schedule iterations to look at (default: where the "
                                           "training stopped)")
    p.add_argument("--warmup", type=int, default=warmup, help="steps at each window before the measured one(s)")
    p.add_argument("--top", type=int, default=top)
    p.add_argument("--checkpoint", default=None, help="start from this checkpoint (file or run/checkpoints directory)")
    p.add_argument("--work-dir", default=None, help="where a synthetic scene is generated (default: cache)")
    p.add_argument("overrides", nargs="*", help="section.key=value overrides")
    return p


def windows(a) -> list:
    """The ``--at`` iterations (ints), or ``[None]``: where the training stopped."""
    return [int(s) for s in a.at.split(",") if s.strip()] or [None]


def trainer_for(a, timers):
    """(trainer, resolved device): the config with its overrides, its scene, ``--checkpoint`` loaded or
    ``--train`` real steps taken, with ``timers`` as the trainer's stage timers."""
    from adele.config import load_config
    from adele.data import load_scene
    from adele.device import resolve_device
    from adele.train.trainer import Trainer

    cfg = load_config(a.config, a.overrides)
    scene = load_scene(cfg.data, a.work_dir)
    dev = resolve_device(a.device)
    timers.device = dev.torch
    tr = Trainer(cfg, scene, dev, run_dir=None, timers=timers, build_grid=a.checkpoint is None)
    if a.checkpoint:
        from adele.train.checkpoint import load_checkpoint

        tr.load_state_dict(load_checkpoint(a.checkpoint, map_location=dev.torch))
    for _ in range(a.train):
        tr.step()
    return tr, dev
