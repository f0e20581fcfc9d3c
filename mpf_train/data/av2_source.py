"""Argoverse 2 motion forecasting, read natively (``data=av2 data.data_dir=...``).

Layout of ``data_dir`` (AV2's own, as extracted): ``<data_dir>/<folder>/<scenario_id>/`` with
``scenario_<scenario_id>.parquet`` (the tracks, one row per track and 10 Hz timestep) and
``log_map_archive_<scenario_id>.json`` (the scenario's local vector map), for the folders
``train``, ``val`` and ``test``. The Parquet and JSON files are read directly with pyarrow and
the standard library: the ``av2`` package would add about 18 dependencies (FFmpeg bindings,
numba, OpenCV, polars, pyproj, an unpinned torch, ...) to read two file formats.

What is read, per scenario (one :class:`SparseRecording` with its own :class:`RawLanes` map):

- tracks: ``track_id``, ``object_type``, ``object_category``, ``timestep``, ``position_x``,
  ``position_y`` (box centre, city frame, m), ``heading`` (rad in the map frame), ``velocity_x``,
  ``velocity_y`` (m/s; the speed is their norm) and the scenario's ``scenario_id``,
  ``start_timestamp`` (ns), ``num_timestamps`` and ``focal_track_id``. The other columns
  (``observed``, ``end_timestamp``, ``city``, ``map_id``, ``slice_id``) are not needed.
- resampling: 10 Hz to ``dt`` (a whole multiple of 0.1 s, every ``dt / 0.1``-th timestep; never
  interpolated), on the grid through ``current_timestep`` (49, AV2's last observed step), so
  that frame's history / future boundary is AV2's: at 0.5 s the timesteps 4, 9, ..., 109 (22
  frames, 5 s of history up to timestep 49 and 6 s of future after it).
- targets: ``targets="focal"`` (default) makes the focal track the only prediction target;
  ``"scored"`` adds AV2's scored tracks (``object_category`` 2, the multi-agent challenge's);
  ``"all"`` predicts every track. Every other track is a neighbour only
  (``SparseRecording.target``).
- object types: vehicle, bus -> vehicle; pedestrian; cyclist -> bicycle; motorcyclist ->
  motorcycle; static, background, construction, riderless_bicycle, unknown -> other (kept as
  neighbours: they are obstacles). Another value is an error naming it.
- extents: AV2 has none: each agent gets ``extents[object_type]`` (counted as
  ``agents_default_extent``, i.e. every agent).
- lanes: every lane segment of ``lane_types`` (default VEHICLE, BUS and BIKE: the map as AV2
  gives it): its ``centerline`` (or, where a map has none, the midpoints of the left and right
  boundaries resampled by arc length, counted ``lanes_centerline_from_boundaries``),
  ``successors`` as indices (successors outside the scenario's local map, or dropped, are left
  out: ``lane_successors_outside_map``), ``left_neighbor_id`` / ``right_neighbor_id`` as
  :attr:`RawLanes.neighbors` (``lane_neighbors_outside_map``), the width as the mean distance
  between the boundaries (outside 0.5-15 m: ``default_lane_width``, ``lanes_default_width``)
  and ``default_speed_limit`` for every lane (AV2 maps have no speed limits:
  ``lanes_default_speed_limit``). Lanes with fewer than two distinct centre points are left
  out (``lanes_dropped_degenerate``).

Splits: ``folders`` maps each of the project's splits to an AV2 folder. AV2's test folder has no
future for any track, so by default AV2's ``val`` is the ``test`` split, and ``holdout`` carves
the model-selection ``val`` split (10 %) out of AV2's ``train`` by a stable hash of the scenario
id and ``seed`` (val and test never share a scenario). ``scenario_fraction`` and
``max_scenarios`` keep a seeded subset of each folder (quick runs).

Bad input is a :class:`DataError` naming the path: a missing ``data_dir`` or folder, a folder
without scenarios, a scenario folder without its Parquet or JSON file, an unreadable or
malformed file, missing columns or keys, nulls, duplicated or out-of-range timesteps, a scenario
id or focal track that does not match. A scenario whose agent positions are less than
``min_lane_coverage`` within about ``lane_radius`` m of its lanes is dropped
(``scenarios_dropped_no_lanes``; an error if a split loses every scenario).
"""
from __future__ import annotations

