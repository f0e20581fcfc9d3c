"""Evaluation over whole tracks: the belief restarts only where an agent's track starts."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from models.batch import Prediction
from models.constant_velocity import ConstantVelocity
from models.fusion import MPF, ExpNegADE, Fuser
from mpf_train.data.datamodule import EpisodeDataset, MPFDataModule, track_rows
from tests.conftest import FakeSource
from tests.test_fusion_reference import _ShiftedCV


@pytest.fixture(scope="module")
def short_pieces(tmp_path_factory):
    """The hand-made recordings with episodes cut every 5 steps (tracks of up to ~45 steps)."""
    dm = MPFDataModule.from_flat(FakeSource(), store_dir=str(tmp_path_factory.mktemp("store")), store={"max_episode_len": 5},
                       episodes_per_batch=64)
    dm.prepare_data()
    dm.setup()
    return dm


def _runs_by_hand(samples: np.ndarray) -> list[tuple[int, int]]:
    """Maximal runs of consecutive samples with the same recording and agent and t + 1."""
    runs, start = [], 0
    for i in range(1, len(samples) + 1):
        if i == len(samples) or not (samples[i, 0] == samples[i - 1, 0] and samples[i, 1] == samples[i - 1, 1]
                                     and samples[i, 2] == samples[i - 1, 2] + 1):
            runs.append((start, i - start))
            start = i
    return runs


def test_track_rows_join_the_pieces_of_each_agents_track(short_pieces):
    split = short_pieces.split("val")
    samples, episodes = split["samples"], split["episodes"]
    rows = track_rows(samples, episodes)
    assert [tuple(r) for r in rows.tolist()] == _runs_by_hand(np.asarray(samples))
    assert len(rows) < len(episodes) and rows[:, 1].max() > 5  # pieces were joined
    assert rows[:, 1].sum() == len(samples)
    assert track_rows(samples, episodes[:0]).shape == (0, 2)


def test_episode_batches_of_tracks_hold_each_sample_once_and_equal_the_padded_assembly(short_pieces):
    """Valid steps are assembled once and padded steps repeat the last valid sample: the same
    tensors as assembling every padded slot."""
    split = short_pieces.split("val")
    ds = short_pieces.episode_dataset("val")
    assert len(ds) == len(track_rows(split["samples"], split["episodes"]))
    batch = ds.__getitems__(list(range(len(ds))))
    rows = ds.rows
    W = int(rows[:, 1].max())
    step = np.arange(W)
    ids = rows[:, :1] + np.minimum(step[None], rows[:, 1:] - 1)
    padded = ds.assembler.assemble(ids.ravel()).reshape(len(rows), W)
    for name, value in batch.samples.tensors():
        torch.testing.assert_close(value, getattr(padded, name), rtol=0, atol=0, equal_nan=True, msg=name)
    assert int(batch.mask.sum()) == split.num_samples


def _mpf():
    fuser = Fuser(ExpNegADE(scale=2.0), eta=0.7, gamma=0.05, sampler="rounded")
    return MPF({"shifted": _ShiftedCV(offset=(0.6, -0.3)), "cv": ConstantVelocity()}, fuser, num_samples=6)


def test_the_episode_api_over_a_track_gives_the_per_step_beliefs_across_the_cuts(short_pieces):
    """Over tracks longer than one piece, MPF over the whole-track episode batch gives the beliefs
    the per-step API gives when called once per time step (the belief carried across every
    cut); over the store's pieces the belief restarts at b0 at each cut instead."""
    mpf = _mpf()
    ds = short_pieces.episode_dataset("val")
    tracks = ds.__getitems__(list(range(len(ds))))
    with torch.no_grad():
        predictions = mpf.predict_episodes(tracks)
        out = mpf.fuse_episode(tracks, predictions)
        state = None
        for w in range(tracks.max_len):
            batch_w, valid = tracks.step(w)
            step_preds = {k: Prediction(p.positions[:, w], p.headings[:, w]) for k, p in predictions.items()}
            step_out, state = mpf.fuse_step(batch_w, step_preds, state, valid)
            torch.testing.assert_close(step_out.log_belief[valid], out.log_belief[:, w][valid], atol=1e-6, rtol=0)
    m = tracks.mask
    cut = m.clone()
    cut[:, 0] = False
    cut &= (torch.arange(tracks.max_len)[None] % 5 == 0)  # the first step of every later piece
    assert cut.sum() > 3
    b0 = mpf.fuser.initial_log_belief((1,), torch.device("cpu"))[0]
    assert (out.log_belief[cut] - b0).abs().amax(-1).min() > 1e-3  # carried across the cut, not restarted
    assert out.updated[cut].all()
    # the pieces: the belief restarts at b0 at every cut
    short_pieces.eval_episodes = "piece"
    try:
        pieces_ds = short_pieces.episode_dataset("val")
    finally:
        short_pieces.eval_episodes = "track"
    assert len(pieces_ds) > len(ds)
    pieces = pieces_ds.__getitems__(list(range(len(pieces_ds))))
    with torch.no_grad():
        piece_out = mpf(pieces)
    torch.testing.assert_close(piece_out.log_belief[:, 0], b0.expand(len(pieces_ds), -1))
    assert not piece_out.updated[:, 0].any()


def test_eval_episodes_is_checked(tmp_path):
    with pytest.raises(ValueError, match="data.episodes.eval_episodes must be 'track' or 'piece'"):
        MPFDataModule.from_flat(FakeSource(), store_dir=str(tmp_path), eval_episodes="run")
    assert MPFDataModule.from_flat(FakeSource(), store_dir=str(tmp_path)).eval_episodes == "track"
