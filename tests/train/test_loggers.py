"""train.logger (adele.train.loggers): TensorBoard events of a 30-iteration demo run, wandb offline, the
check that fails before anything is written, the scalar names, labelled previews and the test-PSNR curve."""

import importlib.util
import json
import os

import numpy as np
import pytest

from adele.data.imageio import read_image
from adele.train import cli
from adele.train import loggers as L
from adele.train.previews import LABEL_HEIGHT

HAVE_TB = importlib.util.find_spec("tensorboard") is not None
HAVE_WANDB = importlib.util.find_spec("wandb") is not None


def test_training_scalars_names():
    st = {"loss": 2.0, "psnr": 20.0, "vol_psnr": 18.0, "lambda_mesh": 0.5, "lambda_vol": 0.5, "sigma": 50.0,
          "inv_s": 20.0, "points": 6500, "faces": 9000, "loss_mesh_photo": 0.1, "loss_vol_eikonal": 0.01,
          "n_offset": 2, "vol_samples": 100}
    s = L.training_scalars(st, step_ms=12.5, memory={"process_peak_rss_mb": 900.0})
    assert s == {"train/loss": 2.0, "train/psnr": 20.0, "train/vol_psnr": 18.0, "train/lambda_mesh": 0.5,
                 "train/lambda_vol": 0.5, "train/sigma": 50.0, "train/inv_s": 20.0, "train/loss_mesh_photo": 0.1,
                 "train/loss_vol_eikonal": 0.01, "grid/points": 6500, "mesh/faces": 9000, "time/step_ms": 12.5,
                 "memory/process_peak_rss_mb": 900.0}
    assert L.final_scalars({"psnr": 30.0, "watertight": True, "device": "cpu", "chamfer": None, "n": 3}) == {
        "final/psnr": 30.0, "final/n": 3}


@pytest.mark.parametrize("logger, words", [
    ("mlflow", ["train.logger", "none, tensorboard, wandb", "'mlflow'"]),
    ("tensorboard", ["train.logger=tensorboard needs the tensorboard package", "pip install 'adele[tensorboard]'"]),
    ("wandb", ["train.logger=wandb needs the wandb package", "pip install 'adele[wandb]'"]),
])
def test_missing_or_unknown_logger_fails_before_writing(tmp_path, monkeypatch, capsys, logger, words):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name in ("tensorboard", "wandb") else real(name, *a))
    out = tmp_path / "run"
    assert cli.main(["--config", "demo", "--out", str(out), f"train.logger={logger}"]) == 2
    err = capsys.readouterr().err
    for w in words:
        assert w in err, (w, err)
    assert not out.exists() and os.listdir(tmp_path) == []


@pytest.mark.slow
@pytest.mark.skipif(not HAVE_TB, reason="needs tensorboard (pip install 'adele[tensorboard]')")
def test_tensorboard_events_of_a_30_iteration_demo_run(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run = str(tmp_path / "run")
    assert cli.main(["--config", "demo", "--out", run, "train.iterations=30", "train.logger=tensorboard",
                     "train.eval_every=10", "eval.chamfer_samples=20000"]) == 0
    ea = EventAccumulator(os.path.join(run, "tensorboard"), size_guidance={"images": 0, "scalars": 0})
    ea.Reload()
    tags = ea.Tags()
    for tag in ("train/loss", "train/psnr"):
        steps = [e.step for e in ea.Scalars(tag)]
        assert len(steps) >= 3 and steps == sorted(steps), (tag, steps)
    assert [e.step for e in ea.Scalars("train/loss")] == [0, 10, 20, 29]  # log_every 10 and the last step
    assert {"train/loss_mesh_photo", "train/loss_vol_eikonal", "grid/points", "mesh/faces", "train/sigma",
            "time/step_ms", "memory/process_peak_rss_mb", "test/psnr", "final/psnr", "final/chamfer"} <= set(
        tags["scalars"])
    assert all(e.value > 0 for e in ea.Scalars("time/step_ms"))
    assert [e.step for e in ea.Scalars("test/psnr")] == [9, 19]  # every 10 iterations (eval_every)
    assert len(tags["images"]) >= 1 and "previews/iter" in tags["images"]
    im = ea.Images("previews/iter")[0]
    assert (im.step, im.width, im.height) == (0, 5 * 96, LABEL_HEIGHT + 4 * 96)
    metrics = json.load(open(os.path.join(run, "metrics.json")))
    assert ea.Scalars("final/psnr")[-1].value == pytest.approx(metrics["psnr"], rel=1e-6)
    # curves.png has the test-PSNR curve: eval_every points and the final test PSNR
    h = json.load(open(os.path.join(run, "history.json")))
    assert h["test_it"] == [9, 19, 29] and h["test_psnr"][-1] == pytest.approx(metrics["psnr"])
    assert os.path.getsize(os.path.join(run, "curves.png")) > 10_000
    # labelled previews: a dark strip with white text above the grid
    p = read_image(os.path.join(run, "previews", "iter_0000000.png"))
    strip = p[:LABEL_HEIGHT]
    assert p.shape == (LABEL_HEIGHT + 4 * 96, 5 * 96, 3) and (strip.max(-1) > 0.9).sum() > 50
    assert np.isclose(strip, 48 / 255, atol=1e-3).mean() > 0.6
    assert read_image(os.path.join(run, "previews", "final_test.png")).shape == (LABEL_HEIGHT + 4 * 96, 5 * 96, 3)


@pytest.mark.slow
@pytest.mark.skipif(not HAVE_WANDB, reason="needs wandb (pip install 'adele[wandb]')")
def test_wandb_offline_run_and_resume(tmp_path, monkeypatch):
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    from tests.train.test_trainer import tiny_cfg

    from adele.data import load_scene
    from adele.train.loop import train

    cfg = tiny_cfg("train.iterations=4", "train.log_every=1", "train.logger=wandb", "train.checkpoint_every=2",
                   "train.preview_every=2", "eval.chamfer_samples=2000")
    scene = load_scene(cfg.data, str(tmp_path / "scene"))
    run = str(tmp_path / "run")
    assert train(cfg, scene, "cpu", run, progress=False, max_steps=2).status == "completed"
    run_id = open(os.path.join(run, "wandb_run_id")).read().strip()
    assert train(cfg, scene, "cpu", run, resume=True, progress=False).status == "completed"
    assert open(os.path.join(run, "wandb_run_id")).read().strip() == run_id  # the same wandb run
    offline = [d for d in os.listdir(os.path.join(run, "wandb")) if d.startswith("offline-run-")]
    assert offline and all(d.endswith(run_id) for d in offline)
    assert os.path.getsize(os.path.join(run, "wandb", offline[0], f"run-{run_id}.wandb")) > 0
