"""The prediction cache: one pass of the predictors, every fuser setting evaluated from it."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from models.constant_velocity import ConstantVelocity
from models.fusion import MPF, ExactLikelihood, ExpNegADE, Fuser
from models.rh_predictor import RHPredictor
from models.trajectron import Trajectron
from mpf_train import prediction_cache as pc
from mpf_train.module import MPFModule
from tests.test_module import SMALL, trainer


@pytest.fixture(scope="module")
def episodes(tmp_path_factory):
    from mpf_train.data.datamodule import MPFDataModule
    from tests.conftest import FakeSource

    dm = MPFDataModule.from_flat(FakeSource(), store_dir=str(tmp_path_factory.mktemp("store")), store={"max_episode_len": 7},
                       episodes_per_batch=2)
    dm.prepare_data()
    return list(dm.episode_dataloader("val"))


def _module(fuser: Fuser, fused=("learned", "rh")) -> MPFModule:
    torch.manual_seed(0)
    return MPFModule.from_flat(learned=Trajectron.from_flat(**SMALL), rh=RHPredictor(), cv=ConstantVelocity(), fuser=fuser,
                     fused=list(fused), num_samples=6)


FUSERS = {
    "paper": lambda: Fuser(ExpNegADE(1.0), eta=0.1, gamma=0.02),
    "likelihood_update": lambda: Fuser(ExpNegADE(4.0), eta=0.7, gamma=0.05, update="likelihood"),
    "exact_likelihood": lambda: Fuser(ExactLikelihood(), eta=0.4, gamma=0.02, update="likelihood"),
    "rounded": lambda: Fuser(ExpNegADE(2.0), eta=1.0, gamma=0.0, sampler="rounded"),
}


def _full_run(tmp_path, episodes, fuser: Fuser, record: bool = False, fused=("learned", "rh")):
    module = _module(fuser, fused)
    if record:
        module.cache_chunks = []
    trainer(tmp_path).test(module, DataLoader(episodes, batch_size=None))
    return module


@pytest.fixture(scope="module")
def cache(tmp_path_factory, episodes):
    """The pass made with the paper's fuser (any fuser gives the same samples and uniforms)."""
    module = _full_run(tmp_path_factory.mktemp("pass"), episodes, FUSERS["paper"](), record=True)
    arrays = pc.concat([c for _, c in sorted(module.cache_chunks, key=lambda c: c[0])])
    meta = {"predictors": module.predictor_names, "fused": module.fused_names, "num_samples": 6}
    return pc.PredictionCache(arrays, meta), module.scene_table


@pytest.mark.parametrize("name", list(FUSERS))
def test_every_fuser_setting_from_the_cache_equals_its_full_evaluation(tmp_path, episodes, cache, name):
    """The per-scene table of a fuser setting evaluated from the cache equals the table of
    rolling MPF with that setting over the episodes (the predictors run again), column by
    column: the samples and the sampler's uniforms of the pass do not depend on the fuser."""
    cached, _ = cache
    full = _full_run(tmp_path, episodes, FUSERS[name]()).scene_table
    module = _module(FUSERS[name]())
    table = pc.evaluate_from_cache(cached, module.mpf, static_mixture=True)
    # the cache's table also has the samples' lane_change flag (the lane-change slice), which the
    # module's per-scene table gets once it records it
    assert set(table) == set(full) and "lane_change" in full
    for key in full:
        np.testing.assert_allclose(np.asarray(table[key], dtype=np.float64), np.asarray(full[key], dtype=np.float64),
                                   rtol=1e-6, atol=1e-6, err_msg=key)
    if name != "rounded":
        assert not np.allclose(table["belief/learned"], 0.5, atol=1e-4)


