import dataclasses
import math

import pytest
import torch
from torch.distributions import Categorical, MixtureSameFamily, MultivariateNormal

from models.trajectron import SAMPLE_MODES, Trajectron, gaussian2d_log_prob
from mpf_train.data.synthetic import make_synthetic_batch


SMALL = dict(hist_hidden=16, neigh_hidden=16, attn_dim=16, lane_hidden=16, p_hidden=16, fut_hidden=16, dec_hidden=32)


def small_model(seed=0, **kw) -> Trajectron:
    torch.manual_seed(seed)
    return Trajectron.from_flat(**{**SMALL, **kw}).eval()


def sharpen_prior(model: Trajectron, scale: float = 0.3) -> None:
    """Make p(z|x) clearly non-uniform with distinct, unclipped logits (random init gives
    nearly uniform ones)."""
    K = model.num_latents
    with torch.no_grad():
        model.p_z[-1].bias.copy_((torch.randperm(K, generator=torch.Generator().manual_seed(0)) - (K - 1) / 2) * scale)
        model.logit_clip.fill_(5.0)


def hand_built_model(mu, log_sigma, rho, pos_std_floor=0.01) -> Trajectron:
    """Every latent and step emits the same control Gaussian; p(z|x) uniform."""
    model = small_model(pos_std_floor=pos_std_floor)
    with torch.no_grad():
        model.decoder_out.weight.zero_()
        model.decoder_out.bias.copy_(torch.tensor([mu[0], mu[1], log_sigma[0], log_sigma[1], math.atanh(rho / 0.999)]))
        model.p_z[-1].weight.zero_()
        model.p_z[-1].bias.zero_()
    return model


def test_default_sizes_match_trajectron_plus_plus():
    m = Trajectron()
    assert m.x_dim == 96 and m.num_latents == 25
    assert m.hist_lstm.input_size == 8 and m.hist_lstm.hidden_size == 32
    assert m.neigh_lstm.input_size == 16 and m.neigh_lstm.hidden_size == 32
    assert m.decoder_cell.input_size == 25 + 96 + 2 and m.decoder_cell.hidden_size == 128
    assert m.q_z.in_features == 96 + 128 and m.fut_lstm.bidirectional
    assert [l.out_features for l in m.p_z if isinstance(l, torch.nn.Linear)] == [32, 25]


@pytest.mark.parametrize("mode", SAMPLE_MODES)
@pytest.mark.parametrize("gmm_mode", [False, True])
def test_sample_shapes_every_mode(mode, gmm_mode):
    batch = make_synthetic_batch(3, horizon=6)
    m = small_model()
    n = 25 if mode == "per_z" else 7
    with torch.no_grad():
        pred = m.sample(batch, n, mode=mode, gmm_mode=gmm_mode)
    assert pred.positions.shape == (3, n, 6, 2) and pred.headings.shape == (3, n, 6)
    assert torch.isfinite(pred.positions).all() and (pred.headings.abs() <= math.pi).all()
    assert (pred.log_weights is not None) == (mode == "per_z")


def test_sample_supports_episode_batch_shape_and_rejects_unknown_mode():
    batch = make_synthetic_batch(6).reshape(2, 3)
    m = small_model()
    with torch.no_grad():
        pred = m.sample(batch, 4)
        assert pred.positions.shape == (2, 3, 4, 8, 2)
        assert m.log_prob(batch, batch.fut).shape == (2, 3)
    with pytest.raises(ValueError):
        m.sample(batch, 4, mode="best")
    with pytest.raises(ValueError):
        m.sample(batch.flatten(), 26, mode="per_z")


def _x(model, batch):
    with torch.no_grad():
        return model.encode(batch)


