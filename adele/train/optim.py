"""The optimiser of a run (ADELE App. A): AdamW parameter groups, the learning-rate schedule and the
gradient guards of a step (finite check, mesh-vertex gradient clipping).
"""

from __future__ import annotations

from typing import Optional

import torch

from adele.config import Config


def build_optimizer(cfg: Config, fields, grid, fused: Optional[bool] = None) -> torch.optim.Optimizer:
    """AdamW, betas ``train.betas`` (0.9, 0.99), eps 1e-15, over ``fields``
    (:class:`adele.model.assembly.AdeleFields`) and ``grid`` (:class:`adele.model.tetgrid.TetGrid`): grid
    positions lr ``grid.lr`` (1e-4, no decay), networks lr ``train.lr`` (1e-2) with ``train.weight_decay``,
    the two scalars without decay; the environment model (``train.lr_background``) and the per-image
    embeddings (``train.lr_embedding``, no decay) in groups of their own when present. Every group keeps
    its ``base_lr`` (scaled by :func:`set_lr`). ``fused``: torch's fused AdamW kernels (None: on CUDA)."""
    t = cfg.train
    net_params = list(fields.sdf_net.parameters()) + list(fields.color_net.parameters())
    groups = [
        {"params": [grid.points], "lr": cfg.grid.lr, "weight_decay": 0.0, "name": "tet_points"},
        {"params": net_params, "lr": t.lr, "weight_decay": t.weight_decay, "name": "networks"},
        {"params": list(fields.variance.parameters()), "lr": t.lr_inv_variance or t.lr, "weight_decay": 0.0,
         "name": "inv_variance"},
        {"params": list(fields.offset_sigma.parameters()), "lr": t.lr_offset_sigma or t.lr, "weight_decay": 0.0,
         "name": "offset_sigma"},
    ]
    if fields.env is not None:  # large scenes (paper App. B: lr 0.05)
        groups.append({"params": list(fields.env.parameters()), "lr": t.lr_background or t.lr,
                       "weight_decay": t.weight_decay, "name": "background"})
    if fields.embeddings is not None:
        groups.append({"params": list(fields.embeddings.parameters()), "lr": t.lr_embedding or t.lr,
                       "weight_decay": 0.0, "name": "embeddings"})
    for grp in groups:
        grp["base_lr"] = grp["lr"]
    # on CUDA one fused kernel per parameter group instead of torch's foreach ops (~10 passes over every
    # parameter and its moments per step; the hash table alone is 16.8M floats at the paper's size)
    if fused is None:
        fused = all(p.is_cuda for grp in groups for p in grp["params"])
    return torch.optim.AdamW(groups, betas=tuple(t.betas), eps=1e-15, fused=True if fused else None)


def lr_factor(cfg: Config, it: int) -> float:
    """Multiplier of every base learning rate at iteration ``it``: linear warm-up from
    ``train.lr_warmup_start`` to 1 over ``train.lr_warmup`` iterations, then exponential decay
    reaching ``train.lr_final_factor`` at the last iteration (instant-nsr-pl's schedule)."""
    t = cfg.train
    w = int(t.lr_warmup)
    if w > 0 and it < w:
        return float(t.lr_warmup_start + (1.0 - t.lr_warmup_start) * it / w)
    if t.lr_final_factor != 1.0 and t.iterations > w:
        a = min(max((it - w) / float(t.iterations - w), 0.0), 1.0)
        return float(t.lr_final_factor ** a)
    return 1.0


def set_lr(optimizer: torch.optim.Optimizer, factor: float) -> None:
    """Every group's ``lr`` = its ``base_lr`` x ``factor``."""
    for grp in optimizer.param_groups:
        grp["lr"] = grp["base_lr"] * factor


def optimized_params(optimizer: torch.optim.Optimizer) -> list:
    """Every parameter of ``optimizer``, group after group."""
    return [p for grp in optimizer.param_groups for p in grp["params"]]


def grads_finite(optimizer: torch.optim.Optimizer, device) -> torch.Tensor:
    """bool 0-d tensor on ``device`` (no host read): every gradient of ``optimizer``'s parameters is finite."""
    gs = [p.grad for p in optimized_params(optimizer) if p.grad is not None]
    if not gs:
        return torch.ones((), dtype=torch.bool, device=device)
    norms = torch._foreach_norm(gs)
    return torch.isfinite(torch.stack(norms)).all()


def clip_vertex_grads(g: torch.Tensor, factor: float) -> torch.Tensor:
    """Scale rows of the mesh-vertex gradient [K,3] whose norm exceeds ``factor`` x the median of the
    nonzero row norms down to that bound (a guard against isolated spikes from near-degenerate
    marching-tets triangles; typical steps have max/median ~1e2, q99/median ~30)."""
    if g.shape[0] == 0:
        return g
    n = g.norm(dim=1)
    # the median of the nonzero norms without compacting them (a host sync): sorted ascending, the c
    # nonzero norms are the last c entries, and torch.median's lower middle of those is entry K - c + (c-1)//2.
    # NaN rows count as zero here (as n > 0 is False for them); a NaN gradient stops the step later anyway
    n0 = torch.nan_to_num(n, nan=0.0)
    c = (n0 > 0).sum()
    k = n0.numel() - c + torch.div(c - 1, 2, rounding_mode="floor")
    med = torch.sort(n0).values.gather(0, k.clamp(0, max(n0.numel() - 1, 0)).reshape(1)).reshape(())
    thr = factor * med
    # no nonzero row (c = 0): thr = 0, and every row is zero, so g comes back unchanged
    return g * (thr / n.clamp_min(1e-30)).clamp(max=1.0)[:, None]
