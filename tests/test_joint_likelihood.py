"""The learned predictor's density is each latent's joint Gaussian over the horizon.

References: the Jacobian of the exact rollout by autograd (torch.func), the joint covariance
``J diag(L L^T) J^T`` built from it, torch's MultivariateNormal in float64; and the sampler:
many draws of one latent's controls rolled out by the dynamics."""
from __future__ import annotations

import math

import pytest
import torch
from torch.distributions import MultivariateNormal

from models.density import TrajectoryMixture
from models.dynamics import scale_tril_2d, unicycle_position_gaussian, unicycle_rollout
from mpf_train.data.synthetic import make_synthetic_batch
from tests.test_trajectron import sharpen_prior, small_model


def joint_reference(state0: torch.Tensor, mu: torch.Tensor, L: torch.Tensor, dt: float, floor: float) -> tuple:
    """Mean positions ``[..., T, 2]`` and joint covariance ``[..., 2T, 2T]`` (time-major) of
    the rollout linearised at ``mu [..., T, 2]`` with control noise ``L [..., T, 2, 2]``, plus
    ``floor^2 I``: the Jacobian of the exact rollout by autograd, float64, one trajectory at
    a time."""
    lead = mu.shape[:-2]
    T = mu.shape[-2]
    s0 = state0.expand(*lead, 4).reshape(-1, 4).double()
    m = mu.reshape(-1, T, 2).double()
    Ls = L.reshape(-1, T, 2, 2).double()
    means, covs = [], []
    for i in range(m.shape[0]):
        f = lambda c: unicycle_rollout(s0[i], c, dt)[..., :2].reshape(-1)  # noqa: E731
        J = torch.func.jacrev(f)(m[i]).reshape(2 * T, 2 * T)  # [(k, d), (s, c)]
        block = torch.block_diag(*[Ls[i, s] @ Ls[i, s].T for s in range(T)])
        covs.append(J @ block @ J.T + floor**2 * torch.eye(2 * T, dtype=torch.float64))
        means.append(f(m[i]).reshape(T, 2))
    return torch.stack(means).reshape(*lead, T, 2), torch.stack(covs).reshape(*lead, 2 * T, 2 * T)


def model_joint_reference(m, batch, future: torch.Tensor, steps: list[int] | None = None) -> torch.Tensor:
    """``log sum_z p(z|x) N(y_obs; mean_z, Sigma_z,obs)`` [B] from :func:`joint_reference` on
    the model's own mean controls (feedback="mean"), on the steps ``steps`` (default all)."""
    x = m.encode(batch)
    B, K, T = x.shape[0], m.num_latents, future.shape[-2]
    state0, control0 = m.initial_state(batch)
    mu, ls, rho = m.decode(x, torch.arange(K).expand(B, K), control0, T)
    mean, cov = joint_reference(state0[:, None], mu, scale_tril_2d(ls, rho), batch.dt, m.pos_std_floor)
    idx = torch.tensor([2 * k + d for k in (steps if steps is not None else range(T)) for d in (0, 1)])
    comp = MultivariateNormal(mean.flatten(-2)[..., idx], covariance_matrix=cov[..., idx[:, None], idx[None, :]])
    y = future[:, None, :, :2].double().flatten(-2)[..., idx]
    return torch.logsumexp(m.p_z_log_probs(x).double() + comp.log_prob(y), -1)


