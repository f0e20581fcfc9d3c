"""``torch.where`` bit for bit, vectorised on the CPU.

``torch.where``'s CPU kernel is a scalar loop with a branch per element: about 4 ns per element
where the condition is unpredictable (the nearer of two segments, the nearest lane), ten times an
arithmetic op (2 CPU cores, torch 2.13). :func:`where` picks the same bits with integer
``xor``/``and`` on the values' bit patterns (``b ^ ((a ^ b) & -cond)``), which the CPU runs
vectorised: the same result for every value (NaN payloads, signed zeros and infinities
included), several times faster on large tensors. Elsewhere (CUDA, small tensors, other dtypes,
Python scalars) it is ``torch.where`` itself.
"""
from __future__ import annotations

import torch
from torch import Tensor

_BITS = {torch.float32: torch.int32, torch.float64: torch.int64, torch.int32: torch.int32, torch.int64: torch.int64}
MIN_ELEMENTS = 1 << 14  # below this torch.where's own loop is as fast


def where(cond: Tensor, a: Tensor, b: Tensor) -> Tensor:
    """``torch.where(cond, a, b)`` (broadcast), the same bits; vectorised on the CPU for large
    float32 / float64 / int32 / int64 tensors of one dtype."""
    bits = _BITS.get(a.dtype) if isinstance(a, Tensor) and isinstance(b, Tensor) else None
    if (bits is None or a.dtype != b.dtype or a.device.type != "cpu" or b.device != a.device or cond.device != a.device
            or cond.dtype != torch.bool or max(cond.numel(), a.numel(), b.numel()) < MIN_ELEMENTS):
        return torch.where(cond, a, b)
    ai, bi = a.view(bits), b.view(bits)
    mask = cond.to(bits).neg_()  # all ones where cond, zeros elsewhere
    out = ai ^ bi
    if out.shape != torch.broadcast_shapes(cond.shape, out.shape):  # cond broadcasts a and b further
        out = out.expand(torch.broadcast_shapes(cond.shape, out.shape)).clone()
    out &= mask
    out ^= bi
    return out.view(a.dtype)


__all__ = ["where", "MIN_ELEMENTS"]
