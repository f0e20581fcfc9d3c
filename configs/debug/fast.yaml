# @package _global_
# A very small run: a few batches of each split, one epoch.
trainer:
  max_epochs: 1
  limit_train_batches: 4
  limit_val_batches: 2
  log_every_n_steps: 1
data:
  limit_train_samples: 2048
  limit_eval_samples: 1024
