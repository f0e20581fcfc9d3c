"""Lane changes in the RH predictor and in the data: neighbouring lanes from the lane topology
(SUMO lane ids, or geometry where a map has none), lane-change terminals on the target lane's
centre line along the route, lane rules scored against each branch's own lanes, real lane
changes counted in the store, and successors at forks ordered by heading continuity.

Reference values come from hand geometry (circles, straight lines), not from the code under test."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch

from models.lane_route import LaneRouter, order_successors
from models.rh_predictor import RHPredictor
from models.spline_tree import LANE
from mpf_train.data.lanes import LEFT, RIGHT, build_grid, lane_neighbours, segment_lanes, sumo_lane_neighbours
from mpf_train.data.raw import RawLanes
from mpf_train.data.synthetic import arc_points, make_synthetic_batch
from rules.traffic import LaneKeeping, RuleContext, TrajectorySignals
from tests.conftest import FakeSource, make_recording, straight_lanes


def _narrowing(batch, slope: float):
    """The synthetic batch with its left lane converging: its centre ``3.5 - slope * (s + 20)`` m
    left of the agent's lane (the lanes are straight: curvature 0)."""
    lanes = batch.lanes.clone()
    x = lanes[:, -1, :, 0]
    lanes[:, -1, :, 1] = 3.5 - slope * (x + 20.0)
    lanes[:, -1, :, 2] = -math.atan(slope)
    return dataclasses.replace(batch, lanes=lanes)


def _change_branches(model, dist, side: int):
    """``[B, K]`` valid leaves whose terminals are all lane terminals into lane ``side`` (1 left)."""
    tree = dist.tree
    C = len(model.tree.lane_change)
    change = model.tree.lane_change[((tree.candidate - 2) % C).clamp(0, C - 1)]
    return dist.valid & (tree.kinds == LANE).all(-1) & (change == side).all(-1)


