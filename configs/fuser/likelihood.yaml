# The textbook eta-generalised Bayes update (only the likelihood tempered, b' ~ Gamma^eta b),
# which lets the belief move away from b0; otherwise as fuser/paper.
defaults:
  - paper
  - _self_

update: likelihood
