"""The benchmarks' helpers on a small store (the benchmarks themselves need the default one)."""
from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))


@pytest.mark.parametrize("eval_episodes", ["track", "piece"])
def test_the_mpf_benchmark_batch_is_episodes_of_the_asked_length(tmp_path, eval_episodes):
    """bench_mpf.episode_batch: B evaluation episodes of at least W steps cut to W steps, for
    both episode kinds (whole tracks, the default, and the store's pieces)."""
    from bench_mpf import episode_batch

    from mpf_train.data.datamodule import MPFDataModule
    from tests.conftest import FakeSource

    dm = MPFDataModule.from_flat(FakeSource(), store_dir=str(tmp_path), store={"max_episode_len": 7}, eval_episodes=eval_episodes)
    dm.prepare_data()
    eb = episode_batch(dm, 2, 3)
    assert eb.mask.shape == (2, 3) and bool(eb.mask.all())
    assert eb.samples.batch_shape == (2, 3)
    assert torch.isfinite(eb.samples.hist[..., -1, :2]).all()
