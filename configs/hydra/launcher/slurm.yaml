# @package hydra.launcher
# A SLURM cluster through hydra-submitit-launcher (`pip install -e '.[sweep]'`): each job of a
# multirun becomes one SLURM job (an array, at most array_parallelism at a time), e.g. the eta
# sweep on the validation split:
#   python train.py experiment=evaluate hparams_search=eta_sweep hydra/launcher=slurm \
#       hydra.launcher.partition=<partition> ckpt_path=<checkpoint of train_learned>
# One job on several GPUs (Lightning reads the SLURM environment): set tasks_per_node equal to
# the devices, e.g. hydra.launcher.tasks_per_node=4 hydra.launcher.gpus_per_node=4 trainer=ddp
# trainer.devices=4. hydra/launcher=submitit_local runs the same jobs on this machine.
defaults:
  - submitit_slurm

partition: null          # your cluster's partition (required by most clusters)
account: null
qos: null
timeout_min: 240
nodes: 1
tasks_per_node: 1
gpus_per_node: 1
cpus_per_task: 8
mem_gb: 32
array_parallelism: 16
setup: []                # shell lines run before each job (module load ..., source .venv/bin/activate)
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
