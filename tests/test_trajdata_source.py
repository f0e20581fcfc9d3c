"""The real trajdata path: an INTERACTION-layout fixture (tests/fixtures_interaction.py) loaded
through trajdata 1.4.0's own INTERACTION loader by TrajdataSource, then into the store.

Runs in the trajdata environment (.ci/trajdata_env.sh); in an environment without trajdata
every test but the missing-extra message skips.

Tolerances: positions 1e-3 m (the csv holds 6 decimals, trajdata resamples 0.1 s -> 0.5 s by
taking every 5th frame), headings 1e-4 rad, speeds 1e-3 m/s, extents 1e-5 m; lane centre
points within 5 cm of the true centre curve (lanelet2 computes the centreline from the two
bounds; trajdata stores it in millimetre steps), lane ends within 5 cm, widths within 5 cm.
"""
from __future__ import annotations

import math
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

from models.batch import PEDESTRIAN, VEHICLE
from mpf_train.data.raw import DataError

sys.path.insert(0, str(Path(__file__).parent))
from fixtures_interaction import FRAMES, NAME, write_interaction_fixture  # noqa: E402

STRIDE = 5  # 0.5 s / 0.1 s


def _source(data_dir: Path, cache: Path, **kw):
    from mpf_train.data.trajdata_source import TrajdataSource

    return TrajdataSource(
        desired_data={"train": ["interaction_multi-train"], "val": ["interaction_multi-val"]},
        data_dirs={"interaction_multi": str(data_dir)},
        cache_location=str(cache),
        name="trajdata_interaction",
        **kw,
    )


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    pytest.importorskip("trajdata")
    root = tmp_path_factory.mktemp("interaction")
    truth = write_interaction_fixture(root / "data")
    src = _source(root / "data", root / "cache")
    return truth, src, src.build(), root


def test_missing_extra_message(monkeypatch):
    """Without trajdata (or with NumPy 2) the source names the extra instead of an ImportError."""
    from mpf_train.data.trajdata_source import TrajdataSource

    monkeypatch.setitem(sys.modules, "trajdata", None)  # import trajdata -> ImportError
    with pytest.raises(DataError, match=r"data=trajdata_nuscenes needs the optional trajdata extra: see README 'Real datasets'"):
        TrajdataSource(desired_data=["nusc_trainval-val"], data_dirs={"nusc_trainval": "/nowhere"}, name="trajdata_nuscenes")


def test_tracks_round_trip(built):
    truth, _, out, _ = built
    assert sorted(out) == ["train", "val"]
    for split, data in out.items():
        assert len(data.recordings) == 2
        for rec in data.recordings:
            env, scene = rec.name.split("/")
            assert env == "interaction_multi" and scene.startswith(f"{NAME}_{split}_")
            assert rec.map_name == "interaction_multi:USA_Intersection_EP0" and rec.dt == 0.5
            assert rec.num_frames == (FRAMES - 1) // STRIDE + 1
            want = truth.tracks[scene]
            assert sorted(rec.agent_ids) == sorted(want)
            for a, agent in enumerate(rec.agent_ids):
                exp = want[agent][::STRIDE][: rec.num_frames]
                present = np.isfinite(exp[:, 0])
                np.testing.assert_array_equal(np.isfinite(rec.xy[:, a, 0]), present, err_msg=agent)
                np.testing.assert_allclose(rec.xy[present, a], exp[present, :2], atol=1e-3, err_msg=agent)
                dh = np.angle(np.exp(1j * (rec.heading[present, a] - exp[present, 2])))
                assert np.abs(dh).max() < 1e-4, agent
                # speeds: as recorded, except at a track's first frame (unknown: trajdata may derive
                # it from the next frame)
                first = present & ~np.concatenate([[False], present[:-1]])
                assert np.isnan(rec.speed[first, a]).all(), agent
                later = present & ~first
                np.testing.assert_allclose(rec.speed[later, a], exp[later, 3], atol=1e-3, err_msg=agent)
                if truth.types[agent] == "car":
                    assert rec.agent_type[a] == VEHICLE
                    np.testing.assert_allclose(rec.extent[a], truth.extents[agent], atol=1e-5)
                else:  # trajdata's INTERACTION loader: "pedestrian/bicycle", fixed 0.75 m extent
                    assert rec.agent_type[a] == PEDESTRIAN
                    np.testing.assert_allclose(rec.extent[a], [0.75, 0.75])
            assert rec.counts["agents_default_extent"] == 0
            rec.validate()


