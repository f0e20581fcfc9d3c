# Trajectron++-style CVAE (models/trajectron.py): sizes as in Trajectron++.
_target_: models.trajectron.Trajectron
hist_hidden: 32
neigh_hidden: 32
attn_dim: 32
lane_hidden: 32
num_latents: 25
p_hidden: 32
fut_hidden: 32
dec_hidden: 128
hist_dropout: 0.25
hist_noise_std: 0.05
augment: true               # training mode applies the history noise and dropout (in loss, sample, log_prob)
kl_min: 0.07
kl_weight_start: 0.0
kl_weight_final: 100.0
kl_center_step: 400
kl_width_steps: 100
logit_clip_start: 0.05
logit_clip_final: 5.0
logit_clip_center_step: 300
logit_clip_width_steps: 60
mi_weight: 1.0
log_p_yt_max: 6.0
log_sigma_min: -7.0
log_sigma_max: 3.0
pos_std_floor: 0.01
pos_scale: 10.0
vel_scale: 10.0
acc_scale: 3.0
fut_scale: 20.0
speed_scale: 20.0
autocast: null              # bf16 | fp16: encoder and decoder under torch.autocast (outputs float32); accuracy effect: CHANGELOG.md, docs/scale.md
feedback: mean              # mean | sample: what the decoder GRU is fed back (its mean control, or the drawn one as in Trajectron++); measured on val: CHANGELOG.md, docs/predictors.md
