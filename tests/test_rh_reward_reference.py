"""The RH predictor's rewards and Boltzmann distribution against a plain-Python computation of
the paper: eq. (1) ``R(rho) = sum_i (a^(n-i+1) step(rho_i) + rho_i / n)`` over the rules in force
(most important first), and ``p_k = exp(R'_k / zeta) / sum_j exp(R'_j / zeta)`` over the valid
branches, ``R' = R + lambda (2 I - 1 - mean rho)`` with the branch prior ``I``.

Training mode uses the smooth step ``(tanh(k rho) + 1) / 2`` (for gradients), evaluation mode
the exact step ``[rho >= 0]``; both are checked against the reference, on a batch where the two
give measurably different distributions."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from models.rh_config import BoltzmannConfig, RewardConfig
from models.rh_predictor import RHPredictor
from mpf_train.data.synthetic import make_synthetic_batch
from rules.hierarchy import RuleHierarchy

# the paper's hierarchy (configs/rules/default.yaml), most important first, and eq. (1)'s constants
RULE_ORDER = ["collision", "lane_keeping", "lane_heading", "speed_limit"]
BASE = 2.01  # a > 2
STEP_SHARPNESS = 30.0  # k of the smooth step
NEEDS_LANE = [False, True, True, True]
ZETA = 0.326


def reference_step(r: float, smooth: bool) -> float:
    return 0.5 * (math.tanh(STEP_SHARPNESS * r) + 1.0) if smooth else (1.0 if r >= 0.0 else 0.0)


def reference_reward(rho, keep, smooth: bool) -> np.ndarray:
    """Eq. (1), one branch at a time: ``rho [B, K, n]`` squashed robustness, ``keep [B, n]`` the
    rules in force (a dropped rule adds no step and leaves the mean; the kept keep their powers)."""
    rho = np.asarray(rho, dtype=np.float64)
    keep = np.asarray(keep, dtype=bool)
    B, K, n = rho.shape
    out = np.zeros((B, K))
    for b in range(B):
        kept = [i for i in range(1, n + 1) if keep[b, i - 1]]  # 1-based rule index, rule 1 most important
        for k in range(K):
            steps = sum(BASE ** (n - i + 1) * reference_step(float(rho[b, k, i - 1]), smooth) for i in kept)
            mean = sum(float(rho[b, k, i - 1]) for i in kept) / max(len(kept), 1)
            out[b, k] = steps + mean
    return out


def reference_mean(rho, keep) -> np.ndarray:
    rho, keep = np.asarray(rho, dtype=np.float64), np.asarray(keep, dtype=bool)
    return (rho * keep[:, None]).sum(-1) / np.maximum(keep.sum(-1), 1)[:, None]


def reference_rank(rho, keep) -> np.ndarray:
    """Veer et al.'s rank: the violation pattern as a binary number, rule 1 the top digit, plus 1."""
    rho, keep = np.asarray(rho, dtype=np.float64), np.asarray(keep, dtype=bool)
    B, K, n = rho.shape
    out = np.ones((B, K), dtype=np.int64)
    for b in range(B):
        for k in range(K):
            for i in range(1, n + 1):
                if keep[b, i - 1] and rho[b, k, i - 1] < 0:
                    out[b, k] += 2 ** (n - i)
    return out


def reference_log_probs(rewards, rho, keep, prior, valid, zeta: float, lam: float) -> np.ndarray:
    """``log softmax((R + lambda (2 I - 1 - mean rho)) / zeta)`` over the valid branches, per agent."""
    energy = (np.asarray(rewards, np.float64) + lam * (2 * np.asarray(prior, np.float64) - 1 - reference_mean(rho, keep)))
    valid = np.asarray(valid, dtype=bool)
    out = np.full(energy.shape, -np.inf)
    for b in range(energy.shape[0]):
        logits = [energy[b, k] / zeta for k in range(energy.shape[1]) if valid[b, k]]
        top = max(logits)
        log_z = top + math.log(sum(math.exp(x - top) for x in logits))
        for k in range(energy.shape[1]):
            if valid[b, k]:
                out[b, k] = energy[b, k] / zeta - log_z
    return out