def _dist_to_curve(points: np.ndarray, curve: np.ndarray) -> np.ndarray:
    a, b = curve[:-1], curve[1:]
    ab = b - a
    u = np.clip(((points[:, None] - a[None]) * ab[None]).sum(-1) / (ab**2).sum(-1)[None], 0, 1)
    return np.linalg.norm(points[:, None] - (a[None] + u[..., None] * ab[None]), axis=-1).min(1)


def test_lane_centrelines(built):
    truth, src, out, _ = built
    lanes = out["train"].maps["interaction_multi:USA_Intersection_EP0"]
    lanes.validate("fixture")
    assert sorted(lanes.ids) == sorted(truth.centrelines)
    for i, lid in enumerate(lanes.ids):
        poly, curve = lanes.polylines[i], truth.centrelines[lid]
        assert _dist_to_curve(poly, curve).max() < 0.05, lid
        np.testing.assert_allclose(poly[0], curve[0], atol=0.05, err_msg=lid)  # driving direction kept
        np.testing.assert_allclose(poly[-1], curve[-1], atol=0.05, err_msg=lid)
        assert sorted(lanes.ids[j] for j in lanes.successors[i]) == truth.successors[lid]
    np.testing.assert_allclose(lanes.width, 3.5, atol=0.05)
    np.testing.assert_allclose(lanes.speed_limit, src.default_speed_limit)
    assert lanes.fallbacks["lanes_default_speed_limit"] == len(lanes)  # trajdata maps carry no speed limits
    assert lanes.fallbacks["lanes_default_width"] == 0


def test_store_from_trajdata(built, tmp_path):
    """The imported scenes build the store and come back as agent-frame samples."""
    import torch

    from mpf_train.data.samples import SampleAssembler
    from mpf_train.data.store import StoreParams, get_or_build

    truth, src, _, _ = built
    # INTERACTION cases are 4 s (8 frames at 0.5 s): 1 s of history, 2 s of future
    params = StoreParams(history_steps=2, horizon=4, min_history_steps=1)
    store = get_or_build(src, tmp_path, params)
    assert store.path.name.startswith("trajdata_interaction-")
    split = store.split("train")
    assert split.num_samples > 0 and split.dt == 0.5
    stats = store.stats()["train"]
    assert stats["lanes_default_speed_limit"] == 3 and stats["recordings"] == 2
    assert stats["samples_without_lanes"] == 0
    batch = SampleAssembler(split).assemble(np.arange(split.num_samples))
    offset = np.asarray(split["maps"])[0, 8:10]
    names = split.names
    samples = np.asarray(split["samples"])
    for row, (r, a, t) in enumerate(samples):
        scene = names["recordings"][r].split("/")[1]
        agent = names["agents"][int(split["rec"][r, 2]) + a]  # rec column AGENT_OFF
        exp = truth.tracks[scene][agent][::STRIDE]
        # origin = the agent's world pose at t (relative to the map offset); the future in the agent frame matches the truth
        np.testing.assert_allclose(batch.origin[row, :2].numpy() + offset, exp[t, :2], atol=1e-3)
        c, s = math.cos(exp[t, 2]), math.sin(exp[t, 2])
        d = exp[t + 1 : t + 1 + params.horizon, :2] - exp[t, :2]
        local = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], -1)
        np.testing.assert_allclose(batch.fut[row, :, :2].numpy(), local, atol=2e-3)
        assert bool(batch.lane_mask[row].any())
    assert torch.isfinite(batch.hist[batch.hist_mask]).all()


