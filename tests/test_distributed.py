"""Evaluation and training across processes: sharding without padding, world-size-free seeds,
and (slow) a real two-process gloo run of train.py whose results equal the one-process run."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from mpf_train.data.datamodule import ShardedBatchSampler, global_batch_index

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("n,batch", [(0, 4), (1, 4), (10, 3), (16, 4), (17, 16), (100, 7)])
@pytest.mark.parametrize("world", [1, 2, 3, 4])
def test_shards_hold_the_one_process_batches_exactly_once(n, batch, world):
    one = list(ShardedBatchSampler(n, batch))
    assert one == [list(range(i, min(i + batch, n))) for i in range(0, n, batch)]  # consecutive, last one short
    seen: dict[int, list[int]] = {}
    for rank in range(world):
        sampler = ShardedBatchSampler(n, batch, rank, world)
        got = list(sampler)
        assert len(got) == len(sampler)
        for local, indices in enumerate(got):
            k = global_batch_index(local, rank, world)
            assert k not in seen
            seen[k] = indices
    assert [seen[k] for k in sorted(seen)] == one  # same batches, each once, no padding
    assert sorted(i for b in seen.values() for i in b) == list(range(n))


def test_bad_shard_arguments_are_errors():
    with pytest.raises(ValueError, match="rank 2"):
        ShardedBatchSampler(10, 2, rank=2, world_size=2)
    with pytest.raises(ValueError, match="batch_size"):
        ShardedBatchSampler(10, 0)


def test_fewer_batches_than_processes_is_a_clear_error(tmp_path):
    from mpf_train.data.datamodule import MPFDataModule
    from mpf_train.data.raw import DataError
    from tests.conftest import FakeSource

    class _Trainer:  # what the DataModule reads from its Trainer
        global_rank, world_size = 0, 4

    dm = MPFDataModule.from_flat(FakeSource(), store_dir=str(tmp_path), episodes_per_batch=10_000)
    dm.setup()
    dm.trainer = _Trainer()
    assert len(dm.episode_dataset("val")) > 0
    with pytest.raises(DataError, match="fewer than the 4 processes"):
        dm.episode_dataloader("val")


TINY = [
    "data.source.network=cologne1", "data.source.duration=240", "data.source.splits.train=[0,150]",
    "data.source.splits.val=[160,240]", "~data.source.splits.test", "data.loader.batch_size=32", "data.loader.eval_batch_size=64",
    "logger=none",
]


def _train_py(tmp_path: Path, run_dir: str, overrides: list[str]) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONHASHSEED": "0"}
    for key in ("LOCAL_RANK", "RANK", "WORLD_SIZE", "NODE_RANK", "MASTER_ADDR", "MASTER_PORT"):
        env.pop(key, None)  # a clean launcher environment
    cmd = [sys.executable, str(ROOT / "train.py"), *TINY, *overrides, f"paths.root_dir={tmp_path}",
           f"hydra.run.dir={tmp_path / run_dir}"]
    proc = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-5000:]
    return proc


@pytest.mark.slow
def test_two_process_training_and_evaluation_match_one_process(tmp_path):
    """Train 3 steps on 2 gloo processes (``noise_seed`` set): the weights and validation
    metrics of the same 3 steps in one process. Evaluate its checkpoint with 1 and with 2
    processes: the two results.json are byte-identical, and each scene of the split is in the
    per-scene table exactly once."""
    from mpf_train.data.store import Store
    from mpf_train.report import read_scenes

    train = ["experiment=train_learned", "+trainer.limit_train_batches=3", "trainer.val_check_interval=1.0",
             "data.limits.limit_eval_samples=128", "model.training.noise_seed=0"]
    _train_py(tmp_path, "train", [*train, "trainer=ddp_cpu"])
    ckpt = tmp_path / "train" / "checkpoints" / "last.ckpt"
    assert ckpt.is_file()
    metrics = json.loads((tmp_path / "train" / "metrics.json").read_text())
    assert metrics["global_step"] == 3 and metrics["metrics"]["val/minADE"] > 0

    # the same 3 steps in one process: the same weights and validation metrics, up to float
    # rounding (measured: <= 1.8e-5 after 3 Adam steps; without noise_seed and the global loss
    # statistics 1.7e-2, in 46 of the 62 tensors). The attention key biases are left out: the
    # softmax is invariant to them, so their gradient is rounding noise, which Adam scales up
    # to steps of the learning rate.
    _train_py(tmp_path, "train1", train)
    one_sd = torch.load(tmp_path / "train1" / "checkpoints" / "last.ckpt", weights_only=False)["state_dict"]
    two_sd = torch.load(ckpt, weights_only=False)["state_dict"]
    assert one_sd.keys() == two_sd.keys()
    compared = [k for k, v in one_sd.items() if v.is_floating_point() and not k.endswith("attention.k.bias")]
    assert len(compared) > 50
    for key in compared:
        torch.testing.assert_close(two_sd[key], one_sd[key], rtol=0, atol=1e-4, msg=key)
    one_metrics = json.loads((tmp_path / "train1" / "metrics.json").read_text())["metrics"]
    for key in ("val/minADE", "val/ADE", "val/minFDE", "val/FDE", "val_rh/minADE"):
        assert metrics["metrics"][key] == pytest.approx(one_metrics[key], rel=1e-5), key
    ev = ["experiment=evaluate", "eval_split=val", f"ckpt_path={ckpt}", "evaluation.num_bootstrap=50",
          "data.loader.episodes_per_batch=8"]
    _train_py(tmp_path, "one", ev)
    _train_py(tmp_path, "two", [*ev, "trainer=ddp_cpu"])
    one, two = (tmp_path / "one" / "results.json").read_bytes(), (tmp_path / "two" / "results.json").read_bytes()
    assert one == two
    scenes = read_scenes(tmp_path / "two" / "scenes.parquet")
    ids = list(zip(scenes["recording"].tolist(), scenes["agent"].tolist(), scenes["t"].tolist()))
    store = next(p for p in (tmp_path / "data" / "store").iterdir() if p.is_dir() and not p.name.startswith("."))
    assert len(ids) == len(set(ids)) == Store.open(store).split("val").num_samples == json.loads(two)["num_scenes"]
    ref = read_scenes(tmp_path / "one" / "scenes.parquet")
    for key in ref:
        np.testing.assert_array_equal(np.asarray(ref[key]), np.asarray(scenes[key]), err_msg=key)
    assert not (tmp_path / "two" / "train_ddp_process_1.log").read_text().count("Table 1")  # rank 1 writes nothing

    # fine-tuning through the fuser on 2 processes (episode windows, MPF validation gathered)
    _train_py(tmp_path, "ft", ["experiment=finetune_fuser", "trainer=ddp_cpu", f"model.finetune.learned_init={ckpt}",
                               "+trainer.limit_train_batches=2", "trainer.val_check_interval=1.0", "data.episodes.windows_per_batch=8",
                               "data.limits.limit_eval_episodes=32", "data.loader.episodes_per_batch=8"])
    ft = json.loads((tmp_path / "ft" / "metrics.json").read_text())
    assert ft["global_step"] == 2 and ft["metrics"]["val_mpf/minADE"] > 0
    assert ft["metrics"]["fuser/eta"] != pytest.approx(0.4, abs=1e-6)  # the fuser's eta was trained


@pytest.mark.slow
def test_evaluate_refuses_a_spawning_strategy(tmp_path):
    from tests.test_experiments import _cfg

    from mpf_train.entry import run

    cfg = _cfg(tmp_path, ["experiment=evaluate", *TINY, "model.learned=null", "model.fused=[rh,cv]", "trainer=ddp_sim"])
    with pytest.raises(ValueError, match="spawning strategy"):
        run(cfg)


def test_worker_copies_share_the_memory_mapped_store(tmp_path):
    """What a DataLoader worker (or a DDP process) receives is a few kB of paths and metadata,
    not the store's arrays; it re-opens them memory-mapped (read-only, shared page cache)."""
    import pickle

    from mpf_train.data.datamodule import MPFDataModule
    from tests.conftest import FakeSource

    dm = MPFDataModule.from_flat(FakeSource(), store_dir=str(tmp_path))
    dm.prepare_data()
    ds = dm.episode_dataset("train")
    ds[0]  # the parent has the arrays open
    arrays = ds.split.arrays
    assert sum(a.nbytes for a in arrays.values()) > 100_000
    blob = pickle.dumps(ds)
    assert len(blob) < 20_000
    copy = pickle.loads(blob)
    reopened = copy.split.arrays
    assert all(isinstance(a.base, np.memmap) and not a.flags.writeable for a in reopened.values())  # views of the maps
    np.testing.assert_array_equal(reopened["samples"], arrays["samples"])


