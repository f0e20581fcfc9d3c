"""MPF's belief rollout and fused likelihood against references written out by hand in NumPy
and scipy: which predicted step the performance metric scores, the value of the fused mixture
likelihood, and that the likelihood at an episode step depends on nothing that comes after it."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.special import logsumexp
from scipy.stats import multivariate_normal

from models.batch import EpisodeBatch, Prediction
from models.constant_velocity import ConstantVelocity
from models.density import TrajectoryMixture, isotropic_cov
from models.fusion import MPF, ExactLikelihood, ExpNegADE, ExpNegMinDistance, Fuser
from mpf_train.data.synthetic import make_synthetic_batch


# ---------------------------------------------------------------------- helpers
def _episodes(B: int = 2, W: int = 5, seed: int = 0, pad: bool = False, spread: float = 20.0,
              curvature: float | None = None) -> EpisodeBatch:
    """``B`` episodes of ``W`` consecutive steps of one agent each, every step in its own
    randomly placed (``spread`` m) and rotated frame (``pad``: episode 1 ends after 3 steps;
    ``curvature``: of every track, 1/m, default random)."""
    batch = make_synthetic_batch(B * W, seed=seed, curvature=curvature)
    batch.t = torch.arange(W).repeat(B)
    batch.agent = torch.arange(B).repeat_interleave(W)
    g = torch.Generator().manual_seed(seed + 100)
    batch.origin = torch.cat((torch.randn(B * W, 2, generator=g) * spread, torch.rand(B * W, 1, generator=g) * 6 - 3), -1)
    mask = torch.ones(B, W, dtype=torch.bool)
    if pad:
        mask[1, 3:] = False
    return EpisodeBatch(batch.reshape(B, W), mask, torch.arange(B))


def _observed_in_previous_frame(episodes: EpisodeBatch) -> np.ndarray:
    """``[B, W-1, 2]`` float64: the position at step ``w + 1`` (its own frame) written in the
    frame of step ``w``, by explicit rotation matrices."""
    s = episodes.samples
    xy = s.hist[..., -1, :2].double().numpy()
    o = s.origin.double().numpy()
    B, W = episodes.mask.shape
    out = np.zeros((B, W - 1, 2))
    for b in range(B):
        for w in range(W - 1):
            c1, s1 = math.cos(o[b, w + 1, 2]), math.sin(o[b, w + 1, 2])
            world = np.array([[c1, -s1], [s1, c1]]) @ xy[b, w + 1] + o[b, w + 1, :2]
            c0, s0 = math.cos(o[b, w, 2]), math.sin(o[b, w, 2])
            out[b, w] = np.array([[c0, -s0], [s0, c0]]).T @ (world - o[b, w, :2])
    return out


def _paper_update(belief: np.ndarray, log_gamma: np.ndarray, eta: float, gamma: float, b0: np.ndarray) -> np.ndarray:
    """Algorithm 1 for M predictors: b' ~ (Gamma b)^eta, then (1 - gamma) b' + gamma b0."""
    s = eta * (log_gamma + np.log(belief))
    post = np.exp(s - logsumexp(s))
    return (1 - gamma) * post + gamma * b0


class _Unused(torch.nn.Module):
    """A predictor slot for :meth:`MPF.fuse_episode` with hand-made predictions (never sampled)."""

    def sample(self, *_, **__):
        raise AssertionError("not sampled in this test")

    def density(self, *_, **__):
        raise AssertionError("not sampled in this test")


# ---------------------------------------------------------------------- the step that is scored
N_SAMPLES, T_STEPS = 2, 8
FAR = np.array([60.0, -40.0])  # where the "first step only" predictor puts its later steps (m)
NEAR_OFFSETS = np.array([[1.2, 0.0], [0.0, -2.0]])  # the "later steps" predictor's first step, per sample


def _one_step_vs_later_steps(episodes: EpisodeBatch):
    """Two hand-built rollouts. ``first``: every sample's first step (0.5 s) is the position
    observed next, its later steps are ``FAR`` off it. ``later``: its first step misses by
    ``NEAR_OFFSETS`` (1.2 m and 2 m), its later steps (up to 4 s) sit on the observed position.
    Returns the two predictions (positions ``[B, W, N, T, 2]``, with a one-component Gaussian
    density around sample 0 whose spread grows with the step) and the observed positions."""
    obs = _observed_in_previous_frame(episodes)
    B, W = episodes.mask.shape
    first = np.zeros((B, W, N_SAMPLES, T_STEPS, 2))
    later = np.zeros((B, W, N_SAMPLES, T_STEPS, 2))
    for b in range(B):
        for w in range(W - 1):  # the predictions made at the last step are never scored
            first[b, w, :, 0] = obs[b, w]
            first[b, w, :, 1:] = obs[b, w] + FAR
            later[b, w, :, 0] = obs[b, w] + NEAR_OFFSETS
            later[b, w, :, 1:] = obs[b, w]
    std = torch.tensor(0.4 + 0.3 * np.arange(T_STEPS), dtype=torch.float32)
    covs = isotropic_cov(std).reshape(1, 1, 1, T_STEPS, 2, 2)

    def pred(p: np.ndarray) -> Prediction:
        pos = torch.tensor(p, dtype=torch.float32)
        density = TrajectoryMixture(torch.zeros(B, W, 1), pos[:, :, :1].clone(), covs)
        return Prediction(pos, torch.zeros(B, W, N_SAMPLES, T_STEPS), None, density)

    return {"first": pred(first), "later": pred(later)}, obs


@pytest.mark.parametrize("metric", ["ade", "min_distance", "likelihood"])
def test_the_belief_scores_the_first_predicted_step(metric):
    """A predictor whose first step (0.5 s) matches the next observation gains belief over one
    whose later steps match it, by exactly the amount of Algorithm 1 computed by hand from the
    first step's error: ADE 1.6 m, closest sample 1.2 m, or Gaussian densities of std 0.4 m."""
    scale, eta, gamma, b0 = 0.8, 0.5, 0.1, np.array([0.3, 0.7])
    perf = {"ade": ExpNegADE(scale), "min_distance": ExpNegMinDistance(scale), "likelihood": ExactLikelihood()}[metric]
    fuser = Fuser(perf, prior=b0.tolist(), eta=eta, gamma=gamma, sampler="rounded")
    mpf = MPF({"first": _Unused(), "later": _Unused()}, fuser, num_samples=N_SAMPLES)
    episodes = _episodes(B=2, W=5, pad=True)
    predictions, _ = _one_step_vs_later_steps(episodes)
    # log Gamma of each predictor at every update, from the first step only
    if metric == "ade":
        log_gamma = np.array([0.0, -scale * np.linalg.norm(NEAR_OFFSETS, axis=-1).mean()])
    elif metric == "min_distance":
        log_gamma = np.array([0.0, -scale * np.linalg.norm(NEAR_OFFSETS, axis=-1).min()])
    else:  # N(obs; mean, 0.4^2 I) at distance 0 and 1.2 m (the density sits on sample 0)
        var = 0.4**2
        log_gamma = np.array([0.0, -0.5 * 1.2**2 / var]) - math.log(2 * math.pi * var)
    with torch.no_grad():
        out = mpf.fuse_episode(episodes, predictions)
    B, W = episodes.mask.shape
    for b in range(B):
        belief = b0.copy()
        for w in range(int(episodes.mask[b].sum())):
            if w > 0:
                belief = _paper_update(belief, log_gamma, eta, gamma, b0)
                assert belief[0] > b0[0] + 0.05  # moved towards the predictor with the right first step
            np.testing.assert_allclose(out.belief[b, w].double().numpy(), belief, atol=2e-5, err_msg=f"episode {b} step {w}")
    # the per-step API carries the first step of each prediction to the next update
    state = None
    for w in range(W):
        batch_w, valid = episodes.step(w)
        step_preds = {k: Prediction(p.positions[:, w], p.headings[:, w], None,
                                    TrajectoryMixture(p.density.log_weights[:, w], p.density.means[:, w], p.density.covs[:, 0]))
                      for k, p in predictions.items()}
        with torch.no_grad():
            step_out, state = mpf.fuse_step(batch_w, step_preds, state, valid)
        torch.testing.assert_close(step_out.log_belief[valid], out.log_belief[:, w][valid], atol=1e-6, rtol=0)


