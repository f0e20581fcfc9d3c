import math

import pytest
import torch

from models.batch import Prediction
from mpf_train.data.synthetic import make_synthetic_batch
from mpf_train.metrics import ADE, FDE, MinADE, MinFDE, displacement_errors


def _case():
    """Two agents, N = 2 samples, T = 3; agent 1's last future step is unobserved."""
    batch = make_synthetic_batch(2, horizon=3)
    batch.fut[..., :2] = 0.0
    batch.fut_mask[1, 2] = False
    batch.fut[1, 2, :2] = float("nan")
    pos = torch.zeros(2, 2, 3, 2)
    pos[0, 0, :, 0] = torch.tensor([1.0, 2.0, 3.0])  # errors 1, 2, 3
    pos[0, 1, :, 1] = torch.tensor([0.0, 0.0, 4.0])  # errors 0, 0, 4
    pos[1, 0] = torch.tensor([[3.0, 4.0], [3.0, 4.0], [100.0, 0.0]])  # errors 5, 5, (masked)
    pos[1, 1, :, 0] = torch.tensor([1.0, 1.0, 50.0])  # errors 1, 1, (masked)
    return Prediction(pos, torch.zeros(2, 2, 3)), batch


def test_displacement_errors_hand_computed():
    pred, batch = _case()
    e = displacement_errors(pred, batch)
    torch.testing.assert_close(e["ade"], torch.tensor([(2.0 + 4.0 / 3) / 2, (5.0 + 1.0) / 2]))
    torch.testing.assert_close(e["min_ade"], torch.tensor([4.0 / 3, 1.0]))
    torch.testing.assert_close(e["fde"], torch.tensor([3.5, 3.0]))
    torch.testing.assert_close(e["min_fde"], torch.tensor([3.0, 1.0]))
    assert e["valid"].all()


def test_metric_classes_average_over_agents_and_skip_unobserved():
    pred, batch = _case()
    expected = {ADE: (5 / 3 + 3.0) / 2, FDE: (3.5 + 3.0) / 2, MinADE: (4 / 3 + 1.0) / 2, MinFDE: (3.0 + 1.0) / 2}
    for cls, value in expected.items():
        m = cls()
        m.update(pred, batch)
        assert m.compute().item() == pytest.approx(value)
        # a second update with an agent without any observed step changes nothing
        batch2 = batch.index(slice(0, 1))
        batch2.fut_mask = torch.zeros_like(batch2.fut_mask)
        m.update(Prediction(pred.positions[:1], pred.headings[:1]), batch2)
        assert m.compute().item() == pytest.approx(value)
        assert m.count.item() == 2
    # states are sums reduced by "sum": two half-batches equal one batch
    a, b = ADE(), ADE()
    a.update(Prediction(pred.positions[:1], pred.headings[:1]), batch.index(slice(0, 1)))
    b.update(Prediction(pred.positions[1:], pred.headings[1:]), batch.index(slice(1, 2)))
    assert a._reductions["sum"] is not None and ADE()._defaults.keys() == {"sum", "count"}
    assert ((a.sum + b.sum) / (a.count + b.count)).item() == pytest.approx(expected[ADE])


def test_unobserved_agent_gives_nan_per_sample_errors():
    pred, batch = _case()
    batch.fut_mask[0] = False
    e = displacement_errors(pred, batch)
    assert not e["valid"][0] and e["valid"][1]
    assert math.isnan(e["ade"][0]) and math.isnan(e["min_fde"][0])


# ---------------------------------------------------------------------- Table 1 statistics
import numpy as np  # noqa: E402

from mpf_train.metrics import cvar, mean_difference_from_best, summarise  # noqa: E402


def _cvar_rockafellar_uryasev(x: np.ndarray, alpha: float) -> float:
    """min_c c + E[(x - c)+] / alpha by brute force over the data points (the minimum of this
    piecewise-linear convex function lies at one of them)."""
    return min(c + np.maximum(x - c, 0.0).mean() / alpha for c in x)


