"""Throughput of the learned predictor (models.trajectron.Trajectron, default sizes) at the
default data config's sizes.

The sizes (batch size, history and future steps, neighbour and lane slots, points per lane) are
read from ``configs/data/<--data>.yaml`` (default ``sumo_cologne8``: B = 256, 5 history steps,
T = 8, 16 neighbour slots, 48 lanes of 10 points); the predictor's settings from
``configs/predictor/trajectron.yaml`` (``--feedback`` overrides its ``feedback``).

Model alone, on a synthetic batch of those sizes (``--present`` of the neighbour slots occupied,
default all: the worst case for the encoder, which runs its LSTM on the occupied slots only):

- training: samples/s of one optimiser step (loss over all K latents, backward, value clip 1.0,
  Adam);
- inference: agents/s of ``sample`` (N = 20) in every sampling mode, with and without
  ``gmm_mode``, and of ``log_prob``.

End to end (``--e2e-steps``, 0 skips it): samples/s of the real ``experiment=train_learned``
training loop (the DataModule on the prepared store, the LightningModule, the Lightning Trainer;
no validation, logging or checkpoints), timed per optimiser step by a callback after
``--e2e-warmup`` steps; needs the store (``python train.py experiment=prepare_data``).

Against a baseline (``--baseline <git revision>``, e.g. the commit before a speed change): the
end-to-end loop of that revision (extracted with ``git archive`` into a temporary folder, run on
the same store) and of this tree, each in its own process, alternated ``--rounds`` times (ABAB:
both see the same machine phases), with the median of each side and their ratio; with
``--e2e-only`` nothing else runs.

Each figure is the median of ``--repeats`` (>= 7 by default) timed runs after one warm-up. The
last line printed is one JSON object with every figure.

    python benchmarks/bench_learned.py [--threads 2] [--repeats 7] [--e2e-steps 30]
    python benchmarks/bench_learned.py --e2e-only --baseline a3e766a --rounds 3
    python benchmarks/bench_learned.py --decoding-only [--checkpoint <run>/checkpoints/last.ckpt]

``--decoding-only``: ``z_sample``'s decoder run on the distinct (agent, latent) pairs of its
draws against every sample's own stream (the same draws, alternated; the real val batch of the
default store first, then the synthetic one); ``--checkpoint`` takes the learned weights of a
trained run (their ``p(z|x)`` is sharper than the initial weights', so fewer pairs are distinct).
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

from models.trajectron import SAMPLE_MODES, Trajectron  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from timing import allocator_as_users_run, load_learned_weights, median_time  # noqa: E402
from mpf_train.data.synthetic import make_synthetic_batch  # noqa: E402


def median_seconds(fn, repeats: int) -> float:
    return median_time(fn, repeats, warmup=True)


def data_sizes(data: str) -> dict[str, int]:
    """The padded sizes of ``configs/data/<data>.yaml``: batch size, history steps (current one
    included), horizon, neighbour and lane slots, points per lane."""
    from omegaconf import OmegaConf

    cfg = OmegaConf.load(ROOT / "configs" / "data" / f"{data}.yaml")
    return {
        "batch_size": int(cfg.loader.batch_size),
        "num_hist": int(cfg.store.history_steps) + 1,
        "horizon": int(cfg.store.horizon),
        "num_neighbors": int(cfg.sample.max_neighbors),
        "num_lanes": int(cfg.sample.max_lanes),
        "lane_points": int(cfg.store.lane_points),
    }


def predictor_kwargs(feedback: str | None) -> dict:
    from omegaconf import OmegaConf

    cfg = OmegaConf.to_container(OmegaConf.load(ROOT / "configs" / "predictor" / "trajectron.yaml"))
    cfg.pop("_target_", None)  # the groups' own _target_ are dropped by Trajectron (models.trajectron_config.as_group)
    if feedback is not None:
        cfg["decoder"]["feedback"] = feedback
    return cfg


def end_to_end(steps: int, warmup: int, data: str, feedback: str | None) -> dict[str, float]:
    """Samples/s of the real train_learned loop: median and mean over the optimiser steps after
    ``warmup`` (each interval between consecutive batch ends: data loading, transfer, forward,
    backward, clipping, Adam and Lightning's bookkeeping)."""
    import lightning as L
    from hydra import compose, initialize_config_dir
    from hydra.utils import instantiate

    import tempfile

    out_dir = tempfile.mkdtemp(prefix="bench_learned_")  # nothing is written there (no logger, no checkpoints)
    overrides = ["experiment=train_learned", f"data={data}", f"paths.root_dir={ROOT}", f"paths.output_dir={out_dir}"]
    if feedback is not None:
        overrides.append(f"model.learned.decoder.feedback={feedback}")
    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base="1.3"):
        cfg = compose("train", overrides=overrides)

    class StepTimer(L.Callback):
        def __init__(self):
            self.ends: list[float] = []

        def on_train_batch_end(self, *args, **kwargs):
            self.ends.append(time.perf_counter())

    timer = StepTimer()
    L.seed_everything(int(cfg.seed), verbose=False)
    model = instantiate(cfg.model)
    dm = instantiate(cfg.data)
    trainer = instantiate(
        cfg.trainer, max_steps=warmup + steps + 1, max_epochs=-1, limit_val_batches=0, num_sanity_val_steps=0,
        val_check_interval=None, check_val_every_n_epoch=None, logger=False, enable_checkpointing=False,
        enable_progress_bar=False, enable_model_summary=False, callbacks=[timer], use_distributed_sampler=False,
    )
    trainer.fit(model, datamodule=dm)
    intervals = [b - a for a, b in zip(timer.ends[warmup:], timer.ends[warmup + 1:])]
    if len(intervals) < 1:
        raise RuntimeError(f"end-to-end run gave {len(timer.ends)} steps, fewer than warm-up {warmup} + 2")
    B = int(cfg.data.loader.batch_size)
    return {
        "e2e_train_samples_per_s": round(B / statistics.median(intervals), 1),
        "e2e_train_samples_per_s_mean": round(B * len(intervals) / sum(intervals), 1),
        "e2e_timed_steps": len(intervals),
    }