def test_masked_neighbours_and_lanes_are_ignored_and_empty_sets_work():
    m = small_model()
    batch = make_synthetic_batch(4, num_neighbors=3, num_lanes=4)
    masked = dataclasses.replace(batch, neigh_mask=batch.neigh_mask.clone(), lane_mask=batch.lane_mask.clone())
    masked.neigh_mask[:, 1] = False
    masked.lane_mask[:, 2] = False
    garbage = dataclasses.replace(masked, neigh_hist=masked.neigh_hist.clone(), lanes=masked.lanes.clone())
    garbage.neigh_hist[:, 1] = float("nan")
    garbage.neigh_hist_mask = garbage.neigh_hist_mask.clone()
    garbage.neigh_hist_mask[:, 1] = False
    garbage.lanes[:, 2] = 1e4
    removed = dataclasses.replace(
        batch,
        neigh_hist=batch.neigh_hist[:, [0, 2]], neigh_hist_mask=batch.neigh_hist_mask[:, [0, 2]],
        neigh_mask=batch.neigh_mask[:, [0, 2]], neigh_extent=batch.neigh_extent[:, [0, 2]], neigh_type=batch.neigh_type[:, [0, 2]],
        lanes=batch.lanes[:, [0, 1, 3]], lane_mask=batch.lane_mask[:, [0, 1, 3]],
        lane_speed_limit=batch.lane_speed_limit[:, [0, 1, 3]], lane_width=batch.lane_width[:, [0, 1, 3]],
        lane_succ=batch.lane_succ[:, [0, 1, 3]],
    )
    x_masked, x_garbage, x_removed, x_full = (_x(m, b) for b in (masked, garbage, removed, batch))
    torch.testing.assert_close(x_masked, x_removed)
    torch.testing.assert_close(x_garbage, x_removed)
    assert not torch.allclose(x_full, x_removed)

    none = make_synthetic_batch(4, num_neighbors=0)
    none = dataclasses.replace(
        none, lanes=none.lanes[:, :0], lane_mask=none.lane_mask[:, :0], lane_speed_limit=none.lane_speed_limit[:, :0],
        lane_width=none.lane_width[:, :0], lane_succ=none.lane_succ[:, :0],
    )
    assert none.neigh_hist.shape[1] == 0 and none.lanes.shape[1] == 0
    x_none = _x(m, none)
    assert torch.isfinite(x_none).all()
    assert (x_none[:, 16:] == 0).all()  # neighbour and lane parts empty
    all_masked = dataclasses.replace(batch, neigh_mask=torch.zeros_like(batch.neigh_mask), lane_mask=torch.zeros_like(batch.lane_mask))
    torch.testing.assert_close(_x(m, all_masked), x_none)
    m.train()
    out = m.loss(none, 10)
    out["loss"].backward()
    assert all(torch.isfinite(p.grad).all() for p in m.parameters() if p.grad is not None)


def test_partially_observed_history_is_read_at_the_last_valid_step():
    m = small_model()
    long = make_synthetic_batch(4, num_hist=6, num_neighbors=2)
    short = dataclasses.replace(  # the same last 4 steps
        long, hist=long.hist[:, 2:], hist_mask=long.hist_mask[:, 2:],
        neigh_hist=long.neigh_hist[:, :, 2:], neigh_hist_mask=long.neigh_hist_mask[:, :, 2:],
    )
    partial = dataclasses.replace(long, hist=long.hist.clone(), hist_mask=long.hist_mask.clone(),
                                  neigh_hist=long.neigh_hist.clone(), neigh_hist_mask=long.neigh_hist_mask.clone())
    partial.hist[:, :2] = float("nan")
    partial.hist_mask[:, :2] = False
    partial.neigh_hist[:, :, :2] = float("nan")
    partial.neigh_hist_mask[:, :, :2] = False
    torch.testing.assert_close(_x(m, partial), _x(m, short))
    assert not torch.allclose(_x(m, long), _x(m, short))
    with torch.no_grad():
        assert torch.isfinite(m.sample(partial, 5).positions).all()


def test_gaussian_log_prob_matches_torch_distributions():
    g = torch.Generator().manual_seed(1)
    a = torch.randn(10, 2, 2, generator=g)
    cov = a @ a.transpose(-1, -2) + 0.1 * torch.eye(2)
    mean, value = torch.randn(10, 2, generator=g), torch.randn(10, 2, generator=g)
    torch.testing.assert_close(gaussian2d_log_prob(value, mean, cov), MultivariateNormal(mean, cov).log_prob(value))


