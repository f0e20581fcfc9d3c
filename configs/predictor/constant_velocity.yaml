# Constant-velocity extrapolation (models/constant_velocity.py).
_target_: models.constant_velocity.ConstantVelocity
stop_speed: 0.5
