"""Store: cache keys, atomic writes, corruption detection, sample index and episodes."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from geometry.frames import agent_to_world, heading_to_agent, heading_to_world, world_to_agent
from mpf_train.data.datamodule import EpisodeDataset, SampleDataset
from mpf_train.data.lanes import OX, OY
from mpf_train.data.raw import DataError, RawLanes
from mpf_train.data.samples import SampleParams
from mpf_train.data.store import CorruptStoreError, Store, StoreParams, get_or_build
from tests.conftest import FakeSource, make_recording, straight_lanes


# ---------------------------------------------------------------------------- geometry
def test_world_agent_round_trip():
    g = torch.Generator().manual_seed(0)
    origin = torch.rand(64, 3, generator=g) * torch.tensor([200.0, 200.0, 2 * math.pi]) - torch.tensor([100.0, 100.0, math.pi])
    pts = torch.randn(64, 10, 2, generator=g) * 50
    local = world_to_agent(pts, origin[:, None])
    back = agent_to_world(local, origin[:, None])
    assert torch.allclose(back, pts, atol=1e-4)
    h = torch.rand(64, generator=g) * 6 - 3
    assert torch.allclose(torch.cos(heading_to_world(heading_to_agent(h, origin), origin)), torch.cos(h), atol=1e-5)


def test_world_to_agent_known_case():
    origin = torch.tensor([1.0, 2.0, math.pi / 2])  # at (1, 2) facing north
    ahead = world_to_agent(torch.tensor([1.0, 3.0]), origin)  # 1 m north = 1 m ahead
    left = world_to_agent(torch.tensor([0.0, 2.0]), origin)  # 1 m west = 1 m to the left
    assert torch.allclose(ahead, torch.tensor([1.0, 0.0]), atol=1e-6)
    assert torch.allclose(left, torch.tensor([0.0, 1.0]), atol=1e-6)


# ---------------------------------------------------------------------------- cache
def test_cache_reused_and_keyed(tmp_path, fake_source):
    s1 = get_or_build(fake_source, tmp_path)
    s2 = get_or_build(fake_source, tmp_path)
    assert fake_source.builds == 1 and s1.path == s2.path
    s3 = get_or_build(fake_source, tmp_path, StoreParams(horizon=6))
    assert fake_source.builds == 2 and s3.path != s1.path
    other = FakeSource(tag="v2")
    assert get_or_build(other, tmp_path).path != s1.path


@pytest.mark.parametrize("damage", ["truncate", "flip", "manifest", "no_manifest", "manifest_keys", "manifest_list", "file_entry"])
def test_corrupt_cache_is_rebuilt(tmp_path, fake_source, damage):
    store = get_or_build(fake_source, tmp_path)
    f = store.path / "train" / "track.npy"
    if damage == "truncate":
        data = f.read_bytes()
        f.write_bytes(data[: len(data) // 2])
    elif damage == "flip":
        data = bytearray(f.read_bytes())
        data[-5] ^= 0xFF
        f.write_bytes(bytes(data))
    elif damage == "manifest":
        (store.path / "manifest.json").write_text("{ not json")
    elif damage in ("manifest_keys", "file_entry"):
        m = json.loads((store.path / "manifest.json").read_text())
        if damage == "manifest_keys":
            del m["params"]
        else:
            del m["splits"]["train"]["files"]["track"]
        (store.path / "manifest.json").write_text(json.dumps(m))
    elif damage == "manifest_list":
        (store.path / "manifest.json").write_text("[]")
    else:
        (store.path / "manifest.json").unlink()
    with pytest.raises(CorruptStoreError):
        Store.open(store.path)
    rebuilt = get_or_build(fake_source, tmp_path)
    assert fake_source.builds == 2
    assert Store.open(rebuilt.path).split("train").num_samples == store.split("train").num_samples


def _snapshot(folder):
    return {str(f.relative_to(folder)): f.read_bytes() for f in sorted(folder.rglob("*")) if f.is_file()}


@pytest.mark.parametrize("fault", ["chmod", "open_eacces", "open_eio", "np_load_emfile", "manifest_eacces"])
def test_a_store_that_cannot_be_read_is_an_error_naming_the_file_and_is_kept(tmp_path, fake_source, monkeypatch, fault):
    """Only proven corruption rebuilds a store: no permission, too many open files or an I/O
    error while reading one of its files is a StoreReadError (an OSError) naming the file and
    the cause, and the store (maybe hours of work) is left as it was; once the cause is gone it
    opens without a rebuild."""
    import builtins
    import errno
    import os

    from mpf_train.data.store import StoreReadError

    store = get_or_build(fake_source, tmp_path)
    before = _snapshot(store.path)
    target = store.path / ("manifest.json" if fault == "manifest_eacces" else "train/track.npy")
    code = {"open_eio": errno.EIO, "np_load_emfile": errno.EMFILE}.get(fault, errno.EACCES)
    if fault == "chmod":
        target.chmod(0)
        if os.access(target, os.R_OK):  # root reads it anyway: the monkeypatched faults stand in
            target.chmod(0o644)
            pytest.skip("chmod 000 does not stop this user (root) reading the file")
    elif fault == "np_load_emfile":
        real_load = np.load
        monkeypatch.setattr(np, "load", lambda f, *a, **k: (_ for _ in ()).throw(OSError(errno.EMFILE, os.strerror(errno.EMFILE)))
                            if str(f) == str(target) else real_load(f, *a, **k))
    else:
        real_open = builtins.open

        def failing_open(file, mode="r", *args, **kwargs):
            if str(file) == str(target) and "r" in mode:
                raise OSError(code, os.strerror(code), str(file))
            return real_open(file, mode, *args, **kwargs)

        monkeypatch.setattr(builtins, "open", failing_open)
    try:
        with pytest.raises(StoreReadError) as info:
            Store.open(store.path)
        with pytest.raises(OSError) as via_build:
            get_or_build(fake_source, tmp_path)
    finally:
        monkeypatch.undo()
        target.chmod(0o644)
    for exc in (info.value, via_build.value):
        assert isinstance(exc, StoreReadError) and not isinstance(exc, CorruptStoreError)
        assert exc.errno == code and str(target) in str(exc) and os.strerror(code) in str(exc)
    assert fake_source.builds == 1  # not rebuilt
    assert _snapshot(store.path) == before  # every file still there, unchanged
    assert get_or_build(fake_source, tmp_path).path == store.path and fake_source.builds == 1


_FD_LIMIT_CHILD = """
import errno, json, os, resource, sys
from tests.conftest import FakeSource
from mpf_train.data.store import CorruptStoreError, StoreReadError, get_or_build
source = FakeSource()
get_or_build(source, sys.argv[1])  # the store exists: opened, not built (and every import done)
assert source.builds == 0
top = max(int(fd) for fd in os.listdir("/proc/self/fd"))
soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
resource.setrlimit(resource.RLIMIT_NOFILE, (top + 64, hard))
outcomes = []
for free in range(1, 9):
    held = []
    try:
        while True:
            held.append(os.open(os.devnull, os.O_RDONLY))
    except OSError as exc:
        assert exc.errno == errno.EMFILE, exc
    for fd in held[:free]:
        os.close(fd)
    try:
        get_or_build(source, sys.argv[1])
        outcome = {"free": free, "error": None}
    except Exception as exc:
        outcome = {"free": free, "error": type(exc).__name__, "errno": getattr(exc, "errno", None), "message": str(exc)}
    finally:
        for fd in held[free:]:
            os.close(fd)
    outcome["builds"] = source.builds
    outcomes.append(outcome)