def test_log_prob_on_hand_built_case():
    """Constant controls (0 rad/s, a) with std (s_w, s_a), correlation rho, and T = 1 step:
    mean = (v dt + a dt^2 / 2, 0), J = [[0, dt^2/2], [dt^2 (v/2 + a dt/3), 0]] (columns: rate, accel)."""
    a, s_w, s_a, rho, floor = 0.8, 0.2, 1.5, 0.4, 0.01
    m = hand_built_model((0.0, a), (math.log(s_w), math.log(s_a)), rho, pos_std_floor=floor)
    batch = make_synthetic_batch(3, curvature=0.0, speed=torch.tensor([4.0, 8.0, 10.0]), horizon=1)
    v, dt = batch.current_speed, batch.dt
    mean = torch.stack((v * dt + a * dt**2 / 2, torch.zeros(3)), -1)
    j_xa = dt**2 / 2 * torch.ones(3)  # d x / d accel
    j_yw = dt**2 * (v / 2 + a * dt / 3)  # d y / d heading rate: int_0^dt (v + a t) t dt
    cov = torch.stack(
        (torch.stack((j_xa**2 * s_a**2 + floor**2, rho * s_w * s_a * j_xa * j_yw), -1),
         torch.stack((rho * s_w * s_a * j_xa * j_yw, j_yw**2 * s_w**2 + floor**2), -1)), -2)
    future = torch.tensor([[[2.1, 0.05]], [[4.0, -0.1]], [[5.2, 0.3]]])
    expected = MultivariateNormal(mean, cov).log_prob(future[:, 0])
    with torch.no_grad():
        torch.testing.assert_close(m.log_prob(batch, future), expected, rtol=1e-4, atol=1e-4)


def test_log_prob_and_loss_against_torch_distributions_mixtures():
    m = small_model()
    sharpen_prior(m)
    batch = make_synthetic_batch(5, horizon=4)
    batch.fut_mask[0, 3] = False  # a partially observed future
    future = batch.fut + 0.3 * torch.randn(5, 4, 3)
    with torch.no_grad():
        from tests.test_joint_likelihood import model_joint_reference

        dist = m.future_distribution(batch)
        # log_prob: each latent's joint Gaussian over the steps (reference: the autograd Jacobian's)
        torch.testing.assert_close(m.log_prob(batch, future).double(), model_joint_reference(m, batch, future),
                                   rtol=1e-4, atol=2e-3)
        mask = torch.tensor([True, True, False, False]).expand(5, 4)
        torch.testing.assert_close(m.log_prob(batch, future, mask).double(), model_joint_reference(m, batch, future, [0, 1]),
                                   rtol=1e-4, atol=2e-3)

        fut_batch = dataclasses.replace(batch, fut=future)
        out = m.loss(fut_batch, 1000)
        log_q = m.q_z_log_probs(dist["x"], future[..., :2], batch.fut_mask)
        per_step = torch.stack(
            [MixtureSameFamily(Categorical(logits=log_q), MultivariateNormal(dist["mean"][:, :, t], dist["cov"][:, :, t])).log_prob(future[:, t, :2])
             for t in range(4)], -1).clamp(max=6.0)
        nll = -(per_step * batch.fut_mask).sum(-1).mean()
        torch.testing.assert_close(out["nll"], nll, rtol=1e-5, atol=1e-4)
        kl = (log_q.exp() * (log_q - dist["log_pz"])).sum(-1).mean()
        torch.testing.assert_close(out["kl_raw"], kl)
        torch.testing.assert_close(out["kl"], kl.clamp(min=0.07))  # floored at kl_min (where it acts: tests/test_trajectron_loss.py)
        p = dist["log_pz"].exp()
        mi = Categorical(probs=p.mean(0)).entropy() - Categorical(probs=p).entropy().mean()
        torch.testing.assert_close(out["mi"], mi, rtol=1e-4, atol=1e-4)
        torch.testing.assert_close(out["loss"], out["nll"] + out["kl_weight"] * out["kl"] - out["mi"])


def test_annealing_schedules():
    m = small_model()
    kl0, clip0 = m.annealed(0)
    assert kl0 == pytest.approx(100 / (1 + math.exp(4)))
    assert m.annealed(400)[0] == pytest.approx(50.0) and m.annealed(300)[1] == pytest.approx(2.525)
    assert m.annealed(10_000) == pytest.approx((100.0, 5.0))
    m.loss(make_synthetic_batch(2), 300)
    assert m.logit_clip.item() == pytest.approx(2.525)
    m.train()
    logits = m._clip_logits(torch.tensor([[10.0, 0.0, -10.0]]))
    assert logits.abs().max() == pytest.approx(2.525)
    m.eval()  # evaluation sees the unclipped distribution, as in Trajectron++
    assert m._clip_logits(torch.tensor([[10.0, 0.0, -10.0]])).abs().max() == pytest.approx(10.0)


