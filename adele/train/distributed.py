"""Data-parallel training through ``torch.distributed`` (NCCL on GPUs, gloo on CPU).

Launch::

    torchrun --nproc_per_node N -m adele.train.cli --config configs/dtu.yaml --device cuda --out runs/x
    adele-train --nproc N ...        # same thing: re-executes itself under torchrun

Scheme (every rank holds the full model, grid and optimiser):

- All ranks draw the same views (same seed); rank r renders its disjoint share ``views[r::world]`` of every
  micro-batch, and a disjoint share of the volumetric rays.
- After backward, the gradients of every optimised tensor are averaged over ranks (one flat
  ``all_reduce``), so each rank takes the identical AdamW step. With equal shares this equals one rank
  rendering the whole batch (each rank's losses are means over its share).
- Grid events (Delaunay rebuild, densify, prune) run on rank 0 only; the vertex-visibility marks used by
  pruning are OR-reduced first. Rank 0 then broadcasts the new grid (points, tets, EMA, counters) and the
  optimiser state, so all ranks stay bit-identical.
- Only rank 0 writes the run directory (checkpoints, previews, mesh, metrics).

NCCL's NVLink multicast (NVLS) is switched off by default (``NCCL_NVLS_ENABLE=0``) as the lent machines
require; set the variable yourself to override.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist

from adele.train import tensorfile


@dataclass(frozen=True)
class DistContext:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


SINGLE = DistContext()


def env_world_size() -> int:
    return int(os.environ.get("WORLD_SIZE", "1"))


def init_from_env(device_spec: str) -> tuple[DistContext, str]:
    """Initialise the process group from torchrun's environment (RANK, WORLD_SIZE, LOCAL_RANK, MASTER_*).

    Returns the context and the device string this rank must use (``cuda:<local_rank>`` for CUDA)."""
    world = env_world_size()
    if world <= 1:
        return SINGLE, device_spec
    rank, local = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    cuda = str(device_spec).startswith("cuda")
    if cuda:
        os.environ.setdefault("NCCL_NVLS_ENABLE", "0")
        torch.cuda.set_device(local)
        device_spec = f"cuda:{local}"
    if not dist.is_initialized():
        dist.init_process_group("nccl" if cuda else "gloo")
    return DistContext(rank, world, local), device_spec


def shard(items: list, ctx: DistContext) -> list:
    """This rank's disjoint share of ``items`` (every world-th item, starting at the rank). Requires ``len(items) % world == 0`` so every
    rank's loss is a mean over the same number of views (the average of the means is then the global mean)."""
    if not ctx.enabled:
        return list(items)
    if len(items) % ctx.world_size:
        raise ValueError(f"distributed training: {len(items)} views per micro-batch cannot be split evenly over "
                         f"{ctx.world_size} ranks (set train.batch_images to a multiple of the process count)")
    return list(items[ctx.rank::ctx.world_size])


def average_gradients(params, ctx: DistContext) -> None:
    """Average ``.grad`` of ``params`` over ranks with one flat all_reduce (missing grads count as 0)."""
    if not ctx.enabled:
        return
    params = [p for p in params if p.requires_grad]
    if not params:
        return
    for p in params:
        if p.grad is None:
            p.grad = torch.zeros_like(p)
    flat = torch.cat([p.grad.reshape(-1) for p in params])
    dist.all_reduce(flat, op=dist.ReduceOp.SUM)
    flat /= ctx.world_size
    off = 0
    for p in params:
        n = p.numel()
        p.grad.copy_(flat[off:off + n].view_as(p.grad))
        off += n


def or_reduce_(mask: torch.Tensor, ctx: DistContext) -> torch.Tensor:
    """In-place logical OR of a bool tensor over ranks."""
    if ctx.enabled:
        m = mask.to(torch.uint8)
        dist.all_reduce(m, op=dist.ReduceOp.MAX)
        mask.copy_(m.bool())
    return mask


def broadcast_object(obj, ctx: DistContext, src: int = 0):
    """Broadcast tensors and plain data (:mod:`adele.train.tensorfile`; tensors arrive on the CPU) from
    ``src``; returns the object on every rank."""
    if not ctx.enabled:
        return obj
    if ctx.rank == src:
        data = torch.frombuffer(bytearray(tensorfile.to_bytes(obj)), dtype=torch.uint8)
        size = torch.tensor([data.numel()], dtype=torch.int64)
    else:
        size = torch.zeros(1, dtype=torch.int64)
    backend_dev = "cuda" if dist.get_backend() == "nccl" else "cpu"
    size = size.to(backend_dev)
    dist.broadcast(size, src)
    if ctx.rank != src:
        data = torch.empty(int(size.item()), dtype=torch.uint8)
    data = data.to(backend_dev)
    dist.broadcast(data, src)
    if ctx.rank == src:
        return obj
    return tensorfile.from_bytes(data.cpu().numpy().tobytes(), map_location="cpu")


def barrier(ctx: DistContext) -> None:
    if ctx.enabled:
        dist.barrier()


def share_setup_status(ctx: DistContext, code: int | None = None) -> int:
    """Rank 0 tells the other ranks how its setup ended: 0 = train, anything else = the exit code they
    should leave with (bad input, --prepare-only). Rank 0 passes ``code``; the others pass nothing and get
    it back. Replaces a plain barrier so that a rejected input never leaves ranks waiting for a run that
    will not start. Single process: returns ``code`` (0 if None)."""
    if not ctx.enabled:
        return int(code or 0)
    box = [int(code) if ctx.is_main else None]
    dist.broadcast_object_list(box, src=0)
    return int(box[0])


def shutdown(ctx: DistContext) -> None:
    if ctx.enabled and dist.is_initialized():
        dist.destroy_process_group()


def shard_rays(batch: dict, ctx: DistContext) -> dict:
    """This rank's disjoint share of a ray batch drawn identically on every rank (dict of [R,...] tensors)."""
    if not ctx.enabled:
        return batch
    return {k: v[ctx.rank::ctx.world_size].contiguous() for k, v in batch.items()}
