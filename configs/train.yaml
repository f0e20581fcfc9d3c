# Main config. Pick a mode with `experiment=...` (prepare_data, train_learned).
defaults:
  - _self_
  - data: sumo_cologne8
  - model: trajectron
  - trainer: default
  - callbacks: default
  - logger: tensorboard
  - paths: default
  - hydra: default
  - experiment: null
  - debug: null

# what run() does: prepare_data | train_learned
task: train_learned
task_name: ${task}
tags: []
seed: 42
train: true
test: false
# resume a run (full trainer state) from this checkpoint
ckpt_path: null
# number of scene plots written by prepare_data
num_scene_plots: 2
