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

**Clustered intervals.** Scenes are not independent: consecutive scenes of one agent share 7 of
their 8 future steps, and one agent's errors are alike from scene to scene. With ``clusters``
(one code per scene naming its independent unit, an agent's track: :func:`cluster_codes` of
recording and agent) every interval resamples whole clusters: the mean's half-width is ``1.96``
cluster-robust standard errors (``SE^2 = C / (C - 1) sum_c (S_c - n_c xbar)^2 / n^2`` over the
``C`` clusters with sums ``S_c`` of ``n_c`` scenes, the sandwich estimator), CVaR's is ``1.96``
standard errors of the CVaR over resamples of the clusters, and paired differences
(:func:`clustered_paired_bootstrap`) use the same resampled clusters for every row. Without
``clusters`` every scene is its own unit (intervals several times too narrow for correlated
scenes: ``tests/test_metrics.py`` measures the coverage of both).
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

    def update(self, prediction: Prediction | None, batch: AgentBatch | None, errors: dict[str, Tensor] | None = None) -> None:
        """Add the agents of ``(prediction, batch)``; ``errors`` (their
        :func:`displacement_errors`, when the caller has them) replaces the computation."""
        errors = displacement_errors(prediction, batch) if errors is None else errors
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
              chunk: int = 25, clusters: np.ndarray | None = None) -> dict[str, float]:
    """``mean``, ``mean_ci`` (half-width of the 95 % interval), ``cvar``, ``cvar_ci`` and
    ``n`` of one metric's per-scene values (NaN values are dropped). With ``clusters`` (a code
    per scene, see the module doc) the intervals resample whole clusters, and ``clusters``
    reports their number."""
    x = np.asarray(values, dtype=np.float64)
    finite = np.isfinite(x)
    x = x[finite]
    n = len(x)
    if clusters is not None:
        if len(clusters) != len(finite):
            raise ValueError(f"summarise: {len(clusters)} cluster codes for {len(finite)} values")
        return _summarise_clustered(x, np.asarray(clusters)[finite], alpha, num_bootstrap, seed, chunk)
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


def _summarise_clustered(x: np.ndarray, clusters: np.ndarray, alpha: float, num_bootstrap: int, seed: int,
                         chunk: int) -> dict[str, float]:
    n = len(x)
    if n == 0:
        return {"mean": math.nan, "mean_ci": math.nan, "cvar": math.nan, "cvar_ci": math.nan, "n": 0, "clusters": 0}
    codes, C = _dense_codes(clusters)
    mean_ci = 1.96 * cluster_robust_se(x, codes, C)
    cvar_ci = math.nan
    if C > 1 and num_bootstrap > 1:
        rng = np.random.default_rng(seed)
        resampler = ClusterResampler(x, codes, C)
        boot = [resampler.stats(cluster_bootstrap_counts(C, min(chunk, num_bootstrap - start), rng), alpha)[1]
                for start in range(0, num_bootstrap, chunk)]
        cvar_ci = 1.96 * float(np.concatenate(boot).std(ddof=1))
    return {"mean": float(x.mean()), "mean_ci": mean_ci, "cvar": float(cvar(x, alpha)), "cvar_ci": cvar_ci, "n": n,
            "clusters": C}


def cluster_codes(*keys: np.ndarray) -> np.ndarray:
    """Codes ``0..C-1`` ``[n]`` (int64) of the distinct tuples of ``keys`` (integer arrays of
    one length, e.g. recording and agent): the independent unit a clustered interval resamples."""
    if not keys:
        raise ValueError("cluster_codes: give at least one key array")
    stacked = np.stack([np.asarray(k).astype(np.int64).reshape(-1) for k in keys], -1)
    if len(stacked) == 0:
        return np.zeros(0, dtype=np.int64)
    _, codes = np.unique(stacked, axis=0, return_inverse=True)
    return codes.reshape(-1).astype(np.int64)