def test_recording_a_cache_does_not_change_the_evaluation(tmp_path, episodes, cache):
    _, recorded = cache
    plain = _full_run(tmp_path, episodes, FUSERS["paper"]()).scene_table
    # equal up to the last bits: under MKL_CBWR=COMPATIBLE a matrix product's rounding depends on
    # the process's allocation history (the recording pass allocates more), measured 4.8e-7 here;
    # a recording that consumed the generator or changed a sample would move whole metres
    for key in plain:
        np.testing.assert_allclose(np.asarray(recorded[key], dtype=np.float64), np.asarray(plain[key], dtype=np.float64),
                                   rtol=1e-6, atol=1e-6, err_msg=key)


def test_the_cache_round_trips_and_a_corrupt_one_is_named(tmp_path, cache):
    cached, _ = cache
    path = pc.save(cached, tmp_path / "c")
    again = pc.load(path)
    assert again.meta["fused"] == ["learned", "rh"] and len(again) == len(cached)
    for k, v in cached.arrays.items():
        np.testing.assert_array_equal(np.asarray(again.arrays[k]), v, err_msg=k)
    assert not any(p.name.startswith(".") for p in tmp_path.iterdir())  # no temporary folder left
    meta = json.loads((path / "meta.json").read_text())
    name = meta["files"]["uniforms"]["file"]
    np.save(path / name, np.zeros((3, 2), dtype=np.float32))
    with pytest.raises(pc.CorruptCacheError, match=name):
        pc.load(path)
    (path / "meta.json").write_text("{")
    with pytest.raises(pc.CorruptCacheError, match="meta.json unreadable"):
        pc.load(path)


def test_a_kept_cache_gives_the_tables_of_a_fresh_read_and_a_rebuilt_one_is_read_again(tmp_path, cache):
    """open_cached keeps the last cache of the process for the next job of a sweep: settings A,
    B, then A again on the kept cache (its memo filled by A and B) give fresh reads' tables; a
    cache rebuilt in the same folder (another meta.json) is read again, another folder too."""
    cached, _ = cache
    path = pc.save(cached, tmp_path / "c")
    pc.forget_open()
    kept = pc.open_cached(path)
    assert pc.open_cached(path) is kept and pc.open_cached(str(tmp_path / "." / "c")) is kept
    tables = {}
    for name in ("paper", "exact_likelihood", "paper"):
        tables.setdefault(name, []).append(pc.evaluate_from_cache(kept, _module(FUSERS[name]()).mpf, static_mixture=True))
    fresh = pc.evaluate_from_cache(pc.load(path), _module(FUSERS["paper"]()).mpf, static_mixture=True)
    other = pc.evaluate_from_cache(pc.load(path), _module(FUSERS["exact_likelihood"]()).mpf, static_mixture=True)
    for key in fresh:
        for table in tables["paper"]:
            np.testing.assert_array_equal(table[key], fresh[key], err_msg=key)
        np.testing.assert_array_equal(tables["exact_likelihood"][0][key], other[key], err_msg=key)
    import shutil
    import time

    shutil.rmtree(path)
    time.sleep(0.01)
    pc.save(cached, path)
    assert pc.open_cached(path) is not kept
    second = pc.save(cached, tmp_path / "d")
    assert pc.open_cached(second) is not pc.open_cached(path)
    pc.forget_open()


@pytest.mark.parametrize("fuser", ["paper_3", "exact_likelihood_3"])
def test_a_two_way_cache_gives_the_three_way_evaluation(tmp_path, episodes, cache, fuser):
    """A cache made with model.fused=[learned,rh] holds what a pass with [learned,rh,cv] draws
    (the same order; constant velocity draws nothing) and every predictor's one-step density:
    MPF over the three from it equals rolling three-way MPF over the episodes, column by column
    (the exact likelihood reads constant velocity's cached density)."""
    make = {"paper_3": lambda: Fuser(ExpNegADE(1.0), eta=0.7, gamma=0.02, num_predictors=3),
            "exact_likelihood_3": lambda: Fuser(ExactLikelihood(), eta=0.4, gamma=0.02, update="likelihood", num_predictors=3)}
    cached, _ = cache
    assert cached.fused == ["learned", "rh"]
    three = ("learned", "rh", "cv")
    full = _full_run(tmp_path, episodes, make[fuser](), fused=three).scene_table
    table = pc.evaluate_from_cache(cached, _module(make[fuser](), three).mpf, static_mixture=True)
    assert set(table) == set(full) and "belief/cv" in table
    for key in full:
        np.testing.assert_allclose(np.asarray(table[key], dtype=np.float64), np.asarray(full[key], dtype=np.float64),
                                   rtol=1e-6, atol=1e-6, err_msg=key)
    assert not np.allclose(table["belief/cv"], 1 / 3, atol=1e-4)


