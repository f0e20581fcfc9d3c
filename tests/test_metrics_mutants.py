"""The evaluation metrics (:mod:`mpf_train.metrics`) against independent references: loops over
agents, samples and steps for the displacement errors, sorting for CVaR, hand-computed
summaries, and explicitly drawn bootstrap resamples for the intervals."""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from models.batch import Prediction
from mpf_train.metrics import (ADE, FDE, METRIC_LABELS, SCENE_METRICS, MinADE, MinFDE, cvar, displacement_errors,
                               mdb_columns, mean_difference_from_best, paired_mdb_difference, summarise)

# ---------------------------------------------------------------------- references


def _reference_errors(pos: np.ndarray, fut: np.ndarray, mask: np.ndarray) -> dict[str, np.ndarray]:
    """Loops over agents (flattened batch), samples and steps; NaN for an unobserved agent."""
    lead = mask.shape[:-1]
    pos = pos.reshape(-1, *pos.shape[-3:])
    fut = fut.reshape(-1, *fut.shape[-2:])
    mask = mask.reshape(-1, mask.shape[-1])
    out = {k: np.full(len(mask), np.nan) for k in SCENE_METRICS}
    for a in range(len(mask)):
        steps = [k for k in range(mask.shape[-1]) if mask[a, k]]
        if not steps:
            continue
        last = max(steps)
        ades, fdes = [], []
        for i in range(pos.shape[1]):
            e = [math.hypot(*(pos[a, i, k] - fut[a, k, :2])) for k in steps]
            ades.append(sum(e) / len(e))
            fdes.append(math.hypot(*(pos[a, i, last] - fut[a, last, :2])))
        out["ade"][a], out["fde"][a] = np.mean(ades), np.mean(fdes)
        out["min_ade"][a], out["min_fde"][a] = min(ades), min(fdes)
    return {k: v.reshape(lead) for k, v in out.items()}


def _cvar_sorted(x: np.ndarray, alpha: float) -> float:
    """Upper-tail CVaR by sorting: the largest values with total weight ``alpha n`` (the last
    one fractionally), divided by ``alpha n``."""
    x = np.sort(np.asarray(x, dtype=np.float64))[::-1]
    budget = alpha * len(x)
    total, used = 0.0, 0.0
    for v in x:
        w = min(1.0, budget - used)
        if w <= 1e-9:
            break
        total += w * v
        used += w
    return total / budget


def _mdb(table: dict[str, list[float]]) -> dict[str, float]:
    """MDB by loops over rows and the 8 columns (values in column order)."""
    cols = len(next(iter(table.values())))
    best = [min(v[j] for v in table.values()) for j in range(cols)]
    return {r: sum((v[j] - best[j]) / best[j] * 100.0 for j in range(cols)) / cols for r, v in table.items()}


def _case(B: tuple[int, ...] = (2, 3), N: int = 4, T: int = 5, seed: int = 0):
    """Random positions, ground truth (heading column included) and a mask with gaps, one
    agent observed only at step 0, one only at its last step, one never."""
    rng = np.random.default_rng(seed)
    pos = rng.normal(scale=3.0, size=(*B, N, T, 2))
    fut = rng.normal(scale=3.0, size=(*B, T, 3))
    mask = rng.random((*B, T)) < 0.6
    flat = mask.reshape(-1, T)
    flat[0] = [True, False, False, False, False]
    flat[1] = [False, False, False, False, True]
    flat[2] = False
    flat[3] = [False, True, False, True, False]
    fut.reshape(-1, T, 3)[~flat] = np.nan  # unobserved steps hold NaN
    return pos, fut, flat.reshape(mask.shape)


def _inputs(pos, fut, mask, dtype=torch.float32):
    pred = Prediction(torch.tensor(pos, dtype=dtype), torch.zeros(pos.shape[:-1], dtype=dtype))
    batch = SimpleNamespace(fut=torch.tensor(fut, dtype=dtype), fut_mask=torch.tensor(mask))
    return pred, batch


