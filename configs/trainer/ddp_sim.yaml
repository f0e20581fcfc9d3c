# Simulated DDP on CPU processes (for tests of multi-process code paths).
defaults:
  - default
strategy: ddp_spawn
accelerator: cpu
devices: 2
