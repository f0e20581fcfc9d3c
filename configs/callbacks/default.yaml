model_checkpoint:
  _target_: lightning.pytorch.callbacks.ModelCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
  filename: "epoch_{epoch:03d}-minADE_{val/minADE:.3f}"
  monitor: val/minADE
  mode: min
  save_last: false           # last.ckpt: the last_checkpoint callback (always the latest weights)
  save_top_k: 1
  auto_insert_metric_name: false
last_checkpoint:
  _target_: mpf_train.callbacks.LastCheckpoint
  dirpath: ${paths.output_dir}/checkpoints
progress_bar:
  _target_: mpf_train.callbacks.StepsProgressBar   # TQDM; the epoch's total counts max_steps
  refresh_rate: 20
lr_monitor:
  _target_: lightning.pytorch.callbacks.LearningRateMonitor
  logging_interval: step
