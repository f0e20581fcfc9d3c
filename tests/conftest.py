"""Shared fixtures: a hand-made data source with known tracks and lanes."""
from __future__ import annotations

import os

import numpy as np
import pytest
import torch

from mpf_train.data.raw import RawLanes, RawRecording, SplitData

os.environ.setdefault("MPLBACKEND", "Agg")


@pytest.fixture(autouse=True)
def _one_thread():
    """Test tensors are small: one intra-op thread is faster, and far faster on a busy CPU."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def straight_lanes(length: float = 400.0) -> RawLanes:
    """Two parallel eastbound lanes (y = 0 and y = 3.5), each split in two linked pieces,
    and a westbound lane at y = 7, far from (1000, 1000)."""
    half = length / 2
    polys = [
        np.array([[0.0, 0.0], [half, 0.0]]),
        np.array([[half, 0.0], [length, 0.0]]),
        np.array([[0.0, 3.5], [half, 3.5]]),
        np.array([[half, 3.5], [length, 3.5]]),
        np.array([[length, 7.0], [0.0, 7.0]]),
    ]
    return RawLanes(
        ids=["a0", "a1", "b0", "b1", "w"],
        polylines=polys,
        speed_limit=np.array([13.9, 13.9, 13.9, 13.9, 8.3], dtype=np.float32),
        width=np.full(5, 3.5, dtype=np.float32),
        successors=[[1], [], [3], [], []],
    )


def make_recording(T: int = 60, dt: float = 0.5, name: str = "rec", seed: int = 0) -> RawRecording:
    """Agents driving east on the straight lanes at constant speeds with staggered lifetimes:

    - agent 0: y = 0, 10 m/s, frames 0..T-1;
    - agent 1: y = 3.5, 8 m/s, frames 5..T-6, starting 20 m ahead;
    - agent 2: y = 0, 10 m/s, only present at frame 30 (a one-sample track);
    - agent 3: parked far from every lane at (1000, 1000), frames 0..T-1.
    """
    A = 4
    t = np.arange(T) * dt
    xy = np.full((T, A, 2), np.nan, dtype=np.float32)
    heading = np.full((T, A), np.nan, dtype=np.float32)
    speed = np.full((T, A), np.nan, dtype=np.float32)
    xy[:, 0] = np.stack((10.0 * t + 5.0, np.zeros(T)), -1)
    heading[:, 0], speed[:, 0] = 0.0, 10.0
    f = slice(5, T - 5)
    xy[f, 1] = np.stack((25.0 + 8.0 * t[f], np.full(len(t[f]), 3.5)), -1)
    heading[f, 1], speed[f, 1] = 0.0, 8.0
    xy[30, 2] = (60.0, 0.0)
    heading[30, 2], speed[30, 2] = 0.0, 10.0
    xy[:, 3] = (1000.0, 1000.0)
    heading[:, 3], speed[:, 3] = 0.3, 0.0
    return RawRecording(
        name=name,
        dt=dt,
        t0=0.0,
        agent_ids=[f"v{i}" for i in range(A)],
        agent_type=np.zeros(A, dtype=np.int8),
        extent=np.tile(np.array([[4.5, 1.8]], dtype=np.float32), (A, 1)),
        xy=xy,
        heading=heading,
        speed=speed,
        map_name="straight",
    )


class FakeSource:
    """A Source over hand-made recordings; counts how often it was built."""

    name = "fake"

    def __init__(self, recordings: dict[str, list[RawRecording]] | None = None, lanes: RawLanes | None = None, tag: str = "v1"):
        self.recordings = recordings if recordings is not None else {"train": [make_recording()], "val": [make_recording(name="rec-val")]}
        self.lanes = lanes if lanes is not None else straight_lanes()
        self.tag = tag
        self.builds = 0

    def describe(self) -> dict:
        return {"source": "fake", "tag": self.tag}

    def build(self) -> dict[str, SplitData]:
        self.builds += 1
        return {k: SplitData(v, {"straight": self.lanes}) for k, v in self.recordings.items()}


@pytest.fixture
def fake_source() -> FakeSource:
    return FakeSource()
