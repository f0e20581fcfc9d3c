# @package _global_
# The README's main job: build the data store, train the learned predictor with the short
# budget of experiment=train_learned, then evaluate MPF on eval_split with the trained weights
# and print Table 1 (as experiment=evaluate).
defaults:
  - train_learned
  - _self_

task: pipeline
tags: [pipeline]
eval_split: test
