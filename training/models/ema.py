"""EMA teacher (paper Eq. ema): theta_T <- alpha * theta_T + (1 - alpha) * theta."""

from __future__ import annotations

import copy

import torch
from torch import nn


def make_teacher(student: nn.Module) -> nn.Module:
    """A frozen copy of `student` (theta_T = theta at initialization), in eval mode."""
    teacher = copy.deepcopy(student)
    teacher.requires_grad_(False)
    return teacher.eval()


@torch.no_grad()
def ema_update_(teacher: nn.Module, student: nn.Module, decay: float) -> None:
    """In place, per parameter: t = decay * t + (1 - decay) * s; buffers are copied."""
    if not 0.0 <= decay <= 1.0:
        raise ValueError(f"decay={decay} must lie in [0, 1]")
    t_params, s_params = dict(teacher.named_parameters()), dict(student.named_parameters())
    if t_params.keys() != s_params.keys():
        raise ValueError("teacher and student have different parameters")
    for name, t in t_params.items():
        t.mul_(decay).add_(s_params[name].detach(), alpha=1.0 - decay)
    s_buffers = dict(student.named_buffers())
    for name, b in teacher.named_buffers():
        b.copy_(s_buffers[name])
