"""Constant-velocity baseline with the predictor API of the project."""
from __future__ import annotations

import torch
from torch import nn

from models.batch import AgentBatch, Prediction


class ConstantVelocity(nn.Module):
    """Extrapolates the current backward-difference velocity ``batch.hist[..., -1, 2:4]`` (m/s).

    Deterministic: ``sample`` returns ``N`` identical copies; positions ``x_k = x_t + v (k+1) dt``
    and headings along ``v``, or the current heading when the speed is below ``stop_speed`` m/s.
    No ``log_prob``: a point prediction has no density (wrap it in a noise model if a
    likelihood is needed). No trainable parameters: evaluate it, don't fit it.
    """

    def __init__(self, stop_speed: float = 0.5):
        super().__init__()
        self.stop_speed = stop_speed

    def sample(
        self,
        batch: AgentBatch,
        num_samples: int,
        mode: str = "full",
        gmm_mode: bool = False,
        generator: torch.Generator | None = None,
    ) -> Prediction:
        """Positions ``[*b, N, T, 2]`` and headings ``[*b, N, T]``; ``mode``, ``gmm_mode`` and
        ``generator`` are accepted for API compatibility and ignored."""
        cur = torch.nan_to_num(batch.hist[..., -1, :])
        velocity = cur[..., 2:4]
        T = batch.horizon
        steps = torch.arange(1, T + 1, dtype=cur.dtype, device=cur.device) * batch.dt
        positions = cur[..., None, :2] + velocity[..., None, :] * steps[:, None]  # [*b, T, 2]
        moving = torch.linalg.vector_norm(velocity, dim=-1) >= self.stop_speed
        heading = torch.where(
            moving, torch.atan2(velocity[..., 1], velocity[..., 0]), torch.atan2(cur[..., 6], cur[..., 7])
        )
        shape = (*batch.batch_shape, num_samples, T)
        return Prediction(
            positions[..., None, :, :].expand(*shape, 2),
            heading[..., None, None].expand(shape),
        )

    def forward(self, batch: AgentBatch, num_samples: int = 20) -> Prediction:
        """Same as :meth:`sample`."""
        return self.sample(batch, num_samples)


__all__ = ["ConstantVelocity"]
