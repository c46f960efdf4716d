"""Experiment loggers of a training run: ``train.logger = none | tensorboard | wandb``.

The trainer calls one :class:`RunLogger` (rank 0 only, runs with a run directory):

- :meth:`RunLogger.log_scalars` at every ``train.log_every`` step with :func:`training_scalars` (``train/loss``,
  ``train/loss_<term>``, ``train/psnr``, ``train/vol_psnr``, ``train/lambda_mesh``, ``train/lambda_vol``,
  ``train/sigma``, ``train/inv_s``, ``grid/points``, ``mesh/faces``, ``time/step_ms``, ``memory/<peak>_mb``),
  with ``test/psnr`` when the test views are evaluated (``train.eval_every``) and the final metrics under
  ``final/`` (``final/psnr``, ``final/chamfer``, ...);
- :meth:`RunLogger.log_image` with each training preview (``previews/iter``) and the final test previews
  (``previews/final_test``, ``previews/final_test_albedo``): uint8 [H,W,3], row 0 at the top.

Back ends (optional extras, checked by :func:`check_logger` before ``adele-train`` writes anything):
``tensorboard`` (``pip install 'adele[tensorboard]'``) writes event files to ``<run>/tensorboard`` through
``torch.utils.tensorboard`` (``tensorboard --logdir <run>/tensorboard``); a resumed run purges the events
after the checkpoint it resumes from. ``wandb`` (``pip install 'adele[wandb]'``) logs to the project
``$WANDB_PROJECT`` (default ``adele``) with the run's resolved config, files under ``<run>/wandb``; the run
id is kept in ``<run>/wandb_run_id`` so that ``--resume`` continues the same wandb run. ``WANDB_MODE=offline``
works without an account or a network.
"""

from __future__ import annotations

import importlib.util
import math
import os
from typing import Optional

import numpy as np

LOGGERS = ("none", "tensorboard", "wandb")
_PACKAGES = {"tensorboard": ("tensorboard", "adele[tensorboard]"), "wandb": ("wandb", "adele[wandb]")}


class LoggerError(ValueError):
    """``train.logger`` names an unknown logger, or one whose package is not installed."""


def check_logger(name: str) -> None:
    """Raise :class:`LoggerError` (naming ``train.logger`` and the install command) unless ``name`` is
    usable here."""
    if name not in LOGGERS:
        raise LoggerError(f"train.logger: expected one of {', '.join(LOGGERS)}, got {name!r}")
    if name in _PACKAGES:
        mod, extra = _PACKAGES[name]
        if importlib.util.find_spec(mod) is None:
            raise LoggerError(f"train.logger={name} needs the {mod} package: pip install '{extra}'")


class RunLogger:
    """Where a run's scalars and images go. This base class drops them (``train.logger=none``)."""

    def log_scalars(self, step: int, values: dict) -> None:
        """``values``: {tag: float} at training iteration ``step``; NaN / inf values are dropped."""

    def log_image(self, step: int, tag: str, image) -> None:
        """``image``: uint8 [H,W,3] (numpy or torch, row 0 at the top) at iteration ``step``."""

    def close(self) -> None:
        """Flush and close the back end."""

    def log_final(self, step: int, metrics: dict, run_dir: str) -> None:
        """The final metrics (:func:`final_scalars`) and the test previews ``run_dir/previews/final_test*.png``."""
        from ..data.imageio import read_image

        self.log_scalars(step, final_scalars(metrics))
        for name in ("final_test", "final_test_albedo"):
            p = os.path.join(run_dir, "previews", name + ".png")
            if os.path.isfile(p):
                self.log_image(step, f"previews/{name}", read_image(p)[..., :3])


def _finite(values: dict) -> dict:
    return {k: float(v) for k, v in values.items() if v is not None and math.isfinite(float(v))}


def _hwc_u8(image) -> np.ndarray:
    a = image.detach().cpu().numpy() if hasattr(image, "detach") else np.asarray(image)
    if a.dtype != np.uint8:
        a = (np.clip(a, 0, 1) * 255 + 0.5).astype(np.uint8)
    return np.ascontiguousarray(a)