@pytest.mark.parametrize("n", [1, 3, 9, 10, 11, 57, 200])
@pytest.mark.parametrize("alpha", [0.1, 0.25, 1.0])
def test_cvar_equals_the_rockafellar_uryasev_minimum(n, alpha):
    x = np.random.default_rng(n).gamma(2.0, size=n)
    assert cvar(x, alpha) == pytest.approx(_cvar_rockafellar_uryasev(x, alpha), rel=1e-12)


def test_cvar_is_the_mean_of_the_worst_tenth_and_ignores_order():
    x = np.arange(1.0, 101.0)
    assert cvar(x, 0.1) == pytest.approx(np.mean(np.arange(91.0, 101.0)))
    rng = np.random.default_rng(0)
    assert cvar(rng.permutation(x), 0.1) == cvar(x, 0.1)


def test_mean_interval_covers_the_true_mean_about_95_percent():
    rng = np.random.default_rng(1)
    hits = 0
    for _ in range(400):
        s = summarise(rng.normal(3.0, 2.0, size=100), num_bootstrap=0)
        hits += abs(s["mean"] - 3.0) <= s["mean_ci"]
    assert 0.92 <= hits / 400 <= 0.98


def test_cvar_bootstrap_interval_matches_the_asymptotic_formula():
    """For Exp(1), sqrt(n) (CVaR_hat - CVaR) -> N(0, Var[(X - VaR)+] / alpha^2) = N(0, 19)."""
    x = np.random.default_rng(2).exponential(size=20000)
    s = summarise(x, alpha=0.1, num_bootstrap=400, seed=0)
    assert s["cvar"] == pytest.approx(1.0 + math.log(10.0), abs=0.1)
    assert s["cvar_ci"] == pytest.approx(1.96 * math.sqrt(19.0 / 20000), rel=0.15)
    assert summarise(x, num_bootstrap=50, seed=3) == summarise(x, num_bootstrap=50, seed=3)  # seeded


def test_mdb_hand_computed():
    def row(*vals):  # mean ADE, FDE, minADE, minFDE, then CVaR of each
        keys = ("ade", "fde", "min_ade", "min_fde")
        return {k: {"mean": vals[i], "cvar": vals[4 + i]} for i, k in enumerate(keys)}

    table = {"a": row(1, 2, 1, 2, 4, 8, 4, 8), "b": row(2, 2, 0.5, 1, 4, 8, 4, 8), "c": row(1, 2, 0.5, 1, 4, 8, 2, 4)}
    mdb = mean_difference_from_best(table)
    # a: minADE +100 %, minFDE +100 %, CVaR minADE +100 %, CVaR minFDE +100 % -> 400 / 8
    assert mdb == pytest.approx({"a": 50.0, "b": (100 + 100 + 100) / 8, "c": 0.0})
    # the best is taken among the rows compared
    assert mean_difference_from_best(table, ["a", "b"]) == pytest.approx({"a": 25.0, "b": 12.5})
    assert summarise(np.array([np.nan, np.nan]))["n"] == 0


def test_paired_mdb_difference():
    from mpf_train.metrics import SCENE_METRICS, paired_mdb_difference

    rng = np.random.default_rng(4)
    base = {m: rng.gamma(2.0, size=500) for m in SCENE_METRICS}
    worse = {m: v * 1.3 for m, v in base.items()}
    slightly = {m: v * 1.01 for m, v in base.items()}
    values = {"a": base, "b": dict(base), "c": worse, "d": slightly}
    same = paired_mdb_difference(values, "a", "b", num_bootstrap=50)
    assert same["difference"] == 0.0 and same["ci_low"] == 0.0 and same["ci_high"] == 0.0
    better = paired_mdb_difference(values, "a", "d", num_bootstrap=50)
    # a is 1 % better than d on every scene: MDB(a) = 0, MDB(d) = 1 % on every resample
    assert better["difference"] == pytest.approx(-1.0) and better["ci_high"] == pytest.approx(-1.0)
    assert paired_mdb_difference(values, "c", "a", num_bootstrap=50)["ci_low"] == pytest.approx(30.0)


