# Argoverse 2 motion forecasting, read natively from its scenario folders (docs/real_datasets.md).
# data_dir: the folder with train/ and val/ (and test/), each holding <scenario_id>/ with
# scenario_<scenario_id>.parquet and log_map_archive_<scenario_id>.json.
# Each scenario is one recording with its own map: 11 s at 10 Hz, resampled to dt on the grid
# through timestep 49 (AV2's last observed step): 22 frames at 0.5 s (timesteps 4, 9, ..., 109),
# frames 0-9 in AV2's 5 s observed part, frames 10-21 in its 6 s future. The focal track is the
# prediction target; every other track is a neighbour only.
# AV2's test folder has no futures, so AV2's val is the test split and model selection uses a
# held-out 10 % of the training scenarios (split val): val and test never share a scenario.
# The store keeps the default data's 2 s of history and 4 s of future (history_steps 4, horizon 8),
# so a model trained on another data config evaluates here unchanged: each focal track gives 13
# samples (frames 1-13). AV2's own protocol (5 s observed, 6 s predicted, one sample at
# timestep 49): data.store.history_steps=9 data.store.min_history_steps=9 data.store.horizon=12.
_target_: mpf_train.data.datamodule.MPFDataModule
# set on the command line: data.data_dir=/path/to/av2/motion-forecasting
data_dir: ???
source:
  _target_: mpf_train.data.av2_source.Av2Source
  data_dir: ${data.data_dir}
  dt: 0.5                   # a whole multiple of AV2's 0.1 s (subsampled, never interpolated)
  folders:
    train: train
    test: val
  holdout:
    val: {from: train, fraction: 0.1}
  targets: focal            # focal | scored (focal + AV2's scored tracks) | all
  max_scenarios: null       # per AV2 folder: a seeded subset for quick runs
  scenario_fraction: null
  seed: 0
  current_timestep: 49
  lane_types: [VEHICLE, BUS, BIKE]
  default_speed_limit: 13.89  # AV2 maps have no speed limits (counted)
  default_lane_width: 3.5
  extents: {}               # {object_type: [length, width]} over the built-in defaults (AV2 has no extents)
  lane_radius: 20.0
  min_lane_coverage: 0.5
  name: av2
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
