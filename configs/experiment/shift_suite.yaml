# @package _global_
# Robustness under distribution shift (mpf_train/shift_suite.py): one checkpoint and the fuser
# setting chosen on the in-distribution val split (configs/fuser_setting/chosen.yaml), evaluated
# unchanged on every test set of shift.shifts (configs/shift/default.yaml: other drivers on the
# training network, other RESCO networks; add your own data there). Writes robustness.md,
# shift_results.json and robustness.png to the run folder, each shift's Table 1 to shifts/<name>/:
#   python train.py experiment=shift_suite ckpt_path=<main job's run>/checkpoints/last.ckpt
# Three predictors fused, the fuser chosen on the reference data's val split first (the main job's
# criterion and grid, configs/fuser_selection/val_grid.yaml), e.g. with the energy score:
#   python train.py experiment=shift_suite ckpt_path=... 'model.fused=[learned,rh,cv]' shift.select_fuser=true \
#     performance_metric@model.fuser.performance_metric=energy
defaults:
  - /fuser_setting@model.fuser: chosen
  - /shift: default
  - /fuser_selection: val_grid  # read only with shift.select_fuser=true
  - _self_

task: shift_suite
ckpt_path: null
evaluation:
  # the predictors' samples of every shift, kept across runs: a rerun with another fuser setting
  # runs only the fuser (a change of the data, checkpoint or predictors makes new ones)
  prediction_cache: ${paths.data_dir}/prediction_cache
