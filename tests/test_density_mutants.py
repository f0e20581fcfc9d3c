"""The shared trajectory mixture density (:mod:`models.density`) against independent references:
SciPy's bivariate normal, a brute-force sum over components and steps, and hand-built shapes
for the batch-dimension helpers (``reshape``, ``index``, ``cat``, ``narrow``, ``first_steps``)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.stats import multivariate_normal

from models.density import LOG_2PI, TrajectoryMixture, gaussian2d_log_prob, isotropic_cov


def _random_spd(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """Symmetric positive definite 2 x 2 matrices with distinct diagonal entries and a nonzero
    off-diagonal entry (so no term of the closed form can be mixed up with another)."""
    a = rng.uniform(0.5, 2.0, size=shape)
    c = rng.uniform(2.5, 4.0, size=shape)
    b = rng.uniform(0.2, 0.9, size=shape) * np.sqrt(a * c) * rng.choice([-1.0, 1.0], size=shape)
    return np.stack((np.stack((a, b), -1), np.stack((b, c), -1)), -2)


def _scipy_log_prob(value: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> float:
    return float(multivariate_normal(mean=mean, cov=cov).logpdf(value))


def _mixture(seed: int = 0, B: int = 3, C: int = 4, T: int = 5, dtype=torch.float64) -> TrajectoryMixture:
    rng = np.random.default_rng(seed)
    logits = rng.normal(size=(B, C))
    lw = logits - np.log(np.exp(logits).sum(-1, keepdims=True))
    means = rng.normal(scale=2.0, size=(B, C, T, 2))
    covs = _random_spd(rng, (B, C, T))
    t = lambda a: torch.tensor(a, dtype=dtype)  # noqa: E731
    return TrajectoryMixture(t(lw), t(means), t(covs))


def _brute_force_log_prob(d: TrajectoryMixture, future: np.ndarray, mask: np.ndarray | None) -> np.ndarray:
    """``log sum_c w_c prod_{k in mask} N(y_k; mean_ck, cov_ck)`` by loops and SciPy (agents of one
    batch dim; covariances broadcast to the means' shape)."""
    lw = d.log_weights.numpy()
    means = d.means.numpy()
    covs = np.broadcast_to(d.covs.numpy(), (*means.shape[:-1], 2, 2))
    B, C = lw.shape
    steps = future.shape[-2]
    out = np.empty(B)
    for i in range(B):
        terms = []
        for c in range(C):
            s = lw[i, c]
            for k in range(steps):
                if mask is None or mask[i, k]:
                    s += _scipy_log_prob(future[i, k], means[i, c, k], covs[i, c, k])
            terms.append(s)
        m = max(terms)
        out[i] = m + math.log(sum(math.exp(t - m) for t in terms))
    return out


# ---------------------------------------------------------------------- closed forms


def test_gaussian2d_log_prob_matches_scipy_for_correlated_covariances():
    rng = np.random.default_rng(1)
    cov = _random_spd(rng, (50,))
    mean = rng.normal(size=(50, 2))
    value = mean + rng.normal(scale=1.5, size=(50, 2))
    got = gaussian2d_log_prob(torch.tensor(value), torch.tensor(mean), torch.tensor(cov)).numpy()
    ref = np.array([_scipy_log_prob(value[i], mean[i], cov[i]) for i in range(50)])
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12)


def test_gaussian2d_log_prob_at_the_mean_of_the_unit_gaussian_is_minus_log_2pi():
    got = gaussian2d_log_prob(torch.zeros(2, dtype=torch.float64), torch.zeros(2, dtype=torch.float64),
                              torch.eye(2, dtype=torch.float64))
    assert got.item() == pytest.approx(-math.log(2.0 * math.pi), rel=1e-15)
    assert LOG_2PI == pytest.approx(1.8378770664093453, rel=1e-15)


def test_gaussian2d_log_prob_broadcasts_one_covariance_over_many_points():
    cov = torch.tensor([[2.0, 0.6], [0.6, 1.0]], dtype=torch.float64)
    pts = torch.tensor([[0.0, 0.0], [1.0, -1.0], [3.0, 2.0]], dtype=torch.float64)
    got = gaussian2d_log_prob(pts, torch.tensor([0.5, 0.25], dtype=torch.float64), cov)
    ref = [_scipy_log_prob(p, np.array([0.5, 0.25]), cov.numpy()) for p in pts.numpy()]
    np.testing.assert_allclose(got.numpy(), ref, rtol=1e-12)


