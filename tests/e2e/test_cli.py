"""adele-train CLI: smoke test, trainer plug-in, run-directory safety, bad input fails before writing."""

import hashlib
import importlib.machinery
import os
import subprocess
import sys
import types

import numpy as np
import pytest
import torch
import yaml

from adele.config import load_yaml
from adele.train import cli
from tests.conftest import REPO_ROOT

TINY = """
name: tiny
data:
  format: synthetic
  synthetic_views: 3
  synthetic_test_views: 1
  synthetic_width: 16
  synthetic_height: 16
  synthetic_gt_points: 500
train:
  iterations: 2
"""


@pytest.fixture
def tiny(tmp_path, monkeypatch):
    monkeypatch.setenv("ADELE_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("ADELE_KERNEL_PRELOAD", "0")  # on in test_kernel_preload_finishes_before_the_trainer
    p = tmp_path / "tiny.yaml"
    p.write_text(TINY)
    return str(p)


def snapshot(d):
    """{relative path: sha1} of every file under d (to prove a directory was left untouched)."""
    out = {}
    for root, _, files in os.walk(d):
        for f in files:
            p = os.path.join(root, f)
            out[os.path.relpath(p, d)] = hashlib.sha1(open(p, "rb").read()).hexdigest()
    return out


@pytest.fixture
def fake_trainer(monkeypatch):
    calls = []
    mod = types.ModuleType(cli.TRAINER_MODULE)
    mod.__spec__ = importlib.machinery.ModuleSpec(cli.TRAINER_MODULE, None)

    def train(cfg, scene, device, run_dir, resume=None, **kw):
        calls.append(dict(cfg=cfg, scene=scene, device=device, run_dir=run_dir, resume=resume, **kw))
        with open(os.path.join(run_dir, "trained.txt"), "w") as f:
            f.write("ok")

    mod.train = train
    monkeypatch.setitem(sys.modules, cli.TRAINER_MODULE, mod)
    return calls


def test_prepare_only_writes_run_dir(tiny, tmp_path, capsys):
    out = str(tmp_path / "run")
    rc = cli.main(["--config", tiny, "--device", "cpu", "--out", out, "--prepare-only", "train.iterations=3"])
    assert rc == 0
    for f in ("config.yaml", "scene_summary.json", "run.json", "scene/gt_points.npy", "scene/transforms_train.json"):
        assert os.path.isfile(os.path.join(out, f)), f
    cfg = load_yaml(os.path.join(out, "config.yaml"))
    assert cfg.name == "tiny" and cfg.train.iterations == 3 and cfg.data.synthetic_views == 3
    summary = yaml.safe_load(open(os.path.join(out, "scene_summary.json")))
    assert summary["train"]["views"] == 3 and summary["test"]["views"] == 1 and summary["gt_points"] == 500
    assert np.load(os.path.join(out, "scene", "gt_points.npy")).shape == (500, 3)
    text = capsys.readouterr().out
    assert "train: 3 views 16x16" in text and "ground-truth surface points: 500" in text
    assert not [f for f in os.listdir(tmp_path) if f.startswith(".run.tmp")]  # no staging leftovers


def test_trainer_plug_in_and_resume(tiny, tmp_path, fake_trainer, capsys):
    out = str(tmp_path / "run")
    assert cli.main(["--config", tiny, "--out", out]) == 0
    (call,) = fake_trainer
    assert call["run_dir"] == os.path.abspath(out) and call["resume"] is None
    assert call["device"].name == "cpu" and call["cfg"].name == "tiny" and len(call["scene"].train) == 3
    assert isinstance(call["scene"].train.images, torch.Tensor)
    assert os.path.isfile(os.path.join(out, "trained.txt"))
    # --resume without --config reads the run's config.yaml; overrides still apply; the trainer gets the
    # checkpoint to continue from, None while the run has none (this trainer writes none)
    assert cli.main(["--out", out, "--resume", "train.iterations=5"]) == 0
    assert fake_trainer[1]["resume"] is None and fake_trainer[1]["cfg"].train.iterations == 5
    assert "has no checkpoint yet; training starts at iteration 0" in capsys.readouterr().out
    assert os.path.isfile(os.path.join(out, "config.prev.yaml"))
    assert os.path.isfile(os.path.join(out, "trained.txt"))  # resume keeps the directory


def test_kernel_preload_finishes_before_the_trainer(tiny, tmp_path, fake_trainer, monkeypatch, capsys):
    """adele-train compiles the run's Warp modules while it loads the scene and waits for them before it
    calls the trainer, which gets the start time of the setup (its wall time includes the scene)."""
    import time

    import warp as wp

    from adele.train.kernel_preload import kernel_modules

    monkeypatch.setenv("ADELE_KERNEL_PRELOAD", "1")
    seen = {}
    inner = sys.modules[cli.TRAINER_MODULE].train

    def train(cfg, scene, device, run_dir, resume=None, **kw):
        names = kernel_modules(cfg, device)
        seen["loaded"] = {n: any(wp.get_module(n).execs) for n in names}
        seen["now"] = time.perf_counter()
        return inner(cfg, scene, device, run_dir, resume, **kw)

    monkeypatch.setattr(sys.modules[cli.TRAINER_MODULE], "train", train)
    t0 = time.perf_counter()
    assert cli.main(["--config", tiny, "--out", str(tmp_path / "run")]) == 0
    assert seen["loaded"] and all(seen["loaded"].values()), seen["loaded"]
    (call,) = fake_trainer
    assert t0 <= call["started_at"] <= seen["now"]
    out = capsys.readouterr().out
    assert f"kernels: {len(seen['loaded'])} Warp modules ready on cpu" in out


def test_missing_trainer_is_reported(tiny, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(cli, "TRAINER_MODULE", "adele.train._no_such_trainer_module")
    out = str(tmp_path / "run")
    assert cli.main(["--config", tiny, "--out", out]) == 0
    assert "not available" in capsys.readouterr().out
    assert os.path.isfile(os.path.join(out, "config.yaml"))


def test_existing_run_dir_refused_then_forced(tiny, tmp_path, capsys):
    out = str(tmp_path / "run")
    assert cli.main(["--config", tiny, "--out", out, "--prepare-only"]) == 0
    (tmp_path / "run" / "marker.txt").write_text("old")
    before = snapshot(out)
    assert cli.main(["--config", tiny, "--out", out, "--prepare-only"]) == 2
    assert "already exists" in capsys.readouterr().err and snapshot(out) == before
    # --force deletes only what adele writes: a file of the user's makes it refuse, naming the file
    assert cli.main(["--config", tiny, "--out", out, "--prepare-only", "--force"]) == 2
    assert "marker.txt" in capsys.readouterr().err and snapshot(out) == before
    os.remove(os.path.join(out, "marker.txt"))
    (tmp_path / "run" / "mesh.ply").write_text("an old result")
    assert cli.main(["--config", tiny, "--out", out, "--prepare-only", "--force"]) == 0
    assert not os.path.exists(os.path.join(out, "mesh.ply")) and os.path.isfile(os.path.join(out, "config.yaml"))
    # --force never deletes a directory that is not an adele run (no signed run.json), config.yaml or not
    other = tmp_path / "precious"
    other.mkdir()
    (other / "thesis.tex").write_text("keep me")
    (other / "config.yaml").write_text("foo: bar\n")
    assert cli.main(["--config", tiny, "--out", str(other), "--force", "--prepare-only"]) == 2
    assert "not a run directory made by adele" in capsys.readouterr().err
    assert (other / "thesis.tex").read_text() == "keep me"
    assert cli.main(["--out", str(tmp_path / "nothing"), "--resume"]) == 2


@pytest.mark.parametrize(
    "extra, words",
    [
        (["train.iteratons=3"], ["train.iteratons", "did you mean 'iterations'"]),
        (["data.format=blender", "data.path=/nonexistent/lego"], ["/nonexistent/lego"]),
        (["data.background=purple"], ["data.background", "purple"]),
        (["data.synthetic_views=0"], ["synthetic_views"]),
    ],
)
def test_bad_input_leaves_existing_run_dir_untouched(tiny, tmp_path, capsys, extra, words):
    out = str(tmp_path / "run")
    assert cli.main(["--config", tiny, "--out", out, "--prepare-only"]) == 0
    before = snapshot(out)
    for flag in ("--force", "--resume"):
        assert cli.main(["--config", tiny, "--out", out, flag, "--prepare-only"] + extra) == 2
        err = capsys.readouterr().err
        for w in words:
            assert w in err
        assert snapshot(out) == before
    # and no new directory is created for a fresh --out
    fresh = str(tmp_path / "fresh")
    assert cli.main(["--config", tiny, "--out", fresh, "--prepare-only"] + extra) == 2
    assert not os.path.exists(fresh)


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a GPU")
def test_cuda_without_gpu_fails_fast(tiny, tmp_path, capsys):
    out = str(tmp_path / "run")
    assert cli.main(["--config", tiny, "--out", out, "--device", "cuda"]) == 2
    err = capsys.readouterr().err
    assert "--device" in err and "cuda" in err and not os.path.exists(out)
    assert cli.main(["--config", tiny, "--out", out, "--device", "gpu0"]) == 2
    assert "unknown device" in capsys.readouterr().err


def test_missing_config(tmp_path, capsys):
    assert cli.main(["--out", str(tmp_path / "r")]) == 2
    assert "--config" in capsys.readouterr().err
    assert cli.main(["--config", str(tmp_path / "nope.yaml"), "--out", str(tmp_path / "r")]) == 2
    assert "nope.yaml" in capsys.readouterr().err
    assert not os.path.exists(tmp_path / "r")


def test_module_entry_point_help():
    repo = REPO_ROOT
    env = dict(os.environ, PYTHONPATH=repo + os.pathsep + os.environ.get("PYTHONPATH", ""))
    r = subprocess.run([sys.executable, "-m", "adele.train.cli", "--help"], capture_output=True, text=True, env=env,
                       cwd=repo, timeout=120)
    assert r.returncode == 0 and "--config" in r.stdout and "--resume" in r.stdout


def test_max_minutes_validated(tiny, tmp_path, capsys):
    out = str(tmp_path / "run")
    assert cli.main(["--config", tiny, "--out", out, "--max-minutes", "0"]) == 2
    assert "--max-minutes must be > 0" in capsys.readouterr().err
    assert cli.main(["--config", tiny, "--out", out, "--max-minutes", "5", "--nproc", "2"]) == 2
    assert "single-process" in capsys.readouterr().err
    assert not os.path.exists(out)


@pytest.mark.slow
def test_two_processes_exit_when_rank0_rejects_the_input(tiny, tmp_path):
    """adele-train --nproc 2 with an input rank 0 rejects (an existing non-run directory as --out): both
    ranks exit with status 2 instead of the other rank waiting for a run that never starts."""
    out = tmp_path / "taken"
    out.mkdir()
    (out / "notes.txt").write_text("not a run")
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=os.pathsep.join(
        [REPO_ROOT] + [os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.run([sys.executable, "-m", "adele.train.cli", "--nproc", "2", "--config", tiny,
                           "--device", "cpu", "--out", str(out)], env=env, capture_output=True, text=True,
                          timeout=float(os.environ.get("ADELE_TEST_DIST_TIMEOUT", "180")))
    assert proc.returncode != 0
    assert "already exists" in proc.stderr
    assert "rank 1: rank 0 stopped before training (exit 2)" in proc.stderr
    assert snapshot(str(out)) == {"notes.txt": hashlib.sha1(b"not a run").hexdigest()}