def _dense_codes(clusters: np.ndarray) -> tuple[np.ndarray, int]:
    """``clusters`` renumbered ``0..C-1`` (after scenes were dropped) and ``C``."""
    uniq, codes = np.unique(np.asarray(clusters).reshape(-1), return_inverse=True)
    return codes.reshape(-1).astype(np.int64), int(len(uniq))


def cluster_bootstrap_counts(num_clusters: int, size: int, rng: np.random.Generator) -> np.ndarray:
    """``[size, num_clusters]`` float64: how often each cluster is drawn in each of ``size``
    resamples (each draws ``num_clusters`` clusters with replacement)."""
    draws = rng.integers(0, num_clusters, size=(size, num_clusters))
    flat = (np.arange(size)[:, None] * num_clusters + draws).reshape(-1)
    return np.bincount(flat, minlength=size * num_clusters).reshape(size, num_clusters).astype(np.float64)


def cluster_bootstrap_weights(codes: np.ndarray, num_clusters: int, size: int, rng: np.random.Generator) -> np.ndarray:
    """``[size, n]`` float64 scene weights of ``size`` resamples of the clusters: each resample
    draws ``num_clusters`` clusters with replacement; a scene weighs as often as its cluster
    was drawn (``codes [n]`` in ``0..num_clusters-1``; the same draws as
    :func:`cluster_bootstrap_counts` from the same ``rng``)."""
    return cluster_bootstrap_counts(num_clusters, size, rng)[:, codes]


class ClusterResampler:
    """One metric's per-scene values ``x [n]`` (finite) with their cluster ``codes [n]`` (``0..C-1``),
    prepared for many cluster resamples given as counts ``[b, C]``
    (:func:`cluster_bootstrap_counts`): the mean is ``counts @ cluster sums / counts @ cluster
    sizes``, and CVaR is :func:`weighted_cvar` of the scene weights ``counts[:, codes]`` computed
    on the values sorted once, over the top of the order that holds the tail of every resample
    (``1.5 alpha n`` values, doubled until it does), without the ``[b, n]`` weights. The same
    values as :func:`weighted_stats` of those weights to rounding (tests/test_intervals.py)."""

    def __init__(self, x: np.ndarray, codes: np.ndarray, num_clusters: int):
        x = np.asarray(x, dtype=np.float64)
        codes = np.asarray(codes, dtype=np.int64)
        self.order = np.argsort(-x, kind="stable")
        self.xs, self.cs = x[self.order], codes[self.order]
        self.sums = np.bincount(codes, weights=x, minlength=num_clusters)
        self.sizes = np.bincount(codes, minlength=num_clusters).astype(np.float64)

    def stats(self, counts: np.ndarray, alpha: float) -> tuple[np.ndarray, np.ndarray]:
        """``(mean [b], cvar [b])`` under the resamples ``counts [b, C]``."""
        total = counts @ self.sizes
        with np.errstate(invalid="ignore", divide="ignore"):
            mean = (counts @ self.sums) / total
        k = alpha * total
        n = len(self.xs)
        whole = counts.astype(np.int64)  # counts are whole numbers: integer cumsums are exact (and faster)
        if not np.array_equal(whole, counts):
            raise ValueError("ClusterResampler.stats: counts must be whole numbers (cluster_bootstrap_counts)")
        m = min(n, 64 + int(math.ceil(1.5 * alpha * n)))
        while True:
            w = whole[:, self.cs[:m]]
            cum = np.cumsum(w, -1)
            if m == n or bool((cum[:, -1] >= k).all()):
                break
            m = min(n, 2 * m)
        take = np.clip(k[:, None] - (cum - w), 0.0, w)
        with np.errstate(invalid="ignore", divide="ignore"):
            return mean, (take * self.xs[:m]).sum(-1) / k