def test_missing_extents_fall_back(tmp_path):
    """Cars without length / width in the csv get default_extent, counted."""
    pytest.importorskip("trajdata")
    truth = write_interaction_fixture(tmp_path / "data", splits=("val",), num_cases=1)
    csv = tmp_path / "data" / "val" / f"{NAME}_val.csv"
    lines = csv.read_text().splitlines()
    lines = [ln if not ln.startswith("1,1,") else ",".join(ln.split(",")[:10] + ["", ""]) for ln in lines]
    csv.write_text("\n".join(lines) + "\n")
    from mpf_train.data.trajdata_source import TrajdataSource

    src = TrajdataSource({"val": ["interaction_multi-val"]}, {"interaction_multi": str(tmp_path / "data")},
                         cache_location=str(tmp_path / "cache"), default_extent=(4.0, 1.8))
    (rec,) = src.build()["val"].recordings
    a = rec.agent_ids.index("0_1")
    np.testing.assert_allclose(rec.extent[a], [4.0, 1.8])
    assert rec.counts["agents_default_extent"] == 1
    assert len(truth.tracks) == 1


@pytest.mark.parametrize("column, shift", [(5, 5000.0), (6, 60.0)])  # x far off; y just beside the map
def test_lanes_not_near_agents(tmp_path, column, shift):
    pytest.importorskip("trajdata")
    write_interaction_fixture(tmp_path / "data", splits=("val",), num_cases=1)
    csv = tmp_path / "data" / "val" / f"{NAME}_val.csv"
    lines = csv.read_text().splitlines()
    moved = [lines[0]]
    for ln in lines[1:]:
        f = ln.split(",")
        f[column] = f"{float(f[column]) + shift:.6f}"
        moved.append(",".join(f))
    csv.write_text("\n".join(moved) + "\n")
    from mpf_train.data.trajdata_source import TrajdataSource

    src = TrajdataSource({"val": ["interaction_multi-val"]}, {"interaction_multi": str(tmp_path / "data")},
                         cache_location=str(tmp_path / "cache"))
    with pytest.raises(DataError, match=r"split 'val': .*the map has no lanes near the agents"):
        src.build()


def test_bad_inputs(tmp_path):
    pytest.importorskip("trajdata")
    from mpf_train.data.trajdata_source import TrajdataSource

    tags = {"val": ["interaction_multi-val"]}
    with pytest.raises(DataError, match=f"data_dir for interaction_multi does not exist: {tmp_path / 'nope'}"):
        TrajdataSource(tags, {"interaction_multi": str(tmp_path / "nope")})
    with pytest.raises(DataError, match=r"trajdata does not know the dataset 'nuscenes'; known datasets: nusc_trainval, "):
        TrajdataSource({"val": ["nuscenes-val"]}, {"nuscenes": str(tmp_path)})
    with pytest.raises(DataError, match="has no vector map"):
        TrajdataSource({"val": ["eupeds_eth-val"]}, {"eupeds_eth": str(tmp_path)})
    with pytest.raises(DataError, match=r"nusc_trainval at .* is incomplete \(partial download\?\): missing .*v1.0-trainval"):
        TrajdataSource({"val": ["nusc_trainval-val"]}, {"nusc_trainval": str(tmp_path)})
    # partial INTERACTION download: the map of a csv is missing
    write_interaction_fixture(tmp_path / "data", splits=("val",), num_cases=1)
    shutil.rmtree(tmp_path / "data" / "maps")
    with pytest.raises(DataError, match=r"is incomplete \(partial download\?\): missing \['maps/DR_USA_Intersection_EP0.osm"):
        TrajdataSource(tags, {"interaction_multi": str(tmp_path / "data")})
    write_interaction_fixture(tmp_path / "data", splits=("val",), num_cases=1)
    with pytest.raises(DataError, match="names none of the datasets"):
        TrajdataSource({"val": ["nusc_mini-mini_val"]}, {"interaction_multi": str(tmp_path / "data")})
    # a split tag trajdata does not know for this dataset
    src = TrajdataSource({"val": ["interaction_multi-valid"]}, {"interaction_multi": str(tmp_path / "data")},
                         cache_location=str(tmp_path / "cache"))
    with pytest.raises(DataError, match=r"trajdata could not load \['interaction_multi-valid'\]"):
        src.build()


