# Gamma = each predictor's own one-step density at the observed position (its `log_prob`):
# the learned model's latent mixture, the RH branch mixture (spread model.rh.density.sigma),
# constant velocity's Gaussian. Beyond the paper.
_target_: models.fusion.ExactLikelihood
scale: 1.0          # power of the density
