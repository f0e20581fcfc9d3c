# @package _global_
# Evaluate the learned predictor (weights from ckpt_path, a checkpoint of
# experiment=train_learned) next to its baselines (constant velocity, RH) on eval_split:
#   python train.py experiment=evaluate ckpt_path=logs/train_learned/runs/<run>/checkpoints/last.ckpt
# The RH and constant-velocity predictors need no checkpoint: model=rh / model=constant_velocity.
# (The fuser, CVaR / MDB and the paper's Table 1 come with the fusion evaluation.)
task: evaluate
tags: [eval]
eval_split: test
ckpt_path: null
