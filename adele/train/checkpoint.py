"""Checkpoints: a format that cannot run code, atomic writes, full RNG state for bit-identical resume.

Layout: ``<run>/checkpoints/ckpt_<iteration:07d>.pt``; the iteration stored is the number of
completed optimiser steps (training resumes at that iteration).

Format (``"format": "adele-checkpoint/2"`` in the file): a torch zip file of tensors and plain data only
(:mod:`adele.train.tensorfile`), read with ``torch.load(weights_only=True)``, so a crafted file cannot run
code when it is loaded. Files of older adele versions pickled numpy arrays; they are refused
(:class:`UnsafeCheckpointError` with ``legacy=True``) unless the caller passes ``trust_legacy=True``
(``--trust-legacy-checkpoint``), which admits exactly those numpy globals, still through the weights-only
unpickler; :func:`migrate_legacy` then rewrites such a file in the current format. A file with any other
pickled global is refused even then, naming the globals.

Writes go to ``ckpt_*.pt.tmp-<pid>``, are fsynced and renamed into place, so a crash or a kill while
writing leaves at most that temp file, never a truncated ``ckpt_*.pt``; :func:`remove_stale_temp_files`
deletes those whose process is gone. A checkpoint that cannot be read (truncated, damaged) raises
:class:`CorruptCheckpointError`; :func:`find_checkpoint` then falls back to the newest readable one and
reports what it skipped.
"""

from __future__ import annotations

import glob
import logging
import os
import random
import re
import zipfile
from dataclasses import dataclass, field
from typing import Optional

import numpy as np
import torch

from adele.train import tensorfile

log = logging.getLogger("adele.train")

FORMAT = "adele-checkpoint/2"
_NAME = re.compile(r"ckpt_(\d+)\.pt$")
_TMP = re.compile(r"ckpt_\d+\.pt\.tmp-(\d+)$")


class CheckpointError(RuntimeError):
    """A checkpoint file cannot be used; the message names it (``path``)."""

    def __init__(self, path: str, msg: str):
        super().__init__(msg)
        self.path = path


class CorruptCheckpointError(CheckpointError):
    """Truncated or damaged: not a readable torch file (resume falls back past it)."""


class UnsafeCheckpointError(CheckpointError):
    """The file pickles Python objects, which loading would execute. ``legacy``: only the numpy
    objects of an older adele's checkpoints (loadable with ``trust_legacy=True``)."""

    def __init__(self, path: str, msg: str, legacy: bool):
        super().__init__(path, msg)
        self.legacy = legacy


def checkpoint_path(ckpt_dir: str, iteration: int) -> str:
    return os.path.join(ckpt_dir, f"ckpt_{iteration:07d}.pt")


