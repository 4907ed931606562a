"""The collectives of data-parallel student training (torch.distributed; gloo on the CPU, NCCL on CUDA).

One all-reduce per optimiser step carries every rank's gradients, which parameters have one, and the step's
pair count and loss sums: each rank back-propagates the sum of its pairs' losses, the reduced gradient is divided
by the pairs of all ranks, so N ranks with b pairs each step as one process with the N * b pairs would.
"""

from __future__ import annotations

from collections.abc import Sequence
from datetime import timedelta

import torch
import torch.distributed as dist
from torch import nn


def backend_of(device: str, own_gpu: bool = True) -> str:
    """NCCL for CUDA ranks with a GPU each, gloo otherwise (NCCL refuses two ranks on one GPU)."""
    return "nccl" if device.startswith("cuda") and own_gpu else "gloo"


def init_group(
    init_method: str, rank: int, world_size: int, device: str, own_gpu: bool = True, timeout_s: float = 600.0
) -> None:
    """Join the process group at ``init_method`` (``tcp://host:port``) as ``rank`` of ``world_size``."""
    if device.startswith("cuda"):
        torch.cuda.set_device(torch.device(device))  # NCCL's object collectives use the current device
    dist.init_process_group(
        backend_of(device, own_gpu), init_method=init_method, rank=rank, world_size=world_size,
        timeout=timedelta(seconds=timeout_s),
    )  # fmt: skip


def leave_group() -> None:
    """Leave the process group before the process ends: a gloo group still alive at exit aborts the process
    (``terminate called without an active exception``, exit code -6) after its work is done."""
    if dist.is_initialized():
        dist.destroy_process_group()


def collective_device(device: torch.device) -> torch.device:
    """Where the group's tensors travel: the GPU under NCCL, the CPU under gloo."""
    return device if dist.get_backend() == "nccl" else torch.device("cpu")


def any_active(active: bool, device: torch.device) -> bool:
    """Whether any rank still has a batch this step (ranks' shards differ in length)."""
    flag = torch.tensor([1.0 if active else 0.0], device=device)
    dist.all_reduce(flag)
    return bool(flag.item() > 0)


def reduce_step(params: Sequence[nn.Parameter], sums: Sequence[float], device: torch.device) -> list[float]:
    """Sum the ranks' gradients (in place) and ``sums`` (pairs, loss sums); a parameter that no rank has a
    gradient for keeps none (the optimiser skips it, as one process would)."""
    flat = [p.grad.reshape(-1).to(device) if p.grad is not None else torch.zeros(p.numel(), device=device)
            for p in params]  # fmt: skip
    present = [1.0 if p.grad is not None else 0.0 for p in params]
    buffer = torch.cat([*flat, torch.tensor([*present, *sums], dtype=flat[0].dtype, device=device)])
    dist.all_reduce(buffer)
    offset = 0
    for p in params:
        n = p.numel()
        p.grad = buffer[offset : offset + n].view_as(p).to(p.device, copy=True)
        offset += n
    tail = buffer[offset:].tolist()
    for p, count in zip(params, tail[: len(params)], strict=True):
        if count == 0:
            p.grad = None
    return tail[len(params) :]


def average_buffers(module: nn.Module, world_size: int) -> None:
    """BatchNorm's running statistics: the mean over the ranks (each saw only its shard)."""
    for buffer in module.buffers():
        if buffer.is_floating_point():
            travelling = buffer.to(collective_device(buffer.device))
            dist.all_reduce(travelling)
            buffer.copy_(travelling / world_size)
