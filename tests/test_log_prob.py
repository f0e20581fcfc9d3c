"""Every predictor's ``log_prob(batch, future, mask)`` against an estimate from its own samples
(or a reference implementation where its samples carry no spread)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from models.constant_velocity import ConstantVelocity
from models.density import TrajectoryMixture
from models.rh_predictor import RHPredictor
from models.trajectron import Trajectron
from mpf_train.data.synthetic import make_synthetic_batch

SMALL = dict(hist_hidden=16, neigh_hidden=16, attn_dim=16, lane_hidden=16, p_hidden=16, fut_hidden=16, dec_hidden=32)


def _trained_like_trajectron(log_sigma: float = -1.5) -> Trajectron:
    """Random weights, control noise ``exp(log_sigma)`` (rad/s, m/s^2), a few latent values
    with most of the weight."""
    torch.manual_seed(3)
    model = Trajectron(**SMALL).eval()
    with torch.no_grad():
        model.decoder_out.weight.mul_(0.1)
        model.decoder_out.bias[2:4] = log_sigma
        model.p_z[-1].weight.mul_(8.0)
    return model


def _box_probabilities(points: np.ndarray, edges_x: np.ndarray, edges_y: np.ndarray) -> np.ndarray:
    h, _, _ = np.histogram2d(points[:, 0], points[:, 1], bins=(edges_x, edges_y))
    return h / len(points)


def _integrated(density: TrajectoryMixture, edges_x: np.ndarray, edges_y: np.ndarray, fine: int = 12) -> np.ndarray:
    """Box probabilities of a one-step, one-agent density by the midpoint rule."""
    xs = np.concatenate([np.linspace(a, b, fine, endpoint=False) + (b - a) / (2 * fine) for a, b in zip(edges_x[:-1], edges_x[1:])])
    ys = np.concatenate([np.linspace(a, b, fine, endpoint=False) + (b - a) / (2 * fine) for a, b in zip(edges_y[:-1], edges_y[1:])])
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    pts = torch.from_numpy(np.stack((gx, gy), -1).reshape(-1, 1, 2)).to(density.means.dtype)
    G = pts.shape[0]
    d = TrajectoryMixture(density.log_weights.expand(G, -1), density.means.expand(G, -1, -1, -1), density.covs)
    p = d.log_prob(pts).exp().numpy().reshape(len(xs), len(ys))
    cell = ((edges_x[1] - edges_x[0]) / fine) * ((edges_y[1] - edges_y[0]) / fine)
    return p.reshape(len(edges_x) - 1, fine, len(edges_y) - 1, fine).sum((1, 3)) * cell


def _smoothed_comparison(model, step, agent, generator, n=100000, frac=0.5):
    """|log_prob - MC| at 64 points: ``log_prob`` of the density smoothed by ``h^2 I`` against
    the Monte-Carlo estimate ``log mean_i N(y; x_i, h^2 I)`` from ``n`` of the model's own
    samples (the same smoothing on both sides)."""
    batch = make_synthetic_batch(3, num_neighbors=2, seed=5)
    with torch.no_grad():
        x = model.sample(batch, n, generator=torch.Generator().manual_seed(0)).positions[agent, :, step].double()
        density = model.density(batch)
    h = frac * float(x.std(0).prod().sqrt())
    y = x[torch.randint(0, len(x), (64,), generator=generator)] + h * torch.randn(64, 2, generator=generator, dtype=torch.float64)
    mc = torch.logsumexp(-((y[:, None] - x[None]) ** 2).sum(-1) / (2 * h * h), -1) - math.log(2 * math.pi * h * h) - math.log(len(x))
    covs = density.covs[agent : agent + 1, :, step : step + 1].double() + h * h * torch.eye(2, dtype=torch.float64)
    d = TrajectoryMixture(density.log_weights[agent : agent + 1].double().expand(64, -1),
                          density.means[agent : agent + 1, :, step : step + 1].double().expand(64, -1, -1, -1), covs)
    return (d.log_prob(y[:, None]) - mc).abs()


@pytest.mark.parametrize("step", [0, 1, 3])
def test_learned_density_matches_its_samples_where_the_dynamics_are_near_linear(step):
    """Small control noise (0.05 rad/s, 0.05 m/s^2): pointwise agreement (the tail points carry
    the Monte-Carlo noise of few samples under the kernel)."""
    model = _trained_like_trajectron(log_sigma=-3.0)
    g = torch.Generator().manual_seed(1)
    for agent in range(3):
        diff = _smoothed_comparison(model, step, agent, g)
        q50, q90 = float(diff.quantile(0.5)), float(diff.quantile(0.9))
        assert q50 < 0.05 and q90 < 0.15, (q50, q90)


def test_learned_density_moments_match_its_samples():
    """Control noise of 0.22 rad/s: the density keeps the samples' first two moments (its
    pointwise error, the linearisation, is measured and bounded: median below 0.4 nat)."""
    model = _trained_like_trajectron(log_sigma=-1.5)
    batch = make_synthetic_batch(3, num_neighbors=2, seed=5)
    with torch.no_grad():
        x = model.sample(batch, 40000, generator=torch.Generator().manual_seed(0)).positions.double()
        d = model.density(batch)
    w = d.log_weights.double().exp()[..., None, None]  # [B, K, 1, 1]
    mean = (w * d.means.double()).sum(1)  # [B, T, 2]
    second = (w[..., None] * (d.covs.double() + d.means.double()[..., None] * d.means.double()[..., None, :])).sum(1)
    cov = second - mean[..., None] * mean[..., None, :]
    for k in (0, 3, 7):
        std = cov[:, k, [0, 1], [0, 1]].sqrt()
        assert ((x[:, :, k].mean(1) - mean[:, k]).abs() < 0.5 * std).all()
        sample_cov = torch.stack([torch.cov(x[i, :, k].T) for i in range(3)])
        np.testing.assert_allclose(sample_cov[:, [0, 1], [0, 1]].numpy(), cov[:, k, [0, 1], [0, 1]].numpy(), rtol=0.25)
    g = torch.Generator().manual_seed(1)
    assert float(_smoothed_comparison(model, 3, 0, g).median()) < 0.4


def test_learned_log_prob_is_normalised_and_masked():
    model = _trained_like_trajectron()
    batch = make_synthetic_batch(2, num_neighbors=2, seed=6)
    with torch.no_grad():
        full = model.log_prob(batch, batch.fut)
        mask = torch.zeros_like(batch.fut_mask)
        mask[:, :2] = True
        two = model.log_prob(batch, batch.fut, mask)
        first_two = model.log_prob(batch, batch.fut[:, :2])
    torch.testing.assert_close(two, first_two, atol=1e-4, rtol=1e-5)
    assert torch.isfinite(full).all() and not torch.allclose(full, two)
    # one-step density integrates to 1
    with torch.no_grad():
        d = model.density(batch, horizon=1)
    m, s = d.means[0, :, 0].numpy(), np.sqrt(d.covs[0, :, 0, [0, 1], [0, 1]].numpy())
    lo, hi = (m - 6 * s).min(0), (m + 6 * s).max(0)
    one = TrajectoryMixture(d.log_weights[:1], d.means[:1], d.covs[:1])
    total = _integrated(one, np.linspace(lo[0], hi[0], 9), np.linspace(lo[1], hi[1], 9), fine=40).sum()
    assert total == pytest.approx(1.0, abs=0.01)


def test_rh_log_prob_matches_a_monte_carlo_estimate_from_its_samples():
    model = RHPredictor(density_sigma=0.8, density_sigma_rate=0.6)
    batch = make_synthetic_batch(4, num_neighbors=2, seed=7)
    N = 30000
    with torch.no_grad():
        samples = model.sample(batch, N, generator=torch.Generator().manual_seed(1)).positions  # [B, N, T, 2]
        dist = model.branch_distribution(batch)
        for horizon in (1, 8):
            g = torch.Generator().manual_seed(2)
            # evaluation points: the most likely branch and a random branch, both perturbed
            k = torch.stack((dist.log_probs.argmax(-1), torch.multinomial(dist.log_probs.exp(), 1, generator=g)[:, 0]), 1)
            for j in range(2):
                y = dist.trajectories[torch.arange(4), k[:, j], :horizon, :2] + 0.5 * torch.randn(4, horizon, 2, generator=g)
                exact = model.log_prob(batch, y)
                sigma = 0.8 + 0.6 * 0.5 * torch.arange(horizon)  # the spread grows with the lead time
                sq = ((samples[:, :, :horizon] - y[:, None]) ** 2).sum(-1)  # [B, N, horizon]
                log_kernel = (-sq / (2 * sigma**2)).sum(-1) - torch.log(2 * math.pi * sigma**2).sum()
                mc = torch.logsumexp(log_kernel.double(), -1) - math.log(N)
                torch.testing.assert_close(exact.double(), mc, atol=0.08, rtol=0)


def test_rh_density_sigma_is_learnable_and_positive():
    model = RHPredictor(density_sigma=0.5)
    assert model.log_density_sigma.requires_grad
    batch = make_synthetic_batch(2, seed=1)
    model.log_prob(batch, batch.fut).sum().backward()
    assert model.log_density_sigma.grad is not None and model.log_density_sigma.grad.abs() > 0
    with pytest.raises(ValueError, match="density_sigma"):
        RHPredictor(density_sigma=0.0)


def test_cv_log_prob_against_scipy():
    from scipy.stats import multivariate_normal

    cv = ConstantVelocity(density_std=0.3, density_std_rate=0.4)
    batch = make_synthetic_batch(3, seed=2)
    g = torch.Generator().manual_seed(0)
    future = batch.fut[..., :2] + torch.randn(3, 8, 2, generator=g)
    mask = torch.ones(3, 8, dtype=torch.bool)
    mask[1, 5:] = False
    ours = cv.log_prob(batch, future, mask)
    mean = cv.sample(batch, 1).positions[:, 0].numpy()
    for i in range(3):
        ref = sum(multivariate_normal(mean[i, k], (0.3 + 0.4 * (k + 1) * 0.5) ** 2 * np.eye(2)).logpdf(future[i, k].numpy())
                  for k in range(8) if mask[i, k])
        assert ours[i].item() == pytest.approx(ref, rel=1e-5)


@settings(max_examples=25, deadline=None)
@given(offset=st.floats(-1e4, 1e4), scale=st.floats(0.0, 1e3), seed=st.integers(0, 1000))
def test_log_prob_finite_for_any_finite_future(offset, scale, seed):
    batch = make_synthetic_batch(2, seed=seed % 7)
    g = torch.Generator().manual_seed(seed)
    future = batch.fut[..., :2] + offset + scale * torch.randn(2, 8, 2, generator=g)
    torch.manual_seed(0)
    with torch.no_grad():
        for predictor in (Trajectron(**SMALL).eval(), RHPredictor(), ConstantVelocity()):
            assert torch.isfinite(predictor.log_prob(batch, future)).all(), type(predictor).__name__
