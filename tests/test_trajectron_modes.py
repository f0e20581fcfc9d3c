"""Sampling modes (z_sample / full_dist), decoder feedback (mean / sample) and the packed
neighbour encoder of models/trajectron.py, each against its definition or a reference loop."""
import dataclasses
import math

import pytest
import torch

from models.dynamics import scale_tril_2d, unicycle_position_gaussian
from models.trajectron import DecoderConfig, Trajectron, _compact, _read_last
from mpf_train.data.synthetic import make_synthetic_batch

SMALL = dict(hist_hidden=16, neigh_hidden=16, attn_dim=16, lane_hidden=16, p_hidden=16, fut_hidden=16, dec_hidden=32)


def small_model(seed=0, **kw) -> Trajectron:
    torch.manual_seed(seed)
    return Trajectron.from_flat(**{**SMALL, **kw}).eval()


def sharpen_prior(model: Trajectron, scale: float = 0.25) -> None:
    K = model.num_latents
    with torch.no_grad():
        model.p_z[-1].bias.copy_((torch.randperm(K, generator=torch.Generator().manual_seed(0)) - (K - 1) / 2) * scale)


def reference_decoder(m: Trajectron, x, z, control0, T, eps=None, groups=None, component=None):
    """nn.GRUCell loop fed [one-hot z, x, previous control]; the fed control is the mean
    (eps None), the stream's own draw mu + L eps, or (groups of ``C`` streams) the draw of the
    stream ``component[:, g, t]`` of each group. Returns ``mu, log_sigma, rho`` of every stream."""
    B, Z = z.shape
    K, D = m.num_latents, m.x_dim
    onehot = torch.nn.functional.one_hot(z, K).float()
    ctx = torch.cat((onehot, x[:, None].expand(B, Z, D)), -1).reshape(B * Z, K + D)
    h = m.decoder_init(ctx)
    action = control0[:, None].expand(B, Z, 2).reshape(B * Z, 2)
    mus, lss, rhos = [], [], []
    for t in range(T):
        h = m.decoder_cell(torch.cat((ctx, action), -1), h)
        out = m.decoder_out(h)
        mu, ls, rho = out[:, :2], out[:, 2:4].clamp(*m.log_sigma_range), 0.999 * torch.tanh(out[:, 4])
        mus.append(mu), lss.append(ls), rhos.append(rho)
        if eps is None:
            action = mu
        else:
            L = scale_tril_2d(ls, rho)  # [B*Z, 2, 2]
            if groups is None:
                action = mu + (L @ eps[:, :, t].reshape(B * Z, 2, 1)).squeeze(-1)
            else:
                G, C = groups, Z // groups
                own = (mu + (L @ eps[:, :, t, None].expand(B, G, C, 2).reshape(B * Z, 2, 1)).squeeze(-1)).reshape(B, G, C, 2)
                chosen = own[torch.arange(B)[:, None], torch.arange(G)[None], component[:, :, t]]  # [B, G, 2]
                action = chosen[:, :, None].expand(B, G, C, 2).reshape(B * Z, 2)
    return torch.stack(mus, 1).reshape(B, Z, T, 2), torch.stack(lss, 1).reshape(B, Z, T, 2), torch.stack(rhos, 1).reshape(B, Z, T)


# ---------------------------------------------------------------- sampling modes
def test_full_is_rejected_naming_both_replacements():
    m = small_model()
    batch = make_synthetic_batch(2)
    with pytest.raises(ValueError, match="z_sample.*full_dist"):
        m.sample(batch, 4, mode="full")


