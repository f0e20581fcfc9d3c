"""The RH predictor's outputs for three settings, recorded from its flat constructor in
tests/rh_reference.json (:func:`record_reference`): the parameters and buffers (names, order,
values); on a synthetic batch with one lane-free agent the tree (validity, terminal kinds,
candidates), rewards, log-probabilities, the density of the true future, samples and the
gradients of the log-likelihood in training mode; on a batch of 64 agents (the tree's two-pass
stages) the tree and log-probabilities."""
from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import pytest
import torch

from models.rh_predictor import RHPredictor
from mpf_train.data.synthetic import make_synthetic_batch

ROOT = Path(__file__).resolve().parents[1]
REFERENCE_PATH = Path(__file__).parent / "rh_reference.json"

#: the settings the reference was recorded with, as flat keyword arguments: between them every
#: former argument takes a value other than its default
FLAT = {
    "default": {},
    "changed": dict(
        hierarchy=str(ROOT / "configs/rules/no_speed_limit.yaml"), temperature=0.5, learn_temperature=False,
        num_lane_hypotheses=1, route_depth=4, route_points=24, route_back=3.0, lane_max_distance=5.0,
        lane_max_heading=0.6, lane_heading_weight=1.5, max_children=(6, 5), lane_accels=(-2.0, 0.0, 1.0),
        grid_offsets=(-1.0, 0.0, 1.0), v_max=20.0, max_lateral_accel=8.0, max_curvature=0.2, accel_penalty=0.2,
        offset_penalty=0.5, heading_penalty=1.5, lane_change_penalty=1.0, brake_prior=2.9, dedup_tolerance=0.3,
        importance_weight=0.5, branch_prior="tree", smooth_reward=True, gumbel_temperature=0.5,
        stl_approx="logsumexp", stl_temperature=0.2, density_sigma=0.3, density_sigma_rate=0.5,
        learn_density_sigma=False,
    ),
    "three_stages": dict(
        num_stages=3, max_children=[4, 4, 3], branch_prior="tree", lane_changes=(0, 1), grid_accels=(-0.5, 0.0, 0.5),
        grid_heading_changes=(-0.2, 0.0, 0.2), brake_decel=-5.0, v_min=-1.0, max_heading=2.0, a_min=-5.0, a_max=3.0,
        max_yaw_rate=6.0, train_smooth_reward=False,
    ),
}


def _batch():
    """8 synthetic agents, the last one without lanes (the lane-free tree)."""
    batch = make_synthetic_batch(batch_size=8, seed=3)
    mask = batch.lane_mask.clone()
    mask[7] = False
    return dataclasses.replace(batch, lane_mask=mask)


def _large_batch():
    """64 synthetic agents: enough nodes (640 in the second stage) for the tree's two-pass stages."""
    return make_synthetic_batch(batch_size=64, seed=11)


def _per_agent(x: torch.Tensor) -> list[float]:
    """Sum of the finite entries of ``x [B, ...]`` per agent (float64)."""
    x = x.detach().double().reshape(x.shape[0], -1)
    return torch.where(torch.isfinite(x), x, torch.zeros_like(x)).sum(-1).tolist()


def _bits(mask: torch.Tensor) -> list[str]:
    """``[B, K]`` booleans as one string of 0 / 1 per agent."""
    return ["".join("1" if v else "0" for v in row) for row in mask.tolist()]