def weighted_cvar(values: np.ndarray, weights: np.ndarray, alpha: float = 0.1) -> np.ndarray:
    """``CVaR_alpha`` of the upper tail of the distribution that puts mass ``weights[..., i]``
    on ``values[i]`` (``values [n]``, ``weights [..., n]`` >= 0): with ``k = alpha sum(w)``,
    ``(1 / k) sum_i x_i min(w_i, max(0, k - W_i))``, ``W_i`` the mass of the values above
    ``x_i``. Integer weights give :func:`cvar` of the values repeated that often."""
    if not 0.0 < alpha <= 1.0:
        raise ValueError(f"weighted_cvar: alpha must be in (0, 1], got {alpha}")
    x = np.asarray(values, dtype=np.float64)
    order = np.argsort(-x, kind="stable")
    xs, ws = x[order], np.asarray(weights, dtype=np.float64)[..., order]
    k = alpha * ws.sum(-1, keepdims=True)
    above = np.cumsum(ws, -1) - ws
    take = np.clip(k - above, 0.0, ws)
    with np.errstate(invalid="ignore", divide="ignore"):
        return (take * xs).sum(-1) / k[..., 0]


def cluster_robust_se(values: np.ndarray, codes: np.ndarray, num_clusters: int) -> float:
    """Standard error of the mean of ``values [n]`` whose scenes form ``num_clusters`` clusters
    (``codes [n]``): ``sqrt(C / (C - 1) sum_c (S_c - n_c xbar)^2) / n`` (NaN for C < 2)."""
    x = np.asarray(values, dtype=np.float64)
    n = len(x)
    if num_clusters < 2 or n == 0:
        return math.nan
    resid = np.bincount(codes, weights=x - x.mean(), minlength=num_clusters)
    return math.sqrt(num_clusters / (num_clusters - 1) * float((resid * resid).sum())) / n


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


def weighted_stats(values: dict[str, dict[str, np.ndarray]], weights: np.ndarray, alpha: float = 0.1
                   ) -> dict[str, dict[str, dict[str, np.ndarray]]]:
    """``stats[row][metric]["mean" | "cvar"]`` ``[b]`` of the per-scene arrays ``values[row][metric]
    [n]`` under each row of scene weights ``weights [b, n]`` (a resample: see
    :func:`cluster_bootstrap_weights`)."""
    w = np.asarray(weights, dtype=np.float64)
    total = w.sum(-1)
    out: dict[str, dict[str, dict[str, np.ndarray]]] = {}
    for row, metrics in values.items():
        out[row] = {}
        for m, x in metrics.items():
            x = np.asarray(x, dtype=np.float64)
            out[row][m] = {"mean": (w @ x) / total, "cvar": weighted_cvar(x, w, alpha)}
    return out


def mdb_of(stats: dict[str, dict[str, dict[str, np.ndarray]]], rows: list[str]) -> dict[str, np.ndarray]:
    """MDB (%) of each of ``rows`` from ``stats[row][metric][stat]`` arrays (any common shape,
    e.g. one value per resample), the best taken among ``rows`` elementwise."""
    cols = mdb_columns()
    v = np.stack([np.stack([np.asarray(stats[r][m][stat], dtype=np.float64) for stat, m in cols]) for r in rows])  # [P, J, ...]
    best = v.min(0)
    rel = (v - best) / best * 100.0
    return {r: rel[i].mean(0) for i, r in enumerate(rows)}


