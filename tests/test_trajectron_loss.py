"""The terms of the Trajectron++ training loss, each where it acts, against independent
computations: the KL floor ``kl_min`` (below it the KL term is a constant: its value is the
floor and its gradient zero), the per-step cap ``log_p_yt_max`` on the log-likelihood, and the
mutual-information term ``I(x; z)`` of ``p(z|x)`` weighted by ``mi_weight``.

``loss = -(log_likelihood - kl_weight * max(KL, kl_min) + mi_weight * I)``. The models run in
evaluation mode (no dropout, no input noise, unclipped logits), so ``loss(batch, step)``
depends on ``step`` only through ``kl_weight``."""
from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from torch.distributions import Categorical, MixtureSameFamily, MultivariateNormal, kl_divergence

from models.trajectron import Trajectron
from mpf_train.data.synthetic import make_synthetic_batch

SMALL = dict(hist_hidden=16, neigh_hidden=16, attn_dim=16, lane_hidden=16, p_hidden=16, fut_hidden=16, dec_hidden=32)
K = 25
EARLY, LATE = 0, 10_000  # kl_weight 100 / (1 + e^4) = 1.80 and 100.0


def _model(seed: int = 0, **kw) -> Trajectron:
    torch.manual_seed(seed)
    return Trajectron.from_flat(**{**SMALL, **kw}).eval()


def _fix_latents(model: Trajectron, p_logits: torch.Tensor, q_logits: torch.Tensor) -> None:
    """``p(z|x) = softmax(p_logits)`` and ``q(z|x, y) = softmax(q_logits)`` for every input."""
    with torch.no_grad():
        model.p_z[-1].weight.zero_()
        model.p_z[-1].bias.copy_(p_logits)
        model.q_z.weight.zero_()
        model.q_z.bias.copy_(q_logits)


def _grads(model: Trajectron, batch, step: int) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    model.zero_grad()
    out = model.loss(batch, step)
    out["loss"].backward()
    grads = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
    return out, grads


def _logits(seed: int) -> torch.Tensor:
    return torch.randn(K, generator=torch.Generator().manual_seed(seed))


# ------------------------------------------------------------------ KL floor
def _agent_dependent_q(model: Trajectron, batch, p_logits: torch.Tensor, spread: float) -> torch.Tensor:
    """``p(z|x) = softmax(p_logits)`` for every agent and ``q(z|x, y) = softmax(p_logits +
    spread c_i u)``, ``u`` a fixed direction in logit space and ``c_i`` in [-1, 1] one encoder
    feature of agent i, centred and scaled (so q is close to p for some agents and far for
    others). Returns the per-agent KL(q||p) ``[B]`` computed by torch.distributions."""
    with torch.no_grad():
        x = model.encode(batch)
    j = int(x.var(0).argmax())
    centre, half = x[:, j].mean(), (x[:, j] - x[:, j].mean()).abs().max()
    u = _logits(2)
    with torch.no_grad():
        model.p_z[-1].weight.zero_()
        model.p_z[-1].bias.copy_(p_logits)
        model.q_z.weight.zero_()
        model.q_z.weight[:, j] = spread * u / half
        model.q_z.bias.copy_(p_logits - spread * u * centre / half)
    c = (x[:, j] - centre) / half
    return kl_divergence(Categorical(logits=p_logits + spread * c[:, None] * u), Categorical(logits=p_logits))


