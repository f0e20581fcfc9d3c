"""Every predictor's ``log_prob(batch, future, mask)`` against an estimate from its own samples
(or a reference implementation where its samples carry no spread).

Monte-Carlo tolerances are a few standard errors of the estimate at the sample size used (the
standard error estimated from the same samples, or computed exactly where the sampled
distribution is known); a bound wider than that is a stated approximation of the density
(the linearisation of the dynamics), never sampling noise."""
from __future__ import annotations

import functools
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch import Tensor

from models.batch import AgentBatch
from models.constant_velocity import ConstantVelocity
from models.density import TrajectoryMixture
from models.rh_config import DensityConfig
from models.rh_predictor import RHPredictor
from models.trajectron import Trajectron
from mpf_train.data.synthetic import make_synthetic_batch

SMALL = dict(hist_hidden=16, neigh_hidden=16, attn_dim=16, lane_hidden=16, p_hidden=16, fut_hidden=16, dec_hidden=32)
N_SAMPLES = 40000
Z_MAX = 5.0  # standard errors allowed for a Monte-Carlo estimate


def _trained_like_trajectron(log_sigma: float = -1.5) -> Trajectron:
    """Random weights, control noise ``exp(log_sigma)`` (rad/s, m/s^2), a few latent values
    with most of the weight."""
    torch.manual_seed(3)
    model = Trajectron.from_flat(**SMALL).eval()
    with torch.no_grad():
        model.decoder_out.weight.mul_(0.1)
        model.decoder_out.bias[2:4] = log_sigma
        model.p_z[-1].weight.mul_(8.0)
    return model


def _linear_dynamics_trajectron(acc_log_sigma: float = -1.0) -> Trajectron:
    """As :func:`_trained_like_trajectron`, but with heading-rate noise ``exp(-12)`` rad/s and
    acceleration noise ``exp(acc_log_sigma)`` m/s^2 at every step. Given z the heading is then
    deterministic, so the positions are affine in the acceleration draws: the linearised
    density is the exact distribution of the samples (no approximation to tolerate)."""
    torch.manual_seed(3)
    model = Trajectron.from_flat(**SMALL, log_sigma_min=-12.0).eval()
    with torch.no_grad():
        model.decoder_out.weight.mul_(0.1)
        model.decoder_out.weight[2:4] = 0.0
        model.decoder_out.bias[2] = -12.0
        model.decoder_out.bias[3] = acc_log_sigma
        model.p_z[-1].weight.mul_(8.0)
    return model


def _batch() -> AgentBatch:
    return make_synthetic_batch(3, num_neighbors=2, seed=5)


@functools.lru_cache(maxsize=None)
def _samples_and_density(kind: str):
    """``N_SAMPLES`` samples ``[B, N, T, 2]`` (float64) and the density of one of the two
    models above on :func:`_batch` (computed once per test session)."""
    model = _linear_dynamics_trajectron() if kind == "linear" else _trained_like_trajectron(log_sigma=-1.5)
    batch = _batch()
    with torch.no_grad():
        x = model.sample(batch, N_SAMPLES, generator=torch.Generator().manual_seed(0)).positions.double()
        d = model.density(batch)
    return model, x, d


def _mixture_moments(d: TrajectoryMixture) -> tuple[Tensor, Tensor]:
    """Mean ``[B, T, 2]`` and covariance ``[B, T, 2, 2]`` (float64) of a mixture of Gaussians
    (law of total variance)."""
    w = d.log_weights.double().exp()[..., None, None]  # [B, K, 1, 1]
    means = d.means.double()
    mean = (w * means).sum(1)
    second = (w[..., None] * (d.covs.double() + means[..., :, None] * means[..., None, :])).sum(1)
    return mean, second - mean[..., :, None] * mean[..., None, :]


