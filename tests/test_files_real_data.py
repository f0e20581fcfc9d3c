"""data=files on data shaped like real recordings: epoch / jittered timestamps, no future in
any input, stray lanes and timestamps, units per recording, layout errors, and group-bys that
scale with the rows (not recordings x rows)."""
from __future__ import annotations

import math
import time

import numpy as np
import pytest

import pyarrow as pa  # a dependency of the project: no skip
import pyarrow.parquet as pq  # noqa: E402

from mpf_train.data.files_source import FilesSource, write_files  # noqa: E402
from mpf_train.data.raw import DataError  # noqa: E402


def make_data(n_rec=2, n_agents=2, n_frames=41, dt=0.1, t_origin=100.0, x0=0.0, y0=0.0, speed=10.0,
              with_speed=True, split=None, seed=0):
    """``n_rec`` recordings on map "town" (two lanes along +x at y0 and y0 + 4); agent j drives
    at ``speed`` m/s in lane j % 2, starting 5 m apart. Returns (tracks, lanes) column dicts."""
    cols = ("recording", "map", "agent", "t", "x", "y", "heading") + (("speed",) if with_speed else ()) + (("split",) if split else ())
    tracks = {c: [] for c in cols}
    for r in range(n_rec):
        for a in range(n_agents):
            for i in range(n_frames):
                row = {"recording": f"r{r}", "map": "town", "agent": f"a{a}", "t": t_origin + i * dt,
                       "x": x0 + 5.0 * a + speed * i * dt, "y": y0 + 4.0 * (a % 2), "heading": 0.0,
                       "speed": speed, "split": split}
                for c in cols:
                    tracks[c].append(row[c])
    lanes = {
        "map": ["town", "town"], "lane": ["l0", "l1"],
        "x": [[x0 - 100.0, x0 + 1000.0]] * 2, "y": [[y0, y0], [y0 + 4.0, y0 + 4.0]],
        "speed_limit": [13.9, 13.9], "successors": [[], []],
    }
    return tracks, lanes


def build(tmp_path, tracks, lanes, **kw):
    write_files(tmp_path, tracks, lanes)
    return FilesSource(path=tmp_path, **kw).build()


# ----------------------------------------------------------------------------- 1. time step
def test_epoch_seconds_at_10hz(tmp_path):
    """Seconds since 1970 at 10 Hz: float64 differences are 0.0999999.. / 0.1000001.., which
    must snap to exactly 0.1 s (the old smallest-difference rule made dt=0.5 'not a multiple')."""
    tracks, lanes = make_data(t_origin=1.7e9 + 0.05)
    diffs = np.diff(np.asarray(tracks["t"][:41]))
    assert np.abs(diffs - 0.1).max() > 1e-8  # the data really has rounding noise
    out = build(tmp_path, tracks, lanes, dt=0.5, default_split="train")
    rec = out["train"].recordings[0]
    assert rec.num_frames == 9 and rec.t0 == pytest.approx(1.7e9 + 0.05, abs=1e-6)
    k = np.arange(9) * 5
    np.testing.assert_allclose(rec.xy[:, 0, 0], 1.0 * k, atol=1e-4)  # agent a0: x = 10 m/s * t
    assert np.isfinite(rec.xy).all()


def test_jittered_timestamps(tmp_path):
    """Sensor timestamps with +-10 ms jitter at 10 Hz: each row lands on its true frame."""
    rng = np.random.default_rng(0)
    tracks, lanes = make_data(n_rec=3, n_agents=3, t_origin=1.7e9)
    true_frame = np.tile(np.arange(41), 9)
    tracks["t"] = list(np.asarray(tracks["t"]) + rng.uniform(-0.01, 0.01, len(tracks["t"])))
    out = build(tmp_path, tracks, lanes, dt=0.1, default_split="train")
    for r, rec in enumerate(out["train"].recordings):
        assert rec.num_frames == 41 and rec.dt == 0.1
        for a in range(3):
            sel = slice((r * 3 + a) * 41, (r * 3 + a + 1) * 41)
            # positions were generated from the true frame: each must sit on that frame
            np.testing.assert_allclose(rec.xy[true_frame[sel], a, 0], np.asarray(tracks["x"][sel]), atol=1e-3)
    src = FilesSource(path=tmp_path)
    from mpf_train.data.validate_files import read_table, validate_tracks

    cols = validate_tracks(read_table(tmp_path / "tracks.parquet", "tracks"), tmp_path / "tracks.parquet")
    assert cols.dt == 0.1 and src is not None