def test_most_likely_gmm_is_deterministic_and_generator_reproducible():
    m = small_model()
    sharpen_prior(m)
    batch = make_synthetic_batch(4)
    with torch.no_grad():
        a = m.sample(batch, 6, mode="most_likely", gmm_mode=True)
        b = m.sample(batch, 6, mode="most_likely", gmm_mode=True)
        torch.testing.assert_close(a.positions, b.positions, rtol=0, atol=0)
        assert (a.positions == a.positions[:, :1]).all()
        ml = m.future_distribution(batch)
        z = ml["log_pz"].argmax(-1)
        torch.testing.assert_close(a.positions[:, 0], ml["mean"][torch.arange(4), z])

        s1 = m.sample(batch, 6, generator=torch.Generator().manual_seed(3))
        s2 = m.sample(batch, 6, mode="z_sample", generator=torch.Generator().manual_seed(3))
        s3 = m.sample(batch, 6, generator=torch.Generator().manual_seed(4))
        torch.testing.assert_close(s1.positions, s2.positions)
        assert not torch.allclose(s1.positions, s3.positions)
        noisy = m.sample(batch, 6, mode="most_likely")
        assert not torch.allclose(noisy.positions[:, 0], noisy.positions[:, 1])


def test_per_z_gives_every_latent_once_sorted_by_prior():
    m = small_model()
    sharpen_prior(m)
    batch = make_synthetic_batch(3)
    with torch.no_grad():
        pred = m.sample(batch, 25, mode="per_z", gmm_mode=True)
        dist = m.future_distribution(batch)
    order = dist["log_pz"].argsort(-1, descending=True)
    torch.testing.assert_close(pred.positions, dist["mean"][torch.arange(3)[:, None], order])
    flat = pred.positions.flatten(2)
    dists = torch.cdist(flat, flat, compute_mode="donot_use_mm_for_euclid_dist") + torch.eye(25) * 1e9
    assert dists.min() > 1e-4  # 25 distinct trajectories per agent
    torch.testing.assert_close(pred.log_weights, dist["log_pz"].sort(-1, descending=True).values)
    top5 = m.sample(batch, 5, mode="per_z", gmm_mode=True)
    torch.testing.assert_close(top5.log_weights.exp().sum(-1), torch.ones(3))
    torch.testing.assert_close(top5.positions, pred.positions[:, :5])


def test_full_mixture_latent_frequencies_follow_prior():
    m = small_model()
    sharpen_prior(m, scale=0.2)
    batch = make_synthetic_batch(2)
    n = 4000
    with torch.no_grad():
        pred = m.sample(batch, n, mode="z_sample", gmm_mode=True, generator=torch.Generator().manual_seed(0))
        dist = m.future_distribution(batch)
    d = torch.cdist(pred.positions.flatten(2), dist["mean"].flatten(2), compute_mode="donot_use_mm_for_euclid_dist")  # [B, n, K]
    assert d.min(-1).values.max() < 1e-4  # every sample is one component's mean
    freq = torch.nn.functional.one_hot(d.argmin(-1), 25).float().mean(1)
    p = dist["log_pz"].exp()
    assert p.max() > 0.1  # a non-trivial prior
    assert (freq - p).abs().max() < 4 * (p * (1 - p) / n).sqrt().max() + 1e-3


def test_samples_follow_the_linearised_position_distribution():
    """Heading-rate noise of 0.03 rad/s over 5 steps keeps the dynamics close to linear: the
    sample mean and covariance of 20,000 draws are within 5 standard errors (the standard
    deviation of each averaged quantity over sqrt(N)) of the linearised Gaussian at every step
    (measured: at most 2.7)."""
    m = hand_built_model((0.1, 0.5), (math.log(0.03), math.log(0.2)), -0.3)
    batch = make_synthetic_batch(2, horizon=5)
    with torch.no_grad():
        pred = m.sample(batch, 20000, mode="most_likely", generator=torch.Generator().manual_seed(0))
        dist = m.future_distribution(batch)
    mean, cov = dist["mean"][:, 0].double(), dist["cov"][:, 0].double()
    x = pred.positions.double()
    n = x.shape[1]
    emp_mean = x.mean(1)
    d = x - emp_mean[:, None]
    prod = d[..., :, None] * d[..., None, :]  # [B, N, T, 2, 2]
    z_mean = (emp_mean - mean) / (x.std(1) / math.sqrt(n))
    z_cov = (prod.mean(1) - cov) / (prod.std(1) / math.sqrt(n))
    assert z_mean.abs().max() < 5.0, z_mean.abs().amax((0, 2))
    assert z_cov.abs().max() < 5.0, z_cov.abs().amax((0, 2, 3))


