# @package _global_
# A very small run: a few batches of each split, one epoch, validation at its end.
trainer:
  max_epochs: 1
  max_steps: -1
  limit_train_batches: 4
  limit_val_batches: 2
  val_check_interval: 1.0
  log_every_n_steps: 1
data:
  limits:
    limit_train_samples: 2048
    limit_eval_samples: 1024
