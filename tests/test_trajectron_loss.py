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
    return Trajectron(**{**SMALL, **kw}).eval()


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
