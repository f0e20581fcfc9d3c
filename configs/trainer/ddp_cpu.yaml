# Data parallel over CPU processes (gloo), launched like trainer=ddp: `python train.py ...
# trainer=ddp_cpu trainer.devices=2` starts the other processes itself (every mode, evaluation
# included); on a cluster, start one process per rank with torchrun or srun instead.
defaults:
  - default
strategy: ddp
accelerator: cpu
devices: 2
num_nodes: 1
