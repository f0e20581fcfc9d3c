"""The RH predictor's fallbacks are counted (lane-free agents, no feasible branch, routes off the
end of the map), and an agent without a valid leaf never gets NaN."""
from __future__ import annotations

import dataclasses
import math

import torch

from models.rh_predictor import RHPredictor
from models.spline_tree import TrajectoryTree
from mpf_train.data.synthetic import make_synthetic_batch


def test_no_feasible_branch_gives_the_constant_speed_branch_not_nan():
    # 45 m/s: above v_max = 30 at every sample of every branch (none slows down enough in 2 s)
    b = make_synthetic_batch(3, speed=torch.tensor([45.0, 10.0, 50.0]), curvature=0.0, seed=1)
    model = RHPredictor()
    with torch.no_grad():
        dist = model.branch_distribution(b)
        pred = model.sample(b, 10, generator=torch.Generator().manual_seed(0))
        lp = model.log_prob(b, b.fut[..., :2])
    assert dist.no_feasible.tolist() == [True, False, True]
    assert not torch.isnan(dist.log_probs).any() and torch.allclose(dist.log_probs.exp().sum(-1), torch.ones(3))
    assert (dist.log_probs[[0, 2]] > -math.inf).sum(-1).tolist() == [1, 1]  # the constant-speed branch alone
    assert torch.isfinite(pred.positions).all() and torch.isfinite(lp).all()
    c = model.fallback_counts()
    assert c["agents"] == 9 and c["no_feasible"] == 6 and c["lane_free"] == 0  # three calls of 3 agents


def test_usable_branches_without_a_constant_speed_leaf():
    K = 4
    tree = TrajectoryTree(
        positions=torch.zeros(2, K, 2, 2), headings=torch.zeros(2, K, 2), speeds=torch.zeros(2, K, 2),
        accelerations=torch.zeros(2, K, 2), yaw_rates=torch.zeros(2, K, 2),
        valid=torch.tensor([[False] * K, [False, True, False, True]]), importance=torch.zeros(2, K),
        kinds=torch.full((2, K, 1), 2), hypothesis=torch.zeros(2, K, 1, dtype=torch.long),
        candidate=torch.zeros(2, K, 1, dtype=torch.long), num_children=(K,), pieces=[])
    usable = RHPredictor.usable_branches(tree)
    assert usable.tolist() == [[True, False, False, False], [False, True, False, True]]


def test_routes_off_the_end_of_the_map_are_counted():
    # the synthetic lanes end 80 m ahead: at 25 m/s the 4 s reach (+ margin) runs past their end
    b = make_synthetic_batch(2, speed=torch.tensor([5.0, 25.0]), curvature=0.0, seed=3)
    model = RHPredictor()
    with torch.no_grad():
        dist = model.branch_distribution(b)
    assert dist.off_map.tolist() == [False, True]
    assert model.fallback_counts()["off_map"] == 1
    # lane-free agents are counted, and the counters reset
    free = dataclasses.replace(b, lane_mask=torch.zeros_like(b.lane_mask))
    with torch.no_grad():
        d2 = model.branch_distribution(free)
    assert d2.lane_free.all() and not d2.off_map.any()
    assert model.fallback_counts() == {"agents": 4, "lane_free": 2, "no_feasible": 0, "off_map": 1}
    model.reset_counters()
    assert set(model.fallback_counts().values()) == {0}