def record(model: RHPredictor) -> dict:
    """What the reference holds for ``model`` (see the module doc)."""
    out = {"parameters": [n for n, _ in model.named_parameters()],
           "state": {k: v.double().flatten().tolist() for k, v in model.state_dict().items()}}
    batch = _batch()
    model.eval()
    with torch.no_grad():
        dist = model.branch_distribution(batch)
        pred = model.sample(batch, 5, generator=torch.Generator().manual_seed(4))
        log_prob = model.log_prob(batch, batch.fut, batch.fut_mask)
    tree = dist.tree
    steps = torch.arange(1, tree.kinds.shape[-1] + 1)
    leaves = torch.arange(1, tree.kinds.shape[1] + 1)[:, None]
    out["eval"] = {
        "num_children": list(tree.num_children), "valid": _bits(dist.valid), "lane_free": dist.lane_free.tolist(),
        "no_feasible": dist.no_feasible.tolist(), "off_map": dist.off_map.tolist(), "rule_mask": dist.rule_mask.tolist(),
        "kinds": ["".join(str(k) for k in row) for row in tree.kinds.reshape(tree.kinds.shape[0], -1).tolist()],
        "candidate_checksum": (tree.candidate * steps * leaves).sum((1, 2)).tolist(),
        "hypothesis_checksum": ((tree.hypothesis + 1) * steps * leaves).sum((1, 2)).tolist(),
        "trajectories": _per_agent(dist.trajectories), "trajectories_abs": _per_agent(dist.trajectories.abs()),
        "speeds": _per_agent(dist.speeds), "importance": _per_agent(tree.importance),
        "robustness": _per_agent(dist.robustness), "rewards": _per_agent(dist.rewards),
        "log_probs": _per_agent(dist.log_probs), "log_probs_weighted": _per_agent(dist.log_probs * leaves[:, 0]),
        "log_prob": log_prob.double().tolist(), "samples": _per_agent(pred.positions),
        "samples_abs": _per_agent(pred.positions.abs()),
    }
    with torch.no_grad():
        large = model.branch_distribution(_large_batch())
    out["large"] = {"valid": _bits(large.valid), "trajectories": _per_agent(large.trajectories),
                    "log_probs": _per_agent(large.log_probs),
                    "kinds": ["".join(str(k) for k in row) for row in large.tree.kinds.reshape(64, -1).tolist()]}
    model.train()
    model.zero_grad()
    nll = -model.log_prob(batch, batch.fut, batch.fut_mask).mean()
    nll.backward()
    soft = model.sample(batch, 5, generator=torch.Generator().manual_seed(5), differentiable=True)
    out["train"] = {
        "nll": float(nll.detach()), "samples": _per_agent(soft.positions),
        "grad": {n: p.grad.double().flatten().tolist() for n, p in model.named_parameters() if p.grad is not None},
    }
    return out


def record_reference() -> dict:
    """The reference as recorded from the flat constructor: ``{name: record(RHPredictor(**FLAT[name]))}``."""
    return {name: record(RHPredictor(**flat)) for name, flat in FLAT.items()}


REFERENCE = json.loads(REFERENCE_PATH.read_text()) if REFERENCE_PATH.exists() else {}


def _assert_matches(got: dict, ref: dict) -> None:
    """Names, discrete outputs and counts exactly; the continuous values to float32 precision."""
    assert got["parameters"] == ref["parameters"]
    assert list(got["state"]) == list(ref["state"])  # the same state_dict keys in the same order
    for key, values in ref["state"].items():
        assert got["state"][key] == pytest.approx(values, rel=1e-6, abs=1e-7), key
    for part in ("eval", "large", "train"):
        for key, value in ref[part].items():
            if key == "grad":
                assert list(got[part][key]) == list(value)
                for name, grad in value.items():
                    assert got[part][key][name] == pytest.approx(grad, rel=1e-4, abs=1e-6), name
            elif isinstance(value, (float, list)) and value and not isinstance(value, str) and any(
                    isinstance(v, float) for v in (value if isinstance(value, list) else [value])):
                assert got[part][key] == pytest.approx(value, rel=1e-5, abs=1e-5), (part, key)
            else:
                assert got[part][key] == value, (part, key)


@pytest.mark.parametrize("name", sorted(FLAT))
def test_the_flat_constructor_gives_the_recorded_outputs(name):
    got = record(RHPredictor(**FLAT[name]))
    _assert_matches(got, REFERENCE[name])
    assert math.isfinite(got["train"]["nll"])
