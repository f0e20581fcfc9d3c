"""data=av2: Argoverse 2 motion-forecasting scenarios written here in AV2's schema (the
Parquet columns and dtypes, the map JSON's keys) and read by Av2Source: resampling, values,
types, targets, lanes, the store and a DataModule composed by Hydra, and bad input."""
from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest

import pyarrow as pa
import pyarrow.parquet as pq

from models.batch import BICYCLE, MOTORCYCLE, OTHER, PEDESTRIAN, VEHICLE
from mpf_train.data.av2_source import Av2Source, read_map, read_scenario, scenario_files
from mpf_train.data.raw import DataError

START_NS = 315986559459579000.0
# AV2's scenario table: every column and its Arrow type, as AV2's own files have them
SCHEMA = pa.schema([
    ("observed", pa.bool_()), ("track_id", pa.string()), ("object_type", pa.string()), ("object_category", pa.int64()),
    ("timestep", pa.int64()), ("position_x", pa.float64()), ("position_y", pa.float64()), ("heading", pa.float64()),
    ("velocity_x", pa.float64()), ("velocity_y", pa.float64()), ("scenario_id", pa.string()),
    ("start_timestamp", pa.float64()), ("end_timestamp", pa.float64()), ("num_timestamps", pa.int64()),
    ("focal_track_id", pa.string()), ("city", pa.string()), ("map_id", pa.uint64()), ("slice_id", pa.string()),
])  # fmt: skip


def _track(tid, otype, category, steps, x, y, heading, vx, vy):
    """Rows of one track at ``steps``; ``x, y, heading, vx, vy`` are functions of the timestep."""
    return [dict(observed=bool(s < 50), track_id=tid, object_type=otype, object_category=category, timestep=int(s),
                 position_x=float(x(s)), position_y=float(y(s)), heading=float(heading(s)), velocity_x=float(vx(s)),
                 velocity_y=float(vy(s))) for s in steps]


def scenario_a_tracks():
    """Scenario "sa": the focal car f1 east along y = 0.5 at 10 m/s (x = 100 + s m at timestep s,
    heading 0.01 s rad, velocity (3, 4) m/s: speed 5, not the positions' 10 m/s), the ego "AV", a pedestrian n1 at
    timesteps 20..79, a scored bus n2, a cyclist n3 at timesteps 0..3 only (no row on the 0.5 s
    grid) and a riderless bicycle n4 (static)."""
    every = range(110)
    return (_track("f1", "vehicle", 3, every, lambda s: 100 + s, lambda s: 0.5, lambda s: 0.01 * s, lambda s: 3.0, lambda s: 4.0)
            + _track("AV", "vehicle", 1, every, lambda s: 80 + 0.9 * s, lambda s: -3.5, lambda s: 0.0, lambda s: 9.0, lambda s: 0.0)
            + _track("n1", "pedestrian", 1, range(20, 80), lambda s: 120 + 0.1 * s, lambda s: 5.0, lambda s: math.pi / 2,
                     lambda s: 0.0, lambda s: 1.0)
            + _track("n2", "bus", 2, every, lambda s: 50 + 0.8 * s, lambda s: -3.5, lambda s: 0.0, lambda s: 8.0, lambda s: 0.0)
            + _track("n3", "cyclist", 0, range(4), lambda s: 90.0, lambda s: 4.0, lambda s: 0.0, lambda s: 4.0, lambda s: 0.0)
            + _track("n4", "riderless_bicycle", 0, every, lambda s: 130.0, lambda s: 6.0, lambda s: 3.0, lambda s: 0.0,
                     lambda s: 0.0))


def scenario_b_tracks():
    """Scenario "sb": the focal motorcyclist 7 heading west along y = -3.5, and a cyclist 8."""
    every = range(110)
    return (_track("7", "motorcyclist", 3, every, lambda s: 280 - 1.2 * s, lambda s: -3.5, lambda s: math.pi, lambda s: -12.0,
                   lambda s: 0.0)
            + _track("8", "cyclist", 1, every, lambda s: 200 - 0.5 * s, lambda s: -3.0, lambda s: math.pi, lambda s: -5.0,
                     lambda s: 0.0))


def _pts(*xy):
    return [{"x": float(x), "y": float(y), "z": 12.5} for x, y in xy]


def _lane(lid, centre, left, right, successors=(), left_nb=None, right_nb=None, lane_type="VEHICLE"):
    seg = {"id": lid, "is_intersection": False, "lane_type": lane_type, "left_lane_boundary": _pts(*left),
           "left_lane_mark_type": "DASHED_WHITE", "right_lane_boundary": _pts(*right), "right_lane_mark_type": "SOLID_WHITE",
           "left_neighbor_id": left_nb, "right_neighbor_id": right_nb, "predecessors": [], "successors": list(successors)}
    if centre is not None:
        seg["centerline"] = _pts(*centre)
    return seg


