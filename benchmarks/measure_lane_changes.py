"""Where the RH predictor's lane-change branches end, and how much they weigh.

On ``--samples`` validation samples of the default data config (SUMO cologne8, evenly spaced
over the split; the store is built on first use), with the RH predictor of
``configs/predictor/rh.yaml`` in eval mode:

- per route hypothesis, the distance (m) of every valid lane-change leaf's end point (a leaf
  whose last terminal is a lane terminal on the lane to the right or the left) to the nearest
  lane centre of the sample's lane map (every lane slot, not only the route's): median, 90th
  percentile and the share more than 1 m off; the same for lane-keeping leaves (last terminal a
  lane terminal on the followed lane) for comparison;
- the probability mass on leaves with a lane-change terminal (mean over agents) and the share of
  agents with at least one valid such leaf;
- the ground truth: the share of samples whose agent moves onto a neighbouring lane within the
  horizon (:mod:`mpf_train.data.lane_changes`) where the
  store carries the lane topology.

With ``--slice``: the RH predictor's mean ADE / minADE (N = 20) on every validation sample whose
agent changes lanes within the horizon and on ``--others`` samples evenly spaced over the rest
(the flags from the store's ``track_lane_change``, or ``--flags`` for a store without them: the
samples of one source and store parameters are the same in every store version).

With ``--scenes PATH``: only the lane-change slice of an evaluation's ``scenes.parquet`` (every
row of its table; the scenes flagged through their samples), for an evaluation whose scene table
has no ``lane_change`` column.

Usage: ``python benchmarks/measure_lane_changes.py [--samples 1024] [--store PATH] [--slice]
[--scenes PATH]``; the last line is one JSON object with every figure.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import mpf_train  # noqa: E402,F401  (registers the config schema)
from models.spline_tree import LANE  # noqa: E402


def rh_predictor():
    """The RH predictor of the default model config (``configs/predictor/rh.yaml``), eval mode."""
    from hydra import compose, initialize_config_dir
    from hydra.utils import instantiate

    with initialize_config_dir(str(ROOT / "configs"), version_base="1.3"):
        cfg = compose("train", overrides=[f"paths.root_dir={ROOT}", "hydra.runtime.output_dir=/tmp"])
    return instantiate(cfg.model.rh).eval(), cfg


def val_samples(cfg, n: int, store: str | None):
    """``n`` validation samples evenly spaced over the split, and the split."""
    from hydra.utils import instantiate

    from mpf_train.data.datamodule import SampleDataset
    from mpf_train.data.store import Store

    if store is None:
        dm = instantiate(cfg.data)
        dm.prepare_data()
        dm.setup("test")
        ds = dm.sample_dataset("val")
    else:
        ds = SampleDataset(Store.open(store).split("val"))
    ids = np.linspace(0, len(ds) - 1, min(n, len(ds))).astype(int)
    return ds.__getitems__(ids), ds


def nearest_lane_distance(points: torch.Tensor, batch) -> torch.Tensor:
    """``[B, Q]`` distance (m) of ``points [B, Q, 2]`` to the nearest point of any used lane
    slot's centre polyline (segments clamped at their ends)."""
    pa, pb = batch.lanes[:, None, :, :-1, :2], batch.lanes[:, None, :, 1:, :2]  # [B, 1, L, P - 1, 2]
    seg = pb - pa
    rel = points[:, :, None, None] - pa  # [B, Q, L, P - 1, 2]
    t = ((rel * seg).sum(-1) / (seg * seg).sum(-1).clamp_min(1e-12)).clamp(0, 1)
    d = torch.linalg.vector_norm(rel - t[..., None] * seg, dim=-1).amin(-1)  # [B, Q, L]
    return torch.where(batch.lane_mask[:, None], d, torch.full_like(d, float("inf"))).amin(-1)


def leaf_figures(model, batch) -> dict:
    with torch.no_grad():
        dist = model.branch_distribution(batch)
    tree = dist.tree
    C = len(model.tree.lane_change)
    last_kind, last_cand = tree.kinds[..., -1], tree.candidate[..., -1]
    change = model.tree.lane_change[((last_cand - 2) % C).clamp(0, C - 1)]  # [B, K] of the last terminal
    lane_leaf = dist.valid & (last_kind == LANE)
    any_stage = model.tree.lane_change[((tree.candidate - 2) % C).clamp(0, C - 1)].ne(0) & (tree.kinds == LANE)
    change_leaf = dist.valid & any_stage.any(-1)
    end = dist.trajectories[..., -1, :2]  # [B, K, 2]
    d = nearest_lane_distance(end, batch)  # [B, K]
    out: dict = {"agents": int(len(batch))}
    for h in range(model.num_lane_hypotheses):
        hyp = tree.hypothesis[..., -1] == h
        for name, sel in (("lane_change", lane_leaf & hyp & (change != 0)), ("lane_keep", lane_leaf & hyp & (change == 0))):
            x = d[sel].numpy()
            out[f"h{h}_{name}_leaves"] = int(sel.sum())
            if len(x):
                out[f"h{h}_{name}_median_m"] = round(float(np.median(x)), 3)
                out[f"h{h}_{name}_p90_m"] = round(float(np.quantile(x, 0.9)), 3)
                out[f"h{h}_{name}_over_1m"] = round(float((x > 1.0).mean()), 3)
    p = dist.log_probs.exp()
    out["lane_change_mass"] = round(float((p * change_leaf).sum(-1).mean()), 5)
    out["agents_with_lane_change_leaf"] = round(float(change_leaf.any(-1).float().mean()), 4)
    return out


