# Gamma = exp(-scale * min_i d_i): the closest of the N one-step samples (one-step minFDE).
_target_: models.fusion.ExpNegMinDistance
scale: 1.0          # 1/m