print(json.dumps(outcomes))
"""


def test_too_many_open_files_is_an_error_and_the_store_is_kept(tmp_path):
    """A real EMFILE (``RLIMIT_NOFILE`` lowered in a child process, the descriptor table filled
    but for 1-8 free slots): opening the store either succeeds or raises StoreReadError naming
    a store file and EMFILE; it never counts as corruption, nothing is rebuilt or removed."""
    import errno
    import subprocess
    import sys
    from pathlib import Path

    source = FakeSource()  # tests.conftest's class, as in the child (its module is part of the store key)
    store = get_or_build(source, tmp_path)
    before = _snapshot(store.path)
    root = Path(__file__).resolve().parents[1]
    proc = subprocess.run([sys.executable, "-c", _FD_LIMIT_CHILD, str(tmp_path)], cwd=root, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    outcomes = json.loads(proc.stdout.strip().splitlines()[-1])
    assert all(o["builds"] == 0 for o in outcomes), outcomes  # never rebuilt
    errors = [o for o in outcomes if o["error"] is not None]
    assert all(o["error"] == "StoreReadError" and o["errno"] == errno.EMFILE for o in errors), errors
    assert any(str(store.path) in o["message"] for o in errors), errors  # a file inside the store named
    assert outcomes[-1]["error"] is None  # with enough descriptors it opens: the limit was the only cause
    assert _snapshot(store.path) == before


def test_stale_temporary_folders_are_removed(tmp_path, fake_source):
    from mpf_train.data.store import code_hash, store_path

    path = store_path(tmp_path, "fake", fake_source.describe(), StoreParams(), code_hash(fake_source))
    stale = tmp_path / f".{path.name}.tmp-99999-1"
    (stale / "train").mkdir(parents=True)
    get_or_build(fake_source, tmp_path)
    assert not stale.exists() and path.exists()


def test_lane_free_statistic_matches_the_samples(tmp_path):
    """An agent whose query point is 53 m from every lane (beyond lane_radius = 50 m, inside the
    grid reach of 50 + 10 / sqrt(2) m) gets no lane and is counted."""
    rec = make_recording()
    rec.xy[:, 3] = (100.0, -38.0)  # query point 15 m ahead (heading -pi/2): 53 m from the lane at y = 0
    rec.heading[:, 3] = -math.pi / 2
    split = get_or_build(FakeSource({"train": [rec]}, tag="far"), tmp_path).split("train")
    b = SampleDataset(split).__getitems__(np.arange(split.num_samples))
    assert int((~b.lane_mask.any(1)).sum()) == split.stats["samples_without_lanes"] > 0


def test_failed_build_leaves_nothing_readable(tmp_path):
    class Broken(FakeSource):
        def build(self):
            out = super().build()
            out["train"].recordings[0].heading[3, 0] = np.nan  # position present, heading missing
            return out

    with pytest.raises(DataError, match="heading"):
        get_or_build(Broken(), tmp_path)
    assert not any(p.name.endswith("manifest.json") for p in tmp_path.rglob("*"))
    assert [p for p in tmp_path.iterdir() if not p.name.endswith(".lock")] == []  # the temporary folder was removed


# ---------------------------------------------------------------------------- index
def test_samples_need_history_and_future(tmp_path, fake_source):
    split = get_or_build(fake_source, tmp_path).split("train")
    s = np.asarray(split["samples"])
    T, p = 60, split.params
    a0 = s[s[:, 1] == 0, 2]
    assert a0.min() == p.min_history_steps and a0.max() == T - 1 - p.horizon
    a1 = s[s[:, 1] == 1, 2]
    assert a1.min() == 5 + p.min_history_steps and a1.max() == T - 6 - p.horizon
    assert not (s[:, 1] == 2).any()  # one-sample track yields no sample
    assert split.stats["one_sample_tracks"] == 1


def test_episodes_are_contiguous_and_cut(tmp_path, fake_source):
    split = get_or_build(fake_source, tmp_path, StoreParams(max_episode_len=10)).split("train")
    s, ep = np.asarray(split["samples"]), np.asarray(split["episodes"])
    assert ep[:, 1].sum() == len(s) and ep[:, 1].max() <= 10
    covered = np.zeros(len(s), dtype=int)
    for start, n in ep:
        rows = s[start : start + n]
        assert (rows[:, :2] == rows[0, :2]).all()  # one agent
        assert (np.diff(rows[:, 2]) == 1).all()  # consecutive steps
        covered[start : start + n] += 1
    assert (covered == 1).all()
    assert split.stats["episodes_cut_at_max_len"] > 0
    batch = EpisodeDataset(split).__getitems__([0, 1, 2])
    assert batch.samples.batch_shape == batch.mask.shape
    t = batch.samples.t
    for b in range(3):
        n = int(batch.lengths[b])
        assert (torch.diff(t[b, :n]) == 1).all() and batch.mask[b, :n].all() and not batch.mask[b, n:].any()


def test_statistics(tmp_path, fake_source):
    stats = get_or_build(fake_source, tmp_path).stats()
    tr = stats["train"]
    # one sample per frame t with min_history_steps = 1 observed frame before it and horizon = 8
    # after it: agent 0 (frames 0..59) and the parked agent 3 (0..59): t = 1..51; agent 1 (5..54):
    # t = 6..46; agent 2 (one frame): none
    assert (StoreParams().min_history_steps, StoreParams().horizon) == (1, 8)
    assert tr["scenes"] == 51 + 41 + 51
    # speeds 10, 8 and 0 m/s, one value per sample
    assert tr["mean_speed"] == pytest.approx((51 * 10.0 + 41 * 8.0 + 51 * 0.0) / 143, rel=1e-5)
    assert tr["lanes"] == 5 and tr["lane_segments"] >= 5
    assert tr["samples_without_lanes"] == 51  # every sample of agent 3, parked far from every lane
    json.dumps(stats)


# ---------------------------------------------------------------------------- bad input
def test_bad_inputs(tmp_path):
    empty = RawLanes(ids=[], polylines=[], speed_limit=np.zeros(0), width=np.zeros(0), successors=[])
    with pytest.raises(DataError, match="no drivable lanes"):
        get_or_build(FakeSource(lanes=empty), tmp_path)
    rec = make_recording()
    rec.extent[1] = np.nan
    with pytest.raises(DataError, match="extent"):
        get_or_build(FakeSource({"train": [rec]}), tmp_path)
    bad = straight_lanes()
    bad.successors[0] = [17]
    with pytest.raises(DataError, match="successor index 17"):
        get_or_build(FakeSource(lanes=bad), tmp_path)
    with pytest.raises(DataError, match="min_history_steps"):
        StoreParams(history_steps=2, min_history_steps=3)


# ---------------------------------------------------------------------------- samples
def _batch(tmp_path, source, ids=None, params=None):
    split = get_or_build(source, tmp_path).split("train")
    ds = SampleDataset(split, params)
    ids = np.arange(len(ds)) if ids is None else ids
    return split, ds.__getitems__(ids)


def test_sample_frames_and_velocities(tmp_path, fake_source):
    split, b = _batch(tmp_path, fake_source)
    b.validate()
    a0 = b.agent == 0
    full = a0 & b.hist_mask.all(-1)
    # agent 0 drives east at 10 m/s: history behind it on the x axis, velocity (10, 0)
    h = b.hist[full]
    assert torch.allclose(h[:, :, 1], torch.zeros_like(h[:, :, 1]), atol=1e-4)
    assert torch.allclose(h[:, :, 0], torch.tensor([-20.0, -15.0, -10.0, -5.0, 0.0]).expand_as(h[:, :, 0]), atol=1e-3)
    assert torch.allclose(h[:, :, 2], torch.full_like(h[:, :, 2], 10.0), atol=1e-3)
    assert torch.allclose(h[:, :, 4:6], torch.zeros_like(h[:, :, 4:6]), atol=1e-3)
    assert torch.allclose(h[:, :, 7], torch.ones_like(h[:, :, 7]))
    fut = b.fut[full]
    assert torch.allclose(fut[:, :, 0], 5.0 * torch.arange(1, 9).float().expand_as(fut[:, :, 0]), atol=1e-3)
    # agent frame -> world (+ the map's offset) reproduces the recorded track
    offset = torch.from_numpy(np.asarray(split["maps"][0, OX : OY + 1], dtype=np.float32))
    world = agent_to_world(b.fut[a0][..., :2], b.origin[a0][:, None]) + offset
    t = b.t[a0]
    expect_x = 10.0 * (t[:, None] + torch.arange(1, 9)) * 0.5 + 5.0
    assert torch.allclose(world[..., 0], expect_x.float(), atol=1e-3)


def test_masks_partial_history_neighbours_lanes(tmp_path, fake_source):
    split, b = _batch(tmp_path, fake_source)
    # agent 0 at its first sample (t = 1): only 2 history steps observed, zeros elsewhere
    first = ((b.agent == 0) & (b.t == 1)).nonzero()[0, 0]
    assert b.hist_mask[first].tolist() == [False, False, False, True, True]
    assert (b.hist[first, :3] == 0).all()
    # neighbours: agent 1 (3.5 m left) is the neighbour of agent 0 when both are present; nearest first
    row = ((b.agent == 0) & (b.t == 10)).nonzero()[0, 0]
    assert b.neigh_mask[row].sum() == 1
    n = b.neigh_hist[row, 0, -1]
    assert abs(float(n[1]) - 3.5) < 1e-3 and abs(float(n[0]) - 10.0) < 1e-3  # 65 m vs 55 m
    assert not b.neigh_mask[row, 1:].any() and (b.neigh_hist[row, 1:] == 0).all()
    # the parked agent far away sees no lanes and no neighbours: masks all False, values 0
    far = (b.agent == 3).nonzero()[0, 0]
    assert not b.lane_mask[far].any() and (b.lanes[far] == 0).all()
    assert not b.neigh_mask[far].any()
    # lanes: successors point to slots whose first point continues the predecessor's last one
    lm = b.lane_mask[row]
    assert lm.sum() >= 4
    succ = b.lane_succ[row]
    linked = (succ[:, 0] >= 0).nonzero()[:, 0]
    assert len(linked) > 0
    for l in linked.tolist():
        s = int(succ[l, 0])
        assert lm[s]
        assert torch.allclose(b.lanes[row, l, -1, :2], b.lanes[row, s, 0, :2], atol=1e-3)
    d = torch.linalg.vector_norm(b.lanes[row, lm, :, :2], dim=-1).min(-1).values
    assert (torch.diff(d) >= -2.6).all()  # nearest first (within the documented ~2.5 m)


def test_neighbour_radius_and_cap(tmp_path, fake_source):
    split = get_or_build(fake_source, tmp_path).split("train")
    b = SampleDataset(split, SampleParams(max_neighbors=1, neighbor_radius=2.0)).__getitems__(np.arange(split.num_samples))
    assert not b.neigh_mask.any()  # the only neighbour is 3.5 m away
    b0 = SampleDataset(split, SampleParams(max_neighbors=0, max_lanes=0)).__getitems__(np.arange(4))
    assert b0.neigh_hist.shape[1] == 0 and b0.lanes.shape[1] == 0


def test_changing_the_future_changes_no_input(tmp_path):
    """Every input of a sample at t is a function of frames <= t only."""
    t_star = 25
    base = make_recording()
    changed = make_recording()
    g = np.random.default_rng(0)
    present = np.isfinite(changed.xy[t_star + 1 :]).all(-1)
    noise = g.normal(0, 5.0, changed.xy[t_star + 1 :].shape).astype(np.float32)
    changed.xy[t_star + 1 :] += np.where(present[..., None], noise, 0)
    changed.heading[t_star + 1 :] += np.where(present, g.normal(0, 0.5, present.shape), 0).astype(np.float32)
    changed.speed[t_star + 1 :] = np.where(present, 3.0, np.nan)
    s_a = get_or_build(FakeSource({"train": [base]}, tag="a"), tmp_path / "a").split("train")
    s_b = get_or_build(FakeSource({"train": [changed]}, tag="b"), tmp_path / "b").split("train")
    samples = np.asarray(s_a["samples"])
    assert (samples == np.asarray(s_b["samples"])).all()
    ids = np.nonzero(samples[:, 2] <= t_star)[0]
    ba = SampleDataset(s_a).__getitems__(ids)
    bb = SampleDataset(s_b).__getitems__(ids)
    for name, va in ba.tensors():
        if name in ("fut", "lane_change"):  # the ground truth (lane_change: a label for evaluation slices)
            continue
        assert torch.equal(va, getattr(bb, name)), name
    at = torch.from_numpy(samples[ids, 2] == t_star)
    assert not torch.allclose(ba.fut[at], bb.fut[at])  # the future itself did change


class _SlowCountingSource:
    """FakeSource whose build takes a second and leaves a file per build (counted across processes)."""

    def __init__(self, marks):
        from tests.conftest import FakeSource

        from pathlib import Path

        self.inner, self.marks, self.name = FakeSource(), Path(marks), "fake"

    def describe(self):
        return self.inner.describe()

    def build(self):
        import os
        import time

        (self.marks / f"build-{os.getpid()}").touch()
        time.sleep(1.0)  # the other process asks for the store meanwhile
        return self.inner.build()


def _build_when_released(root, marks, barrier, out):
    from mpf_train.data.store import get_or_build

    barrier.wait()
    store = get_or_build(_SlowCountingSource(marks), root)
    out.put((str(store.path), int(store.split("train").num_samples)))


def test_two_processes_asking_for_one_new_store_at_once_build_it_once(tmp_path):
    """Two processes released together ask for a store that does not exist: one builds it under
    the lock, the other waits and opens the same complete store (not a second build, no partial
    read, no leftover temporary folder)."""
    import multiprocessing as mp

    from mpf_train.data.store import Store

    ctx = mp.get_context("spawn")  # fresh interpreters: no thread pools inherited from this one
    marks = tmp_path / "marks"
    marks.mkdir()
    barrier, out = ctx.Barrier(2), ctx.Queue()
    procs = [ctx.Process(target=_build_when_released, args=(str(tmp_path / "store"), str(marks), barrier, out)) for _ in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(timeout=180)
        assert p.exitcode == 0, "a process failed (its traceback is above)"
    results = [out.get(timeout=5) for _ in procs]
    assert len(list(marks.iterdir())) == 1  # built once
    assert results[0] == results[1] and results[0][1] > 0
    assert Store.open(results[0][0], verify=True).split("train").num_samples == results[0][1]
    assert not [p for p in (tmp_path / "store").iterdir() if ".tmp-" in p.name]
