"""Multi-process training under `torchrun`: gloo on CPU, nccl on GPU.

Each rank collects its share of the rollouts; gradients are averaged with all-reduce before
every optimiser step, so all ranks hold identical weights. Episode outcomes are gathered so
that every rank applies the same updates to its copy of the failure pool.
"""

from __future__ import annotations

import atexit
import os
from dataclasses import dataclass

import torch
import torch.distributed as dist


@dataclass
class DistContext:
    rank: int = 0
    world_size: int = 1
    device: str = "cpu"  # this rank's torch device (cuda:LOCAL_RANK under torchrun on GPUs)

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    def all_reduce_grads(self, params) -> None:
        """Average the gradients over the ranks: one all-reduce of one flat buffer per dtype and
        device per optimizer step, as DDP's buckets do, instead of one per parameter tensor (a
        big backbone's LoRA has hundreds; each collective pays its latency). The values are the
        per-tensor sums, divided as before (`tests/rl/test_distributed.py`). On 2 CPU cores with
        `default`'s 32 tensors it made no measurable difference."""
        if not self.enabled:
            return
        buckets: dict[tuple, list[torch.Tensor]] = {}
        for p in params:
            if p.grad is not None:
                buckets.setdefault((p.grad.dtype, p.grad.device), []).append(p.grad)
        for grads in buckets.values():
            flat = torch.cat([g.reshape(-1) for g in grads])
            dist.all_reduce(flat, op=dist.ReduceOp.SUM)
            flat /= self.world_size
            for g, part in zip(grads, flat.split([g.numel() for g in grads]), strict=True):
                g.copy_(part.view_as(g))

    def gather(self, obj) -> list:
        """Every rank's object, in rank order (a one-element list without torchrun)."""
        if not self.enabled:
            return [obj]
        out: list = [None] * self.world_size
        dist.all_gather_object(out, obj)
        return out

    def barrier(self) -> None:
        if self.enabled:
            dist.barrier()


def init_distributed(device: str) -> DistContext:
    """Join the process group when launched by torchrun (WORLD_SIZE > 1), else a single rank.

    With `run.device=cuda` each rank takes the GPU of its LOCAL_RANK and nccl; on CPU, gloo.
    """
    from recoverfly.policy.device import check_device, is_cuda, process_group_backend, rank_device

    check_device(device)
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistContext(device=device)
    device = rank_device(device, int(os.environ.get("LOCAL_RANK", "0")))
    if is_cuda(device):
        torch.cuda.set_device(torch.device(device))
    if not dist.is_initialized():
        dist.init_process_group(backend=process_group_backend(device))
        atexit.register(leave_process_group)
    return DistContext(rank=dist.get_rank(), world_size=dist.get_world_size(), device=device)


def leave_process_group() -> None:
    """Destroy the process group at exit, while the interpreter is still whole. A rank that leaves
    it to the interpreter's teardown can abort there ("terminate called without an active
    exception": gloo's threads still hold tensors, pytorch/pytorch#179291); a 2-rank CI run
    once ended that way, with no Python error. A no-op once the group is gone."""
    if dist.is_initialized():
        dist.destroy_process_group()
