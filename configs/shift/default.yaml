# The default robustness suite of experiment=shift_suite (mpf_train/shift_suite.py; docs/results.md).
# Each shift is a test set: `data` (a configs/data name; null: the run's own data config) plus
# `overrides` (command-line style, keys from the root), evaluated with the run's checkpoint and
# fuser, unchanged. `checks` say what the shift changes: a statistic of the shifted split's store
# (dataset_stats.json; SUMO's sumo_* counts: mpf_train/data/sumo.py RECORDED_FACTS), divided by
# `per`, relative: divided by the same on the reference shift, within [min, max].
# Add your own in a few lines, e.g. a folder of your tracks (docs/data_format.md):
#   my_city: {description: my recordings, data: files, overrides: [data.path=/data/my_city], split: test}
# or on the command line: '+shift.shifts.my_city={data: files, overrides: [data.path=/data/my_city]}'
split: test                # the split of every shift (a shift's own `split` wins)
reference: in_distribution # evaluated first; the relative checks compare with it (null: none)
limit_eval_episodes: 150   # agent tracks per shift, evenly spread (null: all): the suite's time budget
figures_per_shift: false   # each shift's Table-1 figures (violins, beliefs, samples) in shifts/<name>/
strict: false              # a failed check stops the suite (false: it is flagged and recorded)
select_fuser: false        # true: choose the fuser on the reference's val split first (fuser_selection), not chosen.yaml
shifts:
  in_distribution:
    description: the training network's test window, as trained (no shift)
    data: null
  idm:
    description: "car following: IDM instead of Krauss"
    data: null
    overrides: [data.source.car_follow_model=IDM]
    checks:
      - {stat: sumo_vehicles_car_follow_IDM, per: sumo_vehicles, min: 1.0}
  wiedemann:
    description: "car following: Wiedemann 99 (W99) instead of Krauss"
    data: null
    overrides: [data.source.car_follow_model=W99]
    checks:
      - {stat: sumo_vehicles_car_follow_W99, per: sumo_vehicles, min: 1.0}
  imperfect:
    description: "more imperfect drivers: sigma 0.9 (0.5), speed deviation 0.25 (0.1)"
    data: null
    overrides: [data.source.sigma=0.9, data.source.speed_dev=0.25]
    checks:
      - {stat: sumo_sigma_sum, per: sumo_vehicles_with_sigma, min: 0.89, max: 0.91}
      - {stat: sumo_speed_factor_dev_sum, per: sumo_vehicles, relative: true, min: 1.8}
  aggressive_lane_change:
    description: "aggressive lane changing: LC2013 lcSpeedGain 10, lcAssertive 5, lcKeepRight 0, lcCooperative 0"
    data: null
    overrides: ["data.source.lane_change={lcSpeedGain: 10, lcAssertive: 5, lcKeepRight: 0, lcCooperative: 0}"]
    checks:
      - {stat: sumo_lc_assertive_sum, per: sumo_vehicles, min: 4.99, max: 5.01}
      - {stat: sumo_lane_changes, per: agent_steps, relative: true, min: 1.1}
  sublane:
    description: "the sublane model (lateral resolution 0.8 m, SL2015) instead of lane changes of 3 s"
    data: null
    overrides: [data.source.lateral_resolution=0.8]
    checks:
      - {stat: sumo_sublane_runs, min: 1}
  heavy_traffic:
    description: "heavier traffic: demand x 1.6"
    data: null
    overrides: [data.source.demand_scale=1.6]
    checks:
      - {stat: sumo_vehicles, per: duration_s, relative: true, min: 1.3}
  trucks:
    description: "30 % of the cars are trucks (7.1 m long, accel 1.3 m/s^2)"
    data: null
    overrides: [data.source.truck_share=0.3]
    checks:
      - {stat: sumo_vehicles_truck, per: sumo_vehicles, min: 0.25, max: 0.35}
  ingolstadt7:
    description: "another place: RESCO ingolstadt7 (7 signalised intersections in Ingolstadt)"
    data: null
    overrides: [data.source.network=ingolstadt7, data.source.duration=1740, "~data.source.splits.train",
                "~data.source.splits.val", "data.source.splits.test=[1200,1740]"]
  cologne3:
    description: "another place: RESCO cologne3 (3 intersections of another part of Cologne)"
    data: null
    overrides: [data.source.network=cologne3, data.source.duration=1740, "~data.source.splits.train",
                "~data.source.splits.val", "data.source.splits.test=[1200,1740]"]
  grid4x4:
    description: "another place: RESCO grid4x4 (a synthetic 4 x 4 grid of signalised intersections)"
    data: null
    overrides: [data.source.network=grid4x4, data.source.duration=1740, "~data.source.splits.train",
                "~data.source.splits.val", "data.source.splits.test=[1200,1740]"]
