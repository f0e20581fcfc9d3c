"""Behaviour of models/fusion.py that the other fusion tests leave open, each against an
independent reference: error messages of the validation code, the KDE bandwidth for few samples
and over a two-dimensional batch, the first step of a longer exact density, which slots of the
per-step API continue an episode, the online ``MPF.step`` against Algorithm 1 written out in
NumPy, the default future of ``MPF.log_prob``, and that every tensor stays on the batch's device."""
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
from models.fusion import (MPF, ExactLikelihood, ExpNegADE, ExpNegMinDistance, Fuser, KDELikelihood,
                           PerformanceMetric)
from mpf_train.data.synthetic import make_synthetic_batch
from tests.test_fusion_reference import (N_SAMPLES, _episodes, _observed_in_previous_frame, _one_step_vs_later_steps,
                                          _paper_update, _Unused)


# ---------------------------------------------------------------------- helpers
def _kde_reference(samples: np.ndarray, x: np.ndarray, floor: float) -> float:
    """``log mean_i N(x; x_i, H)`` with ``H = N^(-1/3) cov + floor^2 I``, the covariance by
    ``np.cov`` (unbiased; zero for one sample) and the kernel by scipy."""
    N = len(samples)
    cov = np.cov(samples.T) if N > 1 else np.zeros((2, 2))
    H = N ** (-1.0 / 3.0) * cov + floor**2 * np.eye(2)
    return logsumexp([multivariate_normal(s, H).logpdf(x) for s in samples]) - math.log(N)


def _ade(first_steps: np.ndarray, observed: np.ndarray, scale: float) -> float:
    """``log Gamma = -scale * mean_i |x_i - observed|`` over the ``[N, 2]`` first steps."""
    return -scale * float(np.mean([math.hypot(*(x - observed)) for x in first_steps]))


class _Jitter(torch.nn.Module):
    """Constant velocity moved by ``offset`` (m) plus i.i.d. Gaussian noise of ``std`` (m) on
    the positions and 0.1 rad on the headings, all drawn from the generator passed in; the
    density is the constant-velocity one moved too. ``weighted``: the samples carry unequal
    log weights (not i.i.d.). Records the batch shape and keyword arguments of every call."""

    def __init__(self, offset=(0.0, 0.0), std: float = 0.3, weighted: bool = False):
        super().__init__()
        self.offset = torch.tensor(offset)
        self.std, self.weighted = std, weighted
        self.cv = ConstantVelocity(density_std=0.4, density_std_rate=0.2)
        self.calls: list[dict] = []

    def sample(self, batch, num_samples, generator=None, density_steps=0, **kw):
        self.calls.append({"shape": tuple(batch.batch_shape), "density_steps": density_steps, **kw})
        p = self.cv.sample(batch, num_samples, density_steps=density_steps)
        positions = p.positions + self.offset + torch.randn(p.positions.shape, generator=generator) * self.std
        headings = p.headings + torch.randn(p.headings.shape, generator=generator) * 0.1
        lw = None
        if self.weighted:
            lw = torch.log_softmax(torch.linspace(0.0, 3.0, num_samples), -1).expand(*batch.batch_shape, num_samples)
        d = p.density
        density = None if d is None else TrajectoryMixture(d.log_weights, d.means + self.offset, d.covs)
        return Prediction(positions, headings, lw, density)

    def density(self, batch, horizon=None):
        d = self.cv.density(batch, horizon)
        return TrajectoryMixture(d.log_weights, d.means + self.offset, d.covs)


def _step_reference(predictions, episodes: EpisodeBatch, valid: np.ndarray, names, scale, eta, gamma, b0):
    """Beliefs ``[B, W, M]`` and ``log Gamma`` of the per-step API, one agent and one step at a
    time: a slot that was valid at ``w - 1`` and is valid at ``w`` is updated by Algorithm 1
    with the one-step ADE of the samples ``predictions[w - 1]`` (name -> prediction); a valid slot that does not
    continue starts at ``b0``; an invalid one keeps its belief; the first step is ``b0``."""
    obs = _observed_in_previous_frame(episodes)
    B, W = valid.shape
    beliefs = np.zeros((B, W, len(names)))
    log_gammas = np.zeros((B, W, len(names)))
    for b in range(B):
        belief = b0.copy()
        for w in range(W):
            if w > 0 and valid[b, w - 1] and valid[b, w]:
                lg = np.array([_ade(predictions[w - 1][n].positions[b, :, 0].double().numpy(), obs[b, w - 1], scale)
                               for n in names])
                belief = _paper_update(belief, lg, eta, gamma, b0)
                log_gammas[b, w] = lg
            elif w > 0 and valid[b, w]:
                belief = b0.copy()
            beliefs[b, w] = belief
    return beliefs, log_gammas


def _check_output_against_reference(outs, episodes, valid, mpf, b0, scale, eta, gamma):
    names = mpf.names
    beliefs, log_gammas = _step_reference([o.predictions for o in outs], episodes, valid, names, scale, eta, gamma, b0)
    N = mpf.num_samples
    for w, out in enumerate(outs):
        np.testing.assert_allclose(out.belief.double().numpy(), beliefs[:, w], atol=2e-5, err_msg=f"step {w}")
        np.testing.assert_allclose(out.log_gamma.double().numpy(), log_gammas[:, w], atol=2e-5, err_msg=f"step {w}")
        expected_updated = [w > 0 and bool(valid[b, w - 1] and valid[b, w]) for b in range(valid.shape[0])]
        assert out.updated.tolist() == expected_updated
        assert out.names == names and list(out.predictions) == names
        assert (out.counts.sum(-1) == N).all()
        # every fused sample is one of its source predictor's own samples
        for b in range(valid.shape[0]):
            for i in range(N):
                src = names[int(out.source[b, i])]
                own = out.predictions[src].positions[b]
                assert (own == out.prediction.positions[b, i]).all(-1).all(-1).any()
            assert torch.bincount(out.source[b], minlength=len(names)).tolist() == out.counts[b].tolist()
    return beliefs


# ---------------------------------------------------------------------- the online API
def _online_mpf(num_samples: int = 4):
    scale, eta, gamma, b0 = 1.5, 0.7, 0.05, np.array([0.4, 0.6])
    fuser = Fuser(ExpNegADE(scale), prior=b0.tolist(), eta=eta, gamma=gamma, sampler="random")
    mpf = MPF({"near": _Jitter((0.0, 0.0), 0.2), "far": _Jitter((1.0, -0.8), 0.6)}, fuser, num_samples=num_samples)
    return mpf, (b0, scale, eta, gamma)


