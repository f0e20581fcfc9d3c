"""Side-by-side timing of this tree and another revision of the project, call by call.

``python benchmarks/bench_rules.py --baseline <rev>`` and ``python benchmarks/bench_mpf.py
--baseline <rev>`` use it: the revision is extracted with ``git archive`` into a temporary folder,
and each side (the revision and this tree) runs in its own fresh process (:func:`worker_main`,
this file run as a script with ``--root`` the code to import), with its own data store: the
store's format changes between revisions (e.g. the lane neighbours added after f839f78), so the
revision builds its own from the same data config (``paths.root_dir`` = the temporary folder;
about 20 s for SUMO cologne8) and this tree uses its own. The parent then asks the two
processes alternately for one timed call each (``rounds`` pairs, the first side alternating
between rounds), so both see the same phases of a machine whose speed drifts; it reports each
side's median, every round's ratio and their median.

The worker uses only interfaces every revision since f839f78 has (``RHPredictor()``,
``sample``, ``make_synthetic_batch``, the datamodule's ``sample_dataset`` /
``episode_dataloader``, ``MPFModule.evaluate_episodes``), and reports a fingerprint of its real
batch (a hash per field) so that the parent can say whether both sides timed the same samples.
"""
from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------------------------- the parent
@contextlib.contextmanager
def revision_tree(rev: str):
    """A temporary folder holding the files of git revision ``rev`` of this repository."""
    with tempfile.TemporaryDirectory(prefix="bench_baseline_") as tmp:
        archive = subprocess.run(["git", "-C", str(ROOT), "archive", rev], capture_output=True, check=True).stdout
        subprocess.run(["tar", "-x", "-C", tmp], input=archive, check=True)
        yield Path(tmp)


class Worker:
    """One side's process: ``request(line)`` sends a command and returns its JSON reply."""

    def __init__(self, root: Path, args: list[str], threads: int):
        env = {**os.environ, "MPF_ROOT": str(root), "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
        self.root = root
        self.proc = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--root", str(root),
                                      "--threads", str(threads), *args],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env, cwd=str(root))
        self.info = self._reply()

    def _reply(self) -> dict:
        for line in self.proc.stdout:
            if line.startswith("REPLY "):
                return json.loads(line[6:])
        raise RuntimeError(f"the benchmark worker under {self.root} ended (exit {self.proc.wait()}); its stderr is above")

    def request(self, command: str) -> dict:
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()
        return self._reply()

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.proc.stdin.write("quit\n")
            self.proc.stdin.flush()
        self.proc.wait(timeout=60)


def alternate(workers: dict[str, Worker], command: str, rounds: int, key: str = "seconds") -> dict[str, list[float]]:
    """``rounds`` pairs of one ``command`` per side, the first side alternating: ``{side: [key]}``."""
    names = list(workers)
    out: dict[str, list[float]] = {n: [] for n in names}
    for r in range(rounds):
        for name in (names if r % 2 == 0 else names[::-1]):
            out[name].append(float(workers[name].request(command)[key]))
    return out


def summary(rate_base: list[float], rate_cur: list[float]) -> dict:
    """Medians of the rates of both sides, each round's ratio (current / baseline) and their median."""
    ratios = [c / b for b, c in zip(rate_base, rate_cur)]
    return {"baseline": statistics.median(rate_base), "current": statistics.median(rate_cur),
            "ratio_of_medians": statistics.median(rate_cur) / statistics.median(rate_base),
            "round_ratios": [round(x, 3) for x in ratios], "median_round_ratio": statistics.median(ratios),
            "baseline_rounds": [round(x, 1) for x in rate_base], "current_rounds": [round(x, 1) for x in rate_cur]}


def same_samples(a: dict, b: dict) -> dict:
    """Which fields of the two sides' real batches are equal (the fields both have)."""
    common = sorted(set(a) & set(b))
    return {"equal": [k for k in common if a[k] == b[k]], "different": [k for k in common if a[k] != b[k]],
            "only_current": sorted(set(b) - set(a)), "only_baseline": sorted(set(a) - set(b))}


# ---------------------------------------------------------------------------------- the worker
def _datamodule(root: Path):
    from hydra import compose, initialize_config_dir
    from hydra.utils import instantiate

    import mpf_train  # noqa: F401  (registers the config schema and resolvers of its revision)

    with initialize_config_dir(str(root / "configs"), version_base="1.3"):
        cfg = compose("train", overrides=[f"paths.root_dir={root}", "hydra.runtime.output_dir=/tmp"])
    dm = instantiate(cfg.data)
    dm.prepare_data()  # builds this side's store on first use
    dm.setup("test")
    return dm


def _fingerprint(batch) -> dict[str, str]:
    import dataclasses

    import torch

    out = {}
    for f in dataclasses.fields(batch):
        v = getattr(batch, f.name)
        if isinstance(v, torch.Tensor):
            out[f.name] = hashlib.sha1(torch.nan_to_num(v.double()).numpy().tobytes()).hexdigest()[:12]
    return out


def _real_batch(dm, B: int):
    import numpy as np

    ds = dm.sample_dataset("val")
    return ds.__getitems__(np.linspace(0, len(ds) - 1, B).astype(int))