@pytest.mark.parametrize("config", ["trajdata_nuscenes", "trajdata_nuplan_mini", "trajdata_lyft_val", "trajdata_interaction"])
def test_configs_compose(config, tmp_path, monkeypatch):
    """Each trajdata config composes with data.data_dir set; the interaction one builds its source."""
    from hydra import compose, initialize_config_dir
    from hydra.core.hydra_config import HydraConfig
    from omegaconf import OmegaConf

    monkeypatch.setenv("MPF_ROOT", str(tmp_path))
    with initialize_config_dir(config_dir=str(Path(__file__).parents[1] / "configs"), version_base="1.3"):
        cfg = compose("train", overrides=[f"data={config}", f"data.data_dir={tmp_path / 'ds'}"], return_hydra_config=True)
        HydraConfig().set_config(cfg)
    src = OmegaConf.to_container(cfg.data.source, resolve=True)
    assert src["_target_"] == "mpf_train.data.trajdata_source.TrajdataSource" and src["name"] == config
    assert list(src["data_dirs"].values()) == [str(tmp_path / "ds")]
    assert src["dt"] == 0.5 and src["cache_location"] == str(tmp_path / "data" / "trajdata_cache")
    if config == "trajdata_lyft_val":
        assert src["scene_fraction"] == 0.1
    if config == "trajdata_interaction":
        pytest.importorskip("trajdata")
        from hydra.utils import instantiate

        write_interaction_fixture(tmp_path / "ds", num_cases=2)
        out = instantiate(cfg.data.source).build()
        # INTERACTION's val set is the test split; model selection holds out training scenes
        assert sorted(out) == ["test", "train", "val"] and len(out["test"].recordings) == 2
        assert len(out["val"].recordings) == 1 and len(out["train"].recordings) == 1
        assert not {r.name for r in out["val"].recordings} & {r.name for r in out["train"].recordings}


def test_describe_follows_the_data_content(built):
    """Editing a csv in place changes the store key, though the top folder's mtime is restored."""
    import os

    _, src, _, root = built
    data = root / "data"
    d0 = src.describe()
    csv = sorted(data.glob("train/*.csv"))[0]
    st = os.stat(data)
    text = csv.read_text()
    try:
        csv.write_text(text.replace(",", ", ", 1))
        os.utime(data, ns=(st.st_atime_ns, st.st_mtime_ns))
        assert src.describe()["data_dirs"] != d0["data_dirs"]
    finally:
        csv.write_text(text)
    assert src.describe()["data_dirs"] == d0["data_dirs"]


def test_later_frames_do_not_change_inputs(built, tmp_path):
    """Source level: perturbing every csv row after 0.5 s frame t (positions, velocities,
    headings) leaves the inputs of every sample at <= t unchanged."""
    import torch

    from mpf_train.data.samples import SampleAssembler
    from mpf_train.data.store import StoreParams, get_or_build
    import pandas as pd

    truth, _, _, root = built
    t_star = 4  # 0.5 s frames; csv frame_id = 1 + 5 t
    pert = tmp_path / "data"
    shutil.copytree(root / "data", pert)
    g = np.random.default_rng(0)
    for csv in pert.glob("*/*.csv"):
        df = pd.read_csv(csv)
        late = df["frame_id"].to_numpy() > 1 + STRIDE * t_star
        for col, sd in (("x", 1.0), ("y", 1.0), ("vx", 2.0), ("vy", 2.0), ("psi_rad", 0.3)):
            df.loc[late, col] = df.loc[late, col] + g.normal(0, sd, int(late.sum()))
        df.to_csv(csv, index=False)
    params = StoreParams(history_steps=2, horizon=4, min_history_steps=1)
    splits = []
    for data_dir, cache in ((root / "data", root / "cache"), (pert, tmp_path / "cache")):
        splits.append(get_or_build(_source(data_dir, cache), tmp_path / "store", params).split("train"))
    a, b = splits
    assert a.path != b.path

    def keyed(split):
        s = np.asarray(split["samples"])
        names = split.names
        keys = [(names["recordings"][r], names["agents"][int(split["rec"][r, 2]) + aa], int(t)) for r, aa, t in s]
        return {k: i for i, k in enumerate(keys) if k[-1] <= t_star}, SampleAssembler(split).assemble(np.arange(len(s)))

    ka, ba = keyed(a)
    kb, bb = keyed(b)
    assert ka.keys() == kb.keys() and len(ka) > 4
    ia, ib = torch.tensor(list(ka.values())), torch.tensor([kb[k] for k in ka])
    for name, va in ba.tensors():
        if name in ("fut", "fut_mask", "recording", "agent"):
            continue
        assert torch.allclose(va[ia], getattr(bb, name)[ib], atol=1e-5), name