def test_full_dist_redraws_the_component_at_every_step_with_the_prior_frequencies():
    """Under mean feedback with gmm_mode, each control of a full_dist sample is the mean control
    of one latent stream at that step; the latent index is i.i.d. p(z|x) over steps, so it
    changes between consecutive steps with probability 1 - sum_z p(z|x)^2."""
    m = small_model()
    sharpen_prior(m)
    batch = make_synthetic_batch(2, horizon=6)
    n, T = 3000, 6
    with torch.no_grad():
        out = m.sample_controls(batch, n, mode="full_dist", gmm_mode=True, generator=torch.Generator().manual_seed(0))
        x = m.encode(batch)
        _, control0 = m.initial_state(batch)
        mu, _, _ = reference_decoder(m, x, torch.arange(25).expand(2, 25), control0, T)
        p = m.p_z_log_probs(x).exp()
    z = out["latents"]
    assert z.shape == (2, n, T)
    expected = mu[torch.arange(2)[:, None, None], z, torch.arange(T)]  # [B, n, T, 2]
    torch.testing.assert_close(out["controls"], expected, rtol=1e-5, atol=1e-5)
    freq = torch.nn.functional.one_hot(z, 25).float().mean((1, 2))  # [B, K]
    se = (p * (1 - p) / (n * T)).sqrt()
    assert ((freq - p).abs() < 5 * se + 1e-3).all()
    change = (z[:, :, 1:] != z[:, :, :-1]).float().mean((1, 2))
    q = 1 - (p * p).sum(-1)
    assert q.min() > 0.5  # a non-trivial prior and a test that can tell "never changes" apart
    assert ((change - q).abs() < 5 * (q * (1 - q) / (n * (T - 1))).sqrt()).all()
    # consecutive indices independent: the pair (z_t, z_t+1) agrees as often as two prior draws
    same = (z[:, :, 1:] == z[:, :, :-1]).float().mean((1, 2))
    torch.testing.assert_close(same, (p * p).sum(-1), atol=0.02, rtol=0)


def test_z_sample_keeps_one_latent_per_trajectory():
    m = small_model()
    sharpen_prior(m)
    batch = make_synthetic_batch(2, horizon=6)
    n = 3000
    with torch.no_grad():
        out = m.sample_controls(batch, n, mode="z_sample", gmm_mode=True, generator=torch.Generator().manual_seed(1))
        x = m.encode(batch)
        _, control0 = m.initial_state(batch)
        mu, _, _ = reference_decoder(m, x, torch.arange(25).expand(2, 25), control0, 6)
        p = m.p_z_log_probs(x).exp()
    z = out["latents"]
    assert (z == z[:, :, :1]).all()
    torch.testing.assert_close(out["controls"], mu[torch.arange(2)[:, None], z[:, :, 0]], rtol=1e-5, atol=1e-5)
    freq = torch.nn.functional.one_hot(z[:, :, 0], 25).float().mean(1)
    assert ((freq - p).abs() < 5 * (p * (1 - p) / n).sqrt() + 1e-3).all()


def test_z_sample_decodes_each_distinct_agent_latent_pair_once_with_each_samples_own_stream():
    """Under feedback="mean" z_sample decodes every distinct (agent, latent) pair once and hands
    each sample its pair's stream (N < K with repeated latents, agents with different x):
    controls and latents equal a GRUCell loop over every sample's own stream, and the decoder
    ran on the distinct pairs only."""
    m = small_model()
    sharpen_prior(m, 0.4)
    batch = make_synthetic_batch(4, horizon=5)
    B, N, T = 4, 12, 5
    rows = []
    m.decoder_out.register_forward_hook(lambda mod, inp, out: rows.append(out.shape[0]))
    with torch.no_grad():
        out = m.sample_controls(batch, N, mode="z_sample", generator=torch.Generator().manual_seed(4))
        decoded = list(rows)
        g = torch.Generator().manual_seed(4)  # sample_controls' order: z, then the control noise
        x = m.encode(batch)
        z = torch.multinomial(m.p_z_log_probs(x).exp(), N, replacement=True, generator=g)
        eps = torch.randn(B, N, T, 2, generator=g)
        _, control0 = m.initial_state(batch)
        mu, ls, rho = reference_decoder(m, x, z, control0, T)
    distinct = sum(len(set(r.tolist())) for r in z)
    assert distinct < B * N  # the case has repeats
    assert decoded == [distinct] * T
    assert torch.equal(out["latents"], z[..., None].expand(B, N, T))
    torch.testing.assert_close(out["controls"], mu + (scale_tril_2d(ls, rho) @ eps[..., None]).squeeze(-1), rtol=1e-5, atol=1e-5)