def test_the_belief_moves_away_from_a_predictor_whose_first_step_misses():
    """The same rollouts with the roles swapped in the predictor order: the belief in the
    predictor with the right first step rises at every update (1 - b0 = 0.5 -> above 0.9)."""
    fuser = Fuser(ExpNegADE(2.0), eta=1.0, gamma=0.02)
    mpf = MPF({"later": _Unused(), "first": _Unused()}, fuser, num_samples=N_SAMPLES)
    episodes = _episodes(B=1, W=4)
    predictions, _ = _one_step_vs_later_steps(episodes)
    with torch.no_grad():
        b_first = mpf.fuse_episode(episodes, predictions).belief[0, :, 1].numpy()
    # ADE 1.6 m at scale 2: alpha = e^(3.2) b_first / b_later, then 2 % mixing with b0 = 0.5
    expected = [0.5]
    for _ in range(3):
        post = math.exp(3.2) * expected[-1] / (math.exp(3.2) * expected[-1] + 1 - expected[-1])
        expected.append(0.98 * post + 0.01)
    np.testing.assert_allclose(b_first, expected, atol=1e-5)
    assert b_first[-1] > 0.9


# ---------------------------------------------------------------------- fused likelihood: value
def _random_mixture(rng: np.random.Generator, shape: tuple, C: int, T: int) -> TrajectoryMixture:
    """A mixture with ``C`` components of full (correlated) per-step covariances."""
    lw = rng.normal(size=(*shape, C))
    lw = lw - logsumexp(lw, axis=-1, keepdims=True)
    means = rng.normal(scale=2.0, size=(*shape, C, T, 2))
    a = rng.normal(scale=0.6, size=(*shape, C, T, 2, 2))
    covs = a @ np.swapaxes(a, -1, -2) + 0.1 * np.eye(2)
    f = lambda x: torch.tensor(x, dtype=torch.float64)  # noqa: E731
    return TrajectoryMixture(f(lw), f(means), f(covs))