def ground_truth(batch) -> dict:
    """Real lane changes within the horizon of the same samples (``batch.lane_change``, where the
    store carries the lane topology)."""
    flag = getattr(batch, "lane_change", None)
    if flag is None:
        return {}
    return {"samples_changing_lane": int(flag.sum()), "share_changing_lane": round(float(flag.float().mean()), 4)}


def slice_figures(model, ds, flags: np.ndarray, others: int, batch_size: int = 256) -> dict:
    """The RH predictor's mean ADE / minADE (m, N = 20 samples, seed 0) on every validation
    sample whose agent changes lanes within the horizon (``flags [S]``) and on ``others``
    samples evenly spaced over the rest."""
    from models.batch import AgentBatch
    from mpf_train.metrics import displacement_errors

    changing = np.flatnonzero(flags)
    rest = np.flatnonzero(~flags)
    rest = rest[np.linspace(0, len(rest) - 1, min(others, len(rest))).astype(int)]
    out = {}
    for name, ids in (("lane_change", changing), ("other", rest)):
        errs = {"ade": [], "min_ade": []}
        for a in range(0, len(ids), batch_size):
            batch: AgentBatch = ds.__getitems__(ids[a:a + batch_size])
            with torch.no_grad():
                pred = model.sample(batch, 20, torch.Generator().manual_seed(a))
            e = displacement_errors(pred, batch)
            for k in errs:
                errs[k].append(e[k][e["valid"]])
        out[f"{name}_samples"] = int(len(ids))
        for k, v in errs.items():
            out[f"{name}_{k}"] = round(float(torch.cat(v).mean()), 4)
    return out


def scenes_slice(path: str, split, flags: np.ndarray) -> dict:
    """The lane-change slice (:func:`mpf_train.report.lane_change_slice`) of an evaluation's
    ``scenes.parquet`` (e.g. one written before the scene table had a ``lane_change`` column),
    each scene flagged by its sample ``(recording, agent, t)`` in ``split``."""
    from mpf_train.report import lane_change_slice, read_scenes

    scenes = read_scenes(path)
    smp = np.asarray(split["samples"]).astype(np.int64)
    key = lambda r, a, t: (r << 42) | (a << 21) | t  # noqa: E731
    sample_keys = key(smp[:, 0], smp[:, 1], smp[:, 2])
    order = np.argsort(sample_keys)
    want = key(*(np.asarray(scenes[c]).astype(np.int64) for c in ("recording", "agent", "t")))
    pos = np.searchsorted(sample_keys[order], want)
    if not (sample_keys[order][np.minimum(pos, len(order) - 1)] == want).all():
        raise SystemExit(f"{path}: scenes that are no sample of the split")
    scenes["lane_change"] = flags[order[pos]]
    rows = sorted({k.split("/")[0] for k in scenes if k.endswith("/min_ade")})
    return lane_change_slice(scenes, rows)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--samples", type=int, default=1024)
    ap.add_argument("--store", default=None, help="a store folder (default: the default data config's store)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--slice", action="store_true",
                    help="also the RH ADE / minADE on every validation sample that changes lanes vs --others others")
    ap.add_argument("--others", type=int, default=1024)
    ap.add_argument("--scenes", default=None,
                    help="an evaluation's scenes.parquet: print its lane-change slice (every row), the scenes "
                         "flagged by the validation split's lane changes (of --store's store, or --flags)")
    ap.add_argument("--flags", default=None,
                    help="a .npy of the per-sample lane-change flags to use (a --slice run on a store that carries "
                         "them writes logs/measure_lane_changes/<store>-val-lane_change_flags.npy)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    model, cfg = rh_predictor()
    if args.scenes is not None:
        _, ds = val_samples(cfg, 1, args.store)
        split = ds.assembler.split
        if args.flags is not None:
            flags = np.load(args.flags)
        else:
            from mpf_train.data.lane_changes import sample_lane_changes

            flags = sample_lane_changes(split, np.arange(split.num_samples))
        print(json.dumps(scenes_slice(args.scenes, split, flags.astype(bool))))
        return
    batch, ds = val_samples(cfg, args.samples, args.store)
    out = leaf_figures(model, batch)
    out.update(ground_truth(batch))
    if args.slice:
        split = ds.assembler.split
        if args.flags is not None:
            flags = np.load(args.flags)
        else:
            from mpf_train.data.lane_changes import sample_lane_changes

            flags = sample_lane_changes(split, np.arange(split.num_samples))
            out_dir = ROOT / "logs" / "measure_lane_changes"
            out_dir.mkdir(parents=True, exist_ok=True)
            np.save(out_dir / f"{Path(split.path).parent.name}-val-lane_change_flags.npy", flags)
        if len(flags) != split.num_samples:
            raise SystemExit(f"--flags has {len(flags)} samples, the split {split.num_samples}")
        out.update(slice_figures(model, ds, flags.astype(bool), args.others))
    for k, v in out.items():
        print(f"{k:>40}: {v}")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
