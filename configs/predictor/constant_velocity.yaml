# Constant-velocity extrapolation (models/constant_velocity.py).
_target_: models.constant_velocity.ConstantVelocity
stop_speed: 0.5
density_std: 0.2            # m, log_prob's Gaussian: std_k = density_std + density_std_rate (k+1) dt
density_std_rate: 0.5       # m/s