def test_loss_falls_when_overfitting_a_few_samples():
    """200 Adam steps on 8 samples, the learning rate decayed to 0 (cosine): without the decay
    the last iterate lands on a loss spike or not depending on the processor's last bits."""
    torch.manual_seed(0)
    m = Trajectron.from_flat(**SMALL, hist_dropout=0.0)
    batch = make_synthetic_batch(8, num_neighbors=2, seed=1)
    opt = torch.optim.Adam(m.parameters(), lr=3e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, 200)
    m.eval()
    with torch.no_grad():
        before = m.loss(batch, 0)
        ade_before = (m.sample(batch, 1, mode="most_likely", gmm_mode=True).positions[:, 0] - batch.fut[..., :2]).norm(dim=-1).mean()
    m.train()
    for step in range(200):
        out = m.loss(batch, step)
        opt.zero_grad()
        out["loss"].backward()
        torch.nn.utils.clip_grad_value_(m.parameters(), 1.0)
        opt.step()
        sched.step()
    m.eval()
    with torch.no_grad():
        after = m.loss(batch, 0)
        ade_after = (m.sample(batch, 1, mode="most_likely", gmm_mode=True).positions[:, 0] - batch.fut[..., :2]).norm(dim=-1).mean()
    # measured under 6 emulated processors: loss 35.1 -> -31.6 .. -35.0, ADE 3.71 -> 0.08 .. 0.11 m
    assert after["loss"] < before["loss"] - 50.0
    assert before["nll"] > 20.0 and after["nll"] < -20.0
    assert ade_after < 0.1 * ade_before


def _bf16_matches_float32(half, ref):
    batch = make_synthetic_batch(32, seed=3)
    a = ref.sample(batch, 20, generator=torch.Generator().manual_seed(1), mode="most_likely", gmm_mode=True)
    b = half.sample(batch, 20, generator=torch.Generator().manual_seed(1), mode="most_likely", gmm_mode=True)
    assert b.positions.dtype == torch.float32
    diff = (a.positions - b.positions).norm(dim=-1)
    assert 0 < diff.max() < 0.5 and diff.mean() < 0.1
    lp_a, lp_b = ref.log_prob(batch, batch.fut[..., :2]), half.log_prob(batch, batch.fut[..., :2])
    assert lp_b.dtype == torch.float32 and torch.isfinite(lp_b).all()
    assert (lp_a - lp_b).abs().max() < 0.05 * lp_a.abs().max() + 0.5
    half.train()
    half.loss(batch, step=0)["loss"].backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in half.decoder_cell.parameters())
    half.eval()


@pytest.mark.parametrize("lstm_bf16", [True, False], ids=["bf16-lstm", "float32-lstm-fallback"])
def test_bf16_autocast_keeps_float32_outputs_close_to_float32(monkeypatch, lstm_bf16):
    """autocast=bf16 runs encoder and decoder in bfloat16; samples, densities and the loss stay
    float32 and close to the float32 model with the same weights and draws (bf16 keeps ~3
    significant digits: differences of a few cm over 4 s, far from identical). Where the
    processor has no bf16 LSTM (oneDNN without AVX-512) the LSTMs run in float32, with a warning;
    both paths are run on every processor (the bf16 LSTM where this one has it)."""
    from models import trajectron as tmod

    supported = tmod.lstm_autocast_supported("cpu", torch.bfloat16)
    if lstm_bf16 and not supported:
        pytest.skip("this processor has no bf16 LSTM under autocast (the fallback case covers it)")
    monkeypatch.setitem(tmod._LSTM_AUTOCAST_SUPPORT, ("cpu", torch.bfloat16), lstm_bf16)
    torch.manual_seed(0)
    ref = Trajectron().eval()
    half = Trajectron(autocast="bf16").eval()
    half.load_state_dict(ref.state_dict())
    seen = []
    half.hist_lstm.register_forward_hook(lambda mod, inp, out: seen.append(out[0].dtype))
    half.decoder_out.register_forward_hook(lambda mod, inp, out: seen.append(out.dtype))
    if lstm_bf16:
        _bf16_matches_float32(half, ref)
    else:
        with pytest.warns(RuntimeWarning, match="LSTMs run in float32"):
            _bf16_matches_float32(half, ref)
    # the LSTM ran in the precision the path claims, the decoder in bf16 either way
    assert seen[0] == (torch.bfloat16 if lstm_bf16 else torch.float32)
    assert torch.bfloat16 in seen[1:]
    with pytest.raises(ValueError, match="autocast must be one of"):
        Trajectron(autocast="int8")


