"""Feasibility of the RH spline tree: the start of every segment is checked, a lateral-
acceleration limit plus a curvature cap, ``v <= v_max`` inclusive, deterministic ties, and the
compacted candidates keep every valid leaf."""
from __future__ import annotations

import dataclasses

import numpy as np
import torch

from models.batch import AgentBatch
from models.lane_route import LaneRouter
from models.rh_predictor import RHPredictor
from models.spline_tree import FIXED_CONSTANT, SplineTree
from models.spline_tree_config import ImportanceConfig, TreeConfig
from mpf_train.data.synthetic import make_synthetic_batch


def _segment(tree: SplineTree, v0: float, end_xy, v1: float, tau: float, n: int = 4):
    p0, h0, vv0 = torch.zeros(1, 1, 2), torch.zeros(1, 1), torch.tensor([[v0]])
    p1, h1, vv1 = torch.tensor(end_xy, dtype=torch.float32).reshape(1, 1, 1, 2), torch.zeros(1, 1, 1), torch.tensor([[[v1]]])
    seg = tree._segments(p0, h0, vv0, p1, h1, vv1, n, tau)
    return seg, bool(tree._feasible_segments(seg)[0, 0, 0])


def _hermite_accel(p0, m0, p1, m1, u, tau):
    """NumPy reference: d2/dt2 of the cubic Hermite (tangents m = tau * v)."""
    return ((12 * u - 6) * p0 + (6 * u - 4) * m0 + (-12 * u + 6) * p1 + (6 * u - 2) * m1) / tau**2


def test_acceleration_checked_at_the_segment_start():
    # v0 = v1 = 10 m/s over 2 s, 23.33 m: the acceleration falls linearly from +5 m/s^2 at u = 0
    # (above a_max = 4) to -5 at u = 1; the samples u = 0.25 .. 1 alone (2.5, 0, -2.5, -5) pass
    tree, tau, d = SplineTree(), 2.0, (4 * 5.0 + 12 * 10.0) / 6
    seg, ok = _segment(tree, 10.0, [d, 0.0], 10.0, tau)
    u = np.linspace(0, 1, 5)
    ref = _hermite_accel(0.0, tau * 10.0, d, tau * 10.0, u, tau)
    assert np.allclose(seg["accel"][:, 0, 0, 0].numpy(), ref, atol=1e-3) and ref[0] > 4.0 and ref[1:].max() < 4.0
    assert not ok
    # the mirror case, the extreme at the stage boundary u = 1, is caught too
    _, ok_end = _segment(tree, 10.0, [(12 * 10.0 - 4 * 5.0) / 6, 0.0], 10.0, tau)
    assert not ok_end
    # a gentle segment passes
    assert _segment(tree, 10.0, [20.5, 0.0], 10.5, tau)[1]


def test_lateral_acceleration_limit_not_growing_with_speed():
    tree = SplineTree()  # 10 m/s^2, curvature <= 0.25 1/m
    # a 2 m sideways step in 1 s at 25 m/s: lateral acceleration 6 * 2 / 1^2 = 12 m/s^2 at u = 0
    # (|curvature| 12 / 625 = 0.019 1/m: the old bound 0.5 * 25 = 12.5 1/m let it pass)
    seg, ok = _segment(tree, 25.0, [25.0, 2.0], 25.0, 1.0)
    assert abs(float(seg["lateral_accel"][0].abs().max()) - 12.0) < 0.1 and not ok
    # a lane change of 3.5 m over 4 s at 14 m/s (6 * 3.5 / 16 = 1.3 m/s^2) is feasible
    assert _segment(tree, 14.0, [56.0, 3.5], 14.0, 4.0, n=8)[1]
    # the curvature cap: a tight turn at walking speed (lateral acceleration small, radius < 4 m)
    seg, ok = _segment(tree, 1.0, [1.5, 1.2], 1.0, 2.0)
    assert float(seg["lateral_accel"].abs().max()) < 10.0 and float(seg["curvature"].abs().max()) > 0.25 and not ok


