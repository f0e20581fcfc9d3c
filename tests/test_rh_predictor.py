"""The rule-hierarchy predictor: lane choice, spline tree, feasibility, Boltzmann sampling,
lane hypotheses at forks, the lane-free fallback, gradients, the plot."""
from __future__ import annotations

import dataclasses
import math
import re
from pathlib import Path

import pytest
import torch

from models.batch import Prediction
from models.lane_route import enumerate_paths
from models.rh_config import BoltzmannConfig, RewardConfig, RHTreeConfig, RouteConfig
from models.rh_predictor import RHPredictor
from models.spline_tree import FIXED_BRAKE, FIXED_CONSTANT, LANE, SplineTree
from models.spline_tree_config import ImportanceConfig, TreeConfig
from mpf_train.data.synthetic import arc_points, make_synthetic_batch
from tests.test_rh_reward_reference import reference_reward

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module", params=["eval", "train"])
def model(request) -> RHPredictor:
    """The predictor in evaluation mode (the exact step in the reward) and in training mode (the
    smooth step)."""
    return RHPredictor().train(request.param == "train")


def _hand_reward(m: RHPredictor, dist) -> torch.Tensor:
    """Eq. (1) of ``dist``'s robustness, computed by hand with the step of ``m``'s mode."""
    assert not m.smooth_reward and m.train_smooth_reward
    ref = reference_reward(dist.robustness.tolist(), dist.rule_mask.tolist(), smooth=m.training)
    return torch.tensor(ref, dtype=dist.rewards.dtype)


