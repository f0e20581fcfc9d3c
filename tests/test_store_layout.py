"""Store layout: float64 map offsets (UTM-sized coordinates), per-agent track spans (memory
linear in the agent-steps) checked against a brute-force reference built from the raw
recordings, unknown first-frame speeds, and the SUMO recorder's agent-step form."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mpf_train.data.datamodule import SampleDataset
from mpf_train.data.raw import RawLanes, RawRecording, SparseRecording
from mpf_train.data.samples import SampleParams
from mpf_train.data.store import StoreParams, get_or_build
from tests.conftest import FakeSource, make_recording, straight_lanes

SHIFT = np.array([4.5e6, 5.5e6])


def _shifted_lanes(lanes: RawLanes, shift: np.ndarray) -> RawLanes:
    return RawLanes(lanes.ids, [np.asarray(p, dtype=np.float64) + shift for p in lanes.polylines], lanes.speed_limit,
                    lanes.width, lanes.successors)


def _wiggly_recording(shift: np.ndarray, seed: int = 0) -> RawRecording:
    """make_recording() with sub-decimetre position noise (so float32 rounding at UTM
    coordinates shows), given in float64 world metres shifted by ``shift``."""
    rec = make_recording(seed=seed)
    g = np.random.default_rng(seed)
    xy = rec.xy.astype(np.float64)
    xy += np.where(np.isfinite(xy), g.normal(0, 0.05, xy.shape), 0.0)
    rec.xy = xy + shift
    return rec


def test_utm_coordinates_give_the_same_agent_frame_batches(tmp_path):
    """A recording and its map shifted by (4.5e6, 5.5e6) m give the same batches (within 1e-3
    m); with float32 world positions the spacing there is 0.5 m and velocities err by ~1 m/s."""
    near = FakeSource({"train": [_wiggly_recording(np.zeros(2))]}, straight_lanes(), tag="near")
    far = FakeSource({"train": [_wiggly_recording(SHIFT)]}, _shifted_lanes(straight_lanes(), SHIFT), tag="far")
    sa = get_or_build(near, tmp_path / "a").split("train")
    sb = get_or_build(far, tmp_path / "b").split("train")
    assert sa.num_samples == sb.num_samples > 50
    ids = np.arange(sa.num_samples)
    ba, bb = SampleDataset(sa).__getitems__(ids), SampleDataset(sb).__getitems__(ids)
    for name, va in ba.tensors():
        vb = getattr(bb, name)
        if va.dtype.is_floating_point:
            tol = 1e-3 if name != "neigh_hist" and name != "hist" else 2e-3  # velocities: 1e-3 m / 0.5 s
            assert torch.allclose(va, vb, atol=tol), (name, float((va - vb).abs().max()))
        else:
            assert torch.equal(va, vb), name
    off = np.asarray(sb["maps"])[0, 8:10]
    assert np.allclose(off - np.asarray(sa["maps"])[0, 8:10], SHIFT)  # the offset carries the shift exactly


def test_unknown_first_frame_speed_is_masked_not_zero(tmp_path):
    """NaN speeds are accepted: at a track's first frame the velocity is unknown, so that
    frame is masked; later frames use backward differences as always."""
    rec = make_recording()
    rec.speed[:] = np.nan
    split = get_or_build(FakeSource({"train": [rec]}, tag="nan-speed"), tmp_path).split("train")
    assert split.stats["agent_steps_unknown_speed"] == int(np.isfinite(rec.heading).sum())
    assert np.isnan(split["track"][:, 3]).all()
    samples = np.asarray(split["samples"])
    H = split.params.history_steps
    # agent 0 (frames 0..59, 10 m/s east): at t = 2, history frames -2..2; frame 0 is its first
    i = int(np.nonzero((samples[:, 1] == 0) & (samples[:, 2] == 2))[0][0])
    b = SampleDataset(split).__getitems__([i])
    assert b.hist_mask[0].tolist() == [False, False, False, True, True]  # frame 0: no velocity
    assert torch.allclose(b.hist[0, H - 1 :, 2], torch.tensor([10.0, 10.0]), atol=1e-3)  # frames 1, 2: differences
    assert torch.allclose(b.hist[0, H, 4], torch.tensor(0.0), atol=1e-3)  # acceleration where frame 1's velocity is known
    assert torch.isfinite(b.hist).all()


# ---------------------------------------------------------------------------- brute-force reference
def _reference(rec: RawRecording, sample: tuple[int, int], H: int, T: int, M: int, radius: float):
    """Per-sample loops over the dense raw arrays: agent-frame history (x, y, vx, vy) with its
    mask, future (x, y), and the neighbours' current agent-frame positions, nearest first."""
    a, t = sample
    xy, hd, sp, dt = rec.xy.astype(np.float64), rec.heading.astype(np.float64), rec.speed.astype(np.float64), rec.dt
    T_rec = rec.num_frames

    def at(f, j):
        return 0 <= f < T_rec and bool(np.isfinite(xy[f, j]).all())

    ox, oy, oh = xy[t, a, 0], xy[t, a, 1], hd[t, a]
    c, s = math.cos(oh), math.sin(oh)

    def local(p):
        d = p - (ox, oy)
        return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])

    def vel(f, j):
        if at(f - 1, j):
            return (xy[f, j] - xy[f - 1, j]) / dt
        return sp[f, j] * np.array([math.cos(hd[f, j]), math.sin(hd[f, j])])

    hist = np.zeros((H + 1, 4))
    mask = np.zeros(H + 1, dtype=bool)
    for k, f in enumerate(range(t - H, t + 1)):
        if at(f, a):
            mask[k] = True
            hist[k, :2] = local(xy[f, a])
            v = vel(f, a)
            hist[k, 2:] = (c * v[0] + s * v[1], -s * v[0] + c * v[1])
    fut = np.array([local(xy[f, a]) for f in range(t + 1, t + T + 1)])
    near = []
    for j in range(rec.num_agents):
        if j != a and at(t, j):
            d = float(np.linalg.norm(xy[t, j] - xy[t, a]))
            if d <= radius:
                near.append((d, j))
    near.sort()
    neigh = np.array([local(xy[t, j]) for _, j in near[:M]]).reshape(-1, 2)
    return hist, mask, fut, neigh


