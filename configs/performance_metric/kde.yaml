# Gamma = Gaussian kernel density of the N one-step samples at the observed position, Scott's
# bandwidth plus a floor (m) that keeps it stable for identical samples; in log space.
_target_: models.fusion.KDELikelihood
scale: 1.0          # power of the density
bandwidth_floor: 0.1
