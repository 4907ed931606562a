"""Teacher updates: the plain EMA of the student's parameters, and the first stage's copy.

EYOC divides the whole state dict, BatchNorm statistics included, by (1 - decay^n); that over-scales the
early epochs. Here parameters follow the EMA and buffers (running means, variances, counters) are copied
from the student, which is what the EMA of a converged student's statistics would approach anyway.
"""

from __future__ import annotations

import torch
from torch import nn


@torch.no_grad()
def ema_update(teacher: nn.Module, student: nn.Module, decay: float) -> None:
    """teacher_param <- decay * teacher_param + (1 - decay) * student_param; buffers copied from the student."""
    if not 0.0 <= decay <= 1.0:
        raise ValueError(f"EMA decay must be in [0, 1], got {decay}")
    student_params = dict(student.named_parameters())
    for name, param in teacher.named_parameters():
        param.mul_(decay).add_(student_params[name].detach(), alpha=1.0 - decay)
    student_buffers = dict(student.named_buffers())
    for name, buffer in teacher.named_buffers():
        buffer.copy_(student_buffers[name])


@torch.no_grad()
def copy_into(teacher: nn.Module, student: nn.Module) -> None:
    """The first progressive stage: the teacher becomes the student."""
    teacher.load_state_dict(student.state_dict())


@torch.no_grad()
def parameter_distance(a: nn.Module, b: nn.Module) -> float:
    """The L2 distance between two models' parameters (same architecture), over all parameters at once."""
    b_params = dict(b.named_parameters())
    total = sum(float(((p - b_params[name]) ** 2).sum()) for name, p in a.named_parameters())
    return total**0.5
