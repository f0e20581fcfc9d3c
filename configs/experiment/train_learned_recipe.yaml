# @package _global_
# The accuracy recipe of the learned predictor, as measured for the validation curve of docs/predictors.md
# (before the main job's schedule): Adam at 1e-3 with the per-step exponential decay, the KL
# weight centred at step 250 (width 50: 99.9 % of its final value from step ~600) and the logit
# clip at step 200 (width 40: final by ~480), then 3,000 steps at the final weights (about 3
# epochs, 22 min on 2 cores): val minADE flattens at 0.70-0.74 m from step ~2,000 (docs/predictors.md). The
# main job (experiment=train_learned) reaches 0.81 m in 1,000 steps with lr 3e-3 and a cosine.
# Validation every 250 steps gives the curve (val/minADE, val/ADE, ... in TensorBoard and
# metrics.json); the best checkpoint is chosen by val/minADE, last.ckpt holds the final weights.
#   python train.py experiment=train_learned_recipe logger=tensorboard
defaults:
  - train_learned
  - override /scheduler@model.scheduler: exponential

task: train_learned

model:
  optimizer:
    lr: 0.001
  learned:
    schedules:
      kl_center_step: 250
      kl_width_steps: 50
      logit_clip_center_step: 200
      logit_clip_width_steps: 40

trainer:
  max_epochs: 3               # 1,078 batches per epoch on the default data
  max_steps: 3000
  val_check_interval: 250
  limit_val_batches: 40
