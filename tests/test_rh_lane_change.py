"""Real lane changes in the RH predictor: lane terminals at the adjacent lanes' centres (from the
batch's lane map, using the lane widths), lane rules scored against the lane a branch is in, and
successors at forks ordered by heading continuity."""
from __future__ import annotations

import dataclasses
import math

import torch

from models.lane_route import LaneRouter, order_successors
from models.rh_predictor import RHPredictor
from models.spline_tree import LANE
from mpf_train.data.synthetic import arc_points, make_synthetic_batch


def test_adjacent_lane_offsets_from_the_lane_map():
    b = make_synthetic_batch(3, curvature=0.0, seed=1)  # a parallel lane 3.5 m to the left, none on the right
    route = LaneRouter()(b, torch.full((3,), 60.0))
    assert route.side_valid.tolist() == [[False, True]] * 3
    assert torch.allclose(route.side_offset[:, 1], torch.full((3,), 3.5), atol=1e-3)
    # lanes 1 m wide: a centre 3.5 m away is two lanes over, not the adjacent one
    narrow = dataclasses.replace(b, lane_width=torch.full_like(b.lane_width, 1.0))
    assert not LaneRouter()(narrow, torch.full((3,), 60.0)).side_valid.any()


def test_lane_change_branches_end_on_the_adjacent_lane_and_keep_it():
    b = make_synthetic_batch(2, curvature=0.0, speed=torch.tensor([10.0, 14.0]), seed=2)
    model = RHPredictor().eval()
    with torch.no_grad():
        dist = model.branch_distribution(b)
    tree = dist.tree
    change = model.tree.lane_change[(tree.candidate - 2).clamp(0, len(model.tree.lane_change) - 1)]  # [B, K, stages]
    # lane terminals name absolute lanes (-1 right, 0 the followed one, 1 left): left, then left again
    into_left = dist.valid & (tree.kinds == LANE).all(-1) & (change == 1).all(-1)
    assert into_left.any(-1).all()
    end_y = dist.trajectories[..., -1, 1][into_left]
    assert torch.allclose(end_y, torch.full_like(end_y, 3.5), atol=0.05)  # the left lane's centre, not +2 m
    # no terminal on the right, where the map has no lane
    assert not (dist.valid[..., None] & (tree.kinds == LANE) & (change == -1)).any()
    # the lane rules score it against the lane it is in: on the new lane at the end, within 1 m
    lateral, _, _ = model.plan(b)[2].lane
    assert (lateral[..., -4:][into_left].abs() < 0.3).all()
    keep_rule = dist.robustness[..., dist.rule_names.index("lane_keeping")]
    # a lane change crosses the lane boundary (|lateral| > 1 m mid-way): lane keeping is violated there
    assert (keep_rule[into_left] < 0).all()


def test_successors_ordered_by_heading_continuity():
    # lane 0 ends heading east; its successors in map order: a left curve (slot 0), straight on (slot 1)
    u = torch.linspace(0, 1, 20)
    straight = lambda x0, x1: torch.stack((x0 + (x1 - x0) * u, torch.zeros(20), torch.zeros(20)), -1)
    curve = arc_points(30.0 * u, torch.tensor(0.05)) + torch.tensor([20.0, 0.0, 0.0])
    right = arc_points(30.0 * u, torch.tensor(-0.02)) + torch.tensor([20.0, 0.0, 0.0])
    lanes = torch.stack((straight(0, 20), curve, straight(20, 50), right))[None]
    succ = torch.tensor([[[1, 2, 3], [-1, -1, -1], [-1, -1, -1], [-1, -1, -1]]])
    out = order_successors(lanes, succ, torch.ones(1, 4, dtype=torch.bool))
    turn = [abs(float(lanes[0, j, -1, 2])) for j in (1, 2, 3)]  # 1.5, 0, 0.6 rad
    assert sorted(range(3), key=lambda i: turn[i]) == [1, 2, 0]
    assert out[0, 0].tolist() == [2, 3, 1]
    # a masked successor counts as missing, after the others
    mask = torch.tensor([[True, True, False, True]])
    assert order_successors(lanes, succ, mask)[0, 0].tolist() == [3, 1, -1]
    assert math.isclose(turn[1], 0.0, abs_tol=1e-6)
