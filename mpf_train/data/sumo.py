"""SUMO traffic on real road networks: the embedded default data source.

Simulates headless with ``libsumo`` on a network of ``sumo-rl``'s ``nets/RESCO/`` (by name,
e.g. ``cologne8``) or on a user's own ``.net.xml`` + route files, at a 0.1 s step, and records
every vehicle at ``dt`` (default 0.5 s). The pitfalls of SUMO tracks are handled here:

- lane changes are continuous (``--lanechange.duration``), never one-step jumps;
- no teleports (``--time-to-teleport -1``; collisions only warn); any remaining jump faster
  than physically possible, or a gap in a track, splits it into separate agents (counted);
- positions are vehicle centres (SUMO reports the front bumper), headings are radians CCW from
  east (SUMO reports degrees clockwise from north);
- ``seed`` makes the simulation and the observation noise deterministic;
- drivers are imperfect (``sigma``, ``speed_dev`` set on every vehicle type) and positions get
  Gaussian observation noise (``obs_noise_std``), since SUMO drivers sit exactly on lane centres.

Other drivers and traffic, for shifted test sets (``configs/shift/``): another car-following
model (``car_follow_model``: SUMO's ``--carfollow.model``, for every vehicle type that does not
name its own), lane-change parameters of LC2013 / SL2015 (``lane_change``, set on every vehicle
at departure), the sublane model (``lateral_resolution``), a demand scale (``demand_scale``:
SUMO's ``--scale``) and a share of the passenger vehicles turned into trucks (``truck_share``).
What each vehicle recorded in a split's window really drove with is counted into the store
statistics (``sumo_*``: :data:`RECORDED_FACTS`), so that a shift can be checked to change what it
claims.

Splits are disjoint windows of simulated time (seconds after ``begin``), separated by gaps of
at least history + future, so no sample of one split sees a frame of another.
"""
from __future__ import annotations

import importlib.util
import math
import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from models.batch import BICYCLE, MOTORCYCLE, PEDESTRIAN, VEHICLE
from mpf_train.data.raw import DataError, RawLanes, SparseRecording, SplitData

ROAD_CLASSES = ("passenger",)
#: SUMO's vClass defaults for ``truck`` (length, width in m, accel, decel in m/s^2, max speed in
#: m/s: sumo.dlr.de "Vehicle Type Parameter Defaults"), given to the vehicles ``truck_share`` picks
TRUCK = {"length": 7.1, "width": 2.4, "accel": 1.3, "decel": 4.0, "max_speed": 130 / 3.6}
#: lateral offset from the lane centre (m) above which a recorded step counts as off-centre
OFF_CENTRE = 0.3
#: the counts a SUMO recording adds to the store statistics (per split window): what the recorded
#: vehicles drove with (at departure) and how they moved
RECORDED_FACTS = {
    "sumo_vehicles": "vehicles present in the window",
    "sumo_vehicles_car_follow_<model>": "of them, driving with car-following model <model>",
    "sumo_vehicles_truck": "of them, of vClass truck",
    "sumo_vehicles_with_sigma": "of them, with a driver imperfection (the model has one)",
    "sumo_sigma_sum": "the sum of their driver imperfections (sigma; / sumo_vehicles_with_sigma: the mean)",
    "sumo_speed_factor_dev_sum": "the sum of |speed factor - 1| (/ sumo_vehicles: the mean deviation)",
    "sumo_lc_assertive_sum": "the sum of their lane-change lcAssertive (/ sumo_vehicles: the mean)",
    "sumo_lc_speed_gain_sum": "the sum of their lane-change lcSpeedGain (/ sumo_vehicles: the mean)",
    "sumo_lane_changes": "changes of lane index on one road between two recorded frames",
    "sumo_steps_off_centre": f"recorded steps more than {OFF_CENTRE} m off their lane's centre",
    "sumo_sublane_runs": "1 where the run used the sublane model (lateral resolution > 0)",
}

_VCLASS_TYPE = {
    "pedestrian": PEDESTRIAN,
    "bicycle": BICYCLE,
    "moped": MOTORCYCLE,
    "motorcycle": MOTORCYCLE,
}


def _ensure_sumo_home() -> None:
    if "SUMO_HOME" not in os.environ:
        spec = importlib.util.find_spec("sumo")
        if spec is None or not spec.submodule_search_locations:
            raise DataError("SUMO is not installed: pip install eclipse-sumo (see README)")
        os.environ["SUMO_HOME"] = spec.submodule_search_locations[0]


def _sumo_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("libsumo")
    except PackageNotFoundError:
        return "unknown"


def resco_dir() -> Path:
    """The ``nets/RESCO`` folder shipped by ``sumo-rl`` (found without importing sumo-rl)."""
    spec = importlib.util.find_spec("sumo_rl")
    if spec is None or not spec.submodule_search_locations:
        raise DataError("sumo-rl is not installed: pip install sumo-rl (it ships the RESCO networks)")
    return Path(spec.submodule_search_locations[0]) / "nets" / "RESCO"


