"""One process's share of a global training batch (data-parallel training).

With W processes each holds ``B / W`` of the global batch of ``B`` samples. Two things make the
average of the processes' gradients (what DDP applies) differ from the one-process gradient of
the global batch, and :class:`BatchShard` removes both when a loss takes it:

- *batch-level statistics*: a loss term computed from the whole batch (a mean over the valid
  samples, the entropy of the batch-mean ``p(z|x)``) is computed per process from its own
  share. ``all_sum`` sums such statistics over the processes (no gradient flows through it), so
  the loss can use the global values and give each process the part of the global gradient that
  belongs to its own samples (see :meth:`models.trajectron.Trajectron.loss`);
- *training noise* (history noise, dropout, feedback draws): each process draws from its own
  RNG. With a ``generator`` (seeded identically in every process, e.g. by the seed and the
  optimiser step) every draw is made for the whole global batch and each process keeps its own
  rows, so sample ``i`` of the global batch gets the same noise whatever the number of processes.

The process's rows of the global batch are ``rank, rank + W, rank + 2W, ...`` (the order of
:class:`mpf_train.data.datamodule.EpochSampler`: local row ``j`` is global row ``j * W + rank``),
and every process's batch has the same shape (the store's fixed neighbour and lane slots).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional, Sequence

import torch
from torch import Tensor


@dataclass(frozen=True)
class BatchShard:
    """Process ``rank`` of ``world_size``'s share of a global batch.

    Attributes:
        rank: this process's index in ``[0, world_size)``.
        world_size: the number of processes W sharing the global batch.
        all_sum: sums a tensor over the processes (every process gets the sum; called by every
            process with the same shape, outside autograd); ``None``: one process (identity).
        generator: draws the training noise for the whole global batch (every process must hold
            a generator in the same state); ``None``: the process's global RNG draws only its
            own rows, as without a shard.
    """

    rank: int = 0
    world_size: int = 1
    all_sum: Optional[Callable[[Tensor], Tensor]] = None
    generator: Optional[torch.Generator] = None

    def __post_init__(self) -> None:
        if self.world_size < 1 or not 0 <= self.rank < self.world_size:
            raise ValueError(f"BatchShard: rank {self.rank} is not in [0, world_size={self.world_size})")
        if self.world_size > 1 and self.all_sum is None:
            raise ValueError("BatchShard: several processes need all_sum (the batch statistics are summed over them)")

    @property
    def distributed(self) -> bool:
        """Whether the batch statistics are shared with other processes."""
        return self.world_size > 1

    def sum(self, t: Tensor) -> Tensor:
        """``t`` (detached) summed over the processes."""
        t = t.detach()
        return self.all_sum(t.clone()) if self.distributed else t

    def _rows(self, full: Tensor) -> Tensor:
        return full[self.rank :: self.world_size] if self.distributed else full

    def randn(self, shape: Sequence[int], like: Tensor) -> Tensor:
        """Standard normal draws of this process's rows ``shape`` (``shape[0]`` local rows),
        dtype and device of ``like``."""
        shape = tuple(int(s) for s in shape)
        if self.generator is None:
            return torch.randn(shape, dtype=like.dtype, device=like.device)
        full = torch.randn((shape[0] * self.world_size, *shape[1:]), generator=self.generator, dtype=like.dtype, device=like.device)
        return self._rows(full)

    def dropout(self, x: Tensor, p: float) -> Tensor:
        """Inverted dropout of ``x [b, ...]`` with probability ``p`` (training)."""
        if p <= 0.0:
            return x
        if self.generator is None:
            return torch.nn.functional.dropout(x, p, training=True)
        shape = (x.shape[0] * self.world_size, *x.shape[1:])
        keep = self._rows(torch.rand(shape, generator=self.generator, dtype=x.dtype, device=x.device) >= p)
        return x * keep.to(x.dtype) / (1.0 - p)


__all__ = ["BatchShard"]