def test_the_store_is_checksummed_once_per_node(tmp_path, monkeypatch):
    """prepare_data (under a Trainer: once per node, on its local rank 0) checks the checksums;
    setup on every rank under a Trainer then opens the store without reading every byte again.
    Without a Trainer and without prepare_data, setup checks them itself."""
    import mpf_train.data.store as store_mod
    from mpf_train.data.datamodule import MPFDataModule
    from tests.conftest import FakeSource

    MPFDataModule.from_flat(FakeSource(), store_dir=str(tmp_path)).prepare_data()  # build
    calls = []
    real = store_mod._crc32
    monkeypatch.setattr(store_mod, "_crc32", lambda path: calls.append(path) or real(path))

    dm = MPFDataModule.from_flat(FakeSource(), store_dir=str(tmp_path))
    dm.prepare_data()
    n_files = len(calls)
    assert n_files > 10
    dm.setup("fit")
    assert len(calls) == n_files  # this process checked them in prepare_data

    class _Trainer:
        global_rank, world_size = 1, 2

    other_rank = MPFDataModule.from_flat(FakeSource(), store_dir=str(tmp_path))
    other_rank.trainer = _Trainer()
    other_rank.setup("fit")
    assert len(calls) == n_files and other_rank.store is not None

    alone = MPFDataModule.from_flat(FakeSource(), store_dir=str(tmp_path))
    alone.setup("fit")
    assert len(calls) == 2 * n_files


