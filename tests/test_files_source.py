"""data=files: Parquet tracks + lanes round-trip through FilesSource, and every validator error."""
from __future__ import annotations

import math

import numpy as np
import pytest

import pyarrow  # noqa: F401  (a dependency of the project: no skip)

from mpf_train.data.files_source import FilesSource, write_files  # noqa: E402
from mpf_train.data.raw import DataError  # noqa: E402

FILE_DT = 0.1


def make_tables(n_frames: int = 41, speed: float = 10.0):
    """Two recordings on map "town": a straight lane along +x (0..300 m) continuing into a
    second lane; recording r1 has a car and a bicycle (the bicycle without extent), r2 one car
    that starts 1 s later."""
    tracks = {k: [] for k in ("recording", "map", "agent", "t", "x", "y", "heading", "speed", "agent_type", "length", "width", "split")}

    def add(rec, agent, t, x, y, h, v, typ, length, width, split):
        for col, val in zip(tracks, (rec, "town", agent, t, x, y, h, v, typ, length, width, split)):
            tracks[col].append(val)

    for i in range(n_frames):
        t = 100.0 + i * FILE_DT
        add("r1", "car1", t, 10.0 + speed * i * FILE_DT, 0.2, 0.0, speed, "vehicle", 4.6, 1.8, "train")
        add("r1", "bike", t, 5.0 + 4.0 * i * FILE_DT, 3.5, 0.0, 4.0, "bicycle", None, None, "train")
    for i in range(10, n_frames):
        t = 50.0 + i * FILE_DT
        add("r2", "7", t, 200.0 - speed * i * FILE_DT, -3.5, math.pi, speed, "vehicle", 4.0, 1.7, "val")
    lanes = {
        "map": ["town", "town", "town"],
        "lane": ["a", "b", "back"],
        "x": [[0.0, 150.0, 300.0], [300.0, 400.0], [400.0, 0.0]],
        "y": [[0.0, 0.0, 0.0], [0.0, 0.0], [-3.5, -3.5]],
        "speed_limit": [13.9, None, 13.9],
        "width": [3.5, 3.5, None],
        "successors": [["b"], [], []],
    }
    return tracks, lanes


def write(tmp_path, tracks, lanes, sub=""):
    path = tmp_path / sub if sub else tmp_path
    write_files(path, tracks, lanes)
    return tmp_path


def test_round_trip(tmp_path):
    tracks, lanes = make_tables()
    src = FilesSource(path=write(tmp_path, tracks, lanes), dt=0.5)
    out = src.build()
    assert sorted(out) == ["train", "val"]
    (r1,) = out["train"].recordings
    assert r1.name == "r1" and r1.map_name == "town" and r1.dt == 0.5 and r1.t0 == pytest.approx(100.0)
    assert r1.agent_ids == ["bike", "car1"]
    assert r1.num_frames == 9  # 4 s at 0.5 s
    k = np.arange(9) * 5  # native frames kept
    np.testing.assert_allclose(r1.xy[:, 1, 0], 10.0 + 10.0 * k * FILE_DT, atol=1e-4)
    np.testing.assert_allclose(r1.xy[:, 1, 1], 0.2, atol=1e-6)
    np.testing.assert_allclose(r1.xy[:, 0, 0], 5.0 + 4.0 * k * FILE_DT, atol=1e-4)
    np.testing.assert_allclose(r1.heading, 0.0)
    np.testing.assert_allclose(r1.speed[:, 1], 10.0)
    assert list(r1.agent_type) == [2, 0]  # bicycle, vehicle
    np.testing.assert_allclose(r1.extent[1], [4.6, 1.8], rtol=1e-6)
    np.testing.assert_allclose(r1.extent[0], src.default_extent, rtol=1e-6)
    assert r1.counts["agents_default_extent"] == 1
    (r2,) = out["val"].recordings
    assert r2.agent_ids == ["7"] and r2.num_frames == 7 and r2.t0 == pytest.approx(51.0)
    np.testing.assert_allclose(r2.heading[:, 0], math.pi, rtol=1e-6)
    lanes_out = out["train"].maps["town"]
    assert lanes_out.ids == ["a", "b", "back"]
    assert lanes_out.successors == [[1], [], []]
    np.testing.assert_allclose(lanes_out.polylines[0], [[0, 0], [150, 0], [300, 0]])
    np.testing.assert_allclose(lanes_out.speed_limit, [13.9, src.default_speed_limit, 13.9], rtol=1e-6)
    np.testing.assert_allclose(lanes_out.width, [3.5, 3.5, src.default_lane_width], rtol=1e-6)
    assert lanes_out.fallbacks == {"lanes_default_speed_limit": 1, "lanes_default_width": 1, "lane_successors_outside_map": 0}
    lanes_out.validate("town")
    # cache identity: describe() changes when a file changes
    d0 = src.describe()
    tracks["x"][0] += 0.5
    write(tmp_path, tracks, lanes)
    assert FilesSource(path=tmp_path).describe() != d0


