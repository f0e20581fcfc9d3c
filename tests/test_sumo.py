"""SUMO source: pitfalls (centre, angle, jumps, determinism), lane map, bad input."""
from __future__ import annotations

import math

import numpy as np
import pytest

from mpf_train.data.raw import DataError, SplitData
from mpf_train.data.store import get_or_build
from mpf_train.data.sumo import SumoSource, read_lanes, resolve_network, split_tracks, sumo_pose_to_centre

SHORT = dict(network="cologne1", duration=240.0, splits={"train": [0.0, 150.0], "val": [160.0, 240.0]})


def _dense(splits: dict) -> dict:
    """The SUMO source's (sparse) recordings as dense ``[T, A]`` ones, for these checks."""
    return {k: SplitData([r.dense() for r in d.recordings], d.maps) for k, d in splits.items()}


@pytest.fixture(scope="module")
def cologne1():
    src = SumoSource(**SHORT, seed=3)
    return src, _dense(src.build())


def test_bumper_to_centre_and_angle_convention():
    # SUMO angle 0 = north, 90 = east (clockwise); position = front bumper
    centre, heading = sumo_pose_to_centre(np.array([[0.0, 10.0], [10.0, 0.0]]), np.array([0.0, 90.0]), np.array([4.0, 5.0]))
    assert np.allclose(centre, [[0.0, 8.0], [7.5, 0.0]])
    assert np.allclose(heading, [math.pi / 2, 0.0])


def test_split_tracks_at_jumps_and_gaps():
    T = 6
    present = np.ones((T, 1), dtype=bool)
    present[4] = False  # a gap
    xy = np.zeros((T, 1, 2))
    xy[:, 0, 0] = [0, 5, 10, 60, 0, 70]  # 10 -> 60 m in 0.5 s at 10 m/s is a jump
    speed = np.full((T, 1), 10.0)
    seg, gap, jump = split_tracks(present, xy, speed, 0.5, 9.0, 1.0)
    assert seg[:, 0].tolist() == [0, 0, 0, 1, -1, 2]
    assert int(gap.sum()) == 1 and int(jump.sum()) == 1


def test_tracks_physically_plausible(cologne1):
    """No recorded step is faster than the vehicle's speed allows (no teleport, no lane jump)."""
    src, splits = cologne1
    for data in splits.values():
        rec = data.recordings[0]
        p = rec.xy.astype(np.float64)
        both = np.isfinite(p[1:]).all(-1) & np.isfinite(p[:-1]).all(-1)
        step = np.linalg.norm(p[1:] - p[:-1], axis=-1)[both]
        vmax = np.fmax(rec.speed[1:], rec.speed[:-1])[both]
        limit = vmax * src.dt + 0.5 * src.max_accel * src.dt**2 + src.jump_slack
        assert both.sum() > 1000
        assert (step <= limit).all()
        # lateral motion is continuous: heading changes by less than 1 rad per step
        dh = np.abs(np.angle(np.exp(1j * (rec.heading[1:] - rec.heading[:-1]))))[both]
        assert np.quantile(dh, 0.999) < 1.0
        assert rec.counts["teleports"] == 0


def test_heading_matches_motion(cologne1):
    """Converted SUMO angles point along the direction of travel."""
    _, splits = cologne1
    rec = splits["train"].recordings[0]
    d = rec.xy[2:] - rec.xy[:-2]
    moving = (np.linalg.norm(d, axis=-1) > 4.0) & np.isfinite(rec.heading[1:-1])
    motion = np.arctan2(d[..., 1], d[..., 0])[moving]
    err = np.abs(np.angle(np.exp(1j * (motion - rec.heading[1:-1][moving]))))
    assert moving.sum() > 200 and np.median(err) < 0.1


def test_splits_are_disjoint_windows(cologne1):
    src, splits = cologne1
    tr, va = splits["train"].recordings[0], splits["val"].recordings[0]
    assert tr.t0 + (tr.num_frames - 1) * tr.dt < va.t0
    assert va.t0 - (tr.t0 + (tr.num_frames - 1) * tr.dt) >= 10.0 - 1e-6


def test_deterministic_for_a_seed(cologne1):
    _, a = cologne1
    b = _dense(SumoSource(**SHORT, seed=3).build())
    c = _dense(SumoSource(**SHORT, seed=4).build())
    ra, rb, rc = (x["train"].recordings[0] for x in (a, b, c))
    assert np.array_equal(ra.xy, rb.xy, equal_nan=True) and ra.agent_ids == rb.agent_ids
    assert ra.xy.shape != rc.xy.shape or not np.array_equal(ra.xy, rc.xy, equal_nan=True)


def test_observation_noise_and_imperfection_configurable():
    quiet = SumoSource(**SHORT, seed=3, obs_noise_std=0.0).build()["train"].recordings[0].dense()
    noisy = SumoSource(**SHORT, seed=3, obs_noise_std=0.3).build()["train"].recordings[0].dense()
    diff = (noisy.xy - quiet.xy)[np.isfinite(quiet.xy)]
    assert 0.2 < diff.std() < 0.4


