"""Bad input, each with its documented behaviour: a clear error naming it, or a counted fallback
in the statistics, and predictions that stay finite (docs/reliability.md lists them)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from models.constant_velocity import ConstantVelocity
from models.fusion import MPF, Fuser
from models.rh_predictor import RHPredictor
from models.trajectron import Trajectron
from mpf_train.data.datamodule import MPFDataModule
from mpf_train.data.raw import DataError
from mpf_train.data.store import get_or_build
from tests.conftest import FakeSource, make_recording, straight_lanes


def _store(tmp_path, rec=None, lanes=None, val=None):
    src = FakeSource({"train": [rec if rec is not None else make_recording()], "val": [val or make_recording(name="rec-val")]},
                     lanes=lanes)
    return get_or_build(src, tmp_path)


def _predict_all(tmp_path, rec=None, lanes=None):
    """Every predictor and MPF on every sample and episode of the train split: all finite."""
    src = FakeSource({"train": [rec if rec is not None else make_recording()], "val": [make_recording(name="rec-val")]}, lanes=lanes)
    dm = MPFDataModule.from_flat(src, store_dir=str(tmp_path), episodes_per_batch=64)
    dm.setup()
    ds = dm.sample_dataset("train")
    batch = ds.__getitems__(np.arange(len(ds)))
    torch.manual_seed(0)
    predictors = {"learned": Trajectron().eval(), "rh": RHPredictor().eval(), "cv": ConstantVelocity()}
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for name, p in predictors.items():
            pred = p.sample(batch, 20, generator=g)
            assert torch.isfinite(pred.positions).all() and torch.isfinite(pred.headings).all(), name
            assert torch.isfinite(p.log_prob(batch, batch.fut[..., :2])).all(), name
        episodes = dm.episode_dataset("train").__getitems__(np.arange(len(dm.episode_dataset("train"))))
        out = MPF({"learned": predictors["learned"], "rh": predictors["rh"]}, Fuser(), 20)(episodes, g)
    assert torch.isfinite(out.prediction.positions[episodes.mask]).all() and torch.isfinite(out.belief[episodes.mask]).all()
    return batch


def test_infinite_positions_headings_or_speeds_are_errors_naming_them(tmp_path):
    for name, index in (("xy", (10, 0, 1)), ("heading", (12, 1)), ("speed", (20, 0))):
        rec = make_recording()
        getattr(rec, name)[index] = np.inf
        with pytest.raises(DataError, match=rf"recording 'rec': {name} holds 1 infinite values \(the first at frame {index[0]}"):
            _store(tmp_path, rec)


def test_a_position_without_a_heading_is_an_error(tmp_path):
    rec = make_recording()
    rec.heading[10, 0] = np.nan  # NaN marks absence: a present position needs its heading
    with pytest.raises(DataError, match="heading is missing where a position is present"):
        _store(tmp_path, rec)


def test_absurd_jumps_drop_the_frame_they_land_on_and_are_counted(tmp_path):
    rec = make_recording()
    rec.xy[10, 0] = (1e5, 0.0)  # one glitched frame: 2e5 m/s in and out
    stats = _store(tmp_path, rec).stats()["train"]
    assert stats["frames_dropped_at_jumps"] == 2  # frame 10 (the jump out) and 11 (the jump back)
    assert _store(tmp_path / "clean").stats()["train"]["frames_dropped_at_jumps"] == 0
    batch = _predict_all(tmp_path / "p", rec)
    speed = torch.linalg.vector_norm(batch.hist[..., 2:4], dim=-1)[batch.hist_mask]
    assert float(speed.max()) < 50.0  # no input velocity comes from the glitch


def test_one_step_tracks_give_no_sample_and_are_counted(tmp_path):
    store = _store(tmp_path)
    split = store.split("train")
    agent_of_sample = split["samples"][:, 1]
    assert store.stats()["train"]["one_sample_tracks"] == 1 and 2 not in set(agent_of_sample.tolist())  # agent 2: one frame


def test_heading_wrap_around_at_pi_keeps_agent_frame_inputs_continuous(tmp_path):
    """An agent driving west whose recorded heading flips between +pi and -pi every frame: in
    its own frame the history points straight back (-x), headings near 0, never near 2 pi."""
    rec = make_recording()
    T = rec.num_frames
    rec.xy[:, 0, 0] = 400.0 - 10.0 * np.arange(T) * rec.dt  # westwards on the same road
    rec.heading[:, 0] = np.where(np.arange(T) % 2 == 0, np.pi - 1e-3, -np.pi + 1e-3)
    src = FakeSource({"train": [rec], "val": [make_recording(name="rec-val")]})
    dm = MPFDataModule.from_flat(src, store_dir=str(tmp_path))
    dm.setup()
    split = dm.split("train")
    ids = np.flatnonzero(split["samples"][:, 1] == 0)
    batch = dm.sample_dataset("train").__getitems__(ids)
    hist_xy = batch.hist[..., :2][batch.hist_mask]
    assert float(hist_xy[:, 0].max()) <= 1e-3 and float(hist_xy[:, 1].abs().max()) < 0.1  # behind, on the axis
    heading = torch.atan2(batch.hist[..., 6], batch.hist[..., 7])[batch.hist_mask]
    assert float(heading.abs().max()) < 0.01
    assert float(batch.fut[..., 0][batch.fut_mask].min()) > 0  # the future lies ahead
    _predict_all(tmp_path / "p", rec)


def test_agents_without_neighbours_or_lanes_predict_finite_and_are_counted(tmp_path):
    """Agent 3 is parked 1.4 km from every lane and every other agent."""
    store = _store(tmp_path)
    assert store.stats()["train"]["samples_without_lanes"] > 0
    batch = _predict_all(tmp_path / "p")
    lone = batch.agent == 3
    assert lone.any() and not batch.neigh_mask[lone].any() and not batch.lane_mask[lone].any()


def test_a_one_point_lane_is_an_error_naming_it(tmp_path):
    lanes = straight_lanes()
    lanes.polylines[0] = lanes.polylines[0][:1]
    with pytest.raises(DataError, match=r"lane 'a0' polyline must be \[n >= 2, 2\] finite, got \(1, 2\)"):
        _store(tmp_path, lanes=lanes)


def test_a_zero_length_lane_gives_no_segment_and_finite_inputs(tmp_path):
    lanes = straight_lanes()
    lanes.polylines[0] = np.array([[0.0, 0.0], [0.0, 0.0]])
    assert _store(tmp_path, lanes=lanes).stats()["train"]["lane_segments"] < _store(tmp_path / "ref").stats()["train"]["lane_segments"]
    batch = _predict_all(tmp_path / "p", lanes=lanes)
    assert torch.isfinite(batch.lanes[batch.lane_mask]).all()


def test_an_empty_evaluation_split_is_an_error_when_used(tmp_path):
    short = make_recording(name="short")
    short.xy[6:], short.heading[6:] = np.nan, np.nan  # 6 frames: too short for history + future, no sample
    src = FakeSource({"train": [make_recording()], "val": [short]})
    dm = MPFDataModule.from_flat(src, store_dir=str(tmp_path))
    dm.setup()
    assert dm.split("val").num_episodes == 0
    with pytest.raises(DataError, match="split .* has no episodes to evaluate"):
        dm.episode_dataloader("val")