import hashlib
import json
import math
import zlib
from pathlib import Path

import numpy as np

from models.batch import BICYCLE, MOTORCYCLE, OTHER, PEDESTRIAN, VEHICLE
from mpf_train.data.raw import DataError, RawLanes, SparseRecording, SplitData
from mpf_train.data.validate_files import lane_coverage

AV2_STEP = 0.1  # s: AV2 scenarios are sampled at 10 Hz
AV2_CURRENT_TIMESTEP = 49  # the last observed step: 50 steps (5 s) of history, 60 (6 s) of future
TARGETS = ("focal", "scored", "all")
SCORED_CATEGORY = 2  # object_category: 0 fragment, 1 unscored, 2 scored, 3 focal
OBJECT_TYPES = {
    "vehicle": VEHICLE, "bus": VEHICLE, "pedestrian": PEDESTRIAN, "cyclist": BICYCLE, "motorcyclist": MOTORCYCLE,
    "static": OTHER, "background": OTHER, "construction": OTHER, "riderless_bicycle": OTHER, "unknown": OTHER,
}  # fmt: skip
DEFAULT_EXTENTS = {
    "vehicle": (4.5, 1.9), "bus": (12.0, 2.5), "pedestrian": (0.6, 0.6), "cyclist": (1.8, 0.6), "motorcyclist": (2.2, 0.8),
    "static": (1.0, 1.0), "background": (1.0, 1.0), "construction": (1.0, 1.0), "riderless_bicycle": (1.8, 0.6),
    "unknown": (1.0, 1.0),
}  # fmt: skip
LANE_TYPES = ("VEHICLE", "BUS", "BIKE")
DEFAULT_FOLDERS = {"train": "train", "test": "val"}  # AV2's test folder has no futures
DEFAULT_HOLDOUT = {"val": {"from": "train", "fraction": 0.1}}
# column -> what it must hold ("str": strings or integers, "int", "float": numbers)
SCENARIO_COLUMNS = {
    "track_id": "str", "object_type": "str", "object_category": "int", "timestep": "int", "position_x": "float",
    "position_y": "float", "heading": "float", "velocity_x": "float", "velocity_y": "float", "scenario_id": "str",
    "start_timestamp": "float", "num_timestamps": "int", "focal_track_id": "str",
}  # fmt: skip
LANE_KEYS = ("id", "left_lane_boundary", "right_lane_boundary", "successors", "lane_type")
LAYOUT = "<data_dir>/<folder>/<scenario_id>/scenario_<scenario_id>.parquet + log_map_archive_<scenario_id>.json"


def scenario_files(folder: Path) -> tuple[Path, Path]:
    """The Parquet tracks and JSON map of the scenario folder ``folder`` (named by its id)."""
    sid = folder.name
    return folder / f"scenario_{sid}.parquet", folder / f"log_map_archive_{sid}.json"


