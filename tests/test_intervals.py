"""Intervals that resample whole agent tracks, paired claims and common random numbers."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mpf_train.metrics import (SCENE_METRICS, cluster_bootstrap_weights, cluster_codes, cluster_robust_se,
                               clustered_paired_bootstrap, cvar, mdb_of, mean_difference_from_best, summarise,
                               weighted_cvar, weighted_stats)


def _ar1(rng: np.random.Generator, clusters: int, length: int, rho: float) -> np.ndarray:
    """``clusters`` independent stationary AR(1) series (N(0, 1) marginals) of ``length``
    steps, concatenated: the scenes of one agent are correlated, agents are independent."""
    e = rng.normal(size=(clusters, length))
    x = np.empty((clusters, length))
    x[:, 0] = e[:, 0]
    for t in range(1, length):
        x[:, t] = rho * x[:, t - 1] + math.sqrt(1 - rho * rho) * e[:, t]
    return x.reshape(-1)


def test_clustered_intervals_cover_the_true_value_and_scene_level_ones_do_not():
    """Agents' scenes with AR(1) errors (rho = 0.9, 30 scenes per agent, 60 agents): the 95 %
    interval of the mean that resamples agents covers the true mean (0) in about 95 % of 400
    repeats; the one that treats scenes as independent in well under 60 %. The same for CVaR_0.1
    (true value phi(z_0.9) / 0.1 of the N(0, 1) marginal) over 150 repeats: the clustered
    bootstrap covers ~90 % (the empirical CVaR is biased low on small samples), the scene-level one
    ~45 %. Measured: mean 0.95 / 0.43, CVaR 0.90 / 0.47."""
    from scipy.stats import norm

    rho, C, m = 0.9, 60, 30
    codes = np.repeat(np.arange(C), m)
    rng = np.random.default_rng(1)
    hits_c = hits_s = 0
    for _ in range(400):
        x = _ar1(rng, C, m, rho)
        c, s = summarise(x, num_bootstrap=0, clusters=codes), summarise(x, num_bootstrap=0)
        hits_c += abs(c["mean"]) <= c["mean_ci"]
        hits_s += abs(s["mean"]) <= s["mean_ci"]
    assert 0.92 <= hits_c / 400 <= 0.98, hits_c
    assert hits_s / 400 < 0.6, hits_s
    true_cvar = norm.pdf(norm.ppf(0.9)) / 0.1
    hits_c = hits_s = 0
    for r in range(150):
        x = _ar1(rng, C, m, rho)
        c, s = summarise(x, num_bootstrap=100, seed=r, clusters=codes), summarise(x, num_bootstrap=100, seed=r)
        hits_c += abs(c["cvar"] - true_cvar) <= c["cvar_ci"]
        hits_s += abs(s["cvar"] - true_cvar) <= s["cvar_ci"]
    assert hits_c / 150 >= 0.84, hits_c
    assert hits_s / 150 < 0.6, hits_s


def test_cluster_robust_se_of_equal_clusters_is_the_se_of_the_cluster_means():
    """With clusters of equal size the sandwich standard error of the mean equals the ordinary
    standard error of the C cluster means (an independent formula); with one scene per cluster
    it is the scene-level one."""
    rng = np.random.default_rng(0)
    C, m = 17, 6
    x = rng.normal(size=(C, m)) + rng.normal(size=(C, 1))
    codes = np.repeat(np.arange(C), m)
    means = x.mean(1)
    assert cluster_robust_se(x.reshape(-1), codes, C) == pytest.approx(means.std(ddof=1) / math.sqrt(C), rel=1e-12)
    y = rng.normal(size=50)
    single = summarise(y, num_bootstrap=0, clusters=np.arange(50))
    assert single["mean_ci"] == pytest.approx(1.96 * y.std(ddof=1) / math.sqrt(50), rel=1e-12)
    assert single["clusters"] == 50 and math.isnan(cluster_robust_se(y[:3], np.zeros(3, dtype=np.int64), 1))


def test_cluster_codes_name_each_recording_and_agent_once():
    rec = np.array([0, 0, 1, 1, 0, 2])
    agent = np.array([5, 5, 5, 7, 6, 5])
    codes = cluster_codes(rec, agent)
    assert len(np.unique(codes)) == 5
    assert codes[0] == codes[1] and len({codes[1], codes[2], codes[3], codes[4], codes[5]}) == 5
    with pytest.raises(ValueError, match=r"^cluster_codes: give at least one key array$"):
        cluster_codes()


def test_cluster_codes_of_one_scene_of_none_and_of_two_dimensional_keys():
    """Codes are int64 ``[n]`` for any key shape (keys are flattened first), one scene is one
    cluster, no scene gives an empty int64 array."""
    one = cluster_codes(np.array([3]), np.array([9]))
    assert one.tolist() == [0] and one.dtype == np.int64
    none = cluster_codes(np.zeros(0, dtype=np.int32))
    assert none.shape == (0,) and none.dtype == np.int64
    rec = np.array([[0, 0, 1], [1, 2, 2]], dtype=np.int32)
    agent = np.array([[4, 4, 4], [5, 5, 6]], dtype=np.int32)
    codes = cluster_codes(rec, agent)
    assert codes.shape == (6,) and codes.dtype == np.int64
    assert codes.tolist() == [0, 0, 1, 2, 3, 4]  # (0,4) (0,4) (1,4) (1,5) (2,5) (2,6), in sorted key order


def test_weighted_cvar_of_integer_weights_is_the_cvar_of_the_repeated_values():
    rng = np.random.default_rng(3)
    x = rng.normal(size=57)
    w = rng.integers(0, 4, size=(6, 57))
    for alpha in (0.1, 0.25, 1.0):
        ref = [cvar(np.repeat(x, wi), alpha) for wi in w]
        np.testing.assert_allclose(weighted_cvar(x, w, alpha), ref, rtol=1e-12)
    with pytest.raises(ValueError, match="alpha must be in"):
        weighted_cvar(x, w, 0.0)


def test_cluster_bootstrap_weights_count_each_drawn_cluster():
    """Each resample draws C clusters with replacement: a scene's weight is how often its
    cluster was drawn, the weights of a cluster's scenes are equal, and the draws are the
    generator's integers (reproduced here by hand)."""
    codes = np.array([0, 0, 1, 2, 2, 2])
    w = cluster_bootstrap_weights(codes, 3, 4, np.random.default_rng(7))
    draws = np.random.default_rng(7).integers(0, 3, size=(4, 3))
    for b in range(4):
        counts = np.bincount(draws[b], minlength=3)
        np.testing.assert_array_equal(w[b], counts[codes])
    assert (w.reshape(4, -1)[:, [0, 2, 3]].sum(1) == 3).all()  # one scene per cluster: C draws in all


