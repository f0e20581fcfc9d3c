"""Constant-velocity baseline with the predictor API of the project."""
from __future__ import annotations

import torch
from torch import nn

from models.batch import AgentBatch, Prediction
from models.density import TrajectoryMixture, isotropic_cov


class ConstantVelocity(nn.Module):
    """Extrapolates the current backward-difference velocity ``batch.hist[..., -1, 2:4]`` (m/s).

    Deterministic: ``sample`` returns ``N`` identical copies; positions ``x_k = x_t + v (k+1) dt``
    and headings along ``v``, or the current heading when the speed is below ``stop_speed`` m/s.
    No trainable parameters: evaluate it, don't fit it.

    Density (``log_prob``, :meth:`density`): a point prediction has none, so the predictor
    carries a noise model, an isotropic Gaussian around the extrapolation whose standard
    deviation grows linearly with the lead time, ``std_k = density_std + density_std_rate *
    (k + 1) dt`` (m). The samples stay the point prediction (the baseline of the tables).
    """

    def __init__(self, stop_speed: float = 0.5, density_std: float = 0.2, density_std_rate: float = 0.5):
        super().__init__()
        if density_std <= 0 or density_std_rate < 0:
            raise ValueError(f"ConstantVelocity: density_std must be > 0 and density_std_rate >= 0, got "
                             f"{density_std}, {density_std_rate}")
        self.stop_speed = stop_speed
        self.density_std = density_std
        self.density_std_rate = density_std_rate

    def extrapolate(self, batch: AgentBatch, horizon: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Positions ``[*b, T, 2]`` and headings ``[*b, T]`` of the extrapolation."""
        cur = torch.nan_to_num(batch.hist[..., -1, :])
        velocity = cur[..., 2:4]
        T = batch.horizon if horizon is None else horizon
        steps = torch.arange(1, T + 1, dtype=cur.dtype, device=cur.device) * batch.dt
        positions = cur[..., None, :2] + velocity[..., None, :] * steps[:, None]  # [*b, T, 2]
        moving = torch.linalg.vector_norm(velocity, dim=-1) >= self.stop_speed
        heading = torch.where(
            moving, torch.atan2(velocity[..., 1], velocity[..., 0]), torch.atan2(cur[..., 6], cur[..., 7])
        )
        return positions, heading[..., None].expand(*heading.shape, T)

    def density(self, batch: AgentBatch, horizon: int | None = None) -> TrajectoryMixture:
        """One Gaussian component around the extrapolation (see the class doc)."""
        positions, _ = self.extrapolate(batch, horizon)
        T = positions.shape[-2]
        steps = torch.arange(1, T + 1, dtype=positions.dtype, device=positions.device) * batch.dt
        covs = isotropic_cov(self.density_std + self.density_std_rate * steps)  # [T, 2, 2]
        nb = len(batch.batch_shape)
        log_w = positions.new_zeros(*batch.batch_shape, 1)
        return TrajectoryMixture(log_w, positions[..., None, :, :], covs.reshape(*([1] * (nb + 1)), T, 2, 2))

    def log_prob(self, batch: AgentBatch, future: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """``log p(y) [*b]`` of ``future [*b, T, 2 or 3]`` under :meth:`density` over the
        steps in ``mask [*b, T]`` (default all)."""
        return self.density(batch, horizon=future.shape[-2]).log_prob(torch.nan_to_num(future[..., :2]), mask)

    def sample(
        self,
        batch: AgentBatch,
        num_samples: int,
        mode: str = "z_sample",
        gmm_mode: bool = False,
        generator: torch.Generator | None = None,
        density_steps: int = 0,
    ) -> Prediction:
        """Positions ``[*b, N, T, 2]`` and headings ``[*b, N, T]`` (``N`` identical copies);
        ``mode``, ``gmm_mode`` and ``generator`` are accepted for API compatibility and ignored.
        ``density_steps > 0`` attaches :meth:`density` over that many first steps."""
        positions, heading = self.extrapolate(batch)
        T = positions.shape[-2]
        shape = (*batch.batch_shape, num_samples, T)
        density = self.density(batch, density_steps) if density_steps > 0 else None
        return Prediction(
            positions[..., None, :, :].expand(*shape, 2),
            heading[..., None, :].expand(shape),
            density=density,
        )

    def forward(self, batch: AgentBatch, num_samples: int = 20) -> Prediction:
        """Same as :meth:`sample`."""
        return self.sample(batch, num_samples)


__all__ = ["ConstantVelocity"]
