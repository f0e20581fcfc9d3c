"""Validation of user track / lane files (the ``data=files`` format, see ``docs/data_format.md``)
and map sanity checks shared by the real-data sources.

Every check raises :class:`~mpf_train.data.raw.DataError` with a message that names the file,
the column and the first offending row or key, so a user can fix the file without reading code.
"""
from __future__ import annotations

import math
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
    "split": ("str", "split name (train / val / test / ...)"),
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
MAX_LANE_WIDTH = 15.0  # m
MAX_PLAUSIBLE_SPEED = 90.0  # m/s: faster median motion means positions / time in wrong units
HEADING_RANGE = 2 * math.pi + 1e-3  # |heading| beyond this is degrees
MAX_HEADING_MISMATCH = math.radians(60.0)  # median |heading - direction of motion|


def schema_hint(kind: str) -> str:
    cols = {"tracks": (TRACK_COLUMNS, TRACK_OPTIONAL), "lanes": (LANE_COLUMNS, LANE_OPTIONAL)}[kind]
    req = ", ".join(cols[0])
    opt = ", ".join(cols[1])
    return f"required columns: {req}; optional: {opt} (see docs/data_format.md)"


# ------------------------------------------------------------------------------ reading
def read_table(path: Path, kind: str):
    """Read a Parquet file (``kind`` is "tracks" or "lanes") and check its columns' presence
    and types; return the pyarrow Table."""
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
            "list<float>": (pa.types.is_list(col_type) or pa.types.is_large_list(col_type))
            and (pa.types.is_floating(col_type.value_type) or pa.types.is_integer(col_type.value_type)),
            "list<str>": (pa.types.is_list(col_type) or pa.types.is_large_list(col_type))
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
    import pyarrow as pa

    col = table.column(name)
    if pa.types.is_dictionary(col.type):
        col = col.cast(pa.string())
    if not (pa.types.is_string(col.type) or pa.types.is_large_string(col.type)):
        col = col.cast(pa.string())
    return np.asarray(col.to_pylist(), dtype=object)


def float_column(table, name: str) -> np.ndarray:
    """A numeric column as float64 (nulls become NaN)."""
    import pyarrow as pa

    col = table.column(name)
    if pa.types.is_null(col.type):
        return np.full(table.num_rows, np.nan)
    return np.asarray(col.cast(pa.float64()).to_numpy(zero_copy_only=False), dtype=np.float64)


# ------------------------------------------------------------------------------ tracks
@dataclass
class TrackColumns:
    """Validated track rows (numpy arrays of one length, rows grouped by recording then agent,
    time-sorted within each agent) plus the inferred source time step ``dt``."""

    recording: np.ndarray
    map: np.ndarray
    agent: np.ndarray
    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    speed: np.ndarray | None
    agent_type: np.ndarray | None
    length: np.ndarray | None
    width: np.ndarray | None
    split: np.ndarray | None
    dt: float