def _values(rng, C=40, m=10):
    codes = np.repeat(np.arange(C), m)
    base = {met: np.abs(rng.normal(1.0, 0.3, size=C * m)) + 0.1 for met in SCENE_METRICS}
    return codes, base


def test_clustered_paired_bootstrap_equals_an_explicit_loop_over_resampled_agents():
    """The paired MDB difference and a paired mean difference against a loop that draws the
    clusters with the same generator, gathers their scenes (repeats included) and computes
    MDB with the unweighted functions."""
    rng = np.random.default_rng(0)
    codes, base = _values(rng)
    values = {"a": base, "b": {k: v * 1.05 + 0.02 * rng.normal(size=v.shape) for k, v in base.items()},
              "c": {k: v * 1.2 for k, v in base.items()}}
    rows = list(values)
    stats = {"mdb": lambda s: mdb_of(s, rows)["a"] - mdb_of(s, rows)["b"],
             "ade": lambda s: s["a"]["ade"]["mean"] - s["b"]["ade"]["mean"]}
    out = clustered_paired_bootstrap(values, codes, stats, num_bootstrap=30, seed=5, chunk=7)
    C = 40
    draw_rng = np.random.default_rng(5)
    ref_mdb, ref_ade = [], []
    for start in range(0, 30, 7):
        draws = draw_rng.integers(0, C, size=(min(7, 30 - start), C))
        for d in draws:
            idx = np.concatenate([np.flatnonzero(codes == c) for c in d])
            table = {r: {k: {"mean": values[r][k][idx].mean(), "cvar": cvar(values[r][k][idx], 0.1)} for k in SCENE_METRICS}
                     for r in rows}
            mdb = mean_difference_from_best(table, rows)
            ref_mdb.append(mdb["a"] - mdb["b"])
            ref_ade.append(table["a"]["ade"]["mean"] - table["b"]["ade"]["mean"])
    for key, ref in (("mdb", ref_mdb), ("ade", ref_ade)):
        lo, hi = np.quantile(ref, [0.025, 0.975])
        assert out[key]["ci_low"] == pytest.approx(lo, rel=1e-9) and out[key]["ci_high"] == pytest.approx(hi, rel=1e-9)
        assert out[key]["fraction_below_zero"] == pytest.approx(np.mean(np.array(ref) < 0))
        assert out[key]["clusters"] == C and out[key]["scenes"] == 400
    table = {r: {k: {"mean": values[r][k].mean(), "cvar": cvar(values[r][k], 0.1)} for k in SCENE_METRICS} for r in rows}
    mdb = mean_difference_from_best(table, rows)
    assert out["mdb"]["difference"] == pytest.approx(mdb["a"] - mdb["b"], rel=1e-9)


