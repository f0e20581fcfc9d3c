# Trains the Trajectron++-style CVAE (configs/predictor/trajectron.yaml) alone and evaluates
# it next to the baselines (configs/predictor/*.yaml; logged as val_<name>/...): constant
# velocity (cv) and the rule-hierarchy predictor (rh). Drop one with `~model.baselines.rh`;
# change the RH hierarchy with `rules@model.baselines.rh.hierarchy=no_speed_limit`.
defaults:
  - /predictor@net: trajectron
  - /predictor@baselines.cv: constant_velocity
  - /predictor@baselines.rh: rh
  - _self_

_target_: mpf_train.lit_learned.LearnedPredictorModule
num_samples: 20
sample_mode: full
grad_clip_value: 1.0
num_plot_scenes: 4

optimizer:
  _target_: torch.optim.Adam
  _partial_: true
  lr: 0.001

scheduler:
  _target_: torch.optim.lr_scheduler.ExponentialLR
  _partial_: true
  gamma: 0.9999