def _run_online(mpf, episodes, valid, seed, pass_valid=True):
    g = torch.Generator().manual_seed(seed)
    state, outs = None, []
    with torch.no_grad():
        for w in range(episodes.mask.shape[1]):
            batch_w, _ = episodes.step(w)
            v = torch.from_numpy(valid[:, w]) if pass_valid else None
            out, state = mpf.step(batch_w, state, v, g) if pass_valid else mpf.step(batch_w, state, generator=g)
            outs.append(out)
    return outs


@pytest.mark.parametrize("pass_valid", [True, False])
def test_online_step_follows_algorithm_1_and_draws_only_from_its_generator(pass_valid):
    """``MPF.step`` over consecutive observations: the beliefs, log Gamma and ``updated`` flags
    equal Algorithm 1 run by hand on the samples it drew (one-step ADE against the next
    observation moved into the previous frame by rotation matrices); a slot marked invalid
    keeps its belief (``valid`` given) and every slot is valid without it; the samples and
    counts come from the generator passed in (same seed, same output; the global random
    stream untouched)."""
    episodes = _episodes(B=3, W=5, seed=4, spread=5.0, pad=pass_valid)
    valid = episodes.mask.numpy().copy()
    if pass_valid:
        valid[2, 2] = False  # a gap in the middle of an episode: restarts at b0 after it
    mpf, (b0, scale, eta, gamma) = _online_mpf()
    rng_before = torch.get_rng_state()
    outs = _run_online(mpf, episodes, valid, seed=3, pass_valid=pass_valid)
    assert torch.equal(torch.get_rng_state(), rng_before)
    beliefs = _check_output_against_reference(outs, episodes, valid, mpf, b0, scale, eta, gamma)
    assert np.abs(beliefs[0, -1] - b0).max() > 0.05  # the belief did move
    again = _run_online(mpf, episodes, valid, seed=3, pass_valid=pass_valid)
    for a, b in zip(outs, again):
        assert torch.equal(a.prediction.positions, b.prediction.positions) and torch.equal(a.counts, b.counts)
    other = _run_online(mpf, episodes, valid, seed=5, pass_valid=pass_valid)
    assert not torch.equal(outs[-1].prediction.positions, other[-1].prediction.positions)


def _slot_batches():
    """Six slots over three steps; at step 2: slot 0 continues, slot 1 holds another agent,
    slot 2 another recording, slot 3 skips a time step, slot 4 was invalid at step 1, slot 5
    is invalid."""
    episodes = _episodes(B=6, W=3, seed=8, spread=4.0)
    s = episodes.samples
    s.agent[1, 2] += 50
    s.recording[2, 2] += 1
    s.t[3, 2] += 1
    valid = np.ones((6, 3), dtype=bool)
    valid[4, 1] = False
    valid[5, 2] = False
    return episodes, valid


def test_a_slot_continues_only_with_the_same_recording_agent_next_time_step_and_a_valid_last_step():
    """``fuse_step`` with hand-made predictions: only the slot whose sample at the last step was
    valid and has the same recording, the same agent and the next time step is updated (by
    Algorithm 1 computed by hand); the other valid slots restart at ``b0``; the invalid one
    keeps its updated belief; ``log_gamma`` is the performance where updated and 0 elsewhere."""
    episodes, valid = _slot_batches()
    b0, scale, eta, gamma = np.array([0.3, 0.7]), 1.0, 0.8, 0.05
    mpf = MPF({"a": _Unused(), "b": _Unused()},
              Fuser(ExpNegADE(scale), prior=b0.tolist(), eta=eta, gamma=gamma, sampler="rounded"), num_samples=3)
    g = torch.Generator().manual_seed(0)
    obs = _observed_in_previous_frame(episodes)
    state, outs, given = None, [], []
    for w in range(3):
        batch_w, _ = episodes.step(w)
        # predictor a aims at the next observation (0.3 m noise), b is 2 m off
        target = torch.tensor(obs[:, min(w, 1)], dtype=torch.float32)[:, None, None, :]
        preds = {"a": target + torch.randn(6, 3, 8, 2, generator=g) * 0.3,
                 "b": target + torch.tensor([2.0, 0.0]) + torch.randn(6, 3, 8, 2, generator=g) * 0.3}
        preds = {k: Prediction(v, torch.zeros(6, 3, 8)) for k, v in preds.items()}
        with torch.no_grad():
            out, state = mpf.fuse_step(batch_w, preds, state, torch.from_numpy(valid[:, w]), g)
        assert out.predictions == preds and out.names == ["a", "b"]
        outs.append(out)
        given.append(preds)
    assert outs[2].updated.tolist() == [True, False, False, False, False, False]
    assert outs[1].updated.tolist() == [True, True, True, True, False, True]
    assert outs[0].log_gamma.shape == (6, 2) and outs[0].log_gamma.dtype == torch.float32
    assert (outs[0].log_gamma == 0).all() and outs[0].updated.dtype == torch.bool
    # the reference with the identity conditions: slots 1-3 do not continue at step 2
    beliefs, log_gammas = _step_reference(given, episodes, valid, mpf.names, scale, eta, gamma, b0)
    for b in (1, 2, 3):
        beliefs[b, 2], log_gammas[b, 2] = b0, 0.0
    for w in range(3):
        np.testing.assert_allclose(outs[w].belief.double().numpy(), beliefs[:, w], atol=2e-5, err_msg=f"step {w}")
        np.testing.assert_allclose(outs[w].log_gamma.double().numpy(), log_gammas[:, w], atol=2e-5)
    assert beliefs[0, 2, 0] > 0.6 and abs(beliefs[5, 2, 0] - beliefs[5, 1, 0]) < 1e-12 and beliefs[5, 1, 0] > 0.4


# ---------------------------------------------------------------------- whole episodes
def _episode_mpf(b0=(0.3, 0.7), scale=0.8, eta=0.5, gamma=0.1, metric=None):
    fuser = Fuser(metric or ExpNegADE(scale), prior=list(b0), eta=eta, gamma=gamma, sampler="rounded")
    return MPF({"first": _Unused(), "later": _Unused()}, fuser, num_samples=N_SAMPLES)


