# Your own data: tracks + lanes as Parquet (schema: docs/data_format.md).
# data.path: a folder with tracks.parquet + lanes.parquet, or with one sub-folder per split.
_target_: mpf_train.data.datamodule.MPFDataModule
path: ???
source:
  _target_: mpf_train.data.files_source.FilesSource
  path: ${data.path}
  dt: 0.5
  default_split: test
  split_fractions: null
  default_extent: [4.5, 1.9]
  default_speed_limit: 13.89
  default_lane_width: 3.5
  lane_radius: 20.0
  min_lane_coverage: 0.5
  allowed_splits: [train, val, test]  # other split names in the files are an error
  time_tol: 0.25            # a timestamp may be this fraction of the time step off its frame (jitter)
  max_time_gap: 300.0       # s: a recording with no row for longer is an error (stray timestamp)
  max_dense_factor: 1000.0  # frames x agents of a recording may be at most this many times its rows
  max_lane_gap: 5000.0      # m: lanes this far from the rest of their map are an error (degrees?)
  name: null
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
