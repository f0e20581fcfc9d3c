# @package _global_
# Train the learned (Trajectron++-style) predictor of model=mpf alone on the DataModule's
# samples and validate it next to the RH and constant-velocity predictors. The default budget
# is short (the main job of the README); the documented recipe for the accuracy figures is in
# the README.
task: train_learned
tags: [learned]

trainer:
  max_epochs: 1
  max_steps: 400
  val_check_interval: 200
  limit_val_batches: 40

data:
  limit_eval_samples: 10240
