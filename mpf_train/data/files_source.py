"""Bring-your-own-data: tracks and lanes as Parquet files (``data=files data.path=...``).

The format (columns, dtypes, units, splits) is specified in ``docs/data_format.md``; every
file is validated on load (:mod:`mpf_train.data.validate_files`) with errors that name the file,
column and row. Layout of ``path``:

- a folder with ``tracks.parquet`` and ``lanes.parquet``; splits come from the tracks'
  ``split`` column, else from ``split_fractions`` (by a stable hash of the recording id), else
  every recording goes to ``default_split``;
- or a folder with one sub-folder per split (``train/tracks.parquet``, ``val/tracks.parquet``,
  ...) and either one shared ``lanes.parquet`` at the top or one per split folder (not both
  layouts in one folder; a recording in two split folders is an error naming both).

Split names must be among ``allowed_splits``. Recordings are handed to the store with float64
positions, dense (:class:`RawRecording`) or, where mostly empty as frames x agents, one row per
agent-step (:class:`SparseRecording`); speeds missing in the file are backward differences,
never from later rows.
"""
from __future__ import annotations

import zlib
from pathlib import Path

import numpy as np

from models.batch import VEHICLE
from mpf_train.data.raw import DataError, RawLanes, RawRecording, SparseRecording, SplitData
from mpf_train.data.validate_files import (
    TrackColumns,
    coverage_error,
    group_median,
    lane_coverage_by_group,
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
        allowed_splits: the split names a file may use (folders, ``split`` column,
            ``split_fractions``, ``default_split``); others are an error (a typo would otherwise
            make a split the data module never reads).
        time_tol: a timestamp may be this fraction of the time step off its frame (jitter).
        max_time_gap: s; a recording with no row for longer is an error (a stray timestamp).
        max_dense_factor: a recording whose frames x agents exceed this multiple of its rows is
            an error (its dense arrays would blow up memory).
        max_lane_gap: m; lanes this far from the rest of their map are an error (e.g. one lane
            in degrees in a metric map; the lane grid covers the map's bounding box).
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
        allowed_splits: tuple[str, ...] | list[str] = ("train", "val", "test"),
        time_tol: float = 0.25,
        max_time_gap: float = 300.0,
        max_dense_factor: float = 1000.0,
        max_lane_gap: float = 5000.0,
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
        self.allowed_splits = tuple(str(v) for v in allowed_splits)
        self.time_tol = float(time_tol)
        self.max_time_gap = float(max_time_gap)
        self.max_dense_factor = float(max_dense_factor)
        self.max_lane_gap = float(max_lane_gap)
        if not 0 < self.time_tol < 0.5:
            raise DataError(f"time_tol must be in (0, 0.5) (a fraction of the time step), got {self.time_tol}")
        if self.split_fractions is not None:
            self._check_split_names(self.split_fractions, "data.source.split_fractions")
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
        subs = sorted(p for p in self.path.iterdir() if p.is_dir() and (p / TRACKS_FILE).is_file())
        if top_tracks.is_file():
            if subs:
                raise DataError(
                    f"{self.path}: both a top-level {TRACKS_FILE} and split folders with their own {TRACKS_FILE} "
                    f"({[p.name for p in subs]}): use one layout (the top-level file would hide the folders)"
                )
            if not top_lanes.is_file():
                raise DataError(f"{top_lanes} not found (lanes for {top_tracks}; see docs/data_format.md)")
            return {None: (top_tracks, top_lanes)}
        out: dict[str | None, tuple[Path, Path]] = {}
        for sub in subs:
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
            "allowed_splits": list(self.allowed_splits),
            "time_tol": self.time_tol,
            "max_time_gap": self.max_time_gap,
            "max_dense_factor": self.max_dense_factor,
            "max_lane_gap": self.max_lane_gap,
            "layout_version": 2,  # frames by rounding to a snapped step; causal speed fill
        }

    # ------------------------------------------------------------------ build
    def build(self) -> dict[str, SplitData]:
        layout = self.layout()
        folder_splits = [s for s in layout if s is not None]
        self._check_split_names(folder_splits, f"split folder(s) of {self.path}")
        out: dict[str, SplitData] = {}
        lanes_cache: dict[Path, dict[str, RawLanes]] = {}
        seen: dict[str, tuple[str, np.ndarray]] = {}  # split folder -> its recording names
        for split, (tracks_path, lanes_path) in layout.items():
            if lanes_path not in lanes_cache:
                lanes_cache[lanes_path] = validate_lanes(
                    read_table(lanes_path, "lanes"), lanes_path, self.default_speed_limit, self.default_lane_width,
                    max_lane_gap=self.max_lane_gap,
                )
            maps = lanes_cache[lanes_path]
            cols = validate_tracks(
                read_table(tracks_path, "tracks"), tracks_path, time_tol=self.time_tol,
                max_time_gap=self.max_time_gap, max_dense_factor=self.max_dense_factor,
            )
            ratio = self.dt / cols.dt
            if abs(ratio - round(ratio)) > 1e-4 * max(ratio, 1.0) or round(ratio) < 1:
                raise DataError(
                    f"{tracks_path}: the files' time step is {cols.dt:g} s; dt={self.dt:g} s must be an integer multiple of it"
                )
            missing = sorted(set(cols.maps) - set(maps))
            if missing:
                raise DataError(f"{tracks_path}: map(s) {missing} are not in {lanes_path} (it has {sorted(maps)})")
            if cols.splits is not None and split is None:
                self._check_split_names(cols.splits, f"{tracks_path}: column 'split'")
            elif split is None and self.split_fractions is None:
                self._check_split_names([self.default_split], "data.source.default_split")
            if split is not None:
                names = cols.recordings.astype(str)
                for other, (other_path, other_names) in seen.items():
                    both = np.intersect1d(names, other_names)
                    if len(both):
                        raise DataError(
                            f"recording {str(both[0])!r} is in two split folders, {other_path} and {tracks_path} "
                            f"({len(both)} recording(s) in both: {[str(b) for b in both[:5]]}); a recording belongs to one split"
                        )
                seen[split] = (tracks_path, names)
            self._check_coverage(cols, maps, tracks_path)
            for rec_split, rec in self._recordings(cols, int(round(ratio)), split, tracks_path):
                data = out.setdefault(rec_split, SplitData([], {}))
                data.recordings.append(rec)
                data.maps[rec.map_name] = maps[rec.map_name]
        return out

    def _check_split_names(self, names, where: str) -> None:
        bad = sorted({str(n) for n in names} - set(self.allowed_splits))
        if bad:
            raise DataError(
                f"{where}: split name(s) {bad} are not among the splits {list(self.allowed_splits)} that the data module "
                "uses: rename them, or list them in data.source.allowed_splits (and name them in data.split_names.train_split / "
                "val_split / test_split)"
            )

    def _check_coverage(self, cols: TrackColumns, maps: dict[str, RawLanes], path: Path) -> None:
        """Every recording has >= min_lane_coverage of its rows near a lane of its map (one
        vectorised pass per map; the map's cells are computed once)."""
        R = cols.num_recordings
        row_map = cols.rec_map[cols.rec]
        for mi, m in enumerate(cols.maps):
            sel = row_map == mi
            if not sel.any():
                continue
            frac = lane_coverage_by_group(np.stack((cols.x[sel], cols.y[sel]), -1), cols.rec[sel], R, maps[m], self.lane_radius)
            bad = np.flatnonzero((cols.rec_map == mi) & (frac < self.min_lane_coverage))
            if len(bad):
                r = int(bad[0])
                exc = coverage_error(str(cols.recordings[r]), float(frac[r]), m, self.lane_radius, self.min_lane_coverage)
                raise DataError(f"{path}: {exc}" + (f" ({len(bad)} recording(s) fail)" if len(bad) > 1 else ""))

    def _split_of(self, recording: str, rows_split: str | None, folder_split: str | None) -> str:
        if folder_split is not None:
            return folder_split
        if rows_split is not None:
            return rows_split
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
        """One recording per recording of ``cols``: a dense :class:`RawRecording` (``xy`` float64
        ``[T, A, 2]``), or a :class:`SparseRecording` (one row per agent-step) where frames x
        agents would be more than twice its rows, so memory stays linear in the rows. Everything
        per row or per agent is computed over the whole file at once; the loop over recordings
        only slices (and, for dense ones, scatters) each recording's rows."""
        N, G, R = len(cols.t), len(cols.group_start) - 1, cols.num_recordings
        # speed where the file has none: backward difference over one native frame (causal);
        # a track's first row (or the first after a gap) stays NaN = unknown (never from later rows)
        speed = cols.speed.copy() if cols.speed is not None else np.full(N, np.nan)
        need = ~np.isfinite(speed)
        n_derived = n_unknown = np.zeros(R, dtype=np.int64)
        if need.any():
            back = np.zeros(N, dtype=bool)
            back[1:] = (cols.group[1:] == cols.group[:-1]) & (cols.frame[1:] - cols.frame[:-1] == 1)
            v = np.full(N, np.nan)
            v[1:] = np.hypot(np.diff(cols.x), np.diff(cols.y)) / cols.dt
            fill = need & back
            speed[fill] = v[fill]
            n_derived = np.bincount(cols.rec[fill], minlength=R)
            n_unknown = np.bincount(cols.rec[need & ~back], minlength=R)
        # per-agent constants: type (constant, checked), extent (median of the given values)
        first_row = cols.group_start[:-1]
        agent_type = cols.agent_type[first_row] if cols.agent_type is not None else np.full(G, VEHICLE, dtype=np.int8)
        n_agents = np.diff(cols.rec_group_start)
        n_type_default = n_agents if cols.agent_type is None else np.zeros(R, dtype=np.int64)
        ext = np.full((G, 2), np.nan)
        for j, col in enumerate((cols.length, cols.width)):
            if col is not None:
                fin = np.isfinite(col)
                ext[:, j] = group_median(col[fin], cols.group[fin], G)
        defaulted = ~np.isfinite(ext).all(-1)
        ext = np.where(np.isfinite(ext), ext, np.asarray(self.default_extent)[None]).astype(np.float32)
        n_extent_default = np.bincount(cols.group_rec[defaulted], minlength=R)
        # subsample to the store's dt: every stride-th native frame from the recording's first
        keep = cols.frame % stride == 0
        kg, kf, kr = cols.group[keep], cols.frame[keep] // stride, cols.rec[keep]
        kx, ky, kh, ks = cols.x[keep], cols.y[keep], cols.heading[keep], speed[keep]
        kstart = np.searchsorted(kr, np.arange(R + 1))
        rec_split = None if cols.rec_split is None else [cols.splits[i] for i in cols.rec_split]
        for r in range(R):
            sl = slice(kstart[r], kstart[r + 1])
            g = kg[sl]
            present = g[np.concatenate(([True], g[1:] != g[:-1]))]  # rows are sorted by agent
            ai = np.searchsorted(present, g)
            fr = kf[sl]
            T, A = int(fr.max()) + 1, len(present)
            name = str(cols.recordings[r])
            split = self._split_of(name, None if rec_split is None else rec_split[r], folder_split)
            meta = dict(
                name=name, dt=self.dt, t0=float(cols.t0[r]), agent_ids=[str(a) for a in cols.agent_names[present]],
                agent_type=agent_type[present], extent=ext[present], map_name=cols.maps[int(cols.rec_map[r])],
                counts={
                    "agents_default_extent": int(n_extent_default[r]),
                    "agents_default_type": int(n_type_default[r]),
                    "track_rows_speed_from_positions": int(n_derived[r]),
                    "track_rows_speed_unknown": int(n_unknown[r]),
                    "agents_without_rows_on_dt_grid": int(n_agents[r] - A),
                },
            )
            if T * A > 2 * len(g):  # mostly empty as frames x agents: one row per agent-step
                rec = SparseRecording(
                    num_frames=T, frame=fr.astype(np.int64), agent=ai.astype(np.int64),
                    xy=np.stack((kx[sl], ky[sl]), -1), heading=kh[sl].astype(np.float32),
                    speed=ks[sl].astype(np.float32), **meta,
                )
            else:  # positions stay float64 (world coordinates may be UTM; the store offsets them)
                xy = np.full((T, A, 2), np.nan, dtype=np.float64)
                heading = np.full((T, A), np.nan, dtype=np.float32)
                spd = np.full((T, A), np.nan, dtype=np.float32)
                xy[fr, ai, 0] = kx[sl]
                xy[fr, ai, 1] = ky[sl]
                heading[fr, ai] = kh[sl]
                spd[fr, ai] = ks[sl]
                rec = RawRecording(xy=xy, heading=heading, speed=spd, **meta)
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
