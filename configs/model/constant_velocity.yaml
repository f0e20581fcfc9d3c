# Constant-velocity extrapolation: no trainable parameters, so no optimiser; use it with
# trainer.validate / trainer.test (an evaluation run). A fit with it skips every training step.
_target_: mpf_train.lit_learned.LearnedPredictorModule
num_samples: 20
sample_mode: full
grad_clip_value: null
num_plot_scenes: 4

net:
  _target_: models.constant_velocity.ConstantVelocity
  stop_speed: 0.5

optimizer: null
scheduler: null
baselines: {}