def _e2e_in_process(root: Path, steps: int, warmup: int, data: str, feedback: str | None, threads: int) -> dict:
    """:func:`end_to_end` of the code under ``root`` (this tree or a baseline's), in a fresh process."""
    import os
    import subprocess

    code = ("import sys, json, torch; sys.path.insert(0, sys.argv[1] + '/benchmarks'); sys.path.insert(0, sys.argv[1]); "
            "torch.set_num_threads(int(sys.argv[6])); from bench_learned import end_to_end; "
            "print('E2E ' + json.dumps(end_to_end(int(sys.argv[2]), int(sys.argv[3]), sys.argv[4], None if sys.argv[5] == '-' else sys.argv[5])))")
    env = {**os.environ, "MPF_ROOT": os.environ.get("MPF_ROOT", str(ROOT))}  # the store of this tree's data folder
    out = subprocess.run([sys.executable, "-c", code, str(root), str(steps), str(warmup), data, feedback or "-", str(threads)],
                         capture_output=True, text=True, env=env, cwd=str(root))
    line = next((ln for ln in out.stdout.splitlines() if ln.startswith("E2E ")), None)
    if out.returncode != 0 or line is None:
        raise RuntimeError(f"end-to-end run under {root} failed:\n{out.stderr[-3000:]}")
    return json.loads(line[4:])


