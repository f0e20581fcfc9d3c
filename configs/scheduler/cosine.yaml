# Cosine decay over the run's optimiser steps (T_max = trainer.max_steps, which must be set: a
# run without max_steps is refused at start), from the optimiser's lr to eta_min.
_target_: torch.optim.lr_scheduler.CosineAnnealingLR
_partial_: true
T_max: ${trainer.max_steps}
eta_min: 3.0e-5
