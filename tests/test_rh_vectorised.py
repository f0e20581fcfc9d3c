"""The RH predictor's vectorised fast paths against plain references: the blocked sibling
deduplication, the feasibility filter reduced over the samples, the collision rule on the
steps its window reads, the lane choice per unique sample, and the polyline projection."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch

from geometry.polyline import project_to_polyline
from models.lane_route import LaneRouter
from models.rh_predictor import RHPredictor
from models.spline_tree import SplineTree
from mpf_train.data.synthetic import make_synthetic_batch
from rules.stl import Always, GreaterThan
from rules.traffic import RULES, TrajectorySignals


def _random_segments(B=3, N=4, C=23, n=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n + 1, B, N, C, generator=g) * 2 + 30.0
    y = torch.randn(n + 1, B, N, C, generator=g) * 2
    # near-copies of earlier siblings, some within the tolerance, some just beyond it
    for src, dst, dx in ((0, 5, 0.05), (3, 7, 0.15), (7, 11, 0.0), (2, 13, 0.35), (20, 1, 0.1), (0, 2, 0.1),
                         (4, 3, 0.0)):
        if max(src, dst) >= C:
            continue
        x[:, :, :, dst] = x[:, :, :, src] + dx
        y[:, :, :, dst] = y[:, :, :, src]
    ok = torch.rand(B, N, C, generator=g) > 0.25
    return dict(x=x, y=y), ok


def _duplicates_reference(seg, ok, prior, tol):
    """Loop over the candidate pairs, distances by cdist on the middle and end samples."""
    n, B, N, C = seg["x"].shape
    n -= 1
    dist = []
    for j in sorted({(n - 1) // 2 + 1, n}):
        xy = torch.stack((seg["x"][j], seg["y"][j]), -1).reshape(B * N, C, 2)
        dist.append(torch.cdist(xy, xy).reshape(B, N, C, C))
    gap = torch.stack(dist).amax(0)
    out = torch.zeros(B, N, C, dtype=torch.bool)
    for i in range(C):
        for j in range(C):
            outranks = bool(prior[i] > prior[j]) or (bool(prior[i] == prior[j]) and i < j)
            if i != j and outranks:
                out[:, :, j] |= ok[:, :, i] & (gap[:, :, j, i] <= tol)
    return out


def test_blocked_duplicates_match_a_pairwise_loop():
    tree = SplineTree()
    g = torch.Generator().manual_seed(1)
    for C, seed in ((23, 0), (58, 1), (5, 2)):
        seg, ok = _random_segments(C=C, seed=seed)
        prior = torch.randint(0, 4, (C,), generator=g).float()  # many ties: the index breaks them
        ref = _duplicates_reference(seg, ok, prior, tree.dedup_tolerance)
        assert ref.any() and not ref.all()
        for blocks in (1, 2, 4, 7):
            tree._dedup_blocks = blocks
            assert torch.equal(tree._duplicates(seg, ok, prior), ref), (C, blocks)
        # a per-node prior takes the general path
        B, N = ok.shape[:2]
        assert torch.equal(tree._duplicates(seg, ok, prior.expand(B, N, C)), ref)


def test_duplicates_skipped_for_nodes_with_enough_children_keep_the_first_children():
    # with `needed`, a node that already keeps `needed` candidates skips later row blocks: its
    # first `needed` kept candidates (all the tree uses) are those of the full computation
    tree = SplineTree()
    for C, needed, seed in ((23, 3, 0), (58, 10, 1), (40, 6, 3)):
        seg, ok = _random_segments(B=5, N=6, C=C, seed=seed)
        full = tree._duplicates(seg, ok, None)
        assert full.any()
        for blocks in (1, 3, 4):
            tree._dedup_blocks = blocks
            part = tree._duplicates(seg, ok, None, needed=needed)
            keep_full, keep_part = ok & ~full, ok & ~part
            rank = torch.arange(C).expand_as(ok)
            first = lambda keep: torch.where(keep, rank, C + rank).sort(-1).values[..., :needed]
            assert torch.equal(first(keep_full), first(keep_part)), (C, blocks)
            if blocks > 1:  # some rows were skipped (reported as not duplicated)
                assert (full & ~part).any()
        tree._dedup_blocks = SplineTree._dedup_blocks


def test_feasibility_reduced_over_samples_matches_the_per_sample_filter():
    g = torch.Generator().manual_seed(0)
    for limits in ({}, {"v_min": 0.5}, {"a_max": 1.0, "max_curvature": 0.05}):
        tree = SplineTree(feasibility=limits)
        n, B, N, C = 5, 4, 3, 40
        seg = {k: torch.randn(n, B, N, C, generator=g) * s for k, s in
               (("speed", 10.0), ("accel", 1.5), ("lateral_accel", 2.0), ("yaw_rate", 1.0), ("curvature", 0.02))}
        seg["speed"] = seg["speed"].abs() + 1.0
        seg["cos"] = 1.0 - 0.3 * torch.rand(n, B, N, C, generator=g)
        seg["accel"][2, 0, 0, :5] = torch.tensor([-6.0, 4.0, 4.0011, -6.0011, float("nan")])  # bounds, tolerance, NaN
        # reference: the filter at every sample, the start sample with speed 0 and the heading ok
        speed = seg["speed"].clone()
        speed[0] = 0.0
        heading = torch.where(seg["cos"] >= math.cos(tree.limits["max_heading"]) - 1e-6, 0.0, math.pi)
        heading[0] = 0.0
        ref = tree.feasible(heading, speed, seg["accel"], seg["lateral_accel"], seg["yaw_rate"],
                            seg["curvature"]).all(0)
        got = tree._feasible_segments(seg)
        assert torch.equal(got, ref)
        if "v_min" in limits:  # the start sample's speed 0 is below v_min: nothing passes
            assert not ref.any()
        else:
            assert ref.any() and not ref.all()


def _signals(B=24, M=9, seed=0):
    model = RHPredictor()
    batch = make_synthetic_batch(B, num_neighbors=M, horizon=8, seed=seed)
    g = torch.Generator().manual_seed(seed)
    batch.neigh_hist[..., :2] += 3.0 * torch.randn(batch.neigh_hist[..., :2].shape, generator=g)
    return model.plan(batch)


def test_collision_on_the_steps_its_window_reads():
    route, tree, sig = _signals()
    full = TrajectorySignals(sig.xy, sig.heading, sig.speed, sig.context, sig.pieces)
    for interval in ([0, 3], [1, 5], [2, 2], [0, 40], [9, 12], None):
        rule = RULES["collision"](interval=interval, ignore_followers=True)
        for approx in ("true", "logsumexp"):
            ref = Always(GreaterThan(None, rule.margin), interval).robustness(
                full.clearance(rule.candidates, True), approx, 0.3)
            got = rule.raw_robustness(sig, approx, 0.3)
            assert torch.allclose(got, ref, atol=1e-6, rtol=0), (interval, approx)
    # the cut signals cover the first steps of every branch, the pieces too
    cut = sig.truncated(3)
    assert cut.xy.shape[2] == 3 and torch.equal(cut.xy, sig.xy[:, :, :3])
    assert torch.equal(cut.clearance(4, True), full.clearance(4, True)[..., :3])
    assert sig.truncated(8) is sig and sig.truncated(3) is cut


def _lane_reference(sig: TrajectorySignals):
    """Per branch and step (loops over the lanes): the nearest lane among the branch's own lanes
    (its stage's ``piece_lanes`` row, the followed lanes where none of them exists), the lanes
    being each hypothesis and its neighbours (offsets interpolated along the route point index
    with ``np.interp``, existing where both route points around the projection have them), with
    the heading error and speed limit of the hypothesis it belongs to."""
    ctx = sig.context
    B, K, T, _ = sig.xy.shape
    H, R = ctx.route_points.shape[1], ctx.route_points.shape[2]
    lat, index, head, seg = project_to_polyline(sig.xy.reshape(B, K * T, 2), ctx.route_points)
    err = (sig.heading.reshape(B, 1, K * T) - head + math.pi) % (2 * math.pi) - math.pi
    lim = ctx.route_speed_limit.gather(2, seg)
    # each step's row in its stage's piece_lanes: leaf k's node at stage s is k // (K / N_s)
    allowed = torch.zeros(B, 3 * H, K, T, dtype=torch.bool)
    for (xy, _, _, t0), lanes in zip(sig.pieces, sig.piece_lanes):
        n, N = xy.shape[2], xy.shape[1]
        node = torch.arange(K) // (K // N)
        allowed[..., t0:t0 + n] = lanes[:, node].permute(0, 2, 1)[..., None]
    allowed = allowed.reshape(B, 3 * H, K * T)
    idx = index.numpy()
    grid = np.arange(R)
    best = torch.full((B, K * T), math.inf)
    out = [torch.zeros(B, K * T) for _ in range(3)]
    for lane in range(3 * H):
        g, h = divmod(lane, H)
        if g == 0:
            x, ok = lat[:, h], ctx.route_valid[:, h, None].expand(B, K * T)
        else:
            prof = ctx.route_side_offset[:, h, g - 1].numpy()
            have = ctx.route_side_valid[:, h, g - 1].numpy()
            q = np.clip(idx[:, h], 0, R - 1)
            d = np.stack([np.interp(q[b], grid, prof[b]) for b in range(B)])
            i0 = np.clip(np.floor(idx[:, h]), 0, R - 2).astype(int)
            both = np.take_along_axis(have, i0, 1) & np.take_along_axis(have, i0 + 1, 1)
            x = lat[:, h] - torch.tensor(d, dtype=lat.dtype)
            ok = ctx.route_valid[:, h, None] & torch.tensor(both)
        cost = torch.where(ok & allowed[:, lane], x.abs(), torch.where(ok & (g == 0), x.abs() + 1e4, torch.full_like(x, math.inf)))
        take = cost < best
        best = torch.where(take, cost, best)
        for o, v in zip(out, (x, err[:, h], lim[:, h])):
            o.copy_(torch.where(take, v, o))
    return [o.reshape(B, K, T) for o in out]


def test_lane_choice_per_unique_sample_matches_the_per_branch_reference():
    route, tree, sig = _signals(seed=3)
    # a second hypothesis that forks off to the left (the synthetic road has none), faster, and
    # missing for some agents; its neighbour offsets those of the first, less 0.5 m; every
    # segment's own lanes drawn at random
    ctx = sig.context
    p0 = ctx.route_points[:, :1]
    c, s = math.cos(0.25), math.sin(0.25)
    p1 = torch.stack((c * p0[..., 0] - s * p0[..., 1], s * p0[..., 0] + c * p0[..., 1], p0[..., 2] + 0.25), -1)
    valid = ctx.route_valid.clone()
    valid[:, 1] = torch.arange(valid.shape[0]) % 3 != 0
    side = torch.cat((ctx.route_side_offset, ctx.route_side_offset - 0.5), 1)
    side_valid = torch.cat((ctx.route_side_valid, ctx.route_side_valid), 1)
    ctx = dataclasses.replace(ctx, route_points=torch.cat((p0, p1), 1), route_valid=valid, route_side_offset=side,
                              route_side_valid=side_valid,
                              route_speed_limit=torch.cat((ctx.route_speed_limit[:, :1], ctx.route_speed_limit[:, :1] + 5), 1))
    g = torch.Generator().manual_seed(0)
    lanes = [torch.rand(xy.shape[0], xy.shape[1], 6, generator=g) < 0.4 for xy, _, _, _ in sig.pieces]
    sig = TrajectorySignals(sig.xy, sig.heading, sig.speed, ctx, sig.pieces, lanes)
    assert ctx.route_side_valid.any() and (sig.lane[2] > ctx.route_speed_limit[:, :1].amax(-1)[:, :, None]).any()
    ref = _lane_reference(sig)
    for got, want in zip(sig.lane, ref):
        # heading errors: the same angle up to the wrap at +-pi
        diff = (got - want).abs()
        if got is sig.lane[1]:
            diff = torch.minimum(diff, (diff - 2 * math.pi).abs())
        assert float(diff.max()) < 1e-4
    # a lane-keeping branch is scored against its followed lane only: |lateral| is never smaller
    # than against the nearest of every lane (the scoring before branches had lanes of their own)
    nearest = TrajectorySignals(sig.xy, sig.heading, sig.speed, ctx, sig.pieces).lane[0]
    assert (sig.lane[0].abs() >= nearest.abs() - 1e-5).all() and (sig.lane[0].abs() > nearest.abs() + 1.0).any()


def test_polyline_projection_matches_a_brute_force_reference():
    g = np.random.default_rng(0)
    B, H, R, Q = 5, 3, 12, 40
    s = np.cumsum(g.uniform(0.5, 2.0, (B, H, R)), -1)
    heading = np.cumsum(g.normal(0, 0.15, (B, H, R)), -1)
    xy = np.stack((np.cumsum(np.cos(heading) * 1.5, -1), np.cumsum(np.sin(heading) * 1.5, -1)), -1)
    poly = np.concatenate((xy, heading[..., None]), -1)
    near = xy[:, 0, g.integers(0, R, Q)]  # [B, Q, 2] around the first polyline's vertices
    pts = near + g.normal(0, 1.5, (B, Q, 2))
    pts_t, poly_t = torch.tensor(pts, dtype=torch.float32), torch.tensor(poly, dtype=torch.float32)
    lateral, index, _, seg = project_to_polyline(pts_t, poly_t)
    pts, xy = pts_t.double().numpy(), poly_t[..., :2].double().numpy()  # the float32 inputs, exactly
    checked = 0
    for b in range(B):
        for h in range(H):
            for q in range(Q):
                p = pts[b, q]
                d2 = ((xy[b, h] - p) ** 2).sum(-1)
                j = int(np.argmin(d2))
                if np.sort(d2)[1] - d2[j] < 1e-3:  # a near tie of the nearest vertex: either is right
                    continue
                checked += 1
                best = None
                for a in (max(j - 1, 0), min(j, R - 2)):
                    pa, d = xy[b, h, a], xy[b, h, a + 1] - xy[b, h, a]
                    t = float(np.dot(p - pa, d) / np.dot(d, d))
                    t = min(t, 1.0) if a == 0 else (max(t, 0.0) if a == R - 2 else min(max(t, 0.0), 1.0))
                    dist = float(((p - pa - t * d) ** 2).sum())
                    lat = float((d[0] * (p - pa)[1] - d[1] * (p - pa)[0]) / np.linalg.norm(d))
                    if best is None or dist < best[0]:
                        best = (dist, lat, a + t, a)
                assert abs(float(lateral[b, h, q]) - best[1]) < 1e-3
                assert abs(float(index[b, h, q]) - best[2]) < 1e-4 and int(seg[b, h, q]) == best[3]
    assert checked > 0.9 * B * H * Q


def test_projection_onto_valid_polylines_only():
    from geometry.polyline import project_to_valid_polylines

    g = torch.Generator().manual_seed(4)
    B, H, R, Q = 7, 3, 9, 11
    pts, poly = torch.randn(B, Q, 2, generator=g) * 10, torch.randn(B, H, R, 3, generator=g) * 10
    valid = torch.rand(B, H, generator=g) > 0.4
    valid[:, 0] = False  # the first polyline is projected for every agent all the same
    valid[0, 1:] = True
    full = project_to_polyline(pts, poly)
    part = project_to_valid_polylines(pts, poly, valid)
    keep = valid.clone()
    keep[:, 0] = True
    for f, p in zip(full, part):
        assert torch.equal(f[keep], p[keep]) and not p[~keep].any()
    assert (~keep).any()
