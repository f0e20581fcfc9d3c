_target_: lightning.pytorch.trainer.Trainer
default_root_dir: ${paths.output_dir}
accelerator: cpu
devices: 1
min_epochs: 1
max_epochs: 1
max_steps: -1
# Trajectron++ clips gradient values at 1.0
gradient_clip_val: 1.0
gradient_clip_algorithm: value
val_check_interval: 1.0
check_val_every_n_epoch: 1
log_every_n_steps: 20
deterministic: false
num_sanity_val_steps: 0
