"""Bad-input matrix: every console script (pyproject [project.scripts]) given a bad value, file or directory
exits with status 2, names the key or file, and writes or deletes nothing.

Each case runs the real entry point in-process (``main(argv)``) inside its own temporary directory, which
holds every file the case uses; the directory tree (names, kinds, sizes, mtimes, directories included) is
the same before and after. Cases that need a trained run copy a tiny one (``configs/demo.yaml`` with
small overrides, two checkpoints) made once per module. The malicious-checkpoint test (a pickle that
would create a file) is at the end.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from typing import Callable

import pytest
import torch

from adele.eval import cli as eval_cli
from adele.eval import export
from adele.train import checkpoint as ckpt
from adele.train import cli as train_cli
from adele.train import kernel_preload, profile

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
DEMO = os.path.join(REPO, "configs", "demo.yaml")
# configs/demo.yaml shrunk to a few seconds: small scene, hash grid, tet grid, ray batches
SMALL = [
    "data.synthetic_views=4", "data.synthetic_test_views=1", "data.synthetic_width=24", "data.synthetic_height=24",
    "data.synthetic_gt_points=2000", "model.n_levels=4", "model.log2_hashmap_size=12", "model.base_resolution=8",
    "model.max_resolution=64", "grid.n_init=1500", "grid.cage_points=200", "grid.densify=false", "grid.prune=false",
    "render.occ_resolution=16", "render.step_size=0.02", "render.rays_init=64", "render.rays_max=128",
    "render.rays_min=32", "render.target_samples=2048", "train.lr_warmup=2", "train.preview_every=0",
    "eval.chamfer_samples=2000", "eval.supersample=1",
]
SCRIPTS = {"train": train_cli.main, "eval": eval_cli.main, "export": export.main, "profile": profile.main,
           "kernels": kernel_preload.main}


def tree(d: str) -> dict:
    """{relative path: (kind, size, mtime_ns)} of everything under ``d``, links not followed."""
    out = {}
    for root, dirs, files in os.walk(d, followlinks=False):
        for name in dirs + files:
            p = os.path.join(root, name)
            st = os.lstat(p)
            kind = "link" if os.path.islink(p) else "dir" if os.path.isdir(p) else "file"
            out[os.path.relpath(p, d)] = (kind, st.st_size if kind == "file" else 0, st.st_mtime_ns)
    return out


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    """Synthetic scenes generated into a module cache outside the cases' directories; no kernel preload."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("ADELE_CACHE", str(tmp_path_factory.mktemp("cache")))
        mp.setenv("ADELE_KERNEL_PRELOAD", "0")
        yield


@pytest.fixture(scope="module")
def trained(env, tmp_path_factory):
    """A finished tiny run of configs/demo.yaml: checkpoints 2 and 4, mesh.ply, metrics.json, scene/."""
    out = str(tmp_path_factory.mktemp("trained") / "run")
    rc = train_cli.main(["--config", DEMO, "--device", "cpu", "--out", out, *SMALL, "train.iterations=4",
                         "train.joint_iterations=2", "train.anneal_start=0", "train.anneal_end=2",
                         "train.checkpoint_every=2"])
    assert rc == 0
    assert [i for i, _ in ckpt.list_checkpoints(os.path.join(out, "checkpoints"))] == [2, 4]
    return out


