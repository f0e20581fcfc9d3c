"""Real datasets through trajdata (nuScenes, nuPlan, Lyft, Waymo, INTERACTION, ...).

trajdata (``pip install -e '.[trajdata]'`` in a NumPy-1 environment, see
``docs/real_datasets.md``) is imported lazily: without it, constructing the source raises a
:class:`~mpf_train.data.raw.DataError` that names the extra, never an ImportError traceback.

Each trajdata scene becomes one :class:`RawRecording` (scene-level API: ``UnifiedDataset(...,
centric="scene", desired_dt=dt)``, then the scene's agent table from trajdata's cache): agent
centres, headings (rad, CCW from +x), speeds ``|(vx, vy)|``, types mapped onto ``AGENT_TYPES``
and extents. Each map location becomes one :class:`RawLanes` from trajdata's vector map: lane
centre polylines (driving direction), successors (``next_lanes``), widths from the lane edges.

Documented fallbacks (counted in the store's statistics table):

- ``lanes_default_speed_limit``: trajdata 1.4.0's vector maps carry no speed limits, so every
  lane gets ``default_speed_limit`` (m/s);
- ``lanes_default_width``: lanes without both edges get ``default_lane_width``;
- ``agents_default_extent``: agents without a finite positive length / width get
  ``default_extent``;
- ``scenes_dropped_no_lanes``: scenes with fewer than ``min_lane_coverage`` of their agent
  positions within about ``lane_radius`` m of a lane are dropped (an error if a split loses all);
- ``track_steps_without_heading``: steps with a position but no heading are dropped.
- ``track_start_speeds_unknown``: the speed at a track's first frame is left unknown (NaN):
  trajdata's nuScenes and Lyft loaders fill it with a forward difference from the next frame
  (the future), so it is never used (the store masks that frame's velocity).

No input may depend on later frames: ``dt`` below a dataset's native step is refused
(trajdata would interpolate between recorded frames), and positions are kept in float64
until the store subtracts its per-map offset (UTM-sized coordinates keep millimetres).
trajdata's Waymo loader interpolates positions inside gaps of a track from the frames after
the gap; those cannot be told apart in its cache (see ``docs/real_datasets.md``).

Splits: ``desired_data`` maps each split to trajdata tags; ``holdout`` carves a split out of
another one's scenes (e.g. a model-selection ``val`` from ``train`` where the dataset's own
validation set serves as ``test``), by a stable hash of the scene name and ``seed``.
"""
from __future__ import annotations

import hashlib
import math
import os
import zlib
from pathlib import Path

import numpy as np

from models.batch import BICYCLE, MOTORCYCLE, OTHER, PEDESTRIAN, VEHICLE
from mpf_train.data.raw import DataError, RawLanes, RawRecording, SplitData
from mpf_train.data.validate_files import lane_coverage

# Every dataset name (the keys of trajdata's data_dirs) that trajdata 1.4.0 knows.
KNOWN_DATASETS = (
    "nusc_trainval", "nusc_test", "nusc_mini",
    "nuplan_mini", "nuplan_train", "nuplan_val", "nuplan_test",
    "lyft_sample", "lyft_train", "lyft_train_full", "lyft_val",
    "waymo_train", "waymo_val", "waymo_test",
    "interaction_multi", "interaction_single",
    "eupeds_eth", "eupeds_hotel", "eupeds_univ", "eupeds_zara1", "eupeds_zara2",
    "sdd",
)  # fmt: skip
DATASETS_WITHOUT_MAPS = ("eupeds", "sdd")

# python module trajdata imports for a dataset -> what to install
_DATASET_PACKAGES = {
    "nuscenes": "nuscenes-devkit==1.1.9",
    "l5kit": "l5kit==1.5.0 (Lyft; it pins torch<2, so it needs its own environment)",
    "nuplan": "nuplan-devkit (from the nuplan-devkit repository)",
    "tensorflow": "tensorflow==2.11.0 waymo-open-dataset-tf-2-11-0 intervaltree",
    "waymo_open_dataset": "waymo-open-dataset-tf-2-11-0",
    "lanelet2": "lanelet2==1.2.3",
    "pyquaternion": "nuscenes-devkit==1.1.9",
}