@pytest.mark.parametrize("kl_min, spread", [(0.07, 0.8), (0.2, 1.6)])
def test_kl_below_the_floor_counts_as_the_floor_with_zero_gradient(kl_min, spread):
    """The batch-mean KL(q||p) is below ``kl_min`` (some agents' KL above it). As in Trajectron++
    the floor applies to the KL averaged over the batch, so the KL term of the loss is
    ``kl_weight * kl_min``: the loss grows by exactly ``(w_late - w_early) * kl_min`` from an
    early to a late step (not by the raw mean KL times that, nor by the mean of per-agent floored
    KLs), and the gradient of every parameter is the same at both steps (the floored KL has
    none, although q and p differ)."""
    model = _model(kl_min=kl_min)
    batch = make_synthetic_batch(8, num_neighbors=2, seed=2)
    kl_i = _agent_dependent_q(model, batch, 0.5 * _logits(1), spread)
    kl_mean = kl_i.mean()
    assert 0.2 * kl_min < kl_mean < 0.8 * kl_min and kl_i.max() > 2 * kl_min  # below the floor on average only
    per_agent_floor = kl_i.clamp(min=kl_min).mean()
    assert per_agent_floor > kl_min + 0.1 * kl_min

    early, g_early = _grads(model, batch, EARLY)
    late, g_late = _grads(model, batch, LATE)
    dw = model.annealed(LATE)[0] - model.annealed(EARLY)[0]
    assert dw > 90.0
    torch.testing.assert_close(early["kl_raw"], kl_mean, rtol=1e-4, atol=1e-6)
    assert early["kl"].item() == pytest.approx(kl_min, abs=1e-7)
    assert (late["loss"] - early["loss"]).item() == pytest.approx(dw * kl_min, rel=1e-4, abs=1e-4)
    torch.testing.assert_close(late["nll"], early["nll"])
    assert g_early.keys() == g_late.keys() and {"q_z.weight", "p_z.2.bias"} <= g_early.keys()
    for name in g_early:
        torch.testing.assert_close(g_late[name], g_early[name], rtol=1e-5, atol=1e-6, msg=name)


def test_kl_above_the_floor_is_weighted_with_its_gradient():
    """q far from p (KL 0.5 > kl_min, the same for every agent): the loss grows by
    ``(w_late - w_early) * KL`` from an early to a late step and the gradient with respect to
    the logits of q and p by ``(w_late - w_early)`` times the gradient of the KL computed by
    torch.distributions."""
    model = _model()
    p_logits = 0.5 * _logits(1)
    q_logits = p_logits + 1.2 * _logits(2)
    _fix_latents(model, p_logits, q_logits)
    q_leaf, p_leaf = q_logits.clone().requires_grad_(), p_logits.clone().requires_grad_()
    kl_ref = kl_divergence(Categorical(logits=q_leaf), Categorical(logits=p_leaf))
    kl_ref.backward()
    assert kl_ref > 0.3
    batch = make_synthetic_batch(6, num_neighbors=2, seed=1)

    early, g_early = _grads(model, batch, EARLY)
    late, g_late = _grads(model, batch, LATE)
    dw = model.annealed(LATE)[0] - model.annealed(EARLY)[0]
    torch.testing.assert_close(early["kl"], kl_ref.detach(), rtol=1e-4, atol=1e-6)
    assert (late["loss"] - early["loss"]).item() == pytest.approx(dw * kl_ref.item(), rel=1e-4)
    torch.testing.assert_close(g_late["q_z.bias"] - g_early["q_z.bias"], dw * q_leaf.grad, rtol=1e-3, atol=1e-4)
    torch.testing.assert_close(g_late["p_z.2.bias"] - g_early["p_z.2.bias"], dw * p_leaf.grad, rtol=1e-3, atol=1e-4)


# ------------------------------------------------------------------ per-step cap
def _constant_control_model(accel: float, log_sigma: float, **kw) -> Trajectron:
    """Every latent and step emits the control Gaussian (0 rad/s, ``accel`` m/s^2) with std
    ``exp(log_sigma)`` (clamped at ``log_sigma_min``) and no correlation; p and q uniform."""
    model = _model(**kw)
    with torch.no_grad():
        model.decoder_out.weight.zero_()
        model.decoder_out.bias.copy_(torch.tensor([0.0, accel, log_sigma, log_sigma, 0.0]))
    _fix_latents(model, torch.zeros(K), torch.zeros(K))
    return model


def _straight_batch(horizon: int = 8):
    """Agents at the origin heading along x at 4, 6, 8, 10 m/s on a straight road."""
    return make_synthetic_batch(4, curvature=0.0, speed=torch.tensor([4.0, 6.0, 8.0, 10.0]), horizon=horizon)


def _mean_positions(batch, accel: torch.Tensor) -> torch.Tensor:
    """``[B, T, 2]``: ``(v t + a t^2 / 2, 0)`` at ``t = dt, 2 dt, ...`` (heading 0, constant a)."""
    t = batch.dt * torch.arange(1, batch.horizon + 1, dtype=torch.float32)
    x = batch.current_speed[:, None] * t + accel * t * t / 2
    return torch.stack((x, torch.zeros_like(x)), -1)


