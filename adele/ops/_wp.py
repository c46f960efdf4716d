"""The Warp handle and the tensor checks shared by every op in :mod:`adele.ops`.

- ``wp``: the initialised ``warp`` module (one ``wp.init``, :func:`adele.device.init_warp`).
- :func:`check` validates a tensor argument and raises ``ValueError``/``TypeError`` naming it.
- :func:`to_wp` views a contiguous torch tensor as a Warp array without a copy (for Warp's own utilities
  and tests; the ops launch through :mod:`adele.ops._launch`).
- :func:`wp_device` is the Warp name of a tensor's device.

Conventions: see docs/conventions.md.
"""

from __future__ import annotations

import torch

from ..device import init_warp

wp = init_warp()


def wp_module():
    return wp


def wp_device(t: torch.Tensor) -> str:
    return "cpu" if t.device.type == "cpu" else f"cuda:{t.device.index or 0}"


def check(name: str, t, dtype=None, ndim=None, shape=None, device=None, contiguous=True) -> torch.Tensor:
    """Validate tensor ``name``. ``shape`` may contain ``None`` wildcards. Returns ``t``."""
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(t).__name__}")
    if dtype is not None:
        dtypes = dtype if isinstance(dtype, (tuple, list)) else (dtype,)
        if t.dtype not in dtypes:
            raise TypeError(f"{name}: expected dtype {' or '.join(str(d) for d in dtypes)}, got {t.dtype}")
    if ndim is not None:
        ndims = ndim if isinstance(ndim, (tuple, list)) else (ndim,)
        if t.dim() not in ndims:
            raise ValueError(f"{name}: expected {' or '.join(map(str, ndims))} dimensions, got shape {tuple(t.shape)}")
    if shape is not None:
        if t.dim() != len(shape) or any(s is not None and s != d for s, d in zip(shape, t.shape)):
            want = "[" + ",".join("*" if s is None else str(s) for s in shape) + "]"
            raise ValueError(f"{name}: expected shape {want}, got {list(t.shape)}")
    if device is not None and t.device != torch.device(device):
        raise ValueError(f"{name}: expected a tensor on {device}, got one on {t.device}")
    if contiguous and not t.is_contiguous():
        raise ValueError(f"{name}: tensor must be contiguous (call .contiguous())")
    return t


def to_wp(t: torch.Tensor, dtype=None, requires_grad: bool = False):
    """Zero-copy Warp view of contiguous tensor ``t`` (optionally reinterpreted as ``dtype``, e.g.
    ``wp.vec3`` for a [N,3] float32 tensor). ``requires_grad`` allocates a Warp-owned gradient."""
    a = wp.from_torch(t.detach(), dtype=dtype, requires_grad=False)
    if requires_grad:
        a.requires_grad = True  # Warp-owned zeroed grad buffer (never an alias of a torch .grad)
    return a
