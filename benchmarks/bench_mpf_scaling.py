"""How MPF's cost grows with the batch B, the RH tree's K leaves and the N samples.

Each configuration runs in a fresh process (so one's peak memory does not hide another's): real
episodes of the default data config's validation split (16 neighbour slots, 48 lanes), ``W``
steps each, MPF (learned + RH + fuser, ``MPF.forward`` with the default ``max_batch = 256``)
timed as the median of ``--repeats`` calls. Sizes: B in {1, 64, 256, 1024} at the defaults
(K = 100, N = 20), K in {25, 100, 400} (``max_children`` 5, 10, 20 per stage) and N in {20, 100}
at B = 256.

Memory: on CPU the peak resident set of the process during the timed calls above its resident
set just before them (``/proc/self/clear_refs`` resets the peak; the store's memory-mapped
pages read before the reset are not counted; the untimed first call is included); on CUDA ``torch.cuda.max_memory_allocated``.

Usage: ``python benchmarks/bench_mpf_scaling.py [--device cpu] [--threads 2] [--repeats 3]
[--steps 8] [--quick]``; prints a Markdown table, then one JSON line with every row.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
GRID = [dict(B=b, K=100, N=20) for b in (1, 64, 256, 1024)] + \
       [dict(B=256, K=k, N=20) for k in (25, 400)] + [dict(B=256, K=100, N=100)]
CHILDREN = {25: 5, 100: 10, 400: 20}


def _rss_kib(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    return 0


def one(args) -> dict:
    """One configuration, in this process."""
    import torch

    sys.path.insert(0, str(HERE))
    sys.path.insert(0, str(HERE.parent))
    from bench_mpf import datamodule, episode_batch
    from models.fusion import MPF, Fuser
    from models.rh_config import RHTreeConfig
    from models.rh_predictor import RHPredictor
    from models.trajectron import Trajectron
    from timing import median_time

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    device = torch.device(args.device)
    dm = datamodule()
    eb = episode_batch(dm, args.B, args.steps).to(device)
    steps = int(eb.mask.sum())
    rh = RHPredictor(tree=RHTreeConfig(max_children=CHILDREN[args.K])).eval().to(device)
    mpf = MPF({"learned": Trajectron().eval().to(device), "rh": rh}, Fuser(), num_samples=args.N,
              sample_kwargs={"learned": {"mode": "z_sample"}}, max_batch=256).to(device)
    gen = lambda: torch.Generator(device=device).manual_seed(0)  # noqa: E731
    with torch.no_grad():
        if device.type == "cuda":
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
            base = torch.cuda.memory_allocated()
        else:
            Path("/proc/self/clear_refs").write_text("5")  # reset the peak resident set
            base = _rss_kib("VmRSS") * 1024
        mpf(eb, gen())  # warm-up (counted in the peak: the first call allocates the working memory)
        t = median_time(lambda: (mpf(eb, gen()), device.type == "cuda" and torch.cuda.synchronize()), args.repeats)
        peak = torch.cuda.max_memory_allocated() if device.type == "cuda" else _rss_kib("VmHWM") * 1024
        branches = rh.branch_distribution(eb.samples.index((slice(None), 0)))  # after the peak: not counted
        leaves = int(branches.log_probs.shape[-1])  # branches per agent (padded)
        feasible = float(branches.valid.sum(-1).float().mean())  # of them valid, mean over agents
    return {"B": int(eb.mask.shape[0]), "W": int(eb.mask.shape[1]), "K": args.K, "leaves": leaves, "mean_valid": feasible, "N": args.N,
            "agent_steps": steps, "agent_steps_per_s": steps / t, "s_per_call": t,
            "peak_extra_MiB": max(peak - base, 0) / 2**20, "device": str(device), "threads": args.threads}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--steps", type=int, default=8)
    ap.add_argument("--quick", action="store_true", help="B = 1 and 64 only (a smoke run)")
    ap.add_argument("--B", type=int)
    ap.add_argument("--K", type=int)
    ap.add_argument("--N", type=int)
    args = ap.parse_args()
    if args.B is not None:  # a child: one configuration
        print(json.dumps(one(args)))
        return
    rows = []
    for g in GRID[:2] if args.quick else GRID:
        cmd = [sys.executable, __file__, "--device", args.device, "--threads", str(args.threads), "--repeats",
               str(args.repeats), "--steps", str(args.steps), "--B", str(g["B"]), "--K", str(g["K"]), "--N", str(g["N"])]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            raise SystemExit(f"{g} failed:\n{proc.stderr[-3000:]}")
        rows.append(json.loads(proc.stdout.strip().splitlines()[-1]))
        r = rows[-1]
        print(f"B={r['B']:5d} K={r['K']:4d} N={r['N']:4d}: {r['agent_steps_per_s']:9.0f} agent-steps/s, "
              f"{r['s_per_call']:.3f} s per call, peak +{r['peak_extra_MiB']:.0f} MiB", flush=True)
    mem = "peak GPU memory allocated (MiB)" if args.device.startswith("cuda") else "peak RSS above start (MiB)"
    print(f"\n| B | K (leaves) | N | agent-steps per call | agent-steps/s | s per call | {mem} |")
    print("|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['B']} | {r['K']} ({r['leaves']}) | {r['N']} | {r['agent_steps']:,} | {r['agent_steps_per_s']:,.0f} | "
              f"{r['s_per_call']:.3f} | {r['peak_extra_MiB']:,.0f} |")
    print(json.dumps({"device": args.device, "threads": args.threads, "rows": rows}))


if __name__ == "__main__":
    main()