# ---------------------------------------------------------------------- per-agent errors


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_displacement_errors_match_loops_over_agents_samples_and_steps(dtype):
    pos, fut, mask = _case()
    e = displacement_errors(*_inputs(pos, fut, mask, dtype))
    ref = _reference_errors(pos, fut, mask)
    assert e["valid"].shape == (2, 3) and e["valid"].dtype == torch.bool
    np.testing.assert_array_equal(e["valid"].numpy(), mask.any(-1))
    for k in SCENE_METRICS:
        assert e[k].dtype == dtype and e[k].shape == (2, 3)
        np.testing.assert_allclose(e[k].numpy(), ref[k], rtol=1e-5 if dtype == torch.float32 else 1e-12,
                                   equal_nan=True, err_msg=k)
    assert torch.isnan(e["ade"].reshape(-1)[2]) and torch.isnan(e["min_fde"].reshape(-1)[2])


def test_final_error_is_at_the_last_observed_step_even_at_the_first_or_last_step():
    """One sample, errors 1, 2, 3 at steps 0..2: observed only at step 0 the FDE is 1, only at
    step 2 it is 3, at steps 0 and 1 it is 2; the ADE averages the observed steps only."""
    pos = np.zeros((4, 1, 3, 2))
    pos[..., 0] = [1.0, 2.0, 3.0]
    fut = np.zeros((4, 3, 3))
    mask = np.array([[True, False, False], [False, False, True], [True, True, False], [False, True, False]])
    e = displacement_errors(*_inputs(pos, fut, mask))
    np.testing.assert_allclose(e["fde"].numpy(), [1.0, 3.0, 2.0, 2.0])
    np.testing.assert_allclose(e["min_fde"].numpy(), [1.0, 3.0, 2.0, 2.0])
    np.testing.assert_allclose(e["ade"].numpy(), [1.0, 3.0, 1.5, 2.0])
    np.testing.assert_allclose(e["min_ade"].numpy(), [1.0, 3.0, 1.5, 2.0])


def test_displacement_errors_use_the_euclidean_distance_of_x_and_y_only():
    pos = np.array([[[[3.0, 4.0]]], [[[-6.0, 8.0]]]])  # [2 agents, 1 sample, 1 step, 2]
    fut = np.array([[[0.0, 0.0, 5.0]], [[0.0, 0.0, -2.0]]])  # the heading column is not a position
    e = displacement_errors(*_inputs(pos, fut, np.ones((2, 1), dtype=bool)))
    np.testing.assert_allclose(e["ade"].numpy(), [5.0, 10.0])
    np.testing.assert_allclose(e["fde"].numpy(), [5.0, 10.0])


def test_displacement_errors_make_their_tensors_on_the_input_device_not_the_default_one():
    """CPU inputs under a different default device (here ``meta``): every helper tensor is made
    where the inputs are, so the errors are computed and come back on the CPU."""
    pos, fut, mask = _case()
    pred, batch = _inputs(pos, fut, mask)
    with torch.device("meta"):
        e = displacement_errors(pred, batch)
    ref = _reference_errors(pos, fut, mask)
    for k in SCENE_METRICS:
        assert e[k].device.type == "cpu", k
        np.testing.assert_allclose(e[k].numpy(), ref[k], rtol=1e-5, equal_nan=True, err_msg=k)
    assert e["valid"].device.type == "cpu"


# ---------------------------------------------------------------------- metric classes


@pytest.mark.parametrize("cls, key", [(ADE, "ade"), (FDE, "fde"), (MinADE, "min_ade"), (MinFDE, "min_fde")])
def test_metric_is_the_mean_over_observed_agents_of_several_batches(cls, key):
    m = cls()
    values = []
    for seed in range(3):
        pos, fut, mask = _case(seed=seed)
        m.update(*_inputs(pos, fut, mask))
        v = _reference_errors(pos, fut, mask)[key]
        values.extend(v[np.isfinite(v)])
    out = m.compute()
    assert out.dtype == torch.float32 and out.shape == ()
    assert out.item() == pytest.approx(np.mean(values), rel=1e-5)
    assert m.count.item() == len(values)
    assert m.sum.item() == pytest.approx(np.sum(values), rel=1e-5)
    assert cls.higher_is_better is False and cls.is_differentiable is False