def _distance_to_arc(xy: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
    """Distance of points ``[B, ..., 2]`` to the arc of curvature ``k [B]`` through the origin."""
    k = k.reshape(-1, *([1] * (xy.dim() - 2)))
    straight = xy[..., 1].abs()
    safe = torch.where(k.abs() < 1e-6, torch.ones_like(k), k)
    centre_dist = torch.sqrt(xy[..., 0] ** 2 + (xy[..., 1] - 1 / safe) ** 2)
    return torch.where(k.abs() < 1e-6, straight, (centre_dist - 1 / safe.abs()).abs())


# ---------------------------------------------------------------------------- feasibility
def test_feasibility_filter_bounds():
    tree = SplineTree()
    names = ("heading", "speed", "accel", "lateral_accel", "yaw_rate", "curvature")
    ok = dict(heading=0.0, speed=10.0, accel=0.0, lateral_accel=0.0, yaw_rate=0.0, curvature=0.0)

    def feasible(**change):
        values = {**ok, **change}
        return bool(tree.feasible(*(torch.tensor(values[k]) for k in names)))

    assert feasible()
    assert feasible(speed=-2.0) and not feasible(speed=-2.5)
    assert feasible(speed=30.0) and not feasible(speed=30.1)  # v <= v_max (not strict)
    assert feasible(heading=0.74 * math.pi) and not feasible(heading=-0.76 * math.pi)
    assert feasible(accel=-6.0) and feasible(accel=4.0) and not feasible(accel=-6.5) and not feasible(accel=4.5)
    assert feasible(yaw_rate=-7.9) and not feasible(yaw_rate=8.5)
    # v^2 |kappa| <= 10 m/s^2 and |kappa| <= 0.25 1/m, whatever the speed (the old bound grew with v)
    assert feasible(lateral_accel=-9.9) and not feasible(lateral_accel=10.2)
    assert feasible(curvature=0.24) and not feasible(curvature=-0.3)


def test_tree_structure_and_every_valid_sample_feasible():
    speeds = torch.tensor([0.0, 5.0, 12.0, 31.0])
    b = make_synthetic_batch(4, speed=speeds, curvature=0.0)
    tree_gen = SplineTree()
    from models.lane_route import LaneRouter

    route = LaneRouter()(b, speeds * 4 + 40)
    tree = tree_gen.grow(b.current_speed, route, b.horizon, b.dt)
    B, K, T = 4, 100, b.horizon
    assert tree.positions.shape == (B, K, T, 2) and tree.valid.shape == (B, K) and tree.num_children == (10, 10)
    v = tree.valid
    lim = tree_gen.limits
    eps = 1e-3
    assert (tree.speeds[v] < lim["v_max"]).all() and (tree.speeds[v] >= lim["v_min"] - eps).all()
    assert (tree.accelerations[v] <= lim["a_max"] + eps).all() and (tree.accelerations[v] >= lim["a_min"] - eps).all()
    assert (tree.yaw_rates[v].abs() <= lim["max_yaw_rate"] + eps).all()
    assert (tree.headings[v].abs() <= lim["max_heading"] + eps).all()
    # above the 30 m/s limit only branches that slow down quickly enough stay valid
    assert 0 < v[3].sum() < K and v[1].all()
    assert (tree.speeds[3][v[3]][:, 0] < 30).all()
    # the constant-speed terminal is always in the tree; the hard brake (an emergency option by
    # default) only where nominal candidates are infeasible (above 30 m/s), and at every node with
    # the reference planner's high brake importance
    assert (tree.kinds[..., 0] == FIXED_CONSTANT).any(-1).all()
    assert ((tree.kinds[..., 0] == FIXED_BRAKE) & tree.valid).any(-1).tolist() == [False, False, False, True]
    ref = SplineTree(importance=ImportanceConfig(brake_prior=2.9)).grow(b.current_speed, route, b.horizon, b.dt)
    # (at speed 0 the brake is the constant-speed standstill again and is kept once, as that)
    assert ((ref.kinds[..., 0] == FIXED_BRAKE) & ref.valid).any(-1).tolist() == [False, True, True, True]
    tree_brake = ref
    assert (tree.kinds == LANE).any()
    t = torch.arange(1, T + 1) * b.dt
    const = (tree.kinds == FIXED_CONSTANT).all(-1)
    for i in range(B):
        leaf = int(const[i].nonzero()[0])
        expected = torch.stack((b.current_speed[i] * t, torch.zeros(T)), -1)
        assert torch.allclose(tree.positions[i, leaf], expected, atol=1e-4)
    # the hard brake never goes backwards and stops a slow agent
    brake = (tree_brake.kinds == FIXED_BRAKE).all(-1)
    assert brake.any() and (tree_brake.speeds[brake] >= -1e-4).all()


def test_duplicate_siblings_are_kept_once():
    # a standing agent: every non-accelerating terminal is the same standstill
    speeds = torch.tensor([0.0, 8.0])
    b = make_synthetic_batch(2, speed=speeds, curvature=0.0)
    from models.lane_route import LaneRouter

    route = LaneRouter()(b, speeds * 4 + 40)
    plain = SplineTree(tree=TreeConfig(dedup_tolerance=0.0)).grow(b.current_speed, route, b.horizon, b.dt)
    dedup = SplineTree().grow(b.current_speed, route, b.horizon, b.dt)

    def copies(tree):  # valid leaves within 0.1 m (every step) of another valid leaf, per agent
        p = tree.positions
        gap = (p[:, :, None] - p[:, None]).norm(dim=-1).amax(-1)
        near = (gap < 0.1) & tree.valid[:, None] & tree.valid[:, :, None]
        return (near.sum(-1) - 1).clamp_min(0)[tree.valid.any(-1)].sum(-1) if False else \
            torch.stack([(near[i].sum(-1) - 1)[tree.valid[i]].sum() for i in range(p.shape[0])])

    assert (copies(plain) > 0).all()
    assert (copies(dedup) < copies(plain)).all()
    # importance: summed terminal priors, highest on the constant-speed-twice leaf
    const = (dedup.kinds == FIXED_CONSTANT).all(-1)
    assert torch.allclose(dedup.importance[const], torch.full((2,), 6.0))


def test_samples_start_from_the_current_state(model):
    b = make_synthetic_batch(6, seed=3)
    pred = model.sample(b, 20, generator=torch.Generator().manual_seed(0))
    v0, dt = b.current_speed, b.dt
    first = pred.positions[:, :, 0]  # every sample starts at the root (0, 0), heading 0, speed v0
    assert (first.norm(dim=-1) <= (v0 * dt + 0.5 * 4.0 * dt**2 + 1e-3)[:, None]).all()
    assert (first[..., 0] > 0).all() and (pred.headings[:, :, 0].abs() < 0.5).all()


# ---------------------------------------------------------------------------- lane following
@pytest.mark.parametrize("curvature", [0.0, 0.02, -0.03])
def test_best_branch_follows_the_lane(model, curvature):
    b = make_synthetic_batch(4, curvature=curvature, seed=1)
    with torch.no_grad():
        dist = model.branch_distribution(b)
    assert not dist.lane_free.any() and dist.valid.any(-1).all()
    best = dist.rewards.masked_fill(~dist.valid, -math.inf).argmax(-1)
    traj = dist.trajectories[torch.arange(4), best]  # [B, T, 3]
    off = _distance_to_arc(traj[..., :2], torch.full((4,), curvature))
    assert off.max() < 1.0, off
    # the highest-reward branches satisfy the whole hierarchy
    assert (dist.robustness[torch.arange(4), best] >= 0).all()
    # the route lies on the arc where the lanes exist (it continues straight past their end at 80 m)
    route = dist.route
    assert route.valid[:, 0].all()
    on_lanes = (route.s[:, 0] > -5) & (route.s[:, 0] < 60)
    off_route = _distance_to_arc(route.points[:, 0, :, :2], torch.full((4,), curvature))
    assert off_route[on_lanes].max() < 0.02
    assert torch.allclose(route.points[:, 0, :, 2][on_lanes], (curvature * route.s[:, 0])[on_lanes], atol=0.01)


# ---------------------------------------------------------------------------- forks
def _fork_batch(speed: float = 9.0):
    """Lane 0 -> 1 -> fork: slot 0 straight on (lane 2), slot 1 a left curve (lane 3). The
    agent follows the left curve in its ground truth."""
    b = make_synthetic_batch(1, curvature=0.0, speed=speed, num_lanes=4, lane_points=20)
    u = torch.linspace(0, 1, 20)
    straight = lambda x0, x1: torch.stack((x0 + (x1 - x0) * u, torch.zeros(20), torch.zeros(20)), -1)
    k = 0.07
    curve = arc_points(40.0 * u, torch.tensor(k)) + torch.tensor([20.0, 0.0, 0.0])
    lanes = torch.stack((straight(-20, 0), straight(0, 20), straight(20, 60), curve))[None]
    succ = torch.tensor([[[1, -1], [2, 3], [-1, -1], [-1, -1]]])
    s = speed * torch.arange(1, b.horizon + 1) * b.dt
    gt = torch.where((s <= 20)[:, None], torch.stack((s, torch.zeros_like(s), torch.zeros_like(s)), -1),
                     arc_points((s - 20).clamp_min(0), torch.tensor(k)) + torch.tensor([20.0, 0.0, 0.0]))
    return dataclasses.replace(b, lanes=lanes, lane_succ=succ, lane_mask=torch.ones(1, 4, dtype=torch.bool),
                               lane_speed_limit=torch.full((1, 4), 13.9), lane_width=torch.full((1, 4), 3.5),
                               lane_side=torch.full((1, 4, 2), -1), fut=gt[None])  # no neighbouring lanes


def test_enumerate_paths_at_a_fork():
    succ = torch.tensor([[[1, -1], [2, 3], [-1, -1], [-1, -1]]])
    lengths = torch.full((1, 4), 20.0)
    args = (succ, lengths, torch.tensor([0]), torch.tensor([10.0]), torch.tensor([True]))
    paths, valid = enumerate_paths(*args, torch.tensor([80.0]), 4, 3)
    assert valid.tolist() == [[True, True, False]]
    assert paths[0, 0].tolist() == [0, 1, 2, -1] and paths[0, 1].tolist() == [0, 1, 3, -1]
    # a fork beyond the reach is not enumerated
    paths, valid = enumerate_paths(*args, torch.tensor([5.0]), 4, 3)
    assert valid.tolist() == [[True, False, False]]


def test_lane_hypotheses_at_a_fork():
    b = _fork_batch()
    one, two = RHPredictor(route=RouteConfig(num_lane_hypotheses=1)), RHPredictor(route=RouteConfig(num_lane_hypotheses=2))
    with torch.no_grad():
        d1, d2 = one.branch_distribution(b), two.branch_distribution(b)
    assert d1.route.valid.tolist() == [[True]] and d2.route.valid.tolist() == [[True, True]]
    assert d1.route.lanes[0, 0, :3].tolist() == [0, 1, 2]  # the paper: successor slot 0
    assert d2.route.lanes[0, 1, :3].tolist() == [0, 1, 3]
    assert d2.route.points[0, 1, -1, 2] > 0.5 and d2.route.points[0, 0, -1, 2].abs() < 1e-3
    assert (d2.tree.hypothesis == 1).any()

    def min_fde(d):
        fde = (d.trajectories[0, :, -1, :2] - b.fut[0, -1, :2]).norm(dim=-1)
        return fde.masked_fill(~d.valid[0], math.inf).min()

    assert min_fde(d2) < 1.5 and min_fde(d1) > 3.0
    # the left-turn branches satisfy the lane rules w.r.t. their own hypothesis
    left = d2.tree.hypothesis[0, :, -1] == 1
    assert (d2.robustness[0, left & d2.valid[0], 1] > 0).any()


# ---------------------------------------------------------------------------- lane-free
@pytest.mark.parametrize("case", ["no_lanes", "far", "misoriented"])
def test_lane_free_fallback(case):
    b = make_synthetic_batch(3, seed=2)
    if case == "no_lanes":
        b = dataclasses.replace(b, lane_mask=torch.zeros_like(b.lane_mask))
    elif case == "far":
        b = dataclasses.replace(b, lanes=b.lanes + torch.tensor([0.0, 50.0, 0.0]))
    else:
        rev = b.lanes.flip(-2)
        b = dataclasses.replace(b, lanes=torch.cat((rev[..., :2], rev[..., 2:] + math.pi), -1))
    model = RHPredictor()
    with torch.no_grad():
        dist = model.branch_distribution(b)
        pred = model.sample(b, 5, generator=torch.Generator().manual_seed(0))
    assert dist.lane_free.all()
    assert int(model.lane_free_count) == 6 and int(model.agents_seen) == 6  # two calls of 3 agents
    # the lane rules are dropped, the collision rule kept
    assert dist.rule_mask.tolist() == [[True, False, False, False]] * 3
    assert (dist.tree.kinds != LANE).all() and dist.valid.any(-1).all()
    assert torch.isfinite(dist.rewards).all() and torch.isfinite(pred.positions).all()
    assert torch.isclose(dist.log_probs.exp().sum(-1), torch.ones(3)).all()
    model.reset_counters()
    assert int(model.lane_free_count) == 0


def test_lane_free_and_lane_agents_in_one_batch():
    b = make_synthetic_batch(4, seed=5)
    mask = b.lane_mask.clone()
    mask[1] = False
    with torch.no_grad():
        dist = RHPredictor().branch_distribution(dataclasses.replace(b, lane_mask=mask))
    assert dist.lane_free.tolist() == [False, True, False, False]
    assert (dist.tree.kinds[1] != LANE).all() and (dist.tree.kinds[0] == LANE).any()


def test_masked_slots_with_garbage_do_not_leak():
    b = make_synthetic_batch(3, seed=10, num_neighbors=4)
    nh, nm, lm, lanes = b.neigh_hist.clone(), b.neigh_mask.clone(), b.lane_mask.clone(), b.lanes.clone()
    nm[:, 2:] = False
    nh[:, 2:] = float("nan")  # padded neighbour slots may hold anything
    lm[:, -1] = False
    lanes[:, -1] = float("nan")
    b = dataclasses.replace(b, neigh_hist=nh, neigh_mask=nm, lane_mask=lm, lanes=lanes)
    with torch.no_grad():
        dist = RHPredictor().branch_distribution(b)
    assert torch.isfinite(dist.rewards).all() and torch.isfinite(dist.trajectories).all()
    assert not dist.lane_free.any()


# ---------------------------------------------------------------------------- sampling
def test_sample_api_and_boltzmann_frequencies(model):
    b = make_synthetic_batch(2, seed=4)
    pred = model.sample(b, 20, generator=torch.Generator().manual_seed(1))
    assert isinstance(pred, Prediction) and pred.positions.shape == (2, 20, b.horizon, 2)
    assert pred.headings.shape == (2, 20, b.horizon) and pred.log_weights is None
    again = model.sample(b, 20, generator=torch.Generator().manual_seed(1))
    assert torch.equal(pred.positions, again.positions)
    with torch.no_grad():
        dist = model.branch_distribution(b)
        many = model.sample_branches(dist, 20000, torch.Generator().manual_seed(2))
    # map each sample back to its branch and compare frequencies with p = softmax(R / zeta)
    flat = dist.trajectories[..., :2].flatten(2)  # [B, K, 2T]
    idx = torch.cdist(many.positions.flatten(2), flat).argmin(-1)  # [B, N]: the first branch with that trajectory
    K = flat.shape[1]
    freq = torch.stack([torch.bincount(i, minlength=K) for i in idx]).float() / 20000
    probs = dist.log_probs.exp()
    # branches with identical trajectories are one outcome: pool their probabilities on the first of them
    canonical = torch.cdist(flat, flat).argmin(-1)  # [B, K]
    pooled = torch.zeros_like(probs).scatter_add_(1, canonical, probs)
    assert 0.5 * (freq - pooled).abs().sum(-1).max() < 0.05  # total variation; 20,000 draws (about 0.02 measured; 0.6 against uniform)
    # (R + lambda (2 I - 1 - mean rho)) / zeta, I the fitted prior: sigmoid of a per-leaf score,
    # here summed leaf by leaf and stage by stage from the shipped weights
    from models.branch_prior import FITTED, BranchPrior
    from models.spline_tree import CANDIDATE_FEATURES

    lam = float(model.importance_weight.detach())
    route = dist.route
    table = model.tree.candidate_features(route.num_hypotheses).tolist()
    x = BranchPrior.agent_features(b, route).tolist()
    unit = torch.zeros_like(probs)
    for i in range(unit.shape[0]):
        for k in range(unit.shape[1]):
            z = FITTED["bias"]
            for st, c in enumerate(dist.tree.candidate[i, k].tolist()):
                z += sum(w * f for w, f in zip(FITTED["stage_weights"][st], table[c]))
                z += table[c][CANDIDATE_FEATURES.index("accel")] * sum(
                    u * a for u, a in zip(FITTED["accel_interactions"][st], x[i]))
            unit[i, k] = 1.0 / (1.0 + math.exp(-z))
    rewards = _hand_reward(model, dist)
    assert torch.allclose(dist.rewards, rewards, atol=2e-5)
    energy = (rewards + lam * (2 * unit - 1 - dist.robustness.mean(-1))) / model.zeta
    expected = torch.softmax(energy.masked_fill(~dist.valid, -math.inf), -1)
    assert torch.allclose(probs, expected, atol=1e-6)
    # branch_prior="tree": I the tree's hand-set importance normalised to [0, 1]
    tree_model = RHPredictor(boltzmann=BoltzmannConfig(branch_prior="tree")).train(model.training)
    with torch.no_grad():
        dt_ = tree_model.branch_distribution(b)
    lo, hi = -0.5, 3.0  # terminal priors: the grid's lowest 1 - 0.3 - 0.4 x 1.5 - 2 x 0.3, the constant's 3
    unit = (dt_.tree.importance - 2 * lo) / (2 * hi - 2 * lo)
    energy = (_hand_reward(tree_model, dt_) + lam * (2 * unit - 1 - dt_.robustness.mean(-1))) / tree_model.zeta
    expected = torch.softmax(energy.masked_fill(~dt_.valid, -math.inf), -1)
    assert torch.allclose(dt_.log_probs.exp(), expected, atol=1e-6)
    # importance_weight = 0: the paper's softmax(R / zeta), R eq. (1) by hand
    paper = RHPredictor(boltzmann=BoltzmannConfig(importance_weight=0.0)).train(model.training)
    with torch.no_grad():
        d0 = paper.branch_distribution(b)
    expected = torch.softmax(_hand_reward(paper, d0).masked_fill(~d0.valid, -math.inf) / 0.326, -1)
    assert torch.allclose(d0.log_probs.exp(), expected, atol=1e-6)
    assert (probs[~dist.valid] == 0).all()


def test_gradients_reach_zeta_and_rule_scales():
    # near the (tolerated) speed limit, so that the saturated speed-limit robustness still varies
    b = make_synthetic_batch(3, seed=6, speed=16.0)
    nh = b.neigh_hist.clone()
    nh[:, 0, :, 0] = 28.0  # a stopped car 28 m ahead in the agent's lane
    nh[:, 0, :, 1:6] = 0.0
    b = dataclasses.replace(b, neigh_hist=nh)
    # a prior share below 1 keeps the mean robustness in the logits (with 1 the scales act through the step alone)
    model = RHPredictor(boltzmann=BoltzmannConfig(importance_weight=0.5))
    dist = model.branch_distribution(b)
    target = (dist.trajectories[..., :2] - b.fut[:, None, :, :2]).norm(dim=-1).mean(-1)
    target = target.masked_fill(~dist.valid, math.inf).argmin(-1)
    loss = -dist.log_probs.gather(1, target[:, None]).mean()
    loss.backward()
    assert model.log_zeta.grad is not None and model.log_zeta.grad.abs() > 1e-6
    for rule in model.hierarchy.rules:
        g = rule.log_scale.grad
        assert g is not None and torch.isfinite(g) and g.abs() > 1e-8, rule.name
    # the differentiable sample: same values as the plain sample, gradients to zeta and scales
    model.zero_grad()
    plain = model.sample(b, 8, generator=torch.Generator().manual_seed(3))
    soft = model.sample(b, 8, generator=torch.Generator().manual_seed(3), differentiable=True)
    assert torch.allclose(plain.positions, soft.positions, atol=1e-4)
    (soft.positions[..., 0].sum() + soft.headings.sum()).backward()
    assert model.log_zeta.grad.abs() > 0
    assert any(r.log_scale.grad is not None and r.log_scale.grad.abs() > 0 for r in model.hierarchy.rules)


def test_hierarchy_from_yaml_path_and_smooth_reward():
    model = RHPredictor(hierarchy=ROOT / "configs/rules/no_speed_limit.yaml", reward=RewardConfig(smooth=True),
                        tree=RHTreeConfig(max_children=(6, 5)))
    b = make_synthetic_batch(2, seed=7)
    with torch.no_grad():
        dist = model.branch_distribution(b)
    assert dist.rule_names == ["collision", "lane_keeping", "lane_heading"] and dist.robustness.shape == (2, 30, 3)
    with pytest.raises(ValueError):
        RHPredictor(boltzmann=BoltzmannConfig(temperature=0.0))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_runs_on_cuda():
    model = RHPredictor().cuda()
    b = make_synthetic_batch(8, seed=8).to("cuda")
    pred = model.sample(b, 20, generator=torch.Generator("cuda").manual_seed(0))
    assert pred.positions.device.type == "cuda" and torch.isfinite(pred.positions).all()


# ---------------------------------------------------------------------------- hygiene, plot
def test_models_and_rules_stay_framework_free():
    files = [ROOT / p for p in ("models/rh_predictor.py", "models/spline_tree.py", "models/lane_route.py",
                                "rules/stl.py", "rules/traffic.py", "rules/hierarchy.py")]
    for f in files:
        text = f.read_text()
        assert not re.search(r"^\s*(import|from)\s+(lightning|pytorch_lightning|hydra|mpf_train)\b", text, re.M), f
        assert ".numpy()" not in text, f


def test_plot_fig3(tmp_path, model):
    from mpf_train.rh_plot import plot_rh_tree, save_png

    b = make_synthetic_batch(2, curvature=0.03, seed=9)
    with torch.no_grad():
        dist = model.branch_distribution(b)
    fig = plot_rh_tree(b, dist, 1)
    ax = fig.axes[0]
    assert any(line.get_linestyle() == "--" for line in ax.get_lines())  # the followed lane, dashed
    assert len(ax.collections) >= 1 and len(ax.patches) == int(b.neigh_mask[1].sum()) + 1
    path = save_png(fig, tmp_path / "tree.png")
    assert path.stat().st_size > 10_000


def _paths_reference(succ, lengths, start, offset, valid, reach, depth, H):
    """Every slot combination in rank order (earliest fork varying fastest), walked one agent at
    a time by the legality rules of :func:`enumerate_paths`; the first ``H`` legal ones."""
    import itertools

    B, L, S = succ.shape
    width = 1 if (H == 1 or S == 1 or depth == 1) else S
    out, out_valid = torch.full((B, H, depth), -1), torch.zeros(B, H, dtype=torch.bool)
    for b in range(B):
        found = []
        for combo in (c[::-1] for c in itertools.product(range(width), repeat=depth - 1)):
            if not valid[b]:
                break
            lane, alive, legal_all = int(start[b]), True, True
            travelled = float(lengths[b, lane] - offset[b])
            path = [lane]
            for slot in combo:
                nexts = succ[b, lane].tolist()
                nxt = nexts[slot]
                if alive:
                    if travelled < float(reach[b]):
                        legal = nxt >= 0 or (all(x < 0 for x in nexts) and slot == 0)
                    else:
                        legal = slot == 0
                else:
                    legal = slot == 0
                legal_all &= legal
                alive = alive and nxt >= 0
                if alive:
                    lane = nxt
                travelled += float(lengths[b, lane])
                path.append(lane if alive else -1)
            if legal_all:
                found.append(path)
            if len(found) == H:
                break
        for h, path in enumerate(found):
            out[b, h] = torch.tensor(path)
            out_valid[b, h] = True
    return out, out_valid


def test_enumerate_paths_matches_a_walk_over_every_slot_combination():
    g = torch.Generator().manual_seed(0)
    B, L, S = 40, 12, 3
    succ = torch.randint(-3, L, (B, L, S), generator=g).clamp(min=-1)  # many missing successors
    lengths = 5 + 20 * torch.rand(B, L, generator=g)
    start = torch.randint(0, L, (B,), generator=g)
    offset = torch.rand(B, generator=g) * 5
    valid = torch.rand(B, generator=g) > 0.1
    reach = 10 + 60 * torch.rand(B, generator=g)
    for depth, H in ((4, 3), (5, 2), (3, 1), (1, 2), (4, 30)):
        got = enumerate_paths(succ, lengths, start, offset, valid, reach, depth, H)
        ref = _paths_reference(succ, lengths, start, offset, valid, reach, depth, H)
        assert torch.equal(got[1], ref[1]) and torch.equal(got[0], ref[0]), (depth, H)
        if depth > 1 and H > 1:
            assert got[1][:, 1].any()  # forks were taken
