"""Bring-your-own-data: tracks and lanes as Parquet files (``data=files data.path=...``).

The format (columns, dtypes, units, splits) is specified in ``docs/data_format.md``; every
file is validated on load (:mod:`mpf_train.data.validate_files`) with errors that name the file,
column and row. Layout of ``path``:

- a folder with ``tracks.parquet`` and ``lanes.parquet``; splits come from the tracks'
  ``split`` column, else from ``split_fractions`` (by a stable hash of the recording id), else
  every recording goes to ``default_split``;
- or a folder with one sub-folder per split (``train/tracks.parquet``, ``val/tracks.parquet``,
  ...) and either one shared ``lanes.parquet`` at the top or one per split folder.
"""
from __future__ import annotations

import zlib
from pathlib import Path

import numpy as np

from models.batch import AGENT_TYPES, VEHICLE
from mpf_train.data.raw import DataError, RawLanes, RawRecording, SplitData
from mpf_train.data.validate_files import (
    TrackColumns,
    check_lanes_near_agents,
    read_table,
    validate_lanes,
    validate_tracks,
)

TRACKS_FILE = "tracks.parquet"
LANES_FILE = "lanes.parquet"


def _stamp(p: Path) -> list:
    st = p.stat()
    return [str(p.resolve()), st.st_size, st.st_mtime_ns]