# ---------------------------------------------------------------------------- tracks
def _read_columns(path: Path) -> dict[str, np.ndarray]:
    """The columns of :data:`SCENARIO_COLUMNS` of the scenario file ``path`` as arrays, checked
    for presence, type and nulls."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    try:
        table = pq.read_table(path)
    except FileNotFoundError as exc:
        raise DataError(f"{path} not found (every scenario folder holds its scenario_<id>.parquet; {LAYOUT})") from exc
    except (pa.ArrowException, OSError) as exc:
        raise DataError(f"{path}: not a readable Parquet file ({exc})") from exc
    missing = [c for c in SCENARIO_COLUMNS if c not in table.column_names]
    if missing:
        raise DataError(f"{path}: missing column(s) {missing}: not an Argoverse 2 scenario file (it has {table.column_names})")
    if table.num_rows == 0:
        raise DataError(f"{path}: the scenario has no rows")
    out = {}
    for name, kind in SCENARIO_COLUMNS.items():
        col = table.column(name)
        t = col.type
        ok = {"str": pa.types.is_string(t) or pa.types.is_large_string(t) or pa.types.is_integer(t) or pa.types.is_dictionary(t),
              "int": pa.types.is_integer(t), "float": pa.types.is_floating(t) or pa.types.is_integer(t)}[kind]
        if not ok:
            raise DataError(f"{path}: column {name!r} has type {t}, expected {kind}")
        if col.null_count:
            raise DataError(f"{path}: column {name!r} has {col.null_count} null value(s)")
        arr = col.to_numpy(zero_copy_only=False)
        out[name] = arr.astype(str) if kind == "str" else arr.astype(np.int64 if kind == "int" else np.float64)
    return out


def _scenario_value(cols: dict[str, np.ndarray], name: str, path: Path):
    """A per-scenario column (the same in every row)."""
    values = cols[name]
    if not (values == values[0]).all():
        raise DataError(f"{path}: column {name!r} must be the same in every row (one scenario per file), has "
                        f"{len(set(values.tolist()))} values")
    return values[0]


def _check_rows(cols: dict[str, np.ndarray], path: Path, num_timestamps: int) -> tuple[np.ndarray, np.ndarray]:
    """Agent index per row (tracks sorted by id) and the sorted track ids; errors for a
    timestep outside the scenario, a track twice at one timestep, non-finite values and an
    object type AV2 does not define."""
    ts = cols["timestep"]
    if ts.min() < 0 or ts.max() >= num_timestamps:
        raise DataError(f"{path}: timestep outside [0, num_timestamps = {num_timestamps}) (found {ts.min()}..{ts.max()})")
    for name in ("position_x", "position_y", "heading"):
        bad = ~np.isfinite(cols[name])
        if bad.any():
            raise DataError(f"{path}: column {name!r} has {int(bad.sum())} non-finite value(s) (track {cols['track_id'][bad][0]!r})")
    unknown = sorted(set(cols["object_type"].tolist()) - set(OBJECT_TYPES))
    if unknown:
        raise DataError(f"{path}: object_type {unknown} is not an Argoverse 2 type ({', '.join(OBJECT_TYPES)})")
    ids, agent = np.unique(cols["track_id"], return_inverse=True)
    key = agent.astype(np.int64) * num_timestamps + ts
    if len(np.unique(key)) != len(key):
        raise DataError(f"{path}: a track has two rows at one timestep")
    return agent, ids


def _targets(mode: str, ids: np.ndarray, category: np.ndarray, focal: str, path: Path) -> np.ndarray:
    """``target [A]`` for ``mode`` (see :data:`TARGETS`); ``category [A]`` per track."""
    is_focal = ids == focal
    if not is_focal.any():
        raise DataError(f"{path}: focal_track_id {focal!r} is not among the {len(ids)} tracks with a row on the resampled "
                        "grid of timesteps")
    if mode == "focal":
        return is_focal
    if mode == "scored":
        return is_focal | (category == SCORED_CATEGORY)
    return np.ones(len(ids), dtype=bool)


def read_scenario(path: Path, stride: int, current_timestep: int, targets: str, extents: dict) -> SparseRecording:
    """One AV2 scenario file as a :class:`SparseRecording` at ``stride`` x 0.1 s: the timesteps
    ``current_timestep + k * stride`` (k any integer, within the scenario) become frames 0, 1,
    ...; tracks without a row on them are left out (``agents_without_rows_on_dt_grid``). The
    map name is the scenario id."""
    path = Path(path)
    cols = _read_columns(path)
    sid = str(_scenario_value(cols, "scenario_id", path))
    if path.name != f"scenario_{sid}.parquet":
        raise DataError(f"{path}: holds scenario {sid!r}, not the one its name says (files of two scenarios mixed up?)")
    num_ts = int(_scenario_value(cols, "num_timestamps", path))
    start_ns = float(_scenario_value(cols, "start_timestamp", path))
    focal = str(_scenario_value(cols, "focal_track_id", path))
    agent, ids = _check_rows(cols, path, num_ts)
    anchor = current_timestep % stride
    ts = cols["timestep"]
    on_grid = (ts >= anchor) & ((ts - anchor) % stride == 0)
    present, local = np.unique(agent[on_grid], return_inverse=True)
    first_row = np.searchsorted(np.sort(agent), np.arange(len(ids)))
    order = np.argsort(agent, kind="stable")
    types = cols["object_type"][order][first_row]
    category = cols["object_category"][order][first_row]
    ext = np.array([extents[t] for t in types[present]], dtype=np.float32).reshape(-1, 2)
    target = _targets(targets, ids[present], category[present], focal, path)
    speed = np.hypot(cols["velocity_x"], cols["velocity_y"])[on_grid]
    rec = SparseRecording(
        name=sid, dt=stride * AV2_STEP, t0=start_ns * 1e-9 + anchor * AV2_STEP, agent_ids=[str(i) for i in ids[present]],
        agent_type=np.array([OBJECT_TYPES[t] for t in types[present]], dtype=np.int8), extent=ext,
        num_frames=(num_ts - 1 - anchor) // stride + 1, frame=((ts[on_grid] - anchor) // stride).astype(np.int64),
        agent=local.astype(np.int64), xy=np.stack((cols["position_x"], cols["position_y"]), -1)[on_grid],
        heading=np.angle(np.exp(1j * cols["heading"][on_grid])).astype(np.float32),
        speed=np.where(np.isfinite(speed), speed, np.nan).astype(np.float32), map_name=sid, target=target,
        counts={"agents_default_extent": len(present), "agents_neighbour_only": int((~target).sum()),
                "agents_without_rows_on_dt_grid": len(ids) - len(present),
                "track_steps_speed_unknown": int((~np.isfinite(speed)).sum())},
    )
    try:
        rec.validate()
    except DataError as exc:
        raise DataError(f"{path}: {exc}") from exc
    return rec


# ---------------------------------------------------------------------------- map
def _points(value, path: Path, lane, key: str) -> np.ndarray:
    """A polyline of ``{x, y, z}`` points as ``[n, 2]`` float64."""
    try:
        pts = np.array([[float(p["x"]), float(p["y"])] for p in value], dtype=np.float64).reshape(-1, 2)
    except (KeyError, TypeError, ValueError) as exc:
        raise DataError(f"{path}: lane segment {lane}: {key!r} must be a list of {{x, y, z}} points ({type(exc).__name__}: {exc})") from exc
    if not np.isfinite(pts).all():
        raise DataError(f"{path}: lane segment {lane}: {key!r} has non-finite points")
    return pts


def resample_polyline(pts: np.ndarray, n: int) -> np.ndarray:
    """``n`` points evenly spaced by arc length along the polyline ``pts [m, 2]`` (ends kept)."""
    d = pts[1:] - pts[:-1]
    s = np.zeros(len(pts))
    np.cumsum(np.hypot(d[:, 0], d[:, 1]), out=s[1:])
    if s[-1] <= 0:
        return np.repeat(pts[:1], n, 0)
    u = np.arange(n) * (s[-1] / (n - 1))
    out = np.empty((n, 2))
    out[:, 0] = np.interp(u, s, pts[:, 0])
    out[:, 1] = np.interp(u, s, pts[:, 1])
    return out


def _dedupe(pts: np.ndarray) -> np.ndarray:
    """``pts [n, 2]`` without points repeating the one before (within 1 um)."""
    d = pts[1:] - pts[:-1]
    keep = np.ones(len(pts), dtype=bool)
    keep[1:] = np.hypot(d[:, 0], d[:, 1]) > 1e-6
    return pts[keep]


def _lane_geometry(seg: dict, path: Path, default_lane_width: float) -> tuple[np.ndarray, float, bool, bool]:
    """Centre polyline ``[n, 2]``, width (m), whether the centre came from the boundaries and
    whether the width is the default, of one lane segment."""
    lane = seg["id"]
    left = _points(seg["left_lane_boundary"], path, lane, "left_lane_boundary")
    right = _points(seg["right_lane_boundary"], path, lane, "right_lane_boundary")
    from_bounds = seg.get("centerline") is None
    if from_bounds:
        if len(left) < 2 or len(right) < 2:
            raise DataError(f"{path}: lane segment {lane} has no centerline and a boundary of fewer than 2 points")
        n = max(len(left), len(right))
        centre = 0.5 * (resample_polyline(left, n) + resample_polyline(right, n))
    else:
        centre = _points(seg["centerline"], path, lane, "centerline")
    width = math.nan
    if len(left) >= 2 and len(right) >= 2:
        gap = resample_polyline(left, 10) - resample_polyline(right, 10)
        width = float(np.hypot(gap[:, 0], gap[:, 1]).mean())
    defaulted = not (math.isfinite(width) and 0.5 <= width <= 15.0)
    return _dedupe(centre), default_lane_width if defaulted else width, from_bounds, defaulted


def _read_lane_segments(path: Path) -> list[dict]:
    """The lane segments of the map file ``path``, sorted by id, with their keys checked."""
    try:
        with open(path) as f:
            data = json.load(f)
    except FileNotFoundError as exc:
        raise DataError(f"{path} not found (every scenario folder holds its log_map_archive_<id>.json; {LAYOUT})") from exc
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DataError(f"{path}: not a readable JSON file ({exc})") from exc
    segs = data.get("lane_segments") if isinstance(data, dict) else None
    if not isinstance(segs, dict):
        raise DataError(f"{path}: no 'lane_segments' mapping: not an Argoverse 2 map file")
    out = []
    for key, seg in segs.items():
        missing = [k for k in LANE_KEYS if not isinstance(seg, dict) or k not in seg]
        if missing:
            raise DataError(f"{path}: lane segment {key}: missing key(s) {missing}")
        out.append(seg)
    try:
        return sorted(out, key=lambda s: int(s["id"]))
    except (TypeError, ValueError) as exc:
        raise DataError(f"{path}: lane segment ids must be integers ({exc})") from exc


def read_map(path: Path, lane_types=LANE_TYPES, default_speed_limit: float = 13.89, default_lane_width: float = 3.5) -> RawLanes:
    """The lane segments of ``lane_types`` of an AV2 map file as :class:`RawLanes` (see the
    module doc): lane ids as strings, successors and left / right neighbours as indices."""
    path = Path(path)
    kept, geom = [], []
    degenerate = 0
    for seg in _read_lane_segments(path):
        if str(seg["lane_type"]) not in lane_types:
            continue
        g = _lane_geometry(seg, path, default_lane_width)
        if len(g[0]) < 2:
            degenerate += 1
            continue
        kept.append(seg)
        geom.append(g)
    if not kept:
        raise DataError(f"{path}: no lane segment of the types {list(lane_types)} with two distinct centre points")
    index = {int(s["id"]): i for i, s in enumerate(kept)}
    succ = [[index[int(j)] for j in s["successors"] if int(j) in index] for s in kept]
    n_succ_out = sum(len(s["successors"]) for s in kept) - sum(map(len, succ))
    nb = np.full((len(kept), 2), -1, dtype=np.int64)
    n_nb_out = 0
    for i, s in enumerate(kept):
        for j, key in enumerate(("left_neighbor_id", "right_neighbor_id")):
            other = s.get(key)
            if other is not None:
                nb[i, j] = index.get(int(other), -1)
                n_nb_out += int(nb[i, j] < 0)
    lanes = RawLanes(
        ids=[str(s["id"]) for s in kept], polylines=[g[0] for g in geom],
        speed_limit=np.full(len(kept), default_speed_limit, dtype=np.float32),
        width=np.array([g[1] for g in geom], dtype=np.float32), successors=succ, neighbors=nb,
        fallbacks={"lanes_default_speed_limit": len(kept), "lanes_default_width": sum(g[3] for g in geom),
                   "lanes_centerline_from_boundaries": sum(g[2] for g in geom), "lanes_dropped_degenerate": degenerate,
                   "lane_successors_outside_map": n_succ_out, "lane_neighbors_outside_map": n_nb_out},
    )
    lanes.validate(str(path))
    return lanes


# ---------------------------------------------------------------------------- the source
class Av2Source:
    """Argoverse 2 motion-forecasting scenarios as recordings + lane maps (see module doc).

    Args:
        data_dir: the folder with AV2's ``train/``, ``val/`` (and ``test/``) scenario folders.
        dt: time step (s), a whole multiple of AV2's 0.1 s (every ``dt / 0.1``-th timestep).
        folders: ``{split: AV2 folder}``, default ``{train: train, test: val}``.
        holdout: ``{split: {"from": other_split, "fraction": f}}``: ``split`` takes the fraction
            ``f`` of ``other_split``'s scenarios (at least one, leaving at least one), by a
            stable hash of the scenario id and ``seed``; default ``{val: {from: train, fraction:
            0.1}}``; ``None``: no holdout.
        targets: ``focal`` (AV2's focal track), ``scored`` (focal and scored tracks) or ``all``.
        max_scenarios, scenario_fraction: keep a seeded subset of each folder (the fraction
            first, then at most ``max_scenarios``).
        seed: for the subsets and the holdout.
        current_timestep: the timestep the resampled grid passes through (AV2's last observed, 49).
        lane_types: the lane types read (``VEHICLE``, ``BUS``, ``BIKE``).
        default_speed_limit, default_lane_width: documented fallbacks (counted).
        extents: ``{object_type: [length, width]}`` overriding :data:`DEFAULT_EXTENTS` (m).
        lane_radius, min_lane_coverage: scenarios with fewer than ``min_lane_coverage`` of their
            positions within about ``lane_radius`` m of a lane are dropped (counted).
        name: the store's name.
    """

    def __init__(
        self,
        data_dir: str,
        dt: float = 0.5,
        folders: dict = DEFAULT_FOLDERS,
        holdout: dict | None = DEFAULT_HOLDOUT,
        targets: str = "focal",
        max_scenarios: int | None = None,
        scenario_fraction: float | None = None,
        seed: int = 0,
        current_timestep: int = AV2_CURRENT_TIMESTEP,
        lane_types: list[str] | tuple[str, ...] = LANE_TYPES,
        default_speed_limit: float = 13.89,
        default_lane_width: float = 3.5,
        extents: dict | None = None,
        lane_radius: float = 20.0,
        min_lane_coverage: float = 0.5,
        name: str = "av2",
    ) -> None:
        self.data_dir = Path(str(data_dir)).expanduser()
        if not self.data_dir.is_dir():
            raise DataError(f"data.data_dir {self.data_dir} is not a folder (expected {LAYOUT}, see docs/real_datasets.md)")
        self.dt = float(dt)
        ratio = self.dt / AV2_STEP
        if round(ratio) < 1 or abs(ratio - round(ratio)) > 1e-6:
            raise DataError(f"dt = {self.dt:g} s must be a whole multiple of Argoverse 2's 0.1 s step (tracks are "
                            "subsampled, never interpolated)")
        self.stride = int(round(ratio))
        self.folders = {str(k): str(v) for k, v in dict(folders).items()}
        if not self.folders:
            raise DataError("folders is empty: map at least one split to an AV2 folder, e.g. {train: train}")
        self.holdout = {str(k): {"from": str(v["from"]), "fraction": float(v["fraction"])} for k, v in dict(holdout or {}).items()}
        self._check_options(targets, max_scenarios, scenario_fraction, current_timestep, lane_types)
        self.targets = str(targets)
        self.max_scenarios = None if max_scenarios is None else int(max_scenarios)
        self.scenario_fraction = None if scenario_fraction is None else float(scenario_fraction)
        self.seed = int(seed)
        self.current_timestep = int(current_timestep)
        self.lane_types = tuple(str(t) for t in lane_types)
        self.default_speed_limit = float(default_speed_limit)
        self.default_lane_width = float(default_lane_width)
        self.extents = self._extents(extents)
        self.lane_radius = float(lane_radius)
        self.min_lane_coverage = float(min_lane_coverage)
        self._name = str(name)
        self._ids: dict[str, list[tuple[str, str]]] | None = None

    def _check_options(self, targets, max_scenarios, scenario_fraction, current_timestep, lane_types) -> None:
        if targets not in TARGETS:
            raise DataError(f"targets must be one of {list(TARGETS)}, got {targets!r}")
        if max_scenarios is not None and int(max_scenarios) < 1:
            raise DataError(f"max_scenarios must be >= 1 (or null), got {max_scenarios}")
        if scenario_fraction is not None and not 0 < float(scenario_fraction) <= 1:
            raise DataError(f"scenario_fraction must be in (0, 1], got {scenario_fraction}")
        if int(current_timestep) < 0:
            raise DataError(f"current_timestep must be >= 0, got {current_timestep}")
        bad = sorted(set(map(str, lane_types)) - set(LANE_TYPES))
        if bad or not lane_types:
            raise DataError(f"lane_types must be a non-empty subset of {list(LANE_TYPES)}, got {list(lane_types)}")
        for split, h in self.holdout.items():
            if split in self.folders:
                raise DataError(f"holdout split {split!r} is also in folders: a split is either read or held out")
            if h["from"] not in self.folders:
                raise DataError(f"holdout split {split!r} is taken from {h['from']!r}, which folders does not define "
                                f"(it has {sorted(self.folders)})")
            if not 0 < h["fraction"] < 1:
                raise DataError(f"holdout fraction of split {split!r} must be in (0, 1), got {h['fraction']}")

    @staticmethod
    def _extents(extents: dict | None) -> dict[str, tuple[float, float]]:
        out = dict(DEFAULT_EXTENTS)
        for key, value in dict(extents or {}).items():
            if key not in OBJECT_TYPES:
                raise DataError(f"extents: {key!r} is not an Argoverse 2 object type ({', '.join(OBJECT_TYPES)})")
            length, width = (float(v) for v in value)
            if not (length > 0 and width > 0 and math.isfinite(length + width)):
                raise DataError(f"extents[{key!r}] must be two finite lengths > 0 (m), got {list(value)}")
            out[str(key)] = (length, width)
        return out

    @property
    def name(self) -> str:
        return self._name

    # ------------------------------------------------------------------ scenarios per split
    def _folder_ids(self, folder: str) -> list[str]:
        """The scenario ids (sub-folder names) of an AV2 folder, sorted, after the subsets."""
        path = self.data_dir / folder
        if not path.is_dir():
            have = sorted(p.name for p in self.data_dir.iterdir() if p.is_dir())
            raise DataError(f"{path} is not a folder (data.data_dir has {have}; expected {LAYOUT})")
        ids = sorted(p.name for p in path.iterdir() if p.is_dir())
        if not ids:
            raise DataError(f"{path} holds no scenario folders (expected {LAYOUT})")
        keyed = sorted(ids, key=lambda s: zlib.crc32(f"{self.seed}:{s}".encode()))
        if self.scenario_fraction is not None and self.scenario_fraction < 1:
            keyed = keyed[: max(1, int(round(self.scenario_fraction * len(keyed))))]
        if self.max_scenarios is not None:
            keyed = keyed[: self.max_scenarios]
        return sorted(keyed)

    def split_ids(self) -> dict[str, list[tuple[str, str]]]:
        """``{split: [(AV2 folder, scenario id), ...]}`` after the subsets and the holdout."""
        if self._ids is None:
            ids = {split: [(folder, s) for s in self._folder_ids(folder)] for split, folder in self.folders.items()}
            for split, h in sorted(self.holdout.items()):
                pool = ids[h["from"]]
                if len(pool) < 2:
                    raise DataError(f"holdout split {split!r} needs at least 2 scenarios in {h['from']!r}, which has {len(pool)}")
                keyed = sorted(pool, key=lambda fs: zlib.crc32(f"{self.seed}:holdout:{fs[1]}".encode()))
                k = min(max(1, int(round(h["fraction"] * len(pool)))), len(pool) - 1)
                held = set(keyed[:k])
                ids[h["from"]] = [fs for fs in pool if fs not in held]
                ids[split] = [fs for fs in pool if fs in held]
            self._ids = ids
        return self._ids

    def _stamp(self) -> dict[str, list]:
        """Per split: the number of scenarios and a SHA-256 of their ids, file sizes and
        modification times (a changed or replaced file builds a new store)."""
        out = {}
        for split, ids in sorted(self.split_ids().items()):
            h = hashlib.sha256()
            for folder, sid in ids:
                for p in scenario_files(self.data_dir / folder / sid):
                    try:
                        st = p.stat()
                    except FileNotFoundError:
                        raise DataError(f"{p} not found (every scenario folder holds scenario_<id>.parquet and "
                                        f"log_map_archive_<id>.json; {LAYOUT})") from None
                    h.update(f"{folder}/{sid}/{p.name}:{st.st_size}:{st.st_mtime_ns};".encode())
            out[split] = [len(ids), h.hexdigest()]
        return out

    def describe(self) -> dict:
        return {
            "source": "av2",
            "data_dir": str(self.data_dir.resolve()),
            "scenarios": self._stamp(),
            "dt": self.dt,
            "folders": dict(sorted(self.folders.items())),
            "holdout": dict(sorted(self.holdout.items())),
            "targets": self.targets,
            "max_scenarios": self.max_scenarios,
            "scenario_fraction": self.scenario_fraction,
            "seed": self.seed,
            "current_timestep": self.current_timestep,
            "lane_types": list(self.lane_types),
            "default_speed_limit": self.default_speed_limit,
            "default_lane_width": self.default_lane_width,
            "extents": {k: list(v) for k, v in sorted(self.extents.items())},
            "lane_radius": self.lane_radius,
            "min_lane_coverage": self.min_lane_coverage,
        }

    # ------------------------------------------------------------------ build
    def read(self, folder: str, sid: str) -> tuple[SparseRecording, RawLanes]:
        """One scenario's recording and lane map."""
        tracks, lanes = scenario_files(self.data_dir / folder / sid)
        rec = read_scenario(tracks, self.stride, self.current_timestep, self.targets, self.extents)
        return rec, read_map(lanes, self.lane_types, self.default_speed_limit, self.default_lane_width)

    def build(self) -> dict[str, SplitData]:
        from tqdm.auto import tqdm

        out: dict[str, SplitData] = {}
        for split, ids in self.split_ids().items():
            recs, maps, dropped = [], {}, 0
            for folder, sid in tqdm(ids, desc=f"read av2 {split}", unit="scenario", mininterval=1.0, disable=None):
                rec, lanes = self.read(folder, sid)
                if lane_coverage(rec.xy, lanes, self.lane_radius) < self.min_lane_coverage:
                    dropped += 1
                    continue
                rec.counts["scenarios_dropped_no_lanes"] = 0
                recs.append(rec)
                maps[rec.map_name] = lanes
            if not recs:
                raise DataError(
                    f"split {split!r}: every one of its {len(ids)} scenarios has fewer than {100 * self.min_lane_coverage:.0f}% "
                    f"of its agent positions within {self.lane_radius:g} m of a lane of its map (maps of other scenarios?)")
            recs[0].counts["scenarios_dropped_no_lanes"] = dropped
            out[split] = SplitData(recs, maps)
        return out
