# nuPlan-mini through trajdata 1.4.0 (needs the trajdata extra + nuplan-devkit; docs/real_datasets.md).
# data_dir: .../nuplan/dataset/nuplan-v1.1 (with mini/*.db; maps in .../nuplan/dataset/maps).
_target_: mpf_train.data.datamodule.MPFDataModule
# set on the command line: data.data_dir=/path/to/dataset
data_dir: ???
source:
  _target_: mpf_train.data.trajdata_source.TrajdataSource
  name: trajdata_nuplan_mini
  desired_data:
    train: [nuplan_mini-mini_train]
    val: [nuplan_mini-mini_val]
    test: [nuplan_mini-mini_test]
  data_dirs:
    nuplan_mini: ${data.data_dir}
  dt: 0.5
  cache_location: ${paths.data_dir}/trajdata_cache
  scene_fraction: null
  max_scenes: null
  seed: 0
  default_speed_limit: 13.89
  default_lane_width: 3.5
  default_extent: [4.5, 1.9]
  lane_radius: 20.0
  min_lane_coverage: 0.5
  map_margin: 100.0
  num_workers: 0
  rebuild_cache: false
store_dir: ${paths.data_dir}/store
store:
  history_steps: 4
  horizon: 8
  min_history_steps: 1
  max_episode_len: 40
  segment_length: 20.0
  lane_points: 10
  max_successors: 4
  lane_radius: 50.0
  lane_forward_offset: 15.0
  grid_cell: 10.0
  grid_candidates: 64
sample:
  max_neighbors: 16
  neighbor_radius: 30.0
  max_lanes: 48
verify_cache: true
# how the data is served, in groups (mpf_train/data/datamodule_config.py: every field's meaning there)
loader:
  _target_: mpf_train.data.datamodule_config.DataLoaderConfig
  batch_size: 256             # the global training batch (each of W processes takes 1/W)
  eval_batch_size: 256
  episodes_per_batch: 16
  num_workers: 0
  pin_memory: false
  seed: ${seed}
limits:                       # n items evenly spread over the split (null: all)
  _target_: mpf_train.data.datamodule_config.DataLimitsConfig
  limit_train_samples: null
  limit_eval_samples: null
  limit_eval_episodes: null   # evaluate (MPF over episodes): n episodes evenly spread over the split
episodes:
  _target_: mpf_train.data.datamodule_config.DataEpisodesConfig
  train_windows: null         # finetune_fuser: train on windows of this many steps of the training episodes
  windows_per_batch: 32
  episode_validation: false   # validate on episodes (MPF) instead of sample batches
  eval_episodes: track        # evaluate: MPF over each agent's whole track (the belief restarts where a track starts); piece: the store's episodes (cut at store.max_episode_len)
