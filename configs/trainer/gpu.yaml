defaults:
  - default
accelerator: gpu
devices: 1
# CUDA kernels without a deterministic implementation would raise under `true`; "warn" prefers
# the deterministic ones and warns about the rest
deterministic: warn
