"""Data-layer figures (issue targets in brackets); the last line printed is one JSON object.

1. ``cologne8``, one simulated hour: simulate + build the store + index, wall seconds [<= 60].
2. Sample batches (B = 256) from the warm store, samples/s: in the main process [>= 25,000]
   and through the DataLoader with 2 workers. Median of several runs.
3. ``ingolstadt21``, one simulated hour (~2 M agent-steps): peak resident memory of a fresh
   process that simulates and builds the store [<= 2 GB], and the store's track rows against
   the frames x agents cells a dense layout would hold.

Usage: ``python benchmarks/bench_data.py [--skip-ingolstadt] [--repeats 5]``
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from mpf_train.data.datamodule import MPFDataModule, SampleDataset  # noqa: E402
from mpf_train.data.datamodule_config import DataLoaderConfig  # noqa: E402
from mpf_train.data.store import get_or_build  # noqa: E402
from mpf_train.data.sumo import SumoSource  # noqa: E402

SPLITS = {"train": [0.0, 2400.0], "val": [2460.0, 3000.0], "test": [3060.0, 3600.0]}


def build_hour(network: str, root: str) -> tuple[float, dict]:
    t0 = time.perf_counter()
    store = get_or_build(SumoSource(network=network, duration=3600.0, splits=SPLITS, seed=42), root)
    return time.perf_counter() - t0, store.stats()


def child_peak(network: str) -> None:
    """Run in a fresh process: build one hour of ``network``, print peak RSS (bytes) as JSON."""
    with tempfile.TemporaryDirectory() as tmp:
        seconds, stats = build_hour(network, tmp)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    steps = sum(s["agent_steps"] for s in stats.values())
    rows = sum(s["track_rows"] for s in stats.values())
    print(json.dumps({"seconds": seconds, "peak_bytes": peak, "agent_steps": steps, "track_rows": rows}))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--batches", type=int, default=40)
    ap.add_argument("--skip-ingolstadt", action="store_true")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child_peak(args.child)
        return
    torch.set_num_threads(2)
    out: dict = {"machine": f"{os.cpu_count()} CPU cores", "torch_threads": torch.get_num_threads()}
    with tempfile.TemporaryDirectory() as tmp:
        seconds, stats = build_hour("cologne8", tmp)
        out["cologne8_hour_build_s"] = round(seconds, 2)
        out["cologne8_agent_steps"] = sum(s["agent_steps"] for s in stats.values())
        out["cologne8_train_samples"] = stats["train"]["scenes"]
        print(f"cologne8 1 h: simulate + store + index {seconds:.1f} s, {out['cologne8_agent_steps']:,} agent-steps")

        dm = MPFDataModule(SumoSource(network="cologne8", duration=3600.0, splits=SPLITS, seed=42), store_dir=tmp,
                           loader=DataLoaderConfig(batch_size=256))
        dm.setup()
        ds = SampleDataset(dm.split("train"), dm.sample_params)
        rng = np.random.default_rng(0)
        batches = [rng.integers(0, len(ds), 256) for _ in range(args.batches)]
        ds.__getitems__(batches[0])  # warm the page cache
        rates = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            for ids in batches:
                ds.__getitems__(ids)
            rates.append(len(batches) * 256 / (time.perf_counter() - t0))
        out["samples_per_s_main_process"] = round(statistics.median(rates))
        print(f"sample assembly, main process: median {out['samples_per_s_main_process']:,} samples/s (B=256, {args.repeats} runs)")

        dm.num_workers = 2
        loader = dm.train_dataloader()
        rates = []
        it = iter(loader)
        next(it)  # start the workers
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            for _ in range(args.batches):
                next(it)
            rates.append(args.batches * 256 / (time.perf_counter() - t0))
        del it, loader
        out["samples_per_s_2_workers"] = round(statistics.median(rates))
        print(f"sample assembly, DataLoader 2 workers: median {out['samples_per_s_2_workers']:,} samples/s")

    if not args.skip_ingolstadt:
        res = subprocess.run([sys.executable, __file__, "--child", "ingolstadt21"], capture_output=True, text=True, check=True)
        child = json.loads(res.stdout.strip().splitlines()[-1])
        out["ingolstadt21_hour_build_s"] = round(child["seconds"], 1)
        out["ingolstadt21_agent_steps"] = child["agent_steps"]
        out["ingolstadt21_peak_rss_gb"] = round(child["peak_bytes"] / 1e9, 2)
        out["ingolstadt21_track_rows"] = child["track_rows"]
        print(f"ingolstadt21 1 h: {child['agent_steps']:,} agent-steps, build {child['seconds']:.1f} s, peak RSS {out['ingolstadt21_peak_rss_gb']} GB")
    out["targets"] = {"cologne8_hour_build_s": "<= 60", "samples_per_s_main_process": ">= 25000", "ingolstadt21_peak_rss_gb": "<= 2"}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