def test_episode_restarts_where_the_recording_changes_and_reports_log_gamma():
    """``fuse_episode`` on hand-built rollouts (the "first" predictor's first step hits the next
    observation, the "later" one misses by 1.2 m and 2 m: log Gamma = (0, -0.8 x 1.6)) where
    episode 0 moves to another recording at step 2: the belief restarts at b0 there and is
    updated again at step 3; ``log_gamma`` is (0, -1.28) where updated and 0 elsewhere,
    ``updated`` a bool mask, and the output carries the predictions and names given."""
    b0, eta, gamma = np.array([0.3, 0.7]), 0.5, 0.1
    mpf = _episode_mpf()
    episodes = _episodes(B=2, W=4, pad=True)
    episodes.samples.recording[0, 2:] += 1
    predictions, _ = _one_step_vs_later_steps(episodes)
    with torch.no_grad():
        out = mpf.fuse_episode(episodes, predictions)
    lg = np.array([0.0, -0.8 * 1.6])
    updated = [[False, True, False, True], [False, True, True, False]]
    assert out.updated.dtype == torch.bool and out.updated.tolist() == updated
    assert out.log_gamma.shape == (2, 4, 2) and out.log_belief.shape == (2, 4, 2)
    for b in range(2):
        belief = b0.copy()
        for w in range(4):
            if updated[b][w]:
                belief = _paper_update(belief, lg, eta, gamma, b0)
            elif w > 0 and episodes.mask[b, w]:
                belief = b0.copy()
            np.testing.assert_allclose(out.belief[b, w].double().numpy(), belief, atol=2e-5, err_msg=f"{b} {w}")
            np.testing.assert_allclose(out.log_gamma[b, w].double().numpy(), lg if updated[b][w] else 0.0, atol=1e-5)
    assert out.names == ["first", "later"]
    assert out.predictions["first"] is predictions["first"] and out.predictions["later"] is predictions["later"]


@pytest.mark.parametrize("W", [1, 2])
def test_short_episode_windows(W):
    """A window of one step is b0 everywhere with log Gamma 0 and nothing updated; a window of
    two steps has exactly one update, by Algorithm 1 by hand. ``log_gamma`` has the shape and
    dtype of ``log_belief`` in both (float64 predictions give float64 beliefs after an update)."""
    b0, eta, gamma = np.array([0.3, 0.7]), 0.5, 0.1
    mpf = _episode_mpf()
    episodes = _episodes(B=2, W=W)
    full, _ = _one_step_vs_later_steps(_episodes(B=2, W=2))
    predictions = {k: Prediction(p.positions[:, :W], p.headings[:, :W], None, p.density.narrow(1, W)) for k, p in full.items()}
    with torch.no_grad():
        out = mpf.fuse_episode(episodes, predictions)
    assert out.log_gamma.shape == (2, W, 2) and out.log_belief.shape == (2, W, 2) and out.counts.shape == (2, W, 2)
    np.testing.assert_allclose(out.belief[:, 0].double().numpy(), np.tile(b0, (2, 1)), atol=1e-6)
    assert (out.log_gamma[:, 0] == 0).all() and out.updated.tolist() == [[False] + [True] * (W - 1)] * 2
    if W == 2:
        expected = _paper_update(b0, np.array([0.0, -0.8 * 1.6]), eta, gamma, b0)
        np.testing.assert_allclose(out.belief[:, 1].double().numpy(), np.tile(expected, (2, 1)), atol=2e-5)
    as64 = {k: Prediction(p.positions.double(), p.headings.double()) for k, p in predictions.items()}
    with torch.no_grad():
        out64 = mpf.fuse_episode(episodes, as64)
    assert out64.log_gamma.dtype == out64.log_belief.dtype == (torch.float64 if W > 1 else torch.float32)


class _HeadingError(PerformanceMetric):
    """``log Gamma = -scale * mean_i |first predicted heading_i|`` (a metric that reads headings)."""

    def base_log_gamma(self, prediction, observed):
        return -prediction.headings[..., 0].abs().mean(-1)


def test_a_performance_metric_sees_the_predicted_headings():
    """A custom metric on the first predicted heading (0.1 rad for one predictor, 0.6 rad for
    the other) moves the belief by Algorithm 1 with log Gamma = -(0.1, 0.6), in both APIs."""
    b0, eta, gamma = np.array([0.5, 0.5]), 0.9, 0.02
    mpf = _episode_mpf(b0, eta=eta, gamma=gamma, metric=_HeadingError())
    episodes = _episodes(B=1, W=3)
    base, _ = _one_step_vs_later_steps(episodes)
    predictions = {k: Prediction(p.positions, torch.full_like(p.headings, h), None, None)
                   for (k, p), h in zip(base.items(), (0.1, -0.6))}
    with torch.no_grad():
        out = mpf.fuse_episode(episodes, predictions)
        state = None
        for w in range(3):
            step_out, state = mpf.fuse_step(episodes.step(w)[0], {k: Prediction(p.positions[:, w], p.headings[:, w])
                                                                   for k, p in predictions.items()}, state)
    belief = b0.copy()
    for _ in range(2):
        belief = _paper_update(belief, np.array([-0.1, -0.6]), eta, gamma, b0)
    np.testing.assert_allclose(out.belief[0, -1].double().numpy(), belief, atol=1e-5)
    np.testing.assert_allclose(step_out.belief[0].double().numpy(), belief, atol=1e-5)


# ---------------------------------------------------------------------- predictors: calls, timings, resampling
def test_forward_reports_the_seconds_of_each_predictor_and_of_the_fuser():
    """``timings`` gets one entry per predictor and one for the fuser, each between 0 and the
    wall time of the call; given entries are added to, not replaced."""
    import time

    mpf = MPF({"a": _Jitter(), "b": _Jitter((1.0, 0.0))}, Fuser(), num_samples=3)
    episodes = _episodes(B=2, W=3)
    for preset in (0.0, 5.0):
        timings = {k: preset for k in ("a", "b", "fuser")} if preset else {}
        start = time.perf_counter()
        with torch.no_grad():
            mpf(episodes, torch.Generator().manual_seed(0), timings)
        wall = time.perf_counter() - start
        assert sorted(timings) == ["a", "b", "fuser"]
        for k, v in timings.items():
            assert preset <= v <= preset + wall, (k, v, wall)


def _call_sizes(predictor: _Jitter) -> list[int]:
    return [int(np.prod(c["shape"])) for c in predictor.calls]


