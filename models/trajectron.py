"""A Trajectron++-style CVAE predictor (Salzmann et al. 2020) on :class:`models.batch.AgentBatch`.

Encoder ``x [B, 96]`` = history LSTM (read at the last observed step) ++ attention over
per-neighbour LSTM encodings ++ attention over a vector lane encoding, all with the agent's
history encoding as query. One categorical latent ``z`` with ``K`` values: ``p(z|x)`` (MLP)
and ``q(z|x, y)`` (bidirectional LSTM over the future positions). A GRU decoder, one stream per
latent value, emits a 2-D Gaussian over the controls (heading rate rad/s, acceleration m/s^2)
per step; unicycle dynamics (:mod:`models.dynamics`) turn controls into positions/headings.

Likelihood over positions, not controls. The ground truth is given as positions (``batch.fut``,
and ``log_prob`` takes a future of positions); controls would have to be recovered from it by
differentiating noisy positions, and the metrics and the fuser live in position space. As in
Trajectron++, the per-step control Gaussians are propagated through the dynamics linearised at
the mean controls, ``P_k = sum_{s<=k} J_ks Sigma_s J_ks^T`` (exact Jacobians of the closed-form
step), plus an isotropic floor ``pos_std_floor**2`` that keeps ``P_k`` invertible at zero speed
(the sampler adds the same independent per-step noise, so samples and density agree where the
linearisation is exact). Where it is not (large heading-rate noise bends the distribution into a
banana), the density is the Gaussian with the linearised mean and covariance: its pointwise
log density is off by tenths of a nat (tests/test_log_prob.py measures it). Each latent's
Gaussian is joint over the horizon: a position depends on every earlier control, so the steps
are correlated, ``Cov(p_k, p_j) = sum_{s <= min(k, j)} J_ks Sigma_s J_js^T`` (``[2T, 2T]``,
``TrajectoryMixture.joint_covs``); ``density`` and ``log_prob`` (and so fine-tuning's fused
likelihood and every reported NLL) use it, and a ``z_sample`` draw is a draw of the process it
linearises (tests/test_joint_likelihood.py). The training loss keeps Trajectron++'s per-step
form (each step's marginal mixture, capped), which ignores the correlation.

Decoder feedback (``feedback``, see :meth:`Trajectron.decode`). With ``"mean"`` (this
project's choice) the decoder is fed its own *mean* control of the previous step (the current
heading rate and acceleration estimated from the history at the first step), in training, in
``log_prob`` and in sampling. The control Gaussians given ``(x, z)`` are then deterministic, so
the training loss and ``log_prob`` are exact and deterministic, a ``z_sample`` draw is ``mean +
Cholesky * noise`` integrated by the dynamics (exactly the process whose linearisation gives the
likelihood), and the decoder runs once per ``(agent, latent)`` rather than once per sample.
With ``"sample"`` (Trajectron++) the GRU is fed the control actually drawn at the previous step:
a sample's control Gaussians depend on its own earlier draws, and the decoder runs once per
sample (``full_dist``: once per sample and latent). The density (``loss``, ``density``,
``log_prob``) is then that of *one* random feedback draw per (agent, latent): each latent's
stream is fed one draw of its own controls, and its position Gaussian is the linearisation of
the control Gaussians conditional on that draw, as if they were independent of it (the
per-step Gaussians Trajectron++ integrates; it ignores how the noise fed back moves later
means, so it is narrower than the sampler's spread). It is random (a ``generator`` makes it
reproducible), its exponential is an unbiased one-draw estimate of a density, not the
sampler's exact marginal; Trajectron++'s training likewise feeds each (agent, latent) stream
one draw of its own controls (``a_t = gmm.rsample()`` per stream in its ``p_y_xz``).

Sampling modes (:meth:`Trajectron.sample`): ``z_sample`` (one z per trajectory; the process
``log_prob`` scores), ``full_dist`` (Trajectron++'s default: the latent is re-drawn at every
step from ``p(z|x)``, a per-step GMM over the K streams), ``most_likely``, ``per_z``. The former
name ``full`` (which meant ``z_sample``) raises an error naming both.

Training loss (Trajectron++): for every step, ``log sum_z q(z|x,y) N(y_k; mu_kz, P_kz)``
(all K latents enumerated, no sampling of z), capped at ``log_p_yt_max`` per step and summed over
observed steps; ``KL(q||p)`` averaged over the batch and floored at ``kl_min`` with a
sigmoid-annealed weight; plus the mutual information ``I(x; z)`` of ``p(z|x)`` over the batch.
Latent logits are made mean-zero and clipped at an annealed ``+-logit_clip``.
"""
from __future__ import annotations

import contextlib
import math
import warnings
from typing import Mapping

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from models.batch import AgentBatch, Prediction, STATE_DIM
from models.density import TrajectoryMixture, gaussian2d_log_prob
from models.shard import BatchShard
from models.dynamics import scale_tril_2d, unicycle_position_gaussian, unicycle_rollout
from models.trajectron_config import (
    MOVED_KEYS, DecoderConfig, EncoderConfig, LatentConfig, ScheduleConfig, TrainingConfig, as_group, groups_from_flat,
)
from geometry.frames import wrap_angle

SAMPLE_MODES = ("z_sample", "full_dist", "most_likely", "per_z")
# removed mode names -> what to use instead (a clear error rather than a silent change of meaning)
RENAMED_MODES = {
    "full": "'full' was renamed: it drew one z per trajectory, which is mode='z_sample'; "
    "Trajectron++'s default per-step mixture (full_dist=True) is mode='full_dist'",
}
FEEDBACK_MODES = ("mean", "sample")
AUTOCAST_DTYPES = {"bf16": torch.bfloat16, "fp16": torch.float16}
_LSTM_AUTOCAST_SUPPORT: dict[tuple[str, torch.dtype], bool] = {}


