"""Traffic rules (rules/traffic.py): collision geometry, lane rules, speed limit, squashing."""
from __future__ import annotations

import math

import pytest
import torch

from geometry.frames import rotate
from rules.traffic import (FAR, RULES, CollisionAvoidance, LaneHeading, LaneKeeping, RuleContext, SpeedLimit,
                           TrajectorySignals)

L_EGO, W_EGO = 4.5, 1.8


def _straight_route(B: int, length: float = 100.0, R: int = 41) -> tuple[torch.Tensor, torch.Tensor]:
    x = torch.linspace(-10, length, R)
    pts = torch.stack((x, torch.zeros_like(x), torch.zeros_like(x)), -1)
    return pts.expand(B, 1, R, 3).clone(), torch.full((B, 1, R), 13.9)


def _context(neigh_xy, neigh_heading, neigh_extent, neigh_valid=None, route=True):
    B = neigh_xy.shape[0]
    valid = torch.ones(neigh_xy.shape[:2], dtype=torch.bool) if neigh_valid is None else neigh_valid
    pts, lim = _straight_route(B)
    return RuleContext(
        ego_extent=torch.tensor([L_EGO, W_EGO]).expand(B, 2), neigh_xy=neigh_xy, neigh_heading=neigh_heading,
        neigh_extent=neigh_extent, neigh_valid=valid,
        route_points=pts if route else None, route_speed_limit=lim if route else None,
        route_valid=torch.ones(B, 1, dtype=torch.bool) if route else None,
    )


def _straight_branches(B, K, T, speed, lateral=0.0, dt=0.5):
    t = torch.arange(1, T + 1) * dt
    x = (speed * t).expand(B, K, T)
    xy = torch.stack((x, torch.full_like(x, lateral)), -1)
    return xy, torch.zeros(B, K, T), torch.full((B, K, T), float(speed))


def test_registry_has_the_paper_rules():
    assert {"collision", "lane_keeping", "lane_heading", "speed_limit"} <= set(RULES)
    assert RULES["collision"] is CollisionAvoidance and not CollisionAvoidance.needs_lane
    assert LaneKeeping.needs_lane and LaneHeading.needs_lane and SpeedLimit.needs_lane


def test_collision_clearance_hand_computed():
    T = 4
    xy, h, v = _straight_branches(1, 1, T, speed=2.0)  # ego x = 1, 2, 3, 4
    # a stopped box 20 m ahead, and one in the next lane (3.5 m left), both 4.5 x 1.8
    nxy = torch.tensor([[20.0, 0.0], [2.0, 3.5]])[None, :, None].expand(1, 2, T, 2)
    ctx = _context(nxy, torch.zeros(1, 2), torch.tensor([L_EGO, W_EGO]).expand(1, 2, 2))
    sig = TrajectorySignals(xy, h, v, ctx)
    c = sig.clearance()[0, 0]
    ahead = (20 - L_EGO / 2) - (xy[0, 0, :, 0] + L_EGO / 2)
    side = torch.full((T,), 3.5 - W_EGO)
    assert torch.allclose(c, torch.minimum(ahead, side), atol=1e-5)
    # the collision rule: Always(clearance > margin), squashed by tanh(scale * rho)
    rule = CollisionAvoidance(margin=0.5, scale=2.0)
    assert torch.isclose(rule(sig)[0, 0], torch.tanh(2.0 * (c.min() - 0.5)), atol=1e-6)


def test_collision_overlap_is_negative_and_rotated_boxes():
    T = 2
    xy, h, v = _straight_branches(1, 1, T, speed=0.0)  # ego stays at the origin
    # a box rotated by 90 deg right on top of the ego: deep overlap
    ctx = _context(torch.zeros(1, 1, T, 2), torch.full((1, 1), math.pi / 2), torch.tensor([[[4.0, 2.0]]]))
    assert (TrajectorySignals(xy, h, v, ctx).clearance() < -1.0).all()
    # rotated 4 x 2 box 10 m to the left, its long axis pointing at the ego: 10 - 2 - W/2
    nxy = torch.tensor([0.0, 10.0]).expand(1, 1, T, 2)
    ctx = _context(nxy, torch.full((1, 1), math.pi / 2), torch.tensor([[[4.0, 2.0]]]))
    c = TrajectorySignals(xy, h, v, ctx).clearance()
    assert torch.allclose(c, torch.full_like(c, 10 - 2.0 - W_EGO / 2), atol=1e-4)
    # diagonal offset (corner to corner, same heading): exact sqrt(gx^2 + gy^2)
    nxy = torch.tensor([L_EGO + 3.0, W_EGO + 4.0]).expand(1, 1, T, 2)
    ctx = _context(nxy, torch.zeros(1, 1), torch.tensor([[[L_EGO, W_EGO]]]))
    c = TrajectorySignals(xy, h, v, ctx).clearance()
    assert torch.allclose(c, torch.full_like(c, 5.0), atol=1e-4)


