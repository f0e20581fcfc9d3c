# @package _global_
# The README's main job: build the data store, train the learned predictor with the short
# budget of experiment=train_learned, then evaluate MPF on eval_split with the trained weights
# and print Table 1 (as experiment=evaluate).
defaults:
  - train_learned
  - /fuser_selection: val_grid
  - _self_

task: pipeline
eval_split: test

# The fuser's settings chosen on the validation split only (configs/fuser_selection/val_grid.yaml),
# used for a second Table 1 of the test split (chosen/), next to the paper's settings (the run folder).