def test_speed_limit_is_inclusive():
    b = make_synthetic_batch(2, speed=torch.tensor([30.0, 30.5]), curvature=0.0)
    route = LaneRouter()(b, b.current_speed * 4 + 40)
    tree = SplineTree().grow(b.current_speed, route, b.horizon, b.dt)
    const = (tree.kinds == FIXED_CONSTANT).all(-1)
    # exactly at v_max = 30 m/s the constant-speed branch is feasible; above it is not
    assert tree.valid[0][const[0]].all() and not tree.valid[1][const[1]].any()


def test_equal_priors_break_ties_by_candidate_order():
    # no penalties: all 15 lane terminals tie at prior 2 (the grid at 1): with 10 children the
    # constant-speed terminal and the first 9 available lane terminals are kept, in candidate order
    # (0 constant, 1 brake, then (accel, lane) pairs; the synthetic road has no lane on the right,
    # so the terminals 2, 5, 8, ... there are unavailable)
    tree_gen = SplineTree(tree=TreeConfig(dedup_tolerance=0.0),
                          importance=ImportanceConfig(accel_penalty=0.0, offset_penalty=0.0, heading_penalty=0.0,
                                                      lane_change_penalty=0.0))
    b = make_synthetic_batch(3, speed=torch.tensor([8.0, 10.0, 12.0]), curvature=0.0)
    route = LaneRouter()(b, b.current_speed * 4 + 40)
    tree = tree_gen.grow(b.current_speed, route, b.horizon, b.dt)
    first = tree.candidate[:, ::10, 0]  # the root's 10 children, in the order chosen
    expected = [0] + [c for c in range(2, 17) if (c - 2) % 3 != 0][:9]
    assert first.tolist() == [expected] * 3
    again = tree_gen.grow(b.current_speed, route, b.horizon, b.dt)
    assert torch.equal(tree.candidate, again.candidate) and torch.equal(tree.positions, again.positions)


def _mixed_batch():
    """A fork (both route hypotheses), a road with a lane on the left only (one agent standing:
    its children mostly coincide, so the deduplication and the later candidates decide) and an
    agent without lanes (lane-free)."""
    from tests.test_rh_predictor import _fork_batch

    road = make_synthetic_batch(3, num_lanes=4, speed=torch.tensor([8.0, 0.0, 12.0]), seed=2)
    free = make_synthetic_batch(1, num_lanes=4, seed=3)
    free = dataclasses.replace(free, lane_mask=torch.zeros_like(free.lane_mask))
    return AgentBatch.cat([_fork_batch(9.0), road, free])


def _grow_with(model, b, route, compact=True, first_columns=None):
    saved = (SplineTree.compact_candidates, SplineTree._first_columns)
    try:
        SplineTree.compact_candidates = compact
        SplineTree._first_columns = 10**6 if first_columns is None else first_columns
        tree = model.tree.grow(b.current_speed, route, b.horizon, b.dt)
        with torch.no_grad():
            dist = model.branch_distribution(b)
        return tree, dist
    finally:
        SplineTree.compact_candidates, SplineTree._first_columns = saved