class FilesSource:
    """Tracks + lanes from Parquet files (see module doc and ``docs/data_format.md``).

    Args:
        path: the data folder.
        dt: time step of the recordings handed to the store (s); must be an integer multiple of
            the files' time step (tracks are subsampled, never interpolated).
        default_split: split of every recording when there is neither a ``split`` column nor
            split folders nor ``split_fractions``.
        split_fractions: e.g. ``{train: 0.8, val: 0.1, test: 0.1}``: recordings are assigned by a
            stable hash of their id (adding recordings never moves existing ones).
        default_extent: (length, width) in m for agents without ``length`` / ``width`` (counted
            as ``agents_default_extent``).
        default_speed_limit, default_lane_width: for lanes without them (counted).
        lane_radius, min_lane_coverage: every recording must have at least this fraction of its
            agent positions within about ``lane_radius`` m of a lane of its map.
    """

    def __init__(
        self,
        path: str | Path,
        dt: float = 0.5,
        default_split: str = "test",
        split_fractions: dict[str, float] | None = None,
        default_extent: tuple[float, float] | list[float] = (4.5, 1.9),
        default_speed_limit: float = 13.89,
        default_lane_width: float = 3.5,
        lane_radius: float = 20.0,
        min_lane_coverage: float = 0.5,
        name: str | None = None,
    ) -> None:
        self.path = Path(path).expanduser()
        self.dt = float(dt)
        self.default_split = str(default_split)
        self.split_fractions = dict(split_fractions) if split_fractions else None
        if self.split_fractions is not None:
            total = sum(float(v) for v in self.split_fractions.values())
            if any(float(v) < 0 for v in self.split_fractions.values()) or abs(total - 1.0) > 1e-6:
                raise DataError(f"split_fractions must be >= 0 and sum to 1, got {self.split_fractions}")
        self.default_extent = (float(default_extent[0]), float(default_extent[1]))
        if min(self.default_extent) <= 0:
            raise DataError(f"default_extent must be > 0, got {self.default_extent}")
        self.default_speed_limit = float(default_speed_limit)
        self.default_lane_width = float(default_lane_width)
        self.lane_radius = float(lane_radius)
        self.min_lane_coverage = float(min_lane_coverage)
        self._name = name
        if not self.path.is_dir():
            raise DataError(f"data.path {self.path} is not a folder (expected {TRACKS_FILE} + {LANES_FILE}, or split folders; see docs/data_format.md)")

    @property
    def name(self) -> str:
        return self._name or f"files-{self.path.resolve().name}"

    # ------------------------------------------------------------------ layout
    def layout(self) -> dict[str | None, tuple[Path, Path]]:
        """``{split or None: (tracks file, lanes file)}``; ``None`` = splits from the file."""
        top_tracks, top_lanes = self.path / TRACKS_FILE, self.path / LANES_FILE
        if top_tracks.is_file():
            if not top_lanes.is_file():
                raise DataError(f"{top_lanes} not found (lanes for {top_tracks}; see docs/data_format.md)")
            return {None: (top_tracks, top_lanes)}
        out: dict[str | None, tuple[Path, Path]] = {}
        for sub in sorted(p for p in self.path.iterdir() if p.is_dir()):
            if (sub / TRACKS_FILE).is_file():
                lanes = sub / LANES_FILE if (sub / LANES_FILE).is_file() else top_lanes
                if not lanes.is_file():
                    raise DataError(f"no lanes for {sub / TRACKS_FILE}: neither {sub / LANES_FILE} nor {top_lanes} exists")
                out[sub.name] = (sub / TRACKS_FILE, lanes)
        if not out:
            raise DataError(
                f"{self.path}: found neither {TRACKS_FILE} nor <split>/{TRACKS_FILE} (see docs/data_format.md)"
            )
        return out

    def describe(self) -> dict:
        files = sorted({str(p): _stamp(p) for pair in self.layout().values() for p in pair}.values())
        return {
            "source": "files",
            "path": str(self.path.resolve()),
            "files": files,
            "dt": self.dt,
            "default_split": self.default_split,
            "split_fractions": self.split_fractions,
            "default_extent": list(self.default_extent),
            "default_speed_limit": self.default_speed_limit,
            "default_lane_width": self.default_lane_width,
            "lane_radius": self.lane_radius,
            "min_lane_coverage": self.min_lane_coverage,
        }

    # ------------------------------------------------------------------ build
    def build(self) -> dict[str, SplitData]:
        out: dict[str, SplitData] = {}
        lanes_cache: dict[Path, dict[str, RawLanes]] = {}
        for split, (tracks_path, lanes_path) in self.layout().items():
            if lanes_path not in lanes_cache:
                lanes_cache[lanes_path] = validate_lanes(
                    read_table(lanes_path, "lanes"), lanes_path, self.default_speed_limit, self.default_lane_width
                )
            maps = lanes_cache[lanes_path]
            cols = validate_tracks(read_table(tracks_path, "tracks"), tracks_path)
            ratio = self.dt / cols.dt
            if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
                raise DataError(
                    f"{tracks_path}: the files' time step is {cols.dt:g} s; dt={self.dt:g} s must be an integer multiple of it"
                )
            missing = sorted({str(m) for m in cols.map} - set(maps))
            if missing:
                raise DataError(f"{tracks_path}: map(s) {missing} are not in {lanes_path} (it has {sorted(maps)})")
            for rec_split, rec in self._recordings(cols, int(round(ratio)), split, tracks_path):
                check_lanes_near_agents(rec.name, rec.xy, maps[rec.map_name], rec.map_name, self.lane_radius, self.min_lane_coverage)
                data = out.setdefault(rec_split, SplitData([], {}))
                data.recordings.append(rec)
                data.maps[rec.map_name] = maps[rec.map_name]
        return out

    def _split_of(self, recording: str, rows_split: np.ndarray | None, folder_split: str | None) -> str:
        if folder_split is not None:
            return folder_split
        if rows_split is not None:
            return str(rows_split[0])
        if self.split_fractions is not None:
            u = zlib.crc32(recording.encode()) / 2**32
            acc = 0.0
            for name, frac in self.split_fractions.items():
                acc += float(frac)
                if u < acc:
                    return name
            return list(self.split_fractions)[-1]
        return self.default_split

    def _recordings(self, cols: TrackColumns, stride: int, folder_split: str | None, path: Path):
        rec_names = cols.recording.astype(str)
        boundaries = np.flatnonzero(rec_names[1:] != rec_names[:-1]) + 1
        starts = np.concatenate([[0], boundaries])
        ends = np.concatenate([boundaries, [len(rec_names)]])
        type_index = {name: i for i, name in enumerate(AGENT_TYPES)}
        for s, e in zip(starts, ends):
            name = rec_names[s]
            sl = slice(s, e)
            t = cols.t[sl]
            t0 = float(t.min())
            frame_native = np.round((t - t0) / cols.dt).astype(np.int64)
            agents_all = cols.agent[sl].astype(str)
            a_names, a_idx = np.unique(agents_all, return_inverse=True)
            # native-rate speed where the file has none: backward difference (forward at a track start)
            speed = cols.speed[sl].copy() if cols.speed is not None else np.full(e - s, np.nan)
            need = ~np.isfinite(speed)
            n_speed_derived = 0
            if need.any():
                x, y = cols.x[sl], cols.y[sl]
                same = (a_idx[1:] == a_idx[:-1]) & (frame_native[1:] - frame_native[:-1] == 1)
                v = np.hypot(np.diff(x), np.diff(y)) / cols.dt
                back = np.full(e - s, np.nan)
                back[1:][same] = v[same]
                fwd = np.full(e - s, np.nan)
                fwd[:-1][same] = v[same]
                derived = np.where(np.isfinite(back), back, fwd)
                derived = np.where(np.isfinite(derived), derived, 0.0)
                speed = np.where(need, derived, speed)
                n_speed_derived = int(need.sum())
            keep = frame_native % stride == 0
            frame = frame_native[keep] // stride
            ai = a_idx[keep]
            # agents with no row on the coarse grid vanish; re-index the rest
            present_agents = np.unique(ai)
            remap = np.full(len(a_names), -1)
            remap[present_agents] = np.arange(len(present_agents))
            ai = remap[ai]
            T, A = int(frame.max()) + 1, len(present_agents)
            xy = np.full((T, A, 2), np.nan, dtype=np.float32)
            heading = np.full((T, A), np.nan, dtype=np.float32)
            spd = np.full((T, A), np.nan, dtype=np.float32)
            xy[frame, ai, 0] = cols.x[sl][keep]
            xy[frame, ai, 1] = cols.y[sl][keep]
            heading[frame, ai] = cols.heading[sl][keep]
            spd[frame, ai] = speed[keep]
            # per-agent constants: type (first row), extent (median of the given values)
            agent_type = np.full(A, VEHICLE, dtype=np.int8)
            extent = np.empty((A, 2), dtype=np.float32)
            n_type_default = n_extent_default = 0
            rows_of = [np.flatnonzero(a_idx == a) for a in present_agents]
            for j, rows in enumerate(rows_of):
                if cols.agent_type is not None:
                    agent_type[j] = type_index[str(cols.agent_type[sl][rows[0]])]
                else:
                    n_type_default += 1
                ext = []
                for col in (cols.length, cols.width):
                    vals = col[sl][rows] if col is not None else np.array([])
                    vals = vals[np.isfinite(vals)]
                    ext.append(float(np.median(vals)) if len(vals) else np.nan)
                if not np.all(np.isfinite(ext)):
                    n_extent_default += 1
                    ext = [v if np.isfinite(v) else d for v, d in zip(ext, self.default_extent)]
                extent[j] = ext
            rows_split = cols.split[sl] if cols.split is not None else None
            split = self._split_of(name, rows_split, folder_split)
            rec = RawRecording(
                name=name,
                dt=self.dt,
                t0=t0,
                agent_ids=[str(a_names[a]) for a in present_agents],
                agent_type=agent_type,
                extent=extent,
                xy=xy,
                heading=heading,
                speed=spd,
                map_name=str(cols.map[s]),
                counts={
                    "agents_default_extent": n_extent_default,
                    "agents_default_type": n_type_default,
                    "track_rows_speed_from_positions": n_speed_derived,
                },
            )
            try:
                rec.validate()
            except DataError as exc:
                raise DataError(f"{path}: {exc}") from exc
            yield split, rec


def write_files(path: str | Path, tracks: dict[str, list], lanes: dict[str, list]) -> None:
    """Write ``tracks`` / ``lanes`` (column name -> list of values, see ``docs/data_format.md``)
    as ``path/tracks.parquet`` and ``path/lanes.parquet``: a helper for converters and tests."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    lane_types = {"x": pa.list_(pa.float64()), "y": pa.list_(pa.float64()), "successors": pa.list_(pa.string())}
    pq.write_table(pa.table(tracks), path / TRACKS_FILE)
    pq.write_table(pa.table({k: pa.array(v, type=lane_types.get(k)) for k, v in lanes.items()}), path / LANES_FILE)
