"""Benchmarks of the rules and the rule-hierarchy predictor (CPU, 2 threads by default).

1. STL: the four-rule hierarchy's Always formulas on 256 agents x 100 branches x 8 steps with
   ``rules.stl`` (batched) vs ``stlcgpp`` (vmapped over the 25,600 signals) on the same
   per-step predicate signals (those of a real RH-predictor tree), in the same run.
2. The whole RH predictor (lane choice, tree, rules, Boltzmann, N = 20 samples) on a synthetic
   batch of B = 256 agents with 16 neighbours each: agents per second; in the same process, the
   same predictor with the tree's fast paths off (every candidate of every node evaluated at
   once, :class:`models.spline_tree.SplineTree`'s ``compact_candidates`` and ``_first_columns``;
   the same tree, tested) for the ratio;
3. the same on B = 256 real validation samples of the default data config (SUMO cologne8: 48
   lanes, forks, adjacent lanes, standing agents; the store is built on first use), the inputs
   a user's evaluation gives the predictor.

Usage: ``python benchmarks/bench_rules.py [--threads 2] [--repeats 7] [--no-real]``. The last
line is one JSON object with every figure (medians of ``--repeats`` runs, the two variants
timed alternately so that a drifting machine speed affects both alike).

Against another revision (``--baseline <rev>``, e.g. ``f839f78``): the whole RH predictor of that
revision and of this tree, each in its own fresh process with its own store of the default data
config (the revision's built in a temporary folder, :mod:`side_by_side`), timed call by call
alternately for ``--rounds`` pairs, on the real validation batch (the headline: 256 samples of
the default store, the same samples on both sides, checked field by field) and on the
synthetic batch; each side's median agents/s, every round's ratio and their median. With
``--baseline`` nothing else runs::

    python benchmarks/bench_rules.py --baseline f839f78 --rounds 9

``--stages``: only the RH predictor's time on the real batch by stage (router, tree, rules,
prior and distribution, draws; medians of ``--repeats``).
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from models.rh_predictor import RHPredictor  # noqa: E402
from mpf_train.data.synthetic import make_synthetic_batch  # noqa: E402
from rules import stl  # noqa: E402
from timing import allocator_as_users_run  # noqa: E402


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


def rh_timings(model: RHPredictor, batch, num_samples: int, repeats: int):
    """``(runs, cpu)`` of ``model.sample`` with the tree's fast paths on and off, timed alternately."""
    from models.spline_tree import SplineTree

    gen = torch.Generator().manual_seed(0)
    defaults = (SplineTree.compact_candidates, SplineTree._first_columns)
    off = (False, 10**9)
    runs = {True: ([], []), False: ([], [])}
    try:
        with torch.no_grad():
            for on in (True, False):  # warm-up
                SplineTree.compact_candidates, SplineTree._first_columns = defaults if on else off
                model.sample(batch, num_samples, generator=gen)
            for _ in range(repeats):
                for on in (True, False):
                    SplineTree.compact_candidates, SplineTree._first_columns = defaults if on else off
                    c0, t0 = time.process_time(), time.perf_counter()
                    model.sample(batch, num_samples, generator=gen)
                    runs[on][0].append(time.perf_counter() - t0)
                    runs[on][1].append(time.process_time() - c0)
    finally:
        SplineTree.compact_candidates, SplineTree._first_columns = defaults
    return ((runs[True][0], statistics.median(runs[True][1])), (runs[False][0], statistics.median(runs[False][1])))


def rh_stages(model: RHPredictor, batch, num_samples: int, repeats: int) -> dict[str, float]:
    """Median milliseconds of each stage of ``model.sample`` on ``batch`` (``--stages``), called one
    after the other as :meth:`RHPredictor.branch_distribution` does: the router (lane choice,
    routes, neighbouring lanes), the tree, the rules' robustness (the lane and collision signals
    included), the prior and the distribution, the Boltzmann draws."""
    from rules.traffic import RuleContext, TrajectorySignals

    T, dt = batch.horizon, float(batch.dt)
    times: dict[str, list[float]] = {}

    def timed(name, fn):
        t0 = time.perf_counter()
        out = fn()
        times.setdefault(name, []).append(time.perf_counter() - t0)
        return out

    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for _ in range(repeats + 1):
            speed = batch.current_speed.float()
            reach = speed * T * dt + 0.5 * model.max_terminal_accel * (T * dt) ** 2 + 10.0
            route = timed("router", lambda: model.router(batch, reach))
            tree = timed("tree", lambda: model.tree.grow(speed, route, T, dt))
            valid = batch.neigh_mask & batch.neigh_hist_mask[:, :, -1]
            xy, heading = RuleContext.constant_velocity(batch.neigh_hist[:, :, -1], valid, T, dt)
            context = RuleContext(ego_extent=batch.agent_extent, neigh_xy=xy, neigh_heading=heading,
                                  neigh_extent=batch.neigh_extent, neigh_valid=valid, route_points=route.points,
                                  route_speed_limit=route.speed_limit, route_valid=route.valid,
                                  route_side_offset=route.side_offset, route_side_valid=route.side_valid,
                                  neigh_follower=RuleContext.followers(batch.neigh_hist[:, :, -1], batch.neigh_extent,
                                                                       batch.agent_extent))
            signals = TrajectorySignals(tree.positions, tree.headings, tree.speeds, context, tree.pieces, tree.piece_lanes)
            raw = timed("rules", lambda: model.hierarchy.raw_robustness(signals, model.stl_approx, model.stl_temperature))

            def distribution():
                rule_mask = ~(route.lane_free[:, None] & model.hierarchy.needs_lane[None])
                return model.distribution_from_raw(raw, model.prior(tree, route, batch), model.usable_branches(tree), rule_mask)

            log_probs = timed("prior_distribution", distribution)[2]
            timed("draws", lambda: model.sample_branches(_Dist(log_probs, tree.states), num_samples, gen))
    return {k: 1e3 * statistics.median(v[1:]) for k, v in times.items()}