def test_full_dist_first_step_marginal_is_the_mixture_first_step():
    """The first-step position of a full_dist sample is a draw of the model's first-step
    mixture; from the second step on its spread differs from the trajectory mixture's."""
    m = small_model()
    sharpen_prior(m, 0.15)
    with torch.no_grad():
        m.decoder_out.weight[2:4].zero_()  # control noise: heading rate 0.05 rad/s (near linear), acceleration 0.6 m/s^2
        m.decoder_out.bias[2:4].copy_(torch.tensor([-3.0, -0.5]))
    batch = make_synthetic_batch(2, horizon=8)
    n = 40000
    with torch.no_grad():
        pred = m.sample(batch, n, mode="full_dist", generator=torch.Generator().manual_seed(2))
        mix = m.density(batch, horizon=1)
    w = mix.log_weights.exp()  # [B, K]
    mean = (w[..., None] * mix.means[:, :, 0]).sum(1)
    d = mix.means[:, :, 0] - mean[:, None]
    cov = (w[..., None, None] * (mix.covs[:, :, 0] + d[..., :, None] * d[..., None, :])).sum(1)
    first = pred.positions[:, :, 0]
    emp_mean = first.mean(1)
    e = first - emp_mean[:, None]
    emp_cov = torch.einsum("bni,bnj->bij", e, e) / n
    torch.testing.assert_close(emp_mean, mean, atol=4 * cov.diagonal(dim1=-2, dim2=-1).sqrt().max().item() / math.sqrt(n) + 1e-4, rtol=0)
    torch.testing.assert_close(emp_cov, cov, rtol=0.05, atol=1e-4)


# ---------------------------------------------------------------- decoder feedback
def test_decode_with_noise_feeds_back_the_drawn_controls_as_a_grucell_loop():
    torch.manual_seed(0)
    m = Trajectron().eval()
    B, Z, T = 3, 4, 6
    x = torch.randn(B, m.x_dim)
    z = torch.randint(0, m.num_latents, (B, Z))
    control0 = torch.randn(B, 2)
    eps = torch.randn(B, Z, T, 2)
    with torch.no_grad():
        got = m.decode(x, z, control0, T, noise=eps)
        ref = reference_decoder(m, x, z, control0, T, eps=eps)
        mean_fed = m.decode(x, z, control0, T)
    for a, b in zip(got, ref):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
    assert not torch.allclose(got[0][:, :, 1:], mean_fed[0][:, :, 1:], atol=1e-3)  # the feedback matters
    # grouped feedback (full_dist under feedback="sample"): 2 groups of 2 streams
    comp = torch.randint(0, 2, (B, 2, T))
    with torch.no_grad():
        got = m.decode(x, z, control0, T, noise=eps[:, :2], component=comp)
        ref = reference_decoder(m, x, z, control0, T, eps=eps[:, :2], groups=2, component=comp)
    for a, b in zip(got, ref):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="noise"):
        m.decode(x, z, control0, T, noise=eps[:, :3])


