"""torchrun (DDP) support: read ``WORLD_SIZE`` / ``RANK`` / ``LOCAL_RANK``, init, tear down.

Launch multi-GPU or multi-node runs with ``torchrun --nproc_per_node N "$(which anchortools)"
train ...``; a plain ``anchortools train`` is one process.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist

__all__ = ["DistInfo", "barrier", "cleanup", "setup"]


@dataclass(frozen=True)
class DistInfo:
    """World size, global rank and local rank of this process; ``enabled`` under torchrun."""

    world_size: int = 1
    rank: int = 0
    local_rank: int = 0
    enabled: bool = False

    @property
    def is_main(self) -> bool:
        """Only rank 0 writes files and shows progress."""
        return self.rank == 0


def setup(device: str) -> tuple[DistInfo, torch.device]:
    """Initialise the process group when ``WORLD_SIZE > 1`` (nccl on CUDA, gloo on CPU).

    Returns the process's :class:`DistInfo` and its device (``cuda:LOCAL_RANK`` on CUDA).
    """
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if device == "cuda":
        if not torch.cuda.is_available():
            raise RuntimeError("--device cuda but torch sees no CUDA device")
        dev = torch.device("cuda", local)
        torch.cuda.set_device(dev)
    else:
        dev = torch.device("cpu")
    if world <= 1:
        return DistInfo(), dev
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device == "cuda" else "gloo")
    return DistInfo(world, rank, local, True), dev


def barrier(info: DistInfo) -> None:
    """Wait for every rank (no-op in one process)."""
    if info.enabled and dist.is_initialized():
        dist.barrier()


def cleanup(info: DistInfo) -> None:
    """Destroy the process group this module created."""
    if info.enabled and dist.is_initialized():
        dist.destroy_process_group()
