# @package _global_
# Fine-tune end to end through the fuser (mpf_train/module.py, model.finetune.train_mode: fused): the negative
# log-likelihood of the ground-truth futures under the fused mixture, -log sum_m b_m p_m(y), on
# windows of the training episodes (the belief carried over each window from b0), plus the
# learned predictor's own loss as a regulariser, backpropagated into the learned predictor, the
# RH temperature / importance weight / branch prior / rule scales / density spread and the fuser's eta / gamma /
# scale of Gamma. Starts from the learned weights of a train_learned checkpoint:
#   python train.py experiment=finetune_fuser model.finetune.learned_init=logs/.../checkpoints/last.ckpt
# Freeze groups with model.finetune.train_groups=[fuser] (etc.); resume with ckpt_path=.../last.ckpt.
# Evaluate the result with experiment=evaluate ckpt_path=<this run>/checkpoints/last.ckpt (a
# fine-tuned checkpoint loads every predictor and the fuser), or both side by side with
# experiment=compare_finetune. The fuser starts from the setting chosen on val
# (configs/fuser_setting/chosen.yaml).
defaults:
  - /fuser_setting@model.fuser: chosen
  - _self_

task: finetune_fuser

model:
  finetune:
    train_mode: fused
    learned_init: ???
    elbo_weight: 0.1
    train_groups: [learned, rh, fuser]
    scalar_lr: 0.01
  optimizer:
    lr: 0.0003

data:
  episodes:
    train_windows: 8
    windows_per_batch: 32
    episode_validation: true
  limits:
    limit_eval_episodes: 300

trainer:
  max_epochs: 1
  max_steps: 300
  val_check_interval: 100
  limit_val_batches: 1.0

callbacks:
  model_checkpoint:
    monitor: val_mpf/minADE
    filename: "step_{step:06d}-mpf_minADE_{val_mpf/minADE:.3f}"