def clustered_bootstrap_draws(values: dict[str, dict[str, np.ndarray]], clusters: np.ndarray,
                              statistics: dict[str, "callable"], alpha: float = 0.1, num_bootstrap: int = 1000,
                              seed: int = 0, chunk: int = 25) -> dict:
    """The resampled values behind :func:`clustered_paired_bootstrap`: ``statistics[name](stats)``
    on all scenes (``point[name]``, a float) and under each of ``num_bootstrap`` resamples of
    whole clusters (``draws[name]``, ``[num_bootstrap]``; empty when there are fewer than two
    clusters or resamples), every resample drawing the same clusters for every row (counts from
    :func:`cluster_bootstrap_counts` in chunks of ``chunk`` from ``default_rng(seed)``). Scenes
    with a non-finite value in any row or metric are dropped for every row; ``clusters`` and
    ``scenes`` say how many are left. One pass gives every statistic of a table the same
    resamples (:func:`mpf_train.report.evaluation_results`)."""
    arrays = {r: {m: np.asarray(x, dtype=np.float64) for m, x in ms.items()} for r, ms in values.items()}
    n = len(np.asarray(clusters))
    keep = np.ones(n, dtype=bool)
    for ms in arrays.values():
        for x in ms.values():
            if len(x) != n:
                raise ValueError(f"clustered_paired_bootstrap: {len(x)} values for {n} cluster codes")
            keep &= np.isfinite(x)
    arrays = {r: {m: x[keep] for m, x in ms.items()} for r, ms in arrays.items()}
    codes, C = _dense_codes(np.asarray(clusters)[keep])
    full = weighted_stats(arrays, np.ones((1, int(keep.sum()))), alpha)
    point = {name: float(np.asarray(fn(full))[0]) for name, fn in statistics.items()}
    boot: dict[str, list[np.ndarray]] = {name: [] for name in statistics}
    if C > 1 and num_bootstrap > 1:
        rng = np.random.default_rng(seed)
        resamplers = {r: {m: ClusterResampler(x, codes, C) for m, x in ms.items()} for r, ms in arrays.items()}
        for start in range(0, num_bootstrap, chunk):
            counts = cluster_bootstrap_counts(C, min(chunk, num_bootstrap - start), rng)
            stats = {r: {m: dict(zip(("mean", "cvar"), rs.stats(counts, alpha))) for m, rs in ms.items()}
                     for r, ms in resamplers.items()}
            for name, fn in statistics.items():
                boot[name].append(np.asarray(fn(stats), dtype=np.float64))
    draws = {name: np.concatenate(b) if b else np.zeros(0) for name, b in boot.items()}
    return {"point": point, "draws": draws, "clusters": C, "scenes": int(keep.sum())}


def clustered_paired_bootstrap(values: dict[str, dict[str, np.ndarray]], clusters: np.ndarray,
                               statistics: dict[str, "callable"], alpha: float = 0.1, num_bootstrap: int = 1000,
                               seed: int = 0, chunk: int = 25) -> dict[str, dict[str, float]]:
    """Paired differences between rows evaluated on the same scenes, with 95 % percentile
    intervals from resampling whole clusters (``clusters [n]``, one code per scene): every
    resample draws the same clusters for every row, so an interval reflects the difference, not
    each row's own spread, and correlated scenes of one cluster move together.

    ``statistics[name](stats)`` maps :func:`weighted_stats`' output (arrays over resamples) to
    the difference to report (e.g. ``lambda s: s["mpf"]["min_ade"]["mean"] -
    s["learned"]["min_ade"]["mean"]``). Scenes with a non-finite value in any row or metric are
    dropped for every row (``scenes`` reports how many are left). Returns per name
    ``difference`` (on all scenes), ``ci_low``, ``ci_high``, ``fraction_below_zero``,
    ``num_bootstrap``, ``clusters``, ``scenes`` (:func:`paired_interval` of
    :func:`clustered_bootstrap_draws`)."""
    res = clustered_bootstrap_draws(values, clusters, statistics, alpha, num_bootstrap, seed, chunk)
    return {name: paired_interval(res, name, num_bootstrap) for name in statistics}


def paired_interval(draws: dict, name: str, num_bootstrap: int) -> dict[str, float]:
    """``difference``, the 95 % percentile interval ``ci_low`` / ``ci_high``,
    ``fraction_below_zero``, ``num_bootstrap``, ``clusters`` and ``scenes`` of statistic
    ``name`` of :func:`clustered_bootstrap_draws`' output (NaN interval without resamples)."""
    out = {"difference": draws["point"][name]}
    b = draws["draws"][name]
    if len(b):
        lo, hi = np.quantile(b, [0.025, 0.975])
        out.update(ci_low=float(lo), ci_high=float(hi), fraction_below_zero=float(np.mean(b < 0)))
    else:
        out.update(ci_low=math.nan, ci_high=math.nan, fraction_below_zero=math.nan)
    out.update(num_bootstrap=int(num_bootstrap), clusters=draws["clusters"], scenes=draws["scenes"])
    return out