def test_isotropic_cov_is_the_variance_times_identity():
    std = torch.tensor([[0.5, 2.0, 3.0]], dtype=torch.float64)
    cov = isotropic_cov(std)
    assert cov.shape == (1, 3, 2, 2)
    expected = torch.tensor([[[0.25, 0.0], [0.0, 0.25]], [[4.0, 0.0], [0.0, 4.0]], [[9.0, 0.0], [0.0, 9.0]]],
                            dtype=torch.float64)[None]
    assert torch.equal(cov, expected)


def test_isotropic_cov_of_a_scalar_and_of_a_three_dim_std():
    assert torch.equal(isotropic_cov(torch.tensor(3.0)), torch.tensor([[9.0, 0.0], [0.0, 9.0]]))
    std = torch.arange(1.0, 25.0).reshape(2, 3, 4)
    cov = isotropic_cov(std)
    assert cov.shape == (2, 3, 4, 2, 2)
    assert torch.equal(cov[1, 2, 3], torch.diag(torch.tensor([24.0 ** 2, 24.0 ** 2])))
    assert torch.equal(cov[..., 0, 1], torch.zeros(2, 3, 4)) and torch.equal(cov[..., 1, 1], std * std)


# ---------------------------------------------------------------------- log p(y)


def test_log_prob_matches_a_brute_force_sum_over_components_and_steps():
    d = _mixture(2)
    rng = np.random.default_rng(3)
    future = d.means[:, 0].numpy() + rng.normal(size=(3, 5, 2))
    got = d.log_prob(torch.tensor(future)).numpy()
    np.testing.assert_allclose(got, _brute_force_log_prob(d, future, None), rtol=1e-12)


def test_log_prob_sums_only_the_masked_steps_and_gives_zero_for_an_empty_mask():
    d = _mixture(4)
    rng = np.random.default_rng(5)
    future = d.means[:, 1].numpy() + rng.normal(size=(3, 5, 2))
    mask = np.array([[True, False, True, True, False], [False, False, False, False, False],
                     [True, True, True, True, True]])
    got = d.log_prob(torch.tensor(future), torch.tensor(mask)).numpy()
    np.testing.assert_allclose(got, _brute_force_log_prob(d, future, mask), rtol=1e-12, atol=1e-12)
    assert got[1] == pytest.approx(0.0, abs=1e-12)  # normalised weights: p = 1 without steps
    # the unmasked steps may hold anything (NaN ground truth of unobserved steps included)
    future_nan = future.copy()
    future_nan[~mask] = np.nan
    got_nan = d.log_prob(torch.tensor(future_nan), torch.tensor(mask)).numpy()
    np.testing.assert_allclose(got_nan, got, rtol=1e-12, atol=1e-12)


def test_masked_log_prob_makes_its_tensors_on_the_input_device_not_the_default_one():
    """CPU inputs under a different default device (here ``meta``): the result is computed and
    returned on the CPU."""
    d = _mixture(24)
    future = torch.zeros(3, 5, 2, dtype=torch.float64)
    mask = torch.tensor([[True, False, True, True, False]] * 3)
    expected = d.log_prob(future, mask)
    with torch.device("meta"):
        got = d.log_prob(future, mask)
    assert got.device.type == "cpu" and torch.equal(got, expected)


def test_component_log_probs_are_per_component_sums_over_steps():
    d = _mixture(6, B=2, C=3, T=4)
    rng = np.random.default_rng(7)
    future = rng.normal(size=(2, 4, 2))
    got = d.component_log_probs(torch.tensor(future)).numpy()
    assert got.shape == (2, 3)
    covs = d.covs.numpy()
    means = d.means.numpy()
    for i in range(2):
        for c in range(3):
            ref = sum(_scipy_log_prob(future[i, k], means[i, c, k], covs[i, c, k]) for k in range(4))
            assert got[i, c] == pytest.approx(ref, rel=1e-12)