def test_fast_paths_grow_the_tree_of_every_candidate():
    # the reference evaluates every candidate of every node at once; the compacted candidates
    # (each agent's available ones) and the nodes evaluating their first candidates before the
    # rest where needed give the same valid leaves at the same indices, and the same RH
    # distribution (the first-candidates pass gives every leaf, invalid ones included, as the
    # compacted tree does)
    b = _mixed_batch()
    model = RHPredictor()
    route = model.router(b, b.current_speed * 4 + 40)
    assert route.valid[0].all() and not route.valid[1:, 1].any() and route.lane_free[-1]
    ref_tree, ref_dist = _grow_with(model, b, route, compact=False)
    v = ref_tree.valid
    assert v.any(-1).all() and not v.all()
    assert (ref_tree.hypothesis[0][v[0]] == 1).any()  # the fork's second route is in the tree
    saved = SplineTree._phase_min_nodes
    SplineTree._phase_min_nodes = 1  # the second pass in this small batch too
    try:
        trees = {first: _grow_with(model, b, route, first_columns=first) for first in (None, 20, 12, 10)}
    finally:
        SplineTree._phase_min_nodes = saved
    compact_tree = trees[None][0]
    for first, (tree, dist) in trees.items():
        assert torch.equal(v, tree.valid), first
        for name in ("importance", "kinds", "hypothesis", "candidate"):
            assert torch.equal(getattr(ref_tree, name)[v], getattr(tree, name)[v]), (name, first)
        for name in ("positions", "headings", "speeds", "accelerations", "yaw_rates"):
            # (matrix products over other sizes may round the last bit differently)
            torch.testing.assert_close(getattr(ref_tree, name)[v], getattr(tree, name)[v], rtol=0, atol=1e-5)
        assert torch.equal(ref_dist.valid, dist.valid)
        torch.testing.assert_close(ref_dist.log_probs, dist.log_probs, rtol=0, atol=1e-5)
        for name in ("valid", "candidate", "kinds"):  # every leaf as in the compacted tree
            assert torch.equal(getattr(compact_tree, name), getattr(tree, name)), (name, first)


def test_compact_candidates_are_each_agents_available_ones_in_rank_order():
    b = _mixed_batch()
    model = RHPredictor()
    route = model.router(b, b.current_speed * 4 + 40)
    C, B = model.tree.num_candidates(route.num_hypotheses), b.batch_shape[0]
    _, _, _, avail, prior, _, _ = model.tree._candidates(torch.zeros(B, 1, 2), torch.zeros(B, 1),
                                                         b.current_speed[:, None], route, 2.0)
    sel = model.tree._candidate_selection(avail[:, 0], prior, 10)
    rank = torch.sort(prior, descending=True, stable=True).indices
    assert sel.shape[1] == int(avail[:, 0].sum(1).max()) < C
    for i in range(B):
        mine = [int(c) for c in rank if avail[i, 0, c]]
        assert sel[i, :len(mine)].tolist() == mine and not avail[i, 0, sel[i, len(mine):]].any()


def test_terminals_of_the_selected_candidates_match_all_candidates_gathered():
    # the tree computes only the evaluated candidates' terminal states; they equal the
    # terminals of every candidate (SplineTree._candidates) gathered at those candidates, with
    # lane maps (adjacent lanes, both hypotheses at the fork) and without one (nominal lanes)
    b = _mixed_batch()
    model = RHPredictor()
    route = model.router(b, b.current_speed * 4 + 40)
    nominal = dataclasses.replace(route, side_offset=None, side_valid=None)
    g = torch.Generator().manual_seed(0)
    B, N = b.batch_shape[0], 6
    p, h = torch.randn(B, N, 2, generator=g) * 5, torch.randn(B, N, generator=g) * 0.3
    v = torch.rand(B, N, generator=g) * 12 - 1  # standing, reversing and moving nodes
    tree = model.tree
    for r in (route, nominal, None):
        end_p, end_h, end_v, avail, prior, _, _ = tree._candidates(p, h, v, r, 2.0)
        C = prior.numel()
        sel = torch.stack([torch.randperm(C, generator=g)[:C - 5] for _ in range(B)])
        x, y, hh, vv, av = tree._terminals(p, h, v, r, 2.0, sel)
        ix = sel[:, None].expand(B, N, -1)
        assert torch.equal(x, end_p[..., 0].gather(2, ix)) and torch.equal(y, end_p[..., 1].gather(2, ix))
        assert torch.equal(hh, end_h.gather(2, ix)) and torch.equal(vv, end_v.gather(2, ix))
        assert torch.equal(av, avail.gather(2, ix))
        assert torch.equal(tree._availability(r, B, p.device), avail[:, 0])
        if r is not None:
            assert not avail.all()  # some lanes are missing in this batch