def _sample_moments(x: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Sample mean ``[B, T, 2]``, covariance ``[B, T, 2, 2]`` of ``x [B, N, T, 2]`` and their
    standard errors (the standard deviation of the averaged quantity over sqrt(N))."""
    n = x.shape[1]
    mean = x.mean(1)
    dev = x - mean[:, None]
    prod = dev[..., :, None] * dev[..., None, :]  # [B, N, T, 2, 2]
    return mean, prod.mean(1), x.std(1) / math.sqrt(n), prod.std(1) / math.sqrt(n)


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


def _smoothed_comparison(x: Tensor, density: TrajectoryMixture, step: int, agent: int, generator: torch.Generator,
                         points: int = 48, frac: float = 0.5) -> tuple[Tensor, Tensor]:
    """``log_prob - MC`` and the standard error of ``MC`` at ``points`` points near the samples
    ``x [B, N, T, 2]`` of one agent and step: ``log_prob`` of the density smoothed by ``h^2 I``
    against the Monte-Carlo estimate ``log mean_i N(y; x_i, h^2 I)`` (the same smoothing on
    both sides, so both estimate the same number). The standard error of the log of a mean of
    kernel values ``k_i`` is ``std(k) / (mean(k) sqrt(N))``."""
    xs = x[agent, :, step]
    n = xs.shape[0]
    h = frac * float(xs.std(0).prod().sqrt())
    y = xs[torch.randint(0, n, (points,), generator=generator)] + h * torch.randn(points, 2, generator=generator, dtype=xs.dtype)
    log_k = -((y[:, None] - xs[None]) ** 2).sum(-1) / (2 * h * h)  # [P, N]
    mc = torch.logsumexp(log_k, -1) - math.log(2 * math.pi * h * h) - math.log(n)
    k = (log_k - log_k.max(-1, keepdim=True).values).exp()
    se = k.std(-1) / (k.mean(-1) * math.sqrt(n))
    covs = density.covs[agent : agent + 1, :, step : step + 1].double() + h * h * torch.eye(2, dtype=torch.float64)
    d = TrajectoryMixture(density.log_weights[agent : agent + 1].double().expand(points, -1),
                          density.means[agent : agent + 1, :, step : step + 1].double().expand(points, -1, -1, -1), covs)
    return d.log_prob(y[:, None]) - mc, se


def _simulate_control_process(model: Trajectron, batch, n: int, generator: torch.Generator, nodes: int = 6) -> Tensor:
    """An independent simulation of ``sample(mode="z_sample")`` under ``feedback="mean"``:
    ``z ~ p(z|x)``; the controls of every step ``mu + L eps`` with ``L = [[s0, 0], [rho s1,
    sqrt(1 - rho^2) s1]]`` (the decoder's Gaussians); the unicycle ODE (heading rate and
    acceleration held over each step) integrated over each step by Gauss-Legendre quadrature;
    plus isotropic noise of ``pos_std_floor`` per step. Positions ``[B, n, T, 2]`` (float64)."""
    B, T, dt = batch.batch_shape[0], batch.horizon, batch.dt
    K = model.num_latents
    with torch.no_grad():
        x = model.encode(batch)
        state0, control0 = model.initial_state(batch)
        mu, log_sigma, rho = model.decode(x, torch.arange(K).expand(B, K), control0, T)
        p_z = model.p_z_log_probs(x).exp()
    z = torch.multinomial(p_z, n, replacement=True, generator=generator)  # [B, n]
    rows = torch.arange(B)[:, None]
    mu, sigma, rho = mu[rows, z].double(), log_sigma[rows, z].double().exp(), rho[rows, z].double()  # [B, n, T, ...]
    eps = torch.randn(B, n, T, 2, generator=generator, dtype=torch.float64)
    rate = mu[..., 0] + sigma[..., 0] * eps[..., 0]
    acc = mu[..., 1] + sigma[..., 1] * (rho * eps[..., 0] + torch.sqrt(1.0 - rho * rho) * eps[..., 1])
    s0 = state0.double()[:, None, None]  # [B, 1, 1, 4]
    heading = s0[..., 2] + dt * (torch.cumsum(rate, -1) - rate)  # at the start of each step
    speed = s0[..., 3] + dt * (torch.cumsum(acc, -1) - acc)
    xi, wq = np.polynomial.legendre.leggauss(nodes)
    t = torch.from_numpy(dt / 2 * (1 + xi))  # [Q] times within the step
    wq = torch.from_numpy(dt / 2 * wq)
    v_t = speed[..., None] + acc[..., None] * t
    th_t = heading[..., None] + rate[..., None] * t
    disp = torch.stack(((wq * v_t * torch.cos(th_t)).sum(-1), (wq * v_t * torch.sin(th_t)).sum(-1)), -1)  # [B, n, T, 2]
    xy = s0[..., :2] + torch.cumsum(disp, -2)
    return xy + model.pos_std_floor * torch.randn(xy.shape, generator=generator, dtype=torch.float64)


def test_learned_density_moments_match_its_samples_where_the_dynamics_are_linear():
    """Where the linearised density is exact (:func:`_linear_dynamics_trajectron`), the mean and
    covariance of the mixture equal those of the model's samples within a few standard errors
    of N = 40,000 samples, at every step (a std off by 10 % in the sampler is ~25 errors)."""
    _, x, d = _samples_and_density("linear")
    mean, cov = _mixture_moments(d)
    s_mean, s_cov, se_mean, se_cov = _sample_moments(x)
    assert d.log_weights.exp().max() > 0.05 and d.log_weights.exp().max(-1).values.min() < 0.5  # a real mixture
    assert (cov[:, -1, [0, 1], [0, 1]] > 100 * 0.01**2).all()  # the control noise, not the floor, dominates
    z_mean = (s_mean - mean) / se_mean
    z_cov = (s_cov - cov) / se_cov
    assert z_mean.abs().max() < Z_MAX, z_mean.abs().amax((0, 2))
    assert z_cov.abs().max() < Z_MAX, z_cov.abs().amax((0, 2, 3))


def test_learned_density_matches_its_samples_pointwise_where_the_dynamics_are_linear():
    """The (smoothed) density at points near the samples against the kernel estimate from the
    model's own samples: within a few standard errors of that estimate at every point, at the
    first, a middle and the last step of every agent."""
    _, x, d = _samples_and_density("linear")
    g = torch.Generator().manual_seed(1)
    for step in (0, 3, 7):
        for agent in range(3):
            diff, se = _smoothed_comparison(x, d, step, agent, g)
            ratio = diff.abs() / se
            assert ratio.max() < Z_MAX, (step, agent, float(ratio.max()), float(diff.abs().max()))


def test_learned_samples_follow_the_control_process_where_the_dynamics_are_nonlinear():
    """Heading-rate noise of 0.22 rad/s (the positions are far from affine in the controls):
    the model's samples have the mean and covariance of an independent simulation of the same
    control process (:func:`_simulate_control_process`) within a few two-sample standard
    errors, at every step."""
    model, x, _ = _samples_and_density("nonlinear")
    ref = _simulate_control_process(model, _batch(), N_SAMPLES, torch.Generator().manual_seed(7))
    m1, c1, se_m1, se_c1 = _sample_moments(x)
    m2, c2, se_m2, se_c2 = _sample_moments(ref)
    z_mean = (m1 - m2) / (se_m1**2 + se_m2**2).sqrt()
    z_cov = (c1 - c2) / (se_c1**2 + se_c2**2).sqrt()
    assert z_mean.abs().max() < Z_MAX, z_mean.abs().amax((0, 2))
    assert z_cov.abs().max() < Z_MAX, z_cov.abs().amax((0, 2, 3))


def test_learned_density_linearisation_error_is_bounded_where_the_dynamics_are_nonlinear():
    """With heading-rate noise of 0.22 rad/s the density (the linearised mean and covariance) is
    an approximation: its gap to the samples is the linearisation's, not Monte-Carlo noise
    (measured: mean up to 0.40 std, variances up to 26 % off, 80 and 20 standard errors; median
    pointwise error of the smoothed density 0.11 nat). Bounded here as the module doc states it;
    the exact agreement is tested where the dynamics are linear."""
    _, x, d = _samples_and_density("nonlinear")
    mean, cov = _mixture_moments(d)
    s_mean, s_cov, _, _ = _sample_moments(x)
    std = cov.diagonal(dim1=-2, dim2=-1).sqrt()
    assert ((s_mean - mean).abs() < 0.5 * std).all()
    rel = s_cov.diagonal(dim1=-2, dim2=-1) / cov.diagonal(dim1=-2, dim2=-1) - 1.0
    assert rel.abs().max() < 0.3
    diff, _ = _smoothed_comparison(x, d, 3, 0, torch.Generator().manual_seed(1), points=64)
    assert float(diff.abs().median()) < 0.2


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
    # the midpoint rule on 320 x 320 points over +-6 std (measured deficit 4e-6): a density off
    # by 1 % in its normalisation (e.g. a covariance determinant 2 % too large) is 100 x this
    assert total == pytest.approx(1.0, abs=1e-4)


def _log_isotropic_kernel(x: Tensor, y: Tensor, sigma: Tensor) -> Tensor:
    """``log prod_k N(y_k; x_mk, sigma_k^2 I)`` ``[B, M]`` for ``x [B, M, T, 2]``, ``y [B, T, 2]``,
    ``sigma [T]`` (float64)."""
    sq = ((x.double() - y[:, None].double()) ** 2).sum(-1)  # [B, M, T]
    return (-sq / (2 * sigma**2)).sum(-1) - torch.log(2 * math.pi * sigma**2).sum()


def test_rh_log_prob_matches_a_monte_carlo_estimate_from_its_samples():
    """The RH samples are its branches (no spread), so ``log mean_i prod_k N(y_k; x_ik,
    sigma_k^2 I)`` over N samples estimates its density. The estimate's standard error is
    known exactly from the branch probabilities ``p_b`` and kernel values ``k_b``:
    ``sqrt((sum p k^2 / (sum p k)^2 - 1) / N)``; the tolerance is a few of those."""
    model = RHPredictor(density=DensityConfig(sigma=0.8, sigma_rate=0.6))
    batch = make_synthetic_batch(4, num_neighbors=2, seed=7)
    N = 30000
    with torch.no_grad():
        samples = model.sample(batch, N, generator=torch.Generator().manual_seed(1)).positions  # [B, N, T, 2]
        dist = model.branch_distribution(batch)
        for horizon in (1, 8):
            g = torch.Generator().manual_seed(2)
            # evaluation points: the most likely branch and a random branch, both perturbed
            k = torch.stack((dist.log_probs.argmax(-1), torch.multinomial(dist.log_probs.exp(), 1, generator=g)[:, 0]), 1)
            sigma = (0.8 + 0.6 * 0.5 * torch.arange(horizon)).double()  # the spread grows with the lead time
            for j in range(2):
                y = dist.trajectories[torch.arange(4), k[:, j], :horizon, :2] + 0.5 * torch.randn(4, horizon, 2, generator=g)
                exact = model.log_prob(batch, y)
                mc = torch.logsumexp(_log_isotropic_kernel(samples[:, :, :horizon], y, sigma), -1) - math.log(N)
                lp, lk = dist.log_probs.double(), _log_isotropic_kernel(dist.trajectories[:, :, :horizon, :2], y, sigma)
                log_mean = torch.logsumexp(lp + lk, -1)
                rel_var = torch.expm1(torch.logsumexp(lp + 2 * lk, -1) - 2 * log_mean)
                se = (rel_var / N).sqrt()
                assert ((exact.double() - mc).abs() < Z_MAX * se + 1e-4).all(), (horizon, j, exact.double() - mc, se)


def test_rh_density_sigma_is_learnable_and_positive():
    model = RHPredictor(density=DensityConfig(sigma=0.5))
    assert model.log_density_sigma.requires_grad
    batch = make_synthetic_batch(2, seed=1)
    model.log_prob(batch, batch.fut).sum().backward()
    assert model.log_density_sigma.grad is not None and model.log_density_sigma.grad.abs() > 0
    with pytest.raises(ValueError, match="density_sigma"):
        RHPredictor(density=DensityConfig(sigma=0.0))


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
        for predictor in (Trajectron.from_flat(**SMALL).eval(), RHPredictor(), ConstantVelocity()):
            assert torch.isfinite(predictor.log_prob(batch, future)).all(), type(predictor).__name__
