"""The fuser and MPF (models/fusion.py) against hand computations, brute-force loops and
reference implementations (Algorithm 1 in plain Python, scipy's KDE)."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from models.batch import EpisodeBatch, Prediction
from models.constant_velocity import ConstantVelocity
from models.density import TrajectoryMixture
from models.fusion import MPF, ExactLikelihood, ExpNegADE, ExpNegMinDistance, Fuser, KDELikelihood, compact_episodes
from geometry.frames import agent_to_world, change_frame, world_to_agent
from mpf_train.data.datamodule import MPFDataModule
from mpf_train.data.raw import RawRecording
from mpf_train.data.synthetic import make_synthetic_batch
from tests.conftest import FakeSource, straight_lanes


# ---------------------------------------------------------------------- belief update
def test_two_step_hand_computed_algorithm_1():
    """b0 = (0.5, 0.5), eta = 0.5, gamma = 0.1, Gamma = exp(-ADE) with ADE (1, 2) then (3, 1)."""
    fuser = Fuser(ExpNegADE(), eta=0.5, gamma=0.1)
    lb = fuser.initial_log_belief((1,))
    lb = fuser.update(lb, torch.tensor([[-1.0, -2.0]]))
    # alpha = e^-1 * 0.5 / (e^-2 * 0.5) = e; alpha^0.5 = e^0.5 = 1.6487; b' = (0.6225, 0.3775)
    # b = 0.9 b' + 0.05 = (0.61025, 0.38975)
    a = math.exp(0.5)
    b1 = 0.9 * a / (1 + a) + 0.05
    assert lb.exp()[0, 0].item() == pytest.approx(b1, abs=1e-6)
    assert b1 == pytest.approx(0.61025, abs=1e-4)
    lb = fuser.update(lb, torch.tensor([[-3.0, -1.0]]))
    alpha = (math.exp(-3) * b1) / (math.exp(-1) * (1 - b1))
    b2 = 0.9 * alpha**0.5 / (1 + alpha**0.5) + 0.05
    assert lb.exp()[0, 0].item() == pytest.approx(b2, abs=1e-6)
    assert lb.exp().sum().item() == pytest.approx(1.0, abs=1e-6)


def test_likelihood_form_tempers_only_the_likelihood():
    fuser = Fuser(eta=0.5, gamma=0.0, update="likelihood")
    lb = torch.tensor([[math.log(0.8), math.log(0.2)]])
    out = fuser.update(lb, torch.tensor([[0.0, math.log(4.0)]])).exp()[0]
    # b' ~ (1^0.5 * 0.8, 4^0.5 * 0.2) = (0.8, 0.4)
    assert out.tolist() == pytest.approx([2 / 3, 1 / 3], abs=1e-6)
    paper = Fuser(eta=0.5, gamma=0.0).update(lb, torch.tensor([[0.0, math.log(4.0)]])).exp()[0]
    # b' ~ (0.8^0.5, (4 * 0.2)^0.5): the prior ratio tempered too
    assert paper.tolist() == pytest.approx([math.sqrt(0.8) / (math.sqrt(0.8) + math.sqrt(0.8)), 0.5], abs=1e-6)


def test_update_edge_cases_keep_or_move_the_belief_sensibly():
    fuser = Fuser(eta=1.0, gamma=0.0, num_predictors=3)
    lb = torch.tensor([0.5, 0.3, 0.2]).log()[None]
    inf = math.inf
    # at eta = 1 every Gamma 0 (equal Gamma) keeps the belief; a NaN Gamma keeps it at any eta
    for g in ([-inf, -inf, -inf], [0.0, float("nan"), -1.0]):
        torch.testing.assert_close(fuser.update(lb, torch.tensor([g])), lb)
    # one predictor with Gamma = 0 loses all weight; Gamma = inf for two: they share by belief
    out = fuser.update(lb, torch.tensor([[-inf, 0.0, 0.0]])).exp()[0]
    assert out.tolist() == pytest.approx([0.0, 0.6, 0.4], abs=1e-6)
    out = fuser.update(lb, torch.tensor([[inf, inf, 5.0]])).exp()[0]
    assert out.tolist() == pytest.approx([0.625, 0.375, 0.0], abs=1e-6)
    # huge errors: no underflow to 0 / 0
    out = fuser.update(lb, torch.tensor([[-1e6, -1e6 - 1.0, -2e6]])).exp()[0]
    assert torch.isfinite(out).all() and out[0] > out[1] > out[2] - 1e-12


@pytest.mark.parametrize("form", ["paper", "likelihood"])
@pytest.mark.parametrize("mix", [0.0, 0.02])
@pytest.mark.parametrize("eta", [0.4, 0.7])
def test_gamma_zero_for_every_predictor_is_the_limit_of_equal_gamma(eta, mix, form):
    """Gamma = 0 for all predictors gives the limit of equal Gamma -> 0: the same belief as
    equal Gamma = 1e-300 and equal Gamma = e^-700 (and e^-1), in float64 and float32. In the
    paper form at eta < 1 that belief is b^eta normalised (pulled towards uniform), not b."""
    fuser = Fuser(num_predictors=3, prior=[0.2, 0.3, 0.5], eta=eta, gamma=mix, update=form)
    lb = torch.tensor([[0.7, 0.2, 0.1], [0.05, 0.15, 0.8]], dtype=torch.float64).log()
    zero = fuser.update(lb, torch.full((2, 3), -math.inf, dtype=torch.float64)).detach()
    for tiny in (math.log(1e-300), -700.0, -1.0):
        equal = fuser.update(lb, torch.full((2, 3), tiny, dtype=torch.float64)).detach()
        torch.testing.assert_close(zero, equal, rtol=0, atol=1e-12)
    zero32 = fuser.update(lb.float(), torch.full((2, 3), -math.inf)).detach()
    torch.testing.assert_close(zero32, fuser.update(lb.float(), torch.full((2, 3), -700.0)).detach(), rtol=0, atol=1e-6)
    e = fuser.eta.item()
    post = lb.exp() ** (e if form == "paper" else 1.0)
    post = post / post.sum(-1, keepdim=True)
    b0 = fuser.log_prior.double().exp()
    expected = (1 - mix) * post + mix * b0
    torch.testing.assert_close(zero.exp(), expected / expected.sum(-1, keepdim=True), rtol=0, atol=1e-9)
    if form == "paper":
        assert (zero.exp()[:, 0] - zero.exp()[:, 2]).abs().max() < (lb.exp()[:, 0] - lb.exp()[:, 2]).abs().max() - 0.05


def test_nan_gamma_steps_are_marked_in_the_output():
    """MPFOutput.nan_gamma marks the updates that kept the belief because some Gamma was NaN
    (the other predictors' evidence discarded), and only where the belief was updated."""
    from models.fusion import MPFOutput

    inf, nan = math.inf, math.nan
    log_gamma = torch.tensor([[[0.0, 0.0], [nan, -1.0], [-2.0, -1.0], [nan, nan]],
                              [[0.0, 0.0], [-1.0, inf], [-1.0, nan], [-inf, -inf]]])
    updated = torch.tensor([[False, True, True, True], [False, True, True, True]])
    out = MPFOutput(None, {}, torch.zeros(2, 4, 2), log_gamma, updated, None, None)
    assert out.nan_gamma.tolist() == [[False, True, False, True], [False, False, True, False]]
    out.updated = torch.zeros_like(updated)
    assert not out.nan_gamma.any()


@settings(max_examples=300, deadline=None)
@given(
    gammas=st.lists(st.one_of(st.floats(0.0, 1e300), st.just(math.inf), st.just(0.0)), min_size=2, max_size=4),
    eta=st.floats(1e-6, 1.0),
    mix=st.floats(0.0, 0.999),
    form=st.sampled_from(["paper", "likelihood"]),
    steps=st.integers(1, 5),
    seed=st.integers(0, 2**16),
)
def test_belief_stays_on_the_simplex_above_gamma_b0(gammas, eta, mix, form, steps, seed):
    M = len(gammas)
    rng = np.random.default_rng(seed)
    prior = rng.dirichlet(np.ones(M)) * 0.9 + 0.1 / M
    fuser = Fuser(num_predictors=M, prior=(prior / prior.sum()).tolist(), eta=eta, gamma=mix, update=form)
    lb = fuser.initial_log_belief((1,))
    g = torch.tensor([gammas], dtype=torch.float64)
    with np.errstate(divide="ignore"):
        log_g = torch.log(g)
    for _ in range(steps):
        lb = fuser.update(lb, log_g[:, torch.from_numpy(rng.permutation(M))])
        b = lb.exp()
        assert torch.isfinite(lb).all() or (mix == 0.0 and not torch.isnan(lb).any())
        assert abs(float(b.sum()) - 1.0) < 1e-5
        assert (b >= mix * torch.as_tensor(fuser.log_prior.exp(), dtype=b.dtype) * (1 - 1e-5)).all()


# ---------------------------------------------------------------------- sampler
def test_rounded_counts_largest_remainder():
    fuser = Fuser(num_predictors=3, sampler="rounded")
    b = torch.tensor([[0.5, 0.3, 0.2], [0.34, 0.33, 0.33], [0.999, 0.0005, 0.0005], [0.04, 0.46, 0.5]])
    counts = fuser.sample_counts(b.log(), 20)
    assert counts.tolist() == [[10, 6, 4], [7, 7, 6], [20, 0, 0], [1, 9, 10]]
    # remainders 0.8 / 0.6 / 0.6 for N = 3 and b = (0.6, 0.2, 0.2): the largest remainder wins
    assert fuser.sample_counts(torch.tensor([[0.6, 0.2, 0.2]]).log(), 3).tolist() == [[2, 1, 0]]


def test_random_counts_follow_the_belief():
    fuser = Fuser(num_predictors=3)
    b = torch.tensor([0.6, 0.3, 0.1]).log().expand(20000, 3)
    counts = fuser.sample_counts(b, 20, torch.Generator().manual_seed(0)).double()
    assert (counts.sum(-1) == 20).all()
    mean = counts.mean(0)
    # multinomial: mean N b, variance N b (1 - b)
    for m, p in enumerate([0.6, 0.3, 0.1]):
        assert abs(float(mean[m]) - 20 * p) < 4 * math.sqrt(20 * p * (1 - p) / 20000)
        assert float(counts[:, m].var()) == pytest.approx(20 * p * (1 - p), rel=0.05)


def test_combine_takes_the_first_samples_of_each_predictor_in_order():
    N, T = 5, 2
    preds = [Prediction(torch.full((2, N, T, 2), float(m)) + torch.arange(N).view(1, N, 1, 1) / 10,
                        torch.zeros(2, N, T)) for m in range(3)]
    counts = torch.tensor([[2, 0, 3], [0, 5, 0]])
    fused, source = Fuser.combine(preds, counts)
    assert fused.positions[0, :, 0, 0].tolist() == pytest.approx([0.0, 0.1, 2.0, 2.1, 2.2])
    assert fused.positions[1, :, 0, 0].tolist() == pytest.approx([1.0, 1.1, 1.2, 1.3, 1.4])
    assert source.tolist() == [[0, 0, 2, 2, 2], [1, 1, 1, 1, 1]]


# ---------------------------------------------------------------------- frames
def _circle_source() -> FakeSource:
    """One agent on a circle of radius 30 m at 8 m/s (heading turning), another straight."""
    T, dt, r, v = 50, 0.5, 30.0, 8.0
    t = np.arange(T) * dt
    ang = v * t / r
    xy = np.full((T, 2, 2), np.nan, dtype=np.float32)
    heading = np.full((T, 2), np.nan, dtype=np.float32)
    xy[:, 0] = np.stack((100 + r * np.sin(ang), 50 + r * (1 - np.cos(ang))), -1)
    heading[:, 0] = ang
    xy[:, 1] = np.stack((5 + 10 * t, np.zeros(T)), -1)
    heading[:, 1] = 0.0
    rec = RawRecording(name="circle", dt=dt, t0=0.0, agent_ids=["c", "s"], agent_type=np.zeros(2, dtype=np.int8),
                       extent=np.tile(np.array([[4.5, 1.8]], dtype=np.float32), (2, 1)), xy=xy, heading=heading,
                       speed=np.full((T, 2), v, dtype=np.float32), map_name="straight")
    return FakeSource({"train": [rec], "val": [rec]}, straight_lanes(), tag="circle")


def test_observed_state_moves_exactly_into_the_previous_frame(tmp_path):
    dm = MPFDataModule.from_flat(_circle_source(), store_dir=str(tmp_path), episodes_per_batch=4)
    dm.prepare_data()
    eb = next(iter(dm.episode_dataloader("val")))
    s = eb.samples
    assert eb.mask[:, 1:].any()
    both = eb.mask[:, 1:] & eb.mask[:, :-1]
    observed = change_frame(s.current_state[:, 1:, :2], s.origin[:, 1:], s.origin[:, :-1])
    # the state at t + 1 in the frame at t is the first ground-truth step of the sample at t
    torch.testing.assert_close(observed[both], s.fut[:, :-1, 0, :2][both], atol=2e-4, rtol=0)
    turning = (s.origin[:, 1:, 2] - s.origin[:, :-1, 2]).abs()[both]
    assert (turning > 0.1).any()  # the frames rotate between steps: a translation alone would fail


def test_change_frame_round_trip_and_composition():
    g = torch.Generator().manual_seed(0)
    xy = torch.randn(100, 2, generator=g, dtype=torch.float64) * 20
    a = torch.cat((torch.randn(100, 2, generator=g, dtype=torch.float64) * 1e4, torch.rand(100, 1, generator=g, dtype=torch.float64) * 6 - 3), -1)
    b = torch.cat((torch.randn(100, 2, generator=g, dtype=torch.float64) * 1e4, torch.rand(100, 1, generator=g, dtype=torch.float64) * 6 - 3), -1)
    torch.testing.assert_close(change_frame(change_frame(xy, a, b), b, a), xy)
    torch.testing.assert_close(change_frame(xy, a, b), world_to_agent(agent_to_world(xy, a), b))
    # a point given in frame a, moved into frame a, is unchanged
    torch.testing.assert_close(change_frame(xy, a, a), xy)


# ---------------------------------------------------------------------- performance metrics
def test_displacement_metrics_hand_computed():
    pos = torch.zeros(1, 3, 2, 2)
    pos[0, :, 0] = torch.tensor([[3.0, 4.0], [0.0, 1.0], [0.0, -2.0]])
    pred = Prediction(pos, torch.zeros(1, 3, 2))
    obs = torch.zeros(1, 2)
    assert ExpNegADE(scale=2.0)(pred, obs).item() == pytest.approx(-2.0 * (5 + 1 + 2) / 3)
    assert ExpNegMinDistance()(pred, obs).item() == pytest.approx(-1.0)


def test_kde_matches_scipy_and_is_stable_where_a_plain_kde_is_not():
    from scipy.stats import gaussian_kde

    g = torch.Generator().manual_seed(1)
    samples = torch.randn(4, 20, 2, generator=g, dtype=torch.float64) * torch.tensor([1.0, 0.3], dtype=torch.float64)
    obs = torch.randn(4, 2, generator=g, dtype=torch.float64)
    pred = Prediction(samples[:, :, None], torch.zeros(4, 20, 1, dtype=torch.float64))
    ours = KDELikelihood(bandwidth_floor=0.0)(pred, obs)
    for i in range(4):
        ref = gaussian_kde(samples[i].numpy().T).logpdf(obs[i].numpy()[:, None])[0]
        assert ours[i].item() == pytest.approx(ref, rel=1e-6, abs=1e-9)
    # identical samples (constant velocity) and a far observation
    same = Prediction(torch.ones(2, 20, 1, 2), torch.zeros(2, 20, 1))
    far = torch.tensor([[1.0, 1.0], [200.0, -300.0]])
    plain = KDELikelihood(bandwidth_floor=0.0)(same, far)
    assert not torch.isfinite(plain).all()  # the instability the paper reports
    stable = KDELikelihood(bandwidth_floor=0.1)(same, far)
    assert torch.isfinite(stable).all()
    assert stable[0].item() == pytest.approx(-math.log(2 * math.pi * 0.01))  # a Gaussian of std 0.1 at its mean
    # in a belief update the far observation moves the belief without NaN
    lb = Fuser(num_predictors=2, eta=1.0).update(torch.zeros(2, 2).log_softmax(-1), torch.stack((stable, stable - 1.0), -1))
    assert torch.isfinite(lb).all()


def test_exact_likelihood_uses_the_predictors_density():
    cv = ConstantVelocity(density_std=0.3, density_std_rate=0.0)
    batch = make_synthetic_batch(3)
    pred = cv.sample(batch, 4, density_steps=1)
    obs = pred.positions[:, 0, 0] + torch.tensor([0.3, 0.0])
    # isotropic N(0, 0.3^2 I) at distance 0.3: -0.5 - log(2 pi 0.09)
    expected = -0.5 - math.log(2 * math.pi * 0.09)
    torch.testing.assert_close(ExactLikelihood()(pred, obs), torch.full((3,), expected), atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="density"):
        ExactLikelihood()(cv.sample(batch, 4), obs)


# ---------------------------------------------------------------------- MPF rollout
class _Noisy(torch.nn.Module):
    """A toy predictor: constant velocity plus i.i.d. Gaussian noise of ``std`` (m), with a
    Gaussian density of std ``max(std, 0.1)``; ``weighted=True`` marks its samples as not i.i.d."""

    def __init__(self, std: float, bias: float = 0.0, weighted: bool = False):
        super().__init__()
        self.std, self.bias, self.weighted = std, bias, weighted
        self.cv = ConstantVelocity(density_std=max(std, 0.1), density_std_rate=0.0)

    def sample(self, batch, num_samples, generator=None, density_steps=0, **_):
        base = self.cv.sample(batch, num_samples, density_steps=density_steps)
        noise = torch.randn(base.positions.shape, generator=generator) * self.std
        lw = torch.log_softmax(torch.arange(num_samples, dtype=torch.float32), -1).expand(*batch.batch_shape, num_samples) if self.weighted else None
        return Prediction(base.positions + noise + self.bias, base.headings, lw, base.density)

    def density(self, batch, horizon=None):
        return self.cv.density(batch, horizon)

    def log_prob(self, batch, future, mask=None):
        return self.cv.log_prob(batch, future, mask)


def _episodes(B=3, W=6, seed=0) -> EpisodeBatch:
    batch = make_synthetic_batch(B * W, seed=seed)
    batch.t = torch.arange(W).repeat(B)
    batch.agent = torch.arange(B).repeat_interleave(W)
    g = torch.Generator().manual_seed(seed)
    batch.origin = torch.cat((torch.randn(B * W, 2, generator=g) * 50, torch.rand(B * W, 1, generator=g) * 6 - 3), -1)
    mask = torch.ones(B, W, dtype=torch.bool)
    if B > 1:
        mask[1, 4:] = False  # a shorter episode (padded)
    return EpisodeBatch(batch.reshape(B, W), mask, torch.arange(B))


def _algorithm_1_beliefs(mpf: MPF, episodes: EpisodeBatch, predictions: dict) -> np.ndarray:
    """Algorithm 1 for two predictors, one agent and one step at a time, in Python floats, with
    Gamma = exp(-scale x the mean distance of the N first predicted steps (0.5 s) to the next
    observed position) written out in NumPy."""
    eta, gamma = float(mpf.fuser.eta), float(mpf.fuser.gamma)
    b0 = mpf.fuser.log_prior.exp().tolist()
    metric = mpf.fuser.performance_metric
    assert type(metric) is ExpNegADE
    scale = float(metric.scale)
    (n_l, p_l), (n_r, p_r) = predictions.items()
    B, W = episodes.mask.shape
    out = np.full((B, W), np.nan)
    s = episodes.samples

    def one_step_ade(p: Prediction, i: int, w: int, x: np.ndarray) -> float:
        first = p.positions[i, w, :, 0].double().numpy()  # [N, 2]: the first predicted step
        return float(np.mean([math.hypot(*(xy - x)) for xy in first]))

    for i in range(B):
        b_l, b_r = b0
        for w in range(W):
            if not episodes.mask[i, w]:
                break
            if w > 0:
                x_t = change_frame(s.current_state[i, w, :2].double(), s.origin[i, w], s.origin[i, w - 1]).numpy()
                lik_l = math.exp(-scale * one_step_ade(p_l, i, w - 1, x_t))
                lik_r = math.exp(-scale * one_step_ade(p_r, i, w - 1, x_t))
                alpha = (lik_l * b_l) / (lik_r * b_r)
                new_l = alpha**eta / (1 + alpha**eta)
                b_l = (1 - gamma) * new_l + gamma * b0[0]
                b_r = (1 - gamma) * (1 - new_l) + gamma * b0[1]
            out[i, w] = b_l
    return out


def test_episode_rollout_equals_the_per_agent_loop_and_the_step_api():
    torch.manual_seed(0)
    fuser = Fuser(ExpNegADE(scale=2.0), eta=0.7, gamma=0.05, sampler="rounded")
    mpf = MPF({"a": _Noisy(0.5), "b": _Noisy(1.5, bias=0.3)}, fuser, num_samples=8)
    episodes = _episodes()
    torch.set_grad_enabled(False)
    try:
        predictions = mpf.predict_episodes(episodes, torch.Generator().manual_seed(0))
        out = mpf.fuse_episode(episodes, predictions)
        reference = _algorithm_1_beliefs(mpf, episodes, predictions)
    finally:
        torch.set_grad_enabled(True)
    m = episodes.mask
    np.testing.assert_allclose(out.belief[..., 0][m].numpy(), reference[m.numpy()], atol=1e-5)
    assert not np.allclose(reference[m.numpy()], 0.5, atol=1e-3)  # the belief moved
    # the per-step API, one call per episode step, gives the same beliefs and fused samples
    state = None
    for w in range(episodes.max_len):
        batch_w, valid = episodes.step(w)
        step_preds = {k: Prediction(p.positions[:, w], p.headings[:, w]) for k, p in predictions.items()}
        with torch.no_grad():
            step_out, state = mpf.fuse_step(batch_w, step_preds, state, valid)
        v = valid
        torch.testing.assert_close(step_out.log_belief[v], out.log_belief[:, w][v], atol=1e-6, rtol=0)
        torch.testing.assert_close(step_out.prediction.positions[v], out.prediction.positions[:, w][v])
    assert (out.updated[:, 0] == False).all() and out.updated[0, 1:].all()  # noqa: E712


def test_new_agent_in_a_slot_restarts_at_the_prior():
    fuser = Fuser(eta=1.0, gamma=0.0)
    mpf = MPF({"a": _Noisy(0.2), "b": _Noisy(2.0, bias=1.0)}, fuser, num_samples=4)
    episodes = _episodes(B=1, W=4)
    episodes.samples.agent[0, 2:] = 7  # another agent from step 2 on
    out = mpf(episodes, torch.Generator().manual_seed(0))
    assert out.updated[0].tolist() == [False, True, False, True]
    torch.testing.assert_close(out.belief[0, 2], torch.tensor([0.5, 0.5]))
    assert abs(float(out.belief[0, 1, 0]) - 0.5) > 1e-3


def test_non_iid_samples_are_resampled_or_rejected():
    batch = make_synthetic_batch(4)
    mpf = MPF({"a": _Noisy(0.5, weighted=True), "b": _Noisy(0.5)}, Fuser(), num_samples=6)
    preds = mpf.predict(batch, torch.Generator().manual_seed(0))
    assert preds["a"].iid and preds["a"].positions.shape == (4, 6, 8, 2)
    strict = MPF({"a": _Noisy(0.5, weighted=True), "b": _Noisy(0.5)}, Fuser(), num_samples=6, non_iid="error")
    with pytest.raises(ValueError, match="not i.i.d."):
        strict.predict(batch)
    from models.trajectron import Trajectron

    with pytest.raises(ValueError, match="per_z"):
        MPF({"learned": Trajectron(), "b": _Noisy(0.5)}, Fuser(), sample_kwargs={"learned": {"mode": "per_z"}}, non_iid="error")


def test_resampling_by_weights_follows_the_weights():
    pred = Prediction(torch.arange(4.0).view(1, 4, 1, 1).expand(1, 4, 1, 2).contiguous(), torch.zeros(1, 4, 1),
                      torch.tensor([[0.7, 0.1, 0.1, 0.1]]).log())
    mpf = MPF({"a": _Noisy(0.5), "b": _Noisy(0.5)}, Fuser(), num_samples=4)
    g = torch.Generator().manual_seed(0)
    picks = torch.cat([mpf._iid("a", pred, g).positions[0, :, 0, 0] for _ in range(2000)])
    assert (picks == 0).double().mean().item() == pytest.approx(0.7, abs=0.02)


def test_mpf_configuration_errors():
    with pytest.raises(ValueError, match="at least two"):
        MPF({"a": _Noisy(1.0)}, Fuser())
    with pytest.raises(ValueError, match="built for 3"):
        MPF({"a": _Noisy(1.0), "b": _Noisy(1.0)}, Fuser(num_predictors=3))
    for kw, match in [({"eta": 0.0}, "eta"), ({"eta": 1.5}, "eta"), ({"gamma": 1.0}, "gamma"), ({"update": "bayes"}, "update"),
                      ({"prior": [0.7, 0.7]}, "prior"), ({"sampler": "x"}, "sampler")]:
        with pytest.raises(ValueError, match=match):
            Fuser(**kw)


def test_fused_log_prob_is_the_belief_mixture():
    mpf = MPF({"a": _Noisy(0.5), "b": _Noisy(2.0)}, Fuser(), num_samples=4)
    batch = make_synthetic_batch(5)
    lb = torch.tensor([0.8, 0.2]).log().expand(5, 2)
    la = mpf.predictors["a"].log_prob(batch, batch.fut[..., :2], batch.fut_mask)
    lbb = mpf.predictors["b"].log_prob(batch, batch.fut[..., :2], batch.fut_mask)
    expected = np.logaddexp(math.log(0.8) + la.double().numpy(), math.log(0.2) + lbb.double().numpy())
    np.testing.assert_allclose(mpf.log_prob(batch, lb).numpy(), expected, rtol=1e-5)


def test_compact_episodes_skips_padding():
    episodes = _episodes(B=3, W=6)
    compact, index = compact_episodes(episodes)
    assert len(compact) == int(episodes.mask.sum())
    # every valid step maps to its own sample; the padded steps of episode 1 to its last one
    torch.testing.assert_close(compact.t[index][episodes.mask], episodes.samples.t[episodes.mask])
    assert index[1, 4:].tolist() == [index[1, 3].item()] * 2


def test_mixture_density_reshape_and_index_keep_broadcast_covariances():
    d = TrajectoryMixture(torch.zeros(6, 1), torch.zeros(6, 1, 3, 2), torch.eye(2).expand(1, 1, 3, 2, 2))
    r = d.reshape(2, 3)
    assert r.covs.shape == (1, 1, 1, 3, 2, 2) and r.means.shape == (2, 3, 1, 3, 2)
    i = d.index(torch.tensor([[0, 1], [5, 5]]))
    assert i.means.shape == (2, 2, 1, 3, 2) and i.covs.shape == (1, 1, 1, 3, 2, 2)
    assert torch.isfinite(i.log_prob(torch.zeros(2, 2, 3, 2))).all()


def test_predict_in_chunks_equals_one_call():
    """max_batch splits the predictor calls; deterministic predictors give the same samples and
    densities as one call (the random ones draw from the same stream in another order)."""
    batch = make_synthetic_batch(7, seed=3)
    fuser = Fuser(ExactLikelihood())
    whole = MPF({"a": _Noisy(0.0), "b": _Noisy(0.0, bias=1.0)}, fuser, num_samples=3, max_batch=None).predict(batch)
    parts = MPF({"a": _Noisy(0.0), "b": _Noisy(0.0, bias=1.0)}, fuser, num_samples=3, max_batch=2).predict(batch)
    for k in ("a", "b"):
        torch.testing.assert_close(parts[k].positions, whole[k].positions)
        y = batch.fut[:, :1, :2]
        torch.testing.assert_close(parts[k].density.log_prob(y), whole[k].density.log_prob(y))
    with pytest.raises(ValueError, match="max_batch"):
        MPF({"a": _Noisy(0.0), "b": _Noisy(0.0)}, fuser, max_batch=0)


def _energy_reference(x: np.ndarray, y: np.ndarray, coordinate: bool = False) -> float:
    """The fair energy score (or summed CRPS) of samples ``x [N, 2]`` at ``y [2]``, by loops."""
    d = (lambda a: float(np.abs(a).sum())) if coordinate else (lambda a: float(np.linalg.norm(a)))
    N = len(x)
    first = sum(d(x[i] - y) for i in range(N)) / N
    second = sum(d(x[i] - x[j]) for i in range(N) for j in range(N) if i != j) / (2 * N * (N - 1)) if N > 1 else 0.0
    return first - second


@pytest.mark.parametrize("coordinate", [False, True])
def test_energy_score_against_loops_and_finite_gradients_for_identical_samples(coordinate):
    from models.fusion import EnergyScore

    rng = np.random.default_rng(0)
    x = rng.normal(size=(3, 5, 2)) * [[[1.0, 0.3]]]
    x[2] = x[2, :1]  # all samples one point (constant velocity)
    y = rng.normal(size=(3, 2))
    pos = torch.tensor(x[:, :, None, :], dtype=torch.float64, requires_grad=True)
    metric = EnergyScore(scale=2.0, coordinate=coordinate).double()
    log_gamma = metric(Prediction(pos, torch.zeros(3, 5, 1, dtype=torch.float64)), torch.tensor(y))
    ref = np.array([-2.0 * _energy_reference(x[i], y[i], coordinate) for i in range(3)])
    np.testing.assert_allclose(log_gamma.detach().numpy(), ref, rtol=1e-7)  # (the scale is stored as a float32 log)
    log_gamma.sum().backward()
    assert torch.isfinite(pos.grad).all()


def test_energy_score_prefers_the_calibrated_predictor_where_ade_prefers_the_collapsed_one():
    """Observations drawn from N(0, I): a predictor with 20 samples of that distribution and one
    with every sample at the mean. Gamma = exp(-ADE) ranks the collapsed one higher (the
    complaint about it: it rewards no spread); the energy score, proper, ranks the calibrated
    one higher, so the belief moves to it."""
    from models.fusion import EnergyScore, ExpNegADE

    g = torch.Generator().manual_seed(0)
    B, N = 4000, 20
    y = torch.randn(B, 2, generator=g, dtype=torch.float64)
    calibrated = torch.randn(B, N, 1, 2, generator=g, dtype=torch.float64)
    collapsed = torch.zeros(B, N, 1, 2, dtype=torch.float64)
    heads = torch.zeros(B, N, 1, dtype=torch.float64)

    def mean_log_gamma(metric, pos):
        return float(metric.double()(Prediction(pos, heads), y).mean())

    assert mean_log_gamma(ExpNegADE(), collapsed) > mean_log_gamma(ExpNegADE(), calibrated) + 0.3
    assert mean_log_gamma(EnergyScore(), calibrated) > mean_log_gamma(EnergyScore(), collapsed) + 0.05
    fuser = Fuser(EnergyScore(), eta=1.0, gamma=0.0, num_predictors=2)
    log_b = fuser.initial_log_belief((B,))
    log_gamma = torch.stack([fuser.performance_metric(Prediction(p, heads), y) for p in (calibrated, collapsed)], -1)
    assert float(fuser.update(log_b, log_gamma).exp()[:, 0].mean()) > 0.5