def test_the_joint_covariance_is_that_of_the_autograd_jacobian_and_its_blocks_the_per_step_covariances():
    torch.manual_seed(0)
    B, K, T = 3, 4, 6
    mu = torch.randn(B, K, T, 2) * torch.tensor([0.3, 1.0])
    L = scale_tril_2d(torch.randn(B, K, T, 2) * 0.3 - 1.0, torch.rand(B, K, T) * 1.6 - 0.8)
    state0 = torch.tensor([1.0, -2.0, 0.4, 7.0]).expand(B, 1, 4)
    states, cov, joint = unicycle_position_gaussian(state0, mu, L, 0.5, joint=True)
    ref_mean, ref_joint = joint_reference(state0, mu, L, 0.5, 0.0)
    torch.testing.assert_close(states[..., :2].double(), ref_mean, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(joint.double(), ref_joint, rtol=1e-4, atol=1e-5)
    blocks = torch.stack([joint[..., 2 * k: 2 * k + 2, 2 * k: 2 * k + 2] for k in range(T)], -3)
    torch.testing.assert_close(blocks, cov.double(), rtol=1e-5, atol=1e-6)
    # the steps are correlated: the joint is not block-diagonal (a product of marginals would be)
    assert float(joint[..., 0:2, 10:12].abs().max()) > 0.1


def test_log_prob_is_the_mixture_of_joint_gaussians_on_the_observed_steps():
    """Against torch's MultivariateNormal on the joint of the autograd Jacobian: all steps, a
    mask of the first steps, and a per-agent mask with a hole; the product of the per-step
    marginals (the former log_prob) is tens of nats away on the same data."""
    m = small_model()
    sharpen_prior(m)
    batch = make_synthetic_batch(4, horizon=5)
    future = batch.fut[..., :2] + 0.3 * torch.randn(4, 5, 2, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        lp = m.log_prob(batch, future)
        ref = model_joint_reference(m, batch, future)
        torch.testing.assert_close(lp.double(), ref, rtol=1e-4, atol=2e-3)
        first = torch.tensor([True, True, True, False, False]).expand(4, 5)
        torch.testing.assert_close(m.log_prob(batch, future, first).double(), model_joint_reference(m, batch, future, [0, 1, 2]),
                                   rtol=1e-4, atol=2e-3)
        hole = torch.ones(4, 5, dtype=torch.bool)
        hole[1, 2] = False
        lp_hole = m.log_prob(batch, future, hole)
        for b in range(4):
            steps = [k for k in range(5) if hole[b, k]]
            ref_b = model_joint_reference(m, batch.index(torch.tensor([b])), future[b: b + 1], steps)
            torch.testing.assert_close(lp_hole[b: b + 1].double(), ref_b, rtol=1e-4, atol=2e-3)
        d = m.density(batch, horizon=5)
        product = TrajectoryMixture(d.log_weights, d.means, d.covs).log_prob(future)
        assert float((product - lp).abs().max()) > 5.0


def test_one_latent_draws_have_the_joint_covariance_of_the_density():
    """20,000 draws of one latent's controls (mean + L eps, the sampler's draw) rolled out by the
    exact dynamics, with the noise scaled down so that the linearisation holds: their positions'
    empirical covariance over all the steps matches the density's joint covariance (correlation
    between steps included) to the Monte-Carlo error."""
    m = small_model()
    batch = make_synthetic_batch(1, horizon=6)
    T = 6
    with torch.no_grad():
        x = m.encode(batch)
        state0, control0 = m.initial_state(batch)
        mu, ls, rho = m.decode(x, torch.zeros(1, 1, dtype=torch.long), control0, T)
        ls = ls + math.log(0.05)  # small noise: the linearisation is nearly exact
        L = scale_tril_2d(ls, rho)
        _, _, joint = unicycle_position_gaussian(state0[:, None], mu, L, batch.dt, joint=True)
        eps = torch.randn(20000, T, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
        controls = mu[0, 0].double() + (L[0, 0].double() @ eps[..., None]).squeeze(-1)
        pos = unicycle_rollout(state0[0].double(), controls, batch.dt)[..., :2].reshape(20000, 2 * T)
        emp = torch.cov(pos.T)
    target = joint[0, 0].double()
    scale = torch.sqrt(torch.diagonal(target)[:, None] * torch.diagonal(target)[None, :])
    assert float(((emp - target) / scale).abs().max()) < 0.05  # correlations to 0.05 (MC error ~0.007 per entry)
    corr = target / scale
    assert float(corr[2 * (T - 1), 0].abs()) > 0.3 or float(corr[2 * (T - 1) + 1, 1].abs()) > 0.3  # correlated steps


def test_one_step_marginal_and_the_cache_need_no_joint():
    """The fuser's one-step density is the first step's 2 x 2 Gaussian: first_steps(1) drops the
    joint (the same Gaussian), longer marginals keep its leading block."""
    m = small_model()
    batch = make_synthetic_batch(2, horizon=4)
    with torch.no_grad():
        d = m.density(batch)
        assert d.joint_covs is not None and d.joint_covs.shape[-2:] == (8, 8)
        one = d.first_steps(1)
        assert one.joint_covs is None
        two = d.first_steps(2)
        torch.testing.assert_close(two.joint_covs, d.joint_covs[..., :4, :4])
        y = batch.fut[:, :1, :2]
        torch.testing.assert_close(one.log_prob(y), TrajectoryMixture(d.log_weights, d.means, d.covs).first_steps(1).log_prob(y))


@pytest.mark.parametrize("feedback", ["mean", "sample"])
def test_fused_likelihood_of_fine_tuning_uses_the_joint(feedback):
    """The density attached to the learned predictor's predictions (what fine-tuning's fused
    likelihood and the reported NLL read) carries the joint covariance."""
    m = small_model(feedback=feedback)
    batch = make_synthetic_batch(2, horizon=4)
    with torch.no_grad():
        pred = m.sample(batch, 3, density_steps=4, generator=torch.Generator().manual_seed(0))
    assert pred.density is not None and pred.density.joint_covs is not None
