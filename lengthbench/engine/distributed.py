"""Several processes under ``torchrun``: joining the group and keeping the replicas equal.

Methods often call a backbone's ``encode``/``decode`` several times per step (several lengths, a
teacher, a projection head), which ``DistributedDataParallel``'s one-forward hooks do not fit.
The trainer therefore keeps one replica per process and averages gradients itself with one
coalesced ``all_reduce`` after each backward (the same arithmetic as DDP, without overlap);
buffers (BatchNorm running statistics) are averaged at the end of every epoch. Outside
``torch.distributed`` (or with one process) every operation here is a no-op.
"""

from __future__ import annotations

import os
from typing import Any, Iterable, Mapping, Sequence

import torch
from torch import nn

__all__ = ["dist_info", "init_distributed_from_env", "ReplicaSync", "broadcast_from_rank0", "gather_to_rank0",
           "barrier", "shutdown"]


def dist_info() -> tuple[int, int]:
    """(rank, world_size); (0, 1) outside ``torch.distributed``."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def init_distributed_from_env(device: torch.device) -> bool:
    """Join the process group that ``torchrun`` describes (gloo on CPU, nccl on GPU)."""
    import torch.distributed as dist

    if int(os.environ.get("WORLD_SIZE", "1")) <= 1 or (dist.is_available() and dist.is_initialized()):
        return dist.is_available() and dist.is_initialized()
    backend = "nccl" if device.type == "cuda" else "gloo"
    if device.type == "cuda":
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
    dist.init_process_group(backend=backend)
    return True


def broadcast_from_rank0(value: Any) -> Any:
    """Rank 0's ``value`` on every rank (a collective: every rank calls it); ``value`` itself when
    not distributed."""
    if dist_info()[1] == 1:
        return value
    box = [value]
    torch.distributed.broadcast_object_list(box, src=0)
    return box[0]


def gather_to_rank0(value: Any) -> list:
    """Every rank's ``value``, in rank order, on rank 0 (other ranks get ``[]``); ``[value]`` when
    not distributed. A collective: every rank calls it."""
    rank, world = dist_info()
    if world == 1:
        return [value]
    gathered: list = [None] * world if rank == 0 else None
    torch.distributed.gather_object(value, gathered, dst=0)
    return gathered if rank == 0 else []


def barrier() -> None:
    """Wait until every rank gets here (nothing when not distributed)."""
    if dist_info()[1] > 1:
        torch.distributed.barrier()


def shutdown() -> None:
    """Leave the process group together: every rank waits for the others, then destroys it (a
    rank that exits while another still holds a connection can abort it)."""
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        torch.distributed.barrier()
        torch.distributed.destroy_process_group()


class ReplicaSync:
    """Keeps the replicas of ``world`` processes equal (inactive with one process).

    Args:
        active: whether a process group of several processes is joined.
        world: the number of processes.
    """

    def __init__(self, active: bool, world: int) -> None:
        self.active = active and world > 1
        self.world = world

    def broadcast_parameters(self, modules: Iterable[nn.Module]) -> None:
        """Rank 0's parameters and buffers to every rank (a fresh start)."""
        if not self.active:
            return
        import torch.distributed as dist

        for module in modules:
            for tensor in list(module.parameters()) + list(module.buffers()):
                dist.broadcast(tensor.data, src=0)

    def average_gradients(self, params: Sequence[nn.Parameter]) -> None:
        """Mean of every gradient over the ranks, in one coalesced ``all_reduce``."""
        if not self.active:
            return
        import torch.distributed as dist

        for param in params:  # every rank sends every gradient: which ones a loss reached may differ by rank
            if param.grad is None:
                param.grad = torch.zeros_like(param)
        grads = [p.grad for p in params]
        if not grads:
            return
        flat = torch.cat([g.reshape(-1) for g in grads])
        dist.all_reduce(flat)
        flat /= self.world
        offset = 0
        for grad in grads:
            count = grad.numel()
            grad.copy_(flat[offset:offset + count].view_as(grad))
            offset += count

    def average_buffers(self, modules: Mapping[str, nn.Module]) -> None:
        """Floating buffers averaged over the ranks, the others (counters) taken from rank 0."""
        if not self.active:
            return
        import torch.distributed as dist

        for module in modules.values():
            for buffer in module.buffers():
                if buffer.dtype.is_floating_point:
                    dist.all_reduce(buffer.data)
                    buffer.data /= self.world
                else:
                    dist.broadcast(buffer.data, src=0)
