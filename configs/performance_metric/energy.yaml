# Gamma = exp(-scale * energy score) of the N one-step samples at the observed position: mean
# distance to it minus half the mean distance between two samples (m), a proper scoring rule, so
# a predictor whose samples have no spread (constant velocity) is not rewarded for it.
_target_: models.fusion.EnergyScore
scale: 1.0          # 1/m
coordinate: false   # true: the sum of each coordinate's CRPS instead