def test_metric_states_start_at_zero_and_reset():
    m = ADE()
    assert m.sum.item() == 0.0 and m.count.item() == 0.0
    pos, fut, mask = _case()
    m.update(*_inputs(pos, fut, mask))
    m.reset()
    assert m.sum.item() == 0.0 and m.count.item() == 0.0
    pos = np.zeros((1, 1, 1, 2))
    fut = np.zeros((1, 1, 3))
    fut[..., 0] = 2.0
    m.update(*_inputs(pos, fut, np.ones((1, 1), dtype=bool)))
    assert m.compute().item() == 2.0


def test_metric_accumulates_in_double_precision_across_batches():
    """A first batch with a large error does not swallow the small errors of later batches
    (float32 cannot hold 2^24 + 1)."""
    m = ADE()
    big = np.zeros((1, 1, 1, 2))
    big[..., 0] = 2.0 ** 24
    one = np.zeros((1, 1, 1, 2))
    one[..., 0] = 1.0
    fut = np.zeros((1, 1, 3))
    obs = np.ones((1, 1), dtype=bool)
    m.update(*_inputs(big, fut, obs))
    for _ in range(4):
        m.update(*_inputs(one, fut, obs))
    assert m.sum.item() == 2.0 ** 24 + 4
    assert m.compute().item() == pytest.approx((2.0 ** 24 + 4) / 5, rel=1e-7)


def test_metric_sums_one_batch_in_double_precision():
    """The per-batch sum of float32 errors is taken in double precision: errors 2^24 and 1 add
    up to 2^24 + 1, which float32 cannot hold."""
    m = ADE()
    pos = np.zeros((2, 1, 1, 2))
    pos[0, ..., 0] = 2.0 ** 24
    pos[1, ..., 0] = 1.0
    m.update(*_inputs(pos, np.zeros((2, 1, 3)), np.ones((2, 1), dtype=bool)))
    assert m.sum.item() == 2.0 ** 24 + 1 and m.count.item() == 2


def test_metric_states_are_double_precision():
    """Both states are float64: a float32 count would stop counting agents at 2^24."""
    m = MinFDE()
    assert m.sum.dtype == torch.float64 and m.count.dtype == torch.float64
    m.update(*_inputs(*_case()[:3]))
    assert m.sum.dtype == torch.float64 and m.count.dtype == torch.float64


def test_metric_states_are_summed_across_processes():
    m = FDE()
    for name in ("sum", "count"):
        reduce = m._reductions[name]
        assert reduce is not None, name
        assert reduce(torch.tensor([1.5, 2.0, 4.0], dtype=torch.float64)).item() == 7.5, name


def test_metric_labels_and_scene_metrics():
    assert SCENE_METRICS == ("ade", "fde", "min_ade", "min_fde")
    assert METRIC_LABELS == {"ade": "ADE", "fde": "FDE", "min_ade": "minADE", "min_fde": "minFDE"}
    assert mdb_columns() == [("mean", "ade"), ("mean", "fde"), ("mean", "min_ade"), ("mean", "min_fde"),
                             ("cvar", "ade"), ("cvar", "fde"), ("cvar", "min_ade"), ("cvar", "min_fde")]
    assert [c.key for c in (ADE, FDE, MinADE, MinFDE)] == list(SCENE_METRICS)


# ---------------------------------------------------------------------- CVaR


@pytest.mark.parametrize("alpha", [0.05, 0.1, 0.25, 0.3, 0.5, 0.999, 1.0])
@pytest.mark.parametrize("n", [1, 2, 7, 10, 33])
def test_cvar_matches_sorting(n, alpha):
    x = np.random.default_rng(n).normal(size=n)  # negative values included
    assert cvar(x, alpha) == pytest.approx(_cvar_sorted(x, alpha), rel=1e-12, abs=1e-12)


