# @package _global_
# The README's main job: build the data store, train the learned predictor with the short
# budget of experiment=train_learned, then evaluate MPF on eval_split with the trained weights
# and print Table 1 (as experiment=evaluate).
defaults:
  - train_learned
  - _self_

task: pipeline
eval_split: test

# The fuser's settings chosen on the validation split only, from one pass of the predictors over
# it (a prediction cache in the run folder): every combination below is evaluated from the cache
# (seconds each) and the one with the lowest MDB of MPF over all rows (the static mixture and
# constant velocity included: a setting must beat holding the belief at b0) is used for a second
# Table 1 of the test split (chosen/), next to the paper's settings (the run folder).
fuser_selection:
  split: val
  grid:
    update: [paper, likelihood]
    eta: [0.1, 0.4, 0.7, 1.0]
    gamma: [0.0, 0.02, 0.1]
    scale: [1.0, 4.0]