def test_predictors_are_called_on_flat_chunks_of_at_most_max_batch_samples():
    """A ``[3, 4]`` batch with ``max_batch=5`` is sampled in flat calls of 5, 5 and 2 samples and
    comes back as ``[3, 4, N, T, 2]`` with each sample's own prediction; two chunks give the
    same deterministic samples as one call; ``max_batch=1`` is allowed; by default the
    predictors see chunks of 256 samples and N = 20."""
    batch = make_synthetic_batch(12, seed=2)
    single = MPF({"a": _Jitter(std=0.0), "b": _Jitter((1.0, 0.0), std=0.0)}, Fuser(), num_samples=2, max_batch=None)
    whole = single.predict(batch)
    assert _call_sizes(single.predictors["a"]) == [12]
    mpf = MPF({"a": _Jitter(std=0.0), "b": _Jitter((1.0, 0.0), std=0.0)}, Fuser(), num_samples=2, max_batch=5)
    out = mpf.predict(batch.reshape(3, 4))
    for k in ("a", "b"):
        assert [c["shape"] for c in mpf.predictors[k].calls] == [(5,), (5,), (2,)]
        assert out[k].positions.shape == (3, 4, 2, 8, 2) and out[k].headings.shape == (3, 4, 2, 8)
        torch.testing.assert_close(out[k].positions, whole[k].positions.reshape(3, 4, 2, 8, 2), rtol=0, atol=0)
    two = MPF({"a": _Jitter(std=0.0), "b": _Jitter(std=0.0)}, Fuser(), num_samples=2, max_batch=7).predict(batch)
    assert two["a"].positions.shape == (12, 2, 8, 2)
    torch.testing.assert_close(two["a"].positions, whole["a"].positions, rtol=0, atol=0)
    ones = MPF({"a": _Jitter(std=0.0), "b": _Jitter(std=0.0)}, Fuser(), num_samples=2, max_batch=1)
    ones.predict(batch.index(slice(0, 3)))
    assert _call_sizes(ones.predictors["a"]) == [1, 1, 1]
    default = MPF({"a": _Jitter(std=0.0), "b": _Jitter(std=0.0)}, Fuser())
    preds = default.predict(make_synthetic_batch(300, seed=1))
    assert _call_sizes(default.predictors["a"]) == [256, 44] and preds["a"].positions.shape == (300, 20, 8, 2)


def test_predict_passes_sample_kwargs_and_asks_for_the_density_the_metric_needs():
    """Each predictor gets its own ``sample_kwargs``; with a displacement metric no density is
    asked for (``density_steps=0``, none attached), with the exact likelihood one step."""
    batch = make_synthetic_batch(3)
    mpf = MPF({"a": _Jitter(), "b": _Jitter()}, Fuser(ExpNegADE()), num_samples=2, sample_kwargs={"a": {"mode": "full_dist"}})
    preds = mpf.predict(batch, torch.Generator().manual_seed(0))
    assert mpf.predictors["a"].calls == [{"shape": (3,), "density_steps": 0, "mode": "full_dist"}]
    assert mpf.predictors["b"].calls == [{"shape": (3,), "density_steps": 0}]
    assert preds["a"].density is None and preds["b"].density is None
    exact = MPF({"a": _Jitter(), "b": _Jitter()}, Fuser(ExactLikelihood()), num_samples=2)
    preds = exact.predict(batch, torch.Generator().manual_seed(0))
    assert exact.predictors["a"].calls[0]["density_steps"] == 1 and preds["a"].density.horizon == 1


def test_weighted_samples_are_resampled_with_their_headings_and_density_from_the_generator():
    """Non-i.i.d. samples are redrawn by their weights: every resampled trajectory keeps its
    own heading sequence, the density stays attached, the result is i.i.d., the draws come
    from the generator passed in (reproducible, the global stream untouched); a rejected
    predictor is named in the error."""
    batch = make_synthetic_batch(4, seed=5)
    mpf = MPF({"w": _Jitter(std=1.0, weighted=True), "b": _Jitter()}, Fuser(ExactLikelihood()), num_samples=6)
    raw = mpf.predictors["w"].sample(batch, 6, torch.Generator().manual_seed(1), density_steps=1)
    rng_before = torch.get_rng_state()
    out = mpf._iid("w", raw, torch.Generator().manual_seed(2))
    again = mpf._iid("w", raw, torch.Generator().manual_seed(2))
    assert torch.equal(torch.get_rng_state(), rng_before)
    assert torch.equal(out.positions, again.positions)
    assert out.iid and out.density is raw.density
    for b in range(4):
        for i in range(6):
            j = int(((raw.positions[b] - out.positions[b, i]).abs().sum((-1, -2)) == 0).nonzero()[0])
            assert torch.equal(out.headings[b, i], raw.headings[b, j])
    assert len({tuple(out.positions[b, :, 0, 0].tolist()) for b in range(4)}) == 4
    via_predict = mpf.predict(batch, torch.Generator().manual_seed(1))
    assert torch.equal(torch.get_rng_state(), rng_before)
    assert via_predict["w"].iid and via_predict["w"].density is not None
    strict = MPF({"w": _Jitter(weighted=True), "b": _Jitter()}, Fuser(), num_samples=6, non_iid="error")
    with pytest.raises(ValueError, match=r"^MPF: predictor 'w' returned weighted \(not i\.i\.d\.\) samples$"):
        strict.predict(batch)


def test_the_belief_gradient_reaches_the_scored_predictions_only_with_evidence_gradient():
    """By default the belief is not differentiable in the predictions the metric scores (only
    in the fuser's parameters); with ``evidence_gradient=True`` it is."""
    episodes = _episodes(B=1, W=3)
    for flag, expect in ((None, False), (False, False), (True, True)):
        kw = {} if flag is None else {"evidence_gradient": flag}
        mpf = MPF({"first": _Unused(), "later": _Unused()}, Fuser(ExpNegADE(), eta=0.9), num_samples=N_SAMPLES, **kw)
        predictions, _ = _one_step_vs_later_steps(episodes)
        pos = predictions["later"].positions.requires_grad_(True)
        out = mpf.fuse_episode(episodes, predictions)
        grad, eta_grad = torch.autograd.grad(out.log_belief[0, -1, 0], (pos, mpf.fuser.raw_eta), allow_unused=True)
        assert eta_grad is not None and eta_grad.abs() > 0
        assert (grad is not None and grad.abs().sum() > 0) == expect, flag


