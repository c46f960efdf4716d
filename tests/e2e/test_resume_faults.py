"""adele-train --resume after faults gives the uninterrupted run bit for bit: a kill -9 in the middle of a
checkpoint write, a truncated latest checkpoint (fallback with a warning), ``--resume-from N`` (newer
checkpoints renamed aside), a trusted legacy checkpoint (rewritten in the safe format)."""

from __future__ import annotations

import glob
import json
import os
import shutil
import subprocess
import sys

import pytest
import torch
from tests.e2e.test_bad_inputs import DEMO, SMALL
from tests.train.test_checkpoint_format import assert_same_state

from adele.train import checkpoint as ckpt
from adele.train import cli

pytestmark = pytest.mark.slow  # each test trains (a reference run, then a resumed one), 5-60 s on 2 cores

RUN = [*SMALL, "train.iterations=6", "train.joint_iterations=3", "train.anneal_start=0", "train.anneal_end=3",
       "train.checkpoint_every=2", "train.deterministic=true", "grid.rebuild_every=3"]
TIMING = {"wall_time_s", "setup_time_s", "memory_parts"}  # differ between processes by nature


def _timing(where: str, key) -> bool:
    return key in TIMING or (where.endswith("['history']") and key == "time_s")


def final_results(run_dir: str):
    metrics = json.load(open(os.path.join(run_dir, "metrics.json")))
    return ckpt.read_checkpoint(ckpt.checkpoint_path(os.path.join(run_dir, "checkpoints"), 6)), {
        k: metrics[k] for k in ("chamfer", "psnr", "ssim", "num_faces")}


def assert_same_run(a: str, b: str) -> None:
    sa, ma = final_results(a)
    sb, mb = final_results(b)
    assert sa["iteration"] == sb["iteration"] == 6
    assert_same_state(sa, sb, skip=_timing)
    assert ma == mb


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The uninterrupted run, in this process (checkpoints 2, 4, 6)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("ADELE_CACHE", str(tmp_path_factory.mktemp("cache")))
        mp.setenv("ADELE_KERNEL_PRELOAD", "0")
        out = str(tmp_path_factory.mktemp("ref") / "run")
        assert cli.main(["--config", DEMO, "--device", "cpu", "--out", out, *RUN]) == 0
        yield out


def _copy(reference, tmp_path) -> str:
    out = str(tmp_path / "run")
    shutil.copytree(reference, out)
    return out


def test_truncated_latest_checkpoint_falls_back_with_a_warning(reference, tmp_path, capsys):
    run = _copy(reference, tmp_path)
    ck6 = ckpt.checkpoint_path(os.path.join(run, "checkpoints"), 6)
    data = open(ck6, "rb").read()
    open(ck6, "wb").write(data[: len(data) // 3])
    assert cli.main(["--out", run, "--device", "cpu", "--resume"]) == 0
    cap = capsys.readouterr()
    assert "warning: checkpoint" in cap.err and "ckpt_0000006.pt is truncated" in cap.err
    assert "resuming from an earlier checkpoint" in cap.err
    assert len(glob.glob(ck6 + ".superseded-*")) == 1  # the damaged file is kept aside, not deleted
    assert_same_run(reference, run)


def test_resume_from_an_earlier_checkpoint(reference, tmp_path, capsys):
    run = _copy(reference, tmp_path)
    assert cli.main(["--out", run, "--device", "cpu", "--resume", "--resume-from", "2"]) == 0
    out = capsys.readouterr().out
    assert "renamed ckpt_0000004.pt to ckpt_0000004.pt.superseded-" in out and "ckpt_0000006.pt" in out
    d = os.path.join(run, "checkpoints")
    assert [i for i, _ in ckpt.list_checkpoints(d)] == [2, 4, 6]  # 4 and 6 written again by the resumed run
    assert len(glob.glob(os.path.join(d, "*.superseded-*"))) == 2
    assert_same_run(reference, run)


def test_trusted_legacy_checkpoint_resumes_and_is_rewritten(reference, tmp_path, capsys):
    run = _copy(reference, tmp_path)
    d = os.path.join(run, "checkpoints")
    os.remove(ckpt.checkpoint_path(d, 6))
    ck4 = ckpt.checkpoint_path(d, 4)
    torch.save(ckpt.read_checkpoint(ck4), ck4)  # as an older adele wrote it: numpy arrays pickled
    with pytest.raises(ckpt.UnsafeCheckpointError):
        ckpt.read_checkpoint(ck4)
    assert cli.main(["--out", run, "--device", "cpu", "--resume", "--trust-legacy-checkpoint"]) == 0
    assert f"rewrote {ck4} in the safe checkpoint format" in capsys.readouterr().out
    ckpt.read_checkpoint(ck4)  # no trust needed any more
    assert_same_run(reference, run)


KILL_IN_WRITE = r"""
import io, os, signal, sys
from adele.train import tensorfile
real = tensorfile.save
def save(obj, f):  # the checkpoint of iteration 4: half of it reaches the disk, then kill -9
    if isinstance(obj, dict) and obj.get("iteration") == 4:
        buf = io.BytesIO()
        real(obj, buf)
        f.write(buf.getvalue()[: len(buf.getvalue()) // 2])
        f.flush()
        os.fsync(f.fileno())
        os.kill(os.getpid(), signal.SIGKILL)
    real(obj, f)
tensorfile.save = save
from adele.train.cli import main
sys.exit(main(sys.argv[1:]))
"""


def test_kill_9_during_a_checkpoint_write_then_resume_is_bit_identical(tmp_path):
    env = dict(os.environ, ADELE_CACHE=str(tmp_path / "cache"), ADELE_KERNEL_PRELOAD="0")

    def adele_train(*argv, hook=None):
        cmd = [sys.executable, "-c", hook or "import sys; from adele.train.cli import main; sys.exit(main(sys.argv[1:]))"]
        return subprocess.run(cmd + list(argv), env=env, capture_output=True, text=True, timeout=600)

    ref, run = str(tmp_path / "ref"), str(tmp_path / "run")
    r = adele_train("--config", DEMO, "--device", "cpu", "--out", ref, *RUN)
    assert r.returncode == 0, r.stderr[-3000:]
    k = adele_train("--config", DEMO, "--device", "cpu", "--out", run, *RUN, hook=KILL_IN_WRITE)
    assert k.returncode == -9, k.stderr[-3000:]
    d = os.path.join(run, "checkpoints")
    assert [i for i, _ in ckpt.list_checkpoints(d)] == [2]  # no truncated ckpt_*.pt, only the temp file
    (tmp,) = glob.glob(os.path.join(d, "ckpt_0000004.pt.tmp-*"))
    assert 0 < os.path.getsize(tmp)
    res = adele_train("--out", run, "--device", "cpu", "--resume")
    assert res.returncode == 0, res.stderr[-3000:]
    assert f"removed {tmp}" in res.stdout and not os.path.exists(tmp)
    assert_same_run(ref, run)