def test_near_duplicate_is_named_a_duplicate(tmp_path):
    """Two rows of one agent 20 ms apart (one frame) are duplicates, not an 'irregular step'."""
    tracks, lanes = make_data()
    for c in tracks:
        tracks[c].insert(6, tracks[c][5])
    tracks["t"][6] += 0.02
    write_files(tmp_path, tracks, lanes)
    with pytest.raises(DataError, match=r"duplicated row\(s\): two rows of one agent on the same 0.1 s frame; first: "
                                         r"recording='r0' agent='a0' t=100.5 and t=100.52"):
        FilesSource(path=tmp_path).build()


def test_step_when_most_tracks_skip_frames(tmp_path):
    """Most agents seen every other frame (median step 0.2 s), one every frame: the step is 0.1 s."""
    tracks, lanes = make_data(n_rec=1, n_agents=4)
    keep = [i for i, (a, t) in enumerate(zip(tracks["agent"], tracks["t"])) if a == "a0" or round((t - 100.0) / 0.1) % 2 == int(a[1]) % 2]
    tracks = {c: [v[i] for i in keep] for c, v in tracks.items()}
    assert np.median(np.diff(np.asarray([t for a, t in zip(tracks["agent"], tracks["t"]) if a == "a1"]))) == pytest.approx(0.2)
    rec = build(tmp_path, tracks, lanes, dt=0.1, default_split="train")["train"].recordings[0]
    assert rec.num_frames == 41 and int(np.isfinite(rec.xy[..., 0]).sum()) == len(keep)


def test_off_grid_beyond_tolerance_is_irregular(tmp_path):
    tracks, lanes = make_data()
    tracks["t"][7] += 0.04  # 0.4 dt: more than the dt / 4 jitter allowed
    write_files(tmp_path, tracks, lanes)
    with pytest.raises(DataError, match=r"irregular time step: t=100.74.* \(row 7, recording 'r0'\)"):
        FilesSource(path=tmp_path).build()


# ----------------------------------------------------------------------------- 2. no future
def _leak_tables():
    """One recording at the store's dt (no subsampling), no speed column (speeds are derived):
    a0 drives all along, a1 appears at frame 20 next to it (its first frame is a neighbour's
    first frame at t = 20), a2 from frame 5 with a curved path."""
    tracks = {c: [] for c in ("recording", "map", "agent", "t", "x", "y", "heading")}

    def add(agent, i, x, y, h):
        for c, v in zip(tracks, ("r0", "town", agent, 10.0 + 0.1 * i, x, y, h)):
            tracks[c].append(v)

    for i in range(60):
        add("a0", i, 1.0 * i, 0.0, 0.0)
    for i in range(20, 60):
        add("a1", i, 3.0 + 0.8 * (i - 20), 4.0, 0.0)
    for i in range(5, 60):
        s = 0.1 * (i - 5)
        add("a2", i, -5.0 + 7.0 * s, 0.5 * s * s, math.atan2(1.0 * s, 7.0))
    _, lanes = make_data()
    return tracks, lanes


@pytest.mark.parametrize("cut", [20, 33])
def test_no_future_in_any_input_source_level(tmp_path, cut):
    """Change every row after time t (positions, headings): no input of any sample at or before
    t may change. Runs the whole files source -> store -> sample path (a forward-difference
    speed at a track's first row made a1's first-frame velocity depend on t + 0.1 s)."""
    from mpf_train.data.samples import SampleAssembler, SampleParams
    from mpf_train.data.store import StoreParams, get_or_build

    tracks, lanes = _leak_tables()
    t_cut = 10.0 + 0.1 * cut
    changed = {k: list(v) for k, v in tracks.items()}
    rng = np.random.default_rng(cut)
    after = np.asarray(tracks["t"]) > t_cut + 1e-6
    for c, scale in (("x", 0.1), ("y", 0.1), ("heading", 0.05)):
        v = np.asarray(changed[c])
        v[after] += rng.normal(0, scale, after.sum())
        changed[c] = list(v)
    params = StoreParams(history_steps=4, horizon=8, min_history_steps=1)
    batches = []
    for name, tab in (("orig", tracks), ("changed", changed)):
        write_files(tmp_path / name, tab, lanes)
        store = get_or_build(FilesSource(path=tmp_path / name, dt=0.1, default_split="train"), tmp_path / f"store_{name}", params)
        split = store.split("train")
        smp = np.asarray(split["samples"])
        ids = np.flatnonzero(smp[:, 2] <= cut)
        batches.append((smp[ids], SampleAssembler(split, SampleParams(max_neighbors=4)).assemble(ids)))
    (s0, b0), (s1, b1) = batches
    np.testing.assert_array_equal(s0, s1)
    assert len(s0) > 20 and bool(b0.neigh_mask.any())
    # the test can see a leak: a1's first frame is a neighbour of a0's sample at t = 20
    a1_first = (s0[:, 2] == 20) & (s0[:, 1] == 0)
    assert cut < 20 or a1_first.any()
    for field in ("hist", "hist_mask", "neigh_hist", "neigh_hist_mask", "neigh_mask", "neigh_extent", "neigh_type",
                  "lanes", "lane_mask", "lane_speed_limit", "lane_width", "lane_succ", "agent_extent", "agent_type", "origin"):
        np.testing.assert_array_equal(getattr(b0, field).numpy(), getattr(b1, field).numpy(), err_msg=field)
    assert not np.array_equal(b0.fut.numpy(), b1.fut.numpy())  # the future itself did change