def test_feedback_sample_draws_are_the_fed_back_controls_and_density_is_their_conditional():
    """Under feedback="sample": z_sample's controls are the draws its stream was fed back (a
    GRUCell loop reproduces them from the same random numbers), and log_prob is the mixture of
    the linearised Gaussians of one fed-back draw per latent (reproducible with a generator)."""
    m = small_model(feedback="sample")
    sharpen_prior(m)
    batch = make_synthetic_batch(3, horizon=5)
    B, N, T, K = 3, 7, 5, m.num_latents
    with torch.no_grad():
        out = m.sample_controls(batch, N, mode="z_sample", generator=torch.Generator().manual_seed(5))
        g = torch.Generator().manual_seed(5)  # the same draws, in sample_controls' order: z, then the control noise
        x = m.encode(batch)
        z = torch.multinomial(m.p_z_log_probs(x).exp(), N, replacement=True, generator=g)
        eps = torch.randn(B, N, T, 2, generator=g)
        state0, control0 = m.initial_state(batch)
        mu, ls, rho = reference_decoder(m, x, z, control0, T, eps=eps)
        L = scale_tril_2d(ls, rho)
        torch.testing.assert_close(out["controls"], mu + (L @ eps[..., None]).squeeze(-1), rtol=1e-5, atol=1e-5)

        lp = m.log_prob(batch, batch.fut, generator=torch.Generator().manual_seed(9))
        torch.testing.assert_close(lp, m.log_prob(batch, batch.fut, generator=torch.Generator().manual_seed(9)), rtol=0, atol=0)
        eps_k = torch.randn(B, K, T, 2, generator=torch.Generator().manual_seed(9))
        mu_k, ls_k, rho_k = reference_decoder(m, x, torch.arange(K).expand(B, K), control0, T, eps=eps_k)
        from tests.test_joint_likelihood import joint_reference

        mean, joint = joint_reference(state0[:, None], mu_k, scale_tril_2d(ls_k, rho_k), batch.dt, m.pos_std_floor)
        comp = torch.distributions.MultivariateNormal(mean.flatten(-2), covariance_matrix=joint)  # each latent's joint Gaussian
        ref = torch.logsumexp(m.p_z_log_probs(x).double() + comp.log_prob(batch.fut[:, None, :, :2].double().flatten(-2)), -1)
    torch.testing.assert_close(lp.double(), ref, rtol=1e-4, atol=2e-3)


def test_feedback_sample_full_dist_feeds_each_stream_its_own_draws_as_trajectron_pp():
    """Trajectron++'s p_y_xz: each of a sample's K streams is fed its own draw of its own
    Gaussian (a_t = gmm.rsample() per stream), and the sample's control at each step is a
    separate draw of the per-step mixture over the streams (a_dist.rsample()): reproduced with a
    GRUCell loop per stream from the same random numbers."""
    m = small_model(feedback="sample")
    batch = make_synthetic_batch(2, horizon=4)
    B, N, T, K = 2, 3, 4, m.num_latents
    with torch.no_grad():
        out = m.sample_controls(batch, N, mode="full_dist", generator=torch.Generator().manual_seed(3))
        g = torch.Generator().manual_seed(3)
        x = m.encode(batch)
        comp = torch.multinomial(m.p_z_log_probs(x).exp(), N * T, replacement=True, generator=g).reshape(B, N, T)
        eps = torch.randn(B, N, T, 2, generator=g)  # the sample's mixture draw
        stream_eps = torch.randn(B, N * K, T, 2, generator=g)  # what each stream is fed
        _, control0 = m.initial_state(batch)
        mu, ls, rho = reference_decoder(m, x, torch.arange(K).repeat(N).expand(B, N * K), control0, T, eps=stream_eps)
        L = scale_tril_2d(ls, rho).reshape(B, N, K, T, 2, 2)
        drawn = mu.reshape(B, N, K, T, 2) + (L @ eps[:, :, None, :, :, None]).squeeze(-1)
        expected = drawn[torch.arange(B)[:, None, None], torch.arange(N)[None, :, None], comp, torch.arange(T)]
        fed = mu.reshape(B, N, K, T, 2) + (L @ stream_eps.reshape(B, N, K, T, 2)[..., None]).squeeze(-1)
        assert not torch.allclose(fed[:, :, 0], fed[:, :, 1])  # the streams are fed different draws
    assert torch.equal(out["latents"], comp)
    torch.testing.assert_close(out["controls"], expected, rtol=1e-5, atol=1e-5)


