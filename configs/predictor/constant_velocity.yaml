# Constant-velocity extrapolation (models/constant_velocity.py).
_target_: models.constant_velocity.ConstantVelocity
stop_speed: 0.5
density_std: 0.001          # m, log_prob's Gaussian: std_k = density_std + density_std_rate (k+1) dt; both the ML fit
density_std_rate: 1.337     # m/s  over 4 s on 4,096 train samples (docs/calibration/cv_density.json; density_std at its
                            # lower bound: the error grows from zero); the former 0.2 + 0.5 gave -59.7 nats per agent, the fit -37.5
