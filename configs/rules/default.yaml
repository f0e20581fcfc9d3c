# The paper's rule hierarchy (Fig. 3c), most important first (= rules.hierarchy.DEFAULT_RULES).
# Each rule: `name` from rules.traffic.RULES, then its constructor parameters.
# Reorder, drop or add entries to change the hierarchy; no code change needed.
# `saturation` (rule unit) caps the robustness before tanh: a rule satisfied by that margin is
# comfortably satisfied and more margin earns no more reward (null = unbounded, the paper's form;
# unbounded, the speed-limit margin `limit - speed` made standing still the best branch).
base: 2.01            # a in the reward sum_i a^(n-i+1) step(rho_i) + mean(rho); must be > 2
step_sharpness: 30.0  # k of the smooth step (tanh(k rho) + 1) / 2 (gradients only)
rules:
  - name: collision       # clearance to other agents (constant velocity) > margin
    margin: 0.0           # m
    scale: 1.0            # 1/m, robustness squashed by tanh(scale * rho); learnable
    candidates: 4         # box distance evaluated for the nearest N others per sample (oriented boxes, separating axes)
    saturation: 2.0       # m of clearance counted at most
    ignore_followers: true  # agents behind the ego driving the same way keep their own gap
    interval: [0, 3]      # steps (dt 0.5 s): the first 2 s, where constant velocity of the others holds
  - name: lane_keeping    # |lateral offset to the lane centre polyline| < threshold
    threshold: 1.0        # m
    scale: 1.0            # 1/m
  - name: lane_heading    # |heading - lane heading| < threshold
    threshold: 0.3        # rad
    scale: 4.0            # 1/rad
  - name: speed_limit     # |speed| - (1 + relative_tolerance) * lane speed limit < tolerance
    tolerance: 0.0        # m/s
    relative_tolerance: 0.2  # drivers' speed factor (SUMO: mean 1, deviation 0.1)
    scale: 0.5            # s/m
    saturation: 1.0       # m/s under the (tolerated) limit counted at most