def lstm_autocast_supported(device_type: str, dtype: torch.dtype) -> bool:
    """Whether ``nn.LSTM`` runs under ``torch.autocast(device_type, dtype)`` on this machine
    (probed once per process with a tiny LSTM, then cached). On CPUs, autocast sends the LSTM
    to oneDNN, which has no bf16 LSTM without AVX-512 (AVX2-only processors raise "could not
    create a primitive descriptor for the LSTM forward propagation primitive")."""
    key = (device_type, dtype)
    if key not in _LSTM_AUTOCAST_SUPPORT:
        probe = nn.LSTM(2, 4, batch_first=True).to(device_type)
        try:
            with torch.no_grad(), torch.autocast(device_type=device_type, dtype=dtype):
                probe(torch.zeros(1, 2, 2, device=device_type))
            _LSTM_AUTOCAST_SUPPORT[key] = True
        except RuntimeError:
            _LSTM_AUTOCAST_SUPPORT[key] = False
    return _LSTM_AUTOCAST_SUPPORT[key]


def sigmoid_anneal(step: float, start: float, final: float, center: float, width: float) -> float:
    """``start + (final - start) * sigmoid((step - center) / width)``."""
    return start + (final - start) / (1.0 + math.exp(-(float(step) - center) / width))


def _compact(seq: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
    """Move the observed steps of ``seq [R, S, D]`` (``mask [R, S]``) to the front, in order,
    zero the rest; returns the compacted sequence and the number of observed steps ``[R]``."""
    S = mask.shape[-1]
    key = (~mask).to(torch.int64) * S + torch.arange(S, device=mask.device)
    order = key.argsort(dim=-1)
    seq = torch.where(mask[..., None], seq, torch.zeros((), dtype=seq.dtype, device=seq.device))
    seq = seq.gather(-2, order[..., None].expand_as(seq))
    return seq, mask.sum(-1)


def _read_last(outputs: Tensor, count: Tensor) -> Tensor:
    """``outputs [R, S, H]`` at step ``count - 1`` (zeros where ``count == 0``) -> ``[R, H]``."""
    idx = (count - 1).clamp(min=0)
    last = outputs.gather(1, idx[:, None, None].expand(-1, 1, outputs.shape[-1])).squeeze(1)
    return last * (count > 0)[:, None].to(last.dtype)


class _Attention(nn.Module):
    """Single-head dot-product attention of one query over a masked set: ``query [B, Dq]``,
    ``items [B, M, Di]``, ``mask [B, M]`` -> ``[B, E]`` (zeros when no item is present)."""

    def __init__(self, query_dim: int, item_dim: int, embed_dim: int):
        super().__init__()
        self.q = nn.Linear(query_dim, embed_dim)
        self.k = nn.Linear(item_dim, embed_dim)
        self.v = nn.Linear(item_dim, embed_dim)
        self.embed_dim = embed_dim

    def forward(self, query: Tensor, items: Tensor, mask: Tensor) -> Tensor:
        if items.shape[1] == 0:
            return query.new_zeros(query.shape[0], self.embed_dim)
        scores = (self.k(items) @ self.q(query)[..., None]).squeeze(-1) / math.sqrt(self.embed_dim)
        scores = scores.masked_fill(~mask, torch.finfo(scores.dtype).min)
        weights = torch.softmax(scores, dim=-1) * mask.to(scores.dtype)
        return (weights[..., None] * self.v(items)).sum(1)


class Trajectron(nn.Module):
    """Trajectron++-style CVAE (see the module doc). Defaults are the Trajectron++ sizes.

    Its settings come in groups (:mod:`models.trajectron_config`, each a frozen dataclass with
    every field documented; ``None`` takes a group's defaults, a mapping of its fields works
    too): ``encoder`` (:class:`EncoderConfig`: history LSTM, neighbour LSTM and attention,
    lane MLP and attention, input normalisation), ``latent`` (:class:`LatentConfig`: K, the
    p(z|x) and q(z|x, y) networks, the KL floor and mutual-information weight), ``decoder``
    (:class:`DecoderConfig`: the GRU, its ``feedback``, the control log-sigma range, the
    position floor), ``schedules`` (:class:`ScheduleConfig`: the KL weight's and the logit
    clip's sigmoid annealing), ``training`` (:class:`TrainingConfig`: history dropout and
    noise, ``augment``, the per-step log-likelihood cap). ``autocast``: ``None``, ``"bf16"`` or
    ``"fp16"`` (encoder and decoder under ``torch.autocast``). The former flat keyword
    arguments: :meth:`from_flat`.

    The settings are also plain attributes (``num_latents``, ``hist_noise_std``, ``augment``,
    ``feedback``, ``kl_anneal``, ...): ``augment`` and ``feedback`` may be switched on a built
    model (fine-tuning switches ``augment`` off without leaving training mode); ``feedback`` is
    not saved with the weights, so checkpoints of either load into either.
    """

    #: the former flat arguments (and config keys) -> their group (the config check names it)
    MOVED_KEYS = MOVED_KEYS

    def __init__(
        self,
        encoder: EncoderConfig | Mapping | None = None,
        latent: LatentConfig | Mapping | None = None,
        decoder: DecoderConfig | Mapping | None = None,
        schedules: ScheduleConfig | Mapping | None = None,
        training: TrainingConfig | Mapping | None = None,
        autocast: str | None = None,
    ):
        super().__init__()
        self.encoder_config, self.latent_config = as_group(encoder, "encoder"), as_group(latent, "latent")
        self.decoder_config, self.schedule_config = as_group(decoder, "decoder"), as_group(schedules, "schedules")
        self.training_config = as_group(training, "training")
        self._set_settings(autocast)
        # the layers in the order of the former constructor: the same seed gives the same weights
        self._build_encoder(self.encoder_config, self.training_config)
        self._build_latent(self.latent_config)
        self._build_decoder(self.decoder_config)

    @classmethod
    def from_flat(cls, **flat) -> "Trajectron":
        """The model of the former flat keyword arguments (``Trajectron.from_flat(dec_hidden=64,
        kl_min=0.1)``; :data:`MOVED_KEYS` says where each went)."""
        return cls(**groups_from_flat(**flat))

    def _set_settings(self, autocast: str | None) -> None:
        """The plain attributes and buffers the methods read, from the groups."""
        enc, lat, dec = self.encoder_config, self.latent_config, self.decoder_config
        sched, train = self.schedule_config, self.training_config
        if dec.feedback not in FEEDBACK_MODES:
            raise ValueError(f"feedback must be one of {FEEDBACK_MODES}, got {dec.feedback!r}")
        self.feedback = dec.feedback
        if autocast is not None and autocast not in AUTOCAST_DTYPES:
            raise ValueError(f"autocast must be one of {sorted(AUTOCAST_DTYPES)} or None, got {autocast!r}")
        self.autocast = autocast
        self._lstm_fallback_warned = False
        self.num_latents = lat.num_latents
        self.hist_noise_std = train.hist_noise_std
        self.augment = train.augment
        self.kl_min = lat.kl_min
        self.kl_anneal = sched.kl_weight
        self.clip_anneal = sched.logit_clip
        self.mi_weight = lat.mi_weight
        self.log_p_yt_max = train.log_p_yt_max
        self.log_sigma_range = (dec.log_sigma_min, dec.log_sigma_max)
        self.pos_std_floor = dec.pos_std_floor
        self.fut_scale = lat.fut_scale
        self.speed_scale = enc.speed_scale
        self.pos_scale = enc.pos_scale
        self.register_buffer(
            "state_scale",
            torch.tensor([enc.pos_scale, enc.pos_scale, enc.vel_scale, enc.vel_scale, enc.acc_scale, enc.acc_scale, 1.0, 1.0]),
            persistent=False,
        )
        # the current logit clip (annealed by `loss`, saved with the weights)
        self.register_buffer("logit_clip", torch.tensor(float(sched.logit_clip_start)))

    def _build_encoder(self, enc: EncoderConfig, train: TrainingConfig) -> None:
        """History LSTM, neighbour LSTM and attention, lane MLP and attention: ``x [B, x_dim]``."""
        self.hist_lstm = nn.LSTM(STATE_DIM, enc.hist_hidden, batch_first=True)
        self.hist_dropout = nn.Dropout(train.hist_dropout)
        self.neigh_lstm = nn.LSTM(2 * STATE_DIM, enc.neigh_hidden, batch_first=True)
        self.neigh_attention = _Attention(enc.hist_hidden, enc.neigh_hidden, enc.attn_dim)
        self.lane_point_mlp = nn.Sequential(
            nn.Linear(5, enc.lane_hidden), nn.ReLU(), nn.Linear(enc.lane_hidden, enc.lane_hidden)
        )
        self.lane_attention = _Attention(enc.hist_hidden, enc.lane_hidden, enc.lane_hidden)
        self.x_dim = enc.x_dim

    def _build_latent(self, lat: LatentConfig) -> None:
        """``p(z|x)`` (an MLP) and ``q(z|x, y)`` (a bidirectional LSTM over the future, then linear)."""
        K, x_dim = lat.num_latents, self.x_dim
        self.p_z = nn.Sequential(nn.Linear(x_dim, lat.p_hidden), nn.ReLU(), nn.Linear(lat.p_hidden, K))
        self.fut_lstm = nn.LSTM(2, lat.fut_hidden, batch_first=True, bidirectional=True)
        self.q_z = nn.Linear(x_dim + 4 * lat.fut_hidden, K)

    def _build_decoder(self, dec: DecoderConfig) -> None:
        """The GRU decoder: its initial state from ``(z, x)``, the cell, the control Gaussian head."""
        K, x_dim = self.num_latents, self.x_dim
        self.dec_hidden = dec.hidden
        self.decoder_init = nn.Linear(K + x_dim, dec.hidden)
        self.decoder_cell = nn.GRUCell(K + x_dim + 2, dec.hidden)
        self.decoder_out = nn.Linear(dec.hidden, 5)  # mu (2), log sigma (2), rho (1)

    # ------------------------------------------------------------------ encoder
    def _normalise(self, states: Tensor, mask: Tensor, shard: BatchShard | None = None) -> Tensor:
        s = torch.where(mask[..., None], states, torch.zeros((), dtype=states.dtype, device=states.device))
        s = s / self.state_scale
        if self.training and self.augment and self.hist_noise_std > 0:
            s = s + self.hist_noise_std * (torch.randn_like(s) if shard is None else shard.randn(s.shape, s))
        return s

    def _autocast(self, device: torch.device):
        """``torch.autocast`` at ``self.autocast`` (bf16 / fp16) on ``device``, or nothing."""
        if self.autocast is None:
            return contextlib.nullcontext()
        return torch.autocast(device_type=device.type, dtype=AUTOCAST_DTYPES[self.autocast])

    def _lstm(self, lstm: nn.LSTM, seq: Tensor):
        """``lstm(seq)``; under ``autocast`` on a device whose autocast LSTM fails
        (:func:`lstm_autocast_supported`) the LSTM runs in float32 with autocast off (warned
        once per model), the rest of the model stays in the autocast precision."""
        if self.autocast is not None and torch.is_autocast_enabled(seq.device.type):
            if not lstm_autocast_supported(seq.device.type, AUTOCAST_DTYPES[self.autocast]):
                if not self._lstm_fallback_warned:
                    warnings.warn(f"Trajectron(autocast={self.autocast!r}): this {seq.device.type} has no "
                                  f"{self.autocast} LSTM under autocast (oneDNN needs AVX-512 for it); the LSTMs "
                                  "run in float32, the rest of the model in " + self.autocast, RuntimeWarning,
                                  stacklevel=3)
                    self._lstm_fallback_warned = True
                with torch.autocast(device_type=seq.device.type, enabled=False):
                    return lstm(seq.float())
        return lstm(seq)

    def encode(self, batch: AgentBatch, shard: BatchShard | None = None) -> Tensor:
        """Conditioning ``x [B, x_dim]`` (float32) of a flat batch; with ``autocast`` the
        encoder runs in that precision and its output is cast back to float32. In training
        mode the history noise and dropout of the rows of ``shard`` (see :mod:`models.shard`;
        ``None``: the global RNG)."""
        with self._autocast(batch.hist.device):
            return self._encode(batch, shard).float()

    def _encode(self, batch: AgentBatch, shard: BatchShard | None = None) -> Tensor:
        B, S = batch.hist_mask.shape
        hist = self._normalise(batch.hist, batch.hist_mask, shard)
        seq, count = _compact(hist, batch.hist_mask)
        h_hist = _read_last(self._lstm(self.hist_lstm, seq)[0], count)
        if shard is None or not (self.training and self.augment):
            h_hist = F.dropout(h_hist, self.hist_dropout.p, training=self.training and self.augment)
        else:
            h_hist = shard.dropout(h_hist, self.hist_dropout.p)

        M = batch.neigh_mask.shape[1]
        if M > 0:
            # only the present slots (mask set, at least one observed step) go through the LSTM:
            # gather them, encode the packed set, scatter back (zeros elsewhere; the attention
            # masks those slots out), so the padding never reaches the output
            neigh = self._normalise(batch.neigh_hist, batch.neigh_hist_mask, shard)  # full shape: the same noise draws as unpacked
            present = batch.neigh_mask & batch.neigh_hist_mask.any(-1)  # [B, M]
            rows = present.reshape(B * M).nonzero().squeeze(-1)  # [P]
            b_idx = torch.div(rows, M, rounding_mode="floor")
            joint = torch.cat((hist[b_idx], neigh.reshape(B * M, S, STATE_DIM)[rows]), -1)  # [P, S, 16]
            seq, count = _compact(joint, batch.neigh_hist_mask.reshape(B * M, S)[rows])
            packed = _read_last(self._lstm(self.neigh_lstm, seq)[0], count)  # [P, H]
            h_neigh = packed.new_zeros(B * M, packed.shape[-1]).index_copy(0, rows, packed).reshape(B, M, -1)
        else:
            h_neigh = hist.new_zeros(B, 0, self.neigh_lstm.hidden_size)
            present = batch.neigh_mask
        h_neigh = self.neigh_attention(h_hist, h_neigh, present)

        L = batch.lane_mask.shape[1]
        if L > 0 and batch.lanes.shape[2] > 0:
            lanes = torch.where(batch.lane_mask[:, :, None, None], batch.lanes, torch.zeros((), dtype=hist.dtype, device=hist.device))
            limit = torch.where(batch.lane_mask, batch.lane_speed_limit, torch.zeros((), dtype=hist.dtype, device=hist.device))
            limit = torch.nan_to_num(limit, nan=0.0, posinf=0.0) / self.speed_scale
            P = lanes.shape[2]
            feats = torch.cat(
                (
                    lanes[..., :2] / self.pos_scale,
                    torch.sin(lanes[..., 2:3]),
                    torch.cos(lanes[..., 2:3]),
                    limit[:, :, None, None].expand(-1, -1, P, 1),
                ),
                -1,
            )
            h_lanes = self.lane_point_mlp(feats).amax(dim=2)
        else:
            h_lanes = hist.new_zeros(B, 0, self.lane_attention.v.in_features)
        h_lanes = self.lane_attention(h_hist, h_lanes, batch.lane_mask)
        return torch.cat((h_hist, h_neigh, h_lanes), -1)

    def _clip_logits(self, logits: Tensor) -> Tensor:
        """Mean-zero logits, clipped at the annealed ``logit_clip`` in training only (as in
        Trajectron++: evaluation sees the unclipped p(z|x) and q(z|x,y))."""
        logits = logits - logits.mean(-1, keepdim=True)
        if not self.training:
            return logits
        clip = self.logit_clip.to(logits.dtype).clone()  # a copy: loss() updates the buffer in place
        return torch.maximum(torch.minimum(logits, clip), -clip)

    def p_z_log_probs(self, x: Tensor) -> Tensor:
        """``log p(z|x) [B, K]``."""
        return torch.log_softmax(self._clip_logits(self.p_z(x)), -1)

    def q_z_log_probs(self, x: Tensor, future_xy: Tensor, mask: Tensor) -> Tensor:
        """``log q(z|x, y) [B, K]`` from future positions ``[B, T, 2]`` (unobserved steps
        take the last observed position, or zero before any)."""
        T = mask.shape[-1]
        idx = torch.where(mask, torch.arange(T, device=mask.device), torch.zeros_like(mask, dtype=torch.long))
        idx = idx.cummax(-1).values
        filled = future_xy.gather(1, idx[..., None].expand(-1, -1, 2))
        seen = mask.cummax(-1).values
        filled = torch.where(seen[..., None], filled, torch.zeros((), dtype=filled.dtype, device=filled.device))
        _, (h, c) = self._lstm(self.fut_lstm, filled / self.fut_scale)
        enc = torch.cat((h[0], h[1], c[0], c[1]), -1)
        return torch.log_softmax(self._clip_logits(self.q_z(torch.cat((x, enc), -1))), -1)

    # ------------------------------------------------------------------ decoder
    @staticmethod
    def initial_state(batch: AgentBatch) -> tuple[Tensor, Tensor]:
        """Unicycle state ``[B, 4]`` (x, y, heading, speed) at t, and the controls ``[B, 2]``
        (heading rate, acceleration) over the last observed history step (zero if unknown)."""
        cur = batch.hist[:, -1]
        heading = torch.atan2(cur[:, 6], cur[:, 7])
        speed = torch.linalg.vector_norm(cur[:, 2:4], dim=-1)
        state = torch.stack((cur[:, 0], cur[:, 1], heading, speed), -1)
        prev = batch.hist[:, -2] if batch.hist.shape[1] > 1 else cur
        both = batch.hist_mask[:, -1] & (batch.hist_mask[:, -2] if batch.hist.shape[1] > 1 else batch.hist_mask[:, -1])
        rate = wrap_angle(heading - torch.atan2(prev[:, 6], prev[:, 7])) / batch.dt
        acc = (speed - torch.linalg.vector_norm(prev[:, 2:4], dim=-1)) / batch.dt
        controls = torch.where(both[:, None], torch.stack((rate, acc), -1), torch.zeros_like(state[:, :2]))
        state = torch.where(batch.hist_mask[:, -1:], state, torch.zeros_like(state))
        return torch.nan_to_num(state), torch.nan_to_num(controls)

    def decode(
        self, x: Tensor, z: Tensor, control0: Tensor, horizon: int, noise: Tensor | None = None, component: Tensor | None = None
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Control Gaussians for latent values ``z [B, Z]`` (long): ``mu [B, Z, T, 2]``,
        ``log_sigma [B, Z, T, 2]``, ``rho [B, Z, T]``. One GRU stream per (agent, latent);
        the z and x parts of the GRU input projection are computed once.

        What the GRU is fed back after each step:

        - ``noise=None``: each stream's own mean control (``feedback="mean"``, and ``gmm_mode``).
        - ``noise [B, Z, T, 2]`` (standard normal), ``component=None``: each stream's own draw
          ``mu_t + L_t noise_t`` (``L_t`` = :func:`scale_tril_2d`), so the returned Gaussians are
          conditional on the draws fed back; :meth:`draw_controls` on the returned values and the
          same ``noise`` gives exactly the controls that were fed back.
        - ``noise [B, G, T, 2]`` and ``component [B, G, T]`` (long, ``< C``) with ``Z = G * C``:
          the streams form ``G`` groups of ``C`` consecutive streams; at step ``t`` every stream of
          group ``g`` is fed the draw of its stream ``component[:, g, t]`` (a draw shared by the
          group; ``sample(mode="full_dist")`` does not use it: as in Trajectron++ it feeds each
          stream its own draws).

        With ``autocast`` the GRU and its projections run in that precision; the outputs are
        float32, so the draws, the dynamics and the densities stay in float32."""
        with self._autocast(x.device):
            return self._decode(x, z, control0, horizon, noise, component)

    def _gaussian_params(self, out: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Raw decoder outputs ``[..., 5]`` -> ``mu [..., 2]``, clamped ``log_sigma [..., 2]``,
        ``rho [...]`` in (-0.999, 0.999)."""
        return out[..., :2], out[..., 2:4].clamp(*self.log_sigma_range), 0.999 * torch.tanh(out[..., 4])

    @staticmethod
    def draw_controls(mu: Tensor, log_sigma: Tensor, rho: Tensor, eps: Tensor) -> Tensor:
        """``mu + L eps`` with ``L = scale_tril_2d(log_sigma, rho)``: ``mu, log_sigma, eps
        [..., 2]``, ``rho [...]`` -> controls ``[..., 2]`` (rad/s, m/s^2)."""
        sigma = log_sigma.exp()
        noise0 = sigma[..., 0] * eps[..., 0]
        noise1 = sigma[..., 1] * (rho * eps[..., 0] + torch.sqrt(1.0 - rho * rho) * eps[..., 1])
        return mu + torch.stack((noise0, noise1), -1)

    def _decode(self, x: Tensor, z: Tensor, control0: Tensor, horizon: int, noise: Tensor | None, component: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
        B, Z = z.shape
        K, D, H = self.num_latents, self.x_dim, self.dec_hidden
        if noise is not None:
            G = noise.shape[1]
            if noise.shape != (B, G, horizon, 2) or (component is None and G != Z):
                raise ValueError(f"decode: noise must be [B, Z, T, 2] = {(B, Z, horizon, 2)} (or [B, G, T, 2] with component), got {tuple(noise.shape)}")
            if component is not None and (component.shape != (B, G, horizon) or Z % G):
                raise ValueError(f"decode: component must be [B, G, T] = {(B, G, horizon)} with Z = {Z} a multiple of G, got {tuple(component.shape)}")
        elif component is not None:
            raise ValueError("decode: component needs noise (the per-step mixture feeds back draws)")
        w_ih = self.decoder_cell.weight_ih  # [3H, K + D + 2]
        gi_x = F.linear(x, w_ih[:, K : K + D], self.decoder_cell.bias_ih)  # [B, 3H]
        gi_const = (gi_x[:, None] + w_ih[:, :K].t()[z]).reshape(B * Z, 3 * H)
        w_a = w_ih[:, K + D :].t()  # [2, 3H]
        h0_x = F.linear(x, self.decoder_init.weight[:, K:], self.decoder_init.bias)
        h = (h0_x[:, None] + self.decoder_init.weight[:, :K].t()[z]).reshape(B * Z, H)
        w_hh, b_hh = self.decoder_cell.weight_hh.t(), self.decoder_cell.bias_hh
        action = control0[:, None].expand(B, Z, 2).reshape(B * Z, 2)
        outs = []
        for t in range(horizon):
            gi = torch.addmm(gi_const, action.to(gi_const.dtype), w_a)
            gh = torch.addmm(b_hh, h, w_hh)
            i_r, i_u, i_n = gi.chunk(3, -1)
            h_r, h_u, h_n = gh.chunk(3, -1)
            r = torch.sigmoid(i_r + h_r)
            u = torch.sigmoid(i_u + h_u)
            n = torch.tanh(torch.addcmul(i_n, r, h_n))
            h = torch.lerp(n, h.to(n.dtype), u.to(n.dtype))  # (1 - u) n + u h; .to: no-op unless autocast
            out = self.decoder_out(h)
            outs.append(out)
            if noise is None:
                action = out[:, :2]
            elif component is None:
                action = self.draw_controls(*self._gaussian_params(out.float()), noise[:, :, t].reshape(B * Z, 2))
            else:
                G = noise.shape[1]
                grouped = out.float().reshape(B, G, Z // G, 5)
                chosen = grouped.gather(2, component[:, :, t, None, None].expand(B, G, 1, 5)).squeeze(2)  # [B, G, 5]
                drawn = self.draw_controls(*self._gaussian_params(chosen), noise[:, :, t])  # [B, G, 2]
                action = drawn[:, :, None].expand(B, G, Z // G, 2).reshape(B * Z, 2)
        out = torch.stack(outs, 1).reshape(B, Z, horizon, 5)
        out = out.to(torch.promote_types(out.dtype, torch.float32))  # dynamics at >= fp32 under autocast
        return self._gaussian_params(out)

    def _decode_distinct(self, x: Tensor, z: Tensor, control0: Tensor, horizon: int) -> tuple[Tensor, Tensor, Tensor]:
        """:meth:`decode` of ``z [B, N]`` (long) fed its own means, decoding each distinct
        (agent, latent) pair once (``z_sample`` draws repeat latents: with ``N = 20`` of ``K =
        25`` at most 20, often a few, distinct per agent). A stream is a function of its agent's
        ``x``, ``control0`` and its latent only, so the result is :meth:`decode` ``(x, z, ...)``'s
        (up to the matrix products' rounding, which may depend on the number of rows): ``mu [B, N,
        T, 2]``, ``log_sigma [B, N, T, 2]``, ``rho [B, N, T]``."""
        B, N = z.shape
        key = (torch.arange(B, device=z.device)[:, None] * self.num_latents + z).reshape(-1)
        pairs, inverse = torch.unique(key, sorted=True, return_inverse=True)  # [U], [B N]
        agent, latent = pairs // self.num_latents, pairs % self.num_latents
        streams = self.decode(x.index_select(0, agent), latent[:, None], control0.index_select(0, agent), horizon)
        return tuple(s[:, 0].index_select(0, inverse).reshape(B, N, *s.shape[2:]) for s in streams)

    def future_distribution(
        self, batch: AgentBatch, x: Tensor | None = None, horizon: int | None = None, generator: torch.Generator | None = None,
        joint: bool = False, shard: BatchShard | None = None,
    ) -> dict[str, Tensor]:
        """Per-latent Gaussians over future positions for a flat batch, all K latents:
        ``mean [B, K, T, 2]`` (m), ``cov [B, K, T, 2, 2]`` (m^2, each step's marginal),
        ``heading [B, K, T]`` (rad, mean controls), ``log_pz [B, K]``, plus ``x``; with
        ``joint`` also ``joint_cov [B, K, 2T, 2T]`` (m^2, time-major), the joint Gaussian of
        all the steps. Under ``feedback="sample"`` each latent's
        stream is fed one draw of its own controls (``generator``, or the global RNG) and the
        Gaussians are conditional on that draw (see the module doc). ``shard`` (training across
        processes, :mod:`models.shard`): the encoder's noise and the feedback draws are those of
        its rows of the global batch (its ``generator`` replaces ``generator``)."""
        x = self.encode(batch, shard) if x is None else x
        T = batch.horizon if horizon is None else horizon
        B, K = x.shape[0], self.num_latents
        state0, control0 = self.initial_state(batch)
        z = torch.arange(K, device=x.device).expand(B, K)
        noise = None
        if self.feedback == "sample":
            if shard is not None and shard.generator is not None:
                noise = shard.randn((B, K, T, 2), x)
            else:
                noise = torch.randn((B, K, T, 2), generator=generator, device=x.device, dtype=x.dtype)
        mu, log_sigma, rho = self.decode(x, z, control0, T, noise=noise)
        out = unicycle_position_gaussian(state0[:, None], mu, scale_tril_2d(log_sigma, rho), batch.dt, joint=joint)
        states, cov = out[0], out[1] + (self.pos_std_floor**2) * torch.eye(2, dtype=out[1].dtype, device=out[1].device)
        dist = {"mean": states[..., :2], "cov": cov, "heading": states[..., 2], "log_pz": self.p_z_log_probs(x), "x": x}
        if joint:  # the floor is independent noise per step: on the diagonal of the joint too
            dist["joint_cov"] = out[2] + (self.pos_std_floor**2) * torch.eye(2 * T, dtype=out[2].dtype, device=cov.device)
        return dist

    # ------------------------------------------------------------------ training
    def annealed(self, step: int) -> tuple[float, float]:
        """``(kl_weight, logit_clip)`` at optimiser step ``step``."""
        return sigmoid_anneal(step, *self.kl_anneal), sigmoid_anneal(step, *self.clip_anneal)

    def loss(self, batch: AgentBatch, step: int, shard: BatchShard | None = None) -> dict[str, Tensor]:
        """Trajectron++ loss at optimiser ``step`` (see the module doc). Its likelihood term is
        Trajectron++'s per-step form: the log of the q-weighted mixture at each step, capped,
        summed over the steps (each step's marginal; the steps' correlation, which
        :meth:`log_prob` keeps, is left out, as in Trajectron++). Returns scalars ``loss``,
        ``nll`` (minus the capped, q-weighted log-likelihood per sample), ``kl`` (floored),
        ``kl_raw``, ``mi``, ``kl_weight``, ``logit_clip``.

        Three terms are statistics of the whole batch: the log-likelihood is averaged over the
        samples with an observed future, the KL floor applies to the batch mean, and the mutual
        information uses the batch mean of ``p(z|x)``. With a ``shard`` of several processes
        (:mod:`models.shard`) they are the global batch's (summed with ``shard.all_sum``): every
        process returns the global batch's values, and its gradient is W x its own samples'
        share of the global gradient, so the average DDP applies is the one-process gradient
        of the global batch (:meth:`_global_terms`). In one process the terms are computed
        directly."""
        batch = batch.flatten() if len(batch.batch_shape) != 1 else batch
        kl_weight, clip = self.annealed(step)
        self.logit_clip.fill_(clip)
        dist = self.future_distribution(batch, shard=shard)
        fut_xy = torch.nan_to_num(batch.fut[..., :2])
        mask = batch.fut_mask
        log_q = self.q_z_log_probs(dist["x"], fut_xy, mask)
        log_p = dist["log_pz"]

        log_n = gaussian2d_log_prob(fut_xy[:, None], dist["mean"], dist["cov"])  # [B, K, T]
        log_yt = torch.logsumexp(log_n + log_q[..., None], dim=1).clamp(max=self.log_p_yt_max)  # [B, T]
        log_y = torch.where(mask, log_yt, torch.zeros((), dtype=log_yt.dtype, device=log_yt.device)).sum(-1)
        valid = mask.any(-1).to(log_y.dtype)
        if shard is not None and shard.distributed:
            log_likelihood, kl_raw, kl, mi = self._global_terms(shard, log_y, valid, log_q, log_p)
        else:
            log_likelihood = (log_y * valid).sum() / valid.sum().clamp(min=1.0)
            kl_raw = (log_q.exp() * (log_q - log_p)).sum(-1).mean()
            kl = kl_raw.clamp(min=self.kl_min)
            p = log_p.exp()
            mean_p = p.mean(0)
            mi = -(mean_p * torch.log(mean_p.clamp(min=1e-12))).sum() + (p * log_p).sum(-1).mean()
        loss = -(log_likelihood - kl_weight * kl + self.mi_weight * mi)
        return {
            "loss": loss,
            "nll": -log_likelihood.detach(),
            "kl": kl.detach(),
            "kl_raw": kl_raw.detach(),
            "mi": mi.detach(),
            "kl_weight": loss.new_tensor(kl_weight),
            "logit_clip": loss.new_tensor(clip),
        }

    def _global_terms(self, shard: BatchShard, log_y: Tensor, valid: Tensor, log_q: Tensor, log_p: Tensor) -> tuple[Tensor, ...]:
        """``(log_likelihood, kl_raw, kl, mi)`` of the global batch from this process's rows
        (``log_y, valid [b]``, ``log_q, log_p [b, K]``): each is the global value plus a term
        of value zero whose gradient is W x the gradient of this process's rows' share of it.
        For a term ``sum_i f_i / n`` (n the global count) that share is ``sum_{i here} f_i / n``;
        the entropy of the batch-mean ``m`` of ``p(z|x)`` is linear in it to first order, so
        its share is ``g . sum_{i here} p_i / n`` with ``g = dH/dm`` at the global ``m``."""
        W = float(shard.world_size)
        kl_i = (log_q.exp() * (log_q - log_p)).sum(-1)  # [b]
        p = log_p.exp()
        plogp_i = (p * log_p).sum(-1)  # [b]
        ll_sum = (log_y * valid).sum()
        local = torch.cat((torch.stack((ll_sum, valid.sum(), kl_i.sum(), plogp_i.sum(), valid.new_tensor(float(len(valid))))), p.sum(0)))
        total = shard.sum(local)
        n_valid, n = total[1].clamp(min=1.0), total[4].clamp(min=1.0)

        def share(value: Tensor, part: Tensor) -> Tensor:  # value, with the gradient of W x part
            scaled = W * part
            return value + (scaled - scaled.detach())

        log_likelihood = share(total[0] / n_valid, ll_sum / n_valid)
        kl_raw = share(total[2] / n, kl_i.sum() / n)
        kl = kl_raw if bool(kl_raw.detach() >= self.kl_min) else kl_raw.detach().clamp(min=self.kl_min)
        m = total[5:] / n
        m_safe = m.clamp(min=1e-12)
        g = -(torch.log(m_safe) + (m > 1e-12).to(m.dtype))  # d/dm of -sum m log max(m, 1e-12)
        entropy = share(-(m * torch.log(m_safe)).sum(), (g * p.sum(0)).sum() / n)
        mi = entropy + share(total[3] / n, plogp_i.sum() / n)
        return log_likelihood, kl_raw, kl, mi

    # ------------------------------------------------------------------ inference
    def density(
        self, batch: AgentBatch, horizon: int | None = None, x: Tensor | None = None, generator: torch.Generator | None = None
    ) -> TrajectoryMixture:
        """The model's density over the first ``horizon`` future steps (default the batch's),
        one Gaussian component per latent value: weights ``p(z|x)``, means and covariances of
        the linearised dynamics (see the module doc). Batch dims follow ``batch.batch_shape``.
        Deterministic under ``feedback="mean"``; under ``"sample"`` one random feedback draw per
        (agent, latent) (``generator`` makes it reproducible; see the module doc)."""
        shape = batch.batch_shape
        flat = batch.flatten() if len(shape) != 1 else batch
        dist = self.future_distribution(flat, x=x, horizon=horizon, generator=generator, joint=True)
        return TrajectoryMixture(dist["log_pz"], dist["mean"], dist["cov"], dist["joint_cov"]).reshape(*shape)

    def log_prob(self, batch: AgentBatch, future: Tensor, mask: Tensor | None = None, generator: torch.Generator | None = None) -> Tensor:
        """Log-likelihood ``[*b]`` of future positions ``future [*b, T, 2 or 3]`` (headings are
        ignored; ``T`` may be shorter than the batch's horizon), marginalising z with p(z|x):
        ``log sum_z p(z|x) N(y; mu_z, Sigma_z)`` with each latent's joint Gaussian over the
        steps in ``mask [*b, T]`` (default all; the linearised dynamics correlate the steps:
        ``Sigma_z`` is ``[2T, 2T]``, not block-diagonal). No per-step cap (that is a training
        device). Under ``feedback="sample"``
        the density of one random feedback draw (``generator``; see the module doc)."""
        T = future.shape[-2]
        return self.density(batch, horizon=T, generator=generator).log_prob(torch.nan_to_num(future[..., :2]), mask)

    def sample_controls(
        self,
        batch: AgentBatch,
        num_samples: int,
        mode: str = "z_sample",
        gmm_mode: bool = False,
        generator: torch.Generator | None = None,
        x: Tensor | None = None,
    ) -> dict[str, Tensor | None]:
        """The control draws behind :meth:`sample` for a flat batch (``B`` agents, ``N =
        num_samples``, ``T = batch.horizon``): ``controls [B, N, T, 2]`` (heading rate rad/s,
        acceleration m/s^2), ``latents [B, N, T]`` (long: the latent value each sample's control
        at each step came from), ``log_weights [B, N]`` (``per_z`` only, else None), ``x``,
        ``state0 [B, 4]``. Modes and feedback: see :meth:`sample`."""
        if mode in RENAMED_MODES:
            raise ValueError(f"sample mode {mode!r} no longer exists: {RENAMED_MODES[mode]}")
        if mode not in SAMPLE_MODES:
            raise ValueError(f"unknown sample mode {mode!r}; expected one of {SAMPLE_MODES}")
        N, K, T = num_samples, self.num_latents, batch.horizon
        x = self.encode(batch) if x is None else x
        B = x.shape[0]
        log_pz = self.p_z_log_probs(x)
        log_weights = None
        if mode == "z_sample":
            z = torch.multinomial(log_pz.exp(), N, replacement=True, generator=generator)  # [B, N]
        elif mode == "full_dist":
            z = torch.multinomial(log_pz.exp(), N * T, replacement=True, generator=generator).reshape(B, N, T)
        elif mode == "most_likely":
            z = log_pz.argmax(-1, keepdim=True)  # [B, 1]
        else:
            if N > K:
                raise ValueError(f"per_z gives one sample per latent value: num_samples {N} > K = {K}")
            top = log_pz.topk(N, dim=-1)
            z = top.indices
            log_weights = torch.log_softmax(top.values, -1)

        state0, control0 = self.initial_state(batch)
        fed_draws = self.feedback == "sample" and not gmm_mode
        eps = None if gmm_mode else torch.randn((B, N, T, 2), generator=generator, device=x.device, dtype=x.dtype)
        every = torch.arange(K, device=x.device)
        if mode == "full_dist":
            latents = z
            if fed_draws:  # all K streams of a sample, each fed its own draws (Trajectron++); the sample's
                # control at each step is a separate draw of the per-step mixture over the streams (eps)
                stream_noise = torch.randn((B, N * K, T, 2), generator=generator, device=x.device, dtype=x.dtype)
                mu, log_sigma, rho = self.decode(x, every.repeat(N).expand(B, N * K), control0, T, noise=stream_noise)
                pick = z[:, :, None, :].expand(B, N, 1, T)
                mu = mu.reshape(B, N, K, T, 2).gather(2, pick[..., None].expand(-1, -1, -1, -1, 2)).squeeze(2)
                log_sigma = log_sigma.reshape(B, N, K, T, 2).gather(2, pick[..., None].expand(-1, -1, -1, -1, 2)).squeeze(2)
                rho = rho.reshape(B, N, K, T).gather(2, pick).squeeze(2)
            else:  # the K streams are fed their own means: decode once, pick per step
                mu, log_sigma, rho = self.decode(x, every.expand(B, K), control0, T)
                b = torch.arange(B, device=x.device)[:, None, None]
                t = torch.arange(T, device=x.device)
                mu, log_sigma, rho = mu[b, z, t], log_sigma[b, z, t], rho[b, z, t]
        else:
            if mode == "most_likely":
                z = z.expand(B, N)
            latents = z[..., None].expand(B, N, T)
            if fed_draws:  # one stream per sample, fed its own draws
                mu, log_sigma, rho = self.decode(x, z, control0, T, noise=eps)
            elif mode == "most_likely":
                mu, log_sigma, rho = self.decode(x, z[:, :1], control0, T)
                mu, log_sigma, rho = mu.expand(B, N, T, 2), log_sigma.expand(B, N, T, 2), rho.expand(B, N, T)
            else:  # a stream fed its own means depends on (agent, z) only: each distinct pair decoded once
                mu, log_sigma, rho = self._decode_distinct(x, z, control0, T)
        controls = mu if gmm_mode else self.draw_controls(mu, log_sigma, rho, eps)
        return {"controls": controls, "latents": latents, "log_weights": log_weights, "x": x, "state0": state0}

    def sample(
        self,
        batch: AgentBatch,
        num_samples: int,
        mode: str = "z_sample",
        gmm_mode: bool = False,
        generator: torch.Generator | None = None,
        density_steps: int = 0,
    ) -> Prediction:
        """``num_samples`` futures per agent over ``batch.horizon`` steps of ``batch.dt``.

        Modes (``N = num_samples``):

        - ``"z_sample"`` (default): each sample draws one ``z ~ p(z|x)`` and a whole trajectory
          from that latent's decoder stream (Trajectron++'s ``z_mode=False, full_dist=False``).
          Under ``feedback="mean"`` these are i.i.d. draws of exactly the process whose
          linearisation :meth:`log_prob` scores.
        - ``"full_dist"``: Trajectron++'s default (``full_dist=True``): the K latent streams run
          side by side and at *every step* the control is drawn from the per-step mixture
          ``sum_z p(z|x) N(mu_tz, Sigma_tz)``, i.e. the component is re-drawn i.i.d. from
          ``p(z|x)`` at each step (it changes between consecutive steps with probability
          ``1 - sum_z p(z|x)^2``). Under ``feedback="sample"`` each of a sample's K streams is
          fed its own draws and the sample's control is a separate draw of the per-step mixture
          over the streams (as in Trajectron++'s ``p_y_xz``; K times the decoder work of
          ``z_sample``), under ``"mean"`` each stream is fed its own mean. i.i.d. across samples, but not draws of
          :meth:`log_prob`'s density past the first step (that density is the z_sample process).
        - ``"most_likely"``: every sample uses ``argmax_z p(z|x)`` (Trajectron++'s ``z_mode``).
        - ``"per_z"``: one sample per latent value, the ``N`` most likely values in decreasing
          ``p(z|x)`` (all K distinct values when ``N == K``; ``N > K`` raises). ``log_weights``
          holds ``log p(z|x)`` renormalised over the chosen values.

        ``"full"`` (this project's former name of ``z_sample``) raises a ValueError naming both
        replacements. ``gmm_mode=True`` takes the mean controls instead of a draw, and feeds the
        means back, under either feedback (so ``most_likely`` gives N identical copies; in
        ``full_dist`` the per-step component is still drawn). ``generator`` (on the batch's
        device) makes the draws reproducible. Returns positions ``[*b, N, T, 2]`` and wrapped
        headings ``[*b, N, T]`` in the agent frame; with ``density_steps > 0`` also the model's
        density over that many first steps (the encoding is shared with the samples).

        ``"z_sample"`` / ``"full_dist"`` (and ``most_likely``) carry no ``log_weights`` (i.i.d.);
        ``"per_z"`` marks its samples with ``log_weights`` (not i.i.d.).
        """
        shape = batch.batch_shape
        flat = batch.flatten() if len(shape) != 1 else batch
        N, T = num_samples, flat.horizon
        drawn = self.sample_controls(flat, N, mode=mode, gmm_mode=gmm_mode, generator=generator)
        x, log_weights = drawn["x"], drawn["log_weights"]
        states = unicycle_rollout(drawn["state0"][:, None], drawn["controls"], flat.dt)
        positions = states[..., :2]
        if not gmm_mode and self.pos_std_floor > 0:  # the density's isotropic floor, so samples and log_prob agree
            positions = positions + self.pos_std_floor * torch.randn(positions.shape, generator=generator, device=x.device, dtype=positions.dtype)
        positions = positions.reshape(*shape, N, T, 2)
        headings = wrap_angle(states[..., 2]).reshape(*shape, N, T)
        if log_weights is not None:
            log_weights = log_weights.reshape(*shape, N)
        density = self.density(flat, horizon=density_steps, x=x, generator=generator).reshape(*shape) if density_steps > 0 else None
        return Prediction(positions, headings, log_weights, density)

    def forward(self, batch: AgentBatch, num_samples: int = 20, mode: str = "z_sample", gmm_mode: bool = False) -> Prediction:
        """Same as :meth:`sample`."""
        return self.sample(batch, num_samples, mode=mode, gmm_mode=gmm_mode)


__all__ = ["Trajectron", "EncoderConfig", "LatentConfig", "DecoderConfig", "ScheduleConfig", "TrainingConfig", "MOVED_KEYS",
           "SAMPLE_MODES", "FEEDBACK_MODES", "RENAMED_MODES", "gaussian2d_log_prob", "sigmoid_anneal"]  # gaussian2d_log_prob: from models.density
