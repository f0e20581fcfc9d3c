# INTERACTION (multi-agent prediction layout) through trajdata 1.4.0 (trajdata extra; lanelet2 included).
# data_dir: the folder with train/, val/ (<NAME>_<split>.csv) and maps/ (<NAME>.osm).
# INTERACTION cases are 4 s long (8 frames at 0.5 s): 1 s of history and 2.5 s of future fit,
# not the paper's 4 s horizon. INTERACTION's own test set has no futures, so its val set is the
# test split, and model selection uses a held-out 10 % of the training scenes (split val, a
# fixed seeded choice of scenes): val and test never share a scene.
_target_: mpf_train.data.datamodule.MPFDataModule
# set on the command line: data.data_dir=/path/to/dataset
data_dir: ???
source:
  _target_: mpf_train.data.trajdata_source.TrajdataSource
  name: trajdata_interaction
  desired_data:
    train: [interaction_multi-train]
    test: [interaction_multi-val]
  holdout:
    val: {from: train, fraction: 0.1}
  data_dirs:
    interaction_multi: ${data.data_dir}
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
  history_steps: 2
  horizon: 5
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
