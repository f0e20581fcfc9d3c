"""The RH predictor's fitted branch prior (models/branch_prior.py) and the metrics objective of
its calibration (models/rh_calibration.py)."""
from __future__ import annotations

import dataclasses
import itertools

import pytest
import torch

from models.branch_prior import AGENT_FEATURES, BranchPrior
from models.rh_calibration import calibrate, expected_min_error
from models.rh_config import BoltzmannConfig, RHTreeConfig, RouteConfig
from models.rh_predictor import RHPredictor
from models.spline_tree import CANDIDATE_FEATURES, FIXED_BRAKE, FIXED_CONSTANT, GRID, LANE
from mpf_train.data.synthetic import make_synthetic_batch
from tests.test_rh_hierarchy_order import _order_violations


def test_expected_min_error_equals_exact_enumeration():
    """Against the exact expectation over every ordered draw of N branches (K^N terms)."""
    g = torch.Generator().manual_seed(0)
    B, K, N = 5, 4, 3
    p = torch.rand(B, K, generator=g)
    p[0, 1] = 0.0  # a branch without mass (its error must not count)
    p = p / p.sum(-1, keepdim=True)
    e = torch.rand(B, K, generator=g) * 5
    e[1, 2] = e[1, 0]  # ties
    exact = torch.zeros(B)
    for draw in itertools.product(range(K), repeat=N):
        idx = torch.tensor(draw)
        exact += p[:, idx].prod(-1) * e[:, idx].amin(-1)
    assert torch.allclose(expected_min_error(p, e, N), exact, atol=1e-5)
    # N = 1 is the mean
    assert torch.allclose(expected_min_error(p, e, 1), (p * e).sum(-1), atol=1e-6)


def test_candidate_features_describe_the_grown_terminals():
    """Physical check of the feature table against the tree it indexes, at the first stage's
    end: the speed change equals the feature's acceleration (lane and grid terminals where the
    speed stays positive); grid terminals sit at their lateral offset with their heading change
    (agent frame, root heading 0); lane-change terminals end about a lane width off the followed
    route, the others on it; the kinds agree with the tree's."""
    from geometry.polyline import project_to_polyline

    b = make_synthetic_batch(12, seed=3, speed=torch.linspace(4.0, 15.0, 12))
    model = RHPredictor(boltzmann=BoltzmannConfig(branch_prior="tree"))
    with torch.no_grad():
        route, tree, _ = model.plan(b)
    col = CANDIDATE_FEATURES.index
    feats = model.tree.candidate_features(route.num_hypotheses)
    assert feats.shape == (model.tree.num_candidates(route.num_hypotheses), len(CANDIDATE_FEATURES))
    assert torch.equal(feats[:, col("accel_sq")], feats[:, col("accel")] ** 2)
    f = feats[tree.candidate]  # [B, K, S, F]
    for c, kind in ((0, FIXED_CONSTANT), (1, FIXED_BRAKE), (2, LANE), (3, GRID)):
        assert torch.equal(f[..., c] == 1, tree.kinds == kind)
    n0 = model.tree.stage_steps(b.horizon)[0]
    tau = n0 * float(b.dt)
    v0 = b.current_speed.float()[:, None]
    accel = (tree.speeds[:, :, n0 - 1] - v0) / tau
    f0 = f[:, :, 0]
    a = f0[..., col("accel")]
    moving = (v0 + a * tau > 0.5) & tree.valid & (f0[..., 1] == 0)
    assert moving.sum() > 50
    assert torch.allclose(accel[moving], a[moving], atol=0.05)
    end_xy, end_h = tree.positions[:, :, n0 - 1], tree.headings[:, :, n0 - 1]
    grid = (tree.kinds[:, :, 0] == GRID) & tree.valid
    assert grid.any()
    assert torch.allclose(end_xy[..., 1][grid].abs(), f0[..., col("grid_offset")][grid], atol=1e-3)
    assert torch.allclose(end_h[grid].abs(), f0[..., col("grid_heading")][grid], atol=1e-3)
    lane = (tree.kinds[:, :, 0] == LANE) & tree.valid & (tree.hypothesis[:, :, 0] == 0)
    change = f0[..., col("lane_change")]
    lateral = project_to_polyline(end_xy, route.points[:, :1])[0][:, 0]  # [B, K] off hypothesis 0
    assert (lane & (change == 1)).any() and (lane & (change == 0)).any()
    assert (lateral[lane & (change == 1)].abs() > 2.5).all()
    assert (lateral[lane & (change == 0)].abs() < 0.5).all()
    assert (f[..., col("lane_change")][tree.kinds != LANE] == 0).all()


