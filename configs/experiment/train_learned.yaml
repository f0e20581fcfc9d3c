# @package _global_
# Train the learned (Trajectron++-style) predictor of model=mpf alone on the DataModule's
# samples and validate it next to the RH and constant-velocity predictors. The main job's
# budget (README): 1,000 Adam steps of 256 samples, learning rate 3e-3 (Trajectron++'s) decayed
# by a cosine to 3e-5 at the last step, the KL weight annealed early (centre step 250, width 50:
# final from step ~500) and the logit clip with it (centre 200, width 40); validation every 250
# steps. experiment=train_learned_recipe trains longer.
defaults:
  - override /scheduler@model.scheduler: cosine

task: train_learned

model:
  optimizer:
    lr: 0.003
  learned:
    schedules:
      kl_center_step: 250
      kl_width_steps: 50
      logit_clip_center_step: 200
      logit_clip_width_steps: 40

trainer:
  max_epochs: 1
  max_steps: 1000
  val_check_interval: 250
  limit_val_batches: 40

data:
  limits:
    limit_eval_samples: 10240
