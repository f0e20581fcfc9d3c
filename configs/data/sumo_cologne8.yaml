# SUMO on the real Cologne network of sumo-rl's RESCO set (the embedded default).
# Splits are disjoint windows of simulated time (seconds after the .sumocfg begin), with
# 60 s gaps (> history + future), so no frame is shared between splits.
# Larger recipe: data.source.network=ingolstadt21 (4,281 vehicles, 2.1 M agent-steps / hour).
_target_: mpf_train.data.datamodule.MPFDataModule
source:
  _target_: mpf_train.data.sumo.SumoSource
  network: cologne8
  net_file: null
  route_files: null
  begin: null
  duration: 3600.0
  step_length: 0.1
  dt: 0.5
  splits:
    train: [0.0, 2400.0]
    val: [2460.0, 3000.0]
    test: [3060.0, 3600.0]
  seed: ${seed}
  lanechange_duration: 3.0
  sigma: 0.5
  speed_dev: 0.1
  obs_noise_std: 0.05
  max_accel: 9.0
  jump_slack: 1.0
  default_speed_limit: 13.89
  # other drivers and traffic (the shifted test sets of experiment=shift_suite, configs/shift/):
  car_follow_model: null    # SUMO --carfollow.model (IDM, EIDM, W99, ...); null: Krauss
  lane_change: null         # lane-change parameters on every vehicle, e.g. {lcSpeedGain: 10, lcAssertive: 5}
  lateral_resolution: null  # m: the sublane model (then lanechange_duration does not apply)
  demand_scale: 1.0         # SUMO --scale: the route files' demand times this
  truck_share: 0.0          # fraction of the cars given a truck's vehicle type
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
