"""DataModule: shuffled deterministic training batches, ordered evaluation, workers, episodes."""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.core.hydra_config import HydraConfig
from omegaconf import open_dict

from models.batch import AgentBatch, EpisodeBatch
from mpf_train.data.datamodule import MPFDataModule
from tests.conftest import FakeSource

CONFIGS = str(Path(__file__).resolve().parents[1] / "configs")


def _dm(tmp_path, **kw) -> MPFDataModule:
    dm = MPFDataModule.from_flat(FakeSource(), store_dir=str(tmp_path), batch_size=16, eval_batch_size=16, episodes_per_batch=3, **kw)
    dm.prepare_data()
    dm.setup("fit")
    return dm


def test_training_batches_shuffled_and_seeded(tmp_path):
    a = [b.t.clone() for b in _dm(tmp_path, seed=1).train_dataloader()]
    b = [b.t.clone() for b in _dm(tmp_path, seed=1).train_dataloader()]
    c = [b.t.clone() for b in _dm(tmp_path, seed=2).train_dataloader()]
    assert all(torch.equal(x, y) for x, y in zip(a, b))
    assert not all(torch.equal(x, y) for x, y in zip(a, c))
    first = next(iter(_dm(tmp_path, seed=1).train_dataloader()))
    assert isinstance(first, AgentBatch) and first.batch_shape == (16,)
    assert not (torch.diff(first.t) == 1).all()  # not in order


def test_evaluation_batches_in_order(tmp_path):
    dm = _dm(tmp_path)
    batches = list(dm.val_dataloader())
    agent = torch.cat([b.agent for b in batches])
    t = torch.cat([b.t for b in batches])
    key = agent * 10_000 + t
    assert (torch.diff(key) > 0).all()
    assert len(key) == dm.split("val").num_samples


def test_workers(tmp_path):
    dm = _dm(tmp_path, num_workers=2)
    seen = sum(len(b) for b in dm.val_dataloader())
    assert seen == dm.split("val").num_samples
    batch = next(iter(dm.train_dataloader()))
    batch.validate()


def test_episode_loader(tmp_path):
    dm = _dm(tmp_path)
    n = 0
    for eb in dm.episode_dataloader("val"):
        assert isinstance(eb, EpisodeBatch)
        assert eb.samples.batch_shape == eb.mask.shape
        for b in range(eb.num_episodes):
            k = int(eb.lengths[b])
            assert (eb.samples.agent[b, :k] == eb.samples.agent[b, 0]).all()
            assert (torch.diff(eb.samples.t[b, :k]) == 1).all()
        step, valid = eb.step(0)
        assert step.batch_shape == (eb.num_episodes,) and valid.all()
        n += int(eb.lengths.sum())
    assert n == dm.split("val").num_samples
    assert eb.to("cpu").samples.device.type == "cpu"


def test_prepare_data_experiment(tmp_path):
    """`python train.py experiment=prepare_data` on a short SUMO window: table, JSON, plots."""
    from mpf_train.entry import run

    with initialize_config_dir(config_dir=CONFIGS, version_base="1.3"):
        cfg = compose(
            config_name="train",
            overrides=[
                "experiment=prepare_data",
                "data.source.network=cologne1",
                "data.source.duration=240",
                "data.source.splits.train=[0,150]",
                "data.source.splits.val=[160,240]",
                "~data.source.splits.test",
                f"paths.root_dir={tmp_path}",
            ],
            return_hydra_config=True,
        )
        with open_dict(cfg):
            cfg.paths.output_dir = str(tmp_path / "out")
            cfg.hydra.runtime.output_dir = str(tmp_path / "out")
        HydraConfig().set_config(cfg)
        out = run(cfg)
    stats = json.loads((tmp_path / "out" / "dataset_stats.json").read_text())
    assert set(stats) == {"train", "val"} and stats["train"]["scenes"] > 0
    assert out["plots"] and all(Path(p).stat().st_size > 10_000 for p in out["plots"])
    assert any((tmp_path / "data" / "store").iterdir())


def test_config_typo_is_an_error():
    with initialize_config_dir(config_dir=CONFIGS, version_base="1.3"):
        with pytest.raises(Exception, match="max_neighbours"):
            compose(config_name="train", overrides=["data.sample.max_neighbours=3"])


def test_split_windows_closer_than_history_plus_future_are_an_error(tmp_path):
    """SUMO splits are windows of one simulation: a gap under (history + horizon) x dt would let a
    sample of one split see frames of the next. The defaults: 60 s apart for 6 s needed."""
    from mpf_train.data.raw import DataError
    from mpf_train.data.sumo import SumoSource

    close = SumoSource(network="cologne1", duration=240, splits={"train": [0, 150], "val": [153, 240]})
    with pytest.raises(DataError, match=r"'train' and 'val' split windows are 3 s apart, less than .* = 6 s"):
        MPFDataModule.from_flat(close, store_dir=str(tmp_path))
    far = SumoSource(network="cologne1", duration=240, splits={"train": [0, 150], "val": [156, 240]})
    MPFDataModule.from_flat(far, store_dir=str(tmp_path))  # exactly history + future apart: allowed


