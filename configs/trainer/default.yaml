_target_: lightning.pytorch.trainer.Trainer
default_root_dir: ${paths.output_dir}
accelerator: cpu
devices: 1
min_epochs: 1
max_epochs: 1
max_steps: -1
val_check_interval: 1.0
check_val_every_n_epoch: 1
log_every_n_steps: 20
deterministic: true          # CPU: bit-identical training for a seed (measured: no cost); GPU configs relax it
num_sanity_val_steps: 0
