"""Benchmark of Multi-Predictor Fusion (learned + RH + fuser) at the default config's sizes.

Real episodes of the default data config's store (SUMO cologne8, validation split; built on
first use): 16 neighbours, 48 lanes, N = 20 samples, the RH tree with K = 100 leaves, the
Trajectron++-sized learned model (random weights: speed does not depend on them).

1. Whole-episode MPF (``MPF.forward``) on an :class:`EpisodeBatch` of ``B`` episodes x ``W``
   steps: agent-steps per second, and the split into learned / RH / fuser;
2. the fuser alone (belief scan + sampler, ``MPF.fuse_episode`` on given predictions): its share
   (the predictors are called on ``--max-batch`` samples at a time, MPF's default 256);
3. the per-step API at ``B`` agents (online use, one call per observation);
4. the same work one agent at a time (the paper's way, ``B = 1`` per call) for the ratio;
5. the end-to-end evaluation loop a user runs (``experiment=evaluate``'s ``test_step``: episode
   assembly from the store, MPF, every predictor's metrics, the per-scene table);
6. fine-tuning through the fuser (``experiment=finetune_fuser``'s step: the fused likelihood and
   the learned predictor's loss, backward, Adam) on 32 training windows of 8 steps.

Usage: ``python benchmarks/bench_mpf.py [--threads 2] [--repeats 5] [--batch 256] [--steps 8]``.
The last line is one JSON object with every figure (medians of ``--repeats`` runs).

Against another revision (``--baseline <rev>``, e.g. ``f839f78``): section 5, the evaluation loop
(the default data config's validation episode loader, 6 batches after one untimed, learned + RH
+ constant velocity + fuser, every row's metrics), of that revision and of this tree, each in its
own fresh process with its own store (:mod:`side_by_side`), alternated for ``--rounds`` pairs;
each side's median agent-steps/s, every round's ratio and their median. Each side runs its own
default evaluation (its episodes: whole tracks here since ``data.episodes.eval_episodes: track``,
the store's pieces of at most 40 steps before it). With ``--baseline`` nothing else runs::

    python benchmarks/bench_mpf.py --baseline f839f78 --rounds 5 [--checkpoint <run>/checkpoints/last.ckpt]

(``--checkpoint``: both sides evaluate a trained learned predictor, whose sharper ``p(z|x)``
makes its ``z_sample`` draws repeat latents more often; default the initial weights.)
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from models.batch import EpisodeBatch  # noqa: E402
from models.fusion import MPF, Fuser  # noqa: E402
from models.rh_predictor import RHPredictor  # noqa: E402
from models.trajectron import Trajectron  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from timing import allocator_as_users_run, median_time, synced  # noqa: E402


def datamodule():
    from hydra import compose, initialize_config_dir
    from hydra.utils import instantiate

    import mpf_train  # noqa: F401  (registers the config schema the train config names, and the resolvers)

    with initialize_config_dir(str(ROOT / "configs"), version_base="1.3"):
        cfg = compose("train", overrides=[f"paths.root_dir={ROOT}", "hydra.runtime.output_dir=/tmp"])
    dm = instantiate(cfg.data)
    dm.prepare_data()
    dm.setup("test")
    return dm


def episode_batch(dm, B: int, W: int) -> EpisodeBatch:
    """``B`` episodes of at least ``W`` steps of the validation split, cut to ``W`` steps."""
    ds = dm.episode_dataset("val")  # whole tracks or the store's pieces (data.episodes.eval_episodes): its own rows
    lengths = (ds.split["episodes"] if ds.rows is None else ds.rows)[:, 1]
    ids = np.flatnonzero(lengths >= W)
    ids = ids[np.linspace(0, len(ids) - 1, num=min(B, len(ids))).astype(int)]
    eb = ds.__getitems__(ids)
    return EpisodeBatch(eb.samples.index((slice(None), slice(0, W))), eb.mask[:, :W].clone(), eb.episode)


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--steps", type=int, default=8)
    ap.add_argument("--single-agent-steps", type=int, default=48)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--max-batch", type=int, default=256, help="MPF.max_batch (0: one call for the whole batch)")
    ap.add_argument("--baseline", default=None, help="git revision whose evaluation loop is timed side by side (only that runs)")
    ap.add_argument("--rounds", type=int, default=5, help="alternated pairs with --baseline")
    ap.add_argument("--default-malloc", action="store_true",
                    help="glibc's default malloc thresholds, not the ones python train.py sets (tune_malloc)")
    ap.add_argument("--checkpoint", default=None,
                    help="with --baseline: both sides' learned predictors take this training checkpoint's weights "
                         "(a run's last.ckpt; default the initial weights)")
    return ap.parse_args(argv)


def seeded(device: torch.device) -> torch.Generator:
    """A fresh generator seeded with 0: every timed call draws the same samples."""
    return torch.Generator(device=device).manual_seed(0)


def run_sizes(args: argparse.Namespace, device: torch.device, eb: EpisodeBatch, rh: RHPredictor, max_batch) -> dict:
    """The sizes of the run: the first keys of the JSON line."""
    B, W = eb.mask.shape
    return {"device": str(device), "threads": args.threads, "B": B, "W": W, "agent_steps_per_call": int(eb.mask.sum()),
            "max_batch": max_batch,
            "N": 20, "K": int(rh.tree.num_leaves if hasattr(rh.tree, "num_leaves") else 100),
            "neighbours": int(eb.samples.neigh_mask.shape[-1]), "lanes": int(eb.samples.lane_mask.shape[-1])}


def time_whole_episode(mpf: MPF, eb: EpisodeBatch, device: torch.device, repeats: int) -> tuple[float, dict, dict]:
    """1. Seconds per ``MPF.forward`` over the episode batch (median of ``repeats``, after a
    warm-up), MPF's own split of a call into learned / RH / fuser seconds (medians) and, on
    CUDA, the peak GPU memory (MiB) of the timed calls."""
    extra: dict = {}
    mpf(eb, seeded(device))  # warm-up
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    t_full = median_time(synced(lambda: mpf(eb, seeded(device)), device), repeats)
    if device.type == "cuda":
        extra["peak_gpu_memory_MiB"] = torch.cuda.max_memory_allocated(device) / 2**20
    parts = []
    for _ in range(repeats):
        timings: dict = {}
        mpf(eb, seeded(device), timings)
        parts.append(timings)
    breakdown = {k: statistics.median(p[k] for p in parts) for k in parts[0]}
    return t_full, breakdown, extra


def rate_by_max_batch(mpf: MPF, eb: EpisodeBatch, device: torch.device, repeats: int, max_batch) -> dict:
    """Agent-steps per second of ``MPF.forward`` by the predictors' call size, the sizes
    interleaved in one process (machine drift cancels); ``mpf.max_batch`` is restored."""
    steps = int(eb.mask.sum())
    sizes = [128, 256, 512, 1024, None]
    per_size: dict = {str(k): [] for k in sizes}
    for _ in range(repeats):
        for k in sizes:
            mpf.max_batch = k
            t0 = time.perf_counter()
            synced(lambda: mpf(eb, seeded(device)), device)()
            per_size[str(k)].append(time.perf_counter() - t0)
    mpf.max_batch = max_batch
    return {k: steps / statistics.median(v) for k, v in per_size.items()}


def time_fuser(mpf: MPF, eb: EpisodeBatch, device: torch.device, repeats: int) -> float:
    """2. Seconds per ``MPF.fuse_episode`` call on given predictions (median of at least 20)."""
    predictions = mpf.predict_episodes(eb, seeded(device))
    return median_time(synced(lambda: mpf.fuse_episode(eb, predictions, seeded(device)), device), max(repeats, 20))


def time_per_step_api(mpf: MPF, eb: EpisodeBatch, device: torch.device, repeats: int) -> float:
    """3. Seconds to run the episode batch through ``MPF.step``, one call per step for all
    ``B`` agents (median of ``repeats``)."""
    W = eb.mask.shape[1]

    def per_step():
        state = None
        for w in range(W):
            batch_w, valid = eb.step(w)
            _, state = mpf.step(batch_w, state, valid, seeded(device))

    return median_time(synced(per_step, device), repeats)


def time_one_agent_at_a_time(mpf: MPF, eb: EpisodeBatch, device: torch.device, n_steps: int) -> float:
    """4. Seconds per agent-step of ``MPF.step`` on one agent per call (the paper's way), over
    the first ``n_steps`` agent-steps (after a 4-step warm-up)."""
    B, W = eb.mask.shape

    def single_agent(n_steps: int):
        done = 0
        for b in range(B):
            state = None
            for w in range(W):
                batch_w, valid = eb.step(w)
                one = batch_w.index(slice(b, b + 1))
                _, state = mpf.step(one, state, valid[b : b + 1], seeded(device))
                done += 1
                if done >= n_steps:
                    return done
        return done

    single_agent(4)  # warm-up
    t0 = time.perf_counter()
    n_single = synced(lambda: single_agent(n_steps), device)()
    return (time.perf_counter() - t0) / n_single


def bench_mpf_calls(mpf: MPF, eb: EpisodeBatch, device: torch.device, args: argparse.Namespace, max_batch) -> dict:
    """Sections 1 to 4 (no gradients): whole-episode MPF and its split, the call sizes, the
    fuser alone, the per-step API and one agent at a time, as rates and shares."""
    steps = int(eb.mask.sum())
    with torch.no_grad():
        t_full, breakdown, out = time_whole_episode(mpf, eb, device, args.repeats)
        out["agent_steps_per_s_by_max_batch"] = rate_by_max_batch(mpf, eb, device, args.repeats, max_batch)
        t_fuser = time_fuser(mpf, eb, device, args.repeats)
        t_learned = breakdown["learned"]
        t_rh = breakdown["rh"]
        t_step = time_per_step_api(mpf, eb, device, args.repeats)
        t_single = time_one_agent_at_a_time(mpf, eb, device, args.single_agent_steps)
    out.update({
        "mpf_agent_steps_per_s": steps / t_full,
        "mpf_ms_per_agent_step": 1000 * t_full / steps,
        "breakdown_ms_per_agent_step": {k: 1000 * v / steps for k, v in breakdown.items()},
        "fuser_alone_ms_per_call": 1000 * t_fuser,
        "fuser_share_of_mpf": t_fuser / t_full,
        "learned_in_mpf_agent_steps_per_s": steps / t_learned,
        "rh_in_mpf_agent_steps_per_s": steps / t_rh,
        "per_step_api_agent_steps_per_s": steps / t_step,
        "one_agent_at_a_time_agent_steps_per_s": 1.0 / t_single,
        "one_agent_at_a_time_ms_per_agent_step": 1000 * t_single,
        "speedup_batched_vs_one_agent": (steps / t_full) * t_single,
    })
    return out


def bench_evaluate_loop(dm, learned: Trajectron, rh: RHPredictor, device: torch.device, max_batch) -> dict:
    """5. The end-to-end evaluation loop (data assembly + MPF + metrics + per-scene table) over
    6 validation batches after one untimed batch: agent-steps per second."""
    from mpf_train.module import MPFModule
    from mpf_train.module_config import MPFSamplingConfig
    from models.constant_velocity import ConstantVelocity

    module = MPFModule(learned=learned, rh=rh, cv=ConstantVelocity(), fuser=Fuser(num_predictors=2), num_samples=20,
                       sampling=MPFSamplingConfig(sample_kwargs={"learned": {"mode": "z_sample"}}, max_batch=max_batch)
                       ).to(device).eval()
    loader = dm.episode_dataloader("val")
    n_batches = 6
    with torch.no_grad():
        it = iter(loader)
        next(it)
        t0, seen = time.perf_counter(), 0
        for i in range(n_batches):
            batch = next(it).to(device)
            module.evaluate_episodes(batch, i)
            seen += int(batch.mask.sum())
        synced(lambda: None, device)()
        t_loop = time.perf_counter() - t0
    return {"evaluate_loop_agent_steps_per_s": seen / t_loop, "evaluate_loop_episodes_per_batch": dm.episodes_per_batch}


def bench_finetune(dm, device: torch.device, repeats: int, max_batch) -> dict:
    """6. A fine-tuning step through the fuser (fused likelihood and the learned predictor's
    loss, backward, Adam) on 32 training windows of 8 steps: agent-steps per second and
    seconds per step (median of ``repeats`` after a warm-up)."""
    import functools

    from mpf_train.data.datamodule import EpisodeDataset, episode_windows
    from mpf_train.module import MPFModule
    from mpf_train.module_config import MPFFinetuneConfig, MPFSamplingConfig

    split = dm.split("train")
    windows = EpisodeDataset(split, dm.sample_params, rows=episode_windows(split["episodes"], 8))
    pick = np.linspace(0, len(windows) - 1, 32).astype(int)
    wb = windows.__getitems__(pick).to(device)
    tuned = MPFModule(learned=Trajectron(), rh=RHPredictor(), fuser=Fuser(num_predictors=2), num_samples=20,
                      sampling=MPFSamplingConfig(sample_kwargs={"learned": {"mode": "z_sample"}}, max_batch=max_batch),
                      finetune=MPFFinetuneConfig(train_mode="fused"),
                      optimizer=functools.partial(torch.optim.Adam, lr=3e-4)).to(device).train()
    opt = tuned.configure_optimizers()
    opt = opt["optimizer"] if isinstance(opt, dict) else opt

    def train_step():
        opt.zero_grad()
        tuned.fused_loss(wb, log=False)["loss"].backward()
        opt.step()

    train_step()  # warm-up
    t_train = median_time(synced(train_step, device), repeats)
    return {"finetune_agent_steps_per_s": int(wb.mask.sum()) / t_train, "finetune_step_s": t_train,
            "finetune_window_batch": [int(wb.mask.shape[0]), int(wb.mask.shape[1])]}


def baseline_comparison(rev: str, rounds: int, threads: int, checkpoint: str | None = None, default_malloc: bool = False) -> dict:
    """Section 5 of revision ``rev`` and of this tree, side by side (:mod:`side_by_side`); with
    ``checkpoint`` both sides' learned predictors take that training checkpoint's weights; each
    side's malloc as that revision's ``train.py`` sets it (unless ``default_malloc``)."""
    from side_by_side import Worker, alternate, revision_tree, summary

    args = ["--what", "evaluate"] + (["--learned-checkpoint", str(Path(checkpoint).resolve())] if checkpoint else [])
    args += ["--default-malloc"] if default_malloc else []
    with revision_tree(rev) as tmp:
        workers = {"baseline": Worker(tmp, args, threads), "current": Worker(ROOT, args, threads)}
        try:
            rates = alternate(workers, "evaluate", rounds, key="rate")
            info = {k: w.info for k, w in workers.items()}
        finally:
            for w in workers.values():
                w.close()
    got = summary(rates["baseline"], rates["current"])
    print(f"evaluation loop ({threads} threads, 6 validation batches of 16 episodes each side, {rounds} alternated pairs): "
          f"{rev} median {got['baseline']:.0f} agent-steps/s ({info['baseline']['agent_steps']} agent-steps), this tree "
          f"{got['current']:.0f} ({info['current']['agent_steps']} agent-steps): {got['ratio_of_medians']:.2f}x "
          f"(per-round ratios {got['round_ratios']}, median {got['median_round_ratio']:.2f}x)")
    return {"baseline_rev": rev, "threads": threads, "rounds": rounds, "checkpoint": checkpoint, "sides": info, "evaluate_loop": got}


def print_summary(out: dict) -> None:
    """The human-readable table of the figures in ``out``."""
    B, W, steps = out["B"], out["W"], out["agent_steps_per_call"]
    print(f"MPF over EpisodeBatch [{B}, {W}] ({steps} agent-steps, N = 20, K = {out['K']}, "
          f"{out['neighbours']} neighbours, {out['lanes']} lanes, {out['threads']} threads, {out['device']}):")
    print(f"  whole-episode MPF      {out['mpf_agent_steps_per_s']:9.0f} agent-steps/s  ({out['mpf_ms_per_agent_step']:.3f} ms each)")
    for k, v in out["breakdown_ms_per_agent_step"].items():
        print(f"    {k:<20} {v:8.4f} ms per agent-step")
    print("  by max_batch           " + ", ".join(f"{k}: {v:.0f}" for k, v in out["agent_steps_per_s_by_max_batch"].items()))
    print(f"  fuser alone            {out['fuser_alone_ms_per_call']:9.2f} ms per call = {100 * out['fuser_share_of_mpf']:.2f} % of MPF")
    print(f"  learned inside MPF     {out['learned_in_mpf_agent_steps_per_s']:9.0f} agent-steps/s")
    print(f"  RH inside MPF          {out['rh_in_mpf_agent_steps_per_s']:9.0f} agent-steps/s")
    print(f"  per-step API (B = {B})  {out['per_step_api_agent_steps_per_s']:9.0f} agent-steps/s")
    print(f"  one agent at a time    {out['one_agent_at_a_time_agent_steps_per_s']:9.1f} agent-steps/s "
          f"({out['one_agent_at_a_time_ms_per_agent_step']:.1f} ms each; batched is {out['speedup_batched_vs_one_agent']:.0f}x faster)")
    print(f"  evaluation loop        {out['evaluate_loop_agent_steps_per_s']:9.0f} agent-steps/s (data + MPF + metrics, "
          f"{out['evaluate_loop_episodes_per_batch']} episodes per batch)")
    print(f"  fine-tuning step       {out['finetune_agent_steps_per_s']:9.0f} agent-steps/s (windows {out['finetune_window_batch']}, "
          f"{out['finetune_step_s']:.2f} s per step: forward, backward, Adam)")
    if "peak_gpu_memory_MiB" in out:
        print(f"  peak GPU memory        {out['peak_gpu_memory_MiB']:9.0f} MiB (whole-episode MPF)")


def main(argv=None) -> None:
    args = parse_args(argv)
    if args.baseline:
        print(json.dumps(baseline_comparison(args.baseline, args.rounds, args.threads, args.checkpoint, args.default_malloc)))
        return
    malloc = allocator_as_users_run(args.default_malloc)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    device = torch.device(args.device)

    dm = datamodule()
    eb = episode_batch(dm, args.batch, args.steps).to(device)
    learned, rh = Trajectron().eval().to(device), RHPredictor().eval().to(device)
    max_batch = args.max_batch or None
    mpf = MPF({"learned": learned, "rh": rh}, Fuser(), num_samples=20, sample_kwargs={"learned": {"mode": "z_sample"}},
              max_batch=max_batch).to(device)
    out = run_sizes(args, device, eb, rh, max_batch)
    out["tune_malloc"] = malloc["tune_malloc"]
    out.update(bench_mpf_calls(mpf, eb, device, args, max_batch))
    out.update(bench_evaluate_loop(dm, learned, rh, device, max_batch))
    out.update(bench_finetune(dm, device, args.repeats, max_batch))
    print_summary(out)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
