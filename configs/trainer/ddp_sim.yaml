# Data parallel over spawned CPU processes (ddp_spawn): training only (experiment=evaluate needs
# strategy=ddp, trainer=ddp_cpu, since spawned processes cannot hand the per-scene values back).
defaults:
  - default
strategy: ddp_spawn
accelerator: cpu
devices: 2