def test_other_route_feature_follows_the_hypothesis_at_a_fork():
    from tests.test_rh_predictor import _fork_batch

    b = _fork_batch(9.0)
    model = RHPredictor(route=RouteConfig(num_lane_hypotheses=2), boltzmann=BoltzmannConfig(branch_prior="tree"))
    with torch.no_grad():
        route, tree, _ = model.plan(b)
    assert route.valid[0].tolist() == [True, True]
    f = model.tree.candidate_features(route.num_hypotheses)[tree.candidate]
    other = f[..., CANDIDATE_FEATURES.index("other_route")] == 1
    lane = tree.kinds == LANE
    assert torch.equal(other, lane & (tree.hypothesis > 0))
    assert (other & tree.valid[..., None]).any()
    accel = f[..., CANDIDATE_FEATURES.index("accel")]
    assert set(accel[lane].unique().tolist()) <= set(model.tree.lane_accel.tolist())


def test_agent_features_by_hand():
    b = make_synthetic_batch(4, seed=2, speed=torch.tensor([0.5, 10.0, 20.0, 10.0]))
    hist = b.hist.clone()
    hist[:, -1, 4] = torch.tensor([1.0, -2.0, 9.0, float("nan")])
    b = dataclasses.replace(b, hist=hist, lane_speed_limit=torch.full_like(b.lane_speed_limit, 15.0))
    model = RHPredictor()
    with torch.no_grad():
        route, _, _ = model.plan(b)
    x = BranchPrior.agent_features(b, route)
    assert torch.allclose(x[:, 0], torch.tensor([1.0, -2.0, 6.0, 0.0]))  # clamped to 6, NaN -> 0
    assert torch.allclose(x[:, 1], torch.tensor([2.0, 1.0, -1.0, 1.0]), atol=1e-2)  # (15 - v) / 5 clamped to +-2
    assert x[:, 2].tolist() == [1.0, 0.0, 0.0, 0.0]
    free = dataclasses.replace(route, valid=torch.zeros_like(route.valid))  # lane-free: no limit gap
    assert (BranchPrior.agent_features(b, free)[:, 1] == 0).all()
    assert torch.equal(BranchPrior.agent_features(b, None)[:, [0, 2]], x[:, [0, 2]])
    assert (BranchPrior.agent_features(b, None)[:, 1] == 0).all()


def test_any_prior_weights_keep_the_rank_order_and_stay_finite():
    b = make_synthetic_batch(6, seed=11, speed=torch.tensor([4.0, 8.0, 10.0, 12.0, 14.0, 6.0]), num_neighbors=3)
    nh = b.neigh_hist.clone()  # a stopped car ahead: fast branches collide
    nh[:, 0, :, 0] = torch.tensor([12.0, 20.0, 18.0, 25.0, 30.0, 9.0])[:, None]
    nh[:, 0, :, 1:6] = 0.0
    nh[:, 0, :, 6], nh[:, 0, :, 7] = 0.0, 1.0
    b = dataclasses.replace(b, neigh_hist=nh)
    g = torch.Generator().manual_seed(1)
    S, F, A = 2, len(CANDIDATE_FEATURES), len(AGENT_FEATURES)
    for scale in (1.0, 50.0):
        weights = {"stage_weights": (torch.randn(S, F, generator=g) * scale).tolist(),
                   "accel_interactions": (torch.randn(S, A, generator=g) * scale).tolist(), "bias": -3.0}
        model = RHPredictor(boltzmann=BoltzmannConfig(branch_prior=weights, temperature=0.2)).eval()
        with torch.no_grad():
            dist = model.branch_distribution(b)
        rank = model.hierarchy.rank(dist.robustness, dist.rule_mask[:, None])
        assert torch.isfinite(dist.log_probs[dist.valid]).all()
        assert _order_violations(dist.log_probs, rank, dist.valid) == 0, scale