def atomic_torch_save(obj, path: str) -> None:
    """:func:`adele.train.tensorfile.save` to ``path`` atomically: write ``path.tmp-<pid>``, fsync,
    ``os.replace``."""
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    tmp = f"{path}.tmp-{os.getpid()}"
    try:
        with open(tmp, "wb") as f:
            tensorfile.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    try:  # make the rename durable
        fd = os.open(d, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError:
        pass


def list_checkpoints(ckpt_dir: str):
    """[(iteration, path)] sorted by iteration."""
    out = []
    for p in glob.glob(os.path.join(ckpt_dir, "ckpt_*.pt")):
        m = _NAME.search(os.path.basename(p))
        if m:
            out.append((int(m.group(1)), p))
    return sorted(out)


def latest_checkpoint(ckpt_dir: str) -> Optional[str]:
    cks = list_checkpoints(ckpt_dir)
    return cks[-1][1] if cks else None


def save_checkpoint(ckpt_dir: str, iteration: int, state: dict, keep_last: int = 3) -> str:
    """Write ``state`` (plus ``iteration``) atomically; delete all but the newest ``keep_last``."""
    path = checkpoint_path(ckpt_dir, iteration)
    atomic_torch_save(dict(state, iteration=int(iteration), format=FORMAT), path)
    if keep_last and keep_last > 0:
        for _, p in list_checkpoints(ckpt_dir)[:-keep_last]:
            try:
                os.remove(p)
            except OSError:
                pass
    return path


def host_copy(obj):
    """A copy of a (nested dict / list / tuple) state whose tensors are detached host-memory copies and
    whose containers are new, so the state can be written on another thread while training goes on
    (CPU tensors are cloned: training updates parameters in place)."""
    if isinstance(obj, torch.Tensor):
        t = obj.detach()
        return t.clone() if t.device.type == "cpu" else t.to("cpu")
    if isinstance(obj, dict):
        out = {} if type(obj) is dict else type(obj)()
        for k, v in obj.items():
            out[k] = host_copy(v)
        md = getattr(obj, "_metadata", None)  # a module state_dict's version info
        if md is not None:
            out._metadata = dict(md)
        return out
    if isinstance(obj, list):
        return [host_copy(v) for v in obj]
    if isinstance(obj, tuple):
        return tuple(host_copy(v) for v in obj)
    if isinstance(obj, np.ndarray):
        return obj.copy()
    return obj


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    return True


def remove_stale_temp_files(ckpt_dir: str) -> list:
    """Delete the ``ckpt_*.pt.tmp-<pid>`` files of writes that died with their process (``pid`` is not
    a live process on this machine and not this one); returns the paths removed."""
    removed = []
    for p in glob.glob(os.path.join(glob.escape(ckpt_dir), "ckpt_*.pt.tmp-*")):
        m = _TMP.search(os.path.basename(p))
        if not m or os.path.islink(p) or not os.path.isfile(p):
            continue
        pid = int(m.group(1))
        if pid == os.getpid() or _pid_alive(pid):
            continue
        try:
            os.remove(p)
            removed.append(p)
        except OSError:
            pass
    return removed


def _read(path: str, map_location, trust_legacy: bool):
    """(state, legacy) of one checkpoint file; raises FileNotFoundError or a :class:`CheckpointError`."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"checkpoint not found: {path}")
    if not zipfile.is_zipfile(path):
        raise CorruptCheckpointError(path, f"checkpoint {path} is truncated or not a checkpoint (not a torch zip file)")
    legacy = False
    try:
        st = tensorfile.load(path, map_location=map_location)
    except Exception as e:  # noqa: BLE001 - classified below, without running anything
        try:
            bad = tensorfile.unsafe_globals(path)
        except Exception:  # noqa: BLE001
            bad = []
        if not bad:
            first = (str(e).strip().splitlines() or [""])[0]
            raise CorruptCheckpointError(path, f"checkpoint {path} could not be read ({type(e).__name__}: {first})") from None
        others = sorted(set(bad) - tensorfile.LEGACY_GLOBALS)
        if others:
            raise UnsafeCheckpointError(
                path, f"checkpoint {path} pickles Python objects that loading would execute ({', '.join(others)}): "
                "not a checkpoint adele wrote; refusing to load it", legacy=False) from None
        if not trust_legacy:
            raise UnsafeCheckpointError(
                path, f"checkpoint {path} is in the format of an older adele (pickled numpy arrays), which could "
                "run code when loaded; if you wrote it yourself, pass --trust-legacy-checkpoint once to load it "
                "and rewrite it in the safe format", legacy=True) from None
        try:
            st = tensorfile.load(path, map_location=map_location, legacy_numpy=True)
        except Exception as e2:  # noqa: BLE001
            raise CorruptCheckpointError(path, f"checkpoint {path} could not be read ({type(e2).__name__}: {e2})") from None
        legacy = True
    if not isinstance(st, dict) or "iteration" not in st:
        raise CheckpointError(path, f"checkpoint {path} is not an adele checkpoint (no iteration)")
    fmt = st.get("format", FORMAT)
    if fmt != FORMAT:
        raise CheckpointError(path, f"checkpoint {path} has format {fmt!r}; this adele reads {FORMAT!r}")
    return st, legacy


def read_checkpoint(path: str, map_location="cpu", trust_legacy: bool = False) -> dict:
    """The state of one checkpoint file (module docstring for ``trust_legacy``); raises
    ``FileNotFoundError`` or a :class:`CheckpointError` naming the file."""
    return _read(path, map_location, trust_legacy)[0]


@dataclass
class Found:
    """A checkpoint chosen by :func:`find_checkpoint`: its path, iteration and loaded state; ``legacy``
    when it was read as an older adele's file; ``skipped``: (path, reason) of newer unreadable ones."""

    path: str
    iteration: int
    state: dict
    legacy: bool = False
    skipped: list = field(default_factory=list)


def find_checkpoint(ckpt_dir: str, iteration: Optional[int] = None, map_location="cpu",
                    trust_legacy: bool = False) -> Found:
    """Load the checkpoint of ``iteration`` in ``ckpt_dir``, or (None) the newest one that can be read:
    truncated or damaged newer files are skipped (listed in ``Found.skipped``, for the caller to report); an
    unsafe one (:class:`UnsafeCheckpointError`) stops the search. Raises ``FileNotFoundError`` when
    there is no checkpoint (or none of ``iteration``, naming those there are) and
    :class:`CorruptCheckpointError` when none can be read."""
    cks = list_checkpoints(ckpt_dir)
    if not cks:
        raise FileNotFoundError(f"no checkpoints (ckpt_*.pt) in {ckpt_dir}")
    if iteration is not None:
        match = [p for i, p in cks if i == int(iteration)]
        if not match:
            raise FileNotFoundError(f"no checkpoint of iteration {iteration} in {ckpt_dir} "
                                    f"(there are: {', '.join(str(i) for i, _ in cks)})")
        st, legacy = _read(match[0], map_location, trust_legacy)
        return Found(match[0], int(iteration), st, legacy)
    skipped = []
    for it, p in reversed(cks):
        try:
            st, legacy = _read(p, map_location, trust_legacy)
        except CorruptCheckpointError as e:
            skipped.append((p, str(e)))
            continue
        return Found(p, it, st, legacy, skipped)
    raise CorruptCheckpointError(cks[-1][1], f"no readable checkpoint in {ckpt_dir}: "
                                             + "; ".join(r for _, r in skipped))


def migrate_legacy(found: Found) -> None:
    """Rewrite a checkpoint read with ``trust_legacy`` (``found.legacy``) in the current format, in place."""
    if found.legacy:
        atomic_torch_save(dict(found.state, format=FORMAT), found.path)
        found.legacy = False


def open_checkpoint(path: str, iteration: Optional[int] = None, map_location="cpu",
                    trust_legacy: bool = False) -> Found:
    """A checkpoint file, or a checkpoints directory's checkpoint of ``iteration`` / newest readable one
    (:func:`find_checkpoint`); raises ``FileNotFoundError`` or a :class:`CheckpointError` (a
    ``RuntimeError``) naming the file."""
    if os.path.isdir(path):
        return find_checkpoint(path, iteration, map_location=map_location, trust_legacy=trust_legacy)
    st, legacy = _read(path, map_location, trust_legacy)
    return Found(path, int(st["iteration"]), st, legacy)


def load_checkpoint(path: str, map_location="cpu", trust_legacy: bool = False) -> dict:
    """The state of :func:`open_checkpoint` (a file, or the newest readable one of a directory)."""
    return open_checkpoint(path, None, map_location, trust_legacy).state


def capture_rng(np_rng: Optional[np.random.Generator] = None, torch_gen: Optional[torch.Generator] = None) -> dict:
    """Snapshot every RNG the trainer touches (python, numpy global + ``np_rng``, torch CPU + CUDA,
    and the trainer's own ``torch_gen``)."""
    st = {
        "python": random.getstate(),
        "numpy_global": np.random.get_state(),
        "torch_cpu": torch.get_rng_state(),
    }
    if torch.cuda.is_available():
        st["torch_cuda"] = torch.cuda.get_rng_state_all()
    if np_rng is not None:
        st["np_rng"] = np_rng.bit_generator.state
    if torch_gen is not None:
        st["torch_gen"] = torch_gen.get_state()
    return st


def restore_rng(st: dict, np_rng: Optional[np.random.Generator] = None,
                torch_gen: Optional[torch.Generator] = None) -> None:
    random.setstate(st["python"])
    np.random.set_state(st["numpy_global"])
    # RNG states are CPU ByteTensors; a checkpoint loaded with map_location="cuda" has moved them
    torch.set_rng_state(st["torch_cpu"].to("cpu", torch.uint8))
    if "torch_cuda" in st and torch.cuda.is_available():
        try:
            torch.cuda.set_rng_state_all([s.to("cpu", torch.uint8) for s in st["torch_cuda"]])
        except RuntimeError:
            pass
    if np_rng is not None and "np_rng" in st:
        np_rng.bit_generator.state = st["np_rng"]
    if torch_gen is not None and "torch_gen" in st:
        torch_gen.set_state(st["torch_gen"].to("cpu", torch.uint8))