def _mpf_module(learned, rh, max_batch):
    import inspect

    from models.constant_velocity import ConstantVelocity
    from models.fusion import Fuser
    from mpf_train.module import MPFModule

    sampling = {"sample_kwargs": {"learned": {"mode": "z_sample"}}, "max_batch": max_batch}
    kwargs = {"sampling": sampling} if "sampling" in inspect.signature(MPFModule.__init__).parameters else sampling
    return MPFModule(learned=learned, rh=rh, cv=ConstantVelocity(), fuser=Fuser(num_predictors=2), num_samples=20,
                     **kwargs).eval()


def _rh_side(args, dm, rh, info: dict) -> dict:
    """The ``rh`` worker's batches (synthetic and real), each called once untimed; ``info`` gets
    their first-call times, valid-leaf fractions and the real batch's fingerprint."""
    import torch

    from mpf_train.data.synthetic import make_synthetic_batch

    batches = {"synthetic": make_synthetic_batch(args.batch, num_neighbors=args.neighbours, horizon=8, seed=0),
               "real": _real_batch(dm, args.batch)}
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for name, b in batches.items():
            t0 = time.perf_counter()
            dist = rh.branch_distribution(b)
            rh.sample(b, args.num_samples, generator=gen)
            info[f"{name}_first_call_seconds"] = round(time.perf_counter() - t0, 3)
            info[f"{name}_valid_fraction"] = round(float(dist.valid.float().mean()), 4)
            valid = dist.route.valid
            info[f"{name}_second_hypothesis_valid"] = round(float(valid[:, 1:].float().mean()), 4) if valid.shape[1] > 1 else 0.0
    info["real_fingerprint"] = _fingerprint(batches["real"])
    info["real_lanes"] = int(batches["real"].lanes.shape[1])
    return batches


def _evaluate_side(args, dm, rh):
    """The ``evaluate`` worker's loop: ``evaluate()`` times ``--eval-batches`` batches of the
    validation episode loader (after one untimed) through ``MPFModule.evaluate_episodes``."""
    import torch

    from models.trajectron import Trajectron

    learned = Trajectron().eval()
    if args.learned_checkpoint:  # a trained run's weights (the same names in every revision since f839f78)
        from timing import load_learned_weights

        load_learned_weights(learned, args.learned_checkpoint)
    module = _mpf_module(learned, rh, 256)
    loader = dm.episode_dataloader("val")

    def evaluate() -> dict:
        with torch.no_grad():
            it = iter(loader)
            next(it)
            t0, seen = time.perf_counter(), 0
            for i in range(args.eval_batches):
                batch = next(it)
                module.evaluate_episodes(batch, i)
                seen += int(batch.mask.sum())
            return {"seconds": time.perf_counter() - t0, "agent_steps": seen}

    return evaluate


def worker_main(argv=None) -> None:
    """The worker: load the code under ``--root``, its batches and predictors, reply with its
    settings, then answer ``rh real`` / ``rh synthetic`` (one timed ``RHPredictor.sample``) and
    ``evaluate`` (one timed evaluation loop) until ``quit``."""
    ap = argparse.ArgumentParser()
    ap.add_argument("--root", required=True)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--num-samples", type=int, default=20)
    ap.add_argument("--neighbours", type=int, default=16)
    ap.add_argument("--what", default="rh", choices=("rh", "evaluate"))
    ap.add_argument("--eval-batches", type=int, default=6)
    ap.add_argument("--learned-checkpoint", default=None, help="evaluate: the learned weights of this training checkpoint")
    ap.add_argument("--default-malloc", action="store_true", help="glibc's defaults even where the revision's train.py tunes them")
    args = ap.parse_args(argv)
    root = Path(args.root).resolve()
    sys.path.insert(0, str(root))
    from timing import allocator_as_users_run

    malloc = allocator_as_users_run(args.default_malloc)  # the revision's own setting (none before it existed)
    import torch

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    import models.rh_predictor
    from models.rh_predictor import RHPredictor

    if not Path(models.rh_predictor.__file__).resolve().is_relative_to(root):
        raise RuntimeError(f"the worker for {root} imported {models.rh_predictor.__file__}")
    t0 = time.perf_counter()
    dm = _datamodule(root)
    info: dict = {"root": str(root), "data_seconds": round(time.perf_counter() - t0, 1), "threads": torch.get_num_threads(),
                  "tune_malloc": malloc["tune_malloc"]}
    rh = RHPredictor().eval()
    if args.what == "rh":
        batches = _rh_side(args, dm, rh, info)
    else:
        evaluate = _evaluate_side(args, dm, rh)
        first = evaluate()  # warm-up
        info.update(first_loop_seconds=round(first["seconds"], 2), agent_steps=first["agent_steps"])
    print("REPLY " + json.dumps(info), flush=True)
    for line in sys.stdin:
        cmd = line.split()
        if not cmd or cmd[0] == "quit":
            break
        if cmd[0] == "rh":
            b = batches[cmd[1]]
            gen = torch.Generator().manual_seed(0)
            with torch.no_grad():
                t0 = time.perf_counter()
                rh.sample(b, args.num_samples, generator=gen)
                dt = time.perf_counter() - t0
            reply = {"seconds": dt, "rate": len(b) / dt}
        else:
            reply = evaluate()
            reply["rate"] = reply["agent_steps"] / reply["seconds"]
        print("REPLY " + json.dumps(reply), flush=True)


if __name__ == "__main__":
    worker_main()
