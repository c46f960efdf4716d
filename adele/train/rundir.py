"""Run directories: what adele writes into one, and when ``adele-train`` may continue or replace it.

A directory is adele's when its ``run.json`` carries the signature ``"format": "adele-run/1"``
(:data:`RUN_FORMAT`, written by ``adele-train``). ``--force`` deletes a directory only when it is adele's
and holds nothing but the entries of :data:`LAYOUT` -- the files ``adele-train``, the trainer,
``adele-export`` (default output) and ``adele-eval`` (default output) write, with their temp names.
Anything else (a user's file, a dataset kept inside the run directory, a symbolic link anywhere, a run
directory that is itself a symbolic link) makes it refuse, naming the unknown entries. The scan never
follows a symbolic link.
"""

from __future__ import annotations

import fnmatch
import json
import os
import shutil
from typing import Optional

from ..cliargs import nearest_existing

RUN_FORMAT = "adele-run/1"
MARKER = "run.json"

# name patterns (fnmatch) of what adele writes; a pattern mapping to a dict is a directory with that content
_SCENE_IMAGES = {"r_*.png": None}
LAYOUT: dict = {
    # adele-train (adele.train.cli)
    "config.yaml": None, "config.yaml.tmp": None, "config.prev.yaml": None, MARKER: None,
    "scene_summary.json": None,
    # the synthetic demo scene copied into the run (adele.data.synthetic.generate)
    "scene": {"scene.json": None, "gt_points.npy": None, "gt_normals.npy": None, "transforms_*.json": None,
              "train": _SCENE_IMAGES, "test": _SCENE_IMAGES},
    # the trainer (adele.train.trainer, adele.train.previews, adele.train.checkpoint)
    "checkpoints": {"ckpt_*.pt": None, "ckpt_*.pt.tmp-*": None, "ckpt_*.pt.superseded-*": None},
    "previews": {"*.png": None},
    "mesh.ply": None, "mesh.ply.tmp.ply": None, "metrics.json": None, "metrics.json.tmp": None,
    "train.log": None, "history.json": None, "curves.png": None, "curves.png.tmp.png": None,
    # adele-export and adele-eval default outputs
    "mesh_*.ply": None, "mesh_*.ply.tmp.ply": None, "eval.json": None, "eval.json.tmp": None,
}


class RunDirError(ValueError):
    """The requested run directory cannot be used (exists without --resume/--force, not adele's, ...)."""


def _match(name: str, layout: dict):
    """(found, sub-layout) for a directory entry name: sub-layout None for a file pattern."""
    for pat, sub in layout.items():
        if fnmatch.fnmatchcase(name, pat):
            return True, sub
    return False, None


def unknown_entries(run_dir: str) -> list:
    """Paths (relative to ``run_dir``; directories end in ``/``) of entries adele does not write: names
    outside :data:`LAYOUT`, a file where a directory belongs or the reverse, symbolic links, special
    files. Unknown directories are listed, not descended into."""
    out = []

    def scan(d: str, layout: dict, rel: str) -> None:
        with os.scandir(d) as it:
            entries = sorted(it, key=lambda e: e.name)
        for e in entries:
            name = rel + e.name
            known, sub = _match(e.name, layout)
            if e.is_symlink():
                out.append(name + " (symbolic link)")
            elif e.is_dir(follow_symlinks=False):
                if known and isinstance(sub, dict):
                    scan(e.path, sub, name + "/")
                else:
                    out.append(name + "/")
            elif not (known and sub is None and e.is_file(follow_symlinks=False)):
                out.append(name)

    scan(run_dir, LAYOUT, "")
    return out


def signature(run_dir: str) -> Optional[str]:
    """The ``format`` of ``run_dir/run.json`` (a regular file, not a link), or None."""
    p = os.path.join(run_dir, MARKER)
    if os.path.islink(p) or not os.path.isfile(p):
        return None
    try:
        with open(p, encoding="utf-8") as f:
            d = json.load(f)
    except (OSError, ValueError):
        return None
    return d.get("format") if isinstance(d, dict) else None


def check_replaceable(run_dir: str) -> None:
    """Raise :class:`RunDirError` unless ``--force`` may delete ``run_dir`` (module docstring)."""
    if os.path.islink(run_dir):
        raise RunDirError(f"--force: {run_dir} is a symbolic link; refusing to delete it or what it points to")
    if signature(run_dir) != RUN_FORMAT:
        raise RunDirError(f"--force: {run_dir} is not a run directory made by adele (no {MARKER} with "
                          f"\"format\": \"{RUN_FORMAT}\"); refusing to delete it")
    unknown = unknown_entries(run_dir)
    if unknown:
        shown = ", ".join(unknown[:10]) + (f" and {len(unknown) - 10} more" if len(unknown) > 10 else "")
        raise RunDirError(f"--force: {run_dir} holds entries adele does not write: {shown}; refusing to delete "
                          "it (move them away or choose another --out)")


def remove(run_dir: str) -> None:
    """Delete a run directory after checking again that it may be deleted (:func:`check_replaceable`)."""
    check_replaceable(run_dir)
    shutil.rmtree(run_dir)


def _check_parent(out: str) -> None:
    """The nearest existing ancestor of ``out`` must be a writable directory (``out`` is created there)."""
    p = nearest_existing(out)
    if not os.path.isdir(p):
        raise RunDirError(f"cannot create run directory {out}: {p} is not a directory")
    if not os.access(p, os.W_OK | os.X_OK):
        raise RunDirError(f"cannot create run directory {out}: {p} is not writable")


def check_run_dir(out: str, resume: bool, force: bool) -> str:
    """Decide what to do with ``out``: 'create', 'resume' or 'replace'. Raises :class:`RunDirError`."""
    if os.path.lexists(out) and not os.path.isdir(out):
        raise RunDirError(f"run directory {out} exists and is not a directory")
    exists = os.path.isdir(out)
    if resume:
        if not exists or not os.path.isfile(os.path.join(out, "config.yaml")):
            raise RunDirError(f"--resume: {out} is not an existing run directory (no {os.path.join(out, 'config.yaml')})")
        return "resume"
    if exists and os.listdir(out):
        if not force:
            raise RunDirError(
                f"run directory {out} already exists; pass --resume to continue it, --force to replace it, "
                "or choose another --out"
            )
        check_replaceable(out)
        return "replace"
    if os.path.islink(out):
        raise RunDirError(f"run directory {out} is a symbolic link; choose another --out")
    _check_parent(out)
    return "create"