# ---------------------------------------------------------------------- configuration errors
def test_configuration_errors_say_what_is_wrong():
    """Each invalid argument raises with a message that names the class, the argument and the
    value given."""
    cases = [
        (lambda: ExpNegADE(scale=0.0), r"^ExpNegADE: scale must be > 0, got 0\.0$"),
        (lambda: ExpNegMinDistance(scale=-1.0), r"^ExpNegMinDistance: scale must be > 0, got -1\.0$"),
        (lambda: KDELikelihood(bandwidth_floor=-0.1), r"^KDELikelihood: bandwidth_floor must be >= 0 m, got -0\.1$"),
        (lambda: Fuser(num_predictors=1), r"^Fuser: num_predictors must be >= 2, got 1$"),
        (lambda: Fuser(num_predictors=3, prior=[0.5, 0.5]),
         r"^Fuser: prior must be 3 positive numbers summing to 1, got \[0\.5, 0\.5\]$"),
        (lambda: Fuser(prior=[0.0, 1.0]), r"^Fuser: prior must be 2 positive numbers summing to 1, got \[0\.0, 1\.0\]$"),
        (lambda: Fuser(prior=(p for p in [0.7, 0.7])),
         r"^Fuser: prior must be 2 positive numbers summing to 1, got \[0\.7, 0\.7\]$"),
        (lambda: MPF({"a": _Unused(), "b": _Unused()}, Fuser(), num_samples=0), r"^MPF: num_samples must be >= 1, got 0$"),
        (lambda: MPF({"a": _Unused(), "b": _Unused()}, Fuser(), non_iid="drop"),
         r"^MPF: non_iid must be 'resample' or 'error', got 'drop'$"),
        (lambda: MPF({"a": _Unused(), "b": _Unused()}, Fuser(), sample_kwargs={"c": {}, "a": {}, "x": {}}),
         r"^MPF: sample_kwargs for unknown predictors \['c', 'x'\]$"),
        (lambda: MPF({"a": _Unused(), "b": torch.nn.Linear(1, 1)}, Fuser()),
         r"^MPF: predictor 'b' has no sample\(batch, num_samples\)$"),
        (lambda: MPF({"a": _Unused(), "b": _NoDensity()}, Fuser(ExactLikelihood())),
         r"^MPF: the performance metric needs a density, predictor 'b' has none$"),
        (lambda: MPF({"a": _Unused(), "b": _Unused()}, Fuser(), sample_kwargs={"b": {"mode": "per_z"}}, non_iid="error"),
         r"^MPF: predictor 'b' samples one trajectory per latent \(mode='per_z'\), not i\.i\.d\.; use "
         r"mode='z_sample' \(or 'full_dist'\) or non_iid='resample'$"),
    ]
    for make, match in cases:
        with pytest.raises((ValueError, TypeError), match=match):
            make()
    # the limits themselves are accepted
    KDELikelihood(bandwidth_floor=0.0)
    MPF({"a": _Unused(), "b": _Unused()}, Fuser(), num_samples=1, max_batch=1)
    ExpNegADE(scale=1e-9)


class _NoDensity(torch.nn.Module):
    """A predictor with samples but no density."""

    def sample(self, *_, **__):
        raise AssertionError("not sampled in this test")


def test_the_prior_is_accepted_from_any_sequence_and_stored_as_its_rounded_log():
    """``b0`` from a list, a tuple, a NumPy array or a generator; ``log_prior`` is the float32
    rounding of the exact log (also for the uniform default, e.g. 1/47, where rounding 1/47
    first would differ); eta is held in float64 (no float32 rounding of the learning rate)."""
    for prior in ([0.3, 0.7], (0.3, 0.7), np.array([0.3, 0.7]), (p for p in [0.3, 0.7])):
        f = Fuser(prior=prior)
        assert torch.equal(f.log_prior, torch.tensor(np.log([0.3, 0.7]), dtype=torch.float32)), type(prior)
    for M in (2, 3, 47, 49):
        f = Fuser(num_predictors=M)
        assert torch.equal(f.log_prior, torch.full((M,), math.log(1.0 / M), dtype=torch.float64).float()), M
        assert f.initial_log_belief((2, 3)).shape == (2, 3, M)
    for eta in (0.1, 0.3, 0.77):
        assert abs(Fuser(eta=eta).eta.item() - eta) < 1e-13
    assert Fuser(eta=1.0).eta.item() == pytest.approx(1.0, abs=2e-6)


def test_gamma_zero_turns_the_mixing_off_and_is_not_learnable():
    """With gamma = 0 the update is the plain posterior and ``raw_gamma`` takes no gradient;
    with gamma > 0 it is a trainable parameter."""
    off, on = Fuser(gamma=0.0), Fuser(gamma=0.02)
    assert not off.raw_gamma.requires_grad and on.raw_gamma.requires_grad
    assert {n for n, p in off.named_parameters() if p.requires_grad} == {"raw_eta", "performance_metric.log_scale"}
    assert off.gamma.item() == 0.0 and on.gamma.item() == pytest.approx(0.02, abs=1e-12)


# ---------------------------------------------------------------------- belief update
def _update_reference(belief, log_gamma, eta, gamma, b0, form):
    """One belief update of one agent, with the edge cases of the module doc: a NaN keeps
    b' = b; every Gamma 0 is the limit of equal Gamma -> 0 (equal Gamma: log Gamma 0 for all);
    Gamma = inf for some gives them b' ~ b^eta (paper) or b (likelihood form) and the others 0;
    else Algorithm 1; then the mixing with b0, normalised."""
    lg = np.asarray(log_gamma, dtype=float)
    log_b = np.log(belief)
    if (lg == -np.inf).all():
        lg = np.zeros_like(lg)
    if np.isnan(lg).any():
        post = belief
    else:
        if np.isposinf(lg).any():
            lg = np.where(np.isposinf(lg), 0.0, -np.inf)
        with np.errstate(invalid="ignore"):
            s = eta * (lg + log_b) if form == "paper" else eta * lg + log_b
        post = belief if (s == -np.inf).all() else np.exp(s - logsumexp(s))
    mixed = (1 - gamma) * post + gamma * b0
    return mixed / mixed.sum()  # b0 as stored (float32) need not sum to 1 exactly


@pytest.mark.parametrize("form", ["paper", "likelihood"])
def test_update_treats_every_agent_of_a_two_dimensional_batch_on_its_own(form):
    """``update`` on a ``[2, 3]`` batch of agents mixing ordinary rows with a NaN, an infinite
    and an all-zero Gamma equals the reference per agent: an edge case in one row changes
    nothing in the others."""
    eta, gamma, b0 = 0.6, 0.05, np.array([0.2, 0.3, 0.5])
    inf, nan = math.inf, math.nan
    log_gamma = np.array([[[-0.5, -1.2, -3.0], [nan, -1.0, -2.0], [inf, -1.0, inf]],
                          [[-inf, -inf, -inf], [-inf, -0.3, -2.0], [2.0, 1.0, -0.5]]])
    rng = np.random.default_rng(0)
    belief = rng.dirichlet(np.ones(3), size=(2, 3)) * 0.9 + 0.1 / 3
    fuser = Fuser(num_predictors=3, prior=b0.tolist(), eta=eta, gamma=gamma, update=form)
    ours = fuser.update(torch.tensor(np.log(belief)), torch.tensor(log_gamma)).detach().exp().numpy()
    b0_stored = fuser.log_prior.double().exp().numpy()
    for i in range(2):
        for j in range(3):
            ref = _update_reference(belief[i, j], log_gamma[i, j], fuser.eta.item(), gamma, b0_stored, form)
            np.testing.assert_allclose(ours[i, j], ref, rtol=0, atol=1e-10, err_msg=f"agent {i} {j}")
    np.testing.assert_allclose(ours[0, 1], 0.95 * belief[0, 1] + 0.05 * b0_stored, atol=1e-10)  # the NaN row is kept