def _brute_force_mdb_difference(values, a, b, alpha):
    """MDB(a) - MDB(b) by loops: the scenes finite in every row and metric, each row's mean and
    CVaR_alpha (the worst floor(alpha n) scenes plus the boundary one's fractional weight) per
    metric, the best among the rows per column."""
    from mpf_train.metrics import SCENE_METRICS

    rows = list(values)
    n = len(values[rows[0]]["ade"])
    kept = [i for i in range(n) if all(math.isfinite(values[r][m][i]) for r in rows for m in SCENE_METRICS)]
    cols = {}
    for r in rows:
        cols[r] = []
        for stat in ("mean", "cvar"):
            for m in SCENE_METRICS:
                x = [float(values[r][m][i]) for i in kept]
                if stat == "mean":
                    cols[r].append(sum(x) / len(x))
                else:
                    worst = sorted(x, reverse=True)
                    k = alpha * len(x)
                    whole = int(math.floor(k + 1e-9))
                    total = sum(worst[:whole]) + ((k - whole) * worst[whole] if whole < len(worst) else 0.0)
                    cols[r].append(total / k)
    best = [min(cols[r][j] for r in rows) for j in range(8)]
    mdb = {r: sum((cols[r][j] - best[j]) / best[j] * 100 for j in range(8)) / 8 for r in rows}
    return mdb[a] - mdb[b], len(kept)


@pytest.mark.parametrize("with_clusters", [False, True])
def test_paired_mdb_difference_drops_a_non_finite_scene_from_every_row(with_clusters):
    """A scene that is NaN or inf in any row or metric is dropped for every row (as the
    clustered path does): the difference equals a brute-force loop over the scenes finite
    everywhere, and the whole result (interval included) equals that of the data without
    those scenes."""
    from mpf_train.metrics import SCENE_METRICS, paired_mdb_difference

    rng = np.random.default_rng(21)
    n = 120
    values = {r: {m: rng.gamma(2.0, size=n) * scale for m in SCENE_METRICS} for r, scale in (("a", 1.0), ("b", 1.1), ("c", 1.3))}
    values["a"]["ade"][[3, 50]] = np.nan  # non-finite in a only
    values["b"]["min_fde"][[7, 50, 90]] = [np.inf, np.nan, -np.inf]  # in b only (50 in both)
    values["c"]["fde"][11] = np.nan  # in a third row
    bad = {3, 7, 11, 50, 90}
    clusters = np.arange(n) // 3 if with_clusters else None
    out = paired_mdb_difference(values, "a", "b", alpha=0.1, num_bootstrap=30, seed=2, clusters=clusters)
    expected, kept = _brute_force_mdb_difference(values, "a", "b", 0.1)
    assert kept == n - len(bad)
    assert math.isfinite(out["difference"]) and out["difference"] == pytest.approx(expected, rel=1e-9, abs=1e-9)
    assert out["scenes"] == kept
    good = np.array([i not in bad for i in range(n)])
    clean = {r: {m: x[good] for m, x in ms.items()} for r, ms in values.items()}
    same = paired_mdb_difference(clean, "a", "b", alpha=0.1, num_bootstrap=30, seed=2,
                                 clusters=None if clusters is None else clusters[good])
    assert out == same
    assert np.isfinite([out["ci_low"], out["ci_high"]]).all() and out["ci_low"] <= out["difference"] <= out["ci_high"]


def test_paired_mdb_difference_with_no_finite_scene_is_nan():
    from mpf_train.metrics import SCENE_METRICS, paired_mdb_difference

    values = {r: {m: np.array([1.0, np.nan]) if r == "a" else np.array([np.nan, 2.0]) for m in SCENE_METRICS} for r in "ab"}
    out = paired_mdb_difference(values, "a", "b", num_bootstrap=10)
    assert out["scenes"] == 0 and math.isnan(out["difference"]) and math.isnan(out["ci_low"])
