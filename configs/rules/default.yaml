# The paper's rule hierarchy (Fig. 3c), most important first.
# Each rule: `name` from rules.traffic.RULES, then its constructor parameters.
# Reorder, drop or add entries to change the hierarchy; no code change needed.
base: 2.01            # a in the reward sum_i a^(n-i+1) step(rho_i) + mean(rho); must be > 2
step_sharpness: 30.0  # k of the smooth step (tanh(k rho) + 1) / 2 (gradients only)
rules:
  - name: collision       # clearance to other agents (constant velocity) > margin
    margin: 0.0           # m
    scale: 1.0            # 1/m, robustness squashed by tanh(scale * rho); learnable
    candidates: 4         # box distance evaluated for the nearest N others per sample (oriented boxes, separating axes)
  - name: lane_keeping    # |lateral offset to the lane centre polyline| < threshold
    threshold: 1.0        # m
    scale: 1.0            # 1/m
  - name: lane_heading    # |heading - lane heading| < threshold
    threshold: 0.3        # rad
    scale: 4.0            # 1/rad
  - name: speed_limit     # |speed| - lane speed limit < tolerance
    tolerance: 0.0        # m/s
    scale: 0.5            # s/m
