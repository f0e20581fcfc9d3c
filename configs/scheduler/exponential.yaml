# Per-step exponential decay (Trajectron++'s schedule): lr x gamma after every optimiser step.
_target_: torch.optim.lr_scheduler.ExponentialLR
_partial_: true
gamma: 0.9999