def test_log_prob_of_a_prefix_is_the_log_prob_of_the_first_steps_marginal():
    d = _mixture(8)
    rng = np.random.default_rng(9)
    future = rng.normal(size=(3, 2, 2))
    got = d.log_prob(torch.tensor(future)).numpy()
    np.testing.assert_allclose(got, _brute_force_log_prob(d, future, None), rtol=1e-12)
    np.testing.assert_allclose(d.first_steps(2).log_prob(torch.tensor(future)).numpy(), got, rtol=1e-14)
    # the whole horizon is allowed, one step more is not
    assert d.log_prob(torch.zeros(3, 5, 2, dtype=torch.float64)).shape == (3,)
    with pytest.raises(ValueError, match=r"^TrajectoryMixture.log_prob: future has 6 steps, the density 5$"):
        d.log_prob(torch.zeros(3, 6, 2, dtype=torch.float64))


def test_log_prob_with_one_covariance_shared_by_all_agents_and_components():
    rng = np.random.default_rng(10)
    means = torch.tensor(rng.normal(size=(2, 3, 4, 2)))
    covs = isotropic_cov(torch.tensor([0.5, 1.0, 1.5, 2.0], dtype=torch.float64)).reshape(1, 1, 4, 2, 2)
    lw = torch.log(torch.tensor([[0.2, 0.3, 0.5], [0.6, 0.4, 0.0]], dtype=torch.float64))  # an unused component
    d = TrajectoryMixture(lw, means, covs)
    future = rng.normal(size=(2, 4, 2))
    got = d.log_prob(torch.tensor(future)).numpy()
    np.testing.assert_allclose(got, _brute_force_log_prob(d, future, None), rtol=1e-12)


def test_far_away_future_gives_a_finite_log_prob():
    d = _mixture(11)
    far = torch.full((3, 5, 2), 1e4, dtype=torch.float64)
    lp = d.log_prob(far)
    assert torch.isfinite(lp).all() and (lp < -1e5).all()


# ---------------------------------------------------------------------- properties and batch helpers


def test_horizon_and_num_components_read_the_means_shape():
    d = _mixture(12, B=3, C=4, T=5)
    assert d.horizon == 5 and d.num_components == 4
    f = d.first_steps(2)
    assert f.horizon == 2 and f.num_components == 4
    assert torch.equal(f.means, d.means[:, :, :2]) and torch.equal(f.covs, d.covs[:, :, :2])
    assert torch.equal(f.log_weights, d.log_weights)


def test_to_converts_every_tensor():
    d = _mixture(13, dtype=torch.float32).to(torch.float64)
    assert d.log_weights.dtype == d.means.dtype == d.covs.dtype == torch.float64


def _broadcast_mixture() -> TrajectoryMixture:
    """Batch ``[2, 3]`` with a covariance shared by every agent and component ``[1, 1, 1, T, 2, 2]``."""
    rng = np.random.default_rng(14)
    lw = torch.log_softmax(torch.tensor(rng.normal(size=(2, 3, 4))), -1)
    means = torch.tensor(rng.normal(size=(2, 3, 4, 5, 2)))
    covs = isotropic_cov(torch.tensor([0.5, 1.0, 1.5, 2.0, 2.5], dtype=torch.float64)).reshape(1, 1, 1, 5, 2, 2)
    return TrajectoryMixture(lw, means, covs)


def test_reshape_flattens_the_batch_dims_and_keeps_log_prob():
    d = _broadcast_mixture()
    rng = np.random.default_rng(15)
    future = torch.tensor(rng.normal(size=(2, 3, 5, 2)))
    lp = d.log_prob(future)
    for shape in [(6,), (-1,), (3, 2), (3, -1), (6, 1)]:
        r = d.reshape(*shape)
        n = 6 if shape in [(6,), (-1,)] else None
        lead = (6,) if n else ((3, 2) if shape in [(3, 2), (3, -1)] else (6, 1))
        assert r.log_weights.shape == (*lead, 4), shape
        assert r.means.shape == (*lead, 4, 5, 2), shape
        assert r.covs.shape == (*([1] * len(lead)), 1, 5, 2, 2), shape
        got = r.log_prob(future.reshape(*lead, 5, 2))
        assert torch.equal(got.reshape(-1), lp.reshape(-1)), shape