def test_cvar_default_alpha_is_a_tenth():
    x = np.arange(1.0, 21.0)
    assert cvar(x) == pytest.approx(19.5)  # the worst 2 of 20
    assert cvar(x) == cvar(x, 0.1)


def test_cvar_along_an_axis_of_a_matrix():
    x = np.random.default_rng(3).normal(size=(4, 30))
    expected = np.array([_cvar_sorted(row, 0.2) for row in x])
    np.testing.assert_allclose(cvar(x, 0.2), expected, rtol=1e-12)
    np.testing.assert_allclose(cvar(x.T, 0.2, axis=0), expected, rtol=1e-12)
    np.testing.assert_allclose(cvar(x[None], 0.2, axis=-1)[0], expected, rtol=1e-12)
    np.testing.assert_allclose(cvar(x, 0.2, axis=0), [_cvar_sorted(col, 0.2) for col in x.T], rtol=1e-12)


def test_cvar_of_one_value_and_of_all_values():
    assert cvar(np.array([4.5]), 0.1) == 4.5
    x = np.random.default_rng(5).normal(size=101)
    assert cvar(x, 1.0) == pytest.approx(x.mean(), rel=1e-13)


def test_cvar_of_no_values_is_nan_of_the_remaining_shape():
    out = cvar(np.zeros((3, 0)))
    assert out.shape == (3,) and np.isnan(out).all()
    assert np.isnan(cvar(np.array([])))


@pytest.mark.parametrize("alpha", [0.0, -0.1, 1.0000001, 2.0])
def test_cvar_rejects_alpha_outside_zero_one(alpha):
    with pytest.raises(ValueError, match=r"^cvar: alpha must be in \(0, 1\], got "):
        cvar(np.arange(5.0), alpha)


def test_cvar_rounding_of_alpha_n_gives_the_boundary_value_no_spurious_weight():
    """alpha n = 0.29 x 100 is 28.999999999999996 in floating point: the CVaR is the mean of
    exactly the 29 largest values. The values are chosen so that a boundary weight off by
    1e-15 changes the result visibly (their sum nearly cancels, the next values are large)."""
    x = np.concatenate([np.ones(28), [-27.99999], np.full(71, -1e6)])
    rng = np.random.default_rng(0)
    x = rng.permutation(x)
    expected = (28.0 - 27.99999) / 29
    assert cvar(x, 0.29) == pytest.approx(expected, rel=1e-9)


def _cvar_sorted_fast(x: np.ndarray, alpha: float) -> float:
    """:func:`_cvar_sorted` vectorised: weights ``clip(alpha n - i, 0, 1)`` on the values sorted
    in decreasing order."""
    budget = alpha * len(x)
    w = np.clip(budget - np.arange(len(x)), 0.0, 1.0)
    return float((w * np.sort(x)[::-1]).sum() / budget)


def test_cvar_of_many_values_matches_sorting():
    """Hundreds to thousands of values, where a partial partition (not a full sort) selects the
    tail and the boundary value: many sizes, several alphas, rows of a matrix."""
    for seed in range(400):
        rng = np.random.default_rng(seed)
        x = rng.normal(size=int(rng.integers(200, 3000)))
        for alpha in (0.1, 0.25, 0.5, 0.75, 0.9):
            assert cvar(x, alpha) == pytest.approx(_cvar_sorted_fast(x, alpha), rel=1e-12), (seed, alpha)
    xs = np.random.default_rng(31).normal(size=(3, 3000))
    np.testing.assert_allclose(cvar(xs, 0.1), [_cvar_sorted(r, 0.1) for r in xs], rtol=1e-12)


def test_cvar_with_alpha_one_is_exactly_the_mean_along_the_axis():
    x = np.random.default_rng(32).normal(size=(3, 101))
    assert cvar(x[0], 1.0) == x[0].mean()
    np.testing.assert_array_equal(cvar(x, 1.0), x.mean(-1))
    np.testing.assert_array_equal(cvar(x, 1.0, axis=0), x.mean(0))


