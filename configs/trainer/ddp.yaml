# Multi-GPU data parallel; do not combine with hydra multirun (one process per sweep job).
defaults:
  - default
strategy: ddp
accelerator: gpu
devices: 2
num_nodes: 1
sync_batchnorm: false
deterministic: warn