def _corners(centre, heading, half):
    """``[..., 4, 2]`` corners of boxes."""
    signs = torch.tensor([[1.0, 1.0], [1.0, -1.0], [-1.0, -1.0], [-1.0, 1.0]])
    local = signs * half[..., None, :]
    return centre[..., None, :] + rotate(local, heading[..., None])


def _point_box_distance(p, centre, heading, half):
    q = rotate(p - centre, -heading).abs() - half
    return q.clamp_min(0).norm(dim=-1) + q.amax(-1).clamp_max(0)


def _brute_force_clearance(xy, heading, ctx):
    """Exact box-box distance for disjoint boxes (vertex of one box to the other box), all
    neighbours; overlapping boxes marked by -inf (only the sign is compared there)."""
    eh = 0.5 * ctx.ego_extent[:, None, None, None]  # [B, 1, 1, 1, 2]
    nc = ctx.neigh_xy.transpose(1, 2)[:, None]  # [B, 1, T, M, 2]
    nh = ctx.neigh_heading[:, None, None].expand(nc.shape[:-1])
    nhalf = 0.5 * ctx.neigh_extent[:, None, None]
    ec = xy[..., None, :].expand(*xy.shape[:3], nc.shape[3], 2)
    eh_ = heading[..., None].expand(*xy.shape[:3], nc.shape[3])
    nc, nh, nhalf = (x.expand(*xy.shape[:3], *x.shape[3:]) for x in (nc, nh, nhalf))
    ehalf = eh.expand(*xy.shape[:3], nc.shape[3], 2)
    d1 = _point_box_distance(_corners(ec, eh_, ehalf), nc[..., None, :], nh[..., None], nhalf[..., None, :]).amin(-1)
    d2 = _point_box_distance(_corners(nc, nh, nhalf), ec[..., None, :], eh_[..., None], ehalf[..., None, :]).amin(-1)
    d = torch.minimum(d1, d2)
    # overlap: a vertex inside the other box, or centre inside (covers crossing boxes too)
    overlap = (d <= 0) | (_point_box_distance(ec, nc, nh, nhalf) <= 0) | (_point_box_distance(nc, ec, eh_, ehalf) <= 0)
    d = torch.where(overlap, torch.full_like(d, -math.inf), d)
    d = torch.where(ctx.neigh_valid[:, None, None], d, torch.full_like(d, FAR))
    return d.amin(-1)