# ----------------------------------------------------------------------------- 4. outliers
def test_one_lane_in_degrees_in_a_metric_map(tmp_path):
    tracks, lanes = make_data(x0=500_000.0, y0=5_400_000.0)
    for c, v in (("map", "town"), ("lane", "deg"), ("x", [8.40, 8.41]), ("y", [49.0, 49.0]), ("speed_limit", 13.9), ("successors", [])):
        lanes[c].append(v)
    write_files(tmp_path, tracks, lanes)
    with pytest.raises(DataError, match=r"map 'town': 1 lane\(s\) 'deg' \(row 2\) lie 499\.9 km \(along x\) from the other 2 lane"):
        FilesSource(path=tmp_path).build()
    FilesSource(path=tmp_path, max_lane_gap=1e7).build()  # documented knob: a larger gap is accepted


def test_stray_timestamp(tmp_path):
    tracks, lanes = make_data()
    tracks["t"][-1] += 86400.0  # one row a day later
    write_files(tmp_path, tracks, lanes)
    with pytest.raises(DataError, match=r"recording 'r1' has no row for 8640\d s, .*\(row 163\), which splits it into 81 row\(s\) before and 1 after"):
        FilesSource(path=tmp_path).build()


def test_sparse_recording_dense_factor(tmp_path):
    """50 agents of 2 rows each, one after the other: 100 frames x 50 agents = 50 x the rows."""
    tracks, lanes = make_data(n_rec=0)
    for a in range(50):
        for i in (2 * a, 2 * a + 1):
            for c, v in zip(tracks, ("r0", "town", f"a{a}", 0.1 * i, 1.0 * i, 0.0, 0.0, 10.0)):
                tracks[c].append(v)
    write_files(tmp_path, tracks, lanes)
    with pytest.raises(DataError, match=r"recording 'r0' spans 100 frames .* for 50 agents but has only 100 rows"):
        FilesSource(path=tmp_path, max_dense_factor=10).build()
    (rec,) = FilesSource(path=tmp_path, dt=0.1, default_split="train").build()["train"].recordings
    from mpf_train.data.raw import SparseRecording

    # handed over as one row per agent-step (memory linear in the rows), same content
    assert isinstance(rec, SparseRecording) and rec.num_agents == 50 and len(rec.frame) == 100 and rec.num_frames == 100
    rec.validate()
    dense = rec.dense()
    for a in (0, 7, 49):
        j = rec.agent_ids.index(f"a{a}")
        np.testing.assert_array_equal(np.flatnonzero(np.isfinite(dense.xy[:, j, 0])), [2 * a, 2 * a + 1])
        np.testing.assert_allclose(dense.xy[[2 * a, 2 * a + 1], j, 0], [2.0 * a, 2.0 * a + 1])


# ----------------------------------------------------------------------------- 5. units per recording
def test_speed_units_checked_per_recording(tmp_path):
    tracks, lanes = make_data(n_rec=10, n_agents=1)
    rec = np.asarray(tracks["recording"])
    sp = np.asarray(tracks["speed"])
    sp[(rec == "r3") | (rec == "r7")] *= 3.6  # two recordings of ten in km/h: the file's median is fine
    tracks["speed"] = list(sp)
    write_files(tmp_path, tracks, lanes)
    with pytest.raises(DataError, match=r"column 'speed' is not the speed implied .* in 2 of 10 recording\(s\), first 'r3' "
                                         r"\(3.60 x \(km/h\? divide by 3.6\)\), 'r7' .*accepted: m/s only"):
        FilesSource(path=tmp_path).build()