def baseline_comparison(rev: str, rounds: int, steps: int, warmup: int, data: str, feedback: str | None, threads: int) -> dict:
    """Samples/s of the real training loop of revision ``rev`` and of this tree, alternated."""
    from side_by_side import revision_tree

    with revision_tree(rev) as tmp:
        sides: dict[str, list[float]] = {"baseline": [], "current": []}
        for r in range(rounds):
            for side, root in (("baseline", tmp), ("current", ROOT)):
                got = _e2e_in_process(root, steps, warmup, data, feedback, threads)["e2e_train_samples_per_s"]
                sides[side].append(got)
                print(f"round {r + 1}/{rounds} {side:<8}: {got:8.1f} samples/s (median step)")
    base, cur = statistics.median(sides["baseline"]), statistics.median(sides["current"])
    return {"baseline_rev": rev, "baseline_e2e_samples_per_s": base, "current_e2e_samples_per_s": cur,
            "e2e_speedup_vs_baseline": round(cur / base, 3), "baseline_rounds": sides["baseline"], "current_rounds": sides["current"]}


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--data", default="sumo_cologne8", help="configs/data/<name>.yaml gives the sizes")
    parser.add_argument("--batch-size", type=int, default=None, help="default: the data config's batch_size")
    parser.add_argument("--num-samples", type=int, default=20)
    parser.add_argument("--present", type=float, default=1.0, help="fraction of neighbour slots occupied (synthetic batch)")
    parser.add_argument("--feedback", choices=("mean", "sample"), default=None, help="default: the predictor config's")
    parser.add_argument("--e2e-steps", type=int, default=30, help="timed steps of the real training loop (0: skip)")
    parser.add_argument("--e2e-warmup", type=int, default=5)
    parser.add_argument("--baseline", default=None, help="git revision whose end-to-end loop is timed alternately with this tree's")
    parser.add_argument("--rounds", type=int, default=3, help="alternations with --baseline")
    parser.add_argument("--e2e-only", action="store_true", help="only the end-to-end figures (and the baseline's)")
    parser.add_argument("--default-malloc", action="store_true",
                        help="glibc's default malloc thresholds, not the ones python train.py sets (tune_malloc)")
    parser.add_argument("--checkpoint", default=None,
                        help="a training checkpoint (last.ckpt of a run) whose learned weights the model-alone figures use "
                             "(default: the initial weights)")
    parser.add_argument("--decoding-only", action="store_true",
                        help="only z_sample's decoding of distinct (agent, latent) pairs against every sample's own "
                             "stream, on the real val batch and the synthetic one")
    args = parser.parse_args()
    if args.repeats < 1:
        parser.error("--repeats must be >= 1")
    return args


def end_to_end_only(args: argparse.Namespace) -> dict:
    """``--e2e-only``: the end-to-end figures of this tree (and of ``--baseline``)."""
    results = {"torch_threads": args.threads, "data_config": args.data}
    if args.baseline:
        results.update(baseline_comparison(args.baseline, args.rounds, args.e2e_steps, args.e2e_warmup, args.data, args.feedback, args.threads))
        print(f"end to end: this tree {results['current_e2e_samples_per_s']:.1f} samples/s, {args.baseline} "
              f"{results['baseline_e2e_samples_per_s']:.1f}: {results['e2e_speedup_vs_baseline']:.3f}x")
    else:
        results.update(end_to_end(args.e2e_steps, args.e2e_warmup, args.data, args.feedback))
    return results


def synthetic_batch(args: argparse.Namespace):
    """The synthetic batch at the data config's sizes, ``--present`` of its neighbour slots occupied."""
    sizes = data_sizes(args.data)
    batch = make_synthetic_batch(args.batch_size or sizes["batch_size"], num_hist=sizes["num_hist"], horizon=sizes["horizon"],
                                 num_neighbors=sizes["num_neighbors"], num_lanes=sizes["num_lanes"],
                                 lane_points=sizes["lane_points"], seed=0)
    if args.present < 1.0:
        import dataclasses

        keep = torch.rand(batch.neigh_mask.shape, generator=torch.Generator().manual_seed(1)) < args.present
        batch = dataclasses.replace(batch, neigh_mask=batch.neigh_mask & keep, neigh_hist_mask=batch.neigh_hist_mask & keep[..., None])
    return batch