def test_update_is_exact_in_float32_for_huge_log_gammas():
    """A common shift of log Gamma changes nothing, and it is taken out before any rounding:
    in float32, log Gamma (-1e4, -1e4 - 1) and (-1e6, -1e6 - 1.5) give the beliefs of (0, -1)
    and (0, -1.5) to 1e-6, in a batch with a row near 0."""
    eta, b0 = 0.6, np.array([0.5, 0.5])
    fuser = Fuser(eta=eta, gamma=0.0)
    belief = np.array([[0.3, 0.7], [0.45, 0.55], [0.8, 0.2]])
    log_gamma = np.array([[0.0, -1.0], [-1e4, -1e4 - 1.0], [-1e6, -1e6 - 1.5]])
    ours = fuser.update(torch.tensor(np.log(belief), dtype=torch.float32),
                        torch.tensor(log_gamma, dtype=torch.float32)).detach().exp().double().numpy()
    for i, shifted in enumerate(([0.0, -1.0], [0.0, -1.0], [0.0, -1.5])):
        ref = _update_reference(belief[i], shifted, fuser.eta.item(), 0.0, b0, "paper")
        np.testing.assert_allclose(ours[i], ref, atol=1e-6, err_msg=f"row {i}")


def test_update_normalises_exactly_and_keeps_the_dtype_of_log_gamma():
    """In float64 the mixed belief sums to 1 to 1e-13 although b0 is stored in float32 (its
    entries do not sum to 1 exactly: 3 x float32(log 1/3)); the result has the dtype of
    ``log_gamma`` whatever the dtype of the belief."""
    fuser = Fuser(num_predictors=3, eta=0.5, gamma=0.5)
    assert abs(fuser.log_prior.double().exp().sum().item() - 1.0) > 1e-9  # what the exact normalisation is for
    lb = torch.tensor([[0.2, 0.3, 0.5], [0.6, 0.3, 0.1]], dtype=torch.float64).log()
    lg = torch.tensor([[-0.4, -1.0, -0.1], [-2.0, -0.5, -0.7]], dtype=torch.float64)
    out = fuser.update(lb, lg).detach()
    assert out.dtype == torch.float64
    np.testing.assert_allclose(out.exp().sum(-1).numpy(), 1.0, rtol=0, atol=1e-13)
    assert fuser.update(lb, lg.float()).dtype == torch.float32
    assert fuser.update(lb.float(), lg).dtype == torch.float64


# ---------------------------------------------------------------------- belief sampler and fused prediction
def test_random_counts_over_a_two_dimensional_batch_never_pick_a_zero_belief():
    """``[2, 5]`` agents of three predictors, the last with belief 0: counts ``[2, 5, 3]``
    summing to N, none for the last predictor, both others drawn; a belief (1, 0) gives all N
    to the first predictor and keeps the count of the second (0) in the output."""
    fuser = Fuser(num_predictors=3)
    lb = torch.tensor([0.5, 0.5, 0.0]).log().expand(2, 5, 3)
    counts = fuser.sample_counts(lb, 40, torch.Generator().manual_seed(0))
    assert counts.shape == (2, 5, 3) and (counts.sum(-1) == 40).all()
    assert (counts[..., 2] == 0).all() and (counts[..., 0] > 0).all() and (counts[..., 1] > 0).all()
    two = Fuser(num_predictors=2)
    c = two.sample_counts(torch.tensor([[0.0, -math.inf]]), 7, torch.Generator().manual_seed(0))
    assert c.tolist() == [[7, 0]]
    c64 = two.sample_counts(torch.tensor([[0.25, 0.75]], dtype=torch.float64).log().expand(4000, 2), 5,
                            torch.Generator().manual_seed(1))
    assert c64.sum().item() == 20000 and abs(c64[:, 0].sum().item() / 20000 - 0.25) < 0.015


def test_a_uniform_draw_of_exactly_zero_skips_a_predictor_with_zero_belief():
    """The uniforms are in [0, 1) and label ``m`` takes ``[cdf_{m-1}, cdf_m)``: a predictor with
    belief 0 has an empty interval, also at u = 0 (seed 11993 draws an exact 0 among its 1024
    uniforms)."""
    g = torch.Generator().manual_seed(11993)
    assert (torch.rand((1, 1024), generator=g) == 0).any()  # the draw this test is about
    counts = Fuser().sample_counts(torch.tensor([[-math.inf, 0.0]]), 1024, torch.Generator().manual_seed(11993))
    assert counts.tolist() == [[0, 1024]]


def test_rounded_counts_break_ties_by_predictor_index():
    """64 predictors of equal belief (identical remainders) and N = 32: the 32 samples left
    after the floors go to the first 32 predictors, also over a ``[3, 2]`` batch with N = 96."""
    uniform = Fuser(num_predictors=64, sampler="rounded")
    counts = uniform.sample_counts(uniform.initial_log_belief((2,)), 32)
    assert counts.tolist() == [[1] * 32 + [0] * 32] * 2
    # the same with a leading batch of agents and N = 96: 1 each, and the next 32 to the first
    assert uniform.sample_counts(uniform.initial_log_belief((3, 2)), 96).tolist() == [[[2] * 32 + [1] * 32] * 2] * 3


def test_combine_keeps_each_trajectory_with_its_heading():
    """The fused headings are those of the samples taken (predictor m, sample i gets heading
    m + i / 10), per agent of the batch."""
    N, T = 4, 3
    preds = [Prediction(torch.full((2, N, T, 2), float(m)) + torch.arange(N).view(1, N, 1, 1) / 10,
                        (torch.full((2, N, T), float(m)) + torch.arange(N).view(1, N, 1) / 10) * -1.0) for m in range(3)]
    counts = torch.tensor([[1, 0, 3], [0, 2, 2]])
    fused, source = Fuser.combine(preds, counts)
    expected = [[0.0, 2.0, 2.1, 2.2], [1.0, 1.1, 2.0, 2.1]]
    np.testing.assert_allclose(fused.positions[..., 0, 0].numpy(), expected, atol=1e-6)
    np.testing.assert_allclose(fused.headings[..., 0].numpy(), -np.array(expected), atol=1e-6)
    assert source.tolist() == [[0, 2, 2, 2], [1, 1, 2, 2]]
    assert fused.headings.shape == (2, N, T)


def test_first_step_keeps_one_step_of_positions_headings_and_density():
    """``first_step`` of an 8-step prediction with an 8-step density: positions ``[*b, N, 1,
    2]``, headings ``[*b, N, 1]``, the density over one step (what the next update scores)."""
    from models.fusion import first_step

    batch = make_synthetic_batch(3)
    pred = ConstantVelocity(density_std=0.3, density_std_rate=0.2).sample(batch, 4, density_steps=8)
    one = first_step(pred)
    assert one.positions.shape == (3, 4, 1, 2) and one.headings.shape == (3, 4, 1)
    assert torch.equal(one.positions[..., 0, :], pred.positions[..., 0, :])
    assert torch.equal(one.headings[..., 0], pred.headings[..., 0])
    assert one.density.horizon == 1 and torch.equal(one.density.means[..., 0, :], pred.density.means[..., 0, :])
    mpf = MPF({"a": _Jitter(), "b": _Jitter()}, Fuser(ExactLikelihood()), num_samples=2)
    _, state = mpf.step(batch, generator=torch.Generator().manual_seed(0))
    assert all(p.density.horizon == 1 and p.positions.shape == (3, 2, 1, 2) for p in state.previous)