# what trajdata expects at data_dir, per dataset family (for error messages)
_LAYOUT = {
    "nusc": "the nuScenes root with v1.0-trainval/ (or v1.0-mini/, v1.0-test/), samples/, sweeps/ and maps/expansion/",
    "nuplan": "nuplan-v1.1/ with mini/*.db (or trainval/*.db), and ../maps/nuplan-maps-v1.0",
    "lyft": "the .zarr scenes folder (e.g. lyft/scenes/validate.zarr) with ../../meta.json and ../../semantic_map/semantic_map.pb",
    "waymo": "a folder with <name>/ holding the Waymo motion tfrecords (e.g. waymo_val/)",
    "interaction": "<split>/<NAME>_<split>.csv (e.g. val/DR_USA_Intersection_EP0_val.csv) and maps/<NAME>.osm",
    "eupeds": "the ETH/UCY folder of raw .txt files",
    "sdd": "the Stanford Drone Dataset folder",
}

_TYPE_MAP = {"UNKNOWN": OTHER, "VEHICLE": VEHICLE, "PEDESTRIAN": PEDESTRIAN, "BICYCLE": BICYCLE, "MOTORCYCLE": MOTORCYCLE}


def _family(dataset: str) -> str:
    return next((f for f in _LAYOUT if f in dataset), dataset)


def import_trajdata(config_name: str = "trajdata"):
    """Import trajdata or raise a :class:`DataError` that says how to install it."""
    hint = (
        f"data={config_name} needs the optional trajdata extra: see README 'Real datasets' and "
        "docs/real_datasets.md (pip install -e '.[trajdata]' in a NumPy-1 environment, e.g. .ci/trajdata_env.sh)"
    )
    if int(np.__version__.split(".")[0]) >= 2:
        raise DataError(f"{hint}; this environment has NumPy {np.__version__}, trajdata 1.4.0 needs NumPy < 2") from None
    try:
        import trajdata  # noqa: F401
        from trajdata import UnifiedDataset  # noqa: F401
    except ImportError as exc:
        raise DataError(f"{hint} ({exc})") from None
    return trajdata


def check_data_dir(dataset: str, data_dir: str | Path) -> Path:
    """Cheap checks that ``data_dir`` holds ``dataset`` (complete downloads are checked by
    trajdata itself); raise a :class:`DataError` naming the path and the expected layout."""
    if dataset not in KNOWN_DATASETS:
        raise DataError(f"trajdata does not know the dataset {dataset!r}; known datasets: {', '.join(KNOWN_DATASETS)}")
    path = Path(str(data_dir)).expanduser()
    layout = _LAYOUT[_family(dataset)]
    if not path.exists():
        raise DataError(f"data_dir for {dataset} does not exist: {path} (expected {layout})")
    fam = _family(dataset)
    missing: list[str] = []
    if fam == "nusc":
        version = {"nusc_trainval": "v1.0-trainval", "nusc_test": "v1.0-test", "nusc_mini": "v1.0-mini"}[dataset]
        missing = [str(p) for p in (path / version, path / "maps" / "expansion") if not p.is_dir()]
    elif fam == "nuplan":
        sub = path / ("mini" if dataset == "nuplan_mini" else "trainval")
        if not sub.is_dir() or not any(sub.glob("*.db")):
            missing.append(f"{sub}/*.db")
        if not (path.parent / "maps").is_dir():
            missing.append(str(path.parent / "maps"))
    elif fam == "lyft":
        root = path.parent.parent
        missing = [str(p) for p in (path, root / "meta.json", root / "semantic_map" / "semantic_map.pb") if not p.exists()]
    elif fam == "waymo":
        if not (path / dataset).is_dir():
            missing.append(str(path / dataset))  # trajdata would otherwise try to download it
    elif fam == "interaction":
        csvs = sorted(path.glob("**/*.csv"))
        if not csvs:
            missing.append(f"{path}/**/*.csv")
        maps = {p.stem for p in path.glob("**/*.osm")}
        for csv in csvs:
            stem = csv.stem.rsplit("_", 1)[0]
            if stem.endswith("_obs"):
                stem = stem[: -len("_obs")]
            if stem not in maps:
                missing.append(f"maps/{stem}.osm (map of {csv.name})")
            if csv.stat().st_size == 0:
                raise DataError(f"{csv} is empty (partial download?)")
    if missing:
        raise DataError(f"{dataset} at {path} is incomplete (partial download?): missing {missing}; expected {layout}")
    return path


