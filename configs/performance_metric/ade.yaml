# Gamma = exp(-scale * one-step ADE): the mean distance (m) of the N one-step samples to the
# observed position (the paper's suggestion; over one step FDE = ADE).
_target_: models.fusion.ExpNegADE
scale: 1.0          # 1/m
