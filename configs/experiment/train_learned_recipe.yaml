# @package _global_
# The accuracy recipe of the learned predictor. The main job (experiment=train_learned) stops at
# 400 steps, the centre of the default KL annealing (kl_center_step 400, width 100: weight 50 of
# 100). The recipe anneals earlier and trains past it: KL weight centred at step 250 (width 50:
# 99.9 % of its final value from step ~600) and the logit clip at step 200 (width 40: final by
# ~480), then trains at the final weights to 3,000 steps (about 3 epochs, 22 min on 2 cores;
# 7.5 times the main job): val minADE flattens at 0.70-0.74 m from step ~2,000 (README).
# Validation every 250 steps gives the curve (val/minADE, val/ADE, ... in TensorBoard and
# metrics.json); the best checkpoint is chosen by val/minADE, last.ckpt holds the final weights.
#   python train.py experiment=train_learned_recipe logger=tensorboard
defaults:
  - train_learned

task: train_learned
tags: [learned, recipe]

model:
  learned:
    kl_center_step: 250
    kl_width_steps: 50
    logit_clip_center_step: 200
    logit_clip_width_steps: 40

trainer:
  max_epochs: 3               # 1,078 batches per epoch on the default data
  max_steps: 3000
  val_check_interval: 250
  limit_val_batches: 40
