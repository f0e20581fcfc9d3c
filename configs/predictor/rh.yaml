# Rule-hierarchy (RH) predictor: lane choice, spline trajectory tree, rule hierarchy,
# Boltzmann distribution over the branches (models/rh_predictor.py).
#
# The hierarchy comes from the config group `rules` (configs/rules/*.yaml), composed into
# `hierarchy`. Pick another one on the command line with
#     python train.py rules@model.rh.hierarchy=no_speed_limit
# or add a file to configs/rules/ (reorder / drop / add rules there, no code change). From
# Python, RHPredictor(hierarchy="configs/rules/no_speed_limit.yaml") takes a path as well.
# The other settings are in groups, one per step of the pipeline; each group is a dataclass of
# models/rh_config.py (every field's meaning and unit there): model.rh.<group>.<field>, e.g.
# model.rh.boltzmann.temperature=0.5, model.rh.tree.max_children=6.
# This node builds the bare nn.Module (tensors in, Prediction out).
defaults:
  - /rules@hierarchy: default
  - _self_

_target_: models.rh_predictor.RHPredictor
_convert_: all

route:                        # the lane choice and the route hypotheses (LaneRouter)
  _target_: models.rh_config.RouteConfig
  num_lane_hypotheses: 2      # 1 = the paper; > 1 plans along the branches at forks ahead (successors by heading
                              # continuity). Val, 200 episodes, with the former tree and prior: 1 / 2 / 3 give ADE 2.319 / 2.341 / 2.340 m, minADE
                              # 1.232 / 1.204 / 1.196 m: 2 takes most of the minADE gain at two thirds of 3's cost
  depth: 6                    # lane segments followed from the chosen one
  num_points: 32              # resampled route points
  back: 5.0                   # m of route kept behind the agent
  lane_max_distance: 4.0      # m, lanes farther are out of reach (lane-free tree)
  lane_max_heading: 0.8       # rad, lanes misoriented by more are out of reach
  lane_heading_weight: 2.0    # m/rad in the lane choice score distance + w |heading diff|
tree:                         # the spline tree's shape and candidate terminals (SplineTree)
  _target_: models.rh_config.RHTreeConfig
  num_stages: 2
  max_children: 10            # per node (int or one per stage): K = 10 x 10 = 100 leaves
  lane_accels: [-3.0, -1.5, -0.5, 0.0, 0.5, 1.0, 2.0]  # m/s^2 (the reference tree: -1, 0, 1). Chosen on train by the
                              # fitted objective (boltzmann.branch_prior): 4.76 m against 4.89 for [-3, -1.5, -0.5, 0, 0.5, 1.5]
                              # and 5.58 for the former [-1, -0.5, 0, 0.5, 1] (records docs/calibration/alternatives/*.json):
                              # real traffic brakes harder than 1 m/s^2 at junctions
  lane_changes: [-1, 0, 1]    # lane terminals in the neighbouring lane on the right (-1), the followed one, on the left (1): on
                              # the target lane's centre line where the terminal ends (the lane topology along the route),
                              # none where there is no such lane
  grid_offsets: [-1.5, 0.0, 1.5]                  # m, body frame
  grid_accels: [-1.0, 0.0, 1.0]                   # m/s^2
  grid_heading_changes: [-0.3, 0.0, 0.3]          # rad
  brake_decel: -6.0           # m/s^2, the hard-brake terminal
  dedup_tolerance: 0.2        # m, sibling segments this close are kept once (no weight by multiplicity)
feasibility:                  # the tree's feasibility filter, checked at every sample
  _target_: models.spline_tree_config.FeasibilityConfig
  v_min: -2.0                 # speed in [v_min, v_max] m/s
  v_max: 30.0
  max_heading: 2.356194490192345  # 0.75 pi rad
  a_min: -6.0                 # m/s^2
  a_max: 4.0
  max_yaw_rate: 8.0           # rad/s
  max_lateral_accel: 10.0     # m/s^2, v^2 |curvature| (checked at every sample, u = 0 included): about 1 g, what tyres
                              # give. Val (3,000 samples, former tree and prior) minADE at 6 / 8 / 10 / 12: 1.266 / 1.206 / 1.157 / 1.145 m
  max_curvature: 0.25         # 1/m, curvature cap (a 4 m turning radius)
importance:                   # importance score of a terminal: prior - penalties (which candidates become children)
  _target_: models.spline_tree_config.ImportanceConfig
  accel_penalty: 0.3
  offset_penalty: 0.4
  heading_penalty: 2.0
  lane_change_penalty: 0.8    # prior cost of a lane change
  brake_prior: 0.0            # importance of the hard brake: an emergency option, below the nominal terminals
reward:                       # the rules' robustness -> the reward of eq. (1)
  _target_: models.rh_config.RewardConfig
  smooth: false               # smooth step in the reward (gradients through the step)
  train_smooth: true          # the smooth step whenever the module trains (fine-tuning), the exact one in evaluation
  stl_approx: "true"          # true | logsumexp | softmax
  stl_temperature: 0.1
boltzmann:                    # p ~ exp(R' / zeta) over the branches, and its samples
  _target_: models.rh_config.BoltzmannConfig
  temperature: 0.326          # Boltzmann zeta (learnable), fitted with the branch prior (below) on the train split:
                              # docs/calibration/rh_branch_prior.json
  learn_temperature: true
  importance_weight: 1.0      # prior share lambda in [0, 1]: R' = R + lambda (2 I - 1 - mean rho), I the branch prior in
                              # [0, 1], p ~ exp(R' / zeta); never reorders ranks; 0 = the paper's softmax(R / zeta). 1 is the
                              # bound, where the ML fit with the tree prior ended: docs/calibration/rh_boltzmann.json
  branch_prior: fitted        # I: fitted (models/branch_prior.py: log-linear in the branch's terminals and the agent's
                              # acceleration, limit gap, standstill; weights fitted on train for expected mean ADE + 3 x
                              # expected minADE@20: docs/calibration/rh_branch_prior.json) | tree (the hand-set importance)
  gumbel_temperature: 1.0     # differentiable sampling
density:                      # the Gaussian around each branch in log_prob
  _target_: models.rh_config.DensityConfig
  sigma: 0.175                # m, its spread at the first step (learnable)
  sigma_rate: 0.798           # m/s, its growth with the lead time: sigma_k = sigma + sigma_rate * k * dt; both the ML
                              # fit over 4 s on 4,096 train samples: docs/calibration/rh_density_sigma.json; refit with the
                              # predictor in eval mode on the current store: 0.17503 + 0.79737 (the same to 3 digits,
                              # docs/calibration/alternatives/rh_density_sigma_eval_mode.json)
  learn_sigma: true