def test_a_cache_is_used_only_with_its_predictors_and_n(cache):
    cached, _ = cache
    absent = MPF({"learned": Trajectron.from_flat(**SMALL), "other": RHPredictor()}, Fuser(), num_samples=6)
    with pytest.raises(ValueError, match=r"fuses \['other'\], which the cache does not hold"):
        pc.evaluate_from_cache(cached, absent)
    fewer = MPF({"learned": Trajectron.from_flat(**SMALL), "rh": RHPredictor()}, Fuser(), num_samples=5)
    with pytest.raises(ValueError, match="N = 5"):
        pc.evaluate_from_cache(cached, fewer)


def test_cache_keys_change_with_what_the_samples_depend_on():
    base = {"store": "s1", "split": "val", "predictors": {"rh": {"temperature": 0.3}}, "seed": 42}
    assert pc.cache_key(base) == pc.cache_key(dict(base))
    assert pc.cache_key(base) != pc.cache_key({**base, "predictors": {"rh": {"temperature": 0.4}}})
    assert pc.cache_key(base) != pc.cache_key({**base, "split": "test"})


def test_evaluate_with_the_cache_gives_the_tables_of_full_runs(tmp_path):
    """experiment=evaluate with evaluation.prediction_cache: the first run writes the cache (the
    predictors run), a second run with other fuser settings only reads it; each run's Table 1
    (every row, MDB, the paired differences) equals that of a run without the cache."""
    from mpf_train.entry import run
    from tests.test_experiments import TINY_DATA, _cfg

    common = ["experiment=evaluate", "model.learned=null", "model.fused=[rh,cv]", "eval_split=val", *TINY_DATA,
              "data.limits.limit_eval_episodes=6", "logger=none", "evaluation.num_bootstrap=20"]
    cache_dir = f"evaluation.prediction_cache={tmp_path / 'pc'}"
    settings = [["model.fuser.eta=0.1"], ["model.fuser.eta=0.7", "model.fuser.update=likelihood",
                                          "model.fuser.performance_metric.scale=4.0"]]
    # the third run repeats the first setting on the cache the second kept in this process (a sweep's jobs)
    # (and leaves the figures out, as the sweeps' configs do)
    cached = [run(_cfg(tmp_path / f"c{i}", [*common, cache_dir, *s]))["results"]
              for i, s in enumerate(settings + [[*settings[0], "evaluation.figures=false"]])]
    full = [run(_cfg(tmp_path / f"f{i}", [*common, *s]))["results"] for i, s in enumerate(settings)] + [None]
    full[2] = full[0]
    assert [c["prediction_cache"]["hit"] for c in cached] == [False, True, True]
    assert len(list((tmp_path / "pc").iterdir())) == 2  # one cache (and its lock file)
    for c, f in zip(cached, full):
        assert c["table"] == f["table"] and c["mdb"] == f["mdb"]
        assert c["paired"] == f["paired"] and c["fuser"] == f["fuser"]
    assert cached[0]["mdb"] != cached[1]["mdb"]  # the settings differ in their result
    assert (tmp_path / "c0" / "out" / "test_violins.png").is_file() and not list((tmp_path / "c2" / "out").glob("*.png"))