def test_empty_or_missing_evaluation_splits_are_clear_errors(tmp_path):
    """A val or test split without samples (or absent from the store) is a DataError when it is
    used, like an empty train split, not an empty loop that reports nothing."""
    from mpf_train.data.raw import DataError
    from tests.conftest import make_recording

    short = make_recording(name="short")
    short.xy, short.heading, short.speed = short.xy[:9], short.heading[:9], short.speed[:9]  # < 1 past + 8 future frames
    src = FakeSource({"train": [make_recording()], "val": [short], "test": [short]}, tag="empty-eval")
    dm = MPFDataModule.from_flat(src, store_dir=str(tmp_path), batch_size=16, eval_batch_size=16)
    dm.prepare_data()
    dm.setup("fit")
    with pytest.raises(DataError, match=r"'val' split \(val\) .* has no samples"):
        dm.val_dataloader()
    with pytest.raises(DataError, match=r"'test' split \(test\) .* has no samples"):
        dm.test_dataloader()
    dm2 = MPFDataModule.from_flat(FakeSource({"train": [make_recording()]}, tag="no-test"), store_dir=str(tmp_path), eval_batch_size=16)
    dm2.prepare_data()
    with pytest.raises(DataError, match=r"has no split 'test' \(data.split_names.test_split\); it has \['train'\]"):
        dm2.test_dataloader()


def test_no_dataset_config_evaluates_on_its_model_selection_split():
    """In every data config, val (model selection) and test are different splits, loaded from
    different data (split windows / trajdata tags / AV2 folders), so a test score is never selected on."""
    import yaml

    for path in sorted(Path(CONFIGS, "data").glob("*.yaml")):
        cfg = yaml.safe_load(path.read_text())
        val, test = cfg.get("val_split", "val"), cfg.get("test_split", "test")
        assert val != test, f"{path.name}: val_split and test_split are both {val!r}"
        src = cfg["source"]
        for key in ("desired_data", "splits", "folders"):
            parts = src.get(key) or {}
            if isinstance(parts, dict) and val in parts and test in parts:
                assert parts[val] != parts[test], f"{path.name}: {key} gives val and test the same data"
        held = (src.get("holdout") or {}).get(val)
        if held is not None:
            assert held["from"] != test, f"{path.name}: val is held out of the test split"


# ------------------------------------------------------------------ the setting groups (mpf_train/data/datamodule_config.py)
def test_the_groups_build_the_datamodule_of_the_flat_arguments(tmp_path):
    import dataclasses

    from mpf_train.data.datamodule_config import (
        GROUPS, MOVED_KEYS, DataEpisodesConfig, DataLimitsConfig, DataLoaderConfig, DataSplitNamesConfig,
    )

    former = dict(batch_size=256, eval_batch_size=256, episodes_per_batch=16, num_workers=0, pin_memory=False, seed=0,
                  train_split="train", val_split="val", test_split="test", limit_train_samples=None, limit_eval_samples=None,
                  limit_eval_episodes=None, train_windows=None, windows_per_batch=32, episode_validation=False,
                  eval_episodes="track")  # the former flat arguments and their defaults
    assert set(MOVED_KEYS) == set(former)
    assert {f.name: f.default for cls in GROUPS.values() for f in dataclasses.fields(cls)} == former
    flat = dict(batch_size=16, eval_batch_size=8, episodes_per_batch=3, seed=5, limit_eval_episodes=4, train_windows=6,
                windows_per_batch=4, episode_validation=True, eval_episodes="piece", test_split="val")
    a = MPFDataModule.from_flat(FakeSource(), store_dir=str(tmp_path), **flat)
    b = MPFDataModule(FakeSource(), store_dir=str(tmp_path), loader=DataLoaderConfig(batch_size=16, eval_batch_size=8, episodes_per_batch=3, seed=5),
                      limits={"limit_eval_episodes": 4},  # a mapping works too
                      episodes=DataEpisodesConfig(train_windows=6, windows_per_batch=4, episode_validation=True, eval_episodes="piece"),
                      split_names=DataSplitNamesConfig(test_split="val"))
    for dm in (a, b):
        assert {k: getattr(dm, k) for k in former if not k.endswith("_split")} == {k: v for k, v in {**former, **flat}.items()
                                                                                   if not k.endswith("_split")}
        assert dm.split_names == {"train": "train", "val": "val", "test": "val"} and dm.limits_config == DataLimitsConfig(limit_eval_episodes=4)
    with pytest.raises(TypeError, match=r"unknown key 'batch_sise' in group 'loader' \(DataLoaderConfig\): did you mean 'batch_size' or 'eval_batch_size'\?"):
        MPFDataModule(FakeSource(), store_dir=str(tmp_path), loader={"batch_sise": 3})
    with pytest.raises(TypeError, match=r"unknown key 'limit_eval_episodes' in group 'loader'.*moved to limits.limit_eval_episodes"):
        MPFDataModule(FakeSource(), store_dir=str(tmp_path), loader={"limit_eval_episodes": 3})
    with pytest.raises(TypeError):
        MPFDataModule(FakeSource(), store_dir=str(tmp_path), batch_size=16)  # the former flat arguments: from_flat


def test_every_data_config_instantiates_the_groups_with_the_defaults(tmp_path):
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    from mpf_train.data.datamodule_config import GROUPS
    from tests.test_experiments import CONFIGS, _cfg

    for name in sorted(p.stem for p in (Path(CONFIGS) / "data").glob("*.yaml")):
        data = _cfg(tmp_path, [f"data={name}"]).data
        for group in ("loader", "limits", "episodes"):
            node = {k: v for k, v in OmegaConf.to_container(data[group], resolve=True).items() if k != "_target_"}
            defaults = {f.name: f.default for f in dataclasses.fields(GROUPS[group])}
            assert node == {**defaults, **({"seed": 42} if group == "loader" else {})}, (name, group)  # seed: ${seed}
    cfg = _cfg(tmp_path, ["data.limits.limit_eval_episodes=8", "+data.split_names.test_split=val"]).data
    assert instantiate(cfg.limits).limit_eval_episodes == 8
    assert instantiate(cfg, source=FakeSource(), store_dir=str(tmp_path)).split_names["test"] == "val"
