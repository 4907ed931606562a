"""Row gathers whose gradient is the same on any number of CPU threads.

``x[index]`` backpropagates through an accumulating ``index_put_``, which on more than one CPU thread sums the
gradients of a repeated row in a varying order: the same step gave different gradients run to run at 2 threads,
and SATR's stop rule then different EM iterations. ``index_select`` backpropagates through ``index_add_``, which
sums them in index order, and is faster (about 3x on 41k rows of 32 channels).
"""

from __future__ import annotations

import torch


def take_rows(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``x[index]`` for x (N, ...) and an int64 index of any shape: (*index.shape, ...)."""
    return x.index_select(0, index.reshape(-1)).view(*index.shape, *x.shape[1:])
