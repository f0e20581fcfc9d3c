"""Validation of user track / lane files (the ``data=files`` format, see ``docs/data_format.md``)
and map sanity checks shared by the real-data sources.

Every check raises :class:`~mpf_train.data.raw.DataError` with a message that names the file,
the column and the first offending row or key, so a user can fix the file without reading code.

All checks are vectorised group-bys over the rows (sorts, ``np.*.reduceat``, ``np.bincount``):
the cost is ``O(rows log rows)``, whatever the number of recordings, agents or maps.
"""
from __future__ import annotations

import math
import weakref
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from models.batch import AGENT_TYPES
from mpf_train.data.raw import DataError, RawLanes

# ------------------------------------------------------------------------------ schema
# (column, kind, unit / meaning); kind: "str" (string, integers accepted and cast), "float",
# "float?" (nullable float), "list<float>", "list<str>".
TRACK_COLUMNS: dict[str, tuple[str, str]] = {
    "recording": ("str", "recording / scene id"),
    "map": ("str", "name of the lane map (the `map` column of the lanes file)"),
    "agent": ("str", "agent id, unique within its recording"),
    "t": ("float", "timestamp, seconds"),
    "x": ("float", "agent centre, metres (world frame)"),
    "y": ("float", "agent centre, metres (world frame)"),
    "heading": ("float", "radians, counter-clockwise from world +x"),
}
TRACK_OPTIONAL: dict[str, tuple[str, str]] = {
    "speed": ("float?", "m/s (absent or null: computed from positions, counted)"),
    "agent_type": ("str", f"one of {', '.join(AGENT_TYPES)} (absent: vehicle, counted)"),
    "length": ("float?", "metres (absent or null: default_extent, counted)"),
    "width": ("float?", "metres (absent or null: default_extent, counted)"),
    "split": ("str", "split name (train / val / test)"),
}
LANE_COLUMNS: dict[str, tuple[str, str]] = {
    "map": ("str", "map name"),
    "lane": ("str", "lane id, unique within its map"),
    "x": ("list<float>", "centre polyline x, metres, in driving direction (>= 2 points)"),
    "y": ("list<float>", "centre polyline y, metres"),
}
LANE_OPTIONAL: dict[str, tuple[str, str]] = {
    "speed_limit": ("float?", "m/s (absent or null: default_speed_limit, counted)"),
    "width": ("float?", "metres (absent or null: default_lane_width, counted)"),
    "successors": ("list<str>", "ids of the lanes (same map) this lane continues into"),
}

MAX_SPEED_LIMIT = 70.0  # m/s (252 km/h): larger values are km/h or mph
MAX_MEDIAN_SPEED_LIMIT = 40.0  # m/s (144 km/h): a map whose median limit is higher is in km/h or mph
MAX_LANE_WIDTH = 15.0  # m
MAX_PLAUSIBLE_SPEED = 90.0  # m/s: faster median motion means positions / time in wrong units
HEADING_RANGE = 2 * math.pi + 1e-3  # |heading| beyond this is degrees
MAX_HEADING_MISMATCH = math.radians(60.0)  # median |heading - direction of motion|
MIN_UNIT_STEPS = 5  # moving steps a recording needs before its own unit checks apply
SPEED_UNITS = "m/s only (km/h: divide by 3.6; mph: multiply by 0.44704)"


def schema_hint(kind: str) -> str:
    cols = {"tracks": (TRACK_COLUMNS, TRACK_OPTIONAL), "lanes": (LANE_COLUMNS, LANE_OPTIONAL)}[kind]
    req = ", ".join(cols[0])
    opt = ", ".join(cols[1])
    return f"required columns: {req}; optional: {opt} (see docs/data_format.md)"


# ------------------------------------------------------------------------------ reading
def _is_list(pa, t) -> bool:
    return pa.types.is_list(t) or pa.types.is_large_list(t) or pa.types.is_fixed_size_list(t)