@pytest.mark.parametrize("experiment", ["evaluate", "train_learned", "pipeline"])
def test_the_real_flows_read_the_store_checksums_once(tmp_path, monkeypatch, experiment):
    """experiment=evaluate, train_learned and the pipeline (several Trainers in one process) on
    an existing store: every store file's CRC is computed exactly once in the run (the eval
    split's check before the Trainer reads the manifest only)."""
    import mpf_train.data.store as store_mod
    from mpf_train.entry import run
    from tests.test_experiments import TINY_DATA, _cfg

    run(_cfg(tmp_path / "prep", ["experiment=prepare_data", *TINY_DATA, "logger=none", "num_scene_plots=0"]))
    calls = []
    real = store_mod._crc32
    monkeypatch.setattr(store_mod, "_crc32", lambda path: calls.append(str(Path(path).resolve())) or real(path))
    overrides = {"evaluate": ["model.learned=null", "model.fused=[rh,cv]", "eval_split=val", "data.limits.limit_eval_episodes=2",
                              "evaluation.num_bootstrap=5", "evaluation.figures=false"],
                 "train_learned": ["trainer.max_steps=2", "trainer.val_check_interval=2", "trainer.limit_val_batches=1",
                                   "data.limits.limit_eval_samples=32"],
                 "pipeline": ["trainer.max_steps=2", "trainer.val_check_interval=2", "trainer.limit_val_batches=1",
                              "data.limits.limit_eval_samples=32", "data.limits.limit_eval_episodes=2", "evaluation.num_bootstrap=5",
                              "evaluation.figures=false", "eval_split=val", "fuser_selection.split=val"]}[experiment]
    cfg = _cfg(tmp_path / "prep", [f"experiment={experiment}", *TINY_DATA, "logger=none", "num_scene_plots=0", *overrides])
    run(cfg)
    assert calls and len(calls) == len(set(calls)), sorted(calls)


def test_the_training_batch_is_global_and_the_processes_share_each_one(tmp_path):
    """data.loader.batch_size is the global batch: with 2 processes each loader yields batches of half
    of it, and the two processes' batch k together is the one-process batch k; a batch that is
    not a multiple of the processes is refused. trainer.limit_val_batches is global too."""
    from mpf_train.data.datamodule import MPFDataModule
    from mpf_train.data.raw import DataError
    from mpf_train.run import global_batch_limit
    from tests.conftest import FakeSource

    MPFDataModule.from_flat(FakeSource(), store_dir=str(tmp_path)).prepare_data()

    class _Trainer:
        def __init__(self, rank, world):
            self.global_rank, self.world_size = rank, world
            self.fit_loop = type("F", (), {"restarting": False})()

    def batches(rank, world, batch_size=8):
        dm = MPFDataModule.from_flat(FakeSource(), store_dir=str(tmp_path), batch_size=batch_size)
        if world > 1:
            dm.trainer = _Trainer(rank, world)
        dm.setup("fit")
        return [(b.recording.tolist(), b.agent.tolist(), b.t.tolist()) for b in list(dm.train_dataloader())[:3]]

    one, r0, r1 = batches(0, 1), batches(0, 2), batches(1, 2)
    assert all(len(b[0]) == 4 for b in r0 + r1) and all(len(b[0]) == 8 for b in one)
    for k in range(3):
        whole = set(zip(*one[k]))
        assert set(zip(*r0[k])) | set(zip(*r1[k])) == whole and not set(zip(*r0[k])) & set(zip(*r1[k]))
    with pytest.raises(DataError, match="not a multiple of the 2 processes"):
        batches(0, 2, batch_size=7)
    assert [global_batch_limit(40, w) for w in (1, 2, 3)] == [40, 20, 14]


def test_pipeline_and_compare_finetune_are_refused_across_processes(tmp_path):
    from mpf_train.entry import run
    from tests.test_experiments import TINY_DATA, _cfg

    for experiment in ("pipeline", "compare_finetune"):
        with pytest.raises(ValueError, match=f"experiment={experiment} runs in one process"):
            run(_cfg(tmp_path / experiment, [f"experiment={experiment}", *TINY_DATA, "logger=none", "trainer=ddp_cpu"]))
        assert not (tmp_path / experiment / "data").exists()
