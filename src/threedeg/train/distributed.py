"""The processes of a training under torchrun (docs/design.md, "Distributed training"): which one this is, the
process group (NCCL on CUDA, gloo on CPU), a barrier and a sum over all processes. Outside torchrun there is
one process and every call here is a no-op.
"""

from __future__ import annotations

import os
from datetime import timedelta

import torch

# Rank 0 alone cuts the images of a new image cache while the others wait at a barrier; for many worlds that
# takes longer than the process group's default timeout (30 min).
BARRIER_TIMEOUT = timedelta(hours=4)


def world_size() -> int:
    return int(os.environ.get("WORLD_SIZE", "1"))


def rank() -> int:
    return int(os.environ.get("RANK", "0"))


def local_rank() -> int:
    return int(os.environ.get("LOCAL_RANK", "0"))


def is_distributed() -> bool:
    return world_size() > 1


def start(dev: torch.device) -> bool:
    """Join the process group once; on CUDA this process uses the GPU of its local rank. True when this call
    joined it (its caller then leaves it, `finish`), False outside torchrun or when already joined."""
    import torch.distributed as dist

    if not is_distributed() or dist.is_initialized():
        return False
    if dev.type == "cuda":
        torch.cuda.set_device(dev)
    dist.init_process_group("nccl" if dev.type == "cuda" else "gloo", timeout=BARRIER_TIMEOUT)
    return True


def barrier() -> None:
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        if dist.get_backend() == "nccl":
            dist.barrier(device_ids=[torch.cuda.current_device()])
        else:
            dist.barrier()


def sum_over_processes(values: list[float], dev: torch.device) -> list[float]:
    """Each value summed over all processes (the values themselves in one process)."""
    import torch.distributed as dist

    if not (dist.is_available() and dist.is_initialized()):
        return list(values)
    t = torch.tensor(values, dtype=torch.float64, device=dev)
    dist.all_reduce(t)
    return t.cpu().tolist()


def finish() -> None:
    """Leave the process group (all processes, after the last barrier)."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()