class _Dist:
    """The two fields of a :class:`models.rh_predictor.BranchDistribution` the draws read."""

    def __init__(self, log_probs, trajectories):
        self.log_probs, self.trajectories = log_probs, trajectories


def real_batch(B: int):
    """``B`` validation samples of the default data config, evenly spaced over the split."""
    import numpy as np

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_mpf import datamodule

    ds = datamodule().sample_dataset("val")
    return ds.__getitems__(np.linspace(0, len(ds) - 1, B).astype(int))


def stl_comparison(model: RHPredictor, batch, repeats: int) -> dict:
    """Part 1: four ``Always`` rules on the RH predictor's branch signals, ours (robustness and
    full trace) against stlcgpp's vmapped formulas: times, speed-ups and the largest difference."""
    with torch.no_grad():
        signals = predicate_signals(model, batch)
    B, K = signals["clearance"].shape[:2]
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
        theirs_runs = timings(run_theirs, repeats)[0]
        t_theirs = statistics.median(theirs_runs)
    print(f"STL, 4 Always rules on {B} x {K} x {batch.horizon}: ours {1e3 * t_ours:.2f} ms "
          f"(full trace {1e3 * t_trace:.2f} ms), stlcgpp vmapped {1e3 * t_theirs:.1f} ms -> "
          f"{t_theirs / t_ours:.0f}x; max |diff| {max_diff:.2e}")
    return {
        "stl_branches": K,
        "stl_ours_ms": 1e3 * t_ours,
        "stl_ours_trace_ms": 1e3 * t_trace,
        "stl_stlcgpp_vmap_ms": 1e3 * t_theirs,
        "stl_stlcgpp_runs_ms": [round(1e3 * t, 1) for t in theirs_runs],
        "stl_speedup": t_theirs / t_ours,
        "stl_speedup_trace": t_theirs / t_trace,
        "stl_max_abs_diff": max_diff,
    }


def rh_synthetic(model: RHPredictor, batch, num_samples: int, repeats: int) -> dict:
    """Part 2: the RH predictor on the synthetic batch, against evaluating every candidate."""
    B, M = len(batch), batch.neigh_mask.shape[1]
    with torch.no_grad():
        dist = model.branch_distribution(batch)
    fast, slow = rh_timings(model, batch, num_samples, repeats)
    t_pred, t_best = statistics.median(fast[0]), min(fast[0])
    t_slow = statistics.median(slow[0])
    print(f"RH predictor, B={B}, K={dist.valid.shape[1]}, N={num_samples}, {M} neighbours, "
          f"{torch.get_num_threads()} threads: median {1e3 * t_pred:.1f} ms per batch = {B / t_pred:.0f} agents/s "
          f"(best {B / t_best:.0f} agents/s; {1e3 * fast[1]:.0f} ms CPU per batch); every candidate evaluated: "
          f"{B / t_slow:.0f} agents/s -> {t_slow / t_pred:.2f}x")
    return {
        "rh_batch_ms": 1e3 * t_pred,
        "rh_batch_ms_best": 1e3 * t_best,
        "rh_cpu_ms_per_batch": 1e3 * fast[1],
        "rh_agents_per_s": B / t_pred,
        "rh_agents_per_s_best": B / t_best,
        "rh_agents_per_s_runs": [round(B / t) for t in fast[0]],
        "rh_ms_per_agent": 1e3 * t_pred / B,
        "rh_every_candidate_agents_per_s": B / t_slow,
        "rh_speedup_vs_every_candidate": t_slow / t_pred,
        "rh_num_branches": dist.valid.shape[1],
        "rh_valid_fraction": dist.valid.float().mean().item(),
        "rh_num_samples": num_samples,
    }