def test_dt_below_the_native_step_is_refused(built, tmp_path):
    """trajdata would interpolate between recorded frames (every input between two frames
    would see the later one): refused, naming both steps."""
    _, _, _, root = built
    src = _source(root / "data", tmp_path / "cache", dt=0.05)
    with pytest.raises(DataError, match=r"dt = 0.05 s is below interaction_multi's native step 0.1 s"):
        src.build()


def test_lane_neighbours_come_from_the_vector_map(tmp_path):
    """A map's ``adj_lanes_left`` / ``adj_lanes_right`` become :attr:`RawLanes.neighbors` (one
    per side, listed neighbours outside the map counted), and the store takes its lane
    topology from them rather than from the geometry; a map listing none keeps ``None``."""
    pytest.importorskip("trajdata")
    from trajdata.maps.vec_map import VectorMap
    from trajdata.maps.vec_map_elements import Polyline, RoadLane

    from mpf_train.data.lanes import build_grid, lane_neighbours, segment_lanes
    from mpf_train.data.trajdata_source import lanes_from_vector_map

    def lane(lid, y, left=(), right=()):
        x = np.linspace(0.0, 60.0, 13)
        return RoadLane(id=lid, center=Polyline(np.stack((x, np.full_like(x, y)), -1)),
                        adj_lanes_left=set(left), adj_lanes_right=set(right))

    vec = VectorMap(map_id="test:three_lanes")
    for element in (lane("mid", 0.0, left=("up", "gone"), right=("down",)), lane("up", 3.5, right=("mid",)),
                    lane("down", -3.5, left=("mid",)), lane("far", 7.0)):  # "far": parallel, listed by nobody
        vec.add_map_element(element)
    lanes = lanes_from_vector_map(vec, default_speed_limit=13.9, default_lane_width=3.5)
    idx = {lid: i for i, lid in enumerate(lanes.ids)}
    expected = {"mid": ("up", "down"), "up": (None, "mid"), "down": ("mid", None), "far": (None, None)}
    for lid, sides in expected.items():
        assert lanes.neighbors[idx[lid]].tolist() == [idx[s] if s else -1 for s in sides], lid
    assert lanes.fallbacks["lane_neighbors_outside_map"] == 1  # "gone"

    segs = segment_lanes(lanes, 10.0, 10, 4)
    grid = build_grid(segs.points, 40.0, 10.0, 64)
    side, counts = lane_neighbours(segs, lanes.ids, grid, lanes.neighbors)
    assert counts["lane_neighbour_links_from_map"] == 2 * 6 * 2  # mid: 2 sides, up and down: 1 each; 6 segments per lane
    far = segs.lane_index == idx["far"]
    assert (side[far] == -1).all()  # geometrically "up" is its right neighbour, but the map lists none

    vec2 = VectorMap(map_id="test:no_topology")
    vec2.add_map_element(lane("solo", 0.0))
    assert lanes_from_vector_map(vec2, 13.9, 3.5).neighbors is None