def test_heading_convention_checked_per_recording(tmp_path):
    tracks, lanes = make_data(n_rec=10, n_agents=1)
    h = np.asarray(tracks["heading"])
    h[np.asarray(tracks["recording"]) == "r4"] = math.pi / 2  # compass angle of +x motion
    tracks["heading"] = list(h)
    write_files(tmp_path, tracks, lanes)
    with pytest.raises(DataError, match=r"disagrees with the direction of motion .* in 1 of 10 recording\(s\), first 'r4' \(90 deg\)"):
        FilesSource(path=tmp_path).build()


def test_speed_limits_in_kmh_below_the_per_lane_bound(tmp_path):
    tracks, lanes = make_data()
    lanes["speed_limit"] = [50.0, 50.0]  # km/h, but under the 70 m/s per-lane bound
    write_files(tmp_path, tracks, lanes)
    with pytest.raises(DataError, match=r"map 'town' has a median speed_limit of 50.*looks like km/h or mph; accepted: m/s only"):
        FilesSource(path=tmp_path).build()


# ----------------------------------------------------------------------------- 6. clear errors
def test_agent_type_changes(tmp_path):
    tracks, lanes = make_data()
    tracks["agent_type"] = ["vehicle"] * len(tracks["t"])
    tracks["agent_type"][44] = "bicycle"  # r0 / a1, its 4th row
    write_files(tmp_path, tracks, lanes)
    with pytest.raises(DataError, match=r"agent 'a1' of recording 'r0' changes 'agent_type' from 'vehicle' \(row 43\) to 'bicycle' \(row 44\)"):
        FilesSource(path=tmp_path).build()


def test_unknown_split_names(tmp_path):
    tracks, lanes = make_data(split="valid")
    write_files(tmp_path / "flat", tracks, lanes)
    with pytest.raises(DataError, match=r"column 'split': split name\(s\) \['valid'\] are not among the splits \['train', 'val', 'test'\]"):
        FilesSource(path=tmp_path / "flat").build()
    assert sorted(FilesSource(path=tmp_path / "flat", allowed_splits=["train", "valid"]).build()) == ["valid"]
    del tracks["split"]
    write_files(tmp_path / "folders" / "Train", tracks, lanes)
    with pytest.raises(DataError, match=r"split name\(s\) \['Train'\]"):
        FilesSource(path=tmp_path / "folders").build()
    with pytest.raises(DataError, match=r"split_fractions: split name\(s\) \['validation'\]"):
        FilesSource(path=tmp_path / "flat", split_fractions={"train": 0.5, "validation": 0.5})


def test_top_level_tracks_hiding_split_folders(tmp_path):
    tracks, lanes = make_data()
    write_files(tmp_path, tracks, lanes)
    write_files(tmp_path / "val", tracks, lanes)
    with pytest.raises(DataError, match=r"both a top-level tracks.parquet and split folders .*\['val'\]"):
        FilesSource(path=tmp_path).build()


def test_same_recording_in_two_split_folders(tmp_path):
    tracks, lanes = make_data()
    write_files(tmp_path / "train", tracks, lanes)
    write_files(tmp_path / "val", tracks, lanes)
    with pytest.raises(DataError, match=r"recording 'r0' is in two split folders, .*train/tracks.parquet and .*val/tracks.parquet"):
        FilesSource(path=tmp_path).build()


def test_lanes_as_fixed_size_lists(tmp_path):
    tracks, lanes = make_data()
    write_files(tmp_path, tracks, lanes)
    ref = FilesSource(path=tmp_path, default_split="train").build()["train"].maps["town"]
    fixed = pa.list_(pa.float64(), 2)
    pq.write_table(pa.table({"map": lanes["map"], "lane": lanes["lane"], "x": pa.array(lanes["x"], type=fixed),
                             "y": pa.array(lanes["y"], type=fixed), "speed_limit": lanes["speed_limit"]}), tmp_path / "lanes.parquet")
    got = FilesSource(path=tmp_path, default_split="train").build()["train"].maps["town"]
    assert got.ids == ref.ids
    for a, b in zip(got.polylines, ref.polylines):
        np.testing.assert_array_equal(a, b)


# ----------------------------------------------------------------------------- 7. scale
def _coverage_reference(points, polylines, radius):
    """The definition, by brute force: a point is covered when its radius-cell is within one
    cell (Chebyshev) of the cell of a lane point densified to <= radius / 2 spacing."""
    dense = []
    for p in polylines:
        for a, b in zip(p[:-1], p[1:]):
            k = max(1, int(np.ceil(np.linalg.norm(b - a) / (radius / 2))))
            dense += [a + (b - a) * j / k for j in range(k)]
        dense.append(p[-1])
    cells = np.floor(np.asarray(dense) / radius)
    q = np.floor(points / radius)
    return np.array([bool((np.abs(cells - c).max(-1) <= 1).any()) for c in q])