class TensorBoardLogger(RunLogger):
    """Event files in ``log_dir`` (``torch.utils.tensorboard.SummaryWriter``); ``purge_step``: a resumed run's
    first iteration (events from there on, left by the interrupted process, are discarded)."""

    def __init__(self, log_dir: str, purge_step: Optional[int] = None):
        from torch.utils.tensorboard import SummaryWriter

        self.writer = SummaryWriter(log_dir=log_dir, purge_step=purge_step)

    def log_scalars(self, step, values):
        for k, v in _finite(values).items():
            self.writer.add_scalar(k, v, global_step=int(step))

    def log_image(self, step, tag, image):
        self.writer.add_image(tag, _hwc_u8(image), global_step=int(step), dataformats="HWC")

    def close(self):
        self.writer.close()  # idempotent


class WandbLogger(RunLogger):
    """A wandb run (module docstring). Every record carries ``iteration`` as its step metric, so images
    written on the background writer thread may arrive after later scalars."""

    def __init__(self, run_dir: str, name: str, config: dict):
        import wandb

        id_file = os.path.join(run_dir, "wandb_run_id")
        run_id = open(id_file).read().strip() if os.path.isfile(id_file) else None
        self.wandb = wandb
        self.run = wandb.init(project=os.environ.get("WANDB_PROJECT") or "adele", name=name, config=config,
                              dir=run_dir, id=run_id, resume="allow" if run_id else None)
        if run_id is None:
            with open(id_file, "w") as f:
                f.write(self.run.id)
        self.run.define_metric("iteration")
        self.run.define_metric("*", step_metric="iteration")

    def log_scalars(self, step, values):
        self.run.log({"iteration": int(step), **_finite(values)})

    def log_image(self, step, tag, image):
        self.run.log({"iteration": int(step), tag: self.wandb.Image(_hwc_u8(image))})

    def close(self):
        if self.run is not None:
            self.run.finish()
            self.run = None


def open_logger(cfg, run_dir: Optional[str], start_iteration: int = 0) -> RunLogger:
    """The :class:`RunLogger` of ``cfg.train.logger`` for ``run_dir`` (None, e.g. ranks > 0: the no-op one).
    ``start_iteration``: the iteration this process starts from (> 0 when resuming)."""
    name = str(cfg.train.logger)
    check_logger(name)
    if run_dir is None or name == "none":
        return RunLogger()
    if name == "tensorboard":
        return TensorBoardLogger(os.path.join(run_dir, "tensorboard"), purge_step=start_iteration or None)
    from ..config import to_dict

    return WandbLogger(run_dir, cfg.name, to_dict(cfg))


def training_scalars(stats: dict, step_ms: Optional[float] = None, memory: Optional[dict] = None) -> dict:
    """{tag: value} of one training step's ``stats`` (:meth:`adele.train.trainer.Trainer.step`), the mean
    step time in milliseconds since the previous log and the peak memory in MiB
    (:func:`adele.device.peak_memory`)."""
    out = {f"train/{k}": stats[k] for k in ("loss", "psnr", "vol_psnr", "lambda_mesh", "lambda_vol", "sigma",
                                             "inv_s") if k in stats}
    out.update({f"train/{k}": v for k, v in stats.items() if k.startswith("loss_")})
    if "points" in stats:
        out["grid/points"] = stats["points"]
    if "faces" in stats:
        out["mesh/faces"] = stats["faces"]
    if step_ms is not None:
        out["time/step_ms"] = step_ms
    for k, v in (memory or {}).items():
        out[f"memory/{k}"] = v
    return out


def final_scalars(metrics: dict) -> dict:
    """{``final/<key>``: value} of the numeric entries of the final ``metrics.json``."""
    return {f"final/{k}": v for k, v in metrics.items()
            if isinstance(v, (int, float)) and not isinstance(v, bool) and v is not None}