# ---------------------------------------------------------------------- devices
META = torch.device("meta")


def test_every_result_is_on_the_device_of_the_batch():
    """The fuser and MPF held on the CPU, the batch and predictions on another device (PyTorch's
    shape-only ``meta`` device, standing in for a GPU): b0, the beliefs, log Gamma, ``updated``,
    the counts and the fused samples of both APIs are created on the batch's device; a
    ``valid`` mask given on the CPU is moved there; the metrics build their kernels there;
    random counts still draw from the CPU generator given."""
    fuser = Fuser(ExpNegADE(), sampler="rounded")
    assert fuser.initial_log_belief((2,), META).device == META
    assert fuser.initial_log_belief((2,)).device.type == "cpu"
    mpf = MPF({"a": _Unused(), "b": _Unused()}, fuser, num_samples=3)
    episodes = _episodes(B=2, W=3)
    preds = {k: Prediction(torch.zeros(2, 3, 8, 2, device=META), torch.zeros(2, 3, 8, device=META)) for k in "ab"}
    state = None
    for w, valid in ((0, None), (1, torch.ones(2, dtype=torch.bool)), (2, None)):
        batch_w = episodes.step(w)[0].to(META)
        out, state = mpf.fuse_step(batch_w, preds, state, valid)
        for name in ("log_belief", "log_gamma", "updated", "counts", "source"):
            assert getattr(out, name).device == META, (w, name)
        assert out.prediction.positions.device == META and state.active.device == META and state.active.dtype == torch.bool
    ep_meta = EpisodeBatch(episodes.samples.to(META), episodes.mask.to(META), episodes.episode.to(META))
    ep_preds = {k: Prediction(torch.zeros(2, 3, 3, 8, 2, device=META), torch.zeros(2, 3, 3, 8, device=META)) for k in "ab"}
    out = mpf.fuse_episode(ep_meta, ep_preds)
    for name in ("log_belief", "log_gamma", "updated", "counts", "source"):
        assert getattr(out, name).device == META, name
    assert out.updated.dtype == torch.bool
    samples = Prediction(torch.zeros(3, 5, 1, 2, device=META), torch.zeros(3, 5, 1, device=META))
    assert KDELikelihood()(samples, torch.zeros(3, 2, device=META)).device == META
    g = torch.Generator().manual_seed(0)
    state_before = g.get_state().clone()
    counts = Fuser().sample_counts(torch.zeros(4, 2, device=META), 5, g)
    assert counts.device == META and counts.shape == (4, 2)
    assert not torch.equal(g.get_state(), state_before)  # the uniforms came from the generator


def test_sync_clock_waits_for_the_queue_of_a_cuda_device_only(monkeypatch):
    """``sync_clock`` synchronises the CUDA device it is given (and no other kind of device)
    before reading the clock."""
    import time

    from models.fusion import sync_clock

    seen = []
    monkeypatch.setattr(torch.cuda, "synchronize", lambda device=None: seen.append(device))
    before = time.perf_counter()
    t = sync_clock("cuda:1")
    assert seen == ["cuda:1"] and before <= t <= time.perf_counter()
    sync_clock("cpu")
    sync_clock(torch.device("meta"))
    assert seen == ["cuda:1"]


# ---------------------------------------------------------------------- performance metrics
def test_kde_of_one_and_two_samples_and_over_a_two_dimensional_batch():
    """The KDE against the reference (``np.cov`` bandwidth, scipy kernels) in float64 to 1e-12:
    one sample (the floor alone), two samples (the covariance of two points, divided by
    N - 1 = 1, plus the floor), and a ``[2, 3]`` batch of 7 samples each; the default floor is
    0.1 m (identical samples give a Gaussian of std 0.1 m)."""
    x = np.array([0.4, -0.3])
    for samples, floor in ((np.array([[1.0, 1.0]]), 0.2), (np.array([[0.0, 0.0], [1.0, 2.0]]), 0.3)):
        pred = Prediction(torch.tensor(samples)[None, :, None], torch.zeros(1, len(samples), 1, dtype=torch.float64))
        ours = KDELikelihood(bandwidth_floor=floor)(pred, torch.tensor(x)[None]).item()
        assert ours == pytest.approx(_kde_reference(samples, x, floor), rel=1e-12, abs=0), len(samples)
    rng = np.random.default_rng(3)
    samples = rng.normal(size=(2, 3, 7, 2)) * np.array([1.0, 0.4])
    obs = rng.normal(size=(2, 3, 2))
    pred = Prediction(torch.tensor(samples)[..., None, :], torch.zeros(2, 3, 7, 1, dtype=torch.float64))
    ours = KDELikelihood(bandwidth_floor=0.05)(pred, torch.tensor(obs)).detach().numpy()
    assert ours.shape == (2, 3)
    for i in range(2):
        for j in range(3):
            assert ours[i, j] == pytest.approx(_kde_reference(samples[i, j], obs[i, j], 0.05), rel=1e-12)
    same = Prediction(torch.ones(1, 5, 1, 2, dtype=torch.float64), torch.zeros(1, 5, 1, dtype=torch.float64))
    at_mean = KDELikelihood()(same, torch.ones(1, 2, dtype=torch.float64)).item()
    assert at_mean == pytest.approx(-math.log(2 * math.pi * 0.01), rel=1e-12)


def test_exact_likelihood_scores_the_first_step_of_a_longer_density():
    """With the predictor's density over all 8 steps attached, Gamma is its density at the
    observed position at the first step (std 0.3 + 0.4 x 0.5 s = 0.5 m), not over more steps;
    without a density the error says how to get one."""
    cv = ConstantVelocity(density_std=0.3, density_std_rate=0.4)
    batch = make_synthetic_batch(3, seed=1)
    pred = cv.sample(batch, 4, density_steps=8)
    obs = pred.positions[:, 0, 0] + torch.tensor([0.2, -0.35])
    ours = ExactLikelihood()(pred, obs).detach().double().numpy()
    for b in range(3):
        ref = multivariate_normal(pred.density.means[b, 0, 0].double().numpy(), 0.25 * np.eye(2)).logpdf(obs[b].double().numpy())
        assert ours[b] == pytest.approx(ref, abs=1e-5)
    message = r"^ExactLikelihood needs the predictions' density \(sample\(\.\.\., density_steps=1\)\)$"
    with pytest.raises(ValueError, match=message):
        ExactLikelihood()(cv.sample(batch, 4), obs)