def test_lane_coverage_matches_reference_and_is_cached():
    from mpf_train.data import validate_files as vf
    from mpf_train.data.raw import RawLanes

    rng = np.random.default_rng(3)
    polys = [np.cumsum(rng.normal(0, 30, (6, 2)), 0) for _ in range(5)]
    lanes = RawLanes(ids=[str(i) for i in range(5)], polylines=polys, speed_limit=np.ones(5, np.float32),
                     width=np.ones(5, np.float32), successors=[[]] * 5)
    pts = rng.uniform(-150, 150, (400, 2))
    pts[::50] = np.nan
    ref = _coverage_reference(pts[np.isfinite(pts).all(-1)], polys, 20.0)
    assert 0.05 < ref.mean() < 0.95
    assert vf.lane_coverage(pts, lanes, 20.0) == pytest.approx(ref.mean())
    groups = np.arange(400) % 7
    fr = vf.lane_coverage_by_group(pts, groups, 8, lanes, 20.0)
    for g in range(7):
        assert fr[g] == pytest.approx(vf.lane_coverage(pts[groups == g], lanes, 20.0))
    assert fr[7] == 1.0
    key = id(lanes)
    cached = vf._OCCUPANCY[key][3]
    vf.lane_coverage(pts, lanes, 20.0)
    assert vf._OCCUPANCY[key][3] is cached  # built once per map and radius


def test_group_median_matches_numpy():
    from mpf_train.data.validate_files import group_median

    rng = np.random.default_rng(1)
    g = rng.integers(0, 30, 1000)
    v = rng.normal(size=1000)
    got = group_median(v, g, 32)
    for k in range(32):
        want = np.median(v[g == k]) if (g == k).any() else np.nan
        np.testing.assert_equal(got[k], want)
    pos = np.exp(3 * v)  # non-negative values take the single-key path
    got = group_median(pos, g, 32)
    for k in range(30):
        assert got[k] == pytest.approx(np.median(pos[g == k]), rel=1e-9)


def test_validation_cost_does_not_grow_with_recordings(tmp_path):
    """Same rows, 500x more recordings: validating the tracks must not slow down in proportion
    (per-recording masks over all rows made it recordings x rows)."""
    from mpf_train.data.validate_files import read_table, validate_tracks

    times = []
    for n_rec, n_frames in ((32, 1000), (16000, 2)):
        tracks, lanes = make_data(n_rec=n_rec, n_agents=4, n_frames=n_frames)
        write_files(tmp_path / str(n_rec), tracks, lanes)
        table = read_table(tmp_path / str(n_rec) / "tracks.parquet", "tracks")
        best = np.inf
        for _ in range(3):
            t0 = time.perf_counter()
            cols = validate_tracks(table, tmp_path / "t")
            best = min(best, time.perf_counter() - t0)
        assert cols.dt == pytest.approx(0.1)
        times.append(best)
    assert times[1] < 2 * times[0] + 0.02, times


def test_lane_cells_built_once_per_map():
    """The coverage check of each recording reuses its map's cells (it rebuilt the whole map's
    occupancy per recording): repeated calls cost a small fraction of the first."""
    from mpf_train.data.raw import RawLanes
    from mpf_train.data.validate_files import lane_coverage

    rng = np.random.default_rng(5)
    polys = [np.cumsum(rng.normal(0, 20, (12, 2)), 0) + rng.uniform(-2000, 2000, 2) for _ in range(600)]
    lanes = RawLanes(ids=[str(i) for i in range(600)], polylines=polys, speed_limit=np.ones(600, np.float32),
                     width=np.ones(600, np.float32), successors=[[]] * 600)
    pts = polys[0][:5]
    t0 = time.perf_counter()
    assert lane_coverage(pts, lanes, 20.0) == 1.0
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(20):
        lane_coverage(pts, lanes, 20.0)
    again = (time.perf_counter() - t0) / 20
    assert again < first / 5, (first, again)


def test_utm_positions_keep_float64_precision(tmp_path):
    """UTM-sized coordinates reach the store as float64 (float32 spacing there is 0.5 m)."""
    tracks, lanes = make_data(x0=500_000.37, y0=5_400_000.71)
    rec = build(tmp_path, tracks, lanes, dt=0.1, default_split="train")["train"].recordings[0]
    assert rec.xy.dtype == np.float64
    np.testing.assert_allclose(rec.xy[:, 0, 0], np.asarray(tracks["x"][:41]), rtol=0, atol=1e-6)
    np.testing.assert_allclose(rec.xy[:, 1, 1], 5_400_004.71, rtol=0, atol=1e-6)