def map_json():
    """Eastbound 1001 (y = 0, x 0..150, 3.5 m wide) continuing into 1002 (x 150..300); 1003
    (y = -3.5, 3.25 m wide) its right neighbour; a bike lane 1004 without a centerline
    (boundaries y = 6 and y = 4, 3 and 2 points); a bus lane 1005 with coincident boundaries
    (no width) whose successors are a degenerate lane 1006 (dropped) and 9999 (not in the map)."""
    lanes = [
        _lane(1002, [(150, 0), (300, 0)], [(150, 1.75), (300, 1.75)], [(150, -1.75), (300, -1.75)]),
        _lane(1001, [(0, 0), (75, 0), (150, 0)], [(0, 1.75), (150, 1.75)], [(0, -1.75), (150, -1.75)], successors=[1002],
              right_nb=1003),
        _lane(1003, [(0, -3.5), (300, -3.5)], [(0, -1.75), (300, -1.75)], [(0, -5.0), (300, -5.0)], left_nb=1001),
        _lane(1004, None, [(0, 6), (300, 6)], [(0, 4), (100, 4), (300, 4)], lane_type="BIKE"),
        _lane(1005, [(300, -3.5), (0, -3.5)], [(300, -3.5), (0, -3.5)], [(300, -3.5), (0, -3.5)], successors=[1006, 9999],
              lane_type="BUS"),
        _lane(1006, [(5, 5), (5, 5)], [(5, 6), (5, 6)], [(5, 4), (5, 4)]),
    ]
    return {"drivable_areas": {}, "lane_segments": {str(s["id"]): s for s in lanes}, "pedestrian_crossings": {}}


def write_scenario(root, folder, sid, rows, focal, num_timestamps=110, columns=None):
    """Scenario ``sid`` in AV2's layout under ``root/folder``: its Parquet table (AV2's columns
    and types, minus any not in ``columns``) and its map JSON."""
    d = root / folder / sid
    d.mkdir(parents=True, exist_ok=True)
    meta = dict(scenario_id=sid, start_timestamp=START_NS, end_timestamp=START_NS + (num_timestamps - 1) * 1e8,
                num_timestamps=num_timestamps, focal_track_id=focal, city="austin", map_id=74806, slice_id="x")
    table = pa.Table.from_pylist([{**r, **meta} for r in rows], schema=SCHEMA)
    if columns is not None:
        table = table.select([c for c in table.column_names if c in columns])
    tracks, lanes = scenario_files(d)
    pq.write_table(table, tracks)
    lanes.write_text(json.dumps(map_json()))
    return d


@pytest.fixture
def av2_dir(tmp_path):
    """AV2's layout: train/ with scenarios sa and sb, val/ with sc (a copy of sa's tracks)."""
    root = tmp_path / "av2"
    write_scenario(root, "train", "sa", scenario_a_tracks(), "f1")
    write_scenario(root, "train", "sb", scenario_b_tracks(), "7")
    write_scenario(root, "val", "sc", scenario_a_tracks(), "f1")
    return root


