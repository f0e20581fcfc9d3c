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


def allocator_as_users_run(default_malloc: bool = False, announce: bool = False) -> dict:
    """The C allocator as ``python train.py`` sets it (``tune_malloc: true``,
    :mod:`mpf_train.allocator`), unless ``default_malloc`` (the benchmarks' ``--default-malloc``)
    or the code has no such setting (a revision before it). Returns what was done; ``announce``
    prints it in one line."""
    if default_malloc:
        got = {"tune_malloc": False, "reason": "--default-malloc"}
    else:
        try:
            from mpf_train.allocator import tune_malloc
        except ImportError:
            got = {"tune_malloc": False, "reason": "this code has no mpf_train.allocator"}
        else:
            report = tune_malloc()
            got = {"tune_malloc": report["applied"], "reason": report["reason"]}
    if announce:
        print(f"malloc: {'tuned (tune_malloc)' if got['tune_malloc'] else 'glibc defaults'}")
    return got


def load_learned_weights(model, path: str) -> None:
    """Load the learned predictor's weights of a training checkpoint (an ``MPFModule``'s
    ``last.ckpt``) into ``model``, by the key prefixes of the code on the path
    (``mpf_train.module.LEARNED_PREFIXES``: this tree's, or a side-by-side revision's)."""
    import torch

    from mpf_train.module import LEARNED_PREFIXES

    state = torch.load(path, map_location="cpu", weights_only=False)["state_dict"]
    prefix = next((p for p in LEARNED_PREFIXES if any(k.startswith(p) for k in state)), None)
    if prefix is None:
        raise SystemExit(f"{path}: no learned predictor weights (keys under {LEARNED_PREFIXES})")
    model.load_state_dict({k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)})
