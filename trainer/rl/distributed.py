"""Training on several GPUs (or CPU processes): one process per device, started by ``torchrun``.

``torchrun --nproc-per-node K`` starts K processes and gives each ``WORLD_SIZE``, ``RANK`` and
``LOCAL_RANK`` (rsl-rl reads the same variables). Each process (rank):

- steps its own ``env.num_envs`` envs on ``cuda:LOCAL_RANK`` (or the CPU), seeded with
  ``seed + RANK``; one PPO iteration then learns from ``K x num_envs x num_steps_per_env`` samples;
- runs rsl-rl's PPO with its multi-GPU support: parameters broadcast from rank 0 at the start,
  gradients, observation-normalizer statistics and the adaptive-LR KL averaged over ranks;
- keeps the AdpS weights identical to every other rank's: the per-step increments of all ranks'
  finished episodes are summed (``all_reduce``) before the clip (paper Algorithm 1), so the weights
  are those of one sampler that saw every rank's episodes;
- writes nothing but from rank 0 (checkpoints, config.yaml, TensorBoard, console).

The process group uses NCCL on CUDA and gloo on the CPU (the CPU path is what the tests run).
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass

import torch
import torch.distributed as dist


@dataclass(frozen=True)
class Rank:
    """This process's place among the ``world_size`` processes of a run."""

    world_size: int = 1
    rank: int = 0
    local_rank: int = 0

    @property
    def is_distributed(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def current_rank() -> Rank:
    """The rank torchrun (or any launcher setting the same variables) gave this process."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = Rank(world, int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0")))
    if world < 1 or not 0 <= rank.rank < world or not 0 <= rank.local_rank < world:
        raise ValueError(
            f"inconsistent WORLD_SIZE={world}, RANK={rank.rank}, LOCAL_RANK={rank.local_rank}"
        )
    return rank


def rank_device(device: str, rank: Rank) -> str:
    """The device of this rank: ``cuda`` becomes ``cuda:LOCAL_RANK`` in a distributed run."""
    if rank.is_distributed and device == "cuda":
        return f"cuda:{rank.local_rank}"
    if rank.is_distributed and device.startswith("cuda:") and device != f"cuda:{rank.local_rank}":
        raise ValueError(
            f"device {device} on local rank {rank.local_rank}: pass --device cuda, each rank "
            "then uses cuda:LOCAL_RANK"
        )
    return device


def init(device: str, rank: Rank | None = None) -> Rank:
    """Join the run's process group (NCCL on CUDA, gloo on the CPU) unless there is only one
    process; silence the trainer's log (``stubborn.trainer``) on every rank but 0. Idempotent."""
    rank = rank or current_rank()
    if not rank.is_distributed:
        return rank
    if torch.device(device).type == "cuda":
        torch.cuda.set_device(torch.device(device))
    if not dist.is_initialized():
        backend = "nccl" if torch.device(device).type == "cuda" else "gloo"
        dist.init_process_group(backend=backend, rank=rank.rank, world_size=rank.world_size)
    logging.getLogger("stubborn.trainer").disabled = not rank.is_main
    return rank


def configure_runner(runner, rank: Rank | None = None) -> None:
    """What rsl-rl's ``OnPolicyRunner._configure_multi_gpu`` sets, for a process group that
    :func:`init` created (rsl-rl's own insists on NCCL and would initialize the group twice)."""
    rank = rank or current_rank()
    runner.gpu_world_size = rank.world_size
    runner.is_distributed = rank.is_distributed
    runner.gpu_local_rank = rank.local_rank
    runner.gpu_global_rank = rank.rank
    runner.cfg["multi_gpu"] = (
        None
        if not rank.is_distributed
        else {
            "global_rank": rank.rank,
            "local_rank": rank.local_rank,
            "world_size": rank.world_size,
        }
    )


def sync_start(runner, seed: int, rank: Rank | None = None) -> None:
    """Before the first iteration: every rank takes rank 0's network parameters and AdpS weights,
    and ranks > 0 draw env randomness of their own (a resumed checkpoint restored rank 0's)."""
    rank = rank or current_rank()
    if not rank.is_distributed:
        return
    runner.alg.broadcast_parameters()
    sampler = runner.env.sampler
    dist.broadcast(sampler.weights, src=0)
    sampler.invalidate()
    sampler.reduce = all_reduce_sum
    if not rank.is_main:
        it = int(runner.current_learning_iteration)
        runner.env.gen.manual_seed(seed + 7919 * rank.rank + 104729 * it)


def all_reduce_sum(tensor: torch.Tensor) -> torch.Tensor:
    """Sum ``tensor`` over all ranks, in place (gloo needs CPU tensors: copied there and back)."""
    if tensor.device.type == "cpu" or dist.get_backend() != "gloo":
        dist.all_reduce(tensor, op=dist.ReduceOp.SUM)
        return tensor
    host = tensor.cpu()
    dist.all_reduce(host, op=dist.ReduceOp.SUM)
    tensor.copy_(host)
    return tensor


def agree(flag: bool, rank: Rank | None = None) -> bool:
    """True on every rank when ``flag`` is True on any (e.g. rank 0's time budget is spent), so
    that all ranks leave the training loop at the same iteration."""
    rank = rank or current_rank()
    if not rank.is_distributed:
        return flag
    t = torch.tensor([float(flag)])
    if dist.get_backend() == "nccl":
        t = t.cuda()
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return bool(t.item() > 0)


def shutdown() -> None:
    if dist.is_initialized():
        dist.destroy_process_group()