def describe(args: argparse.Namespace, batch, model: Trajectron) -> dict:
    """The settings the figures belong to (printed too)."""
    B, N = len(batch), args.num_samples
    results: dict[str, float | int | str] = {
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "data_config": args.data,
        "batch_size": B,
        "num_samples": N,
        "history_steps": batch.hist.shape[1],
        "horizon": batch.horizon,
        "num_neighbors": batch.neigh_mask.shape[1],
        "neighbors_present": round(float(batch.neigh_mask.float().mean()), 3),
        "num_lanes": batch.lane_mask.shape[1],
        "lane_points": batch.lanes.shape[2],
        "feedback": model.feedback,
        "repeats": args.repeats,
    }
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, B={B}, N={N}, T={batch.horizon}, "
          f"{results['num_neighbors']} neighbour slots ({results['neighbors_present']:.0%} present), "
          f"{results['num_lanes']} lanes x {results['lane_points']} points, feedback={model.feedback}, {args.repeats} timed runs")
    return results


def time_training(model: Trajectron, batch, repeats: int) -> dict:
    """Samples/s of one optimiser step of the model alone (loss, backward, value clip 1.0, Adam)."""
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    model.train()
    step = [0]

    def train_step():
        out = model.loss(batch, step[0])
        optimizer.zero_grad(set_to_none=True)
        out["loss"].backward()
        torch.nn.utils.clip_grad_value_(model.parameters(), 1.0)
        optimizer.step()
        step[0] += 1

    B = len(batch)
    t = median_seconds(train_step, repeats)
    print(f"training (model alone): {B / t:9.1f} samples/s ({1000 * t:.1f} ms per batch)")
    return {"train_samples_per_s": round(B / t, 1)}


def time_inference(model: Trajectron, batch, num_samples: int, repeats: int) -> dict:
    """Agents/s of ``sample`` in every mode (with and without ``gmm_mode``) and of ``log_prob``."""
    B, results = len(batch), {}
    model.eval()
    with torch.inference_mode():
        for mode in SAMPLE_MODES:
            for gmm in (False, True):
                t = median_seconds(lambda: model.sample(batch, num_samples, mode=mode, gmm_mode=gmm), repeats)
                key = f"infer_{mode}{'_gmm' if gmm else ''}_agents_per_s"
                results[key] = round(B / t, 1)
                print(f"sample mode={mode:<11} gmm_mode={gmm!s:<5}: {B / t:9.1f} agents/s ({1000 * t:.1f} ms)")
        t = median_seconds(lambda: model.log_prob(batch, batch.fut), repeats)
        results["log_prob_agents_per_s"] = round(B / t, 1)
        print(f"log_prob: {B / t:9.1f} agents/s ({1000 * t:.1f} ms)")
    results["infer_min_agents_per_s"] = min(v for k, v in results.items() if k.startswith("infer_"))
    return results