def test_reshape_of_a_one_component_mixture_with_an_inferred_dim():
    """Constant velocity's density has a single component: ``reshape(-1)`` works for it too."""
    rng = np.random.default_rng(25)
    d = TrajectoryMixture(torch.zeros(2, 3, 1, dtype=torch.float64), torch.tensor(rng.normal(size=(2, 3, 1, 4, 2))),
                          isotropic_cov(torch.ones(4, dtype=torch.float64)).reshape(1, 1, 1, 4, 2, 2))
    r = d.reshape(-1)
    assert r.log_weights.shape == (6, 1) and r.means.shape == (6, 1, 4, 2) and r.covs.shape == (1, 1, 4, 2, 2)
    r2 = d.reshape(3, -1)
    assert r2.log_weights.shape == (3, 2, 1) and torch.equal(r2.means.reshape(6, 1, 4, 2), r.means)


@pytest.mark.parametrize("shape", [(2,), (3,), (-1, 2), (2, -1)])
def test_reshape_of_one_agent_to_another_number_of_agents_fails(shape):
    """A batch of one agent cannot become two or three, with or without an inferred dim (its
    size-1 dims must not be taken for broadcast dims)."""
    d = TrajectoryMixture(torch.zeros(1, 1, dtype=torch.float64), torch.zeros(1, 1, 3, 2, dtype=torch.float64),
                          isotropic_cov(torch.ones(3, dtype=torch.float64)).reshape(1, 1, 3, 2, 2))
    with pytest.raises(RuntimeError, match=r"is invalid for input of size 1"):
        d.reshape(*shape)
    assert d.reshape(1, 1).log_weights.shape == (1, 1, 1) and d.reshape(-1).means.shape == (1, 1, 3, 2)


def test_reshape_of_per_agent_covariances_reshapes_them_with_the_batch():
    rng = np.random.default_rng(16)
    lw = torch.log_softmax(torch.tensor(rng.normal(size=(2, 3, 4))), -1)
    means = torch.tensor(rng.normal(size=(2, 3, 4, 5, 2)))
    covs = torch.tensor(_random_spd(rng, (2, 3, 1, 5)))  # per agent, shared by the components
    d = TrajectoryMixture(lw, means, covs)
    r = d.reshape(6)
    assert r.covs.shape == (6, 1, 5, 2, 2)
    assert torch.equal(r.covs[4], covs[1, 1])
    future = torch.tensor(rng.normal(size=(2, 3, 5, 2)))
    assert torch.equal(r.log_prob(future.reshape(6, 5, 2)), d.log_prob(future).reshape(6))
    back = r.reshape(2, 3)
    assert back.covs.shape == (2, 3, 1, 5, 2, 2) and torch.equal(back.covs, covs)


def test_reshape_of_a_single_agent_keeps_its_own_tensors():
    """A batch of one agent: its size-1 leading dims are reshaped like any other."""
    rng = np.random.default_rng(17)
    lw = torch.log_softmax(torch.tensor(rng.normal(size=(1, 3))), -1)
    means = torch.tensor(rng.normal(size=(1, 3, 2, 2)))
    covs = torch.tensor(_random_spd(rng, (1, 3, 2)))
    r = TrajectoryMixture(lw, means, covs).reshape(1, 1)
    assert r.log_weights.shape == (1, 1, 3) and r.means.shape == (1, 1, 3, 2, 2) and r.covs.shape == (1, 1, 3, 2, 2, 2)
    assert torch.equal(r.covs[0, 0], covs[0])


def test_reshape_rejects_a_tensor_that_does_not_follow_the_batch_dims():
    rng = np.random.default_rng(18)
    lw = torch.log_softmax(torch.tensor(rng.normal(size=(2, 3, 4))), -1)
    means = torch.tensor(rng.normal(size=(2, 3, 4, 5, 2)))
    covs = torch.tensor(_random_spd(rng, (3, 1, 5)))  # leading [3]: neither the batch [2, 3] nor size 1
    d = TrajectoryMixture(lw, means, covs)
    message = r"^TrajectoryMixture.reshape: a tensor of shape \(3, 1, 5, 2, 2\) does not follow the batch dims$"
    with pytest.raises(ValueError, match=message):
        d.reshape(6)


def test_index_selects_agents_and_keeps_a_shared_covariance_broadcast():
    d = _broadcast_mixture().reshape(6)
    idx = torch.tensor([[4, 0], [2, 2]])
    s = d.index(idx)
    assert s.log_weights.shape == (2, 2, 4) and s.means.shape == (2, 2, 4, 5, 2)
    assert s.covs.shape == (1, 1, 1, 5, 2, 2)
    assert torch.equal(s.means[0, 0], d.means[4]) and torch.equal(s.log_weights[1, 1], d.log_weights[2])
    assert torch.equal(s.covs.reshape(5, 2, 2), d.covs.reshape(5, 2, 2))