def test_speed_derived_and_default_type(tmp_path):
    tracks, lanes = make_tables()
    del tracks["speed"], tracks["agent_type"], tracks["split"]
    out = FilesSource(path=write(tmp_path, tracks, lanes), default_split="test").build()
    assert list(out) == ["test"]
    r1 = next(r for r in out["test"].recordings if r.name == "r1")
    # backward differences; a track's first row has no past: unknown (NaN, the store uses 0)
    assert np.isnan(r1.speed[0]).all()
    np.testing.assert_allclose(r1.speed[1:, 1], 10.0, rtol=1e-4)
    np.testing.assert_allclose(r1.speed[1:, 0], 4.0, rtol=1e-4)
    assert r1.counts["agents_default_type"] == 2
    assert r1.counts["track_rows_speed_from_positions"] == 80
    assert r1.counts["track_rows_speed_unknown"] == 2


def test_split_folders_and_fractions(tmp_path):
    tracks, lanes = make_tables()
    del tracks["split"]
    for split, rec in (("train", "r1"), ("test", "r2")):
        sel = [i for i, r in enumerate(tracks["recording"]) if r == rec]
        write_files(tmp_path / split, {k: [v[i] for i in sel] for k, v in tracks.items()}, lanes)
    out = FilesSource(path=tmp_path).build()
    assert sorted(out) == ["test", "train"]
    assert [r.name for r in out["train"].recordings] == ["r1"] and [r.name for r in out["test"].recordings] == ["r2"]
    folder2 = tmp_path / "flat"
    write_files(folder2, tracks, lanes)
    out = FilesSource(path=folder2, split_fractions={"train": 0.5, "val": 0.5}).build()
    assert sum(len(d.recordings) for d in out.values()) == 2 and set(out) <= {"train", "val"}


def _err(tmp_path, tracks, lanes, match, **kw):
    write(tmp_path, tracks, lanes)
    with pytest.raises(DataError, match=match):
        FilesSource(path=tmp_path, **kw).build()


def test_missing_column(tmp_path):
    tracks, lanes = make_tables()
    del tracks["heading"]
    _err(tmp_path, tracks, lanes, r"tracks.parquet: missing column\(s\) \['heading'\]")


def test_missing_lane_column(tmp_path):
    tracks, lanes = make_tables()
    del lanes["y"]
    _err(tmp_path, tracks, lanes, r"lanes.parquet: missing column\(s\) \['y'\]")


def test_heading_degrees(tmp_path):
    tracks, lanes = make_tables()
    tracks["heading"] = [math.degrees(h) for h in tracks["heading"]]
    _err(tmp_path, tracks, lanes, "looks like degrees")


def test_heading_compass_convention(tmp_path):
    tracks, lanes = make_tables()
    tracks["heading"] = [(math.pi / 2 - h) % (2 * math.pi) for h in tracks["heading"]]
    _err(tmp_path, tracks, lanes, "disagrees with the direction of motion")


def test_speed_kmh(tmp_path):
    tracks, lanes = make_tables()
    tracks["speed"] = [v * 3.6 for v in tracks["speed"]]
    _err(tmp_path, tracks, lanes, r"km/h")


def test_timestamps_in_ms(tmp_path):
    tracks, lanes = make_tables()
    tracks["t"] = [t * 1000 for t in tracks["t"]]
    _err(tmp_path, tracks, lanes, "milliseconds")