def test_collision_lower_bound_and_fast_path():
    g = torch.Generator().manual_seed(0)
    B, K, T, M = 6, 20, 8, 12
    xy = torch.randn(B, K, T, 2, generator=g) * 8
    heading = torch.randn(B, K, T, generator=g)
    nxy = torch.randn(B, M, 1, 2, generator=g) * 12 + torch.randn(B, M, 1, 2, generator=g) * torch.arange(T)[:, None]
    ctx = _context(nxy, torch.randn(B, M, generator=g) * 2, 1.5 + 3 * torch.rand(B, M, 2, generator=g),
                   torch.rand(B, M, generator=g) > 0.2)
    sig = TrajectorySignals(xy, heading, torch.zeros(B, K, T), ctx)
    ref = _brute_force_clearance(xy, heading, ctx)
    full = sig.clearance(M)  # every neighbour
    # negative exactly when boxes overlap; otherwise a lower bound of the true distance, tight
    assert torch.equal(full < 0, ref == -math.inf)
    sep = ref > -math.inf
    assert (full[sep] <= ref[sep] + 1e-4).all()
    assert (full[sep] >= ref[sep] - 0.25 * ref[sep].abs() - 1e-4).float().mean() > 0.95
    fast = sig.clearance(4)
    assert (fast <= full + 1e-5).all()  # never optimistic
    assert torch.isclose(fast, full, atol=1e-4).float().mean() > 0.9
    # tree pieces give the same signal as the expanded trajectories
    K1 = 4
    a_xy, a_h = xy[:, :K1, :3], heading[:, :K1, :3]
    b_xy, b_h = xy[:, :, 3:], heading[:, :, 3:]
    full_xy = torch.cat((a_xy.repeat_interleave(K // K1, 1), b_xy), 2)
    full_h = torch.cat((a_h.repeat_interleave(K // K1, 1), b_h), 2)
    z = torch.zeros(B, K, T)
    pieces = [(a_xy, a_h, z[:, :K1, :3], 0), (b_xy, b_h, z[:, :, 3:], 3)]
    s1 = TrajectorySignals(full_xy, full_h, z, ctx, pieces)
    s2 = TrajectorySignals(full_xy, full_h, z, ctx)
    assert torch.allclose(s1.clearance(), s2.clearance(), atol=1e-5)
    assert torch.allclose(s1.lane[0], s2.lane[0], atol=1e-5)


def test_no_neighbours_is_far():
    xy, h, v = _straight_branches(2, 3, 4, speed=5.0)
    ctx = _context(torch.zeros(2, 3, 4, 2), torch.zeros(2, 3), torch.ones(2, 3, 2), torch.zeros(2, 3, dtype=torch.bool))
    assert (TrajectorySignals(xy, h, v, ctx).clearance() == FAR).all()
    assert torch.allclose(CollisionAvoidance()(TrajectorySignals(xy, h, v, ctx)), torch.ones(2, 3))


def test_lane_rules_and_speed_limit():
    B, K, T = 1, 3, 6
    xy, h, v = _straight_branches(B, K, T, speed=10.0)
    xy = xy.clone()
    xy[0, 1, :, 1] = 1.5  # branch 1: 1.5 m left of the centre line
    h = h.clone()
    h[0, 2, 3] = 0.5  # branch 2: one step misoriented by 0.5 rad
    v = v.clone()
    v[0, 2, 4] = 16.0  # ... and one step over the 13.9 m/s limit
    ctx = _context(torch.zeros(B, 1, T, 2), torch.zeros(B, 1), torch.ones(B, 1, 2), torch.zeros(B, 1, dtype=torch.bool))
    sig = TrajectorySignals(xy, h, v, ctx)
    lateral, err, limit = sig.lane
    assert torch.allclose(lateral[0, 1], torch.full((T,), 1.5), atol=1e-5)
    assert torch.allclose(lateral[0, 0], torch.zeros(T), atol=1e-5)
    assert torch.isclose(err[0, 2, 3], torch.tensor(0.5)) and torch.allclose(limit, torch.full_like(limit, 13.9))
    keep, head, speed = LaneKeeping(threshold=1.0, scale=1.0), LaneHeading(threshold=0.3, scale=4.0), SpeedLimit(scale=0.5)
    rk, rh, rs = keep(sig)[0], head(sig)[0], speed(sig)[0]
    assert torch.allclose(rk, torch.tanh(torch.tensor([1.0, -0.5, 1.0])), atol=1e-5)
    assert torch.allclose(rh, torch.tanh(4 * torch.tensor([0.3, 0.3, -0.2])), atol=1e-5)
    assert torch.allclose(rs, torch.tanh(0.5 * torch.tensor([3.9, 3.9, -2.1])), atol=1e-5)
    for r in (rk, rh, rs):
        assert (r.abs() < 1).all()
    # a rule restricted to a step interval ignores violations outside it
    assert torch.isclose(LaneHeading(interval=[4, None])(sig)[0, 2], torch.tanh(torch.tensor(4 * 0.3)))


def test_rule_scale_is_learnable_and_positive():
    rule = SpeedLimit(scale=0.5)
    assert rule.log_scale.requires_grad and torch.isclose(rule.scale, torch.tensor(0.5))
    with pytest.raises(ValueError):
        SpeedLimit(scale=0.0)


def test_constant_velocity_futures():
    state = torch.tensor([[[1.0, 2.0, 3.0, -1.0, 0, 0, math.sin(0.3), math.cos(0.3)]]])
    xy, heading = RuleContext.constant_velocity(state, torch.ones(1, 1, dtype=torch.bool), 3, 0.5)
    assert torch.allclose(xy[0, 0], torch.tensor([[2.5, 1.5], [4.0, 1.0], [5.5, 0.5]]))
    assert torch.isclose(heading[0, 0], torch.tensor(0.3))


def test_saturation_relative_tolerance_and_followers():
    B, K, T = 1, 2, 6
    xy, h, v = _straight_branches(B, K, T, speed=10.0)
    v = v.clone()
    v[0, 1] = 0.0  # branch 1 stands still: more margin under the limit, no more reward once saturated
    ctx = _context(torch.zeros(B, 1, T, 2), torch.zeros(B, 1), torch.ones(B, 1, 2), torch.zeros(B, 1, dtype=torch.bool))
    sig = TrajectorySignals(xy, h, v, ctx)
    bare, sat = SpeedLimit(scale=0.5)(sig)[0], SpeedLimit(scale=0.5, saturation=1.0)(sig)[0]
    assert bare[1] > bare[0] and torch.allclose(sat, torch.full((2,), math.tanh(0.5)))
    v2 = v.clone()
    v2[0, 0] = 15.0  # 1.08 x the 13.9 m/s limit: tolerated with a 20 % relative tolerance
    sig2 = TrajectorySignals(xy, h, v2, ctx)
    assert SpeedLimit()(sig2)[0, 0] < 0 < SpeedLimit(relative_tolerance=0.2)(sig2)[0, 0]
    # a follower 10 m behind driving the same way at 15 m/s runs into the slow ego at constant velocity
    state = torch.tensor([[[-10.0, 0.0, 15.0, 0.0, 0, 0, 0.0, 1.0]]])
    valid = torch.ones(1, 1, dtype=torch.bool)
    nxy, nh = RuleContext.constant_velocity(state, valid, T, 0.5)
    ego_ext = torch.tensor([[4.0, 2.0]])
    follower = RuleContext.followers(state[:, :, :], torch.tensor([[[4.0, 2.0]]]), ego_ext)
    assert follower.tolist() == [[True]]
    assert not RuleContext.followers(torch.tensor([[[-10.0, 0.0, -15.0, 0.0, 0, 0, 0.0, -1.0]]]),
                                     torch.tensor([[[4.0, 2.0]]]), ego_ext).any()  # oncoming
    ctx3 = RuleContext(ego_extent=ego_ext, neigh_xy=nxy, neigh_heading=nh, neigh_extent=torch.tensor([[[4.0, 2.0]]]),
                       neigh_valid=valid, neigh_follower=follower)
    slow_xy, slow_h, slow_v = _straight_branches(1, 1, T, speed=2.0)
    sig3 = TrajectorySignals(slow_xy, slow_h, slow_v, ctx3)
    assert CollisionAvoidance()(sig3)[0, 0] < 0
    assert CollisionAvoidance(ignore_followers=True)(sig3)[0, 0] > 0
    with pytest.raises(ValueError):
        SpeedLimit(saturation=0.0)


def test_followers_use_the_lateral_separation():
    """A car beside and slightly behind, in the next lane (3.5 m to the left), is no follower:
    the collision rule keeps it, so a branch that cuts into its lane collides; a car directly
    behind in the same lane still is one."""
    T, dt = 6, 0.5
    ego_ext = torch.tensor([[4.0, 2.0]])
    nb_ext = torch.tensor([[[4.0, 2.0, ], [4.0, 2.0]]])
    # slot 0: next lane, rear bumper 5 m behind the ego's (front 1 m behind the ego's rear), same speed;
    # slot 1: same lane, 10 m behind
    state = torch.tensor([[[-5.0, 3.5, 10.0, 0.0, 0, 0, 0.0, 1.0], [-10.0, 0.2, 10.0, 0.0, 0, 0, 0.0, 1.0]]])
    follower = RuleContext.followers(state, nb_ext, ego_ext)
    assert follower.tolist() == [[False, True]]
    # both are entirely behind the rear bumper: the longitudinal test alone called both followers
    assert ((state[..., 0] + 2.0) < -2.0).all()
    valid = torch.ones(1, 2, dtype=torch.bool)
    nxy, nh = RuleContext.constant_velocity(state, valid, T, dt)
    ctx = RuleContext(ego_extent=ego_ext, neigh_xy=nxy, neigh_heading=nh, neigh_extent=nb_ext, neigh_valid=valid,
                      neigh_follower=follower)
    # the ego, slower (6 m/s), moves over into the left lane within the first second
    t = torch.arange(1, T + 1) * dt
    y = torch.clamp(t / 1.0, max=1.0) * 3.5
    xy = torch.stack((6.0 * t, y), -1)[None, None]
    sig = TrajectorySignals(xy, torch.zeros(1, 1, T), torch.full((1, 1, T), 6.0), ctx)
    assert CollisionAvoidance(ignore_followers=True)(sig)[0, 0] < 0
    # staying in its lane, the same slow ego is not charged for the same-lane follower
    xy_keep = torch.stack((6.0 * t, torch.zeros(T)), -1)[None, None]
    sig_keep = TrajectorySignals(xy_keep, torch.zeros(1, 1, T), torch.full((1, 1, T), 6.0), ctx)
    assert CollisionAvoidance(ignore_followers=True)(sig_keep)[0, 0] > 0
    assert CollisionAvoidance(ignore_followers=False)(sig_keep)[0, 0] < 0