def test_neighbour_offsets_follow_the_lane_topology_on_a_curve():
    k = 0.02  # a 50 m radius: the neighbour lane 3.5 m to the left of the agent's
    b = make_synthetic_batch(3, curvature=k, lane_points=60, seed=1)  # polylines within 1 cm of the arcs
    route = LaneRouter()(b, torch.full((3,), 60.0))
    assert route.side_offset.shape == (3, 1, 2, route.points.shape[2])
    assert not route.side_valid[:, :, 0].any()  # no lane on the right
    left = route.side_valid[:, 0, 1]
    assert left[:, : left.shape[1] // 2].all()  # along the route where the left lane runs beside it
    # the left lane's centre at every route point: the circle of radius 1/k - 3.5 around (0, 1/k)
    p = route.points[:, 0]
    foot = p[..., :2] + route.side_offset[:, 0, 1, :, None] * torch.stack((-p[..., 2].sin(), p[..., 2].cos()), -1)
    radius = torch.linalg.vector_norm(foot - torch.tensor([0.0, 1 / k]), dim=-1)
    assert float((radius - (1 / k - 3.5))[left].abs().max()) < 0.02
    # without topology in the batch: nominal lanes on both sides
    nominal = LaneRouter()(dataclasses.replace(b, lane_side=None), torch.full((3,), 60.0))
    assert nominal.side_valid.all() and torch.allclose(nominal.side_offset[:, 0, 1], torch.tensor(3.5))


def test_lane_change_leaves_end_on_the_target_lane_centre_line():
    # a left lane that converges by 1 m over 60 m: a constant offset measured at the agent puts
    # the end of a lane change ~0.8 m beside it; the offset along the route puts it on the lane
    slope = 1.0 / 60.0
    b = _narrowing(make_synthetic_batch(2, curvature=0.0, speed=torch.tensor([10.0, 14.0]), seed=2), slope)
    model = RHPredictor().eval()
    with torch.no_grad():
        dist = model.branch_distribution(b)
    into_left = _change_branches(model, dist, 1)
    assert into_left.any(-1).all()
    end = dist.trajectories[..., -1, :2][into_left]  # [n, 2]
    want_y = 3.5 - slope * (end[:, 0] + 20.0)  # the left lane's centre at the end's x (straight road)
    assert float((end[:, 1] - want_y).abs().max() * math.cos(math.atan(slope))) < 0.03
    assert float((end[:, 1] - 3.5).abs().max()) > 0.5  # not at the agent's offset
    # no terminal on the right, where the map has no lane
    C = len(model.tree.lane_change)
    change = model.tree.lane_change[((dist.tree.candidate - 2) % C).clamp(0, C - 1)]
    assert not (dist.valid[..., None] & (dist.tree.kinds == LANE) & (change == -1)).any()
    # lane keeping scores it against the lane it enters: on it at the end; it crosses the
    # boundary mid-way (|lateral| > 1 m), where lane keeping is violated
    lateral, _, _ = model.plan(b)[2].lane
    assert (lateral[..., -2:][into_left].abs() < 0.1).all()
    keep_rule = dist.robustness[..., dist.rule_names.index("lane_keeping")]
    assert (keep_rule[into_left] < 0).all()


def _two_lane_context(T: int):
    """A straight road along x with a neighbour lane 3.5 m to the left: one hypothesis."""
    R = 32
    s = torch.linspace(-5.0, 80.0, R)
    points = torch.stack((s, torch.zeros(R), torch.zeros(R)), -1)[None, None]
    side = torch.tensor([0.0, 3.5]).view(1, 1, 2, 1).expand(1, 1, 2, R)
    valid = torch.tensor([False, True]).view(1, 1, 2, 1).expand(1, 1, 2, R)
    return RuleContext(
        ego_extent=torch.tensor([[4.5, 1.8]]), neigh_xy=torch.zeros(1, 0, T, 2), neigh_heading=torch.zeros(1, 0),
        neigh_extent=torch.zeros(1, 0, 2), neigh_valid=torch.zeros(1, 0, dtype=torch.bool),
        route_points=points, route_speed_limit=torch.full((1, 1, R), 13.9), route_valid=torch.ones(1, 1, dtype=torch.bool),
        route_side_offset=side, route_side_valid=valid)


def test_lane_keeping_penalises_drifting_onto_the_neighbouring_lane():
    T = 8
    ctx = _two_lane_context(T)
    t = torch.arange(1, T + 1, dtype=torch.float32)
    y = 3.5 * torch.clamp(t / 4.0, max=1.0)  # onto the left lane's centre by step 4, then along it
    xy = torch.stack((10.0 * t * 0.5, y), -1)[None, None]  # [1, 1, T, 2]
    h, v = torch.zeros(1, 1, T), torch.full((1, 1, T), 10.0)
    pieces = [(xy, h, v, 0)]
    followed = torch.tensor([[[True, False, False]]])  # lanes: the followed one, right, left
    change = torch.tensor([[[True, False, True]]])
    keep = LaneKeeping(threshold=1.0)
    drift = TrajectorySignals(xy, h, v, ctx, pieces, [followed])
    assert torch.allclose(drift.lane[0][0, 0], y, atol=1e-4)  # lateral to the followed lane: y itself
    assert float(keep(drift).detach()) < 0  # leaving the followed lane violates lane keeping
    lane_change = TrajectorySignals(xy, h, v, ctx, pieces, [change])
    want = torch.where(y <= 1.75, y, y - 3.5)  # the nearer of the lane it leaves and the one it enters
    assert torch.allclose(lane_change.lane[0][0, 0], want, atol=1e-4)
    nearest = TrajectorySignals(xy, h, v, ctx, pieces)  # no branch lanes: the nearest of all (observed futures)
    assert torch.allclose(nearest.lane[0][0, 0], want, atol=1e-4)


def _arc_lanes(ids: list[str], lateral=(0.0, 3.2, -3.2)) -> RawLanes:
    """Lanes along a 100 m arc of radius 100 m: two driving the same way (offsets ``lateral[0]``,
    ``lateral[1]`` m to the left) and one the other way (``lateral[2]``)."""
    s = np.linspace(0, 100, 60)
    k = 0.01

    def arc(lat):
        return np.stack((np.sin(k * s) / k - np.sin(k * s) * lat, (1 - np.cos(k * s)) / k + np.cos(k * s) * lat), -1)

    polys = [arc(lateral[0]), arc(lateral[1]), arc(lateral[2])[::-1]]
    return RawLanes(ids=ids, polylines=polys, speed_limit=np.full(3, 13.9), width=np.full(3, 3.2), successors=[[], [], []])


def _neighbours(raw: RawLanes):
    segs = segment_lanes(raw, 20.0, 10, 4)
    side, counts = lane_neighbours(segs, raw.ids, build_grid(segs.points, 50.0, 10.0, 64))
    return segs, side, counts


def test_neighbours_from_sumo_lane_ids_and_geometrically():
    assert sumo_lane_neighbours(["e_0", "e_1", "f_0"]).tolist() == [[-1, 1], [0, -1], [-1, -1]]
    assert sumo_lane_neighbours(["a", "b"]) is None and sumo_lane_neighbours(["e_0", "e_2"]) is None
    for ids, source in ((["e_0", "e_1", "f_0"], "from_ids"), (["a", "b", "c"], "geometric")):
        segs, side, counts = _neighbours(_arc_lanes(ids))
        lane = segs.lane_index
        n = int((lane == 0).sum())
        assert n == int((lane == 1).sum()) == 5
        # piece k of the right lane has piece k of the left lane on its left, and vice versa
        assert side[lane == 0, LEFT].tolist() == list(range(n, 2 * n)) and (side[lane == 0, RIGHT] == -1).all()
        assert side[lane == 1, RIGHT].tolist() == list(range(n)) and (side[lane == 1, LEFT] == -1).all()
        assert (side[lane == 2] == -1).all()  # the opposite direction is no neighbour
        assert counts[f"lane_neighbour_links_{source}"] == 2 * n
    # neighbours the map names (each lane's left, right) come first, checked the same way
    raw = _arc_lanes(["a", "b", "c"])
    segs = segment_lanes(raw, 20.0, 10, 4)
    side, counts = lane_neighbours(segs, raw.ids, build_grid(segs.points, 50.0, 10.0, 64),
                                   np.array([[1, -1], [-1, 0], [-1, -1]]))
    assert counts["lane_neighbour_links_from_map"] == 10 and counts["lane_neighbour_links_geometric"] == 0
    assert side[segs.lane_index == 0, LEFT].tolist() == list(range(5, 10))
    # ids that name neighbours the geometry contradicts (10 m apart) are rejected, and counted
    _, side, counts = _neighbours(_arc_lanes(["e_0", "e_1", "f_0"], lateral=(0.0, 10.0, -3.2)))
    assert (side == -1).all() and counts["lane_neighbour_links_rejected"] == 10


def test_real_lane_changes_counted_in_the_store_and_flagged_in_samples(tmp_path):
    from mpf_train.data.datamodule import SampleDataset
    from mpf_train.data.store import get_or_build

    rec = make_recording()
    rec.xy[20:, 0, 1] = 3.5  # agent 0 moves onto the left lane (b0) at frame 20
    store = get_or_build(FakeSource({"train": [rec], "val": [make_recording(name="rec-val")]}, straight_lanes()), tmp_path)
    stats = store.stats()
    assert stats["train"]["lane_change_steps"] == 1 and stats["train"]["agents_changing_lanes"] == 1
    assert stats["val"]["lane_change_steps"] == 0
    assert stats["train"]["lane_neighbour_links_geometric"] > 0
    split = store.split("train")
    assert (split["lane_side"] >= 0).sum() == stats["train"]["lane_neighbour_links_geometric"]
    samples = split["samples"]
    ds = SampleDataset(split)
    batch = ds.__getitems__(np.arange(len(samples)))
    T = split.params.horizon
    want = (samples[:, 1] == 0) & (samples[:, 2] < 20) & (samples[:, 2] + T >= 20)
    assert batch.lane_change.tolist() == want.tolist()
    assert stats["train"]["scenes_changing_lanes"] == int(want.sum()) > 0
    # the batch carries the neighbours of its lane slots (on the left of a0: b0)
    i = int(np.flatnonzero((samples[:, 1] == 0) & (samples[:, 2] == 10))[0])
    left = batch.lane_side[i, :, LEFT]
    own = int(batch.lanes[i, :, :, 1].abs().amax(-1).argmin())  # the slot of a0 (y = 0 in the agent frame)
    assert left[own] >= 0 and torch.allclose(batch.lanes[i, left[own], :, 1], torch.tensor(3.5), atol=1e-4)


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


def test_the_lane_change_slice_of_the_results():
    from mpf_train.report import lane_change_lines, lane_change_slice

    scenes = {"lane_change": np.array([True, False, False, True]),
              "rh/ade": np.array([4.0, 1.0, 2.0, 6.0]), "rh/min_ade": np.array([2.0, 0.5, 0.5, np.nan])}
    sl = lane_change_slice(scenes, ["rh"])
    assert sl["scenes"] == {"lane_change": 2, "other": 2}
    assert sl["rh"]["lane_change"] == {"ADE": 5.0, "minADE": 2.0}  # NaN scenes left out
    assert sl["rh"]["other"] == {"ADE": 1.5, "minADE": 0.5}
    assert lane_change_slice({"rh/ade": np.zeros(2)}, ["rh"]) is None
    lines = lane_change_lines({"rows": ["rh"], "slices": {"lane_change": sl}})
    assert any("| 5.000 | 2.000 | 1.500 | 0.500 |" in line for line in lines)
    assert lane_change_lines({"rows": ["rh"], "slices": {"lane_change": None}}) == []
