# Trajectron++-style CVAE (models/trajectron.py): sizes as in Trajectron++. Each group is a
# dataclass of models/trajectron_config.py (every field's meaning and unit there):
# model.learned.<group>.<field>, e.g. model.learned.decoder.hidden=64.
_target_: models.trajectron.Trajectron
encoder:                      # x = history LSTM ++ neighbour attention ++ lane attention
  _target_: models.trajectron_config.EncoderConfig
  hist_hidden: 32
  neigh_hidden: 32
  attn_dim: 32
  lane_hidden: 32
  pos_scale: 10.0             # m
  vel_scale: 10.0             # m/s
  acc_scale: 3.0              # m/s^2
  speed_scale: 20.0           # m/s
latent:                       # z: K values, p(z|x), q(z|x,y), the KL floor and the MI weight
  _target_: models.trajectron_config.LatentConfig
  num_latents: 25
  p_hidden: 32
  fut_hidden: 32
  fut_scale: 20.0             # m
  kl_min: 0.07
  mi_weight: 1.0
decoder:                      # the GRU and the Gaussians it emits
  _target_: models.trajectron_config.DecoderConfig
  hidden: 128
  feedback: mean              # mean | sample: what the decoder GRU is fed back (its mean control, or the drawn one as in Trajectron++); measured on val: CHANGELOG.md, docs/predictors.md
  log_sigma_min: -7.0
  log_sigma_max: 3.0
  pos_std_floor: 0.01         # m
schedules:                    # sigmoid annealing, in optimiser steps
  _target_: models.trajectron_config.ScheduleConfig
  kl_weight_start: 0.0
  kl_weight_final: 100.0
  kl_center_step: 400
  kl_width_steps: 100
  logit_clip_start: 0.05
  logit_clip_final: 5.0
  logit_clip_center_step: 300
  logit_clip_width_steps: 60
training:                     # what training mode adds, and the loss's per-step cap
  _target_: models.trajectron_config.TrainingConfig
  hist_dropout: 0.25
  hist_noise_std: 0.05
  augment: true               # training mode applies the history noise and dropout (in loss, sample, log_prob)
  log_p_yt_max: 6.0
autocast: null                # bf16 | fp16: encoder and decoder under torch.autocast (outputs float32); accuracy effect: CHANGELOG.md, docs/scale.md
