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


def test_the_decoding_benchmark_loads_a_checkpoints_learned_weights_and_counts_distinct_pairs(tmp_path):
    """timing.load_learned_weights takes the learned weights of an MPFModule checkpoint (and
    refuses a checkpoint without them); time_distinct_decoding counts the distinct (agent,
    latent) pairs of its draws (at most B N, fewer for a sharp p(z|x))."""
    from bench_learned import time_distinct_decoding
    from timing import load_learned_weights as load_learned

    from models.trajectron import Trajectron
    from mpf_train.data.synthetic import make_synthetic_batch

    torch.manual_seed(0)
    trained = Trajectron.from_flat(hist_hidden=8, neigh_hidden=8, attn_dim=8, lane_hidden=8, p_hidden=8, fut_hidden=8, dec_hidden=16)
    with torch.no_grad():  # a sharp p(z|x): the draws repeat latents
        trained.p_z[-1].bias.copy_(torch.linspace(-20.0, 0.0, trained.num_latents))
    path = tmp_path / "last.ckpt"
    torch.save({"state_dict": {f"mpf.predictors.learned.{k}": v for k, v in trained.state_dict().items()}}, path)
    model = Trajectron.from_flat(hist_hidden=8, neigh_hidden=8, attn_dim=8, lane_hidden=8, p_hidden=8, fut_hidden=8, dec_hidden=16)
    load_learned(model, str(path))
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), trained.state_dict().values()))
    out = time_distinct_decoding(model, make_synthetic_batch(3, horizon=4), 8, 1, "t")
    assert 3 <= out["t_distinct_pairs_per_agent"] * 3 < 3 * 8
    torch.save({"state_dict": {"other.weight": torch.zeros(1)}}, path)
    with pytest.raises(SystemExit, match="no learned predictor weights"):
        load_learned(model, str(path))