# per dataset family, the files whose content identifies the data trajdata reads (globs below
# data_dir; "../" climbs): index / metadata files are hashed, large files stamped by size + mtime
_STAMP_GLOBS = {
    "nusc": ["v1.0-*/*.json", "maps/expansion/*.json"],
    "nuplan": ["*/*.db", "../maps/**/*"],
    "lyft": [".zattrs", ".zgroup", "*/.zarray", "../../meta.json", "../../semantic_map/semantic_map.pb"],
    "waymo": ["**/*"],
    "interaction": ["**/*.csv", "**/*.osm"],
}
_HASH_LIMIT = 64 << 20  # files up to 64 MiB are content-hashed


def content_stamp(dataset: str, data_dir: str | Path) -> str:
    """A hash identifying the content of ``dataset`` at ``data_dir``: for every file trajdata
    reads for it (per family, :data:`_STAMP_GLOBS`; every file for an unknown family), its
    relative path and size, and its content hash (files up to 64 MiB: the index and map
    files) or its modification time (larger ones). Unlike the top folder's modification time,
    it changes when any of those files is replaced or edited in place."""
    root = Path(str(data_dir)).expanduser().resolve()
    globs = _STAMP_GLOBS.get(_family(dataset), ["**/*"])
    files: set[Path] = set()
    for g in globs:
        base = root
        while g.startswith("../"):
            base, g = base.parent, g[3:]
        files.update(p for p in base.glob(g) if p.is_file())
    h = hashlib.sha256()
    for p in sorted(files):
        st = p.stat()
        h.update(f"{os.path.relpath(p, root)}\0{st.st_size}\0".encode())
        if st.st_size <= _HASH_LIMIT:
            with open(p, "rb") as f:
                h.update(hashlib.sha256(f.read()).digest())
        else:
            h.update(str(st.st_mtime_ns).encode())
    return h.hexdigest()