def test_paired_bootstrap_drops_a_scene_for_every_row_when_one_row_is_not_finite():
    rng = np.random.default_rng(1)
    codes, base = _values(rng, C=10, m=5)
    other = {k: v.copy() for k, v in base.items()}
    other["fde"][3] = np.nan
    values = {"a": base, "b": other}
    out = clustered_paired_bootstrap(values, codes, {"d": lambda s: s["a"]["ade"]["mean"] - s["b"]["ade"]["mean"]},
                                     num_bootstrap=10)
    assert out["d"]["scenes"] == 49 and out["d"]["difference"] == 0.0
    with pytest.raises(ValueError, match="values for"):
        clustered_paired_bootstrap(values, codes[:-1], {"d": lambda s: 0.0}, num_bootstrap=2)


def test_weighted_stats_under_unit_weights_are_the_plain_mean_and_cvar():
    rng = np.random.default_rng(2)
    _, base = _values(rng, C=5, m=7)
    stats = weighted_stats({"a": base}, np.ones((1, 35)))
    for k in SCENE_METRICS:
        assert stats["a"][k]["mean"][0] == pytest.approx(base[k].mean(), rel=1e-12)
        assert stats["a"][k]["cvar"][0] == pytest.approx(cvar(base[k], 0.1), rel=1e-12)


def test_claims_hold_fail_or_stay_unresolved_by_their_interval():
    """Synthetic rows where MPF is clearly best on MDB and worse than RH on mean ADE, and the
    learned row ties MPF on minADE: the verdicts are holds / holds / not resolved, as the
    intervals say."""
    from mpf_train.report import paper_claims, verdict

    rng = np.random.default_rng(4)
    C, m = 80, 10
    codes = np.repeat(np.arange(C), m)
    agent = np.repeat(rng.normal(size=C), m)  # agents differ: correlated scenes
    noise = lambda: 0.05 * rng.normal(size=C * m)  # noqa: E731

    def row(ade, fde, min_ade, min_fde):
        return {"ade": ade + 0.2 * agent + noise(), "fde": fde + 0.4 * agent + noise(),
                "min_ade": min_ade + 0.1 * agent + noise(), "min_fde": min_fde + 0.2 * agent + noise()}

    values = {"learned": row(3.0, 6.0, 1.0, 2.0), "rh": row(2.0, 4.0, 1.5, 3.0), "mpf": row(2.2, 4.3, 1.0, 2.0),
              "static": row(2.5, 5.0, 1.1, 2.2)}
    for r in values:  # positive errors
        values[r] = {k: np.abs(v) + 0.5 for k, v in values[r].items()}
    res = paper_claims(values, codes, list(values), num_bootstrap=200)
    verdicts = {c["name"]: c["verdict"] for c in res["claims"]}
    assert verdicts["mpf_minus_rh_mdb_paper"] == "holds"
    assert verdicts["mpf_minus_rh_ade"] == "holds" and verdicts["mpf_minus_rh_fde"] == "holds"
    assert verdicts["mpf_minus_learned_min_ade"] == "not resolved"
    assert verdicts["mpf_minus_static_mdb_all"] == "holds"
    assert {"mpf_minus_static_mdb_all", "mpf_minus_rh_ade"} <= set(res["paired"])
    assert verdict({"ci_low": 0.1, "ci_high": 0.3}, "lower") == "does not hold"
    assert verdict({"ci_low": -0.3, "ci_high": -0.1}, "higher") == "does not hold"
    assert verdict({"ci_low": float("nan"), "ci_high": 1.0}, "lower") == "not resolved"


