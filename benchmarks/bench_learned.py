"""Throughput of the learned predictor (models.trajectron.Trajectron, default sizes).

Training: samples/s of one optimiser step (loss over all K latents, backward, value clip 1.0,
Adam) at B = 256 on a synthetic batch with 8 neighbours and the default lanes (6 x 20 points).
Inference: agents/s of ``sample`` at B = 256, N = 20, T = 8 in every mode (and gmm_mode), and
of ``log_prob``. Median of ``--repeats`` timed runs after one warm-up. The last line printed is
one JSON object with every figure.

    python benchmarks/bench_learned.py [--threads 2] [--repeats 5]
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from models.trajectron import SAMPLE_MODES, Trajectron  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from timing import median_time  # noqa: E402
from mpf_train.data.synthetic import make_synthetic_batch  # noqa: E402


def median_seconds(fn, repeats: int) -> float:
    return median_time(fn, repeats, warmup=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--num-samples", type=int, default=20)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    B, N = args.batch_size, args.num_samples
    # the default data config's lane slots (48 segments of 10 points) and the reference's 8 neighbours
    batch = make_synthetic_batch(B, num_hist=5, horizon=8, num_neighbors=8, num_lanes=48, lane_points=10, seed=0)
    model = Trajectron()
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    results: dict[str, float | int | str] = {
        "torch_threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "batch_size": B,
        "num_samples": N,
        "horizon": batch.horizon,
        "num_neighbors": batch.neigh_mask.shape[1],
        "num_lanes": batch.lane_mask.shape[1],
    }
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, B={B}, N={N}, T={batch.horizon}")

    model.train()
    step = [0]

    def train_step():
        out = model.loss(batch, step[0])
        optimizer.zero_grad(set_to_none=True)
        out["loss"].backward()
        torch.nn.utils.clip_grad_value_(model.parameters(), 1.0)
        optimizer.step()
        step[0] += 1

    t = median_seconds(train_step, args.repeats)
    results["train_samples_per_s"] = round(B / t, 1)
    print(f"training: {B / t:9.1f} samples/s ({1000 * t:.1f} ms per batch)")

    model.eval()
    with torch.inference_mode():
        for mode in SAMPLE_MODES:
            for gmm in (False, True):
                t = median_seconds(lambda: model.sample(batch, N, mode=mode, gmm_mode=gmm), args.repeats)
                key = f"infer_{mode}{'_gmm' if gmm else ''}_agents_per_s"
                results[key] = round(B / t, 1)
                print(f"sample mode={mode:<11} gmm_mode={gmm!s:<5}: {B / t:9.1f} agents/s ({1000 * t:.1f} ms)")
        t = median_seconds(lambda: model.log_prob(batch, batch.fut), args.repeats)
        results["log_prob_agents_per_s"] = round(B / t, 1)
        print(f"log_prob: {B / t:9.1f} agents/s ({1000 * t:.1f} ms)")
    infer = [v for k, v in results.items() if k.startswith("infer_")]
    results["infer_min_agents_per_s"] = min(infer)
    print(json.dumps(results))


if __name__ == "__main__":
    main()