def validate_tracks(table, path: Path, time_tol: float = 0.01) -> TrackColumns:
    """Value checks on a tracks table (see module doc); returns the columns as arrays.
    ``time_tol``: allowed distance of a timestamp from the time grid, as a fraction of dt."""
    names = table.column_names
    rec = str_column(table, "recording")
    agent = str_column(table, "agent")
    mp = str_column(table, "map")
    t = float_column(table, "t")
    x, y, h = (float_column(table, c) for c in ("x", "y", "heading"))
    for name, arr in (("t", t), ("x", x), ("y", y), ("heading", h)):
        bad = ~np.isfinite(arr)
        if bad.any():
            raise DataError(f"{path}: column {name!r} has non-finite values, first at row {int(np.flatnonzero(bad)[0])}")
    if np.abs(h).max() > HEADING_RANGE:
        row = int(np.argmax(np.abs(h)))
        raise DataError(
            f"{path}: column 'heading' ranges over [{h.min():.1f}, {h.max():.1f}] (row {row}): "
            "this looks like degrees; expected radians counter-clockwise from +x"
        )
    speed = float_column(table, "speed") if "speed" in names else None
    if speed is not None:
        neg = np.isfinite(speed) & (speed < 0)
        if neg.any():
            raise DataError(f"{path}: column 'speed' is negative at row {int(np.flatnonzero(neg)[0])} (speed is a magnitude, m/s)")
    atype = None
    if "agent_type" in names:
        atype = str_column(table, "agent_type")
        known = np.isin(atype, np.asarray(AGENT_TYPES, dtype=object))
        if not known.all():
            bad = sorted({str(v) for v in atype[~known]})[:5]
            raise DataError(f"{path}: column 'agent_type' has unknown value(s) {bad} (row {int(np.flatnonzero(~known)[0])}); allowed: {list(AGENT_TYPES)}")
    length = float_column(table, "length") if "length" in names else None
    width = float_column(table, "width") if "width" in names else None
    for name, arr in (("length", length), ("width", width)):
        if arr is not None:
            bad = np.isfinite(arr) & (arr <= 0)
            if bad.any():
                raise DataError(f"{path}: column {name!r} must be > 0 (metres) or null, row {int(np.flatnonzero(bad)[0])} has {arr[bad][0]}")
    split = str_column(table, "split") if "split" in names else None
    if split is not None and any(v is None for v in split):
        raise DataError(f"{path}: column 'split' has null values, first at row {int(np.flatnonzero(split == None)[0])}")  # noqa: E711

    # group rows: (recording, agent) keys, keep file order inside each group
    key = np.char.add(np.char.add(rec.astype(str), "\x1f"), agent.astype(str))
    _, group = np.unique(key, return_inverse=True)
    by_time = np.lexsort((np.arange(len(t)), t, group))
    dup = (group[by_time][1:] == group[by_time][:-1]) & (t[by_time][1:] == t[by_time][:-1])
    if dup.any():
        i = int(np.flatnonzero(dup)[0])
        a, b = int(by_time[i]), int(by_time[i + 1])
        raise DataError(
            f"{path}: {int(dup.sum())} duplicated row(s) for the same (recording, agent, t); first: "
            f"recording={rec[a]!r} agent={agent[a]!r} t={t[a]} at rows {sorted((a, b))}"
        )
    order = np.lexsort((np.arange(len(t)), group))
    g, ts = group[order], t[order]
    same = g[1:] == g[:-1]
    back = same & (ts[1:] < ts[:-1])
    if back.any():
        i = int(np.flatnonzero(back)[0])
        raise DataError(
            f"{path}: time is not increasing for recording={rec[order[i]]!r} agent={agent[order[i]]!r}: "
            f"t={ts[i]} at row {int(order[i])} is followed by t={ts[i + 1]} at row {int(order[i + 1])} "
            "(rows of one agent must be in time order)"
        )
    # per-map consistency: one map per recording
    rec_u, rec_idx = np.unique(rec.astype(str), return_inverse=True)
    for r in range(len(rec_u)):
        maps_r = np.unique(mp[rec_idx == r].astype(str))
        if len(maps_r) > 1:
            raise DataError(f"{path}: recording {rec_u[r]!r} refers to several maps {list(maps_r)}; one map per recording")
    if split is not None:
        for r in range(len(rec_u)):
            s = np.unique(split[rec_idx == r].astype(str))
            if len(s) > 1:
                raise DataError(f"{path}: recording {rec_u[r]!r} has rows in several splits {list(s)}; split by recording")
    # time step: smallest positive step over all agents; every timestamp on that grid
    steps = np.diff(ts)[same]
    if len(steps) == 0:
        raise DataError(f"{path}: no agent has two timestamps: cannot infer the time step")
    dt = float(np.min(steps))
    if dt >= 10.0:
        raise DataError(f"{path}: the time step is {dt:g} in column 't': this looks like milliseconds; expected seconds")
    t0 = np.full(len(rec_u), np.inf)
    np.minimum.at(t0, rec_idx, t)
    k = (t - t0[rec_idx]) / dt
    off = np.abs(k - np.round(k))
    if off.max() > time_tol:
        i = int(np.argmax(off))
        raise DataError(
            f"{path}: irregular time step: t={t[i]} (row {i}, recording {rec[i]!r}) is not on the {dt:g} s grid "
            f"starting at {t0[rec_idx[i]]} s (timestamps of a recording must be t0 + k * dt)"
        )
    # physical plausibility of units: motion speed and heading vs direction of motion
    xs, ys, hs = x[order], y[order], h[order]
    step_ok = same & (np.abs(np.diff(ts) - dt) < 0.01 * dt)
    dx, dy = np.diff(xs)[step_ok], np.diff(ys)[step_ok]
    vel = np.hypot(dx, dy) / dt
    if len(vel):
        moving = vel > 2.0
        med = float(np.median(vel[moving])) if moving.any() else 0.0
        if med > MAX_PLAUSIBLE_SPEED:
            raise DataError(
                f"{path}: agents move at a median {med:.0f} m/s: positions are not in metres or 't' not in seconds"
            )
        if moving.sum() >= 5:
            motion_dir = np.arctan2(dy[moving], dx[moving])
            h_mid = hs[1:][step_ok][moving]
            mismatch = np.abs(np.angle(np.exp(1j * (h_mid - motion_dir))))
            if float(np.median(mismatch)) > MAX_HEADING_MISMATCH:
                raise DataError(
                    f"{path}: column 'heading' disagrees with the direction of motion (median difference "
                    f"{math.degrees(float(np.median(mismatch))):.0f} deg): expected radians counter-clockwise "
                    "from +x (not a compass angle clockwise from north)"
                )
            if speed is not None:
                sp = speed[order][1:][step_ok][moving]
                fin = np.isfinite(sp)
                if fin.sum() >= 5:
                    ratio = float(np.median(sp[fin] / vel[moving][fin]))
                    if ratio > 2.0 or ratio < 0.5:
                        hint = " (km/h? divide by 3.6)" if 3.0 < ratio < 4.3 else (" (mph? multiply by 0.447)" if 1.9 < ratio < 2.5 else "")
                        raise DataError(
                            f"{path}: column 'speed' is {ratio:.2f} x the speed implied by positions and time{hint}; "
                            "expected m/s"
                        )
    return TrackColumns(
        recording=rec[order], map=mp[order], agent=agent[order], t=ts, x=xs, y=ys, heading=hs,
        speed=None if speed is None else speed[order],
        agent_type=None if atype is None else atype[order],
        length=None if length is None else length[order],
        width=None if width is None else width[order],
        split=None if split is None else split[order],
        dt=dt,
    )