def rh_real(model: RHPredictor, B: int, num_samples: int, repeats: int) -> dict:
    """Part 3: the RH predictor on ``B`` real validation samples."""
    real = real_batch(B)
    with torch.no_grad():
        dist = model.branch_distribution(real)
    fast, slow = rh_timings(model, real, num_samples, repeats)
    t_real, t_real_slow = statistics.median(fast[0]), statistics.median(slow[0])
    print(f"RH predictor on {B} real validation samples ({real.lanes.shape[1]} lanes, {real.neigh_mask.shape[1]} "
          f"neighbour slots): median {B / t_real:.0f} agents/s; every candidate evaluated: {B / t_real_slow:.0f} "
          f"agents/s -> {t_real_slow / t_real:.2f}x")
    return {
        "rh_real_agents_per_s": B / t_real,
        "rh_real_agents_per_s_runs": [round(B / t) for t in fast[0]],
        "rh_real_every_candidate_agents_per_s": B / t_real_slow,
        "rh_real_speedup_vs_every_candidate": t_real_slow / t_real,
        "rh_real_lanes": real.lanes.shape[1],
        "rh_real_valid_fraction": dist.valid.float().mean().item(),
    }


def baseline_comparison(rev: str, rounds: int, threads: int, B: int, default_malloc: bool = False) -> dict:
    """Part 4 (``--baseline``): the RH predictor of revision ``rev`` and of this tree side by side
    (:mod:`side_by_side`), real batch first, then the synthetic one; each side's malloc as that
    revision's ``train.py`` sets it (unless ``default_malloc``)."""
    from side_by_side import Worker, alternate, revision_tree, same_samples, summary

    args = ["--what", "rh", "--batch", str(B)] + (["--default-malloc"] if default_malloc else [])
    with revision_tree(rev) as tmp:
        workers = {"baseline": Worker(tmp, args, threads), "current": Worker(ROOT, args, threads)}
        try:
            result: dict = {"baseline_rev": rev, "threads": threads, "rounds": rounds,
                            "sides": {k: w.info for k, w in workers.items()}}
            samples = same_samples(workers["baseline"].info["real_fingerprint"], workers["current"].info["real_fingerprint"])
            result["real_batch_fields"] = samples
            print(f"real batch: {B} validation samples; fields equal on both sides: {', '.join(samples['equal'])}; "
                  f"different: {samples['different'] or 'none'}; only in this tree: {samples['only_current'] or 'none'}")
            for name in ("real", "synthetic"):
                rates = alternate(workers, f"rh {name}", rounds, key="rate")
                got = summary(rates["baseline"], rates["current"])
                result[f"rh_{name}"] = got
                info = {k: w.info for k, w in workers.items()}
                print(f"RH predictor, {name} batch (B={B}, N=20, K=100, {threads} threads), {rounds} alternated pairs: "
                      f"{rev} median {got['baseline']:.0f} agents/s (valid leaves {info['baseline'][name + '_valid_fraction']:.0%}), "
                      f"this tree {got['current']:.0f} (valid leaves {info['current'][name + '_valid_fraction']:.0%}): "
                      f"{got['ratio_of_medians']:.2f}x (per-round ratios {got['round_ratios']}, median {got['median_round_ratio']:.2f}x)")
        finally:
            for w in workers.values():
                w.close()
    return result


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--no-real", action="store_true", help="skip part 3 (real validation samples)")
    ap.add_argument("--baseline", default=None, help="git revision timed side by side with this tree (only that runs)")
    ap.add_argument("--rounds", type=int, default=9, help="alternated pairs of calls with --baseline")
    ap.add_argument("--stages", action="store_true", help="only the RH predictor's time by stage on the real batch")
    ap.add_argument("--default-malloc", action="store_true",
                    help="glibc's default malloc thresholds, not the ones python train.py sets (tune_malloc)")
    args = ap.parse_args()
    if args.baseline:
        print(json.dumps(baseline_comparison(args.baseline, args.rounds, args.threads, args.batch, args.default_malloc)))
        return
    allocator_as_users_run(args.default_malloc, announce=True)
    if args.stages:
        torch.set_num_threads(args.threads)
        got = rh_stages(RHPredictor().eval(), real_batch(args.batch), 20, args.repeats)
        print(f"RH predictor on {args.batch} real validation samples, {torch.get_num_threads()} threads, median ms per stage: "
              + ", ".join(f"{k} {v:.1f}" for k, v in got.items()) + f" (sum {sum(got.values()):.1f})")
        print(json.dumps({"threads": torch.get_num_threads(), "stages_ms": got}))
        return
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    B, N, M = args.batch, 20, 16
    batch = make_synthetic_batch(B, num_neighbors=M, horizon=8, seed=0)
    model = RHPredictor()
    model.eval()
    result: dict = {"threads": torch.get_num_threads(), "batch": B, "horizon": batch.horizon, "neighbours": M}
    result.update(stl_comparison(model, batch, args.repeats))
    result.update(rh_synthetic(model, batch, N, args.repeats))
    if not args.no_real:
        result.update(rh_real(model, B, N, args.repeats))
    print(json.dumps(result))


if __name__ == "__main__":
    main()