def _brute_force_fused_ll(densities: list[TrajectoryMixture], belief: np.ndarray, y: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """``log sum_m b_m sum_c w_mc prod_{k observed} N(y_k; mu_mck, S_mck)`` by explicit loops
    over agents, predictors, components and steps, with scipy's multivariate normal."""
    B = y.shape[0]
    out = np.zeros(B)
    for i in range(B):
        per_predictor = []
        for m, d in enumerate(densities):
            lw, mu, S = d.log_weights.numpy()[i], d.means.numpy()[i], d.covs.numpy()[i]
            comps = []
            for c in range(len(lw)):
                total = lw[c]
                for k in range(y.shape[1]):
                    if mask[i, k]:
                        total += multivariate_normal(mu[c, k], S[c, k]).logpdf(y[i, k])
                comps.append(total)
            per_predictor.append(math.log(belief[i, m]) + logsumexp(comps))
        out[i] = logsumexp(per_predictor)
    return out


@pytest.mark.parametrize("M", [2, 3])
def test_fused_log_likelihood_is_the_brute_force_belief_mixture(M):
    """``MPF.fused_log_likelihood`` against explicit loops: per-agent beliefs far from uniform,
    mixtures of 1 to 3 correlated Gaussian components, a future observed over some steps only
    (the unobserved steps hold NaN-free garbage that must be ignored) and one agent with no
    observed step (likelihood 1)."""
    rng = np.random.default_rng(M)
    B, T = 5, 4
    densities = [_random_mixture(rng, (B,), C, T) for C in (1, 3, 2)[:M]]
    belief = rng.dirichlet(np.full(M, 0.7), size=B)
    y = rng.normal(scale=2.0, size=(B, T, 2))
    mask = rng.random((B, T)) < 0.7
    mask[0] = True
    mask[1] = False
    y[~mask] = 1e3  # far away: counted, it would dominate
    names = [f"p{m}" for m in range(M)]
    mpf = MPF({n: _Unused() for n in names}, Fuser(num_predictors=M), num_samples=1)
    predictions = {n: Prediction(torch.zeros(B, 1, T, 2), torch.zeros(B, 1, T), None, d) for n, d in zip(names, densities)}
    ours = mpf.fused_log_likelihood(predictions, torch.tensor(np.log(belief)), torch.tensor(y), torch.tensor(mask))
    np.testing.assert_allclose(ours.numpy(), _brute_force_fused_ll(densities, belief, y, mask), rtol=1e-9, atol=1e-9)
    assert ours[1].item() == pytest.approx(0.0, abs=1e-12)
    # without a mask every step counts
    full = mpf.fused_log_likelihood(predictions, torch.tensor(np.log(belief)), torch.tensor(np.where(mask[..., None], y, 0.5)))
    np.testing.assert_allclose(full.numpy(), _brute_force_fused_ll(densities, belief, np.where(mask[..., None], y, 0.5),
                                                                    np.ones_like(mask)), rtol=1e-9, atol=1e-9)
    # a density shorter than the future is an error, not a silent truncation
    short = {n: Prediction(p.positions, p.headings, None, p.density.first_steps(T - 1)) for n, p in predictions.items()}
    with pytest.raises(ValueError, match="density"):
        mpf.fused_log_likelihood(short, torch.tensor(np.log(belief)), torch.tensor(y), torch.tensor(mask))


# ---------------------------------------------------------------------- fused likelihood: causality
class _ShiftedCV(torch.nn.Module):
    """Constant velocity moved by a fixed offset (m), with the same Gaussian density moved too."""

    def __init__(self, offset=(0.8, -0.4), density_std=0.5, density_std_rate=0.2):
        super().__init__()
        self.offset = torch.tensor(offset)
        self.cv = ConstantVelocity(density_std=density_std, density_std_rate=density_std_rate)

    def sample(self, batch, num_samples, generator=None, density_steps=0, **_):
        p = self.cv.sample(batch, num_samples, density_steps=density_steps)
        d = p.density
        density = None if d is None else TrajectoryMixture(d.log_weights, d.means + self.offset, d.covs)
        return Prediction(p.positions + self.offset, p.headings, None, density)

    def density(self, batch, horizon=None):
        d = self.cv.density(batch, horizon)
        return TrajectoryMixture(d.log_weights, d.means + self.offset, d.covs)


def _per_step_fused_ll(mpf: MPF, episodes: EpisodeBatch) -> torch.Tensor:
    """``[B, W]`` the fused log-likelihood of each step's future, as the fine-tuning loss uses it."""
    T = episodes.samples.horizon
    predictions = mpf.predict_episodes(episodes, density_steps=T)
    out = mpf.fuse_episode(episodes, predictions)
    s = episodes.samples
    return mpf.fused_log_likelihood(predictions, out.log_belief, torch.nan_to_num(s.fut[..., :2]), s.fut_mask)


def _causal_mpf(metric: str = "ade") -> MPF:
    perf = ExpNegADE(1.0) if metric == "ade" else ExactLikelihood(0.1)
    fuser = Fuser(perf, eta=0.7, gamma=0.05)
    return MPF({"cv": ConstantVelocity(density_std=0.3, density_std_rate=0.4), "shifted": _ShiftedCV()}, fuser, num_samples=3)


def _perturb_after(episodes: EpisodeBatch, w: int, new_agent: bool = False) -> EpisodeBatch:
    """A copy of ``episodes`` whose samples at steps ``> w`` are moved, turned and given other
    histories, lanes, neighbours and futures (``new_agent``: and belong to another agent)."""
    g = torch.Generator().manual_seed(w + 7)
    s = episodes.samples

    def f(name, v):
        v = v.clone()
        if v.is_floating_point():
            v[:, w + 1:] = v[:, w + 1:] + torch.randn(v[:, w + 1:].shape, generator=g, dtype=v.dtype) * 3.0
        elif name == "agent" and new_agent:
            v[:, w + 1:] = v[:, w + 1:] + 100
        return v

    return EpisodeBatch(s._apply(f), episodes.mask.clone(), episodes.episode.clone())


@pytest.mark.parametrize("metric", ["ade", "likelihood"])
def test_fused_likelihood_at_a_step_depends_on_nothing_after_it(metric):
    """The fused log-likelihood at window step w (belief from the observations up to w, the
    predictors' densities at w) is bit-identical when every sample after w changes (other
    positions, frames, futures, another agent), and its gradient with respect to the histories
    and frames after w is zero; the steps after w do change (the perturbation is seen)."""
    torch.manual_seed(0)
    mpf = _causal_mpf(metric)
    episodes = _episodes(B=3, W=6, pad=True, spread=3.0)
    with torch.no_grad():
        base = _per_step_fused_ll(mpf, episodes)
        for w in (0, 2, 4):
            for new_agent in (False, True):
                moved = _per_step_fused_ll(mpf, _perturb_after(episodes, w, new_agent))
                torch.testing.assert_close(moved[:, : w + 1], base[:, : w + 1], rtol=0, atol=0)
                assert (moved[0, w + 1:] != base[0, w + 1:]).all()
    # the belief did move (so a look-ahead in it would show)
    with torch.no_grad():
        out = mpf.fuse_episode(episodes, mpf.predict_episodes(episodes))
    assert (out.belief[0, 1:, 0] - 0.5).abs().min() > 1e-3
    # gradients: nothing after w reaches the likelihood at w
    for w in (1, 3):
        s = episodes.samples
        hist = s.hist.clone().requires_grad_(True)
        origin = s.origin.clone().requires_grad_(True)
        ep = EpisodeBatch(s._apply(lambda name, v: hist if name == "hist" else origin if name == "origin" else v),
                          episodes.mask, episodes.episode)
        grads = torch.autograd.grad(_per_step_fused_ll(mpf, ep)[:, w].sum(), (hist, origin), allow_unused=True)
        g_hist, g_origin = (torch.zeros_like(x) if g is None else g for g, x in zip(grads, (hist, origin)))
        assert (g_hist[:, w + 1:] == 0).all() and (g_origin[:, w + 1:] == 0).all()
        assert g_hist[0, w].abs().sum() > 0  # the densities at w
        assert g_origin[0, : w + 1].abs().sum() > 0  # the observations up to w, through the belief
