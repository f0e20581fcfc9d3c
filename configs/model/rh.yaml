# Evaluate the rule-hierarchy predictor alone (nothing is trained in this wrapper: its
# temperature and rule scales are learnable for the end-to-end fine-tuning mode).
defaults:
  - /predictor@net: rh
  - _self_

_target_: mpf_train.lit_learned.LearnedPredictorModule
num_samples: 20
sample_mode: null
grad_clip_value: null
num_plot_scenes: 4
optimizer: null
scheduler: null
baselines: {}
