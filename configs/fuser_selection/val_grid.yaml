# @package fuser_selection
# The fuser's settings chosen on the validation split only, from one pass of the predictors over
# it (a prediction cache): every combination below is evaluated from the cache (seconds each) and
# the one with the lowest MDB of MPF over all rows (the static mixture and constant velocity
# included: a setting must beat holding the belief at b0) is used on the test split.
# Used by experiment=pipeline (the main job) and experiment=shift_suite shift.select_fuser=true.
split: val
grid:
  update: [paper, likelihood]
  eta: [0.1, 0.4, 0.7, 1.0]
  gamma: [0.0, 0.02, 0.1]
  scale: [1.0, 4.0]
