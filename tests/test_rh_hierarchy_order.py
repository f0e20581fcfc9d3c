"""The RH predictor's Boltzmann distribution never lets the tree prior reorder two branches of
different rank: the probability order of branches of different rank follows the rank."""
from __future__ import annotations

import dataclasses

import pytest
import torch

from models.rh_config import BoltzmannConfig
from models.rh_predictor import RHPredictor, branch_logits
from mpf_train.data.synthetic import make_synthetic_batch
from rules.hierarchy import RuleHierarchy


def _order_violations(log_probs: torch.Tensor, rank: torch.Tensor, usable: torch.Tensor) -> int:
    """Pairs (i, j) of usable branches with rank_i < rank_j (i better) but p_i <= p_j."""
    better = rank[:, :, None] < rank[:, None, :]
    both = usable[:, :, None] & usable[:, None, :]
    return int((better & both & (log_probs[:, :, None] <= log_probs[:, None, :])).sum())


@pytest.mark.parametrize("seed", range(6))
def test_random_trees_prior_never_reorders_ranks(seed):
    g = torch.Generator().manual_seed(seed)
    hierarchy = RuleHierarchy.default()
    B, K, n = 16, 60, len(hierarchy)
    # robustness near the rule boundaries (where the mean term works against the rank) and anywhere
    rho = torch.where(torch.rand(B, K, n, generator=g) < 0.5, torch.rand(B, K, n, generator=g) * 2 - 1,
                      (torch.rand(B, K, n, generator=g) * 2 - 1) * 1e-3).clamp(-0.999, 0.999)
    rule_mask = torch.rand(B, 1, n, generator=g) < 0.8
    rule_mask[..., 0] = True
    importance = torch.rand(B, K, generator=g)
    importance[:, : K // 4] = torch.randint(0, 2, (B, K // 4), generator=g).float()  # the extremes 0 and 1
    usable = torch.rand(B, K, generator=g) < 0.9
    usable[:, 0] = True
    rewards = hierarchy.reward(rho, rule_mask)
    rank = hierarchy.rank(rho, rule_mask)
    for zeta in (0.05, 0.5, 4.4):
        for lam in (0.0, 0.3, 1.0, 5.0):  # 5 is clamped to 1
            logits = branch_logits(hierarchy, rho, rewards, rule_mask, importance, usable, torch.tensor(zeta), lam)
            log_probs = torch.log_softmax(logits, -1)
            assert torch.isfinite(log_probs[usable]).all() and (log_probs[~usable] == float("-inf")).all()
            assert _order_violations(log_probs, rank, usable) == 0, (zeta, lam)
    # the prior does order branches of equal rank: all rules satisfied by the same margin
    same = torch.full((1, 3, n), 0.5)
    imp = torch.tensor([[0.0, 0.5, 1.0]])
    ok = torch.ones(1, 3, dtype=torch.bool)
    lp = branch_logits(hierarchy, same, hierarchy.reward(same), None, imp, ok, torch.tensor(0.5), 0.5)
    assert (lp[0, 1:] > lp[0, :-1]).all()
    assert torch.allclose(lp[0, 2] - lp[0, 0], torch.tensor(2 * 0.5 / 0.5))  # 2 lambda / zeta nats


def test_predictor_distribution_follows_the_rank():
    """End to end on real trees (their own importance prior): a stopped car in the lane ahead
    makes the fast branches collide; no colliding branch is more likely than a non-colliding one,
    whatever the temperature and prior share."""
    b = make_synthetic_batch(6, seed=11, speed=torch.tensor([4.0, 8.0, 10.0, 12.0, 14.0, 6.0]), num_neighbors=3)
    nh = b.neigh_hist.clone()
    nh[:, 0, :, 0] = torch.tensor([12.0, 20.0, 18.0, 25.0, 30.0, 9.0])[:, None]
    nh[:, 0, :, 1:6] = 0.0
    nh[:, 0, :, 6], nh[:, 0, :, 7] = 0.0, 1.0
    b = dataclasses.replace(b, neigh_hist=nh)
    for zeta, lam in ((4.4, 1.0), (0.3, 1.0), (1.0, 0.5)):
        model = RHPredictor(boltzmann=BoltzmannConfig(temperature=zeta, importance_weight=lam)).eval()  # the exact step (evaluation)
        with torch.no_grad():
            dist = model.branch_distribution(b)
        rank = model.hierarchy.rank(dist.robustness, dist.rule_mask[:, None])
        assert (rank > rank.masked_fill(~dist.valid, 99).amin(-1, keepdim=True)).logical_and(dist.valid).any()
        assert _order_violations(dist.log_probs, rank, dist.valid) == 0, (zeta, lam)