# ---------------------------------------------------------------------- likelihood of the fused mixture
class _PointGaussian(torch.nn.Module):
    """A predictor whose density is N(centre, sigma^2 I) at every step, whatever the batch;
    ``log_prob`` takes positions ``[*b, T, 2]`` only and sums over the steps in ``mask``."""

    def __init__(self, centre, sigma):
        super().__init__()
        self.centre, self.sigma = torch.tensor(centre, dtype=torch.float64), sigma

    def sample(self, *_, **__):
        raise AssertionError("not sampled in this test")

    def log_prob(self, batch, future, mask=None):
        if future.shape[-1] != 2:
            raise ValueError(f"positions [*b, T, 2] expected, got {tuple(future.shape)}")
        d2 = ((future.double() - self.centre) ** 2).sum(-1)
        lp = -0.5 * d2 / self.sigma**2 - math.log(2 * math.pi * self.sigma**2)
        if mask is not None:
            lp = torch.where(mask, lp, torch.zeros_like(lp))
        return lp.sum(-1)


def test_fused_log_prob_defaults_to_the_batch_future_over_its_mask():
    """``MPF.log_prob`` over a ``[2, 3]`` batch: by default the future positions of the batch
    over ``fut_mask`` (its masked steps hold NaN), with an explicit mask over that mask, with an
    explicit future over all its steps; each against the belief mixture of scipy densities."""
    batch = make_synthetic_batch(6, seed=4).reshape(2, 3)
    rng = np.random.default_rng(1)
    batch.fut_mask = torch.from_numpy(rng.random((2, 3, 8)) < 0.6)
    batch.fut_mask[0, 0] = True
    batch.fut[~batch.fut_mask] = math.nan
    centres, sigmas = ((5.0, 0.5), (2.0, -1.0)), (3.0, 6.0)
    mpf = MPF({"p": _PointGaussian(centres[0], sigmas[0]), "q": _PointGaussian(centres[1], sigmas[1])}, Fuser(), num_samples=1)
    belief = rng.dirichlet(np.ones(2), size=(2, 3))
    lb = torch.tensor(np.log(belief))

    def reference(future: np.ndarray, mask: np.ndarray) -> np.ndarray:
        out = np.zeros((2, 3))
        for i in range(2):
            for j in range(3):
                per = [math.log(belief[i, j, m])
                       + sum(multivariate_normal(centres[m], sigmas[m] ** 2 * np.eye(2)).logpdf(future[i, j, k])
                             for k in range(8) if mask[i, j, k]) for m in range(2)]
                out[i, j] = logsumexp(per)
        return out

    fut, fmask = batch.fut[..., :2].double().numpy(), batch.fut_mask.numpy()
    np.testing.assert_allclose(mpf.log_prob(batch, lb).numpy(), reference(fut, fmask), rtol=1e-9)
    other = torch.from_numpy(rng.random((2, 3, 8)) < 0.5) & batch.fut_mask
    np.testing.assert_allclose(mpf.log_prob(batch, lb, mask=other).numpy(), reference(fut, other.numpy()), rtol=1e-9)
    future = torch.tensor(rng.normal(size=(2, 3, 8, 2)) * 4)
    np.testing.assert_allclose(mpf.log_prob(batch, lb, future).numpy(), reference(future.numpy(), np.ones((2, 3, 8), bool)),
                               rtol=1e-9)


def test_fused_log_likelihood_names_the_predictor_and_steps_it_lacks():
    """A prediction without a density, or with a density shorter than the future (4 steps
    asked, 3 attached, over a batch of 5), is an error naming the predictor and the steps."""
    B, T = 5, 4
    def mixture(steps: int) -> TrajectoryMixture:
        return TrajectoryMixture(torch.zeros(B, 1), torch.zeros(B, 1, steps, 2),
                                 isotropic_cov(torch.ones(steps)).expand(B, 1, steps, 2, 2))

    mpf = MPF({"p": _Unused(), "q": _Unused()}, Fuser(), num_samples=1)
    future = torch.zeros(B, T, 2)
    short = {"p": Prediction(torch.zeros(B, 1, T, 2), torch.zeros(B, 1, T), None, mixture(T - 1)),
             "q": Prediction(torch.zeros(B, 1, T, 2), torch.zeros(B, 1, T))}
    with pytest.raises(ValueError, match=r"^fused_log_likelihood: predictions of 'p' carry no density over 4 steps$"):
        mpf.fused_log_likelihood(short, torch.zeros(B, 2), future)
    short["p"] = Prediction(torch.zeros(B, 1, T, 2), torch.zeros(B, 1, T), None, mixture(T))
    with pytest.raises(ValueError, match=r"^fused_log_likelihood: predictions of 'q' carry no density over 4 steps$"):
        mpf.fused_log_likelihood(short, torch.zeros(B, 2), future)


def test_predict_on_an_empty_batch_gives_empty_predictions():
    """No agent at this step: every predictor returns ``[0, N, T, 2]`` samples (one call)."""
    mpf = MPF({"a": _Jitter(), "b": _Jitter()}, Fuser(), num_samples=2)
    preds = mpf.predict(make_synthetic_batch(3).index(slice(0, 0)), torch.Generator().manual_seed(0))
    assert preds["a"].positions.shape == (0, 2, 8, 2) and preds["b"].headings.shape == (0, 2, 8)
    assert _call_sizes(mpf.predictors["a"]) == [0]


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_random_counts_and_episode_compaction_on_cuda():
    """On CUDA: random counts draw on the generator's device (a CUDA or a CPU generator) and,
    without one, from CUDA's default stream (seeding it reproduces them whatever the CPU
    stream); ``compact_episodes`` builds its index on the device of the mask."""
    from models.fusion import compact_episodes

    dev = torch.device("cuda")
    fuser = Fuser()
    lb = torch.tensor([0.3, 0.7]).log().expand(2000, 2).to(dev)
    for gen in (torch.Generator(dev).manual_seed(0), torch.Generator().manual_seed(0)):
        counts = fuser.sample_counts(lb, 20, gen)
        assert counts.device.type == "cuda" and (counts.sum(-1) == 20).all()
        assert abs(counts[:, 0].double().mean().item() / 20 - 0.3) < 0.01
    torch.manual_seed(1)
    torch.cuda.manual_seed(0)
    a = fuser.sample_counts(lb, 20)
    torch.manual_seed(2)
    torch.cuda.manual_seed(0)
    assert torch.equal(fuser.sample_counts(lb, 20), a)
    episodes = _episodes(B=2, W=5, pad=True).to(dev)
    compact, index = compact_episodes(episodes)
    assert index.device.type == "cuda" and len(compact) == 8
    assert index[1, 3:].tolist() == [index[1, 2].item()] * 2