def test_non_monotonic_time(tmp_path):
    tracks, lanes = make_tables()
    i, j = 2, 4  # two rows of car1 in r1
    for col in tracks.values():
        col[i], col[j] = col[j], col[i]
    _err(tmp_path, tracks, lanes, r"time is not increasing for recording='r1' agent='car1'")


def test_duplicated_rows(tmp_path):
    tracks, lanes = make_tables()
    for col in tracks.values():
        col.append(col[0])
    _err(tmp_path, tracks, lanes, r"duplicated row\(s\).*recording='r1' agent='car1' t=100.0")


def test_irregular_dt(tmp_path):
    tracks, lanes = make_tables()
    tracks["t"][6] += 0.04
    _err(tmp_path, tracks, lanes, "irregular time step")


def test_dt_not_multiple(tmp_path):
    tracks, lanes = make_tables()
    _err(tmp_path, tracks, lanes, "integer multiple", dt=0.25 + 0.01)


def test_unknown_agent_type(tmp_path):
    tracks, lanes = make_tables()
    tracks["agent_type"][0] = "car"
    _err(tmp_path, tracks, lanes, r"unknown value\(s\) \['car'\]")


def test_null_in_required_column(tmp_path):
    tracks, lanes = make_tables()
    tracks["x"][3] = None
    _err(tmp_path, tracks, lanes, r"column 'x' has 1 null value\(s\), first at row 3")


def test_lane_speed_kmh(tmp_path):
    tracks, lanes = make_tables()
    lanes["speed_limit"] = [50.0 * 3.6, None, 50.0]
    _err(tmp_path, tracks, lanes, "looks like km/h")


def test_successor_outside_cropped_map_is_dropped_and_counted(tmp_path):
    """A map cropped to a region links to lanes outside the file: those links are dropped and
    counted (the statistics table shows them), the rest of the map is kept."""
    tracks, lanes = make_tables()
    lanes["successors"][0] = ["zz", "b", "yy"]
    lanes["successors"][1] = ["zz"]
    out = FilesSource(path=write(tmp_path, tracks, lanes)).build()
    town = out["train"].maps["town"]
    assert town.successors == [[1], [], []]
    assert town.fallbacks["lane_successors_outside_map"] == 3
    town.validate("town")


def test_missing_map(tmp_path):
    tracks, lanes = make_tables()
    lanes["map"] = ["city"] * 3
    _err(tmp_path, tracks, lanes, r"map\(s\) \['town'\] are not in")


def test_lanes_far_from_agents(tmp_path):
    tracks, lanes = make_tables()
    lanes["y"] = [[5000.0] * len(p) for p in lanes["x"]]
    _err(tmp_path, tracks, lanes, "no lanes near the agents")


def test_wrong_path(tmp_path):
    with pytest.raises(DataError, match="is not a folder"):
        FilesSource(path=tmp_path / "nope")
    with pytest.raises(DataError, match="found neither tracks.parquet"):
        FilesSource(path=tmp_path).build()


def test_not_parquet(tmp_path):
    (tmp_path / "tracks.parquet").write_text("recording,map\n")
    (tmp_path / "lanes.parquet").write_text("x")
    with pytest.raises(DataError, match="not a readable Parquet file"):
        FilesSource(path=tmp_path).build()


def test_files_config(tmp_path, monkeypatch):
    """data=files data.path=... composes and builds the source."""
    from hydra import compose, initialize_config_dir
    from hydra.core.hydra_config import HydraConfig
    from hydra.utils import instantiate

    tracks, lanes = make_tables()
    write_files(tmp_path / "mine", tracks, lanes)
    monkeypatch.setenv("MPF_ROOT", str(tmp_path))
    config_dir = str(__import__("pathlib").Path(__file__).parents[1] / "configs")
    with initialize_config_dir(config_dir=config_dir, version_base="1.3"):
        cfg = compose("train", overrides=["data=files", f"data.path={tmp_path / 'mine'}"], return_hydra_config=True)
        HydraConfig().set_config(cfg)
    src = instantiate(cfg.data.source)
    assert isinstance(src, FilesSource) and src.path == tmp_path / "mine"
    assert sorted(src.build()) == ["train", "val"]