def _point_polyline_distance(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Distance of each of ``points [N, 2]`` to the polyline ``poly [M, 2]``."""
    a, b = poly[:-1], poly[1:]
    ab = b - a
    denom = np.maximum((ab**2).sum(-1), 1e-12)
    u = np.clip(((points[:, None] - a[None]) * ab[None]).sum(-1) / denom[None], 0.0, 1.0)
    proj = a[None] + u[..., None] * ab[None]
    return np.linalg.norm(points[:, None] - proj, axis=-1).min(1)


def lanes_from_vector_map(vec_map, default_speed_limit: float, default_lane_width: float, bbox: np.ndarray | None = None) -> RawLanes:
    """A trajdata ``VectorMap``'s road lanes -> :class:`RawLanes` (optionally only the lanes with
    a centre point inside ``bbox = [xmin, ymin, xmax, ymax]``).

    Lane neighbours come from the map's ``adj_lanes_left`` / ``adj_lanes_right`` where it has
    any (INTERACTION's lanelet2 routing graph, Waymo, Lyft, nuPlan fill them; nuScenes does not):
    :attr:`RawLanes.neighbors`, one lane per side (of several, the one whose centre line passes
    nearest this lane's middle point); a neighbour outside the kept lanes is dropped and counted
    (``lane_neighbors_outside_map``). A map without any: ``neighbors = None`` (the store then
    finds neighbours geometrically)."""
    from trajdata.maps.vec_map_elements import MapElementType

    lanes = list(vec_map.elements[MapElementType.ROAD_LANE].values())
    ids, polylines, widths, next_ids, side_ids = [], [], [], [], []
    n_default_width = n_degenerate = 0
    for lane in lanes:
        pts = np.asarray(lane.center.points[:, :2], dtype=np.float64)
        pts = pts[np.isfinite(pts).all(-1)]
        if len(pts) >= 2:
            keep = np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-6])
            pts = pts[keep]
        if len(pts) < 2:
            n_degenerate += 1
            continue
        if bbox is not None:
            inside = (pts[:, 0] >= bbox[0]) & (pts[:, 1] >= bbox[1]) & (pts[:, 0] <= bbox[2]) & (pts[:, 1] <= bbox[3])
            if not inside.any():
                continue
        width = math.nan
        if lane.left_edge is not None and lane.right_edge is not None and len(lane.left_edge.points) >= 2 and len(lane.right_edge.points) >= 2:
            d = _point_polyline_distance(pts, lane.left_edge.points[:, :2]) + _point_polyline_distance(pts, lane.right_edge.points[:, :2])
            width = float(np.median(d))
        if not (math.isfinite(width) and 0.5 <= width <= 15.0):
            width = default_lane_width
            n_default_width += 1
        ids.append(str(lane.id))
        polylines.append(pts)
        widths.append(width)
        next_ids.append(sorted(str(n) for n in lane.next_lanes))
        side_ids.append((sorted(str(n) for n in lane.adj_lanes_left), sorted(str(n) for n in lane.adj_lanes_right)))
    if not ids:
        raise DataError(f"vector map {vec_map.map_id!r} has no road lanes" + (f" inside {np.round(bbox, 1).tolist()}" if bbox is not None else ""))
    index = {lid: i for i, lid in enumerate(ids)}
    successors = [[index[n] for n in nxt if n in index] for nxt in next_ids]
    neighbors, n_nb_out = _map_neighbours(polylines, side_ids, index)
    return RawLanes(
        ids=ids,
        polylines=polylines,
        speed_limit=np.full(len(ids), default_speed_limit, dtype=np.float32),
        width=np.asarray(widths, dtype=np.float32),
        successors=successors,
        fallbacks={
            "lanes_default_speed_limit": len(ids),
            "lanes_default_width": n_default_width,
            "lanes_dropped_degenerate": n_degenerate,
            "lane_neighbors_outside_map": n_nb_out,
        },
        neighbors=neighbors,
    )


def _map_neighbours(polylines: list[np.ndarray], side_ids: list[tuple[list[str], list[str]]],
                    index: dict[str, int]) -> tuple[np.ndarray | None, int]:
    """``([Lr, 2] (left, right) neighbour lane indices, -1 none; or None where the map lists
    no neighbour at all, the number of listed neighbours outside the kept lanes)``."""
    if not any(left or right for left, right in side_ids):
        return None, 0
    out = np.full((len(polylines), 2), -1, dtype=np.int64)
    outside = 0
    for i, sides in enumerate(side_ids):
        mid = polylines[i][len(polylines[i]) // 2][None]
        for side, names in enumerate(sides):
            cand = [index[n] for n in names if n in index and index[n] != i]
            outside += sum(n not in index for n in names)
            if cand:
                out[i, side] = min(cand, key=lambda j: float(_point_polyline_distance(mid, polylines[j])[0]))
    return out, outside


class TrajdataSource:
    """Scenes of any trajdata dataset as raw recordings + lane maps (see module doc).

    Args:
        desired_data: ``{split: [trajdata tags]}``, e.g. ``{test: ["nusc_trainval-val"]}`` (a
            plain list means one split, ``test``). Tags are trajdata's: ``<dataset>-<part>...``.
        data_dirs: ``{dataset: folder}`` as for trajdata (see docs/real_datasets.md).
        dt: time step (s); trajdata resamples each scene to it (integer ratio to the native dt).
        cache_location: trajdata's own preprocessing cache.
        scene_fraction: keep this fraction of each split's scenes (the paper: 0.1 of Lyft val),
            a deterministic choice by a stable hash of the scene name and ``seed``.
        max_scenes: keep at most this many scenes per split (after ``scene_fraction``).
        holdout: ``{split: {"from": other_split, "fraction": f}}``: ``split`` takes the fraction
            ``f`` of ``other_split``'s scenes (at least one, leaving at least one), chosen by
            a stable hash of the scene name and ``seed``; ``other_split`` keeps the rest.
        default_speed_limit, default_lane_width, default_extent: documented fallbacks (counted).
        lane_radius, min_lane_coverage: the map-near-agents check (scenes failing it are dropped).
        map_margin: lanes farther than this (m) outside the bounding box of a split's agents are
            not imported.
        num_workers: trajdata's preprocessing workers.
        name: the config name (``trajdata_nuscenes``), used in messages and as the store name.
    """

    def __init__(
        self,
        desired_data: dict[str, list[str]] | list[str],
        data_dirs: dict[str, str],
        dt: float = 0.5,
        cache_location: str = "~/.unified_data_cache",
        scene_fraction: float | None = None,
        max_scenes: int | None = None,
        holdout: dict | None = None,
        seed: int = 0,
        default_speed_limit: float = 13.89,
        default_lane_width: float = 3.5,
        default_extent: tuple[float, float] | list[float] = (4.5, 1.9),
        lane_radius: float = 20.0,
        min_lane_coverage: float = 0.5,
        map_margin: float = 100.0,
        num_workers: int = 0,
        rebuild_cache: bool = False,
        name: str = "trajdata",
    ) -> None:
        self.config_name = str(name)
        import_trajdata(self.config_name)
        if not hasattr(desired_data, "items"):  # a plain list of tags: one split
            desired_data = {"test": list(desired_data)}
        self.desired_data = {str(k): [str(t) for t in v] for k, v in dict(desired_data).items()}
        if not self.desired_data or any(not v for v in self.desired_data.values()):
            raise DataError(f"desired_data needs at least one trajdata tag per split, got {self.desired_data}")
        if not data_dirs:
            raise DataError("data_dirs is empty: set data.data_dir (see docs/real_datasets.md)")
        self.data_dirs = {str(k): str(Path(str(v)).expanduser()) for k, v in dict(data_dirs).items()}
        for dataset, folder in self.data_dirs.items():
            if dataset.startswith(DATASETS_WITHOUT_MAPS):
                raise DataError(f"{dataset} has no vector map; this project needs lanes (rule predictor, lane inputs)")
            check_data_dir(dataset, folder)
        for split, tags in self.desired_data.items():
            for tag in tags:
                if not set(tag.split("-")) & set(self.data_dirs):
                    raise DataError(f"desired_data[{split!r}] tag {tag!r} names none of the datasets in data_dirs {sorted(self.data_dirs)}")
        self.holdout = {str(k): {"from": str(v["from"]), "fraction": float(v["fraction"])} for k, v in dict(holdout or {}).items()}
        for split, h in self.holdout.items():
            if split in self.desired_data:
                raise DataError(f"holdout split {split!r} is also in desired_data: a split is either loaded or held out")
            if h["from"] not in self.desired_data:
                raise DataError(f"holdout split {split!r} is taken from {h['from']!r}, which desired_data does not define "
                                f"(it has {sorted(self.desired_data)})")
            if not 0 < h["fraction"] < 1:
                raise DataError(f"holdout fraction of split {split!r} must be in (0, 1), got {h['fraction']}")
        self.dt = float(dt)
        self.cache_location = str(Path(cache_location).expanduser())
        if scene_fraction is not None and not 0 < float(scene_fraction) <= 1:
            raise DataError(f"scene_fraction must be in (0, 1], got {scene_fraction}")
        self.scene_fraction = None if scene_fraction is None else float(scene_fraction)
        self.max_scenes = None if max_scenes is None else int(max_scenes)
        self.seed = int(seed)
        self.default_speed_limit = float(default_speed_limit)
        self.default_lane_width = float(default_lane_width)
        self.default_extent = (float(default_extent[0]), float(default_extent[1]))
        self.lane_radius = float(lane_radius)
        self.min_lane_coverage = float(min_lane_coverage)
        self.map_margin = float(map_margin)
        self.num_workers = int(num_workers)
        self.rebuild_cache = bool(rebuild_cache)

    @property
    def name(self) -> str:
        return self.config_name

    def describe(self) -> dict:
        import trajdata

        return {
            "source": "trajdata",
            "trajdata_version": getattr(trajdata, "__version__", "1.4.0"),
            "desired_data": {k: sorted(v) for k, v in sorted(self.desired_data.items())},
            "holdout": {k: v for k, v in sorted(self.holdout.items())},
            "data_dirs": {k: [str(Path(v).resolve()), content_stamp(k, v)] for k, v in sorted(self.data_dirs.items())},
            "dt": self.dt,
            "scene_fraction": self.scene_fraction,
            "max_scenes": self.max_scenes,
            "seed": self.seed,
            "default_speed_limit": self.default_speed_limit,
            "default_lane_width": self.default_lane_width,
            "default_extent": list(self.default_extent),
            "lane_radius": self.lane_radius,
            "min_lane_coverage": self.min_lane_coverage,
            "map_margin": self.map_margin,
        }

    # ------------------------------------------------------------------ trajdata calls
    def _dataset(self, tags: list[str]):
        from trajdata import UnifiedDataset

        dirs = {k: v for k, v in self.data_dirs.items() if any(k in t.split("-") for t in tags)}
        try:
            return UnifiedDataset(
                desired_data=tags,
                centric="scene",
                desired_dt=self.dt,
                incl_vector_map=False,  # maps are read per location below (see MapAPI)
                require_map_cache=True,
                data_dirs=dirs,
                cache_location=self.cache_location,
                rebuild_cache=self.rebuild_cache,
                num_workers=self.num_workers,
                verbose=False,
            )
        except ModuleNotFoundError as exc:
            pkg = _DATASET_PACKAGES.get((exc.name or "").split(".")[0], exc.name)
            raise DataError(
                f"trajdata needs the package {pkg} to read {sorted(dirs)} (missing module {exc.name!r}); "
                "install it into the trajdata environment, see docs/real_datasets.md"
            ) from None
        except DataError:
            raise
        except Exception as exc:  # trajdata / devkits raise assorted errors on bad data
            where = "; ".join(f"{k} at {v} (expected {_LAYOUT[_family(k)]})" for k, v in dirs.items())
            raise DataError(
                f"trajdata could not load {tags} from {where}: {type(exc).__name__}: {exc} "
                "(unknown split tag, or a partially downloaded / extracted dataset?)"
            ) from exc

    def _select(self, names: list[str]) -> list[int]:
        idx = list(range(len(names)))
        if self.scene_fraction is not None and self.scene_fraction < 1:
            keyed = sorted(idx, key=lambda i: zlib.crc32(f"{self.seed}:{names[i]}".encode()))
            idx = sorted(keyed[: max(1, int(round(self.scene_fraction * len(idx))))])
        if self.max_scenes is not None:
            idx = idx[: self.max_scenes]
        return idx

    def _scene_recording(self, dataset, scene) -> RawRecording | None:
        cache = dataset.cache_class(dataset.cache_path, scene, None)
        df = cache.scene_data_df
        agents = list(scene.agents or [])
        if not agents or len(df) == 0:
            return None
        T = int(scene.length_timesteps)
        A = len(agents)
        col = {c: i for i, c in enumerate(df.columns)}
        values = df.to_numpy(dtype=np.float64)
        agent_of = {a.name: j for j, a in enumerate(agents)}
        ids = df.index.get_level_values(0)
        ts = df.index.get_level_values(1).to_numpy(dtype=np.int64)
        a_idx = np.array([agent_of.get(str(n), -1) for n in ids], dtype=np.int64)
        ok = (a_idx >= 0) & (ts >= 0) & (ts < T)
        xy = np.full((T, A, 2), np.nan, dtype=np.float64)  # float64: the store subtracts a per-map offset
        heading = np.full((T, A), np.nan, dtype=np.float32)
        speed = np.full((T, A), np.nan, dtype=np.float32)
        x, y = values[:, col["x"]], values[:, col["y"]]
        if "heading" in col:
            h = values[:, col["heading"]]
        else:
            h = np.arctan2(values[:, col["sin_heading"]], values[:, col["cos_heading"]])
        v = np.hypot(values[:, col["vx"]], values[:, col["vy"]])
        has_pos = np.isfinite(x) & np.isfinite(y)
        no_heading = ok & has_pos & ~np.isfinite(h)
        ok &= has_pos & np.isfinite(h)
        xy[ts[ok], a_idx[ok], 0] = x[ok]
        xy[ts[ok], a_idx[ok], 1] = y[ok]
        heading[ts[ok], a_idx[ok]] = np.angle(np.exp(1j * h[ok]))
        speed[ts[ok], a_idx[ok]] = np.nan_to_num(v[ok])
        # a track's first frame: trajdata's loaders derive that speed from the next frame (nuScenes,
        # Lyft: a forward difference), i.e. from the future: leave it unknown
        present_t = np.isfinite(xy).all(-1)
        start = present_t.copy()
        start[1:] &= ~present_t[:-1]
        speed[start] = np.nan
        agent_type = np.array([_TYPE_MAP.get(a.type.name, OTHER) for a in agents], dtype=np.int8)
        extent = np.empty((A, 2), dtype=np.float32)
        default_extent = np.zeros(A, dtype=bool)
        for j, a in enumerate(agents):
            length = width = math.nan
            if hasattr(a.extent, "length"):
                length, width = float(a.extent.length), float(a.extent.width)
            elif "length" in col and "width" in col:
                rows = a_idx == j
                length = float(np.nanmedian(values[rows, col["length"]])) if rows.any() else math.nan
                width = float(np.nanmedian(values[rows, col["width"]])) if rows.any() else math.nan
            if not (math.isfinite(length) and length > 0 and math.isfinite(width) and width > 0):
                default_extent[j] = True
                length, width = self.default_extent
            extent[j] = (length, width)
        present = np.isfinite(xy).all(-1).any(0)
        if not present.any():
            return None
        keep = np.flatnonzero(present)
        return RawRecording(
            name=f"{scene.env_name}/{scene.name}",
            dt=self.dt,
            t0=0.0,
            agent_ids=[agents[j].name for j in keep],
            agent_type=agent_type[keep],
            extent=extent[keep],
            xy=xy[:, keep],
            heading=heading[:, keep],
            speed=speed[:, keep],
            map_name=f"{scene.env_name}:{scene.location}",
            counts={"agents_default_extent": int(default_extent[keep].sum()), "track_steps_without_heading": int(no_heading.sum()),
                    "track_start_speeds_unknown": int(start[:, keep].sum())},
        )

    def _load_map(self, dataset, map_name: str, bbox: np.ndarray) -> RawLanes:
        from trajdata.maps.map_api import MapAPI

        try:
            vec_map = MapAPI(dataset.cache_path).get_map(
                map_name, incl_road_lanes=True, incl_road_areas=False, incl_ped_crosswalks=False, incl_ped_walkways=False
            )
        except (FileNotFoundError, OSError) as exc:
            env = map_name.split(":")[0]
            raise DataError(
                f"trajdata has no cached vector map {map_name!r} ({exc}); the map files of {env} at "
                f"{self.data_dirs.get(env)} are missing or incomplete (expected {_LAYOUT[_family(env)]})"
            ) from None
        return lanes_from_vector_map(vec_map, self.default_speed_limit, self.default_lane_width, bbox)

    def build(self) -> dict[str, SplitData]:
        out: dict[str, SplitData] = {}
        for split, tags in self.desired_data.items():
            dataset = self._dataset(tags)
            n = dataset.num_scenes()
            if n == 0:
                raise DataError(f"split {split!r}: trajdata found no scenes for {tags} in {self.data_dirs}")
            scenes = [dataset.get_scene(i) for i in range(n)]
            for sc in scenes:
                native = float(getattr(getattr(sc, "env_metadata", None), "dt", self.dt))
                if self.dt < native - 1e-9:
                    raise DataError(f"split {split!r}: dt = {self.dt:g} s is below {sc.env_name}'s native step {native:g} s: trajdata "
                                    "would interpolate between recorded frames (inputs from later frames); use a multiple of it")
            chosen = self._select([s.name for s in scenes])
            from tqdm.auto import tqdm

            recordings = [r for r in (self._scene_recording(dataset, scenes[i]) for i in
                                      tqdm(chosen, desc=f"import {self.config_name} {split}", unit="scene", mininterval=1.0, disable=None))
                          if r is not None]
            if not recordings:
                raise DataError(f"split {split!r}: the scenes of {tags} have no agents")
            maps: dict[str, RawLanes] = {}
            for map_name in sorted({r.map_name for r in recordings}):
                pts = np.concatenate([r.xy[np.isfinite(r.xy).all(-1)] for r in recordings if r.map_name == map_name], 0)
                lo, hi = pts.min(0) - self.map_margin, pts.max(0) + self.map_margin
                try:
                    maps[map_name] = self._load_map(dataset, map_name, np.concatenate([lo, hi]))
                except DataError as exc:
                    if "inside" not in str(exc):
                        raise
                    raise DataError(
                        f"split {split!r}: {exc} (within {self.map_margin:g} m of the agents of {tags}): the map has no "
                        "lanes near the agents (wrong map, or tracks and map in different frames?)"
                    ) from None
            kept = []
            for r in recordings:
                if lane_coverage(r.xy, maps[r.map_name], self.lane_radius) >= self.min_lane_coverage:
                    kept.append(r)
            if not kept:
                raise DataError(
                    f"split {split!r}: the map has no lanes near the agents of any scene of {tags} (fewer than "
                    f"{100 * self.min_lane_coverage:.0f}% of positions within {self.lane_radius:g} m of a lane of "
                    f"{sorted(maps)}): the map does not match the tracks"
                )
            for r in kept:
                r.counts["scenes_dropped_no_lanes"] = 0
                r.validate()
            kept[0].counts["scenes_dropped_no_lanes"] = len(recordings) - len(kept)
            out[split] = SplitData(kept, {m: maps[m] for m in sorted({r.map_name for r in kept})})
        for split, h in sorted(self.holdout.items()):
            out[h["from"]], out[split] = self._hold_out(out[h["from"]], h["fraction"], split, h["from"])
        return out

    def _hold_out(self, data: SplitData, fraction: float, split: str, source: str) -> tuple[SplitData, SplitData]:
        """Partition ``data``'s recordings: ``fraction`` of them (by a stable hash of the scene
        name and ``seed``, at least one) for ``split``, the rest (at least one) stay."""
        recs = data.recordings
        if len(recs) < 2:
            raise DataError(f"holdout split {split!r} needs at least 2 scenes in {source!r}, which has {len(recs)}")
        keyed = sorted(range(len(recs)), key=lambda i: zlib.crc32(f"{self.seed}:holdout:{recs[i].name}".encode()))
        k = min(max(1, int(round(fraction * len(recs)))), len(recs) - 1)
        held = set(keyed[:k])
        dropped = sum(r.counts.get("scenes_dropped_no_lanes", 0) for r in recs)  # reported once, with the source split
        parts = []
        for take in (False, True):
            rs = [r for i, r in enumerate(recs) if (i in held) == take]
            for r in rs:
                r.counts["scenes_dropped_no_lanes"] = 0
            rs[0].counts["scenes_dropped_no_lanes"] = 0 if take else dropped
            parts.append(SplitData(rs, {m: data.maps[m] for m in sorted({r.map_name for r in rs})}))
        return parts[0], parts[1]