def test_index_selects_per_agent_covariances():
    rng = np.random.default_rng(19)
    d = TrajectoryMixture(torch.log_softmax(torch.tensor(rng.normal(size=(4, 2))), -1),
                          torch.tensor(rng.normal(size=(4, 2, 3, 2))), torch.tensor(_random_spd(rng, (4, 2, 3))))
    s = d.index(torch.tensor([3, 1]))
    assert torch.equal(s.covs, d.covs[[3, 1]])
    with pytest.raises(ValueError, match=r"^TrajectoryMixture.index needs one batch dim; reshape first$"):
        _broadcast_mixture().index(torch.tensor([0]))


def test_index_of_a_one_agent_batch_with_a_shared_covariance():
    """One agent (B = 1) and a covariance of leading size 1: both index the same way."""
    rng = np.random.default_rng(20)
    d = TrajectoryMixture(torch.zeros(1, 1, dtype=torch.float64), torch.tensor(rng.normal(size=(1, 1, 3, 2))),
                          isotropic_cov(torch.ones(3, dtype=torch.float64)).reshape(1, 1, 3, 2, 2))
    s = d.index(torch.tensor([0, 0, 0]))
    assert s.means.shape == (3, 1, 3, 2) and s.covs.shape[-3:] == (3, 2, 2)
    np.testing.assert_allclose(s.log_prob(torch.zeros(3, 3, 2, dtype=torch.float64)).numpy(),
                               d.log_prob(torch.zeros(1, 3, 2, dtype=torch.float64)).expand(3).numpy(), rtol=1e-14)


def test_cat_keeps_one_shared_covariance_and_expands_different_ones():
    rng = np.random.default_rng(21)
    shared = isotropic_cov(torch.tensor([1.0, 2.0], dtype=torch.float64)).reshape(1, 1, 2, 2, 2)
    other = isotropic_cov(torch.tensor([3.0, 4.0], dtype=torch.float64)).reshape(1, 1, 2, 2, 2)

    def part(B, cov):
        return TrajectoryMixture(torch.log_softmax(torch.tensor(rng.normal(size=(B, 3))), -1),
                                 torch.tensor(rng.normal(size=(B, 3, 2, 2))), cov)

    p, q = part(2, shared), part(3, shared.clone())
    c = TrajectoryMixture.cat([p, q])
    assert c.log_weights.shape == (5, 3) and c.means.shape == (5, 3, 2, 2)
    assert c.covs.shape == (1, 1, 2, 2, 2) and torch.equal(c.covs, shared)
    assert torch.equal(c.means[2:], q.means) and torch.equal(c.log_weights[:2], p.log_weights)

    r = part(3, other)
    c2 = TrajectoryMixture.cat([p, r])
    assert c2.covs.shape == (5, 1, 2, 2, 2)
    assert torch.equal(c2.covs[:2], shared.expand(2, 1, 2, 2, 2))
    assert torch.equal(c2.covs[2:], other.expand(3, 1, 2, 2, 2))
    future = torch.tensor(rng.normal(size=(5, 2, 2)))
    separately = torch.cat([p.log_prob(future[:2]), r.log_prob(future[2:])])
    np.testing.assert_allclose(c2.log_prob(future).numpy(), separately.numpy(), rtol=1e-14)

    # per-agent covariances (leading size B) are concatenated
    s = part(1, torch.tensor(_random_spd(rng, (1, 3, 2))))
    t = part(2, torch.tensor(_random_spd(rng, (2, 3, 2))))
    c3 = TrajectoryMixture.cat([s, t])
    assert c3.covs.shape == (3, 3, 2, 2, 2) and torch.equal(c3.covs[0], s.covs[0]) and torch.equal(c3.covs[1:], t.covs)