@pytest.mark.parametrize("cap", [6.0, 4.0])
def test_per_step_log_likelihood_is_capped_at_log_p_yt_max(cap):
    """Control noise at exp(-20): every step's position density is the isotropic floor
    N(mean_k, 0.01^2 I) around the closed-form straight-line mean, log density
    ``-log(2 pi 0.01^2) - d^2 / (2 0.01^2)`` = 7.37 - 5000 d^2. The future is 1 cm off the mean at
    even steps (6.87 > cap: capped) and 3 cm off at odd steps (2.87 < cap: counted in full).
    The NLL is minus the mean over agents of the per-step values capped at ``cap`` (with
    p = q uniform and ``kl_min = 0`` it is the whole loss); its gradient with respect to the
    acceleration comes from the odd steps only, as in the same computation by autograd."""
    accel, floor = 0.4, 0.01
    model = _constant_control_model(accel, -25.0, log_sigma_min=-20.0, kl_min=0.0, log_p_yt_max=cap, pos_std_floor=floor)
    batch = _straight_batch()
    T = batch.horizon
    capped = torch.arange(T) % 2 == 0
    offset = torch.where(capped, 0.01, 0.03 * (-1.0) ** (torch.arange(T) // 2))  # m, along x
    fut_xy = _mean_positions(batch, torch.tensor(accel)) + torch.stack((offset, torch.zeros(T)), -1)
    batch = dataclasses.replace(batch, fut=torch.cat((fut_xy, batch.fut[..., 2:]), -1))

    a = torch.tensor(accel, requires_grad=True)
    d2 = ((fut_xy - _mean_positions(batch, a)) ** 2).sum(-1)  # [B, T]
    log_n = -math.log(2 * math.pi * floor**2) - d2 / (2 * floor**2)
    assert (log_n[:, capped] > cap + 0.5).all() and (log_n[:, ~capped] < cap - 1.0).all()
    ref_nll = -torch.where(log_n > cap, torch.full_like(log_n, cap), log_n).sum(-1).mean()
    ref_nll.backward()

    model.zero_grad()
    out = model.loss(batch, LATE)
    out["loss"].backward()
    assert out["nll"].item() == pytest.approx(ref_nll.item(), rel=1e-4, abs=1e-3)
    assert out["loss"].item() == pytest.approx(ref_nll.item(), rel=1e-4, abs=1e-3)
    uncapped_nll = -log_n.sum(-1).mean().item()
    assert ref_nll.item() - uncapped_nll > 1.0  # the cap changes the value
    assert a.grad.abs() > 1.0
    assert model.decoder_out.bias.grad[1].item() == pytest.approx(a.grad.item(), rel=1e-3)


def test_the_cap_applies_to_the_per_step_mixture_over_q():
    """As in Trajectron++ the cap is on the log density of the per-step mixture
    ``sum_z q(z) N(y_k; mu_kz, P_kz)`` (not on each component). Latents with different means,
    q(z*) = 0.9, control noise at exp(-12): at even steps the future is on component z*'s mean
    (mixture log density 7.3 > 6: capped), at odd steps 3 cm off it (below the cap).
    Reference: torch.distributions' MixtureSameFamily on the model's per-latent Gaussians."""
    model = _model(log_sigma_min=-12.0)
    with torch.no_grad():
        model.decoder_out.weight.mul_(0.1)
        model.decoder_out.bias[2:4] = -15.0  # clamped at log_sigma_min
    z_star = 7
    q_logits = torch.zeros(K)
    q_logits[z_star] = math.log(0.9 * (K - 1) / 0.1)  # q(z*) = 0.9
    _fix_latents(model, torch.zeros(K), q_logits)
    batch = make_synthetic_batch(5, num_neighbors=2, seed=3)
    with torch.no_grad():
        dist = model.future_distribution(batch)
    T = batch.horizon
    capped = torch.arange(T) % 2 == 0
    offset = torch.stack((torch.where(capped, 0.0, 0.03), torch.zeros(T)), -1)
    fut_xy = dist["mean"][:, z_star] + offset
    batch = dataclasses.replace(batch, fut=torch.cat((fut_xy, batch.fut[..., 2:]), -1))
    per_step = torch.stack([
        MixtureSameFamily(Categorical(logits=q_logits.expand(5, K)), MultivariateNormal(dist["mean"][:, :, t], dist["cov"][:, :, t])).log_prob(fut_xy[:, t])
        for t in range(T)], -1)  # [B, T]
    assert (per_step[:, capped] > 7.0).all() and (per_step[:, ~capped] < 5.0).all()
    # a per-component cap would give log(0.9 e^6 + ...) < 6 - 0.1 at the even steps
    ref_nll = -torch.minimum(per_step, torch.tensor(6.0)).sum(-1).mean()
    with torch.no_grad():
        out = model.loss(batch, LATE)
    assert out["nll"].item() == pytest.approx(ref_nll.item(), rel=1e-4, abs=1e-3)


# ------------------------------------------------------------------ mutual information
def _sharp_prior_model(batch, **kw) -> Trajectron:
    """p(z|x) sharp and different from agent to agent: with ``v_1 < ... < v_B`` one encoder
    feature of the agents of ``batch``, the MLP's hidden unit k is ``relu((x_j - m_k) / g)`` (m_k
    the midpoint of v_k and v_k+1, g the smallest gap), so the agents' hidden vectors are
    linearly independent, and the output layer maps agent i's to logits 6 at latent 3 i and 0
    elsewhere (p_i(3 i) = 0.94). Constant controls (0 rad/s, 0.4 m/s^2, std 0.08), q uniform,
    no KL weight."""
    model = _constant_control_model(0.4, -2.5, kl_weight_start=0.0, kl_weight_final=0.0, **kw)
    with torch.no_grad():
        x = model.encode(batch)
        j = int(x.var(0).argmax())
        v = x[:, j].sort().values
        mids, gap = (v[:-1] + v[1:]) / 2, (v[1:] - v[:-1]).min()
        first, last = model.p_z[0], model.p_z[-1]
        first.weight.zero_()
        first.bias.zero_()
        first.weight[: len(mids), j] = 1.0 / gap
        first.bias[: len(mids)] = -mids / gap
        hidden = torch.relu(first(x))  # [B, H]
        B = x.shape[0]
        target = torch.zeros(B, K)
        target[torch.arange(B), 3 * torch.arange(B)] = 6.0
        solved = torch.linalg.pinv(torch.cat((hidden, torch.ones(B, 1)), 1).double()) @ target.double()  # [H + 1, K]
        last.weight.copy_(solved[:-1].T)
        last.bias.copy_(solved[-1])
    return model


def test_mutual_information_term_enters_the_loss_with_mi_weight_and_its_gradient():
    """``I(x; z) = H(mean_b p_b) - mean_b H(p_b)`` of the per-agent priors p_b (entropies written
    out), a sizeable part of the loss here (futures on the mean trajectories, no KL weight).
    The loss falls by ``mi_weight * I`` against the same model with ``mi_weight = 0``, and the
    gradient with respect to p(z|x)'s parameters (which reach the loss only through ``I`` here)
    is ``-mi_weight`` times the gradient of that formula."""
    batch = _straight_batch()
    batch = dataclasses.replace(batch, fut=torch.cat((_mean_positions(batch, torch.tensor(0.4)), batch.fut[..., 2:]), -1))
    ref_model = _sharp_prior_model(batch)
    x = ref_model.encode(batch).detach()
    p = torch.softmax(ref_model.p_z(x), -1)  # [B, K]
    mean_p = p.mean(0)
    mi_ref = -torch.special.xlogy(mean_p, mean_p).sum() + torch.special.xlogy(p, p).sum(-1).mean()
    mi_ref.backward()
    ref_grads = {n: q.grad.clone() for n, q in ref_model.p_z.named_parameters()}
    assert mi_ref > 1.0  # the priors differ between the 4 agents (I <= log 4 = 1.39)
    assert torch.allclose(p.max(-1).values, torch.full((4,), 0.94), atol=0.01)

    without = _sharp_prior_model(batch, mi_weight=0.0)
    zero_out = without.loss(batch, LATE)
    zero_out["loss"].backward()
    assert all(q.grad is None or (q.grad == 0).all() for q in without.p_z.parameters())
    assert abs(mi_ref.item()) > 0.1 * abs(zero_out["loss"].item())  # a significant part of the loss
    for weight in (1.0, 2.5):
        model = _sharp_prior_model(batch, mi_weight=weight)
        out = model.loss(batch, LATE)
        out["loss"].backward()
        torch.testing.assert_close(out["mi"], mi_ref.detach(), rtol=1e-4, atol=1e-5)
        assert (zero_out["loss"] - out["loss"]).item() == pytest.approx(weight * mi_ref.item(), rel=1e-4, abs=1e-5)
        for n, q in model.p_z.named_parameters():
            torch.testing.assert_close(q.grad, -weight * ref_grads[n], rtol=1e-3, atol=1e-5, msg=n)


# ------------------------------------------------------------------ the reported schedule values
@pytest.mark.parametrize("step", [0, 300, 460, 2_000])
def test_loss_reports_the_annealed_kl_weight_and_logit_clip_of_its_step(step):
    """``loss(batch, step)`` returns ``kl_weight = 100 / (1 + exp(-(step - 400) / 100))`` and
    ``logit_clip = 0.05 + 4.95 / (1 + exp(-(step - 300) / 60))`` (the Trajectron++ schedules,
    written out here) under those keys, and leaves the clip in the model's buffer."""
    model = _model()
    out = model.loss(make_synthetic_batch(3, num_neighbors=1, seed=4), step)
    kl_weight = 100.0 / (1.0 + math.exp(-(step - 400) / 100))
    clip = 0.05 + 4.95 / (1.0 + math.exp(-(step - 300) / 60))
    assert out["kl_weight"].item() == pytest.approx(kl_weight, rel=1e-6)
    assert out["logit_clip"].item() == pytest.approx(clip, rel=1e-6)
    assert model.logit_clip.item() == pytest.approx(clip, rel=1e-6)


# ------------------------------------------------------------------ batch shapes and devices
def test_loss_of_an_episode_shaped_batch_equals_that_of_its_flattening():
    """A batch with ``batch_shape [2, 3]`` (inside an episode batch) gives the same loss terms
    as the same 6 samples as a flat batch."""
    model = _model()
    flat = make_synthetic_batch(6, num_neighbors=2, seed=5)
    with torch.no_grad():
        ref = model.loss(flat, 500)
        out = model.loss(flat.reshape(2, 3), 500)
    assert ref.keys() == out.keys()
    for key in ref:
        torch.testing.assert_close(out[key], ref[key], msg=key)


def test_loss_is_computed_on_the_device_of_its_inputs_not_the_default_device():
    """With torch's default device set to another device (``meta``, available everywhere; the
    same situation as ``torch.set_default_device("cuda")`` with a model on the CPU) the loss is
    still computed on the batch's device, with the same values and gradients."""
    model = _model()
    batch = make_synthetic_batch(4, num_neighbors=2, seed=6)
    batch.fut_mask[1, 5:] = False  # unobserved steps: the masked paths of q(z|x,y) and the NLL
    batch.fut_mask[2, :2] = False
    ref, g_ref = _grads(model, batch, 350)
    with torch.device("meta"):
        out, g_out = _grads(model, batch, 350)
    for key in ref:
        assert out[key].device == torch.device("cpu")
        torch.testing.assert_close(out[key], ref[key], msg=key)
    for name in g_ref:
        torch.testing.assert_close(g_out[name], g_ref[name], msg=name)


# ------------------------------------------------------------------ agents without an observed future
def test_nll_is_the_mean_over_agents_with_an_observed_future():
    """An agent whose future is not observed at all (NaN, mask False) is left out of the NLL
    mean (not counted as a zero, no NaN): with agents a, b observed and u not, NLL(a, u) +
    NLL(u, b) = 2 NLL(a, b) (each of the left pairs has one agent to average over); a batch of
    unobserved agents only has NLL 0 and a finite loss."""
    model = _model()
    full = make_synthetic_batch(3, num_neighbors=2, seed=7)
    fut, mask = full.fut.clone(), full.fut_mask.clone()
    fut[2] = float("nan")
    mask[2] = False
    full = dataclasses.replace(full, fut=fut, fut_mask=mask)
    a, b, u = 0, 1, 2
    with torch.no_grad():
        nll = {pair: model.loss(full.index(torch.tensor(pair)), LATE)["nll"] for pair in [(a, b), (a, u), (u, b)]}
        only_u = model.loss(full.index(torch.tensor([u, u])), LATE)
    assert torch.isfinite(nll[(a, u)]) and torch.isfinite(nll[(u, b)])
    assert abs(nll[(a, u)] - nll[(u, b)]) > 0.1  # the two observed agents differ
    torch.testing.assert_close(nll[(a, u)] + nll[(u, b)], 2 * nll[(a, b)], rtol=1e-5, atol=1e-4)
    assert only_u["nll"].item() == 0.0 and torch.isfinite(only_u["loss"])


# ------------------------------------------------------------------ latent logits
def test_training_logits_are_centred_per_row_then_clipped_at_logit_clip():
    """In training mode each row of latent logits is made mean-zero (its own mean, not the
    batch's) and then clipped to ``[-logit_clip, logit_clip]``; hand-computed rows at clip 2.5:
    ``[7, 1, -1, -3]`` (mean 1) -> ``[2.5, 0, -2, -2.5]`` and ``[10, 10, 10, 14]`` (mean 11) ->
    ``[-1, -1, -1, 2.5]``. In evaluation mode the rows are centred only."""
    model = _model()
    model.logit_clip.fill_(2.5)
    logits = torch.tensor([[7.0, 1.0, -1.0, -3.0], [10.0, 10.0, 10.0, 14.0]])
    model.train()
    torch.testing.assert_close(model._clip_logits(logits), torch.tensor([[2.5, 0.0, -2.0, -2.5], [-1.0, -1.0, -1.0, 2.5]]))
    model.eval()
    torch.testing.assert_close(model._clip_logits(logits), torch.tensor([[6.0, 0.0, -2.0, -4.0], [-1.0, -1.0, -1.0, 3.0]]))


def test_training_prior_is_the_softmax_of_the_clipped_centred_logits():
    """p(z|x) in training mode with the prior's logits fixed to ``[8, 4, 0, 0, ...]`` (mean
    12 / 25) and clip 1: the centred logits are ``8 - 0.48, 4 - 0.48, -0.48, ...``, clipped to
    ``[1, 1, -0.48, ...]``; the prior is that Categorical (torch.distributions)."""
    model = _model()
    p_logits = torch.zeros(K)
    p_logits[:2] = torch.tensor([8.0, 4.0])
    _fix_latents(model, p_logits, torch.zeros(K))
    model.train()
    model.logit_clip.fill_(1.0)
    clipped = torch.full((K,), -0.48)
    clipped[:2] = 1.0
    x = torch.randn(3, model.x_dim, generator=torch.Generator().manual_seed(8))
    expected = Categorical(logits=clipped).logits.expand(3, K)
    torch.testing.assert_close(model.p_z_log_probs(x), expected)


@pytest.mark.parametrize("training", [False, True])
def test_prior_treats_leading_dims_as_batch_dims(training):
    """``p_z_log_probs`` of an ``x [2, 3, x_dim]`` is that of its 6 rows, each normalised over
    the latent axis, with the logits centred and (in training mode) clipped per row; the logits
    are scaled up so that the clip acts."""
    model = _model()
    with torch.no_grad():
        model.p_z[-1].weight.mul_(40.0)
    model.train(training)
    model.logit_clip.fill_(0.7)
    x = torch.randn(2, 3, model.x_dim, generator=torch.Generator().manual_seed(9))
    with torch.no_grad():
        out = model.p_z_log_probs(x)
        rows = model.p_z_log_probs(x.reshape(6, -1)).reshape(2, 3, K)
        logits = model.p_z(x)
    assert (logits - logits.mean(-1, keepdim=True)).abs().max() > 2.0  # the clip at 0.7 acts in training
    torch.testing.assert_close(out.exp().sum(-1), torch.ones(2, 3))
    torch.testing.assert_close(out, rows)
    with torch.no_grad():
        torch.testing.assert_close(model._clip_logits(logits), model._clip_logits(logits.reshape(6, K)).reshape(2, 3, K))


# ------------------------------------------------------------------ q(z|x, y)
def test_posterior_fills_unobserved_future_steps_with_the_last_observed_position():
    """``q(z|x, y)`` of a partially observed future equals ``q`` of the fully observed future
    filled by hand: an unobserved step takes the agent's last observed position before it, or
    (0, 0) before the first observed one; what the unobserved steps hold does not matter. The
    agents have different masks (the filling is per agent, along time)."""
    model = _model()
    with torch.no_grad():
        model.q_z.weight.mul_(10.0)
    B, T = 4, 8
    g = torch.Generator().manual_seed(10)
    future = 30.0 * torch.rand(B, T, 2, generator=g)
    mask = torch.ones(B, T, dtype=torch.bool)
    mask[1, [3, 4, 5, 7]] = False  # gaps after observed steps
    mask[2, [0, 1, 5, 6, 7]] = False  # unobserved first steps, then a tail
    mask[3] = False  # nothing observed
    garbage = torch.where(mask[..., None], future, torch.full_like(future, 500.0))
    filled = future.clone()
    for i in range(B):
        last = torch.zeros(2)
        for t in range(T):
            if mask[i, t]:
                last = future[i, t]
            filled[i, t] = last
    x = torch.randn(B, model.x_dim, generator=g)
    with torch.no_grad():
        out = model.q_z_log_probs(x, garbage, mask)
        ref = model.q_z_log_probs(x, filled, torch.ones(B, T, dtype=torch.bool))
        unfilled = model.q_z_log_probs(x, garbage, torch.ones(B, T, dtype=torch.bool))
    torch.testing.assert_close(out, ref)
    assert (out - unfilled)[1:].abs().amax(-1).min() > 1e-3  # each partly observed agent's filling matters


def _lstm_final_state(seq: torch.Tensor, w_ih, w_hh, b_ih, b_hh) -> tuple[torch.Tensor, torch.Tensor]:
    """Final ``(h, c)`` of one LSTM direction over ``seq [B, T, D]`` (gates i, f, g, o as in
    the PyTorch documentation), written out step by step."""
    B, H = seq.shape[0], w_hh.shape[1]
    h, c = torch.zeros(B, H), torch.zeros(B, H)
    for t in range(seq.shape[1]):
        i, f, g, o = (seq[:, t] @ w_ih.T + b_ih + h @ w_hh.T + b_hh).chunk(4, -1)
        c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
        h = torch.sigmoid(o) * torch.tanh(c)
    return h, c


def test_posterior_reads_all_four_final_states_of_the_bidirectional_future_encoder():
    """``q(z|x, y) = softmax(W [x, h_fwd, h_bwd, c_fwd, c_bwd] + b)`` (in evaluation mode) with
    the final hidden and cell states of the forward and the backward LSTM over the future
    positions divided by ``fut_scale`` (20 m); the LSTMs are run here step by step with the
    weights of ``fut_lstm`` (the backward one over the reversed sequence)."""
    model = _model()
    with torch.no_grad():
        model.q_z.weight.mul_(10.0)
    B, T = 3, 6
    g = torch.Generator().manual_seed(11)
    future = 40.0 * torch.rand(B, T, 2, generator=g) - 10.0
    x = torch.randn(B, model.x_dim, generator=g)
    lstm = model.fut_lstm
    with torch.no_grad():
        seq = future / 20.0
        h_f, c_f = _lstm_final_state(seq, lstm.weight_ih_l0, lstm.weight_hh_l0, lstm.bias_ih_l0, lstm.bias_hh_l0)
        h_b, c_b = _lstm_final_state(seq.flip(1), lstm.weight_ih_l0_reverse, lstm.weight_hh_l0_reverse,
                                     lstm.bias_ih_l0_reverse, lstm.bias_hh_l0_reverse)
        logits = torch.cat((x, h_f, h_b, c_f, c_b), -1) @ model.q_z.weight.T + model.q_z.bias
        expected = Categorical(logits=logits).logits
        out = model.q_z_log_probs(x, future, torch.ones(B, T, dtype=torch.bool))
    assert (h_f - h_b).abs().max() > 0.05 and (c_f - c_b).abs().max() > 0.05
    torch.testing.assert_close(out, expected, rtol=1e-5, atol=1e-5)