def test_resampling_values_types_and_targets(av2_dir):
    """dt 0.5 s: the timesteps 4, 9, ..., 109 (the grid through timestep 49) are frames 0..21;
    values at known timesteps; speeds are |velocity|; AV2 types map onto the project's; the
    focal track is the only target; the cyclist without a row on the grid is left out."""
    rec = read_scenario(av2_dir / "train" / "sa" / "scenario_sa.parquet", 5, 49, "focal", Av2Source(av2_dir).extents)
    assert rec.name == rec.map_name == "sa" and rec.dt == 0.5 and rec.num_frames == 22
    assert rec.t0 == pytest.approx(START_NS / 1e9 + 0.4)
    assert rec.agent_ids == ["AV", "f1", "n1", "n2", "n4"]
    assert rec.agent_type.tolist() == [VEHICLE, VEHICLE, PEDESTRIAN, VEHICLE, OTHER]
    assert rec.target.tolist() == [False, True, False, False, False]
    np.testing.assert_allclose(rec.extent[[1, 2, 3]], [[4.5, 1.9], [0.6, 0.6], [12.0, 2.5]])
    d = rec.dense()
    assert d.xy[0, 1].tolist() == [104.0, 0.5] and d.xy[9, 1].tolist() == [149.0, 0.5] and d.xy[21, 1].tolist() == [209.0, 0.5]
    np.testing.assert_allclose(d.heading[[0, 9, 21], 1], [0.04, 0.49, 1.09], atol=1e-6)
    np.testing.assert_allclose(d.speed[:, 1], 5.0, atol=1e-6)  # |(3, 4)|: AV2's velocity, not position differences
    np.testing.assert_allclose(d.speed[:, 2][np.isfinite(d.speed[:, 2])], 1.0)
    # the pedestrian: timesteps 20..79 -> on the grid 24..79 -> frames 4..15
    assert np.flatnonzero(np.isfinite(d.xy[:, 2, 0])).tolist() == list(range(4, 16))
    assert d.xy[4, 2].tolist() == pytest.approx([122.4, 5.0])
    np.testing.assert_allclose(d.heading[:, 4][0], 3.0, atol=1e-6)  # within (-pi, pi]: kept
    assert rec.counts == {"agents_default_extent": 5, "agents_neighbour_only": 4, "agents_without_rows_on_dt_grid": 1,
                          "track_steps_speed_unknown": 0}
    rb = read_scenario(av2_dir / "train" / "sb" / "scenario_sb.parquet", 5, 49, "focal", Av2Source(av2_dir).extents)
    assert rb.agent_ids == ["7", "8"] and rb.agent_type.tolist() == [MOTORCYCLE, BICYCLE]
    np.testing.assert_allclose(rb.dense().heading[:, 0], math.pi, atol=1e-6)
    scored = read_scenario(av2_dir / "train" / "sa" / "scenario_sa.parquet", 5, 49, "scored", Av2Source(av2_dir).extents)
    assert scored.target.tolist() == [False, True, False, True, False]  # + the scored bus


