# The fuser as in the paper (Algorithm 1, Appendix B): eta-generalised Bayes update in the
# paper's form (the prior belief ratio raised to eta too), eta = 0.1, gamma = 0.02, uniform
# prior b0, N draws from the belief. Sized by MPFModule to the number of fused predictors.
defaults:
  - /performance_metric@performance_metric: ade
  - _self_

_target_: models.fusion.Fuser
_partial_: true
prior: null           # b0, one entry per fused predictor (null: uniform)
eta: 0.1              # (0, 1]
gamma: 0.02           # [0, 1)
update: paper         # paper: b' ~ (Gamma b)^eta | likelihood: b' ~ Gamma^eta b
sampler: random       # random: N draws from b (the paper) | rounded: largest-remainder N b