def paired_mdb_difference(values: dict[str, dict[str, np.ndarray]], a: str, b: str, alpha: float = 0.1,
                          num_bootstrap: int = 200, seed: int = 0, clusters: np.ndarray | None = None) -> dict[str, float]:
    """MDB of row ``a`` minus MDB of row ``b`` (the best taken over all rows of ``values``,
    ``values[row][metric]`` per-scene arrays over the same scenes), with a 95 % percentile
    interval from a *paired* bootstrap: every resample draws the same scenes for every row, so
    the interval reflects the difference between ``a`` and ``b``, not each row's own spread.
    With ``clusters`` the resamples draw whole clusters (:func:`clustered_paired_bootstrap`).
    Either way every row is evaluated on the same scenes: a scene with a non-finite value in
    any row or metric is dropped for every row (``scenes`` reports how many are left)."""
    if clusters is not None:
        rows_all = list(values)

        def diff(stats):
            mdb = mdb_of(stats, rows_all)
            return mdb[a] - mdb[b]

        return clustered_paired_bootstrap(values, clusters, {"d": diff}, alpha, num_bootstrap, seed)["d"]
    rows = list(values)
    arrays = {r: {m: np.asarray(values[r][m], dtype=np.float64) for m in SCENE_METRICS} for r in rows}
    n_all = len(arrays[rows[0]][SCENE_METRICS[0]])
    keep = np.ones(n_all, dtype=bool)
    for r in rows:
        for m in SCENE_METRICS:
            if len(arrays[r][m]) != n_all:
                raise ValueError(f"paired_mdb_difference: {len(arrays[r][m])} values of {r}/{m} for {n_all} scenes")
            keep &= np.isfinite(arrays[r][m])
    arrays = {r: {m: x[keep] for m, x in ms.items()} for r, ms in arrays.items()}
    n = int(keep.sum())
    if n == 0:
        return {"difference": math.nan, "ci_low": math.nan, "ci_high": math.nan, "num_bootstrap": int(num_bootstrap),
                "fraction_below_zero": math.nan, "scenes": 0}

    def mdb_diff(idx) -> float:
        table = {r: {m: {"mean": float(arrays[r][m][idx].mean()), "cvar": float(cvar(arrays[r][m][idx], alpha))}
                     for m in SCENE_METRICS} for r in rows}
        mdb = mean_difference_from_best(table, rows)
        return mdb[a] - mdb[b]

    full = mdb_diff(np.arange(n))
    rng = np.random.default_rng(seed)
    boot = np.array([mdb_diff(rng.integers(0, n, size=n)) for _ in range(num_bootstrap)]) if num_bootstrap > 1 else np.array([np.nan])
    lo, hi = np.nanquantile(boot, [0.025, 0.975]) if num_bootstrap > 1 else (np.nan, np.nan)
    return {"difference": float(full), "ci_low": float(lo), "ci_high": float(hi), "num_bootstrap": int(num_bootstrap),
            "fraction_below_zero": float(np.mean(boot < 0)) if num_bootstrap > 1 else float("nan"), "scenes": n}


__all__ = ["ADE", "FDE", "MinADE", "MinFDE", "displacement_errors", "cvar", "summarise", "mean_difference_from_best",
           "mdb_columns", "paired_mdb_difference", "SCENE_METRICS", "METRIC_LABELS", "cluster_codes",
           "cluster_bootstrap_weights", "weighted_cvar", "cluster_robust_se", "weighted_stats", "mdb_of",
           "clustered_paired_bootstrap", "cluster_bootstrap_counts", "ClusterResampler", "clustered_bootstrap_draws",
           "paired_interval"]