def time_distinct_decoding(model: Trajectron, batch, num_samples: int, repeats: int, label: str) -> dict:
    """``z_sample`` under ``feedback="mean"``: the decoder run on each distinct (agent, latent)
    pair once (what ``sample`` does) against every sample's own stream (``decode(x, z)``, the
    former way), the same draws ``z``, alternated call by call; the two give the same values
    (checked here to 1e-5). Also the whole ``sample`` call. Median ms of ``repeats``."""
    model.eval()
    B, N = len(batch), num_samples
    with torch.inference_mode():
        x = model.encode(batch)
        z = torch.multinomial(model.p_z_log_probs(x).exp(), N, replacement=True, generator=torch.Generator().manual_seed(0))
        _, control0 = model.initial_state(batch)
        T = batch.horizon
        distinct = torch.unique(torch.arange(B)[:, None] * model.num_latents + z).numel()
        calls = {"every_stream": lambda: model.decode(x, z, control0, T), "distinct": lambda: model._decode_distinct(x, z, control0, T)}
        for a, b in zip(calls["every_stream"](), calls["distinct"]()):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
        times = {k: [] for k in calls}
        for _ in range(repeats + 1):
            for k, fn in calls.items():
                t0 = time.perf_counter()
                fn()
                times[k].append(time.perf_counter() - t0)
        ms = {k: 1e3 * statistics.median(v[1:]) for k, v in times.items()}
        t_sample = median_seconds(lambda: model.sample(batch, N, mode="z_sample"), repeats)
    out = {f"{label}_distinct_pairs_per_agent": round(distinct / B, 2), f"{label}_decode_every_stream_ms": round(ms["every_stream"], 2),
           f"{label}_decode_distinct_ms": round(ms["distinct"], 2),
           f"{label}_decode_speedup": round(ms["every_stream"] / ms["distinct"], 3),
           f"{label}_z_sample_agents_per_s": round(B / t_sample, 1)}
    print(f"{label}: z_sample decoding, {distinct / B:.2f} distinct (agent, latent) pairs per agent of N = {N}: "
          f"{ms['distinct']:.1f} ms against {ms['every_stream']:.1f} ms for every sample's stream "
          f"({out[f'{label}_decode_speedup']:.2f}x); the whole sample call {B / t_sample:.0f} agents/s")
    return out


def decoding_only(args: argparse.Namespace, model: Trajectron) -> dict:
    """``--decoding-only``: :func:`time_distinct_decoding` on the real val batch of the default
    store (when it is built) and on the synthetic batch."""
    results = {"torch_threads": torch.get_num_threads(), "checkpoint": args.checkpoint, "feedback": model.feedback}
    if model.feedback != "mean":
        raise SystemExit("--decoding-only: z_sample decodes distinct pairs under feedback=mean only")
    try:
        from bench_rules import real_batch

        real = real_batch(args.batch_size or data_sizes(args.data)["batch_size"])
    except (FileNotFoundError, RuntimeError) as err:  # no store yet
        print(f"real batch skipped ({err}); build it with python train.py experiment=prepare_data")
    else:
        results.update(time_distinct_decoding(model, real, args.num_samples, args.repeats, "real"))
    results.update(time_distinct_decoding(model, synthetic_batch(args), args.num_samples, args.repeats, "synthetic"))
    return results


def main() -> None:
    args = parse_args()
    allocator_as_users_run(args.default_malloc, announce=True)
    torch.set_num_threads(args.threads)
    if args.e2e_only:
        print(json.dumps(end_to_end_only(args)))
        return
    torch.manual_seed(0)
    batch = synthetic_batch(args)
    model = Trajectron(**predictor_kwargs(args.feedback))
    if args.checkpoint:
        load_learned_weights(model, args.checkpoint)
    if args.decoding_only:
        print(json.dumps(decoding_only(args, model)))
        return
    results = describe(args, batch, model)
    results.update(time_training(model, batch, args.repeats))
    results.update(time_inference(model, batch, args.num_samples, args.repeats))
    if args.baseline:
        results.update(baseline_comparison(args.baseline, args.rounds, args.e2e_steps, args.e2e_warmup, args.data, args.feedback, args.threads))
    if args.e2e_steps > 0:
        e2e = end_to_end(args.e2e_steps, args.e2e_warmup, args.data, args.feedback)
        results.update(e2e)
        print(f"training end to end (experiment=train_learned, {e2e['e2e_timed_steps']} steps after {args.e2e_warmup} warm-up): "
              f"{e2e['e2e_train_samples_per_s']:9.1f} samples/s (median step; mean {e2e['e2e_train_samples_per_s_mean']:.1f})")
    print(json.dumps(results))


if __name__ == "__main__":
    main()