def test_cvar_computes_in_double_precision_for_float32_input():
    """float32 cannot hold 2^24 + 1: the mean of the two largest of (2^24, 1, 0, 0) is 2^23 + 0.5."""
    x = np.array([0.0, 2.0 ** 24, 0.0, 1.0], dtype=np.float32)
    assert cvar(x, 0.5) == 2.0 ** 23 + 0.5
    assert cvar(x[[1, 3]], 1.0) == 2.0 ** 23 + 0.5
    assert cvar(x, 0.5).dtype == np.float64


# ---------------------------------------------------------------------- summaries


def test_summarise_hand_computed_mean_and_interval():
    x = np.array([1.0, 2.0, 3.0, 4.0])
    s = summarise(x, alpha=0.25, num_bootstrap=0)
    assert s["n"] == 4
    assert s["mean"] == 2.5
    # sample std sqrt(5/3), interval 1.96 s / sqrt(4)
    assert s["mean_ci"] == pytest.approx(1.96 * math.sqrt(5.0 / 3.0) / 2.0, rel=1e-14)
    assert s["cvar"] == 4.0
    assert math.isnan(s["cvar_ci"])
    assert set(s) == {"mean", "mean_ci", "cvar", "cvar_ci", "n"}


def test_summarise_drops_nan_and_infinite_values():
    x = np.array([np.nan, 1.0, np.inf, 3.0, -np.inf, np.nan])
    s = summarise(x, alpha=0.5, num_bootstrap=0)
    assert s["n"] == 2 and s["mean"] == 2.0 and s["cvar"] == 3.0
    assert s["mean_ci"] == pytest.approx(1.96 * math.sqrt(2.0) / math.sqrt(2.0))


def test_summarise_of_no_finite_value():
    s = summarise(np.array([np.nan, np.inf]))
    assert s["n"] == 0 and set(s) == {"mean", "mean_ci", "cvar", "cvar_ci", "n"}
    assert all(math.isnan(s[k]) for k in ("mean", "mean_ci", "cvar", "cvar_ci"))


def test_summarise_of_one_value_has_no_intervals():
    s = summarise(np.array([7.0]), num_bootstrap=100)
    assert s["n"] == 1 and s["mean"] == 7.0 and s["cvar"] == 7.0
    assert math.isnan(s["mean_ci"]) and math.isnan(s["cvar_ci"])