# ------------------------------------------------------------------------------ lanes
def validate_lanes(table, path: Path, default_speed_limit: float, default_lane_width: float) -> dict[str, RawLanes]:
    """Check a lanes table and turn it into one :class:`RawLanes` per map."""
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
        i = int(np.flatnonzero(bad)[0])
        raise DataError(
            f"{path}: lane {lane[i]!r} (row {i}) has speed_limit {speed[i]:g}: expected m/s in (0, {MAX_SPEED_LIMIT:g}]"
            + (" (this looks like km/h)" if speed[i] > MAX_SPEED_LIMIT else "")
        )
    bad = np.isfinite(width) & ((width <= 0) | (width > MAX_LANE_WIDTH))
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise DataError(f"{path}: lane {lane[i]!r} (row {i}) has width {width[i]:g}: expected metres in (0, {MAX_LANE_WIDTH:g}]")
    out: dict[str, RawLanes] = {}
    for m in sorted(set(maps)):
        rows = np.flatnonzero(maps == m)
        ids = [str(lane[i]) for i in rows]
        seen: dict[str, int] = {}
        for i, lid in zip(rows, ids):
            if lid in seen:
                raise DataError(f"{path}: lane id {lid!r} appears twice in map {m!r} (rows {seen[lid]} and {int(i)})")
            seen[lid] = int(i)
        index = {lid: j for j, lid in enumerate(ids)}
        polylines, successors = [], []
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
            s_ids = succ[i] or []
            s_idx = []
            for s in s_ids:
                s = str(s)
                if s not in index:
                    raise DataError(f"{path}: lane {lid!r} (row {int(i)}) has successor {s!r}, which is not a lane of map {m!r}")
                if index[s] not in s_idx:
                    s_idx.append(index[s])
            successors.append(s_idx)
        sp, wd = speed[rows].copy(), width[rows].copy()
        no_sp, no_wd = ~np.isfinite(sp), ~np.isfinite(wd)
        sp[no_sp] = default_speed_limit
        wd[no_wd] = default_lane_width
        out[m] = RawLanes(
            ids=ids, polylines=polylines,
            speed_limit=sp.astype(np.float32), width=wd.astype(np.float32), successors=successors,
            fallbacks={"lanes_default_speed_limit": int(no_sp.sum()), "lanes_default_width": int(no_wd.sum())},
        )
    return out


# ------------------------------------------------------------------------------ map sanity
def lane_coverage(points: np.ndarray, lanes: RawLanes, radius: float) -> float:
    """Fraction of ``points [N, 2]`` that have a lane centre point within about ``radius`` m
    (cells of ``radius`` m: a point counts as covered when its cell or one of the 8 neighbouring
    cells holds a lane point; lanes are densified to <= radius / 2 spacing first)."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    points = points[np.isfinite(points).all(-1)]
    if len(points) == 0:
        return 1.0
    dense = []
    for p in lanes.polylines:
        p = np.asarray(p, dtype=np.float64)
        seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
        n = np.maximum(1, np.ceil(seg / (radius / 2)).astype(int))
        for a, b, k in zip(p[:-1], p[1:], n):
            u = np.arange(k)[:, None] / k
            dense.append(a + u * (b - a))
        dense.append(p[-1:])
    lane_pts = np.concatenate(dense, 0)
    cell = np.floor(lane_pts / radius).astype(np.int64)
    occupied = set()
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            c = cell + np.array([dx, dy])
            occupied.update(zip(c[:, 0].tolist(), c[:, 1].tolist()))
    q = np.floor(points / radius).astype(np.int64)
    uq, inv = np.unique(q, axis=0, return_inverse=True)
    hit = np.array([(int(a), int(b)) in occupied for a, b in uq])
    return float(hit[inv.reshape(-1)].mean())


def check_lanes_near_agents(
    name: str, xy: np.ndarray, lanes: RawLanes, map_name: str, radius: float, min_fraction: float
) -> float:
    """Raise a :class:`DataError` unless at least ``min_fraction`` of the agent positions
    ``xy [..., 2]`` of recording ``name`` lie within about ``radius`` m of a lane of ``map_name``."""
    frac = lane_coverage(np.asarray(xy).reshape(-1, 2), lanes, radius)
    if frac < min_fraction:
        raise DataError(
            f"recording {name!r}: only {100 * frac:.0f}% of agent positions are within {radius:g} m of a lane of map "
            f"{map_name!r} (need {100 * min_fraction:.0f}%): the map has no lanes near the agents "
            "(wrong map, or tracks and lanes in different coordinate frames?)"
        )
    return frac
