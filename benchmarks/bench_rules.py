"""Benchmarks of the rules and the rule-hierarchy predictor (CPU, 2 threads by default).

1. STL: the four-rule hierarchy's Always formulas on 256 agents x 100 branches x 8 steps with
   ``rules.stl`` (batched) vs ``stlcgpp`` (vmapped over the 25,600 signals) on the same
   per-step predicate signals (those of a real RH-predictor tree), in the same run.
2. The whole RH predictor (lane choice, tree, rules, Boltzmann, N = 20 samples) on a synthetic
   batch of B = 256 agents with 16 neighbours each: agents per second.

Usage: ``python benchmarks/bench_rules.py [--threads 2] [--repeats 7]``. The last line is one
JSON object with every figure.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from models.rh_predictor import RHPredictor  # noqa: E402
from mpf_train.data.synthetic import make_synthetic_batch  # noqa: E402
from rules import stl  # noqa: E402


def timings(fn, repeats: int) -> tuple[list[float], float]:
    """Wall-clock seconds of each run, and the process CPU seconds per run (all threads)."""
    times = []
    cpu0 = time.process_time()
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return times, (time.process_time() - cpu0) / repeats


def median_time(fn, repeats: int) -> float:
    return statistics.median(timings(fn, repeats)[0])


def predicate_signals(model: RHPredictor, batch) -> dict[str, torch.Tensor]:
    """The per-step signals ``[B, K, T]`` of the four rules on the predictor's tree."""
    _, tree, sig = model.plan(batch)
    lateral, heading_error, limit = sig.lane
    return {
        "clearance": sig.clearance(),
        "lateral": lateral.abs(),
        "heading_error": heading_error.abs(),
        "speed_over": tree.speeds.abs() - limit,
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--batch", type=int, default=256)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    B, N, M = args.batch, 20, 16
    batch = make_synthetic_batch(B, num_neighbors=M, horizon=8, seed=0)
    model = RHPredictor()
    model.eval()
    result: dict = {"threads": torch.get_num_threads(), "batch": B, "horizon": batch.horizon, "neighbours": M}

    # ------------------------------------------------------------------ 1. STL
    with torch.no_grad():
        signals = predicate_signals(model, batch)
    K = signals["clearance"].shape[1]
    thresholds = {"clearance": 0.0, "lateral": 1.0, "heading_error": 0.3, "speed_over": 0.0}
    ours = [
        stl.Always(stl.GreaterThan("clearance", thresholds["clearance"])),
        stl.Always(stl.LessThan("lateral", thresholds["lateral"])),
        stl.Always(stl.LessThan("heading_error", thresholds["heading_error"])),
        stl.Always(stl.LessThan("speed_over", thresholds["speed_over"])),
    ]

    def run_ours():
        return torch.stack([f.robustness(signals) for f in ours], -1)  # [B, K, 4]

    def run_ours_trace():
        return torch.stack([f.robustness_trace(signals)[..., 0] for f in ours], -1)

    import stlcgpp.formula as S

    theirs = [
        S.Always(S.GreaterThan("x", thresholds["clearance"])),
        S.Always(S.LessThan("x", thresholds["lateral"])),
        S.Always(S.LessThan("x", thresholds["heading_error"])),
        S.Always(S.LessThan("x", thresholds["speed_over"])),
    ]
    keys = list(thresholds)
    flat = {k: signals[k].reshape(-1, signals[k].shape[-1]).contiguous() for k in keys}
    vmapped = [torch.vmap(lambda s, f=f: f(s)) for f in theirs]

    def run_theirs():
        return torch.stack([g(flat[k])[:, 0] for g, k in zip(vmapped, keys)], -1).reshape(B, K, 4)

    with torch.no_grad():
        mine, ref = run_ours(), run_theirs()
        max_diff = (mine - ref).abs().max().item()
        t_ours = median_time(run_ours, 51)
        t_trace = median_time(run_ours_trace, 21)
        run_theirs()  # warm-up (the vmap trace) outside the timing
        theirs_runs = timings(run_theirs, args.repeats)[0]
        t_theirs = statistics.median(theirs_runs)
    result.update({
        "stl_branches": K,
        "stl_ours_ms": 1e3 * t_ours,
        "stl_ours_trace_ms": 1e3 * t_trace,
        "stl_stlcgpp_vmap_ms": 1e3 * t_theirs,
        "stl_stlcgpp_runs_ms": [round(1e3 * t, 1) for t in theirs_runs],
        "stl_speedup": t_theirs / t_ours,
        "stl_speedup_trace": t_theirs / t_trace,
        "stl_max_abs_diff": max_diff,
    })
    print(f"STL, 4 Always rules on {B} x {K} x {batch.horizon}: ours {1e3 * t_ours:.2f} ms "
          f"(full trace {1e3 * t_trace:.2f} ms), stlcgpp vmapped {1e3 * t_theirs:.1f} ms -> "
          f"{t_theirs / t_ours:.0f}x; max |diff| {max_diff:.2e}")

    # ------------------------------------------------------------------ 2. the RH predictor
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        model.sample(batch, N, generator=gen)  # warm-up
        runs, cpu = timings(lambda: model.sample(batch, N, generator=gen), args.repeats)
        t_pred, t_best = statistics.median(runs), min(runs)
        dist = model.branch_distribution(batch)
    result.update({
        "rh_batch_ms": 1e3 * t_pred,
        "rh_batch_ms_best": 1e3 * t_best,
        "rh_cpu_ms_per_batch": 1e3 * cpu,
        "rh_agents_per_s": B / t_pred,
        "rh_agents_per_s_best": B / t_best,
        "rh_ms_per_agent": 1e3 * t_pred / B,
        "rh_num_branches": dist.valid.shape[1],
        "rh_valid_fraction": dist.valid.float().mean().item(),
        "rh_num_samples": N,
    })
    print(f"RH predictor, B={B}, K={dist.valid.shape[1]}, N={N}, {M} neighbours, "
          f"{torch.get_num_threads()} threads: median {1e3 * t_pred:.1f} ms per batch = {B / t_pred:.0f} agents/s "
          f"(best {B / t_best:.0f} agents/s; {1e3 * cpu:.0f} ms CPU per batch)")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
