"""Displacement metrics over N sampled futures, as defined in the paper's Metrics paragraph.

For one agent with samples ``x_i`` (i = 1..N) and ground truth ``x`` over its observed future
steps ``O`` (``fut_mask``), with ``e_ik = ||x_ik - x_k||`` (m) and ``k* = max O``:

- ADE = mean_i mean_{k in O} e_ik,     minADE = min_i mean_{k in O} e_ik,
- FDE = mean_i e_ik*,                  minFDE = min_i e_ik*.

Agents with no observed future step are skipped. ``Prediction.log_weights`` is ignored (the
paper averages the N samples with equal weight). The metric classes average the per-agent
values over all agents seen; their ``sum`` / ``count`` states are summed across processes.
"""
from __future__ import annotations

import torch
from torch import Tensor
from torchmetrics import Metric

from models.batch import AgentBatch, Prediction


def displacement_errors(prediction: Prediction, batch: AgentBatch) -> dict[str, Tensor]:
    """Per-agent errors ``[*b]`` (m): ``ade``, ``fde``, ``min_ade``, ``min_fde`` (NaN where the
    agent has no observed future step) and ``valid`` (bool)."""
    target = batch.fut[..., :2]
    mask = batch.fut_mask
    err = torch.linalg.vector_norm(prediction.positions - target[..., None, :, :], dim=-1)  # [*b, N, T]
    err = torch.where(mask[..., None, :], err, torch.zeros((), dtype=err.dtype, device=err.device))
    count = mask.sum(-1)
    valid = count > 0
    per_sample_ade = err.sum(-1) / count.clamp(min=1)[..., None].to(err.dtype)  # [*b, N]
    T = mask.shape[-1]
    last = torch.where(mask, torch.arange(T, device=mask.device), torch.full_like(mask, -1, dtype=torch.long))
    last = last.amax(-1).clamp(min=0)  # [*b]
    per_sample_fde = err.gather(-1, last[..., None, None].expand(*err.shape[:-1], 1)).squeeze(-1)
    nan = torch.full((), float("nan"), dtype=err.dtype, device=err.device)
    out = {
        "ade": per_sample_ade.mean(-1),
        "fde": per_sample_fde.mean(-1),
        "min_ade": per_sample_ade.amin(-1),
        "min_fde": per_sample_fde.amin(-1),
    }
    out = {k: torch.where(valid, v, nan) for k, v in out.items()}
    out["valid"] = valid
    return out


class _DisplacementMetric(Metric):
    """Mean over agents of one entry of :func:`displacement_errors`."""

    key: str = ""
    is_differentiable = False
    higher_is_better = False
    full_state_update = False

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.add_state("sum", default=torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("count", default=torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, prediction: Prediction, batch: AgentBatch) -> None:
        errors = displacement_errors(prediction, batch)
        valid = errors["valid"]
        self.sum += errors[self.key][valid].to(torch.float64).sum()
        self.count += valid.sum()

    def compute(self) -> Tensor:
        return (self.sum / self.count).to(torch.float32)


class ADE(_DisplacementMetric):
    """Average displacement error over all N samples and observed steps (m)."""

    key = "ade"


class FDE(_DisplacementMetric):
    """Final displacement error (last observed step) averaged over the N samples (m)."""

    key = "fde"


class MinADE(_DisplacementMetric):
    """Smallest per-sample average displacement error among the N samples (m)."""

    key = "min_ade"


class MinFDE(_DisplacementMetric):
    """Smallest final displacement error among the N samples (m)."""

    key = "min_fde"


__all__ = ["ADE", "FDE", "MinADE", "MinFDE", "displacement_errors"]