def tree_prior(importance) -> np.ndarray:
    """The tree's hand-set importance of a two-stage tree normalised to [0, 1]: terminal priors
    run from the grid's lowest 1 - 0.3 - 0.4 x 1.5 - 2 x 0.3 = -0.5 to the constant-speed 3."""
    lo, hi = -0.5, 3.0
    return (np.asarray(importance, np.float64) - 2 * lo) / (2 * hi - 2 * lo)


def conflict_batch():
    """Four agents with a stopped car ahead in their lane (many branches collide, some leave the
    lane to avoid it, so the ranks vary), the last one with no lane (lane rules dropped)."""
    b = make_synthetic_batch(4, seed=11, speed=torch.tensor([8.0, 12.0, 16.0, 10.0]), num_neighbors=3)
    nh = b.neigh_hist.clone()
    nh[:, 0, :, 0] = torch.tensor([20.0, 25.0, 30.0, 22.0])[:, None]
    nh[:, 0, :, 1:6] = 0.0
    nh[:, 0, :, 6], nh[:, 0, :, 7] = 0.0, 1.0
    mask = b.lane_mask.clone()
    mask[3] = False
    return dataclasses.replace(b, neigh_hist=nh, lane_mask=mask)


def _numpy(t: torch.Tensor) -> np.ndarray:
    return np.array(t.detach().tolist(), dtype=np.float64)


# (constructor arguments, mode, smooth step expected)
MODES = [
    ({}, "train", True),
    ({}, "eval", False),
    ({"reward": RewardConfig(train_smooth=False)}, "train", False),
    ({"reward": RewardConfig(smooth=True)}, "eval", True),
]


@pytest.fixture(scope="module")
def batch():
    return conflict_batch()


def _dist(model: RHPredictor, mode: str, b):
    model.train(mode == "train")
    with torch.no_grad():
        return model.branch_distribution(b)


@pytest.mark.parametrize("kwargs,mode,smooth", MODES, ids=[f"{m}-{'smooth' if s else 'exact'}-{i}"
                                                             for i, (_, m, s) in enumerate(MODES)])
@pytest.mark.parametrize("lam", [0.0, 0.5])
def test_rewards_and_probabilities_match_the_paper(batch, kwargs, mode, smooth, lam):
    model = RHPredictor(boltzmann=BoltzmannConfig(temperature=ZETA, importance_weight=lam, branch_prior="tree"), **kwargs)
    dist = _dist(model, mode, batch)
    assert dist.rule_names == RULE_ORDER
    keep = np.array(dist.rule_mask.tolist(), dtype=bool)
    assert keep.tolist() == [[True] * 4] * 3 + [[True, False, False, False]]  # the last agent has no lane
    valid = np.array(dist.valid.tolist(), dtype=bool)
    assert valid.any(-1).all()
    rho = _numpy(dist.robustness)
    ref = reference_reward(rho, keep, smooth)
    assert np.allclose(_numpy(dist.rewards), ref, rtol=0, atol=2e-5)
    ref_lp = reference_log_probs(ref, rho, keep, tree_prior(_numpy(dist.tree.importance)), valid, ZETA, lam)
    got_lp = _numpy(dist.log_probs)
    assert np.isneginf(got_lp[~valid]).all()
    assert np.allclose(got_lp[valid], ref_lp[valid], rtol=0, atol=1e-4)
    # the other step gives a different distribution on this batch: the check above tells them apart
    other = reference_reward(rho, keep, not smooth)
    other_lp = reference_log_probs(other, rho, keep, tree_prior(_numpy(dist.tree.importance)), valid, ZETA, lam)
    assert np.abs(other_lp[valid] - ref_lp[valid]).max() > 0.05
    assert np.abs(other - ref)[valid].max() > 0.05


@pytest.mark.parametrize("mode", ["train", "eval"])
def test_default_predictor_rewards_follow_the_mode(batch, mode):
    """The shipped configuration (fitted prior, lambda = 1): the reward is eq. (1) with the step of
    the mode, and so are the probabilities (with lambda = 1 the prior replaces the mean term)."""
    model = RHPredictor()
    dist = _dist(model, mode, batch)
    keep = np.array(dist.rule_mask.tolist(), dtype=bool)
    valid = np.array(dist.valid.tolist(), dtype=bool)
    rho = _numpy(dist.robustness)
    ref = reference_reward(rho, keep, smooth=mode == "train")
    assert np.allclose(_numpy(dist.rewards), ref, rtol=0, atol=2e-5)
    with torch.no_grad():
        prior = _numpy(model.prior(dist.tree, dist.route, batch))
    assert ((prior >= 0) & (prior <= 1)).all()
    ref_lp = reference_log_probs(ref, rho, keep, prior, valid, ZETA, 1.0)
    assert np.allclose(_numpy(dist.log_probs)[valid], ref_lp[valid], rtol=0, atol=1e-4)