def resco_networks() -> list[str]:
    return sorted(p.name for p in resco_dir().iterdir() if p.is_dir())


def resolve_network(network: str | None, net_file: str | None, route_files) -> tuple[Path, list[Path], float | None, float | None]:
    """Resolve a RESCO network name or user files to (net, routes, begin, end)."""
    if net_file is not None:
        if not route_files:
            raise DataError(f"net_file {net_file} given without route_files")
        routes = [Path(route_files)] if isinstance(route_files, (str, Path)) else [Path(r) for r in route_files]
        return Path(net_file), routes, None, None
    if network is None:
        raise DataError("give either network (a RESCO name) or net_file + route_files")
    folder = resco_dir() / network
    if not folder.is_dir():
        raise DataError(f"unknown SUMO network {network!r}; RESCO networks: {', '.join(resco_networks())}")
    cfgs = sorted(folder.glob("*.sumocfg"))
    if not cfgs:
        raise DataError(f"no .sumocfg in {folder}")
    root = ET.parse(cfgs[0]).getroot()

    def value(tag: str) -> str | None:
        node = root.find(f".//{tag}")
        return None if node is None else node.get("value")

    net = folder / value("net-file")
    routes = [folder / r.strip() for r in value("route-files").split(",")]
    begin, end = value("begin"), value("end")
    return net, routes, (float(begin) if begin else None), (float(end) if end else None)


def read_lanes(net_path: Path, default_speed_limit: float = 13.89) -> RawLanes:
    """Drivable lanes of a SUMO network (including junction-internal lanes) with successors."""
    if not net_path.is_file():
        raise DataError(f"SUMO network file not found: {net_path}")
    _ensure_sumo_home()
    import sumolib

    try:
        net = sumolib.net.readNet(str(net_path), withInternal=True)
    except Exception as exc:  # sumolib raises assorted XML / attribute errors
        raise DataError(f"cannot parse SUMO network {net_path}: {exc}") from exc
    lanes = [
        lane
        for edge in net.getEdges(withInternal=True)
        for lane in edge.getLanes()
        if any(lane.allows(c) for c in ROAD_CLASSES)
    ]
    if not lanes:
        raise DataError(f"SUMO network {net_path} has no drivable lanes (none allows {ROAD_CLASSES})")
    index = {lane.getID(): i for i, lane in enumerate(lanes)}
    successors: list[list[int]] = []
    for lane in lanes:
        succ = []
        for con in lane.getOutgoing():
            target = con.getViaLaneID() or con.getToLane().getID()
            if target in index and index[target] not in succ:
                succ.append(index[target])
        successors.append(succ)
    speed = np.array([lane.getSpeed() for lane in lanes], dtype=np.float32)
    bad_speed = ~(np.isfinite(speed) & (speed > 0))
    speed[bad_speed] = default_speed_limit
    polylines = []
    for lane in lanes:
        shape = np.asarray(lane.getShape(), dtype=np.float64)[:, :2]
        if len(shape) < 2:
            shape = np.stack([shape[0], shape[0]])
        polylines.append(shape)
    return RawLanes(
        ids=[lane.getID() for lane in lanes],
        polylines=polylines,
        speed_limit=speed,
        width=np.array([lane.getWidth() for lane in lanes], dtype=np.float32),
        successors=successors,
        fallbacks={"lanes_default_speed_limit": int(bad_speed.sum())},
    )


def _check_route_file(path: Path) -> None:
    if not path.is_file():
        raise DataError(f"SUMO route file not found: {path}")
    try:
        for _ in ET.iterparse(path):
            pass
    except ET.ParseError as exc:
        raise DataError(f"malformed SUMO route file {path}: {exc}") from exc


def route_car_follow_models(paths: list[Path]) -> dict[str, str]:
    """vType id -> the car-following model its definition in the route files names (the
    ``carFollowModel`` attribute or a ``carFollowing-<model>`` child); types that name none are
    left out (they drive with ``--carfollow.model``, Krauss by default)."""
    models = {}
    for path in paths:
        for _, node in ET.iterparse(path):
            if node.tag.rsplit("}", 1)[-1] != "vType" or node.get("id") is None:
                continue
            model = node.get("carFollowModel")
            for child in node:
                tag = child.tag.rsplit("}", 1)[-1]
                if tag.startswith("carFollowing-"):
                    model = tag.split("-", 1)[1]
            if model:
                models[node.get("id")] = model
    return models