def read_table(path: Path, kind: str):
    """Read a Parquet file (``kind`` is "tracks" or "lanes") and check its columns' presence
    and types; return the pyarrow Table. List columns may be variable- or fixed-size lists."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = Path(path)
    if not path.is_file():
        raise DataError(f"{kind} file not found: {path}")
    try:
        table = pq.read_table(path)
    except (pa.ArrowException, OSError) as exc:
        raise DataError(f"{path}: not a readable Parquet file ({exc})") from exc
    required, optional = (TRACK_COLUMNS, TRACK_OPTIONAL) if kind == "tracks" else (LANE_COLUMNS, LANE_OPTIONAL)
    missing = [c for c in required if c not in table.column_names]
    if missing:
        raise DataError(f"{path}: missing column(s) {missing}; {schema_hint(kind)}")
    for name, (ctype, meaning) in {**required, **optional}.items():
        if name not in table.column_names:
            continue
        col_type = table.schema.field(name).type
        ok = {
            "str": pa.types.is_string(col_type) or pa.types.is_large_string(col_type) or pa.types.is_integer(col_type)
            or pa.types.is_dictionary(col_type),
            "float": pa.types.is_floating(col_type) or pa.types.is_integer(col_type),
            "float?": pa.types.is_floating(col_type) or pa.types.is_integer(col_type) or pa.types.is_null(col_type),
            "list<float>": _is_list(pa, col_type)
            and (pa.types.is_floating(col_type.value_type) or pa.types.is_integer(col_type.value_type)),
            "list<str>": _is_list(pa, col_type)
            and (pa.types.is_string(col_type.value_type) or pa.types.is_integer(col_type.value_type)
                 or pa.types.is_null(col_type.value_type)),
        }[ctype]
        if not ok:
            raise DataError(f"{path}: column {name!r} has type {col_type}, expected {ctype} ({meaning})")
        if ctype in ("str", "float", "list<float>") and name in required and table.column(name).null_count:
            row = _first_null(table.column(name))
            raise DataError(f"{path}: column {name!r} has {table.column(name).null_count} null value(s), first at row {row}")
    if table.num_rows == 0:
        raise DataError(f"{path}: the file has no rows")
    return table


def _first_null(column) -> int:
    import pyarrow.compute as pc

    return int(np.flatnonzero(pc.is_null(column).to_numpy(zero_copy_only=False))[0])


def str_column(table, name: str) -> np.ndarray:
    """A string column as an object array (one Python string per row: for small tables)."""
    import pyarrow as pa

    col = table.column(name)
    if pa.types.is_dictionary(col.type):
        col = col.cast(pa.string())
    if not (pa.types.is_string(col.type) or pa.types.is_large_string(col.type)):
        col = col.cast(pa.string())
    return np.asarray(col.to_pylist(), dtype=object)


def code_column(table, name: str) -> tuple[np.ndarray, np.ndarray]:
    """A string (or integer) column as ``codes [N]`` int64 into ``names [K]`` (sorted unique
    strings, object array), so that ``names[codes]`` is the column; nulls get code -1. No
    Python string is made per row."""
    import pyarrow as pa

    col = table.column(name)
    if pa.types.is_dictionary(col.type):
        if not (pa.types.is_string(col.type.value_type) or pa.types.is_large_string(col.type.value_type)):
            col = col.cast(pa.string())
    elif not (pa.types.is_string(col.type) or pa.types.is_large_string(col.type)):
        col = col.cast(pa.string())
    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    enc = arr if pa.types.is_dictionary(arr.type) else arr.dictionary_encode()
    codes = np.asarray(enc.indices.fill_null(-1).to_numpy(zero_copy_only=False), dtype=np.int64)
    names = np.asarray(enc.dictionary.to_pylist(), dtype=object)
    used = np.bincount(codes[codes >= 0], minlength=len(names)) > 0
    if not used.all():  # a dictionary column may hold values no row uses
        new = np.cumsum(used) - 1
        codes = np.where(codes >= 0, new[np.maximum(codes, 0)], -1)
        names = names[used]
    perm = np.argsort(names.astype(str), kind="stable")
    rank = np.empty(len(names), dtype=np.int64)
    rank[perm] = np.arange(len(names))
    codes = np.where(codes >= 0, rank[np.maximum(codes, 0)], -1)
    return codes, names[perm]


def float_column(table, name: str) -> np.ndarray:
    """A numeric column as float64 (nulls become NaN)."""
    import pyarrow as pa

    col = table.column(name)
    if pa.types.is_null(col.type):
        return np.full(table.num_rows, np.nan)
    return np.asarray(col.cast(pa.float64()).to_numpy(zero_copy_only=False), dtype=np.float64)


# ------------------------------------------------------------------------------ group-by helpers
def group_median(values: np.ndarray, groups: np.ndarray, n_groups: int) -> np.ndarray:
    """Median of ``values [n]`` per group (``groups [n]`` ints in ``[0, n_groups)``), by one sort;
    NaN for groups without values. Same result as ``np.median`` of each group (to ~1e-9
    relative for non-negative values, which take a faster single-key sort)."""
    values = np.asarray(values, dtype=np.float64)
    groups = np.asarray(groups, dtype=np.int64)
    out = np.full(n_groups, np.nan)
    if len(values) == 0:
        return out
    counts = np.bincount(groups, minlength=n_groups)
    starts = np.cumsum(counts) - counts
    has = counts > 0
    lo = starts[has] + (counts[has] - 1) // 2
    hi = starts[has] + counts[has] // 2
    if values.min() >= 0 and n_groups < 2**40 and np.isfinite(values).all():
        # key = group + v / (1 + v): one float sort orders by group, then by value
        key = values / (1.0 + values)
        key += groups
        key.sort()
        gk = np.floor(key)
        np.subtract(key, gk, out=key)
        key = np.minimum(key, 1.0 - 1e-16)
        v = key / (1.0 - key)
    else:
        v = values[np.lexsort((values, groups))]
    out[has] = 0.5 * (v[lo] + v[hi])
    return out


def _snap_step(dt: float) -> float:
    """Snap an estimated time step to the nearest whole millisecond or whole-Hz period
    (``1 / n``) when one is within 0.1 %, e.g. 0.0999999 -> 0.1, 0.033334 -> 1 / 30."""
    cands = [round(dt * 1000.0) / 1000.0]
    if dt < 1.0:
        cands.append(1.0 / round(1.0 / dt))
    best = min((c for c in cands if c > 0), key=lambda c: abs(c - dt), default=dt)
    return float(best) if abs(best - dt) <= 1e-3 * dt else float(dt)


def _base_step(steps: np.ndarray, tol: float, max_div: int = 10) -> float:
    """The time step from the positive steps between consecutive timestamps of an agent: their
    median ``m``, or ``m / j`` for the smallest ``j <= max_div`` such that >= 95 % of the steps
    are within ``tol`` of a multiple of it (tracks with many missing frames have a median of
    several steps). Steps far below the grid (near-duplicates) count as fitting: they are
    reported as duplicates later."""
    m = float(np.median(steps))
    sample = steps if len(steps) <= 1_000_000 else steps[:: len(steps) // 1_000_000 + 1]
    for j in range(1, max_div + 1):
        q = sample / (m / j)
        fit = (np.abs(q - np.rint(q)) <= tol) | (q < 0.5)
        if fit.mean() >= 0.95:
            return m / j
    return m


# ------------------------------------------------------------------------------ tracks
@dataclass
class TrackColumns:
    """Validated track rows, sorted by (recording, agent, time); ``N`` rows, ``G`` agents
    (tracks: one per (recording, agent)), ``R`` recordings.

    Per row ``[N]``: ``group`` (agent index in the file, int64, sorted), ``rec`` (recording
    index, int64, sorted), ``frame`` (int64 frame on the recording's grid ``t0 + frame * dt``,
    0 at the recording's first timestamp), ``t`` (s, as in the file), ``x``, ``y`` (m),
    ``heading`` (rad), ``speed`` (m/s, NaN where null), ``length`` / ``width`` (m, NaN where null),
    ``agent_type`` (int8 index into ``AGENT_TYPES``); the optional columns are ``None`` when the
    file has no such column.

    Per agent ``[G]``: ``group_start [G + 1]`` row offsets, ``group_rec`` recording index,
    ``agent_names`` agent id (object array). Per recording ``[R]``: ``rec_start [R + 1]`` row
    offsets, ``rec_group_start [R + 1]`` agent offsets, ``recordings`` names, ``rec_map`` index
    into ``maps``, ``rec_split`` index into ``splits`` (``None`` without a split column), ``t0``
    (s). ``dt``: the files' time step (s)."""

    group: np.ndarray
    rec: np.ndarray
    frame: np.ndarray
    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    speed: np.ndarray | None
    agent_type: np.ndarray | None
    length: np.ndarray | None
    width: np.ndarray | None
    group_start: np.ndarray
    group_rec: np.ndarray
    agent_names: np.ndarray
    rec_start: np.ndarray
    rec_group_start: np.ndarray
    recordings: np.ndarray
    rec_map: np.ndarray
    maps: list[str]
    rec_split: np.ndarray | None
    splits: list[str] | None
    t0: np.ndarray
    dt: float

    @property
    def num_recordings(self) -> int:
        return len(self.recordings)


def _first(mask: np.ndarray) -> int:
    return int(np.flatnonzero(mask)[0])


def validate_tracks(
    table,
    path: Path,
    time_tol: float = 0.25,
    max_time_gap: float = 300.0,
    max_dense_factor: float = 1000.0,
) -> TrackColumns:
    """Value checks on a tracks table (see module doc); returns the sorted, grouped columns.

    Time grid: the files' step ``dt`` is the median of the positive differences between
    consecutive timestamps of an agent (or its largest divisor that >= 95 % of them are
    multiples of, see :func:`_base_step`), refined by a least-squares fit of every timestamp to
    its frame and snapped to a whole millisecond or whole-Hz period (so seconds since 1970 at
    10 Hz give exactly 0.1 s); each row's frame is ``round((t - phase) / dt)`` with a per-recording
    phase (the mean offset), and a row farther than ``time_tol * dt`` from its frame is an error
    (jitter up to ``dt / 4`` is accepted). Two rows of one agent on one frame are duplicates.

    Outliers that would blow up the dense frame x agent arrays are errors: a recording with no
    row at all for more than ``max_time_gap`` s (a stray timestamp), or one whose frames (first
    to last timestamp) times agents exceed ``max_dense_factor`` times its rows.

    The checks run in this order (the first failing one raises): each row's values
    (:func:`_read_track_values`), time order within each agent (:func:`_sort_rows`), one map and
    one split per recording (:func:`_one_per_recording`), one type per agent
    (:func:`_check_agent_type_constant`), the time grid (:func:`_frame_grid`), gaps in time
    (:func:`_check_time_gaps`), the dense array size (:func:`_check_dense_size`) and the
    physical units (:func:`_check_units`).
    """
    cols = _read_track_values(table, path)
    order, same, ts = _sort_rows(path, cols)
    s = _sorted_tracks(cols, order, same, ts)
    rec_map = _one_per_recording(path, s, cols.pop_sorted("map_c", order), cols.map_u,
                                 "refers to several maps {}; one map per recording")
    rec_split = None
    if cols.split_c is not None:
        rec_split = _one_per_recording(path, s, cols.pop_sorted("split_c", order), cols.split_u,
                                       "has rows in several splits {}; split by recording")
    at_s = None
    if cols.atype is not None:
        at_s = _check_agent_type_constant(path, s, cols.pop_sorted("atype", order))
    dt, frame, t0 = _frame_grid(path, s, time_tol)
    T_r = np.maximum.reduceat(frame, s.rec_start[:-1]) + 1  # frames per recording [R]
    _check_time_gaps(path, s, frame, T_r, t0, dt, max_time_gap)
    _check_dense_size(path, s, T_r, dt, max_dense_factor)
    _check_units(path, s, frame, dt)
    return TrackColumns(
        group=s.group, rec=s.rec_s, frame=frame, t=s.ts, x=s.xs, y=s.ys, heading=s.hs,
        speed=s.speed, agent_type=at_s, length=s.length, width=s.width,
        group_start=s.group_start, group_rec=s.group_rec,
        agent_names=s.agent_u[s.agent_s[s.group_start[:-1]]],
        rec_start=s.rec_start, rec_group_start=s.rec_group_start,
        recordings=s.rec_names, rec_map=rec_map, maps=[str(m) for m in cols.map_u],
        rec_split=rec_split, splits=None if cols.split_u is None else [str(v) for v in cols.split_u],
        t0=t0, dt=dt,
    )


# ---- tracks: each row's values, in file order
@dataclass
class _FileColumns:
    """The tracks file's columns in file order, ``N`` rows, after the per-row value checks.

    ``*_c [N]`` int64 codes into the sorted unique names ``rec_names``, ``agent_u``, ``map_u``,
    ``split_u`` (see :func:`code_column`); ``t`` (s), ``x``, ``y`` (m), ``h`` (heading, rad)
    ``[N]`` float64; ``speed`` (m/s), ``length``, ``width`` (m) ``[N]`` float64 with NaN where
    null; ``atype [N]`` int8 index into ``AGENT_TYPES``. Optional columns are ``None`` when the
    file has none. :meth:`pop_sorted` hands a column over in sorted row order and drops the
    file-order copy, so that only one copy of each column is held at a time."""

    rec_c: np.ndarray | None
    rec_names: np.ndarray
    agent_c: np.ndarray | None
    agent_u: np.ndarray
    map_c: np.ndarray | None
    map_u: np.ndarray
    t: np.ndarray | None
    x: np.ndarray | None
    y: np.ndarray | None
    h: np.ndarray | None
    speed: np.ndarray | None
    atype: np.ndarray | None
    length: np.ndarray | None
    width: np.ndarray | None
    split_c: np.ndarray | None
    split_u: np.ndarray | None

    def pop_sorted(self, name: str, order: np.ndarray) -> np.ndarray | None:
        """Column ``name`` permuted by ``order [N]`` (``None`` for an absent column); the
        file-order copy is released."""
        col = getattr(self, name)
        setattr(self, name, None)
        return None if col is None else col[order]


def _read_track_values(table, path: Path) -> _FileColumns:
    """Read the tracks table's columns and check each row's values on their own: finite
    time / position / heading, heading in radians, speed >= 0, known agent types, positive
    extents, no null split."""
    names = table.column_names
    rec_c, rec_names = code_column(table, "recording")
    agent_c, agent_u = code_column(table, "agent")
    map_c, map_u = code_column(table, "map")
    t = float_column(table, "t")
    x, y, h = (float_column(table, c) for c in ("x", "y", "heading"))
    _check_finite(path, (("t", t), ("x", x), ("y", y), ("heading", h)))
    _check_heading_in_radians(path, h)
    speed = _read_speed(table, path) if "speed" in names else None
    atype = _read_agent_type(table, path) if "agent_type" in names else None
    length = float_column(table, "length") if "length" in names else None
    width = float_column(table, "width") if "width" in names else None
    _check_extents(path, length, width)
    split_c = split_u = None
    if "split" in names:
        split_c, split_u = _read_split(table, path)
    return _FileColumns(rec_c=rec_c, rec_names=rec_names, agent_c=agent_c, agent_u=agent_u, map_c=map_c, map_u=map_u,
                        t=t, x=x, y=y, h=h, speed=speed, atype=atype, length=length, width=width,
                        split_c=split_c, split_u=split_u)


def _check_finite(path: Path, columns) -> None:
    """``columns``: ``(name, values [N])`` pairs; error at the first non-finite value."""
    for name, arr in columns:
        bad = ~np.isfinite(arr)
        if bad.any():
            raise DataError(f"{path}: column {name!r} has non-finite values, first at row {_first(bad)}")


def _check_heading_in_radians(path: Path, h: np.ndarray) -> None:
    """``h [N]``: headings beyond ``HEADING_RANGE`` (about 2 pi) in magnitude are degrees."""
    if np.abs(h).max() > HEADING_RANGE:
        row = int(np.argmax(np.abs(h)))
        raise DataError(
            f"{path}: column 'heading' ranges over [{h.min():.1f}, {h.max():.1f}] (row {row}): "
            "this looks like degrees; expected radians counter-clockwise from +x"
        )


def _read_speed(table, path: Path) -> np.ndarray:
    """The ``speed`` column ``[N]`` (m/s, NaN where null); a negative value is an error."""
    speed = float_column(table, "speed")
    neg = np.isfinite(speed) & (speed < 0)
    if neg.any():
        raise DataError(f"{path}: column 'speed' is negative at row {_first(neg)} (speed is a magnitude, m/s)")
    return speed


def _read_agent_type(table, path: Path) -> np.ndarray:
    """The ``agent_type`` column as ``[N]`` int8 indices into ``AGENT_TYPES``; a null or an
    unknown name is an error (listing up to 5 of them)."""
    at_c, at_u = code_column(table, "agent_type")
    lookup = np.asarray([AGENT_TYPES.index(v) if v in AGENT_TYPES else -1 for v in at_u] + [-1], dtype=np.int64)
    atype = lookup[at_c]  # code -1 (null) -> lookup[-1] = -1
    if (atype < 0).any():
        bad_rows = atype < 0
        bad = sorted({str(at_u[c]) if c >= 0 else "null" for c in np.unique(at_c[bad_rows])})[:5]
        raise DataError(f"{path}: column 'agent_type' has unknown value(s) {bad} (row {_first(bad_rows)}); allowed: {list(AGENT_TYPES)}")
    return atype.astype(np.int8)


def _check_extents(path: Path, length: np.ndarray | None, width: np.ndarray | None) -> None:
    """``length``, ``width [N]`` (m, NaN where null; ``None`` when absent) must be > 0."""
    for name, arr in (("length", length), ("width", width)):
        if arr is not None:
            bad = np.isfinite(arr) & (arr <= 0)
            if bad.any():
                raise DataError(f"{path}: column {name!r} must be > 0 (metres) or null, row {_first(bad)} has {arr[bad][0]}")


def _read_split(table, path: Path) -> tuple[np.ndarray, np.ndarray]:
    """The ``split`` column as ``(codes [N], names)`` (:func:`code_column`); nulls are an error."""
    split_c, split_u = code_column(table, "split")
    if (split_c < 0).any():
        raise DataError(f"{path}: column 'split' has null values, first at row {_first(split_c < 0)}")
    return split_c, split_u


# ---- tracks: rows grouped by (recording, agent)
@dataclass
class _SortedTracks:
    """Track rows sorted by (recording, agent), file order kept within each agent, ``N`` rows,
    ``G`` agents, ``R`` recordings (see :class:`TrackColumns` for the shared fields).

    ``order [N]``: the file row of sorted row i; ``same [N - 1]``: row i + 1 continues the
    agent of row i; ``same_rec [N - 1]``: row i + 1 is of the recording of row i; ``ts``,
    ``xs``, ``ys``, ``hs``, ``speed``, ``length``, ``width [N]`` float64 (s, m, rad, m/s, m);
    ``agent_s``, ``rec_s [N]`` int32 agent / recording codes; ``rec_names [R]``, ``agent_u``
    the codes' names."""

    order: np.ndarray
    same: np.ndarray
    same_rec: np.ndarray
    ts: np.ndarray
    xs: np.ndarray
    ys: np.ndarray
    hs: np.ndarray
    speed: np.ndarray | None
    length: np.ndarray | None
    width: np.ndarray | None
    agent_s: np.ndarray
    rec_s: np.ndarray
    group: np.ndarray
    group_start: np.ndarray
    group_rec: np.ndarray
    rec_start: np.ndarray
    rec_group_start: np.ndarray
    rec_names: np.ndarray
    agent_u: np.ndarray


def _sort_rows(path: Path, cols: _FileColumns) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Group the rows by (recording, agent) with a stable sort (file order kept inside each
    agent) and check that every agent's timestamps increase (no duplicate, no step back).
    Returns ``order [N]`` (file row of each sorted row), ``same [N - 1]`` (row i + 1 continues
    the agent of row i) and the sorted timestamps ``ts [N]`` (s); releases ``cols.t``."""
    key = cols.rec_c * max(len(cols.agent_u), 1) + cols.agent_c
    order = np.argsort(key, kind="stable")
    ks = key[order]
    ts = cols.t[order]
    same = ks[1:] == ks[:-1]  # row i + 1 continues the track of row i
    d = np.diff(ts)
    if (same & (d <= 0)).any():
        _time_order_error(path, cols.t, key, order, same, d, cols.rec_names, cols.agent_u, cols.rec_c, cols.agent_c)
    cols.t = None
    return order, same, ts


def _sorted_tracks(cols: _FileColumns, order: np.ndarray, same: np.ndarray, ts: np.ndarray) -> _SortedTracks:
    """The position / heading / speed / extent columns in sorted row order (their file-order
    copies released from ``cols``) and the row offsets of each agent and recording."""
    n = len(ts)
    xs, ys, hs = (cols.pop_sorted(c, order) for c in ("x", "y", "h"))
    speed, length, width = (cols.pop_sorted(c, order) for c in ("speed", "length", "width"))
    agent_s = cols.pop_sorted("agent_c", order).astype(np.int32)
    brk = np.flatnonzero(~same) + 1
    group_start = np.concatenate([[0], brk, [n]]).astype(np.int64)
    del brk
    G = len(group_start) - 1
    group = np.repeat(np.arange(G, dtype=np.int32 if G < 2**31 else np.int64), np.diff(group_start))
    rec_s = cols.pop_sorted("rec_c", order).astype(np.int32)
    group_rec = rec_s[group_start[:-1]].astype(np.int64)
    R = len(cols.rec_names)
    rec_start = np.searchsorted(rec_s, np.arange(R + 1)).astype(np.int64)
    rec_group_start = np.searchsorted(group_rec, np.arange(R + 1)).astype(np.int64)
    return _SortedTracks(
        order=order, same=same, same_rec=rec_s[1:] == rec_s[:-1], ts=ts, xs=xs, ys=ys, hs=hs,
        speed=speed, length=length, width=width, agent_s=agent_s, rec_s=rec_s, group=group,
        group_start=group_start, group_rec=group_rec, rec_start=rec_start, rec_group_start=rec_group_start,
        rec_names=cols.rec_names, agent_u=cols.agent_u,
    )


def _one_per_recording(path: Path, s: _SortedTracks, codes: np.ndarray, names: np.ndarray, problem: str) -> np.ndarray:
    """The one code per recording ``[R]`` of a row column (``codes [N]`` in sorted row order,
    into ``names``), or a DataError naming the first recording with several (``problem``: the
    message's end, ``{}`` standing for the recording's sorted names)."""
    bad = s.same_rec & (codes[1:] != codes[:-1])
    if bad.any():
        r = s.rec_s[_first(bad)]
        sel = codes[s.rec_start[r]:s.rec_start[r + 1]]
        raise DataError(f"{path}: recording {s.rec_names[r]!r} {problem.format(sorted(names[np.unique(sel)].tolist()))}")
    return codes[s.rec_start[:-1]]


def _check_agent_type_constant(path: Path, s: _SortedTracks, at_s: np.ndarray) -> np.ndarray:
    """``at_s [N]`` (int8 agent types in sorted row order) must not change within an agent;
    returns it."""
    bad = s.same & (at_s[1:] != at_s[:-1])
    if bad.any():
        i = _first(bad)
        raise DataError(
            f"{path}: agent {s.agent_u[s.agent_s[i]]!r} of recording {s.rec_names[s.rec_s[i]]!r} changes 'agent_type' from "
            f"{AGENT_TYPES[at_s[i]]!r} (row {int(s.order[i])}) to {AGENT_TYPES[at_s[i + 1]]!r} (row {int(s.order[i + 1])}): "
            "an agent has one type; give a re-classified agent a new id"
        )
    return at_s


# ---- tracks: the time grid
def _frame_grid(path: Path, s: _SortedTracks, time_tol: float) -> tuple[float, np.ndarray, np.ndarray]:
    """The files' time step and each row's frame on its recording's grid (see
    :func:`validate_tracks`): robust estimate, least-squares refinement, snap, frames by
    rounding. Returns ``dt`` (s), ``frame [N]`` int64 (0 at the recording's first timestamp)
    and ``t0 [R]`` (s, the time of each recording's frame 0)."""
    dt0 = _estimate_time_step(path, s, time_tol)
    R = len(s.rec_names)
    cnt = np.diff(s.rec_start).astype(np.float64)  # rows per recording
    tmin = np.minimum.reduceat(s.ts, s.rec_start[:-1])
    tr = s.ts - tmin[s.rec_s]  # seconds since the recording's first timestamp (exact to ~1e-7 s at 1.7e9 s)
    dt = _refine_time_step(tr, s.rec_s, cnt, dt0)
    phase = np.bincount(s.rec_s, tr - np.rint(tr / dt) * dt, R) / cnt
    rel = tr - phase[s.rec_s]
    del tr
    k = _nearest_frames(path, s, rel, dt, tmin, phase, time_tol)
    del rel
    kmin = np.minimum.reduceat(k, s.rec_start[:-1])
    frame = k - kmin[s.rec_s]
    del k
    t0 = tmin + phase + kmin * dt
    _check_duplicate_frames(path, s, frame, dt)
    return dt, frame, t0


def _estimate_time_step(path: Path, s: _SortedTracks, time_tol: float) -> float:
    """Robust first estimate of the time step (s) from the steps between consecutive
    timestamps of each agent (:func:`_base_step`); a step of 10 or more is milliseconds."""
    steps = np.diff(s.ts)[s.same]
    if len(steps) == 0:
        raise DataError(f"{path}: no agent has two timestamps: cannot infer the time step")
    dt0 = _base_step(steps, time_tol)
    if dt0 >= 10.0:
        raise DataError(f"{path}: the time step is {dt0:g} in column 't': this looks like milliseconds; expected seconds")
    return dt0


def _refine_time_step(tr: np.ndarray, rec_s: np.ndarray, cnt: np.ndarray, dt0: float) -> float:
    """Least-squares fit of the times ``tr [N]`` (s since each recording's first timestamp)
    to their frames on the ``dt0`` grid (both centred per recording; ``rec_s [N]`` recording of
    each row, ``cnt [R]`` rows per recording), snapped by :func:`_snap_step` (s)."""
    R = len(cnt)
    kc = np.rint(tr / dt0)
    kc -= (np.bincount(rec_s, kc, R) / cnt)[rec_s]
    den = float(np.dot(kc, kc))
    dt_fit = float(np.dot(kc, tr - (np.bincount(rec_s, tr, R) / cnt)[rec_s]) / den) if den > 0 else dt0
    del kc
    return _snap_step(dt_fit if dt_fit > 0 else dt0)


def _nearest_frames(path: Path, s: _SortedTracks, rel: np.ndarray, dt: float, tmin: np.ndarray, phase: np.ndarray,
                    time_tol: float) -> np.ndarray:
    """Each row's frame index ``[N]`` int64 ``round(rel / dt)`` (``rel [N]``: s since the
    recording's grid origin ``tmin + phase [R]``); a row more than ``time_tol * dt`` off its
    frame is an error."""
    k = np.rint(rel / dt)
    off = np.abs(rel - k * dt) / dt
    if off.max() > time_tol:
        i = int(np.argmax(off))
        r = s.rec_s[i]
        raise DataError(
            f"{path}: irregular time step: t={float(s.ts[i])!r} (row {int(s.order[i])}, recording {s.rec_names[r]!r}) is "
            f"{off[i] * dt:.3g} s off the {dt:g} s grid starting at {float(tmin[r] + phase[r])!r} s (timestamps of a "
            f"recording must be t0 + k * dt, within {time_tol:g} dt; the time step is the median step of the agents)"
        )
    del off
    return k.astype(np.int64)


def _check_duplicate_frames(path: Path, s: _SortedTracks, frame: np.ndarray, dt: float) -> None:
    """Two rows of one agent on the same frame (``frame [N]``) are duplicates."""
    dup = s.same & (frame[1:] == frame[:-1])
    if dup.any():
        i = _first(dup)
        raise DataError(
            f"{path}: {int(dup.sum())} duplicated row(s): two rows of one agent on the same {dt:g} s frame; first: "
            f"recording={s.rec_names[s.rec_s[i]]!r} agent={s.agent_u[s.agent_s[i]]!r} t={float(s.ts[i])!r} and "
            f"t={float(s.ts[i + 1])!r} at rows {sorted((int(s.order[i]), int(s.order[i + 1])))}"
        )


# ---- tracks: outliers in time that would blow up the dense frame x agent arrays
def _check_time_gaps(path: Path, s: _SortedTracks, frame: np.ndarray, T_r: np.ndarray, t0: np.ndarray, dt: float,
                     max_time_gap: float) -> None:
    """A recording must have a row at least every ``max_time_gap`` s (frames with no row of
    any agent, ``frame [N]``, ``T_r [R]`` frames per recording, ``t0 [R]`` s)."""
    n, R = len(frame), len(s.rec_names)
    width_f = int(T_r.max()) + 1
    fkey = s.rec_s * width_f + frame
    if R * width_f <= 4 * n:  # dense enough for a bitmap of (recording, frame)
        occ = np.flatnonzero(np.bincount(fkey, minlength=R * width_f))
    else:
        fkey.sort()
        occ = fkey[np.concatenate(([True], fkey[1:] != fkey[:-1]))]
    del fkey
    occ_rec = occ // width_f
    gaps = np.diff(occ) * dt
    gaps[occ_rec[1:] != occ_rec[:-1]] = 0.0
    if len(gaps) and gaps.max() > max_time_gap:
        j = int(np.argmax(gaps))
        r = int(occ_rec[j])
        fa, fb = occ[j] % width_f, occ[j + 1] % width_f
        rows_r = slice(s.rec_start[r], s.rec_start[r + 1])
        before = int(np.sum(frame[rows_r] <= fa))
        after = int(s.rec_start[r + 1] - s.rec_start[r]) - before
        row_b = int(s.order[s.rec_start[r] + int(np.argmax(frame[rows_r] == fb))])
        raise DataError(
            f"{path}: recording {s.rec_names[r]!r} has no row for {gaps[j]:.6g} s, from t={float(t0[r] + fa * dt)!r} to "
            f"t={float(t0[r] + fb * dt)!r} (row {row_b}), which splits it into {before} row(s) before and {after} after: a stray "
            f"timestamp, or two recordings under one id? (gaps over max_time_gap={max_time_gap:g} s are an error: the "
            "recording's frames span its first to its last timestamp)"
        )


def _check_dense_size(path: Path, s: _SortedTracks, T_r: np.ndarray, dt: float, max_dense_factor: float) -> None:
    """A recording's frames x agents (``T_r [R]`` frames) must not exceed
    ``max_dense_factor`` times its rows."""
    cnt = np.diff(s.rec_start).astype(np.float64)
    A_r = np.diff(s.rec_group_start)
    cells = T_r.astype(np.float64) * A_r
    bad = cells > max_dense_factor * cnt
    if bad.any():
        r = _first(bad)
        raise DataError(
            f"{path}: recording {s.rec_names[r]!r} spans {int(T_r[r])} frames of {dt:g} s ({(T_r[r] - 1) * dt:.6g} s) for "
            f"{int(A_r[r])} agents but has only {int(cnt[r])} rows: its frame x agent arrays would be more than "
            f"max_dense_factor={max_dense_factor:g} times its rows (a stray timestamp or agent id?)"
        )


# ---- tracks: physical plausibility of units, over the file and per recording
def _check_units(path: Path, s: _SortedTracks, frame: np.ndarray, dt: float) -> None:
    """Units of positions / time, heading and speed, from the agents' moving steps (one frame
    apart, over 2 m/s): over the whole file, then per recording with >= ``MIN_UNIT_STEPS``
    of them."""
    step_ok = s.same & (frame[1:] - frame[:-1] == 1)
    dx, dy = np.diff(s.xs)[step_ok], np.diff(s.ys)[step_ok]
    vel = np.hypot(dx, dy) / dt  # [steps] m/s
    moving = vel > 2.0
    mrec = s.rec_s[1:][step_ok][moving]  # recording of each moving step
    if not len(vel):
        return
    _check_motion_speed(path, s.rec_names, vel, moving, mrec)
    if moving.sum() < MIN_UNIT_STEPS:
        return
    _check_heading_vs_motion(path, s.rec_names, s.hs[1:][step_ok][moving], dx[moving], dy[moving], mrec)
    if s.speed is not None:
        _check_speed_column(path, s.rec_names, s.speed[1:][step_ok][moving], vel[moving], mrec)


def _median_per_recording(values: np.ndarray, rec_of: np.ndarray, R: int, bad_fn):
    """(median per recording ``[R]``, recordings with >= MIN_UNIT_STEPS values whose median
    fails ``bad_fn``) of ``values [n]`` of recordings ``rec_of [n]``."""
    med = group_median(values, rec_of, R)
    ok_n = np.bincount(rec_of, minlength=R) >= MIN_UNIT_STEPS
    return med, np.flatnonzero(ok_n & bad_fn(med))


def _recording_list(rec_names: np.ndarray, bad_r: np.ndarray, med: np.ndarray, fmt) -> str:
    """The phrase ``k of R recording(s), first 'a' (fmt(median)), ...`` naming up to 5 of the
    recordings ``bad_r``."""
    shown = ", ".join(f"{rec_names[r]!r} ({fmt(med[r])})" for r in bad_r[:5])
    return f"{len(bad_r)} of {len(rec_names)} recording(s), first {shown}"


def _check_motion_speed(path: Path, rec_names: np.ndarray, vel: np.ndarray, moving: np.ndarray, mrec: np.ndarray) -> None:
    """The median speed of the moving steps (``vel [steps]`` m/s, ``moving [steps]``) must be
    at most ``MAX_PLAUSIBLE_SPEED``, over the file and in each recording."""
    med = float(np.median(vel[moving])) if moving.any() else 0.0
    if med > MAX_PLAUSIBLE_SPEED:
        raise DataError(
            f"{path}: agents move at a median {med:.0f} m/s: positions are not in metres or 't' not in seconds"
        )
    med_r, bad_r = _median_per_recording(vel[moving], mrec, len(rec_names), lambda m: m > MAX_PLAUSIBLE_SPEED)
    if len(bad_r):
        raise DataError(
            f"{path}: agents move at a median over {MAX_PLAUSIBLE_SPEED:g} m/s in "
            f"{_recording_list(rec_names, bad_r, med_r, lambda v: f'{v:.0f} m/s')}: "
            "positions are not in metres or 't' not in seconds there"
        )


def _check_heading_vs_motion(path: Path, rec_names: np.ndarray, h_mid: np.ndarray, dx: np.ndarray, dy: np.ndarray,
                             mrec: np.ndarray) -> None:
    """The heading (``h_mid [m]`` rad, at the end of each moving step ``dx, dy [m]`` m) must
    agree with the direction of motion to a median of ``MAX_HEADING_MISMATCH``, over the file
    and in each recording."""
    motion_dir = np.arctan2(dy, dx)
    mismatch = np.abs(np.mod(h_mid - motion_dir + math.pi, 2 * math.pi) - math.pi)
    hint = "expected radians counter-clockwise from +x (not a compass angle clockwise from north)"
    if float(np.median(mismatch)) > MAX_HEADING_MISMATCH:
        raise DataError(
            f"{path}: column 'heading' disagrees with the direction of motion (median difference "
            f"{math.degrees(float(np.median(mismatch))):.0f} deg): {hint}"
        )
    med_r, bad_r = _median_per_recording(mismatch, mrec, len(rec_names), lambda m: m > MAX_HEADING_MISMATCH)
    if len(bad_r):
        raise DataError(
            f"{path}: column 'heading' disagrees with the direction of motion (median difference over "
            f"{math.degrees(MAX_HEADING_MISMATCH):.0f} deg) in "
            f"{_recording_list(rec_names, bad_r, med_r, lambda v: f'{math.degrees(v):.0f} deg')}: {hint}"
        )


def _speed_unit_hint(ratio: float) -> str:
    """A unit guess for a speed column that is ``ratio`` x the speed implied by the positions."""
    return " (km/h? divide by 3.6)" if 3.0 < ratio < 4.3 else (" (mph? multiply by 0.44704)" if 1.9 < ratio < 2.5 else "")


def _check_speed_column(path: Path, rec_names: np.ndarray, sp: np.ndarray, vel: np.ndarray, mrec: np.ndarray) -> None:
    """The ``speed`` column (``sp [m]`` m/s, NaN where null, at the end of each moving step)
    must be within 0.5 to 2 x the speed implied by positions and time (``vel [m]`` m/s), over
    the file and in each recording (checked when >= ``MIN_UNIT_STEPS`` speeds are given)."""
    fin = np.isfinite(sp)
    if fin.sum() < MIN_UNIT_STEPS:
        return
    ratios = sp[fin] / vel[fin]
    ratio = float(np.median(ratios))
    if ratio > 2.0 or ratio < 0.5:
        raise DataError(
            f"{path}: column 'speed' is {ratio:.2f} x the speed implied by positions and time{_speed_unit_hint(ratio)}; "
            f"accepted: {SPEED_UNITS}"
        )
    med_r, bad_r = _median_per_recording(ratios, mrec[fin], len(rec_names), lambda m: (m > 2.0) | (m < 0.5))
    if len(bad_r):
        raise DataError(
            f"{path}: column 'speed' is not the speed implied by positions and time in "
            f"{_recording_list(rec_names, bad_r, med_r, lambda v: f'{v:.2f} x' + _speed_unit_hint(v))}; accepted: {SPEED_UNITS}"
        )


def _time_order_error(path, t, key, order, same, d, rec_names, agent_u, rec_c, agent_c):
    """Raise the duplicate / non-monotonic time error (only called when one exists)."""
    by_time = np.lexsort((np.arange(len(t)), t, key))
    kt, tt = key[by_time], t[by_time]
    dup = (kt[1:] == kt[:-1]) & (tt[1:] == tt[:-1])
    if dup.any():
        i = _first(dup)
        a, b = int(by_time[i]), int(by_time[i + 1])
        raise DataError(
            f"{path}: {int(dup.sum())} duplicated row(s) for the same (recording, agent, t); first: "
            f"recording={rec_names[rec_c[a]]!r} agent={agent_u[agent_c[a]]!r} t={float(t[a])} at rows {sorted((a, b))}"
        )
    i = _first(same & (d < 0))
    a, b = int(order[i]), int(order[i + 1])
    raise DataError(
        f"{path}: time is not increasing for recording={rec_names[rec_c[a]]!r} agent={agent_u[agent_c[a]]!r}: "
        f"t={float(t[a])} at row {a} is followed by t={float(t[b])} at row {b} "
        "(rows of one agent must be in time order)"
    )


# ------------------------------------------------------------------------------ lanes
def validate_lanes(
    table, path: Path, default_speed_limit: float, default_lane_width: float, max_lane_gap: float = 5000.0
) -> dict[str, RawLanes]:
    """Check a lanes table and turn it into one :class:`RawLanes` per map.

    Successor ids that are not lanes of the map (a map cropped to a region) are dropped and
    counted as ``lane_successors_outside_map`` in the map's fallbacks. A group of lanes farther
    than ``max_lane_gap`` m (bounding box to bounding box, along x or y) from the rest of its map
    is an error naming them: the lane grid covers the map's bounding box."""
    names = table.column_names
    maps = str_column(table, "map")
    lane = str_column(table, "lane")
    xs = table.column("x").to_pylist()
    ys = table.column("y").to_pylist()
    speed = float_column(table, "speed_limit") if "speed_limit" in names else np.full(len(lane), np.nan)
    width = float_column(table, "width") if "width" in names else np.full(len(lane), np.nan)
    succ = table.column("successors").to_pylist() if "successors" in names else [None] * len(lane)
    bad = np.isfinite(speed) & ((speed <= 0) | (speed > MAX_SPEED_LIMIT))
    if bad.any():
        i = _first(bad)
        raise DataError(
            f"{path}: lane {lane[i]!r} (row {i}) has speed_limit {speed[i]:g}: expected m/s in (0, {MAX_SPEED_LIMIT:g}]"
            + (" (this looks like km/h or mph)" if speed[i] > MAX_SPEED_LIMIT else "") + f"; accepted: {SPEED_UNITS}"
        )
    bad = np.isfinite(width) & ((width <= 0) | (width > MAX_LANE_WIDTH))
    if bad.any():
        i = _first(bad)
        raise DataError(f"{path}: lane {lane[i]!r} (row {i}) has width {width[i]:g}: expected metres in (0, {MAX_LANE_WIDTH:g}]")
    map_u, map_idx = np.unique(maps.astype(str), return_inverse=True)
    out: dict[str, RawLanes] = {}
    for mi, m in enumerate(map_u.tolist()):
        rows = np.flatnonzero(map_idx == mi)
        ids = [str(lane[i]) for i in rows]
        index: dict[str, int] = {}
        for j, (i, lid) in enumerate(zip(rows, ids)):
            if lid in index:
                raise DataError(f"{path}: lane id {lid!r} appears twice in map {m!r} (rows {int(rows[index[lid]])} and {int(i)})")
            index[lid] = j
        polylines, successors = [], []
        dropped = 0
        for i, lid in zip(rows, ids):
            px, py = xs[i], ys[i]
            if px is None or py is None or len(px) != len(py):
                raise DataError(f"{path}: lane {lid!r} (row {int(i)}): x and y must be lists of equal length")
            p = np.stack([np.asarray(px, dtype=np.float64), np.asarray(py, dtype=np.float64)], -1)
            if len(p) < 2 or not np.all(np.isfinite(p)):
                raise DataError(f"{path}: lane {lid!r} (row {int(i)}): the polyline needs >= 2 finite points, got {len(p)}")
            if float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) <= 0:
                raise DataError(f"{path}: lane {lid!r} (row {int(i)}) has zero length")
            polylines.append(p)
            s_idx: list[int] = []
            for s in succ[i] or []:
                j = index.get(str(s))
                if j is None:
                    dropped += 1  # a link out of a cropped map
                elif j not in s_idx:
                    s_idx.append(j)
            successors.append(s_idx)
        _check_lane_outliers(path, m, ids, rows, polylines, max_lane_gap)
        sp, wd = speed[rows].copy(), width[rows].copy()
        given = sp[np.isfinite(sp)]
        if len(given) and float(np.median(given)) > MAX_MEDIAN_SPEED_LIMIT:
            raise DataError(
                f"{path}: map {m!r} has a median speed_limit of {float(np.median(given)):g}: over "
                f"{MAX_MEDIAN_SPEED_LIMIT:g} m/s ({MAX_MEDIAN_SPEED_LIMIT * 3.6:g} km/h), this looks like km/h or mph; "
                f"accepted: {SPEED_UNITS}"
            )
        no_sp, no_wd = ~np.isfinite(sp), ~np.isfinite(wd)
        sp[no_sp] = default_speed_limit
        wd[no_wd] = default_lane_width
        out[m] = RawLanes(
            ids=ids, polylines=polylines,
            speed_limit=sp.astype(np.float32), width=wd.astype(np.float32), successors=successors,
            fallbacks={"lanes_default_speed_limit": int(no_sp.sum()), "lanes_default_width": int(no_wd.sum()),
                       "lane_successors_outside_map": int(dropped)},
        )
    return out


def _check_lane_outliers(path, m: str, ids: list[str], rows: np.ndarray, polylines: list[np.ndarray], max_gap: float) -> None:
    """Error when the lanes' bounding boxes fall into groups more than ``max_gap`` m apart
    along x or y (a sweep over the boxes sorted by their lower edge), naming the smaller group."""
    if len(polylines) < 2:
        return
    lo = np.stack([p.min(0) for p in polylines])
    hi = np.stack([p.max(0) for p in polylines])
    for axis, name in ((0, "x"), (1, "y")):
        o = np.argsort(lo[:, axis], kind="stable")
        reach = np.maximum.accumulate(hi[o, axis])
        gap = lo[o[1:], axis] - reach[:-1]
        j = int(np.argmax(gap))
        if gap[j] > max_gap:
            a, b = o[: j + 1], o[j + 1 :]
            small, big = (a, b) if len(a) <= len(b) else (b, a)
            shown = ", ".join(f"{ids[i]!r} (row {int(rows[i])})" for i in small[:5])
            raise DataError(
                f"{path}: map {m!r}: {len(small)} lane(s) {shown}{' ...' if len(small) > 5 else ''} lie {gap[j] / 1000:.4g} km "
                f"(along {name}) from the other {len(big)} lane(s) of the map, beyond max_lane_gap={max_gap / 1000:g} km: "
                "coordinates in other units (degrees?) or another map's lanes? (the lane grid covers the map's bounding box)"
            )


# ------------------------------------------------------------------------------ map sanity
_OCCUPANCY: dict[int, tuple] = {}  # id(lanes) -> (weakref, radius, n_lanes, sorted occupied cell keys)


def _cell_keys(cells: np.ndarray) -> np.ndarray:
    return cells[..., 0].astype(np.int64) * 4294967296 + (cells[..., 1].astype(np.int64) + 2147483648)


def lane_occupancy(lanes: RawLanes, radius: float) -> np.ndarray:
    """Sorted int64 keys of the ``radius``-m cells within one cell of a lane centre point
    (lanes densified to <= radius / 2 spacing), cached per map object and radius."""
    hit = _OCCUPANCY.get(id(lanes))
    if hit is not None and hit[0]() is lanes and hit[1] == radius and hit[2] == len(lanes.polylines):
        return hit[3]
    polys = [np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in lanes.polylines]
    if not polys:
        return np.zeros(0, dtype=np.int64)
    pts = np.concatenate(polys, 0)
    n_pts = np.array([len(p) for p in polys])
    last = np.cumsum(n_pts) - 1
    seg_ok = np.ones(len(pts) - 1, dtype=bool)
    seg_ok[last[:-1]] = False  # no segment from one lane's end to the next lane's start
    a, b = pts[:-1][seg_ok], pts[1:][seg_ok]
    k = np.maximum(1, np.ceil(np.linalg.norm(b - a, axis=1) / (radius / 2)).astype(np.int64))
    seg = np.repeat(np.arange(len(a)), k)
    u = (np.arange(int(k.sum())) - np.repeat(np.cumsum(k) - k, k)) / k[seg]
    dense = np.concatenate([a[seg] + u[:, None] * (b[seg] - a[seg]), pts[last]], 0)
    cell = np.floor(dense / radius).astype(np.int64)
    shifts = np.array([(i, j) for i in (-1, 0, 1) for j in (-1, 0, 1)], dtype=np.int64)
    keys = np.unique(_cell_keys(cell[:, None, :] + shifts[None]))
    if len(_OCCUPANCY) > 256:
        _OCCUPANCY.clear()
    _OCCUPANCY[id(lanes)] = (weakref.ref(lanes), radius, len(lanes.polylines), keys)
    return keys


def lane_hits(points: np.ndarray, lanes: RawLanes, radius: float) -> np.ndarray:
    """``points [N, 2]`` (m) -> ``[N]`` bool: the point's ``radius``-m cell is within one cell
    of a lane centre point; False for non-finite points."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    occ = lane_occupancy(lanes, radius)
    fin = np.isfinite(points).all(-1)
    out = np.zeros(len(points), dtype=bool)
    if len(occ) == 0 or not fin.any():
        return out
    q = _cell_keys(np.floor(points[fin] / radius))
    pos = np.clip(np.searchsorted(occ, q), 0, len(occ) - 1)
    out[fin] = occ[pos] == q
    return out


def lane_coverage(points: np.ndarray, lanes: RawLanes, radius: float) -> float:
    """Fraction of the finite ``points [N, 2]`` that have a lane centre point within about
    ``radius`` m (cells of ``radius`` m: a point counts as covered when its cell or one of the 8
    neighbouring cells holds a lane point; lanes are densified to <= radius / 2 spacing first).
    1.0 when there is no finite point. The map's cells are computed once per map and radius."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    fin = np.isfinite(points).all(-1)
    if not fin.any():
        return 1.0
    return float(lane_hits(points[fin], lanes, radius).mean())


def lane_coverage_by_group(points: np.ndarray, groups: np.ndarray, n_groups: int, lanes: RawLanes, radius: float) -> np.ndarray:
    """:func:`lane_coverage` of each group of ``points [N, 2]`` (``groups [N]`` in
    ``[0, n_groups)``) in one pass -> ``[n_groups]`` (1.0 for groups without finite points)."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    fin = np.isfinite(points).all(-1)
    hits = lane_hits(points, lanes, radius)
    tot = np.bincount(groups[fin], minlength=n_groups)
    got = np.bincount(groups[fin], weights=hits[fin].astype(np.float64), minlength=n_groups)
    return np.where(tot > 0, got / np.maximum(tot, 1), 1.0)


def coverage_error(name: str, frac: float, map_name: str, radius: float, min_fraction: float) -> DataError:
    return DataError(
        f"recording {name!r}: only {100 * frac:.0f}% of agent positions are within {radius:g} m of a lane of map "
        f"{map_name!r} (need {100 * min_fraction:.0f}%): the map has no lanes near the agents "
        "(wrong map, or tracks and lanes in different coordinate frames?)"
    )


def check_lanes_near_agents(
    name: str, xy: np.ndarray, lanes: RawLanes, map_name: str, radius: float, min_fraction: float
) -> float:
    """Raise a :class:`DataError` unless at least ``min_fraction`` of the agent positions
    ``xy [..., 2]`` of recording ``name`` lie within about ``radius`` m of a lane of ``map_name``."""
    frac = lane_coverage(np.asarray(xy).reshape(-1, 2), lanes, radius)
    if frac < min_fraction:
        raise coverage_error(name, frac, map_name, radius, min_fraction)
    return frac
