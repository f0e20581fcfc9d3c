# @package _global_
# Build (or reuse) the dataset store, print its statistics (like the paper's Table 2),
# write them as JSON and save scene plots to the run's output folder.
task: prepare_data