def test_prior_follows_the_agent_features():
    """A positive interaction of the acceleration with ``accel_now`` makes a braking agent's
    braking branches more likely than an accelerating agent's (same tree otherwise)."""
    b = make_synthetic_batch(2, seed=5, speed=torch.tensor([10.0, 10.0]))
    hist = b.hist.clone()
    hist[0, -1, 4], hist[1, -1, 4] = -3.0, 2.0
    b = dataclasses.replace(b, hist=hist)
    weights = {"accel_interactions": [[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]]}
    model = RHPredictor(boltzmann=BoltzmannConfig(branch_prior=weights)).eval()
    with torch.no_grad():
        route, tree, _ = model.plan(b)
        prior = model.prior(tree, route, b)
    x = BranchPrior.agent_features(b, route)
    assert x[0, 0] == -3.0 and x[1, 0] == 2.0
    f = model.tree.candidate_features(route.num_hypotheses)[tree.candidate]
    total_accel = f[..., CANDIDATE_FEATURES.index("accel")].sum(-1)
    hard = (total_accel < -1.5) & tree.valid
    soft = (total_accel > 1.5) & tree.valid
    assert hard.any() and soft.any()
    assert prior[0][hard[0]].mean() > prior[0][soft[0]].mean()
    assert prior[1][soft[1]].mean() > prior[1][hard[1]].mean()


def test_bad_prior_settings_are_clear_errors():
    with pytest.raises(ValueError, match="branch_prior"):
        RHPredictor(boltzmann=BoltzmannConfig(branch_prior="fited"))
    with pytest.raises(ValueError, match="stage_weights must be 2 x"):
        RHPredictor(boltzmann=BoltzmannConfig(branch_prior={"stage_weights": [[0.0] * 3]}))
    with pytest.raises(ValueError, match="unknown keys"):
        RHPredictor(boltzmann=BoltzmannConfig(branch_prior={"weights": []}))
    with pytest.raises(ValueError, match="shipped fitted branch prior is for 2 stages"):
        RHPredictor(tree=RHTreeConfig(num_stages=3, max_children=[4, 4, 4]))
    RHPredictor(tree=RHTreeConfig(num_stages=3, max_children=[4, 4, 4]), boltzmann=BoltzmannConfig(branch_prior="tree"))
    with pytest.raises(ValueError, match="fitted branch prior"):
        calibrate(RHPredictor(boltzmann=BoltzmannConfig(branch_prior="tree")), make_synthetic_batch(4), prior=True)


def test_metrics_calibration_lowers_its_loss_and_the_model_reproduces_it():
    """The fitted weights, copied into the model, give the reported loss through the model's own
    ``branch_distribution`` (one logit function for both)."""
    b = make_synthetic_batch(24, seed=7, num_neighbors=2)
    g = torch.Generator().manual_seed(0)
    b.fut[..., :2] += 0.5 * torch.randn(b.fut[..., :2].shape, generator=g)
    model = RHPredictor(boltzmann=BoltzmannConfig(branch_prior={"bias": 0.0})).eval()
    out = calibrate(model, b, prior=True, objective="metrics", beta=2.0, num_samples=5, max_iter=20)
    assert out["loss_after"] < out["loss_before"]
    assert out["branch_prior"]["bias"] == pytest.approx(model.branch_prior.bias.item(), abs=1e-4)
    with torch.no_grad():
        dist = model.branch_distribution(b)
        m = b.fut_mask.float()
        err = (dist.trajectories[..., :2] - b.fut[:, None, :, :2]).norm(dim=-1)
        ade = (err * m[:, None]).sum(-1) / m.sum(-1)[:, None]
        usable = torch.isfinite(dist.log_probs)
        ade = torch.where(usable, ade, torch.zeros_like(ade))
        p = dist.log_probs.exp()
        loss = ((p * ade).sum(-1) + 2.0 * expected_min_error(p, ade, 5)).mean()
    assert float(loss) == pytest.approx(out["loss_after"], rel=1e-4)


def test_checkpoints_from_before_the_prior_load_with_the_shipped_weights():
    model = RHPredictor()
    old = {k: v for k, v in RHPredictor().state_dict().items() if not k.startswith("branch_prior.")}
    old["log_zeta"] = torch.tensor(0.5)
    with torch.no_grad():
        model.branch_prior.bias.fill_(7.0)  # whatever the module holds is kept
    with pytest.warns(UserWarning, match="no branch prior weights"):
        model.load_state_dict(old, strict=True)
    assert model.log_zeta.item() == 0.5 and model.branch_prior.bias.item() == 7.0
    # a checkpoint with the prior loads it
    new = RHPredictor().state_dict()
    model.load_state_dict(new, strict=True)
    assert model.branch_prior.bias.item() == pytest.approx(float(new["branch_prior.bias"]))