def test_sumo_store_matches_a_brute_force_reference(tmp_path):
    """The track spans hold one row per agent-step (SUMO tracks have no gaps: linear memory,
    not T x A cells), and sample batches equal a per-sample loop over the raw recording."""
    from mpf_train.data.sumo import SumoSource

    src = SumoSource(network="cologne1", duration=120.0, splits={"train": [0.0, 120.0]}, seed=5)
    store = get_or_build(src, tmp_path)
    split = store.split("train")
    rec = src.build()["train"].recordings[0]
    assert isinstance(rec, SparseRecording)
    dense = rec.dense()
    st = split.stats
    cells = dense.num_frames * dense.num_agents
    assert st["track_rows"] == st["agent_steps"] == int(np.isfinite(dense.heading).sum())
    assert st["track_rows"] < 0.5 * cells  # the dense layout needed every cell
    sp = store.params
    P = SampleParams()
    g = np.random.default_rng(0)
    ids = np.sort(g.choice(split.num_samples, size=min(300, split.num_samples), replace=False))
    b = SampleDataset(split, P).__getitems__(ids)
    samples = np.asarray(split["samples"])[ids]
    for i, (_, a, t) in enumerate(samples):
        hist, mask, fut, neigh = _reference(dense, (int(a), int(t)), sp.history_steps, sp.horizon, P.max_neighbors, P.neighbor_radius)
        assert b.hist_mask[i].numpy().tolist() == mask.tolist()
        assert np.allclose(b.hist[i, :, :4].numpy()[mask], hist[mask], atol=2e-3)
        assert np.allclose(b.fut[i, :, :2].numpy(), fut, atol=1e-3)
        n = len(neigh)
        assert int(b.neigh_mask[i].sum()) == n
        assert np.allclose(b.neigh_hist[i, :n, -1, :2].numpy(), neigh, atol=1e-3)