def test_the_lstm_probe_matches_what_autocast_does_on_this_processor():
    """The probe says True exactly when an autocast bf16 LSTM runs here (it is what selects the
    fallback, so a wrong answer either crashes or silently gives up bf16)."""
    from models import trajectron as tmod

    tmod._LSTM_AUTOCAST_SUPPORT.pop(("cpu", torch.bfloat16), None)
    lstm = torch.nn.LSTM(8, 16, batch_first=True)
    try:
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
            lstm(torch.randn(3, 5, 8))
        runs = True
    except RuntimeError:
        runs = False
    assert tmod.lstm_autocast_supported("cpu", torch.bfloat16) is runs


def test_the_hand_written_decoder_gru_equals_nn_grucell():
    """`decode` unrolls the GRU by hand (the x and z parts of the input projection computed once);
    the same weights in `nn.GRUCell`, fed [one-hot z, x, previous action] step by step with the
    output layer's mean action fed back, give the same outputs."""
    torch.manual_seed(0)
    m = Trajectron().eval()
    B, Z, T = 3, 4, 8
    K, D = m.num_latents, m.x_dim
    x = torch.randn(B, D)
    z = torch.randint(0, K, (B, Z))
    control0 = torch.randn(B, 2)
    with torch.no_grad():
        mu, log_sigma, rho = m.decode(x, z, control0, T)
        onehot = torch.nn.functional.one_hot(z, K).float()  # [B, Z, K]
        ctx = torch.cat((onehot, x[:, None].expand(B, Z, D)), -1).reshape(B * Z, K + D)
        h = m.decoder_init(ctx)
        action = control0[:, None].expand(B, Z, 2).reshape(B * Z, 2)
        outs = []
        for _ in range(T):
            h = m.decoder_cell(torch.cat((ctx, action), -1), h)
            out = m.decoder_out(h)
            action = out[:, :2]
            outs.append(out)
        ref = torch.stack(outs, 1).reshape(B, Z, T, 5)
    torch.testing.assert_close(mu, ref[..., :2], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(log_sigma, ref[..., 2:4].clamp(*m.log_sigma_range), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(rho, 0.999 * torch.tanh(ref[..., 4]), rtol=1e-5, atol=1e-5)


def test_no_predictor_reads_the_future_when_sampling():
    """`sample` of every predictor gives the same draws whether the ground-truth future is the real
    one, shifted by 100 m, or NaN: it never reads `batch.fut` (nor its mask)."""
    import dataclasses

    from models.constant_velocity import ConstantVelocity
    from models.rh_predictor import RHPredictor

    torch.manual_seed(0)
    batch = make_synthetic_batch(6, seed=5)
    changed = [dataclasses.replace(batch, fut=batch.fut + 100.0),
               dataclasses.replace(batch, fut=torch.full_like(batch.fut, float("nan")), fut_mask=torch.zeros_like(batch.fut_mask))]
    for model in (Trajectron().eval(), RHPredictor().eval(), ConstantVelocity()):
        with torch.no_grad():
            ref = model.sample(batch, 20, generator=torch.Generator().manual_seed(3))
            for other in changed:
                out = model.sample(other, 20, generator=torch.Generator().manual_seed(3))
                assert torch.equal(out.positions, ref.positions) and torch.equal(out.headings, ref.headings), type(model).__name__