def test_feedback_is_validated_and_gmm_mode_feeds_the_means():
    with pytest.raises(ValueError, match="feedback"):
        Trajectron(decoder=DecoderConfig(feedback="teacher"))
    a, b = small_model(feedback="mean"), small_model(feedback="sample")
    batch = make_synthetic_batch(3)
    with torch.no_grad():
        pa = a.sample(batch, 5, mode="most_likely", gmm_mode=True)
        pb = b.sample(batch, 5, mode="most_likely", gmm_mode=True)
    torch.testing.assert_close(pa.positions, pb.positions)
    assert a.state_dict().keys() == b.state_dict().keys()  # no new buffer: old checkpoints load strictly


# ---------------------------------------------------------------- packed neighbour encoder
def unpacked_encode(m: Trajectron, batch):
    """The encoder with the neighbour LSTM run over every slot (the former path)."""
    B, S = batch.hist_mask.shape
    hist = m._normalise(batch.hist, batch.hist_mask)
    seq, count = _compact(hist, batch.hist_mask)
    h_hist = _read_last(m.hist_lstm(seq)[0], count)
    h_hist = torch.nn.functional.dropout(h_hist, m.hist_dropout.p, training=m.training and m.augment)
    M = batch.neigh_mask.shape[1]
    neigh = m._normalise(batch.neigh_hist, batch.neigh_hist_mask)
    joint = torch.cat((hist[:, None].expand(-1, M, -1, -1), neigh), -1).reshape(B * M, S, 16)
    seq, count = _compact(joint, batch.neigh_hist_mask.reshape(B * M, S))
    h_neigh = _read_last(m.neigh_lstm(seq)[0], count).reshape(B, M, -1)
    present = batch.neigh_mask & (count.reshape(B, M) > 0)
    h_neigh = m.neigh_attention(h_hist, h_neigh, present)
    x = m._encode(batch)
    return torch.cat((h_hist, h_neigh, x[:, h_hist.shape[1] + h_neigh.shape[1]:]), -1)


def _sparse_batch(seed=0):
    batch = make_synthetic_batch(12, num_neighbors=16, seed=seed)
    g = torch.Generator().manual_seed(seed)
    neigh_mask = torch.rand(batch.neigh_mask.shape, generator=g) < 0.4
    neigh_mask[0] = False  # an agent with no neighbour at all
    hist_mask = batch.neigh_hist_mask & neigh_mask[..., None]
    hist_mask[1, :, :2] = False  # partially observed neighbours
    return dataclasses.replace(batch, neigh_mask=neigh_mask, neigh_hist_mask=hist_mask)


def test_packed_neighbour_encoder_equals_the_unpacked_path():
    m = Trajectron().eval()
    batch = _sparse_batch()
    with torch.no_grad():
        torch.testing.assert_close(m.encode(batch), unpacked_encode(m, batch), rtol=0, atol=1e-6)
    m.train()  # the same noise and dropout draws as the unpacked path (the lane part draws none)
    torch.manual_seed(4)
    packed = m.encode(batch)
    torch.manual_seed(4)
    ref = unpacked_encode(m, batch)
    n = m.hist_lstm.hidden_size + m.neigh_attention.embed_dim
    torch.testing.assert_close(packed[:, :n], ref[:, :n], rtol=0, atol=1e-6)


def test_padding_slots_never_reach_the_output():
    """Empty slots (neigh_mask False) hold garbage, even with their step mask set: the output is
    unchanged (the unpacked path ran the LSTM on them, and NaN leaked through the attention)."""
    m = Trajectron().eval()
    batch = _sparse_batch(1)
    garbage = dataclasses.replace(batch, neigh_hist=batch.neigh_hist.clone(), neigh_hist_mask=batch.neigh_hist_mask.clone())
    empty = ~batch.neigh_mask
    garbage.neigh_hist[empty] = float("nan")
    garbage.neigh_hist_mask[empty] = True
    with torch.no_grad():
        ref = m.encode(batch)
        got = m.encode(garbage)
    assert torch.isfinite(got).all()
    torch.testing.assert_close(got, ref, rtol=0, atol=0)
