"""Displacement metrics over N sampled futures, as defined in the paper's Metrics paragraph,
and the paper's summaries over prediction scenes (mean, CVaR_0.1, 95 % intervals, MDB).

For one agent with samples ``x_i`` (i = 1..N) and ground truth ``x`` over its observed future
steps ``O`` (``fut_mask``), with ``e_ik = ||x_ik - x_k||`` (m) and ``k* = max O``:

- ADE = mean_i mean_{k in O} e_ik,     minADE = min_i mean_{k in O} e_ik,
- FDE = mean_i e_ik*,                  minFDE = min_i e_ik*.

Agents with no observed future step are skipped. ``Prediction.log_weights`` is ignored (the
paper averages the N samples with equal weight). The metric classes average the per-agent
values over all agents seen; their ``sum`` / ``count`` states are summed across processes.

Summaries over the per-scene values ``x_1..x_n`` of one metric (:func:`summarise`, NumPy):

- mean, with the 95 % interval ``+- 1.96 s / sqrt(n)`` (``s`` the sample standard deviation);
- ``CVaR_alpha`` (alpha = 0.1): the mean of the worst ``alpha`` fraction of the scenes, exactly
  the Rockafellar-Uryasev value ``min_c c + E[(x - c)+] / alpha`` of the empirical distribution
  (when ``alpha n`` is not an integer the boundary scene enters with its fractional weight);
  its 95 % interval is ``+- 1.96`` bootstrap standard errors (``num_bootstrap`` resamples of the
  scenes with replacement, seeded);
- MDB (:func:`mean_difference_from_best`) over the J = 8 values (mean and CVaR of ADE, FDE,
  minADE, minFDE): ``(1/J) sum_j (mu_j^p - mu_j^*) / mu_j^* x 100``, ``mu_j^*`` the best of the
  predictors compared (so MDB depends on which rows are in the table);
- the difference in MDB of two rows evaluated on the same scenes (MPF against the static
  mixture) with a paired bootstrap interval (:func:`paired_mdb_difference`).
"""
from __future__ import annotations

import math

import numpy as np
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


SCENE_METRICS = ("ade", "fde", "min_ade", "min_fde")
METRIC_LABELS = {"ade": "ADE", "fde": "FDE", "min_ade": "minADE", "min_fde": "minFDE"}


def cvar(values: np.ndarray, alpha: float = 0.1, axis: int = -1) -> np.ndarray:
    """``CVaR_alpha`` of the upper tail along ``axis`` (see the module doc): with ``k = alpha n``
    and ``m = floor(k)``, ``(sum of the m largest + (k - m) x_(m+1)) / k``."""
    x = np.moveaxis(np.asarray(values, dtype=np.float64), axis, -1)
    n = x.shape[-1]
    if n == 0:
        return np.full(x.shape[:-1], np.nan)
    if not 0.0 < alpha <= 1.0:
        raise ValueError(f"cvar: alpha must be in (0, 1], got {alpha}")
    k = alpha * n
    m = int(math.floor(k + 1e-9))
    if m >= n:
        return x.mean(-1)
    part = np.partition(x, n - m - 1, axis=-1)  # the m largest after position n - m - 1
    top = part[..., n - m :].sum(-1)
    return (top + max(k - m, 0.0) * part[..., n - m - 1]) / k


def summarise(values: np.ndarray, alpha: float = 0.1, num_bootstrap: int = 1000, seed: int = 0,
              chunk: int = 25) -> dict[str, float]:
    """``mean``, ``mean_ci`` (half-width of the 95 % interval), ``cvar``, ``cvar_ci`` and
    ``n`` of one metric's per-scene values (NaN values are dropped)."""
    x = np.asarray(values, dtype=np.float64)
    x = x[np.isfinite(x)]
    n = len(x)
    if n == 0:
        return {"mean": math.nan, "mean_ci": math.nan, "cvar": math.nan, "cvar_ci": math.nan, "n": 0}
    mean_ci = 1.96 * float(x.std(ddof=1)) / math.sqrt(n) if n > 1 else math.nan
    cvar_ci = math.nan
    if n > 1 and num_bootstrap > 1:
        rng = np.random.default_rng(seed)
        boot = []
        for start in range(0, num_bootstrap, chunk):
            idx = rng.integers(0, n, size=(min(chunk, num_bootstrap - start), n))
            boot.append(cvar(x[idx], alpha))
        cvar_ci = 1.96 * float(np.concatenate(boot).std(ddof=1))
    return {"mean": float(x.mean()), "mean_ci": mean_ci, "cvar": float(cvar(x, alpha)), "cvar_ci": cvar_ci, "n": n}


def mdb_columns() -> list[tuple[str, str]]:
    """The J = 8 (statistic, metric) pairs of MDB, in the paper's column order."""
    return [(stat, m) for stat in ("mean", "cvar") for m in SCENE_METRICS]


def mean_difference_from_best(table: dict[str, dict[str, dict[str, float]]], rows: list[str] | None = None) -> dict[str, float]:
    """MDB (%) of each predictor in ``rows`` (default all) of ``table[predictor][metric][stat]``
    over the 8 columns of :func:`mdb_columns`, the best taken among ``rows``."""
    rows = list(table) if rows is None else [r for r in rows if r in table]
    cols = mdb_columns()
    values = np.array([[table[r][m][stat] for stat, m in cols] for r in rows], dtype=np.float64)  # [P, J]
    best = values.min(0)
    rel = (values - best) / best * 100.0
    return {r: float(v) for r, v in zip(rows, rel.mean(1))}


def paired_mdb_difference(values: dict[str, dict[str, np.ndarray]], a: str, b: str, alpha: float = 0.1,
                          num_bootstrap: int = 200, seed: int = 0) -> dict[str, float]:
    """MDB of row ``a`` minus MDB of row ``b`` (the best taken over all rows of ``values``,
    ``values[row][metric]`` per-scene arrays over the same scenes), with a 95 % percentile
    interval from a *paired* bootstrap: every resample draws the same scenes for every row, so
    the interval reflects the difference between ``a`` and ``b``, not each row's own spread."""
    rows = list(values)
    n = len(next(iter(values[rows[0]].values())))

    def mdb_diff(idx) -> float:
        table = {r: {m: {"mean": float(values[r][m][idx].mean()), "cvar": float(cvar(values[r][m][idx], alpha))}
                     for m in SCENE_METRICS} for r in rows}
        mdb = mean_difference_from_best(table, rows)
        return mdb[a] - mdb[b]

    full = mdb_diff(np.arange(n))
    rng = np.random.default_rng(seed)
    boot = np.array([mdb_diff(rng.integers(0, n, size=n)) for _ in range(num_bootstrap)]) if num_bootstrap > 1 else np.array([np.nan])
    lo, hi = np.nanquantile(boot, [0.025, 0.975]) if num_bootstrap > 1 else (np.nan, np.nan)
    return {"difference": float(full), "ci_low": float(lo), "ci_high": float(hi), "num_bootstrap": int(num_bootstrap),
            "fraction_below_zero": float(np.mean(boot < 0)) if num_bootstrap > 1 else float("nan")}


__all__ = ["ADE", "FDE", "MinADE", "MinFDE", "displacement_errors", "cvar", "summarise", "mean_difference_from_best",
           "mdb_columns", "paired_mdb_difference", "SCENE_METRICS", "METRIC_LABELS"]