def _correlated_scenes(seed: int, nan_at: int | None = None) -> tuple[dict, list[str]]:
    """Per-scene values of five rows over 60 agent tracks (two recordings), as a scene table."""
    rng = np.random.default_rng(seed)
    C, m = 60, 9
    agent = np.repeat(rng.normal(size=C), m)
    scenes = {"recording": np.repeat(np.arange(C) % 2, m), "agent": np.repeat(np.arange(C) // 2, m),
              "episode": np.repeat(np.arange(C), m), "t": np.tile(np.arange(m), C), "step": np.tile(np.arange(m), C)}
    rows = ["learned", "rh", "cv", "static", "mpf"]
    for i, r in enumerate(rows):
        for j, k in enumerate(("ade", "fde", "min_ade", "min_fde")):
            scenes[f"{r}/{k}"] = np.abs(1.0 + 0.3 * i - 0.2 * j + 0.5 * agent + 0.3 * rng.normal(size=C * m)) + 0.1
    if nan_at is not None:
        scenes["rh/fde"][nan_at] = np.nan
    return scenes, rows


def test_one_shared_bootstrap_gives_the_numbers_of_each_interval_computed_alone():
    """Table 1's cells, MPF minus static and the claims from one clustered bootstrap
    (evaluation_results' fast path) equal each computed alone: summarise per cell,
    paired_mdb_difference, paper_claims (the same resamples: a different seed, chunking or
    cluster order in the shared pass would move them)."""
    from mpf_train.metrics import paired_mdb_difference
    from mpf_train.report import evaluation_results, paper_claims, scene_clusters

    scenes, rows = _correlated_scenes(3)
    res = evaluation_results(scenes, rows, [], num_bootstrap=120, seed=7)
    clusters = scene_clusters(scenes)
    values = {r: {k: scenes[f"{r}/{k}"] for k in ("ade", "fde", "min_ade", "min_fde")} for r in rows}
    for r in rows:
        for k in values[r]:
            alone = summarise(values[r][k], 0.1, 120, 7, clusters=clusters)
            assert res["table"][r][k] == pytest.approx(alone, rel=1e-12, abs=1e-15), (r, k)
    alone = paired_mdb_difference(values, "mpf", "static", 0.1, 120, 7, clusters=clusters)
    assert res["paired"]["mpf_minus_static_mdb_all"] == pytest.approx(alone, rel=1e-12)
    claims = paper_claims(values, clusters, rows, 0.1, 120, 7)
    assert [c["name"] for c in res["claims"]] == [c["name"] for c in claims["claims"]]
    for a, b in zip(res["claims"], claims["claims"]):
        keys = ("difference", "ci_low", "ci_high", "fraction_below_zero")
        assert {k: a[k] for k in keys} == pytest.approx({k: b[k] for k in keys}, rel=1e-12)
        assert a["verdict"] == b["verdict"]
    assert res["table"]["mpf"]["ade"]["cvar_ci"] > 0


def test_a_non_finite_scene_keeps_each_cell_on_its_own_finite_scenes():
    """With one NaN, each cell drops only its own scene (summarise), not the NaN's scene of
    every row (the shared pass would): the other rows' cells equal summarise on all scenes."""
    from mpf_train.report import evaluation_results, scene_clusters

    scenes, rows = _correlated_scenes(5, nan_at=17)
    res = evaluation_results(scenes, rows, [], num_bootstrap=60, seed=2)
    clusters = scene_clusters(scenes)
    assert res["table"]["rh"]["fde"]["n"] == len(scenes["episode"]) - 1
    assert res["table"]["mpf"]["ade"]["n"] == len(scenes["episode"])
    assert res["table"]["mpf"]["ade"] == pytest.approx(summarise(scenes["mpf/ade"], 0.1, 60, 2, clusters=clusters), rel=1e-12)


def test_common_random_numbers_change_counts_only_where_the_beliefs_differ():
    """Two beliefs sampled with the same uniforms: predictor 0's count differs by the number of
    uniforms between the two beliefs' first cdf entries (counted by hand), and equal beliefs give
    equal counts; the uniforms come from the generator, as the sampler would draw them."""
    from models.fusion import Fuser

    fuser = Fuser(sampler="random")
    g = torch.Generator().manual_seed(0)
    u = fuser.draw_uniforms((5,), 20, torch.device("cpu"), g)
    assert torch.equal(u, torch.rand((5, 20), generator=torch.Generator().manual_seed(0)))
    a = torch.tensor([[0.5, 0.5], [0.9, 0.1], [0.2, 0.8], [0.5, 0.5], [0.05, 0.95]]).log()
    b = torch.full((5, 2), 0.5).log()
    ca, cb = fuser.sample_counts(a, 20, uniforms=u), fuser.sample_counts(b, 20, uniforms=u)
    expected = [int(((u[i] >= min(0.5, float(a[i, 0].exp()))) & (u[i] < max(0.5, float(a[i, 0].exp())))).sum())
                for i in range(5)]
    assert ((ca[:, 0] - cb[:, 0]).abs().tolist()) == expected
    assert torch.equal(ca[0], cb[0]) and torch.equal(ca[3], cb[3])
    assert fuser.draw_uniforms((5,), 20, torch.device("cpu")) is not None
    assert Fuser(sampler="rounded").draw_uniforms((5,), 20, torch.device("cpu")) is None
    with pytest.raises(ValueError, match="uniforms must be"):
        fuser.sample_counts(a, 20, uniforms=u[:, :10])


@pytest.mark.parametrize("alpha", [0.1, 0.5, 1.0])
def test_the_cluster_resampler_equals_weighted_stats_of_the_scene_weights(alpha):
    """ClusterResampler (values sorted once, only the top of the order, no [b, n] weights) gives
    the weighted mean and weighted_cvar of the explicit scene weights of the same resamples:
    ties, clusters of very different sizes, resamples that drop the clusters of the largest
    values (so the tail reaches deep into the order and the window must widen)."""
    from mpf_train.metrics import ClusterResampler, cluster_bootstrap_counts

    rng = np.random.default_rng(3)
    sizes = np.r_[1, 2, 400, rng.integers(1, 40, size=30)]
    codes = np.repeat(np.arange(len(sizes)), sizes)
    x = np.round(rng.gamma(2.0, 1.0, size=len(codes)), 1)  # rounded: many ties
    x[codes == 2] += 50.0  # one big cluster holds the largest values
    C = len(sizes)
    counts = cluster_bootstrap_counts(C, 40, np.random.default_rng(5))
    counts[0, 2] = 0.0  # a resample without the big cluster
    counts[1] = 0.0
    counts[1, 2] = 1.0  # a resample of the big cluster alone
    weights = counts[:, codes]
    mean, cvar_ = ClusterResampler(x, codes, C).stats(counts, alpha)
    ref = weighted_stats({"r": {"m": x}}, weights, alpha)["r"]["m"]
    np.testing.assert_allclose(mean, ref["mean"], rtol=1e-12)
    np.testing.assert_allclose(cvar_, ref["cvar"], rtol=1e-12)
    again = cluster_bootstrap_weights(codes, C, 40, np.random.default_rng(5))
    np.testing.assert_array_equal(again[2:], weights[2:])  # the same draws from the same generator


def test_mdb_of_against_the_definition():
    """MDB (%) of each row: the mean over the 8 (statistic, metric) columns of the row's excess
    over the best row of that column, in percent of the best (by hand for two rows)."""
    stats = {r: {m: {"mean": np.array([1.0 + i]), "cvar": np.array([2.0 * (1.0 + i)])} for m in SCENE_METRICS}
             for i, r in enumerate(["a", "b"])}
    stats["b"]["ade"]["mean"] = np.array([0.5])  # b is best in one column
    out = mdb_of(stats, ["a", "b"])
    # a: one column 100 % above b (1.0 vs 0.5), 7 columns at the best: 100 / 8
    # b: 7 columns 100 % above a, one at the best: 700 / 8
    np.testing.assert_allclose(out["a"], [100.0 / 8])
    np.testing.assert_allclose(out["b"], [700.0 / 8])


def _two_rows(C: int, m: int = 4):
    rng = np.random.default_rng(11)
    codes, base = _values(rng, C=C, m=m)
    return codes, {"a": base, "b": {k: v * 1.1 for k, v in base.items()}}


def test_clustered_paired_bootstrap_defaults_alpha_and_degenerate_resamples():
    """The defaults (1,000 resamples, seed 0) are what an explicit call with them gives; alpha
    reaches the point estimate (CVaR at alpha = 0.5 by hand); one cluster or a single resample
    gives no interval (NaN), two clusters and two resamples do."""
    codes, values = _two_rows(C=12)
    d = {"cvar": lambda s: s["b"]["ade"]["cvar"] - s["a"]["ade"]["cvar"]}
    default = clustered_paired_bootstrap(values, codes, d)["cvar"]
    explicit = clustered_paired_bootstrap(values, codes, d, alpha=0.1, num_bootstrap=1000, seed=0)["cvar"]
    assert default == explicit and default["num_bootstrap"] == 1000
    half = clustered_paired_bootstrap(values, codes, d, alpha=0.5, num_bootstrap=2)["cvar"]
    ref = cvar(values["b"]["ade"], 0.5) - cvar(values["a"]["ade"], 0.5)
    assert half["difference"] == pytest.approx(ref, rel=1e-12)
    assert ref != pytest.approx(cvar(values["b"]["ade"], 0.1) - cvar(values["a"]["ade"], 0.1), rel=1e-3)
    one_codes, one_values = _two_rows(C=1, m=8)
    lone = clustered_paired_bootstrap(one_values, one_codes, d, num_bootstrap=20)["cvar"]
    assert math.isnan(lone["ci_low"]) and math.isnan(lone["ci_high"]) and lone["clusters"] == 1
    two_codes, two_values = _two_rows(C=2, m=8)
    pair = clustered_paired_bootstrap(two_values, two_codes, d, num_bootstrap=20)["cvar"]
    assert np.isfinite([pair["ci_low"], pair["ci_high"]]).all()
    single = clustered_paired_bootstrap(values, codes, d, num_bootstrap=1)["cvar"]
    assert math.isnan(single["ci_low"]) and math.isnan(single["fraction_below_zero"])
    twice = clustered_paired_bootstrap(values, codes, d, num_bootstrap=2)["cvar"]
    assert np.isfinite([twice["ci_low"], twice["ci_high"]]).all()


def test_weighted_cvar_default_alpha_range_leading_dims_unsigned_values_and_zero_mass():
    """The default alpha is 0.1; alpha above 1 is refused; weights with two leading dims
    ``[a, b, n]`` give each row's CVaR (the sums run over the last axis); unsigned values are
    ordered as numbers (not by their wrapped negation); a row of zero weights is NaN without
    a warning."""
    import warnings

    rng = np.random.default_rng(8)
    x = rng.normal(size=30)
    w = rng.integers(0, 3, size=(2, 3, 30)).astype(np.float64)
    assert weighted_cvar(x, w[0, :1]) == pytest.approx(cvar(np.repeat(x, w[0, 0].astype(int)), 0.1), rel=1e-12)
    with pytest.raises(ValueError, match="alpha must be in"):
        weighted_cvar(x, w, 1.5)
    got = weighted_cvar(x, w, 0.25)
    assert got.shape == (2, 3)
    for a in range(2):
        for b in range(3):
            assert got[a, b] == pytest.approx(cvar(np.repeat(x, w[a, b].astype(int)), 0.25), rel=1e-12)
    u = np.array([3, 250, 7, 0, 128], dtype=np.uint8)
    assert weighted_cvar(u, np.ones(5), 0.2) == pytest.approx(250.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        zero = weighted_cvar(x, np.zeros((1, 30)), 0.1)
    assert np.isnan(zero).all()


def test_weighted_stats_of_weights_with_two_leading_dims():
    rng = np.random.default_rng(9)
    x = rng.normal(size=20)
    w = rng.integers(0, 3, size=(2, 4, 20)).astype(np.float64)
    stats = weighted_stats({"r": {"m": x}}, w, 0.3)["r"]["m"]
    assert stats["mean"].shape == (2, 4)
    for a in range(2):
        for b in range(4):
            rep = np.repeat(x, w[a, b].astype(int))
            assert stats["mean"][a, b] == pytest.approx(rep.mean(), rel=1e-12)
            assert stats["cvar"][a, b] == pytest.approx(cvar(rep, 0.3), rel=1e-12)


def test_paired_mdb_difference_with_clusters_uses_its_seed():
    """The clustered paired MDB difference is the clustered paired bootstrap of that difference
    with the same seed, and reproducible."""
    from mpf_train.metrics import paired_mdb_difference

    codes, values = _two_rows(C=15)
    rows = list(values)
    a = paired_mdb_difference(values, "b", "a", num_bootstrap=40, seed=3, clusters=codes)
    again = paired_mdb_difference(values, "b", "a", num_bootstrap=40, seed=3, clusters=codes)
    ref = clustered_paired_bootstrap(values, codes, {"d": lambda s: mdb_of(s, rows)["b"] - mdb_of(s, rows)["a"]},
                                     num_bootstrap=40, seed=3)["d"]
    assert a == again == ref
    other = paired_mdb_difference(values, "b", "a", num_bootstrap=40, seed=4, clusters=codes)
    assert other["ci_low"] != a["ci_low"]


def test_clustered_summary_against_an_explicit_loop_over_resampled_agents():
    """summarise(..., clusters=): the mean's half-width is 1.96 cluster-robust SEs, CVaR's
    1.96 sample SDs (ddof 1) of the CVaRs of exactly ``num_bootstrap`` resamples drawn in chunks
    from ``default_rng(seed)`` (a loop gathering the drawn agents' scenes here; 37 resamples in
    chunks of 10), at the given alpha; ``n`` and ``clusters`` reported; the same again for the
    same seed, not for another."""
    rng = np.random.default_rng(4)
    C, m = 9, 6
    codes = np.repeat(np.arange(C), m)
    x = rng.gamma(2.0, 1.0, size=C * m)
    out = summarise(x, alpha=0.3, num_bootstrap=37, seed=6, chunk=10, clusters=codes)
    draw = np.random.default_rng(6)
    boot = []
    for start in range(0, 37, 10):
        for d in draw.integers(0, C, size=(min(10, 37 - start), C)):
            boot.append(cvar(np.concatenate([x[codes == c] for c in d]), 0.3))
    assert len(boot) == 37
    assert out["cvar_ci"] == pytest.approx(1.96 * np.std(boot, ddof=1), rel=1e-9)
    assert out["cvar"] == pytest.approx(cvar(x, 0.3), rel=1e-12) and out["mean"] == pytest.approx(x.mean(), rel=1e-12)
    assert out["mean_ci"] == pytest.approx(1.96 * cluster_robust_se(x, codes, C), rel=1e-12)
    assert out["n"] == C * m and out["clusters"] == C
    assert summarise(x, alpha=0.3, num_bootstrap=37, seed=6, chunk=10, clusters=codes) == out
    assert summarise(x, alpha=0.3, num_bootstrap=37, seed=7, chunk=10, clusters=codes)["cvar_ci"] != out["cvar_ci"]


def test_clustered_summary_of_no_scene_one_cluster_and_one_resample():
    empty = summarise(np.zeros(0), clusters=np.zeros(0, dtype=np.int64))
    assert set(empty) == {"mean", "mean_ci", "cvar", "cvar_ci", "n", "clusters"}
    assert empty["n"] == 0 and empty["clusters"] == 0
    assert all(math.isnan(empty[k]) for k in ("mean", "mean_ci", "cvar", "cvar_ci"))
    x = np.arange(12, dtype=np.float64)
    lone = summarise(x, num_bootstrap=50, clusters=np.zeros(12, dtype=np.int64))
    assert math.isnan(lone["cvar_ci"]) and math.isnan(lone["mean_ci"]) and lone["clusters"] == 1
    two = summarise(x, num_bootstrap=50, clusters=np.repeat([0, 1], 6))
    assert np.isfinite([two["cvar_ci"], two["mean_ci"]]).all()
    codes = np.repeat(np.arange(4), 3)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no standard deviation of a single resample is taken
        single = summarise(x, num_bootstrap=1, clusters=codes)
    assert math.isnan(single["cvar_ci"]) and isinstance(single["cvar_ci"], float)
    assert np.isfinite(summarise(x, num_bootstrap=2, clusters=codes)["cvar_ci"])


def test_cluster_robust_se_of_two_clusters_and_dense_codes_of_any_shape():
    from mpf_train.metrics import _dense_codes

    x = np.array([1.0, 2.0, 4.0, 7.0])
    se = cluster_robust_se(x, np.array([0, 0, 1, 1]), 2)
    # cluster residual sums: (1 + 2) - 2 * 3.5 = -4 and (4 + 7) - 7 = 4; sqrt(2 / 1 * 32) / 4
    assert se == pytest.approx(math.sqrt(2.0 * 32.0) / 4.0, rel=1e-12)
    codes, C = _dense_codes(np.array([[7, 3], [3, 9]]))
    assert codes.shape == (4,) and codes.tolist() == [1, 0, 0, 2] and C == 3


def test_the_cluster_resampler_with_empty_clusters_unsigned_values_and_fractional_counts():
    """Codes need not be dense (a cluster without scenes weighs nothing), unsigned values are
    ordered as numbers, and counts that are not whole numbers are refused by name."""
    from mpf_train.metrics import ClusterResampler

    x = np.array([5, 200, 0, 1], dtype=np.uint8)  # -x would wrap 0 to the top
    codes = np.array([0, 0, 2, 2])  # cluster 1 and 3 hold no scene
    counts = np.array([[1.0, 3.0, 1.0, 2.0], [2.0, 0.0, 0.0, 1.0]])
    mean, cv = ClusterResampler(x, codes, 4).stats(counts, 0.25)
    ref = weighted_stats({"r": {"m": x.astype(np.float64)}}, counts[:, codes], 0.25)["r"]["m"]
    np.testing.assert_allclose(mean, ref["mean"], rtol=1e-12)
    np.testing.assert_allclose(cv, ref["cvar"], rtol=1e-12)
    assert cv[1] == pytest.approx(200.0)
    with pytest.raises(ValueError, match=r"^ClusterResampler\.stats: counts must be whole numbers \(cluster_bootstrap_counts\)$"):
        ClusterResampler(x, codes, 4).stats(counts * 0.5, 0.25)


def test_clustered_summary_of_one_scene_and_mismatched_codes():
    one = summarise(np.array([2.5]), clusters=np.array([4]))
    assert one["mean"] == 2.5 and one["cvar"] == 2.5 and one["n"] == 1 and one["clusters"] == 1
    with pytest.raises(ValueError, match=r"^summarise: 2 cluster codes for 3 values$"):
        summarise(np.ones(3), clusters=np.array([0, 1]))


def test_fraction_below_zero_counts_strictly_negative_differences():
    """A difference that is exactly 0 in every resample is never below zero; a small positive
    one (between 0 and 1) neither."""
    codes, values = _two_rows(C=8)
    same = clustered_paired_bootstrap(values, codes, {"z": lambda s: s["a"]["ade"]["mean"] - s["a"]["ade"]["mean"]},
                                      num_bootstrap=20)["z"]
    assert same["difference"] == 0.0 and same["fraction_below_zero"] == 0.0
    small = clustered_paired_bootstrap(values, codes, {"p": lambda s: s["b"]["ade"]["mean"] - s["a"]["ade"]["mean"]},
                                       num_bootstrap=20)["p"]
    assert 0.0 < small["ci_low"] and small["ci_high"] < 1.0 and small["fraction_below_zero"] == 0.0


def test_a_resample_of_empty_clusters_only_is_nan_without_a_warning():
    import warnings

    from mpf_train.metrics import ClusterResampler

    x = np.array([1.0, 3.0, 2.0])
    codes = np.array([0, 0, 2])  # cluster 1 holds no scene
    counts = np.array([[0.0, 3.0, 0.0], [1.0, 0.0, 1.0]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        mean, cv = ClusterResampler(x, codes, 3).stats(counts, 0.5)
    assert np.isnan(mean[0]) and np.isnan(cv[0])
    assert mean[1] == pytest.approx(2.0) and cv[1] == pytest.approx((3.0 + 0.5 * 2.0) / 1.5)  # mass 1.5 of {3, 2, 1}: 3 and half of 2
