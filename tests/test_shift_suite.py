"""The robustness suite (experiment=shift_suite) and the SUMO shifts it is made of."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
from omegaconf import OmegaConf, open_dict

from mpf_train.data.raw import DataError
from mpf_train.data.sumo import TRUCK, SumoSource, recorded_facts, route_car_follow_models
from mpf_train.shift_suite import apply_overrides, run_checks, shift_config
from test_experiments import _cfg

SHORT = dict(network="cologne1", duration=200.0, splits={"test": [60.0, 200.0]})
TINY = ["data.source.network=cologne1", "data.source.duration=240", "data.source.splits.train=[0,150]",
        "data.source.splits.val=[160,240]", "~data.source.splits.test", "data.loader.eval_batch_size=64", "data.loader.episodes_per_batch=4"]


def _facts(**shift) -> tuple[dict, object]:
    rec = SumoSource(**SHORT, **shift).build()["test"].recordings[0]
    return rec.counts, rec


# ------------------------------------------------------------------ the SUMO shifts
def test_the_default_drivers_are_krauss_cars_without_trucks():
    c, rec = _facts()
    assert c["sumo_vehicles"] > 20
    assert c["sumo_vehicles_car_follow_Krauss"] == c["sumo_vehicles"]
    assert c["sumo_vehicles_truck"] == 0 and c["sumo_sublane_runs"] == 0
    assert c["sumo_sigma_sum"] / c["sumo_vehicles_with_sigma"] == pytest.approx(0.5)  # sigma set on every vType
    assert c["sumo_lc_assertive_sum"] / c["sumo_vehicles"] == pytest.approx(1.0)  # LC2013's default


def test_a_car_following_model_is_what_every_recorded_vehicle_drives_with():
    c, _ = _facts(car_follow_model="IDM")
    assert c["sumo_vehicles_car_follow_IDM"] == c["sumo_vehicles"] > 20
    assert "sumo_vehicles_car_follow_Krauss" not in c
    assert c["sumo_vehicles_with_sigma"] == 0  # SUMO reports no imperfection for IDM drivers: the model really changed


def test_a_route_files_own_car_following_model_wins_over_the_option(tmp_path):
    from mpf_train.data.sumo import resolve_network

    net, routes, begin, _ = resolve_network("cologne1", None, None)
    text = routes[0].read_text()
    assert 'carFollowModel' not in text
    own = tmp_path / "own.rou.xml"
    own.write_text(text.replace('<vType id="pkw"', '<vType id="pkw" carFollowModel="EIDM"', 1))
    assert route_car_follow_models([own]) == {"pkw": "EIDM"}
    rec = SumoSource(net_file=str(net), route_files=str(own), begin=begin, duration=200.0, splits={"test": [60.0, 200.0]},
                     car_follow_model="W99").build()["test"].recordings[0]
    assert rec.counts["sumo_vehicles_car_follow_EIDM"] == rec.counts["sumo_vehicles"] > 20


def test_route_car_follow_models_reads_attributes_and_child_elements(tmp_path):
    f = tmp_path / "r.rou.xml"
    f.write_text('<routes><vType id="a" carFollowModel="IDM"/><vType id="b"><carFollowing-W99 cc1="1.3"/></vType>'
                 '<vType id="c" length="5"/><vTypeDistribution id="d"><vType id="e" carFollowModel="ACC"/></vTypeDistribution>'
                 '</routes>')
    assert route_car_follow_models([f]) == {"a": "IDM", "b": "W99", "e": "ACC"}


def test_imperfection_lane_changing_and_trucks_are_what_the_vehicles_drive_with():
    c, _ = _facts(sigma=0.9, speed_dev=0.25, lane_change={"lcAssertive": 5.0, "lcSpeedGain": 10.0})
    assert c["sumo_sigma_sum"] / c["sumo_vehicles_with_sigma"] == pytest.approx(0.9)
    assert c["sumo_lc_assertive_sum"] / c["sumo_vehicles"] == pytest.approx(5.0)
    assert c["sumo_lc_speed_gain_sum"] / c["sumo_vehicles"] == pytest.approx(10.0)
    ref, _ = _facts()
    # speed factors drawn with 2.5x the deviation: their mean |factor - 1| grows (a truncated normal: about 2x)
    assert c["sumo_speed_factor_dev_sum"] / c["sumo_vehicles"] > 1.6 * ref["sumo_speed_factor_dev_sum"] / ref["sumo_vehicles"]
    trucks, rec = _facts(truck_share=0.5)
    share = trucks["sumo_vehicles_truck"] / trucks["sumo_vehicles"]
    assert 0.3 < share < 0.7
    # the recorded extents are the trucks' (7.1 m x 2.4 m) for at least every truck (an agent per track piece)
    is_truck = (rec.extent[:, 0] == np.float32(TRUCK["length"])) & (rec.extent[:, 1] == np.float32(TRUCK["width"]))
    assert int(is_truck.sum()) >= trucks["sumo_vehicles_truck"] > 0


def test_demand_scale_and_the_sublane_model():
    ref, _ = _facts()
    heavy, _ = _facts(demand_scale=2.0)
    assert heavy["sumo_vehicles"] > 1.5 * ref["sumo_vehicles"]
    sub, _ = _facts(lateral_resolution=0.8)
    assert sub["sumo_sublane_runs"] == 1
    assert "--lanechange.duration" not in SumoSource(**SHORT, lateral_resolution=0.8)._sumo_args(200.0)


def test_shift_settings_are_part_of_the_store_key_and_checked():
    assert SumoSource(**SHORT).describe() != SumoSource(**SHORT, car_follow_model="IDM").describe()
    assert SumoSource(**SHORT).describe() != SumoSource(**SHORT, truck_share=0.2).describe()
    with pytest.raises(DataError, match="truck_share"):
        SumoSource(**SHORT, truck_share=1.5)
    with pytest.raises(DataError, match="demand_scale"):
        SumoSource(**SHORT, demand_scale=0)
    with pytest.raises(DataError, match="lane_change keys"):
        SumoSource(**SHORT, lane_change={"speedGain": 2})
    with pytest.raises(DataError, match="lcNoSuchParameter"):
        SumoSource(**SHORT, lane_change={"lcNoSuchParameter": 2}).build()


def test_recorded_facts_count_lane_changes_by_hand():
    # vehicle 0: frames 0-4 on road 0, lanes 0 0 1 1 0 -> 2 changes; vehicle 1: frames 0, 1 on road 0 lane 0,
    # then road 1 lane 1 (another road: no change), a gap, frame 4 on road 1 lane 0 (not consecutive: no change)
    veh = np.array([0, 0, 0, 0, 0, 1, 1, 1, 1])
    frame = np.array([0, 1, 2, 3, 4, 0, 1, 2, 4])
    lane = np.array([[0, 0], [0, 0], [0, 1], [0, 1], [0, 0], [0, 0], [0, 0], [1, 1], [1, 0]])
    lateral = np.array([0.0, 0.1, 0.5, -0.4, 0.0, 0.0, 0.31, 0.0, 0.0], dtype=np.float32)
    sim = {"veh": veh, "frame": frame, "lane": lane, "lateral": lateral, "car_follow": ["Krauss", "IDM"],
           "is_truck": np.array([False, True]), "sigma": np.array([0.5, -1.0]), "speed_factor": np.array([1.1, 0.8]),
           "lc_assertive": np.array([1.0, 3.0]), "lc_speed_gain": np.array([1.0, np.nan])}
    w = np.array([8, 7, 6, 5, 4, 3, 2, 1, 0])  # any order
    f = recorded_facts(sim, w, veh, sublane=False)
    assert f["sumo_lane_changes"] == 2
    assert f["sumo_steps_off_centre"] == 3
    assert f["sumo_vehicles"] == 2 and f["sumo_vehicles_truck"] == 1
    assert f["sumo_vehicles_car_follow_Krauss"] == 1 and f["sumo_vehicles_car_follow_IDM"] == 1
    assert f["sumo_vehicles_with_sigma"] == 1 and f["sumo_sigma_sum"] == pytest.approx(0.5)
    assert f["sumo_speed_factor_dev_sum"] == pytest.approx(0.3)
    assert f["sumo_lc_assertive_sum"] == pytest.approx(4.0) and f["sumo_lc_speed_gain_sum"] == pytest.approx(1.0)
    only_0 = recorded_facts(sim, np.arange(5), veh[:5], sublane=True)
    assert only_0["sumo_lane_changes"] == 2 and only_0["sumo_vehicles"] == 1 and only_0["sumo_sublane_runs"] == 1


# ------------------------------------------------------------------ configuration
def test_apply_overrides_changes_deletes_and_adds():
    cfg = OmegaConf.create({"data": {"source": {"sigma": 0.5, "lane_change": None, "splits": {"train": [0, 1], "test": [2, 3]}}}})
    apply_overrides(cfg, ["data.source.sigma=0.9", "~data.source.splits.train", "data.source.splits.test=[5,6]",
                          "data.source.lane_change={lcSpeedGain: 10}", "+data.extra=1"])
    assert OmegaConf.to_container(cfg) == {"data": {"source": {"sigma": 0.9, "lane_change": {"lcSpeedGain": 10},
                                                               "splits": {"test": [5, 6]}}, "extra": 1}}
    with pytest.raises(ValueError, match="data.source.sigmaa.*not a key"):
        apply_overrides(cfg, ["data.source.sigmaa=1"])
    with pytest.raises(ValueError, match="no such key"):
        apply_overrides(cfg, ["~data.source.nothing"])


def test_run_checks_against_values_by_hand():
    stats = {"sumo_vehicles": 200, "sumo_vehicles_truck": 60, "agent_steps": 10_000, "sumo_lane_changes": 30,
             "duration_s": 540.0}
    ref = {"sumo_vehicles": 100, "agent_steps": 10_000, "sumo_lane_changes": 20, "duration_s": 540.0}
    out = run_checks([{"stat": "sumo_vehicles_truck", "per": "sumo_vehicles", "min": 0.25, "max": 0.35},
                      {"stat": "sumo_lane_changes", "per": "agent_steps", "relative": True, "min": 1.6},
                      {"stat": "sumo_vehicles", "per": "duration_s", "relative": True, "min": 1.9, "max": 2.1},
                      {"stat": "sumo_vehicles_car_follow_IDM", "per": "sumo_vehicles", "min": 1.0},
                      {"stat": "no_such_stat", "min": 0}], stats, ref)
    assert [c["passed"] for c in out] == [True, False, True, False, False]
    assert out[0]["value"] == pytest.approx(0.3)
    assert out[1]["value"] == pytest.approx(1.5) and out[1]["reference"] == pytest.approx(0.002)
    assert out[2]["value"] == pytest.approx(2.0)
    assert out[3]["value"] == 0.0  # no vehicle drove IDM: the absent count is 0, not unknown
    assert math.isnan(out[4]["value"])


def test_every_default_shift_applies_to_the_default_data(tmp_path):
    """Each shift of configs/shift/default.yaml composes, its overrides apply, its source accepts
    them (no simulation), and the checks name the statistics a SUMO store has."""
    from hydra.utils import instantiate

    from mpf_train.data.sumo import RECORDED_FACTS

    cfg = _cfg(tmp_path, ["experiment=shift_suite"])
    assert len(cfg.shift.shifts) >= 11 and cfg.shift.reference == "in_distribution"
    known = set(RECORDED_FACTS) | {"agent_steps", "duration_s"}
    networks = set()
    for name, spec in cfg.shift.shifts.items():
        sub = shift_config(cfg, name, spec, tmp_path / "out")
        src = instantiate(sub.data.source)
        networks.add(src.network)
        assert sub.data.limits.limit_eval_episodes == cfg.shift.limit_eval_episodes
        assert sub.paths.output_dir == str(tmp_path / "out" / "shifts" / name)
        for check in spec.get("checks") or []:
            stat = check.stat if not check.stat.startswith("sumo_vehicles_car_follow_") else "sumo_vehicles_car_follow_<model>"
            assert stat in known and (check.per is None or check.per in known), (name, check)
    assert len(networks - {"cologne8"}) >= 3


def test_a_typo_in_a_shift_is_an_error_naming_it(tmp_path):
    from mpf_train.entry import run

    cfg = _cfg(tmp_path, ["experiment=shift_suite", "+shift.shifts.idm.overides=[]"])
    with pytest.raises(ValueError, match=r"shift\.shifts\.idm\.overides"):
        run(cfg)


# ------------------------------------------------------------------ the suite end to end
def _suite_cfg(tmp_path, shifts: dict, extra=()):
    cfg = _cfg(tmp_path, ["experiment=shift_suite", *TINY, "model.learned=null", "model.fused=[rh,cv]", "shift.split=val",
                          "shift.limit_eval_episodes=6", "evaluation.num_bootstrap=50", "model.num_samples=4", *extra])
    with open_dict(cfg):
        cfg.shift.shifts = OmegaConf.create(shifts)
    return cfg


SHIFTS = {
    "in_distribution": {"description": "as trained", "data": None},
    "idm": {"description": "IDM", "data": None, "overrides": ["data.source.car_follow_model=IDM"],
            "checks": [{"stat": "sumo_vehicles_car_follow_IDM", "per": "sumo_vehicles", "min": 1.0}]},
    "trucks": {"description": "trucks", "data": None, "overrides": ["data.source.truck_share=0.5"],
               "checks": [{"stat": "sumo_vehicles_truck", "per": "sumo_vehicles", "min": 0.9}]},  # fails: about half
}


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_the_suite_evaluates_each_shift_unchanged_and_tabulates_it(tmp_path):
    from mpf_train.entry import run

    out = run(_suite_cfg(tmp_path, SHIFTS))["results"]
    folder = tmp_path / "out"
    saved = json.loads((folder / "shift_results.json").read_text())
    assert list(saved["shifts"]) == ["in_distribution", "idm", "trucks"] and saved["rows"] == ["rh", "cv", "static", "mpf"]
    assert saved["shifts"]["idm"]["checks_passed"] and not saved["shifts"]["trucks"]["checks_passed"]
    md = (folder / "robustness.md").read_text()
    assert "FAILED" in md and all(n in md for n in SHIFTS) and (folder / "robustness.png").stat().st_size > 0
    for name, s in saved["shifts"].items():
        res = json.loads((folder / "shifts" / name / "results.json").read_text())
        assert s["num_scenes"] == res["num_scenes"] and s["num_tracks"] == 6  # limit_eval_episodes tracks
        assert s["mdb_all"] == pytest.approx(res["mdb"]["all"])
        assert s["table"]["rh"]["ade"]["mean"] == pytest.approx(res["table"]["rh"]["ade"]["mean"])
        # the best single predictor is the lower-MDB one of RH and CV, and its paired difference is MPF's minus it
        best = min(("rh", "cv"), key=lambda r: res["mdb"]["all"][r])
        assert s["best_single"] == best
        assert s["mpf_minus_best_single_mdb_all"]["difference"] == pytest.approx(
            res["mdb"]["all"]["mpf"] - res["mdb"]["all"][best], abs=1e-9)
        assert res["fuser"]["eta"] == pytest.approx(0.7)  # the chosen setting, unchanged on every shift
    assert out["shifts"]["idm"]["stats"]["sumo_vehicles_car_follow_IDM"] > 0
    # the shifted data really differ: IDM's tracks are not the reference's
    assert saved["shifts"]["idm"]["num_scenes"] != saved["shifts"]["in_distribution"]["num_scenes"] or \
        saved["shifts"]["idm"]["table"]["rh"]["ade"] != saved["shifts"]["in_distribution"]["table"]["rh"]["ade"]


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_the_reference_shift_is_a_plain_evaluation_of_the_runs_data(tmp_path):
    from mpf_train.entry import run

    suite = run(_suite_cfg(tmp_path / "suite", {"in_distribution": SHIFTS["in_distribution"]}))["results"]
    plain = run(_cfg(tmp_path / "plain", ["experiment=evaluate", *TINY, "model.learned=null", "model.fused=[rh,cv]",
                                          "eval_split=val", "data.limits.limit_eval_episodes=6", "evaluation.num_bootstrap=50",
                                          "model.num_samples=4", "+fuser_setting@model.fuser=chosen"]))["results"]
    s = suite["shifts"]["in_distribution"]
    assert s["num_scenes"] == plain["num_scenes"]
    for r in plain["rows"]:
        for m in ("ade", "min_ade", "min_fde"):
            assert s["table"][r][m]["mean"] == pytest.approx(plain["table"][r][m]["mean"], rel=1e-6)
    assert s["mpf_minus_static_mdb_all"]["difference"] == pytest.approx(plain["paired"]["mpf_minus_static_mdb_all"]["difference"])


def test_a_strict_suite_stops_at_a_shift_that_does_not_change_what_it_claims(tmp_path):
    from mpf_train.entry import run

    cfg = _suite_cfg(tmp_path, {"in_distribution": SHIFTS["in_distribution"], "trucks": SHIFTS["trucks"]}, ["shift.strict=true"])
    with pytest.raises(ValueError, match="shift 'trucks' does not change what it claims.*sumo_vehicles_truck"):
        run(cfg)


def test_a_users_own_shift_file_extends_the_default_suite(tmp_path):
    """The documented way to add a test set: configs/shift/<mine>.yaml extending `default` (here a
    folder of the user's own tracks, data=files), chosen with shift=<mine>."""
    import shutil

    from hydra.utils import instantiate

    from test_experiments import CONFIGS

    configs = tmp_path / "configs"
    shutil.copytree(CONFIGS, configs)
    (configs / "shift" / "mine.yaml").write_text(
        "defaults:\n  - default\n  - _self_\nshifts:\n  my_city:\n    description: my recordings\n"
        "    data: files\n    overrides: [data.path=/data/my_city]\n")
    cfg = _cfg(tmp_path, ["experiment=shift_suite", "shift=mine"], config_dir=configs)
    assert "idm" in cfg.shift.shifts and "my_city" in cfg.shift.shifts
    sub = shift_config(cfg, "my_city", cfg.shift.shifts.my_city, tmp_path / "out")
    assert sub.data.source._target_ == "mpf_train.data.files_source.FilesSource"
    assert sub.data.path == "/data/my_city" and sub.data.source.path == "/data/my_city"
    assert sub.data.limits.limit_eval_episodes == 150 and sub.eval_split == "test"
    from hydra.errors import InstantiationException

    with pytest.raises((DataError, InstantiationException), match="/data/my_city is not a folder"):
        instantiate(sub.data).prepare_data()  # a missing folder is named, as for data=files


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_the_suite_can_choose_its_fuser_on_the_reference_val_split_first(tmp_path):
    """shift.select_fuser=true: the main job's selection (fuser_selection grid, MDB over all rows)
    on the reference's val split, then every shift evaluated with the chosen setting."""
    from mpf_train.entry import run

    TEST_WINDOW = ["+data.source.splits.test=[250,330]", "data.source.duration=330"]
    cfg = _suite_cfg(tmp_path, {"in_distribution": SHIFTS["in_distribution"]},
                     ["shift.select_fuser=true", "shift.split=test", *TEST_WINDOW, "fuser_selection.grid.update=[paper]",
                      "fuser_selection.grid.eta=[0.1,1.0]", "fuser_selection.grid.gamma=[0.02]", "fuser_selection.grid.scale=[1.0]"])
    out = run(cfg)["results"]
    selection = json.loads((tmp_path / "out" / "fuser_selection.json").read_text())
    assert selection["split"] == "val" and len(selection["table"]) == 2
    best = min(selection["table"], key=lambda r: r["mdb_all"])
    assert out["fuser_selection"]["setting"] == {k: best[k] for k in ("update", "eta", "gamma", "scale")}
    assert out["fuser"]["eta"] == pytest.approx(best["eta"], abs=1e-5)  # eta is kept inside (0, 1)
    res = json.loads((tmp_path / "out" / "shifts" / "in_distribution" / "results.json").read_text())
    assert res["split"] == "test" and res["fuser"]["eta"] == pytest.approx(best["eta"], abs=1e-5)
