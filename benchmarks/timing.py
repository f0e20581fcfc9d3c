"""Timing helper shared by the benchmark scripts."""
from __future__ import annotations

import statistics
import time


def median_time(fn, repeats: int, warmup: bool = False) -> float:
    """Median wall-clock seconds of ``repeats`` calls of ``fn`` (one untimed call first if
    ``warmup``)."""
    if warmup:
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def synced(fn, device):
    """``fn`` followed by a CUDA synchronisation on a CUDA ``device`` (kernels run
    asynchronously: without it a timer measures the launch, not the work)."""
    import torch

    if torch.device(device).type != "cuda":
        return fn

    def call():
        out = fn()
        torch.cuda.synchronize(device)
        return out

    return call
