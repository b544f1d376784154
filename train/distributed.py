"""Data-parallel training on one host or several: torchrun's environment, DDP, and the launcher.

`torchrun --nproc_per_node=N -m sdt6d_warp.train --config FILE` (or `sdt6d train --gpus N`, which
starts exactly that) runs one process per GPU. `setup()` reads torchrun's RANK / WORLD_SIZE /
LOCAL_RANK, joins the process group (NCCL on CUDA, gloo on the CPU) and picks the process's
device. The Trainer then
  - wraps the network in DistributedDataParallel (gradient all-reduce only: sparse tensors
    differ in size per rank, so nothing else is exchanged inside a step; unused parameters, such
    as the pose head's during the RoI warm-up, are allowed);
  - gives rank r the scenes order[r::world_size] of each epoch's order (a DistributedSampler by
    hand, so the order stays the seeded one and resume stays exact); an epoch is one pass over
    the same scenes on any number of ranks (steps_per_rank);
  - decides together whether a step failed (first_failure: a non-finite loss on one rank stops
    every rank with that rank's message, instead of leaving the others in the all-reduce);
  - logs, draws the progress bar and writes checkpoints on rank 0 only, in the single-GPU format
    (the unwrapped module's state), so either kind of run resumes the other;
  - validates on a shard per rank and gathers the per-scene detections to rank 0, which scores
    them and broadcasts the figures.
NVLink multicast stays off (NCCL_NVLS_ENABLE=0 is set before the group starts).
"""
from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import dataclass

import torch
import torch.distributed as dist


@dataclass
class DistributedContext:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def from_environment() -> DistributedContext:
    """The context torchrun describes in the environment (a single process without it)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistributedContext()
    return DistributedContext(int(os.environ["RANK"]), world, int(os.environ.get("LOCAL_RANK", "0")))


def setup(device: str) -> tuple[DistributedContext, str]:
    """Join the process group when launched by torchrun; returns (context, this process's device)."""
    ctx = from_environment()
    if not ctx.enabled:
        return ctx, device
    os.environ.setdefault("NCCL_NVLS_ENABLE", "0")
    if device.startswith("cuda"):
        torch.cuda.set_device(ctx.local_rank)
        device = f"cuda:{ctx.local_rank}"
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.startswith("cuda") else "gloo")
    return ctx, device


def shard(order: list, ctx: DistributedContext) -> list:
    return order[ctx.rank::ctx.world_size] if ctx.enabled else order


def gather_to_main(obj, ctx: DistributedContext) -> list | None:
    """Every rank's `obj` on rank 0 (a list in rank order), None elsewhere."""
    if not ctx.enabled:
        return [obj]
    out = [None] * ctx.world_size if ctx.is_main else None
    dist.gather_object(obj, out, dst=0)
    return out


def broadcast_from_main(obj, ctx: DistributedContext):
    if not ctx.enabled:
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src=0)
    return box[0]


def first_failure(message: str | None, ctx: DistributedContext, device: torch.device) -> str | None:
    """The same answer on every rank: None when no rank failed, else the message of the lowest
    failing rank. Every rank must call it at the same point of every step: one all-reduced flag
    (a rank that stopped alone would leave the others waiting in the next collective until its
    timeout); the messages are gathered only when some rank failed."""
    if not ctx.enabled:
        return message
    flag = torch.tensor([0 if message is None else 1], dtype=torch.int32, device=device)
    dist.all_reduce(flag, op=dist.ReduceOp.MAX)
    if int(flag.item()) == 0:
        return None
    messages = [None] * ctx.world_size
    dist.all_gather_object(messages, message)
    return next((f"rank {r}: {m}" for r, m in enumerate(messages) if m is not None), None)


def steps_per_rank(scenes_per_epoch: int, batch_size: int, world_size: int) -> int:
    """Steps of one epoch on each rank: an epoch is one pass over `scenes_per_epoch` scenes on any
    number of ranks, so a config means the same data on 1 and N GPUs."""
    return max(scenes_per_epoch // (batch_size * world_size), 1)


def cleanup() -> None:
    if dist.is_initialized():
        dist.destroy_process_group()


def launch(gpus: int, argv: list[str]) -> int:
    """`sdt6d train --gpus N ...`: run torchrun with the same arguments (minus --gpus)."""
    cmd = [sys.executable, "-m", "torch.distributed.run", f"--nproc_per_node={gpus}", "-m", "sdt6d_warp.train", *argv]
    env = dict(os.environ, NCCL_NVLS_ENABLE="0")
    return subprocess.call(cmd, env=env)
