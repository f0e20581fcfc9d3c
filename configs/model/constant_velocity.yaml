# Evaluate constant velocity alone (no trainable parameters: no optimiser; training steps are
# skipped). Use with trainer.validate / trainer.test.
defaults:
  - /predictor@net: constant_velocity
  - _self_

_target_: mpf_train.lit_learned.LearnedPredictorModule
num_samples: 20
sample_mode: full
grad_clip_value: null
num_plot_scenes: 4
optimizer: null
scheduler: null
baselines: {}