def test_lane_map_successors_through_junctions():
    net, _, _, _ = resolve_network("cologne8", None, None)
    lanes = read_lanes(net)
    lanes.validate("cologne8")
    internal = [i for i, name in enumerate(lanes.ids) if name.startswith(":")]
    assert internal, "junction-internal lanes are part of the map"
    # a normal lane continues into an internal lane, which continues into a normal lane
    normal_to_internal = [i for i, s in enumerate(lanes.successors) if not lanes.ids[i].startswith(":") and any(lanes.ids[j].startswith(":") for j in s)]
    assert normal_to_internal
    assert any(lanes.successors[i] for i in internal)
    forks = sum(len(s) > 1 for s in lanes.successors)
    assert forks > 10
    assert (lanes.speed_limit > 0).all() and lanes.speed_limit.max() < 40


def test_store_from_sumo(tmp_path):
    src = SumoSource(**SHORT, seed=3)
    store = get_or_build(src, tmp_path)
    st = store.stats()["train"]
    assert st["scenes"] > 500 and st["episodes"] > 10 and st["lanes"] > 10
    assert st["track_splits_jump"] == 0


# ---------------------------------------------------------------------------- bad input
def test_unknown_network():
    with pytest.raises(DataError, match="unknown SUMO network 'nowhere'.*cologne8"):
        SumoSource(network="nowhere")


def test_missing_files(tmp_path):
    with pytest.raises(DataError, match="net_file .* without route_files"):
        SumoSource(net_file=str(tmp_path / "x.net.xml"))
    src = SumoSource(net_file=str(tmp_path / "x.net.xml"), route_files=str(tmp_path / "x.rou.xml"), duration=10, splits={"train": [0, 10]})
    with pytest.raises(DataError, match="network file not found: .*x.net.xml"):
        src.build()
    net, _, _, _ = resolve_network("cologne1", None, None)
    src = SumoSource(net_file=str(net), route_files=str(tmp_path / "missing.rou.xml"), duration=10, splits={"train": [0, 10]})
    with pytest.raises(DataError, match="route file not found: .*missing.rou.xml"):
        src.build()


def test_malformed_files(tmp_path):
    bad_net = tmp_path / "bad.net.xml"
    bad_net.write_text("<net><edge id='e'><lane id='e_0'")
    with pytest.raises(DataError, match="cannot parse SUMO network .*bad.net.xml"):
        read_lanes(bad_net)
    net, _, _, _ = resolve_network("cologne1", None, None)
    bad_rou = tmp_path / "bad.rou.xml"
    bad_rou.write_text("<routes><trip id='a' depart='0' from='x' to='y'></routes>")
    src = SumoSource(net_file=str(net), route_files=str(bad_rou), duration=10, splits={"train": [0, 10]})
    with pytest.raises(DataError, match="malformed SUMO route file .*bad.rou.xml"):
        src.build()


def test_network_without_drivable_lanes(tmp_path):
    net = tmp_path / "walk.net.xml"
    net.write_text(
        '<net version="1.20"><location netOffset="0.00,0.00" convBoundary="0,0,10,0" origBoundary="0,0,10,0" projParameter="!"/>'
        '<edge id="e" from="a" to="b"><lane id="e_0" index="0" allow="pedestrian" speed="1.0" length="10.0" shape="0,0 10,0"/></edge>'
        '<junction id="a" type="dead_end" x="0" y="0" incLanes="" intLanes="" shape="0,0"/>'
        '<junction id="b" type="dead_end" x="10" y="0" incLanes="e_0" intLanes="" shape="10,0"/></net>'
    )
    with pytest.raises(DataError, match="no drivable lanes"):
        read_lanes(net)


def test_empty_window():
    src = SumoSource(network="cologne1", duration=1.0, splits={"train": [0.0, 0.5]})
    with pytest.raises(DataError, match="empty simulation window for split 'train'"):
        src.build()


def test_bad_config_values():
    with pytest.raises(DataError, match="overlap"):
        SumoSource(network="cologne1", duration=100, splits={"train": [0, 60], "val": [50, 100]})
    with pytest.raises(DataError, match="multiple of step_length"):
        SumoSource(network="cologne1", dt=0.25, step_length=0.1)
    with pytest.raises(DataError, match="inside"):
        SumoSource(network="cologne1", duration=100, splits={"train": [0, 200]})


def test_user_network_files():
    """A user's own .net.xml + route files by path (here: cologne1's, copied nowhere)."""
    net, routes, begin, _ = resolve_network("cologne1", None, None)
    src = SumoSource(net_file=str(net), route_files=[str(r) for r in routes], begin=begin, duration=120.0, splits={"train": [0.0, 120.0]})
    assert src.name == "cologne1" and src.describe()["network"] is None
    rec = src.build()["train"].recordings[0].dense()
    assert rec.num_agents > 5 and np.isfinite(rec.xy).any()