def test_summarise_of_one_value_or_one_resample_warns_nothing():
    """Undefined intervals are NaN without a NumPy warning (degrees of freedom, empty slices)."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        s = summarise(np.array([7.0]), num_bootstrap=100)
        assert math.isnan(s["mean_ci"]) and math.isnan(s["cvar_ci"])
        t = summarise(np.arange(10.0), num_bootstrap=1)
        assert math.isnan(t["cvar_ci"]) and np.isfinite(t["mean_ci"])
        u = summarise(np.arange(10.0), num_bootstrap=0)
        assert math.isnan(u["cvar_ci"])


def test_summarise_of_two_values_has_both_intervals():
    x = np.array([1.0, 3.0])
    s = summarise(x, alpha=0.5, num_bootstrap=30, seed=1)
    assert s["mean_ci"] == pytest.approx(1.96 * math.sqrt(2.0) / math.sqrt(2.0))
    assert s["cvar_ci"] == pytest.approx(_bootstrap_cvar_ci(x, 0.5, 30, 1), rel=1e-12)
    assert s["cvar_ci"] > 0.0


def test_summarise_computes_in_double_precision_for_float32_input():
    x = np.array([2.0 ** 24, 1.0], dtype=np.float32)
    s = summarise(x, alpha=0.5, num_bootstrap=0)
    assert s["mean"] == 2.0 ** 23 + 0.5
    assert s["mean_ci"] == pytest.approx(1.96 * (2.0 ** 24 - 1) / math.sqrt(2.0) / math.sqrt(2.0), rel=1e-15)


def _bootstrap_cvar_ci(x, alpha, num_bootstrap, seed):
    """1.96 standard deviations (ddof 1) of the CVaR of ``num_bootstrap`` resamples drawn as one
    block ``default_rng(seed).integers(0, n, (num_bootstrap, n))``."""
    idx = np.random.default_rng(seed).integers(0, len(x), size=(num_bootstrap, len(x)))
    boot = [_cvar_sorted(x[row], alpha) for row in idx]
    return 1.96 * float(np.std(boot, ddof=1))


@pytest.mark.parametrize("num_bootstrap, chunk", [(2, 25), (60, 25), (61, 7), (50, 50), (24, 25)])
def test_summarise_cvar_interval_is_the_seeded_bootstrap_standard_error(num_bootstrap, chunk):
    x = np.random.default_rng(8).gamma(2.0, size=37)
    s = summarise(x, alpha=0.2, num_bootstrap=num_bootstrap, seed=3, chunk=chunk)
    assert s["cvar_ci"] == pytest.approx(_bootstrap_cvar_ci(x, 0.2, num_bootstrap, 3), rel=1e-12)
    assert s["cvar"] == pytest.approx(_cvar_sorted(x, 0.2), rel=1e-12)


def test_summarise_defaults_are_alpha_a_tenth_1000_resamples_seed_zero():
    x = np.random.default_rng(9).gamma(2.0, size=30)
    s = summarise(x)
    assert s["cvar"] == pytest.approx(_cvar_sorted(x, 0.1), rel=1e-12)
    assert s["cvar_ci"] == pytest.approx(_bootstrap_cvar_ci(x, 0.1, 1000, 0), rel=1e-12)
    assert np.isfinite(summarise(x, num_bootstrap=2)["cvar_ci"])
    assert math.isnan(summarise(x, num_bootstrap=1)["cvar_ci"])


# ---------------------------------------------------------------------- MDB


def _row(vals):
    return {m: {"mean": vals[i], "cvar": vals[4 + i]} for i, m in enumerate(SCENE_METRICS)}


def test_mdb_matches_loops_over_rows_and_columns():
    rng = np.random.default_rng(10)
    vals = {r: list(rng.uniform(0.5, 3.0, size=8)) for r in "pqrs"}
    table = {r: _row(v) for r, v in vals.items()}
    got = mean_difference_from_best(table)
    ref = _mdb(vals)
    assert list(got) == list("pqrs")
    for r in "pqrs":
        assert got[r] == pytest.approx(ref[r], rel=1e-12)
    sub = mean_difference_from_best(table, ["s", "q", "missing"])
    assert list(sub) == ["s", "q"]
    ref_sub = _mdb({"s": vals["s"], "q": vals["q"]})
    assert sub["s"] == pytest.approx(ref_sub["s"], rel=1e-12) and sub["q"] == pytest.approx(ref_sub["q"], rel=1e-12)


def test_mdb_of_the_best_row_on_every_column_is_zero_and_of_a_doubled_row_100():
    base = [1.0, 2.0, 0.5, 1.5, 3.0, 4.0, 1.0, 2.5]
    table = {"best": _row(base), "double": _row([2 * v for v in base])}
    assert mean_difference_from_best(table) == {"best": 0.0, "double": 100.0}


def test_mdb_computes_in_double_precision_for_float32_entries():
    """Table entries straight from float32 arrays: the relative differences are taken in float64."""
    rng = np.random.default_rng(33)
    vals = {r: list(rng.uniform(0.5, 3.0, size=8).astype(np.float32)) for r in "pq"}
    got = mean_difference_from_best({r: _row(v) for r, v in vals.items()})
    ref = _mdb({r: [float(x) for x in v] for r, v in vals.items()})
    for r in "pq":
        assert got[r] == pytest.approx(ref[r], rel=1e-13, abs=1e-13)


# ---------------------------------------------------------------------- paired MDB difference


def _values(seed=11, n=40):
    """Rows a (clearly worse), b and c (b with per-scene noise: neither is better on every
    resample)."""
    rng = np.random.default_rng(seed)
    b = {m: rng.gamma(2.0, size=n) for m in SCENE_METRICS}
    c = {m: v * rng.lognormal(-0.05, 0.3, size=n) for m, v in b.items()}
    a = {m: v * 1.5 + rng.gamma(1.0, size=n) for m, v in b.items()}
    return {"a": a, "b": b, "c": c}


def _mdb_diff(values, idx, a, b, alpha):
    table = {r: [float(np.mean(values[r][m][idx])) for m in SCENE_METRICS]
             + [_cvar_sorted(values[r][m][idx], alpha) for m in SCENE_METRICS] for r in values}
    mdb = _mdb(table)
    return mdb[a] - mdb[b]


def test_paired_mdb_difference_matches_an_explicit_paired_bootstrap():
    values = _values()
    out = paired_mdb_difference(values, "b", "c", alpha=0.25, num_bootstrap=40, seed=5)
    assert out["difference"] == pytest.approx(_mdb_diff(values, np.arange(40), "b", "c", 0.25), rel=1e-10)
    rng = np.random.default_rng(5)
    boot = np.array([_mdb_diff(values, rng.integers(0, 40, size=40), "b", "c", 0.25) for _ in range(40)])
    lo, hi = np.quantile(boot, [0.025, 0.975])
    assert out["ci_low"] == pytest.approx(lo, rel=1e-10) and out["ci_high"] == pytest.approx(hi, rel=1e-10)
    assert out["fraction_below_zero"] == np.mean(boot < 0)
    assert 0.0 < out["fraction_below_zero"] < 1.0  # the case is not one-sided
    assert out["num_bootstrap"] == 40 and isinstance(out["num_bootstrap"], int)


def test_paired_mdb_difference_defaults_alpha_a_tenth_200_resamples_seed_zero():
    values = _values(12, n=30)
    out = paired_mdb_difference(values, "a", "b")
    assert out["num_bootstrap"] == 200
    assert out["difference"] == pytest.approx(_mdb_diff(values, np.arange(30), "a", "b", 0.1), rel=1e-10)
    rng = np.random.default_rng(0)
    boot = np.array([_mdb_diff(values, rng.integers(0, 30, size=30), "a", "b", 0.1) for _ in range(200)])
    assert out["ci_low"] == pytest.approx(np.quantile(boot, 0.025), rel=1e-10)
    assert out["ci_high"] == pytest.approx(np.quantile(boot, 0.975), rel=1e-10)


def test_paired_mdb_difference_of_a_row_with_itself_is_zero_with_nothing_below_zero():
    values = _values(13, n=20)
    values["copy"] = {m: v.copy() for m, v in values["a"].items()}
    out = paired_mdb_difference(values, "a", "copy", num_bootstrap=20)
    assert out["difference"] == 0.0 and out["ci_low"] == 0.0 and out["ci_high"] == 0.0
    assert out["fraction_below_zero"] == 0.0


def test_paired_mdb_difference_without_resamples_has_no_interval():
    """NaN interval and fraction, without a NumPy warning (quantiles of an all-NaN array)."""
    import warnings

    values = _values(14, n=20)
    for nb in (0, 1):
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            out = paired_mdb_difference(values, "a", "c", num_bootstrap=nb)
        assert out["difference"] == pytest.approx(_mdb_diff(values, np.arange(20), "a", "c", 0.1), rel=1e-10)
        assert math.isnan(out["ci_low"]) and math.isnan(out["ci_high"]) and math.isnan(out["fraction_below_zero"])
        assert out["num_bootstrap"] == nb
    two = paired_mdb_difference(values, "a", "c", num_bootstrap=2)
    assert np.isfinite(two["ci_low"]) and np.isfinite(two["ci_high"]) and two["ci_low"] <= two["ci_high"]
    assert two["fraction_below_zero"] in (0.0, 0.5, 1.0)
    assert set(two) == {"difference", "ci_low", "ci_high", "num_bootstrap", "fraction_below_zero", "scenes"}
    assert two["scenes"] == 20