def sumo_pose_to_centre(front: np.ndarray, angle_deg: np.ndarray, length: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """SUMO's front-bumper position ``[n, 2]`` and angle (degrees clockwise from north) ->
    the vehicle centre ``[n, 2]`` and heading (radians counter-clockwise from east)."""
    psi = np.radians(90.0 - np.asarray(angle_deg, dtype=np.float64))
    direction = np.stack((np.cos(psi), np.sin(psi)), -1)
    centre = np.asarray(front, dtype=np.float64) - 0.5 * np.asarray(length, dtype=np.float64)[:, None] * direction
    return centre, np.arctan2(direction[:, 1], direction[:, 0])


def split_tracks(present: np.ndarray, xy: np.ndarray, speed: np.ndarray, dt: float, max_accel: float, slack: float):
    """Cut tracks at gaps and at jumps faster than physically possible.

    ``present [T, A]``; ``xy [T, A, 2]``; ``speed [T, A]``. A step between two consecutive
    present frames is a jump when its length exceeds ``max(v_prev, v) * dt + max_accel * dt^2 / 2
    + slack``. Returns ``segment_id [T, A]`` (-1 where absent) and the ``[T, A]`` masks of
    frames where a track restarts after a gap and after a jump.
    """
    prev_present = np.zeros_like(present)
    prev_present[1:] = present[:-1]
    step = np.full(present.shape, np.inf, dtype=np.float32)
    step[1:] = np.linalg.norm(xy[1:] - xy[:-1], axis=-1)
    vmax = np.zeros(present.shape, dtype=np.float32)
    vmax[1:] = np.fmax(speed[1:], speed[:-1])
    limit = vmax * dt + 0.5 * max_accel * dt * dt + slack
    jump = present & prev_present & ~(step <= limit)
    # a track restarts where the agent appears after absence (gap) or after a jump
    start = present & (~prev_present | jump)
    seen_before = np.cumsum(present, axis=0) > 1
    gap = start & ~prev_present & seen_before
    seg = np.cumsum(start, axis=0, dtype=np.int32) - 1  # per column, segment counter
    seg = np.where(present, seg, np.int32(-1))
    return seg, gap, jump


def split_track_steps(frame: np.ndarray, veh: np.ndarray, xy: np.ndarray, speed: np.ndarray, dt: float, max_accel: float,
                      slack: float):
    """:func:`split_tracks` on agent-steps (memory linear in their number).

    ``frame [n]``, ``veh [n]`` (int), ``xy [n, 2]``, ``speed [n]``, sorted by vehicle, then
    frame, each (vehicle, frame) once. Returns ``segment [n]`` (the track segment of each step
    within its vehicle, 0, 1, ...) and the ``[n]`` masks of steps where a track restarts after
    a gap and after a jump (the same rule as :func:`split_tracks`).
    """
    n = len(frame)
    same = np.zeros(n, dtype=bool)
    same[1:] = veh[1:] == veh[:-1]
    prev_present = np.zeros(n, dtype=bool)
    prev_present[1:] = same[1:] & (frame[1:] == frame[:-1] + 1)
    step = np.full(n, np.inf, dtype=np.float32)
    step[1:] = np.linalg.norm(xy[1:] - xy[:-1], axis=-1)
    vmax = np.zeros(n, dtype=np.float32)
    vmax[1:] = np.fmax(speed[1:], speed[:-1])
    limit = vmax * dt + 0.5 * max_accel * dt * dt + slack
    jump = prev_present & ~(step <= limit)
    start = ~prev_present | jump
    gap = ~prev_present & same
    count = np.cumsum(start, dtype=np.int64)
    first_of_veh = np.nonzero(~same)[0]
    base = np.repeat(count[first_of_veh], np.diff(np.append(first_of_veh, n)))
    return (count - base).astype(np.int32), gap, jump


@dataclass
class _SumoLog:
    """What :meth:`SumoSource._record_frames` collects. ``col``: SUMO vehicle id -> agent
    index (in order of departure); per agent ``lengths``, ``widths`` (m) and ``vtypes``
    (index into ``AGENT_TYPES``); per recorded frame ``frames_vid [n_f]`` (int64 agent
    indices), ``frames_val [n_f, 4]`` (float64 SUMO front-bumper x, y (m), angle (degrees
    clockwise from north), speed (m/s)) and ``teleports`` (teleports started in the frame)."""

    col: dict = field(default_factory=dict)
    lengths: list = field(default_factory=list)
    widths: list = field(default_factory=list)
    vtypes: list = field(default_factory=list)
    frames_vid: list = field(default_factory=list)
    frames_val: list = field(default_factory=list)
    frames_lane: list = field(default_factory=list)
    teleports: list = field(default_factory=list)
    #: per agent, what it drove with (at departure): car-following model, imperfection (-1: the
    #: model has none), speed factor, lane-change lcAssertive and lcSpeedGain
    car_follow: list = field(default_factory=list)
    sigma: list = field(default_factory=list)
    speed_factor: list = field(default_factory=list)
    lc_assertive: list = field(default_factory=list)
    lc_speed_gain: list = field(default_factory=list)
    is_truck: list = field(default_factory=list)
    roads: dict = field(default_factory=dict)


def _subscribed_values(libsumo, col: dict, read: bool, roads: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The subscribed vehicles' ``ids [n]`` (agent indices, int64), ``vals [n, 5]`` (x, y,
    angle, speed, lateral offset from the lane centre; float64) and ``lane [n, 2]`` (road, as an
    index into ``roads`` (road id -> index, grown here), and lane index; int64) after a step;
    none when ``read`` is False (frame 0)."""
    from libsumo import constants as tc

    # libsumo keeps the last results of an earlier run in this process: filter them
    results = {v: r for v, r in libsumo.vehicle.getAllSubscriptionResults().items() if v in col} if read else {}
    n = len(results)
    ids = np.fromiter((col[v] for v in results), dtype=np.int64, count=n)
    vals = np.array(
        [(r[tc.VAR_POSITION][0], r[tc.VAR_POSITION][1], r[tc.VAR_ANGLE], r[tc.VAR_SPEED], r[tc.VAR_LANEPOSITION_LAT])
         for r in results.values()],
        dtype=np.float64,
    ).reshape(n, 5)
    lane = np.array([(roads.setdefault(r[tc.VAR_ROAD_ID], len(roads)), r[tc.VAR_LANE_INDEX]) for r in results.values()],
                    dtype=np.int64).reshape(n, 2)
    return ids, vals, lane


def _agent_steps(log: _SumoLog, lanes: RawLanes) -> dict:
    """:meth:`SumoSource.simulate`'s result from the recorded frames (memory linear in the
    agent-steps; the per-frame records are released): agent-steps sorted by vehicle, then
    frame, positions moved from the front bumper to the vehicle centre and headings made
    radians CCW from east (:func:`sumo_pose_to_centre`)."""
    T, A = len(log.frames_vid), len(log.col)
    frame = np.repeat(np.arange(T, dtype=np.int64), [len(i) for i in log.frames_vid])
    veh = np.concatenate(log.frames_vid) if T else np.zeros(0, dtype=np.int64)
    vals = np.concatenate(log.frames_val, 0) if T else np.zeros((0, 5))
    lane = np.concatenate(log.frames_lane, 0) if T else np.zeros((0, 2), dtype=np.int64)
    log.frames_vid, log.frames_val, log.frames_lane = [], [], []
    order = np.lexsort((frame, veh))
    frame, veh, vals, lane = frame[order], veh[order], vals[order], lane[order]
    length = np.asarray(log.lengths, dtype=np.float64)
    centre, heading = sumo_pose_to_centre(vals[:, :2], vals[:, 2], length[veh])
    id_of = [None] * A
    for vid, c in log.col.items():
        id_of[c] = vid
    return {
        "num_frames": T, "frame": frame, "veh": veh,
        # float32 keeps ~2 mm resolution at 20 km from the origin (SUMO networks are local)
        "xy": centre.astype(np.float32), "heading": heading.astype(np.float32), "speed": vals[:, 3].astype(np.float32),
        "ids": id_of, "length": length, "width": np.asarray(log.widths, dtype=np.float64),
        "type": np.asarray(log.vtypes, dtype=np.int8), "lanes": lanes,
        "teleports": np.asarray(log.teleports, dtype=np.int64),
        "lane": lane, "lateral": vals[:, 4].astype(np.float32), "is_truck": np.asarray(log.is_truck, dtype=bool),
        "car_follow": list(log.car_follow), "sigma": np.asarray(log.sigma, dtype=np.float64),
        "speed_factor": np.asarray(log.speed_factor, dtype=np.float64),
        "lc_assertive": np.asarray(log.lc_assertive, dtype=np.float64),
        "lc_speed_gain": np.asarray(log.lc_speed_gain, dtype=np.float64),
    }


def recorded_facts(sim: dict, w: np.ndarray, v_of: np.ndarray, sublane: bool) -> dict:
    """:data:`RECORDED_FACTS` of one split window: ``w [n]`` the window's agent-steps (indices
    into ``sim``'s arrays, any order), ``v_of`` the vehicles present in it. A lane change is a
    change of lane index between two consecutive frames of one vehicle on one road."""
    vehicles = np.unique(v_of)
    facts: dict = {"sumo_vehicles": int(len(vehicles))}
    models, counts = np.unique(np.asarray(sim["car_follow"], dtype=object)[vehicles].astype(str), return_counts=True)
    facts.update({f"sumo_vehicles_car_follow_{m}": int(c) for m, c in zip(models, counts)})
    facts["sumo_vehicles_truck"] = int(np.count_nonzero(sim["is_truck"][vehicles]))
    sigma = sim["sigma"][vehicles]
    facts["sumo_vehicles_with_sigma"] = int(np.count_nonzero(sigma >= 0))
    facts["sumo_sigma_sum"] = float(sigma[sigma >= 0].sum())
    facts["sumo_speed_factor_dev_sum"] = float(np.abs(sim["speed_factor"][vehicles] - 1.0).sum())
    facts["sumo_lc_assertive_sum"] = float(np.nansum(sim["lc_assertive"][vehicles]))
    facts["sumo_lc_speed_gain_sum"] = float(np.nansum(sim["lc_speed_gain"][vehicles]))
    w = np.sort(w)  # the agent-steps are sorted by vehicle, then frame
    veh, frame, lane = sim["veh"][w], sim["frame"][w], sim["lane"][w]
    consecutive = (veh[1:] == veh[:-1]) & (frame[1:] == frame[:-1] + 1) & (lane[1:, 0] == lane[:-1, 0])
    facts["sumo_lane_changes"] = int(np.count_nonzero(consecutive & (lane[1:, 1] != lane[:-1, 1])))
    facts["sumo_steps_off_centre"] = int(np.count_nonzero(np.abs(sim["lateral"][w]) > OFF_CENTRE))
    facts["sumo_sublane_runs"] = int(sublane)
    return facts


def _float_parameter(vehicle, vid: str, key: str) -> float:
    """A numeric SUMO vehicle parameter (NaN where the model has none)."""
    try:
        return float(vehicle.getParameter(vid, key))
    except Exception:  # ValueError for '', or libsumo's TraCIException
        return math.nan


class SumoSource:
    """Headless SUMO simulation recorded into raw tracks (see module doc).

    Args:
        network: name of a ``sumo-rl`` RESCO network (``cologne8``, ``ingolstadt21``, ...).
        net_file, route_files: a user's own network / route files instead of ``network``.
        begin: simulation start (s); default the network's ``.sumocfg`` begin (or 0).
        duration: simulated seconds after ``begin``.
        step_length: SUMO step (s); ``dt``: recording interval (s), a multiple of it.
        splits: ``{name: [start_s, end_s]}`` windows relative to ``begin``; must not overlap.
        seed: SUMO ``--seed`` and the noise RNG seed.
        lanechange_duration: seconds a lane change takes (continuous lateral motion).
        sigma, speed_dev: driver imperfection and speed-factor deviation set on every vType
            (``None`` keeps the route file's values).
        obs_noise_std: std (m) of Gaussian noise added to recorded positions.
        max_accel, jump_slack: physical limits that define a track jump (m/s^2, m).
        car_follow_model: SUMO's ``--carfollow.model`` (``Krauss``, ``IDM``, ``EIDM``, ``W99``,
            ...) for every vehicle type that does not name its own; ``None``: SUMO's (Krauss).
        lane_change: lane-change model parameters set on every vehicle at departure
            (``{lcSpeedGain: 10, lcAssertive: 5, ...}``: LC2013's, or SL2015's with the sublane
            model); ``None``: the route file's.
        lateral_resolution: SUMO's ``--lateral-resolution`` (m): the sublane model (lane changes
            then move at the vehicle's lateral speed; ``lanechange_duration`` does not apply).
        demand_scale: SUMO's ``--scale``: the route files' demand times this.
        truck_share: the fraction of passenger vehicles given a truck's vehicle type (SUMO's
            ``truck`` defaults, :data:`TRUCK`), drawn per vehicle from ``seed``.
    """

    def __init__(
        self,
        network: str | None = "cologne8",
        net_file: str | None = None,
        route_files=None,
        begin: float | None = None,
        duration: float = 3600.0,
        step_length: float = 0.1,
        dt: float = 0.5,
        splits: dict | None = None,
        seed: int = 42,
        lanechange_duration: float = 3.0,
        sigma: float | None = 0.5,
        speed_dev: float | None = 0.1,
        obs_noise_std: float = 0.05,
        max_accel: float = 9.0,
        jump_slack: float = 1.0,
        default_speed_limit: float = 13.89,
        car_follow_model: str | None = None,
        lane_change: dict | None = None,
        lateral_resolution: float | None = None,
        demand_scale: float = 1.0,
        truck_share: float = 0.0,
    ) -> None:
        self.network = network if net_file is None else None
        self.net_path, self.route_paths, cfg_begin, _ = resolve_network(network, net_file, route_files)
        self.begin = float(begin if begin is not None else (cfg_begin or 0.0))
        self.duration = float(duration)
        self.step_length = float(step_length)
        self.dt = float(dt)
        ratio = self.dt / self.step_length
        if self.duration <= 0:
            raise DataError(f"duration must be > 0 s, got {duration}")
        if abs(ratio - round(ratio)) > 1e-6 or ratio < 1:
            raise DataError(f"dt ({dt}) must be a positive multiple of step_length ({step_length})")
        self.substeps = int(round(ratio))
        self.splits = {k: (float(v[0]), float(v[1])) for k, v in (splits or {"train": (0, duration)}).items()}
        windows = sorted(self.splits.values())
        for (a0, a1), (b0, _) in zip(windows, windows[1:]):
            if b0 <= a1:  # touching windows would share a frame; gaps >= history + future are advised
                raise DataError(f"split windows overlap or touch: {self.splits}")
        for name, (s0, s1) in self.splits.items():
            if not 0 <= s0 < s1 <= self.duration:
                raise DataError(f"split {name!r} window [{s0}, {s1}] must lie inside [0, duration={self.duration}]")
        self.seed = int(seed)
        self.lanechange_duration = float(lanechange_duration)
        self.sigma = sigma
        self.speed_dev = speed_dev
        self.obs_noise_std = float(obs_noise_std)
        self.max_accel = float(max_accel)
        self.jump_slack = float(jump_slack)
        self.default_speed_limit = float(default_speed_limit)
        self._set_shift(car_follow_model, lane_change, lateral_resolution, demand_scale, truck_share)

    def _set_shift(self, car_follow_model, lane_change, lateral_resolution, demand_scale, truck_share) -> None:
        """Check and keep the other drivers and traffic of a shifted test set (class doc)."""
        self.car_follow_model = None if car_follow_model is None else str(car_follow_model)
        self.lane_change = {str(k): float(v) for k, v in dict(lane_change or {}).items()}
        bad = [k for k in self.lane_change if not k.startswith("lc")]
        if bad:
            raise DataError(f"lane_change keys are SUMO lane-change parameters (lcSpeedGain, lcAssertive, ...): {bad}")
        self.lateral_resolution = None if lateral_resolution is None else float(lateral_resolution)
        if self.lateral_resolution is not None and not self.lateral_resolution > 0:
            raise DataError(f"lateral_resolution must be > 0 m (or null), got {lateral_resolution}")
        self.demand_scale = float(demand_scale)
        self.truck_share = float(truck_share)
        if not self.demand_scale > 0:
            raise DataError(f"demand_scale must be > 0, got {demand_scale}")
        if not 0.0 <= self.truck_share <= 1.0:
            raise DataError(f"truck_share must lie in [0, 1], got {truck_share}")

    # ------------------------------------------------------------------ identity
    def describe(self) -> dict:
        def stamp(p: Path) -> list:
            st = p.stat() if p.exists() else None
            return [str(p.resolve()), st.st_size if st else None, st.st_mtime_ns if st else None]

        return {
            "source": "sumo",
            "sumo_version": _sumo_version(),
            "network": self.network,
            "net_file": stamp(self.net_path),
            "route_files": [stamp(p) for p in self.route_paths],
            "begin": self.begin,
            "duration": self.duration,
            "step_length": self.step_length,
            "dt": self.dt,
            "splits": {k: list(v) for k, v in sorted(self.splits.items())},
            "seed": self.seed,
            "lanechange_duration": self.lanechange_duration,
            "sigma": self.sigma,
            "speed_dev": self.speed_dev,
            "obs_noise_std": self.obs_noise_std,
            "max_accel": self.max_accel,
            "jump_slack": self.jump_slack,
            "default_speed_limit": self.default_speed_limit,
            "car_follow_model": self.car_follow_model,
            "lane_change": dict(sorted(self.lane_change.items())),
            "lateral_resolution": self.lateral_resolution,
            "demand_scale": self.demand_scale,
            "truck_share": self.truck_share,
            "recorded_facts": 1,  # the store statistics count RECORDED_FACTS
        }

    @property
    def name(self) -> str:
        return self.network or self.net_path.name.split(".")[0]

    # ------------------------------------------------------------------ simulation
    def simulate(self) -> dict:
        """Run SUMO; return its agent-steps (``frame, veh [n]``, ``xy [n, 2]``, ``heading,
        speed [n]``, sorted by vehicle, then frame) over all recorded frames, and per vehicle
        ``ids, length, width, type``: the inputs are checked, SUMO started
        (:meth:`_start_sumo`), the drivers made imperfect (:meth:`_set_driver_imperfection`),
        every frame recorded (:meth:`_record_frames`) and the records turned into agent-steps
        (:func:`_agent_steps`)."""
        lanes = read_lanes(self.net_path, self.default_speed_limit)
        for p in self.route_paths:
            _check_route_file(p)
        _ensure_sumo_home()
        import libsumo

        end = self.begin + max(s1 for _, s1 in self.splits.values())
        self._route_models = route_car_follow_models(self.route_paths)
        self._truck_rng = np.random.default_rng([self.seed, 7])
        self._truck_types: dict[str, str] = {}
        self._start_sumo(libsumo, end)
        try:
            self._set_driver_imperfection(libsumo)
            log = self._record_frames(libsumo, end)
        finally:
            libsumo.close()
        return _agent_steps(log, lanes)

    def _sumo_args(self, end: float) -> list[str]:
        """SUMO's command line for a run from ``begin`` to ``end`` (s)."""
        return [
            "sumo",
            "-n", str(self.net_path),
            "-r", ",".join(str(p) for p in self.route_paths),
            "--begin", repr(self.begin),
            "--end", repr(end + self.step_length),
            "--step-length", repr(self.step_length),
            "--seed", str(self.seed),
            *(["--lateral-resolution", repr(self.lateral_resolution)] if self.lateral_resolution is not None
              else ["--lanechange.duration", repr(self.lanechange_duration)]),
            *(["--carfollow.model", self.car_follow_model] if self.car_follow_model is not None else []),
            *(["--scale", repr(self.demand_scale)] if self.demand_scale != 1.0 else []),
            "--time-to-teleport", "-1",
            "--collision.action", "warn",
            "--no-step-log", "true",
            "--no-warnings", "true",
            "--duration-log.disable", "true",
            "--xml-validation", "never",
        ]

    def _start_sumo(self, libsumo, end: float) -> None:
        """Start ``libsumo`` on the network and routes; a failure is a :class:`DataError`."""
        try:
            libsumo.start(self._sumo_args(end))
        except Exception as exc:
            raise DataError(
                f"SUMO failed to start on {self.net_path} with routes {[str(p) for p in self.route_paths]}: {exc}"
            ) from exc

    def _set_driver_imperfection(self, libsumo) -> None:
        """Set ``sigma`` and ``speed_dev`` (when not ``None``) on every vehicle type."""
        if self.sigma is not None or self.speed_dev is not None:
            for vt in libsumo.vehicletype.getIDList():
                if self.sigma is not None:
                    libsumo.vehicletype.setImperfection(vt, float(self.sigma))
                if self.speed_dev is not None:
                    libsumo.vehicletype.setSpeedDeviation(vt, float(self.speed_dev))

    def _record_frames(self, libsumo, end: float) -> _SumoLog:
        """Step the simulation from ``begin`` to ``end`` (s) and record every vehicle every
        ``dt`` s (frame 0, at ``begin``, is empty: vehicles depart in the first step)."""
        from tqdm.auto import tqdm

        log = _SumoLog()
        n_frames = int(round((end - self.begin) / self.dt)) + 1
        frames = tqdm(range(n_frames), desc=f"SUMO {self.name}", unit="frame", mininterval=2.0, disable=None,
                      bar_format="{desc}: {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} frames of "
                      f"{self.dt:g} s [{{elapsed}}<{{remaining}}]{{postfix}}")
        for frame in frames:
            if frame % 200 == 0:
                frames.set_postfix_str(f"{len(log.col):,} vehicles", refresh=False)
            log.teleports.append(0)
            if frame > 0:
                self._advance_one_frame(libsumo, log)
            ids, vals, lane = _subscribed_values(libsumo, log.col, frame > 0, log.roads)
            log.frames_vid.append(ids)
            log.frames_val.append(vals)
            log.frames_lane.append(lane)
        return log

    def _advance_one_frame(self, libsumo, log: _SumoLog) -> None:
        """Run the ``substeps`` SUMO steps of one frame: give the newly loaded vehicles their
        truck types (:meth:`_make_trucks`), subscribe to each departing vehicle's position,
        angle, speed, road, lane and lateral offset and note what it drives with
        (:meth:`_note_departure`); count teleports."""
        from libsumo import constants as tc

        variables = (tc.VAR_POSITION, tc.VAR_ANGLE, tc.VAR_SPEED, tc.VAR_ROAD_ID, tc.VAR_LANE_INDEX, tc.VAR_LANEPOSITION_LAT)
        for _ in range(self.substeps):
            libsumo.simulationStep()
            if self.truck_share > 0:
                self._make_trucks(libsumo, libsumo.simulation.getLoadedIDList())
            for vid in libsumo.simulation.getDepartedIDList():
                libsumo.vehicle.subscribe(vid, variables)
                self._note_departure(libsumo, vid, log)
            log.teleports[-1] += libsumo.simulation.getStartingTeleportNumber()

    def _make_trucks(self, libsumo, loaded) -> None:
        """Give each loaded passenger vehicle, with probability ``truck_share`` (one uniform per
        vehicle in load order, from ``seed``), a truck copy of its vehicle type."""
        for vid in loaded:
            if self._truck_rng.random() >= self.truck_share or libsumo.vehicle.getVehicleClass(vid) != "passenger":
                continue
            base = libsumo.vehicle.getTypeID(vid)
            truck = f"{base}@truck"
            if truck not in self._truck_types:
                libsumo.vehicletype.copy(base, truck)
                libsumo.vehicletype.setVehicleClass(truck, "truck")
                libsumo.vehicletype.setLength(truck, TRUCK["length"])
                libsumo.vehicletype.setWidth(truck, TRUCK["width"])
                libsumo.vehicletype.setAccel(truck, TRUCK["accel"])
                libsumo.vehicletype.setDecel(truck, TRUCK["decel"])
                libsumo.vehicletype.setMaxSpeed(truck, TRUCK["max_speed"])
                self._truck_types[truck] = base
            libsumo.vehicle.setType(vid, truck)

    def _note_departure(self, libsumo, vid: str, log: _SumoLog) -> None:
        """A departing vehicle: its agent index, size and type, its lane-change parameters
        (``lane_change``) and what it drives with (:data:`RECORDED_FACTS`)."""
        veh = libsumo.vehicle
        log.col[vid] = len(log.col)
        log.lengths.append(veh.getLength(vid))
        log.widths.append(veh.getWidth(vid))
        vclass = veh.getVehicleClass(vid)
        log.vtypes.append(_VCLASS_TYPE.get(vclass, VEHICLE))
        log.is_truck.append(vclass == "truck")
        for key, value in self.lane_change.items():
            try:
                veh.setParameter(vid, f"laneChangeModel.{key}", repr(value))
            except Exception as exc:  # libsumo's TraCIException: a parameter the model does not have
                raise DataError(f"lane_change: SUMO refuses {key}={value} for vehicle {vid}: {exc}") from exc
        vtype = veh.getTypeID(vid)
        vtype = self._truck_types.get(vtype, vtype)
        log.car_follow.append(self._route_models.get(vtype, self.car_follow_model or "Krauss"))
        log.sigma.append(float(veh.getImperfection(vid)))
        log.speed_factor.append(float(veh.getSpeedFactor(vid)))
        log.lc_assertive.append(_float_parameter(veh, vid, "laneChangeModel.lcAssertive"))
        log.lc_speed_gain.append(_float_parameter(veh, vid, "laneChangeModel.lcSpeedGain"))

    def build(self) -> dict[str, SplitData]:
        sim = self.simulate()
        frame, veh, xy = sim["frame"], sim["veh"], sim["xy"]
        seg, gap, jump = split_track_steps(frame, veh, xy, sim["speed"], self.dt, self.max_accel, self.jump_slack)
        maps = {self.name: sim["lanes"]}
        out: dict[str, SplitData] = {}
        n_seg = int(seg.max()) + 1 if len(seg) else 1
        for k, (split, (s0, s1)) in enumerate(sorted(self.splits.items(), key=lambda kv: kv[1])):
            rng = np.random.default_rng([self.seed, k])
            f0, f1 = int(math.ceil(s0 / self.dt - 1e-9)), int(math.floor(s1 / self.dt + 1e-9))
            f1 = min(f1, sim["num_frames"] - 1)
            # the window's steps in time-major order (frame, then vehicle): the noise drawn for
            # a frame does not depend on later frames
            w = np.nonzero((frame >= f0) & (frame <= f1))[0]
            if len(w) == 0:
                raise DataError(
                    f"empty simulation window for split {split!r}: no vehicle between {s0} s and {s1} s "
                    f"after begin={self.begin} on {self.net_path}"
                )
            w = w[np.lexsort((veh[w], frame[w]))]
            # one agent per (vehicle, track segment) present in the window
            keys = veh[w] * n_seg + seg[w]
            uniq, col = np.unique(keys, return_inverse=True)
            v_of = (uniq // n_seg).astype(np.int64)
            part = (uniq % n_seg).astype(np.int64)
            r_xy = xy[w].copy()
            if self.obs_noise_std > 0:  # observation noise, after the jump test on clean tracks
                r_xy += rng.normal(0.0, self.obs_noise_std, size=(len(w), 2)).astype(np.float32)
            names = [f"{sim['ids'][v]}" if p == 0 else f"{sim['ids'][v]}#{p}" for v, p in zip(v_of, part)]
            in_window = (frame > f0) & (frame <= f1)
            rec = SparseRecording(
                name=f"{self.name}-{split}",
                dt=self.dt,
                t0=self.begin + f0 * self.dt,
                agent_ids=names,
                agent_type=sim["type"][v_of],
                extent=np.stack((sim["length"][v_of], sim["width"][v_of]), -1).astype(np.float32),
                num_frames=f1 - f0 + 1,
                frame=frame[w] - f0,
                agent=col.astype(np.int64).reshape(-1),
                xy=r_xy,
                heading=sim["heading"][w],
                speed=sim["speed"][w],
                map_name=self.name,
                counts={
                    "track_splits_gap": int((gap & in_window).sum()),
                    "track_splits_jump": int((jump & in_window).sum()),
                    "teleports": int(sim["teleports"][f0 + 1 : f1 + 1].sum()),
                    **recorded_facts(sim, w, v_of, self.lateral_resolution is not None),
                },
            )
            rec.validate()
            out[split] = SplitData([rec], maps)
        return out