def test_sumo_agent_steps_split_like_the_dense_rule():
    """The recorder's agent-step track splitting equals the dense rule on the same tracks."""
    from mpf_train.data.sumo import split_track_steps, split_tracks

    g = np.random.default_rng(1)
    T, A = 40, 6
    present = g.random((T, A)) < 0.8
    xy = np.cumsum(g.normal(0, 3.0, (T, A, 2)), 0).astype(np.float32)
    xy[g.random((T, A)) < 0.05] += 80.0  # jumps
    speed = np.abs(g.normal(5, 2, (T, A))).astype(np.float32)
    seg, gap, jump = split_tracks(present, xy, speed, 0.5, 9.0, 1.0)
    v, t = np.nonzero(present.T)
    seg_s, gap_s, jump_s = split_track_steps(t, v, xy[t, v], speed[t, v], 0.5, 9.0, 1.0)
    assert (seg_s == seg[t, v]).all() and (gap_s == gap[t, v]).all() and (jump_s == jump[t, v]).all()
    assert jump_s.sum() > 0 and gap_s.sum() > 0


def test_sparse_recording_rejects_duplicates_and_bad_indices():
    from mpf_train.data.raw import DataError

    kw = dict(name="r", dt=0.5, t0=0.0, agent_ids=["a"], agent_type=np.zeros(1, np.int8), extent=np.ones((1, 2), np.float32),
              num_frames=3, agent=np.zeros(2, np.int64), xy=np.zeros((2, 2)), heading=np.zeros(2, np.float32),
              speed=np.zeros(2, np.float32), map_name="m")
    with pytest.raises(DataError, match="appears twice"):
        SparseRecording(frame=np.array([1, 1]), **kw).validate()
    with pytest.raises(DataError, match="outside"):
        SparseRecording(frame=np.array([1, 3]), **kw).validate()
    SparseRecording(frame=np.array([0, 2]), **kw).validate()


def test_agent_spans_of_the_hand_made_recording(tmp_path, fake_source):
    """One span per agent from its first to its last frame; the track pool is their sum."""
    split = get_or_build(fake_source, tmp_path, StoreParams()).split("train")
    span = np.asarray(split["agent_span"])
    assert span[:, 1].tolist() == [60, 50, 1, 60]  # agents 0..3 of make_recording()
    assert len(split["track"]) == int(span[:, 1].sum())


def test_only_target_agents_get_samples_the_others_stay_neighbours(tmp_path):
    """``target``: agent 1 of make_recording() (frames 5..54) is the only target, so the store
    has its samples only (t = 6..46 for 1 past and 8 future steps: 41, cut into episodes of 40
    and 1), and agent 0 (not a target) is still its neighbour: at t = 10 agent 0 is at x = 55,
    y = 0 and agent 1 at x = 65, y = 3.5, heading east, so agent 0 sits at (-10, -3.5) in agent
    1's frame. Without ``target`` every agent with 1 + 8 steps has samples (as before)."""
    from mpf_train.data.raw import DataError

    everyone = get_or_build(FakeSource({"train": [make_recording()]}, tag="all"), tmp_path).split("train")
    assert sorted(set(np.asarray(everyone["samples"])[:, 1].tolist())) == [0, 1, 3]
    rec = make_recording()
    rec.target = np.array([False, True, False, False])
    split = get_or_build(FakeSource({"train": [rec]}, tag="target"), tmp_path).split("train")
    s = np.asarray(split["samples"])
    assert set(s[:, 1].tolist()) == {1} and s[:, 2].tolist() == list(range(6, 47))
    assert np.asarray(split["episodes"]).tolist() == [[0, 40], [40, 1]]
    batch = SampleDataset(split).__getitems__(np.array([4]))  # t = 10
    assert int(batch.t[0]) == 10 and bool(batch.neigh_mask[0, 0])
    assert np.allclose(batch.neigh_hist[0, 0, -1, :2].numpy(), [-10.0, -3.5], atol=1e-4)
    sparse = SparseRecording(name="s", dt=0.5, t0=0.0, agent_ids=["a", "b"], agent_type=np.zeros(2, np.int8),
                             extent=np.ones((2, 2), np.float32), num_frames=2, frame=np.array([0, 1]), agent=np.array([0, 1]),
                             xy=np.zeros((2, 2)), heading=np.zeros(2, np.float32), speed=np.zeros(2, np.float32), map_name="m",
                             target=np.array([True, False]))
    assert sparse.dense().target.tolist() == [True, False]
    rec.target = np.array([1, 0, 0, 0])
    with pytest.raises(DataError, match="target must be a bool array of the 4 agents"):
        rec.validate()