def test_eval_distribution_follows_the_rank(batch):
    """Evaluation mode: a branch of a better rank (by hand) is always strictly more likely (the
    batch has several ranks per agent)."""
    model = RHPredictor(boltzmann=BoltzmannConfig(temperature=ZETA, importance_weight=0.0))
    dist = _dist(model, "eval", batch)
    keep = np.array(dist.rule_mask.tolist(), dtype=bool)
    valid = np.array(dist.valid.tolist(), dtype=bool)
    rho = _numpy(dist.robustness)
    rank = reference_rank(rho, keep)
    lp = _numpy(dist.log_probs)
    assert all(len(set(rank[b, valid[b]])) >= 3 for b in range(3))
    for b in range(lp.shape[0]):
        ks = np.flatnonzero(valid[b])
        for j in ks:
            for k in ks:
                if rank[b, j] < rank[b, k]:
                    assert lp[b, j] > lp[b, k], (b, j, k, rank[b, j], rank[b, k])


def test_hierarchy_reward_on_random_robustness():
    """``RuleHierarchy.reward`` and ``rank`` against the reference on random robustness with exact
    zeros (``rho = 0`` satisfies a rule) and random rule masks."""
    g = torch.Generator().manual_seed(0)
    h = RuleHierarchy.default()
    assert h.names == RULE_ORDER and h.base == BASE and h.step_sharpness == STEP_SHARPNESS
    B, K, n = 6, 40, 4
    rho = torch.rand(B, K, n, generator=g) * 2 - 1
    rho = torch.where(torch.rand(B, K, n, generator=g) < 0.3, rho * 0.05, rho)  # near the boundary
    rho[:, :5] = 0.0
    rho[:, 5:8, 0] = -1e-4
    keep = torch.rand(B, n, generator=g) < 0.7
    keep[:, 0] = True
    keep[0] = True
    for smooth in (False, True):
        got = h.reward(rho, keep[:, None], smooth=smooth)
        assert np.allclose(_numpy(got), reference_reward(_numpy(rho), keep.tolist(), smooth), rtol=0, atol=2e-5)
        full = h.reward(rho, smooth=smooth)  # no mask: every rule in force
        assert np.allclose(_numpy(full), reference_reward(_numpy(rho), np.ones((B, n), bool), smooth),
                           rtol=0, atol=2e-5)
    assert h.rank(rho, keep[:, None]).tolist() == reference_rank(_numpy(rho), keep.tolist()).tolist()
    # rho = 0 satisfies: all-zero robustness is rank 1 with every step weight, mean 0
    assert np.isclose(float(h.reward(torch.zeros(1, n))[0]), sum(BASE ** (n - i + 1) for i in range(1, n + 1)))


def test_squashed_robustness_is_tanh_of_the_saturated_raw_robustness(batch):
    """The per-rule robustness the rewards are computed from: ``tanh(scale * min(raw, saturation))``
    with configs/rules/default.yaml's scales (1/m, 1/m, 1/rad, s/m) and saturations (collision at
    2 m, the speed limit at 1 m/s, the lane rules not)."""
    model = RHPredictor().eval()
    with torch.no_grad():
        dist = model.branch_distribution(batch)
        _, _, signals = model.plan(batch)
        raw = _numpy(model.hierarchy.raw_robustness(signals))
    saturation = [2.0, math.inf, math.inf, 1.0]
    scale = [1.0, 1.0, 4.0, 0.5]
    assert np.allclose([float(r.scale.detach()) for r in model.hierarchy.rules], scale)
    expected = np.tanh(np.array(scale) * np.minimum(raw, np.array(saturation)))
    assert np.allclose(_numpy(dist.robustness), expected, rtol=0, atol=1e-6)