@pytest.mark.parametrize("dt,first,frames", [(0.1, 0, 110), (1.0, 9, 11), (0.3, 1, 37)])
def test_other_time_steps_keep_timestep_49_on_the_grid(av2_dir, dt, first, frames):
    src = Av2Source(av2_dir, dt=dt, folders={"train": "train"}, holdout=None)
    rec, _ = src.read("train", "sa")
    d = rec.dense()
    assert rec.num_frames == frames and d.xy[0, 1, 0] == 100.0 + first
    k = round(dt / 0.1)
    assert d.xy[(49 - first) // k, 1, 0] == 149.0  # timestep 49 is a frame
    assert rec.t0 == pytest.approx(START_NS / 1e9 + first * 0.1)


def test_lanes_successors_neighbours_and_fallbacks(av2_dir):
    lanes = read_map(av2_dir / "train" / "sa" / "log_map_archive_sa.json")
    assert lanes.ids == ["1001", "1002", "1003", "1004", "1005"]  # by id; 1006 is degenerate
    np.testing.assert_allclose(lanes.polylines[0], [[0, 0], [75, 0], [150, 0]])
    np.testing.assert_allclose(lanes.polylines[3], [[0, 5], [150, 5], [300, 5]])  # midpoints of the boundaries
    assert lanes.successors == [[1], [], [], [], []]
    assert lanes.neighbors.tolist() == [[-1, 2], [-1, -1], [0, -1], [-1, -1], [-1, -1]]
    np.testing.assert_allclose(lanes.width, [3.5, 3.5, 3.25, 2.0, 3.5], rtol=1e-6)  # 1005: no width, the default
    np.testing.assert_allclose(lanes.speed_limit, 13.89, rtol=1e-6)
    assert lanes.fallbacks == {"lanes_default_speed_limit": 5, "lanes_default_width": 1, "lanes_centerline_from_boundaries": 1,
                               "lanes_dropped_degenerate": 1, "lane_successors_outside_map": 2, "lane_neighbors_outside_map": 0}
    vehicle = read_map(av2_dir / "train" / "sa" / "log_map_archive_sa.json", lane_types=("VEHICLE",))
    assert vehicle.ids == ["1001", "1002", "1003"] and vehicle.neighbors.tolist() == [[-1, 2], [-1, -1], [0, -1]]


def test_splits_holdout_and_subsets(av2_dir):
    """Defaults: train and the held-out val share AV2's train scenarios (one each), test is
    AV2's val; max_scenarios keeps a seeded subset."""
    src = Av2Source(av2_dir)
    ids = src.split_ids()
    assert sorted(ids) == ["test", "train", "val"] and ids["test"] == [("val", "sc")]
    assert sorted(ids["train"] + ids["val"]) == [("train", "sa"), ("train", "sb")] and len(ids["val"]) == 1
    out = src.build()
    assert [r.name for r in out["test"].recordings] == ["sc"] and sorted(out["test"].maps) == ["sc"]
    assert {r.name for s in ("train", "val") for r in out[s].recordings} == {"sa", "sb"}
    one = Av2Source(av2_dir, folders={"train": "train"}, holdout=None, max_scenarios=1).split_ids()
    assert len(one["train"]) == 1 and one == Av2Source(av2_dir, folders={"train": "train"}, holdout=None, max_scenarios=1).split_ids()
    before = src.describe()
    assert Av2Source(av2_dir).describe() == before
    write_scenario(av2_dir, "val", "sc", scenario_a_tracks()[:-1], "f1")
    assert Av2Source(av2_dir).describe()["scenarios"]["test"] != before["scenarios"]["test"]  # a changed file: another store


def test_store_and_datamodule_through_hydra(av2_dir, tmp_path):
    """``data=av2 data.data_dir=...`` composes, builds the store and serves sample batches:
    only the focal tracks are predicted (13 samples each at 1 + 8 steps of 22 frames), the
    other agents are their neighbours."""
    from hydra.utils import instantiate

    from mpf_train.config_schema import validate_config
    from tests.test_experiments import _cfg

    cfg = _cfg(tmp_path, ["data=av2", f"data.data_dir={av2_dir}", "data.loader.batch_size=8"])
    validate_config(cfg)
    dm = instantiate(cfg.data)
    dm.prepare_data()
    assert sorted(dm.store.split_names) == ["test", "train", "val"]
    test = dm.split("test")
    s = np.asarray(test["samples"])
    assert s[:, 1].tolist() == [1] * 13 and s[:, 2].tolist() == list(range(1, 14))  # agent 1: f1
    assert test.stats["agents_neighbour_only"] == 4 and test.stats["lane_successors_outside_map"] == 2
    batch = next(iter(dm.test_dataloader()))
    assert batch.hist.shape[:2] == (13, 5) and batch.fut.shape[:2] == (13, 8)
    # at t = 9 (timestep 49) the focal car is at (149, 0.5); the AV at (124.1, -3.5), the bus at (89.2, -3.5)
    i = s[:, 2].tolist().index(9)
    assert batch.origin[i, :2].tolist() == pytest.approx([149.0 - test["maps"][0, 8], 0.5 - test["maps"][0, 9]], abs=1e-3)
    assert int(batch.neigh_mask[i].sum()) == 3  # AV, n1 and n4 within 30 m; the bus is 60 m behind
    focal = {"sa": (1, VEHICLE), "sb": (0, MOTORCYCLE)}  # agents sorted by track id: f1 of AV, f1, ...; 7 of 7, 8
    (name,) = dm.split("train").names["recordings"]
    train = next(iter(dm.train_dataloader()))
    assert train.hist.shape[0] == 8 and set(train.agent.tolist()) == {focal[name][0]}
    assert set(train.agent_type.tolist()) == {focal[name][1]}


@pytest.mark.parametrize("breakage,message", [
    ("no_dir", "is not a folder"),
    ("no_val", "av2/val is not a folder"),
    ("empty_val", "holds no scenario folders"),
    ("no_parquet", "scenario_sc.parquet not found"),
    ("no_map", "log_map_archive_sc.json not found"),
    ("not_parquet", "not a readable Parquet file"),
    ("not_json", "not a readable JSON file"),
    ("no_heading", r"missing column\(s\) \['heading'\]"),
    ("bad_type", r"object_type \['hovercraft'\] is not an Argoverse 2 type"),
    ("no_focal", "focal_track_id 'ghost'"),
    ("wrong_id", "holds scenario 'sa', not the one its name says"),
    ("twice", "a track has two rows at one timestep"),
    ("lane_key", r"lane segment 1001: missing key\(s\) \['successors'\]"),
])
def test_bad_input_is_a_clear_error(av2_dir, breakage, message):
    sc = av2_dir / "val" / "sc"
    tracks, lanes = scenario_files(sc)
    root = av2_dir
    if breakage == "no_dir":
        root = av2_dir / "missing"
    elif breakage == "no_val":
        shutil.rmtree(av2_dir / "val")
    elif breakage == "empty_val":
        shutil.rmtree(sc)
    elif breakage in ("no_parquet", "no_map"):
        (tracks if breakage == "no_parquet" else lanes).unlink()
    elif breakage in ("not_parquet", "not_json"):
        (tracks if breakage == "not_parquet" else lanes).write_text("not a table")
    elif breakage == "no_heading":
        write_scenario(av2_dir, "val", "sc", scenario_a_tracks(), "f1", columns=set(SCHEMA.names) - {"heading"})
    elif breakage == "bad_type":
        write_scenario(av2_dir, "val", "sc", scenario_a_tracks()[:-1] + [{**scenario_a_tracks()[-1], "object_type": "hovercraft"}], "f1")
    elif breakage == "no_focal":
        write_scenario(av2_dir, "val", "sc", scenario_a_tracks(), "ghost")
    elif breakage == "wrong_id":
        shutil.copy(scenario_files(av2_dir / "train" / "sa")[0], tracks)
    elif breakage == "twice":
        write_scenario(av2_dir, "val", "sc", scenario_a_tracks() + scenario_a_tracks()[:1], "f1")
    elif breakage == "lane_key":
        m = map_json()
        del m["lane_segments"]["1001"]["successors"]
        lanes.write_text(json.dumps(m))
    with pytest.raises(DataError, match=message):
        Av2Source(root).build()


@pytest.mark.parametrize("kwargs,message", [
    ({"dt": 0.25}, "whole multiple of Argoverse 2's 0.1 s"),
    ({"targets": "everyone"}, "targets must be one of"),
    ({"lane_types": ["TRAM"]}, "lane_types must be a non-empty subset"),
    ({"extents": {"car": [4, 2]}}, "'car' is not an Argoverse 2 object type"),
    ({"holdout": {"val": {"from": "test", "fraction": 0.1}}, "folders": {"train": "train"}}, "which folders does not define"),
])
def test_bad_options_are_clear_errors(av2_dir, kwargs, message):
    with pytest.raises(DataError, match=message):
        Av2Source(av2_dir, **kwargs)


def test_scenarios_far_from_their_lanes_are_dropped_and_counted(av2_dir):
    far = [{**r, "position_x": r["position_x"] + 5000.0} for r in scenario_b_tracks()]
    write_scenario(av2_dir, "train", "sb", far, "7")
    out = Av2Source(av2_dir, folders={"train": "train"}, holdout=None).build()
    assert [r.name for r in out["train"].recordings] == ["sa"]
    assert out["train"].recordings[0].counts["scenarios_dropped_no_lanes"] == 1


def test_no_input_at_or_before_timestep_49_depends_on_later_rows(av2_dir, tmp_path):
    """Change every row after timestep 49 (positions, headings, velocities) of every track:
    no input of a sample at frame 9 (timestep 49) or before may change, through the whole
    source -> store -> sample path (every track a target, so neighbours are checked too). Car
    n5 starts at timestep 47 beside the focal car, so its first frame is frame 9: its speed there
    must be AV2's velocity at timestep 49, not a difference to the changed timestep 54."""
    from mpf_train.data.samples import SampleAssembler, SampleParams
    from mpf_train.data.store import get_or_build

    rng = np.random.default_rng(0)
    rows = scenario_a_tracks() + _track("n5", "vehicle", 1, range(47, 110), lambda s: 101.0 + s, lambda s: 3.5, lambda s: 0.0,
                                        lambda s: 7.0, lambda s: 0.0)
    changed = [{**r, **{c: r[c] + rng.normal(0, 0.2) for c in ("position_x", "position_y", "heading", "velocity_x", "velocity_y")}}
               if r["timestep"] > 49 else r for r in rows]
    batches = []
    for name, tab in (("orig", rows), ("changed", changed)):
        write_scenario(tmp_path / name, "val", "sc", tab, "f1")
        src = Av2Source(tmp_path / name, folders={"test": "val"}, holdout=None, targets="all")
        split = get_or_build(src, tmp_path / f"store_{name}").split("test")
        smp = np.asarray(split["samples"])
        ids = np.flatnonzero(smp[:, 2] <= 9)
        batches.append((smp[ids], SampleAssembler(split, SampleParams()).assemble(ids)))
    (s0, b0), (s1, b1) = batches
    np.testing.assert_array_equal(s0, s1)
    assert len(s0) > 20 and bool(b0.neigh_mask.any())
    at9 = np.flatnonzero((s0[:, 1] == 1) & (s0[:, 2] == 9))  # f1 at timestep 49: n5 is its nearest neighbour, 3.2 m away
    assert len(at9) == 1 and float(b0.neigh_hist_mask[at9[0], 0].sum()) == 1  # n5 seen at frame 9 only
    for field in ("hist", "hist_mask", "neigh_hist", "neigh_hist_mask", "neigh_mask", "lanes", "lane_mask", "origin"):
        np.testing.assert_array_equal(getattr(b0, field).numpy(), getattr(b1, field).numpy(), err_msg=field)
    assert not np.array_equal(b0.fut.numpy(), b1.fut.numpy())  # the future itself did change
