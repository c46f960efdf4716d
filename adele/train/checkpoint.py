"""Checkpoints: atomic writes (temp file + fsync + rename) and full RNG state for bit-identical resume.

Layout: ``<run>/checkpoints/ckpt_<iteration:07d>.pt``; the iteration stored is the number of
completed optimiser steps (training resumes at that iteration). A crash or SIGINT while writing leaves
at most a ``*.tmp`` file behind, never a truncated ``ckpt_*.pt``; :func:`latest_checkpoint` ignores
temp files and unreadable checkpoints are reported, not silently skipped.
"""

from __future__ import annotations

import glob
import os
import random
import re
from typing import Optional

import numpy as np
import torch

_NAME = re.compile(r"ckpt_(\d+)\.pt$")


def checkpoint_path(ckpt_dir: str, iteration: int) -> str:
    return os.path.join(ckpt_dir, f"ckpt_{iteration:07d}.pt")


def atomic_torch_save(obj, path: str) -> None:
    """``torch.save`` to ``path`` atomically: write ``path.tmp-<pid>``, fsync, ``os.replace``."""
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    tmp = f"{path}.tmp-{os.getpid()}"
    try:
        with open(tmp, "wb") as f:
            torch.save(obj, f)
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
    atomic_torch_save(dict(state, iteration=int(iteration)), path)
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


def load_checkpoint(path: str, map_location="cpu") -> dict:
    """Load a checkpoint written by :func:`save_checkpoint`; a damaged file raises ``RuntimeError``
    naming it."""
    if os.path.isdir(path):
        p = latest_checkpoint(path)
        if p is None:
            raise FileNotFoundError(f"no checkpoints (ckpt_*.pt) in {path}")
        path = p
    if not os.path.isfile(path):
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        return torch.load(path, map_location=map_location, weights_only=False)
    except Exception as e:  # noqa: BLE001
        raise RuntimeError(f"checkpoint {path} could not be read ({type(e).__name__}: {e})") from e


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