class Ctx:
    """What a case builds its input in: ``tmp`` (the case's directory) and a copy of the trained run."""

    def __init__(self, tmp: str, trained_run: str):
        self.tmp, self._trained = tmp, trained_run

    def path(self, *parts) -> str:
        return os.path.join(self.tmp, *parts)

    def write(self, name: str, data) -> str:
        p = self.path(name)
        os.makedirs(os.path.dirname(p), exist_ok=True)
        with open(p, "wb" if isinstance(data, bytes) else "w") as f:
            f.write(data)
        return p

    def run(self) -> str:
        """A copy of the trained run at ``tmp/run`` (made on first use)."""
        p = self.path("run")
        if not os.path.exists(p):
            shutil.copytree(self._trained, p, symlinks=True)
        return p

    def ckpt(self, it: int) -> str:
        return ckpt.checkpoint_path(os.path.join(self.run(), "checkpoints"), it)

    def truncate(self, path: str) -> str:
        data = open(path, "rb").read()
        with open(path, "wb") as f:
            f.write(data[: len(data) // 2])
        return path

    def legacy(self, path: str) -> str:
        """Rewrite a checkpoint as an older adele did (numpy arrays pickled directly)."""
        torch.save(ckpt.read_checkpoint(path), path)
        return path

    def blender(self, edit=None) -> str:
        """A small Blender-format dataset (the run's synthetic scene); ``edit(transforms_train dict)``."""
        root = self.path("data")
        shutil.copytree(os.path.join(self.run(), "scene"), root)
        if edit is not None:
            p = os.path.join(root, "transforms_train.json")
            d = json.load(open(p))
            edit(d)
            json.dump(d, open(p, "w"))
        return root

    def train_argv(self, *extra, out="new", cfg=DEMO) -> list:
        return ["--config", cfg, "--device", "cpu", "--out", self.path(out), "--prepare-only", *SMALL, *extra]


@dataclass
class Case:
    id: str
    script: str
    build: Callable[[Ctx], tuple]  # ctx -> (argv, [words the error message must contain])


def T(id, build):
    return Case(id, "train", build)


def _v(*overrides, words):
    """adele-train --prepare-only with bad overrides into a fresh --out."""
    return lambda c: (c.train_argv(*overrides), list(words))


def _blender_argv(c, edit=None, *extra):
    root = c.blender(edit)
    return c.train_argv("data.format=blender", f"data.path={root}", *extra), root


def _broken_json(c):
    argv, root = _blender_argv(c)
    c.write(os.path.join(os.path.relpath(root, c.tmp), "transforms_train.json"), "{")
    return argv


def _frame0(**kw):
    return lambda d: d["frames"][0].update(**kw)


def _force_dir(c, setup):
    """--force onto a directory prepared by ``setup(ctx) -> (directory, words)``."""
    d, words = setup(c)
    return c.train_argv("--force", out=os.path.relpath(d, c.tmp)), words


def _thesis(c):
    d = c.path("thesis")
    c.write("thesis/config.yaml", "foo: bar\n")
    c.write("thesis/thesis.tex", "\\documentclass{article}\n")
    return d, ["not a run directory made by adele", "run.json"]


def _run_plus(*extra_files, words):
    def setup(c):
        r = c.run()
        for name in extra_files:
            c.write(os.path.join("run", name), "user data\n")
        return r, list(words)
    return setup


def _unsigned(c):
    r = c.run()
    info = json.load(open(os.path.join(r, "run.json")))
    info.pop("format")
    json.dump(info, open(os.path.join(r, "run.json"), "w"))
    return r, ["not a run directory made by adele"]


def _symlinked_run(c):
    r = c.run()
    os.symlink(r, c.path("link"))
    return c.path("link"), ["symbolic link"]


def _link_inside(c):
    r = c.run()
    c.write("elsewhere/precious.txt", "keep\n")
    os.symlink(c.path("elsewhere"), os.path.join(r, "data"))
    return r, ["data (symbolic link)"]


def _resume(c, *extra, cfg=None):
    r = c.run()
    argv = ["--out", r, "--device", "cpu", "--resume", "--prepare-only", *extra]
    return argv if cfg is None else ["--config", cfg] + argv


def _other_config(c):
    """--resume with another config file: the demo config with three hash-grid levels instead of four."""
    cfg = c.write("other.yaml", f"base: {DEMO}\nmodel:\n  n_levels: 3\n")
    small = [o for o in SMALL if not o.startswith("model.n_levels=")]
    return _resume(c, *small, cfg=cfg), ["does not fit the config", "model.n_levels (4 -> 3)"]


def _crafted(path: str, victim: str) -> None:
    torch.save({"iteration": 4, "payload": CreatesFile(victim)}, path)


class CreatesFile:
    """Unpickling this runs ``open(path, "w")``: the file appears if the pickle is ever executed."""

    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return (open, (self.path, "w"))


def _all_truncated(c):
    for it in (2, 4):
        c.truncate(c.ckpt(it))
    return c.run()


TRAIN_CASES = [
    # values (adele.config_rules), named by key, before anything is written
    T("iterations-negative", _v("train.iterations=-1", words=["train.iterations", ">= 1"])),
    T("lr-negative", _v("train.lr=-1", words=["train.lr", "> 0"])),
    T("batch-images-zero", _v("train.batch_images=0", words=["train.batch_images"])),
    T("n-init-zero", _v("grid.n_init=0", words=["grid.n_init"])),
    T("max-points-zero", _v("grid.max_points=0", words=["grid.max_points"])),
    T("grad-accum-zero", _v("train.grad_accum=0", words=["train.grad_accum"])),
    T("pass-pixels-negative", _v("train.pass_pixels=-1", words=["train.pass_pixels"])),
    T("rebuild-every-zero", _v("grid.rebuild_every=0", words=["grid.rebuild_every"])),
    T("offset-samples-order", _v("render.offset_samples_min=4", "render.offset_samples_max=2",
                                 words=["render.offset_samples_min (4)", "render.offset_samples_max (2)"])),
    T("rays-order", _v("render.rays_min=200", "render.rays_max=100", words=["render.rays_min", "render.rays_max"])),
    T("anneal-order", _v("train.anneal_start=50", "train.anneal_end=10", words=["train.anneal_start", "anneal_end"])),
    T("lr-nan", _v("train.lr=.nan", words=["train.lr"])),
    T("iterations-overflow", _v("train.iterations=1e999", words=["train.iterations", "integer"])),
    T("betas-length", _v("train.betas=[0.9]", words=["train.betas", "2 numbers"])),
    T("betas-text", _v("train.betas=[a, b]", words=["train.betas", "numbers"])),
    T("format-typo", _v("data.format=blendr", words=["data.format", "blendr"])),
    T("background", _v("data.background=purple", words=["data.background", "purple"])),
    T("hash-backend", _v("model.backend=cuda", words=["model.backend", "torch, warp"])),
    T("key-typo", _v("train.iteratons=3", words=["train.iteratons", "did you mean 'iterations'"])),
    T("section-typo", _v("trian.iterations=3", words=["trian", "train"])),
    T("override-without-value", _v("train.iterations", words=["section.key=value"])),
    T("hash-size", _v("model.log2_hashmap_size=40", words=["model.log2_hashmap_size", "[1, 30]"])),
    T("chamfer-crop", _v("eval.chamfer_crop=box", words=["eval.chamfer_crop", "none, roi"])),
    T("densify-fraction", _v("grid.densify_fraction=2", words=["grid.densify_fraction"])),
    T("downscale", _v("data.downscale=0.5", words=["data.downscale", ">= 1.0"])),
    T("run-name", _v("name=../escape", words=["name", "run name"])),
    T("no-branch", _v("render.mesh=false", "render.volumetric=false", words=["render.mesh", "render.volumetric"])),
    T("normals", _v("model.normals=numeric", words=["model.normals"])),
    T("synthetic-views", _v("data.synthetic_views=0", words=["data.synthetic_views"])),
    # config files
    T("config-missing", lambda c: (["--config", c.path("nope.yaml"), "--out", c.path("new")], ["nope.yaml"])),
    T("config-binary", lambda c: (c.train_argv(cfg=c.write("bin.yaml", bytes(range(256)) * 8)),
                                  ["bin.yaml", "not a text"])),
    T("config-bad-yaml", lambda c: (c.train_argv(cfg=c.write("bad.yaml", "train: [1, 2\n")), ["bad.yaml", "YAML"])),
    T("config-not-mapping", lambda c: (c.train_argv(cfg=c.write("list.yaml", "- 1\n- 2\n")),
                                       ["list.yaml", "mapping"])),
    T("config-base-missing", lambda c: (c.train_argv(cfg=c.write("child.yaml", "base: gone.yaml\n")), ["gone.yaml"])),
    T("config-is-directory", lambda c: (os.makedirs(c.path("cfgdir")) or c.train_argv(cfg=c.path("cfgdir")),
                                        ["cfgdir"])),
    T("config-file-value", lambda c: (c.train_argv(cfg=c.write("mp.yaml", f"base: {DEMO}\ngrid:\n  max_points: 0\n")),
                                      ["mp.yaml", "grid.max_points"])),
    # datasets
    T("data-path-missing", lambda c: (c.train_argv("data.format=blender", f"data.path={c.path('nodata')}"),
                                      ["data.path", "nodata"])),
    T("transforms-w-text", lambda c: (_blender_argv(c, lambda d: d.update(w="abc", h=24))[0],
                                      ["transforms_train.json", "'w'"])),
    T("transforms-bad-json", lambda c: (_broken_json(c), ["transforms_train.json", "invalid JSON"])),
    T("file-path-parent", lambda c: (_blender_argv(c, _frame0(file_path="../../x.png"))[0],
                                     ["../../x.png", "outside the dataset folder", "data.allow_outside_paths"])),
    T("file-path-absolute", lambda c: (_blender_argv(c, _frame0(file_path="/etc/hostname"))[0],
                                       ["/etc/hostname", "outside the dataset folder"])),
    T("image-missing", lambda c: (_blender_argv(c, _frame0(file_path="./train/gone"))[0],
                                  ["image file not found", "gone.png"])),
    T("base-mesh-missing", _v("model.residual_sdf=true", "model.base_mesh=nowhere.ply",
                              words=["model.base_mesh", "nowhere.ply"])),
    T("base-depth-missing", _v("model.residual_sdf=true", "model.base_depth=nodepth",
                               words=["model.base_depth", "nodepth"])),
    T("base-depth-incomplete", lambda c: (os.makedirs(c.path("depth")) or c.write("depth/r_0.npy", b"x") and
                                          c.train_argv("model.residual_sdf=true", f"model.base_depth={c.path('depth')}"),
                                          ["model.base_depth", "r_1.npy"])),
    # run directory
    T("out-is-file", lambda c: (c.train_argv(out=os.path.basename(c.write("afile", "x"))),
                                ["exists and is not a directory"])),
    T("out-exists", lambda c: (c.train_argv(out=os.path.relpath(c.run(), c.tmp)), ["already exists", "--resume"])),
    T("out-under-a-file", lambda c: (c.write("plain", "x") and c.train_argv(out="plain/run"), ["not a directory"])),
    T("force-thesis-with-config", lambda c: _force_dir(c, _thesis)),
    T("force-dataset-inside-run", lambda c: _force_dir(c, _run_plus("mydata/transforms_train.json",
                                                                    "mydata/train/r_0.png", words=["mydata/"]))),
    T("force-unknown-checkpoint-file", lambda c: _force_dir(c, _run_plus("checkpoints/notes.txt",
                                                                         words=["checkpoints/notes.txt"]))),
    T("force-unsigned-run", lambda c: _force_dir(c, _unsigned)),
    T("force-symlinked-run", lambda c: _force_dir(c, _symlinked_run)),
    T("force-link-inside", lambda c: _force_dir(c, _link_inside)),
    T("resume-not-a-run", lambda c: (os.makedirs(c.path("empty")) or ["--out", c.path("empty"), "--resume"],
                                     [os.path.join("empty", "config.yaml"), "not found"])),
    T("resume-not-a-run-with-config", lambda c: (os.makedirs(c.path("empty")) or
                                                 ["--config", DEMO, "--out", c.path("empty"), "--resume"],
                                                 ["not an existing run directory"])),
    # --resume: checkpoint chosen and checked against the config before any file is touched
    T("resume-changed-hash-size", lambda c: (_resume(c, "model.log2_hashmap_size=10"),
                                             ["does not fit the config", "model.log2_hashmap_size (12 -> 10)"])),
    T("resume-other-config", _other_config),
    T("resume-from-missing", lambda c: (_resume(c, "--resume-from", "3"), ["iteration 3", "there are: 2, 4"])),
    T("resume-all-truncated", lambda c: (_all_truncated(c) and _resume(c), ["no readable checkpoint", "ckpt_0000004.pt"])),
    T("resume-from-truncated", lambda c: (c.truncate(c.ckpt(2)) and _resume(c, "--resume-from", "2"),
                                          ["ckpt_0000002.pt", "truncated"])),
    T("resume-legacy-untrusted", lambda c: (c.legacy(c.ckpt(4)) and _resume(c),
                                            ["ckpt_0000004.pt", "--trust-legacy-checkpoint"])),
    T("resume-crafted-pickle", lambda c: (_crafted(c.ckpt(4), c.path("pwned")) or _resume(c),
                                          ["ckpt_0000004.pt", "pickles Python objects"])),
    T("trust-without-resume", lambda c: (c.train_argv("--trust-legacy-checkpoint"), ["--trust-legacy-checkpoint"])),
    T("resume-and-force", lambda c: (c.train_argv("--resume", "--force"), ["--force", "not allowed"])),
    T("resume-from-and-force", lambda c: (c.train_argv("--resume-from", "2", "--force"), ["--resume-from", "--force"])),
    T("resume-from-negative", lambda c: (_resume(c, "--resume-from", "-1"), ["--resume-from", ">= 0"])),
    T("max-minutes-zero", lambda c: (c.train_argv("--max-minutes", "0"), ["--max-minutes"])),
    T("device-unknown", lambda c: (c.train_argv("--device", "gpu0"), ["--device", "gpu0"])),
]


def E(id, build):
    return Case(id, "eval", build)


def _eval(c, *extra):
    return [c.run(), "--no-images", *extra]


EVAL_CASES = [
    E("run-missing", lambda c: ([c.path("norun")], ["norun"])),
    E("run-without-config", lambda c: (os.makedirs(c.path("bare")) or [c.path("bare")], ["no config.yaml"])),
    E("mesh-missing", lambda c: (_eval(c, "--mesh", c.path("none.ply")), ["--mesh", "none.ply"])),
    E("mesh-text", lambda c: (_eval(c, "--mesh", c.write("t.ply", "hello\n")), ["--mesh", "t.ply"])),
    E("mesh-empty", lambda c: (_eval(c, "--mesh", c.write("e.ply", b"")), ["--mesh", "e.ply", "empty"])),
    E("mesh-no-faces", lambda c: (_eval(c, "--mesh", c.write("v.obj", "v 0 0 0\nv 1 0 0\n")),
                                  ["--mesh", "v.obj", "no triangles"])),
    E("gt-missing", lambda c: (_eval(c, "--gt", c.path("gt.ply")), ["--gt", "gt.ply"])),
    E("gt-npy-garbage", lambda c: (_eval(c, "--gt", c.write("gt.npy", "not numpy\n")), ["--gt", "gt.npy"])),
    E("out-dir-missing", lambda c: (_eval(c, "--out", c.path("nodir", "e.json")), ["--out", "nodir"])),
    E("out-is-directory", lambda c: (os.makedirs(c.path("odir")) or _eval(c, "--out", c.path("odir")),
                                     ["--out", "odir", "is a directory"])),
    E("dtu-dir-missing", lambda c: (_eval(c, "--dtu-gt-dir", c.path("dtu"), "--scan", "24"),
                                    ["--dtu-gt-dir", "dtu"])),
    E("dtu-dir-incomplete", lambda c: (os.makedirs(c.path("dtu", "ObsMask")) or
                                       _eval(c, "--dtu-gt-dir", c.path("dtu"), "--scan", "24"),
                                       ["--dtu-gt-dir", "ObsMask24_10.mat"])),
    E("checkpoint-missing", lambda c: (_eval(c, "--checkpoint", c.path("ck.pt")), ["ck.pt"])),
    E("iteration-missing", lambda c: (_eval(c, "--iteration", "3"), ["iteration 3", "there are: 2, 4"])),
    E("checkpoint-truncated", lambda c: (_eval(c, "--checkpoint", c.truncate(c.ckpt(4))), ["ckpt_0000004.pt"])),
    E("legacy-untrusted", lambda c: (c.legacy(c.ckpt(4)) and _eval(c), ["--trust-legacy-checkpoint"])),
    E("override-value", lambda c: (_eval(c, "eval.chamfer_crop=box"), ["eval.chamfer_crop"])),
    E("device-unknown", lambda c: (_eval(c, "--device", "gpu0"), ["gpu0"])),
]


def X(id, build):
    return Case(id, "export", build)


EXPORT_CASES = [
    X("run-missing", lambda c: ([c.path("norun")], ["norun"])),
    X("checkpoint-missing", lambda c: ([c.run(), "--checkpoint", c.path("ck.pt")], ["ck.pt"])),
    X("iteration-missing", lambda c: ([c.run(), "--iteration", "3"], ["iteration 3"])),
    X("out-extension", lambda c: ([c.run(), "--out", c.path("m.stl")], ["--out", ".ply/.obj/.glb"])),
    X("out-is-directory", lambda c: (os.makedirs(c.path("m.ply")) or [c.run(), "--out", c.path("m.ply")],
                                     ["--out", "is a directory"])),
    X("out-under-a-file", lambda c: (c.write("f", "x") and [c.run(), "--out", c.path("f", "m.ply")],
                                     ["--out", "not a directory"])),
    X("min-component-faces", lambda c: ([c.run(), "--min-component-faces", "-1"], ["--min-component-faces"])),
    X("legacy-untrusted", lambda c: (c.legacy(c.ckpt(4)) and [c.run()], ["--trust-legacy-checkpoint"])),
    X("checkpoint-truncated", lambda c: ([c.run(), "--checkpoint", c.truncate(c.ckpt(2))], ["ckpt_0000002.pt"])),
    X("all-truncated", lambda c: ([_all_truncated(c)], ["no readable checkpoint"])),
]


def P(id, build):
    return Case(id, "profile", build)


def _prof(c, *extra):
    return ["--config", DEMO, "--steps", "1", "--warmup", "0", "--work-dir", c.path("work"), *SMALL, *extra]


PROFILE_CASES = [
    P("config-missing", lambda c: (["--config", c.path("none.yaml")], ["none.yaml"])),
    P("checkpoint-missing", lambda c: (_prof(c, "--checkpoint", c.path("ck.pt")), ["--checkpoint", "ck.pt"])),
    P("checkpoint-crafted", lambda c: (_crafted(c.ckpt(4), c.path("pwned")) or _prof(c, "--checkpoint", c.ckpt(4)),
                                       ["--checkpoint", "pickles Python objects"])),
    P("json-dir-missing", lambda c: (_prof(c, "--json", c.path("nodir", "r.json")), ["--json", "nodir"])),
    P("trace-dir-missing", lambda c: (_prof(c, "--trace", c.path("nodir", "t.json")), ["--trace", "nodir"])),
    P("steps-zero", lambda c: (_prof(c, "--steps", "0"), ["--steps"])),
    P("data-path-missing", lambda c: (_prof(c, "data.format=blender", f"data.path={c.path('nodata')}"),
                                      ["data.path", "nodata"])),
    P("override-value", lambda c: (_prof(c, "train.grad_accum=0"), ["train.grad_accum"])),
    P("device-unknown", lambda c: (_prof(c, "--device", "gpu0"), ["--device", "gpu0"])),
]


def K(id, build):
    return Case(id, "kernels", build)


KERNEL_CASES = [
    K("config-missing", lambda c: (["--config", c.path("none.yaml"), "--arch", "90"], ["none.yaml"])),
    K("arch", lambda c: (["--config", DEMO, "--arch", "7"], ["--arch"])),
    K("config-binary", lambda c: (["--config", c.write("b.yaml", bytes(range(256)) * 8), "--arch", "90"],
                                  ["b.yaml"])),
    K("override-value", lambda c: (["--config", DEMO, "--arch", "90", "model.n_levels=0"], ["model.n_levels"])),
]

CASES = TRAIN_CASES + EVAL_CASES + EXPORT_CASES + PROFILE_CASES + KERNEL_CASES


def test_the_matrix_is_large_and_every_script_is_in_it():
    assert len(CASES) >= 60 and len({(c.script, c.id) for c in CASES}) == len(CASES)
    assert {c.script for c in CASES} == set(SCRIPTS)


@pytest.mark.parametrize("case", CASES, ids=[f"{c.script}-{c.id}" for c in CASES])
def test_bad_input(case, trained, tmp_path, capsys):
    ctx = Ctx(str(tmp_path), trained)
    argv, words = case.build(ctx)
    before = tree(ctx.tmp)
    try:
        rc = SCRIPTS[case.script](argv)
    except SystemExit as e:  # argparse's own usage errors
        rc = e.code
    err = capsys.readouterr().err
    assert rc == 2, err
    for w in words:
        assert w in err, (w, err)
    assert "Traceback" not in err
    assert tree(ctx.tmp) == before  # nothing written, nothing deleted
    assert not os.path.exists(ctx.path("pwned"))


@pytest.mark.parametrize("script", ["export", "eval", "resume", "export-trusted", "resume-trusted"])
def test_malicious_checkpoint_never_runs(script, trained, tmp_path, capsys):
    """A checkpoint whose pickle would create a file: every reader refuses it (exit 2, message naming
    the file and the pickled call), with or without --trust-legacy-checkpoint, and the file never appears."""
    ctx = Ctx(str(tmp_path), trained)
    victim = ctx.path("pwned")
    _crafted(ctx.ckpt(4), victim)
    trust = ["--trust-legacy-checkpoint"] if script.endswith("trusted") else []
    main = {"export": export.main, "eval": eval_cli.main, "resume": train_cli.main}[script.split("-")[0]]
    argv = _resume(ctx, *trust) if script.startswith("resume") else [ctx.run(), *trust]
    before = tree(ctx.tmp)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "ckpt_0000004.pt" in err and "pickles Python objects" in err and "open" in err
    assert not os.path.exists(victim)
    assert tree(ctx.tmp) == before
