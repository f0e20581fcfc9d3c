"""The settings of :class:`models.trajectron.Trajectron`, in five groups.

=============  =======================================================  ==========================
group          fields                                                   used by
=============  =======================================================  ==========================
``encoder``    LSTM / attention sizes, input normalisation scales       ``encode`` (the ``x`` of
                                                                        p(z|x), q(z|x,y), decoder)
``latent``     K, the p(z|x) / q(z|x,y) network sizes, future scale,    ``p_z_log_probs``,
               the KL floor and the mutual-information weight           ``q_z_log_probs``, ``loss``
``decoder``    GRU size, feedback, control log-sigma range, position    ``decode``,
               floor                                                    ``future_distribution``,
                                                                        ``sample``
``schedules``  the sigmoid annealing of the KL weight and logit clip    ``annealed`` (``loss``)
``training``   history dropout and noise, whether training mode         ``encode`` (training mode),
               augments, the per-step log-likelihood cap                ``loss``
=============  =======================================================  ==========================

The defaults are Trajectron++'s sizes (and this project's choices where it made one:
``decoder.feedback="mean"``). In the Hydra config each group is a node with its own
``_target_`` (``configs/predictor/trajectron.yaml``: ``model.learned.decoder.hidden``); an
unknown key in a group is an error naming it (the config schema checks it against these
fields, :func:`as_group` when a plain mapping is passed), and a former flat name
(``model.learned.dec_hidden``) is named with its new place (:data:`MOVED_KEYS`).
:func:`groups_from_flat` turns the former flat keyword arguments into the groups.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from models import config_groups
from models.config_groups import moved_keys


@dataclass(frozen=True)
class EncoderConfig:
    """The encoder ``x = history ++ neighbour attention ++ lane attention``.

    Attributes:
        hist_hidden: hidden size of the agent-history LSTM (8 inputs per step); also the query
            size of both attentions.
        neigh_hidden: hidden size of the per-neighbour LSTM (the agent's and the neighbour's
            8-dim states, 16 inputs per step).
        attn_dim: embedding size of the neighbour attention (its part of ``x``).
        lane_hidden: size of the lane-point MLP and of the lane attention (its part of ``x``).
        pos_scale: positions (history, neighbours, lane points) are divided by this (m).
        vel_scale: velocities are divided by this (m/s).
        acc_scale: accelerations are divided by this (m/s^2).
        speed_scale: lane speed limits are divided by this (m/s).
    """

    hist_hidden: int = 32
    neigh_hidden: int = 32
    attn_dim: int = 32
    lane_hidden: int = 32
    pos_scale: float = 10.0
    vel_scale: float = 10.0
    acc_scale: float = 3.0
    speed_scale: float = 20.0

    @property
    def x_dim(self) -> int:
        """The size of the encoding ``x``: ``hist_hidden + attn_dim + lane_hidden``."""
        return self.hist_hidden + self.attn_dim + self.lane_hidden


@dataclass(frozen=True)
class LatentConfig:
    """The categorical latent ``z``: its prior ``p(z|x)``, posterior ``q(z|x, y)`` and their
    loss terms.

    Attributes:
        num_latents: K, the number of latent values (and decoder streams).
        p_hidden: hidden size of the ``p(z|x)`` MLP.
        fut_hidden: hidden size of the bidirectional future LSTM of ``q(z|x, y)`` (2 inputs).
        fut_scale: future positions are divided by this before that LSTM (m).
        kl_min: floor of ``KL(q||p)`` in the loss (nats; free bits).
        mi_weight: weight of the mutual information ``I(x; z)`` of ``p(z|x)`` in the loss.
    """

    num_latents: int = 25
    p_hidden: int = 32
    fut_hidden: int = 32
    fut_scale: float = 20.0
    kl_min: float = 0.07
    mi_weight: float = 1.0


@dataclass(frozen=True)
class DecoderConfig:
    """The GRU decoder and the Gaussians it emits.

    Attributes:
        hidden: hidden size of the ``GRUCell(K + x + 2 -> hidden)``.
        feedback: ``"mean"`` or ``"sample"``: what the GRU is fed back (its own mean control,
            or the control drawn, as in Trajectron++); not saved with the weights.
        log_sigma_min, log_sigma_max: range of the controls' log standard deviations (log of
            rad/s and m/s^2).
        pos_std_floor: std of the isotropic position noise added to every step's Gaussian and
            to every sample (m); keeps the covariances invertible at zero speed.
    """

    hidden: int = 128
    feedback: str = "mean"
    log_sigma_min: float = -7.0
    log_sigma_max: float = 3.0
    pos_std_floor: float = 0.01


@dataclass(frozen=True)
class ScheduleConfig:
    """The two sigmoid schedules of the loss, in optimiser steps: ``start + (final - start) *
    sigmoid((step - center_step) / width_steps)``.

    Attributes:
        kl_weight_start, kl_weight_final: the KL term's weight before and after the ramp.
        kl_center_step, kl_width_steps: where the KL ramp is half way, and its width (steps).
        logit_clip_start, logit_clip_final: the latent logits' clip before and after the ramp.
        logit_clip_center_step, logit_clip_width_steps: the same for the logit clip (steps).
    """

    kl_weight_start: float = 0.0
    kl_weight_final: float = 100.0
    kl_center_step: float = 400.0
    kl_width_steps: float = 100.0
    logit_clip_start: float = 0.05
    logit_clip_final: float = 5.0
    logit_clip_center_step: float = 300.0
    logit_clip_width_steps: float = 60.0

    @property
    def kl_weight(self) -> tuple[float, float, float, float]:
        """``(start, final, center, width)`` of the KL weight."""
        return (self.kl_weight_start, self.kl_weight_final, self.kl_center_step, self.kl_width_steps)

    @property
    def logit_clip(self) -> tuple[float, float, float, float]:
        """``(start, final, center, width)`` of the logit clip."""
        return (self.logit_clip_start, self.logit_clip_final, self.logit_clip_center_step, self.logit_clip_width_steps)


@dataclass(frozen=True)
class TrainingConfig:
    """What training mode does beyond evaluation mode, and the loss's per-step cap.

    Attributes:
        hist_dropout: dropout probability on the history encoding (training mode).
        hist_noise_std: std of the Gaussian noise added to the normalised agent and neighbour
            history inputs (training mode; 0 disables).
        augment: whether training mode applies that noise and the dropout at all (in ``loss``,
            ``sample`` and ``log_prob`` alike); fine-tuning through the fuser can switch them
            off without leaving training mode.
        log_p_yt_max: cap of each step's log-likelihood in the training loss (nats).
    """

    hist_dropout: float = 0.25
    hist_noise_std: float = 0.05
    augment: bool = True
    log_p_yt_max: float = 6.0


#: the groups, by the name of the :class:`models.trajectron.Trajectron` argument taking them
GROUPS: dict[str, type] = {
    "encoder": EncoderConfig,
    "latent": LatentConfig,
    "decoder": DecoderConfig,
    "schedules": ScheduleConfig,
    "training": TrainingConfig,
}

#: the former flat keyword arguments (and config keys) -> their place in the groups
MOVED_KEYS: dict[str, str] = moved_keys(GROUPS, renamed={"dec_hidden": "decoder.hidden"})


def as_group(value: Any, name: str) -> Any:
    """The group ``name`` (a key of :data:`GROUPS`) from ``value``: ``None`` (the defaults),
    an instance of its class, or a mapping of its fields (an unknown key is a ``TypeError``
    naming it, and where it is a former flat name, its new place)."""
    return config_groups.as_group(value, name, GROUPS, "Trajectron", MOVED_KEYS)


def groups_from_flat(**flat: Any) -> dict[str, Any]:
    """The keyword arguments of :class:`models.trajectron.Trajectron` (its groups, and
    ``autocast``) from the former flat ones (``dec_hidden=64`` -> ``decoder=DecoderConfig(hidden=64)``);
    an unknown name is a ``TypeError`` naming it."""
    if unknown := [k for k in flat if k not in MOVED_KEYS and k != "autocast"]:
        key = unknown[0]
        raise TypeError(f"Trajectron: unknown setting {key!r}: " + config_groups.hint(key, set(MOVED_KEYS) | {"autocast"}, {}))
    return config_groups.groups_from_flat(flat, GROUPS, MOVED_KEYS)


__all__ = ["EncoderConfig", "LatentConfig", "DecoderConfig", "ScheduleConfig", "TrainingConfig", "GROUPS", "MOVED_KEYS",
           "as_group", "groups_from_flat"]
