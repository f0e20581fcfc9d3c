"""The RH predictor's fitted branch prior (models/branch_prior.py) and the metrics objective of
its calibration (models/rh_calibration.py)."""
from __future__ import annotations

import dataclasses
import itertools

import pytest
import torch

from models.branch_prior import AGENT_FEATURES, BranchPrior
from models.rh_calibration import calibrate, expected_min_error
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
    """Physical check of the feature table against the tree it indexes: the first stage's speed
    change equals the feature's acceleration for lane and grid terminals (where the speed stays
    positive), the kinds agree, and lane-change features sit only on lane terminals."""
    b = make_synthetic_batch(12, seed=3, speed=torch.linspace(4.0, 15.0, 12))
    model = RHPredictor(branch_prior="tree")
    with torch.no_grad():
        route, tree, _ = model.plan(b)
    feats = model.tree.candidate_features(route.num_hypotheses)
    assert feats.shape == (model.tree.num_candidates(route.num_hypotheses), len(CANDIDATE_FEATURES))
    f = feats[tree.candidate]  # [B, K, S, F]
    for col, kind in ((0, FIXED_CONSTANT), (1, FIXED_BRAKE), (2, LANE), (3, GRID)):
        assert torch.equal(f[..., col] == 1, tree.kinds == kind)
    n0 = model.tree.stage_steps(b.horizon)[0]
    tau = n0 * float(b.dt)
    v0 = b.current_speed.float()[:, None]
    accel = (tree.speeds[:, :, n0 - 1] - v0) / tau
    a = f[:, :, 0, CANDIDATE_FEATURES.index("accel")]
    moving = (v0 + a * tau > 0.5) & tree.valid & (f[:, :, 0, 1] == 0)
    assert moving.sum() > 50
    assert torch.allclose(accel[moving], a[moving], atol=0.05)
    change = f[..., CANDIDATE_FEATURES.index("lane_change")]
    assert (change[tree.kinds != LANE] == 0).all() and (change[tree.kinds == LANE] > 0).any()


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
        model = RHPredictor(branch_prior=weights, temperature=0.2).eval()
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
    model = RHPredictor(branch_prior=weights).eval()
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
        RHPredictor(branch_prior="fited")
    with pytest.raises(ValueError, match="stage_weights must be 2 x"):
        RHPredictor(branch_prior={"stage_weights": [[0.0] * 3]})
    with pytest.raises(ValueError, match="unknown keys"):
        RHPredictor(branch_prior={"weights": []})
    with pytest.raises(ValueError, match="fitted branch prior"):
        calibrate(RHPredictor(branch_prior="tree"), make_synthetic_batch(4), prior=True)


def test_metrics_calibration_lowers_its_loss_and_the_model_reproduces_it():
    """The fitted weights, copied into the model, give the reported loss through the model's own
    ``branch_distribution`` (one logit function for both)."""
    b = make_synthetic_batch(24, seed=7, num_neighbors=2)
    g = torch.Generator().manual_seed(0)
    b.fut[..., :2] += 0.5 * torch.randn(b.fut[..., :2].shape, generator=g)
    model = RHPredictor(branch_prior={"bias": 0.0}).eval()
    out = calibrate(model, b, prior=True, objective="metrics", beta=2.0, num_samples=5, max_iter=20)
    assert out["loss_after"] < out["loss_before"]
    assert out["branch_prior"]["bias"] == pytest.approx(float(model.branch_prior.bias), abs=1e-4)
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