def test_cat_of_one_agent_parts_with_per_agent_covariances_keeps_them_all():
    """Each part's covariance has leading size 1 because each part is one agent: different
    covariances are concatenated, not replaced by the first."""
    rng = np.random.default_rng(22)

    def part(scale):
        return TrajectoryMixture(torch.zeros(1, 1, dtype=torch.float64), torch.zeros(1, 1, 2, 2, dtype=torch.float64),
                                 isotropic_cov(torch.full((2,), scale, dtype=torch.float64)).reshape(1, 1, 2, 2, 2))

    c = TrajectoryMixture.cat([part(1.0), part(2.0)])
    assert c.covs.shape == (2, 1, 2, 2, 2)
    assert torch.equal(c.covs[1, 0, 0], 4.0 * torch.eye(2, dtype=torch.float64))
    same_shape_different = TrajectoryMixture.cat([part(1.0), part(1.0), part(3.0)])
    assert same_shape_different.covs.shape[0] == 3
    del rng


def test_cat_of_one_part_returns_its_tensors():
    rng = np.random.default_rng(26)
    cov = isotropic_cov(torch.tensor([1.0, 2.0], dtype=torch.float64)).reshape(1, 1, 2, 2, 2)
    p = TrajectoryMixture(torch.log_softmax(torch.tensor(rng.normal(size=(3, 2))), -1),
                          torch.tensor(rng.normal(size=(3, 2, 2, 2))), cov)
    c = TrajectoryMixture.cat([p])
    assert torch.equal(c.log_weights, p.log_weights) and torch.equal(c.means, p.means) and torch.equal(c.covs, cov)


def test_cat_keeps_a_per_component_covariance_shared_by_all_agents():
    """Covariances ``[1, C, T, 2, 2]`` (one per component, shared by the agents) that agree are
    kept once, like a fully shared one."""
    rng = np.random.default_rng(27)
    cov = torch.tensor(_random_spd(rng, (1, 3, 2)))

    def part(B):
        return TrajectoryMixture(torch.log_softmax(torch.tensor(rng.normal(size=(B, 3))), -1),
                                 torch.tensor(rng.normal(size=(B, 3, 2, 2))), cov.clone())

    p, q = part(2), part(4)
    c = TrajectoryMixture.cat([p, q])
    assert c.covs.shape == (1, 3, 2, 2, 2) and torch.equal(c.covs, cov)
    future = torch.tensor(rng.normal(size=(6, 2, 2)))
    np.testing.assert_allclose(c.log_prob(future).numpy(),
                               torch.cat([p.log_prob(future[:2]), q.log_prob(future[2:])]).numpy(), rtol=1e-14)


def test_cat_of_parts_with_equal_per_agent_covariances_concatenates_them():
    """Per-agent covariances ``[B, 1, T, 2, 2]`` of two parts that happen to be equal are still
    per-agent: the result has one per agent of the concatenation."""
    rng = np.random.default_rng(28)
    cov = torch.tensor(_random_spd(rng, (2, 1, 2)))
    parts = [TrajectoryMixture(torch.zeros(2, 1, dtype=torch.float64), torch.tensor(rng.normal(size=(2, 1, 2, 2))),
                               cov.clone()) for _ in range(2)]
    c = TrajectoryMixture.cat(parts)
    assert c.covs.shape == (4, 1, 2, 2, 2)
    assert torch.equal(c.covs[:2], cov) and torch.equal(c.covs[2:], cov)
    assert c.log_prob(torch.zeros(4, 2, 2, dtype=torch.float64)).shape == (4,)


def test_narrow_takes_the_first_entries_of_a_batch_dim_and_keeps_broadcast_tensors():
    d = _broadcast_mixture()  # batch [2, 3]
    n = d.narrow(1, 2)
    assert n.log_weights.shape == (2, 2, 4) and n.means.shape == (2, 2, 4, 5, 2)
    assert n.covs.shape == (1, 1, 1, 5, 2, 2)
    assert torch.equal(n.means, d.means[:, :2]) and torch.equal(n.log_weights, d.log_weights[:, :2])
    n0 = d.narrow(0, 1)
    assert torch.equal(n0.means, d.means[:1]) and n0.covs.shape == (1, 1, 1, 5, 2, 2)
    # a per-agent covariance is narrowed with the batch
    rng = np.random.default_rng(23)
    e = TrajectoryMixture(d.log_weights, d.means, torch.tensor(_random_spd(rng, (2, 3, 1, 5))))
    ne = e.narrow(1, 2)
    assert ne.covs.shape == (2, 2, 1, 5, 2, 2) and torch.equal(ne.covs, e.covs[:, :2])
